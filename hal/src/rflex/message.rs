//! RFLEX typed messages, both directions, and the only place device units
//! become SI units.
//!
//! Owns the port/opcode table, the payload layouts (big-endian), the
//! "no 0x1B on the way out" value nudging and the unit conversions of
//! [`Conversions`]. It never does I/O and never keeps state between frames.
//! Implements `firmware-notes/rflex.md` §Messages and §Units, with the
//! Magellan Pro constants of `firmware-notes/magellan-pro.md`.

use thiserror::Error;

use super::frame::{Frame, ESC};

/// Module addresses (the frame's port byte).
pub mod port {
    /// System: status and battery.
    pub const SYS: u8 = 1;
    /// Motion controller: velocity, brake, odometry reports.
    pub const MOT: u8 = 2;
    /// The on-board joystick.
    pub const JSTK: u8 = 3;
    /// The sonar ring.
    pub const SONAR: u8 = 4;
    /// Digital I/O (the bumpers).
    pub const DIO: u8 = 5;
    /// Infrared sensors.
    pub const IR: u8 = 6;
}

/// Opcodes per port.
pub mod opcode {
    /// SYS: status request and report.
    pub const SYS_STATUS: u8 = 1;
    /// MOT: drive one axis at a speed.
    pub const MOT_AXIS_SET_DIR: u8 = 7;
    /// MOT: restore the controller's defaults.
    pub const MOT_SET_DEFAULTS: u8 = 10;
    /// MOT: engage the brake.
    pub const MOT_BRAKE_SET: u8 = 11;
    /// MOT: release the brake.
    pub const MOT_BRAKE_RELEASE: u8 = 12;
    /// MOT: an odometry report.
    pub const MOT_SYSTEM_REPORT: u8 = 33;
    /// MOT: ask for periodic odometry reports.
    pub const MOT_SYSTEM_REPORT_REQ: u8 = 34;
    /// JSTK: ask for the joystick state (also its report).
    pub const JSTK_GET_STATE: u8 = 0;
    /// SONAR: start or stop the ring.
    pub const SONAR_RUN: u8 = 0;
    /// SONAR: a report of readings.
    pub const SONAR_REPORT: u8 = 2;
    /// DIO: ask for periodic reports.
    pub const DIO_REPORTS_REQ: u8 = 0;
    /// DIO: a report.
    pub const DIO_REPORT: u8 = 1;
    /// DIO: a report sent on change.
    pub const DIO_UPDATE: u8 = 3;
    /// IR: start or stop the sensors.
    pub const IR_RUN: u8 = 0;
    /// IR: a report of readings.
    pub const IR_REPORT: u8 = 1;
}

/// Packet id the hosts use for sonar commands (and 0 for everything else).
pub const SONAR_ID: u8 = 4;
/// Torque every driver sends with translational motion commands.
pub const STD_TRANS_TORQUE: u32 = 30_000;
/// Torque every driver sends with rotational motion commands.
pub const STD_ROT_TORQUE: u32 = 35_000;
/// Raw sonar value meaning "no echo inside the window".
pub const SONAR_NO_ECHO: u16 = 0x7FFE;
/// Digital I/O address of the Magellan Pro's bumpers 0–7 (one bit each).
pub const BUMPER_ADDR_LOW: u8 = 0x40;
/// Digital I/O address of bumpers 8–15.
pub const BUMPER_ADDR_HIGH: u8 = 0x41;
/// IR bank block: timestamp, 8 values, one reserved byte.
pub const IR_BANK_LEN: usize = 13;

/// Motion axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Axis {
    /// Forward and back.
    Translation = 0,
    /// Turning on the spot.
    Rotation = 1,
}

impl Axis {
    /// The axis a raw axis byte names.
    pub fn from_raw(raw: u8) -> Option<Axis> {
        match raw {
            0 => Some(Axis::Translation),
            1 => Some(Axis::Rotation),
            _ => None,
        }
    }
}

/// Returns the value nearest to `v` none of whose four bytes is 0x1B.
///
/// Quirk: the controller is confused by a bare 0x1B from the host. The
/// highest 0x1B byte is rounded down to 0x1A (the bytes below become 0xFF) or
/// up to 0x1C (the bytes below become 0x00), whichever is nearer; neither can
/// carry into the bytes above, and the new low bytes hold no 0x1B.
pub fn nudge_off_escape(v: u32) -> u32 {
    for shift in [24u32, 16, 8, 0] {
        if (v >> shift) & 0xFF == ESC as u32 {
            let low_mask = if shift == 0 { 0 } else { (1u32 << shift) - 1 };
            let high = v & !((0xFFu32 << shift) | low_mask);
            let down = high | (0x1A << shift) | low_mask;
            let up = high | (0x1C << shift);
            return if v - down <= up - v { down } else { up };
        }
    }
    v
}

/// Commands from the host to the controller.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Command {
    /// Ask for battery voltage and brake state.
    SysStatusRequest,
    /// Restore the motion controller's defaults.
    MotSetDefaults,
    /// Engage the brake (motors unpowered).
    MotBrakeSet,
    /// Release the brake.
    MotBrakeRelease,
    /// Drive one axis at a speed: magnitude plus a direction flag.
    MotAxisSetDir {
        /// Which axis.
        axis: Axis,
        /// Speed magnitude, device units per second.
        raw_velocity: u32,
        /// Acceleration, device units per second squared.
        raw_acceleration: u32,
        /// Torque limit, device units.
        raw_torque: u32,
        /// True for forward / counter-clockwise (and for zero).
        positive: bool,
    },
    /// Periodic odometry reports.
    MotSystemReportReq {
        /// Report period, µs (0 stops them).
        raw_period_us: u32,
        /// Bit k set: report axis k.
        axis_mask: u32,
    },
    /// Start (mode 2) or stop (mode 0) the sonar.
    SonarRun {
        /// Listening time per transducer, µs.
        raw_echo_delay_us: u32,
        /// Pause between pings, µs.
        raw_ping_delay_us: u32,
        /// Pause after a whole set, µs.
        raw_set_delay_us: u32,
        /// 2 runs, 0 stops.
        mode: u8,
    },
    /// Digital I/O (bumper) reports.
    DioReportsReq {
        /// Report period, µs; 0 turns them off.
        raw_period_us: u32,
    },
    /// IR on (run 2) or off (all zero).
    IrRun {
        /// Five values Player sends; their meaning is unknown.
        raw_params: [u32; 5],
        /// 2 runs, 0 stops.
        run: u8,
    },
    /// Ask for the joystick state.
    JoystickGetState,
}

/// Why a frame is not a message we understand.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum MessageError {
    /// A port/opcode pair this layer does not know.
    #[error("unknown message: port {port} opcode {opcode}")]
    Unknown {
        /// The frame's port.
        port: u8,
        /// The frame's opcode.
        opcode: u8,
    },
    /// A known message with a payload of the wrong size.
    #[error("port {port} opcode {opcode}: payload of {len} bytes, expected {expected}")]
    BadLength {
        /// The frame's port.
        port: u8,
        /// The frame's opcode.
        opcode: u8,
        /// Payload bytes received.
        len: usize,
        /// What the message needs, in words.
        expected: &'static str,
    },
    /// A field with a value the message cannot carry.
    #[error("invalid field {field}: {value}")]
    BadField {
        /// The field's name.
        field: &'static str,
        /// Its value.
        value: u32,
    },
}

fn be32(d: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]])
}

fn be16(d: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([d[at], d[at + 1]])
}

fn push32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_be_bytes());
}

fn frame(port: u8, id: u8, opcode: u8, data: &[u8]) -> Frame {
    // Every fixed layout here is far below the 255-byte limit.
    Frame::new_truncated(port, id, opcode, data)
}

fn expect_len(f: &Frame, ok: bool, expected: &'static str) -> Result<(), MessageError> {
    if ok {
        Ok(())
    } else {
        Err(MessageError::BadLength {
            port: f.port,
            opcode: f.opcode,
            len: f.data().len(),
            expected,
        })
    }
}

impl Command {
    /// The frame the host sends, with 32-bit values nudged off 0x1B.
    pub fn to_frame(&self) -> Frame {
        use Command::*;
        let n = nudge_off_escape;
        let mut d = Vec::with_capacity(21);
        match *self {
            SysStatusRequest => frame(port::SYS, 0, opcode::SYS_STATUS, &[]),
            MotSetDefaults => frame(port::MOT, 0, opcode::MOT_SET_DEFAULTS, &[]),
            MotBrakeSet => frame(port::MOT, 0, opcode::MOT_BRAKE_SET, &[]),
            MotBrakeRelease => frame(port::MOT, 0, opcode::MOT_BRAKE_RELEASE, &[]),
            MotAxisSetDir {
                axis,
                raw_velocity,
                raw_acceleration,
                raw_torque,
                positive,
            } => {
                d.push(axis as u8);
                push32(&mut d, n(raw_velocity));
                push32(&mut d, n(raw_acceleration));
                push32(&mut d, n(raw_torque));
                d.push(positive as u8);
                frame(port::MOT, 0, opcode::MOT_AXIS_SET_DIR, &d)
            }
            MotSystemReportReq {
                raw_period_us,
                axis_mask,
            } => {
                push32(&mut d, n(raw_period_us));
                push32(&mut d, n(axis_mask));
                frame(port::MOT, 0, opcode::MOT_SYSTEM_REPORT_REQ, &d)
            }
            SonarRun {
                raw_echo_delay_us,
                raw_ping_delay_us,
                raw_set_delay_us,
                mode,
            } => {
                push32(&mut d, n(raw_echo_delay_us));
                push32(&mut d, n(raw_ping_delay_us));
                push32(&mut d, n(raw_set_delay_us));
                d.push(mode);
                frame(port::SONAR, SONAR_ID, opcode::SONAR_RUN, &d)
            }
            DioReportsReq { raw_period_us } => {
                push32(&mut d, n(raw_period_us));
                frame(port::DIO, 0, opcode::DIO_REPORTS_REQ, &d)
            }
            IrRun { raw_params, run } => {
                for p in raw_params {
                    push32(&mut d, n(p));
                }
                d.push(run);
                frame(port::IR, 0, opcode::IR_RUN, &d)
            }
            JoystickGetState => frame(port::JSTK, 0, opcode::JSTK_GET_STATE, &[]),
        }
    }

    /// Wire bytes for the host direction.
    pub fn encode(&self) -> Vec<u8> {
        // `to_frame` leaves no 0x1B in header or data, and `encode_host`
        // moves the id if the checksum is 0x1B, so this cannot fail; fall back
        // to stuffing rather than panic if that reasoning is ever wrong.
        let f = self.to_frame();
        f.encode_host().unwrap_or_else(|_| f.encode_stuffed())
    }

    /// Decodes a host command (what the mock base receives).
    pub fn from_frame(f: &Frame) -> Result<Command, MessageError> {
        let d = f.data();
        let c = match (f.port, f.opcode) {
            (port::SYS, opcode::SYS_STATUS) => Command::SysStatusRequest,
            (port::MOT, opcode::MOT_SET_DEFAULTS) => Command::MotSetDefaults,
            (port::MOT, opcode::MOT_BRAKE_SET) => Command::MotBrakeSet,
            (port::MOT, opcode::MOT_BRAKE_RELEASE) => Command::MotBrakeRelease,
            (port::MOT, opcode::MOT_AXIS_SET_DIR) => {
                expect_len(f, d.len() == 14, "14")?;
                let axis = Axis::from_raw(d[0]).ok_or(MessageError::BadField {
                    field: "axis",
                    value: d[0] as u32,
                })?;
                Command::MotAxisSetDir {
                    axis,
                    raw_velocity: be32(d, 1),
                    raw_acceleration: be32(d, 5),
                    raw_torque: be32(d, 9),
                    positive: d[13] != 0,
                }
            }
            (port::MOT, opcode::MOT_SYSTEM_REPORT_REQ) => {
                expect_len(f, d.len() == 8, "8")?;
                Command::MotSystemReportReq {
                    raw_period_us: be32(d, 0),
                    axis_mask: be32(d, 4),
                }
            }
            (port::SONAR, opcode::SONAR_RUN) => {
                expect_len(f, d.len() == 13, "13")?;
                Command::SonarRun {
                    raw_echo_delay_us: be32(d, 0),
                    raw_ping_delay_us: be32(d, 4),
                    raw_set_delay_us: be32(d, 8),
                    mode: d[12],
                }
            }
            (port::DIO, opcode::DIO_REPORTS_REQ) => {
                expect_len(f, d.len() == 4, "4")?;
                Command::DioReportsReq {
                    raw_period_us: be32(d, 0),
                }
            }
            (port::IR, opcode::IR_RUN) => {
                expect_len(f, d.len() == 21, "21")?;
                Command::IrRun {
                    raw_params: [be32(d, 0), be32(d, 4), be32(d, 8), be32(d, 12), be32(d, 16)],
                    run: d[20],
                }
            }
            (port::JSTK, opcode::JSTK_GET_STATE) => Command::JoystickGetState,
            (port, opcode) => return Err(MessageError::Unknown { port, opcode }),
        };
        Ok(c)
    }
}

/// One bank of an IR report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct IrBank {
    /// The controller's clock when it measured, milliseconds.
    pub raw_timestamp: u32,
    /// One byte per sensor.
    pub raw_values: [u8; 8],
}

/// Reports from the controller to the host.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Report {
    /// Battery voltage and brake.
    SysStatus {
        /// The controller's clock, milliseconds.
        raw_timestamp: u32,
        /// Battery voltage, hundredths of a volt above the power offset.
        raw_voltage: u32,
        /// True while the motors are braked.
        brake_engaged: bool,
    },
    /// Odometry of one axis.
    Motor {
        /// A return value of unknown meaning.
        raw_rv: u32,
        /// The controller's clock, milliseconds.
        raw_timestamp: u32,
        /// 0 translation, 1 rotation.
        axis: u8,
        /// The axis counter (32 bits, wrapping).
        raw_position: i32,
        /// Its speed, device units per second.
        raw_velocity: i32,
        /// Its acceleration as commanded.
        raw_acceleration: u32,
        /// Its torque limit as commanded.
        raw_torque: u32,
    },
    /// Zero or more sonar readings `(raw id, raw range)`.
    Sonar {
        /// A return value of unknown meaning.
        raw_retval: u32,
        /// The controller's clock, milliseconds.
        raw_timestamp: u32,
        /// `(raw id, raw range)` pairs; id = bank × 16 + index in bank.
        readings: Vec<(u8, u16)>,
    },
    /// A digital I/O event; bumpers are at addresses 0x40 and 0x41.
    Dio {
        /// The controller's clock, milliseconds.
        raw_timestamp: u32,
        /// The I/O address.
        address: u8,
        /// Its bits (the low byte carries eight bumpers).
        raw_value: u16,
    },
    /// IR readings per bank.
    Ir {
        /// One block per bank.
        banks: Vec<IrBank>,
    },
    /// The on-board joystick.
    Joystick {
        /// The controller's clock, milliseconds.
        raw_timestamp: u32,
        /// Stick x, device units.
        raw_x: i32,
        /// Stick y, device units.
        raw_y: i32,
        /// Button bits.
        buttons: u8,
    },
}

impl Report {
    /// Decodes a controller report (what the driver receives).
    pub fn from_frame(f: &Frame) -> Result<Report, MessageError> {
        let d = f.data();
        let r = match (f.port, f.opcode) {
            (port::SYS, opcode::SYS_STATUS) => {
                expect_len(f, d.len() >= 9, ">= 9")?;
                Report::SysStatus {
                    raw_timestamp: be32(d, 0),
                    raw_voltage: be32(d, 4),
                    brake_engaged: d[8] != 0,
                }
            }
            (port::MOT, opcode::MOT_SYSTEM_REPORT) => {
                expect_len(f, d.len() == 25, "25")?;
                Report::Motor {
                    raw_rv: be32(d, 0),
                    raw_timestamp: be32(d, 4),
                    axis: d[8],
                    raw_position: be32(d, 9) as i32,
                    raw_velocity: be32(d, 13) as i32,
                    raw_acceleration: be32(d, 17),
                    raw_torque: be32(d, 21),
                }
            }
            (port::SONAR, opcode::SONAR_REPORT) => {
                // Quirk: empty reports (LEN 0 or 8) occur and are valid.
                if d.is_empty() {
                    return Ok(Report::Sonar {
                        raw_retval: 0,
                        raw_timestamp: 0,
                        readings: vec![],
                    });
                }
                expect_len(
                    f,
                    d.len() >= 8 && (d.len() - 8).is_multiple_of(3),
                    "0 or 8 + 3k",
                )?;
                Report::Sonar {
                    raw_retval: be32(d, 0),
                    raw_timestamp: be32(d, 4),
                    readings: d[8..]
                        .chunks_exact(3)
                        .map(|c| (c[0], u16::from_be_bytes([c[1], c[2]])))
                        .collect(),
                }
            }
            (port::DIO, opcode::DIO_REPORT) | (port::DIO, opcode::DIO_UPDATE) => {
                expect_len(f, d.len() >= 7, ">= 7")?;
                Report::Dio {
                    raw_timestamp: be32(d, 0),
                    address: d[4],
                    raw_value: be16(d, 5),
                }
            }
            (port::IR, opcode::IR_REPORT) => {
                expect_len(f, !d.is_empty(), ">= 1")?;
                let count = d[0] as usize;
                expect_len(f, d.len() > count * IR_BANK_LEN, "1 + 13 per bank")?;
                Report::Ir {
                    banks: d[1..1 + count * IR_BANK_LEN]
                        .chunks_exact(IR_BANK_LEN)
                        .map(|c| {
                            let mut raw_values = [0u8; 8];
                            raw_values.copy_from_slice(&c[4..12]);
                            IrBank {
                                raw_timestamp: be32(c, 0),
                                raw_values,
                            }
                        })
                        .collect(),
                }
            }
            (port::JSTK, opcode::JSTK_GET_STATE) => {
                expect_len(f, d.len() >= 13, ">= 13")?;
                Report::Joystick {
                    raw_timestamp: be32(d, 0),
                    raw_x: be32(d, 4) as i32,
                    raw_y: be32(d, 8) as i32,
                    buttons: d[12],
                }
            }
            (port, opcode) => return Err(MessageError::Unknown { port, opcode }),
        };
        Ok(r)
    }

    /// The frame the controller sends, with the given packet id.
    pub fn to_frame(&self, id: u8) -> Frame {
        let mut d = Vec::with_capacity(32);
        match self {
            Report::SysStatus {
                raw_timestamp,
                raw_voltage,
                brake_engaged,
            } => {
                push32(&mut d, *raw_timestamp);
                push32(&mut d, *raw_voltage);
                d.push(*brake_engaged as u8);
                frame(port::SYS, id, opcode::SYS_STATUS, &d)
            }
            Report::Motor {
                raw_rv,
                raw_timestamp,
                axis,
                raw_position,
                raw_velocity,
                raw_acceleration,
                raw_torque,
            } => {
                push32(&mut d, *raw_rv);
                push32(&mut d, *raw_timestamp);
                d.push(*axis);
                push32(&mut d, *raw_position as u32);
                push32(&mut d, *raw_velocity as u32);
                push32(&mut d, *raw_acceleration);
                push32(&mut d, *raw_torque);
                frame(port::MOT, id, opcode::MOT_SYSTEM_REPORT, &d)
            }
            Report::Sonar {
                raw_retval,
                raw_timestamp,
                readings,
            } => {
                push32(&mut d, *raw_retval);
                push32(&mut d, *raw_timestamp);
                // At most 82 triples fit in one frame.
                for (sid, range) in readings.iter().take((255 - 8) / 3) {
                    d.push(*sid);
                    d.extend_from_slice(&range.to_be_bytes());
                }
                frame(port::SONAR, id, opcode::SONAR_REPORT, &d)
            }
            Report::Dio {
                raw_timestamp,
                address,
                raw_value,
            } => {
                push32(&mut d, *raw_timestamp);
                d.push(*address);
                d.extend_from_slice(&raw_value.to_be_bytes());
                frame(port::DIO, id, opcode::DIO_REPORT, &d)
            }
            Report::Ir { banks } => {
                let banks = &banks[..banks.len().min((255 - 1) / IR_BANK_LEN)];
                d.push(banks.len() as u8);
                for b in banks {
                    push32(&mut d, b.raw_timestamp);
                    d.extend_from_slice(&b.raw_values);
                    d.push(0x80);
                }
                frame(port::IR, id, opcode::IR_REPORT, &d)
            }
            Report::Joystick {
                raw_timestamp,
                raw_x,
                raw_y,
                buttons,
            } => {
                push32(&mut d, *raw_timestamp);
                push32(&mut d, *raw_x as u32);
                push32(&mut d, *raw_y as u32);
                d.push(*buttons);
                frame(port::JSTK, id, opcode::JSTK_GET_STATE, &d)
            }
        }
    }
}

/// Per-robot conversion between device units and SI units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Conversions {
    /// Raw odometry counts per metre of travel (and counts/s per m/s).
    pub dist_units_per_m: f64,
    /// Raw odometry counts per radian of heading.
    pub angle_units_per_rad: f64,
    /// Raw sonar counts per millimetre of range.
    pub sonar_units_per_mm: f64,
    /// Volts added to raw/100 to get the battery voltage.
    pub power_offset_v: f64,
}

impl Default for Conversions {
    /// The Magellan Pro: CARMEN's model table for odometry, Player's
    /// `magellan.cfg` for sonar (see `firmware-notes/magellan-pro.md`).
    fn default() -> Self {
        Conversions {
            dist_units_per_m: 31_271.8,
            angle_units_per_rad: 4_752.6,
            sonar_units_per_mm: 1.474,
            power_offset_v: 0.0,
        }
    }
}

fn to_raw_u32(x: f64) -> u32 {
    // Truncation toward zero, as every public driver does; saturating.
    if x.is_nan() || x <= 0.0 {
        0
    } else if x >= u32::MAX as f64 {
        u32::MAX
    } else {
        x as u32
    }
}

impl Conversions {
    /// Travel in metres from a raw distance delta.
    pub fn distance_m(&self, raw: i64) -> f64 {
        raw as f64 / self.dist_units_per_m
    }

    /// Heading change in radians from a raw bearing delta.
    pub fn angle_rad(&self, raw: i64) -> f64 {
        raw as f64 / self.angle_units_per_rad
    }

    /// Sonar range in metres.
    pub fn sonar_range_m(&self, raw: u16) -> f64 {
        raw as f64 / self.sonar_units_per_mm / 1000.0
    }

    /// Raw sonar count for a range in metres (what the mock sends).
    pub fn sonar_raw(&self, range_m: f64) -> u16 {
        let raw = (range_m * 1000.0 * self.sonar_units_per_mm).round();
        if raw.is_nan() || raw < 0.0 {
            0
        } else if raw >= (SONAR_NO_ECHO - 1) as f64 {
            SONAR_NO_ECHO - 1
        } else {
            raw as u16
        }
    }

    /// Battery volts from the raw status value; `None` for "no reading" (0).
    pub fn volts(&self, raw: u32) -> Option<f64> {
        (raw != 0).then(|| raw as f64 / 100.0 + self.power_offset_v)
    }

    /// The motion command pair (translation first) for a velocity in SI
    /// units, with accelerations in m/s² and rad/s².
    pub fn velocity_pair(
        &self,
        v_mps: f64,
        omega_radps: f64,
        trans_accel_mps2: f64,
        rot_accel_radps2: f64,
    ) -> [Command; 2] {
        [
            Command::MotAxisSetDir {
                axis: Axis::Translation,
                raw_velocity: to_raw_u32(v_mps.abs() * self.dist_units_per_m),
                raw_acceleration: to_raw_u32(trans_accel_mps2 * self.dist_units_per_m),
                raw_torque: STD_TRANS_TORQUE,
                positive: v_mps >= 0.0 || v_mps.is_nan(),
            },
            Command::MotAxisSetDir {
                axis: Axis::Rotation,
                raw_velocity: to_raw_u32(omega_radps.abs() * self.angle_units_per_rad),
                raw_acceleration: to_raw_u32(rot_accel_radps2 * self.angle_units_per_rad),
                raw_torque: STD_ROT_TORQUE,
                positive: omega_radps >= 0.0 || omega_radps.is_nan(),
            },
        ]
    }

    /// The initialisation pair: zero velocity, configured accelerations, torque 0.
    pub fn init_pair(&self, trans_accel_mps2: f64, rot_accel_radps2: f64) -> [Command; 2] {
        let mut pair = self.velocity_pair(0.0, 0.0, trans_accel_mps2, rot_accel_radps2);
        for c in pair.iter_mut() {
            if let Command::MotAxisSetDir {
                raw_torque,
                positive,
                ..
            } = c
            {
                *raw_torque = 0;
                *positive = false;
            }
        }
        pair
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nudge_matches_player_rounding_for_the_second_byte() {
        assert_eq!(nudge_off_escape(7000), 6911);
        assert_eq!(nudge_off_escape(7100), 7168);
        assert_eq!(nudge_off_escape(0x1B), 0x1A);
        assert_eq!(nudge_off_escape(0x1B00_0000), 0x1AFF_FFFF);
        assert_eq!(nudge_off_escape(0x1BFF_0000), 0x1C00_0000);
        assert_eq!(nudge_off_escape(9381), 9381);
    }

    #[test]
    fn velocity_to_raw_truncates_like_the_public_drivers() {
        let c = Conversions::default();
        let [t, r] = c.velocity_pair(0.30, -0.50, 0.1, 0.0);
        assert_eq!(
            t,
            Command::MotAxisSetDir {
                axis: Axis::Translation,
                raw_velocity: 9381,
                raw_acceleration: 3127,
                raw_torque: 30_000,
                positive: true
            }
        );
        assert!(matches!(
            r,
            Command::MotAxisSetDir {
                raw_velocity: 2376,
                positive: false,
                ..
            }
        ));
    }
}
