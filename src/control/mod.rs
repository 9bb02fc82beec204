//! Control: the fuzzy wall follower, obstacle avoidance and safety, as one
//! pure step function the daemon's control thread calls at a fixed rate
//! (model.md, "Fuzzy wall follower"; the paper's section III.C; issue 6,
//! "Control").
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
//! - [`safety::RateLimiter`]: speed and acceleration limits on what leaves.

pub mod avoid;
pub mod config;
pub mod fuzzy;
pub mod ranges;
pub mod safety;

use fusemap_hal::sample::{Bumpers, LaserScan, SonarReading, Stamp, VelocityCommand};

pub use config::{ControlConfig, WallSide};
pub use fuzzy::FuzzyFollower;

use avoid::{AvoidParams, Avoidance};
use ranges::RangeView;
use safety::{BumperReflex, RateLimiter, Reflex};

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
        Controller {
            follower: FuzzyFollower::new(side, front),
            avoid,
            cfg,
            view: RangeView::default(),
            limiter: RateLimiter::default(),
            bumper: BumperReflex::default(),
            avoiding: false,
            prev_now: None,
        }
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
                let a: Avoidance = avoid::assess(&self.view, &self.avoid, self.avoiding);
                self.avoiding = a.takeover.is_some();
                match a.takeover {
                    Some(cmd) => (ControlMode::Avoid, cmd),
                    None => {
                        let c = self.follower.command(d_side, d_front);
                        let cmd = VelocityCommand {
                            v_mps: c.v_mps * a.speed_scale,
                            omega_radps: m * c.omega_radps,
                        };
                        (ControlMode::Follow, cmd)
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
