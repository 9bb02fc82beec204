//! The per-robot configuration file: raw TOML as written, then validated.
//!
//! Owns the two stages of configuration (ripgrep's pattern): `Raw*` structs
//! mirror the file exactly and refuse unknown keys; [`Config::from_toml_str`]
//! turns them into the typed settings of the drivers, the mapping core and
//! the loops, checking every value's range. Every error names the file, the
//! line (when the key is in the file rather than a default), the key and
//! what was expected, so a bad file is refused before any motion. Keys carry
//! their units (`_ms`, `_m`, `_deg`, `_mps`). Every key of every section is
//! checked, and so are the products of keys that size memory (the matcher's
//! local map, its search, the grid's tile index): a value that passes cannot
//! make the daemon ask for gigabytes and abort.
//!
//! Lines and keys come from toml's spanned parse tree, not from the text
//! around an error, so a comment after a table header never leaks into a
//! key's name. It never opens a device: [`Config::check_devices`] looks that
//! each path is a character device (or a link to one), and
//! [`Config::check_output_dir`] that `output.dir` can be written.

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::control::ControlConfig;
use crate::hal::lms2xx::message::{AngularResolution, BaudRate, FieldOfView, ScanVariant, Unit};
use crate::hal::rflex::message::Conversions;
use crate::hal::rflex::DriverConfig as BaseDriverConfig;
use crate::hal::rflex::{SessionConfig as BaseSessionConfig, SonarLayout, SonarTiming};
use crate::hal::sample::{wrap_angle, Pose2};
use crate::mapping::fusion::MapperConfig;
use crate::mapping::grid::{MAX_EXTENT_LIMIT_M, TILE_SIDE};
use crate::mapping::SensorModelParams;
use crate::matching::MatcherConfig;

/// A configuration file that cannot be used, with where and why.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file (or "<memory>").
    pub source: String,
    /// The 1-based line of the key (or of the error), when it is in the
    /// text; `None` for a key left at its default.
    pub line: Option<usize>,
    /// The dotted key, when known (e.g. `base.trans_accel_mps2`).
    pub key: Option<String>,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: ", self.source)?;
        if let Some(n) = self.line {
            write!(f, "line {n}: ")?;
        }
        if let Some(k) = &self.key {
            write!(f, "key `{k}`: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for ConfigError {}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    #[serde(default)]
    robot: RawRobot,
    #[serde(default)]
    base: RawBase,
    #[serde(default)]
    sonar: RawSonar,
    #[serde(default)]
    laser: RawLaser,
    #[serde(default)]
    mapping: MapperConfig,
    #[serde(default)]
    matcher: MatcherConfig,
    #[serde(default)]
    loops: crate::loops::LoopsConfig,
    #[serde(default)]
    control: ControlConfig,
    #[serde(default)]
    runtime: RawRuntime,
    #[serde(default)]
    output: RawOutput,
    #[serde(default)]
    record: RawRecord,
    #[serde(default)]
    live: RawLive,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawRobot {
    name: String,
    radius_m: f64,
}

impl Default for RawRobot {
    fn default() -> Self {
        RawRobot {
            name: "magellan-pro".into(),
            radius_m: 0.203,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawBase {
    device: String,
    dist_units_per_m: f64,
    angle_units_per_rad: f64,
    sonar_units_per_mm: f64,
    power_offset_v: f64,
    odometry_period_ms: u32,
    dio_period_ms: u32,
    trans_accel_mps2: f64,
    rot_accel_radps2: f64,
    max_speed_mps: f64,
    max_turn_radps: f64,
    release_brake: bool,
    ir: bool,
    command_period_ms: u64,
    command_timeout_ms: u64,
    status_period_ms: u64,
    silence_timeout_ms: u64,
    command_gap_ms: u64,
    reconnect_min_ms: u64,
    reconnect_max_ms: u64,
}

impl Default for RawBase {
    fn default() -> Self {
        let s = BaseSessionConfig::default();
        let d = BaseDriverConfig::default();
        let c = Conversions::default();
        RawBase {
            device: "/dev/ttyUSB0".into(),
            dist_units_per_m: c.dist_units_per_m,
            angle_units_per_rad: c.angle_units_per_rad,
            sonar_units_per_mm: c.sonar_units_per_mm,
            power_offset_v: c.power_offset_v,
            odometry_period_ms: s.odometry_period_us / 1000,
            dio_period_ms: s.dio_period_us / 1000,
            trans_accel_mps2: s.trans_accel_mps2,
            rot_accel_radps2: s.rot_accel_radps2,
            max_speed_mps: s.max_speed_mps,
            max_turn_radps: s.max_turn_radps,
            release_brake: s.release_brake,
            ir: s.ir,
            command_period_ms: s.command_period.as_millis() as u64,
            command_timeout_ms: s.command_timeout.as_millis() as u64,
            status_period_ms: s.status_period.as_millis() as u64,
            silence_timeout_ms: s.silence_timeout.as_millis() as u64,
            command_gap_ms: s.command_gap.as_millis() as u64,
            reconnect_min_ms: d.reconnect_min.as_millis() as u64,
            reconnect_max_ms: d.reconnect_max.as_millis() as u64,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTransducer {
    x_m: f64,
    y_m: f64,
    yaw_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSonar {
    enabled: bool,
    echo_delay_us: u32,
    ping_delay_us: u32,
    set_delay_us: u32,
    banks: Vec<u8>,
    max_range_m: f64,
    /// Explicit poses in output order; empty = the Magellan Pro ring.
    transducer: Vec<RawTransducer>,
}

impl Default for RawSonar {
    fn default() -> Self {
        let t = SonarTiming::default();
        let l = SonarLayout::magellan_pro();
        RawSonar {
            enabled: true,
            echo_delay_us: t.echo_delay_us,
            ping_delay_us: t.ping_delay_us,
            set_delay_us: t.set_delay_us,
            banks: l.banks,
            max_range_m: l.max_range_m,
            transducer: vec![],
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawLaser {
    device: String,
    baud: u32,
    probe_500k: bool,
    fov_deg: u32,
    resolution_deg: f64,
    units: String,
    mount_x_m: f64,
    mount_y_m: f64,
    mount_yaw_deg: f64,
    restore_9600_on_shutdown: bool,
    stall_periods: u32,
}

impl Default for RawLaser {
    fn default() -> Self {
        RawLaser {
            device: "/dev/ttyUSB1".into(),
            baud: 38_400,
            probe_500k: false,
            fov_deg: 180,
            resolution_deg: 0.5,
            units: "mm".into(),
            mount_x_m: 0.0,
            mount_y_m: 0.0,
            mount_yaw_deg: 0.0,
            restore_9600_on_shutdown: true,
            stall_periods: 5,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawRuntime {
    mapping_rate_hz: f64,
    control_rate_hz: f64,
}

impl Default for RawRuntime {
    fn default() -> Self {
        RawRuntime {
            mapping_rate_hz: 10.0,
            control_rate_hz: 20.0,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawOutput {
    dir: String,
    checkpoint_interval_s: f64,
}

impl Default for RawOutput {
    fn default() -> Self {
        RawOutput {
            dir: "/var/lib/fusemap".into(),
            checkpoint_interval_s: 60.0,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawRecord {
    /// Root of the raw sensor logs (CARMEN); empty: not recorded.
    dir: String,
    max_file_mib: u64,
    /// The MCAP file; empty: none.
    mcap: String,
    mcap_compression: String,
    maps_period_s: f64,
    max_map_cells: u64,
}

impl Default for RawRecord {
    fn default() -> Self {
        RawRecord {
            dir: String::new(),
            max_file_mib: 64,
            mcap: String::new(),
            mcap_compression: "zstd".into(),
            maps_period_s: 1.0,
            max_map_cells: 4_000_000,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawLive {
    enabled: bool,
    listen: String,
    max_clients: u64,
    client_buffer_kib: u64,
}

impl Default for RawLive {
    fn default() -> Self {
        RawLive {
            enabled: false,
            listen: "127.0.0.1:8765".into(),
            max_clients: 4,
            client_buffer_kib: 8192,
        }
    }
}

/// The laser's settings, typed.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserSettings {
    pub device: PathBuf,
    pub baud: BaudRate,
    pub probe_500k: bool,
    pub variant: ScanVariant,
    pub unit: Unit,
    pub mount: Pose2,
    pub restore_9600_on_shutdown: bool,
    pub stall_periods: u32,
}

impl LaserSettings {
    /// The longest valid range in the configured unit, metres: the LMS's
    /// largest 13-bit distance (the codes from 0x1FF7 up are no return),
    /// 8.18 m in mm mode, 81.8 m in cm mode.
    pub fn range_m(&self) -> f64 {
        use crate::hal::lms2xx::message::MeasuringMode;
        let max_raw = MeasuringMode::R13FieldsAbDazzle
            .max_raw_distance()
            .unwrap_or(8183);
        f64::from(max_raw) * self.unit.metres_per_unit()
    }
}

/// A validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it came from (for messages).
    pub source: String,
    pub robot_name: String,
    pub robot_radius_m: f64,
    pub base_device: PathBuf,
    /// The RFLEX driver's settings, sonar included.
    pub base: BaseDriverConfig,
    pub laser: LaserSettings,
    pub mapping: MapperConfig,
    pub matcher: MatcherConfig,
    /// `[loops]`: loop closure.
    pub loops: crate::loops::LoopsConfig,
    pub control: ControlConfig,
    pub mapping_period: Duration,
    pub control_period: Duration,
    pub output_dir: PathBuf,
    pub checkpoint_interval: Duration,
    /// `[record]` and `[live]`: the recordings and the live view.
    pub record: crate::record::RecordOptions,
}

/// For a key whose upper bound is another key's value: its error says
/// which key that is.
fn at_most(other: &str) -> impl FnOnce(ConfigError) -> ConfigError + '_ {
    move |e| ConfigError {
        message: format!("{} (at most {other})", e.message),
        ..e
    }
}

/// One key's value and its range, for [`Checker::all`].
#[derive(Clone, Debug)]
enum Limit {
    /// In [lo, hi] ([`Checker::within`]).
    Within(String, f64, f64, f64),
    /// In (lo, hi] ([`Checker::above`]).
    Above(String, f64, f64, f64),
    /// In (lo, hi) ([`Checker::open`]).
    Open(String, f64, f64, f64),
    /// An integer in [lo, hi] ([`Checker::int`]).
    Int(String, u64, u64, u64),
}

/// An integer key's value for [`Limit::Int`] (any unsigned width).
fn int_value(v: impl TryInto<u64>) -> u64 {
    v.try_into().unwrap_or(u64::MAX)
}

/// The plain range checks of one section of `raw` as a table, checked in
/// order by [`Checker::all`]: a row `field: Kind(lo, hi)` checks
/// `raw.field` under the key `section.field` by [`Limit`]`::Kind`, so a
/// key and its field are spelled once.
macro_rules! limits {
    ($c:expr, $section:expr, $raw:expr, {
        $($field:ident: $kind:ident($lo:expr, $hi:expr)),+ $(,)?
    }) => {{
        let key = |field: &str| format!("{}.{field}", $section);
        $c.all(&[$(limits!(@row $kind, key(stringify!($field)), $raw.$field, $lo, $hi)),+])
    }};
    (@row Int, $key:expr, $v:expr, $lo:expr, $hi:expr) => {
        Limit::Int($key, int_value($v), $lo, $hi)
    };
    (@row $kind:ident, $key:expr, $v:expr, $lo:expr, $hi:expr) => {
        Limit::$kind($key, $v, $lo, $hi)
    };
}

struct Checker<'a> {
    source: &'a str,
    keys: &'a KeyIndex<'a>,
}

impl Checker<'_> {
    fn err(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError {
            source: self.source.to_string(),
            line: self.keys.line_of(key),
            key: Some(key.to_string()),
            message: message.into(),
        }
    }

    /// `v` in [lo, hi] for an integer key.
    fn int(&self, key: &str, v: u64, lo: u64, hi: u64) -> Result<u64, ConfigError> {
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.err(key, format!("expected an integer in [{lo}, {hi}], got {v}")))
        }
    }

    /// `v` in (lo, hi]: for values that must be above a bound they may not
    /// reach (a zero σ, a zero step).
    fn above(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(key, format!("expected a number in ({lo}, {hi}], got {v}")))
        }
    }

    /// `v` in (lo, hi): probabilities that may touch neither end.
    fn open(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > lo && v < hi {
            Ok(v)
        } else {
            Err(self.err(key, format!("expected a number in ({lo}, {hi}), got {v}")))
        }
    }

    fn within(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(key, format!("expected a number in [{lo}, {hi}], got {v}")))
        }
    }

    /// Every limit in order, by its own check; the first out of range is
    /// the error.
    fn all(&self, limits: &[Limit]) -> Result<(), ConfigError> {
        for limit in limits {
            match limit {
                Limit::Within(key, v, lo, hi) => self.within(key, *v, *lo, *hi).map(drop),
                Limit::Above(key, v, lo, hi) => self.above(key, *v, *lo, *hi).map(drop),
                Limit::Open(key, v, lo, hi) => self.open(key, *v, *lo, *hi).map(drop),
                Limit::Int(key, v, lo, hi) => self.int(key, *v, *lo, *hi).map(drop),
            }?;
        }
        Ok(())
    }

    fn ms(&self, key: &str, v: u64, lo: u64, hi: u64) -> Result<Duration, ConfigError> {
        if (lo..=hi).contains(&v) {
            Ok(Duration::from_millis(v))
        } else {
            Err(self.err(
                key,
                format!("expected milliseconds in [{lo}, {hi}], got {v}"),
            ))
        }
    }

    fn path(&self, key: &str, v: &str) -> Result<PathBuf, ConfigError> {
        if v.trim().is_empty() {
            Err(self.err(key, "expected a path, got an empty string"))
        } else {
            Ok(PathBuf::from(v))
        }
    }
}

/// Where each key of a TOML text is: its dotted path (`laser.baud`,
/// `sonar.transducer[0].x_m`) with the byte spans of the key and of its
/// value, from toml's spanned parse tree. Empty when the text does not
/// parse (a syntax error has its own span).
struct KeyIndex<'t> {
    text: &'t str,
    entries: Vec<(String, Range<usize>, Range<usize>)>,
}

impl<'t> KeyIndex<'t> {
    fn new(text: &'t str) -> KeyIndex<'t> {
        let mut entries = Vec::new();
        if let Ok(root) = toml::de::DeTable::parse(text) {
            Self::collect(root.get_ref(), "", &mut entries);
        }
        KeyIndex { text, entries }
    }

    fn collect(
        table: &toml::de::DeTable<'_>,
        prefix: &str,
        out: &mut Vec<(String, Range<usize>, Range<usize>)>,
    ) {
        use toml::de::DeValue;
        for (k, v) in table.iter() {
            let path = if prefix.is_empty() {
                k.get_ref().to_string()
            } else {
                format!("{prefix}.{}", k.get_ref())
            };
            out.push((path.clone(), k.span(), v.span()));
            match v.get_ref() {
                DeValue::Table(t) => Self::collect(t, &path, out),
                DeValue::Array(a) => {
                    for (i, e) in a.iter().enumerate() {
                        if let DeValue::Table(t) = e.get_ref() {
                            Self::collect(t, &format!("{path}[{i}]"), out);
                        }
                    }
                }
                _ => {}
            }
        }
    }

    /// The 1-based line holding byte `offset`.
    fn line_at(&self, offset: usize) -> usize {
        let end = offset.min(self.text.len());
        self.text.as_bytes()[..end]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1
    }

    /// The line where `key` is set, if the text sets it.
    fn line_of(&self, key: &str) -> Option<usize> {
        self.entries
            .iter()
            .find(|(p, _, _)| p == key)
            .map(|(_, k, _)| self.line_at(k.start))
    }

    /// The deepest key whose name or value covers byte `offset`.
    fn key_at(&self, offset: usize) -> Option<&str> {
        let covers = |r: &Range<usize>| r.start <= offset && (offset < r.end || offset == r.start);
        self.entries
            .iter()
            .filter(|(_, k, v)| covers(k) || covers(v))
            .max_by_key(|(p, _, _)| p.matches(['.', '[']).count())
            .map(|(p, _, _)| p.as_str())
    }
}

/// The name of a table header line (`[a.b]   # note` is `a.b`), if it is one.
fn header_name(line: &str) -> Option<&str> {
    let inner = line.trim().strip_prefix('[')?;
    let inner = inner.strip_prefix('[').unwrap_or(inner);
    Some(inner.split(']').next().unwrap_or("").trim())
}

/// A key for a syntax error, from the text around it (the spanned tree is
/// not there when the text does not parse): the last table header above the
/// line, plus the key before `=` on the line.
fn key_near(text: &str, line_no: usize) -> Option<String> {
    let line = text
        .lines()
        .nth(line_no.saturating_sub(1))
        .unwrap_or("")
        .trim();
    if let Some(h) = header_name(line) {
        return (!h.is_empty()).then(|| h.to_string());
    }
    let key = line
        .split_once('=')
        .map(|(k, _)| k.trim())
        .filter(|k| !k.is_empty() && !k.starts_with('#'))?;
    let table = text
        .lines()
        .take(line_no.saturating_sub(1))
        .filter_map(header_name)
        .last()
        .filter(|t| !t.is_empty());
    Some(match table {
        Some(t) => format!("{t}.{key}"),
        None => key.to_string(),
    })
}

fn toml_error(source: &str, keys: &KeyIndex<'_>, e: &toml::de::Error) -> ConfigError {
    let message = e.message().trim().to_string();
    let Some(span) = e.span() else {
        return ConfigError {
            source: source.to_string(),
            line: None,
            key: None,
            message,
        };
    };
    let line = keys.line_at(span.start);
    let key = match keys.key_at(span.start) {
        Some(k) => Some(k.to_string()),
        None => key_near(keys.text, line),
    };
    ConfigError {
        source: source.to_string(),
        line: Some(line),
        key,
        message,
    }
}

/// Bytes per cell of the matcher's local map: hit counts (2), hit offset
/// sums (8), published means (8), field (2), nearest hits (8) and a dirty
/// mark (1), as `crate::matching::local_map` lays them out.
const LOCAL_MAP_BYTES_PER_CELL: f64 = 29.0;

/// The most memory the matcher's local map may take: 256 MiB (the default,
/// 64 m at 0.05 m, takes 45 MiB).
const MAX_LOCAL_MAP_BYTES: f64 = 256.0 * 1024.0 * 1024.0;

/// The most candidates the matcher's coarse search may hold at once (one
/// per 4 × 4 cell block of the position window and per angle step, 16 bytes
/// each); the defaults give 0.4 M.
const MAX_SEARCH_CANDIDATES: f64 = 1e7;

/// The most memory both maps' tile indices may take at their extent (the
/// default, ±1000 m at 0.05 m, takes 3 MiB).
const MAX_TILE_INDEX_BYTES: f64 = 64.0 * 1024.0 * 1024.0;

impl Config {
    /// Reads and validates a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let source = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            source: source.clone(),
            line: None,
            key: None,
            message: format!("cannot read: {e}"),
        })?;
        Config::from_toml_str(&text, &source)
    }

    /// Parses and validates TOML text; `source` names it in errors.
    pub fn from_toml_str(text: &str, source: &str) -> Result<Config, ConfigError> {
        let keys = KeyIndex::new(text);
        let raw: RawConfig = toml::from_str(text).map_err(|e| toml_error(source, &keys, &e))?;
        Config::validate(raw, source, &keys)
    }

    fn validate(raw: RawConfig, source: &str, keys: &KeyIndex<'_>) -> Result<Config, ConfigError> {
        let c = Checker { source, keys };
        let robot_radius_m = c.within("robot.radius_m", raw.robot.radius_m, 0.05, 2.0)?;
        if raw.robot.name.trim().is_empty() {
            return Err(c.err("robot.name", "expected a non-empty name"));
        }

        let b = &raw.base;
        let conversions = Conversions {
            dist_units_per_m: c.above("base.dist_units_per_m", b.dist_units_per_m, 0.0, 1e7)?,
            angle_units_per_rad: c.above(
                "base.angle_units_per_rad",
                b.angle_units_per_rad,
                0.0,
                1e7,
            )?,
            sonar_units_per_mm: c.above(
                "base.sonar_units_per_mm",
                b.sonar_units_per_mm,
                0.0,
                1e4,
            )?,
            power_offset_v: c.within("base.power_offset_v", b.power_offset_v, -50.0, 50.0)?,
        };
        let odo_ms = c.ms(
            "base.odometry_period_ms",
            b.odometry_period_ms as u64,
            10,
            1000,
        )?;
        let dio_ms = c.ms("base.dio_period_ms", b.dio_period_ms as u64, 10, 10_000)?;
        let command_period = c.ms("base.command_period_ms", b.command_period_ms, 20, 1000)?;
        let command_timeout = c.ms("base.command_timeout_ms", b.command_timeout_ms, 50, 10_000)?;
        if command_timeout < command_period {
            return Err(c.err(
                "base.command_timeout_ms",
                format!(
                    "expected at least base.command_period_ms ({} ms), got {} ms",
                    b.command_period_ms, b.command_timeout_ms
                ),
            ));
        }
        let silence_timeout = c.ms("base.silence_timeout_ms", b.silence_timeout_ms, 100, 60_000)?;
        if silence_timeout <= odo_ms {
            return Err(c.err(
                "base.silence_timeout_ms",
                "expected more than base.odometry_period_ms, or every report would be late",
            ));
        }
        let reconnect_min = c.ms("base.reconnect_min_ms", b.reconnect_min_ms, 10, 60_000)?;
        let reconnect_max = c.ms("base.reconnect_max_ms", b.reconnect_max_ms, 10, 600_000)?;
        if reconnect_max < reconnect_min {
            return Err(c.err(
                "base.reconnect_max_ms",
                "expected at least base.reconnect_min_ms",
            ));
        }

        let s = &raw.sonar;
        if s.banks.is_empty() || s.banks.len() > 16 || s.banks.iter().any(|&n| n == 0 || n > 16) {
            return Err(c.err(
                "sonar.banks",
                format!(
                    "expected 1 to 16 banks of 1 to 16 transducers, got {:?}",
                    s.banks
                ),
            ));
        }
        let count: usize = s.banks.iter().map(|&n| n as usize).sum();
        let poses = if s.transducer.is_empty() {
            let ring = SonarLayout::magellan_pro();
            if count != ring.poses.len() {
                return Err(c.err(
                    "sonar.transducer",
                    format!(
                        "banks {:?} hold {count} transducers; list their poses ([[sonar.transducer]]) \
                         unless there are 16 (the Magellan Pro ring)",
                        s.banks
                    ),
                ));
            }
            ring.poses
        } else {
            if s.transducer.len() != count {
                return Err(c.err(
                    "sonar.transducer",
                    format!(
                        "expected {count} entries (the sum of sonar.banks), got {}",
                        s.transducer.len()
                    ),
                ));
            }
            let mut v = vec![];
            for (i, t) in s.transducer.iter().enumerate() {
                limits!(c, format!("sonar.transducer[{i}]"), t, {
                    x_m: Within(-2.0, 2.0),
                    y_m: Within(-2.0, 2.0),
                    yaw_deg: Within(-360.0, 360.0),
                })?;
                v.push(Pose2::new(t.x_m, t.y_m, wrap_angle(t.yaw_deg.to_radians())));
            }
            v
        };
        let max_range_m = c.within("sonar.max_range_m", s.max_range_m, 0.2, 15.0)?;
        if s.enabled && s.echo_delay_us < 1000 {
            return Err(c.err(
                "sonar.echo_delay_us",
                format!("expected at least 1000 µs, got {}", s.echo_delay_us),
            ));
        }
        // A second or more per ping would leave the ring silent for the
        // control loop's whole stale_sonar_ms many times over.
        limits!(c, "sonar", s, {
            echo_delay_us: Int(0, 1_000_000),
            ping_delay_us: Int(0, 1_000_000),
            set_delay_us: Int(0, 1_000_000),
        })?;

        let session = BaseSessionConfig {
            conversions,
            odometry_period_us: odo_ms.as_micros() as u32,
            dio_period_us: dio_ms.as_micros() as u32,
            trans_accel_mps2: c.within("base.trans_accel_mps2", b.trans_accel_mps2, 0.01, 5.0)?,
            rot_accel_radps2: c.within("base.rot_accel_radps2", b.rot_accel_radps2, 0.01, 20.0)?,
            max_speed_mps: c.within("base.max_speed_mps", b.max_speed_mps, 0.01, 3.0)?,
            max_turn_radps: c.within("base.max_turn_radps", b.max_turn_radps, 0.01, 6.0)?,
            release_brake: b.release_brake,
            sonar: s.enabled.then_some(SonarTiming {
                echo_delay_us: s.echo_delay_us,
                ping_delay_us: s.ping_delay_us,
                set_delay_us: s.set_delay_us,
            }),
            sonar_layout: SonarLayout {
                banks: s.banks.clone(),
                poses,
                max_range_m,
            },
            ir: b.ir,
            command_period,
            command_timeout,
            status_period: c.ms("base.status_period_ms", b.status_period_ms, 100, 600_000)?,
            silence_timeout,
            command_gap: c.ms("base.command_gap_ms", b.command_gap_ms, 0, 100)?,
            ..BaseSessionConfig::default()
        };
        let base = BaseDriverConfig {
            session,
            reconnect_min,
            reconnect_max,
            ..BaseDriverConfig::default()
        };

        let l = &raw.laser;
        let baud = BaudRate::from_bps(l.baud).ok_or_else(|| {
            c.err(
                "laser.baud",
                format!("expected 9600, 19200, 38400 or 500000, got {}", l.baud),
            )
        })?;
        let fov = match l.fov_deg {
            100 => FieldOfView::Deg100,
            180 => FieldOfView::Deg180,
            v => return Err(c.err("laser.fov_deg", format!("expected 100 or 180, got {v}"))),
        };
        let res = if (l.resolution_deg - 1.0).abs() < 1e-9 {
            AngularResolution::Deg1
        } else if (l.resolution_deg - 0.5).abs() < 1e-9 {
            AngularResolution::Deg0_5
        } else if (l.resolution_deg - 0.25).abs() < 1e-9 {
            AngularResolution::Deg0_25
        } else {
            return Err(c.err(
                "laser.resolution_deg",
                format!("expected 1, 0.5 or 0.25, got {}", l.resolution_deg),
            ));
        };
        let variant = ScanVariant::new(fov, res).ok_or_else(|| {
            c.err(
                "laser.resolution_deg",
                format!(
                    "{}° at {}° is not a variant the LMS offers (0.25° needs the 100° field)",
                    l.fov_deg, l.resolution_deg
                ),
            )
        })?;
        let unit = match l.units.as_str() {
            "mm" => Unit::Mm,
            "cm" => Unit::Cm,
            v => {
                return Err(c.err(
                    "laser.units",
                    format!("expected \"mm\" or \"cm\", got \"{v}\""),
                ))
            }
        };
        if baud == BaudRate::B500000 && !l.probe_500k {
            return Err(c.err(
                "laser.probe_500k",
                "500000 baud needs probe_500k = true (RS-422 only)",
            ));
        }
        let laser = LaserSettings {
            device: c.path("laser.device", &l.device)?,
            baud,
            probe_500k: l.probe_500k,
            variant,
            unit,
            mount: Pose2::new(
                c.within("laser.mount_x_m", l.mount_x_m, -2.0, 2.0)?,
                c.within("laser.mount_y_m", l.mount_y_m, -2.0, 2.0)?,
                wrap_angle(
                    c.within("laser.mount_yaw_deg", l.mount_yaw_deg, -360.0, 360.0)?
                        .to_radians(),
                ),
            ),
            restore_9600_on_shutdown: l.restore_9600_on_shutdown,
            stall_periods: c.within("laser.stall_periods", l.stall_periods as f64, 2.0, 100.0)?
                as u32,
        };

        validate_mapping(&c, &raw.mapping)?;
        validate_matcher(&c, &raw.matcher)?;
        validate_loops(&c, &raw.loops)?;

        // The control limits may not exceed what the base accepts.
        let ctl = &raw.control;
        if let Err(m) = ctl.validate() {
            let key = m.split_whitespace().next().unwrap_or("control").to_string();
            return Err(ConfigError {
                source: source.to_string(),
                line: keys.line_of(&key),
                key: Some(key),
                message: m,
            });
        }
        validate_control_ranges(&c, ctl)?;
        for (field, limit, base) in [
            ("max_speed_mps", ctl.max_speed_mps, raw.base.max_speed_mps),
            (
                "max_turn_radps",
                ctl.max_turn_radps,
                raw.base.max_turn_radps,
            ),
        ] {
            if limit > base {
                return Err(c.err(
                    &format!("control.{field}"),
                    format!("expected at most base.{field} ({base}), got {limit}"),
                ));
            }
        }

        // A scan is one line time old on arrival and the next comes a
        // telegram period later: a smaller limit would stop a healthy robot.
        let period = variant.telegram_period(baud, false);
        let floor_ms = (2 * period.as_millis() as u64) + 100;
        if ctl.stale_laser_ms < floor_ms {
            return Err(c.err(
                "control.stale_laser_ms",
                format!(
                    "expected at least {floor_ms} ms for {} beams at {} baud (two telegram periods + 100 ms), got {}",
                    variant.beam_count(),
                    baud.bps(),
                    ctl.stale_laser_ms
                ),
            ));
        }

        let mapping_hz = c.within(
            "runtime.mapping_rate_hz",
            raw.runtime.mapping_rate_hz,
            1.0,
            100.0,
        )?;
        let control_hz = c.within(
            "runtime.control_rate_hz",
            raw.runtime.control_rate_hz,
            5.0,
            200.0,
        )?;
        let checkpoint = c.within(
            "output.checkpoint_interval_s",
            raw.output.checkpoint_interval_s,
            1.0,
            86_400.0,
        )?;

        let record = validate_record(&c, &raw.record, &raw.live)?;

        Ok(Config {
            source: source.to_string(),
            robot_name: raw.robot.name.clone(),
            robot_radius_m,
            base_device: c.path("base.device", &raw.base.device)?,
            base,
            laser,
            mapping: raw.mapping.clone(),
            matcher: raw.matcher.clone(),
            loops: raw.loops.clone(),
            control: raw.control.clone(),
            mapping_period: Duration::from_secs_f64(1.0 / mapping_hz),
            control_period: Duration::from_secs_f64(1.0 / control_hz),
            output_dir: c.path("output.dir", &raw.output.dir)?,
            checkpoint_interval: Duration::from_secs_f64(checkpoint),
            record,
        })
    }

    /// The mapping pipeline this robot runs (the same for `run` and `sim`).
    pub fn pipeline_config(&self) -> crate::pipeline::PipelineConfig {
        let mut matcher = self.matcher.clone();
        matcher.laser_range_m = Some(self.laser.range_m());
        crate::pipeline::PipelineConfig {
            mapper: self.mapping.clone(),
            matcher,
            use_odometry: true,
            loops: self.loops.clone(),
        }
    }

    /// Checks that both serial devices are character devices, or links to
    /// one (for `run` and `check-config`).
    pub fn check_devices(&self) -> Result<(), ConfigError> {
        use std::os::unix::fs::FileTypeExt;
        for (key, p) in [
            ("base.device", &self.base_device),
            ("laser.device", &self.laser.device),
        ] {
            // metadata follows links: /dev/serial/by-id/... is one.
            let problem = match std::fs::metadata(p) {
                Ok(m) if m.file_type().is_char_device() => continue,
                Ok(m) => format!(
                    "{} is {}, not a character device (a serial port such as /dev/ttyUSB0)",
                    p.display(),
                    kind_of(&m.file_type())
                ),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => format!(
                    "device {} does not exist (is the adapter plugged in?)",
                    p.display()
                ),
                Err(e) => format!("device {} cannot be examined: {e}", p.display()),
            };
            return Err(ConfigError {
                source: self.source.clone(),
                line: None,
                key: Some(key.into()),
                message: problem,
            });
        }
        Ok(())
    }

    /// Checks that `output.dir` is a directory this process can write, or
    /// can be created (for `check-config`).
    pub fn check_output_dir(&self) -> Result<(), ConfigError> {
        check_writable_dir(&self.output_dir).map_err(|e| ConfigError {
            source: self.source.clone(),
            line: None,
            key: Some("output.dir".into()),
            message: format!("{}: {e}", self.output_dir.display()),
        })
    }
}

/// What a file type is, for a message.
fn kind_of(t: &std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "a directory"
    } else if t.is_file() {
        "a regular file"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a device"
    }
}

/// Checks that `dir` is a directory in which this process can create files,
/// or does not exist yet and can be created: its nearest existing ancestor
/// is such a directory. Leaves nothing behind (the probe file, named
/// `*.tmp` like every temp file here, is removed at once). The error says
/// why, without the path.
pub fn check_writable_dir(dir: &Path) -> Result<(), String> {
    let mut probe_in = dir;
    let mut creatable = false;
    loop {
        let at = if probe_in.as_os_str().is_empty() {
            Path::new(".")
        } else {
            probe_in
        };
        match std::fs::metadata(at) {
            Ok(m) if m.is_dir() => break,
            Ok(m) if creatable => {
                return Err(format!(
                    "cannot be created: {} is {}",
                    at.display(),
                    kind_of(&m.file_type())
                ))
            }
            Ok(m) => return Err(format!("is {}, not a directory", kind_of(&m.file_type()))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => match at.parent() {
                Some(parent) => {
                    probe_in = parent;
                    creatable = true;
                }
                None => return Err(format!("cannot be examined: {e}")),
            },
            Err(e) => return Err(format!("cannot be examined: {e}")),
        }
    }
    let at = if probe_in.as_os_str().is_empty() {
        Path::new(".")
    } else {
        probe_in
    };
    let probe = at.join(format!(".fusemap-write-probe.{}.tmp", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(f) => {
            drop(f);
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) if creatable => Err(format!(
            "does not exist and cannot be created in {}: {e}",
            at.display()
        )),
        Err(e) => Err(format!("is not writable: {e}")),
    }
}

/// `[mapping]`: the grid, both sensor models and the fusion settings.
/// `[record]` and `[live]`.
fn validate_record(
    c: &Checker<'_>,
    r: &RawRecord,
    l: &RawLive,
) -> Result<crate::record::RecordOptions, ConfigError> {
    use crate::record::mcap_file::Compression;
    let path = |v: &str| (!v.trim().is_empty()).then(|| PathBuf::from(v));
    let max_file_mib = c.int("record.max_file_mib", r.max_file_mib, 1, 4096)?;
    let mcap_compression = match r.mcap_compression.as_str() {
        "none" => Compression::None,
        "zstd" if Compression::Zstd.available() => Compression::Zstd,
        // Asked for by default: a build without it writes plain chunks
        // (said in the log when a file is made), one that is asked by name
        // in the file is refused.
        "zstd" if c.keys.line_of("record.mcap_compression").is_none() => Compression::None,
        "zstd" => {
            return Err(c.err(
                "record.mcap_compression",
                r#""zstd" needs fusemapd built with the mcap-zstd feature; use "none""#,
            ))
        }
        other => {
            return Err(c.err(
                "record.mcap_compression",
                format!(r#"expected "zstd" or "none", got {other:?}"#),
            ))
        }
    };
    let maps_period_s = c.within("record.maps_period_s", r.maps_period_s, 0.1, 3600.0)?;
    let max_map_cells = c.int("record.max_map_cells", r.max_map_cells, 1_000, 64_000_000)?;
    let live = if l.enabled {
        let listen = l
            .listen
            .trim()
            .parse::<std::net::SocketAddr>()
            .map_err(|e| {
                c.err(
                    "live.listen",
                    format!(
                        "expected an address and port such as 127.0.0.1:8765, got {:?}: {e}",
                        l.listen
                    ),
                )
            })?;
        Some(crate::runtime::live::LiveOptions {
            listen,
            max_clients: c.int("live.max_clients", l.max_clients, 1, 64)? as usize,
            client_buffer_bytes: c.int(
                "live.client_buffer_kib",
                l.client_buffer_kib,
                64,
                1 << 20,
            )? as usize
                * 1024,
        })
    } else {
        None
    };
    Ok(crate::record::RecordOptions {
        carmen_dir: path(&r.dir),
        max_file_bytes: max_file_mib * 1024 * 1024,
        mcap: path(&r.mcap),
        mcap_compression,
        live,
        maps_period: Duration::from_secs_f64(maps_period_s),
        max_map_cells: max_map_cells as usize,
    })
}

fn validate_mapping(c: &Checker<'_>, m: &MapperConfig) -> Result<(), ConfigError> {
    let g = &m.grid;
    let cell = c.within("mapping.grid.cell_size_m", g.cell_size_m, 0.01, 1.0)?;
    // i16 units at 1024 per nat hold ±32 nats.
    limits!(c, "mapping.grid", g, {
        log_odds_min: Within(-31.0, -0.01),
        log_odds_max: Within(0.01, 31.0),
        occupied_threshold: Open(0.5, 1.0),
        free_threshold: Open(0.0, 0.5),
    })?;
    let extent = c.within(
        "mapping.grid.max_extent_m",
        g.max_extent_m,
        10.0,
        MAX_EXTENT_LIMIT_M,
    )?;
    let tiles = 2.0 * extent / (cell * TILE_SIDE as f64) + 2.0;
    let index_bytes = 2.0 * tiles * tiles * 4.0;
    if index_bytes > MAX_TILE_INDEX_BYTES {
        return Err(c.err(
            "mapping.grid.max_extent_m",
            format!(
                "±{extent} m at {cell} m cells needs {:.0} MiB of tile index for the two maps \
                 (at most {:.0} MiB): a smaller extent or larger cells",
                index_bytes / 1048576.0,
                MAX_TILE_INDEX_BYTES / 1048576.0
            ),
        ));
    }
    for (name, p) in [("laser", &m.laser), ("sonar", &m.sonar)] {
        validate_sensor_model(c, &format!("mapping.{name}"), p)?;
    }
    let f = &m.fusion;
    limits!(c, "mapping.fusion", f, {
        shorter_by_sigmas: Within(0.0, 10.0),
        sonar_hold_ms: Int(0, 60_000),
        sonar_views: Int(1, u64::from(crate::mapping::fusion::MAX_SONAR_VIEWS)),
        sonar_view_spacing_m: Within(0.0, 5.0),
        sonar_carve_weight: Within(0.0, 1.0),
        sonar_occupied_weight: Within(0.0, 1.0),
        sonar_replace_by_sigmas: Within(0.0, 100.0),
        sonar_replace_within_ms: Within(0.0, 10_000.0),
        sonar_glancing_deg: Within(0.0, 90.0),
        sonar_arc_sigmas: Within(0.0, 20.0),
        sonar_arc_within_deg: Within(0.0, 90.0),
        sonar_arc_cone_deg: Within(0.0, 90.0),
        sonar_arc_readings: Int(1, 65_536),
    })?;
    let mv = &m.moving;
    limits!(c, "mapping.moving", mv, {
        free_nats: Within(0.0, 31.0),
        clear_m: Within(0.0, 2.0),
        confirm_after_s: Within(0.0, 60.0),
        confirm_within_m: Within(0.0, 2.0),
    })?;
    Ok(())
}

/// `[mapping.laser]` or `[mapping.sonar]`: Eq. 2's parameters.
fn validate_sensor_model(
    c: &Checker<'_>,
    table: &str,
    p: &SensorModelParams,
) -> Result<(), ConfigError> {
    let k = |f: &str| format!("{table}.{f}");
    limits!(c, table, p, {
        alpha: Above(0.0, 1.0),
        sigma_theta_deg: Above(0.0, 90.0),
        cone_half_angle_deg: Within(0.0, 90.0),
        sigma_r_m: Within(0.0, 1.0),
        sigma_r_per_m: Within(0.0, 0.5),
    })?;
    for (field, bands) in [
        ("band_sigmas", &p.band_sigmas),
        ("band_min_cells", &p.band_min_cells),
    ] {
        let bad = bands
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && (0.0..=20.0).contains(*v)));
        if let Some((i, v)) = bad {
            return Err(c.err(
                &k(field),
                format!("expected 4 numbers in [0, 20], got {v} at index {i}"),
            ));
        }
    }
    limits!(c, table, p, {
        p_min: Open(0.0, 0.5),
        p_max: Open(0.5, 1.0),
        max_usable_range_m: Above(0.0, 100.0),
        no_return_free_m: Within(0.0, 100.0),
        no_return_retract_m: Within(0.0, 100.0),
    })?;
    Ok(())
}

/// `[loops]`: every key; windows ordered, the search's grid bounded.
fn validate_loops(c: &Checker<'_>, l: &crate::loops::LoopsConfig) -> Result<(), ConfigError> {
    limits!(c, "loops", l, {
        node_min_travel_m: Within(0.01, 10.0),
        node_min_turn_deg: Within(0.1, 180.0),
        submap_nodes: Int(2, 1000),
        min_path_gap_m: Within(0.0, 1000.0),
        max_distance_m: Within(0.5, 100.0),
        max_view_turn_deg: Within(1.0, 180.0),
        max_view_distance_m: Within(0.1, 100.0),
        max_submaps_per_node: Int(1, 100),
        search_every_nodes: Int(1, 1000),
        submap_rest_nodes: Int(0, 100_000),
        point_spacing_m: Within(0.01, 1.0),
    })?;
    let cell = c.within("loops.cell_size_m", l.cell_size_m, 0.01, 0.5)?;
    limits!(c, "loops", l, {
        grid_sigma_m: Within(0.2 * cell, 10.0 * cell),
        search_depth: Int(1, 10),
        drift_xy_per_m: Within(0.0, 1.0),
        drift_xy_m: Within(0.0, 10.0),
        drift_theta_deg_per_m: Within(0.0, 10.0),
        drift_theta_deg: Within(0.0, 90.0),
    })?;
    let wmin = c.within("loops.window_min_xy_m", l.window_min_xy_m, 0.05, 20.0)?;
    c.within("loops.window_max_xy_m", l.window_max_xy_m, wmin, 20.0)?;
    let tmin = c.within(
        "loops.window_min_theta_deg",
        l.window_min_theta_deg,
        0.5,
        180.0,
    )?;
    limits!(c, "loops", l, {
        window_max_theta_deg: Within(tmin, 180.0),
        min_score: Within(0.05, 1.0),
        ambiguity_distance_m: Within(0.05, 20.0),
        ambiguity_margin: Within(0.0, 1.0),
        confirm_above_m: Within(0.0, 100.0),
        crossing_margin_m: Within(0.05, 5.0),
        max_sweeps_per_node: Int(0, 10_000),
        max_crossing_fraction: Within(0.0, 1.0),
        confirm_min_separation_m: Within(0.0, 100.0),
        agree_xy_m: Within(0.001, 10.0),
        agree_theta_deg: Within(0.01, 90.0),
        confirm_within_nodes: Int(1, 10_000),
        loop_sigma_xy_m: Within(1e-4, 10.0),
        loop_sigma_theta_deg: Within(1e-3, 90.0),
        seq_sigma_xy_m: Within(1e-4, 10.0),
        seq_sigma_xy_per_m: Within(0.0, 10.0),
        seq_sigma_theta_deg: Within(1e-3, 90.0),
        seq_sigma_theta_per_rad: Within(0.0, 10.0),
        search_max_turn_rate_deg_s: Within(0.1, 10_000.0),
        scan_information_scale: Within(0.0, 10.0),
        frontend_memory_m: Within(0.0, 10_000.0),
        memory_max_span_nodes: Int(0, 100_000),
        refine_window_xy_m: Within(0.01, 5.0),
        refine_window_theta_deg: Within(0.1, 45.0),
        refine_max_shift_m: Within(0.0, 10.0),
        refine_max_turn_deg: Within(0.0, 90.0),
        huber_delta: Within(0.1, 1000.0),
        reject_mahalanobis: Within(1.0, 1e6),
        max_iterations: Int(1, 1000),
        redraw_min_move_m: Within(0.0, 10.0),
        redraw_min_turn_deg: Within(0.0, 90.0),
        redraw_live_min_move_m: Within(0.0, 10.0),
    })?;
    Ok(())
}

/// `[matcher]`: every key, the local map's memory and the search's size.
fn validate_matcher(c: &Checker<'_>, m: &MatcherConfig) -> Result<(), ConfigError> {
    let cell = c.within("matcher.cell_size_m", m.cell_size_m, 0.01, 1.0)?;
    c.int(
        "matcher.local_map_scans",
        m.local_map_scans as u64,
        1,
        10_000,
    )?;
    let extent = c.within(
        "matcher.local_map_extent_m",
        m.local_map_extent_m,
        4.0,
        1000.0,
    )?;
    let side = (extent / cell / 4.0).ceil().max(4.0) * 4.0;
    let bytes = side * side * LOCAL_MAP_BYTES_PER_CELL;
    if bytes > MAX_LOCAL_MAP_BYTES {
        return Err(c.err(
            "matcher.local_map_extent_m",
            format!(
                "a local map of {extent} m at {cell} m cells (matcher.cell_size_m) is {side:.0} × \
                 {side:.0} cells, {:.0} MiB (at most {:.0} MiB): a smaller extent or larger cells",
                bytes / 1048576.0,
                MAX_LOCAL_MAP_BYTES / 1048576.0
            ),
        ));
    }
    let sigma = c.within("matcher.field_sigma_m", m.field_sigma_m, 0.01, 1.0)?;
    if sigma / cell > 20.0 {
        return Err(c.err(
            "matcher.field_sigma_m",
            format!(
                "expected at most 20 cells (matcher.cell_size_m {cell} m), got {sigma} m: the \
                 field's kernel would be {:.0} cells wide",
                6.0 * sigma / cell
            ),
        ));
    }
    let min_range = c.within("matcher.min_range_m", m.min_range_m, 0.0, 10.0)?;
    let max_range = c.within("matcher.max_range_m", m.max_range_m, 0.1, 100.0)?;
    if max_range <= min_range {
        return Err(c.err(
            "matcher.max_range_m",
            format!("expected more than matcher.min_range_m ({min_range}), got {max_range}"),
        ));
    }
    limits!(c, "matcher", m, {
        point_spacing_m: Within(0.0, 5.0),
        surface_max_gap_m: Within(0.0, 5.0),
        surface_gap_per_m: Within(0.0, 1.0),
        likelihood_floor: Open(0.0, 1.0),
        likelihood_weight: Above(0.0, 100.0),
        insert_min_travel_m: Within(0.0, 100.0),
        insert_min_turn_deg: Within(0.0, 360.0),
        insert_skip_free_nats: Within(0.0, 20.0),
        match_skip_free_nats: Within(0.0, 20.0),
        match_skip_free_m: Within(0.0, 2.0),
        match_skip_free_max_share: Within(0.0, 1.0),
        dynamic_margin_m: Within(0.0, 5.0),
        dynamic_max_gap_s: Within(0.0, 10.0),
        dynamic_history_s: Within(0.0, 60.0),
        dynamic_beside_m: Within(0.0, 1.0),
        odom_sigma_xy_m: Above(0.0, 10.0),
        odom_sigma_xy_per_m: Within(0.0, 10.0),
        odom_sigma_theta_deg: Above(0.0, 180.0),
        odom_sigma_theta_per_turn: Within(0.0, 10.0),
        odom_sigma_theta_deg_per_m: Within(0.0, 180.0),
        cv_sigma_xy_m: Above(0.0, 10.0),
        cv_sigma_theta_deg: Above(0.0, 180.0),
        cv_sigma_xy_m_per_s: Within(0.0, 10.0),
        cv_sigma_theta_deg_per_s: Within(0.0, 180.0),
        window_sigmas: Above(0.0, 20.0),
        wide_free_penalty_nats: Within(0.0, 20.0),
        wide_free_below_nats: Above(0.0, 20.0),
        wide_free_radius_m: Within(0.0, 1.0),
    })?;
    c.int("matcher.wide_modes", m.wide_modes as u64, 1, 16)?;
    let wmax_xy = c.above("matcher.window_max_xy_m", m.window_max_xy_m, 0.0, 20.0)?;
    c.above("matcher.window_min_xy_m", m.window_min_xy_m, 0.0, wmax_xy)
        .map_err(at_most("matcher.window_max_xy_m"))?;
    let wmax_th = c.above(
        "matcher.window_max_theta_deg",
        m.window_max_theta_deg,
        0.0,
        180.0,
    )?;
    c.above(
        "matcher.window_min_theta_deg",
        m.window_min_theta_deg,
        0.0,
        wmax_th,
    )
    .map_err(at_most("matcher.window_max_theta_deg"))?;
    c.within(
        "matcher.retry_window_scale",
        m.retry_window_scale,
        1.0,
        10.0,
    )?;
    let step_max = c.above(
        "matcher.angle_step_max_deg",
        m.angle_step_max_deg,
        0.0,
        10.0,
    )?;
    let step_min = c
        .within(
            "matcher.angle_step_min_deg",
            m.angle_step_min_deg,
            0.01,
            step_max,
        )
        .map_err(at_most("matcher.angle_step_max_deg"))?;
    // The coarse search's candidates: every 4 × 4 block of the widest
    // position window, at every angle step of the widest heading window.
    let blocks = (2.0 * (wmax_xy / cell).ceil() / 4.0).floor() + 1.0;
    let angles = 2.0 * (wmax_th / step_min).ceil() + 1.0;
    let candidates = blocks * blocks * angles;
    if candidates > MAX_SEARCH_CANDIDATES {
        return Err(c.err(
            "matcher.window_max_xy_m",
            format!(
                "a search of ±{wmax_xy} m at {cell} m cells and ±{wmax_th}° in steps of \
                 {step_min}° (matcher.angle_step_min_deg) holds {candidates:.0} candidates (at \
                 most {MAX_SEARCH_CANDIDATES:.0}): a smaller window, larger cells or steps"
            ),
        ));
    }
    limits!(c, "matcher", m, {
        refine_iterations: Int(0, 1000),
        min_quality: Within(0.0, 1.0),
        min_points: Int(1, 100_000),
        min_quality_of_recent: Within(0.0, 1.0),
        normal_radius_m: Above(0.0, 5.0),
        odom_max_speed_mps: Above(0.0, 100.0),
        odom_max_turn_deg_per_s: Above(0.0, 10_000.0),
        disagreement_margin: Within(0.0, 1.0),
    })?;
    Ok(())
}

/// `[control]`: the upper ends that `ControlConfig::validate` (which checks
/// signs and orderings) leaves open.
fn validate_control_ranges(c: &Checker<'_>, k: &ControlConfig) -> Result<(), ConfigError> {
    limits!(c, "control", k, {
        wall_distance_m: Within(0.0, 5.0),
        max_accel_mps2: Within(0.0, 10.0),
        max_turn_accel_radps2: Within(0.0, 50.0),
        stale_laser_ms: Int(1, 10_000),
        stale_sonar_ms: Int(1, 10_000),
        robot_radius_m: Within(0.0, 2.0),
        safety_distance_m: Within(0.0, 5.0),
        slow_distance_m: Within(0.0, 10.0),
        backoff_distance_m: Within(0.0, 2.0),
    })?;
    c.within(
        "control.backoff_turn_radps",
        k.backoff_turn_radps,
        0.0,
        k.max_turn_radps,
    )
    .map_err(at_most("control.max_turn_radps"))?;
    for (key, peaks) in [
        ("control.fuzzy_side_peaks_m", &k.fuzzy_side_peaks_m),
        ("control.fuzzy_front_peaks_m", &k.fuzzy_front_peaks_m),
    ] {
        if let Some(p) = peaks {
            if p.iter().any(|&v| v > 50.0) {
                return Err(c.err(
                    key,
                    format!("expected distances of at most 50 m, got {p:?}"),
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_of(text: &str) -> ConfigError {
        Config::from_toml_str(text, "robot.toml").expect_err("must be refused")
    }

    #[test]
    fn empty_file_gives_the_magellan_pro_defaults() {
        let c = Config::from_toml_str("", "robot.toml").expect("defaults are valid");
        assert_eq!(c.base.session.conversions, Conversions::default());
        assert_eq!(c.base.session.sonar_layout.poses.len(), 16);
        assert_eq!(c.laser.variant.beam_count(), 361);
        assert_eq!(c.control_period, Duration::from_millis(50));
        assert_eq!(c.mapping_period, Duration::from_millis(100));
    }

    #[test]
    fn bad_values_are_refused_naming_the_file_the_key_and_its_line() {
        // (text, the key it must name): each section's keys, including those
        // the first validation never looked at.
        let cases: &[(&str, &str)] = &[
            ("[base]\ntrans_accel_mps2 = -1.0\n", "base.trans_accel_mps2"),
            ("[base]\ndist_units_per_m = 0\n", "base.dist_units_per_m"),
            (
                "[base]\ncommand_period_ms = 200\ncommand_timeout_ms = 100\n",
                "base.command_timeout_ms",
            ),
            (
                "[base]\nsilence_timeout_ms = 50\n",
                "base.silence_timeout_ms",
            ),
            ("[base]\ndevice = \"\"\n", "base.device"),
            ("[sonar]\nbanks = [8, 4]\n", "sonar.transducer"),
            ("[sonar]\nbanks = []\n", "sonar.banks"),
            (
                "[sonar]\nbanks = [1]\n[[sonar.transducer]]\nx_m = 9.0\ny_m = 0.0\nyaw_deg = 0.0\n",
                "sonar.transducer[0].x_m",
            ),
            ("[laser]\nbaud = 57600\n", "laser.baud"),
            ("[laser]\nfov_deg = 90\n", "laser.fov_deg"),
            (
                "[laser]\nfov_deg = 180\nresolution_deg = 0.25\n",
                "laser.resolution_deg",
            ),
            ("[laser]\nunits = \"inch\"\n", "laser.units"),
            ("[laser]\nbaud = 500000\n", "laser.probe_500k"),
            (
                "[runtime]\ncontrol_rate_hz = 1000.0\n",
                "runtime.control_rate_hz",
            ),
            (
                "[output]\ncheckpoint_interval_s = 0.0\n",
                "output.checkpoint_interval_s",
            ),
            (
                "[mapping.grid]\ncell_size_m = 0.0\n",
                "mapping.grid.cell_size_m",
            ),
            (
                "[base]\ndist_units_per_m = 1e300\n",
                "base.dist_units_per_m",
            ),
            (
                "[sonar]\nping_delay_us = 4000000000\n",
                "sonar.ping_delay_us",
            ),
            ("[sonar]\nset_delay_us = 2000000\n", "sonar.set_delay_us"),
            (
                "[mapping.grid]\nlog_odds_max = 40.0\n",
                "mapping.grid.log_odds_max",
            ),
            (
                "[mapping.grid]\nlog_odds_min = 0.0\n",
                "mapping.grid.log_odds_min",
            ),
            (
                "[mapping.grid]\noccupied_threshold = 0.4\n",
                "mapping.grid.occupied_threshold",
            ),
            (
                "[mapping.grid]\nfree_threshold = 0.7\n",
                "mapping.grid.free_threshold",
            ),
            (
                "[mapping.grid]\nmax_extent_m = 0.0\n",
                "mapping.grid.max_extent_m",
            ),
            (
                "[mapping.grid]\nmax_extent_m = 1e9\n",
                "mapping.grid.max_extent_m",
            ),
            ("[mapping.laser]\nalpha = 0.0\n", "mapping.laser.alpha"),
            ("[mapping.laser]\np_max = 1.0\n", "mapping.laser.p_max"),
            (
                "[mapping.sonar]\nsigma_theta_deg = -1.0\n",
                "mapping.sonar.sigma_theta_deg",
            ),
            (
                "[mapping.sonar]\nband_sigmas = [1.0, 1.0, 1e9, 1.0]\n",
                "mapping.sonar.band_sigmas",
            ),
            (
                "[mapping.sonar]\nmax_usable_range_m = 1e6\n",
                "mapping.sonar.max_usable_range_m",
            ),
            (
                "[mapping.fusion]\nsonar_hold_ms = 100000000\n",
                "mapping.fusion.sonar_hold_ms",
            ),
            (
                "[mapping.fusion]\nsonar_arc_within_deg = 120.0\n",
                "mapping.fusion.sonar_arc_within_deg",
            ),
            (
                "[mapping.fusion]\nsonar_arc_readings = 0\n",
                "mapping.fusion.sonar_arc_readings",
            ),
            ("[matcher]\ncell_size_m = 0.0\n", "matcher.cell_size_m"),
            (
                "[matcher]\nlocal_map_scans = 0\n",
                "matcher.local_map_scans",
            ),
            ("[matcher]\nfield_sigma_m = 0.0\n", "matcher.field_sigma_m"),
            ("[matcher]\nmax_range_m = 0.05\n", "matcher.max_range_m"),
            (
                "[matcher]\nlikelihood_floor = 0.0\n",
                "matcher.likelihood_floor",
            ),
            (
                "[matcher]\nodom_sigma_xy_m = 0.0\n",
                "matcher.odom_sigma_xy_m",
            ),
            (
                "[matcher]\nwindow_min_xy_m = 3.0\n",
                "matcher.window_min_xy_m",
            ),
            (
                "[matcher]\nangle_step_min_deg = 0.0\n",
                "matcher.angle_step_min_deg",
            ),
            (
                "[matcher]\nretry_window_scale = 0.5\n",
                "matcher.retry_window_scale",
            ),
            ("[matcher]\nmin_points = 0\n", "matcher.min_points"),
            ("[matcher]\nmin_quality = 2.0\n", "matcher.min_quality"),
            (
                "[control]\nstale_sonar_ms = 100000000\n",
                "control.stale_sonar_ms",
            ),
            (
                "[control]\nwall_distance_m = 500.0\n",
                "control.wall_distance_m",
            ),
            (
                "[control]\nbackoff_turn_radps = 3.0\n",
                "control.backoff_turn_radps",
            ),
        ];
        for (text, key) in cases {
            let e = err_of(text);
            let shown = e.to_string();
            assert!(shown.starts_with("robot.toml: "), "{shown}");
            assert!(
                shown.contains(key),
                "{text:?} gave {shown:?}, expected it to name {key}"
            );
            assert_eq!(e.key.as_deref(), Some(*key), "{text:?} gave {e}");
            // The line of the named key.
            let name = key.rsplit('.').next().unwrap_or(key);
            let line = text
                .lines()
                .position(|l| l.split('=').next().map(str::trim) == Some(name))
                .map(|i| i + 1);
            assert_eq!(e.line, line, "{text:?} gave {e}");
        }
    }

    #[test]
    fn unknown_keys_and_wrong_types_are_refused_with_the_line() {
        let e = err_of("[base]\ntrans_accel = 1.0\n");
        let s = e.to_string();
        assert_eq!(e.key.as_deref(), Some("base.trans_accel"), "{s}");
        assert!(s.contains("line 2") && s.contains("unknown field"), "{s}");
        let e = err_of("[robot]\nname = \"m\"\n\n[laser]\nbaud = \"fast\"\n");
        let s = e.to_string();
        assert_eq!(e.key.as_deref(), Some("laser.baud"), "{s}");
        assert!(s.contains("line 5") && s.contains("invalid type"), "{s}");
        let e = err_of("[colour]\nred = 1\n");
        assert!(e.to_string().contains("colour"), "{e}");
    }

    #[test]
    fn a_comment_after_a_table_header_never_leaks_into_the_key() {
        let e = err_of("[laser]   # SICK LMS 291\nbaud = \"fast\"\n");
        assert_eq!(e.key.as_deref(), Some("laser.baud"), "{e}");
        assert_eq!(e.line, Some(2), "{e}");
        let e = err_of("[mapping.grid]  # cells\ncell = 0.05\n");
        assert_eq!(e.key.as_deref(), Some("mapping.grid.cell"), "{e}");
        let e = err_of(
            "[sonar] # ring\nbanks = [1]\n[[sonar.transducer]]  # one\nx_m = 0.0\nyaw = 1\n",
        );
        assert_eq!(e.key.as_deref(), Some("sonar.transducer[0].yaw"), "{e}");
        assert_eq!(e.line, Some(5), "{e}");
        // A syntax error (no tree to look in) still gets a clean key.
        let e = err_of("[laser]   # SICK LMS 291\nbaud = [38400\n");
        assert_eq!(e.key.as_deref(), Some("laser.baud"), "{e}");
        assert_eq!(e.line, Some(2), "{e}");
    }

    #[test]
    fn value_errors_name_their_line_as_syntax_errors_do() {
        let text = "[robot]\nname = \"m\"\n\n[base]   # RFLEX\n# accel\ntrans_accel_mps2 = -1.0\n";
        let e = err_of(text);
        assert_eq!(e.line, Some(6), "{e}");
        assert!(
            e.to_string()
                .starts_with("robot.toml: line 6: key `base.trans_accel_mps2`: "),
            "{e}"
        );
        let e = err_of(
            "[sonar]\nbanks = [1]\n[[sonar.transducer]]\nx_m = 9.0\ny_m = 0.0\nyaw_deg = 0.0\n",
        );
        assert_eq!(e.line, Some(4), "{e}");
        let e = err_of("[matcher]\n\n\ncell_size_m = 0.0\n");
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(4), Some("matcher.cell_size_m")),
            "{e}"
        );
        let e = err_of("[control]\nmax_speed_mps = 0.0\n");
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(2), Some("control.max_speed_mps")),
            "{e}"
        );
        // A key left at its default has no line to name.
        let e = err_of("[base]\ncommand_period_ms = 900\n");
        assert_eq!(e.key.as_deref(), Some("base.command_timeout_ms"), "{e}");
        assert_eq!(e.line, None, "{e}");
    }

    #[test]
    fn products_that_size_memory_are_bounded() {
        // Each key alone is in range; together they would ask for gigabytes.
        let e = err_of("[matcher]\ncell_size_m = 0.01\nlocal_map_extent_m = 100.0\n");
        assert_eq!(e.key.as_deref(), Some("matcher.local_map_extent_m"), "{e}");
        assert!(e.message.contains("MiB"), "{e}");
        let e = err_of("[matcher]\ncell_size_m = 0.02\nlocal_map_extent_m = 16.0\nwindow_max_xy_m = 20.0\nwindow_max_theta_deg = 180.0\nangle_step_min_deg = 0.01\n");
        assert_eq!(e.key.as_deref(), Some("matcher.window_max_xy_m"), "{e}");
        assert!(e.message.contains("candidates"), "{e}");
        let e = err_of("[matcher]\ncell_size_m = 0.04\nfield_sigma_m = 1.0\n");
        assert_eq!(e.key.as_deref(), Some("matcher.field_sigma_m"), "{e}");
        let e = err_of("[mapping.grid]\ncell_size_m = 0.01\nmax_extent_m = 100000.0\n");
        assert_eq!(e.key.as_deref(), Some("mapping.grid.max_extent_m"), "{e}");
        assert!(e.message.contains("tile index"), "{e}");
        // The shipped files pass.
        for (name, text) in [
            (
                "magellan-pro.toml",
                include_str!("../config/magellan-pro.toml"),
            ),
            ("sim.toml", include_str!("../config/sim.toml")),
        ] {
            Config::from_toml_str(text, name).unwrap_or_else(|e| panic!("{e}"));
        }
    }

    #[test]
    fn the_local_map_is_sized_by_the_lasers_own_range() {
        // The robot's mm mode: 8.18 m, so four times 9.182 m; cm mode's
        // 81.8 m is past the matched 30 m and the 64 m cap.
        let mm = Config::from_toml_str(include_str!("../config/sim.toml"), "sim.toml")
            .unwrap_or_else(|e| panic!("{e}"));
        let m = mm.pipeline_config().matcher;
        let r = m.laser_range_m.expect("the daemon knows its laser");
        assert!((r - 8.182).abs() < 1e-9, "{r}");
        assert!((m.local_map_side_m() - 4.0 * (8.182 + 1.0)).abs() < 1e-9);
        let cm = Config::from_toml_str(
            &format!(
                "{}
",
                include_str!("../config/sim.toml")
            )
            .replace("units = \"mm\"", "units = \"cm\""),
            "sim-cm.toml",
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let m = cm.pipeline_config().matcher;
        assert!((m.laser_range_m.expect("range") - 81.82).abs() < 1e-9);
        assert_eq!(m.local_map_side_m(), m.local_map_extent_m);
        // An unknown range (a log that does not say) keeps the key's side,
        // and the key stays the largest the window may be.
        let mut m = MatcherConfig::default();
        assert_eq!(m.local_map_side_m(), 64.0);
        m.laser_range_m = Some(8.183);
        m.local_map_extent_m = 20.0;
        assert_eq!(m.local_map_side_m(), 20.0);
        m.laser_range_m = Some(f64::NAN);
        assert_eq!(m.local_map_side_m(), 20.0);
    }

    #[test]
    fn devices_must_be_character_devices_or_links_to_one() {
        let dir = std::env::temp_dir().join(format!("fusemap-config-dev-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("not-a-port");
        std::fs::write(&file, b"").expect("file");
        let link = dir.join("by-id-link");
        std::os::unix::fs::symlink("/dev/null", &link).expect("link");
        let dangling = dir.join("gone");
        std::os::unix::fs::symlink(dir.join("nothing"), &dangling).expect("link");
        let with = |base: &Path, laser: &Path| {
            Config::from_toml_str(
                &format!(
                    "[base]\ndevice = \"{}\"\n[laser]\ndevice = \"{}\"\n",
                    base.display(),
                    laser.display()
                ),
                "r.toml",
            )
            .expect("valid values")
            .check_devices()
        };
        with(Path::new("/dev/null"), &link).expect("a character device and a link to one");
        let e = with(&file, &link).expect_err("a regular file");
        assert_eq!(e.key.as_deref(), Some("base.device"));
        assert!(e.message.contains("not a character device"), "{e}");
        let e = with(Path::new("/dev/null"), &dir).expect_err("a directory");
        assert_eq!(e.key.as_deref(), Some("laser.device"));
        assert!(e.message.contains("a directory"), "{e}");
        let e = with(&dangling, &link).expect_err("a dangling link");
        assert!(e.message.contains("does not exist"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn output_dir_must_be_a_writable_directory_or_creatable() {
        let dir = std::env::temp_dir().join(format!("fusemap-config-out-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("a-file");
        std::fs::write(&file, b"x").expect("file");
        check_writable_dir(&dir).expect("an existing directory");
        check_writable_dir(&dir.join("new/deeper")).expect("creatable");
        assert!(!dir.join("new").exists(), "checking creates nothing");
        let e = check_writable_dir(&file).expect_err("a file");
        assert!(e.contains("not a directory"), "{e}");
        let e = check_writable_dir(&file.join("sub")).expect_err("under a file");
        assert!(e.contains("cannot"), "{e}");
        let left: Vec<_> = std::fs::read_dir(&dir).expect("ls").collect();
        assert_eq!(left.len(), 1, "the probe is removed: {left:?}");
        let c = Config::from_toml_str(
            &format!("[output]\ndir = \"{}\"\n", file.display()),
            "r.toml",
        )
        .expect("valid values");
        let e = c.check_output_dir().expect_err("a file");
        assert_eq!(e.key.as_deref(), Some("output.dir"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn missing_device_is_named() {
        let c = Config::from_toml_str(
            "[base]\ndevice = \"/dev/does-not-exist-fusemap\"\n",
            "r.toml",
        )
        .expect("valid");
        let e = c.check_devices().expect_err("missing");
        assert_eq!(e.key.as_deref(), Some("base.device"));
        assert!(e.to_string().contains("/dev/does-not-exist-fusemap"));
    }

    #[test]
    fn record_and_live_keys_are_checked_and_errors_name_the_line() {
        let cases: &[(&str, &str, usize)] = &[
            ("[record]\nmax_file_mib = 0\n", "record.max_file_mib", 2),
            ("[record]\nmaps_period_s = 0.0\n", "record.maps_period_s", 2),
            (
                "[record]\nmcap_compression = \"lz5\"\n",
                "record.mcap_compression",
                2,
            ),
            ("[record]\nmax_map_cells = 10\n", "record.max_map_cells", 2),
            (
                "[live]\nenabled = true\nlisten = \"robot\"\n",
                "live.listen",
                3,
            ),
            (
                "[live]\nenabled = true\nmax_clients = 0\n",
                "live.max_clients",
                3,
            ),
            (
                "[live]\nenabled = true\nclient_buffer_kib = 1\n",
                "live.client_buffer_kib",
                3,
            ),
            ("[live]\nport = 8765\n", "live.port", 2),
        ];
        for (text, key, line) in cases {
            let e = err_of(text);
            assert_eq!(e.key.as_deref(), Some(*key), "{text:?}: {e}");
            assert_eq!(e.line, Some(*line), "{text:?}: {e}");
        }
    }

    #[test]
    fn recording_and_the_live_view_are_off_unless_asked_and_local_by_default() {
        let c = Config::from_toml_str("", "robot.toml").expect("defaults");
        assert!(!c.record.any(), "{:?}", c.record);
        let c = Config::from_toml_str(
            "[record]\ndir = \"/tmp/logs\"\nmcap = \"/tmp/r.mcap\"\n[live]\nenabled = true\n",
            "robot.toml",
        )
        .expect("on");
        assert_eq!(c.record.carmen_dir, Some(PathBuf::from("/tmp/logs")));
        assert_eq!(c.record.mcap, Some(PathBuf::from("/tmp/r.mcap")));
        let live = c.record.live.expect("live");
        assert!(live.listen.ip().is_loopback(), "{}", live.listen);
        assert_eq!(live.listen.port(), 8765);
    }
}
