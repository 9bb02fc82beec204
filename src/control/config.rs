//! The control thread's settings: `[control]` in the daemon's TOML.
//!
//! Owns the raw keys as written (every key carries its unit), their defaults
//! for the Magellan Pro, and [`ControlConfig::validate`], which names the bad
//! key. It must never read files or the environment: the daemon's config
//! loader hands it a parsed table. Implements the tunable parts of `docs/model.md`'s
//! "Fuzzy wall follower" (target distance, side, membership breakpoints).

use serde::Deserialize;

/// Which wall the follower keeps beside it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WallSide {
    /// The paper's set-up: the wall on the robot's right, d_R at −70°…−90°.
    #[default]
    Right,
    /// Mirror image: d_R at +70°…+90°, d_F at 0°…+20°, ω negated.
    Left,
}

impl WallSide {
    /// +1 for the right wall, −1 for the left: multiplies bearings and ω so
    /// the fuzzy core only ever reasons about a wall on the right.
    pub fn mirror(self) -> f64 {
        match self {
            WallSide::Right => 1.0,
            WallSide::Left => -1.0,
        }
    }
}

/// What the robot does with its time (`control.mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveMode {
    /// Explore the building to completion: drive to the fused map's
    /// frontiers on planned paths, then back to the start, and stand
    /// (docs/control.md, "Exploration").
    #[default]
    Explore,
    /// The paper's robot: follow the wall on `side` for ever, with obstacle
    /// avoidance; no map is used to steer.
    WallFollow,
}

impl DriveMode {
    /// The spelling in config files.
    pub fn name(self) -> &'static str {
        match self {
            DriveMode::Explore => "explore",
            DriveMode::WallFollow => "wall_follow",
        }
    }
}

/// Everything the controller is configured with. All distances are from the
/// robot's centre (the paper's 0.8 m is centre to wall).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Exploration to completion (the default) or pure wall following.
    pub mode: DriveMode,
    /// How often the exploration planner plans.
    pub plan_period_ms: u64,
    /// Frontiers shorter than this are not worth a trip.
    pub frontier_min_m: f64,
    /// A goal whose path has not shortened by 0.3 m in this long is given up.
    pub goal_timeout_s: f64,
    /// The robot counts as stuck when, meaning to travel, it has stayed
    /// within `stuck_radius_m` for `stuck_window_s`.
    pub stuck_window_s: f64,
    pub stuck_radius_m: f64,
    /// Back at the start means within this of it.
    pub home_tolerance_m: f64,
    /// A plan older than this is not followed (the planner has stopped):
    /// the robot follows the wall instead.
    pub stale_plan_ms: u64,
    /// Target distance from the robot's centre to the followed wall.
    pub wall_distance_m: f64,
    /// Which wall to follow.
    pub side: WallSide,
    /// Largest forward or backward speed ever commanded.
    pub max_speed_mps: f64,
    /// Largest turn rate ever commanded (either sense).
    pub max_turn_radps: f64,
    /// Largest change of commanded speed per second (both speeding up and
    /// slowing down, except the immediate safety stop).
    pub max_accel_mps2: f64,
    /// Largest change of commanded turn rate per second.
    pub max_turn_accel_radps2: f64,
    /// A battery below this many volts stops the robot until it reads at
    /// least 0.5 V more (charged; a battery sags under load and recovers at
    /// rest, so without the margin it would stop and start); 0 disables.
    /// Off by default: the Magellan's battery reading has no confirmed
    /// calibration (firmware-notes/magellan-pro.md).
    pub low_battery_stop_v: f64,
    /// A laser scan older than this stops the robot.
    pub stale_laser_ms: u64,
    /// When the newest sonar reading is older than this the robot stops;
    /// single readings older than this are left out of the ranges.
    pub stale_sonar_ms: u64,
    /// The robot's radius (Magellan Pro: 40.6 cm diameter).
    pub robot_radius_m: f64,
    /// Anything nearer than this (centre to obstacle) hands control from the
    /// follower to obstacle avoidance.
    pub safety_distance_m: f64,
    /// The follower's speed is scaled down linearly as the nearest obstacle
    /// ahead (±60°) comes from this distance to `safety_distance_m`.
    pub slow_distance_m: f64,
    /// How far to reverse after a bumper hit.
    pub backoff_distance_m: f64,
    /// Speed while reversing after a bumper hit.
    pub backoff_speed_mps: f64,
    /// How far to turn away after reversing.
    pub backoff_turn_deg: f64,
    /// Turn rate while turning away.
    pub backoff_turn_radps: f64,
    /// Peaks of the side-distance sets VN, N, OK, F, VF; `None` derives them
    /// from `wall_distance_m` and `robot_radius_m` (see `fuzzy::side_peaks`).
    pub fuzzy_side_peaks_m: Option<[f64; 5]>,
    /// Peaks of the front-distance sets VN, N, M, OK, F; `None` derives them
    /// (see `fuzzy::front_peaks`).
    pub fuzzy_front_peaks_m: Option<[f64; 5]>,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            mode: DriveMode::Explore,
            plan_period_ms: 1000,
            frontier_min_m: 0.3,
            goal_timeout_s: 20.0,
            stuck_window_s: 10.0,
            stuck_radius_m: 0.3,
            home_tolerance_m: 0.3,
            stale_plan_ms: 5000,
            wall_distance_m: 0.8,
            side: WallSide::Right,
            max_speed_mps: 0.4,
            max_turn_radps: 1.0,
            max_accel_mps2: 0.5,
            max_turn_accel_radps2: 2.0,
            // At 38400 baud a 361-beam telegram takes ~190 ms on the line, so
            // a scan is ~0.2 s old when it arrives and the next one comes
            // ~0.2 s later: 600 ms is about one lost scan. At 500 kbaud,
            // 200 ms would do (the daemon's config check enforces a floor).
            low_battery_stop_v: 0.0,
            stale_laser_ms: 600,
            // The ring fires in banks; a full sweep of 16 takes ~0.3 s.
            stale_sonar_ms: 500,
            robot_radius_m: 0.203,
            safety_distance_m: 0.4,
            slow_distance_m: 0.65,
            backoff_distance_m: 0.15,
            backoff_speed_mps: 0.1,
            backoff_turn_deg: 30.0,
            backoff_turn_radps: 0.6,
            fuzzy_side_peaks_m: None,
            fuzzy_front_peaks_m: None,
        }
    }
}

fn positive(key: &str, value: f64) -> Result<(), String> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(format!("control.{key} must be > 0, got {value}"))
    }
}

fn increasing(key: &str, peaks: &[f64; 5]) -> Result<(), String> {
    let finite = peaks.iter().all(|p| p.is_finite() && *p > 0.0);
    let sorted = peaks.windows(2).all(|w| w[0] < w[1]);
    if finite && sorted {
        Ok(())
    } else {
        Err(format!(
            "control.{key} must be 5 positive, strictly increasing distances, got {peaks:?}"
        ))
    }
}

impl ControlConfig {
    /// Checks ranges and consistency; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        positive("wall_distance_m", self.wall_distance_m)?;
        positive("max_speed_mps", self.max_speed_mps)?;
        positive("max_turn_radps", self.max_turn_radps)?;
        positive("max_accel_mps2", self.max_accel_mps2)?;
        positive("max_turn_accel_radps2", self.max_turn_accel_radps2)?;
        positive("robot_radius_m", self.robot_radius_m)?;
        positive("safety_distance_m", self.safety_distance_m)?;
        positive("slow_distance_m", self.slow_distance_m)?;
        positive("backoff_distance_m", self.backoff_distance_m)?;
        positive("backoff_speed_mps", self.backoff_speed_mps)?;
        positive("backoff_turn_radps", self.backoff_turn_radps)?;
        if !(self.backoff_turn_deg.is_finite() && (0.0..=180.0).contains(&self.backoff_turn_deg)) {
            return Err(format!(
                "control.backoff_turn_deg must be within 0..=180, got {}",
                self.backoff_turn_deg
            ));
        }
        if !(self.low_battery_stop_v.is_finite() && (0.0..=60.0).contains(&self.low_battery_stop_v))
        {
            return Err(format!(
                "control.low_battery_stop_v must be within 0..=60 (0: off), got {}",
                self.low_battery_stop_v
            ));
        }
        if !(50..=60_000).contains(&self.plan_period_ms) {
            return Err(format!(
                "control.plan_period_ms must be within 50..=60000, got {}",
                self.plan_period_ms
            ));
        }
        if self.stale_plan_ms < 2 * self.plan_period_ms {
            return Err(format!(
                "control.stale_plan_ms ({}) must be at least twice control.plan_period_ms ({})",
                self.stale_plan_ms, self.plan_period_ms
            ));
        }
        positive("frontier_min_m", self.frontier_min_m)?;
        positive("goal_timeout_s", self.goal_timeout_s)?;
        positive("stuck_window_s", self.stuck_window_s)?;
        positive("stuck_radius_m", self.stuck_radius_m)?;
        positive("home_tolerance_m", self.home_tolerance_m)?;
        for (key, v, hi) in [
            ("frontier_min_m", self.frontier_min_m, 10.0),
            ("goal_timeout_s", self.goal_timeout_s, 3600.0),
            ("stuck_window_s", self.stuck_window_s, 600.0),
            ("stuck_radius_m", self.stuck_radius_m, 5.0),
            ("home_tolerance_m", self.home_tolerance_m, 5.0),
        ] {
            if v > hi {
                return Err(format!("control.{key} must be at most {hi}, got {v}"));
            }
        }
        if self.stale_laser_ms == 0 {
            return Err("control.stale_laser_ms must be > 0".into());
        }
        if self.stale_sonar_ms == 0 {
            return Err("control.stale_sonar_ms must be > 0".into());
        }
        if self.safety_distance_m <= self.robot_radius_m {
            return Err(format!(
                "control.safety_distance_m ({}) must exceed control.robot_radius_m ({})",
                self.safety_distance_m, self.robot_radius_m
            ));
        }
        if self.slow_distance_m <= self.safety_distance_m {
            return Err(format!(
                "control.slow_distance_m ({}) must exceed control.safety_distance_m ({})",
                self.slow_distance_m, self.safety_distance_m
            ));
        }
        if self.wall_distance_m <= self.safety_distance_m {
            return Err(format!(
                "control.wall_distance_m ({}) must exceed control.safety_distance_m ({}), \
                 or following would trigger avoidance",
                self.wall_distance_m, self.safety_distance_m
            ));
        }
        if self.backoff_speed_mps > self.max_speed_mps {
            return Err(format!(
                "control.backoff_speed_mps ({}) must not exceed control.max_speed_mps ({})",
                self.backoff_speed_mps, self.max_speed_mps
            ));
        }
        if let Some(p) = &self.fuzzy_side_peaks_m {
            increasing("fuzzy_side_peaks_m", p)?;
        }
        if let Some(p) = &self.fuzzy_front_peaks_m {
            increasing("fuzzy_front_peaks_m", p)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_match_the_robot() {
        let c = ControlConfig::default();
        assert_eq!(c.validate(), Ok(()));
        assert_eq!(c.wall_distance_m, 0.8);
        assert_eq!(c.robot_radius_m, 0.203);
        assert_eq!(c.side, WallSide::Right);
        assert_eq!(
            c.mode,
            DriveMode::Explore,
            "the mode that finishes the building"
        );
    }

    #[test]
    fn mode_is_explore_or_wall_follow_and_nothing_else() {
        let c: ControlConfig = toml::from_str("mode = \"wall_follow\"\n").expect("parses");
        assert_eq!(c.mode, DriveMode::WallFollow);
        let c: ControlConfig = toml::from_str("mode = \"explore\"\n").expect("parses");
        assert_eq!(c.mode, DriveMode::Explore);
        assert!(toml::from_str::<ControlConfig>("mode = \"wander\"\n").is_err());
        let c = ControlConfig {
            stale_plan_ms: 1500,
            ..ControlConfig::default()
        };
        assert!(c
            .validate()
            .expect_err("stale before two plans")
            .contains("control.stale_plan_ms"));
        let c = ControlConfig {
            stuck_radius_m: 0.0,
            ..ControlConfig::default()
        };
        assert!(c
            .validate()
            .expect_err("zero")
            .contains("control.stuck_radius_m"));
    }

    #[test]
    fn partial_toml_keeps_defaults_and_unknown_keys_are_refused() {
        let c: ControlConfig =
            toml::from_str("side = \"left\"\nmax_speed_mps = 0.3\n").expect("parses");
        assert_eq!(c.side, WallSide::Left);
        assert_eq!(c.max_speed_mps, 0.3);
        assert_eq!(c.wall_distance_m, 0.8);
        let bad = toml::from_str::<ControlConfig>("max_speed = 0.3\n");
        assert!(bad.is_err(), "a key without its unit must be refused");
        let bad_side = toml::from_str::<ControlConfig>("side = \"up\"\n");
        assert!(bad_side.is_err());
    }

    #[test]
    fn validate_names_the_bad_key() {
        let c = ControlConfig {
            max_speed_mps: 0.0,
            ..ControlConfig::default()
        };
        let e = c.validate().expect_err("zero speed");
        assert!(e.contains("control.max_speed_mps must be > 0"), "{e}");

        let c = ControlConfig {
            safety_distance_m: 0.1,
            ..ControlConfig::default()
        };
        let e = c.validate().expect_err("inside the robot");
        assert!(e.contains("control.safety_distance_m"), "{e}");

        let c = ControlConfig {
            fuzzy_front_peaks_m: Some([0.5, 1.0, 0.9, 2.0, 3.0]),
            ..ControlConfig::default()
        };
        let e = c.validate().expect_err("unsorted");
        assert!(e.contains("control.fuzzy_front_peaks_m"), "{e}");

        let c = ControlConfig {
            stale_laser_ms: 0,
            ..ControlConfig::default()
        };
        assert!(c
            .validate()
            .expect_err("zero")
            .contains("control.stale_laser_ms"));
    }
}
