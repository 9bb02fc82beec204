//! Typed LMS 2xx telegram payloads in both directions, and the conversion of
//! measured values into SI [`LaserScan`]s.
//!
//! Owns the meaning of every payload byte: host-to-LMS [`Request`]s and
//! LMS-to-host [`Reply`]s with encode and decode, the operating-mode, baud,
//! variant, unit and measuring-mode codes, the `B0` count and value words
//! with their special codes, the status byte and error-log meanings, and the
//! line and scan timing the driver and the mock pace themselves by. Device
//! units become metres and radians here and only here. It must never do I/O,
//! read a clock, or frame bytes itself (that is `frame`). Implements
//! `firmware-notes/lms291.md` §4 (commands), §5 (measured values), §6
//! (timing) and §8 (status and errors).

use std::f64::consts::PI;
use std::fmt;
use std::time::Duration;

use thiserror::Error;

use super::frame::{reply_address, FrameError, Telegram, HOST_ADDRESS};
use crate::sample::{BeamStatus, LaserScan, Pose2, Stamp};

/// Command and reply codes. A reply code is the command code | 0x80.
pub mod code {
    /// `10` software reset.
    pub const RESET: u8 = 0x10;
    /// `20` operating mode or line rate.
    pub const SET_MODE: u8 = 0x20;
    /// `30` one scan on request.
    pub const REQUEST_SCAN: u8 = 0x30;
    /// `31` status.
    pub const REQUEST_STATUS: u8 = 0x31;
    /// `32` error log.
    pub const REQUEST_ERRORS: u8 = 0x32;
    /// `35` operating counters.
    pub const REQUEST_OPERATING_DATA: u8 = 0x35;
    /// `3A` type string.
    pub const REQUEST_TYPE: u8 = 0x3A;
    /// `3B` variant.
    pub const SET_VARIANT: u8 = 0x3B;
    /// `74` read the configuration.
    pub const REQUEST_CONFIG: u8 = 0x74;
    /// `77` write the configuration.
    pub const WRITE_CONFIG: u8 = 0x77;

    /// `90` power-on telegram.
    pub const POWER_ON: u8 = 0x90;
    /// `91` reset accepted.
    pub const RESET_ACK: u8 = 0x91;
    /// `92` incorrect command.
    pub const INCORRECT_COMMAND: u8 = 0x92;
    /// `A0` mode changed (or not).
    pub const MODE_CHANGED: u8 = 0xA0;
    /// `B0` measured values.
    pub const MEASURED_VALUES: u8 = 0xB0;
    /// `B6` mean values (mode 26).
    pub const MEAN_VALUES: u8 = 0xB6;
    /// `B7` subrange values (mode 27).
    pub const SUBRANGE: u8 = 0xB7;
    /// `BF` mean subrange values (mode 28).
    pub const MEAN_SUBRANGE: u8 = 0xBF;
    /// `B1` status block.
    pub const STATUS: u8 = 0xB1;
    /// `B2` error log.
    pub const ERRORS: u8 = 0xB2;
    /// `B5` operating counters.
    pub const OPERATING_DATA: u8 = 0xB5;
    /// `BA` type string.
    pub const DEVICE_TYPE: u8 = 0xBA;
    /// `BB` variant accepted or refused.
    pub const VARIANT: u8 = 0xBB;
    /// `F4` configuration block.
    pub const CONFIG: u8 = 0xF4;
    /// `F7` configuration written or refused.
    pub const CONFIG_WRITTEN: u8 = 0xF7;

    /// The reply code that answers command `cmd`.
    pub const fn reply_to(cmd: u8) -> u8 {
        cmd | 0x80
    }
}

/// Why a payload could not be decoded or turned into a scan.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum MessageError {
    #[error("empty payload")]
    /// A payload with no byte at all.
    Empty,
    #[error("{what}: {got} payload bytes, need at least {needed}")]
    /// Fewer bytes than the message needs.
    TooShort {
        /// Which message.
        what: &'static str,
        /// Payload bytes (what LEN counts) it needs.
        needed: usize,
        /// Payload bytes it got.
        got: usize,
    },
    #[error("{what}: {got} payload bytes, expected {expected}")]
    /// Not the one length the message has.
    WrongLength {
        /// Which message.
        what: &'static str,
        /// Payload bytes (what LEN counts) it has.
        expected: usize,
        /// Payload bytes it got.
        got: usize,
    },
    #[error("B0 count word declares {declared} values; {data_bytes} value/index bytes follow")]
    /// The count word disagrees with the bytes that follow.
    CountMismatch {
        /// Values the count word declares.
        declared: usize,
        /// Bytes that follow it (values and indices).
        data_bytes: usize,
    },
    #[error("measured-value unit bits {raw_unit_bits:#04b} are reserved")]
    /// Count-word unit bits that name no unit.
    UnknownUnit {
        /// Count-word bits 14–15.
        raw_unit_bits: u8,
    },
    #[error("measuring mode {raw_mode:#04x} has no known range layout")]
    /// A measuring mode without a known range layout.
    UnsupportedMeasuringMode {
        /// Configuration byte 5.
        raw_mode: u8,
    },
    #[error(
        "scan has {got} values; {angle_deg} deg at {resolution_cdeg}/100 deg expects {expected}"
    )]
    /// A scan with another number of values than its variant or range.
    BeamCount {
        /// Values expected.
        expected: usize,
        /// Values received.
        got: usize,
        /// The variant's field of view.
        angle_deg: u16,
        /// The variant's resolution, hundredths of a degree.
        resolution_cdeg: u16,
    },
    #[error("subrange {first}..={last} does not lie within the scan's {beams} beams (1-based)")]
    /// A beam range outside the scan.
    Subrange {
        /// First beam, counting from 1.
        first: u16,
        /// Last beam, inclusive.
        last: u16,
        /// Beams in the variant's complete scan.
        beams: usize,
    },
    #[error("configuration block of {got} bytes; expected 32 or 34")]
    /// A configuration block of neither known length.
    ConfigLength {
        /// Bytes received.
        got: usize,
    },
    #[error("telegram address {found:#04x} is not the {expected:#04x} this direction uses")]
    /// A telegram from an address this direction does not use.
    Address {
        /// The address this direction uses.
        expected: u8,
        /// The address found.
        found: u8,
    },
    #[error(transparent)]
    /// The framing itself was wrong.
    Frame(#[from] FrameError),
}

// ---------------------------------------------------------------------------
// Line and scan timing (notes §6)

/// Appends 16-bit words, least significant byte first (as every LMS word).
fn push_le(out: &mut Vec<u8>, words: &[u16]) {
    for w in words {
        out.extend_from_slice(&w.to_le_bytes());
    }
}

/// Bits on the wire per byte: the LMS uses 8N1 (start, 8 data, stop).
pub const BITS_PER_BYTE: u32 = 10;

/// Mirror revolutions per second.
pub const MIRROR_HZ: f64 = 75.0;

/// How long `bytes` take on the line at `baud_bps` (8N1). Zero baud gives
/// `Duration::MAX` rather than a division by zero.
pub fn transmission_time(bytes: usize, baud_bps: u32) -> Duration {
    if baud_bps == 0 {
        return Duration::MAX;
    }
    let bits = bytes as u128 * u128::from(BITS_PER_BYTE);
    let nanos = bits * 1_000_000_000 / u128::from(baud_bps);
    Duration::from_nanos(u64::try_from(nanos).unwrap_or(u64::MAX))
}

/// Size on the wire of a `B0` telegram with `values` range words.
pub const fn b0_wire_len(values: usize, with_indices: bool) -> usize {
    // STX, address, LEN(2), B0, count word(2), values, [2 indices], status, CRC(2)
    10 + 2 * values + if with_indices { 2 } else { 0 }
}

// ---------------------------------------------------------------------------
// Baud rates (notes §1, §4.2)

/// The four line rates an LMS 2xx supports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum BaudRate {
    /// 9600 baud, the power-on rate.
    B9600,
    /// 19 200 baud.
    B19200,
    /// 38 400 baud.
    B38400,
    /// 500 000 baud (RS-422 only).
    B500000,
}

impl BaudRate {
    /// Every rate, slowest first.
    pub const ALL: [BaudRate; 4] = [
        BaudRate::B9600,
        BaudRate::B19200,
        BaudRate::B38400,
        BaudRate::B500000,
    ];

    /// Bits per second.
    pub const fn bps(self) -> u32 {
        match self {
            BaudRate::B9600 => 9600,
            BaudRate::B19200 => 19200,
            BaudRate::B38400 => 38400,
            BaudRate::B500000 => 500_000,
        }
    }

    /// The rate with exactly `bps` bits per second.
    pub fn from_bps(bps: u32) -> Option<BaudRate> {
        BaudRate::ALL.into_iter().find(|b| b.bps() == bps)
    }

    /// Operating-mode byte of the `20` command that selects this rate.
    pub const fn mode_code(self) -> u8 {
        match self {
            BaudRate::B9600 => 0x42,
            BaudRate::B19200 => 0x41,
            BaudRate::B38400 => 0x40,
            BaudRate::B500000 => 0x48,
        }
    }

    /// The rate a `20` mode byte selects.
    pub fn from_mode_code(raw_mode: u8) -> Option<BaudRate> {
        BaudRate::ALL
            .into_iter()
            .find(|b| b.mode_code() == raw_mode)
    }

    /// The baud word the `B1` status block reports for this rate.
    pub const fn raw_status_code(self) -> u16 {
        match self {
            BaudRate::B9600 => 0x8067,
            BaudRate::B19200 => 0x8033,
            BaudRate::B38400 => 0x8019,
            BaudRate::B500000 => 0x8001,
        }
    }

    /// The rate a `B1` baud word names.
    pub fn from_raw_status_code(raw: u16) -> Option<BaudRate> {
        BaudRate::ALL
            .into_iter()
            .find(|b| b.raw_status_code() == raw)
    }
}

impl fmt::Display for BaudRate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} baud", self.bps())
    }
}

// ---------------------------------------------------------------------------
// Operating modes (command 20, notes §4.2)

/// The factory installation-mode password.
pub const DEFAULT_PASSWORD: [u8; 8] = *b"SICK_LMS";

/// What a `20` command asks for.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum OperatingMode {
    /// `00` + 8-byte password: allows configuration writes (`77`).
    Installation {
        /// Eight ASCII bytes.
        password: [u8; 8],
    },
    /// `10`.
    Diagnostic,
    /// `24`: stream a `B0` of all values per complete scan.
    ContinuousAll,
    /// `25`: values only on request; the power-on mode. Stops streaming.
    MonitorOnRequest,
    /// `2A`: stream each interlaced partial scan as it is measured.
    ContinuousPartial,
    /// `26`, `27`, `28`: stream fewer values than `24` does (means over
    /// several scans, a range of beams, or both).
    Reduced(Reduction),
    /// `40`/`41`/`42`/`48`: change the line rate.
    SetBaud(BaudRate),
    /// Any other mode byte, with its parameters as sent.
    Other {
        /// The mode byte.
        raw_mode: u8,
        /// The parameters after it, as sent.
        raw_params: Vec<u8>,
    },
}

impl OperatingMode {
    /// The mode byte.
    pub fn raw_mode(&self) -> u8 {
        match self {
            OperatingMode::Installation { .. } => 0x00,
            OperatingMode::Diagnostic => 0x10,
            OperatingMode::ContinuousAll => 0x24,
            OperatingMode::MonitorOnRequest => 0x25,
            OperatingMode::ContinuousPartial => 0x2A,
            OperatingMode::Reduced(r) => r.mode_code(),
            OperatingMode::SetBaud(b) => b.mode_code(),
            OperatingMode::Other { raw_mode, .. } => *raw_mode,
        }
    }

    fn encode_data(&self, out: &mut Vec<u8>) {
        out.push(self.raw_mode());
        match self {
            OperatingMode::Installation { password } => out.extend_from_slice(password),
            OperatingMode::Other { raw_params, .. } => out.extend_from_slice(raw_params),
            OperatingMode::Reduced(r) => r.encode(out),
            _ => {}
        }
    }

    fn decode_data(data: &[u8]) -> Result<OperatingMode, MessageError> {
        let (&raw_mode, params) = data.split_first().ok_or(MessageError::TooShort {
            what: "operating mode 20",
            needed: 2,
            got: 1,
        })?;
        let bare = |m: OperatingMode| {
            if params.is_empty() {
                Ok(m)
            } else {
                Err(MessageError::WrongLength {
                    what: "operating mode 20",
                    expected: 2,
                    got: data.len() + 1,
                })
            }
        };
        match raw_mode {
            0x00 => {
                let password: [u8; 8] =
                    params.try_into().map_err(|_| MessageError::WrongLength {
                        what: "installation mode 20 00",
                        expected: 10,
                        got: data.len() + 1,
                    })?;
                Ok(OperatingMode::Installation { password })
            }
            0x10 => bare(OperatingMode::Diagnostic),
            0x24 => bare(OperatingMode::ContinuousAll),
            0x25 => bare(OperatingMode::MonitorOnRequest),
            0x2A => bare(OperatingMode::ContinuousPartial),
            0x26..=0x28 => match Reduction::decode(raw_mode, params) {
                Some(r) if params.len() == r.params_len() => Ok(OperatingMode::Reduced(r)),
                _ => Err(MessageError::WrongLength {
                    what: "operating mode 20 26/27/28",
                    expected: Reduction::params_len_of(raw_mode) + 2,
                    got: data.len() + 1,
                }),
            },
            m => match BaudRate::from_mode_code(m) {
                Some(b) => bare(OperatingMode::SetBaud(b)),
                None => Ok(OperatingMode::Other {
                    raw_mode,
                    raw_params: params.to_vec(),
                }),
            },
        }
    }
}

// ---------------------------------------------------------------------------
// Streaming output (modes 24, 26, 27, 28)

/// What modes 26, 27 and 28 send instead of every value of every scan: the
/// mean of several scans, a range of beams, or the mean of a range. The
/// same parameters travel in the `20` request and at the head of the reply
/// (`B6`, `B7`, `BF`), so one type serves both.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Reduction {
    /// `26 n` → `B6`: the mean of every `samples` scans.
    Mean {
        /// Scans averaged per telegram (2..=250 on a real unit).
        samples: u8,
    },
    /// `27 first last` → `B7`: beams `first..=last` (1-based) of each scan.
    Subrange {
        /// First beam, counting from 1.
        first: u16,
        /// Last beam, inclusive.
        last: u16,
    },
    /// `28 n first last` → `BF`: the mean of beams `first..=last` over
    /// every `samples` scans.
    MeanSubrange {
        /// Scans averaged per telegram.
        samples: u8,
        /// First beam, counting from 1.
        first: u16,
        /// Last beam, inclusive.
        last: u16,
    },
}

impl Reduction {
    /// The `20` mode byte that asks for it.
    pub fn mode_code(self) -> u8 {
        match self {
            Reduction::Mean { .. } => 0x26,
            Reduction::Subrange { .. } => 0x27,
            Reduction::MeanSubrange { .. } => 0x28,
        }
    }

    /// The code of the telegrams it streams.
    pub fn reply_code(self) -> u8 {
        match self {
            Reduction::Mean { .. } => code::MEAN_VALUES,
            Reduction::Subrange { .. } => code::SUBRANGE,
            Reduction::MeanSubrange { .. } => code::MEAN_SUBRANGE,
        }
    }

    /// The mode byte of the reduction a reply code carries.
    pub fn mode_code_of_reply(reply_code: u8) -> Option<u8> {
        match reply_code {
            code::MEAN_VALUES => Some(0x26),
            code::SUBRANGE => Some(0x27),
            code::MEAN_SUBRANGE => Some(0x28),
            _ => None,
        }
    }

    /// Bytes of its parameters.
    pub fn params_len(self) -> usize {
        Self::params_len_of(self.mode_code())
    }

    /// Bytes of the parameters of mode byte `mode_code` (26, 27 or 28).
    pub fn params_len_of(mode_code: u8) -> usize {
        match mode_code {
            0x26 => 1,
            0x27 => 4,
            _ => 5,
        }
    }

    /// Appends the parameters (count u8, first and last u16 LE).
    pub fn encode(self, out: &mut Vec<u8>) {
        match self {
            Reduction::Mean { samples } => out.push(samples),
            Reduction::Subrange { first, last } => push_le(out, &[first, last]),
            Reduction::MeanSubrange {
                samples,
                first,
                last,
            } => {
                out.push(samples);
                Reduction::Subrange { first, last }.encode(out);
            }
        }
    }

    /// The parameters of mode byte `mode_code` at the start of `bytes`
    /// (`None` if the mode is none of 26, 27, 28 or the bytes are short).
    pub fn decode(mode_code: u8, bytes: &[u8]) -> Option<Reduction> {
        let u16_at = |i: usize| Some(u16::from_le_bytes([*bytes.get(i)?, *bytes.get(i + 1)?]));
        Some(match mode_code {
            0x26 => Reduction::Mean {
                samples: *bytes.first()?,
            },
            0x27 => Reduction::Subrange {
                first: u16_at(0)?,
                last: u16_at(2)?,
            },
            0x28 => Reduction::MeanSubrange {
                samples: *bytes.first()?,
                first: u16_at(1)?,
                last: u16_at(3)?,
            },
            _ => return None,
        })
    }

    /// Scans that go into one telegram.
    pub fn samples(self) -> u32 {
        match self {
            Reduction::Subrange { .. } => 1,
            Reduction::Mean { samples } | Reduction::MeanSubrange { samples, .. } => {
                u32::from(samples.max(1))
            }
        }
    }

    /// The beam range, for the subrange modes.
    pub fn range(self) -> Option<(u16, u16)> {
        match self {
            Reduction::Mean { .. } => None,
            Reduction::Subrange { first, last } | Reduction::MeanSubrange { first, last, .. } => {
                Some((first, last))
            }
        }
    }
}

impl fmt::Display for Reduction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Reduction::Mean { samples } => write!(f, "mean of {samples} scans"),
            Reduction::Subrange { first, last } => write!(f, "beams {first}..={last}"),
            Reduction::MeanSubrange {
                samples,
                first,
                last,
            } => write!(f, "mean of {samples} scans of beams {first}..={last}"),
        }
    }
}

/// What a streaming unit sends: every value of each scan (`24`) or a
/// [`Reduction`] of them (`26`, `27`, `28`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum StreamMode {
    /// `24`: a `B0` per complete scan.
    #[default]
    All,
    /// `26`, `27` or `28`.
    Reduced(Reduction),
}

impl fmt::Display for StreamMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StreamMode::All => f.write_str("all values"),
            StreamMode::Reduced(r) => r.fmt(f),
        }
    }
}

impl StreamMode {
    /// The `20` request that starts this output.
    pub fn operating_mode(self) -> OperatingMode {
        match self {
            StreamMode::All => OperatingMode::ContinuousAll,
            StreamMode::Reduced(r) => OperatingMode::Reduced(r),
        }
    }

    /// Scans that go into one telegram.
    pub fn samples(self) -> u32 {
        match self {
            StreamMode::All => 1,
            StreamMode::Reduced(r) => r.samples(),
        }
    }

    /// The beams one telegram carries with `variant`, if the range fits it.
    pub fn beams(self, variant: ScanVariant) -> Option<usize> {
        let Some((first, last)) = (match self {
            StreamMode::All => None,
            StreamMode::Reduced(r) => r.range(),
        }) else {
            return Some(variant.beam_count());
        };
        let (f, l) = (usize::from(first), usize::from(last));
        (f >= 1 && f <= l && l <= variant.beam_count()).then(|| l - f + 1)
    }

    /// Size on the wire of one telegram of this output (0 if the range does
    /// not fit the variant).
    pub fn wire_len(self, variant: ScanVariant, with_indices: bool) -> usize {
        let head = match self {
            StreamMode::All => 0,
            StreamMode::Reduced(r) => r.params_len(),
        };
        self.beams(variant)
            .map_or(0, |n| b0_wire_len(n, with_indices) + head)
    }

    /// Interval between telegrams: the slower of the scans that go into
    /// one and its line time.
    pub fn telegram_period(
        self,
        variant: ScanVariant,
        baud: BaudRate,
        with_indices: bool,
    ) -> Duration {
        let line = transmission_time(self.wire_len(variant, with_indices), baud.bps());
        line.max(variant.scan_period() * self.samples())
    }
}

// ---------------------------------------------------------------------------
// Variants (command 3B, notes §4.3, §5.4)

/// Width of the scanned field.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FieldOfView {
    /// 100°.
    Deg100,
    /// 180°.
    Deg180,
}

impl FieldOfView {
    /// Whole degrees, as sent in `3B`.
    pub const fn degrees(self) -> u16 {
        match self {
            FieldOfView::Deg100 => 100,
            FieldOfView::Deg180 => 180,
        }
    }
}

/// Angle between neighbouring beams.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum AngularResolution {
    /// 0.25° (100° field only).
    Deg0_25,
    /// 0.5°.
    Deg0_5,
    /// 1°.
    Deg1,
}

impl AngularResolution {
    /// Hundredths of a degree, as sent in `3B` (25, 50, 100).
    pub const fn centidegrees(self) -> u16 {
        match self {
            AngularResolution::Deg0_25 => 25,
            AngularResolution::Deg0_5 => 50,
            AngularResolution::Deg1 => 100,
        }
    }

    /// Mirror turns the LMS interlaces into one complete scan.
    pub const fn turns_per_scan(self) -> u32 {
        match self {
            AngularResolution::Deg0_25 => 4,
            AngularResolution::Deg0_5 => 2,
            AngularResolution::Deg1 => 1,
        }
    }
}

/// A valid field-of-view / resolution pair (180° at 0.25° is not one).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ScanVariant {
    fov: FieldOfView,
    resolution: AngularResolution,
}

impl ScanVariant {
    /// The power-on variant, 180° at 0.5°.
    pub const POWER_ON: ScanVariant = ScanVariant {
        fov: FieldOfView::Deg180,
        resolution: AngularResolution::Deg0_5,
    };

    /// The variant, if the LMS supports the pair.
    pub fn new(fov: FieldOfView, resolution: AngularResolution) -> Option<ScanVariant> {
        if fov == FieldOfView::Deg180 && resolution == AngularResolution::Deg0_25 {
            return None;
        }
        Some(ScanVariant { fov, resolution })
    }

    /// From the raw angle (degrees) and resolution (1/100°) of `3B`/`BB`/`B1`.
    pub fn from_raw(raw_angle_deg: u16, raw_resolution_cdeg: u16) -> Option<ScanVariant> {
        let fov = match raw_angle_deg {
            100 => FieldOfView::Deg100,
            180 => FieldOfView::Deg180,
            _ => return None,
        };
        let resolution = match raw_resolution_cdeg {
            25 => AngularResolution::Deg0_25,
            50 => AngularResolution::Deg0_5,
            100 => AngularResolution::Deg1,
            _ => return None,
        };
        ScanVariant::new(fov, resolution)
    }

    /// The field of view.
    pub fn fov(self) -> FieldOfView {
        self.fov
    }

    /// The angular resolution.
    pub fn resolution(self) -> AngularResolution {
        self.resolution
    }

    /// Values in a complete scan: angle / resolution + 1.
    pub fn beam_count(self) -> usize {
        usize::from(self.fov.degrees()) * 100 / usize::from(self.resolution.centidegrees()) + 1
    }

    /// Angle between beams.
    pub fn resolution_rad(self) -> f64 {
        f64::from(self.resolution.centidegrees()) * 0.01 * PI / 180.0
    }

    /// Angle of beam 0 (the right-most) with x forward, counter-clockwise
    /// positive: −fov/2.
    pub fn angle_min_rad(self) -> f64 {
        -f64::from(self.fov.degrees()) * 0.5 * PI / 180.0
    }

    /// Time the mirror needs for one complete scan (1, 2 or 4 turns at 75 Hz).
    pub fn scan_period(self) -> Duration {
        Duration::from_secs_f64(f64::from(self.resolution.turns_per_scan()) / MIRROR_HZ)
    }

    /// Interval between `B0` telegrams in mode `24`: the slower of the scan
    /// period and the line time of one telegram.
    pub fn telegram_period(self, baud: BaudRate, with_indices: bool) -> Duration {
        let line = transmission_time(b0_wire_len(self.beam_count(), with_indices), baud.bps());
        line.max(self.scan_period())
    }
}

impl fmt::Display for ScanVariant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}°/{}°",
            self.fov.degrees(),
            f64::from(self.resolution.centidegrees()) / 100.0
        )
    }
}

// ---------------------------------------------------------------------------
// Units and measuring modes (notes §5.2, §5.3)

/// Measured-value unit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Unit {
    /// Centimetres (ranges to about 80 m).
    Cm,
    /// Millimetres (ranges to about 8 m).
    Mm,
}

impl Unit {
    /// Metres in one unit.
    pub const fn metres_per_unit(self) -> f64 {
        match self {
            Unit::Cm => 0.01,
            Unit::Mm => 0.001,
        }
    }

    /// Code used in configuration byte 6, status offset 121 and the B0 count
    /// word's bits 14–15.
    pub const fn raw(self) -> u8 {
        match self {
            Unit::Cm => 0,
            Unit::Mm => 1,
        }
    }

    /// Quirk: some drivers write 2 for decimetres; TK and GB do not know it
    /// and the count word calls 1x reserved, so anything but 0/1 is refused.
    pub fn from_raw(raw: u8) -> Option<Unit> {
        match raw {
            0 => Some(Unit::Cm),
            1 => Some(Unit::Mm),
            _ => None,
        }
    }
}

/// Configuration byte 5: how a value word splits into distance and flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MeasuringMode {
    /// `00`: 13-bit distance (8 m / 80 m), bit13 field A, bit14 field B, bit15 dazzle.
    R13FieldsAbDazzle,
    /// `01`: 13-bit distance, bits 13–15 reflector level 0–7.
    R13Reflector8,
    /// `02`: 13-bit distance, bits 13–15 fields A, B, C.
    R13FieldsAbc,
    /// `03`: 14-bit distance (16 m), bits 14–15 reflector level 0–3.
    R14Reflector4,
    /// `04`: 14-bit distance, bits 14–15 fields A, B.
    R14FieldsAb,
    /// `05`: 15-bit distance (32 m), bit15 reflector.
    R15Reflector2,
    /// `06`: 15-bit distance, bit15 field A.
    R15FieldA,
    /// `0F`: 16-bit distance, no flags.
    R16Immediate,
    /// `3F`: echo amplitude instead of range.
    Reflectivity,
    /// Anything else (0D/0E remission modes, reserved codes).
    Other(u8),
}

impl MeasuringMode {
    /// The mode a configuration byte 5 names (unknown codes kept as `Other`).
    pub fn from_raw(raw: u8) -> MeasuringMode {
        match raw {
            0x00 => MeasuringMode::R13FieldsAbDazzle,
            0x01 => MeasuringMode::R13Reflector8,
            0x02 => MeasuringMode::R13FieldsAbc,
            0x03 => MeasuringMode::R14Reflector4,
            0x04 => MeasuringMode::R14FieldsAb,
            0x05 => MeasuringMode::R15Reflector2,
            0x06 => MeasuringMode::R15FieldA,
            0x0F => MeasuringMode::R16Immediate,
            0x3F => MeasuringMode::Reflectivity,
            r => MeasuringMode::Other(r),
        }
    }

    /// The configuration byte.
    pub fn raw(self) -> u8 {
        match self {
            MeasuringMode::R13FieldsAbDazzle => 0x00,
            MeasuringMode::R13Reflector8 => 0x01,
            MeasuringMode::R13FieldsAbc => 0x02,
            MeasuringMode::R14Reflector4 => 0x03,
            MeasuringMode::R14FieldsAb => 0x04,
            MeasuringMode::R15Reflector2 => 0x05,
            MeasuringMode::R15FieldA => 0x06,
            MeasuringMode::R16Immediate => 0x0F,
            MeasuringMode::Reflectivity => 0x3F,
            MeasuringMode::Other(r) => r,
        }
    }

    /// Width of the distance field; `None` when the mode carries no range.
    pub fn distance_bits(self) -> Option<u32> {
        match self {
            MeasuringMode::R13FieldsAbDazzle
            | MeasuringMode::R13Reflector8
            | MeasuringMode::R13FieldsAbc => Some(13),
            MeasuringMode::R14Reflector4 | MeasuringMode::R14FieldsAb => Some(14),
            MeasuringMode::R15Reflector2 | MeasuringMode::R15FieldA => Some(15),
            MeasuringMode::R16Immediate => Some(16),
            MeasuringMode::Reflectivity | MeasuringMode::Other(_) => None,
        }
    }

    /// Smallest distance-field value that is a special code rather than a
    /// distance (0x1FF7 in 13-bit modes).
    ///
    /// Quirk: the codes are documented for 13 bits only; for 14 and 15 bits
    /// one driver lists the same offsets from the top, and for 16 bits we
    /// assume the pattern holds (unverified).
    pub fn first_special_code(self) -> Option<u32> {
        self.distance_bits().map(|bits| (1u32 << bits) - 9)
    }

    /// Largest valid distance in device units.
    pub fn max_raw_distance(self) -> Option<u32> {
        self.first_special_code().map(|c| c - 1)
    }

    /// Splits a value word and classifies it; `None` when the mode has no
    /// range layout.
    pub fn decode_value(self, raw_word: u16) -> Option<RangeValue> {
        let bits = self.distance_bits()?;
        let word = u32::from(raw_word);
        let mask = (1u32 << bits) - 1;
        let raw_distance = word & mask;
        let raw_flags = (word >> bits) as u8;
        let top = mask;
        let status = if raw_distance >= top - 8 {
            match top - raw_distance {
                // No valid measurement / no stop: nothing within range.
                0 => BeamStatus::NoReturn,
                1 => BeamStatus::Dazzled,
                // Measured value above maximum: free out to max range.
                8 => BeamStatus::NoReturn,
                // Overflow, signal-to-noise too low, read error, and the
                // undocumented codes in between.
                _ => BeamStatus::Error,
            }
        } else if self == MeasuringMode::R13FieldsAbDazzle && raw_flags & 0b100 != 0 {
            // Quirk: in mode 00 bit 15 is the dazzle flag (TK, N3; CA reads
            // the bits differently). The distance is not trusted.
            BeamStatus::Dazzled
        } else {
            BeamStatus::Valid
        };
        Some(RangeValue {
            // Cannot truncate: masked to at most 16 bits.
            raw_distance: raw_distance as u16,
            raw_flags,
            status,
        })
    }
}

/// One value word split by its measuring mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RangeValue {
    /// The distance field in device units (a special code when not `Valid`).
    pub raw_distance: u16,
    /// The bits above the distance field (fields, dazzle, reflector level).
    pub raw_flags: u8,
    /// What the value means.
    pub status: BeamStatus,
}

// ---------------------------------------------------------------------------
// Measured values (B0, notes §5.1)

/// Real-time scan and telegram counters, present when configuration
/// availability bit 1 is set. Both wrap at 256.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct RealTimeIndices {
    /// The real-time scan counter.
    pub scan: u8,
    /// The telegram counter.
    pub telegram: u8,
}

/// A decoded `B0` measured-values reply (without its status byte).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MeasuredValues {
    /// Count-word bit 13: an interlaced partial scan (mode 2A).
    pub partial: bool,
    /// Count-word bits 11–12: partial scan p starts p × 0.25° further.
    pub partial_index: u8,
    /// Count-word bits 14–15: 00 cm, 01 mm, 1x reserved.
    pub raw_unit_bits: u8,
    /// The value words as sent.
    pub raw_values: Vec<u16>,
    /// The real-time indices, when the configuration asks for them.
    pub indices: Option<RealTimeIndices>,
}

/// Ranges decoded from a `B0` without placing them in angle.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedRanges {
    /// The unit of the ranges.
    pub unit: Unit,
    /// Largest valid range in this mode and unit.
    pub max_range_m: f32,
    /// Metres where `Valid`, `max_range_m` for `NoReturn`, NaN otherwise.
    pub ranges_m: Vec<f32>,
    /// What each value means; same length as `ranges_m`.
    pub status: Vec<BeamStatus>,
}

/// What a `B0` needs to become a [`LaserScan`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanContext {
    /// The variant the LMS was set to.
    pub variant: ScanVariant,
    /// The measuring mode from configuration byte 5.
    pub measuring_mode: MeasuringMode,
    /// The scanner's pose in the robot frame.
    pub mount: Pose2,
}

impl MeasuredValues {
    /// The unit the count word names, if it is a known one.
    pub fn unit(&self) -> Option<Unit> {
        Unit::from_raw(self.raw_unit_bits)
    }

    /// The count word as sent. Fields out of range are masked.
    pub fn raw_count_word(&self) -> u16 {
        let n = (self.raw_values.len() & 0x3FF) as u16;
        n | (u16::from(self.partial_index & 0b11) << 11)
            | (u16::from(self.partial) << 13)
            | (u16::from(self.raw_unit_bits & 0b11) << 14)
    }

    fn encode_data(&self, out: &mut Vec<u8>) {
        push_le(out, &[self.raw_count_word()]);
        push_le(out, &self.raw_values);
        if let Some(ix) = self.indices {
            out.push(ix.scan);
            out.push(ix.telegram);
        }
    }

    fn decode_data(data: &[u8]) -> Result<MeasuredValues, MessageError> {
        let [lo, hi, rest @ ..] = data else {
            return Err(MessageError::TooShort {
                what: "measured values B0",
                needed: 4,
                got: data.len() + 2,
            });
        };
        let word = u16::from_le_bytes([*lo, *hi]);
        let n = usize::from(word & 0x3FF);
        // Whether the two index bytes are present is a configuration
        // setting; the length tells us which, so both forms decode.
        let indices = match rest.len().checked_sub(2 * n) {
            Some(0) => None,
            Some(2) => Some(RealTimeIndices {
                scan: rest[2 * n],
                telegram: rest[2 * n + 1],
            }),
            _ => {
                return Err(MessageError::CountMismatch {
                    declared: n,
                    data_bytes: rest.len(),
                })
            }
        };
        let raw_values = rest[..2 * n]
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        Ok(MeasuredValues {
            partial: word & (1 << 13) != 0,
            partial_index: ((word >> 11) & 0b11) as u8,
            raw_unit_bits: (word >> 14) as u8,
            raw_values,
            indices,
        })
    }

    /// Converts every value to metres and a status, in telegram order.
    pub fn decode_ranges(&self, mode: MeasuringMode) -> Result<DecodedRanges, MessageError> {
        let unit = self.unit().ok_or(MessageError::UnknownUnit {
            raw_unit_bits: self.raw_unit_bits,
        })?;
        let max_raw = mode
            .max_raw_distance()
            .ok_or(MessageError::UnsupportedMeasuringMode {
                raw_mode: mode.raw(),
            })?;
        let scale = unit.metres_per_unit();
        let max_range_m = (f64::from(max_raw) * scale) as f32;
        let mut ranges_m = Vec::with_capacity(self.raw_values.len());
        let mut status = Vec::with_capacity(self.raw_values.len());
        for &w in &self.raw_values {
            let v = mode
                .decode_value(w)
                .ok_or(MessageError::UnsupportedMeasuringMode {
                    raw_mode: mode.raw(),
                })?;
            ranges_m.push(match v.status {
                BeamStatus::Valid => (f64::from(v.raw_distance) * scale) as f32,
                BeamStatus::NoReturn => max_range_m,
                BeamStatus::Dazzled | BeamStatus::Error => f32::NAN,
            });
            status.push(v.status);
        }
        Ok(DecodedRanges {
            unit,
            max_range_m,
            ranges_m,
            status,
        })
    }

    /// The scan in SI units: beam 0 right-most, counter-clockwise, angles
    /// with x forward (−90°…+90° for 180°, −50°…+50° for 100°).
    ///
    /// A complete scan must carry exactly the variant's beam count; a partial
    /// scan (mode 2A) one value per whole degree, starting p × 0.25° in.
    pub fn to_laser_scan(
        &self,
        ctx: &ScanContext,
        stamp: Stamp,
    ) -> Result<LaserScan, MessageError> {
        let v = ctx.variant;
        let (expected, increment_rad) = if self.partial {
            (usize::from(v.fov().degrees()) + 1, PI / 180.0)
        } else {
            (v.beam_count(), v.resolution_rad())
        };
        self.expect_beams(v, expected)?;
        let offset_rad = if self.partial {
            f64::from(self.partial_index) * 0.25 * PI / 180.0
        } else {
            0.0
        };
        self.place(ctx, v.angle_min_rad() + offset_rad, increment_rad, stamp)
    }

    /// The beams `first..=last` (1-based) of a complete scan, as sent in
    /// mode 27 or 28; the count must match the range and the range must lie
    /// inside the variant.
    pub fn to_subrange_scan(
        &self,
        ctx: &ScanContext,
        first: u16,
        last: u16,
        stamp: Stamp,
    ) -> Result<LaserScan, MessageError> {
        let v = ctx.variant;
        let (first_i, last_i) = (usize::from(first), usize::from(last));
        if first_i == 0 || first_i > last_i || last_i > v.beam_count() {
            return Err(MessageError::Subrange {
                first,
                last,
                beams: v.beam_count(),
            });
        }
        self.expect_beams(v, last_i - first_i + 1)?;
        let inc = v.resolution_rad();
        let angle_min = v.angle_min_rad() + (first_i - 1) as f64 * inc;
        self.place(ctx, angle_min, inc, stamp)
    }

    /// The scan must carry `expected` values.
    fn expect_beams(&self, v: ScanVariant, expected: usize) -> Result<(), MessageError> {
        if self.raw_values.len() == expected {
            return Ok(());
        }
        Err(MessageError::BeamCount {
            expected,
            got: self.raw_values.len(),
            angle_deg: v.fov().degrees(),
            resolution_cdeg: v.resolution().centidegrees(),
        })
    }

    fn place(
        &self,
        ctx: &ScanContext,
        angle_min_rad: f64,
        angle_increment_rad: f64,
        stamp: Stamp,
    ) -> Result<LaserScan, MessageError> {
        let d = self.decode_ranges(ctx.measuring_mode)?;
        Ok(LaserScan {
            stamp,
            mount: ctx.mount,
            angle_min_rad,
            angle_increment_rad,
            max_range_m: d.max_range_m,
            ranges_m: d.ranges_m,
            status: d.status,
        })
    }
}

// ---------------------------------------------------------------------------
// Configuration block (74 / 77, notes §4.6)

/// Length of the configuration block on current firmware.
pub const CONFIG_LEN: usize = 34;
/// Length on older firmware.
pub const CONFIG_LEN_LEGACY: usize = 32;

/// The configuration block as read with `74`, kept byte for byte so a
/// read-modify-write never disturbs fields we do not understand.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct LmsConfig {
    raw: Vec<u8>,
}

impl LmsConfig {
    /// From 34 (or legacy 32) bytes.
    pub fn from_raw(raw: &[u8]) -> Result<LmsConfig, MessageError> {
        if raw.len() != CONFIG_LEN && raw.len() != CONFIG_LEN_LEGACY {
            return Err(MessageError::ConfigLength { got: raw.len() });
        }
        Ok(LmsConfig { raw: raw.to_vec() })
    }

    /// A plausible start block for the mock (unit mm, mode 00, availability 0).
    /// Synthetic: built from driver defaults, not a hardware dump.
    pub fn mock_default() -> LmsConfig {
        let mut raw = vec![0u8; CONFIG_LEN];
        raw[2] = 0x46;
        raw[6] = Unit::Mm.raw();
        raw[9] = 2;
        raw[10] = 2;
        raw[11] = 2;
        for contour in [13usize, 18, 23] {
            raw[contour + 1] = 0x0A;
            raw[contour + 2] = 0x0A;
            raw[contour + 3] = 0x50;
            raw[contour + 4] = 0x64;
        }
        raw[32] = 2;
        LmsConfig { raw }
    }

    /// The block, byte for byte.
    pub fn raw(&self) -> &[u8] {
        &self.raw
    }

    /// Availability bit 1: B0 telegrams carry real-time indices.
    pub fn real_time_indices(&self) -> bool {
        self.raw[4] & 0b10 != 0
    }

    /// Byte 5.
    pub fn measuring_mode(&self) -> MeasuringMode {
        MeasuringMode::from_raw(self.raw[5])
    }

    /// Byte 6 (`None` for the disputed decimetre code and anything else).
    pub fn unit(&self) -> Option<Unit> {
        Unit::from_raw(self.raw[6])
    }

    /// Sets availability bit 1 (real-time indices in every scan).
    pub fn set_real_time_indices(&mut self, on: bool) {
        if on {
            self.raw[4] |= 0b10;
        } else {
            self.raw[4] &= !0b10;
        }
    }

    /// Sets byte 5.
    pub fn set_measuring_mode(&mut self, mode: MeasuringMode) {
        self.raw[5] = mode.raw();
    }

    /// Sets byte 6.
    pub fn set_unit(&mut self, unit: Unit) {
        self.raw[6] = unit.raw();
    }
}

// ---------------------------------------------------------------------------
// Status block (31 -> B1, notes §4.4)

/// Data bytes in a `B1` reply as we read the drivers (not proven).
pub const STATUS_LEN: usize = 152;
/// Data bytes we need to read every field we use (up to offset 121).
pub const STATUS_MIN_LEN: usize = 122;

/// The `B1` status data, kept whole; fields at sicktoolbox's offsets.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct StatusBlock {
    raw: Vec<u8>,
}

/// The status fields a driver acts on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct StatusSummary {
    /// Offsets 0–6: software version, ASCII.
    pub software_version: [u8; 7],
    /// Offset 7: the current `20` mode byte.
    pub raw_operating_mode: u8,
    /// Offset 8: 0 when the device is fine.
    pub raw_device_status: u8,
    /// Offset 101.
    pub raw_measuring_mode: u8,
    /// Offsets 106–107.
    pub raw_angle_deg: u16,
    /// Offsets 108–109.
    pub raw_resolution_cdeg: u16,
    /// Offsets 115–116.
    pub raw_baud_code: u16,
    /// Offset 118: the unit keeps its rate across power cycles.
    pub permanent_baud: bool,
    /// Offset 119.
    pub address: u8,
    /// Offset 121: 0 cm, 1 mm.
    pub raw_unit: u8,
}

impl StatusSummary {
    /// The rate the baud word names.
    pub fn baud(&self) -> Option<BaudRate> {
        BaudRate::from_raw_status_code(self.raw_baud_code)
    }

    /// The variant at offsets 106–109, if it is a valid one.
    pub fn variant(&self) -> Option<ScanVariant> {
        ScanVariant::from_raw(self.raw_angle_deg, self.raw_resolution_cdeg)
    }

    /// The unit at offset 121.
    pub fn unit(&self) -> Option<Unit> {
        Unit::from_raw(self.raw_unit)
    }

    /// The measuring mode at offset 101.
    pub fn measuring_mode(&self) -> MeasuringMode {
        MeasuringMode::from_raw(self.raw_measuring_mode)
    }
}

impl StatusBlock {
    /// From the data bytes after `B1` (at least [`STATUS_MIN_LEN`]).
    pub fn from_raw(raw: &[u8]) -> Result<StatusBlock, MessageError> {
        if raw.len() < STATUS_MIN_LEN {
            return Err(MessageError::TooShort {
                what: "status B1",
                needed: STATUS_MIN_LEN + 2,
                got: raw.len() + 2,
            });
        }
        Ok(StatusBlock { raw: raw.to_vec() })
    }

    /// A 152-byte block carrying `s`, zeros elsewhere (for the mock).
    pub fn from_summary(s: &StatusSummary) -> StatusBlock {
        let mut raw = vec![0u8; STATUS_LEN];
        raw[0..7].copy_from_slice(&s.software_version);
        raw[7] = s.raw_operating_mode;
        raw[8] = s.raw_device_status;
        raw[101] = s.raw_measuring_mode;
        raw[106..108].copy_from_slice(&s.raw_angle_deg.to_le_bytes());
        raw[108..110].copy_from_slice(&s.raw_resolution_cdeg.to_le_bytes());
        raw[115..117].copy_from_slice(&s.raw_baud_code.to_le_bytes());
        raw[118] = u8::from(s.permanent_baud);
        raw[119] = s.address;
        raw[121] = s.raw_unit;
        StatusBlock { raw }
    }

    /// The data bytes as received.
    pub fn raw(&self) -> &[u8] {
        &self.raw
    }

    /// The fields a driver acts on.
    pub fn summary(&self) -> StatusSummary {
        let r = &self.raw;
        let u16_at = |i: usize| u16::from_le_bytes([r[i], r[i + 1]]);
        let mut software_version = [0u8; 7];
        software_version.copy_from_slice(&r[0..7]);
        StatusSummary {
            software_version,
            raw_operating_mode: r[7],
            raw_device_status: r[8],
            raw_measuring_mode: r[101],
            raw_angle_deg: u16_at(106),
            raw_resolution_cdeg: u16_at(108),
            raw_baud_code: u16_at(115),
            permanent_baud: r[118] != 0,
            address: r[119],
            raw_unit: r[121],
        }
    }
}

// ---------------------------------------------------------------------------
// Status byte and error log (notes §8)

/// Severity in status-byte bits 0–2 and error-type bits 0–2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Severity {
    /// 0: all well.
    Ok,
    /// 1: information.
    Info,
    /// 2: warning.
    Warning,
    /// 3: error.
    Error,
    /// 4: fatal error.
    Fatal,
    /// 5–7: undefined.
    Reserved(u8),
}

impl Severity {
    /// From bits 0–2 of `raw`.
    pub fn from_raw(raw: u8) -> Severity {
        match raw & 0x07 {
            0 => Severity::Ok,
            1 => Severity::Info,
            2 => Severity::Warning,
            3 => Severity::Error,
            4 => Severity::Fatal,
            r => Severity::Reserved(r),
        }
    }

    /// A word for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Severity::Ok => "ok",
            Severity::Info => "info",
            Severity::Warning => "warning",
            Severity::Error => "error",
            Severity::Fatal => "fatal error",
            Severity::Reserved(_) => "reserved severity",
        }
    }
}

/// The status byte that ends every LMS telegram.
///
/// Quirk: every documented telegram carries 0x10 (bit 4 set) when all is
/// well; bits 3–4 are said to name the data source and are ignored here.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct DeviceStatus(pub u8);

impl DeviceStatus {
    /// What a healthy unit sends.
    pub const OK: DeviceStatus = DeviceStatus(0x10);

    /// The byte as sent.
    pub fn raw(self) -> u8 {
        self.0
    }

    /// Its severity (bits 0–2).
    pub fn severity(self) -> Severity {
        Severity::from_raw(self.0)
    }

    /// Bit 5: restart required / restart block active.
    pub fn restart(self) -> bool {
        self.0 & 0x20 != 0
    }

    /// Bit 6: implausible measured values.
    pub fn implausible(self) -> bool {
        self.0 & 0x40 != 0
    }

    /// Bit 7: front screen polluted.
    pub fn pollution(self) -> bool {
        self.0 & 0x80 != 0
    }

    /// No warning or worse and none of bits 5–7.
    pub fn is_healthy(self) -> bool {
        matches!(self.severity(), Severity::Ok | Severity::Info) && self.0 & 0xE0 == 0
    }

    /// At least error severity.
    pub fn is_error(self) -> bool {
        matches!(
            self.severity(),
            Severity::Error | Severity::Fatal | Severity::Reserved(_)
        )
    }
}

impl fmt::Display for DeviceStatus {
    /// E.g. `warning, front screen polluted (status 0x92)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.severity().as_str())?;
        if self.restart() {
            f.write_str(", restart")?;
        }
        if self.implausible() {
            f.write_str(", implausible measured values")?;
        }
        if self.pollution() {
            f.write_str(", front screen polluted")?;
        }
        write!(f, " (status {:#04x})", self.0)
    }
}

/// What the bare NAK byte means, for logs.
pub const NAK_MEANING: &str =
    "LMS rejected the telegram (NAK 0x15): bad CRC, impossible length or garbled bytes";

/// What the `92` telegram means, for logs.
pub const INCORRECT_COMMAND_MEANING: &str =
    "LMS refused the command (reply 0x92): unknown code or not allowed in this mode";

/// Meaning of an error-log code from `B2` (GearBox's list), for logs.
pub fn error_code_meaning(raw_code: u8) -> &'static str {
    match raw_code {
        5 => "dazzle test",
        6 => "peak comparator test",
        7 => "stop comparator test",
        15 => "TDC initialisation / gate function",
        17..=22 => "pollution evaluation channel fault",
        27 => "output A defective",
        28 => "output B defective",
        29 => "number of motor revolutions",
        37 => "pollution calibration",
        39 => "timeout on TDC calibration",
        45 => "one measured value missing",
        46 => "one scan missing (scan took too long)",
        47 => "reference target load pulse width implausible",
        48 => "laser power calibration",
        49 => "laser power outside 50-140 %",
        50 => "TDC initialisation, channels 0/1",
        51 => "D/A-A/D test, stop branch",
        52 => "D/A-A/D test, peak branch",
        53 => "flash written",
        54 => "pollution channel measured without active transmitter",
        55 => "no two different angles during laser power calibration",
        56 => "hardware watchdog defective",
        57 => "no zero-index signal",
        58 => "slave cannot synchronise during initialisation",
        59 => "synchronisation lost while operating",
        60 => "synchronisation cycle from master missing",
        61 => "hardware unsuitable for slave synchronisation",
        62 => "wrong DIP switch position",
        86..=89 | 91 | 92 => "reference target pulse width, table or teach-in problem",
        124..=126 => "out of memory",
        _ => "unknown error code",
    }
}

/// One (type, code) pair from the `B2` error log.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ErrorEntry {
    /// Type: severity in bits 0–2, bit 7 set when the error is past.
    pub raw_type: u8,
    /// The error code (see [`error_code_meaning`]).
    pub raw_code: u8,
}

impl ErrorEntry {
    /// Type bit 7 clear: the error still applies.
    pub fn is_current(self) -> bool {
        self.raw_type & 0x80 == 0
    }

    /// The severity in the type byte.
    pub fn severity(self) -> Severity {
        Severity::from_raw(self.raw_type)
    }

    /// What the code means, for logs.
    pub fn meaning(self) -> &'static str {
        error_code_meaning(self.raw_code)
    }
}

impl fmt::Display for ErrorEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {} ({}, code {})",
            self.severity().as_str(),
            self.meaning(),
            if self.is_current() { "current" } else { "past" },
            self.raw_code
        )
    }
}

/// Result byte of the `A0` reply. Quirk: 00 is success here, while `BB`
/// and `F7` use 01 for success.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ModeResult {
    /// 00: mode changed.
    Ok,
    /// 01 (GB): wrong installation password.
    BadPassword,
    /// 02 (GB): the LMS is faulty.
    Fault,
    /// Any other result byte.
    Other(u8),
}

impl ModeResult {
    /// From the result byte.
    pub fn from_raw(raw: u8) -> ModeResult {
        match raw {
            0 => ModeResult::Ok,
            1 => ModeResult::BadPassword,
            2 => ModeResult::Fault,
            r => ModeResult::Other(r),
        }
    }

    /// The result byte.
    pub fn raw(self) -> u8 {
        match self {
            ModeResult::Ok => 0,
            ModeResult::BadPassword => 1,
            ModeResult::Fault => 2,
            ModeResult::Other(r) => r,
        }
    }

    /// What the result means, for logs.
    pub fn meaning(self) -> &'static str {
        match self {
            ModeResult::Ok => "mode changed",
            ModeResult::BadPassword => "mode change refused: wrong password",
            ModeResult::Fault => "mode change refused: LMS fault",
            ModeResult::Other(_) => "mode change refused: unknown reason",
        }
    }
}

// ---------------------------------------------------------------------------
// Host -> LMS

/// A telegram the host sends.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Request {
    /// `10`: software reset; answered by `91`, later `90`.
    Reset,
    /// `20 mode [params]`, answered by `A0`.
    SetMode(OperatingMode),
    /// `30 01`: one scan of all values, answered by `B0`.
    RequestScan,
    /// `31`, answered by `B1`.
    RequestStatus,
    /// `32`, answered by `B2`.
    RequestErrors,
    /// `35 00 00` (as GearBox sends it), answered by `B5`.
    RequestOperatingData,
    /// `3A`, answered by `BA`.
    RequestType,
    /// `3B angle res`, answered by `BB`. Raw so a mock can see what a host
    /// asked for even when it is not a valid variant.
    SetVariant {
        /// Field of view asked for, degrees.
        raw_angle_deg: u16,
        /// Resolution asked for, hundredths of a degree.
        raw_resolution_cdeg: u16,
    },
    /// `74`, answered by `F4`.
    RequestConfig,
    /// `77 config`, answered by `F7` (needs installation mode).
    WriteConfig(LmsConfig),
    /// Any other command code with its data.
    Other {
        /// The command code.
        code: u8,
        /// The data after it, as sent.
        raw_data: Vec<u8>,
    },
}

/// Payload bytes besides the data: the command code of a request.
const REQUEST_EXTRA: usize = 1;
/// Payload bytes besides the data: the code and status byte of a reply.
const REPLY_EXTRA: usize = 2;

/// `data` must be `expected` bytes; the error counts whole payloads
/// (`extra` more bytes).
fn expect_len(
    what: &'static str,
    data: &[u8],
    expected: usize,
    extra: usize,
) -> Result<(), MessageError> {
    if data.len() == expected {
        Ok(())
    } else {
        Err(MessageError::WrongLength {
            what,
            expected: expected + extra,
            got: data.len() + extra,
        })
    }
}

impl Request {
    /// `3B` for a valid variant.
    pub fn set_variant(v: ScanVariant) -> Request {
        Request::SetVariant {
            raw_angle_deg: v.fov().degrees(),
            raw_resolution_cdeg: v.resolution().centidegrees(),
        }
    }

    /// The command code.
    pub fn code(&self) -> u8 {
        match self {
            Request::Reset => code::RESET,
            Request::SetMode(_) => code::SET_MODE,
            Request::RequestScan => code::REQUEST_SCAN,
            Request::RequestStatus => code::REQUEST_STATUS,
            Request::RequestErrors => code::REQUEST_ERRORS,
            Request::RequestOperatingData => code::REQUEST_OPERATING_DATA,
            Request::RequestType => code::REQUEST_TYPE,
            Request::SetVariant { .. } => code::SET_VARIANT,
            Request::RequestConfig => code::REQUEST_CONFIG,
            Request::WriteConfig(_) => code::WRITE_CONFIG,
            Request::Other { code, .. } => *code,
        }
    }

    /// The reply code that answers this request. Quirk: reset is answered
    /// by `91`, not `90`; `90` is the later power-on telegram.
    pub fn reply_code(&self) -> u8 {
        match self {
            Request::Reset => code::RESET_ACK,
            other => code::reply_to(other.code()),
        }
    }

    /// The bytes LEN counts: command code and parameters.
    pub fn payload(&self) -> Vec<u8> {
        let mut out = vec![self.code()];
        match self {
            Request::SetMode(m) => m.encode_data(&mut out),
            Request::RequestScan => out.push(0x01),
            Request::RequestOperatingData => out.extend_from_slice(&[0x00, 0x00]),
            Request::SetVariant {
                raw_angle_deg,
                raw_resolution_cdeg,
            } => push_le(&mut out, &[*raw_angle_deg, *raw_resolution_cdeg]),
            Request::WriteConfig(c) => out.extend_from_slice(c.raw()),
            Request::Other { raw_data, .. } => out.extend_from_slice(raw_data),
            Request::Reset
            | Request::RequestStatus
            | Request::RequestErrors
            | Request::RequestType
            | Request::RequestConfig => {}
        }
        out
    }

    /// The framed telegram (address 0x00).
    pub fn to_telegram(&self) -> Result<Telegram, FrameError> {
        Telegram::new(HOST_ADDRESS, &self.payload())
    }

    /// The bytes to write to the line.
    pub fn to_bytes(&self) -> Result<Vec<u8>, FrameError> {
        Ok(self.to_telegram()?.to_bytes())
    }

    /// Decodes a host telegram (the mock's side).
    pub fn decode(t: &Telegram) -> Result<Request, MessageError> {
        if t.address() != HOST_ADDRESS {
            return Err(MessageError::Address {
                expected: HOST_ADDRESS,
                found: t.address(),
            });
        }
        Request::decode_payload(t.payload())
    }

    /// Decodes the bytes LEN counts.
    pub fn decode_payload(payload: &[u8]) -> Result<Request, MessageError> {
        let (&cmd, data) = payload.split_first().ok_or(MessageError::Empty)?;
        // A command without parameters must come without data.
        let bare = |what, r| expect_len(what, data, 0, REQUEST_EXTRA).map(|()| r);
        let r = match cmd {
            code::RESET => bare("reset 10", Request::Reset)?,
            code::SET_MODE => Request::SetMode(OperatingMode::decode_data(data)?),
            code::REQUEST_SCAN if data == [0x01] => Request::RequestScan,
            code::REQUEST_STATUS => bare("request status 31", Request::RequestStatus)?,
            code::REQUEST_ERRORS => bare("request errors 32", Request::RequestErrors)?,
            code::REQUEST_OPERATING_DATA => {
                // Quirk: GearBox sends two zero bytes; accept the bare form too.
                if !data.is_empty() {
                    expect_len("request operating data 35", data, 2, REQUEST_EXTRA)?;
                }
                Request::RequestOperatingData
            }
            code::REQUEST_TYPE => bare("request type 3A", Request::RequestType)?,
            code::SET_VARIANT => {
                expect_len("set variant 3B", data, 4, REQUEST_EXTRA)?;
                Request::SetVariant {
                    raw_angle_deg: u16::from_le_bytes([data[0], data[1]]),
                    raw_resolution_cdeg: u16::from_le_bytes([data[2], data[3]]),
                }
            }
            code::REQUEST_CONFIG => bare("request configuration 74", Request::RequestConfig)?,
            code::WRITE_CONFIG => Request::WriteConfig(LmsConfig::from_raw(data)?),
            _ => Request::Other {
                code: cmd,
                raw_data: data.to_vec(),
            },
        };
        Ok(r)
    }
}

// ---------------------------------------------------------------------------
// LMS -> host

/// The content of an LMS telegram, without its status byte.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ReplyBody {
    /// `90`: sent unprompted after power-up or reset; text of unknown layout.
    PowerOn {
        /// The text, as sent.
        raw_text: Vec<u8>,
    },
    /// `91`: reset accepted.
    ResetAck,
    /// `92`: command refused (a telegram, unlike the NAK byte).
    IncorrectCommand {
        /// Whatever data followed the code.
        raw_data: Vec<u8>,
    },
    /// `A0`: answer to any `20` request.
    ModeChanged(ModeResult),
    /// `B0`.
    MeasuredValues(MeasuredValues),
    /// `B6`, `B7`, `BF` (modes 26, 27, 28): the reduction's parameters,
    /// then values laid out as in `B0`.
    Reduced {
        /// What was reduced, and how (it fixes the reply code).
        reduction: Reduction,
        /// The values (means, or the range's beams).
        values: MeasuredValues,
    },
    /// `B1`.
    Status(StatusBlock),
    /// `B2`: the error log.
    Errors(Vec<ErrorEntry>),
    /// `B5`. Quirk: GearBox doubles the first word to get hours; why is
    /// unknown, so it stays raw.
    OperatingData {
        /// Operating time counter, raw.
        raw_operating_time: u16,
        /// Power-on counter.
        raw_switch_ons: u16,
    },
    /// `BA`: type string such as `LMS291;S05…`.
    DeviceType {
        /// The ASCII text, as sent.
        raw_text: Vec<u8>,
    },
    /// `BB`: variant accepted (01) or refused (00), with the echo.
    Variant {
        /// The ok byte was 01.
        accepted: bool,
        /// Field of view echoed, degrees.
        raw_angle_deg: u16,
        /// Resolution echoed, hundredths of a degree.
        raw_resolution_cdeg: u16,
    },
    /// `F4`.
    Config(LmsConfig),
    /// `F7`: configuration written (01) or refused, with the echo.
    ConfigWritten {
        /// The ok byte was 01.
        accepted: bool,
        /// The block echoed.
        config: LmsConfig,
    },
    /// Any other reply code with its data.
    Other {
        /// The reply code.
        code: u8,
        /// The data after it, as sent.
        raw_data: Vec<u8>,
    },
}

/// A telegram from the LMS: body plus trailing status byte.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Reply {
    /// What the telegram says.
    pub body: ReplyBody,
    /// The status byte it ends with.
    pub status: DeviceStatus,
}

impl ReplyBody {
    /// True for the telegrams that carry range values (`B0`, `B6`, `B7`,
    /// `BF`).
    pub fn is_scan(&self) -> bool {
        matches!(
            self,
            ReplyBody::MeasuredValues(_) | ReplyBody::Reduced { .. }
        )
    }

    /// The scan a measurement telegram carries, placed in angle: a complete
    /// or partial scan for `B0`, a complete one for `B6`, the subrange's
    /// beams for `B7` and `BF`. `None` for any other telegram.
    pub fn to_laser_scan(
        &self,
        ctx: &ScanContext,
        stamp: Stamp,
    ) -> Option<Result<LaserScan, MessageError>> {
        Some(match self {
            ReplyBody::MeasuredValues(m) => m.to_laser_scan(ctx, stamp),
            ReplyBody::Reduced { reduction, values } => match reduction.range() {
                None => values.to_laser_scan(ctx, stamp),
                Some((first, last)) => values.to_subrange_scan(ctx, first, last, stamp),
            },
            _ => return None,
        })
    }

    /// The reply code.
    pub fn code(&self) -> u8 {
        match self {
            ReplyBody::PowerOn { .. } => code::POWER_ON,
            ReplyBody::ResetAck => code::RESET_ACK,
            ReplyBody::IncorrectCommand { .. } => code::INCORRECT_COMMAND,
            ReplyBody::ModeChanged(_) => code::MODE_CHANGED,
            ReplyBody::MeasuredValues(_) => code::MEASURED_VALUES,
            ReplyBody::Reduced { reduction, .. } => reduction.reply_code(),
            ReplyBody::Status(_) => code::STATUS,
            ReplyBody::Errors(_) => code::ERRORS,
            ReplyBody::OperatingData { .. } => code::OPERATING_DATA,
            ReplyBody::DeviceType { .. } => code::DEVICE_TYPE,
            ReplyBody::Variant { .. } => code::VARIANT,
            ReplyBody::Config(_) => code::CONFIG,
            ReplyBody::ConfigWritten { .. } => code::CONFIG_WRITTEN,
            ReplyBody::Other { code, .. } => *code,
        }
    }

    fn encode_data(&self, out: &mut Vec<u8>) {
        match self {
            ReplyBody::PowerOn { raw_text } | ReplyBody::DeviceType { raw_text } => {
                out.extend_from_slice(raw_text)
            }
            ReplyBody::ResetAck => {}
            ReplyBody::IncorrectCommand { raw_data } | ReplyBody::Other { raw_data, .. } => {
                out.extend_from_slice(raw_data)
            }
            ReplyBody::ModeChanged(r) => out.push(r.raw()),
            ReplyBody::MeasuredValues(m) => m.encode_data(out),
            ReplyBody::Reduced { reduction, values } => {
                reduction.encode(out);
                values.encode_data(out);
            }
            ReplyBody::Status(s) => out.extend_from_slice(s.raw()),
            ReplyBody::Errors(list) => {
                for e in list {
                    out.push(e.raw_type);
                    out.push(e.raw_code);
                }
            }
            ReplyBody::OperatingData {
                raw_operating_time,
                raw_switch_ons,
            } => push_le(out, &[*raw_operating_time, *raw_switch_ons]),
            ReplyBody::Variant {
                accepted,
                raw_angle_deg,
                raw_resolution_cdeg,
            } => {
                out.push(u8::from(*accepted));
                push_le(out, &[*raw_angle_deg, *raw_resolution_cdeg]);
            }
            ReplyBody::Config(c) => out.extend_from_slice(c.raw()),
            ReplyBody::ConfigWritten { accepted, config } => {
                out.push(u8::from(*accepted));
                out.extend_from_slice(config.raw());
            }
        }
    }

    fn decode_data(code: u8, data: &[u8]) -> Result<ReplyBody, MessageError> {
        let b = match code {
            code::POWER_ON => ReplyBody::PowerOn {
                raw_text: data.to_vec(),
            },
            code::RESET_ACK => {
                expect_len("reset reply 91", data, 0, REPLY_EXTRA)?;
                ReplyBody::ResetAck
            }
            code::INCORRECT_COMMAND => ReplyBody::IncorrectCommand {
                raw_data: data.to_vec(),
            },
            code::MODE_CHANGED => {
                expect_len("mode reply A0", data, 1, REPLY_EXTRA)?;
                ReplyBody::ModeChanged(ModeResult::from_raw(data[0]))
            }
            code::MEASURED_VALUES => ReplyBody::MeasuredValues(MeasuredValues::decode_data(data)?),
            code::MEAN_VALUES | code::SUBRANGE | code::MEAN_SUBRANGE => {
                let mode = Reduction::mode_code_of_reply(code).unwrap_or(0x26);
                let head = Reduction::params_len_of(mode);
                let reduction = Reduction::decode(mode, data).ok_or(MessageError::TooShort {
                    what: "mean or subrange values B6/B7/BF",
                    needed: head + 4,
                    got: data.len() + 2,
                })?;
                ReplyBody::Reduced {
                    reduction,
                    values: MeasuredValues::decode_data(&data[head..])?,
                }
            }
            code::STATUS => ReplyBody::Status(StatusBlock::from_raw(data)?),
            code::ERRORS => {
                if !data.len().is_multiple_of(2) {
                    return Err(MessageError::WrongLength {
                        what: "error log B2 (pairs)",
                        expected: data.len() + 1 + 2,
                        got: data.len() + 2,
                    });
                }
                ReplyBody::Errors(
                    data.chunks_exact(2)
                        .map(|c| ErrorEntry {
                            raw_type: c[0],
                            raw_code: c[1],
                        })
                        .collect(),
                )
            }
            code::OPERATING_DATA => {
                expect_len("operating data B5", data, 4, REPLY_EXTRA)?;
                ReplyBody::OperatingData {
                    raw_operating_time: u16::from_le_bytes([data[0], data[1]]),
                    raw_switch_ons: u16::from_le_bytes([data[2], data[3]]),
                }
            }
            code::DEVICE_TYPE => ReplyBody::DeviceType {
                raw_text: data.to_vec(),
            },
            code::VARIANT => {
                expect_len("variant reply BB", data, 5, REPLY_EXTRA)?;
                ReplyBody::Variant {
                    accepted: data[0] == 1,
                    raw_angle_deg: u16::from_le_bytes([data[1], data[2]]),
                    raw_resolution_cdeg: u16::from_le_bytes([data[3], data[4]]),
                }
            }
            code::CONFIG => ReplyBody::Config(LmsConfig::from_raw(data)?),
            code::CONFIG_WRITTEN => {
                let (&ok, rest) = data.split_first().ok_or(MessageError::TooShort {
                    what: "configuration reply F7",
                    needed: 3 + CONFIG_LEN_LEGACY,
                    got: 2,
                })?;
                ReplyBody::ConfigWritten {
                    accepted: ok == 1,
                    config: LmsConfig::from_raw(rest)?,
                }
            }
            _ => ReplyBody::Other {
                code,
                raw_data: data.to_vec(),
            },
        };
        Ok(b)
    }
}

impl Reply {
    /// A reply with the healthy status byte 0x10.
    pub fn ok(body: ReplyBody) -> Reply {
        Reply {
            body,
            status: DeviceStatus::OK,
        }
    }

    /// The reply code.
    pub fn code(&self) -> u8 {
        self.body.code()
    }

    /// The bytes LEN counts: reply code, data, status.
    pub fn payload(&self) -> Vec<u8> {
        let mut out = vec![self.body.code()];
        self.body.encode_data(&mut out);
        out.push(self.status.0);
        out
    }

    /// The framed telegram from the LMS with device address `unit`.
    pub fn to_telegram(&self, unit: u8) -> Result<Telegram, FrameError> {
        Telegram::new(reply_address(unit), &self.payload())
    }

    /// The bytes the LMS with device address `unit` writes to the line.
    pub fn to_bytes(&self, unit: u8) -> Result<Vec<u8>, FrameError> {
        Ok(self.to_telegram(unit)?.to_bytes())
    }

    /// Decodes an LMS telegram (the driver's side).
    pub fn decode(t: &Telegram) -> Result<Reply, MessageError> {
        if t.address() & 0x80 == 0 {
            return Err(MessageError::Address {
                expected: reply_address(0),
                found: t.address(),
            });
        }
        Reply::decode_payload(t.payload())
    }

    /// Decodes the bytes LEN counts (code, data, status).
    pub fn decode_payload(payload: &[u8]) -> Result<Reply, MessageError> {
        let [code, data @ .., status] = payload else {
            return Err(MessageError::TooShort {
                what: "reply",
                needed: 2,
                got: payload.len(),
            });
        };
        Ok(Reply {
            body: ReplyBody::decode_data(*code, data)?,
            status: DeviceStatus(*status),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mode_strategy() -> impl Strategy<Value = OperatingMode> {
        prop_oneof![
            any::<[u8; 8]>().prop_map(|password| OperatingMode::Installation { password }),
            Just(OperatingMode::Diagnostic),
            Just(OperatingMode::ContinuousAll),
            Just(OperatingMode::MonitorOnRequest),
            Just(OperatingMode::ContinuousPartial),
            proptest::sample::select(BaudRate::ALL.to_vec()).prop_map(OperatingMode::SetBaud),
            reduction_strategy().prop_map(OperatingMode::Reduced),
            (
                any::<u8>().prop_filter("named mode", |m| {
                    !matches!(
                        m,
                        0x00 | 0x10
                            | 0x24
                            | 0x25
                            | 0x26
                            | 0x27
                            | 0x28
                            | 0x2A
                            | 0x40
                            | 0x41
                            | 0x42
                            | 0x48
                    )
                }),
                proptest::collection::vec(any::<u8>(), 0..10)
            )
                .prop_map(|(raw_mode, raw_params)| OperatingMode::Other {
                    raw_mode,
                    raw_params
                }),
        ]
    }

    fn reduction_strategy() -> impl Strategy<Value = Reduction> {
        prop_oneof![
            any::<u8>().prop_map(|samples| Reduction::Mean { samples }),
            any::<(u16, u16)>().prop_map(|(first, last)| Reduction::Subrange { first, last }),
            any::<(u8, u16, u16)>().prop_map(|(samples, first, last)| {
                Reduction::MeanSubrange {
                    samples,
                    first,
                    last,
                }
            }),
        ]
    }

    fn config_strategy() -> impl Strategy<Value = LmsConfig> {
        prop_oneof![
            proptest::collection::vec(any::<u8>(), CONFIG_LEN),
            proptest::collection::vec(any::<u8>(), CONFIG_LEN_LEGACY),
        ]
        .prop_map(|raw| LmsConfig { raw })
    }

    fn request_strategy() -> impl Strategy<Value = Request> {
        prop_oneof![
            Just(Request::Reset),
            mode_strategy().prop_map(Request::SetMode),
            Just(Request::RequestScan),
            Just(Request::RequestStatus),
            Just(Request::RequestErrors),
            Just(Request::RequestOperatingData),
            Just(Request::RequestType),
            (any::<u16>(), any::<u16>()).prop_map(|(a, r)| Request::SetVariant {
                raw_angle_deg: a,
                raw_resolution_cdeg: r
            }),
            Just(Request::RequestConfig),
            config_strategy().prop_map(Request::WriteConfig),
            (
                any::<u8>().prop_filter("named command", |c| {
                    !matches!(
                        c,
                        0x10 | 0x20 | 0x30 | 0x31 | 0x32 | 0x35 | 0x3A | 0x3B | 0x74 | 0x77
                    )
                }),
                proptest::collection::vec(any::<u8>(), 0..20)
            )
                .prop_map(|(code, raw_data)| Request::Other { code, raw_data }),
        ]
    }

    /// Up to `max_values` values: 403 fill a `B0`, 400 leave room for the
    /// headers of `B6`, `B7` and `BF`.
    fn measured_strategy_max(max_values: usize) -> impl Strategy<Value = MeasuredValues> {
        (
            any::<bool>(),
            0u8..4,
            0u8..4,
            proptest::collection::vec(any::<u16>(), 0..=max_values),
            proptest::option::of(any::<(u8, u8)>()),
        )
            .prop_map(|(partial, partial_index, raw_unit_bits, raw_values, ix)| {
                MeasuredValues {
                    partial,
                    partial_index,
                    raw_unit_bits,
                    raw_values,
                    indices: ix.map(|(scan, telegram)| RealTimeIndices { scan, telegram }),
                }
            })
    }

    fn measured_strategy() -> impl Strategy<Value = MeasuredValues> {
        measured_strategy_max(403)
    }

    fn body_strategy() -> impl Strategy<Value = ReplyBody> {
        let text = || proptest::collection::vec(any::<u8>(), 0..30);
        prop_oneof![
            text().prop_map(|raw_text| ReplyBody::PowerOn { raw_text }),
            Just(ReplyBody::ResetAck),
            text().prop_map(|raw_data| ReplyBody::IncorrectCommand { raw_data }),
            any::<u8>().prop_map(|r| ReplyBody::ModeChanged(ModeResult::from_raw(r))),
            measured_strategy().prop_map(ReplyBody::MeasuredValues),
            (reduction_strategy(), measured_strategy_max(400))
                .prop_map(|(reduction, values)| ReplyBody::Reduced { reduction, values }),
            proptest::collection::vec(any::<u8>(), STATUS_MIN_LEN..=STATUS_LEN)
                .prop_map(|raw| ReplyBody::Status(StatusBlock { raw })),
            proptest::collection::vec(any::<(u8, u8)>(), 0..20).prop_map(|v| ReplyBody::Errors(
                v.into_iter()
                    .map(|(raw_type, raw_code)| ErrorEntry { raw_type, raw_code })
                    .collect()
            )),
            any::<(u16, u16)>().prop_map(|(a, b)| ReplyBody::OperatingData {
                raw_operating_time: a,
                raw_switch_ons: b
            }),
            text().prop_map(|raw_text| ReplyBody::DeviceType { raw_text }),
            (any::<bool>(), any::<u16>(), any::<u16>()).prop_map(|(accepted, a, r)| {
                ReplyBody::Variant {
                    accepted,
                    raw_angle_deg: a,
                    raw_resolution_cdeg: r,
                }
            }),
            config_strategy().prop_map(ReplyBody::Config),
            (any::<bool>(), config_strategy())
                .prop_map(|(accepted, config)| ReplyBody::ConfigWritten { accepted, config }),
        ]
    }

    #[test]
    fn mode_result_round_trips_every_byte() {
        for r in 0..=255u8 {
            assert_eq!(ModeResult::from_raw(r).raw(), r);
        }
    }

    #[test]
    fn measuring_mode_round_trips_every_byte() {
        for r in 0..=255u8 {
            assert_eq!(MeasuringMode::from_raw(r).raw(), r);
        }
    }

    #[test]
    fn variant_180_quarter_is_refused() {
        assert!(ScanVariant::new(FieldOfView::Deg180, AngularResolution::Deg0_25).is_none());
        assert!(ScanVariant::from_raw(180, 25).is_none());
        assert!(ScanVariant::from_raw(100, 25).is_some());
    }

    #[test]
    fn special_codes_in_14_bit_mode_follow_the_13_bit_pattern() {
        let m = MeasuringMode::R14FieldsAb;
        let v = m.decode_value(0x3FFE).expect("range mode");
        assert_eq!(v.status, BeamStatus::Dazzled);
        let v = m.decode_value(0x3FF6 | 0x8000).expect("range mode");
        assert_eq!(
            (v.status, v.raw_distance, v.raw_flags),
            (BeamStatus::Valid, 0x3FF6, 2)
        );
    }

    #[test]
    fn reflectivity_mode_cannot_become_a_scan() {
        let m = MeasuredValues {
            partial: false,
            partial_index: 0,
            raw_unit_bits: 1,
            raw_values: vec![0; 181],
            indices: None,
        };
        let ctx = ScanContext {
            variant: ScanVariant::from_raw(180, 100).expect("variant"),
            measuring_mode: MeasuringMode::Reflectivity,
            mount: Pose2::IDENTITY,
        };
        assert_eq!(
            m.to_laser_scan(&ctx, Stamp::ZERO),
            Err(MessageError::UnsupportedMeasuringMode { raw_mode: 0x3F })
        );
    }

    #[test]
    fn device_status_text_names_every_problem() {
        let s = DeviceStatus(0x92).to_string();
        assert!(
            s.contains("warning") && s.contains("polluted") && s.contains("0x92"),
            "{s}"
        );
        assert!(DeviceStatus::OK.is_healthy());
        assert!(DeviceStatus(0x13).is_error());
    }

    proptest! {
        #[test]
        fn request_round_trips(r in request_strategy()) {
            let bytes = r.to_bytes().expect("fits");
            let t = crate::lms2xx::frame::decode_telegram(
                &bytes, crate::lms2xx::frame::Direction::ToDevice, HOST_ADDRESS).expect("frame");
            prop_assert_eq!(Request::decode(&t).expect("decode"), r);
        }

        #[test]
        fn reply_round_trips(body in body_strategy(), status in any::<u8>(), unit in 0u8..0x7F) {
            let reply = Reply { body, status: DeviceStatus(status) };
            let bytes = reply.to_bytes(unit).expect("fits");
            let t = crate::lms2xx::frame::decode_telegram(
                &bytes, crate::lms2xx::frame::Direction::ToHost, reply_address(unit))
                .expect("frame");
            prop_assert_eq!(Reply::decode(&t).expect("decode"), reply);
        }

        #[test]
        fn decoding_arbitrary_payloads_never_panics(p in proptest::collection::vec(any::<u8>(), 0..900)) {
            let _ = Reply::decode_payload(&p);
            let _ = Request::decode_payload(&p);
        }

        #[test]
        fn scan_conversion_never_clamps_invalid_beams(
            raw in proptest::collection::vec(any::<u16>(), 181),
            mode in proptest::sample::select(vec![0u8, 1, 2, 3, 4, 5, 6, 0x0F]),
            mm in any::<bool>(),
        ) {
            let m = MeasuredValues {
                partial: false, partial_index: 0, raw_unit_bits: u8::from(mm),
                raw_values: raw, indices: None,
            };
            let ctx = ScanContext {
                variant: ScanVariant::from_raw(180, 100).expect("variant"),
                measuring_mode: MeasuringMode::from_raw(mode),
                mount: Pose2::IDENTITY,
            };
            let s = m.to_laser_scan(&ctx, Stamp::ZERO).expect("scan");
            prop_assert_eq!(s.len(), 181);
            for (r, st) in s.ranges_m.iter().zip(&s.status) {
                match st {
                    BeamStatus::Valid => prop_assert!(*r >= 0.0 && *r <= s.max_range_m),
                    BeamStatus::NoReturn => prop_assert_eq!(*r, s.max_range_m),
                    _ => prop_assert!(r.is_nan()),
                }
            }
        }
    }
}
