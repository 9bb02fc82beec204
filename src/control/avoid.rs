//! Obstacle avoidance all around the robot (`docs/model.md`, "Fuzzy wall follower":
//! avoidance checks all around with laser and sonar, sonar first).
//!
//! Owns two decisions from the newest [`RangeView`]: how much the follower
//! must slow down for what is ahead, and when to take over from it (anything
//! nearer than `safety_distance_m`) with a command that turns away. "Sonar
//! first" is built into the view: a sonar echo marks its whole 30° cone at its
//! range, so wherever a sonar hears something nearer than the laser sees (a
//! glass door, a table below the laser's plane) the sonar's range wins the
//! minimum, and the laser can never clear it. It must never read sensors or
//! time itself, nor apply acceleration limits (that is `safety`).

use std::f64::consts::FRAC_PI_2;

use fusemap_hal::sample::VelocityCommand;

use super::ranges::{Polar, RangeView};

/// How far past the safety distance the nearest obstacle must be before the
/// follower gets control back, so the hand-over does not chatter.
pub const RELEASE_MARGIN_M: f64 = 0.05;

/// Half-width of the cone ahead in which obstacles slow the follower.
const SLOW_CONE_HALF_RAD: f64 = 60.0 * std::f64::consts::PI / 180.0;

/// The follower never slows below this fraction of its speed for an obstacle
/// that is not yet inside the safety distance, so it can creep past.
const MIN_SPEED_SCALE: f64 = 0.2;

/// Forward speed while avoiding something beside or behind the robot.
const AVOID_CREEP_MPS: f64 = 0.08;

/// Distances avoidance works with, metres from the robot's centre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AvoidParams {
    pub robot_radius_m: f64,
    pub safety_distance_m: f64,
    pub slow_distance_m: f64,
    /// Turn rate when something touches the robot's outline.
    pub max_turn_radps: f64,
    /// +1 following a right wall, −1 a left one: which way to turn when the
    /// obstacle is dead ahead (away from the followed wall).
    pub side_mirror: f64,
}

/// What avoidance makes of the surroundings this step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Avoidance {
    /// The nearest thing all around, if anything was seen.
    pub nearest: Option<Polar>,
    /// Factor (MIN_SPEED_SCALE … 1) for the follower's forward speed.
    pub speed_scale: f64,
    /// `Some` when avoidance takes over: the command to use instead.
    pub takeover: Option<VelocityCommand>,
}

/// Assesses the view. `avoiding` says whether avoidance had control in the
/// previous step (it keeps it until the nearest obstacle is past the safety
/// distance by `RELEASE_MARGIN_M`).
pub fn assess(view: &RangeView, p: &AvoidParams, avoiding: bool) -> Avoidance {
    let nearest = view.nearest();
    let speed_scale = match view.nearest_within(0.0, SLOW_CONE_HALF_RAD) {
        Some(a) => ((a.range_m - p.safety_distance_m) / (p.slow_distance_m - p.safety_distance_m))
            .clamp(MIN_SPEED_SCALE, 1.0),
        None => 1.0,
    };
    let limit = if avoiding {
        p.safety_distance_m + RELEASE_MARGIN_M
    } else {
        p.safety_distance_m
    };
    let takeover = match nearest {
        Some(n) if n.range_m < limit => Some(turn_away(view, n, p)),
        _ => None,
    };
    Avoidance {
        nearest,
        speed_scale,
        takeover,
    }
}

/// Turn away from `n`, harder the nearer it is; move forward only when it is
/// not ahead (a round robot can always turn in place).
fn turn_away(view: &RangeView, n: Polar, p: &AvoidParams) -> VelocityCommand {
    let closeness = ((p.safety_distance_m - n.range_m) / (p.safety_distance_m - p.robot_radius_m))
        .clamp(0.0, 1.0);
    let ahead_tol = 10f64.to_radians();
    let sign = if n.bearing_rad < -ahead_tol {
        1.0
    } else if n.bearing_rad > ahead_tol {
        -1.0
    } else {
        // Dead ahead: towards the freer side; a tie turns away from the wall.
        let left = view.nearest_within(FRAC_PI_2, FRAC_PI_2 - ahead_tol);
        let right = view.nearest_within(-FRAC_PI_2, FRAC_PI_2 - ahead_tol);
        let room = |x: Option<Polar>| x.map_or(f64::INFINITY, |q| q.range_m);
        let (l, r) = (room(left), room(right));
        if (l - r).abs() < 0.05 {
            p.side_mirror
        } else if l > r {
            1.0
        } else {
            -1.0
        }
    };
    let omega = sign * p.max_turn_radps * (0.4 + 0.6 * closeness);
    // cos > 0.2: within ±78° of ahead; moving forward would close the gap.
    let v = if n.bearing_rad.cos() > 0.2 {
        0.0
    } else {
        AVOID_CREEP_MPS * (1.0 - closeness)
    };
    VelocityCommand {
        v_mps: v,
        omega_radps: omega,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> AvoidParams {
        AvoidParams {
            robot_radius_m: 0.203,
            safety_distance_m: 0.4,
            slow_distance_m: 0.65,
            max_turn_radps: 1.0,
            side_mirror: 1.0,
        }
    }

    fn view_with(points: &[(f64, f64)]) -> RangeView {
        RangeView {
            laser: points
                .iter()
                .map(|&(b, r)| Polar {
                    bearing_rad: b.to_radians(),
                    range_m: r,
                })
                .collect(),
            ..RangeView::default()
        }
    }

    #[test]
    fn nothing_near_leaves_the_follower_alone() {
        let a = assess(&view_with(&[(0.0, 3.0), (-90.0, 0.8)]), &params(), false);
        assert_eq!(a.takeover, None);
        assert_eq!(a.speed_scale, 1.0);
    }

    #[test]
    fn obstacle_ahead_inside_slow_distance_slows_the_follower() {
        let a = assess(&view_with(&[(20.0, 0.5)]), &params(), false);
        assert_eq!(a.takeover, None);
        assert!(a.speed_scale < 0.5 && a.speed_scale >= MIN_SPEED_SCALE);
    }

    #[test]
    fn near_obstacle_on_the_right_front_stops_forward_motion_and_turns_left() {
        let a = assess(&view_with(&[(-40.0, 0.3), (0.0, 3.0)]), &params(), false);
        let c = a.takeover.expect("takes over");
        assert_eq!(c.v_mps, 0.0);
        assert!(c.omega_radps > 0.4);
        let a = assess(&view_with(&[(40.0, 0.3)]), &params(), false);
        assert!(a.takeover.expect("takes over").omega_radps < -0.4);
    }

    #[test]
    fn obstacle_behind_lets_the_robot_creep_forward() {
        let a = assess(&view_with(&[(170.0, 0.35)]), &params(), false);
        let c = a.takeover.expect("takes over");
        assert!(c.v_mps > 0.0);
    }

    #[test]
    fn dead_ahead_turns_towards_the_freer_side() {
        let a = assess(
            &view_with(&[(0.0, 0.3), (60.0, 0.5), (-60.0, 1.5)]),
            &params(),
            false,
        );
        assert!(a.takeover.expect("takes over").omega_radps < 0.0);
    }

    #[test]
    fn takeover_is_released_only_past_the_margin() {
        let v = view_with(&[(-90.0, 0.42)]);
        assert!(assess(&v, &params(), true).takeover.is_some());
        assert!(assess(&v, &params(), false).takeover.is_none());
    }

    #[test]
    fn a_sonar_cone_nearer_than_the_laser_wins() {
        // The laser sees 3 m ahead through glass; the sonar hears the glass.
        let mut v = view_with(&[(0.0, 3.0)]);
        v.sonar_cone.push(Polar {
            bearing_rad: 0.05,
            range_m: 0.35,
        });
        let a = assess(&v, &params(), false);
        assert!(a.takeover.is_some());
        assert!((a.nearest.expect("seen").range_m - 0.35).abs() < 1e-12);
    }
}
