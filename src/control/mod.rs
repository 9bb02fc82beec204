//! Control: the fuzzy wall follower, obstacle avoidance and safety, as one
//! pure step function the daemon's control thread calls at a fixed rate
//! (`docs/model.md`, "Fuzzy wall follower"; the paper's section III.C).
//!
//! Owns the decision, each step, of what velocity to command from the newest
//! laser scan, sonar readings, bumpers, measured velocity and fault flag. It
//! must never do I/O, read a clock, sleep or spawn: time is `now` in the
//! inputs, and the thread around it (channels, tick, sending to the base) is
//! the runtime's. The pieces, in the order a step applies them:
//!
//! - [`ranges`]: sensors to bearings and distances from the robot's centre.
//! - [`safety`]: stop conditions (fault, missing or stale data) first, with
//!   an immediate zero; then the bumper reflex (stop, back off, turn away).
//! - [`avoid`]: takes over when anything is nearer than the safety distance,
//!   and slows the follower for what is ahead.
//! - [`fuzzy`]: the follower itself, d_R and d_F to (v, ω).
//! - [`local`]: in exploration (`control.mode = "explore"`), instead of the
//!   last two: following the planner's [`plan::Plan`] round what the map
//!   does not show; [`progress`] notices when that gets nowhere.
//! - [`safety::RateLimiter`]: speed and acceleration limits on what leaves.
//!
//! The plans come from the exploration planner ([`explore`], on the
//! navigation grid [`navgrid`] with the paths of [`planner`]), which the
//! runtime runs off the control thread; it is pure too.

pub mod avoid;
pub mod config;
pub mod explore;
pub mod fuzzy;
pub mod local;
pub mod navgrid;
pub mod plan;
pub mod planner;
pub mod progress;
pub mod ranges;
pub mod safety;

use std::time::Duration;

use fusemap_hal::sample::{Bumpers, LaserScan, Pose2, SonarReading, Stamp, VelocityCommand};

pub use config::{ControlConfig, DriveMode, WallSide};
pub use fuzzy::FuzzyFollower;
pub use plan::{ExploreState, Plan};

use avoid::{AvoidParams, Avoidance};
use local::{LocalParams, Tracker};
use progress::ProgressMonitor;
use ranges::{Polar, RangeView};
use safety::{BumperReflex, RateLimiter, Reflex};

/// How fast the robot turns on the spot for a sweep.
pub const SWEEP_RADPS: f64 = 0.8;

/// A sonar echo nearer than every laser return in its cone by this much is
/// an obstacle the laser cannot see (glass, a low table).
pub const SONAR_UNEXPLAINED_M: f64 = 0.15;

/// The side sector of d_R, degrees from ahead (right wall; mirrored for left).
pub const SIDE_SECTOR_DEG: (f64, f64) = (-90.0, -70.0);
/// The front sector of d_F, degrees from ahead (right wall; mirrored for left).
pub const FRONT_SECTOR_DEG: (f64, f64) = (-20.0, 0.0);

/// What the controller sees in one step.
#[derive(Clone, Copy, Debug)]
pub struct ControlInputs<'a> {
    /// The time of this step on the daemon's clock.
    pub now: Stamp,
    /// Newest scan; beam angles in the scanner frame, scanner at
    /// `scan.mount` in the robot frame.
    pub laser: Option<&'a LaserScan>,
    /// Newest reading per transducer, each with its own stamp and mount pose.
    pub sonar: &'a [SonarReading],
    pub bumpers: Bumpers,
    /// The robot's current velocity (from odometry).
    pub velocity: VelocityCommand,
    /// A fault elsewhere (mapping thread, a driver) that must stop motion.
    pub fault: Option<&'a str>,
    /// Where the robot is and where to go, for exploration.
    pub guidance: Guidance<'a>,
}

/// What exploration adds to a step's inputs; all of it may be missing.
#[derive(Clone, Copy, Debug, Default)]
pub struct Guidance<'a> {
    /// The pose in the odometry frame (for the progress monitor).
    pub odom_pose: Option<Pose2>,
    /// The pose in the map frame: the mapping loop's estimate carried
    /// forward by odometry (for following a plan).
    pub map_pose: Option<Pose2>,
    /// The newest plan.
    pub plan: Option<&'a Plan>,
}

/// Why the robot stands still.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StopReason {
    /// The newest laser scan is older than `stale_laser_ms`.
    StaleLaser,
    /// The newest sonar reading is older than `stale_sonar_ms`.
    StaleSonar,
    /// Another part of the daemon reported this fault.
    Fault(String),
    /// A bumper is pressed; backing off follows once the robot stands.
    Bumper,
    /// No laser scan or no sonar reading at all yet.
    NoData,
}

/// Who decided this step's command.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ControlMode {
    /// The fuzzy wall follower.
    Follow,
    /// Obstacle avoidance took over.
    Avoid,
    /// Reversing or turning away after a bumper hit.
    BackOff,
    /// Zero velocity, immediately.
    Stop(StopReason),
    /// Exploring: following the planner's path.
    Navigate,
    /// Exploring: turning on the spot through a full circle.
    Sweep,
    /// Exploring: standing until the planner says where to go.
    Wait,
    /// Exploration is done: standing at the start.
    Explored,
}

/// One step's result.
#[derive(Clone, Debug, PartialEq)]
pub struct ControlOutput {
    /// What to send to the base.
    pub cmd: VelocityCommand,
    pub mode: ControlMode,
    /// d_R: minimum range in the side sector, metres from the robot's centre
    /// (the followed side: the left when `side = "left"`); `None` if nothing
    /// usable was seen there.
    pub d_right_m: Option<f64>,
    /// d_F: minimum range in the front sector, metres from the centre.
    pub d_front_m: Option<f64>,
}

/// The controller: configuration plus the little state a step needs (the
/// previous step's time and command, whether avoidance holds control, where
/// the bumper reflex is).
#[derive(Clone, Debug)]
pub struct Controller {
    cfg: ControlConfig,
    follower: FuzzyFollower,
    avoid: AvoidParams,
    view: RangeView,
    limiter: RateLimiter,
    bumper: BumperReflex,
    avoiding: bool,
    prev_now: Option<Stamp>,
    local: LocalParams,
    tracker: Tracker,
    progress: ProgressMonitor,
    /// The sweep being turned (its id and how far it has turned), and the
    /// last one finished.
    sweeping: Option<(u64, f64)>,
    swept: Option<u64>,
    /// A plan said the building is done: the robot stands from then on,
    /// whatever becomes of the plans (a planner that goes quiet once it is
    /// done must not hand the robot back to the follower).
    explored: bool,
    obstacles: Vec<Polar>,
    points: Vec<local::Point>,
}

impl Controller {
    /// A controller for a validated config (see [`ControlConfig::validate`]).
    pub fn new(cfg: ControlConfig) -> Self {
        let side = cfg
            .fuzzy_side_peaks_m
            .unwrap_or_else(|| fuzzy::side_peaks(cfg.wall_distance_m, cfg.robot_radius_m));
        let front = cfg
            .fuzzy_front_peaks_m
            .unwrap_or_else(|| fuzzy::front_peaks(cfg.wall_distance_m, cfg.robot_radius_m));
        let avoid = AvoidParams {
            robot_radius_m: cfg.robot_radius_m,
            safety_distance_m: cfg.safety_distance_m,
            slow_distance_m: cfg.slow_distance_m,
            max_turn_radps: cfg.max_turn_radps,
            side_mirror: cfg.side.mirror(),
        };
        let local = LocalParams::new(cfg.robot_radius_m, cfg.max_speed_mps, cfg.max_turn_radps);
        let progress = ProgressMonitor::new(
            Duration::from_secs_f64(cfg.stuck_window_s),
            cfg.stuck_radius_m,
        );
        Controller {
            follower: FuzzyFollower::new(side, front),
            avoid,
            cfg,
            view: RangeView::default(),
            limiter: RateLimiter::default(),
            bumper: BumperReflex::default(),
            avoiding: false,
            prev_now: None,
            local,
            tracker: Tracker::default(),
            progress,
            sweeping: None,
            swept: None,
            explored: false,
            obstacles: Vec::new(),
            points: Vec::new(),
        }
    }

    /// Times the progress monitor found the robot getting nowhere while it
    /// meant to travel.
    pub fn stuck_events(&self) -> u64 {
        self.progress.events()
    }

    /// The configuration in use.
    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }

    /// The follower's sets (for logs and docs).
    pub fn follower(&self) -> &FuzzyFollower {
        &self.follower
    }

    /// One control step.
    pub fn step(&mut self, inp: &ControlInputs) -> ControlOutput {
        let dt_s = safety::step_dt_s(self.prev_now, inp.now);
        self.prev_now = Some(inp.now);
        let sonar_age = std::time::Duration::from_millis(self.cfg.stale_sonar_ms);
        self.view.fill(inp.laser, inp.sonar, inp.now, sonar_age);
        let m = self.cfg.side.mirror();
        let sector = |(lo, hi): (f64, f64)| {
            // Mirroring flips the sector across the heading.
            let (a, b) = (m * lo.to_radians(), m * hi.to_radians());
            (a.min(b), a.max(b))
        };
        let (slo, shi) = sector(SIDE_SECTOR_DEG);
        let (flo, fhi) = sector(FRONT_SECTOR_DEG);
        let d_side = self.view.sector_min(slo, shi);
        let d_front = self.view.sector_min(flo, fhi);
        // The same sector on the other side: the passage's other wall.
        let d_other = self.view.sector_min(-shi, -slo);

        if let Some(reason) = safety::stop_reason(inp, &self.cfg) {
            return self.stop(reason, d_side, d_front);
        }
        let reflex = self.bumper.step(
            inp.bumpers.any(),
            inp.velocity,
            &self.view,
            dt_s,
            m,
            &self.cfg,
        );
        let (mode, want) = match reflex {
            Reflex::Stop => return self.stop(StopReason::Bumper, d_side, d_front),
            Reflex::BackOff(cmd) => {
                self.avoiding = false;
                (ControlMode::BackOff, cmd)
            }
            Reflex::Inactive => {
                let explored = match self.cfg.mode {
                    DriveMode::WallFollow => None,
                    DriveMode::Explore => self.explore(inp, dt_s),
                };
                match explored {
                    Some(x) => {
                        self.avoiding = false;
                        x
                    }
                    None => {
                        self.progress.reset();
                        self.follow(d_side, d_front, d_other)
                    }
                }
            }
        };
        let cmd = self.limiter.limit(want, inp.velocity, dt_s, &self.cfg);
        ControlOutput {
            cmd,
            mode,
            d_right_m: d_side,
            d_front_m: d_front,
        }
    }

    /// The paper's behaviour: avoidance when something is near, the fuzzy
    /// follower otherwise.
    fn follow(
        &mut self,
        d_side: Option<f64>,
        d_front: Option<f64>,
        d_other: Option<f64>,
    ) -> (ControlMode, VelocityCommand) {
        let m = self.cfg.side.mirror();
        let a: Avoidance = avoid::assess(&self.view, &self.avoid, self.avoiding);
        self.avoiding = a.takeover.is_some();
        match a.takeover {
            Some(cmd) => (ControlMode::Avoid, cmd),
            None => {
                // Narrow passage: the fuzzy core reasons at the nominal
                // target; scaling both distances moves the target to the
                // passage's middle (d_F's heading geometry, d / sin(20° − ψ),
                // is scale-free).
                let k = self.cfg.wall_distance_m / passage_target_m(d_side, d_other, &self.cfg);
                let c = self
                    .follower
                    .command(d_side.map(|d| d * k), d_front.map(|d| d * k));
                let cmd = VelocityCommand {
                    v_mps: c.v_mps * a.speed_scale,
                    omega_radps: m * c.omega_radps,
                };
                (ControlMode::Follow, cmd)
            }
        }
    }

    /// Exploration's part of a step; `None` hands the step to the wall
    /// follower (no plan yet after a while, or the planner has gone quiet).
    fn explore(
        &mut self,
        inp: &ControlInputs,
        dt_s: f64,
    ) -> Option<(ControlMode, VelocityCommand)> {
        let now = inp.now;
        let stale = Duration::from_millis(self.cfg.stale_plan_ms);
        let plan = inp.guidance.plan.filter(|p| now.since(p.stamp) <= stale);
        let stand = (ControlMode::Wait, VelocityCommand::STOP);
        // No plan yet (the first comes within a planning period of the
        // first scan), or a planner gone quiet: the follower, which needs
        // no map, drives meanwhile.
        if self.explored {
            return Some((ControlMode::Explored, VelocityCommand::STOP));
        }
        let plan = plan?;
        if plan.state == ExploreState::Explored {
            self.progress.reset();
            self.explored = true;
            return Some((ControlMode::Explored, VelocityCommand::STOP));
        }
        // A sweep asked for and not yet turned.
        if let Some(id) = plan.sweep.filter(|id| self.swept != Some(*id)) {
            let turned = match self.sweeping {
                Some((sid, t)) if sid == id => t + inp.velocity.omega_radps.abs() * dt_s,
                _ => 0.0,
            };
            self.progress.reset();
            if turned >= 2.0 * std::f64::consts::PI {
                self.sweeping = None;
                self.swept = Some(id);
            } else {
                self.sweeping = Some((id, turned));
                let w = SWEEP_RADPS.min(self.cfg.max_turn_radps);
                return Some((
                    ControlMode::Sweep,
                    VelocityCommand {
                        v_mps: 0.0,
                        omega_radps: w,
                    },
                ));
            }
        }
        let Some(pose) = inp.guidance.map_pose.filter(|_| !plan.path.is_empty()) else {
            self.progress.reset();
            return Some(stand);
        };
        self.obstacles.clear();
        self.view
            .obstacles(SONAR_UNEXPLAINED_M, &mut self.obstacles);
        local::points_of(&self.obstacles, &mut self.points);
        let latency = inp.laser.map_or(0.0, |s| now.secs_since(s.stamp).max(0.0));
        let s = self.tracker.steer(
            plan,
            &pose,
            &self.points,
            latency,
            inp.velocity.v_mps,
            &self.local,
        );
        if s.at_goal {
            self.progress.reset();
            return Some(stand);
        }
        if let Some(odom) = inp.guidance.odom_pose {
            self.progress.update(now, &odom);
        }
        Some((ControlMode::Navigate, s.cmd))
    }

    fn stop(
        &mut self,
        reason: StopReason,
        d_side: Option<f64>,
        d_front: Option<f64>,
    ) -> ControlOutput {
        self.limiter.stopped();
        self.avoiding = false;
        ControlOutput {
            cmd: VelocityCommand::STOP,
            mode: ControlMode::Stop(reason),
            d_right_m: d_side,
            d_front_m: d_front,
        }
    }
}

/// The distance to keep from the followed wall: `wall_distance_m`, or half
/// the passage's width when the passage (followed wall to the wall
/// opposite, both seen abeam) is narrower than twice that; never so little
/// that sitting in the middle would hand control to avoidance.
pub fn passage_target_m(d_side: Option<f64>, d_other: Option<f64>, cfg: &ControlConfig) -> f64 {
    let floor = (cfg.safety_distance_m + avoid::RELEASE_MARGIN_M + 0.02).min(cfg.wall_distance_m);
    match (d_side, d_other) {
        (Some(a), Some(b)) if a + b < 2.0 * cfg.wall_distance_m => {
            (0.5 * (a + b)).clamp(floor, cfg.wall_distance_m)
        }
        _ => cfg.wall_distance_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fusemap_hal::sample::{BeamStatus, Pose2, SonarStatus};
    use proptest::prelude::*;
    use std::f64::consts::PI;

    /// A 181-beam scan of a wall parallel to the heading at `d` metres on the
    /// right (or left), nothing else in range.
    fn wall_scan(now: Stamp, d: f64, left: bool) -> LaserScan {
        let n = 181;
        let inc = PI / (n - 1) as f64;
        let mut ranges = Vec::new();
        let mut status = Vec::new();
        for i in 0..n {
            let a = -PI / 2.0 + inc * i as f64;
            let toward = if left { a.sin() } else { -a.sin() };
            if toward > 0.05 && d / toward < 8.0 {
                ranges.push((d / toward) as f32);
                status.push(BeamStatus::Valid);
            } else {
                ranges.push(8.0);
                status.push(BeamStatus::NoReturn);
            }
        }
        LaserScan {
            stamp: now,
            mount: Pose2::IDENTITY,
            angle_min_rad: -PI / 2.0,
            angle_increment_rad: inc,
            max_range_m: 8.0,
            ranges_m: ranges,
            status,
        }
    }

    fn far_sonar(now: Stamp) -> Vec<SonarReading> {
        (0..16u8)
            .map(|k| {
                let yaw = (247.5 - 22.5 * f64::from(k)).to_radians();
                SonarReading {
                    stamp: now,
                    index: k,
                    mount: Pose2::new(0.2 * yaw.cos(), 0.2 * yaw.sin(), yaw),
                    range_m: 5.0,
                    status: SonarStatus::NoEcho,
                }
            })
            .collect()
    }

    fn inputs<'a>(
        now: Stamp,
        laser: Option<&'a LaserScan>,
        sonar: &'a [SonarReading],
    ) -> ControlInputs<'a> {
        ControlInputs {
            now,
            laser,
            sonar,
            bumpers: Bumpers::default(),
            velocity: VelocityCommand::STOP,
            fault: None,
            guidance: Guidance::default(),
        }
    }

    #[test]
    fn passage_target_is_the_middle_of_narrow_passages_only() {
        let c = ControlConfig::default();
        assert_eq!(passage_target_m(Some(0.8), Some(3.0), &c), 0.8);
        assert_eq!(passage_target_m(Some(0.8), None, &c), 0.8);
        assert!((passage_target_m(Some(0.5), Some(0.8), &c) - 0.65).abs() < 1e-12);
        // A doorway narrower than the safety distance allows: the floor.
        let t = passage_target_m(Some(0.3), Some(0.3), &c);
        assert!(t > c.safety_distance_m + avoid::RELEASE_MARGIN_M);
    }

    #[test]
    fn no_scan_or_no_sonar_yet_is_a_stop_for_no_data() {
        let mut c = Controller::new(ControlConfig::default());
        let now = Stamp::from_secs_f64(1.0);
        let sonar = far_sonar(now);
        let out = c.step(&inputs(now, None, &sonar));
        assert_eq!(out.mode, ControlMode::Stop(StopReason::NoData));
        assert_eq!(out.cmd, VelocityCommand::STOP);
        let scan = wall_scan(now, 0.8, false);
        let out = c.step(&inputs(now, Some(&scan), &[]));
        assert_eq!(out.mode, ControlMode::Stop(StopReason::NoData));
    }

    #[test]
    fn sectors_follow_the_configured_side() {
        let now = Stamp::from_secs_f64(1.0);
        let sonar = far_sonar(now);
        let right = wall_scan(now, 0.8, false);
        let mut c = Controller::new(ControlConfig::default());
        let out = c.step(&inputs(now, Some(&right), &sonar));
        assert_eq!(out.mode, ControlMode::Follow);
        assert!((out.d_right_m.expect("wall") - 0.8).abs() < 0.01);
        assert!((out.d_front_m.expect("wall") - 0.8 / 20f64.to_radians().sin()).abs() < 0.02);

        // The same wall on the left, followed on the left: the same distances,
        // and an error of the same kind turns the mirrored way.
        let cfg = ControlConfig {
            side: WallSide::Left,
            ..ControlConfig::default()
        };
        let near_left = wall_scan(now, 0.6, true);
        let near_right = wall_scan(now, 0.6, false);
        let mut l = Controller::new(cfg);
        let mut r = Controller::new(ControlConfig::default());
        // Two steps each so dt > 0 lets the command move off zero.
        let later = Stamp::from_secs_f64(1.05);
        let (sl, sr) = (far_sonar(later), far_sonar(later));
        l.step(&inputs(now, Some(&near_left), &sonar));
        r.step(&inputs(now, Some(&near_right), &sonar));
        let left_scan = LaserScan {
            stamp: later,
            ..near_left
        };
        let right_scan = LaserScan {
            stamp: later,
            ..near_right
        };
        let ol = l.step(&inputs(later, Some(&left_scan), &sl));
        let or = r.step(&inputs(later, Some(&right_scan), &sr));
        assert!((ol.d_right_m.expect("left wall") - 0.6).abs() < 0.01);
        assert!(or.cmd.omega_radps > 0.0, "too near a right wall: turn left");
        assert!(ol.cmd.omega_radps < 0.0, "too near a left wall: turn right");
        assert!((ol.cmd.omega_radps + or.cmd.omega_radps).abs() < 1e-9);
    }

    #[test]
    fn a_late_scan_within_the_limit_still_drives_and_past_it_stops() {
        let cfg = ControlConfig::default();
        let limit = cfg.stale_laser_ms as f64 * 1e-3;
        let mut c = Controller::new(cfg);
        let scan = wall_scan(Stamp::from_secs_f64(1.0), 0.8, false);
        let at = |s: f64| Stamp::from_secs_f64(1.0 + s);
        let sonar = far_sonar(at(limit));
        let ok = c.step(&inputs(at(limit), Some(&scan), &sonar));
        assert_eq!(ok.mode, ControlMode::Follow);
        let sonar = far_sonar(at(limit + 0.001));
        let stale = c.step(&inputs(at(limit + 0.001), Some(&scan), &sonar));
        assert_eq!(stale.mode, ControlMode::Stop(StopReason::StaleLaser));
        assert_eq!(stale.cmd, VelocityCommand::STOP);
    }

    fn arb_status() -> impl Strategy<Value = BeamStatus> {
        prop_oneof![
            Just(BeamStatus::Valid),
            Just(BeamStatus::NoReturn),
            Just(BeamStatus::Dazzled),
            Just(BeamStatus::Error),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Whatever the sensors say, the command is finite and inside the
        /// limits, and a stop is exactly zero.
        #[test]
        fn any_inputs_give_a_finite_command_within_the_limits(
            beams in proptest::collection::vec((0.0f32..10.0, arb_status()), 1..50),
            sonar_ranges in proptest::collection::vec(0.0f32..6.0, 0..16),
            steps in proptest::collection::vec((1u64..300, any::<bool>(), -1.0f64..1.0), 1..20),
        ) {
            let cfg = ControlConfig::default();
            let mut c = Controller::new(cfg.clone());
            let mut now = Stamp::ZERO;
            let mut prev: Option<VelocityCommand> = None;
            for (dt_ms, bump, v) in steps {
                now = now.plus(std::time::Duration::from_millis(dt_ms));
                let n = beams.len();
                let scan = LaserScan {
                    stamp: now,
                    mount: Pose2::new(0.05, 0.0, 0.0),
                    angle_min_rad: -PI / 2.0,
                    angle_increment_rad: PI / n.max(2) as f64,
                    max_range_m: 8.0,
                    ranges_m: beams.iter().map(|b| b.0).collect(),
                    status: beams.iter().map(|b| b.1).collect(),
                };
                let mut sonar = far_sonar(now);
                for (s, &r) in sonar.iter_mut().zip(&sonar_ranges) {
                    s.range_m = r;
                    s.status = SonarStatus::Echo;
                }
                let inp = ControlInputs {
                    now,
                    laser: Some(&scan),
                    sonar: &sonar,
                    bumpers: Bumpers { stamp: now, pressed: u16::from(bump) },
                    velocity: VelocityCommand { v_mps: v * 0.4, omega_radps: v },
                    fault: None,
                    guidance: Guidance::default(),
                };
                let out = c.step(&inp);
                // The first step ramps from the measured velocity.
                let base = prev.unwrap_or(inp.velocity);
                prop_assert!(out.cmd.v_mps.is_finite() && out.cmd.omega_radps.is_finite());
                prop_assert!(out.cmd.v_mps.abs() <= cfg.max_speed_mps + 1e-12);
                prop_assert!(out.cmd.omega_radps.abs() <= cfg.max_turn_radps + 1e-12);
                if let ControlMode::Stop(_) = out.mode {
                    prop_assert_eq!(out.cmd, VelocityCommand::STOP);
                } else {
                    let dt = (dt_ms as f64 * 1e-3).min(safety::MAX_DT_S);
                    prop_assert!((out.cmd.v_mps - base.v_mps).abs() <= cfg.max_accel_mps2 * dt + 1e-9);
                    prop_assert!(
                        (out.cmd.omega_radps - base.omega_radps).abs()
                            <= cfg.max_turn_accel_radps2 * dt + 1e-9
                    );
                }
                prev = Some(out.cmd);
            }
        }
    }
}
