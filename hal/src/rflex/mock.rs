//! A mock Magellan Pro base: the RFLEX codec used from the controller's end.
//!
//! Owns a simulated base behind a byte link: it decodes host commands,
//! answers the init sequence, ramps the wheels toward the commanded speeds
//! at the commanded accelerations, integrates a true pose and noisy odometry
//! counters (32-bit, wrapping), sends motor reports at the requested period,
//! sonar reports slot by slot from a [`RangeWorld`], bumper and battery
//! reports, and stops the wheels when its watchdog expires. Tests reach in
//! through [`MockBaseHandle`] to read the truth and inject faults (garbage,
//! bad checksums, dropped frames, silence, unplugging). Output is paced at
//! the line rate (a pty does not pace bytes). Follows the "mock device" notes
//! in `firmware-notes/rflex.md`.

use std::sync::Arc;
use std::time::Duration;

use tokio::io::AsyncWriteExt;
use tokio::time::Instant;

use super::frame::{Frame, FrameDecoder, ESC, ESC_LITERAL, ETX, STX};
use super::message::{
    Axis, Command, Conversions, IrBank, Report, BUMPER_ADDR_HIGH, BUMPER_ADDR_LOW, SONAR_NO_ECHO,
};
use super::session::SonarLayout;
use crate::mock::{read_chunk, Handle};
use crate::rng::Rng;
use crate::sample::{wrap_angle, Pose2, VelocityCommand};
use crate::transport::Link;
use crate::world::RangeWorld;

/// How the mock base behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct MockBaseConfig {
    /// Device units of the base (as the session uses them).
    pub conversions: Conversions,
    /// Which sonars exist and where they sit.
    pub sonar_layout: SonarLayout,
    /// Half-angle of each sonar's cone (the Magellan's sonars are 30° wide).
    pub sonar_half_angle_rad: f64,
    /// Fire the banks in parallel (one reading per bank per slot).
    pub sonar_parallel_banks: bool,
    /// Wheels stop when no motion command arrives for this long.
    pub watchdog: Duration,
    /// Translation noise of the odometry: relative standard deviation per
    /// simulation step.
    pub trans_noise_frac: f64,
    /// Rotation noise: relative standard deviation per simulation step.
    pub rot_noise_frac: f64,
    /// Seed of the noise; the same seed gives the same run.
    pub seed: u64,
    /// Brake engaged at power-up.
    pub brake_at_start: bool,
    /// Battery voltage reported.
    pub battery_v: f64,
    /// Where the base starts in the world.
    pub start_pose: Pose2,
    /// Raw counter values at power-up (to exercise wraparound).
    pub start_counts: (i32, i32),
    /// Acceleration used when a command asks for zero.
    pub default_trans_accel_mps2: f64,
    /// Rotational acceleration used when a command asks for zero.
    pub default_rot_accel_radps2: f64,
    /// Simulation step.
    pub step: Duration,
    /// Line rate used to pace output (bits per second, 10 bits a byte).
    pub baud: u32,
    /// IR report period when IR is on.
    pub ir_period: Duration,
    /// The robot's radius for contacts: with `Some`, a move the world says
    /// would push the robot into something does not happen (the drive
    /// stalls, the wheels and their counters stand); `None`: the base moves
    /// wherever it is told.
    pub contact_radius_m: Option<f64>,
}

impl Default for MockBaseConfig {
    fn default() -> Self {
        MockBaseConfig {
            conversions: Conversions::default(),
            sonar_layout: SonarLayout::magellan_pro(),
            sonar_half_angle_rad: 15f64.to_radians(),
            sonar_parallel_banks: true,
            watchdog: Duration::from_secs(1),
            trans_noise_frac: 0.01,
            rot_noise_frac: 0.01,
            seed: 1,
            brake_at_start: true,
            battery_v: 12.5,
            start_pose: Pose2::IDENTITY,
            start_counts: (0, 0),
            default_trans_accel_mps2: 1.0,
            default_rot_accel_radps2: 3.0,
            step: Duration::from_millis(5),
            baud: 115_200,
            ir_period: Duration::from_millis(100),
            contact_radius_m: None,
        }
    }
}

/// What tests can see and change while the mock runs.
#[derive(Debug)]
pub struct MockBaseState {
    /// Where the base really is (the odometry drifts from it).
    pub true_pose: Pose2,
    /// The wheel speeds right now.
    pub true_velocity: VelocityCommand,
    /// True while the brake is on (wheels held at zero).
    pub brake_engaged: bool,
    /// The sonar is firing.
    pub sonar_on: bool,
    /// The IR sensors are on.
    pub ir_on: bool,
    /// Odometry report period (µs) and axis mask, as last requested.
    pub odometry_period_us: u32,
    /// Axis mask of the odometry reports, as last requested.
    pub odometry_mask: u32,
    /// Digital I/O report period (µs), as last requested.
    pub dio_period_us: u32,
    /// Every command received, in order (bounded to the newest 20 000).
    pub commands: Vec<Command>,
    /// Bumper bits to report (bit i = bumper i).
    pub bumpers: u16,
    /// Frames sent, and times the watchdog stopped the wheels.
    pub frames_sent: u64,
    /// Times the watchdog stopped the wheels.
    pub watchdog_stops: u64,
}

/// A handle on a mock base: truth and fault injection.
pub type MockBaseHandle = Handle<MockBaseState>;

impl Handle<MockBaseState> {
    /// Where the base really is.
    pub fn true_pose(&self) -> Pose2 {
        self.state().true_pose
    }

    /// Every command received so far (the newest 20 000 at most).
    pub fn commands(&self) -> Vec<Command> {
        self.state().commands.clone()
    }

    /// Sets the bumper bits to report (bit i = bumper i).
    pub fn set_bumpers(&self, bits: u16) {
        self.state().bumpers = bits;
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct AxisDrive {
    target: f64,
    accel: f64,
    speed: f64,
    raw_accel: u32,
    raw_torque: u32,
}

impl AxisDrive {
    fn step(&mut self, dt: f64) {
        let dv = self.target - self.speed;
        let max = self.accel * dt;
        self.speed += dv.clamp(-max, max);
    }
}

impl crate::world::PoseSource for Handle<MockBaseState> {
    fn true_pose(&self) -> Pose2 {
        self.state().true_pose
    }
}

/// A mock base, ready to run on a link.
pub struct MockBase {
    cfg: MockBaseConfig,
    world: Arc<dyn RangeWorld>,
    handle: MockBaseHandle,
}

fn stuff_with_checksum(f: &Frame, chk: u8) -> Vec<u8> {
    let mut out = vec![ESC, STX];
    let len = f.data().len() as u8;
    for b in [f.port, f.id, f.opcode, len]
        .into_iter()
        .chain(f.data().iter().copied())
        .chain(std::iter::once(chk))
    {
        out.push(b);
        if b == ESC {
            out.push(ESC_LITERAL);
        }
    }
    out.extend_from_slice(&[ESC, ETX]);
    out
}

impl MockBase {
    /// A base in `world`, powered up as `cfg` says; run it with [`run`](Self::run).
    pub fn new(cfg: MockBaseConfig, world: Arc<dyn RangeWorld>) -> MockBase {
        let state = MockBaseState {
            true_pose: cfg.start_pose,
            true_velocity: VelocityCommand::STOP,
            brake_engaged: cfg.brake_at_start,
            sonar_on: false,
            ir_on: false,
            odometry_period_us: 0,
            odometry_mask: 0,
            dio_period_us: 0,
            commands: vec![],
            bumpers: 0,
            frames_sent: 0,
            watchdog_stops: 0,
        };
        MockBase {
            cfg,
            world,
            handle: Handle::new(state),
        }
    }

    /// A handle on the base's state, for truth and fault injection.
    pub fn handle(&self) -> MockBaseHandle {
        self.handle.clone()
    }

    /// Serves the link until it fails or the handle unplugs it.
    pub async fn run<L: Link>(self, mut link: L) -> std::io::Result<()> {
        let mut sim = Sim::new(&self.cfg);
        let mut decoder = FrameDecoder::new();
        let mut buf = [0u8; 256];
        let mut ticker = tokio::time::interval(self.cfg.step);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut line_free_at = Instant::now();
        let byte_time = Duration::from_secs_f64(10.0 / self.cfg.baud.max(1) as f64);
        loop {
            let mut out: Vec<Frame> = vec![];
            tokio::select! {
                // Polled in order, not at random: simulated runs repeat exactly.
                biased;
                r = read_chunk(&mut link, &mut buf) => {
                    let Some(n) = r? else {
                        return Ok(());
                    };
                    let now = Instant::now();
                    let mut st = self.handle.state();
                    decoder.feed(&buf[..n], |r| {
                        if let Ok(f) = r {
                            if let Ok(cmd) = Command::from_frame(&f) {
                                sim.on_command(&cmd, now, &self.cfg, &mut st, &mut out);
                                if st.commands.len() >= 20_000 {
                                    st.commands.drain(..10_000);
                                }
                                st.commands.push(cmd);
                            }
                        }
                    });
                }
                _ = ticker.tick() => {
                    let now = Instant::now();
                    let mut st = self.handle.state();
                    if st.faults.unplugged {
                        return Ok(());
                    }
                    sim.step(now, &self.cfg, self.world.as_ref(), &mut st, &mut out);
                }
            }
            // Encode and pace what the step produced.
            let mut bytes = vec![];
            {
                let mut st = self.handle.state();
                for f in out {
                    if st.faults.silent {
                        continue;
                    }
                    let next = st.faults.next_frame();
                    bytes.extend(next.garbage);
                    if !next.send {
                        continue;
                    }
                    if next.corrupt {
                        bytes.extend(stuff_with_checksum(&f, f.checksum() ^ 0x5A));
                    } else {
                        bytes.extend(f.encode_stuffed());
                    }
                    st.frames_sent += 1;
                }
                if !st.faults.silent && !st.faults.garbage.is_empty() {
                    bytes.append(&mut st.faults.garbage);
                }
            }
            if !bytes.is_empty() {
                link.write_all(&bytes).await?;
                let now = Instant::now();
                line_free_at = line_free_at.max(now) + byte_time * bytes.len() as u32;
                // Quirk of ptys: they pass bytes instantly. Hold back when
                // more than a few milliseconds of wire time are queued.
                if line_free_at > now + Duration::from_millis(5) {
                    tokio::time::sleep_until(line_free_at).await;
                }
            }
        }
    }
}

/// The simulated base's dynamics and report timers.
struct Sim {
    rng: Rng,
    trans: AxisDrive,
    rot: AxisDrive,
    odo_d: f64,
    odo_b: f64,
    last_step: Instant,
    last_motion_cmd: Instant,
    started: Instant,
    next_motor: Option<Instant>,
    sonar_timing: Option<(Duration, Duration)>,
    next_sonar: Option<Instant>,
    sonar_slot: usize,
    next_ir: Option<Instant>,
    dio_on: bool,
    last_bumpers: Option<u16>,
    packet_id: u8,
}

impl Sim {
    fn new(cfg: &MockBaseConfig) -> Sim {
        let now = Instant::now();
        Sim {
            rng: Rng::new(cfg.seed),
            trans: AxisDrive {
                accel: cfg.default_trans_accel_mps2,
                ..AxisDrive::default()
            },
            rot: AxisDrive {
                accel: cfg.default_rot_accel_radps2,
                ..AxisDrive::default()
            },
            odo_d: cfg.start_counts.0 as f64,
            odo_b: cfg.start_counts.1 as f64,
            last_step: now,
            last_motion_cmd: now,
            started: now,
            next_motor: None,
            sonar_timing: None,
            next_sonar: None,
            sonar_slot: 0,
            next_ir: None,
            dio_on: false,
            last_bumpers: None,
            packet_id: 0,
        }
    }

    fn id(&mut self) -> u8 {
        self.packet_id = self.packet_id.wrapping_add(1);
        self.packet_id
    }

    fn ts(&self, now: Instant) -> u32 {
        now.duration_since(self.started).as_millis() as u32
    }

    fn on_command(
        &mut self,
        cmd: &Command,
        now: Instant,
        cfg: &MockBaseConfig,
        st: &mut MockBaseState,
        out: &mut Vec<Frame>,
    ) {
        let conv = &cfg.conversions;
        match *cmd {
            Command::SysStatusRequest => {
                let f = Report::SysStatus {
                    raw_timestamp: self.ts(now),
                    raw_voltage: ((cfg.battery_v - conv.power_offset_v) * 100.0)
                        .round()
                        .max(0.0) as u32,
                    brake_engaged: st.brake_engaged,
                }
                .to_frame(self.id());
                out.push(f);
            }
            Command::MotSetDefaults => {
                self.trans.target = 0.0;
                self.rot.target = 0.0;
                self.trans.accel = cfg.default_trans_accel_mps2;
                self.rot.accel = cfg.default_rot_accel_radps2;
            }
            Command::MotBrakeSet => {
                st.brake_engaged = true;
                self.trans.target = 0.0;
                self.rot.target = 0.0;
            }
            Command::MotBrakeRelease => st.brake_engaged = false,
            Command::MotAxisSetDir {
                axis,
                positive,
                raw_velocity,
                raw_acceleration,
                raw_torque,
            } => {
                self.last_motion_cmd = now;
                let (drive, units) = match axis {
                    Axis::Translation => (&mut self.trans, conv.dist_units_per_m),
                    Axis::Rotation => (&mut self.rot, conv.angle_units_per_rad),
                };
                let sign = if positive { 1.0 } else { -1.0 };
                if raw_acceleration > 0 {
                    drive.accel = raw_acceleration as f64 / units;
                }
                drive.raw_accel = raw_acceleration;
                drive.raw_torque = raw_torque;
                drive.target = if st.brake_engaged {
                    0.0
                } else {
                    sign * raw_velocity as f64 / units
                };
            }
            Command::MotSystemReportReq {
                raw_period_us,
                axis_mask,
            } => {
                st.odometry_period_us = raw_period_us;
                st.odometry_mask = axis_mask;
                self.next_motor = (raw_period_us > 0 && axis_mask & 3 != 0)
                    .then(|| now + Duration::from_micros(raw_period_us as u64));
            }
            Command::SonarRun {
                raw_echo_delay_us,
                raw_ping_delay_us,
                raw_set_delay_us,
                mode,
            } => {
                if mode == 0 {
                    st.sonar_on = false;
                    self.sonar_timing = None;
                    self.next_sonar = None;
                } else {
                    st.sonar_on = true;
                    let slot = Duration::from_micros(
                        (raw_echo_delay_us as u64 + raw_ping_delay_us as u64).max(1000),
                    );
                    self.sonar_timing =
                        Some((slot, Duration::from_micros(raw_set_delay_us as u64)));
                    self.next_sonar = Some(now + slot);
                    self.sonar_slot = 0;
                }
            }
            Command::DioReportsReq { raw_period_us } => {
                st.dio_period_us = raw_period_us;
                self.dio_on = raw_period_us > 0;
                // One initial report per address when enabled.
                self.last_bumpers = None;
            }
            Command::IrRun { run, .. } => {
                st.ir_on = run != 0;
                self.next_ir = st.ir_on.then(|| now + cfg.ir_period);
            }
            Command::JoystickGetState => {
                let f = Report::Joystick {
                    raw_timestamp: self.ts(now),
                    raw_x: 0,
                    raw_y: 0,
                    buttons: 0,
                }
                .to_frame(self.id());
                out.push(f);
            }
        }
    }

    fn step(
        &mut self,
        now: Instant,
        cfg: &MockBaseConfig,
        world: &dyn RangeWorld,
        st: &mut MockBaseState,
        out: &mut Vec<Frame>,
    ) {
        let dt = now.duration_since(self.last_step).as_secs_f64();
        self.last_step = now;
        if now.duration_since(self.last_motion_cmd) > cfg.watchdog
            && (self.trans.target != 0.0 || self.rot.target != 0.0)
        {
            self.trans.target = 0.0;
            self.rot.target = 0.0;
            st.watchdog_stops += 1;
        }
        if st.brake_engaged {
            self.trans.target = 0.0;
            self.rot.target = 0.0;
        }
        self.trans.step(dt);
        self.rot.step(dt);
        let (mut v, w) = (self.trans.speed, self.rot.speed);
        // True pose: exact arc integration over the step.
        let p = &mut st.true_pose;
        let th = p.theta_rad + 0.5 * w * dt;
        let to = (p.x_m + v * dt * th.cos(), p.y_m + v * dt * th.sin());
        let blocked = cfg
            .contact_radius_m
            .is_some_and(|r| v != 0.0 && !world.can_move((p.x_m, p.y_m), to, r));
        if blocked {
            // Against something: the drive stalls; turning on the spot
            // still works (the base is round).
            self.trans.speed = 0.0;
            v = 0.0;
        } else {
            (p.x_m, p.y_m) = to;
        }
        p.theta_rad = wrap_angle(p.theta_rad + w * dt);
        st.true_velocity = VelocityCommand {
            v_mps: v,
            omega_radps: w,
        };
        // Odometry counters: the same motion with wheel noise.
        let conv = &cfg.conversions;
        let nd = 1.0 + cfg.trans_noise_frac * self.rng.gaussian();
        let nb = 1.0 + cfg.rot_noise_frac * self.rng.gaussian();
        self.odo_d += v * dt * nd * conv.dist_units_per_m;
        self.odo_b += w * dt * nb * conv.angle_units_per_rad;
        // Keep the accumulators bounded; the wire value wraps at 32 bits.
        self.odo_d = wrap_counts(self.odo_d);
        self.odo_b = wrap_counts(self.odo_b);

        if let Some(t) = self.next_motor {
            if now >= t {
                let period = Duration::from_micros(st.odometry_period_us as u64);
                self.next_motor = Some((t + period).max(now));
                let ts = self.ts(now);
                for (axis, drive, pos, units) in [
                    (0u8, self.trans, self.odo_d, conv.dist_units_per_m),
                    (1u8, self.rot, self.odo_b, conv.angle_units_per_rad),
                ] {
                    if st.odometry_mask & (1 << axis) == 0 {
                        continue;
                    }
                    let id = self.id();
                    out.push(
                        Report::Motor {
                            raw_rv: 0,
                            raw_timestamp: ts,
                            axis,
                            raw_position: pos as i64 as i32,
                            raw_velocity: (drive.speed * units) as i32,
                            raw_acceleration: drive.raw_accel,
                            raw_torque: drive.raw_torque,
                        }
                        .to_frame(id),
                    );
                }
            }
        }

        if let (Some(t), Some((slot, set_delay))) = (self.next_sonar, self.sonar_timing) {
            if now >= t {
                let layout = &cfg.sonar_layout;
                let widest = layout.banks.iter().copied().max().unwrap_or(0) as usize;
                let mut readings = vec![];
                let fire = |index: usize, readings: &mut Vec<(u8, u16)>| {
                    let (Some(raw_id), Some(mount)) =
                        (layout.raw_id_of(index), layout.poses.get(index))
                    else {
                        return;
                    };
                    let pose = st.true_pose.compose(mount);
                    let raw = match world.sonar_range_m(
                        &pose,
                        cfg.sonar_half_angle_rad,
                        layout.max_range_m,
                    ) {
                        Some(r) => conv.sonar_raw(r),
                        None => SONAR_NO_ECHO,
                    };
                    readings.push((raw_id, raw));
                };
                let cycle_len = if cfg.sonar_parallel_banks {
                    let mut base = 0usize;
                    for &count in &layout.banks {
                        if self.sonar_slot < count as usize {
                            fire(base + self.sonar_slot, &mut readings);
                        }
                        base += count as usize;
                    }
                    widest
                } else {
                    fire(self.sonar_slot, &mut readings);
                    layout.count()
                };
                self.sonar_slot += 1;
                let mut next = t + slot;
                if self.sonar_slot >= cycle_len.max(1) {
                    self.sonar_slot = 0;
                    next += set_delay;
                }
                self.next_sonar = Some(next.max(now));
                let id = self.id();
                out.push(
                    Report::Sonar {
                        raw_retval: 0,
                        raw_timestamp: self.ts(now),
                        readings,
                    }
                    .to_frame(id),
                );
            }
        }

        if self.dio_on && self.last_bumpers != Some(st.bumpers) {
            let ts = self.ts(now);
            let before = self.last_bumpers;
            for (addr, bits) in [
                (BUMPER_ADDR_LOW, st.bumpers & 0xFF),
                (BUMPER_ADDR_HIGH, st.bumpers >> 8),
            ] {
                let old = before.map(|b| {
                    if addr == BUMPER_ADDR_LOW {
                        b & 0xFF
                    } else {
                        b >> 8
                    }
                });
                if old != Some(bits) {
                    let id = self.id();
                    out.push(
                        Report::Dio {
                            raw_timestamp: ts,
                            address: addr,
                            raw_value: bits,
                        }
                        .to_frame(id),
                    );
                }
            }
            self.last_bumpers = Some(st.bumpers);
        }

        if let Some(t) = self.next_ir {
            if now >= t {
                self.next_ir = Some(t + cfg.ir_period);
                let ts = self.ts(now);
                let id = self.id();
                out.push(
                    Report::Ir {
                        banks: vec![
                            IrBank {
                                raw_timestamp: ts,
                                raw_values: [0; 8],
                            };
                            2
                        ],
                    }
                    .to_frame(id),
                );
            }
        }
    }
}

fn wrap_counts(x: f64) -> f64 {
    const SPAN: f64 = 4_294_967_296.0;
    if x >= i32::MAX as f64 {
        x - SPAN
    } else if x < i32::MIN as f64 {
        x + SPAN
    } else {
        x
    }
}
