//! The progress monitor: has the robot been getting anywhere?
//!
//! Owns one question, asked every control step while the robot means to
//! travel: over the last `window`, has it stayed within `radius_m` of
//! where it was at the window's start? Circling in front of a dead end,
//! dithering in a doorway, pushing against something the sensors do not
//! show all look like that; driving on, even round a small room, does not.
//! A "yes" is an event (counted, and the window starts again, so a second
//! event needs a second full window). Positions come from odometry: over a
//! few seconds its drift is centimetres, and it moves with the wheels
//! whatever the map does. It never reads a clock (time is the step's
//! `now`), never steers, and never does I/O.

use std::collections::VecDeque;
use std::time::Duration;

use fusemap_hal::sample::{Pose2, Stamp};

/// Positions are kept this often.
const SAMPLE: Duration = Duration::from_millis(250);

/// One monitor.
#[derive(Clone, Debug)]
pub struct ProgressMonitor {
    window: Duration,
    radius_m: f64,
    samples: VecDeque<(Stamp, f64, f64)>,
    events: u64,
}

impl ProgressMonitor {
    pub fn new(window: Duration, radius_m: f64) -> ProgressMonitor {
        ProgressMonitor {
            window,
            radius_m,
            samples: VecDeque::new(),
            events: 0,
        }
    }

    /// Events so far.
    pub fn events(&self) -> u64 {
        self.events
    }

    /// Forgets the window (the robot stands on purpose, or turns on the
    /// spot on purpose).
    pub fn reset(&mut self) {
        self.samples.clear();
    }

    /// One step while the robot means to travel; true when this step is an
    /// event.
    pub fn update(&mut self, now: Stamp, pose: &Pose2) -> bool {
        if self
            .samples
            .back()
            .is_some_and(|&(t, _, _)| now.since(t) < SAMPLE && now >= t)
        {
            return false;
        }
        if self.samples.back().is_some_and(|&(t, _, _)| now < t) {
            // Time went backwards: start again.
            self.samples.clear();
        }
        self.samples.push_back((now, pose.x_m, pose.y_m));
        while self
            .samples
            .get(1)
            .is_some_and(|&(t, _, _)| now.since(t) >= self.window)
        {
            self.samples.pop_front();
        }
        let Some(&(t0, x0, y0)) = self.samples.front() else {
            return false;
        };
        if now.since(t0) < self.window {
            return false;
        }
        let r2 = self.radius_m * self.radius_m;
        let stayed = self
            .samples
            .iter()
            .all(|&(_, x, y)| (x - x0).powi(2) + (y - y0).powi(2) <= r2);
        if stayed {
            self.events += 1;
            self.samples.clear();
        }
        stayed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(s: f64) -> Stamp {
        Stamp::from_secs_f64(s)
    }

    #[test]
    fn circling_on_the_spot_is_an_event_once_per_window() {
        let mut m = ProgressMonitor::new(Duration::from_secs(10), 0.5);
        let mut events = vec![];
        for i in 0..=1100 {
            let t = i as f64 * 0.05;
            // A circle of 0.2 m radius, once every 4 s.
            let a = t * std::f64::consts::PI / 2.0;
            if m.update(at(t), &Pose2::new(0.2 * a.cos(), 0.2 * a.sin(), a)) {
                events.push(t);
            }
        }
        assert_eq!(events.len(), 5, "{events:?}");
        assert!((events[0] - 10.0).abs() < 0.3, "{events:?}");
        assert_eq!(m.events(), 5);
    }

    #[test]
    fn driving_on_is_never_an_event_nor_is_a_short_stop() {
        let mut m = ProgressMonitor::new(Duration::from_secs(10), 0.5);
        for i in 0..2000 {
            let t = i as f64 * 0.05;
            // 15 s at 0.3 m/s, then 5 s standing, again and again.
            let x = 4.5 * (t / 20.0).floor() + 0.3 * (t % 20.0).min(15.0);
            assert!(!m.update(at(t), &Pose2::new(x, 0.0, 0.0)));
        }
        // Round a 6 m × 4 m room at 0.3 m/s: never within 0.5 m for 10 s.
        let mut m = ProgressMonitor::new(Duration::from_secs(10), 0.5);
        for i in 0..4000 {
            let t = i as f64 * 0.05;
            let s = (0.3 * t) % 20.0;
            let (x, y) = match s {
                s if s < 6.0 => (s, 0.0),
                s if s < 10.0 => (6.0, s - 6.0),
                s if s < 16.0 => (16.0 - s, 4.0),
                s => (0.0, 20.0 - s),
            };
            assert!(!m.update(at(t), &Pose2::new(x, y, 0.0)));
        }
    }

    #[test]
    fn a_reset_starts_the_window_again() {
        let mut m = ProgressMonitor::new(Duration::from_secs(10), 0.5);
        for i in 0..180 {
            assert!(!m.update(at(i as f64 * 0.05), &Pose2::IDENTITY));
        }
        m.reset();
        for i in 180..380 {
            assert!(!m.update(at(i as f64 * 0.05), &Pose2::IDENTITY));
        }
        assert!(m.update(at(19.5), &Pose2::IDENTITY));
    }
}
