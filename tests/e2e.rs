//! End to end over real pseudo-terminals: `fusemapd run --config FILE` as a
//! subprocess, the HAL's mock base and mock LMS 291 on ptys in this process,
//! a test-owned NOTIFY_SOCKET in place of systemd, then SIGTERM.

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use fusemap::hal::lms2xx::mock::{MockLms, MockLmsConfig, MockLmsHandle};
use fusemap::hal::rflex::message::{Axis, Command as RflexCommand};
use fusemap::hal::rflex::{MockBase, MockBaseConfig, MockBaseHandle};
use fusemap::hal::world::WallWorld;
use tokio_serial::SerialPort;

use crate::rig::{fusemapd, kill, scratch, FUSEMAPD, RUN_FILES};

struct Devices {
    base: MockBaseHandle,
    laser: MockLmsHandle,
    base_link: PathBuf,
    laser_link: PathBuf,
    _rt: std::thread::JoinHandle<()>,
}

/// Both mock devices on ptys, served by a runtime on a thread of their own.
fn start_devices(dir: &Path) -> Devices {
    let base_link = dir.join("rflex");
    let laser_link = dir.join("lms");
    let (tx, rx) = mpsc::channel();
    let (bl, ll) = (base_link.clone(), laser_link.clone());
    let rt = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async move {
            let world = Arc::new(WallWorld::default_room());
            let (bm, bs) = tokio_serial::SerialStream::pair().expect("pty");
            std::os::unix::fs::symlink(bs.name().expect("name"), &bl).expect("symlink");
            let base = MockBase::new(MockBaseConfig::default(), world.clone());
            let bh = base.handle();
            let (lm, ls) = tokio_serial::SerialStream::pair().expect("pty");
            std::os::unix::fs::symlink(ls.name().expect("name"), &ll).expect("symlink");
            let lms = MockLms::new(MockLmsConfig::default(), world, Arc::new(bh.clone()));
            let lh = lms.handle();
            tx.send((bh, lh)).expect("send handles");
            // The slave ends stay open (here and in the closure) for the
            // whole test, so the masters never read EIO between clients.
            let rate = Box::new(move || ls.baud_rate().ok());
            let _keep = bs;
            let (a, b) = tokio::join!(base.run(bm), lms.run_pty(lm, rate));
            let _ = (a, b);
        });
    });
    let (base, laser) = rx
        .recv_timeout(Duration::from_secs(10))
        .expect("devices up");
    Devices {
        base,
        laser,
        base_link,
        laser_link,
        _rt: rt,
    }
}

fn wait_for(
    rx: &mpsc::Receiver<String>,
    want: &str,
    timeout: Duration,
    seen: &mut Vec<String>,
) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Ok(m) = rx.recv_timeout(Duration::from_millis(100)) {
            let hit = m == want;
            seen.push(m);
            if hit {
                return true;
            }
        }
    }
    false
}

#[test]
fn run_over_ptys_notifies_systemd_maps_and_stops_the_robot_on_sigterm() {
    let dir = scratch("e2e", "run");
    let dev = start_devices(&dir);
    let out = dir.join("maps");
    let cfg = dir.join("robot.toml");
    // The devices and their supervision are under test: the paper's
    // follower drives from the first scan (exploration, the default, first
    // stands and looks round while its map is seconds old).
    std::fs::write(
        &cfg,
        format!(
            "[base]\ndevice = \"{}\"\n[laser]\ndevice = \"{}\"\nbaud = 38400\n[control]\nmode = \"wall_follow\"\n[output]\ndir = \"{}\"\ncheckpoint_interval_s = 2.0\n",
            dev.base_link.display(),
            dev.laser_link.display(),
            out.display()
        ),
    )
    .expect("config");

    // The notify socket systemd would own.
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).expect("bind");
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .expect("timeout");
    let (ntx, nrx) = mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut buf = [0u8; 512];
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if let Ok(n) = sock.recv(&mut buf) {
                if ntx
                    .send(String::from_utf8_lossy(&buf[..n]).to_string())
                    .is_err()
                {
                    return;
                }
            }
        }
    });

    let mut child = fusemapd()
        .args(["run", "--config"])
        .arg(&cfg)
        .env("NOTIFY_SOCKET", &sock_path)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start fusemapd run");

    let mut seen = vec![];
    assert!(
        wait_for(&nrx, "READY=1", Duration::from_secs(30), &mut seen),
        "READY=1 once both devices are initialised; got {seen:?}"
    );
    assert!(
        wait_for(&nrx, "WATCHDOG=1", Duration::from_secs(5), &mut seen),
        "WATCHDOG=1 while the loops keep time; got {seen:?}"
    );
    // Let it drive and map a little, past one checkpoint (on a loaded
    // machine the laser streams later: wait for the poses, not the clock).
    std::thread::sleep(Duration::from_secs(3));
    let t0 = Instant::now();
    while fusemap::io::checkpoint::read_poses(&out).map_or(0, |t| t.len()) <= 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "a checkpoint with more than 5 poses within 23 s of READY"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        dev.base.state().true_velocity.v_mps.abs() > 0.01 || dev.base.true_pose().x_m.abs() > 0.05,
        "the robot moved under the daemon's control"
    );
    kill(&child, "-TERM");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "exits within seconds of SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status:?}");
    assert!(
        wait_for(&nrx, "STOPPING=1", Duration::from_secs(2), &mut seen),
        "STOPPING=1; got {seen:?}"
    );
    let order: Vec<&str> = seen
        .iter()
        .map(|s| s.as_str())
        .filter(|s| ["READY=1", "WATCHDOG=1", "STOPPING=1"].contains(s))
        .collect();
    let first = |w: &str| order.iter().position(|s| *s == w).expect("present");
    assert!(first("READY=1") < first("WATCHDOG=1") && first("WATCHDOG=1") < first("STOPPING=1"));
    assert!(
        seen.iter().any(|s| s.starts_with("STATUS=")),
        "STATUS lines: {seen:?}"
    );

    // The base was stopped and braked, its reports and sonar turned off.
    std::thread::sleep(Duration::from_millis(300));
    let st = dev.base.state();
    assert!(st.brake_engaged, "brake set at shutdown");
    assert!(!st.sonar_on && st.odometry_period_us == 0);
    let stop_pair = st.commands.iter().rev().take(10).any(|c| {
        matches!(
            c,
            RflexCommand::MotAxisSetDir {
                axis: Axis::Translation,
                raw_velocity: 0,
                ..
            }
        )
    });
    assert!(stop_pair, "the last commands include a stop");
    drop(st);
    // The laser stopped streaming and went back to 9600.
    assert!(!dev.laser.is_streaming(), "continuous output stopped");
    assert_eq!(dev.laser.baud().bps(), 9600);

    // Valid map files, written atomically (no temp files left).
    for f in RUN_FILES {
        assert!(out.join(f).exists(), "{f} written");
    }
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .expect("ls")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temp files left: {leftovers:?}");
    let map =
        fusemap::io::mapfile::read_ros_map(&out.join("laser.yaml")).expect("map_server-readable");
    let _ = map;
    let traj = fusemap::io::tum::read(&out.join("trajectory.tum")).expect("trajectory");
    assert!(traj.len() > 5, "scans were mapped: {}", traj.len());
    drop(reader);
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------
// Crash, resume and unplug: a rig whose mock devices can be unplugged and
// plugged in again on fresh ptys while the daemon runs.

use fusemap::hal::lms2xx::mock::HostRate;
use fusemap::hal::sample::{Pose2, Stamp};
use fusemap::hal::world::PoseSource;
use fusemap::io::mapfile::{read_ros_map, LoadedMap};
use fusemap::mapping::Occupancy;
use std::sync::Mutex;

/// The laser measures from whichever mock base is plugged in now.
struct CurrentBase(Mutex<MockBaseHandle>);

impl PoseSource for CurrentBase {
    fn true_pose(&self) -> Pose2 {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).true_pose()
    }
}

struct Rig {
    dir: PathBuf,
    rt: tokio::runtime::Handle,
    _done: tokio::sync::oneshot::Sender<()>,
    world: Arc<WallWorld>,
    current: Arc<CurrentBase>,
    base: MockBaseHandle,
    lms: MockLms,
    laser: MockLmsHandle,
    base_link: PathBuf,
    laser_link: PathBuf,
    /// Every pty's slave end, open for the rig's life: a master never reads
    /// EIO between clients and no /dev/pts/N is reused while we run.
    slaves: Vec<Arc<tokio_serial::SerialStream>>,
}

impl Rig {
    fn new(tag: &str) -> Rig {
        let dir = scratch("e2e", tag);
        // A current-thread runtime driven by a thread of its own until the
        // rig is dropped; the test spawns the mocks onto it by handle.
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        let rt = runtime.handle().clone();
        let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
        std::thread::spawn(move || {
            let _ = runtime.block_on(done_rx);
        });
        let world = Arc::new(WallWorld::default_room());
        let first = MockBase::new(MockBaseConfig::default(), world.clone());
        let current = Arc::new(CurrentBase(Mutex::new(first.handle())));
        let lms = MockLms::new(MockLmsConfig::default(), world.clone(), current.clone());
        let laser = lms.handle();
        let mut rig = Rig {
            base_link: dir.join("rflex"),
            laser_link: dir.join("lms"),
            dir,
            rt,
            _done: done_tx,
            world,
            base: first.handle(),
            current,
            lms,
            laser,
            slaves: vec![],
        };
        rig.plug_base_mock(first);
        rig.plug_laser();
        rig
    }

    /// A fresh pty whose slave is symlinked at `link` (replacing the old
    /// link); returns the master.
    fn pty_at(
        &mut self,
        link: &Path,
    ) -> (tokio_serial::SerialStream, Arc<tokio_serial::SerialStream>) {
        let _in_rt = self.rt.enter();
        let (master, slave) = tokio_serial::SerialStream::pair().expect("pty");
        let _ = std::fs::remove_file(link);
        std::os::unix::fs::symlink(slave.name().expect("name"), link).expect("symlink");
        let slave = Arc::new(slave);
        self.slaves.push(slave.clone());
        (master, slave)
    }

    fn plug_base_mock(&mut self, base: MockBase) {
        let link = self.base_link.clone();
        let (master, _) = self.pty_at(&link);
        self.base = base.handle();
        *self.current.0.lock().expect("lock") = base.handle();
        self.rt.spawn(base.run(master));
    }

    /// A new mock base (a different unit's state), where the old one stood.
    fn plug_new_base(&mut self) {
        let cfg = MockBaseConfig {
            start_pose: self.base.true_pose(),
            ..MockBaseConfig::default()
        };
        let base = MockBase::new(cfg, self.world.clone());
        self.plug_base_mock(base);
    }

    /// The laser (the same unit) on a new pty.
    fn plug_laser(&mut self) {
        let link = self.laser_link.clone();
        let (master, slave) = self.pty_at(&link);
        let rate: HostRate = Box::new(move || slave.baud_rate().ok());
        self.rt.spawn(self.lms.clone().run_pty(master, rate));
    }

    fn unplug_base(&self) {
        self.base.unplug();
        let _ = std::fs::remove_file(&self.base_link);
    }

    fn unplug_laser(&self) {
        self.laser.unplug();
        let _ = std::fs::remove_file(&self.laser_link);
    }

    fn config(&self, checkpoint_s: f64) -> PathBuf {
        let cfg = self.dir.join("robot.toml");
        // The paper's follower, driving from the first scan (see above).
        std::fs::write(
            &cfg,
            format!(
                "[base]\ndevice = \"{}\"\n[laser]\ndevice = \"{}\"\nbaud = 38400\n[control]\nmode = \"wall_follow\"\n[output]\ndir = \"{}\"\ncheckpoint_interval_s = {checkpoint_s}\n",
                self.base_link.display(),
                self.laser_link.display(),
                self.out().display()
            ),
        )
        .expect("config");
        cfg
    }

    fn out(&self) -> PathBuf {
        self.dir.join("maps")
    }
}

/// A test-owned NOTIFY_SOCKET and what arrives on it.
struct NotifySocket {
    path: PathBuf,
    rx: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl NotifySocket {
    fn bind(path: PathBuf) -> NotifySocket {
        let _ = std::fs::remove_file(&path);
        let sock = UnixDatagram::bind(&path).expect("bind");
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .expect("timeout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut buf = [0u8; 512];
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(90) {
                if let Ok(n) = sock.recv(&mut buf) {
                    let m = String::from_utf8_lossy(&buf[..n]).to_string();
                    if tx.send(m).is_err() {
                        return;
                    }
                }
            }
        });
        NotifySocket {
            path,
            rx,
            seen: vec![],
        }
    }

    /// Waits for a message matching `want`; returns it.
    fn wait(&mut self, what: &str, timeout: Duration, want: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(m) = self.rx.recv_timeout(Duration::from_millis(50)) {
                self.seen.push(m.clone());
                if want(&m) {
                    return m;
                }
            }
        }
        let tail: Vec<&String> = self.seen.iter().rev().take(12).collect();
        panic!("no {what} within {timeout:?}; latest messages (newest first): {tail:?}");
    }
}

/// `fusemapd run` on the rig's config, its log in `log`.
fn start_daemon(cfg: &Path, notify: &NotifySocket, log: &Path, extra: &[&str]) -> Child {
    let log = std::fs::File::create(log).expect("log file");
    // The ptys' fds are not close-on-exec: a daemon that inherited a master
    // would keep the line alive after the mock drops it (no hangup on
    // "unplug"). A shell closes every inherited fd but 0-2, then execs the
    // daemon under the same pid.
    Command::new("bash")
        .arg("-c")
        .arg(r#"for fd in $(ls /proc/$$/fd); do if [ "$fd" -gt 2 ]; then eval "exec $fd>&-"; fi; done; exec "$0" "$@""#)
        .arg(FUSEMAPD)
        .args(["run", "--config"])
        .arg(cfg)
        .args(extra)
        .env("NOTIFY_SOCKET", &notify.path)
        .env("RUST_LOG", std::env::var("E2E_LOG").unwrap_or_else(|_| "info".into()))
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("start fusemapd run")
}

fn wait_exit(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("wait") {
            return s;
        }
        if t0.elapsed() > timeout {
            let _ = child.kill();
            panic!("fusemapd did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn log_of(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// A free cell within `r` metres of (x, y).
fn free_near(m: &LoadedMap, x: f64, y: f64, r: f64) -> bool {
    let res = m.meta.resolution_m;
    let n = (r / res).ceil() as i32;
    (-n..=n).any(|j| {
        (-n..=n).any(|i| {
            m.class_at(x + f64::from(i) * res, y + f64::from(j) * res) == Some(Occupancy::Free)
        })
    })
}

fn strictly_increasing(t: &[(Stamp, Pose2)]) -> bool {
    t.windows(2).all(|w| w[0].0 < w[1].0)
}

#[test]
fn sigkill_mid_run_leaves_a_valid_checkpoint_and_resume_keeps_the_map_and_finds_the_robot() {
    let rig = Rig::new("kill");
    let cfg = rig.config(1.0);
    let out = rig.out();
    let mut notify = NotifySocket::bind(rig.dir.join("notify1.sock"));
    let log1 = rig.dir.join("run1.log");
    let mut child = start_daemon(&cfg, &notify, &log1, &[]);
    notify.wait("READY=1", Duration::from_secs(30), |m| m == "READY=1");
    // A few checkpoints (one a second), then SIGKILL at a moment that owes
    // nothing to them (the pid's low digits shift it by up to 0.5 s).
    let traj_path = out.join("trajectory.tum");
    let t0 = Instant::now();
    while fusemap::io::checkpoint::read_poses(&out).map_or(0, |t| t.len()) < 20 {
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "checkpoints with 20 poses within 15 s; log:\n{}",
            log_of(&log1)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(
        1000 + u64::from(std::process::id() % 500),
    ));
    kill(&child, "-KILL");
    let status = wait_exit(&mut child, Duration::from_secs(5));
    assert!(!status.success(), "killed: {status:?}");

    // What the crash left: every file parses, and they agree.
    let laser1 = read_ros_map(&out.join("laser.yaml")).expect("laser map parses");
    let fused1 = read_ros_map(&out.join("fused.yaml")).expect("fused map parses");
    let traj1 = fusemap::io::checkpoint::read_poses(&out).expect("trajectory parses");
    assert_eq!(laser1.meta.resolution_m, fused1.meta.resolution_m);
    assert!(traj1.len() >= 20, "{} poses", traj1.len());
    assert!(strictly_increasing(&traj1), "stamps increase");
    let (_, last1) = *traj1.last().expect("poses");
    for (name, m) in [("laser", &laser1), ("fused", &fused1)] {
        assert!(
            m.class_at(last1.x_m, last1.y_m).is_some(),
            "{name} map covers the last pose"
        );
        assert!(
            free_near(m, last1.x_m, last1.y_m, 0.3),
            "{name} map has free space around the robot"
        );
    }
    let killed = rig.dir.join("killed");
    std::fs::create_dir_all(&killed).expect("dir");
    for f in [
        "laser.pgm",
        "laser.yaml",
        "fused.pgm",
        "fused.yaml",
        "journal.json",
    ] {
        std::fs::copy(out.join(f), killed.join(f)).expect("copy");
    }
    let occupied1 = laser1.occupied_centres();
    assert!(occupied1.len() > 100, "{} occupied cells", occupied1.len());
    // A temp file as a crash mid-write leaves it (another pid), and one
    // that is not ours by name.
    let stale = out.join("laser.pgm.4000000000.3.tmp");
    std::fs::write(&stale, b"half a map").expect("stale temp");
    std::fs::write(out.join("notes.tmp"), b"someone else's").expect("other temp");

    // The robot stands (the base's watchdog stopped it); resume.
    std::thread::sleep(Duration::from_millis(1200));
    let truth = rig.base.true_pose();
    let mut notify = NotifySocket::bind(rig.dir.join("notify2.sock"));
    let log2 = rig.dir.join("run2.log");
    let mut child = start_daemon(&cfg, &notify, &log2, &["--resume"]);
    notify.wait("READY=1", Duration::from_secs(30), |m| m == "READY=1");
    let t0 = Instant::now();
    while fusemap::io::checkpoint::read_poses(&out).map_or(0, |t| t.len()) <= traj1.len() + 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the resumed run maps; log:\n{}",
            log_of(&log2)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    kill(&child, "-TERM");
    let status = wait_exit(&mut child, Duration::from_secs(10));
    let log2_text = log_of(&log2);
    assert!(status.success(), "{status:?}; log:\n{log2_text}");
    assert!(!stale.exists(), "stale temp file removed");
    assert!(out.join("notes.tmp").exists(), "other files kept");
    assert!(
        log2_text.contains("relocalised in the loaded map"),
        "relocalised; log:\n{log2_text}"
    );

    let traj2 = fusemap::io::tum::read(&traj_path).expect("trajectory");
    assert!(
        traj2.len() > traj1.len() + 5,
        "the resumed run mapped: {} -> {} poses",
        traj1.len(),
        traj2.len()
    );
    for (a, b) in traj1.iter().zip(&traj2) {
        assert_eq!(a.0, b.0, "old stamps kept");
        assert!((a.1.x_m - b.1.x_m).abs() < 1e-5 && (a.1.y_m - b.1.y_m).abs() < 1e-5);
    }
    assert!(
        strictly_increasing(&traj2),
        "stamps go on after the old ones"
    );
    let first2 = traj2[traj1.len()].1;
    let moved = last1.between(&first2);
    assert!(
        moved.x_m.hypot(moved.y_m) < 1.5 && moved.theta_rad.abs() < 45f64.to_radians(),
        "first resumed pose {first2:?} within the search window around the last checkpoint pose {last1:?}"
    );
    let err = truth.between(&first2);
    eprintln!(
        "relocalised {:.3} m {:.2} deg from the truth",
        err.x_m.hypot(err.y_m),
        err.theta_rad.to_degrees()
    );
    assert!(
        err.x_m.hypot(err.y_m) < 0.3 && err.theta_rad.abs() < 0.1,
        "first resumed pose {first2:?} where the robot stood ({truth:?})"
    );
    let laser2 = read_ros_map(&out.join("laser.yaml")).expect("laser map");
    // The old walls are still there. Exactly the same cells is too strict:
    // the laser's free space thins a wall's edge cells in any run (beams
    // grazing it), so a cell may go, but never the wall it belonged to.
    let res = laser2.meta.resolution_m;
    let occupied_at = |x: f64, y: f64| laser2.class_at(x, y) == Some(Occupancy::Occupied);
    let same = occupied1
        .iter()
        .filter(|&&(x, y)| occupied_at(x, y))
        .count();
    let wall = occupied1
        .iter()
        .filter(|&&(x, y)| {
            (-1..=1).any(|j| {
                (-1..=1).any(|i| occupied_at(x + f64::from(i) * res, y + f64::from(j) * res))
            })
        })
        .count();
    let n = occupied1.len() as f64;
    eprintln!("old walls: {same} of {n} cells still occupied, {wall} within a cell of one");
    assert!(
        same as f64 >= 0.8 * n && wall as f64 >= 0.99 * n,
        "old walls kept: {same} of {n} cells still occupied, {wall} within a cell of one"
    );
    let _ = std::fs::remove_dir_all(&rig.dir);
}

/// A STATUS line's device states and mode, e.g. "base DOWN, laser up, mode
/// Stop(DeviceFault(..))".
fn status_says(m: &str, what: &str) -> bool {
    m.starts_with("STATUS=") && m.contains(what)
}

#[test]
fn unplugged_base_stops_the_robot_and_a_new_one_is_initialised_and_driven_then_the_laser() {
    let mut rig = Rig::new("unplug");
    let cfg = rig.config(1.0);
    let out = rig.out();
    let mut notify = NotifySocket::bind(rig.dir.join("notify.sock"));
    let log = rig.dir.join("run.log");
    let mut child = start_daemon(&cfg, &notify, &log, &[]);
    notify.wait("READY=1", Duration::from_secs(30), |m| m == "READY=1");
    // Mapping has begun (checkpoints every second show it on disk).
    let traj_path = out.join("trajectory.tum");
    let t0 = Instant::now();
    while fusemap::io::checkpoint::read_poses(&out).map_or(0, |t| t.len()) < 3 {
        assert!(t0.elapsed() < Duration::from_secs(20), "mapping begins");
        std::thread::sleep(Duration::from_millis(100));
    }
    let old = rig.base.clone();
    let t0 = Instant::now();
    while old.state().true_velocity.v_mps.abs() < 0.01 {
        assert!(t0.elapsed() < Duration::from_secs(5), "the robot drives");
        std::thread::sleep(Duration::from_millis(50));
    }

    // The base's cable comes out.
    rig.unplug_base();
    let m = notify.wait("base DOWN", Duration::from_secs(8), |m| {
        status_says(m, "base DOWN")
    });
    assert!(m.contains("mode Stop("), "the robot is stopped: {m}");
    let before = fusemap::io::checkpoint::read_poses(&out)
        .expect("trajectory")
        .len();

    // Another base on another pty, where the old one stood.
    rig.plug_new_base();
    let new = rig.base.clone();
    notify.wait("base up again", Duration::from_secs(10), |m| {
        status_says(m, "base up, laser up")
    });
    let t0 = Instant::now();
    loop {
        let st = new.state();
        let init = st.commands.iter().any(|c| {
            matches!(
                c,
                RflexCommand::MotSystemReportReq {
                    raw_period_us: 100_000,
                    ..
                }
            )
        }) && st.commands.contains(&RflexCommand::MotBrakeRelease);
        let driven = !st.brake_engaged && st.true_velocity.v_mps.abs() > 0.01;
        if init && driven {
            break;
        }
        drop(st);
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the new base is initialised (reports at 100 ms, brake released) and driven: {:?}",
            new.commands()
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // The laser's cable, briefly.
    rig.unplug_laser();
    let m = notify.wait("laser DOWN", Duration::from_secs(8), |m| {
        status_says(m, "laser DOWN")
    });
    assert!(m.contains("mode Stop("), "the robot is stopped: {m}");
    rig.plug_laser();
    notify.wait("laser up again", Duration::from_secs(10), |m| {
        status_says(m, "base up, laser up")
    });
    assert!(rig.laser.is_streaming(), "the laser streams again");

    // STATUS changes are sent at once: give mapping the time to go on
    // (checkpoints every second show it on disk).
    let t0 = Instant::now();
    while fusemap::io::checkpoint::read_poses(&out).map_or(0, |t| t.len()) <= before + 10 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "mapping goes on after the return; log:\n{}",
            log_of(&log)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    kill(&child, "-TERM");
    let status = wait_exit(&mut child, Duration::from_secs(10));
    assert!(status.success(), "{status:?}; log:\n{}", log_of(&log));
    let traj = fusemap::io::tum::read(&traj_path).expect("trajectory");
    assert!(
        traj.len() > before + 10,
        "mapping went on after the return: {before} -> {} poses",
        traj.len()
    );
    let (a, b) = (traj[before - 1].1, traj[traj.len() - 1].1);
    assert!(
        (b.x_m - a.x_m).hypot(b.y_m - a.y_m) > 0.1,
        "the estimate follows the robot after the return: {a:?} -> {b:?}"
    );
    let text = log_of(&log);
    assert!(text.contains("device down"), "logged: {text}");
    let _ = std::fs::remove_dir_all(&rig.dir);
}
