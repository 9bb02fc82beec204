//! Safety: when the robot must not move, the bumper reflex, and the limits on
//! every command that leaves the controller: stale data or a fault stops the
//! robot within one control period, velocity and acceleration limits come
//! from the config, and a bumper hit stops the robot, which then backs off
//! and turns away. None of this is in the paper; `docs/model.md` ("Fuzzy wall
//! follower") names it as ours.
//!
//! Owns the stop conditions (checked first, every step; the stop they cause
//! is immediate, never rate-limited), the bumper state machine (stop, reverse
//! a short distance, turn away) and the rate limiter. It must never read a
//! clock or sensors on its own: time is the step's `now`, distances come from
//! the robot's measured velocity integrated over the steps.

use std::f64::consts::PI;
use std::time::Duration;

use fusemap_hal::sample::{Stamp, VelocityCommand};

use super::config::ControlConfig;
use super::ranges::RangeView;
use super::{ControlInputs, StopReason};

/// The largest step the rate limiter allows for: a late tick must not permit
/// a bigger jump than a quarter second's worth of acceleration.
pub const MAX_DT_S: f64 = 0.25;

/// Below these the robot counts as standing still after a bumper stop.
const STOPPED_MPS: f64 = 0.01;
const STOPPED_RADPS: f64 = 0.05;

/// If odometry never reports the stop, back off anyway after this long.
const STOP_WAIT_S: f64 = 1.0;

/// Reversing ends early when something is this close (centre distance, past
/// the robot's radius) in the direction of travel.
const BACKOFF_CLEARANCE_M: f64 = 0.07;

/// Why the robot must stand still this step, if it must. The order is the
/// priority: a fault first, then missing data, then stale data.
pub fn stop_reason(inp: &ControlInputs, cfg: &ControlConfig) -> Option<StopReason> {
    if let Some(f) = inp.fault {
        return Some(StopReason::Fault(f.to_string()));
    }
    let Some(scan) = inp.laser else {
        return Some(StopReason::NoData);
    };
    let Some(newest_sonar) = inp.sonar.iter().map(|s| s.stamp).max() else {
        return Some(StopReason::NoData);
    };
    if inp.now.since(scan.stamp) > Duration::from_millis(cfg.stale_laser_ms) {
        return Some(StopReason::StaleLaser);
    }
    if inp.now.since(newest_sonar) > Duration::from_millis(cfg.stale_sonar_ms) {
        return Some(StopReason::StaleSonar);
    }
    None
}

/// Clamps commands to the configured speeds and limits how fast they change.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RateLimiter {
    /// The previous command that left the controller, if any.
    prev: Option<VelocityCommand>,
}

impl RateLimiter {
    /// The command after the speed clamp and the acceleration limits over
    /// `dt_s` from the previous one (or from `current`, the robot's measured
    /// velocity, on the first step).
    pub fn limit(
        &mut self,
        want: VelocityCommand,
        current: VelocityCommand,
        dt_s: f64,
        cfg: &ControlConfig,
    ) -> VelocityCommand {
        let base = self.prev.unwrap_or(current);
        let dt = dt_s.clamp(0.0, MAX_DT_S);
        let v = want.v_mps.clamp(-cfg.max_speed_mps, cfg.max_speed_mps);
        let w = want
            .omega_radps
            .clamp(-cfg.max_turn_radps, cfg.max_turn_radps);
        let dv = cfg.max_accel_mps2 * dt;
        let dw = cfg.max_turn_accel_radps2 * dt;
        let out = VelocityCommand {
            v_mps: v.clamp(base.v_mps - dv, base.v_mps + dv),
            omega_radps: w.clamp(base.omega_radps - dw, base.omega_radps + dw),
        };
        self.prev = Some(out);
        out
    }

    /// Records an immediate stop: the next command ramps up from zero.
    pub fn stopped(&mut self) {
        self.prev = Some(VelocityCommand::STOP);
    }
}

/// Where the bumper reflex is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    Idle,
    /// Commanding zero until odometry says the robot stands still;
    /// `v_at_press_mps` is how it was moving when the bumper closed.
    Stopping {
        waited_s: f64,
        v_at_press_mps: f64,
    },
    /// Moving away from the contact: `dir` −1 reverses, +1 drives forward
    /// (when the contact is behind).
    Reversing {
        dir: f64,
        turn_sign: f64,
        travelled_m: f64,
        elapsed_s: f64,
    },
    /// Turning in place away from the contact side.
    Turning {
        turn_sign: f64,
        turned_rad: f64,
        elapsed_s: f64,
    },
}

/// What the reflex wants this step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Reflex {
    /// Nothing to do: the follower and avoidance have control.
    Inactive,
    /// Stand still now (not rate-limited).
    Stop,
    /// Backing off: this command (rate-limited like any other).
    BackOff(VelocityCommand),
}

/// The bumper reflex: on a press, stop; once stopped, back off
/// `backoff_distance_m` away from the contact; then turn `backoff_turn_deg`
/// away from it; then hand back. Which panel is which bit is unknown
/// (firmware-notes: rflex, bumpers), so the contact side is taken from the
/// nearest range reading at the moment of the stop.
#[derive(Clone, Debug, PartialEq)]
pub struct BumperReflex {
    phase: Phase,
    was_pressed: bool,
}

impl Default for BumperReflex {
    fn default() -> Self {
        BumperReflex {
            phase: Phase::Idle,
            was_pressed: false,
        }
    }
}

impl BumperReflex {
    /// True while a press is being handled.
    pub fn active(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// One step. `measured` is the robot's velocity (what moved it over the
    /// last `dt_s`); `side_mirror` is +1 following a right wall.
    pub fn step(
        &mut self,
        pressed: bool,
        measured: VelocityCommand,
        view: &RangeView,
        dt_s: f64,
        side_mirror: f64,
        cfg: &ControlConfig,
    ) -> Reflex {
        let dt = dt_s.clamp(0.0, MAX_DT_S);
        let new_press = pressed && !self.was_pressed;
        self.was_pressed = pressed;
        self.phase = match self.phase {
            Phase::Idle if pressed => Phase::Stopping {
                waited_s: 0.0,
                v_at_press_mps: measured.v_mps,
            },
            // Still pressed after the whole sequence is a new contact; a
            // fresh press while moving away means something else was hit.
            Phase::Reversing { .. } | Phase::Turning { .. } if new_press => Phase::Stopping {
                waited_s: 0.0,
                v_at_press_mps: measured.v_mps,
            },
            Phase::Stopping {
                waited_s,
                v_at_press_mps,
            } => {
                let still = measured.v_mps.abs() < STOPPED_MPS
                    && measured.omega_radps.abs() < STOPPED_RADPS;
                if still || waited_s + dt >= STOP_WAIT_S {
                    let (dir, turn_sign) = away_from_contact(view, v_at_press_mps, side_mirror);
                    Phase::Reversing {
                        dir,
                        turn_sign,
                        travelled_m: 0.0,
                        elapsed_s: 0.0,
                    }
                } else {
                    Phase::Stopping {
                        waited_s: waited_s + dt,
                        v_at_press_mps,
                    }
                }
            }
            Phase::Reversing {
                dir,
                turn_sign,
                travelled_m,
                elapsed_s,
            } => {
                let travelled_m = travelled_m + measured.v_mps.abs() * dt;
                let elapsed_s = elapsed_s + dt;
                // Odometry may not move (a wheel stuck): give up after three
                // times the nominal duration.
                let nominal_s = cfg.backoff_distance_m / cfg.backoff_speed_mps;
                let heading = if dir < 0.0 { PI } else { 0.0 };
                let blocked = view
                    .nearest_within(heading, 60f64.to_radians())
                    .is_some_and(|p| p.range_m < cfg.robot_radius_m + BACKOFF_CLEARANCE_M);
                if travelled_m >= cfg.backoff_distance_m
                    || elapsed_s >= 3.0 * nominal_s + 1.0
                    || blocked
                {
                    Phase::Turning {
                        turn_sign,
                        turned_rad: 0.0,
                        elapsed_s: 0.0,
                    }
                } else {
                    Phase::Reversing {
                        dir,
                        turn_sign,
                        travelled_m,
                        elapsed_s,
                    }
                }
            }
            Phase::Turning {
                turn_sign,
                turned_rad,
                elapsed_s,
            } => {
                let turned_rad = turned_rad + measured.omega_radps.abs() * dt;
                let elapsed_s = elapsed_s + dt;
                let goal = cfg.backoff_turn_deg.to_radians();
                let nominal_s = goal / cfg.backoff_turn_radps;
                if turned_rad >= goal || elapsed_s >= 3.0 * nominal_s + 1.0 {
                    Phase::Idle
                } else {
                    Phase::Turning {
                        turn_sign,
                        turned_rad,
                        elapsed_s,
                    }
                }
            }
            idle => idle,
        };
        match self.phase {
            Phase::Idle => Reflex::Inactive,
            Phase::Stopping { .. } => Reflex::Stop,
            Phase::Reversing { dir, .. } => Reflex::BackOff(VelocityCommand {
                v_mps: dir * cfg.backoff_speed_mps,
                omega_radps: 0.0,
            }),
            Phase::Turning { turn_sign, .. } => Reflex::BackOff(VelocityCommand {
                v_mps: 0.0,
                omega_radps: turn_sign * cfg.backoff_turn_radps,
            }),
        }
    }
}

/// Direction to move (−1 reverse, +1 forward) and to turn (+1 left) away
/// from the contact. A bumper closes against what the robot drove into, so
/// the direction of travel at the press decides; turning in place, the
/// nearest reading does. The turn goes away from the nearest reading in the
/// half the robot was moving into; with nothing seen there, away from the
/// followed wall.
fn away_from_contact(view: &RangeView, v_at_press_mps: f64, side_mirror: f64) -> (f64, f64) {
    let dir = if v_at_press_mps > STOPPED_MPS {
        -1.0
    } else if v_at_press_mps < -STOPPED_MPS {
        1.0
    } else {
        match view.nearest() {
            Some(p) if p.bearing_rad.cos() < 0.0 => 1.0,
            _ => -1.0,
        }
    };
    // The half the robot moved into is the one it now leaves.
    let into = if dir < 0.0 { 0.0 } else { PI };
    let turn = match view.nearest_within(into, std::f64::consts::FRAC_PI_2) {
        Some(p) if p.bearing_rad.sin().abs() > 5f64.to_radians().sin() => {
            -p.bearing_rad.sin().signum()
        }
        _ => side_mirror,
    };
    (dir, turn)
}

/// Signed seconds between two steps, zero if time went backwards.
pub fn step_dt_s(prev: Option<Stamp>, now: Stamp) -> f64 {
    prev.map_or(0.0, |p| now.secs_since(p).max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ranges::Polar;

    fn cfg() -> ControlConfig {
        ControlConfig::default()
    }

    #[test]
    fn limiter_clamps_speed_and_acceleration() {
        let c = cfg();
        let mut l = RateLimiter::default();
        let want = VelocityCommand {
            v_mps: 5.0,
            omega_radps: -5.0,
        };
        let first = l.limit(want, VelocityCommand::STOP, 0.05, &c);
        assert!((first.v_mps - c.max_accel_mps2 * 0.05).abs() < 1e-12);
        assert!((first.omega_radps + c.max_turn_accel_radps2 * 0.05).abs() < 1e-12);
        let mut last = first;
        for _ in 0..100 {
            last = l.limit(want, VelocityCommand::STOP, 0.05, &c);
        }
        assert_eq!(last.v_mps, c.max_speed_mps);
        assert_eq!(last.omega_radps, -c.max_turn_radps);
        // A late tick allows no more than MAX_DT_S of change.
        let back = l.limit(VelocityCommand::STOP, VelocityCommand::STOP, 10.0, &c);
        assert!((back.v_mps - (c.max_speed_mps - c.max_accel_mps2 * MAX_DT_S)).abs() < 1e-12);
        l.stopped();
        let after = l.limit(want, VelocityCommand::STOP, 0.0, &c);
        assert_eq!(after, VelocityCommand::STOP);
    }

    fn front_contact_view() -> RangeView {
        RangeView {
            laser: vec![Polar {
                bearing_rad: -0.3,
                range_m: 0.21,
            }],
            ..RangeView::default()
        }
    }

    #[test]
    fn bumper_press_stops_then_reverses_then_turns_away_then_releases() {
        let c = cfg();
        let view = front_contact_view();
        let mut b = BumperReflex::default();
        let moving = VelocityCommand {
            v_mps: 0.2,
            omega_radps: 0.0,
        };
        assert_eq!(
            b.step(false, moving, &view, 0.05, 1.0, &c),
            Reflex::Inactive
        );
        assert_eq!(b.step(true, moving, &view, 0.05, 1.0, &c), Reflex::Stop);
        // Still rolling: keeps stopping.
        assert_eq!(b.step(true, moving, &view, 0.05, 1.0, &c), Reflex::Stop);
        // Stopped: reverses (contact ahead).
        let Reflex::BackOff(cmd) = b.step(true, VelocityCommand::STOP, &view, 0.05, 1.0, &c) else {
            panic!("expected back-off");
        };
        assert!(cmd.v_mps < 0.0 && cmd.omega_radps == 0.0);
        // Reverse until the distance is covered (measured velocity).
        let rev = VelocityCommand {
            v_mps: -c.backoff_speed_mps,
            omega_radps: 0.0,
        };
        let steps = (c.backoff_distance_m / c.backoff_speed_mps / 0.05).ceil() as usize;
        let mut turned = None;
        for _ in 0..steps + 1 {
            if let Reflex::BackOff(cmd) = b.step(false, rev, &view, 0.05, 1.0, &c) {
                if cmd.v_mps == 0.0 {
                    turned = Some(cmd);
                    break;
                }
            }
        }
        let t = turned.expect("turns after reversing");
        // Contact on the right (bearing −0.3): turn left.
        assert!(t.omega_radps > 0.0);
        let spin = VelocityCommand {
            v_mps: 0.0,
            omega_radps: c.backoff_turn_radps,
        };
        let mut done = false;
        for _ in 0..40 {
            if b.step(false, spin, &view, 0.05, 1.0, &c) == Reflex::Inactive {
                done = true;
                break;
            }
        }
        assert!(done && !b.active());
    }

    #[test]
    fn a_new_press_while_backing_off_stops_again() {
        let c = cfg();
        let view = front_contact_view();
        let mut b = BumperReflex::default();
        b.step(true, VelocityCommand::STOP, &view, 0.05, 1.0, &c);
        assert!(matches!(
            b.step(true, VelocityCommand::STOP, &view, 0.05, 1.0, &c),
            Reflex::BackOff(_)
        ));
        b.step(false, VelocityCommand::STOP, &view, 0.05, 1.0, &c);
        assert_eq!(
            b.step(true, VelocityCommand::STOP, &view, 0.05, 1.0, &c),
            Reflex::Stop
        );
    }

    #[test]
    fn back_off_direction_opposes_the_travel_at_the_press() {
        let view = RangeView {
            laser: vec![Polar {
                bearing_rad: 3.0,
                range_m: 0.21,
            }],
            ..RangeView::default()
        };
        // Turning in place when the bumper closed: the reading behind decides;
        // it is behind-left (bearing 3.0 rad), so turn right.
        assert_eq!(away_from_contact(&view, 0.0, 1.0), (1.0, -1.0));
        // Reversing into something: drive forward whatever the ranges say.
        assert_eq!(
            away_from_contact(&RangeView::default(), -0.1, 1.0),
            (1.0, 1.0)
        );
        // Driving forward: reverse; nothing seen ahead, turn away from a left wall.
        assert_eq!(away_from_contact(&view, 0.2, -1.0), (-1.0, -1.0));
    }

    #[test]
    fn step_dt_is_zero_first_and_when_time_runs_backwards() {
        assert_eq!(step_dt_s(None, Stamp(5)), 0.0);
        assert_eq!(step_dt_s(Some(Stamp(10)), Stamp(5)), 0.0);
        assert!((step_dt_s(Some(Stamp::ZERO), Stamp::from_secs_f64(0.05)) - 0.05).abs() < 1e-12);
    }
}
