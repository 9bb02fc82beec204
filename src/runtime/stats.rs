//! Loop timing: each fixed-rate loop measures its own period and work time.
//!
//! Owns the numbers the run summary and the watchdog need: ticks, overruns
//! (work longer than the period), skipped ticks (a late loop skips rather
//! than bursting), and work-time percentiles from a fixed-size histogram
//! ([`crate::stats::Histogram`]) over the whole run. Never reads a clock
//! itself: callers pass the times.

use std::time::Duration;

use serde::Serialize;

use crate::stats::Histogram;

/// Timing of one loop.
#[derive(Clone, Debug, Default)]
pub struct LoopStats {
    pub ticks: u64,
    pub overruns: u64,
    pub skipped_ticks: u64,
    pub max_work: Duration,
    work: Histogram,
}

/// What goes into `summary.json` for a loop.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LoopReport {
    pub ticks: u64,
    pub overruns: u64,
    pub skipped_ticks: u64,
    pub work_p50_ms: f64,
    pub work_p99_ms: f64,
    pub work_max_ms: f64,
}

impl LoopStats {
    /// Records one tick that did `work` within a loop of `period`.
    pub fn record(&mut self, work: Duration, period: Duration) {
        self.ticks += 1;
        if work > period {
            self.overruns += 1;
        }
        self.max_work = self.max_work.max(work);
        self.work.record(work);
    }

    /// Records ticks that were skipped because the loop ran late.
    pub fn skipped(&mut self, n: u64) {
        self.skipped_ticks += n;
    }

    /// Work-time percentile (0..=100) over all ticks, within 1/16.
    pub fn work_percentile(&self, p: f64) -> Duration {
        self.work.percentile(p)
    }

    pub fn report(&self) -> LoopReport {
        LoopReport {
            ticks: self.ticks,
            overruns: self.overruns,
            skipped_ticks: self.skipped_ticks,
            work_p50_ms: self.work_percentile(50.0).as_secs_f64() * 1e3,
            work_p99_ms: self.work_percentile(99.0).as_secs_f64() * 1e3,
            work_max_ms: self.max_work.as_secs_f64() * 1e3,
        }
    }
}

/// A fixed-rate schedule that skips missed ticks instead of bursting.
#[derive(Clone, Copy, Debug)]
pub struct Schedule {
    pub period: Duration,
    next_ns: i64,
}

impl Schedule {
    /// The first tick is one period after `start_ns`.
    pub fn new(period: Duration, start_ns: i64) -> Schedule {
        Schedule {
            period,
            next_ns: start_ns + period.as_nanos() as i64,
        }
    }

    /// The time of the next tick.
    pub fn next_ns(&self) -> i64 {
        self.next_ns
    }

    /// Called when the tick at `next_ns()` is served at `now_ns`; moves to
    /// the following tick and returns how many were skipped for lateness.
    pub fn advance(&mut self, now_ns: i64) -> u64 {
        let p = self.period.as_nanos().max(1) as i64;
        self.next_ns += p;
        let mut skipped = 0;
        if now_ns >= self.next_ns {
            let behind = (now_ns - self.next_ns) / p + 1;
            self.next_ns += behind * p;
            skipped = behind as u64;
        }
        skipped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overruns_and_percentiles_are_counted() {
        let mut s = LoopStats::default();
        let period = Duration::from_millis(50);
        for ms in 1..=100u64 {
            s.record(Duration::from_millis(ms), period);
        }
        assert_eq!(s.ticks, 100);
        assert_eq!(s.overruns, 50);
        let near = |got: Duration, want_ms: f64| {
            let g = got.as_secs_f64() * 1e3;
            g >= want_ms && g <= want_ms * (1.0 + 1.0 / 16.0)
        };
        assert!(
            near(s.work_percentile(50.0), 50.0),
            "{:?}",
            s.work_percentile(50.0)
        );
        assert!(
            near(s.work_percentile(99.0), 99.0),
            "{:?}",
            s.work_percentile(99.0)
        );
        assert_eq!(s.report().work_max_ms, 100.0);
    }

    #[test]
    fn a_late_loop_skips_ticks_instead_of_bursting() {
        let ms = 1_000_000i64;
        let mut sch = Schedule::new(Duration::from_millis(50), 0);
        assert_eq!(sch.next_ns(), 50 * ms);
        assert_eq!(sch.advance(51 * ms), 0);
        assert_eq!(sch.next_ns(), 100 * ms);
        // Served 170 ms late: ticks at 150 and 200 are gone, next is 250.
        assert_eq!(sch.advance(220 * ms), 2);
        assert_eq!(sch.next_ns(), 250 * ms);
    }
}
