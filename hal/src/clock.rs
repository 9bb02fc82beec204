//! Clocks: where timestamps come from.
//!
//! Owns the [`Clock`] seam. Drivers stamp frames on arrival with it; the
//! daemon uses the monotonic clock on the robot and a simulated clock in
//! tests. `TokioClock` (feature `tokio`) follows tokio's clock, so tests with paused tokio
//! time get deterministic stamps. Nothing here sleeps.

use crate::sample::Stamp;

/// A source of the current time.
pub trait Clock: Send + Sync {
    /// The current time on this clock.
    fn now(&self) -> Stamp;
}

/// `std::time::Instant` since the clock was made.
#[derive(Clone, Copy, Debug)]
pub struct MonotonicClock {
    origin: std::time::Instant,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> MonotonicClock {
        MonotonicClock {
            origin: std::time::Instant::now(),
        }
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Stamp {
        Stamp(i64::try_from(self.origin.elapsed().as_nanos()).unwrap_or(i64::MAX))
    }
}

/// tokio's clock (pausable in tests) since the clock was made.
#[cfg(feature = "tokio")]
#[derive(Clone, Copy, Debug)]
pub struct TokioClock {
    origin: tokio::time::Instant,
}

#[cfg(feature = "tokio")]
impl TokioClock {
    /// Must be called inside a tokio runtime when time is paused.
    pub fn new() -> TokioClock {
        TokioClock {
            origin: tokio::time::Instant::now(),
        }
    }

    /// The tokio instant of a stamp on this clock.
    pub fn instant_of(&self, s: Stamp) -> tokio::time::Instant {
        self.origin + std::time::Duration::from_nanos(u64::try_from(s.0).unwrap_or(0))
    }
}

#[cfg(feature = "tokio")]
impl Default for TokioClock {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(feature = "tokio")]
impl Clock for TokioClock {
    fn now(&self) -> Stamp {
        Stamp(i64::try_from(self.origin.elapsed().as_nanos()).unwrap_or(i64::MAX))
    }
}
