//! The daemon against the simulated robot, in simulated time.
//!
//! Owns `fusemapd sim` and the deterministic end-to-end tests: the mock
//! Magellan base and the mock LMS 291 (the HAL's own mocks, measuring a
//! [`SimWorld`]) on in-memory links, the real drivers on the other ends, and
//! the same router, mapping and control ticks the robot runs, all on one
//! tokio runtime whose clock is paused: simulated time advances only when
//! every task waits, so a run is deterministic and as fast as the CPU allows.
//! It also plays the world's part the mocks cannot: it presses the bumpers
//! on contact, counts collisions, and records the true trajectory.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use crossbeam_channel::bounded;
use tracing::info;

use super::daemon::laser_driver_config;
use super::health::Health;
use super::hub::{from_base, from_laser, Router};
use super::stats::Schedule;
use super::summary::{write_summary, RunSummary, SimReport};
use super::workers::{ControlWorker, MappingWorker, PoseEstimate};
use crate::config::Config;
use crate::control::{ControlMode, Controller};
use crate::hal::clock::{Clock, TokioClock};
use crate::hal::driver::{self, DriverCounters};
use crate::hal::latest::latest;
use crate::hal::lms2xx::mock::{MockLms, MockLmsConfig};
use crate::hal::rflex::{MockBase, MockBaseConfig};
use crate::hal::sample::{Pose2, Stamp, VelocityCommand};
use crate::hal::transport::MemLink;
use crate::hal::{lms2xx, rflex};
use crate::io::tum;
use crate::pipeline::Pipeline;
use crate::sim::{Side, SimConfig, SimWorld, World};

/// The simulated robot's configuration, `config/sim.toml`, built in.
pub const SIM_CONFIG_TOML: &str = include_str!("../../config/sim.toml");

/// How to run the simulation.
#[derive(Clone, Debug)]
pub struct SimOptions {
    pub world: World,
    pub duration: Duration,
    pub out_dir: PathBuf,
    pub seed: u64,
    pub sim: SimConfig,
    /// Odometry noise of the mock base (relative, per step).
    pub odometry_noise_frac: f64,
    /// Print progress on stderr.
    pub progress: bool,
    /// Cut the laser feed at this simulated time (safety tests).
    pub cut_laser_at: Option<Duration>,
    /// Press the front bumpers for 200 ms at this simulated time (tests).
    pub bump_at: Option<Duration>,
    /// Set (by a signal) to end the run early; what was mapped is written.
    pub stop: Option<Arc<AtomicBool>>,
}

/// What a simulated run leaves behind, for tests.
pub struct SimOutcome {
    pub summary: RunSummary,
    /// The estimated trajectory (map frame = the start pose's frame).
    pub trajectory: Vec<(Stamp, Pose2)>,
    /// The true trajectory in the same frame, sampled every 20 ms.
    pub truth: Vec<(Stamp, Pose2)>,
    /// Commands the control loop sent, with their times.
    pub commands: Vec<(Stamp, VelocityCommand)>,
    pub files: Vec<PathBuf>,
    pub pipeline: Pipeline,
}

/// Runs the daemon against the simulated robot for `opts.duration` of
/// simulated time, writes the outputs, and returns what happened.
pub fn run_sim(cfg: &Config, opts: &SimOptions) -> anyhow::Result<SimOutcome> {
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating the output directory {}", opts.out_dir.display()))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .start_paused(true)
        .build()
        .context("starting the simulation runtime")?;
    rt.block_on(simulate(cfg, opts))
}

fn truth_at(truth: &[(Stamp, Pose2)], t: Stamp) -> Option<Pose2> {
    let i = truth.partition_point(|(s, _)| *s <= t);
    if i == 0 || i >= truth.len() {
        return None;
    }
    let ((ta, a), (tb, b)) = (truth[i - 1], truth[i]);
    let f = t.secs_since(ta) / tb.secs_since(ta).max(1e-9);
    let dth = crate::hal::sample::wrap_angle(b.theta_rad - a.theta_rad);
    Some(Pose2::new(
        a.x_m + f * (b.x_m - a.x_m),
        a.y_m + f * (b.y_m - a.y_m),
        crate::hal::sample::wrap_angle(a.theta_rad + f * dth),
    ))
}

async fn simulate(cfg: &Config, opts: &SimOptions) -> anyhow::Result<SimOutcome> {
    let wall = Instant::now();
    let clock = Arc::new(TokioClock::new());
    let dyn_clock: Arc<dyn Clock> = clock.clone();
    let start = opts.world.start();
    let world = Arc::new(
        SimWorld::new(opts.world.clone(), opts.sim.clone(), dyn_clock.clone())
            .map_err(|e| anyhow::anyhow!("simulation settings: {e:?}"))?,
    );

    // The simulated robot: the HAL's mocks measuring the world.
    let (base_host, base_dev, _base_link) = MemLink::pair(rflex::BAUD);
    let mock_base = MockBase::new(
        MockBaseConfig {
            conversions: cfg.base.session.conversions,
            sonar_layout: cfg.base.session.sonar_layout.clone(),
            start_pose: start,
            seed: opts.seed,
            trans_noise_frac: opts.odometry_noise_frac,
            rot_noise_frac: opts.odometry_noise_frac,
            ..MockBaseConfig::default()
        },
        world.clone(),
    );
    let base_handle = mock_base.handle();
    let base_task = tokio::spawn(mock_base.run(base_dev));
    let (laser_host, laser_dev, laser_link) = MemLink::pair(9600);
    let mock_lms = MockLms::new(
        MockLmsConfig {
            seed: opts.seed.wrapping_add(1),
            mount: cfg.laser.mount,
            ..MockLmsConfig::default()
        },
        world.clone(),
        Arc::new(base_handle.clone()),
    );
    let lms_task = tokio::spawn(mock_lms.run(laser_dev));

    // The daemon: drivers, router, loops.
    let health = Arc::new(Health::new(clock.now()));
    let (router, outputs) = Router::new(256);
    let flags = router.flags.clone();
    let (cmd_tx, cmd_rx) = latest::<VelocityCommand>();
    let (pose_tx, _pose_rx) = latest::<PoseEstimate>();
    let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);
    let (base_ev_tx, base_ev_rx) = bounded(4096);
    let (laser_ev_tx, laser_ev_rx) = bounded(1024);
    let mut base_link = Some(base_host);
    let base_driver = tokio::spawn(driver::run(
        move || {
            let l = base_link.take();
            async move {
                l.ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "base gone"))
            }
        },
        rflex::DriverConfig {
            session: cfg.base.session.clone(),
            max_reopen_attempts: Some(3),
            ..cfg.base.clone()
        },
        rflex::DriverIo {
            events: base_ev_tx,
            commands: Some(cmd_rx),
            shutdown: shutdown_rx.clone(),
            clock: dyn_clock.clone(),
            counters: Arc::new(DriverCounters::default()),
        },
    ));
    let mut laser_link_slot = Some(laser_host);
    let laser_driver = tokio::spawn(driver::run(
        move || {
            let l = laser_link_slot.take();
            async move {
                l.ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "laser gone"))
            }
        },
        lms2xx::DriverConfig {
            max_reopen_attempts: Some(3),
            ..laser_driver_config(cfg)
        },
        lms2xx::DriverIo {
            events: laser_ev_tx,
            commands: None,
            shutdown: shutdown_rx,
            clock: dyn_clock.clone(),
            counters: Arc::new(DriverCounters::default()),
        },
    ));

    let pipeline = Pipeline::new(cfg.pipeline_config());
    let mut mapping = MappingWorker::new(
        pipeline,
        outputs.map,
        pose_tx,
        health.clone(),
        cfg.mapping_period,
    );
    let mut control = ControlWorker::new(
        Controller::new(cfg.control.clone()),
        outputs.control,
        flags.clone(),
        health.clone(),
        cmd_tx.clone(),
        cfg.control_period,
    );

    let t0 = clock.now();
    let end = t0.plus(opts.duration);
    let sup_period = Duration::from_millis(20);
    let mut s_map = Schedule::new(cfg.mapping_period, t0.0);
    let mut s_ctl = Schedule::new(cfg.control_period, t0.0);
    let mut s_sup = Schedule::new(sup_period, t0.0);
    let start_inv = start.inverse();
    let mut truth = vec![];
    let mut commands = vec![];
    let mut collisions = 0u64;
    let mut in_contact = false;
    let mut true_wall = super::workers::WallStatsBuilder::default();
    let side = match cfg.control.side {
        crate::control::WallSide::Right => Side::Right,
        crate::control::WallSide::Left => Side::Left,
    };
    let radius = cfg.robot_radius_m;
    let mut last_progress = Instant::now();
    let mut laser_cut = false;
    loop {
        let next = s_map.next_ns().min(s_ctl.next_ns()).min(s_sup.next_ns());
        tokio::time::sleep_until(clock.instant_of(Stamp(next))).await;
        let now = clock.now();
        drain(&router, &base_ev_rx, &laser_ev_rx);
        if now >= Stamp(s_sup.next_ns()) {
            s_sup.advance(now.0);
            let pose = base_handle.true_pose();
            truth.push((now, start_inv.compose(&pose)));
            let contact = world.collides(&pose, radius);
            if contact && !in_contact {
                collisions += 1;
            }
            in_contact = contact;
            // Bumpers: front half (bits 0-7) or back half, by where the
            // nearest obstacle is relative to the heading.
            let forced = opts.bump_at.is_some_and(|b| {
                let t = now.since(t0);
                t >= b && t < b + Duration::from_millis(200)
            });
            base_handle.set_bumpers(if contact {
                bumper_bits(&world, &pose, radius)
            } else if forced {
                0x00FF
            } else {
                0
            });
            // The true distance to the followed wall, sampled along straight
            // walls only (the same distance half a metre behind and ahead),
            // so corners and doorways do not count as following errors.
            if matches!(
                control.last.as_ref().map(|o| &o.mode),
                Some(ControlMode::Follow)
            ) {
                let along = |k: f64| pose.compose(&Pose2::new(k, 0.0, 0.0));
                let d = [
                    world.distance_to_wall_on_side_m(&along(-0.5), side),
                    world.distance_to_wall_on_side_m(&pose, side),
                    world.distance_to_wall_on_side_m(&along(0.5), side),
                ];
                if let [Some(a), Some(b), Some(c)] = d {
                    if (a - b).abs() < 0.05 && (c - b).abs() < 0.05 {
                        true_wall.add(b);
                    }
                }
            }
            if let Some(cut) = opts.cut_laser_at {
                if !laser_cut && now.since(t0) >= cut {
                    laser_cut = true;
                    laser_link.unplug();
                }
            }
        }
        if now >= Stamp(s_ctl.next_ns()) {
            control.stats.skipped(s_ctl.advance(now.0));
            let out = control.tick(now);
            commands.push((now, out.cmd));
        }
        if now >= Stamp(s_map.next_ns()) {
            mapping.stats.skipped(s_map.advance(now.0));
            mapping.tick(now);
        }
        if opts.progress && last_progress.elapsed() >= Duration::from_secs(1) {
            last_progress = Instant::now();
            eprintln!(
                "sim: {:>6.1} / {:.0} s simulated, {} scans mapped",
                now.secs_since(t0),
                opts.duration.as_secs_f64(),
                mapping.pipeline.stats().scans
            );
        }
        if now >= end
            || opts
                .stop
                .as_ref()
                .is_some_and(|f| f.load(Ordering::Acquire))
        {
            break;
        }
    }

    // Stop: robot first, then the drivers' stop sequences, then the maps.
    cmd_tx.send(VelocityCommand::STOP);
    let _ = shutdown_tx.send(true);
    let stop_deadline = Duration::from_secs(5);
    let _ = tokio::time::timeout(stop_deadline, base_driver).await;
    let _ = tokio::time::timeout(stop_deadline, laser_driver).await;
    drain(&router, &base_ev_rx, &laser_ev_rx);
    mapping.flush(clock.now());
    base_handle.unplug();
    let _ = tokio::time::timeout(Duration::from_secs(1), base_task).await;
    lms_task.abort();

    // Trajectory error against the truth, at every estimated pose.
    let trajectory = mapping.pipeline.trajectory().to_vec();
    let (mut sq, mut sq_th, mut max, mut n) = (0.0, 0.0, 0.0f64, 0u64);
    for (t, est) in &trajectory {
        if let Some(tr) = truth_at(&truth, *t) {
            let e = (est.x_m - tr.x_m).hypot(est.y_m - tr.y_m);
            let eth = crate::hal::sample::wrap_angle(est.theta_rad - tr.theta_rad);
            sq += e * e;
            sq_th += eth * eth;
            max = max.max(e);
            n += 1;
        }
    }
    let nf = (n.max(1)) as f64;
    let sim = SimReport {
        sim_time_s: clock.now().secs_since(t0),
        trajectory_rms_m: (sq / nf).sqrt(),
        trajectory_max_m: max,
        heading_rms_deg: (sq_th / nf).sqrt().to_degrees(),
        poses_compared: n,
        collisions,
        true_wall_distance: true_wall.report(),
    };
    let summary = RunSummary::collect(
        wall.elapsed(),
        &mapping,
        &control,
        &router.counters,
        &flags,
        Some(sim),
    );
    let mut files = mapping
        .pipeline
        .write_outputs(&opts.out_dir, true)
        .with_context(|| format!("writing the maps to {}", opts.out_dir.display()))?;
    let truth_path = opts.out_dir.join("truth.tum");
    tum::write(&truth_path, &truth).with_context(|| format!("writing {}", truth_path.display()))?;
    files.push(truth_path);
    write_summary(&opts.out_dir, &summary)?;
    files.push(opts.out_dir.join("summary.json"));
    info!(
        sim_s = summary.sim.as_ref().map(|s| s.sim_time_s),
        wall_s = summary.wall_time_s,
        "simulation finished"
    );
    Ok(SimOutcome {
        summary,
        trajectory,
        truth,
        commands,
        files,
        pipeline: mapping.pipeline,
    })
}

/// Routes everything both drivers have published so far (the simulated
/// counterpart of the daemon's router thread, which blocks instead).
fn drain(
    router: &Router,
    base: &crossbeam_channel::Receiver<rflex::Event>,
    laser: &crossbeam_channel::Receiver<lms2xx::Event>,
) {
    for ev in base.try_iter().filter_map(from_base) {
        router.route(ev);
    }
    for ev in laser.try_iter().filter_map(from_laser) {
        router.route(ev);
    }
}

/// Which bumper bits a contact presses: the Magellan Pro's bumpers ring the
/// base; bits 0-7 are taken as the front half, 8-15 the back (the real
/// panel order is not documented, see firmware-notes/magellan-pro.md).
fn bumper_bits(world: &SimWorld, pose: &Pose2, radius: f64) -> u16 {
    let (s, c) = pose.theta_rad.sin_cos();
    let ahead = (pose.x_m + c * radius * 0.7, pose.y_m + s * radius * 0.7);
    let behind = (pose.x_m - c * radius * 0.7, pose.y_m - s * radius * 0.7);
    let front = world.clearance_m(ahead.0, ahead.1) <= world.clearance_m(behind.0, behind.1);
    if front {
        0x00FF
    } else {
        0xFF00
    }
}
