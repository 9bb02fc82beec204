//! The LMS 2xx driver against the mock LMS 291: in memory with paused time
//! (deterministic, fast), the start-up sequences of other drivers replayed
//! as raw bytes against the mock, and once over a real pseudo-terminal.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::bounded;
use fusemap_hal::clock::{Clock, MonotonicClock, TokioClock};
use fusemap_hal::driver::{self, DriverCounters};
use fusemap_hal::lms2xx::frame::{Frame, FrameDecoder};
use fusemap_hal::lms2xx::message::{
    AngularResolution, BaudRate, FieldOfView, LmsConfig, MeasuredValues, MeasuringMode, Reduction,
    ReplyBody, ScanContext, ScanVariant, StreamMode, Unit,
};
use fusemap_hal::lms2xx::mock::mode;
use fusemap_hal::lms2xx::{
    DriverConfig, DriverIo, Event, Fault, MockLms, MockLmsConfig, MockLmsHandle, Reply,
    SessionConfig,
};
use fusemap_hal::sample::{BeamStatus, LaserScan, Pose2, Stamp};
use fusemap_hal::transport::{LineControl, MemLink};
use fusemap_hal::world::{FixedPose, RangeWorld, WallWorld};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;

mod common;

use common::{DriverRig, Slot};

type DriverSummary = driver::DriverSummary<fusemap_hal::lms2xx::Session>;

/// Where the robot stands in the default room (off-centre, turned), so
/// ranges differ beam to beam.
fn robot_pose() -> Pose2 {
    Pose2::new(-1.0, 0.5, 0.3)
}

fn mount() -> Pose2 {
    Pose2::new(0.1, 0.0, 0.0)
}

fn new_mock(cfg: MockLmsConfig) -> MockLms {
    MockLms::new(
        MockLmsConfig {
            mount: mount(),
            ..cfg
        },
        Arc::new(WallWorld::default_room()),
        Arc::new(FixedPose(robot_pose())),
    )
}

fn plug_in(slot: &Slot, mock: &MockLms) {
    let (host, device, _h) = MemLink::pair(9600);
    let m = mock.clone();
    tokio::spawn(async move {
        if let Err(e) = m.run(device).await {
            eprintln!("mock ended: {e}");
        }
    });
    *slot.lock().expect("slot") = Some(host);
}

/// The driver and the mock scanner it talks to.
struct Rig {
    driver: DriverRig<fusemap_hal::lms2xx::Session>,
    mock: MockLms,
    handle: MockLmsHandle,
}

impl std::ops::Deref for Rig {
    type Target = DriverRig<fusemap_hal::lms2xx::Session>;
    fn deref(&self) -> &Self::Target {
        &self.driver
    }
}

impl std::ops::DerefMut for Rig {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.driver
    }
}

fn session_cfg(baud: BaudRate) -> SessionConfig {
    SessionConfig {
        baud,
        probe_500k: true,
        mount: mount(),
        ..SessionConfig::default()
    }
}

fn start(mock_cfg: MockLmsConfig, cfg: DriverConfig) -> Rig {
    let slot: Slot = Arc::new(Mutex::new(None));
    let mock = new_mock(mock_cfg);
    let handle = mock.handle();
    plug_in(&slot, &mock);
    let driver = DriverRig::start(slot, cfg, None, |run| tokio::spawn(run.run()));
    Rig {
        driver,
        mock,
        handle,
    }
}

/// A driver asking for `session` (the driver's other settings its
/// defaults) against a default mock.
fn start_session(session: SessionConfig) -> Rig {
    let cfg = DriverConfig {
        session,
        ..DriverConfig::default()
    };
    start(MockLmsConfig::default(), cfg)
}

/// [`start_session`] at `baud` with the tests' session settings, once the
/// driver has said it is up (within 20 s).
async fn streaming_at(baud: BaudRate) -> Rig {
    let mut rig = start_session(session_cfg(baud));
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    rig
}

impl Rig {
    async fn run_for(&mut self, d: Duration) {
        let deadline = tokio::time::Instant::now() + d;
        while tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
            self.take_events();
        }
    }

    fn scans(&self) -> Vec<&LaserScan> {
        self.seen
            .iter()
            .filter_map(|e| match e {
                Event::Data(s) => Some(s),
                _ => None,
            })
            .collect()
    }

    /// How the first `Up` described the stream.
    fn ready(&self) -> Option<&str> {
        self.seen.iter().find_map(|e| match e {
            Event::Up(how) => Some(how.as_str()),
            _ => None,
        })
    }

    async fn stop(self) -> (DriverSummary, MockLmsHandle) {
        // Then let the mock act on what was sent last.
        let s = (self.driver)
            .stop(Duration::from_secs(10), Duration::from_millis(100))
            .await;
        (s, self.handle)
    }
}

fn is_ready(e: &Event) -> bool {
    matches!(e, Event::Up(_))
}

/// Every valid beam within `tol_m` of the noise-free ray cast from the
/// scanner's true pose; beams beyond range reported as no return.
fn assert_matches_world(scan: &LaserScan, tol_m: f64) {
    let world = WallWorld::default_room();
    let pose = robot_pose().compose(&scan.mount);
    let mut valid = 0;
    for i in 0..scan.len() {
        let a = pose.theta_rad + scan.beam_angle_rad(i);
        let truth = world.laser_range_m((pose.x_m, pose.y_m), a, f64::from(scan.max_range_m));
        match (truth, scan.status[i]) {
            (Some(t), BeamStatus::Valid) => {
                valid += 1;
                let r = f64::from(scan.ranges_m[i]);
                assert!(
                    (r - t).abs() <= tol_m,
                    "beam {i} at {a:.3} rad: {r} m, world says {t} m"
                );
            }
            (None, BeamStatus::NoReturn) => {}
            (t, s) => {
                // A wall right at the range limit may go either way.
                let near_limit =
                    t.is_some_and(|t| (t - f64::from(scan.max_range_m)).abs() < 3.0 * tol_m);
                assert!(near_limit, "beam {i}: world {t:?}, scan {s:?}");
            }
        }
    }
    assert!(valid > scan.len() / 2, "{valid} valid of {}", scan.len());
}

async fn probe_and_stream(start_baud: BaudRate, streaming: bool, target: BaudRate) {
    let mock = MockLmsConfig {
        start_baud,
        start_streaming: streaming,
        ..MockLmsConfig::default()
    };
    let cfg = DriverConfig {
        session: session_cfg(target),
        ..DriverConfig::default()
    };
    let mut rig = start(mock, cfg);
    rig.wait_for("ready", Duration::from_secs(40), is_ready)
        .await;
    let up = format!("{} baud, 180°/0.5°", target.bps());
    assert_eq!(rig.ready(), Some(up.as_str()));
    assert_eq!(rig.handle.baud(), target);
    rig.run_for(Duration::from_secs(2)).await;
    let scans = rig.scans();
    let (sent, raw_mode) = {
        let st = rig.handle.state();
        (st.scans_sent, st.raw_mode)
    };
    assert!(
        scans.len() >= 5,
        "{} scans; mock sent {sent} in mode {raw_mode:#x}",
        scans.len()
    );
    let last = scans.last().expect("a scan");
    assert_eq!(last.len(), 361);
    assert_matches_world(last, 0.03);
    let (_, handle) = rig.stop().await;
    assert_eq!(handle.raw_mode(), mode::ON_REQUEST, "shutdown stops output");
    assert_eq!(handle.baud(), BaudRate::B9600, "shutdown restores 9600");
}

#[tokio::test(start_paused = true)]
async fn driver_finds_a_unit_at_9600_and_switches_to_38400() {
    probe_and_stream(BaudRate::B9600, false, BaudRate::B38400).await;
}

#[tokio::test(start_paused = true)]
async fn driver_finds_a_unit_at_19200_and_switches_to_38400() {
    probe_and_stream(BaudRate::B19200, false, BaudRate::B38400).await;
}

#[tokio::test(start_paused = true)]
async fn driver_finds_a_unit_at_38400_and_keeps_it() {
    probe_and_stream(BaudRate::B38400, false, BaudRate::B38400).await;
}

#[tokio::test(start_paused = true)]
async fn driver_finds_a_unit_at_500k_and_switches_to_38400() {
    probe_and_stream(BaudRate::B500000, false, BaudRate::B38400).await;
}

#[tokio::test(start_paused = true)]
async fn driver_stops_a_unit_left_streaming_at_38400() {
    probe_and_stream(BaudRate::B38400, true, BaudRate::B38400).await;
}

#[tokio::test(start_paused = true)]
async fn driver_switches_a_unit_left_streaming_at_38400_to_500k() {
    probe_and_stream(BaudRate::B38400, true, BaudRate::B500000).await;
}

#[tokio::test(start_paused = true)]
async fn driver_switches_from_9600_to_500k() {
    probe_and_stream(BaudRate::B9600, false, BaudRate::B500000).await;
}

#[tokio::test(start_paused = true)]
async fn scan_rate_is_limited_by_the_line_at_38400_and_by_the_mirror_at_500k() {
    for (baud, lo, hi) in [
        (BaudRate::B38400, 4.0, 5.3),
        (BaudRate::B500000, 34.0, 38.0),
    ] {
        let mut rig = streaming_at(baud).await;
        rig.run_for(Duration::from_secs(1)).await;
        let before = rig.scans().len();
        rig.run_for(Duration::from_secs(4)).await;
        let rate = (rig.scans().len() - before) as f64 / 4.0;
        assert!((lo..=hi).contains(&rate), "{baud}: {rate} scans/s");
        // Stamps: the scan's telegram began its line time before arrival,
        // so consecutive stamps are spaced by the delivery period.
        let s = rig.scans();
        let dt = s[s.len() - 1].stamp.secs_since(s[s.len() - 2].stamp);
        assert!((1.0 / hi - 0.01..=1.0 / lo + 0.01).contains(&dt), "{dt}");
        rig.stop().await;
    }
}

#[tokio::test(start_paused = true)]
async fn scan_stamp_is_arrival_minus_line_time() {
    let clock = TokioClock::new();
    let rig = streaming_at(BaudRate::B38400).await;
    // Take one scan as it arrives.
    let scan = loop {
        tokio::time::sleep(Duration::from_millis(1)).await;
        if let Some(Event::Data(s)) = rig.events.try_iter().last() {
            break s;
        }
    };
    let arrival = clock.now();
    let line = 732.0 * 10.0 / 38400.0;
    let age = arrival.secs_since(scan.stamp);
    assert!((age - line).abs() < 0.006, "stamp {age} s before arrival");
    rig.stop().await;
}

#[tokio::test(start_paused = true)]
async fn variant_180_by_1_deg_in_cm_gives_181_beams_on_the_walls() {
    let variant =
        ScanVariant::new(FieldOfView::Deg180, AngularResolution::Deg1).expect("valid variant");
    let mut rig = start_session(SessionConfig {
        variant,
        unit: Unit::Cm,
        ..session_cfg(BaudRate::B38400)
    });
    rig.wait_for("ready", Duration::from_secs(40), is_ready)
        .await;
    assert_eq!(rig.ready(), Some("38400 baud, 180°/1°"));
    rig.run_for(Duration::from_secs(1)).await;
    let scan = *rig.scans().last().expect("scans");
    assert_eq!(scan.len(), 181);
    assert!((scan.angle_increment_rad - 1f64.to_radians()).abs() < 1e-9);
    assert!(
        (scan.max_range_m - 81.82).abs() < 0.01,
        "{}",
        scan.max_range_m
    );
    // cm quantisation adds up to 5 mm to the noise.
    assert_matches_world(scan, 0.035);
    let st = rig.handle.state();
    assert_eq!(
        st.config.unit(),
        Some(Unit::Cm),
        "the driver wrote the unit"
    );
    assert_eq!(st.variant, variant);
}

#[tokio::test(start_paused = true)]
async fn variant_180_by_half_deg_in_mm_leaves_the_eeprom_alone() {
    let mut rig = streaming_at(BaudRate::B38400).await;
    rig.run_for(Duration::from_secs(1)).await;
    let scan = *rig.scans().last().expect("scans");
    assert_eq!(scan.len(), 361);
    assert!((scan.max_range_m - 8.182).abs() < 1e-3);
    assert_matches_world(scan, 0.03);
    let writes = rig
        .handle
        .requests()
        .iter()
        .filter(|r| matches!(r, fusemap_hal::lms2xx::Request::WriteConfig(_)))
        .count();
    assert_eq!(writes, 0, "the configuration already matched");
}

#[tokio::test(start_paused = true)]
async fn stalled_stream_is_reported_then_recovers_after_reprobing() {
    let mut rig = streaming_at(BaudRate::B38400).await;
    rig.handle.set_silent(true);
    rig.wait_for("stall", Duration::from_secs(3), |e| {
        matches!(e, Event::Down(Fault::Stalled { .. }))
    })
    .await;
    rig.run_for(Duration::from_secs(2)).await;
    rig.handle.set_silent(false);
    rig.wait_for("recovered", Duration::from_secs(40), is_ready)
        .await;
    let n = rig.scans().len();
    rig.run_for(Duration::from_secs(1)).await;
    assert!(rig.scans().len() > n + 2, "scans flow again");
    let (summary, _) = rig.stop().await;
    assert!(summary.session.stats().stalls >= 1);
    assert!(summary.session.stats().probe_cycles >= 2);
}

#[tokio::test(start_paused = true)]
async fn naks_are_resent_and_too_many_reprobe() {
    // Two NAKs: the session resends after each and carries on.
    let mut rig = start_session(session_cfg(BaudRate::B38400));
    rig.handle.nak_next(2);
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    assert!(rig.faults().is_empty(), "{:?}", rig.faults());
    assert_eq!(rig.handle.state().naks_sent, 2);
    let (summary, _) = rig.stop().await;
    assert_eq!(summary.session.stats().naks, 2);

    // Three in a row: reported with the command, then start-up again.
    let mut rig = start_session(session_cfg(BaudRate::B38400));
    rig.handle.nak_next(3);
    rig.wait_for("ready", Duration::from_secs(30), is_ready)
        .await;
    assert!(
        rig.faults()
            .iter()
            .any(|f| matches!(f, Fault::Nak { naks: 3, .. })),
        "{:?}",
        rig.faults()
    );
    let (summary, _) = rig.stop().await;
    assert!(
        summary.session.stats().naks >= 3,
        "{:?}",
        summary.session.stats()
    );
}

#[tokio::test(start_paused = true)]
async fn corrupt_telegrams_and_garbage_are_skipped_while_streaming() {
    let mut rig = streaming_at(BaudRate::B500000).await;
    rig.run_for(Duration::from_millis(500)).await;
    let before = rig.scans().len();
    // Spread out: five lost in a row would be a stall at 37.5 scans/s.
    rig.handle.corrupt_next(3);
    rig.run_for(Duration::from_millis(300)).await;
    rig.handle.drop_next(2);
    rig.handle
        .inject_garbage(&[0x02, 0x80, 0xFF, 0x02, 0x06, 0x15, 0x02, 0x80, 0x10, 0x00]);
    rig.run_for(Duration::from_millis(700)).await;
    let got = rig.scans().len() - before;
    // 37.5 scans/s for 1 s, minus 5 lost.
    assert!((28..=36).contains(&got), "{got} scans");
    assert!(rig.faults().is_empty(), "{:?}", rig.faults());
    let (summary, _) = rig.stop().await;
    assert!(
        summary.session.decoder_stats().crc_errors >= 3,
        "{:?}",
        summary.session.decoder_stats()
    );
}

#[tokio::test(start_paused = true)]
async fn error_status_byte_is_reported_once() {
    use fusemap_hal::lms2xx::DeviceStatus;
    let mut rig = streaming_at(BaudRate::B500000).await;
    rig.handle.set_status_byte(DeviceStatus(0x93));
    rig.run_for(Duration::from_secs(1)).await;
    let status_faults: Vec<_> = rig
        .faults()
        .into_iter()
        .filter(|f| matches!(f, Fault::Status(_)))
        .collect();
    assert_eq!(status_faults.len(), 1, "{status_faults:?}");
    assert!(
        status_faults[0].to_string().contains("polluted"),
        "{}",
        status_faults[0]
    );
}

#[tokio::test(start_paused = true)]
async fn a_unit_that_refuses_the_type_request_still_streams() {
    let mut rig = start_session(session_cfg(BaudRate::B38400));
    rig.handle.refuse(0x3A, u32::MAX);
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    rig.run_for(Duration::from_secs(1)).await;
    assert!(rig.scans().len() >= 4, "{} scans", rig.scans().len());
    assert!(
        matches!(rig.faults()[..], [Fault::Refused { command: 0x3A }]),
        "{:?}",
        rig.faults()
    );
}

#[tokio::test(start_paused = true)]
async fn a_failed_start_up_is_retried_with_backoff_until_it_succeeds() {
    // 180°/1° needs a `3B`; the unit refuses the first two.
    let variant =
        ScanVariant::new(FieldOfView::Deg180, AngularResolution::Deg1).expect("valid variant");
    let mut rig = start_session(SessionConfig {
        variant,
        ..session_cfg(BaudRate::B38400)
    });
    rig.handle.refuse(0x3B, 2);
    let refused = |e: &Event| matches!(e, Event::Down(Fault::Refused { command: 0x3B }));
    rig.wait_for("first refusal", Duration::from_secs(20), refused)
        .await;
    let t1 = tokio::time::Instant::now();
    rig.wait_for("second refusal", Duration::from_secs(20), refused)
        .await;
    let t2 = tokio::time::Instant::now();
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    let t3 = tokio::time::Instant::now();
    // The waits double: 250 ms, then 500 ms, on top of the start-up itself.
    assert!(t2 - t1 >= Duration::from_millis(250), "{:?}", t2 - t1);
    assert!(t3 - t2 >= Duration::from_millis(500), "{:?}", t3 - t2);
    assert!(t3 - t2 > t2 - t1, "{:?} then {:?}", t2 - t1, t3 - t2);
    rig.run_for(Duration::from_secs(1)).await;
    assert_eq!(rig.scans().last().map(|s| s.len()), Some(181));
    assert_eq!(
        rig.counters
            .restarts
            .load(std::sync::atomic::Ordering::Relaxed),
        2
    );
}

#[tokio::test(start_paused = true)]
async fn unplugged_port_is_reported_reopened_and_reprobed() {
    let mut rig = streaming_at(BaudRate::B38400).await;
    rig.handle.unplug();
    rig.wait_for("disconnect", Duration::from_secs(2), |e| {
        matches!(e, Event::Down(Fault::Disconnected { .. }))
    })
    .await;
    // The port stays away for a while: reopen attempts fail and back off.
    rig.run_for(Duration::from_secs(2)).await;
    assert!(
        rig.counters
            .open_failures
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 2
    );
    // The unit stayed powered, still streaming at 38400; a new host end
    // starts at 9600 and must find it again.
    assert!(rig.handle.is_streaming());
    plug_in(&rig.slot, &rig.mock);
    rig.wait_for("recovered", Duration::from_secs(40), is_ready)
        .await;
    let (summary, _) = rig.stop().await;
    assert_eq!(summary.reconnects, 1);
    assert!(summary.stopped_cleanly);
}

#[tokio::test(start_paused = true)]
async fn shutdown_while_failed_still_stops_the_unit_and_restores_9600() {
    // The unit refuses the variant for good: the session fails at 38400 and
    // the driver waits to try again when the daemon stops.
    let variant =
        ScanVariant::new(FieldOfView::Deg180, AngularResolution::Deg1).expect("valid variant");
    let mut rig = start_session(SessionConfig {
        variant,
        ..session_cfg(BaudRate::B38400)
    });
    rig.handle.refuse(0x3B, u32::MAX);
    rig.wait_for("refusal", Duration::from_secs(20), |e| {
        matches!(e, Event::Down(Fault::Refused { command: 0x3B }))
    })
    .await;
    assert_eq!(rig.handle.baud(), BaudRate::B38400);
    let (summary, handle) = rig.stop().await;
    assert!(summary.stopped_cleanly);
    assert_eq!(handle.raw_mode(), mode::ON_REQUEST);
    assert_eq!(handle.baud(), BaudRate::B9600, "shutdown restores 9600");
}

#[tokio::test(start_paused = true)]
async fn shutdown_without_restore_keeps_the_rate_but_stops_output() {
    let mut rig = start_session(SessionConfig {
        restore_9600_on_shutdown: false,
        ..session_cfg(BaudRate::B38400)
    });
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    let (summary, handle) = rig.stop().await;
    assert!(summary.stopped_cleanly);
    assert_eq!(handle.raw_mode(), mode::ON_REQUEST);
    assert_eq!(handle.baud(), BaudRate::B38400);
}

// ---------------------------------------------------------------------------
// Other drivers' start-up sequences (reference §6.1), replayed as raw bytes.

/// The SICK CRC as the reference's §2.2 describes it, written out again
/// here so these telegrams do not depend on the code under test.
fn sick_crc(bytes: &[u8]) -> [u8; 2] {
    let mut r: u16 = 0;
    let mut prev: u8 = 0;
    for &b in bytes {
        r = if r & 0x8000 != 0 {
            (r << 1) ^ 0x8005
        } else {
            r << 1
        };
        r ^= (u16::from(prev) << 8) | u16::from(b);
        prev = b;
    }
    r.to_le_bytes()
}

/// `02 00 LEN payload CRC`, for telegrams the reference does not list.
fn host_telegram(payload: &[u8]) -> Vec<u8> {
    let len = payload.len() as u16;
    let mut t = vec![0x02, 0x00, len as u8, (len >> 8) as u8];
    t.extend_from_slice(payload);
    let crc = sick_crc(&t);
    t.extend_from_slice(&crc);
    t
}

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("hex"))
        .collect()
}

// Telegrams from the reference's §2.4 table, byte for byte.
const STOP_OUTPUT: &str = "02 00 02 00 20 25 35 08";
const START_OUTPUT: &str = "02 00 02 00 20 24 34 08";
const TO_9600: &str = "02 00 02 00 20 42 52 08";
const TO_38400: &str = "02 00 02 00 20 40 50 08";
const TO_500K: &str = "02 00 02 00 20 48 58 08";
const STATUS: &str = "02 00 01 00 31 15 12";
const ERRORS: &str = "02 00 01 00 32 16 12";
const TYPE: &str = "02 00 01 00 3A 1E 12";
const CONFIG: &str = "02 00 01 00 74 50 12";
const INSTALL: &str = "02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 BE C5";
const VARIANT_180_1: &str = "02 00 05 00 3B B4 00 64 00 97 49";
const VARIANT_180_05: &str = "02 00 05 00 3B B4 00 32 00 3B 1F";
const VARIANT_100_025: &str = "02 00 05 00 3B 64 00 19 00 E7 72";
const OPERATING_DATA: &str = "02 00 03 00 35 00 00 64 32";

/// A scripted host on the other end of an in-memory link.
struct Host {
    link: MemLink,
    decoder: FrameDecoder,
    acks: u32,
    scans: u32,
}

impl Host {
    fn baud(&mut self, b: u32) {
        self.link.set_baud(b).expect("baud");
        self.link.discard_input().expect("flush");
        self.decoder.reset();
    }

    /// Sends `bytes` and waits up to `timeout` for a telegram whose code is
    /// in `codes`, skipping scans and anything else (as TK, GB and PL do).
    async fn ask(&mut self, bytes: &[u8], codes: &[u8], timeout: Duration) -> Option<Reply> {
        self.link.write_all(bytes).await.expect("write");
        let deadline = tokio::time::Instant::now() + timeout;
        let mut buf = [0u8; 1024];
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let n = match tokio::time::timeout(left, self.link.read(&mut buf)).await {
                Err(_) => return None,
                Ok(r) => r.expect("read"),
            };
            let mut found = None;
            self.decoder.feed(&buf[..n], |ev| match ev {
                Frame::Ack => self.acks += 1,
                Frame::Nak => {}
                Frame::Telegram(t) => {
                    if let Ok(r) = Reply::decode(&t) {
                        if matches!(r.body, ReplyBody::MeasuredValues(_)) {
                            self.scans += 1;
                        }
                        if found.is_none() && codes.contains(&r.code()) {
                            found = Some(r);
                        }
                    }
                }
            });
            if found.is_some() {
                return found;
            }
        }
    }

    /// Waits for `n` scans of `beams` values.
    async fn scans(&mut self, n: u32, beams: usize, timeout: Duration) -> bool {
        let deadline = tokio::time::Instant::now() + timeout;
        let mut got = 0;
        let mut buf = [0u8; 1024];
        while got < n {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let Ok(r) = tokio::time::timeout(left, self.link.read(&mut buf)).await else {
                return false;
            };
            let k = r.expect("read");
            self.decoder.feed(&buf[..k], |ev| {
                if let Frame::Telegram(t) = ev {
                    if let Ok(Reply {
                        body: ReplyBody::MeasuredValues(m),
                        ..
                    }) = Reply::decode(&t)
                    {
                        if m.raw_values.len() == beams {
                            got += 1;
                        }
                    }
                }
            });
        }
        true
    }
}

impl Host {
    /// What `pick` takes of the next telegrams, with when each finished
    /// arriving, until it has taken `n` or `timeout` has passed.
    async fn telegrams<T>(
        &mut self,
        n: usize,
        timeout: Duration,
        mut pick: impl FnMut(&fusemap_hal::lms2xx::frame::Telegram) -> Option<T>,
    ) -> Vec<(tokio::time::Instant, T)> {
        let deadline = tokio::time::Instant::now() + timeout;
        let mut got = Vec::new();
        let mut buf = [0u8; 1024];
        while got.len() < n {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            let Ok(r) = tokio::time::timeout(left, self.link.read(&mut buf)).await else {
                break;
            };
            let k = r.expect("read");
            let now = tokio::time::Instant::now();
            self.decoder.feed(&buf[..k], |f| {
                if let Some(v) = match f {
                    Frame::Telegram(t) => pick(&t),
                    _ => None,
                } {
                    got.push((now, v));
                }
            });
        }
        got
    }

    /// When each of the next `n` complete `B0` telegrams finished arriving.
    async fn b0_arrivals(&mut self, n: usize, timeout: Duration) -> Vec<tokio::time::Instant> {
        let b0 = |t: &fusemap_hal::lms2xx::frame::Telegram| (t.code() == 0xB0).then_some(());
        let got = self.telegrams(n, timeout, b0).await;
        got.into_iter().map(|(at, ())| at).collect()
    }
}

fn host_and_mock(start_baud: BaudRate, streaming: bool) -> (Host, MockLmsHandle) {
    let (host, device, _h) = MemLink::pair(9600);
    let mock = new_mock(MockLmsConfig {
        start_baud,
        start_streaming: streaming,
        ..MockLmsConfig::default()
    });
    let handle = mock.handle();
    tokio::spawn(mock.run(device));
    (
        Host {
            link: host,
            decoder: FrameDecoder::for_replies(0),
            acks: 0,
            scans: 0,
        },
        handle,
    )
}

/// Every start state a unit can be found in.
fn start_states() -> Vec<(BaudRate, bool)> {
    vec![
        (BaudRate::B9600, false),
        (BaudRate::B19200, false),
        (BaudRate::B38400, false),
        (BaudRate::B500000, false),
        (BaudRate::B38400, true),
        (BaudRate::B500000, true),
    ]
}

const SEC: Duration = Duration::from_secs(1);
const A0: u8 = 0xA0;

fn mode_ok(r: Option<Reply>) -> bool {
    matches!(r, Some(Reply { body: ReplyBody::ModeChanged(m), .. }) if m.raw() == 0)
}

/// The unit took the 180°/1° variant and echoed it.
fn variant_180_by_1_ok(r: &Option<Reply>) -> bool {
    matches!(
        r,
        Some(Reply {
            body: ReplyBody::Variant {
                accepted: true,
                raw_angle_deg: 180,
                raw_resolution_cdeg: 100
            },
            ..
        })
    )
}

/// sicktoolbox `Initialize(38400)`, then `GetSickScan`, then `Uninitialize`.
#[tokio::test(start_paused = true)]
async fn sicktoolbox_start_up_succeeds_from_every_start_state() {
    for (start, streaming) in start_states() {
        let (mut h, lms) = host_and_mock(start, streaming);
        let ctx = format!("{start} streaming={streaming}");
        // 3. `20 40` at 9600, 1 s × 3 tries.
        let mut switched = false;
        for _ in 0..3 {
            if mode_ok(h.ask(&hex(TO_38400), &[A0], SEC).await) {
                switched = true;
                break;
            }
        }
        if switched {
            h.baud(38400);
            tokio::time::sleep(Duration::from_millis(250)).await;
        } else {
            // 4. Auto-detect with `32` at 19200, 38400, 500k.
            let mut found = None;
            for rate in [19200, 38400, 500_000] {
                h.baud(rate);
                if h.ask(&hex(ERRORS), &[0xB2], SEC).await.is_some() {
                    found = Some(rate);
                    break;
                }
            }
            let found = found.unwrap_or_else(|| panic!("{ctx}: TK finds no rate"));
            assert_eq!(found, start.bps(), "{ctx}");
            assert!(mode_ok(h.ask(&hex(TO_38400), &[A0], SEC).await), "{ctx}");
            h.baud(38400);
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        // 5. `20 25`; 6. `3A`, `31`, `74`.
        assert!(
            mode_ok(h.ask(&hex(STOP_OUTPUT), &[A0], 3 * SEC).await),
            "{ctx}"
        );
        let t = h.ask(&hex(TYPE), &[0xBA], SEC).await;
        assert!(
            matches!(&t, Some(Reply { body: ReplyBody::DeviceType { raw_text }, .. })
                if raw_text.starts_with(b"LMS291;S05")),
            "{ctx}: {t:?}"
        );
        let s = h.ask(&hex(STATUS), &[0xB1], SEC).await;
        let Some(Reply {
            body: ReplyBody::Status(block),
            ..
        }) = s
        else {
            panic!("{ctx}: no status");
        };
        assert_eq!(block.summary().baud(), Some(BaudRate::B38400), "{ctx}");
        assert!(h.ask(&hex(CONFIG), &[0xF4], SEC).await.is_some(), "{ctx}");
        // 8. Variant change on request, after `20 25`.
        let v = h.ask(&hex(VARIANT_180_1), &[0xBB], SEC).await;
        assert!(variant_180_by_1_ok(&v), "{ctx}: {v:?}");
        // 7. `20 24`, then B0s with a 1 s timeout.
        assert!(
            mode_ok(h.ask(&hex(START_OUTPUT), &[A0], 3 * SEC).await),
            "{ctx}"
        );
        assert!(h.scans(3, 181, 3 * SEC).await, "{ctx}: TK reads scans");
        // Uninitialize: `20 25`, then `20 42` with the host following.
        assert!(
            mode_ok(h.ask(&hex(STOP_OUTPUT), &[A0], 3 * SEC).await),
            "{ctx}"
        );
        assert!(mode_ok(h.ask(&hex(TO_9600), &[A0], 3 * SEC).await), "{ctx}");
        h.baud(9600);
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(lms.baud(), BaudRate::B9600, "{ctx}");
        assert_eq!(lms.raw_mode(), mode::ON_REQUEST, "{ctx}");
        lms.unplug();
    }
}

/// Player 3 `MainSetup` (connect_rate listing all four rates) and its
/// thread: it never stops the stream.
#[tokio::test(start_paused = true)]
async fn player_start_up_succeeds_from_every_start_state_and_leaves_it_streaming() {
    for (start, streaming) in start_states() {
        let (mut h, lms) = host_and_mock(start, streaming);
        let ctx = format!("{start} streaming={streaming}");
        // 2. For each rate: `20 25`, up to 3 s for A0 or 92.
        let mut found = None;
        for rate in [9600, 19200, 38400, 500_000] {
            h.baud(rate);
            if h.ask(&hex(STOP_OUTPUT), &[A0, 0x92], 3 * SEC)
                .await
                .is_some()
            {
                found = Some(rate);
                break;
            }
        }
        assert_eq!(found, Some(start.bps()), "{ctx}");
        // 3. Sleep 1 s, then `20 48` to 500k, switch as soon as A0 arrives.
        tokio::time::sleep(SEC).await;
        if start != BaudRate::B500000 {
            assert!(
                mode_ok(h.ask(&hex(TO_500K), &[A0], 20 * SEC).await),
                "{ctx}"
            );
            h.baud(500_000);
            tokio::time::sleep(SEC).await;
        }
        // 4. `3A`; 5. installation mode; 6. `31`, `3B` when different.
        assert!(h.ask(&hex(TYPE), &[0xBA], SEC).await.is_some(), "{ctx}");
        assert!(mode_ok(h.ask(&hex(INSTALL), &[A0], 3 * SEC).await), "{ctx}");
        assert!(h.ask(&hex(STATUS), &[0xB1], SEC).await.is_some(), "{ctx}");
        let v = h.ask(&hex(VARIANT_180_05), &[0xBB], SEC).await;
        assert!(
            matches!(
                v,
                Some(Reply {
                    body: ReplyBody::Variant { accepted: true, .. },
                    ..
                })
            ),
            "{ctx}: {v:?}"
        );
        // 7. `74`; unit cm differs, so `77` with only the first 7 bytes.
        let Some(Reply {
            body: ReplyBody::Config(c),
            ..
        }) = h.ask(&hex(CONFIG), &[0xF4], SEC).await
        else {
            panic!("{ctx}: no config");
        };
        let mut seven = c.raw()[..7].to_vec();
        seven[6] = 0x00;
        let mut payload = vec![0x77];
        payload.extend_from_slice(&seven);
        let w = h.ask(&host_telegram(&payload), &[0xF7], 25 * SEC).await;
        assert!(
            matches!(
                w,
                Some(Reply {
                    body: ReplyBody::ConfigWritten { accepted: true, .. },
                    ..
                })
            ),
            "{ctx}: {w:?}"
        );
        // Thread: `20 24`, then the stream (cm now).
        assert!(
            mode_ok(h.ask(&hex(START_OUTPUT), &[A0], 3 * SEC).await),
            "{ctx}"
        );
        assert!(h.scans(3, 361, 2 * SEC).await, "{ctx}: Player reads scans");
        assert!(lms.is_streaming(), "{ctx}");
        assert_eq!(lms.baud(), BaudRate::B500000, "{ctx}");
        assert_eq!(lms.state().config.unit(), Some(Unit::Cm), "{ctx}");
        lms.unplug();
    }
}

/// GearBox `initLaser` for 38400, 180°/1°, unit mm, mode 00.
#[tokio::test(start_paused = true)]
async fn gearbox_start_up_succeeds_from_every_start_state() {
    for (start, streaming) in start_states() {
        let (mut h, lms) = host_and_mock(start, streaming);
        let ctx = format!("{start} streaming={streaming}");
        // The first mock config is cm, so GearBox has to write it.
        lms.state().config = {
            let mut raw = LmsConfig::mock_default().raw().to_vec();
            raw[6] = 0;
            LmsConfig::from_raw(&raw).expect("config")
        };
        // 1. Guess: the configured rate first, then 9600, 19200, 38400, 500k,
        // each probed with `31`.
        let mut found = None;
        for rate in [38400, 9600, 19200, 38400, 500_000] {
            h.baud(rate);
            if h.ask(&hex(STATUS), &[0xB1], SEC).await.is_some() {
                found = Some(rate);
                break;
            }
        }
        assert_eq!(found, Some(start.bps()), "{ctx}");
        // 2. `20 25`; 3. baud if needed (GB does not wait after switching).
        assert!(
            mode_ok(h.ask(&hex(STOP_OUTPUT), &[A0], 3 * SEC).await),
            "{ctx}"
        );
        if start != BaudRate::B38400 {
            assert!(
                mode_ok(h.ask(&hex(TO_38400), &[A0], 3 * SEC).await),
                "{ctx}"
            );
            h.baud(38400);
        }
        // 4. `32`; 5. `35 00 00`; 6. `31`; 7. `74`.
        assert!(h.ask(&hex(ERRORS), &[0xB2], SEC).await.is_some(), "{ctx}");
        assert!(
            matches!(
                h.ask(&hex(OPERATING_DATA), &[0xB5], SEC).await,
                Some(Reply {
                    body: ReplyBody::OperatingData { .. },
                    ..
                })
            ),
            "{ctx}"
        );
        assert!(h.ask(&hex(STATUS), &[0xB1], SEC).await.is_some(), "{ctx}");
        let Some(Reply {
            body: ReplyBody::Config(c),
            ..
        }) = h.ask(&hex(CONFIG), &[0xF4], SEC).await
        else {
            panic!("{ctx}: no config");
        };
        // 8. Installation mode, always; 9. `77` (full block) since the unit
        // differs, checking the echo.
        assert!(mode_ok(h.ask(&hex(INSTALL), &[A0], 3 * SEC).await), "{ctx}");
        let mut block = c.raw().to_vec();
        block[6] = 0x01;
        let mut payload = vec![0x77];
        payload.extend_from_slice(&block);
        let w = h.ask(&host_telegram(&payload), &[0xF7], 15 * SEC).await;
        match w {
            Some(Reply {
                body: ReplyBody::ConfigWritten { accepted, config },
                ..
            }) => assert!(accepted && config.raw() == &block[..], "{ctx}"),
            other => panic!("{ctx}: {other:?}"),
        }
        // 10. `3B 180 1°`, checking the echo; 11. `20 24`.
        let v = h.ask(&hex(VARIANT_180_1), &[0xBB], SEC).await;
        assert!(variant_180_by_1_ok(&v), "{ctx}: {v:?}");
        assert!(
            mode_ok(h.ask(&hex(START_OUTPUT), &[A0], 3 * SEC).await),
            "{ctx}"
        );
        assert!(h.scans(3, 181, 2 * SEC).await, "{ctx}: GearBox reads scans");
        assert!(h.acks > 8, "{ctx}: an ACK before every reply");
        lms.unplug();
    }
}

/// The mock streams at the rate a real unit does: one 180°/0.5° scan per
/// max(two mirror turns, the telegram's line time), on an absolute schedule,
/// so the intervals stay within 5 % of that and lateness never adds up.
#[tokio::test(start_paused = true)]
async fn mock_scan_intervals_follow_the_line_time_at_every_rate() {
    // Line times of a 732-byte telegram (reference table, worked by hand),
    // or two turns of a 75 Hz mirror when the line is faster.
    for (rate, period_s) in [
        (BaudRate::B9600, 0.7625),
        (BaudRate::B19200, 0.38125),
        (BaudRate::B38400, 0.190_625),
        (BaudRate::B500000, 2.0 / 75.0),
    ] {
        let (mut h, lms) = host_and_mock(rate, true);
        h.baud(rate.bps());
        let n = 12;
        let at = h.b0_arrivals(n + 1, Duration::from_secs(20)).await;
        assert_eq!(at.len(), n + 1, "{rate}: scans arrive");
        for w in at.windows(2) {
            let dt = (w[1] - w[0]).as_secs_f64();
            assert!(
                (dt - period_s).abs() <= 0.05 * period_s,
                "{rate}: interval {dt:.4} s, expected {period_s:.4} s"
            );
        }
        let total = (at[n] - at[0]).as_secs_f64();
        assert!(
            (total - n as f64 * period_s).abs() <= 0.01 * n as f64 * period_s,
            "{rate}: {n} intervals took {total:.4} s, expected {:.4} s",
            n as f64 * period_s
        );
        lms.unplug();
    }
}

impl Host {
    /// The next `n` `B0` telegrams and when each finished arriving.
    async fn b0s(
        &mut self,
        n: usize,
        timeout: Duration,
    ) -> Vec<(tokio::time::Instant, MeasuredValues)> {
        self.telegrams(n, timeout, |t| match Reply::decode(t) {
            Ok(Reply {
                body: ReplyBody::MeasuredValues(m),
                ..
            }) => Some(m),
            _ => None,
        })
        .await
    }
}

/// Mode 2A at 500 kbaud: one partial scan per mirror turn (75 Hz), each a
/// 1° grid shifted by p × 0.25°, p cycling through the variant's offsets.
#[tokio::test(start_paused = true)]
async fn mock_interlaces_partial_scans_every_mirror_turn() {
    // 100°/0.25° (reference §2.4 telegram): four turns, p = 0, 1, 2, 3.
    // 180°/0.5°: two turns, p = 0, 2.
    for (variant_bytes, fov, cycle) in [
        (Some(VARIANT_100_025), 100u16, vec![0u8, 1, 2, 3]),
        (None, 180, vec![0, 2]),
    ] {
        let (mut h, lms) = host_and_mock(BaudRate::B500000, false);
        h.baud(500_000);
        if let Some(v) = variant_bytes {
            let r = h.ask(&hex(v), &[0xBB], SEC).await;
            assert!(
                matches!(
                    r,
                    Some(Reply {
                        body: ReplyBody::Variant { accepted: true, .. },
                        ..
                    })
                ),
                "{r:?}"
            );
        }
        assert!(mode_ok(
            h.ask(&host_telegram(&[0x20, 0x2A]), &[A0], SEC).await
        ));
        let got = h.b0s(13, 2 * SEC).await;
        assert_eq!(got.len(), 13, "{fov}°: partial scans arrive");
        let variant = ScanVariant::from_raw(fov, if fov == 100 { 25 } else { 50 }).expect("v");
        let ctx = ScanContext {
            variant,
            measuring_mode: MeasuringMode::R13FieldsAbDazzle,
            mount: mount(),
        };
        // The first may still be the turn in progress when 2A was answered.
        let p: Vec<u8> = got[1..].iter().map(|(_, m)| m.partial_index).collect();
        let start = cycle
            .iter()
            .position(|&c| c == p[0])
            .expect("p in the cycle");
        for (k, &pk) in p.iter().enumerate() {
            assert_eq!(
                pk,
                cycle[(start + k) % cycle.len()],
                "{fov}°: p sequence {p:?}"
            );
        }
        let turn = 1.0 / 75.0;
        for w in got[1..].windows(2) {
            let dt = (w[1].0 - w[0].0).as_secs_f64();
            assert!(
                (dt - turn).abs() <= 0.05 * turn,
                "{fov}°: partial scans {dt:.5} s apart, one turn is {turn:.5} s"
            );
        }
        for (_, m) in &got[1..] {
            assert!(m.partial);
            assert_eq!(m.raw_values.len(), usize::from(fov) + 1);
            let scan = m.to_laser_scan(&ctx, Stamp::ZERO).expect("partial scan");
            let first = -f64::from(fov) / 2.0 + 0.25 * f64::from(m.partial_index);
            assert!((scan.angle_min_rad - first.to_radians()).abs() < 1e-9);
            assert_matches_world(&scan, 0.03);
        }
        lms.unplug();
    }
}

impl Host {
    /// The next `n` measurement telegrams (`B0`, `B6`, `B7`, `BF`) and when
    /// each finished arriving.
    async fn measurements(
        &mut self,
        n: usize,
        timeout: Duration,
    ) -> Vec<(tokio::time::Instant, ReplyBody)> {
        self.telegrams(n, timeout, |t| {
            Reply::decode(t)
                .ok()
                .filter(|r| r.body.is_scan())
                .map(|r| r.body)
        })
        .await
    }
}

/// Modes 26, 27 and 28 as the reference lists them (§3.2, §4.5): means of
/// n scans (`B6`), a range of beams (`B7`), both (`BF`); bad parameters are
/// refused.
#[tokio::test(start_paused = true)]
async fn mock_streams_means_and_subranges() {
    let variant = ScanVariant::POWER_ON;
    let ctx = ScanContext {
        variant,
        measuring_mode: MeasuringMode::R13FieldsAbDazzle,
        mount: mount(),
    };
    let scan_s = 2.0 / 75.0;
    // (request, code, beams, first beam's angle in degrees, scans per telegram)
    let cases: Vec<(Vec<u8>, u8, usize, f64, f64)> = vec![
        // §2.4 worked telegram: mean of 10 scans.
        (hex("02 00 03 00 20 26 0A 76 3E"), 0xB6, 361, -90.0, 10.0),
        // Beams 91..=271: the middle 90°.
        (
            host_telegram(&[0x20, 0x27, 91, 0, 0x0F, 0x01]),
            0xB7,
            181,
            -45.0,
            1.0,
        ),
        (
            host_telegram(&[0x20, 0x28, 4, 91, 0, 0x0F, 0x01]),
            0xBF,
            181,
            -45.0,
            4.0,
        ),
    ];
    for (request, code, beams, first_deg, scans) in cases {
        let (mut h, lms) = host_and_mock(BaudRate::B500000, false);
        h.baud(500_000);
        assert!(mode_ok(h.ask(&request, &[A0], SEC).await), "{code:#x}");
        let got = h.measurements(6, 5 * SEC).await;
        assert_eq!(got.len(), 6, "{code:#x}: telegrams arrive");
        for w in got[1..].windows(2) {
            let dt = (w[1].0 - w[0].0).as_secs_f64();
            let period = scans * scan_s;
            assert!(
                (dt - period).abs() <= 0.05 * period,
                "{code:#x}: {dt:.4} s apart, expected {period:.4} s"
            );
        }
        for (_, body) in &got[1..] {
            assert_eq!(body.code(), code);
            let scan = body
                .to_laser_scan(&ctx, Stamp::ZERO)
                .expect("a measurement")
                .expect("fits the variant");
            assert_eq!(scan.len(), beams);
            assert!((scan.angle_min_rad - first_deg.to_radians()).abs() < 1e-9);
            assert_matches_world(&scan, 0.03);
        }
        lms.unplug();
    }
    // One sample is no mean, beam 0 does not exist, 362 is past the end.
    let (mut h, lms) = host_and_mock(BaudRate::B9600, false);
    for bad in [
        host_telegram(&[0x20, 0x26, 1]),
        host_telegram(&[0x20, 0x27, 0, 0, 5, 0]),
        host_telegram(&[0x20, 0x28, 4, 1, 0, 0x6A, 0x01]),
    ] {
        let r = h.ask(&bad, &[A0], SEC).await;
        assert!(
            matches!(r, Some(Reply { body: ReplyBody::ModeChanged(m), .. }) if m.raw() == 1),
            "{r:?}"
        );
    }
    assert!(!lms.is_streaming());
}

#[tokio::test(start_paused = true)]
async fn driver_streams_a_subrange_and_means_when_configured() {
    let sub = StreamMode::Reduced(Reduction::Subrange {
        first: 91,
        last: 271,
    });
    let mut rig = start_session(SessionConfig {
        stream: sub,
        ..session_cfg(BaudRate::B38400)
    });
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    assert_eq!(rig.ready(), Some("38400 baud, 180°/0.5°, beams 91..=271"));
    rig.run_for(Duration::from_secs(1)).await;
    let scan = *rig.scans().last().expect("scans");
    assert_eq!(scan.len(), 181);
    assert!((scan.angle_min_rad + 45f64.to_radians()).abs() < 1e-9);
    assert_matches_world(scan, 0.03);
    rig.stop().await;

    // Means of 4 scans at 500k: one telegram every 4 × 26.7 ms.
    let mut rig = start_session(SessionConfig {
        stream: StreamMode::Reduced(Reduction::Mean { samples: 4 }),
        ..session_cfg(BaudRate::B500000)
    });
    rig.wait_for("ready", Duration::from_secs(20), is_ready)
        .await;
    rig.run_for(Duration::from_secs(1)).await;
    let before = rig.scans().len();
    rig.run_for(Duration::from_secs(4)).await;
    let rate = (rig.scans().len() - before) as f64 / 4.0;
    assert!(
        (9.0..=9.8).contains(&rate),
        "{rate} telegrams/s, 9.375 expected"
    );
    let scan = *rig.scans().last().expect("scans");
    assert_eq!(scan.len(), 361);
    assert_matches_world(scan, 0.03);
    assert!(rig.faults().is_empty(), "{:?}", rig.faults());
}

#[tokio::test(start_paused = true)]
async fn mock_naks_a_bad_crc_and_answers_unknown_codes_with_92() {
    let (mut h, lms) = host_and_mock(BaudRate::B9600, false);
    let mut bad = hex(STATUS);
    bad[6] ^= 0xFF;
    h.link.write_all(&bad).await.expect("write");
    let mut buf = [0u8; 16];
    let n = tokio::time::timeout(SEC, h.link.read(&mut buf))
        .await
        .expect("an answer")
        .expect("read");
    assert_eq!(&buf[..n], &[0x15], "NAK byte only");
    // Unknown command 0x7C: ACK, then 92 with status 10 (reference §2.4).
    let r = h.ask(&host_telegram(&[0x7C]), &[0x92], SEC).await;
    assert!(r.is_some());
    // Wrong password: A0 01.
    let r = h.ask(&host_telegram(b"\x20\x00SICK_PLS"), &[A0], SEC).await;
    assert!(
        matches!(r, Some(Reply { body: ReplyBody::ModeChanged(m), .. }) if m.raw() == 1),
        "{r:?}"
    );
    // 180°/0.25° refused with BB 00 and the echo.
    let r = h
        .ask(
            &host_telegram(&[0x3B, 0xB4, 0x00, 0x19, 0x00]),
            &[0xBB],
            SEC,
        )
        .await;
    assert!(
        matches!(
            r,
            Some(Reply {
                body: ReplyBody::Variant {
                    accepted: false,
                    raw_resolution_cdeg: 25,
                    ..
                },
                ..
            })
        ),
        "{r:?}"
    );
    // `77` outside installation mode: refused.
    let mut payload = vec![0x77];
    payload.extend_from_slice(LmsConfig::mock_default().raw());
    let r = h.ask(&host_telegram(&payload), &[0xF7], 2 * SEC).await;
    assert!(
        matches!(
            r,
            Some(Reply {
                body: ReplyBody::ConfigWritten {
                    accepted: false,
                    ..
                },
                ..
            })
        ),
        "{r:?}"
    );
    // Reset: 91 at once, then the 90 power-on telegram.
    let r = h.ask(&hex("02 00 01 00 10 34 12"), &[0x91], SEC).await;
    assert!(r.is_some());
    let r = h.ask(&[], &[0x90], 2 * SEC).await;
    assert!(r.is_some(), "power-on telegram");
    assert_eq!(lms.raw_mode(), mode::ON_REQUEST);
}

/// Over a real pseudo-terminal, in real time: the mock reads the host's
/// rate from its own slave end, so probing and the switch are real.
#[tokio::test(flavor = "current_thread")]
async fn driver_over_a_pty_probes_switches_and_streams() {
    use tokio_serial::SerialPort;
    let (master, slave) = tokio_serial::SerialStream::pair().expect("pty pair");
    let slave_path = slave.name().expect("slave has a path");
    let dir = std::env::temp_dir().join(format!("fusemap-lms-pty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let link = dir.join("lms");
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(&slave_path, &link).expect("symlink");

    // Left streaming at 38400 by a previous run; the driver wants 500k.
    let mock = new_mock(MockLmsConfig {
        start_baud: BaudRate::B38400,
        start_streaming: true,
        ..MockLmsConfig::default()
    });
    let handle = mock.handle();
    let host_rate: fusemap_hal::lms2xx::HostRate = Box::new(move || slave.baud().ok());
    let mock_task = tokio::spawn(mock.run_pty(master, host_rate));

    let (ev_tx, events) = bounded(4096);
    let (shutdown, sd_rx) = watch::channel(false);
    let io = DriverIo {
        events: ev_tx,
        commands: None,
        shutdown: sd_rx,
        clock: Arc::new(MonotonicClock::new()),
        counters: Arc::new(DriverCounters::default()),
    };
    let cfg = DriverConfig {
        session: SessionConfig {
            // Short patience so a wrong rate costs little real time.
            mode_timeout: Duration::from_millis(300),
            reply_timeout: Duration::from_millis(300),
            baud_settle: Duration::from_millis(100),
            ..session_cfg(BaudRate::B500000)
        },
        ..DriverConfig::default()
    };
    let path = link.to_string_lossy().to_string();
    let open = move || {
        let p = path.clone();
        async move { fusemap_hal::transport::open_serial(&p, 9600) }
    };
    let drv = tokio::spawn(driver::run(open, cfg, io));

    let mut seen = vec![];
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    let mut scans = 0;
    while scans < 10 {
        assert!(
            tokio::time::Instant::now() < deadline,
            "scans over the pty in time: {:?}",
            seen.iter()
                .filter(|e| !matches!(e, Event::Data(_)))
                .collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
        for e in events.try_iter() {
            if let Event::Data(s) = &e {
                scans += 1;
                assert_matches_world(s, 0.03);
            } else {
                seen.push(e);
            }
        }
    }
    assert!(seen.contains(&Event::Up("500000 baud, 180°/0.5°".into())));
    assert_eq!(handle.baud(), BaudRate::B500000);
    shutdown.send(true).expect("driver alive");
    let summary = tokio::time::timeout(Duration::from_secs(3), drv)
        .await
        .expect("stops in time")
        .expect("no panic")
        .expect("clean");
    assert!(summary.stopped_cleanly);
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(handle.raw_mode(), mode::ON_REQUEST);
    assert_eq!(handle.baud(), BaudRate::B9600);
    handle.unplug();
    let _ = tokio::time::timeout(Duration::from_secs(1), mock_task).await;
    let _ = std::fs::remove_dir_all(&dir);
}
