//! Rigs the library's unit tests share (compiled for tests only): one home
//! for what several modules' tests build the same way.

use crate::hal::sample::Pose2;

/// Every `every`-th of `points` (world frame) as a sensor standing at
/// `pose` sees them: in the pose's own frame.
pub fn seen_from(points: &[(f64, f64)], pose: &Pose2, every: usize) -> Vec<(f64, f64)> {
    let inv = pose.inverse();
    points
        .iter()
        .step_by(every.max(1))
        .map(|&(x, y)| inv.transform_point(x, y))
        .collect()
}
