//! A short history of odometry, to look up the robot's odometry pose at the
//! stamp of a scan or a sonar reading.
//!
//! Owns interpolation between odometry samples (linear in x, y, shortest arc
//! in θ) and a bounded memory (oldest samples dropped). Never extrapolates
//! more than a configured horizon: beyond it the answer is "unknown".

use std::collections::VecDeque;

use crate::hal::sample::{wrap_angle, Odometry, Pose2, Stamp};

#[derive(Clone, Debug)]
pub struct OdomBuffer {
    samples: VecDeque<Odometry>,
    capacity: usize,
    /// How far past the newest sample a lookup may extrapolate, ns.
    horizon_ns: i64,
}

impl OdomBuffer {
    pub fn new(capacity: usize, horizon_ns: i64) -> OdomBuffer {
        OdomBuffer {
            samples: VecDeque::with_capacity(capacity),
            capacity: capacity.max(2),
            horizon_ns,
        }
    }

    /// Adds a sample; samples out of time order are ignored.
    pub fn push(&mut self, o: Odometry) {
        if self.samples.back().is_some_and(|b| o.stamp <= b.stamp) {
            return;
        }
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(o);
    }

    pub fn newest(&self) -> Option<&Odometry> {
        self.samples.back()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The odometry pose at `t`: interpolated inside the history, held or
    /// extrapolated with the last velocity up to the horizon past it.
    pub fn pose_at(&self, t: Stamp) -> Option<Pose2> {
        let first = self.samples.front()?;
        let last = self.samples.back()?;
        if t <= first.stamp {
            return (first.stamp.0 - t.0 <= self.horizon_ns).then_some(first.pose);
        }
        if t >= last.stamp {
            let dt = t.secs_since(last.stamp);
            if t.0 - last.stamp.0 > self.horizon_ns {
                return None;
            }
            let p = last.pose;
            let th = p.theta_rad + 0.5 * last.omega_radps * dt;
            return Some(Pose2::new(
                p.x_m + last.v_mps * dt * th.cos(),
                p.y_m + last.v_mps * dt * th.sin(),
                wrap_angle(p.theta_rad + last.omega_radps * dt),
            ));
        }
        let i = self.samples.partition_point(|s| s.stamp <= t);
        let (a, b) = (&self.samples[i - 1], &self.samples[i]);
        Some(
            a.pose
                .lerp(&b.pose, t.secs_since(a.stamp) / b.stamp.secs_since(a.stamp)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn odo(t_ms: i64, x: f64, th: f64, v: f64) -> Odometry {
        Odometry {
            stamp: Stamp(t_ms * 1_000_000),
            pose: Pose2::new(x, 0.0, th),
            v_mps: v,
            omega_radps: 0.0,
        }
    }

    #[test]
    fn interpolates_inside_and_extrapolates_to_the_horizon() {
        let mut b = OdomBuffer::new(8, 200_000_000);
        b.push(odo(0, 0.0, 3.0, 1.0));
        b.push(odo(100, 0.1, -3.0, 1.0));
        let p = b.pose_at(Stamp(50_000_000)).expect("inside");
        assert!((p.x_m - 0.05).abs() < 1e-9);
        // Shortest arc from 3.0 to −3.0 passes through π.
        assert!(
            (p.theta_rad.abs() - std::f64::consts::PI).abs() < 0.01,
            "{}",
            p.theta_rad
        );
        let q = b.pose_at(Stamp(150_000_000)).expect("within horizon");
        // 50 ms at 1 m/s along heading −3.0 rad.
        assert!((q.x_m - (0.1 + 0.05 * (-3f64).cos())).abs() < 1e-9, "{q:?}");
        assert!(b.pose_at(Stamp(400_000_000)).is_none());
    }

    #[test]
    fn capacity_bounds_memory_and_out_of_order_is_ignored() {
        let mut b = OdomBuffer::new(3, 0);
        for t in 0..10 {
            b.push(odo(t * 10, t as f64, 0.0, 0.0));
        }
        b.push(odo(5, 99.0, 0.0, 0.0));
        assert_eq!(b.samples.len(), 3);
        assert_eq!(b.newest().map(|o| o.pose.x_m), Some(9.0));
    }
}
