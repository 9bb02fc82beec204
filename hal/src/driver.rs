//! The one driver: runs any device's [`Session`] over a [`Link`], the only
//! code in the HAL that does I/O.
//!
//! Owns, for every device alike: opening the link (through a caller's
//! `open`, so a serial port, a pty or an in-memory link all work), reading
//! into a buffer and handing each chunk to the session stamped on arrival
//! by the daemon [`Clock`], waking the session by its deadline, carrying out
//! its actions (a write with a timeout, so a wedged port cannot stall the
//! loop; a line-rate change with the unread input discarded), passing it
//! the newest command, publishing its events with `try_send` (never
//! blocking; drops counted), logging every event and the decoder's drops,
//! reopening a vanished port with exponential backoff, starting a failed
//! session again after the same backoff (a refusal that will not fix itself
//! at once may fix itself later: a unit reconfigured, a cable reseated), and
//! running the session's shutdown sequence when the shutdown watch says so,
//! whatever state the session is in. The backoff resets when the device
//! comes up. It never
//! decides protocol timing, retries or recovery: that is each session's
//! job. Every `select!` is biased, so runs on paused tokio time repeat
//! exactly.

use std::future::Future;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crossbeam_channel::{Sender, TrySendError};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tracing::{debug, info, warn};

use crate::clock::Clock;
use crate::device::{Action, Event, EventOf, LinkStats, Session};
use crate::latest::LatestReceiver;
use crate::sample::Stamp;
use crate::shutdown::{shutdown_requested, shutdown_signal};
use crate::transport::Link;

/// How the driver treats its link, plus the session's own configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct DriverConfig<C> {
    /// What the session is built with.
    pub session: C,
    /// First wait before reopening a vanished port; doubles up to the max.
    pub reconnect_min: Duration,
    /// Longest wait between two reopen attempts.
    pub reconnect_max: Duration,
    /// A write that does not finish in this time means the link is gone.
    pub write_timeout: Duration,
    /// Longest sleep between two looks at the command channel (only when
    /// the driver has one).
    pub command_poll: Duration,
    /// Give up reopening after this many failed opens in a row (`None`: never).
    pub max_reopen_attempts: Option<u32>,
}

impl<C: Default> Default for DriverConfig<C> {
    fn default() -> Self {
        DriverConfig {
            session: C::default(),
            reconnect_min: Duration::from_millis(250),
            reconnect_max: Duration::from_secs(5),
            write_timeout: Duration::from_millis(500),
            command_poll: Duration::from_millis(10),
            max_reopen_attempts: None,
        }
    }
}

/// Counters the driver shares with whoever supervises it.
#[derive(Debug, Default)]
pub struct DriverCounters {
    /// Events the channel had no room for.
    pub events_dropped: AtomicU64,
    /// Frame candidates the decoder rejected (checksum, length, truncation).
    pub frames_rejected: AtomicU64,
    /// Bytes skipped between frames.
    pub bytes_skipped: AtomicU64,
    /// Successful reopens after the first open.
    pub reconnects: AtomicU64,
    /// Opens that failed.
    pub open_failures: AtomicU64,
    /// Failed sessions started again after a backoff.
    pub restarts: AtomicU64,
}

/// The channels a driver publishes on and listens to.
pub struct DriverIo<S: Session> {
    /// Up, down, warnings and samples.
    pub events: Sender<EventOf<S>>,
    /// The newest command for the device, if it takes commands.
    pub commands: Option<LatestReceiver<S::Command>>,
    /// Becomes `true` when the daemon shuts down.
    pub shutdown: watch::Receiver<bool>,
    /// Where arrival stamps come from.
    pub clock: Arc<dyn Clock>,
    /// Shared counters.
    pub counters: Arc<DriverCounters>,
}

/// What the driver reports when it returns.
#[derive(Debug)]
pub struct DriverSummary<S> {
    /// The session as it ended: its counters, its decoder's, its state.
    pub session: S,
    /// Successful reopens after the first open.
    pub reconnects: u64,
    /// The shutdown sequence ran to its end.
    pub stopped_cleanly: bool,
}

/// How one connection ended.
#[derive(Debug)]
enum End {
    /// The shutdown sequence ran to its end.
    Stopped,
    /// The link failed (read EOF or error, write error or timeout).
    Lost(io::Error),
}

/// Waits that double from `min` up to `max`.
#[derive(Clone, Copy, Debug)]
struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    fn new(min: Duration, max: Duration) -> Backoff {
        Backoff {
            min,
            max,
            next: min,
        }
    }

    /// The wait to use now; the following one is twice as long.
    fn next(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max.max(self.min));
        d
    }

    fn reset(&mut self) {
        self.next = self.min;
    }
}

/// Runs the driver: opens the link with `open`, runs the session on it,
/// reopens it with backoff when it vanishes, until shutdown.
///
/// `open` is called for each (re)connection, e.g.
/// `|| async { open_serial(path, 9600) }`; a session that needs another
/// rate sets it. Returns the open error once `max_reopen_attempts` opens in
/// a row have failed.
pub async fn run<S, C, L, F, Fut>(
    mut open: F,
    cfg: DriverConfig<C>,
    mut io: DriverIo<S>,
) -> io::Result<DriverSummary<S>>
where
    S: Session + From<C>,
    C: Clone,
    L: Link,
    F: FnMut() -> Fut,
    Fut: Future<Output = io::Result<L>>,
{
    let mut session = S::from(cfg.session.clone());
    let mut backoff = Backoff::new(cfg.reconnect_min, cfg.reconnect_max);
    let mut failures = 0u32;
    let mut connected_once = false;
    let summary = |session: S, c: &DriverCounters, clean: bool| DriverSummary {
        session,
        reconnects: c.reconnects.load(Ordering::Relaxed),
        stopped_cleanly: clean,
    };
    loop {
        // A device that was connected gets one more open at shutdown, so a
        // port that came back just then still hears the stop sequence.
        if shutdown_requested(&io.shutdown) && !connected_once {
            return Ok(summary(session, &io.counters, false));
        }
        match open().await {
            Ok(mut link) => {
                if connected_once {
                    io.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                    info!(
                        device = S::name(),
                        attempts = failures,
                        "port reopened, initialising again"
                    );
                }
                connected_once = true;
                failures = 0;
                backoff.reset();
                let logged = session.link_stats();
                let end = Conn {
                    link: &mut link,
                    session: &mut session,
                    cfg: &cfg,
                    io: &mut io,
                    backoff: &mut backoff,
                    logged,
                }
                .run()
                .await;
                match end {
                    End::Stopped => return Ok(summary(session, &io.counters, true)),
                    End::Lost(e) => {
                        session.link_lost(&e.to_string(), io.clock.now());
                        if publish_events(&mut session, &io) {
                            backoff.reset();
                        }
                        if shutdown_requested(&io.shutdown) {
                            return Ok(summary(session, &io.counters, false));
                        }
                    }
                }
            }
            Err(e) => {
                failures += 1;
                io.counters.open_failures.fetch_add(1, Ordering::Relaxed);
                if failures == 1 || failures.is_power_of_two() {
                    warn!(device = S::name(), attempt = failures, error = %e, "cannot open port, retrying");
                }
                if cfg.max_reopen_attempts.is_some_and(|m| failures >= m) {
                    return Err(e);
                }
                if shutdown_requested(&io.shutdown) {
                    return Ok(summary(session, &io.counters, false));
                }
            }
        }
        tokio::select! {
            // Polled in order, not at random: simulated runs repeat exactly.
            biased;
            _ = tokio::time::sleep(backoff.next()) => {}
            _ = shutdown_signal(&mut io.shutdown, true) => {}
        }
    }
}

/// Publishes every queued event: logged, sent with `try_send`, drops
/// counted. True when one of them was `Up`.
fn publish_events<S: Session>(session: &mut S, io: &DriverIo<S>) -> bool {
    let mut up = false;
    while let Some(e) = session.next_event() {
        match &e {
            Event::Up(how) => {
                up = true;
                info!(device = S::name(), %how, "device up")
            }
            Event::Down(f) => warn!(device = S::name(), fault = %f, "device down"),
            Event::Warning(f) => warn!(device = S::name(), fault = %f, "device warning"),
            Event::Data(_) => {}
        }
        match io.events.try_send(e) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                let n = io.counters.events_dropped.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    warn!(
                        device = S::name(),
                        dropped = n,
                        "event queue full, events dropped"
                    );
                }
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }
    up
}

fn timed_out(what: &str) -> io::Error {
    io::Error::new(io::ErrorKind::TimedOut, format!("{what} timed out"))
}

/// One open link and the session running on it.
struct Conn<'a, S: Session, C, L> {
    link: &'a mut L,
    session: &'a mut S,
    cfg: &'a DriverConfig<C>,
    io: &'a mut DriverIo<S>,
    backoff: &'a mut Backoff,
    logged: LinkStats,
}

impl<S: Session, C, L: Link> Conn<'_, S, C, L> {
    async fn run(&mut self) -> End {
        let mut buf = [0u8; 1024];
        let mut stopping = false;
        let mut retry_at: Option<Stamp> = None;
        self.session.start(self.io.clock.now());
        loop {
            let now = self.io.clock.now();
            // Checked at the top of every turn: a signal that arrived while
            // the select was in another branch must not be missed.
            if !stopping && shutdown_requested(&self.io.shutdown) {
                stopping = true;
                self.session.begin_shutdown(now);
            }
            if let Some(cmd) = self.io.commands.as_ref().and_then(LatestReceiver::take) {
                self.session.command(cmd, now);
            }
            if let Some(end) = self.take_pending(&mut buf).await {
                return end;
            }
            let now = self.io.clock.now();
            self.session.poll(now);
            if let Some(end) = self.carry_out().await {
                return end;
            }
            if publish_events(self.session, self.io) {
                self.backoff.reset();
            }
            self.log_link_stats();
            if self.session.is_done() {
                let _ = tokio::time::timeout(self.cfg.write_timeout, self.link.flush()).await;
                return End::Stopped;
            }
            let now = self.io.clock.now();
            if !stopping && self.session.is_failed() {
                let at = *retry_at.get_or_insert_with(|| {
                    let wait = self.backoff.next();
                    info!(
                        device = S::name(),
                        wait_ms = wait.as_millis() as u64,
                        "session failed; starting again after a pause"
                    );
                    now.plus(wait)
                });
                if now >= at {
                    retry_at = None;
                    self.io.counters.restarts.fetch_add(1, Ordering::Relaxed);
                    self.session.start(now);
                    continue;
                }
            } else {
                retry_at = None;
            }
            let cap = if self.io.commands.is_some() {
                self.cfg.command_poll
            } else {
                Duration::from_secs(1)
            };
            let wake = [self.session.next_deadline(), retry_at]
                .into_iter()
                .flatten()
                .min();
            let nap = wake.map_or(cap, |d| d.since(now).min(cap));
            tokio::select! {
                // Polled in order, not at random: simulated runs repeat exactly.
                biased;
                r = self.link.read(&mut buf) => {
                    if let Some(end) = self.received(r, &buf) {
                        return end;
                    }
                }
                _ = tokio::time::sleep(nap) => {}
                // Only wakes the loop; the check at its top acts on it.
                _ = shutdown_signal(&mut self.io.shutdown, !stopping) => {}
            }
        }
    }

    /// Hands a read's bytes to the session, stamped now; `Some` ends the
    /// connection (EOF or an error).
    fn received(&mut self, r: io::Result<usize>, buf: &[u8]) -> Option<End> {
        match r {
            Ok(0) => Some(End::Lost(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "port closed",
            ))),
            Ok(n) => {
                let at = self.io.clock.now();
                self.session.receive(&buf[..n], at);
                None
            }
            Err(e) => Some(End::Lost(e)),
        }
    }

    /// Reads whatever has arrived without waiting for more. A loop delayed
    /// by a busy machine must hand its bytes over before the session's
    /// timers run, or a silence that was only this loop's delay would look
    /// like an idle line (and cut a telegram in two).
    async fn take_pending(&mut self, buf: &mut [u8]) -> Option<End> {
        // Bounded: a link that never runs dry still lets the timers run.
        for _ in 0..64 {
            tokio::select! {
                biased;
                r = self.link.read(buf) => {
                    if let Some(end) = self.received(r, buf) {
                        return Some(end);
                    }
                }
                _ = std::future::ready(()) => return None,
            }
        }
        None
    }

    /// Carries out the session's actions in order; `Some` ends the connection.
    async fn carry_out(&mut self) -> Option<End> {
        while let Some(a) = self.session.next_action() {
            match a {
                Action::Send(bytes) => {
                    match tokio::time::timeout(self.cfg.write_timeout, self.link.write_all(&bytes))
                        .await
                    {
                        Ok(Ok(())) => {}
                        Ok(Err(e)) => return Some(End::Lost(e)),
                        Err(_) => return Some(End::Lost(timed_out("write"))),
                    }
                }
                Action::SetBaud(bps) => {
                    // Contract with the session: bytes received at the old
                    // rate are garbage at the new one.
                    if let Err(e) = self.link.set_baud(bps) {
                        return Some(End::Lost(e));
                    }
                    if let Err(e) = self.link.discard_input() {
                        return Some(End::Lost(e));
                    }
                    debug!(device = S::name(), bps, "host line rate set");
                }
            }
        }
        None
    }

    /// Adds what the decoder dropped since the last look to the counters.
    fn log_link_stats(&mut self) {
        let now = self.session.link_stats();
        let before = std::mem::replace(&mut self.logged, now);
        let rejected = now.frames_rejected.saturating_sub(before.frames_rejected);
        let skipped = now.bytes_skipped.saturating_sub(before.bytes_skipped);
        if rejected > 0 {
            self.io
                .counters
                .frames_rejected
                .fetch_add(rejected, Ordering::Relaxed);
            // Every doubling of the total is a warning; the rest is detail.
            let bits = |x: u64| u64::BITS - x.leading_zeros();
            if bits(now.frames_rejected) != bits(before.frames_rejected) {
                warn!(
                    device = S::name(),
                    rejected_total = now.frames_rejected,
                    "corrupt frames skipped"
                );
            } else {
                debug!(
                    device = S::name(),
                    rejected_total = now.frames_rejected,
                    "corrupt frames skipped"
                );
            }
        }
        if skipped > 0 {
            self.io
                .counters
                .bytes_skipped
                .fetch_add(skipped, Ordering::Relaxed);
            debug!(
                device = S::name(),
                skipped_total = now.bytes_skipped,
                "garbage between frames skipped"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_the_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(250), Duration::from_secs(1));
        let waits: Vec<_> = (0..4).map(|_| b.next().as_millis()).collect();
        assert_eq!(waits, vec![250, 500, 1000, 1000]);
        b.reset();
        assert_eq!(b.next(), Duration::from_millis(250));
    }
}
