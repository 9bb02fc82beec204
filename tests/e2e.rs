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

fn kill(child: &Child, sig: &str) {
    Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .expect("kill");
}

#[test]
fn run_over_ptys_notifies_systemd_maps_and_stops_the_robot_on_sigterm() {
    let dir = std::env::temp_dir().join(format!("fusemap-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let dev = start_devices(&dir);
    let out = dir.join("maps");
    let cfg = dir.join("robot.toml");
    std::fs::write(
        &cfg,
        format!(
            "[base]\ndevice = \"{}\"\n[laser]\ndevice = \"{}\"\nbaud = 38400\n[output]\ndir = \"{}\"\ncheckpoint_interval_s = 2.0\n",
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

    let mut child = Command::new(env!("CARGO_BIN_EXE_fusemapd"))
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
    // Let it drive and map a little, past one checkpoint.
    std::thread::sleep(Duration::from_secs(3));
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
    for f in [
        "laser.pgm",
        "laser.yaml",
        "fused.pgm",
        "fused.yaml",
        "map.png",
        "trajectory.tum",
        "summary.json",
    ] {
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
