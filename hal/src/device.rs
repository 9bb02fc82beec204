//! One shape for every device: the sans-IO [`Session`] trait, the
//! [`Action`]s a session asks of its link and the [`Event`]s it publishes.
//!
//! Owns the contract between a device's protocol state machine and the one
//! generic driver (`crate::driver`, the only code with I/O): the session is
//! started, fed the bytes that arrived with their arrival time, polled at a
//! time, asked for its next deadline, and told to begin shutting down; it
//! answers with actions (bytes to send, a line rate to set) and events
//! (device up, device down, a warning, a sample). It never does I/O, reads a
//! clock or sleeps, so every timeout of every device is unit-tested by
//! passing times. The time axis is [`Stamp`] on the daemon's clock, for
//! every device.

use std::collections::VecDeque;
use std::fmt;

use crate::sample::Stamp;

/// What a session asks the driver to do with the link, in order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Action {
    /// Write these bytes.
    Send(Vec<u8>),
    /// Set the host's line rate to this many bits per second and discard
    /// input not yet read: bytes received at the old rate are garbage at the
    /// new one. The session has already forgotten its own partial frame.
    SetBaud(u32),
}

/// What a driver publishes to the daemon: the same shape for every device.
///
/// `D` is the device's sample type, `F` its fault type.
#[derive(Clone, Debug, PartialEq)]
pub enum Event<D, F> {
    /// Initialised and delivering data, with a short description of how
    /// (line rate, variant, report periods).
    Up(String),
    /// Motion must stop: the device is unplugged, silent, stalled or failed.
    /// The session has already chosen how to recover.
    Down(F),
    /// Worth logging, but the data keeps flowing (a NAK, an unhealthy status
    /// byte, a rejected odometry step).
    Warning(F),
    /// A measurement.
    Data(D),
}

/// The event type of session `S`.
pub type EventOf<S> = Event<<S as Session>::Sample, <S as Session>::Fault>;

/// Counts every frame decoder keeps, in one shape for the driver's logs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Valid frames decoded.
    pub frames: u64,
    /// Frame candidates dropped (checksum, length, truncation, escapes).
    pub frames_rejected: u64,
    /// Bytes skipped while hunting for the start of a frame.
    pub bytes_skipped: u64,
}

/// A device's protocol as a state machine with time as an input.
///
/// A session is built from its configuration (`From<Config>`, which the
/// driver uses). The driver calls, in any order and as often as it likes: [`receive`]
/// with each chunk read from the link, [`command`] with the newest command,
/// [`poll`] at least by [`next_deadline`], then drains [`next_action`] and
/// [`next_event`] (actions in order). A session is created once and kept
/// across reconnections: [`start`] begins (again) from nothing known about
/// the device, [`link_lost`] tells it the link went away.
///
/// [`receive`]: Session::receive
/// [`command`]: Session::command
/// [`poll`]: Session::poll
/// [`next_deadline`]: Session::next_deadline
/// [`next_action`]: Session::next_action
/// [`next_event`]: Session::next_event
/// [`start`]: Session::start
/// [`link_lost`]: Session::link_lost
pub trait Session {
    /// What the daemon tells the device (a velocity; nothing for a sensor).
    type Command;
    /// What the device measures, in SI units with stamps.
    type Sample;
    /// What goes wrong, for `Down` and `Warning`.
    type Fault: fmt::Display;

    /// Begins (or, after a reconnection or a failure, begins again) the
    /// initialisation, knowing nothing about the device's state.
    fn start(&mut self, now: Stamp);
    /// Bytes read from the link, stamped when the read returned.
    fn receive(&mut self, bytes: &[u8], at: Stamp);
    /// The newest command from the daemon.
    fn command(&mut self, cmd: Self::Command, now: Stamp);
    /// Advances timers: sends what is due, detects timeouts and silence.
    fn poll(&mut self, now: Stamp);
    /// When [`poll`](Session::poll) must be called next at the latest.
    fn next_deadline(&self) -> Option<Stamp>;
    /// Begins the shutdown sequence from whatever state the session is in.
    fn begin_shutdown(&mut self, now: Stamp);
    /// True once the shutdown sequence has finished: the link may close.
    fn is_done(&self) -> bool;
    /// True when the session gave up (a refusal that retrying at once cannot
    /// fix); the driver calls [`start`](Session::start) again after a backoff.
    fn is_failed(&self) -> bool;
    /// The link failed (EOF, an error, a write timeout); the driver reopens it.
    fn link_lost(&mut self, reason: &str, now: Stamp);
    /// The queues the session fills.
    fn outbox(&mut self) -> &mut Outbox<Self::Sample, Self::Fault>;
    /// The decoder's counters in the common shape.
    fn link_stats(&self) -> LinkStats;

    /// The device's name in logs: unless a device says otherwise, the
    /// module its session lives in (`rflex`, `lms2xx`), read from the type's
    /// path (only ever shown to people, so its exact form does not matter).
    fn name() -> &'static str
    where
        Self: Sized,
    {
        let path = std::any::type_name::<Self>();
        path.split("::").nth(1).unwrap_or(path)
    }

    /// The next thing to do with the link.
    fn next_action(&mut self) -> Option<Action> {
        self.outbox().next_action()
    }

    /// The next event to publish.
    fn next_event(&mut self) -> Option<EventOf<Self>> {
        self.outbox().next_event()
    }
}

/// The queues a session fills and the driver drains: actions in order,
/// events in order.
#[derive(Debug)]
pub struct Outbox<D, F> {
    actions: VecDeque<Action>,
    events: VecDeque<Event<D, F>>,
    up: bool,
}

impl<D, F> Default for Outbox<D, F> {
    fn default() -> Self {
        Outbox {
            actions: VecDeque::new(),
            events: VecDeque::new(),
            up: false,
        }
    }
}

impl<D, F> Outbox<D, F> {
    /// Queues bytes to write.
    pub fn send(&mut self, bytes: Vec<u8>) {
        self.actions.push_back(Action::Send(bytes));
    }

    /// Queues a line-rate change.
    pub fn set_baud(&mut self, bps: u32) {
        self.actions.push_back(Action::SetBaud(bps));
    }

    /// Queues a sample.
    pub fn data(&mut self, d: D) {
        self.events.push_back(Event::Data(d));
    }

    /// Queues `Up` unless the device is already up.
    pub fn up(&mut self, description: impl FnOnce() -> String) {
        if !self.up {
            self.up = true;
            self.events.push_back(Event::Up(description()));
        }
    }

    /// Queues `Down`; the next [`up`](Self::up) is announced again.
    pub fn down(&mut self, fault: F) {
        self.up = false;
        self.events.push_back(Event::Down(fault));
    }

    /// Queues a warning.
    pub fn warn(&mut self, fault: F) {
        self.events.push_back(Event::Warning(fault));
    }

    /// True between an `Up` and the next `Down`.
    pub fn is_up(&self) -> bool {
        self.up
    }

    /// Drops queued actions (a new procedure replaces the old one's sends).
    pub fn clear_actions(&mut self) {
        self.actions.clear();
    }

    /// The next queued action.
    pub fn next_action(&mut self) -> Option<Action> {
        self.actions.pop_front()
    }

    /// The next queued event.
    pub fn next_event(&mut self) -> Option<Event<D, F>> {
        self.events.pop_front()
    }

    /// Queued actions and events (for bounds checks in tests).
    pub fn len(&self) -> usize {
        self.actions.len() + self.events.len()
    }

    /// True when nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn up_is_announced_once_until_the_next_down() {
        let mut o: Outbox<u8, &str> = Outbox::default();
        o.up(|| "a".into());
        o.up(|| "b".into());
        o.warn("w");
        o.down("d");
        o.up(|| "c".into());
        let got: Vec<_> = std::iter::from_fn(|| o.next_event()).collect();
        assert_eq!(
            got,
            vec![
                Event::Up("a".into()),
                Event::Warning("w"),
                Event::Down("d"),
                Event::Up("c".into())
            ]
        );
    }
}
