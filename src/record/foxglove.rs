//! The run's data as Foxglove messages: JSON encoded, with JSON schemas
//! named after Foxglove's published ones, so Foxglove's panels show them
//! with no set-up (in an MCAP file and on the live view alike).
//!
//! Owns the channel table ([`CHANNELS`]: topic, schema name, schema text),
//! the frame tree (`map` → `odom` → `base_link` → `laser`) and the
//! encoding of each message. Pure: bytes in, bytes out, no I/O, no clock.
//!
//! The layouts follow Foxglove's schemas `foxglove.LaserScan`,
//! `foxglove.PoseInFrame`, `foxglove.FrameTransforms` and `foxglove.Grid`
//! (times as `{sec, nsec}`, bytes as base64 strings, the JSON form those
//! schemas take); the sonar sweep has no Foxglove schema and gets its own,
//! `fusemap.SonarSweep`. Grids carry one `int8` field per cell in the ROS
//! map convention: −1 unknown, 0–100 the occupancy probability in percent.

use serde::Serialize;

use crate::hal::sample::{BeamStatus, LaserScan, Odometry, Pose2, SonarStatus, SonarSweep};
use crate::mapping::grid::{probability_of, CellIndex, UNITS_PER_NAT};
use crate::mapping::OccupancyGrid;

/// The frames.
pub const MAP_FRAME: &str = "map";
pub const ODOM_FRAME: &str = "odom";
pub const BASE_FRAME: &str = "base_link";
pub const LASER_FRAME: &str = "laser";

/// One channel: where it is published and what its messages are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChannelInfo {
    pub topic: &'static str,
    pub schema_name: &'static str,
    /// A JSON schema (draft 07) of the message.
    pub schema: &'static str,
}

/// Index into [`CHANNELS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Channel {
    Scan = 0,
    Sonar = 1,
    Odometry = 2,
    Pose = 3,
    /// `map` → `odom` and `base_link` → `laser`, at each scan.
    Transforms = 4,
    LaserMap = 5,
    FusedMap = 6,
    /// `odom` → `base_link`, at each odometry report (its own channel, so
    /// each channel's times only go forward: scans are mapped once the
    /// odometry after them has arrived).
    OdomTransform = 7,
}

impl Channel {
    pub fn info(self) -> &'static ChannelInfo {
        &CHANNELS[self as usize]
    }
}

macro_rules! vec3 {
    () => {
        r#"{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}}"#
    };
}
macro_rules! quat {
    () => {
        r#"{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}"#
    };
}
macro_rules! time {
    () => {
        r#"{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}}"#
    };
}
macro_rules! pose {
    () => {
        concat!(
            r#"{"type":"object","properties":{"position":"#,
            vec3!(),
            r#","orientation":"#,
            quat!(),
            "}}"
        )
    };
}
macro_rules! transform {
    () => {
        concat!(
            r#"{"type":"object","properties":{"timestamp":"#,
            time!(),
            r#","parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"translation":"#,
            vec3!(),
            r#","rotation":"#,
            quat!(),
            "}}"
        )
    };
}

/// Every channel, in [`Channel`] order.
pub const CHANNELS: [ChannelInfo; 8] = [
    ChannelInfo {
        topic: "/scan",
        schema_name: "foxglove.LaserScan",
        schema: concat!(
            r#"{"title":"foxglove.LaserScan","type":"object","properties":{"timestamp":"#,
            time!(),
            r#","frame_id":{"type":"string"},"pose":"#,
            pose!(),
            r#","start_angle":{"type":"number"},"end_angle":{"type":"number"},"ranges":{"type":"array","items":{"type":"number"}},"intensities":{"type":"array","items":{"type":"number"}}}}"#
        ),
    },
    ChannelInfo {
        topic: "/sonar",
        schema_name: "fusemap.SonarSweep",
        schema: concat!(
            r#"{"title":"fusemap.SonarSweep","description":"One sonar sweep: each reading with its own time, its range, whether an echo came back, the transducer's pose in base_link and, when odometry covered it, in odom","type":"object","properties":{"timestamp":"#,
            time!(),
            r#","frame_id":{"type":"string"},"readings":{"type":"array","items":{"type":"object","properties":{"timestamp":"#,
            time!(),
            r#","index":{"type":"integer"},"range":{"type":"number"},"echo":{"type":"boolean"},"mount":"#,
            pose!(),
            r#","pose":{"oneOf":[{"type":"null"},"#,
            pose!(),
            r#"]}}}}}}"#
        ),
    },
    ChannelInfo {
        topic: "/odom",
        schema_name: "foxglove.PoseInFrame",
        schema: POSE_IN_FRAME_SCHEMA,
    },
    ChannelInfo {
        topic: "/pose",
        schema_name: "foxglove.PoseInFrame",
        schema: POSE_IN_FRAME_SCHEMA,
    },
    ChannelInfo {
        topic: "/tf",
        schema_name: "foxglove.FrameTransforms",
        schema: TRANSFORMS_SCHEMA,
    },
    ChannelInfo {
        topic: "/map/laser",
        schema_name: "foxglove.Grid",
        schema: GRID_SCHEMA,
    },
    ChannelInfo {
        topic: "/map/fused",
        schema_name: "foxglove.Grid",
        schema: GRID_SCHEMA,
    },
    ChannelInfo {
        topic: "/tf/odom",
        schema_name: "foxglove.FrameTransforms",
        schema: TRANSFORMS_SCHEMA,
    },
];

const POSE_IN_FRAME_SCHEMA: &str = concat!(
    r#"{"title":"foxglove.PoseInFrame","type":"object","properties":{"timestamp":"#,
    time!(),
    r#","frame_id":{"type":"string"},"pose":"#,
    pose!(),
    "}}"
);

const TRANSFORMS_SCHEMA: &str = concat!(
    r#"{"title":"foxglove.FrameTransforms","type":"object","properties":{"transforms":{"type":"array","items":"#,
    transform!(),
    "}}}"
);

const GRID_SCHEMA: &str = concat!(
    r#"{"title":"foxglove.Grid","type":"object","properties":{"timestamp":"#,
    time!(),
    r#","frame_id":{"type":"string"},"pose":"#,
    pose!(),
    r#","column_count":{"type":"integer","minimum":0},"cell_size":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"}}},"row_stride":{"type":"integer","minimum":0},"cell_stride":{"type":"integer","minimum":0},"fields":{"type":"array","items":{"type":"object","properties":{"name":{"type":"string"},"offset":{"type":"integer","minimum":0},"type":{"type":"integer","description":"NumericType: 1 UINT8, 2 INT8, 3 UINT16, 4 INT16, 5 UINT32, 6 INT32, 7 FLOAT32, 8 FLOAT64"}}}},"data":{"type":"string","contentEncoding":"base64"}}}"#
);

/// A time as Foxglove writes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Time {
    pub sec: u32,
    pub nsec: u32,
}

impl Time {
    /// From nanoseconds since the epoch (negative: zero; past 2106: the
    /// largest time).
    pub fn from_ns(ns: u64) -> Time {
        let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
        Time {
            sec,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[derive(Clone, Copy, Debug, Serialize)]
struct Vec3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Clone, Copy, Debug, Serialize)]
struct Quat {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Clone, Copy, Debug, Serialize)]
struct Pose3 {
    position: Vec3,
    orientation: Quat,
}

fn yaw(theta: f64) -> Quat {
    let (s, c) = (0.5 * theta).sin_cos();
    Quat {
        x: 0.0,
        y: 0.0,
        z: s,
        w: c,
    }
}

fn pose3(p: &Pose2) -> Pose3 {
    Pose3 {
        position: Vec3 {
            x: p.x_m,
            y: p.y_m,
            z: 0.0,
        },
        orientation: yaw(p.theta_rad),
    }
}

fn to_json<T: Serialize>(v: &T) -> Vec<u8> {
    // Our own structs of numbers and strings always serialise.
    serde_json::to_vec(v).unwrap_or_default()
}

#[derive(Serialize)]
struct LaserScanMsg<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: Pose3,
    start_angle: f64,
    end_angle: f64,
    ranges: Vec<f32>,
    intensities: Vec<f32>,
}

/// `foxglove.LaserScan` in the laser's frame. Beams without a return or
/// with an error have range 0 (JSON has no NaN); the intensity says which:
/// 1 a return, 0 none, −1 an error or dazzle.
pub fn laser_scan(t: Time, scan: &LaserScan) -> Vec<u8> {
    let n = scan.ranges_m.len();
    let mut ranges = Vec::with_capacity(n);
    let mut intensities = Vec::with_capacity(n);
    for (i, &r) in scan.ranges_m.iter().enumerate() {
        match scan.status.get(i) {
            Some(BeamStatus::Valid) if r.is_finite() => {
                ranges.push(r);
                intensities.push(1.0);
            }
            Some(BeamStatus::NoReturn) => {
                ranges.push(0.0);
                intensities.push(0.0);
            }
            _ => {
                ranges.push(0.0);
                intensities.push(-1.0);
            }
        }
    }
    to_json(&LaserScanMsg {
        timestamp: t,
        frame_id: LASER_FRAME,
        pose: pose3(&Pose2::IDENTITY),
        start_angle: scan.angle_min_rad,
        end_angle: scan.angle_min_rad + scan.angle_increment_rad * n.saturating_sub(1) as f64,
        ranges,
        intensities,
    })
}

#[derive(Serialize)]
struct PoseInFrameMsg<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: Pose3,
}

/// `foxglove.PoseInFrame`: `pose` in `frame`.
pub fn pose_in_frame(t: Time, frame: &str, pose: &Pose2) -> Vec<u8> {
    to_json(&PoseInFrameMsg {
        timestamp: t,
        frame_id: frame,
        pose: pose3(pose),
    })
}

#[derive(Serialize)]
struct TransformMsg<'a> {
    timestamp: Time,
    parent_frame_id: &'a str,
    child_frame_id: &'a str,
    translation: Vec3,
    rotation: Quat,
}

#[derive(Serialize)]
struct TransformsMsg<'a> {
    transforms: Vec<TransformMsg<'a>>,
}

/// `foxglove.FrameTransforms`: each `(parent, child, child in parent)`.
pub fn transforms(t: Time, tf: &[(&str, &str, Pose2)]) -> Vec<u8> {
    to_json(&TransformsMsg {
        transforms: tf
            .iter()
            .map(|(parent, child, p)| TransformMsg {
                timestamp: t,
                parent_frame_id: parent,
                child_frame_id: child,
                translation: Vec3 {
                    x: p.x_m,
                    y: p.y_m,
                    z: 0.0,
                },
                rotation: yaw(p.theta_rad),
            })
            .collect(),
    })
}

/// The odometry's transform, `odom` → `base_link`.
pub fn odometry_transform(t: Time, o: &Odometry) -> Vec<u8> {
    transforms(t, &[(ODOM_FRAME, BASE_FRAME, o.pose)])
}

#[derive(Serialize)]
struct SonarReadingMsg {
    timestamp: Time,
    index: u8,
    range: f32,
    echo: bool,
    mount: Pose3,
    pose: Option<Pose3>,
}

#[derive(Serialize)]
struct SonarSweepMsg<'a> {
    timestamp: Time,
    frame_id: &'a str,
    readings: Vec<SonarReadingMsg>,
}

/// `fusemap.SonarSweep`; `time_of` turns a stamp into a message time,
/// `odom[i]` is reading i's odometry pose (the robot in `odom`).
pub fn sonar_sweep(
    t: Time,
    sweep: &SonarSweep,
    odom: &[Option<Pose2>],
    time_of: impl Fn(crate::hal::sample::Stamp) -> Time,
) -> Vec<u8> {
    to_json(&SonarSweepMsg {
        timestamp: t,
        frame_id: ODOM_FRAME,
        readings: sweep
            .readings
            .iter()
            .enumerate()
            .map(|(i, r)| SonarReadingMsg {
                timestamp: time_of(r.stamp),
                index: r.index,
                range: if r.range_m.is_finite() {
                    r.range_m
                } else {
                    0.0
                },
                echo: r.status == SonarStatus::Echo,
                mount: pose3(&r.mount),
                pose: odom
                    .get(i)
                    .copied()
                    .flatten()
                    .map(|p| pose3(&p.compose(&r.mount))),
            })
            .collect(),
    })
}

#[derive(Serialize)]
struct CellSize {
    x: f64,
    y: f64,
}

#[derive(Serialize)]
struct Field {
    name: &'static str,
    offset: u32,
    #[serde(rename = "type")]
    kind: u8,
}

#[derive(Serialize)]
struct GridMsg<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: Pose3,
    column_count: u32,
    cell_size: CellSize,
    row_stride: u32,
    cell_stride: u32,
    fields: [Field; 1],
    data: String,
}

/// Foxglove's NumericType for a signed byte.
const INT8: u8 = 2;

/// Occupancy in percent for every log-odds value a cell can hold, so a map
/// of a million cells costs no million exponentials.
pub struct PercentTable(Vec<i8>);

impl PercentTable {
    pub fn new() -> PercentTable {
        PercentTable(
            (0..=u16::MAX)
                .map(|u| {
                    let nats = f64::from(u as i16) / UNITS_PER_NAT;
                    (probability_of(nats) * 100.0).round() as i8
                })
                .collect(),
        )
    }

    fn percent(&self, units: i16) -> i8 {
        self.0.get(units as u16 as usize).copied().unwrap_or(-1)
    }
}

impl Default for PercentTable {
    fn default() -> Self {
        PercentTable::new()
    }
}

/// `foxglove.Grid` of `grid`'s known cells in the `map` frame, at most
/// `max_cells` cells: a larger map is shown coarser (each cell of the
/// message the most occupied of the block it covers). `None` for a grid
/// that knows nothing yet.
pub fn grid(
    t: Time,
    grid: &OccupancyGrid,
    max_cells: usize,
    table: &PercentTable,
) -> Option<Vec<u8>> {
    let b = grid.bounds()?;
    let (w, h) = (b.width(), b.height());
    let mut k = 1usize;
    while w.div_ceil(k).saturating_mul(h.div_ceil(k)) > max_cells.max(1) {
        k += 1;
    }
    let (cw, ch) = (w.div_ceil(k), h.div_ceil(k));
    let mut cells = vec![-1i8; cw * ch];
    grid.for_each_known(|c: CellIndex, units| {
        let x = (c.ix - b.min.ix) as usize / k;
        let y = (c.iy - b.min.iy) as usize / k;
        if let Some(v) = cells.get_mut(y * cw + x) {
            *v = (*v).max(table.percent(units));
        }
    });
    let cs = grid.cell_size_m();
    let origin = Pose2::new(f64::from(b.min.ix) * cs, f64::from(b.min.iy) * cs, 0.0);
    let bytes: Vec<u8> = cells.iter().map(|&v| v as u8).collect();
    Some(to_json(&GridMsg {
        timestamp: t,
        frame_id: MAP_FRAME,
        pose: pose3(&origin),
        column_count: cw as u32,
        cell_size: CellSize {
            x: cs * k as f64,
            y: cs * k as f64,
        },
        row_stride: cw as u32,
        cell_stride: 1,
        fields: [Field {
            name: "occupancy",
            offset: 0,
            kind: INT8,
        }],
        data: base64(&bytes),
    }))
}

/// Standard base64 with padding (RFC 4648 §4).
pub fn base64(bytes: &[u8]) -> String {
    const ABC: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ABC[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_the_rfc_examples() {
        // RFC 4648 section 10.
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
    }

    #[test]
    fn every_schema_is_json_and_names_its_title() {
        for c in &CHANNELS {
            let v: serde_json::Value = serde_json::from_str(c.schema).expect(c.topic);
            assert_eq!(v["title"], c.schema_name, "{}", c.topic);
        }
    }

    #[test]
    fn time_splits_seconds_and_nanoseconds() {
        assert_eq!(Time::from_ns(12_000_000_007), Time { sec: 12, nsec: 7 });
    }

    #[test]
    fn a_yaw_of_a_quarter_turn_is_the_quaternion_about_z() {
        let q = yaw(std::f64::consts::FRAC_PI_2);
        assert!((q.z - 0.5f64.sqrt()).abs() < 1e-12 && (q.w - 0.5f64.sqrt()).abs() < 1e-12);
    }
}
