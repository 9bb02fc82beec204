//! Reads scans from a SICK LMS 2xx for a few seconds, then stops it.
//!
//! `cargo run -p fusemap-hal --example lms -- /dev/ttyUSB0` talks to a real
//! scanner on that port (found at any of its rates, switched to 38400 baud,
//! back to 9600 on exit). Without a port it runs the mock LMS 291 on an
//! in-memory link, in a 10 m × 8 m room, so it works on any machine.

use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::bounded;
use fusemap_hal::clock::MonotonicClock;
use fusemap_hal::device::Event;
use fusemap_hal::driver::{self, DriverCounters};
use fusemap_hal::lms2xx::{self, BaudRate, MockLms, MockLmsConfig};
use fusemap_hal::transport::{open_serial, MemLink};
use fusemap_hal::world::{FixedPose, WallWorld};

fn main() -> std::io::Result<()> {
    let port = std::env::args().nth(1);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let (events_tx, events) = bounded(256);
        let (stop, stop_rx) = tokio::sync::watch::channel(false);
        let io = lms2xx::DriverIo {
            events: events_tx,
            commands: None,
            shutdown: stop_rx,
            clock: Arc::new(MonotonicClock::new()),
            counters: Arc::new(DriverCounters::default()),
        };
        let cfg = lms2xx::DriverConfig::default();
        let driver = match port {
            Some(path) => {
                println!("LMS on {path}");
                let open = move || {
                    let p = path.clone();
                    async move { open_serial(&p, 9600) }
                };
                tokio::spawn(driver::run(open, cfg, io))
            }
            None => {
                println!("no port given: a mock LMS 291 in a 10 m x 8 m room");
                let (host, device, _cut) = MemLink::pair(38_400);
                let mock = MockLms::new(
                    MockLmsConfig {
                        start_baud: BaudRate::B38400,
                        ..MockLmsConfig::default()
                    },
                    Arc::new(WallWorld::default_room()),
                    Arc::new(FixedPose::default()),
                );
                tokio::spawn(mock.run(device));
                let mut link = Some(host);
                let open = move || {
                    let l = link.take();
                    async move { l.ok_or_else(|| std::io::Error::other("the mock is gone")) }
                };
                tokio::spawn(driver::run(open, cfg, io))
            }
        };
        let until = tokio::time::Instant::now() + Duration::from_secs(8);
        let mut scans = 0;
        while tokio::time::Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(50)).await;
            for e in events.try_iter() {
                match e {
                    Event::Up(how) => println!("up: {how}"),
                    Event::Down(f) => println!("down: {f}"),
                    Event::Warning(f) => println!("warning: {f}"),
                    Event::Data(scan) => {
                        scans += 1;
                        if scans % 5 == 1 {
                            let ahead = scan.ranges_m[scan.len() / 2];
                            println!(
                                "scan {scans}: {} beams, {ahead:.3} m straight ahead, t = {:.3} s",
                                scan.len(),
                                scan.stamp.as_secs_f64()
                            );
                        }
                    }
                }
            }
        }
        let _ = stop.send(true);
        match driver.await {
            Ok(Ok(s)) => println!(
                "stopped (clean: {}): {} scans published, {} telegrams rejected",
                s.stopped_cleanly,
                s.session.stats().scans_published,
                s.session.decoder_stats().crc_errors
            ),
            Ok(Err(e)) => println!("driver failed: {e}"),
            Err(e) => println!("driver panicked: {e}"),
        }
        Ok(())
    })
}
