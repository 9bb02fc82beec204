//! The RFLEX driver: runs a [`Session`] over a byte link, the only layer
//! here with I/O.
//!
//! Owns reading into a buffer, feeding the frame decoder, stamping frames on
//! arrival, writing what the session asks for (with a write timeout, so a
//! wedged port cannot stall it), publishing with `try_send` (drops counted,
//! never blocking), logging every dropped frame and fault with counts, and
//! reopening a vanished port with exponential backoff (re-running init).
//! It never decides protocol timing: that is the session's job.

use std::future::Future;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::{Sender, TrySendError};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tracing::{debug, info, warn};

use super::frame::{DecoderStats, FrameDecoder};
use super::session::{Action, Event, Fault, Session, SessionConfig, SessionStats};
use crate::clock::Clock;
use crate::latest::LatestReceiver;
use crate::sample::{Stamp, VelocityCommand};
use crate::transport::Link;

/// The line rate every RFLEX driver uses.
pub const RFLEX_BAUD: u32 = 115_200;

/// How the driver treats its link.
#[derive(Clone, Debug, PartialEq)]
pub struct DriverConfig {
    pub session: SessionConfig,
    /// First wait before reopening a vanished port; doubles up to the max.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
    /// A write that does not finish in this time means the link is gone.
    pub write_timeout: Duration,
    /// Longest sleep between two looks at the command channel.
    pub poll_interval: Duration,
    /// Give up reopening after this many attempts in a row (`None`: never).
    pub max_reopen_attempts: Option<u32>,
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig {
            session: SessionConfig::default(),
            reconnect_min: Duration::from_millis(250),
            reconnect_max: Duration::from_secs(5),
            write_timeout: Duration::from_millis(500),
            poll_interval: Duration::from_millis(10),
            max_reopen_attempts: None,
        }
    }
}

/// Counters the driver shares with whoever supervises it.
#[derive(Debug, Default)]
pub struct DriverCounters {
    pub events_dropped: AtomicU64,
    pub frames_dropped: AtomicU64,
    pub bytes_skipped: AtomicU64,
    pub reconnects: AtomicU64,
    pub open_failures: AtomicU64,
}

/// The channels a driver publishes on and listens to.
pub struct DriverIo {
    /// Samples, readiness and faults.
    pub events: Sender<Event>,
    /// The newest velocity command from the control loop.
    pub commands: LatestReceiver<VelocityCommand>,
    /// Becomes `true` when the daemon shuts down.
    pub shutdown: watch::Receiver<bool>,
    pub clock: Arc<dyn Clock>,
    pub counters: Arc<DriverCounters>,
}

/// How one connection ended.
#[derive(Debug)]
pub enum LinkEnd {
    /// The shutdown sequence was sent.
    Shutdown,
    /// The link failed (read EOF or error, write error or timeout).
    Lost(io::Error),
}

/// What the driver reports when it returns.
#[derive(Clone, Copy, Debug, Default)]
pub struct DriverSummary {
    pub session: SessionStats,
    pub decoder: DecoderStats,
    pub reconnects: u64,
}

fn publish(io: &DriverIo, e: Event) {
    match io.events.try_send(e) {
        Ok(()) => {}
        Err(TrySendError::Full(_)) => {
            let n = io.counters.events_dropped.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                warn!(dropped = n, "rflex: event queue full, samples dropped");
            }
        }
        Err(TrySendError::Disconnected(_)) => {}
    }
}

pub use crate::shutdown::shutdown_requested;
use crate::shutdown::shutdown_signal;

fn timed_out(what: &str) -> io::Error {
    io::Error::new(io::ErrorKind::TimedOut, format!("{what} timed out"))
}

/// Runs the session over one open link until shutdown or link loss.
pub async fn run_link<L: Link>(
    link: &mut L,
    session: &mut Session,
    decoder: &mut FrameDecoder,
    cfg: &DriverConfig,
    io: &mut DriverIo,
) -> LinkEnd {
    let mut buf = [0u8; 512];
    let mut actions = Vec::with_capacity(16);
    decoder.reset();
    session.start(io.clock.now());
    let mut logged = decoder.stats();
    loop {
        let now = io.clock.now();
        if !session.is_stopping() && shutdown_requested(&io.shutdown) {
            session.begin_shutdown(now);
        }
        if let Some(cmd) = io.commands.take() {
            session.set_command(cmd, now);
        }
        session.poll(now, &mut actions);
        for a in actions.drain(..) {
            match a {
                Action::Send(bytes) => {
                    match tokio::time::timeout(cfg.write_timeout, link.write_all(&bytes)).await {
                        Ok(Ok(())) => {}
                        Ok(Err(e)) => return LinkEnd::Lost(e),
                        Err(_) => return LinkEnd::Lost(timed_out("write")),
                    }
                }
                Action::Publish(e) => {
                    log_event(&e);
                    publish(io, e);
                }
            }
        }
        if session.is_done() {
            let _ = tokio::time::timeout(cfg.write_timeout, link.flush()).await;
            return LinkEnd::Shutdown;
        }
        let wake = session.next_wakeup();
        let now = io.clock.now();
        let nap = Duration::from_nanos(u64::try_from(wake.0.saturating_sub(now.0)).unwrap_or(0))
            .min(cfg.poll_interval);
        tokio::select! {
            // Polled in order, not at random: simulated runs repeat exactly.
            biased;
            r = link.read(&mut buf) => match r {
                Ok(0) => return LinkEnd::Lost(io::Error::new(io::ErrorKind::UnexpectedEof, "port closed")),
                Ok(n) => {
                    let at = io.clock.now();
                    decoder.feed(&buf[..n], |r| match r {
                        Ok(f) => session.on_frame(&f, at, &mut actions),
                        Err(e) => debug!(error = %e, "rflex: frame dropped"),
                    });
                    logged = log_decoder(decoder.stats(), logged, &io.counters);
                }
                Err(e) => return LinkEnd::Lost(e),
            },
            _ = tokio::time::sleep(nap) => {}
            // Only wakes the loop; the check at its top acts on it.
            _ = shutdown_signal(&mut io.shutdown, !session.is_stopping()) => {}
        }
    }
}

fn log_decoder(now: DecoderStats, before: DecoderStats, counters: &DriverCounters) -> DecoderStats {
    let dropped = now.frames_dropped() - before.frames_dropped();
    let skipped = now.bytes_skipped - before.bytes_skipped;
    if dropped > 0 {
        counters
            .frames_dropped
            .fetch_add(dropped, Ordering::Relaxed);
        warn!(
            dropped_total = now.frames_dropped(),
            checksum = now.checksum_errors,
            length = now.length_errors,
            truncated = now.truncated,
            bad_escape = now.bad_escapes,
            "rflex: corrupt frames skipped"
        );
    }
    if skipped > 0 {
        counters.bytes_skipped.fetch_add(skipped, Ordering::Relaxed);
        debug!(
            skipped_total = now.bytes_skipped,
            "rflex: garbage between frames skipped"
        );
    }
    now
}

fn log_event(e: &Event) {
    match e {
        Event::Ready => info!("rflex: base initialised, odometry flowing"),
        Event::Recovered => info!("rflex: base reports again"),
        Event::Fault(Fault::Silent { silent_for }) => warn!(
            silent_ms = silent_for.as_millis() as u64,
            "rflex: base silent, re-running init"
        ),
        Event::Fault(Fault::OdometryJump { step_m, turn_rad }) => {
            warn!(
                step_m,
                turn_rad, "rflex: implausible odometry step rejected"
            )
        }
        Event::Fault(Fault::Disconnected { reason }) => warn!(%reason, "rflex: link lost"),
        _ => {}
    }
}

/// Runs the driver: opens the link with `open`, runs it, reopens it with
/// backoff when it vanishes, until shutdown.
///
/// `open` is called for each (re)connection, e.g. `|| async { open_serial(path, 115200) }`.
pub async fn run<L, F, Fut>(
    mut open: F,
    cfg: DriverConfig,
    mut io: DriverIo,
) -> io::Result<DriverSummary>
where
    L: Link,
    F: FnMut() -> Fut,
    Fut: Future<Output = io::Result<L>>,
{
    let mut session = Session::new(cfg.session.clone());
    let mut decoder = FrameDecoder::new();
    let mut backoff = cfg.reconnect_min;
    let mut failures = 0u32;
    let mut connected_once = false;
    let summary = |s: &Session, d: &FrameDecoder, c: &DriverCounters| DriverSummary {
        session: s.stats(),
        decoder: d.stats(),
        reconnects: c.reconnects.load(Ordering::Relaxed),
    };
    loop {
        if shutdown_requested(&io.shutdown) && !connected_once {
            return Ok(summary(&session, &decoder, &io.counters));
        }
        match open().await {
            Ok(mut link) => {
                if connected_once {
                    io.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                    info!(attempts = failures, "rflex: port reopened, re-running init");
                }
                connected_once = true;
                failures = 0;
                backoff = cfg.reconnect_min;
                match run_link(&mut link, &mut session, &mut decoder, &cfg, &mut io).await {
                    LinkEnd::Shutdown => return Ok(summary(&session, &decoder, &io.counters)),
                    LinkEnd::Lost(e) => {
                        let reason = e.to_string();
                        log_event(&Event::Fault(Fault::Disconnected {
                            reason: reason.clone(),
                        }));
                        publish(&io, Event::Fault(Fault::Disconnected { reason }));
                        if shutdown_requested(&io.shutdown) {
                            return Ok(summary(&session, &decoder, &io.counters));
                        }
                    }
                }
            }
            Err(e) => {
                failures += 1;
                io.counters.open_failures.fetch_add(1, Ordering::Relaxed);
                if failures == 1 || failures.is_power_of_two() {
                    warn!(attempt = failures, error = %e, "rflex: cannot open port, retrying");
                }
                if cfg.max_reopen_attempts.is_some_and(|m| failures >= m) {
                    return Err(e);
                }
                if shutdown_requested(&io.shutdown) {
                    return Ok(summary(&session, &decoder, &io.counters));
                }
            }
        }
        tokio::select! {
            // Polled in order, not at random: simulated runs repeat exactly.
            biased;
            _ = tokio::time::sleep(backoff) => {}
            _ = shutdown_signal(&mut io.shutdown, true) => {}
        }
        backoff = (backoff * 2).min(cfg.reconnect_max);
    }
}

/// Stamp helper for callers that need "now" on the driver's clock.
pub fn now(io: &DriverIo) -> Stamp {
    io.clock.now()
}
