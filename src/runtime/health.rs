//! Heartbeats of the daemon's threads, for the watchdog and the safety stop.
//!
//! Owns one timestamp per thread (the clock's nanoseconds at its last tick),
//! kept in atomics so any thread can read them without locks. WATCHDOG=1 is
//! sent only while every beat is fresh; the control loop stops the robot when
//! the mapping loop's beat goes stale.

use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::time::Duration;

use crate::hal::sample::Stamp;

/// The threads that beat.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Beat {
    Io,
    Mapping,
    Control,
}

/// Shared heartbeats.
#[derive(Debug)]
pub struct Health {
    io: AtomicI64,
    mapping: AtomicI64,
    control: AtomicI64,
    /// Set by the mapping loop when it cannot go on (e.g. a panic caught).
    pub mapping_failed: AtomicBool,
    /// Set by the control loop once exploration is done and the robot
    /// stands at its end: the mapping loop writes a checkpoint at once.
    pub explored: AtomicBool,
}

impl Health {
    /// All beats start at `now`.
    pub fn new(now: Stamp) -> Health {
        Health {
            io: AtomicI64::new(now.0),
            mapping: AtomicI64::new(now.0),
            control: AtomicI64::new(now.0),
            mapping_failed: AtomicBool::new(false),
            explored: AtomicBool::new(false),
        }
    }

    fn slot(&self, b: Beat) -> &AtomicI64 {
        match b {
            Beat::Io => &self.io,
            Beat::Mapping => &self.mapping,
            Beat::Control => &self.control,
        }
    }

    pub fn beat(&self, b: Beat, now: Stamp) {
        self.slot(b).store(now.0, Ordering::Release);
    }

    /// How long since `b` last beat.
    pub fn age(&self, b: Beat, now: Stamp) -> Duration {
        now.since(Stamp(self.slot(b).load(Ordering::Acquire)))
    }

    /// True when every thread beat within `limit`.
    pub fn all_fresh(&self, now: Stamp, limit: Duration) -> bool {
        [Beat::Io, Beat::Mapping, Beat::Control]
            .iter()
            .all(|&b| self.age(b, now) <= limit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_beats_are_seen() {
        let ms = |m: i64| Stamp(m * 1_000_000);
        let h = Health::new(ms(0));
        h.beat(Beat::Io, ms(100));
        h.beat(Beat::Control, ms(100));
        assert!(
            !h.all_fresh(ms(150), Duration::from_millis(100)),
            "mapping last beat at 0"
        );
        h.beat(Beat::Mapping, ms(140));
        assert!(h.all_fresh(ms(150), Duration::from_millis(100)));
        assert_eq!(h.age(Beat::Mapping, ms(150)), Duration::from_millis(10));
    }
}
