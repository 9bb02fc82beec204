//! The local planner: following the exploration planner's path with the
//! newest ranges, round what the map does not show (people, a chair).
//!
//! Owns one decision per control step: which way to head and how fast,
//! given the path (map frame), the robot's pose on it and the obstacles
//! around ([`RangeView::obstacles`]: laser returns, and sonar cones the
//! laser does not explain). The path is tracked by pure pursuit: the
//! point one lookahead along it from the nearest path point. What is free
//! ahead is a polar "free run" per direction: how far the robot's disc,
//! grown by a margin, can drive straight that way before it touches any
//! point (a vector-field-histogram of free distances, cheap because each
//! point only touches the few directions its disc subtends). The bearing
//! to the lookahead point is taken when its run is long enough, otherwise
//! the nearest direction whose run is; the speed is what lets the robot
//! stop within the run straight ahead (less the distance driven since the
//! scan was taken) and slows in tight places; beyond
//! `turn_in_place_deg` off the chosen heading the robot turns on the spot
//! (it is round). Nothing is smoothed over steps but the chosen side, so a
//! person stepping in is answered in the same step. It never reads a
//! clock, never does I/O, and never applies the acceleration limits (the
//! controller's rate limiter does). See `docs/control.md`, "Exploration".

use std::f64::consts::PI;

use fusemap_hal::sample::{wrap_angle, Pose2, VelocityCommand};

use super::plan::Plan;
use super::ranges::Polar;

/// Directions of the free-run histogram, evenly round the robot.
pub const SECTORS: usize = 72;
const SECTOR_RAD: f64 = 2.0 * PI / SECTORS as f64;

/// Runs are not computed beyond this (metres): further is simply "far".
pub const RUN_MAX_M: f64 = 4.0;

/// How the local planner drives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocalParams {
    /// The robot's radius.
    pub radius_m: f64,
    /// The disc used for free runs is the radius plus this.
    pub margin_m: f64,
    /// Pure pursuit's lookahead along the path.
    pub lookahead_m: f64,
    /// A direction is open when its free run is at least this (or the
    /// distance to the lookahead point, if shorter).
    pub open_run_m: f64,
    pub max_speed_mps: f64,
    pub max_turn_radps: f64,
    /// The deceleration the speed is chosen to stop with.
    pub brake_mps2: f64,
    /// Beyond this heading error the robot turns in place.
    pub turn_in_place_deg: f64,
    /// Within this of the path's end, the goal is reached.
    pub goal_tolerance_m: f64,
}

impl LocalParams {
    /// The Magellan Pro's defaults for a top speed and turn rate.
    pub fn new(radius_m: f64, max_speed_mps: f64, max_turn_radps: f64) -> LocalParams {
        LocalParams {
            radius_m,
            margin_m: 0.05,
            lookahead_m: 0.6,
            open_run_m: 0.6,
            max_speed_mps,
            max_turn_radps,
            brake_mps2: 0.35,
            turn_in_place_deg: 50.0,
            goal_tolerance_m: 0.12,
        }
    }
}

/// Free run per direction: sector `k` is centred on [`sector_angle`]`(k)`.
#[derive(Clone, Debug, PartialEq)]
pub struct FreeRuns {
    pub run_m: [f64; SECTORS],
}

/// The centre direction of sector `k`, radians from ahead.
pub fn sector_angle(k: usize) -> f64 {
    -PI + k as f64 * SECTOR_RAD
}

fn sector_of(angle: f64) -> usize {
    let a = wrap_angle(angle) + PI;
    ((a / SECTOR_RAD).round() as usize) % SECTORS
}

/// An obstacle point in the robot frame (x ahead, y left), metres.
pub type Point = (f64, f64);

/// The points of a view, in the robot frame, those beyond the runs' reach
/// left out.
pub fn points_of(polar: &[Polar], out: &mut Vec<Point>) {
    out.clear();
    out.extend(
        polar
            .iter()
            .filter(|p| {
                p.range_m.is_finite() && p.bearing_rad.is_finite() && p.range_m <= RUN_MAX_M + 0.5
            })
            .map(|p| {
                (
                    p.range_m * p.bearing_rad.cos(),
                    p.range_m * p.bearing_rad.sin(),
                )
            }),
    );
}

/// How far a disc of radius `r` centred on the robot can drive straight
/// along the unit direction (c, s) before it touches `p` (0 when it already
/// does, ∞ when it never will).
#[inline]
pub fn run_past(p: Point, c: f64, s: f64, r: f64) -> f64 {
    let along = p.0 * c + p.1 * s;
    let across = p.1 * c - p.0 * s;
    if p.0 * p.0 + p.1 * p.1 <= r * r {
        return if along > -1e-9 { 0.0 } else { f64::INFINITY };
    }
    if along <= 0.0 || across.abs() >= r {
        return f64::INFINITY;
    }
    (along - (r * r - across * across).sqrt()).max(0.0)
}

impl FreeRuns {
    /// The runs of a disc of radius `r` through the points. Each point
    /// touches only the sectors its grown disc subtends.
    pub fn of(points: &[Point], r: f64) -> FreeRuns {
        let mut run_m = [RUN_MAX_M; SECTORS];
        let dirs: Vec<(f64, f64)> = (0..SECTORS)
            .map(|k| {
                let (s, c) = sector_angle(k).sin_cos();
                (c, s)
            })
            .collect();
        for &p in points {
            let range = p.0.hypot(p.1);
            if range > RUN_MAX_M + r {
                continue;
            }
            if range <= r {
                // Touching: every direction with a forward component is shut.
                for (k, run) in run_m.iter_mut().enumerate() {
                    let (c, s) = dirs[k];
                    if p.0 * c + p.1 * s > -1e-9 {
                        *run = 0.0;
                    }
                }
                continue;
            }
            let bearing = p.1.atan2(p.0);
            let half = (r / range).asin();
            let lo = ((bearing - half + PI) / SECTOR_RAD).floor() as i64;
            let hi = ((bearing + half + PI) / SECTOR_RAD).ceil() as i64;
            for k in lo..=hi {
                let k = k.rem_euclid(SECTORS as i64) as usize;
                let (c, s) = dirs[k];
                let run = run_past(p, c, s, r);
                if run < run_m[k] {
                    run_m[k] = run;
                }
            }
        }
        FreeRuns { run_m }
    }

    /// The run in the sector nearest `dir`.
    pub fn at(&self, dir: f64) -> f64 {
        self.run_m[sector_of(dir)]
    }
}

/// The run along exactly `dir` (not a sector's centre).
pub fn run_along(points: &[Point], dir: f64, r: f64) -> f64 {
    let (s, c) = dir.sin_cos();
    points
        .iter()
        .map(|&p| run_past(p, c, s, r))
        .fold(RUN_MAX_M, f64::min)
}

/// Where the robot is along a path, kept between steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Tracker {
    /// The plan the index belongs to.
    seq: Option<u64>,
    /// The nearest path point found last step.
    index: usize,
    /// The side (+1 left, −1 right) last chosen round an obstacle.
    side: f64,
    /// Steps in a row with no open direction towards the path.
    blocked_steps: u32,
    /// Steps left of taking any open direction.
    escape_steps: u32,
}

/// Blocked this many steps in a row (2 s at 20 Hz), the robot takes any
/// open direction, even away from the path, for [`ESCAPE_STEPS`]: a person
/// waiting for it to clear their way would otherwise wait for ever.
const BLOCKED_STEPS_BEFORE_ANY_WAY: u32 = 40;
const ESCAPE_STEPS: u32 = 30;

/// What the local planner decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Steer {
    pub cmd: VelocityCommand,
    /// The path's end is reached.
    pub at_goal: bool,
    /// No open direction within reach of the path's: the robot turns
    /// towards the path and waits.
    pub blocked: bool,
    /// The chosen heading, radians from ahead.
    pub heading_rad: f64,
}

impl Tracker {
    /// Forgets the path (a new plan starts from its nearest point).
    pub fn reset(&mut self) {
        *self = Tracker::default();
    }

    /// The nearest path point's index, searched near last step's (all of
    /// the path for a new plan), and the pure-pursuit point.
    fn pursue(
        &mut self,
        seq: u64,
        path: &[(f64, f64)],
        at: (f64, f64),
        lookahead: f64,
    ) -> (usize, (f64, f64)) {
        let d = |q: &(f64, f64)| (q.0 - at.0).hypot(q.1 - at.1);
        let (lo, hi) = if self.seq == Some(seq) {
            (
                self.index.saturating_sub(5),
                (self.index + 80).min(path.len()),
            )
        } else {
            (0, path.len())
        };
        let mut best = lo.min(path.len().saturating_sub(1));
        for i in lo..hi {
            if d(&path[i]) < d(&path[best]) {
                best = i;
            }
        }
        self.seq = Some(seq);
        self.index = best;
        let look = path[best..]
            .iter()
            .find(|q| d(q) >= lookahead)
            .or(path.last())
            .copied()
            .unwrap_or(at);
        (best, look)
    }

    /// One step along the plan's path from `pose` (map frame), with the
    /// obstacles seen `latency_s` ago and the current forward speed.
    pub fn steer(
        &mut self,
        plan: &Plan,
        pose: &Pose2,
        obstacles: &[Point],
        latency_s: f64,
        speed_mps: f64,
        p: &LocalParams,
    ) -> Steer {
        let stand = |at_goal, blocked| Steer {
            cmd: VelocityCommand::STOP,
            at_goal,
            blocked,
            heading_rad: 0.0,
        };
        let (seq, path) = (plan.seq, plan.path.as_slice());
        let Some(&goal) = path.last() else {
            return stand(true, false);
        };
        let here = (pose.x_m, pose.y_m);
        let to_goal = (goal.0 - here.0).hypot(goal.1 - here.1);
        let (index, look) = self.pursue(seq, path, here, p.lookahead_m);
        if to_goal < p.goal_tolerance_m
            || (index + 1 == path.len() && to_goal < 2.0 * p.goal_tolerance_m)
        {
            return stand(true, false);
        }
        let (lx, ly) = pose.inverse().transform_point(look.0, look.1);
        let want = ly.atan2(lx);
        let look_m = lx.hypot(ly);
        let r = p.radius_m + p.margin_m;
        // What the scan saw is `latency` old: the robot has driven on since.
        let behind = speed_mps.max(0.0) * latency_s.max(0.0);
        let need = p.open_run_m.min(look_m).max(0.1) + behind;
        let mut blocked = false;
        let heading = if run_along(obstacles, want, r) >= need {
            want
        } else {
            let runs = FreeRuns::of(obstacles, r);
            // The open sector nearest the wanted bearing, the side chosen
            // last time winning ties (no dithering left and right); after
            // a while blocked, any open sector, with a shorter run.
            if self.blocked_steps >= BLOCKED_STEPS_BEFORE_ANY_WAY {
                self.blocked_steps = 0;
                self.escape_steps = ESCAPE_STEPS;
            }
            let any_way = self.escape_steps > 0;
            self.escape_steps = self.escape_steps.saturating_sub(1);
            let (limit, need) = if any_way {
                (PI, need.min(0.4))
            } else {
                (100f64.to_radians(), need)
            };
            let mut best: Option<(f64, f64)> = None;
            for k in 0..SECTORS {
                let a = sector_angle(k);
                let off = wrap_angle(a - want);
                if off.abs() > limit || runs.run_m[k] < need {
                    continue;
                }
                let cost = off.abs() + if off * self.side < 0.0 { 0.2 } else { 0.0 };
                if best.is_none_or(|(c, _)| cost < c) {
                    best = Some((cost, a));
                }
            }
            match best {
                Some((_, a)) => {
                    let off = wrap_angle(a - want);
                    if off.abs() > 1e-6 {
                        self.side = off.signum();
                    }
                    a
                }
                None => {
                    blocked = true;
                    want
                }
            }
        };
        self.blocked_steps = if blocked {
            self.blocked_steps.saturating_add(1)
        } else {
            0
        };
        let turn_limit = p.turn_in_place_deg.to_radians();
        let w = (1.5 * heading).clamp(-p.max_turn_radps, p.max_turn_radps);
        let ahead = run_along(obstacles, 0.0, r) - behind;
        let mut v = if blocked || heading.abs() > turn_limit {
            0.0
        } else {
            p.max_speed_mps * (1.0 - heading.abs() / turn_limit)
        };
        // Stop within what is free straight ahead, with 5 cm to spare.
        v = v.min((2.0 * p.brake_mps2 * (ahead - 0.05).max(0.0)).sqrt());
        // Slow where it is tight: the nearest thing in the front half.
        let tight = obstacles
            .iter()
            .filter(|q| q.0 > 0.0)
            .map(|q| q.0.hypot(q.1))
            .fold(f64::INFINITY, f64::min);
        let room = ((tight - p.radius_m) / 0.4).clamp(0.35, 1.0);
        v = v.min(p.max_speed_mps * room);
        // Arrive gently.
        v = v.min(0.1 + 0.6 * to_goal);
        // Turning in place: at least a useful rate.
        let w = if v == 0.0 && !blocked && heading.abs() > 0.05 {
            w.signum() * w.abs().max(0.4).min(p.max_turn_radps)
        } else if blocked {
            // Face the path and wait for the way to open.
            (1.0 * want).clamp(-0.5, 0.5)
        } else {
            w
        };
        Steer {
            cmd: VelocityCommand {
                v_mps: v.max(0.0),
                omega_radps: w,
            },
            at_goal: false,
            blocked,
            heading_rad: heading,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(bearing_deg: f64, range_m: f64) -> Point {
        let b = bearing_deg.to_radians();
        (range_m * b.cos(), range_m * b.sin())
    }

    fn params() -> LocalParams {
        LocalParams::new(0.203, 0.4, 1.0)
    }

    fn plan(path: &[(f64, f64)]) -> Plan {
        Plan {
            seq: 1,
            stamp: fusemap_hal::sample::Stamp::ZERO,
            state: crate::control::ExploreState::Exploring,
            path: path.to_vec(),
            sweep: None,
        }
    }

    /// Points along a wall parallel to the heading at `y` (robot frame),
    /// from x = −1 to 4 m.
    fn wall(y: f64) -> Vec<Point> {
        (0..100).map(|i| (-1.0 + 0.05 * i as f64, y)).collect()
    }

    #[test]
    fn the_run_is_where_the_disc_first_touches_the_point() {
        // Dead ahead at 1 m: the disc's front reaches it after 1 − r.
        assert!((run_past(pt(0.0, 1.0), 1.0, 0.0, 0.25) - 0.75).abs() < 1e-12);
        // Off to the side by more than r: never.
        assert!(run_past(pt(30.0, 1.0), 1.0, 0.0, 0.25).is_infinite());
        // Behind: never.
        assert!(run_past(pt(180.0, 0.5), 1.0, 0.0, 0.25).is_infinite());
        let runs = FreeRuns::of(&[pt(0.0, 1.0)], 0.25);
        assert!((runs.at(0.0) - 0.75).abs() < 1e-12);
        assert_eq!(runs.at(PI), RUN_MAX_M);
        // The histogram agrees with the exact run at every sector centre.
        let pts: Vec<Point> = (0..50)
            .map(|i| pt(7.3 * i as f64, 0.3 + 0.05 * i as f64))
            .collect();
        let runs = FreeRuns::of(&pts, 0.25);
        for k in 0..SECTORS {
            let exact = run_along(&pts, sector_angle(k), 0.25);
            assert!((runs.run_m[k] - exact).abs() < 1e-9, "sector {k}");
        }
    }

    #[test]
    fn a_door_0_8_m_wide_is_open_straight_through_its_middle() {
        // Jambs 0.4 m either side of the centre line, 0.5 m ahead.
        let mut pts = vec![];
        for i in 0..10 {
            let x = 0.5 + 0.015 * i as f64;
            pts.push((x, 0.4));
            pts.push((x, -0.4));
        }
        let r = 0.203 + 0.05;
        assert_eq!(run_along(&pts, 0.0, r), RUN_MAX_M);
        // Heading 25° off, the near jamb is in the way.
        assert!(run_along(&pts, 25f64.to_radians(), r) < 0.6);
    }

    #[test]
    fn the_path_ahead_is_followed_at_speed_and_one_behind_is_turned_to_in_place() {
        let path: Vec<(f64, f64)> = (0..40).map(|i| (0.1 * i as f64, 0.0)).collect();
        let mut t = Tracker::default();
        let s = t.steer(
            &plan(&path),
            &Pose2::new(0.0, 0.0, 0.0),
            &wall(-1.0),
            0.0,
            0.0,
            &params(),
        );
        assert!(!s.at_goal && !s.blocked);
        assert!((s.cmd.v_mps - 0.4).abs() < 1e-9, "{s:?}");
        assert!(s.cmd.omega_radps.abs() < 1e-6);
        // Facing away from the path: turn in place.
        let mut t = Tracker::default();
        let s = t.steer(
            &plan(&path),
            &Pose2::new(0.0, 0.0, PI * 0.9),
            &[],
            0.0,
            0.0,
            &params(),
        );
        assert_eq!(s.cmd.v_mps, 0.0);
        assert!(s.cmd.omega_radps.abs() >= 0.4);
        // At its end: done.
        let s = t.steer(
            &plan(&path),
            &Pose2::new(3.9, 0.0, 0.0),
            &[],
            0.0,
            0.0,
            &params(),
        );
        assert!(s.at_goal);
        assert_eq!(s.cmd, VelocityCommand::STOP);
    }

    #[test]
    fn a_person_on_the_path_is_passed_beside_and_a_dead_end_blocks() {
        let path: Vec<(f64, f64)> = (0..40).map(|i| (0.1 * i as f64, 0.0)).collect();
        // A person 0.8 m ahead (a ring of points 0.25 m round).
        let person: Vec<Point> = (0..16)
            .map(|k| {
                let a = k as f64 * PI / 8.0;
                (0.8 + 0.25 * a.cos(), 0.25 * a.sin())
            })
            .collect();
        let mut t = Tracker::default();
        let s = t.steer(
            &plan(&path),
            &Pose2::new(0.0, 0.0, 0.0),
            &person,
            0.0,
            0.0,
            &params(),
        );
        assert!(!s.blocked, "{s:?}");
        assert!(s.heading_rad.abs() > 20f64.to_radians(), "{s:?}");
        // A dead end: a wall across 0.5 m ahead and walls 0.6 m either
        // side; nothing open towards the path: the robot stands facing it.
        let mut end: Vec<Point> = (0..25).map(|i| (0.5, -0.6 + 0.05 * i as f64)).collect();
        for i in 0..30 {
            let x = -1.0 + 0.05 * i as f64;
            end.push((x, 0.6));
            end.push((x, -0.6));
        }
        let s = t.steer(
            &plan(&path),
            &Pose2::new(0.0, 0.0, 0.0),
            &end,
            0.0,
            0.0,
            &params(),
        );
        assert!(s.blocked);
        assert_eq!(s.cmd.v_mps, 0.0);
    }

    #[test]
    fn speed_stops_short_of_what_is_ahead_allowing_for_the_scans_age() {
        let path: Vec<(f64, f64)> = (0..40).map(|i| (0.1 * i as f64, 0.0)).collect();
        // Something on the path 1.2 m ahead: fresh, there is room to drive
        // at full speed; seen 3 s ago at 0.4 m/s, the robot may already be
        // at it, and it does not drive on.
        let mut t = Tracker::default();
        let far = [pt(0.0, 1.2)];
        let fresh = t.steer(
            &plan(&path),
            &Pose2::new(0.0, 0.0, 0.0),
            &far,
            0.0,
            0.0,
            &params(),
        );
        assert!((fresh.cmd.v_mps - 0.4).abs() < 1e-9, "{fresh:?}");
        let stale = t.steer(
            &plan(&path),
            &Pose2::new(0.0, 0.0, 0.0),
            &far,
            3.0,
            0.4,
            &params(),
        );
        assert_eq!(stale.cmd.v_mps, 0.0, "{stale:?}");
    }
}
