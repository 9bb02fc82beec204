//! Drives an RFLEX base (Magellan Pro) forward for two seconds and prints
//! its odometry and sonar, then stops it and sets the brake.
//!
//! `cargo run -p fusemap-hal --example rflex -- /dev/ttyUSB1` talks to a
//! real base on that port at 115 200 baud: **it moves**, at 0.2 m/s, so give
//! it room. Without a port it runs the mock base on an in-memory link.

use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::bounded;
use fusemap_hal::clock::MonotonicClock;
use fusemap_hal::device::Event;
use fusemap_hal::driver::{self, DriverCounters};
use fusemap_hal::latest::latest;
use fusemap_hal::rflex::{self, MockBase, MockBaseConfig, Sample};
use fusemap_hal::sample::VelocityCommand;
use fusemap_hal::transport::{open_serial, MemLink};
use fusemap_hal::world::WallWorld;

fn main() -> std::io::Result<()> {
    let port = std::env::args().nth(1);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let (events_tx, events) = bounded(1024);
        let (command, commands) = latest();
        let (stop, stop_rx) = tokio::sync::watch::channel(false);
        let io = rflex::DriverIo {
            events: events_tx,
            commands: Some(commands),
            shutdown: stop_rx,
            clock: Arc::new(MonotonicClock::new()),
            counters: Arc::new(DriverCounters::default()),
        };
        let cfg = rflex::DriverConfig::default();
        let driver = match port {
            Some(path) => {
                println!("RFLEX base on {path}");
                let open = move || {
                    let p = path.clone();
                    async move { open_serial(&p, rflex::BAUD) }
                };
                tokio::spawn(driver::run(open, cfg, io))
            }
            None => {
                println!("no port given: a mock Magellan Pro in a 10 m x 8 m room");
                let (host, device, _cut) = MemLink::pair(rflex::BAUD);
                let mock = MockBase::new(
                    MockBaseConfig::default(),
                    Arc::new(WallWorld::default_room()),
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
        let mut up = false;
        let mut driving = 0;
        let mut odometry = 0;
        let give_up = tokio::time::Instant::now() + Duration::from_secs(15);
        while driving < 60 && tokio::time::Instant::now() < give_up {
            tokio::time::sleep(Duration::from_millis(50)).await;
            if up {
                // The base stops by itself when commands go stale, so the
                // command is repeated while it should move.
                let v = if driving < 40 { 0.2 } else { 0.0 };
                command.send(VelocityCommand {
                    v_mps: v,
                    omega_radps: 0.0,
                });
                driving += 1;
            }
            for e in events.try_iter() {
                match e {
                    Event::Up(how) => {
                        println!("up: {how}");
                        up = true;
                    }
                    Event::Down(f) => println!("down: {f}"),
                    Event::Warning(f) => println!("warning: {f}"),
                    Event::Data(Sample::Odometry(o)) => {
                        odometry += 1;
                        if odometry % 5 == 0 {
                            println!(
                                "odometry: x {:.3} m, y {:.3} m, heading {:.3} rad, {:.2} m/s",
                                o.pose.x_m, o.pose.y_m, o.pose.theta_rad, o.v_mps
                            );
                        }
                    }
                    Event::Data(Sample::Sonar(s)) if s.readings.len() >= 16 => {
                        let nearest = s
                            .readings
                            .iter()
                            .map(|r| r.range_m)
                            .fold(f32::INFINITY, f32::min);
                        println!("sonar sweep: nearest echo {nearest:.2} m");
                    }
                    Event::Data(Sample::Battery(b)) => println!("battery: {:.1} V", b.volts),
                    Event::Data(_) => {}
                }
            }
        }
        let _ = stop.send(true);
        match driver.await {
            Ok(Ok(s)) => println!(
                "stopped and braked: {} odometry samples, {} frames dropped",
                s.session.stats().odometry_published,
                s.session.decoder_stats().frames_dropped()
            ),
            Ok(Err(e)) => println!("driver failed: {e}"),
            Err(e) => println!("driver panicked: {e}"),
        }
        Ok(())
    })
}
