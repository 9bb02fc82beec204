//! The RFLEX procedures as a state machine: init, keep-alive, odometry,
//! sonar, bumpers, battery, silence detection and shutdown.
//!
//! Owns what the driver must do and when, but not how bytes move: input is
//! the bytes that arrived (decoded here with [`FrameDecoder`]), velocity
//! commands and `now`; output is [`Action`](crate::device::Action)s (bytes to send) and [`Event`]s
//! (samples, up, down, warnings) through the [`device::Session`] trait. It
//! never does I/O, never reads a clock and never sleeps, so every timeout is
//! unit-tested by passing times. Implements `firmware-notes/rflex.md`
//! §Session (the init sequence, the keep-alive, odometry integration).

use std::collections::VecDeque;
use std::time::Duration;

use thiserror::Error;

use super::frame::{DecoderStats, Frame, FrameDecoder};
use super::message::{
    Command, Conversions, Report, BUMPER_ADDR_HIGH, BUMPER_ADDR_LOW, SONAR_NO_ECHO,
};
use crate::device::{self, LinkStats, Outbox};
use crate::sample::{
    wrap_angle, BatteryState, Bumpers, Odometry, Pose2, SonarReading, SonarStatus, SonarSweep,
    Stamp, VelocityCommand,
};

/// Sonar timing for SONAR_RUN, in microseconds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SonarTiming {
    /// How long each transducer listens for its echo.
    pub echo_delay_us: u32,
    /// Pause between two pings.
    pub ping_delay_us: u32,
    /// Pause after a whole set has fired.
    pub set_delay_us: u32,
}

impl Default for SonarTiming {
    /// The Magellan Pro's: 30 ms listening, 1.25 ms between pings.
    fn default() -> Self {
        SonarTiming {
            echo_delay_us: 30_000,
            ping_delay_us: 1_250,
            set_delay_us: 0,
        }
    }
}

/// Where the sonars are and how raw ids map onto them.
#[derive(Clone, Debug, PartialEq)]
pub struct SonarLayout {
    /// Transducers in use per bank; raw id = bank × 16 + index in bank.
    pub banks: Vec<u8>,
    /// Pose of each transducer in the robot frame, in output order.
    pub poses: Vec<Pose2>,
    /// Ranges at or beyond this are "no echo" (the echo window's reach).
    pub max_range_m: f64,
}

impl SonarLayout {
    /// The Magellan Pro's ring: 16 sonars, 200 mm radius, 22.5° apart,
    /// transducer k at 247.5° − 22.5°·k (Player's `magellan.cfg`).
    pub fn magellan_pro() -> SonarLayout {
        let poses = (0..16)
            .map(|k| {
                let yaw = (247.5 - 22.5 * k as f64).to_radians();
                Pose2::new(0.2 * yaw.cos(), 0.2 * yaw.sin(), wrap_angle(yaw))
            })
            .collect();
        SonarLayout {
            banks: vec![8, 8],
            poses,
            max_range_m: 5.0,
        }
    }

    /// Output index of a raw sonar id, if that transducer is in use.
    pub fn index_of(&self, raw_id: u8) -> Option<usize> {
        let bank = (raw_id / 16) as usize;
        let within = raw_id % 16;
        let count = *self.banks.get(bank)?;
        if within >= count {
            return None;
        }
        let before: usize = self.banks[..bank].iter().map(|&c| c as usize).sum();
        Some(before + within as usize)
    }

    /// Raw id of an output index (what the mock sends).
    pub fn raw_id_of(&self, index: usize) -> Option<u8> {
        let mut rest = index;
        for (bank, &count) in self.banks.iter().enumerate() {
            if rest < count as usize {
                return u8::try_from(bank * 16 + rest).ok();
            }
            rest -= count as usize;
        }
        None
    }

    /// Number of transducers in use.
    pub fn count(&self) -> usize {
        self.banks.iter().map(|&c| c as usize).sum()
    }
}

/// Everything the session needs to know about the robot.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionConfig {
    /// Device units of the base (odometry, sonar, battery).
    pub conversions: Conversions,
    /// Odometry report period asked of the base.
    pub odometry_period_us: u32,
    /// Bumper (digital I/O) report period asked of the base.
    pub dio_period_us: u32,
    /// Translational acceleration sent with every motion command.
    pub trans_accel_mps2: f64,
    /// Rotational acceleration sent with every motion command.
    pub rot_accel_radps2: f64,
    /// Speed commands are clamped to, metres per second.
    pub max_speed_mps: f64,
    /// Turn rate commands are clamped to, radians per second.
    pub max_turn_radps: f64,
    /// Release the brake during init (motors on).
    pub release_brake: bool,
    /// Sonar timing, or `None` to leave the sonar off.
    pub sonar: Option<SonarTiming>,
    /// Where the sonars are and how their raw ids map.
    pub sonar_layout: SonarLayout,
    /// Turn the IR sensors on.
    pub ir: bool,
    /// Resend the velocity pair this often (the base's watchdog must stay fed).
    pub command_period: Duration,
    /// A command older than this is replaced by a stop.
    pub command_timeout: Duration,
    /// Ask for battery status this often.
    pub status_period: Duration,
    /// No odometry report for this long is a fault.
    pub silence_timeout: Duration,
    /// Minimum gap between two commands on the wire.
    pub command_gap: Duration,
    /// Odometry steps beyond `margin × max speed × Δt + slack` are rejected.
    pub jump_margin: f64,
    /// Slack added to the translation bound, metres.
    pub jump_slack_m: f64,
    /// Slack added to the rotation bound, radians.
    pub jump_slack_rad: f64,
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            conversions: Conversions::default(),
            odometry_period_us: 100_000,
            dio_period_us: 100_000,
            trans_accel_mps2: 0.5,
            rot_accel_radps2: 1.5,
            max_speed_mps: 0.6,
            max_turn_radps: 1.5,
            release_brake: true,
            sonar: Some(SonarTiming::default()),
            sonar_layout: SonarLayout::magellan_pro(),
            ir: false,
            command_period: Duration::from_millis(100),
            command_timeout: Duration::from_millis(500),
            status_period: Duration::from_secs(2),
            silence_timeout: Duration::from_secs(1),
            command_gap: Duration::from_millis(3),
            jump_margin: 3.0,
            jump_slack_m: 0.05,
            jump_slack_rad: 0.1,
        }
    }
}

/// Something went wrong that the daemon must hear about.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum Fault {
    /// No odometry report for `silent_for` (a `Down`).
    #[error("no report for {} ms; re-running init", .silent_for.as_millis())]
    Silent {
        /// How long the base has been quiet.
        silent_for: Duration,
    },
    /// An odometry step too large to be real was rejected (a `Warning`).
    #[error("odometry step of {step_m:.3} m / {turn_rad:.3} rad rejected")]
    OdometryJump {
        /// The translation the counters claimed.
        step_m: f64,
        /// The rotation the counters claimed.
        turn_rad: f64,
    },
    /// The link failed; the driver is reopening it (a `Down`).
    #[error("link lost: {reason}")]
    Disconnected {
        /// What the link said.
        reason: String,
    },
}

/// What the base measures.
#[derive(Clone, Debug, PartialEq)]
pub enum Sample {
    /// Integrated wheel odometry.
    Odometry(Odometry),
    /// The sonar readings of one sweep.
    Sonar(SonarSweep),
    /// The bumper contacts, when they change.
    Bumpers(Bumpers),
    /// Battery voltage and brake state.
    Battery(BatteryState),
}

/// What the RFLEX driver publishes.
pub type Event = device::Event<Sample, Fault>;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Idle,
    Init,
    Running,
    ShuttingDown,
    Done,
}

/// Counters for logs and the run summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SessionStats {
    /// Commands written to the base.
    pub commands_sent: u64,
    /// Reports decoded from the base.
    pub reports: u64,
    /// Odometry samples published.
    pub odometry_published: u64,
    /// Odometry steps rejected as implausible.
    pub odometry_jumps_rejected: u64,
    /// Sonar readings taken into sweeps.
    pub sonar_readings: u64,
    /// Sonar readings from transducers not in the layout.
    pub unknown_sonar_ids: u64,
    /// Frames with a port/opcode the session does not know.
    pub unknown_messages: u64,
    /// Frames that did not decode as their message.
    pub bad_messages: u64,
    /// Silences detected.
    pub silences: u64,
    /// Stops sent because the daemon's command went stale.
    pub stale_command_stops: u64,
}

#[derive(Clone, Copy, Debug, Default)]
struct OdoState {
    /// Last raw readings integrated: (distance, bearing).
    base: Option<(i32, i32)>,
    /// Latest raw translation reading and velocity, not yet integrated.
    trans: Option<(i32, i32)>,
    base_stamp: Stamp,
    rejected_in_row: u32,
    pose: Pose2,
}

/// The RFLEX host-side session.
#[derive(Debug)]
pub struct Session {
    cfg: SessionConfig,
    phase: Phase,
    queue: VecDeque<Command>,
    next_send_at: Stamp,
    last_report_at: Option<Stamp>,
    silent: bool,
    command: VelocityCommand,
    command_at: Option<Stamp>,
    stale_stop_sent: bool,
    next_velocity_at: Stamp,
    next_status_at: Stamp,
    odo: OdoState,
    sonar_pending: SonarSweep,
    bumpers: u16,
    decoder: FrameDecoder,
    out: Outbox<Sample, Fault>,
    stats: SessionStats,
}

impl From<SessionConfig> for Session {
    fn from(cfg: SessionConfig) -> Session {
        Session {
            cfg,
            phase: Phase::Idle,
            queue: VecDeque::new(),
            next_send_at: Stamp::ZERO,
            last_report_at: None,
            silent: false,
            command: VelocityCommand::STOP,
            command_at: None,
            stale_stop_sent: false,
            next_velocity_at: Stamp::ZERO,
            next_status_at: Stamp::ZERO,
            odo: OdoState::default(),
            sonar_pending: SonarSweep::default(),
            bumpers: 0,
            decoder: FrameDecoder::new(),
            out: Outbox::default(),
            stats: SessionStats::default(),
        }
    }
}

impl device::Session for Session {
    type Command = VelocityCommand;
    type Sample = Sample;
    type Fault = Fault;

    /// Starts (or restarts, after a reconnect or a silence) the init
    /// sequence.
    ///
    /// The integrated pose is kept across restarts; the raw counters are
    /// re-baselined because a power-cycled base starts them again.
    fn start(&mut self, now: Stamp) {
        let c = &self.cfg;
        let mut q = VecDeque::new();
        q.push_back(Command::MotSystemReportReq {
            raw_period_us: c.odometry_period_us,
            axis_mask: 3,
        });
        q.push_back(Command::DioReportsReq {
            raw_period_us: c.dio_period_us,
        });
        q.push_back(Command::MotSetDefaults);
        q.extend(
            c.conversions
                .init_pair(c.trans_accel_mps2, c.rot_accel_radps2),
        );
        if c.release_brake {
            q.push_back(Command::MotBrakeRelease);
        }
        if let Some(t) = c.sonar {
            q.push_back(Command::SonarRun {
                raw_echo_delay_us: t.echo_delay_us,
                raw_ping_delay_us: t.ping_delay_us,
                raw_set_delay_us: t.set_delay_us,
                mode: 2,
            });
        }
        if c.ir {
            q.push_back(Command::IrRun {
                raw_params: [0, 70, 10, 20, 150],
                run: 2,
            });
        }
        q.push_back(Command::SysStatusRequest);
        self.queue = q;
        self.phase = Phase::Init;
        self.next_send_at = now;
        self.last_report_at = Some(now);
        self.silent = false;
        self.odo.base = None;
        self.odo.trans = None;
        self.odo.rejected_in_row = 0;
        self.next_velocity_at = now;
        self.next_status_at = now.plus(self.cfg.status_period);
        self.sonar_pending = SonarSweep::default();
        self.decoder.reset();
    }

    fn receive(&mut self, bytes: &[u8], at: Stamp) {
        for &b in bytes {
            // Dropped frames are counted by the decoder; the driver logs them.
            if let Some(Ok(f)) = self.decoder.push(b) {
                self.on_frame(&f, at);
            }
        }
    }

    /// A new velocity command from the control loop (clamped to the limits).
    fn command(&mut self, cmd: VelocityCommand, now: Stamp) {
        let clamp = |x: f64, lim: f64| {
            if x.is_finite() {
                x.clamp(-lim, lim)
            } else {
                0.0
            }
        };
        let cmd = VelocityCommand {
            v_mps: clamp(cmd.v_mps, self.cfg.max_speed_mps),
            omega_radps: clamp(cmd.omega_radps, self.cfg.max_turn_radps),
        };
        let changed = cmd != self.command;
        self.command = cmd;
        self.command_at = Some(now);
        self.stale_stop_sent = false;
        if changed && self.phase == Phase::Running {
            // Send at once rather than waiting for the next resend tick.
            self.next_velocity_at = now;
        }
    }

    /// Advances timers: sends what is due, detects silence.
    fn poll(&mut self, now: Stamp) {
        if matches!(self.phase, Phase::Idle | Phase::Done) {
            return;
        }
        if let Some(at) = self.last_report_at {
            let silent_for = now.since(at);
            if !self.silent && silent_for >= self.cfg.silence_timeout && !self.is_stopping() {
                self.stats.silences += 1;
                self.out.down(Fault::Silent { silent_for });
                // A base that went quiet may have been reset: run init again
                // (keeping the silence flag so the fault is reported once).
                let keep = self.last_report_at;
                device::Session::start(self, now);
                self.silent = true;
                self.last_report_at = keep;
            }
        }
        if self.phase == Phase::Init && self.queue.is_empty() {
            self.phase = Phase::Running;
        }
        if self.phase == Phase::Running {
            if now >= self.next_velocity_at {
                let cmd = self.effective_command(now);
                if cmd == VelocityCommand::STOP
                    && self.command_at.is_some()
                    && !self.stale_stop_sent
                    && self.command != VelocityCommand::STOP
                {
                    self.stats.stale_command_stops += 1;
                    self.stale_stop_sent = true;
                }
                // Replace any pair still queued: only the newest matters.
                self.queue
                    .retain(|c| !matches!(c, Command::MotAxisSetDir { .. }));
                self.queue.extend(self.cfg.conversions.velocity_pair(
                    cmd.v_mps,
                    cmd.omega_radps,
                    self.cfg.trans_accel_mps2,
                    self.cfg.rot_accel_radps2,
                ));
                self.next_velocity_at = now.plus(self.cfg.command_period);
            }
            if now >= self.next_status_at {
                if !self.queue.contains(&Command::SysStatusRequest) {
                    self.queue.push_back(Command::SysStatusRequest);
                }
                self.next_status_at = now.plus(self.cfg.status_period);
            }
        }
        if now >= self.next_send_at {
            if let Some(cmd) = self.queue.pop_front() {
                self.stats.commands_sent += 1;
                self.out.send(cmd.encode());
                self.next_send_at = now.plus(self.cfg.command_gap);
            }
        }
        if self.phase == Phase::ShuttingDown && self.queue.is_empty() {
            self.phase = Phase::Done;
        }
    }

    fn next_deadline(&self) -> Option<Stamp> {
        let mut t = match self.phase {
            Phase::Idle | Phase::Done => return None,
            Phase::Init | Phase::ShuttingDown => self.next_send_at,
            Phase::Running => self.next_velocity_at.min(self.next_status_at),
        };
        if !self.queue.is_empty() {
            t = t.min(self.next_send_at);
        }
        if let (Some(at), false, false) = (self.last_report_at, self.silent, self.is_stopping()) {
            t = t.min(at.plus(self.cfg.silence_timeout));
        }
        Some(t)
    }

    /// Starts the shutdown sequence: stop, brake, sensors and reports off.
    fn begin_shutdown(&mut self, now: Stamp) {
        if self.is_stopping() {
            return;
        }
        let c = &self.cfg;
        let mut q = VecDeque::new();
        q.extend(
            c.conversions
                .velocity_pair(0.0, 0.0, c.trans_accel_mps2, c.rot_accel_radps2),
        );
        q.push_back(Command::MotBrakeSet);
        q.push_back(Command::SonarRun {
            raw_echo_delay_us: 0,
            raw_ping_delay_us: 0,
            raw_set_delay_us: 0,
            mode: 0,
        });
        q.push_back(Command::IrRun {
            raw_params: [0; 5],
            run: 0,
        });
        q.push_back(Command::MotSystemReportReq {
            raw_period_us: 0,
            axis_mask: 0,
        });
        q.push_back(Command::DioReportsReq { raw_period_us: 0 });
        q.push_back(Command::MotSetDefaults);
        self.queue = q;
        self.phase = Phase::ShuttingDown;
        self.next_send_at = self.next_send_at.min(now);
    }

    /// True once the shutdown sequence has been sent.
    fn is_done(&self) -> bool {
        self.phase == Phase::Done
    }

    /// Never: every RFLEX fault is recovered by re-running init.
    fn is_failed(&self) -> bool {
        false
    }

    fn link_lost(&mut self, reason: &str, _now: Stamp) {
        if !self.is_stopping() {
            self.phase = Phase::Idle;
        }
        self.queue.clear();
        self.out.clear_actions();
        self.out.down(Fault::Disconnected {
            reason: reason.to_string(),
        });
    }

    fn outbox(&mut self) -> &mut Outbox<Sample, Fault> {
        &mut self.out
    }

    fn link_stats(&self) -> LinkStats {
        self.decoder.stats().into()
    }
}

impl Session {
    /// A session that has not started.
    pub fn new(cfg: SessionConfig) -> Session {
        Session::from(cfg)
    }

    /// Protocol counters.
    pub fn stats(&self) -> SessionStats {
        self.stats
    }

    /// The frame decoder's counters.
    pub fn decoder_stats(&self) -> DecoderStats {
        self.decoder.stats()
    }

    /// What the session was built with.
    pub fn config(&self) -> &SessionConfig {
        &self.cfg
    }

    /// The odometry pose integrated so far.
    pub fn pose(&self) -> Pose2 {
        self.odo.pose
    }

    /// True while shutting down or done.
    pub fn is_stopping(&self) -> bool {
        matches!(self.phase, Phase::ShuttingDown | Phase::Done)
    }

    /// The command currently sent to the base (a stop if the last is stale).
    pub fn effective_command(&self, now: Stamp) -> VelocityCommand {
        match self.command_at {
            Some(at) if now.since(at) <= self.cfg.command_timeout => self.command,
            _ => VelocityCommand::STOP,
        }
    }

    /// Handles one decoded frame from the base.
    pub fn on_frame(&mut self, frame: &Frame, now: Stamp) {
        let report = match Report::from_frame(frame) {
            Ok(r) => r,
            Err(super::message::MessageError::Unknown { .. }) => {
                self.stats.unknown_messages += 1;
                return;
            }
            Err(_) => {
                self.stats.bad_messages += 1;
                return;
            }
        };
        self.stats.reports += 1;
        match report {
            Report::Motor {
                axis,
                raw_position,
                raw_velocity,
                ..
            } => {
                self.last_report_at = Some(now);
                self.silent = false;
                if self.phase == Phase::Running {
                    let c = &self.cfg;
                    let (period_ms, sonar) = (c.odometry_period_us / 1000, c.sonar.is_some());
                    self.out.up(|| {
                        format!(
                            "odometry every {period_ms} ms, sonar {}",
                            if sonar { "on" } else { "off" }
                        )
                    });
                }
                match axis {
                    0 => self.odo.trans = Some((raw_position, raw_velocity)),
                    1 => self.integrate(raw_position, raw_velocity, now),
                    _ => self.stats.bad_messages += 1,
                }
            }
            Report::Sonar { readings, .. } => self.on_sonar(&readings, now),
            Report::Dio {
                address, raw_value, ..
            } => {
                let bits = raw_value & 0xFF;
                match address {
                    BUMPER_ADDR_LOW => self.bumpers = (self.bumpers & 0xFF00) | bits,
                    BUMPER_ADDR_HIGH => self.bumpers = (self.bumpers & 0x00FF) | (bits << 8),
                    _ => return,
                }
                self.out.data(Sample::Bumpers(Bumpers {
                    stamp: now,
                    pressed: self.bumpers,
                }));
            }
            Report::SysStatus {
                raw_voltage,
                brake_engaged,
                ..
            } => {
                if let Some(v) = self.cfg.conversions.volts(raw_voltage) {
                    self.out.data(Sample::Battery(BatteryState {
                        stamp: now,
                        volts: v as f32,
                        brake_engaged,
                    }));
                }
            }
            Report::Ir { .. } | Report::Joystick { .. } => {}
        }
    }

    fn integrate(&mut self, raw_b: i32, raw_w: i32, now: Stamp) {
        let Some((raw_d, raw_v)) = self.odo.trans else {
            // Quirk: rotation follows translation in each period; without a
            // translation reading there is nothing to pair it with yet.
            return;
        };
        let conv = self.cfg.conversions;
        let Some((base_d, base_b)) = self.odo.base else {
            self.odo.base = Some((raw_d, raw_b));
            self.odo.base_stamp = now;
            return;
        };
        // Counters are 32-bit and wrap; consecutive differences do not.
        let step_m = conv.distance_m(raw_d.wrapping_sub(base_d) as i64);
        let turn_rad = conv.angle_rad(raw_b.wrapping_sub(base_b) as i64);
        let dt = now
            .secs_since(self.odo.base_stamp)
            .max(self.cfg.odometry_period_us as f64 * 1e-6);
        let lim_m = self.cfg.jump_margin * self.cfg.max_speed_mps * dt + self.cfg.jump_slack_m;
        let lim_rad = self.cfg.jump_margin * self.cfg.max_turn_radps * dt + self.cfg.jump_slack_rad;
        if step_m.abs() > lim_m || turn_rad.abs() > lim_rad {
            self.stats.odometry_jumps_rejected += 1;
            self.odo.rejected_in_row += 1;
            self.out.warn(Fault::OdometryJump { step_m, turn_rad });
            if self.odo.rejected_in_row >= 3 {
                // Three implausible steps in a row: the counters were reset
                // (or jumped for good). Take the new values as the baseline.
                self.odo.base = Some((raw_d, raw_b));
                self.odo.base_stamp = now;
                self.odo.rejected_in_row = 0;
            }
            return;
        }
        self.odo.rejected_in_row = 0;
        self.odo.base = Some((raw_d, raw_b));
        self.odo.base_stamp = now;
        let p = &mut self.odo.pose;
        // Rotate first, then translate along the new heading (as Player does).
        p.theta_rad = wrap_angle(p.theta_rad + turn_rad);
        p.x_m += step_m * p.theta_rad.cos();
        p.y_m += step_m * p.theta_rad.sin();
        self.stats.odometry_published += 1;
        self.out.data(Sample::Odometry(Odometry {
            stamp: now,
            pose: *p,
            v_mps: conv.distance_m(raw_v as i64),
            omega_radps: conv.angle_rad(raw_w as i64),
        }));
    }

    fn on_sonar(&mut self, readings: &[(u8, u16)], now: Stamp) {
        for &(raw_id, raw_range) in readings {
            let layout = &self.cfg.sonar_layout;
            let Some(index) = layout.index_of(raw_id) else {
                self.stats.unknown_sonar_ids += 1;
                continue;
            };
            let Some(&mount) = layout.poses.get(index) else {
                self.stats.unknown_sonar_ids += 1;
                continue;
            };
            let range_m = self.cfg.conversions.sonar_range_m(raw_range);
            let no_echo = raw_range >= SONAR_NO_ECHO || range_m >= layout.max_range_m;
            let reading = SonarReading {
                stamp: now,
                index: index as u8,
                mount,
                range_m: if no_echo {
                    layout.max_range_m as f32
                } else {
                    range_m as f32
                },
                status: if no_echo {
                    SonarStatus::NoEcho
                } else {
                    SonarStatus::Echo
                },
            };
            if self
                .sonar_pending
                .readings
                .iter()
                .any(|r| r.index == reading.index)
            {
                self.flush_sonar();
            }
            self.stats.sonar_readings += 1;
            self.sonar_pending.readings.push(reading);
            self.sonar_pending.stamp = now;
        }
        if self.sonar_pending.readings.len() >= self.cfg.sonar_layout.count() {
            self.flush_sonar();
        }
    }

    fn flush_sonar(&mut self) {
        if !self.sonar_pending.readings.is_empty() {
            let sweep = std::mem::take(&mut self.sonar_pending);
            self.out.data(Sample::Sonar(sweep));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::{Action, Session as _};
    use crate::rflex::message::Axis;
    use std::f64::consts::PI;

    fn ms(n: i64) -> Stamp {
        Stamp(n * 1_000_000)
    }

    fn sent_commands(actions: &[Action]) -> Vec<Command> {
        let mut d = FrameDecoder::new();
        let mut out = vec![];
        for a in actions {
            if let Action::Send(b) = a {
                d.feed(b, |r| {
                    out.push(Command::from_frame(&r.expect("frame")).expect("cmd"))
                });
            }
        }
        out
    }

    /// Everything the session queued, in order.
    #[derive(Default)]
    struct Out {
        actions: Vec<Action>,
        events: Vec<Event>,
    }

    impl Out {
        fn take(&mut self, s: &mut Session) {
            self.actions.extend(std::iter::from_fn(|| s.next_action()));
            self.events.extend(std::iter::from_fn(|| s.next_event()));
        }

        fn clear(&mut self) {
            *self = Out::default();
        }
    }

    fn poll(s: &mut Session, now: Stamp, out: &mut Out) {
        s.poll(now);
        out.take(s);
    }

    fn frame(s: &mut Session, f: &Frame, now: Stamp, out: &mut Out) {
        s.on_frame(f, now);
        out.take(s);
    }

    fn run_until(s: &mut Session, from: i64, to: i64) -> Out {
        let mut out = Out::default();
        for t in from..=to {
            poll(s, ms(t), &mut out);
        }
        out
    }

    fn motor(s: &mut Session, now: Stamp, d: i32, b: i32, out: &mut Out) {
        for (axis, pos) in [(0u8, d), (1u8, b)] {
            let f = Report::Motor {
                raw_rv: 0,
                raw_timestamp: 0,
                axis,
                raw_position: pos,
                raw_velocity: 0,
                raw_acceleration: 0,
                raw_torque: 0,
            }
            .to_frame(0);
            frame(s, &f, now, out);
        }
    }

    /// A default session, initialised and running by 100 ms.
    fn running() -> Session {
        let mut s = Session::new(SessionConfig::default());
        s.start(ms(0));
        run_until(&mut s, 0, 100);
        s
    }

    fn vel(v_mps: f64, omega_radps: f64) -> VelocityCommand {
        VelocityCommand { v_mps, omega_radps }
    }

    /// A motion command's (axis, raw velocity, raw torque).
    fn drive(c: &Command) -> Option<(Axis, u32, u32)> {
        match *c {
            Command::MotAxisSetDir {
                axis,
                raw_velocity,
                raw_torque,
                ..
            } => Some((axis, raw_velocity, raw_torque)),
            _ => None,
        }
    }

    #[test]
    fn init_sends_the_documented_sequence_with_gaps() {
        let mut s = Session::new(SessionConfig::default());
        s.start(ms(0));
        let mut out = Out::default();
        poll(&mut s, ms(0), &mut out);
        poll(&mut s, ms(1), &mut out);
        assert_eq!(
            sent_commands(&out.actions).len(),
            1,
            "the gap holds back the second command"
        );
        let out = run_until(&mut s, 2, 60);
        let mut cmds = vec![Command::MotSystemReportReq {
            raw_period_us: 100_000,
            axis_mask: 3,
        }];
        cmds.extend(sent_commands(&out.actions));
        assert_eq!(
            cmds[1],
            Command::DioReportsReq {
                raw_period_us: 100_000
            }
        );
        assert_eq!(cmds[2], Command::MotSetDefaults);
        assert_eq!(drive(&cmds[3]), Some((Axis::Translation, 0, 0)));
        assert_eq!(
            drive(&cmds[4]).map(|(a, v, _)| (a, v)),
            Some((Axis::Rotation, 0))
        );
        assert_eq!(cmds[5], Command::MotBrakeRelease);
        assert!(matches!(
            cmds[6],
            Command::SonarRun {
                raw_echo_delay_us: 30_000,
                raw_ping_delay_us: 1_250,
                mode: 2,
                ..
            }
        ));
        assert_eq!(cmds[7], Command::SysStatusRequest);
        // Then the keep-alive velocity pair (a stop: no command yet).
        assert_eq!(drive(&cmds[8]).map(|(_, v, t)| (v, t)), Some((0, 30_000)));
    }

    #[test]
    fn velocity_pair_is_resent_at_the_command_period() {
        let mut s = running();
        s.command(vel(0.3, 0.0), ms(100));
        let mut out = Out::default();
        for t in 101..=1000 {
            if t % 100 == 0 {
                motor(&mut s, ms(t), 0, 0, &mut out);
            }
            if t % 50 == 0 {
                s.command(vel(0.3, 0.0), ms(t));
            }
            poll(&mut s, ms(t), &mut out);
        }
        let pairs = sent_commands(&out.actions)
            .iter()
            .filter(|c| matches!(drive(c), Some((Axis::Translation, 9381, _))))
            .count();
        assert!(
            (9..=11).contains(&pairs),
            "about 10 Hz over 0.9 s, got {pairs}"
        );
    }

    #[test]
    fn stale_command_becomes_a_stop() {
        let mut s = running();
        s.command(vel(0.3, 0.2), ms(100));
        let mut out = Out::default();
        for t in 101..=900 {
            if t % 100 == 0 {
                motor(&mut s, ms(t), 0, 0, &mut out);
            }
            poll(&mut s, ms(t), &mut out);
        }
        let trans: Vec<u32> = sent_commands(&out.actions)
            .iter()
            .filter_map(drive)
            .filter_map(|(a, v, _)| (a == Axis::Translation).then_some(v))
            .collect();
        assert_eq!(trans.first(), Some(&9381));
        assert_eq!(
            trans.last(),
            Some(&0),
            "after 500 ms without commands the base is told to stop"
        );
        assert_eq!(s.stats().stale_command_stops, 1);
    }

    #[test]
    fn odometry_integrates_rotate_then_translate_and_handles_wraparound() {
        let cfg = SessionConfig::default();
        let c = cfg.conversions;
        let mut s = Session::new(cfg);
        s.start(ms(0));
        run_until(&mut s, 0, 50);
        let mut out = Out::default();
        // Start near the top of the 32-bit range so the counter wraps.
        let d0 = i32::MAX - 1000;
        motor(&mut s, ms(100), d0, 0, &mut out);
        let turn = (c.angle_units_per_rad * PI / 8.0).round() as i32;
        let step = (0.05 * c.dist_units_per_m).round() as i32;
        motor(&mut s, ms(200), d0.wrapping_add(step), turn, &mut out);
        let odo: Vec<Odometry> = out
            .events
            .iter()
            .filter_map(|a| match a {
                Event::Data(Sample::Odometry(o)) => Some(*o),
                _ => None,
            })
            .collect();
        assert_eq!(odo.len(), 1);
        let p = odo[0].pose;
        assert!((p.theta_rad - PI / 8.0).abs() < 1e-3);
        let (sn, cs) = (PI / 8.0).sin_cos();
        assert!(
            (p.x_m - 0.05 * cs).abs() < 1e-4 && (p.y_m - 0.05 * sn).abs() < 1e-4,
            "{p:?}"
        );
    }

    #[test]
    fn odometry_jump_is_rejected_then_rebaselined_after_three() {
        let mut s = Session::new(SessionConfig::default());
        s.start(ms(0));
        run_until(&mut s, 0, 50);
        let mut out = Out::default();
        motor(&mut s, ms(100), 0, 0, &mut out);
        // 10 m in 0.1 s: impossible.
        for k in 0..3 {
            motor(&mut s, ms(200 + 100 * k), 312_718, 0, &mut out);
        }
        assert_eq!(s.stats().odometry_jumps_rejected, 3);
        assert_eq!(s.pose(), Pose2::IDENTITY);
        out.clear();
        motor(&mut s, ms(500), 312_718 + 3127, 0, &mut out);
        assert!(
            (s.pose().x_m - 0.1).abs() < 1e-3,
            "continues from the new baseline"
        );
    }

    #[test]
    fn silence_is_reported_once_reinitialises_and_recovery_is_reported() {
        let mut s = Session::new(SessionConfig::default());
        s.start(ms(0));
        let mut out = run_until(&mut s, 0, 100);
        motor(&mut s, ms(100), 0, 0, &mut out);
        out.clear();
        for t in 101..=2500 {
            poll(&mut s, ms(t), &mut out);
        }
        let faults: Vec<_> = out
            .events
            .iter()
            .filter(|a| matches!(a, Event::Down(Fault::Silent { .. })))
            .collect();
        assert_eq!(faults.len(), 1);
        assert!(
            sent_commands(&out.actions).contains(&Command::MotSystemReportReq {
                raw_period_us: 100_000,
                axis_mask: 3
            })
        );
        out.clear();
        motor(&mut s, ms(2600), 0, 0, &mut out);
        assert!(
            out.events.iter().any(|e| matches!(e, Event::Up(_))),
            "up again once reports return: {:?}",
            out.events
        );
    }

    #[test]
    fn shutdown_sends_stop_brake_sensors_off_reports_off_defaults() {
        let mut s = running();
        s.begin_shutdown(ms(101));
        let out = run_until(&mut s, 101, 200);
        assert!(s.is_done());
        let cmds = sent_commands(&out.actions);
        let tail: Vec<_> = cmds.iter().rev().take(8).rev().cloned().collect();
        assert_eq!(
            drive(&tail[0]).map(|(a, v, _)| (a, v)),
            Some((Axis::Translation, 0))
        );
        assert_eq!(
            drive(&tail[1]).map(|(a, v, _)| (a, v)),
            Some((Axis::Rotation, 0))
        );
        assert_eq!(tail[2], Command::MotBrakeSet);
        assert!(matches!(tail[3], Command::SonarRun { mode: 0, .. }));
        assert!(matches!(tail[4], Command::IrRun { run: 0, .. }));
        assert_eq!(
            tail[5],
            Command::MotSystemReportReq {
                raw_period_us: 0,
                axis_mask: 0
            }
        );
        assert_eq!(tail[6], Command::DioReportsReq { raw_period_us: 0 });
        assert_eq!(tail[7], Command::MotSetDefaults);
    }

    #[test]
    fn sonar_reports_are_mapped_by_bank_and_swept() {
        let mut s = Session::new(SessionConfig::default());
        s.start(ms(0));
        let mut out = Out::default();
        let c = Conversions::default();
        // Raw ids 3 (bank 0) and 19 (bank 1) are output indices 3 and 11.
        for slot in 0..8u8 {
            let f = Report::Sonar {
                raw_retval: 0,
                raw_timestamp: 0,
                readings: vec![(slot, c.sonar_raw(1.0)), (16 + slot, SONAR_NO_ECHO)],
            }
            .to_frame(slot);
            frame(&mut s, &f, ms(slot as i64 * 31), &mut out);
        }
        let sweeps: Vec<&SonarSweep> = out
            .events
            .iter()
            .filter_map(|a| match a {
                Event::Data(Sample::Sonar(sw)) => Some(sw),
                _ => None,
            })
            .collect();
        assert_eq!(sweeps.len(), 1);
        let sw = sweeps[0];
        assert_eq!(sw.readings.len(), 16);
        let r3 = sw.readings.iter().find(|r| r.index == 3).expect("index 3");
        assert!((r3.range_m - 1.0).abs() < 1e-3 && r3.status == SonarStatus::Echo);
        assert!(
            (r3.mount.theta_rad - PI).abs() < 1e-9,
            "sonar 3 faces backwards"
        );
        let r11 = sw
            .readings
            .iter()
            .find(|r| r.index == 11)
            .expect("index 11");
        assert_eq!(r11.status, SonarStatus::NoEcho);
        assert!(r11.mount.theta_rad.abs() < 1e-9 && (r11.mount.x_m - 0.2).abs() < 1e-9);
    }

    #[test]
    fn bumper_bits_from_both_addresses_combine() {
        let mut s = Session::new(SessionConfig::default());
        let mut out = Out::default();
        for (addr, v) in [(0x40u8, 0x0005u16), (0x41, 0x0080)] {
            let f = Report::Dio {
                raw_timestamp: 0,
                address: addr,
                raw_value: v,
            }
            .to_frame(1);
            frame(&mut s, &f, ms(1), &mut out);
        }
        assert_eq!(
            out.events.last(),
            Some(&Event::Data(Sample::Bumpers(Bumpers {
                stamp: ms(1),
                pressed: 0x8005
            })))
        );
    }

    #[test]
    fn commands_are_clamped_to_limits() {
        let mut s = Session::new(SessionConfig::default());
        s.command(
            VelocityCommand {
                v_mps: 5.0,
                omega_radps: f64::NAN,
            },
            ms(0),
        );
        assert_eq!(
            s.effective_command(ms(0)),
            VelocityCommand {
                v_mps: 0.6,
                omega_radps: 0.0
            }
        );
    }
}
