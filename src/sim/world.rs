//! The simulated world as a file describes it: surfaces with materials,
//! solid boxes, people on paths, and the robot's start pose.
//!
//! Owns the world file format (`docs/world-format.md`) and its two stages:
//! `Raw*` structs mirror the TOML exactly and refuse unknown keys, then
//! validation turns them into a [`World`] of plain segments, checking every
//! number and naming the file and the key (`wall[3].material`) in each error.
//! It never measures anything (ray casts and collisions are in
//! [`super::physics`]) and never reads a clock: people are described by their
//! walk, and [`Person::position_at`] takes the time as an argument.

use std::fmt;
use std::path::Path;

use serde::Deserialize;

use crate::hal::sample::{wrap_angle, Pose2};

/// The embedded default world (corridor, lab room with tables, glass door).
pub const DEFAULT_WORLD_TOML: &str = include_str!("default_world.toml");

/// The name the default world's errors carry.
pub const DEFAULT_WORLD_SOURCE: &str = "<embedded default world>";

/// Largest world file [`World::load`] reads: a hostile or mistaken path (a
/// log, a map image) is refused before it is parsed.
pub const MAX_FILE_BYTES: u64 = 4 * 1024 * 1024;

/// Most surfaces a world may have; ray casts are linear in this.
pub const MAX_SURFACES: usize = 20_000;

/// Most people a world may have.
pub const MAX_PEOPLE: usize = 100;

/// Coordinates beyond this many metres from the origin are refused: no
/// building is that large, and it keeps the ray arithmetic well-conditioned.
pub const MAX_COORD_M: f64 = 10_000.0;

/// Segments shorter than this are degenerate (a typo, two equal points).
pub const MIN_SEGMENT_M: f64 = 1e-3;

/// Two ends closer than this are joined, for [`World::open_ends`].
pub const JOIN_TOLERANCE_M: f64 = 1e-3;

/// What a surface is made of, which decides which sensor sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Material {
    /// An ordinary wall: the laser and the sonar see it.
    Wall,
    /// Glass: the laser passes through it, the sonar hears it.
    Glass,
    /// An obstacle below the laser's scan plane (a table, a low box): only
    /// the sonar hears it.
    Low,
}

impl Material {
    /// The spelling in world files.
    pub fn name(self) -> &'static str {
        match self {
            Material::Wall => "wall",
            Material::Glass => "glass",
            Material::Low => "low",
        }
    }

    fn parse(s: &str) -> Option<Material> {
        match s {
            "wall" => Some(Material::Wall),
            "glass" => Some(Material::Glass),
            "low" => Some(Material::Low),
            _ => None,
        }
    }

    /// True when the laser's beam stops at this surface.
    pub fn laser_visible(self) -> bool {
        matches!(self, Material::Wall)
    }

    /// True when the sonar's sound reflects off this surface.
    pub fn sonar_visible(self) -> bool {
        true
    }
}

/// One straight piece of surface, from `a_m` to `b_m` (world frame, metres).
#[derive(Clone, Debug, PartialEq)]
pub struct Surface {
    pub a_m: (f64, f64),
    pub b_m: (f64, f64),
    pub material: Material,
    /// Where it came from in the file (`polyline[0].points[3]`), for messages.
    pub key: String,
}

impl Surface {
    /// Length in metres.
    pub fn length_m(&self) -> f64 {
        (self.b_m.0 - self.a_m.0).hypot(self.b_m.1 - self.a_m.1)
    }
}

/// An axis-aligned box you cannot stand inside (a table, a pillar): its
/// outline is also in [`World::surfaces`]; this adds the interior for
/// collision checks.
#[derive(Clone, Debug, PartialEq)]
pub struct Solid {
    pub min_m: (f64, f64),
    pub max_m: (f64, f64),
    pub material: Material,
}

impl Solid {
    /// True when the point is inside the box or on its outline.
    pub fn contains(&self, x_m: f64, y_m: f64) -> bool {
        x_m >= self.min_m.0 && x_m <= self.max_m.0 && y_m >= self.min_m.1 && y_m <= self.max_m.1
    }
}

/// A person: a circle walking back and forth along a polyline.
#[derive(Clone, Debug, PartialEq)]
pub struct Person {
    pub radius_m: f64,
    pub speed_mps: f64,
    /// At least two points, no zero-length legs.
    pub path_m: Vec<(f64, f64)>,
    /// How far along the walk (out and back) the person is at time zero.
    pub start_offset_m: f64,
}

impl Person {
    /// Length of the path one way.
    pub fn path_length_m(&self) -> f64 {
        self.path_m
            .windows(2)
            .map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1))
            .sum()
    }

    /// Where the person's centre is `t_s` seconds after time zero: out along
    /// the path to its end, back to its start, and again (walking on
    /// without a pause; [`super::SimWorld`] adds the pauses).
    pub fn position_at(&self, t_s: f64) -> (f64, f64) {
        if !t_s.is_finite() {
            return self.path_m.first().copied().unwrap_or((0.0, 0.0));
        }
        self.walked_to(self.start_offset_m + self.speed_mps * t_s).0
    }

    /// Where the person is, and the unit direction they walk in, after
    /// walking `walked_m` along the out-and-back walk from the path's start.
    pub fn walked_to(&self, walked_m: f64) -> ((f64, f64), (f64, f64)) {
        let first = self.path_m.first().copied().unwrap_or((0.0, 0.0));
        let len = self.path_length_m();
        if len <= 0.0 || !walked_m.is_finite() {
            return (first, (1.0, 0.0));
        }
        let mut s = walked_m.rem_euclid(2.0 * len);
        let back = s > len;
        if back {
            s = 2.0 * len - s;
        }
        let sign = if back { -1.0 } else { 1.0 };
        for w in self.path_m.windows(2) {
            let leg = (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1);
            if s <= leg {
                let f = s / leg;
                let dir = (
                    sign * (w[1].0 - w[0].0) / leg,
                    sign * (w[1].1 - w[0].1) / leg,
                );
                return (
                    (
                        w[0].0 + f * (w[1].0 - w[0].0),
                        w[0].1 + f * (w[1].1 - w[0].1),
                    ),
                    dir,
                );
            }
            s -= leg;
        }
        (self.path_m.last().copied().unwrap_or(first), (1.0, 0.0))
    }
}

/// A validated world.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    name: String,
    start: Pose2,
    surfaces: Vec<Surface>,
    solids: Vec<Solid>,
    people: Vec<Person>,
}

/// A world file that cannot be used, with where and why.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldError {
    /// The file, or the name the caller gave the text.
    pub source: String,
    /// The key, when known: `wall[3].material`, `start.x_m`.
    pub key: Option<String>,
    /// What was wrong and what is expected.
    pub message: String,
}

impl fmt::Display for WorldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.key {
            Some(k) => write!(f, "{}: key `{}`: {}", self.source, k, self.message),
            None => write!(f, "{}: {}", self.source, self.message),
        }
    }
}

impl std::error::Error for WorldError {}

// ---- Stage 1: the file as written. ----
//
// The top level is deserialized in one go (syntax errors and unknown
// top-level keys carry toml's line and column), but each array entry stays a
// `toml::Value` and is deserialized on its own: that is how an error inside
// an entry learns its index (`wall[3]`), which toml's messages do not say.

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWorld {
    #[serde(default)]
    name: Option<String>,
    start: Option<toml::Value>,
    #[serde(default)]
    wall: Vec<toml::Value>,
    #[serde(default)]
    polyline: Vec<toml::Value>,
    #[serde(default)]
    rect: Vec<toml::Value>,
    #[serde(default)]
    person: Vec<toml::Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStart {
    x_m: f64,
    y_m: f64,
    #[serde(default)]
    heading_deg: f64,
}

// Points are `Vec<f64>`, not `[f64; 2]`: the length is checked in stage 2 so
// that `[1, 2, 3]` is refused with the key named.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWall {
    from: Vec<f64>,
    to: Vec<f64>,
    #[serde(default)]
    material: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPolyline {
    points: Vec<Vec<f64>>,
    #[serde(default)]
    closed: bool,
    #[serde(default)]
    material: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRect {
    min: Vec<f64>,
    max: Vec<f64>,
    #[serde(default)]
    material: Option<String>,
    #[serde(default = "default_true")]
    solid: bool,
}

fn default_true() -> bool {
    true
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPerson {
    radius_m: f64,
    speed_mps: f64,
    path: Vec<Vec<f64>>,
    #[serde(default)]
    start_offset_m: f64,
}

// ---- Stage 2: validation. ----

struct Ctx<'a> {
    source: &'a str,
}

impl Ctx<'_> {
    fn err(&self, key: impl Into<String>, message: impl Into<String>) -> WorldError {
        WorldError {
            source: self.source.to_string(),
            key: Some(key.into()),
            message: message.into(),
        }
    }

    /// One array entry from its `toml::Value`, naming `prefix` (`wall[3]`)
    /// and, where serde's message says which field, the field too.
    fn entry<T: for<'de> Deserialize<'de>>(
        &self,
        prefix: &str,
        v: &toml::Value,
    ) -> Result<T, WorldError> {
        T::deserialize(v.clone()).map_err(|e| {
            let (field, message) = split_serde_message(&e.to_string());
            let key = match field {
                Some(f) => format!("{prefix}.{f}"),
                None => prefix.to_string(),
            };
            self.err(key, message)
        })
    }

    fn number(&self, key: &str, v: f64) -> Result<f64, WorldError> {
        if !v.is_finite() || v.abs() > MAX_COORD_M {
            return Err(self.err(
                key,
                format!("expected a finite number within ±{MAX_COORD_M} m, got {v}"),
            ));
        }
        Ok(v)
    }

    fn point(&self, key: &str, v: &[f64]) -> Result<(f64, f64), WorldError> {
        if v.len() != 2 {
            return Err(self.err(
                key,
                format!(
                    "expected a point [x, y] of two numbers in metres, got {} numbers",
                    v.len()
                ),
            ));
        }
        Ok((self.number(key, v[0])?, self.number(key, v[1])?))
    }

    fn material(&self, key: &str, v: Option<&str>) -> Result<Material, WorldError> {
        match v {
            None => Ok(Material::Wall),
            Some(s) => Material::parse(s).ok_or_else(|| {
                self.err(
                    key,
                    format!("expected one of \"wall\", \"glass\", \"low\", got \"{s}\""),
                )
            }),
        }
    }

    /// A segment with both ends checked; `key` names its second end.
    fn segment(
        &self,
        key: &str,
        a: (f64, f64),
        b: (f64, f64),
        material: Material,
    ) -> Result<Surface, WorldError> {
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        if len < MIN_SEGMENT_M {
            return Err(self.err(
                key,
                format!(
                    "degenerate segment: ({}, {}) to ({}, {}) is {len:.4} m long, expected at least {MIN_SEGMENT_M} m",
                    a.0, a.1, b.0, b.1
                ),
            ));
        }
        Ok(Surface {
            a_m: a,
            b_m: b,
            material,
            key: key.to_string(),
        })
    }
}

/// serde's messages name the field in one of a few fixed shapes; pull it out
/// so the error can name `wall[3].from` rather than `wall[3]`.
fn split_serde_message(msg: &str) -> (Option<String>, String) {
    let msg = msg.trim();
    // toml appends "\nin `field`" to errors inside a field's value.
    if let Some((head, tail)) = msg.rsplit_once("\nin `") {
        if let Some(field) = tail.strip_suffix('`') {
            return (Some(field.to_string()), head.trim().to_string());
        }
    }
    for lead in ["unknown field `", "missing field `", "duplicate field `"] {
        if let Some(rest) = msg.strip_prefix(lead) {
            if let Some((field, _)) = rest.split_once('`') {
                let what = if lead.starts_with("unknown") {
                    format!("unknown key; {msg}")
                } else {
                    msg.to_string()
                };
                return (Some(field.to_string()), what);
            }
        }
    }
    (None, msg.to_string())
}

impl World {
    /// Parses and validates a world file's text; `source_name` (a path, or
    /// a name like `<memory>`) is what the errors call it.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<World, WorldError> {
        let cx = Ctx {
            source: source_name,
        };
        let raw: RawWorld = toml::from_str(text).map_err(|e| WorldError {
            source: source_name.to_string(),
            key: None,
            message: e.to_string().trim_end().to_string(),
        })?;

        let start_v = raw.start.as_ref().ok_or_else(|| {
            cx.err(
                "start",
                "missing table [start] with x_m, y_m and heading_deg (the robot's start pose)",
            )
        })?;
        let st: RawStart = cx.entry("start", start_v)?;
        let start = Pose2::new(
            cx.number("start.x_m", st.x_m)?,
            cx.number("start.y_m", st.y_m)?,
            wrap_angle(cx.number("start.heading_deg", st.heading_deg)?.to_radians()),
        );

        let mut surfaces = Vec::new();
        let mut solids = Vec::new();

        for (i, v) in raw.wall.iter().enumerate() {
            let p = format!("wall[{i}]");
            let w: RawWall = cx.entry(&p, v)?;
            let a = cx.point(&format!("{p}.from"), &w.from)?;
            let b = cx.point(&format!("{p}.to"), &w.to)?;
            let m = cx.material(&format!("{p}.material"), w.material.as_deref())?;
            surfaces.push(cx.segment(&format!("{p}.to"), a, b, m)?);
        }

        for (i, v) in raw.polyline.iter().enumerate() {
            let p = format!("polyline[{i}]");
            let pl: RawPolyline = cx.entry(&p, v)?;
            let m = cx.material(&format!("{p}.material"), pl.material.as_deref())?;
            let min_points = if pl.closed { 3 } else { 2 };
            if pl.points.len() < min_points {
                return Err(cx.err(
                    format!("{p}.points"),
                    format!(
                        "expected at least {min_points} points for a{} polyline, got {}",
                        if pl.closed { " closed" } else { "n open" },
                        pl.points.len()
                    ),
                ));
            }
            let pts = pl
                .points
                .iter()
                .enumerate()
                .map(|(j, q)| cx.point(&format!("{p}.points[{j}]"), q))
                .collect::<Result<Vec<_>, _>>()?;
            for j in 1..pts.len() {
                let key = format!("{p}.points[{j}]");
                surfaces.push(cx.segment(&key, pts[j - 1], pts[j], m)?);
            }
            if pl.closed {
                let key = format!("{p}.points[0]");
                surfaces.push(cx.segment(&key, pts[pts.len() - 1], pts[0], m)?);
            }
        }

        for (i, v) in raw.rect.iter().enumerate() {
            let p = format!("rect[{i}]");
            let r: RawRect = cx.entry(&p, v)?;
            let lo = cx.point(&format!("{p}.min"), &r.min)?;
            let hi = cx.point(&format!("{p}.max"), &r.max)?;
            if hi.0 - lo.0 < MIN_SEGMENT_M || hi.1 - lo.1 < MIN_SEGMENT_M {
                return Err(cx.err(
                    format!("{p}.max"),
                    format!(
                        "degenerate rectangle: max ({}, {}) must exceed min ({}, {}) by at least {MIN_SEGMENT_M} m in x and in y",
                        hi.0, hi.1, lo.0, lo.1
                    ),
                ));
            }
            let m = cx.material(&format!("{p}.material"), r.material.as_deref())?;
            let c = [(lo.0, lo.1), (hi.0, lo.1), (hi.0, hi.1), (lo.0, hi.1)];
            for k in 0..4 {
                surfaces.push(cx.segment(&format!("{p}.side[{k}]"), c[k], c[(k + 1) % 4], m)?);
            }
            if r.solid {
                solids.push(Solid {
                    min_m: lo,
                    max_m: hi,
                    material: m,
                });
            }
        }

        let mut people = Vec::new();
        for (i, v) in raw.person.iter().enumerate() {
            let p = format!("person[{i}]");
            let pr: RawPerson = cx.entry(&p, v)?;
            if !(pr.radius_m.is_finite() && pr.radius_m > 0.0 && pr.radius_m <= 2.0) {
                return Err(cx.err(
                    format!("{p}.radius_m"),
                    format!("expected a radius in (0, 2] m, got {}", pr.radius_m),
                ));
            }
            if !(pr.speed_mps.is_finite() && (0.0..=5.0).contains(&pr.speed_mps)) {
                return Err(cx.err(
                    format!("{p}.speed_mps"),
                    format!(
                        "expected a walking speed in [0, 5] m/s, got {}",
                        pr.speed_mps
                    ),
                ));
            }
            let offset = cx.number(&format!("{p}.start_offset_m"), pr.start_offset_m)?;
            if pr.path.is_empty() {
                return Err(cx.err(
                    format!("{p}.path"),
                    "expected at least one point [x, y] (one point: standing still)",
                ));
            }
            let path = pr
                .path
                .iter()
                .enumerate()
                .map(|(j, q)| cx.point(&format!("{p}.path[{j}]"), q))
                .collect::<Result<Vec<_>, _>>()?;
            for j in 1..path.len() {
                let (a, b) = (path[j - 1], path[j]);
                if (b.0 - a.0).hypot(b.1 - a.1) < MIN_SEGMENT_M {
                    return Err(cx.err(
                        format!("{p}.path[{j}]"),
                        "degenerate path: a point repeats the one before it",
                    ));
                }
            }
            people.push(Person {
                radius_m: pr.radius_m,
                speed_mps: pr.speed_mps,
                path_m: path,
                start_offset_m: offset,
            });
        }

        if surfaces.is_empty() {
            return Err(WorldError {
                source: source_name.to_string(),
                key: None,
                message: "the world has no surfaces: expected at least one [[wall]], [[polyline]] or [[rect]]".into(),
            });
        }
        if surfaces.len() > MAX_SURFACES {
            return Err(WorldError {
                source: source_name.to_string(),
                key: None,
                message: format!(
                    "{} surfaces, expected at most {MAX_SURFACES}",
                    surfaces.len()
                ),
            });
        }
        if people.len() > MAX_PEOPLE {
            return Err(cx.err(
                "person",
                format!("{} people, expected at most {MAX_PEOPLE}", people.len()),
            ));
        }

        Ok(World {
            name: raw.name.unwrap_or_else(|| source_name.to_string()),
            start,
            surfaces,
            solids,
            people,
        })
    }

    /// Reads and validates a world file.
    pub fn load(path: &Path) -> Result<World, WorldError> {
        let source = path.display().to_string();
        let io_err = |e: std::io::Error| WorldError {
            source: source.clone(),
            key: None,
            message: format!("cannot read the world file: {e}"),
        };
        let len = std::fs::metadata(path).map_err(io_err)?.len();
        if len > MAX_FILE_BYTES {
            return Err(WorldError {
                source: source.clone(),
                key: None,
                message: format!("{len} bytes, expected at most {MAX_FILE_BYTES} for a world file"),
            });
        }
        let text = std::fs::read_to_string(path).map_err(io_err)?;
        World::from_toml_str(&text, &source)
    }

    /// The embedded default world (`src/sim/default_world.toml`).
    pub fn default_world() -> Result<World, WorldError> {
        World::from_toml_str(DEFAULT_WORLD_TOML, DEFAULT_WORLD_SOURCE)
    }

    /// The world's `name`, or its source when the file gives none.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Where the robot starts.
    pub fn start(&self) -> Pose2 {
        self.start
    }

    /// The same world with the robot starting at `start` (a resumed run
    /// going on from where the last one stopped).
    pub fn with_start(mut self, start: Pose2) -> World {
        self.start = start;
        self
    }

    /// Every straight surface: walls, glass, low obstacles, box outlines.
    pub fn surfaces(&self) -> &[Surface] {
        &self.surfaces
    }

    /// Box interiors, for collision checks.
    pub fn solids(&self) -> &[Solid] {
        &self.solids
    }

    /// The people and their walks.
    pub fn people(&self) -> &[Person] {
        &self.people
    }

    /// The smallest axis-aligned box holding every surface and path:
    /// `(min, max)` in metres.
    pub fn bounds_m(&self) -> ((f64, f64), (f64, f64)) {
        let pts = self
            .surfaces
            .iter()
            .flat_map(|s| [s.a_m, s.b_m])
            .chain(self.people.iter().flat_map(|p| p.path_m.iter().copied()));
        let mut lo = (f64::INFINITY, f64::INFINITY);
        let mut hi = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for (x, y) in pts {
            lo = (lo.0.min(x), lo.1.min(y));
            hi = (hi.0.max(x), hi.1.max(y));
        }
        (lo, hi)
    }

    /// Ends of walls and glass that touch no other wall or glass (within
    /// [`JOIN_TOLERANCE_M`], at an end or along it). A world whose walls
    /// enclose the robot has none; each one is a place the outline is open.
    /// Low obstacles stand free in the room and are not counted.
    pub fn open_ends(&self) -> Vec<(f64, f64)> {
        let tall: Vec<&Surface> = self
            .surfaces
            .iter()
            .filter(|s| s.material != Material::Low)
            .collect();
        let mut open = Vec::new();
        for (i, s) in tall.iter().enumerate() {
            for p in [s.a_m, s.b_m] {
                let joined = tall.iter().enumerate().any(|(j, t)| {
                    j != i && point_segment_distance_m(p, t.a_m, t.b_m) <= JOIN_TOLERANCE_M
                });
                if !joined {
                    open.push(p);
                }
            }
        }
        open
    }
}

/// Distance from point `p` to the segment `a`–`b`.
pub fn point_segment_distance_m(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (q, _) = closest_point_on_segment(p, a, b);
    (p.0 - q.0).hypot(p.1 - q.1)
}

/// The point of segment `a`–`b` nearest to `p`, and its parameter in [0, 1].
pub fn closest_point_on_segment(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> ((f64, f64), f64) {
    let (ex, ey) = (b.0 - a.0, b.1 - a.1);
    let len2 = ex * ex + ey * ey;
    let u = if len2 > 0.0 {
        (((p.0 - a.0) * ex + (p.1 - a.1) * ey) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((a.0 + u * ex, a.1 + u * ey), u)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "test box"
[start]
x_m = 1.0
y_m = 0.8
heading_deg = 90

[[wall]]
from = [0, 0]
to = [4, 0]

[[wall]]
from = [4, 0]
to = [4, 3]
material = "glass"

[[polyline]]
points = [[4, 3], [0, 3], [0, 0]]

[[rect]]
min = [2, 1]
max = [3, 1.5]
material = "low"

[[person]]
radius_m = 0.2
speed_mps = 0.5
path = [[1, 2], [3, 2]]
"#;

    fn bad(text: &str) -> WorldError {
        match World::from_toml_str(text, "bad.toml") {
            Ok(_) => panic!("expected an error for:\n{text}"),
            Err(e) => e,
        }
    }

    /// GOOD with the first occurrence of `from` replaced by `to`.
    fn edit(from: &str, to: &str) -> String {
        assert!(GOOD.contains(from), "{from}");
        GOOD.replacen(from, to, 1)
    }

    #[test]
    fn good_file_parses_into_segments_solids_people_and_start() {
        let w = World::from_toml_str(GOOD, "good.toml").expect("valid");
        assert_eq!(w.name(), "test box");
        assert_eq!(w.surfaces().len(), 2 + 2 + 4);
        assert_eq!(w.surfaces()[1].material, Material::Glass);
        assert_eq!(w.surfaces()[0].material, Material::Wall);
        assert_eq!(w.solids().len(), 1);
        assert_eq!(w.people().len(), 1);
        let s = w.start();
        assert!((s.theta_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(w.open_ends().is_empty(), "{:?}", w.open_ends());
        let ((x0, y0), (x1, y1)) = w.bounds_m();
        assert_eq!((x0, y0, x1, y1), (0.0, 0.0, 4.0, 3.0));
    }

    #[test]
    fn unknown_key_in_an_entry_names_the_entry_and_key() {
        let e = bad(&edit(
            "material = \"glass\"",
            "material = \"glass\"\ncolour = 3",
        ));
        assert_eq!(e.source, "bad.toml");
        assert_eq!(e.key.as_deref(), Some("wall[1].colour"), "{e}");
        assert!(e.message.contains("unknown"), "{e}");
        assert!(e.to_string().contains("bad.toml"), "{e}");
    }

    #[test]
    fn unknown_top_level_key_is_refused_with_its_name() {
        let e = bad(&format!("walls = 3\n{GOOD}"));
        assert!(e.message.contains("unknown field `walls`"), "{e}");
        assert!(e.to_string().starts_with("bad.toml: "), "{e}");
    }

    #[test]
    fn wrong_type_names_the_key_and_the_expected_type() {
        let e = bad(&edit("radius_m = 0.2", "radius_m = \"small\""));
        assert_eq!(e.key.as_deref(), Some("person[0].radius_m"), "{e}");
        assert!(e.message.contains("expected f64"), "{e}");
        let e = bad(&edit("from = [4, 0]", "from = [4, \"x\"]"));
        assert_eq!(e.key.as_deref(), Some("wall[1].from"), "{e}");
    }

    #[test]
    fn bad_material_names_the_key_and_the_choices() {
        let e = bad(&edit("material = \"low\"", "material = \"wood\""));
        assert_eq!(e.key.as_deref(), Some("rect[0].material"), "{e}");
        assert!(
            e.message.contains("\"glass\"") && e.message.contains("wood"),
            "{e}"
        );
    }

    #[test]
    fn degenerate_segments_and_rectangles_name_the_key() {
        let e = bad(&edit("to = [4, 0]", "to = [0, 0]"));
        assert_eq!(e.key.as_deref(), Some("wall[0].to"), "{e}");
        assert!(e.message.contains("degenerate"), "{e}");
        let e = bad(&edit(
            "[[4, 3], [0, 3], [0, 0]]",
            "[[4, 3], [4, 3], [0, 0]]",
        ));
        assert_eq!(e.key.as_deref(), Some("polyline[0].points[1]"), "{e}");
        let e = bad(&edit("max = [3, 1.5]", "max = [3, 1]"));
        assert_eq!(e.key.as_deref(), Some("rect[0].max"), "{e}");
    }

    #[test]
    fn points_of_the_wrong_length_or_not_finite_are_refused() {
        let e = bad(&edit("from = [0, 0]", "from = [0, 0, 1]"));
        assert_eq!(e.key.as_deref(), Some("wall[0].from"), "{e}");
        assert!(e.message.contains("[x, y]"), "{e}");
        let e = bad(&edit("x_m = 1.0", "x_m = nan"));
        assert_eq!(e.key.as_deref(), Some("start.x_m"), "{e}");
    }

    #[test]
    fn missing_start_and_missing_fields_are_named() {
        let e = bad("[[wall]]\nfrom = [0, 0]\nto = [1, 0]\n");
        assert_eq!(e.key.as_deref(), Some("start"), "{e}");
        let e = bad(&edit("to = [4, 0]\n", ""));
        assert_eq!(e.key.as_deref(), Some("wall[0].to"), "{e}");
        assert!(e.message.contains("missing"), "{e}");
    }

    #[test]
    fn bad_person_values_are_named() {
        let e = bad(&edit("speed_mps = 0.5", "speed_mps = -1"));
        assert_eq!(e.key.as_deref(), Some("person[0].speed_mps"), "{e}");
        let e = bad(&edit("path = [[1, 2], [3, 2]]", "path = [[1, 2], [1, 2]]"));
        assert_eq!(e.key.as_deref(), Some("person[0].path[1]"), "{e}");
    }

    #[test]
    fn syntax_errors_carry_the_line() {
        let e = bad("[start\nx_m = 1\n");
        assert!(e.message.contains("line 1"), "{e}");
    }

    #[test]
    fn open_wall_ends_are_reported() {
        let w = World::from_toml_str(&edit("to = [4, 0]", "to = [3.5, 0]"), "gap.toml")
            .expect("valid but open");
        let ends = w.open_ends();
        assert_eq!(ends.len(), 2, "{ends:?}");
        assert!(ends.contains(&(3.5, 0.0)) && ends.contains(&(4.0, 0.0)));
    }

    #[test]
    fn person_walks_out_and_back_along_the_path() {
        let p = Person {
            radius_m: 0.2,
            speed_mps: 1.0,
            path_m: vec![(0.0, 0.0), (2.0, 0.0), (2.0, 1.0)],
            start_offset_m: 0.0,
        };
        let close = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).hypot(a.1 - b.1) < 1e-9;
        assert!(close(p.position_at(0.0), (0.0, 0.0)));
        assert!(close(p.position_at(1.0), (1.0, 0.0)));
        assert!(close(p.position_at(2.5), (2.0, 0.5)));
        assert!(close(p.position_at(3.0), (2.0, 1.0)));
        assert!(close(p.position_at(4.5), (1.5, 0.0)));
        assert!(close(p.position_at(6.0), (0.0, 0.0)));
        assert!(close(p.position_at(7.0), (1.0, 0.0)));
    }

    #[test]
    fn load_reads_a_file_and_names_it_in_errors() {
        let dir = std::env::temp_dir().join(format!("fusemap-sim-world-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("tmp");
        let good = dir.join("good.toml");
        std::fs::write(&good, GOOD).expect("write");
        assert!(World::load(&good).is_ok());
        let badp = dir.join("bad.toml");
        std::fs::write(&badp, edit("material = \"low\"", "material = 1")).expect("write");
        let e = World::load(&badp).expect_err("bad");
        assert!(e.source.ends_with("bad.toml"), "{e}");
        assert_eq!(e.key.as_deref(), Some("rect[0].material"));
        let e = World::load(&dir.join("absent.toml")).expect_err("absent");
        assert!(e.message.contains("cannot read"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
