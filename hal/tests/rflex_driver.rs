//! The RFLEX driver against the mock base: in memory with paused time
//! (deterministic, fast), and once over a real pseudo-terminal.

use std::f64::consts::PI;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::bounded;
use fusemap_hal::clock::MonotonicClock;
use fusemap_hal::driver::{self, DriverCounters};
use fusemap_hal::latest::{latest, LatestSender};
use fusemap_hal::rflex::message::{Axis, Command};
use fusemap_hal::rflex::{
    DriverConfig, DriverIo, Event, Fault, MockBase, MockBaseConfig, MockBaseHandle, Sample,
};
use fusemap_hal::sample::{Odometry, Pose2, SonarStatus, VelocityCommand};
use fusemap_hal::transport::{open_serial, MemLink};
use fusemap_hal::world::{RangeWorld, WallWorld};
use tokio::sync::watch;

mod common;

use common::{DriverRig, Slot};

type DriverSummary = driver::DriverSummary<fusemap_hal::rflex::Session>;

/// The driver and the mock base it talks to.
struct Rig {
    driver: DriverRig<fusemap_hal::rflex::Session>,
    mock: MockBaseHandle,
    cmd: LatestSender<VelocityCommand>,
}

impl std::ops::Deref for Rig {
    type Target = DriverRig<fusemap_hal::rflex::Session>;
    fn deref(&self) -> &Self::Target {
        &self.driver
    }
}

impl std::ops::DerefMut for Rig {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.driver
    }
}

fn plug_in(slot: &Slot, cfg: MockBaseConfig) -> MockBaseHandle {
    plug_into(slot, cfg, Arc::new(WallWorld::default_room()))
}

fn plug_into(slot: &Slot, cfg: MockBaseConfig, world: Arc<dyn RangeWorld>) -> MockBaseHandle {
    let (host, device, _h) = MemLink::pair(115_200);
    let mock = MockBase::new(cfg, world);
    let handle = mock.handle();
    tokio::spawn(mock.run(device));
    *slot.lock().expect("slot") = Some(host);
    handle
}

fn start(mock_cfg: MockBaseConfig, cfg: DriverConfig) -> Rig {
    start_in(mock_cfg, cfg, Arc::new(WallWorld::default_room()))
}

fn start_in(mock_cfg: MockBaseConfig, cfg: DriverConfig, world: Arc<dyn RangeWorld>) -> Rig {
    let slot: Slot = Arc::new(Mutex::new(None));
    let mock = plug_into(&slot, mock_cfg, world);
    let (cmd, cmd_rx) = latest();
    let driver = DriverRig::start(slot, cfg, Some(cmd_rx), |run| tokio::spawn(run.run()));
    Rig { driver, mock, cmd }
}

impl Rig {
    /// Runs simulated time forward, sending `cmd` at 20 Hz if given.
    async fn run_for(&mut self, d: Duration, cmd: Option<VelocityCommand>) {
        let steps = (d.as_millis() / 50).max(1);
        for _ in 0..steps {
            if let Some(c) = cmd {
                self.cmd.send(c);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
            self.take_events();
        }
    }

    fn last_odometry(&self) -> Odometry {
        *self
            .seen
            .iter()
            .rev()
            .find_map(|e| match e {
                Event::Data(Sample::Odometry(o)) => Some(o),
                _ => None,
            })
            .expect("some odometry")
    }

    async fn stop(self) -> (DriverSummary, MockBaseHandle) {
        // Then let the mock process what was sent last.
        let s = (self.driver)
            .stop(Duration::from_secs(5), Duration::from_millis(50))
            .await;
        (s, self.mock)
    }
}

fn is_up(e: &Event) -> bool {
    matches!(e, Event::Up(_))
}

fn pose_close(a: &Pose2, b: &Pose2, tol_m: f64, tol_rad: f64) -> bool {
    let d = a.between(b);
    d.x_m.hypot(d.y_m) <= tol_m && d.theta_rad.abs() <= tol_rad
}

async fn drive_square(rig: &mut Rig, side_m: f64) {
    let v = 0.4;
    let w = 1.0;
    for _ in 0..4 {
        rig.run_for(
            Duration::from_secs_f64(side_m / v),
            Some(VelocityCommand {
                v_mps: v,
                omega_radps: 0.0,
            }),
        )
        .await;
        rig.run_for(
            Duration::from_secs_f64(PI / 2.0 / w),
            Some(VelocityCommand {
                v_mps: 0.0,
                omega_radps: w,
            }),
        )
        .await;
    }
    rig.run_for(Duration::from_secs(1), Some(VelocityCommand::STOP))
        .await;
}

#[tokio::test(start_paused = true)]
async fn driver_initialises_releases_brake_and_odometry_follows_a_square() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    assert!(!rig.mock.state().brake_engaged, "init releases the brake");
    assert!(rig.mock.state().sonar_on);
    assert_eq!(rig.mock.state().odometry_period_us, 100_000);
    drive_square(&mut rig, 1.0).await;
    let truth = rig.mock.true_pose();
    let odo = rig.last_odometry().pose;
    // The square really was driven: about 4 m of path and a full turn.
    let poses: Vec<Pose2> = rig
        .seen
        .iter()
        .filter_map(|e| match e {
            Event::Data(Sample::Odometry(o)) => Some(o.pose),
            _ => None,
        })
        .collect();
    let path_len: f64 = poses
        .windows(2)
        .map(|w| (w[1].x_m - w[0].x_m).hypot(w[1].y_m - w[0].y_m))
        .sum();
    assert!((3.6..4.2).contains(&path_len), "path length {path_len}");
    assert!(
        truth.x_m.hypot(truth.y_m) < 0.3,
        "a square ends near its start: {truth:?}"
    );
    assert!(
        pose_close(&odo, &truth, 0.03, 2f64.to_radians()),
        "odometry {odo:?} vs truth {truth:?}"
    );
    assert!(rig.faults().is_empty(), "no faults: {:?}", rig.faults());
    let (summary, _) = rig.stop().await;
    assert!(summary.session.stats().odometry_published > 100);
    assert_eq!(summary.session.decoder_stats().frames_dropped(), 0);
}

/// The default room with a solid wall across x = 1.5 m for contacts.
struct WallAhead(WallWorld);

impl RangeWorld for WallAhead {
    fn sonar_range_m(&self, sensor: &Pose2, half_angle_rad: f64, max_range_m: f64) -> Option<f64> {
        self.0.sonar_range_m(sensor, half_angle_rad, max_range_m)
    }

    fn laser_range_m(&self, origin: (f64, f64), angle_rad: f64, max_range_m: f64) -> Option<f64> {
        self.0.laser_range_m(origin, angle_rad, max_range_m)
    }

    fn can_move(&self, from: (f64, f64), to: (f64, f64), radius_m: f64) -> bool {
        to.0 + radius_m < 1.5 || to.0 <= from.0
    }
}

#[tokio::test(start_paused = true)]
async fn with_contacts_on_the_base_stops_against_a_wall_and_its_odometry_too() {
    let mock = MockBaseConfig {
        contact_radius_m: Some(0.2),
        ..MockBaseConfig::default()
    };
    let world = Arc::new(WallAhead(WallWorld::default_room()));
    let mut rig = start_in(mock, DriverConfig::default(), world);
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    // 0.3 m/s for 8 s would be 2.4 m: the wall stops it at 1.3 m.
    let ahead = VelocityCommand {
        v_mps: 0.3,
        omega_radps: 0.0,
    };
    rig.run_for(Duration::from_secs(8), Some(ahead)).await;
    let truth = rig.mock.true_pose();
    assert!(
        truth.x_m < 1.3 + 1e-9 && truth.x_m > 1.25,
        "stopped at the wall: {truth:?}"
    );
    let odo = rig.last_odometry().pose;
    assert!(odo.x_m < 1.35, "the wheels stood too: {odo:?}");
    // Turning on the spot and backing away still work.
    let back = VelocityCommand {
        v_mps: -0.3,
        omega_radps: 0.0,
    };
    rig.run_for(Duration::from_secs(2), Some(back)).await;
    assert!(rig.mock.true_pose().x_m < 0.9, "{:?}", rig.mock.true_pose());
    let _ = rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn odometry_survives_32_bit_counter_wraparound() {
    let mock = MockBaseConfig {
        start_counts: (i32::MAX - 20_000, i32::MIN + 500),
        ..MockBaseConfig::default()
    };
    let mut rig = start(mock, DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.run_for(
        Duration::from_secs(3),
        Some(VelocityCommand {
            v_mps: 0.4,
            omega_radps: -0.3,
        }),
    )
    .await;
    rig.run_for(Duration::from_secs(1), Some(VelocityCommand::STOP))
        .await;
    let truth = rig.mock.true_pose();
    assert!(truth.x_m > 0.8, "the robot moved: {truth:?}");
    let odo = rig.last_odometry().pose;
    assert!(
        pose_close(&odo, &truth, 0.03, 2f64.to_radians()),
        "{odo:?} vs {truth:?}"
    );
    assert!(
        rig.faults().is_empty(),
        "wraparound is not a jump: {:?}",
        rig.faults()
    );
}

#[tokio::test(start_paused = true)]
async fn sonar_sweeps_carry_ranges_from_the_world_and_bumpers_arrive() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.run_for(Duration::from_secs(1), None).await;
    let sweep = rig
        .seen
        .iter()
        .rev()
        .find_map(|e| match e {
            Event::Data(Sample::Sonar(s)) if s.readings.len() == 16 => Some(s.clone()),
            _ => None,
        })
        .expect("a full sweep");
    // Sonar 11 faces forward from (0.2, 0): the east wall is 5 m from the
    // centre, so it reads 4.8 m (no echo beyond the 5 m window).
    let fwd = sweep
        .readings
        .iter()
        .find(|r| r.index == 11)
        .expect("front sonar");
    assert_eq!(fwd.status, SonarStatus::Echo);
    assert!((fwd.range_m - 4.8).abs() < 0.02, "{}", fwd.range_m);
    // Sonar 7 faces left from (0, 0.2): the north wall at 4 m reads 3.8 m.
    let left = sweep
        .readings
        .iter()
        .find(|r| r.index == 7)
        .expect("left sonar");
    assert!((left.range_m - 3.8).abs() < 0.02, "{}", left.range_m);

    let battery = rig.seen.iter().find_map(|e| match e {
        Event::Data(Sample::Battery(b)) => Some(*b),
        _ => None,
    });
    let battery = battery.expect("battery status after init");
    assert!(
        (battery.volts - 12.5).abs() < 0.01 && !battery.brake_engaged,
        "{battery:?}"
    );

    rig.mock.set_bumpers(0x0102);
    rig.wait_for(
        "bumpers",
        Duration::from_secs(1),
        |e| matches!(e, Event::Data(Sample::Bumpers(b)) if b.pressed == 0x0102),
    )
    .await;
}

#[tokio::test(start_paused = true)]
async fn corrupt_frames_and_garbage_are_counted_and_skipped() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.mock.corrupt_next(5);
    rig.mock
        .inject_garbage(&[0x00, 0x1B, 0x55, 0x1B, 0x03, 0xFF, 0x1B]);
    rig.run_for(
        Duration::from_secs(2),
        Some(VelocityCommand {
            v_mps: 0.3,
            omega_radps: 0.0,
        }),
    )
    .await;
    rig.run_for(Duration::from_secs(1), Some(VelocityCommand::STOP))
        .await;
    let odo = rig.last_odometry().pose;
    let truth = rig.mock.true_pose();
    assert!(pose_close(&odo, &truth, 0.03, 0.03), "{odo:?} vs {truth:?}");
    let (summary, _) = rig.stop().await;
    assert!(
        summary.session.decoder_stats().checksum_errors >= 5,
        "{:?}",
        summary.session.decoder_stats()
    );
    assert!(summary.session.decoder_stats().frames_dropped() >= 5);
}

#[tokio::test(start_paused = true)]
async fn silent_base_is_reported_then_recovers() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.mock.set_silent(true);
    rig.wait_for("silence", Duration::from_secs(3), |e| {
        matches!(e, Event::Down(Fault::Silent { .. }))
    })
    .await;
    rig.mock.set_silent(false);
    rig.wait_for("recovery", Duration::from_secs(3), is_up)
        .await;
    let silences = rig
        .faults()
        .iter()
        .filter(|f| matches!(f, Fault::Silent { .. }))
        .count();
    assert_eq!(silences, 1);
}

#[tokio::test(start_paused = true)]
async fn stale_commands_make_the_base_stop() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.run_for(
        Duration::from_secs(1),
        Some(VelocityCommand {
            v_mps: 0.4,
            omega_radps: 0.0,
        }),
    )
    .await;
    assert!(rig.mock.state().true_velocity.v_mps > 0.3);
    // The control loop goes quiet: within the 0.5 s command timeout plus the
    // deceleration ramp, the driver has told the base to stop.
    rig.run_for(Duration::from_millis(1500), None).await;
    assert_eq!(rig.mock.state().true_velocity.v_mps, 0.0);
    assert_eq!(
        rig.mock.state().watchdog_stops,
        0,
        "the driver stopped it, not the base's watchdog"
    );
}

#[tokio::test(start_paused = true)]
async fn unplugged_port_is_reported_reopened_and_reinitialised() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.mock.unplug();
    rig.wait_for("disconnect", Duration::from_secs(2), |e| {
        matches!(e, Event::Down(Fault::Disconnected { .. }))
    })
    .await;
    // Nothing to open for a while: the driver keeps retrying with backoff.
    rig.run_for(Duration::from_secs(2), None).await;
    assert!(
        rig.counters
            .open_failures
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 2
    );
    let slot = rig.slot.clone();
    let mock2 = plug_in(&slot, MockBaseConfig::default());
    rig.mock = mock2;
    rig.wait_for("ready again", Duration::from_secs(10), is_up)
        .await;
    assert!(
        !rig.mock.state().brake_engaged,
        "init ran again on the new link"
    );
    let (summary, _) = rig.stop().await;
    assert_eq!(summary.reconnects, 1);
}

#[tokio::test(start_paused = true)]
async fn shutdown_stops_brakes_and_turns_sensors_and_reports_off() {
    let mut rig = start(MockBaseConfig::default(), DriverConfig::default());
    rig.wait_for("ready", Duration::from_secs(2), is_up).await;
    rig.run_for(
        Duration::from_millis(500),
        Some(VelocityCommand {
            v_mps: 0.3,
            omega_radps: 0.2,
        }),
    )
    .await;
    let (_, mock) = rig.stop().await;
    let st = mock.state();
    assert!(st.brake_engaged);
    assert!(!st.sonar_on);
    assert_eq!(st.odometry_period_us, 0);
    assert_eq!(st.dio_period_us, 0);
    let n = st.commands.len();
    assert!(n >= 8, "{:?}", st.commands);
    assert!(
        matches!(
            st.commands[n - 8],
            Command::MotAxisSetDir {
                axis: Axis::Translation,
                raw_velocity: 0,
                ..
            }
        ),
        "{:?}",
        &st.commands[n - 8..]
    );
    assert_eq!(st.commands[n - 1], Command::MotSetDefaults);
}

#[tokio::test(start_paused = true)]
async fn mock_watchdog_stops_the_wheels_when_commands_cease() {
    use tokio::io::AsyncWriteExt;
    let (mut host, device, _h) = MemLink::pair(115_200);
    let mock = MockBase::new(
        MockBaseConfig::default(),
        Arc::new(WallWorld::default_room()),
    );
    let handle = mock.handle();
    tokio::spawn(mock.run(device));
    host.write_all(&Command::MotBrakeRelease.encode())
        .await
        .expect("write");
    let [t, r] = fusemap_hal::rflex::Conversions::default().velocity_pair(0.3, 0.0, 1.0, 1.0);
    host.write_all(&t.encode()).await.expect("write");
    host.write_all(&r.encode()).await.expect("write");
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert!(handle.state().true_velocity.v_mps > 0.29);
    tokio::time::sleep(Duration::from_millis(1000)).await;
    assert_eq!(handle.state().true_velocity.v_mps, 0.0);
    assert_eq!(handle.state().watchdog_stops, 1);
}

/// Over a real pseudo-terminal, in real time (a short run).
#[tokio::test(flavor = "current_thread")]
async fn driver_over_a_pty_initialises_and_tracks_a_short_drive() {
    let (master, slave) = tokio_serial::SerialStream::pair().expect("pty pair");
    let slave_path = {
        use tokio_serial::SerialPort;
        slave.name().expect("slave has a path")
    };
    let dir = std::env::temp_dir().join(format!("fusemap-pty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let link = dir.join("rflex");
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(&slave_path, &link).expect("symlink");

    let mock = MockBase::new(
        MockBaseConfig::default(),
        Arc::new(WallWorld::default_room()),
    );
    let handle = mock.handle();
    let mock_task = tokio::spawn(mock.run(master));

    let (ev_tx, events) = bounded(4096);
    let (cmd, cmd_rx) = latest();
    let (shutdown, sd_rx) = watch::channel(false);
    let io = DriverIo {
        events: ev_tx,
        commands: Some(cmd_rx),
        shutdown: sd_rx,
        clock: Arc::new(MonotonicClock::new()),
        counters: Arc::new(DriverCounters::default()),
    };
    let path = link.to_string_lossy().to_string();
    let open = move || {
        let p = path.clone();
        async move { open_serial(&p, fusemap_hal::rflex::BAUD) }
    };
    let drv = tokio::spawn(driver::run(open, DriverConfig::default(), io));

    let mut seen = vec![];
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while !seen.iter().any(is_up) {
        assert!(
            tokio::time::Instant::now() < deadline,
            "ready over the pty in time"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
        seen.extend(events.try_iter());
    }
    for _ in 0..30 {
        cmd.send(VelocityCommand {
            v_mps: 0.5,
            omega_radps: 0.4,
        });
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for _ in 0..20 {
        cmd.send(VelocityCommand::STOP);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    seen.extend(events.try_iter());
    let odo = seen
        .iter()
        .rev()
        .find_map(|e| match e {
            Event::Data(Sample::Odometry(o)) => Some(o.pose),
            _ => None,
        })
        .expect("odometry over the pty");
    let truth = handle.true_pose();
    assert!(truth.x_m > 0.3, "moved: {truth:?}");
    assert!(pose_close(&odo, &truth, 0.03, 0.03), "{odo:?} vs {truth:?}");
    shutdown.send(true).expect("driver alive");
    tokio::time::timeout(Duration::from_secs(5), drv)
        .await
        .expect("stops in time")
        .expect("no panic")
        .expect("clean");
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(
        handle.state().brake_engaged,
        "shutdown reached the mock over the pty"
    );
    handle.unplug();
    let _ = tokio::time::timeout(Duration::from_secs(1), mock_task).await;
    drop(slave);
    let _ = std::fs::remove_dir_all(&dir);
}
