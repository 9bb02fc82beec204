//! `fusemapd mock rflex --link PATH` as a user runs it: a subprocess whose
//! pty our own driver opens, initialises and drives; SIGTERM ends it and the
//! symlink goes away.

use std::process::Stdio;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::bounded;
use fusemap::hal::clock::MonotonicClock;
use fusemap::hal::driver::{self, DriverCounters};
use fusemap::hal::latest::latest;
use fusemap::hal::rflex::{DriverConfig, DriverIo, Event, Sample, BAUD};
use fusemap::hal::sample::VelocityCommand;
use fusemap::hal::transport::open_serial;

use crate::rig;

#[test]
fn mock_rflex_subprocess_serves_a_base_that_our_driver_drives() {
    let dir = rig::scratch("mockcli", "rflex");
    let link = dir.join("rflex");
    let mut child = rig::fusemapd()
        .args(["mock", "rflex", "--link"])
        .arg(&link)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start fusemapd mock rflex");
    let t0 = Instant::now();
    while std::fs::symlink_metadata(&link).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(10), "symlink appears");
        std::thread::sleep(Duration::from_millis(20));
    }

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let seen = rt.block_on(async {
        let (ev_tx, events) = bounded(4096);
        let (cmd, cmd_rx) = latest();
        let (shutdown, sd_rx) = tokio::sync::watch::channel(false);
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
            async move { open_serial(&p, BAUD) }
        };
        let drv = tokio::spawn(driver::run(open, DriverConfig::default(), io));
        let mut seen = vec![];
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        while !seen.iter().any(|e| matches!(e, Event::Up(_))) {
            assert!(
                tokio::time::Instant::now() < deadline,
                "ready in time: {seen:?}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
            seen.extend(events.try_iter());
        }
        for _ in 0..20 {
            cmd.send(VelocityCommand {
                v_mps: 0.4,
                omega_radps: 0.0,
            });
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        seen.extend(events.try_iter());
        shutdown.send(true).expect("driver alive");
        tokio::time::timeout(Duration::from_secs(5), drv)
            .await
            .expect("driver stops")
            .expect("no panic")
            .expect("clean stop");
        seen
    });
    let moved = seen.iter().rev().find_map(|e| match e {
        Event::Data(Sample::Odometry(o)) => Some(o.pose.x_m),
        _ => None,
    });
    assert!(
        moved.is_some_and(|x| x > 0.2),
        "the mock base moved forward: {moved:?}"
    );
    assert!(
        seen.iter()
            .any(|e| matches!(e, Event::Data(Sample::Sonar(_)))),
        "sonar sweeps arrive"
    );

    // SIGTERM: the mock exits cleanly and removes its symlink.
    rig::kill(&child, "-TERM");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "mock exits after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "exit status {status:?}");
    assert!(std::fs::symlink_metadata(&link).is_err(), "symlink removed");
    let _ = std::fs::remove_dir_all(&dir);
}
