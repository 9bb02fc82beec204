//! The controller in closed loop with a small kinematic simulation: a
//! unicycle robot in a `WallWorld`, a 181-beam laser and the Magellan Pro's
//! 16 sonars ray-cast at 20 Hz in simulated time (no real time anywhere).
//!
//! What is checked: the wall follower holds 0.8 ± 0.15 m along straight walls
//! once settled, turns left at inside corners and right at outside corners
//! (L and U courses, a room's inner wall, a block's outer wall), never comes
//! within the robot's radius plus a margin of any wall over minutes, and the
//! safety rules (stale laser, fault, bumper, acceleration limits) hold in the
//! loop.

use std::f64::consts::PI;

use fusemap::control::{
    ControlConfig, ControlInputs, ControlMode, ControlOutput, Controller, Guidance, StopReason,
    WallSide,
};
use fusemap::hal::rflex::SonarLayout;
use fusemap::hal::rng::Rng;
use fusemap::hal::sample::{
    wrap_angle, BeamStatus, Bumpers, LaserScan, Pose2, SonarReading, SonarStatus, Stamp,
    VelocityCommand,
};
use fusemap::hal::world::{RangeWorld, Segment, WallWorld};

const DT_S: f64 = 0.05;
const LASER_BEAMS: usize = 181;
const LASER_MAX_M: f64 = 8.0;
const SONAR_MAX_M: f64 = 5.0;
const SONAR_HALF_CONE_RAD: f64 = 15.0 * PI / 180.0;
const RADIUS_M: f64 = 0.203;
/// Clearance beyond the robot's radius that counts as "no collision".
const MARGIN_M: f64 = 0.1;

// ------------------------------------------------------------ the simulator

struct Sim {
    world: WallWorld,
    /// True pose in the world.
    pose: Pose2,
    /// The velocity the robot moved with over the last step.
    vel: VelocityCommand,
    now: Stamp,
    rng: Rng,
    sonar_mounts: Vec<Pose2>,
    laser_mount: Pose2,
    /// Sticky test switches.
    bumpers: u16,
    laser_frozen_at: Option<Stamp>,
    fault: Option<String>,
    last_scan: Option<LaserScan>,
    /// Newest reading per transducer: the ring fires one bank of eight per
    /// period, so half the readings are a period old (as on the robot).
    sonar_last: Vec<SonarReading>,
    steps: u64,
}

/// One step as recorded.
#[derive(Clone, Debug)]
struct Trace {
    t_s: f64,
    pose: Pose2,
    out: ControlOutput,
    /// Distance from the centre to the nearest segment.
    clearance_m: f64,
}

impl Sim {
    fn new(world: WallWorld, pose: Pose2) -> Sim {
        Sim {
            world,
            pose,
            vel: VelocityCommand::STOP,
            now: Stamp::ZERO,
            rng: Rng::new(42),
            sonar_mounts: SonarLayout::magellan_pro().poses,
            // The LMS sits on top, a little ahead of the wheel axis.
            laser_mount: Pose2::new(0.05, 0.0, 0.0),
            bumpers: 0,
            laser_frozen_at: None,
            fault: None,
            last_scan: None,
            sonar_last: Vec::new(),
            steps: 0,
        }
    }

    fn scan(&mut self) -> LaserScan {
        if let (Some(_), Some(s)) = (self.laser_frozen_at, &self.last_scan) {
            return s.clone();
        }
        let origin = self.pose.compose(&self.laser_mount);
        let inc = PI / (LASER_BEAMS - 1) as f64;
        let mut ranges = Vec::with_capacity(LASER_BEAMS);
        let mut status = Vec::with_capacity(LASER_BEAMS);
        for i in 0..LASER_BEAMS {
            let a = origin.theta_rad - PI / 2.0 + inc * i as f64;
            match self
                .world
                .laser_range_m((origin.x_m, origin.y_m), a, LASER_MAX_M)
            {
                Some(r) => {
                    ranges.push((r + 0.01 * self.rng.gaussian()) as f32);
                    status.push(BeamStatus::Valid);
                }
                None => {
                    ranges.push(LASER_MAX_M as f32);
                    status.push(BeamStatus::NoReturn);
                }
            }
        }
        let s = LaserScan {
            stamp: self.now,
            mount: self.laser_mount,
            angle_min_rad: -PI / 2.0,
            angle_increment_rad: inc,
            max_range_m: LASER_MAX_M as f32,
            ranges_m: ranges,
            status,
        };
        self.last_scan = Some(s.clone());
        s
    }

    fn sonar(&mut self) -> Vec<SonarReading> {
        let bank = (self.steps % 2) as usize;
        for (k, m) in self.sonar_mounts.clone().iter().enumerate() {
            if !self.sonar_last.is_empty() && k / 8 != bank {
                continue;
            }
            let p = self.pose.compose(m);
            let (range, status) =
                match self
                    .world
                    .sonar_range_m(&p, SONAR_HALF_CONE_RAD, SONAR_MAX_M)
                {
                    Some(r) => (r + 0.02 * self.rng.gaussian(), SonarStatus::Echo),
                    None => (SONAR_MAX_M, SonarStatus::NoEcho),
                };
            let reading = SonarReading {
                stamp: self.now,
                index: k as u8,
                mount: *m,
                range_m: range.max(0.0) as f32,
                status,
            };
            match self.sonar_last.get_mut(k) {
                Some(slot) => *slot = reading,
                None => self.sonar_last.push(reading),
            }
        }
        self.sonar_last.clone()
    }

    fn clearance_m(&self) -> f64 {
        self.world
            .segments
            .iter()
            .map(|s| point_segment_m((self.pose.x_m, self.pose.y_m), s))
            .fold(f64::INFINITY, f64::min)
    }

    /// One control period: sense, decide, move (the command acts over the
    /// next period, as on the real base).
    fn step(&mut self, ctl: &mut Controller) -> Trace {
        let scan = self.scan();
        let sonar = self.sonar();
        let fault = self.fault.clone();
        let inp = ControlInputs {
            now: self.now,
            laser: Some(&scan),
            sonar: &sonar,
            bumpers: Bumpers {
                stamp: self.now,
                pressed: self.bumpers,
            },
            velocity: self.vel,
            fault: fault.as_deref(),
            guidance: Guidance::default(),
        };
        let out = ctl.step(&inp);
        let trace = Trace {
            t_s: self.now.as_secs_f64(),
            pose: self.pose,
            out: out.clone(),
            clearance_m: self.clearance_m(),
        };
        // Exact unicycle arc over the period.
        let (v, w) = (out.cmd.v_mps, out.cmd.omega_radps);
        let th = self.pose.theta_rad;
        let (dx, dy) = if w.abs() < 1e-9 {
            (v * DT_S * th.cos(), v * DT_S * th.sin())
        } else {
            let r = v / w;
            (
                r * ((th + w * DT_S).sin() - th.sin()),
                -r * ((th + w * DT_S).cos() - th.cos()),
            )
        };
        self.pose = Pose2::new(
            self.pose.x_m + dx,
            self.pose.y_m + dy,
            wrap_angle(th + w * DT_S),
        );
        self.vel = out.cmd;
        self.now = Stamp::from_secs_f64(self.now.as_secs_f64() + DT_S);
        self.steps += 1;
        trace
    }

    fn run(&mut self, ctl: &mut Controller, seconds: f64) -> Vec<Trace> {
        let n = (seconds / DT_S).round() as usize;
        (0..n).map(|_| self.step(ctl)).collect()
    }
}

fn point_segment_m(p: (f64, f64), s: &Segment) -> f64 {
    let (ex, ey) = (s.b.0 - s.a.0, s.b.1 - s.a.1);
    let len2 = ex * ex + ey * ey;
    let t = if len2 > 0.0 {
        (((p.0 - s.a.0) * ex + (p.1 - s.a.1) * ey) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p.0 - s.a.0 - t * ex).hypot(p.1 - s.a.1 - t * ey)
}

fn walls(points: &[(f64, f64)]) -> WallWorld {
    WallWorld {
        segments: points
            .windows(2)
            .map(|w| Segment::wall(w[0], w[1]))
            .collect(),
    }
}

fn controller() -> Controller {
    let cfg = ControlConfig::default();
    assert_eq!(cfg.validate(), Ok(()));
    Controller::new(cfg)
}

/// Mean and standard deviation.
fn stats(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

fn min_clearance(trace: &[Trace]) -> f64 {
    trace
        .iter()
        .map(|t| t.clearance_m)
        .fold(f64::INFINITY, f64::min)
}

fn assert_no_collision(name: &str, trace: &[Trace]) {
    let c = min_clearance(trace);
    eprintln!(
        "{name}: min centre-to-wall {c:.3} m (clearance {:.3} m past the radius)",
        c - RADIUS_M
    );
    assert!(
        c > RADIUS_M + MARGIN_M,
        "{name}: came within {c:.3} m of a wall (radius {RADIUS_M} + margin {MARGIN_M})"
    );
}

/// Heading change summed over the run (unwrapped), radians.
fn total_turn_rad(trace: &[Trace]) -> f64 {
    trace
        .windows(2)
        .map(|w| wrap_angle(w[1].pose.theta_rad - w[0].pose.theta_rad))
        .sum()
}

/// Checks a band of distances: reports, then asserts mean and every sample.
fn assert_holds_distance(name: &str, d: &[f64]) {
    assert!(d.len() > 100, "{name}: only {} settled samples", d.len());
    let (mean, sd) = stats(d);
    let lo = d.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = d.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    eprintln!(
        "{name}: distance to the wall over {} samples: mean {mean:.3} m, sd {sd:.3} m, \
         range {lo:.3}…{hi:.3} m",
        d.len()
    );
    assert!((mean - 0.8).abs() < 0.05, "{name}: mean {mean:.3} m");
    assert!(
        lo >= 0.65 && hi <= 0.95,
        "{name}: left the 0.8 ± 0.15 m band ({lo:.3}…{hi:.3} m)"
    );
}

// ------------------------------------------------------------ wall following

#[test]
fn straight_wall_is_held_at_0_8_m_after_settling() {
    // Start 0.3 m too far out and 10° off the wall's direction.
    let world = walls(&[(-2.0, 0.0), (40.0, 0.0)]);
    let mut sim = Sim::new(world, Pose2::new(0.0, 1.1, 10f64.to_radians()));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 100.0);
    let settled: Vec<f64> = trace
        .iter()
        .filter(|t| t.t_s >= 20.0 && t.pose.x_m < 36.0)
        .map(|t| t.pose.y_m)
        .collect();
    assert_holds_distance("straight wall", &settled);
    assert!(
        trace
            .iter()
            .filter(|t| t.t_s >= 20.0)
            .all(|t| t.out.mode == ControlMode::Follow),
        "the follower alone keeps the wall"
    );
    // It made progress along the wall, not circles.
    let last = trace.last().expect("ran");
    assert!(
        last.pose.x_m > 25.0,
        "only reached x = {:.2}",
        last.pose.x_m
    );
    assert_no_collision("straight wall", &trace);
}

#[test]
fn left_wall_is_followed_when_configured() {
    let world = walls(&[(-2.0, 0.0), (30.0, 0.0)]);
    // Heading −x with the wall at y = 0 on the left.
    let mut sim = Sim::new(world, Pose2::new(26.0, 0.6, PI));
    let cfg = ControlConfig {
        side: WallSide::Left,
        ..ControlConfig::default()
    };
    let mut ctl = Controller::new(cfg);
    let trace = sim.run(&mut ctl, 60.0);
    let settled: Vec<f64> = trace
        .iter()
        .filter(|t| t.t_s >= 20.0 && t.pose.x_m > 2.0)
        .map(|t| t.pose.y_m)
        .collect();
    assert_holds_distance("left wall", &settled);
    assert_no_collision("left wall", &trace);
}

#[test]
fn inside_corner_turns_left_and_follows_the_new_wall() {
    // L course: wall along y = 0, then a wall across at x = 6 going up.
    let world = walls(&[(-2.0, 0.0), (6.0, 0.0), (6.0, 14.0)]);
    let mut sim = Sim::new(world, Pose2::new(0.0, 0.8, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 50.0);
    let last = trace.last().expect("ran");
    eprintln!("inside corner: end pose {:?}", last.pose);
    assert!(
        (wrap_angle(last.pose.theta_rad - PI / 2.0)).abs() < 15f64.to_radians(),
        "heading {:.1}° after the corner",
        last.pose.theta_rad.to_degrees()
    );
    let along: Vec<f64> = trace
        .iter()
        .filter(|t| t.pose.y_m > 4.0 && t.pose.y_m < 13.0)
        .map(|t| 6.0 - t.pose.x_m)
        .collect();
    assert_holds_distance("after the inside corner", &along);
    assert_no_collision("inside corner", &trace);
}

#[test]
fn outside_corner_turns_right_around_the_wall_end() {
    // L course seen from outside: the wall along y = 0 ends at x = 4 and
    // turns down.
    let world = walls(&[(-2.0, 0.0), (4.0, 0.0), (4.0, -14.0)]);
    let mut sim = Sim::new(world, Pose2::new(0.0, 0.8, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 55.0);
    let last = trace.last().expect("ran");
    eprintln!("outside corner: end pose {:?}", last.pose);
    assert!(
        (wrap_angle(last.pose.theta_rad + PI / 2.0)).abs() < 15f64.to_radians(),
        "heading {:.1}° after the corner",
        last.pose.theta_rad.to_degrees()
    );
    let along: Vec<f64> = trace
        .iter()
        .filter(|t| t.pose.y_m < -4.0 && t.pose.y_m > -13.0)
        .map(|t| t.pose.x_m - 4.0)
        .collect();
    assert_holds_distance("after the outside corner", &along);
    assert_no_collision("outside corner", &trace);
}

#[test]
fn u_course_turns_left_twice_and_comes_back_along_the_far_wall() {
    // A dead end 3.4 m wide: bottom wall, end wall, top wall.
    let world = walls(&[(-4.0, 0.0), (5.0, 0.0), (5.0, 3.4), (-16.0, 3.4)]);
    let mut sim = Sim::new(world, Pose2::new(-2.0, 0.8, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 70.0);
    let last = trace.last().expect("ran");
    eprintln!("U course: end pose {:?}", last.pose);
    assert!(
        (wrap_angle(last.pose.theta_rad - PI)).abs() < 15f64.to_radians(),
        "heading {:.1}° after the U",
        last.pose.theta_rad.to_degrees()
    );
    assert!(last.pose.x_m < 0.0, "came back along the top wall");
    let back: Vec<f64> = trace
        .iter()
        .filter(|t| t.t_s > 30.0 && t.pose.x_m < 1.0)
        .map(|t| 3.4 - t.pose.y_m)
        .collect();
    assert_holds_distance("U course, far wall", &back);
    assert_no_collision("U course", &trace);
}

#[test]
fn room_inner_wall_is_followed_for_minutes_without_collision() {
    // 8 m × 6 m room; start on the bottom wall, heading +x: laps go
    // counter-clockwise.
    let world = WallWorld::room(8.0, 6.0);
    let mut sim = Sim::new(world, Pose2::new(-1.0, -3.0 + 0.8, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 240.0);
    let turn = total_turn_rad(&trace);
    eprintln!("room: turned {:.1} laps", turn / (2.0 * PI));
    assert!(turn > 2.0 * 2.0 * PI, "fewer than two laps: {turn:.2} rad");
    // Settled stretches: the middle of the long walls.
    let mid: Vec<f64> = trace
        .iter()
        .filter(|t| t.t_s > 20.0 && t.pose.x_m.abs() < 1.0)
        .map(|t| 3.0 - t.pose.y_m.abs())
        .collect();
    assert_holds_distance("room, long walls", &mid);
    assert_no_collision("room", &trace);
}

#[test]
fn block_outer_wall_is_followed_for_minutes_without_collision() {
    // A 3 m × 2 m block in an 11 m × 10 m room; start above the block heading
    // +x, block on the right: laps go clockwise.
    let mut world = WallWorld::room(11.0, 10.0);
    let c = [
        (-1.5, -1.0),
        (1.5, -1.0),
        (1.5, 1.0),
        (-1.5, 1.0),
        (-1.5, -1.0),
    ];
    world.segments.extend(walls(&c).segments);
    let mut sim = Sim::new(world, Pose2::new(-1.0, 1.8, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 240.0);
    let turn = total_turn_rad(&trace);
    eprintln!("block: turned {:.1} laps", turn / (2.0 * PI));
    assert!(
        turn < -2.0 * 2.0 * PI,
        "fewer than two clockwise laps: {turn:.2} rad"
    );
    let mid: Vec<f64> = trace
        .iter()
        .filter(|t| t.t_s > 20.0 && t.pose.x_m.abs() < 0.5)
        .map(|t| t.pose.y_m.abs() - 1.0)
        .collect();
    assert_holds_distance("block, long sides", &mid);
    assert_no_collision("block", &trace);
}

// ------------------------------------------------------------ safety in the loop

/// A robot following the room's wall at speed, for the safety tests.
fn moving_robot() -> (Sim, Controller) {
    let mut sim = Sim::new(WallWorld::room(8.0, 6.0), Pose2::new(-2.0, -2.2, 0.0));
    let mut ctl = controller();
    sim.run(&mut ctl, 10.0);
    assert!(sim.vel.v_mps > 0.2, "moving before the test");
    (sim, ctl)
}

#[test]
fn frozen_laser_stops_the_robot_in_the_first_step_past_the_limit() {
    let (mut sim, mut ctl) = moving_robot();
    let limit_s = ctl.config().stale_laser_ms as f64 * 1e-3;
    let frozen = sim.now;
    sim.laser_frozen_at = Some(frozen);
    let trace = sim.run(&mut ctl, 1.0);
    for t in &trace {
        let age = t.t_s - frozen.as_secs_f64() + DT_S;
        if age > limit_s + 1e-9 {
            assert_eq!(t.out.cmd, VelocityCommand::STOP, "at age {age:.2} s");
            assert_eq!(t.out.mode, ControlMode::Stop(StopReason::StaleLaser));
        } else {
            assert_ne!(t.out.cmd, VelocityCommand::STOP, "stopped too early");
        }
    }
    // Fresh scans again: it moves off, ramping.
    sim.laser_frozen_at = None;
    let again = sim.run(&mut ctl, 2.0);
    assert_eq!(again[0].out.mode, ControlMode::Follow);
    assert!(again.last().expect("ran").out.cmd.v_mps > 0.1);
}

#[test]
fn fault_stops_the_robot_in_the_same_step() {
    let (mut sim, mut ctl) = moving_robot();
    sim.fault = Some("mapping thread: scan matcher diverged".into());
    let t = sim.step(&mut ctl);
    assert_eq!(t.out.cmd, VelocityCommand::STOP);
    assert_eq!(
        t.out.mode,
        ControlMode::Stop(StopReason::Fault(
            "mapping thread: scan matcher diverged".into()
        ))
    );
    // Held while the fault stays.
    let held = sim.run(&mut ctl, 1.0);
    assert!(held.iter().all(|t| t.out.cmd == VelocityCommand::STOP));
}

#[test]
fn bumper_hit_stops_then_backs_off_then_turns_away_then_follows_again() {
    let (mut sim, mut ctl) = moving_robot();
    let start = sim.pose;
    sim.bumpers = 0b1;
    let hit = sim.step(&mut ctl);
    assert_eq!(hit.out.cmd, VelocityCommand::STOP);
    assert_eq!(hit.out.mode, ControlMode::Stop(StopReason::Bumper));
    sim.bumpers = 0;
    let trace = sim.run(&mut ctl, 6.0);
    let first_back = trace
        .iter()
        .position(|t| t.out.mode == ControlMode::BackOff)
        .expect("backs off");
    assert!(
        trace[first_back].out.cmd.v_mps <= 0.0,
        "reverses: it was driving forward into the contact"
    );
    let reversed = trace
        .iter()
        .filter(|t| t.out.mode == ControlMode::BackOff)
        .map(|t| t.out.cmd.v_mps.min(0.0).abs() * DT_S)
        .sum::<f64>();
    let want = ctl.config().backoff_distance_m;
    assert!(
        (reversed - want).abs() < 0.03,
        "reversed {reversed:.3} m, wanted {want} m"
    );
    let turned = trace
        .iter()
        .filter(|t| t.out.mode == ControlMode::BackOff && t.out.cmd.v_mps == 0.0)
        .map(|t| t.out.cmd.omega_radps * DT_S)
        .sum::<f64>();
    // The wall is on the right: it turns left, away from it.
    assert!(
        (turned.to_degrees() - ctl.config().backoff_turn_deg).abs() < 5.0,
        "turned {:.1}°",
        turned.to_degrees()
    );
    assert_eq!(
        trace.last().expect("ran").out.mode,
        ControlMode::Follow,
        "hands back to the follower"
    );
    let moved = (sim.pose.x_m - start.x_m).hypot(sim.pose.y_m - start.y_m);
    assert!(moved > 0.1, "moving on after the back-off");
}

#[test]
fn acceleration_and_speed_limits_hold_over_a_room_lap() {
    let cfg = ControlConfig::default();
    let mut sim = Sim::new(WallWorld::room(8.0, 6.0), Pose2::new(-1.0, -2.2, 0.0));
    let mut ctl = Controller::new(cfg.clone());
    let trace = sim.run(&mut ctl, 60.0);
    let eps = 1e-9;
    let mut saw_accel_limit = false;
    for w in trace.windows(2) {
        let (a, b) = (&w[0].out.cmd, &w[1].out.cmd);
        assert!(b.v_mps.abs() <= cfg.max_speed_mps + eps);
        assert!(b.omega_radps.abs() <= cfg.max_turn_radps + eps);
        if matches!(w[1].out.mode, ControlMode::Stop(_)) {
            continue;
        }
        let dv = (b.v_mps - a.v_mps).abs();
        let dw = (b.omega_radps - a.omega_radps).abs();
        assert!(
            dv <= cfg.max_accel_mps2 * DT_S + eps,
            "dv {dv} at {}",
            w[1].t_s
        );
        assert!(
            dw <= cfg.max_turn_accel_radps2 * DT_S + eps,
            "dω {dw} at {}",
            w[1].t_s
        );
        saw_accel_limit |= (dv - cfg.max_accel_mps2 * DT_S).abs() < 1e-6;
    }
    assert!(
        saw_accel_limit,
        "the limit never bound: the test proves nothing"
    );
}

#[test]
fn stale_sonar_stops_the_robot_and_single_old_readings_do_not() {
    let (mut sim, mut ctl) = moving_robot();
    let scan = sim.scan();
    let mut sonar = sim.sonar();
    let limit = ctl.config().stale_sonar_ms as f64 * 1e-3;
    // One transducer long silent: ignored, still moving.
    sonar[3].stamp = Stamp::from_secs_f64(sim.now.as_secs_f64() - 10.0);
    let mut inp = ControlInputs {
        now: sim.now,
        laser: Some(&scan),
        sonar: &sonar,
        bumpers: Bumpers::default(),
        velocity: sim.vel,
        fault: None,
        guidance: Guidance::default(),
    };
    let out = ctl.step(&inp);
    assert_eq!(out.mode, ControlMode::Follow);
    assert!(out.cmd.v_mps > 0.2);
    // Every reading past the limit (the laser still fresh): zero at once.
    let old = Stamp::from_secs_f64(sim.now.as_secs_f64() - limit - 0.01);
    let stale: Vec<SonarReading> = sonar
        .iter()
        .map(|s| SonarReading { stamp: old, ..*s })
        .collect();
    inp.sonar = &stale;
    inp.now = Stamp::from_secs_f64(sim.now.as_secs_f64() + DT_S);
    let scan2 = LaserScan {
        stamp: inp.now,
        ..scan.clone()
    };
    inp.laser = Some(&scan2);
    let out = ctl.step(&inp);
    assert_eq!(out.cmd, VelocityCommand::STOP);
    assert_eq!(out.mode, ControlMode::Stop(StopReason::StaleSonar));
}

#[test]
fn person_stepping_in_ahead_is_avoided_without_contact() {
    let (mut sim, mut ctl) = moving_robot();
    // A person (a 0.4 m wide segment, both sensors) 0.55 m ahead of the
    // centre, across the robot's path.
    let ahead = sim.pose.compose(&Pose2::new(0.55, 0.0, 0.0));
    let (s, c) = sim.pose.theta_rad.sin_cos();
    let person = Segment::wall(
        (ahead.x_m + 0.2 * s, ahead.y_m - 0.2 * c),
        (ahead.x_m - 0.2 * s, ahead.y_m + 0.2 * c),
    );
    sim.world.segments.push(person);
    let trace = sim.run(&mut ctl, 40.0);
    assert!(
        trace.iter().any(|t| t.out.mode == ControlMode::Avoid),
        "avoidance never took over"
    );
    let nearest = trace
        .iter()
        .map(|t| point_segment_m((t.pose.x_m, t.pose.y_m), &person))
        .fold(f64::INFINITY, f64::min);
    eprintln!("person: nearest approach {nearest:.3} m");
    assert!(nearest > RADIUS_M + MARGIN_M, "came within {nearest:.3} m");
    assert_no_collision("person", &trace);
    assert_eq!(trace.last().expect("ran").out.mode, ControlMode::Follow);
}

#[test]
fn glass_door_seen_by_sonar_only_is_a_wall_to_the_follower() {
    // A corridor along y = 0 closed at x = 8 by glass: the laser sees
    // through it (to a wall 6 m further), the sonar hears it.
    let mut world = walls(&[(-2.0, 0.0), (14.0, 0.0), (14.0, 8.0)]);
    world.segments.push(Segment {
        a: (8.0, 0.0),
        b: (8.0, 8.0),
        laser_visible: false,
        sonar_visible: true,
    });
    let glass = world.segments[world.segments.len() - 1];
    let mut sim = Sim::new(world, Pose2::new(0.0, 0.8, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 40.0);
    let nearest = trace
        .iter()
        .map(|t| point_segment_m((t.pose.x_m, t.pose.y_m), &glass))
        .fold(f64::INFINITY, f64::min);
    eprintln!("glass door: nearest approach {nearest:.3} m");
    assert!(
        nearest > RADIUS_M + MARGIN_M,
        "came within {nearest:.3} m of the glass"
    );
    assert!(
        trace.iter().all(|t| t.pose.x_m < 8.0),
        "drove through the glass"
    );
    // It turned left at the glass as at any wall ahead, and follows it.
    let last = trace.last().expect("ran");
    assert!(
        wrap_angle(last.pose.theta_rad - PI / 2.0).abs() < 10f64.to_radians(),
        "heading {:.1}°",
        last.pose.theta_rad.to_degrees()
    );
    // Known bias: with the sonar alone, d_F comes from the 0° transducer
    // whose cone edge is at −15°, not the sector's −20°, so d_F reads long
    // ("pointing away") and the follower leans in: about 0.72 m, not 0.8.
    let along: Vec<f64> = trace
        .iter()
        .filter(|t| t.pose.y_m > 3.0)
        .map(|t| 8.0 - t.pose.x_m)
        .collect();
    let (mean, sd) = stats(&along);
    eprintln!("glass door: following the glass at mean {mean:.3} m, sd {sd:.3} m");
    assert!(
        along.len() > 50 && (0.6..0.85).contains(&mean),
        "mean {mean:.3} m"
    );
    assert_no_collision("glass door", &trace);
}

#[test]
fn pillar_beside_the_path_is_passed_without_collision() {
    // A 0.3 m pillar 0.9 m out from the wall, right in the robot's lane.
    let mut world = walls(&[(-2.0, 0.0), (30.0, 0.0)]);
    let (cx, cy, r) = (6.0, 0.9, 0.15);
    world.segments.extend(
        walls(&[
            (cx - r, cy - r),
            (cx + r, cy - r),
            (cx + r, cy + r),
            (cx - r, cy + r),
            (cx - r, cy - r),
        ])
        .segments,
    );
    let mut sim = Sim::new(world, Pose2::new(0.0, 0.8, 0.0));
    let mut ctl = controller();
    // Passing the pillar, the wall on the right is lost behind it and the
    // follower turns towards where it was (as at a doorway): allow for it.
    let trace = sim.run(&mut ctl, 75.0);
    assert_no_collision("pillar", &trace);
    let last = trace.last().expect("ran");
    eprintln!("pillar: end pose {:?}", last.pose);
    assert!(last.pose.x_m > 12.0, "did not get past the pillar");
    let settled: Vec<f64> = trace
        .iter()
        .filter(|t| t.pose.x_m > 12.0)
        .map(|t| t.pose.y_m)
        .collect();
    assert_holds_distance("after the pillar", &settled);
}

#[test]
fn narrow_corridor_is_driven_through_without_collision() {
    // 1.3 m wide: the target 0.8 m would leave 0.5 m on the left, and the
    // left wall would enter the front sector at the first turn towards it
    // (read as an inside corner: the robot spun in place before the
    // passage target existed).
    let world = WallWorld {
        segments: vec![
            Segment::wall((-2.0, 0.0), (20.0, 0.0)),
            Segment::wall((-2.0, 1.3), (20.0, 1.3)),
        ],
    };
    let mut sim = Sim::new(world, Pose2::new(0.0, 0.65, 0.0));
    let mut ctl = controller();
    let trace = sim.run(&mut ctl, 60.0);
    assert_no_collision("narrow corridor", &trace);
    let last = trace.last().expect("ran");
    eprintln!(
        "narrow corridor: end pose {:?}, avoid steps {}",
        last.pose,
        trace
            .iter()
            .filter(|t| t.out.mode == ControlMode::Avoid)
            .count()
    );
    assert!(last.pose.x_m > 12.0, "stuck at x = {:.2}", last.pose.x_m);
    // It drives down the middle once settled.
    let mid: Vec<f64> = trace
        .iter()
        .filter(|t| t.t_s > 15.0)
        .map(|t| t.pose.y_m)
        .collect();
    let (mean, sd) = stats(&mid);
    eprintln!("narrow corridor: distance to the right wall mean {mean:.3} m, sd {sd:.3} m");
    assert!((mean - 0.65).abs() < 0.05, "mean {mean:.3} m");
}
