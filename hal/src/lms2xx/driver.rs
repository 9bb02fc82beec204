//! The LMS 2xx driver: runs a [`Session`] over a byte link, the only layer
//! of `lms2xx` with I/O.
//!
//! Owns reading into a buffer, feeding the [`FrameDecoder`], telling it when
//! the line has been idle longer than the scanner's largest byte gap,
//! passing every event to the session with its arrival time on the daemon
//! [`Clock`] (the session subtracts the telegram's line time for the scan
//! stamp), carrying out the session's actions (write with a timeout, change
//! the link's rate with a flush and a decoder reset, publish), publishing
//! with `try_send` and counting drops, logging faults, NAKs and status
//! bytes with their meaning, and reopening a vanished port with exponential
//! backoff (the session then starts again from probing). It never decides
//! protocol timing or retries: that is the session's job. It never blocks
//! on the event channel. Implements `firmware-notes/lms291.md` §7 (the I/O
//! half) and §10 (driver).

use std::future::Future;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::{Sender, TrySendError};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tracing::{debug, info, warn};

use super::frame::{Event, FrameDecoder, FrameStats};
use super::message::{BaudRate, ScanVariant, INCORRECT_COMMAND_MEANING, NAK_MEANING};
use super::session::{Action, Fault, Session, SessionConfig, SessionStats};
use crate::clock::Clock;
use crate::sample::{LaserScan, Stamp};
use crate::transport::Link;

/// How the driver treats its link.
#[derive(Clone, Debug, PartialEq)]
pub struct DriverConfig {
    pub session: SessionConfig,
    /// Device address of the unit (replies come from 0x80 | address).
    pub unit_address: u8,
    /// First wait before reopening a vanished port; doubles up to the max.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
    /// A write that does not finish in this time means the link is gone.
    pub write_timeout: Duration,
    /// Line silence after which a half-received telegram is abandoned
    /// (the LMS leaves at most about 14 ms between bytes, notes §1).
    pub idle_gap: Duration,
    /// Give up reopening after this many failed opens in a row (`None`: never).
    pub max_reopen_attempts: Option<u32>,
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig {
            session: SessionConfig::default(),
            unit_address: 0,
            reconnect_min: Duration::from_millis(250),
            reconnect_max: Duration::from_secs(5),
            write_timeout: Duration::from_millis(500),
            idle_gap: Duration::from_millis(15),
            max_reopen_attempts: None,
        }
    }
}

/// Why the driver is unhappy.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LmsFault {
    /// Reported by the session, which has already chosen how to recover.
    #[error(transparent)]
    Session(#[from] Fault),
    #[error("LMS link lost: {reason}")]
    Disconnected { reason: String },
}

/// What the driver publishes.
#[derive(Clone, Debug, PartialEq)]
pub enum LmsEvent {
    /// Start-up finished: the unit streams at this rate and variant.
    Ready {
        baud: BaudRate,
        variant: ScanVariant,
    },
    Scan(LaserScan),
    Fault(LmsFault),
    /// Streaming again after a fault.
    Recovered,
}

/// Counters the driver shares with whoever supervises it.
#[derive(Debug, Default)]
pub struct DriverCounters {
    /// Events the channel had no room for.
    pub events_dropped: AtomicU64,
    /// Candidate telegrams rejected (CRC, length, truncated).
    pub telegrams_rejected: AtomicU64,
    pub bytes_skipped: AtomicU64,
    pub naks: AtomicU64,
    pub reconnects: AtomicU64,
    pub open_failures: AtomicU64,
}

/// The channels a driver publishes on and listens to.
pub struct DriverIo {
    pub events: Sender<LmsEvent>,
    /// Becomes `true` when the daemon shuts down.
    pub shutdown: watch::Receiver<bool>,
    pub clock: Arc<dyn Clock>,
    pub counters: Arc<DriverCounters>,
}

/// What the driver reports when it returns.
#[derive(Clone, Copy, Debug, Default)]
pub struct DriverSummary {
    pub session: SessionStats,
    pub decoder: FrameStats,
    pub reconnects: u64,
    /// The stop sequence finished (stream stopped, rate restored if asked).
    pub stopped_cleanly: bool,
}

/// How one connection ended.
#[derive(Debug)]
enum LinkEnd {
    /// The stop sequence ran to its end.
    Stopped,
    /// The link failed (read EOF or error, write error or timeout).
    Lost(io::Error),
}

pub use crate::shutdown::shutdown_requested;
use crate::shutdown::shutdown_signal;

fn publish(io: &DriverIo, e: LmsEvent) {
    match io.events.try_send(e) {
        Ok(()) => {}
        Err(TrySendError::Full(_)) => {
            let n = io.counters.events_dropped.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                warn!(dropped = n, "lms: event queue full, scans dropped");
            }
        }
        Err(TrySendError::Disconnected(_)) => {}
    }
}

/// The session's time axis: nanoseconds on the daemon clock.
fn session_time(s: Stamp) -> Duration {
    Duration::from_nanos(u64::try_from(s.0).unwrap_or(0))
}

fn log_fault(f: &LmsFault) {
    match f {
        LmsFault::Session(Fault::Nak { command, naks }) => {
            warn!(
                command = format!("{command:#04x}"),
                naks,
                meaning = NAK_MEANING,
                "lms: NAK"
            )
        }
        LmsFault::Session(Fault::Refused { command }) => warn!(
            command = format!("{command:#04x}"),
            meaning = INCORRECT_COMMAND_MEANING,
            "lms: command refused"
        ),
        LmsFault::Session(Fault::Status(s)) => warn!(status = %s, "lms: device status"),
        LmsFault::Session(Fault::NoDevice { .. }) => debug!(fault = %f, "lms"),
        other => warn!(fault = %other, "lms"),
    }
}

/// Per-connection bookkeeping for the events the session does not name.
struct Announce {
    ready_once: bool,
    degraded: bool,
    streaming: bool,
}

impl Announce {
    fn fault(&mut self, io: &DriverIo, f: LmsFault) {
        log_fault(&f);
        self.degraded = true;
        publish(io, LmsEvent::Fault(f));
    }

    /// Called after every batch of actions: says Ready or Recovered when
    /// the session has just entered streaming.
    fn check(&mut self, io: &DriverIo, session: &Session, cfg: &DriverConfig) {
        let now_streaming = session.is_streaming();
        if now_streaming && !self.streaming {
            let baud = session.baud();
            let variant = cfg.session.variant;
            if !self.ready_once {
                self.ready_once = true;
                info!(%baud, %variant, "lms: scanner initialised, streaming");
                publish(io, LmsEvent::Ready { baud, variant });
            } else if self.degraded {
                info!(%baud, "lms: streaming again");
                publish(io, LmsEvent::Recovered);
            }
            self.degraded = false;
        }
        self.streaming = now_streaming;
    }
}

struct Conn<'a, L> {
    link: &'a mut L,
    session: &'a mut Session,
    decoder: &'a mut FrameDecoder,
    cfg: &'a DriverConfig,
    io: &'a mut DriverIo,
    announce: &'a mut Announce,
}

impl<L: Link> Conn<'_, L> {
    /// Carries out `actions` in order; `Some` ends the connection.
    async fn apply(&mut self, actions: Vec<Action>) -> Option<LinkEnd> {
        for a in actions {
            match a {
                Action::Send(bytes) => {
                    match tokio::time::timeout(self.cfg.write_timeout, self.link.write_all(&bytes))
                        .await
                    {
                        Ok(Ok(())) => {}
                        Ok(Err(e)) => return Some(LinkEnd::Lost(e)),
                        Err(_) => {
                            return Some(LinkEnd::Lost(io::Error::new(
                                io::ErrorKind::TimedOut,
                                "write timed out",
                            )))
                        }
                    }
                }
                Action::SetBaud(bps) => {
                    // Contract with the session: bytes received at the old
                    // rate are garbage at the new one.
                    if let Err(e) = self.link.set_baud(bps) {
                        return Some(LinkEnd::Lost(e));
                    }
                    if let Err(e) = self.link.discard_input() {
                        return Some(LinkEnd::Lost(e));
                    }
                    self.decoder.reset();
                    debug!(bps, "lms: host line rate set");
                }
                Action::Publish(scan) => publish(self.io, LmsEvent::Scan(scan)),
                Action::Fault(f) => {
                    if matches!(f, Fault::Nak { .. }) {
                        self.io.counters.naks.fetch_add(1, Ordering::Relaxed);
                    }
                    self.announce.fault(self.io, LmsFault::Session(f));
                }
                Action::Wait(_) => {}
                Action::Stopped => {
                    let _ = tokio::time::timeout(self.cfg.write_timeout, self.link.flush()).await;
                    return Some(LinkEnd::Stopped);
                }
            }
        }
        self.announce.check(self.io, self.session, self.cfg);
        None
    }

    /// Hands every complete event in the decoder to the session.
    fn drain(&mut self, at: Duration, actions: &mut Vec<Action>) {
        while let Some(ev) = self.decoder.next_event() {
            if ev == Event::Nak {
                debug!(meaning = NAK_MEANING, "lms: NAK byte");
            }
            actions.extend(self.session.handle(&ev, at));
        }
    }

    async fn run(&mut self) -> LinkEnd {
        let mut buf = [0u8; 1024];
        let mut stopping = false;
        let mut last_rx: Option<Duration> = None;
        let mut logged = *self.decoder.stats();
        self.decoder.reset();
        let first = self.session.start(session_time(self.io.clock.now()));
        if let Some(end) = self.apply(first).await {
            return end;
        }
        loop {
            let now = session_time(self.io.clock.now());
            // Checked at the top of every turn: a signal that arrived while
            // the select was in another branch must not be missed.
            if !stopping && shutdown_requested(&self.io.shutdown) {
                stopping = true;
                let actions = self.session.shutdown(now);
                if let Some(end) = self.apply(actions).await {
                    return end;
                }
            }
            let mut wake = self.session.deadline();
            if let Some(t) = last_rx {
                let idle_at = t + self.cfg.idle_gap;
                wake = Some(wake.map_or(idle_at, |w| w.min(idle_at)));
            }
            let nap = wake
                .map(|w| w.saturating_sub(now))
                .unwrap_or(Duration::from_secs(1));
            let mut actions = Vec::new();
            tokio::select! {
                // Polled in order, not at random: simulated runs repeat exactly.
                biased;
                r = self.link.read(&mut buf) => match r {
                    Ok(0) => {
                        return LinkEnd::Lost(io::Error::new(
                            io::ErrorKind::UnexpectedEof,
                            "port closed",
                        ))
                    }
                    Ok(n) => {
                        let at = session_time(self.io.clock.now());
                        last_rx = Some(at);
                        let mut rest = &buf[..n];
                        while !rest.is_empty() {
                            let k = self.decoder.push(rest);
                            rest = &rest[k..];
                            self.drain(at, &mut actions);
                        }
                        logged = log_decoder(*self.decoder.stats(), logged, &self.io.counters);
                    }
                    Err(e) => return LinkEnd::Lost(e),
                },
                _ = tokio::time::sleep(nap) => {
                    let at = session_time(self.io.clock.now());
                    if last_rx.is_some_and(|t| at >= t + self.cfg.idle_gap) {
                        last_rx = None;
                        self.decoder.mark_idle();
                        self.drain(at, &mut actions);
                        logged = log_decoder(*self.decoder.stats(), logged, &self.io.counters);
                    }
                    actions.extend(self.session.tick(at));
                }
                // Only wakes the loop; the check at its top acts on it.
                _ = shutdown_signal(&mut self.io.shutdown, !stopping) => {}
            }
            if let Some(end) = self.apply(actions).await {
                return end;
            }
        }
    }
}

fn log_decoder(now: FrameStats, before: FrameStats, counters: &DriverCounters) -> FrameStats {
    let rejected = |s: &FrameStats| s.crc_errors + s.oversize + s.undersize + s.truncated;
    let dropped = rejected(&now).saturating_sub(rejected(&before));
    let skipped = now.bytes_skipped.saturating_sub(before.bytes_skipped);
    if dropped > 0 {
        counters
            .telegrams_rejected
            .fetch_add(dropped, Ordering::Relaxed);
        debug!(
            crc = now.crc_errors,
            oversize = now.oversize,
            truncated = now.truncated,
            "lms: corrupt telegram candidates skipped"
        );
    }
    if skipped > 0 {
        counters.bytes_skipped.fetch_add(skipped, Ordering::Relaxed);
    }
    now
}

/// Runs the driver: opens the link with `open`, runs the session on it,
/// reopens it with backoff when it vanishes, until shutdown.
///
/// `open` is called for each (re)connection, e.g.
/// `|| async { open_serial(path, 9600) }`; the session sets the rate.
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
    let mut decoder = FrameDecoder::for_replies(cfg.unit_address);
    let mut announce = Announce {
        ready_once: false,
        degraded: false,
        streaming: false,
    };
    let mut backoff = cfg.reconnect_min;
    let mut failures = 0u32;
    let mut connected_once = false;
    let summary = |s: &Session, d: &FrameDecoder, c: &DriverCounters, clean: bool| DriverSummary {
        session: *s.stats(),
        decoder: *d.stats(),
        reconnects: c.reconnects.load(Ordering::Relaxed),
        stopped_cleanly: clean,
    };
    loop {
        if shutdown_requested(&io.shutdown) {
            return Ok(summary(&session, &decoder, &io.counters, false));
        }
        match open().await {
            Ok(mut link) => {
                if connected_once {
                    io.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                    info!(attempts = failures, "lms: port reopened, probing again");
                }
                connected_once = true;
                failures = 0;
                backoff = cfg.reconnect_min;
                announce.streaming = false;
                let end = Conn {
                    link: &mut link,
                    session: &mut session,
                    decoder: &mut decoder,
                    cfg: &cfg,
                    io: &mut io,
                    announce: &mut announce,
                }
                .run()
                .await;
                match end {
                    LinkEnd::Stopped => return Ok(summary(&session, &decoder, &io.counters, true)),
                    LinkEnd::Lost(e) => {
                        announce.fault(
                            &io,
                            LmsFault::Disconnected {
                                reason: e.to_string(),
                            },
                        );
                        announce.streaming = false;
                        if shutdown_requested(&io.shutdown) {
                            return Ok(summary(&session, &decoder, &io.counters, false));
                        }
                    }
                }
            }
            Err(e) => {
                failures += 1;
                io.counters.open_failures.fetch_add(1, Ordering::Relaxed);
                if failures == 1 || failures.is_power_of_two() {
                    warn!(attempt = failures, error = %e, "lms: cannot open port, retrying");
                }
                if cfg.max_reopen_attempts.is_some_and(|m| failures >= m) {
                    return Err(e);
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
