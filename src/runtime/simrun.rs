//! The simulated robot: `fusemapd sim`.
//!
//! Owns what is particular to the simulation: the world ([`SimWorld`]), the
//! HAL's mock Magellan base and mock LMS 291 measuring it on in-memory links
//! (the real drivers on the other ends), and the world's part the mocks
//! cannot play, as an [`Observer`] of the run: it presses the bumpers on
//! contact, counts collisions, records the true trajectory (streamed to
//! `truth.journal` in the output directory, never held whole) and scores
//! the estimate against it at the end, reading both back from disk
//! (docs/outputs.md). Everything else is the shared [`House`]: in
//! simulated time by default (one tokio runtime with a paused clock, so a
//! run is deterministic and as fast as the CPU allows), or on the robot's
//! threads in real time.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tracing::info;

use super::coverage::{CoverageTrack, ReachableSpace};
use super::devices::{IoTask, Links};
use super::house::{House, Observer, Spec, StopFlag};
use super::summary::{RunSummary, SimReport};
use super::workers::WallStatsBuilder;
use super::writer::{disk_writer, WriteFn};
use crate::config::Config;
use crate::control::{ControlMode, ControlOutput};
use crate::hal::clock::{Clock, MonotonicClock, TokioClock};
use crate::hal::lms2xx::mock::{MockLms, MockLmsConfig};
use crate::hal::rflex::{MockBase, MockBaseConfig, MockBaseHandle};
use crate::hal::sample::{wrap_angle, Pose2, Stamp, VelocityCommand};
use crate::hal::transport::{MemLink, MemLinkHandle};
use crate::io::journal::{self, JournalReader, JournalWriter};
use crate::pipeline::Pipeline;
use crate::record::RecordOptions;
use crate::sim::score::{front_sonars, score_maps, ScoreParams};
use crate::sim::{Side, SimConfig, SimWorld, World};

/// The simulated robot's configuration, `config/sim.toml`, built in.
pub const SIM_CONFIG_TOML: &str = include_str!("../../config/sim.toml");

/// How to run the simulation.
#[derive(Clone)]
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
    /// Run on the robot's threads in real time instead of in simulated time.
    pub real_time: bool,
    /// What the mock base reports as its battery voltage.
    pub battery_v: f64,
    /// How the files are written (tests inject slow or failing writers).
    pub write: Arc<WriteFn>,
    /// The recording and the live view (off by default).
    pub record: RecordOptions,
    /// Keep every velocity command in [`SimOutcome::commands`] (tests
    /// look at them; 0.5 MiB an hour at 20 Hz, so long runs do not).
    pub keep_commands: bool,
    /// Sample the process's resident memory this often (simulated time)
    /// into [`SimOutcome::memory`]: the soak benchmark.
    pub memory_every: Option<Duration>,
    /// End the run when exploration is done and the robot stands at the
    /// start (on by default; `duration` is then the most it may take).
    pub end_when_explored: bool,
    /// Read the written trajectories back into [`SimOutcome`] (tests; on
    /// by default). A soak leaves them on disk.
    pub load_trajectories: bool,
    /// Continue the checkpoint in `out_dir` (`run --resume`'s path; tests).
    pub resume: bool,
}

impl SimOptions {
    /// A run of `world` for `duration` into `out_dir`, seed 1, the default
    /// noise, in simulated time.
    pub fn new(world: World, duration: Duration, out_dir: PathBuf) -> SimOptions {
        SimOptions {
            world,
            duration,
            out_dir,
            seed: 1,
            sim: SimConfig::default(),
            odometry_noise_frac: 0.02,
            progress: false,
            cut_laser_at: None,
            bump_at: None,
            stop: None,
            real_time: false,
            battery_v: MockBaseConfig::default().battery_v,
            write: disk_writer(),
            record: RecordOptions::default(),
            keep_commands: true,
            memory_every: None,
            end_when_explored: true,
            load_trajectories: true,
            resume: false,
        }
    }
}

/// What a simulated run leaves behind, for tests. The trajectories are
/// read back from the files written (empty unless
/// [`SimOptions::load_trajectories`]).
pub struct SimOutcome {
    pub summary: RunSummary,
    /// The estimated trajectory (map frame = the start pose's frame),
    /// optimised when loops were closed: `trajectory.tum`.
    pub trajectory: Vec<(Stamp, Pose2)>,
    /// The frontend's own estimates (the same without loop closure):
    /// `trajectory-online.tum`, or `trajectory.tum` without one.
    pub trajectory_online: Vec<(Stamp, Pose2)>,
    /// Accepted loops (empty without loop closure): the stamps of the two
    /// key scans and the second's pose in the first's frame.
    pub loops: Vec<(Stamp, Stamp, Pose2)>,
    /// The true trajectory in the same frame, every [`TRUTH_PERIOD`]:
    /// `truth.tum`.
    pub truth: Vec<(Stamp, Pose2)>,
    /// Commands the control loop sent, with their times (empty unless
    /// [`SimOptions::keep_commands`]).
    pub commands: Vec<(Stamp, VelocityCommand)>,
    /// Resident memory over the run, if [`SimOptions::memory_every`].
    pub memory: Vec<MemorySample>,
    pub files: Vec<PathBuf>,
    pub pipeline: Pipeline,
}

/// Runs the daemon against the simulated robot for `opts.duration`, writes
/// the outputs, and returns what happened.
pub fn run_sim(cfg: &Config, opts: &SimOptions) -> anyhow::Result<SimOutcome> {
    if opts.real_time {
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
        let (spec, observer) = prepare(cfg, opts, clock.clone())?;
        let done = House::build(cfg, spec, clock)?.run_threads(observer)?;
        return outcome(done, opts.load_trajectories);
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .start_paused(true)
        .build()
        .context("starting the simulation runtime")?;
    rt.block_on(async {
        let clock: Arc<dyn Clock> = Arc::new(TokioClock::new());
        let (spec, observer) = prepare(cfg, opts, clock.clone())?;
        let done = House::build(cfg, spec, clock)?
            .run_simulated(observer)
            .await?;
        info!(
            sim_s = done.summary.sim.as_ref().map(|s| s.sim_time_s),
            wall_s = done.summary.wall_time_s,
            "simulation finished"
        );
        outcome(done, opts.load_trajectories)
    })
}

fn outcome(done: super::house::Finished<WorldObserver>, load: bool) -> anyhow::Result<SimOutcome> {
    let dir = &done.written.dir;
    let read = |name: &str| -> anyhow::Result<Vec<(Stamp, Pose2)>> {
        let p = dir.join(name);
        if !load || !p.is_file() {
            return Ok(Vec::new());
        }
        journal::read_all(&p, None)
    };
    let trajectory = read("trajectory.tum")?;
    let online = read("trajectory-online.tum")?;
    Ok(SimOutcome {
        summary: done.summary,
        trajectory_online: if online.is_empty() {
            trajectory.clone()
        } else {
            online
        },
        trajectory,
        loops: done
            .pipeline
            .loops()
            .and_then(|l| l.backend())
            .map(|b| b.loop_constraints())
            .unwrap_or_default(),
        truth: read("truth.tum")?,
        commands: done.observer.commands,
        memory: done.observer.memory,
        files: done.written.files,
        pipeline: done.pipeline,
    })
}

/// The world, the mock devices on in-memory links, and the observer.
fn prepare(
    cfg: &Config,
    opts: &SimOptions,
    clock: Arc<dyn Clock>,
) -> anyhow::Result<(Spec, WorldObserver)> {
    let start = opts.world.start();
    let world = Arc::new(
        SimWorld::new(opts.world.clone(), opts.sim.clone(), clock.clone())
            .map_err(|e| anyhow::anyhow!("simulation settings: {e:?}"))?,
    );
    let (base_host, base_dev, _base_link) = MemLink::pair(crate::hal::rflex::BAUD);
    let mock_base = MockBase::new(
        MockBaseConfig {
            conversions: cfg.base.session.conversions,
            sonar_layout: cfg.base.session.sonar_layout.clone(),
            start_pose: start,
            seed: opts.seed,
            trans_noise_frac: opts.odometry_noise_frac,
            rot_noise_frac: opts.odometry_noise_frac,
            battery_v: opts.battery_v,
            contact_radius_m: Some(cfg.robot_radius_m),
            ..MockBaseConfig::default()
        },
        world.clone(),
    );
    let base_handle = mock_base.handle();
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
    let io_tasks: Vec<IoTask> = vec![
        Box::pin(async move {
            let _ = mock_base.run(base_dev).await;
        }),
        Box::pin(async move {
            let _ = mock_lms.run(laser_dev).await;
        }),
    ];
    let spec = Spec {
        out_dir: opts.out_dir.clone(),
        resume: opts.resume,
        notify: false,
        duration: Some(opts.duration),
        stop: opts
            .stop
            .clone()
            .map_or_else(StopFlag::new, StopFlag::from_shared),
        links: Links::Memory {
            base: base_host,
            laser: laser_host,
        },
        io_tasks,
        write: opts.write.clone(),
        progress: opts.progress,
        record: opts.record.clone(),
        end_when_explored: opts.end_when_explored,
    };
    let space = ReachableSpace::of(
        &world,
        start,
        cfg.robot_radius_m,
        cfg.mapping.grid.cell_size_m,
    );
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating {}", opts.out_dir.display()))?;
    let truth_path = opts.out_dir.join(TRUTH_JOURNAL);
    let truth = JournalWriter::create(&truth_path)
        .with_context(|| format!("creating {}", truth_path.display()))?;
    let observer = WorldObserver {
        coverage: CoverageTrack::new(space),
        next_coverage: None,
        start,
        world,
        base: base_handle,
        laser_link,
        start_inv: start.inverse(),
        side: match cfg.control.side {
            crate::control::WallSide::Right => Side::Right,
            crate::control::WallSide::Left => Side::Left,
        },
        radius_m: cfg.robot_radius_m,
        t0: None,
        last: Stamp::ZERO,
        truth,
        truth_failed: false,
        samples: 0,
        commands: Vec::new(),
        keep_commands: opts.keep_commands,
        memory: Vec::new(),
        memory_every: opts.memory_every,
        memory_next: Stamp::ZERO,
        collisions: 0,
        in_contact: false,
        true_wall: WallStatsBuilder::default(),
        cut_laser_at: opts.cut_laser_at,
        laser_cut: false,
        bump_at: opts.bump_at,
        score: score_params(cfg, &opts.sim),
    };
    Ok((spec, observer))
}

/// How often the coverage of the fused map is measured.
const COVERAGE_PERIOD: Duration = Duration::from_secs(1);

/// The world's side of a simulated run.
struct WorldObserver {
    /// The reachable floor and how much of it m_f knows as free.
    coverage: CoverageTrack,
    next_coverage: Option<Stamp>,
    /// The start pose in the world frame.
    start: Pose2,
    world: Arc<SimWorld>,
    base: MockBaseHandle,
    laser_link: MemLinkHandle,
    start_inv: Pose2,
    side: Side,
    radius_m: f64,
    /// The first and the latest sample.
    t0: Option<Stamp>,
    last: Stamp,
    /// The true trajectory's journal, `truth.journal`.
    truth: JournalWriter,
    /// A write of it failed (warned once).
    truth_failed: bool,
    /// Samples taken; every [`TRUTH_EVERY`]-th goes into `truth`.
    samples: u64,
    commands: Vec<(Stamp, VelocityCommand)>,
    keep_commands: bool,
    memory: Vec<MemorySample>,
    memory_every: Option<Duration>,
    memory_next: Stamp,
    collisions: u64,
    in_contact: bool,
    true_wall: WallStatsBuilder,
    cut_laser_at: Option<Duration>,
    laser_cut: bool,
    bump_at: Option<Duration>,
    /// How the maps are scored: the robot's own sensor ranges.
    score: ScoreParams,
}

impl Observer for WorldObserver {
    fn period(&self) -> Duration {
        Duration::from_millis(20)
    }

    fn sample(&mut self, now: Stamp, last: Option<&ControlOutput>) {
        let t0 = *self.t0.get_or_insert(now);
        self.last = now;
        let pose = self.base.true_pose();
        // People move on, and wait for the robot when it is in their way.
        self.world
            .update_people(self.world.now_s(), (pose.x_m, pose.y_m), self.radius_m);
        if self.samples.is_multiple_of(TRUTH_EVERY) {
            self.truth.append(&[(now, self.start_inv.compose(&pose))]);
            // Out to the file every 64 KiB (about 80 simulated seconds).
            if self.truth.buffered_bytes() >= 64 * 1024 {
                self.write_truth();
            }
        }
        self.samples += 1;
        if let Some(every) = self.memory_every {
            if now >= self.memory_next {
                self.memory_next = now.plus(every);
                if let Some(rss_bytes) = resident_bytes() {
                    self.memory.push(MemorySample {
                        sim_s: now.secs_since(t0),
                        rss_bytes,
                    });
                }
            }
        }
        let contact = self.world.collides(&pose, self.radius_m);
        if contact && !self.in_contact {
            self.collisions += 1;
        }
        self.in_contact = contact;
        // Bumpers: front half (bits 0-7) or back half, by where the nearest
        // obstacle is relative to the heading.
        let forced = self.bump_at.is_some_and(|b| {
            let t = now.since(t0);
            t >= b && t < b + Duration::from_millis(200)
        });
        self.base.set_bumpers(if contact {
            bumper_bits(&self.world, &pose, self.radius_m)
        } else if forced {
            0x00FF
        } else {
            0
        });
        // The true distance to the followed wall, sampled along straight
        // walls only (the same distance half a metre behind and ahead), so
        // corners and doorways do not count as following errors.
        if matches!(last.map(|o| &o.mode), Some(ControlMode::Follow)) {
            let along = |k: f64| pose.compose(&Pose2::new(k, 0.0, 0.0));
            let d = [
                self.world
                    .distance_to_wall_on_side_m(&along(-0.5), self.side),
                self.world.distance_to_wall_on_side_m(&pose, self.side),
                self.world
                    .distance_to_wall_on_side_m(&along(0.5), self.side),
            ];
            if let [Some(a), Some(b), Some(c)] = d {
                if (a - b).abs() < 0.05 && (c - b).abs() < 0.05 {
                    self.true_wall.add(b);
                }
            }
        }
        if let Some(cut) = self.cut_laser_at {
            if !self.laser_cut && now.since(t0) >= cut {
                self.laser_cut = true;
                self.laser_link.unplug();
            }
        }
    }

    fn after_control(&mut self, now: Stamp, out: &ControlOutput) {
        if self.keep_commands {
            self.commands.push((now, out.cmd));
        }
    }

    fn after_mapping(&mut self, now: Stamp, pipeline: &Pipeline) {
        let due = *self.next_coverage.get_or_insert(now);
        if now >= due {
            self.next_coverage = Some(due.plus(COVERAGE_PERIOD).max(now));
            let t = self.t0.map_or(0.0, |t0| now.secs_since(t0));
            self.coverage
                .sample(t, pipeline.mapper().fused_map(), &pipeline.live_frame());
        }
    }

    fn report(&mut self, pipeline: &Pipeline, estimate: &Path) -> Option<SimReport> {
        self.write_truth();
        // The last look at the map: the run's final coverage.
        let mut coverage = self.coverage.clone();
        // The maps written: redrawn at the optimised poses when loops
        // moved any (the optimised frame is the truth's, anchored at the
        // start), else the live ones.
        let out = pipeline.output_mapper();
        coverage.sample(
            self.t0.map_or(0.0, |t0| self.last.secs_since(t0)),
            out.fused_map(),
            &pipeline.output_frame(),
        );
        let end = self.base.true_pose();
        let speed = self.base.state().device.true_velocity;
        // Scored on the optimised poses when loops were closed.
        let corrections = pipeline.corrections();
        let err = trajectory_error(estimate, self.truth.path(), |j, p| {
            corrections.as_ref().map_or(*p, |c| c.apply(j, p))
        })
        .map_err(
            |e| tracing::warn!(error = %format!("{e:#}"), "the trajectory could not be scored"),
        )
        .unwrap_or_default();
        // The truth, read back thinned as the score thins it.
        let truth = thinned(self.truth.path(), &self.score)
            .map_err(|e| tracing::warn!(error = %format!("{e:#}"), "the true trajectory could not be read"))
            .unwrap_or_default();
        let nf = (err.n.max(1)) as f64;
        Some(SimReport {
            sim_time_s: self.t0.map_or(0.0, |t0| self.last.secs_since(t0)),
            trajectory_rms_m: (err.sq / nf).sqrt(),
            trajectory_max_m: err.max,
            heading_rms_deg: (err.sq_th / nf).sqrt().to_degrees(),
            poses_compared: err.n,
            collisions: self.collisions,
            true_wall_distance: self.true_wall.report(),
            coverage: coverage.final_report(out.fused_map()),
            end_distance_from_start_m: (end.x_m - self.start.x_m).hypot(end.y_m - self.start.y_m),
            end_speed_mps: speed.v_mps.abs(),
            end_turn_radps: speed.omega_radps.abs(),
            maps: score_maps(
                self.world.world(),
                &truth,
                out.laser_map(),
                out.fused_map(),
                self.score.clone(),
            ),
        })
    }

    fn copies(&self) -> Vec<(&'static str, PathBuf)> {
        vec![("truth.tum", self.truth.path().to_path_buf())]
    }
}

impl WorldObserver {
    /// Writes the buffered true poses into `truth.journal`.
    fn write_truth(&mut self) {
        if let Err(e) = self.truth.flush() {
            if !self.truth_failed {
                tracing::warn!(error = %e, file = %self.truth.path().display(), "the true trajectory could not be written");
            }
            self.truth_failed = true;
        }
    }
}

/// The name of the true trajectory's journal in the output directory.
pub const TRUTH_JOURNAL: &str = "truth.journal";

/// Sums of the trajectory's error against the truth.
#[derive(Clone, Copy, Debug, Default)]
struct TrajectoryError {
    sq: f64,
    sq_th: f64,
    max: f64,
    n: u64,
}

/// The error of every estimated pose in the journal `estimate` (the `j`-th
/// through `correct`) against the truth in `truth`, interpolated at its
/// stamp: both streamed, side by side in time.
fn trajectory_error(
    estimate: &Path,
    truth: &Path,
    correct: impl Fn(u64, &Pose2) -> Pose2,
) -> anyhow::Result<TrajectoryError> {
    let mut e = TrajectoryError::default();
    let mut tr = JournalReader::open(truth, None)?;
    // The truth at or before the pose's stamp, and the first after it.
    let mut before: Option<(Stamp, Pose2)> = None;
    let mut after = tr.next_pose()?.map(|(t, p, _)| (t, p));
    let mut j = 0u64;
    journal::for_each(estimate, None, |t, online| {
        let est = correct(j, &online);
        j += 1;
        while let Some(a) = after.filter(|a| a.0 <= t) {
            before = Some(a);
            after = match tr.next_pose() {
                Ok(next) => next.map(|(t, p, _)| (t, p)),
                Err(err) => {
                    tracing::warn!(error = %format!("{err:#}"), "the true trajectory ends early");
                    None
                }
            };
        }
        let (Some((ta, a)), Some((tb, b))) = (before, after) else {
            return;
        };
        let at = a.lerp(&b, t.secs_since(ta) / tb.secs_since(ta).max(1e-9));
        let d = (est.x_m - at.x_m).hypot(est.y_m - at.y_m);
        let dth = wrap_angle(est.theta_rad - at.theta_rad);
        e.sq += d * d;
        e.sq_th += dth * dth;
        e.max = e.max.max(d);
        e.n += 1;
    })?;
    Ok(e)
}

/// The true trajectory in `path`, a pose every `pose_step_m` of travel or
/// `pose_turn_rad` of turn, as the map score thins it (so the score sees
/// the same poses, and the run's length is not held).
fn thinned(path: &Path, score: &ScoreParams) -> anyhow::Result<Vec<(Stamp, Pose2)>> {
    let mut out: Vec<(Stamp, Pose2)> = Vec::new();
    journal::for_each(path, None, |t, p| {
        let keep = out.last().is_none_or(|(_, q)| {
            (p.x_m - q.x_m).hypot(p.y_m - q.y_m) >= score.pose_step_m
                || wrap_angle(p.theta_rad - q.theta_rad).abs() >= score.pose_turn_rad
        });
        if keep {
            out.push((t, p));
        }
    })?;
    Ok(out)
}

/// The true pose is looked at every 20 ms (contacts, bumpers) and kept
/// every fifth time: between samples 100 ms apart the straight line from
/// one to the next is within a millimetre of the arc the robot drove (at
/// 0.5 rad/s on a 0.6 m radius the chord's sagitta is 0.2 mm), and a day's
/// run keeps 30 MiB of it instead of 150.
pub const TRUTH_EVERY: u64 = 5;
/// How far apart the kept true poses are.
pub const TRUTH_PERIOD: Duration = Duration::from_millis(100);

/// The process's resident memory at a moment of simulated time.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MemorySample {
    pub sim_s: f64,
    pub rss_bytes: u64,
}

/// Resident set size from `/proc/self/status` (`VmRSS`), on Linux; `None`
/// where there is no such file.
pub fn resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The score's view of the robot's sensors: the laser's range in its
/// configured unit (the LMS's largest 13-bit distance), its beam step, the
/// sonars' range and the simulator's critical angle.
fn score_params(cfg: &Config, sim: &SimConfig) -> ScoreParams {
    let half_deg = sim
        .sonar_half_angle_deg
        .unwrap_or(cfg.mapping.sonar.cone_half_angle_deg);
    ScoreParams {
        laser_range_m: cfg.laser.range_m().min(sim.laser_max_range_m),
        laser_step_rad: cfg.laser.variant.resolution_rad(),
        sonar_range_m: cfg
            .base
            .session
            .sonar_layout
            .max_range_m
            .min(sim.sonar_max_range_m),
        sonar_mounts: front_sonars(
            &cfg.base.session.sonar_layout.poses,
            half_deg,
            f64::from(cfg.laser.variant.fov().degrees()) / 2.0,
        ),
        sonar_half_angle_deg: half_deg,
        sonar_rays: ((2.0 * half_deg * sim.sonar_rays_per_deg).ceil() as usize).max(1),
        sonar_critical_deg: sim.sonar_critical_angle_deg,
        ..ScoreParams::default()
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
