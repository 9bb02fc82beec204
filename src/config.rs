//! The per-robot configuration file: raw TOML as written, then validated.
//!
//! Owns the two stages of configuration (ripgrep's pattern): `Raw*` structs
//! mirror the file exactly and refuse unknown keys; [`Config::from_toml_str`]
//! turns them into the typed settings of the drivers, the mapping core and
//! the loops, checking every value's range. Every error names the file, the
//! key and what was expected, so a bad file is refused before any motion.
//! Keys carry their units (`_ms`, `_m`, `_deg`, `_mps`). It never opens a
//! device; [`Config::check_devices`] only looks that the paths exist.

use std::fmt;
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
use crate::matching::MatcherConfig;

/// A configuration file that cannot be used, with where and why.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file (or "<memory>").
    pub source: String,
    /// The dotted key, when known (e.g. `base.trans_accel_mps2`).
    pub key: Option<String>,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.key {
            Some(k) => write!(f, "{}: key `{}`: {}", self.source, k, self.message),
            None => write!(f, "{}: {}", self.source, self.message),
        }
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
    control: ControlConfig,
    #[serde(default)]
    runtime: RawRuntime,
    #[serde(default)]
    output: RawOutput,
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
    pub control: ControlConfig,
    pub mapping_period: Duration,
    pub control_period: Duration,
    pub output_dir: PathBuf,
    pub checkpoint_interval: Duration,
}

struct Checker<'a> {
    source: &'a str,
}

impl Checker<'_> {
    fn err(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError {
            source: self.source.to_string(),
            key: Some(key.to_string()),
            message: message.into(),
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("expected a number > 0, got {v}")))
        }
    }

    fn within(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(key, format!("expected a number in [{lo}, {hi}], got {v}")))
        }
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

fn toml_error(source: &str, text: &str, e: &toml::de::Error) -> ConfigError {
    // Name the line and, from the text around it, the dotted key: the last
    // `[table]` header above the line plus the key on the line.
    let msg = e.message().trim().to_string();
    let Some(span) = e.span() else {
        return ConfigError {
            source: source.to_string(),
            key: None,
            message: msg,
        };
    };
    let start = span.start.min(text.len());
    let line_no = text[..start].matches('\n').count() + 1;
    let line = text.lines().nth(line_no - 1).unwrap_or("").trim();
    let above: Vec<&str> = text.lines().take(line_no).collect();
    let table = above
        .iter()
        .rev()
        .map(|l| l.trim())
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    let key = if line.starts_with('[') {
        Some(
            line.trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_string(),
        )
    } else {
        line.split('=')
            .next()
            .map(str::trim)
            .filter(|k| !k.is_empty())
            .map(|k| match &table {
                Some(t) => format!("{t}.{k}"),
                None => k.to_string(),
            })
    };
    ConfigError {
        source: source.to_string(),
        key,
        message: format!("line {line_no}: {msg}"),
    }
}

impl Config {
    /// Reads and validates a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let source = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            source: source.clone(),
            key: None,
            message: format!("cannot read: {e}"),
        })?;
        Config::from_toml_str(&text, &source)
    }

    /// Parses and validates TOML text; `source` names it in errors.
    pub fn from_toml_str(text: &str, source: &str) -> Result<Config, ConfigError> {
        let raw: RawConfig = toml::from_str(text).map_err(|e| toml_error(source, text, &e))?;
        Config::validate(raw, source)
    }

    fn validate(raw: RawConfig, source: &str) -> Result<Config, ConfigError> {
        let c = Checker { source };
        let robot_radius_m = c.within("robot.radius_m", raw.robot.radius_m, 0.05, 2.0)?;
        if raw.robot.name.trim().is_empty() {
            return Err(c.err("robot.name", "expected a non-empty name"));
        }

        let b = &raw.base;
        let conversions = Conversions {
            dist_units_per_m: c.positive("base.dist_units_per_m", b.dist_units_per_m)?,
            angle_units_per_rad: c.positive("base.angle_units_per_rad", b.angle_units_per_rad)?,
            sonar_units_per_mm: c.positive("base.sonar_units_per_mm", b.sonar_units_per_mm)?,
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
                let k = |f: &str| format!("sonar.transducer[{i}].{f}");
                c.within(&k("x_m"), t.x_m, -2.0, 2.0)?;
                c.within(&k("y_m"), t.y_m, -2.0, 2.0)?;
                c.within(&k("yaw_deg"), t.yaw_deg, -360.0, 360.0)?;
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

        let m = &raw.mapping;
        c.within("mapping.grid.cell_size_m", m.grid.cell_size_m, 0.01, 1.0)?;

        // The control limits may not exceed what the base accepts.
        let ctl = &raw.control;
        if let Err(m) = ctl.validate() {
            let key = m.split_whitespace().next().unwrap_or("control").to_string();
            return Err(ConfigError {
                source: source.to_string(),
                key: Some(key),
                message: m,
            });
        }
        if ctl.max_speed_mps > raw.base.max_speed_mps {
            return Err(c.err(
                "control.max_speed_mps",
                format!(
                    "expected at most base.max_speed_mps ({}), got {}",
                    raw.base.max_speed_mps, ctl.max_speed_mps
                ),
            ));
        }
        if ctl.max_turn_radps > raw.base.max_turn_radps {
            return Err(c.err(
                "control.max_turn_radps",
                format!(
                    "expected at most base.max_turn_radps ({}), got {}",
                    raw.base.max_turn_radps, ctl.max_turn_radps
                ),
            ));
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

        Ok(Config {
            source: source.to_string(),
            robot_name: raw.robot.name.clone(),
            robot_radius_m,
            base_device: c.path("base.device", &raw.base.device)?,
            base,
            laser,
            mapping: raw.mapping.clone(),
            matcher: raw.matcher.clone(),
            control: raw.control.clone(),
            mapping_period: Duration::from_secs_f64(1.0 / mapping_hz),
            control_period: Duration::from_secs_f64(1.0 / control_hz),
            output_dir: c.path("output.dir", &raw.output.dir)?,
            checkpoint_interval: Duration::from_secs_f64(checkpoint),
        })
    }

    /// The mapping pipeline this robot runs (the same for `run` and `sim`).
    pub fn pipeline_config(&self) -> crate::pipeline::PipelineConfig {
        crate::pipeline::PipelineConfig {
            mapper: self.mapping.clone(),
            matcher: self.matcher.clone(),
            use_odometry: true,
        }
    }

    /// Checks that both serial devices exist (for `run` and `check-config`).
    pub fn check_devices(&self) -> Result<(), ConfigError> {
        for (key, p) in [
            ("base.device", &self.base_device),
            ("laser.device", &self.laser.device),
        ] {
            if !p.exists() {
                return Err(ConfigError {
                    source: self.source.clone(),
                    key: Some(key.into()),
                    message: format!(
                        "device {} does not exist (is the adapter plugged in?)",
                        p.display()
                    ),
                });
            }
        }
        Ok(())
    }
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
    fn bad_configs_name_the_file_and_key() {
        // (text, expected key or fragment in the message)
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
        ];
        for (text, key) in cases {
            let e = err_of(text);
            let shown = e.to_string();
            assert!(shown.starts_with("robot.toml: "), "{shown}");
            assert!(
                shown.contains(key),
                "{text:?} gave {shown:?}, expected it to name {key}"
            );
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
}
