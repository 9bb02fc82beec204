//! The fuzzy wall follower of the paper (section III.C; `docs/model.md`, "Fuzzy wall
//! follower"), for a wall on the right; the caller mirrors for the left.
//!
//! Owns the input sets of d_R (side) and d_F (front), the output singletons of
//! v and ω, the rule table (ours: the paper's Table 1 did not survive), the
//! inference and the defuzzifier, and the markdown that `docs/control.md`
//! publishes (a unit test keeps the two equal). It must never look at sensors,
//! time or limits: it maps two distances to one command, nothing else.
//!
//! Design. Each input has five triangular sets whose neighbouring peaks share
//! their feet, so the memberships always sum to one (a Ruspini partition);
//! with the product for AND and the weighted average of singletons, the
//! output is the bilinear interpolation of the rule table between peaks. The
//! front input carries the heading: along a straight wall at distance d the
//! −20° edge of the front sector meets the wall at d / sin(20° − ψ), so d_F
//! grows when the robot points away from the wall (ψ > 0) and shrinks when it
//! points towards it. The front set OK is placed where d_F is when the robot
//! runs parallel at the target distance; its neighbours then act as the
//! damping term, and the side sets as the proportional term.

use std::fmt::Write as _;

use fusemap_hal::sample::VelocityCommand;

/// Names of the side-distance (d_R) sets, nearest first.
pub const SIDE_SETS: [&str; 5] = ["VN", "N", "OK", "F", "VF"];
/// Names of the front-distance (d_F) sets, nearest first.
pub const FRONT_SETS: [&str; 5] = ["VN", "N", "M", "OK", "F"];
/// What each set name means, for the docs.
const SET_MEANINGS: [(&str, &str); 6] = [
    ("VN", "very near"),
    ("N", "near"),
    ("M", "medium"),
    ("OK", "right for following"),
    ("F", "far"),
    ("VF", "very far (wall lost)"),
];

/// Translational velocity sets (singletons).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Speed {
    S,
    MS,
    M,
    MF,
    F,
}

impl Speed {
    pub const ALL: [Speed; 5] = [Speed::S, Speed::MS, Speed::M, Speed::MF, Speed::F];

    /// The singleton's value.
    pub fn mps(self) -> f64 {
        match self {
            Speed::S => 0.05,
            Speed::MS => 0.12,
            Speed::M => 0.2,
            Speed::MF => 0.28,
            Speed::F => 0.35,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Speed::S => "S",
            Speed::MS => "MS",
            Speed::M => "M",
            Speed::MF => "MF",
            Speed::F => "F",
        }
    }
}

/// Rotational velocity sets (singletons); negative is clockwise.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Turn {
    NB,
    NS,
    Z,
    PS,
    PB,
}

impl Turn {
    pub const ALL: [Turn; 5] = [Turn::NB, Turn::NS, Turn::Z, Turn::PS, Turn::PB];

    /// The singleton's value (counter-clockwise positive).
    pub fn radps(self) -> f64 {
        match self {
            Turn::NB => -0.7,
            Turn::NS => -0.3,
            Turn::Z => 0.0,
            Turn::PS => 0.3,
            Turn::PB => 0.7,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Turn::NB => "NB",
            Turn::NS => "NS",
            Turn::Z => "Z",
            Turn::PS => "PS",
            Turn::PB => "PB",
        }
    }
}

/// One rule's consequent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rule {
    pub v: Speed,
    pub w: Turn,
}

const fn r(v: Speed, w: Turn) -> Rule {
    Rule { v, w }
}

use Speed as V;
use Turn as W;

/// The rule base: `RULES[side][front]`, rows d_R (VN … VF), columns d_F
/// (VN … F). Why each region says what it says:
/// - front VN/N (a wall ahead: inside corner, or heading into the wall):
///   turn left hard, slowly;
/// - front M (slightly towards the wall, or a wall ahead at a distance):
///   turn left gently;
/// - front OK (parallel): the side distance alone decides, Z at OK;
/// - front F (pointing away from the wall, or the wall ends ahead): right;
/// - side VF (the wall has ended: outside corner, doorway): turn right at
///   about the radius that circles the corner at the target distance
///   (M and NS: 0.2 / 0.3 ≈ 0.67 m).
pub const RULES: [[Rule; 5]; 5] = [
    // side VN
    [
        r(V::S, W::PB),
        r(V::S, W::PB),
        r(V::MS, W::PB),
        r(V::MS, W::PS),
        r(V::M, W::PS),
    ],
    // side N
    [
        r(V::S, W::PB),
        r(V::MS, W::PB),
        r(V::M, W::PS),
        r(V::MF, W::PS),
        r(V::MF, W::Z),
    ],
    // side OK
    [
        r(V::S, W::PB),
        r(V::MS, W::PB),
        r(V::M, W::PS),
        r(V::F, W::Z),
        r(V::MF, W::NS),
    ],
    // side F
    [
        r(V::S, W::PB),
        r(V::MS, W::PS),
        r(V::M, W::Z),
        r(V::MF, W::NS),
        r(V::M, W::NS),
    ],
    // side VF
    [
        r(V::S, W::PB),
        // A doorway on the right (going in: the far jamb and the wall
        // beyond show ahead at 1.3-2 m; coming out into a corridor: its far
        // wall does): the opening is still taken, turning right. Only a very
        // near front turns left.
        r(V::MS, W::NS),
        r(V::M, W::NS),
        r(V::M, W::NS),
        r(V::M, W::NS),
    ],
];

/// The default side-distance peaks for a target distance and robot radius:
/// VN a quarter metre of clearance, OK the target, VF where the wall counts
/// as lost.
pub fn side_peaks(wall_distance_m: f64, robot_radius_m: f64) -> [f64; 5] {
    let vn = robot_radius_m + 0.25;
    [
        vn,
        0.5 * (vn + wall_distance_m),
        wall_distance_m,
        wall_distance_m + 0.25,
        wall_distance_m + 0.7,
    ]
}

/// The default front-distance peaks: OK is d_F when running parallel at the
/// target distance (the sector's −20° edge meets the wall at d / sin 20°);
/// N is where a 90° left turn of ~0.5 m radius must start to end at the
/// target distance from a wall ahead; VN leaves room to turn in place.
pub fn front_peaks(wall_distance_m: f64, robot_radius_m: f64) -> [f64; 5] {
    let ok = wall_distance_m / 20f64.to_radians().sin();
    let n = wall_distance_m + 0.5;
    [robot_radius_m + 0.3, n, 0.5 * (n + ok), ok, 1.5 * ok]
}

/// Memberships of `x` in the five sets with these peaks: triangles between
/// neighbouring peaks, shoulders at both ends; they sum to one. `x` may be
/// +∞ (nothing seen): fully the last set.
pub fn memberships(peaks: &[f64; 5], x: f64) -> [f64; 5] {
    let mut mu = [0.0; 5];
    if x.is_nan() || x <= peaks[0] {
        // NaN cannot happen from the range view; nearest is the safe reading.
        mu[0] = 1.0;
        return mu;
    }
    if x >= peaks[4] {
        mu[4] = 1.0;
        return mu;
    }
    for i in 0..4 {
        if x <= peaks[i + 1] {
            let t = (x - peaks[i]) / (peaks[i + 1] - peaks[i]);
            mu[i] = 1.0 - t;
            mu[i + 1] = t;
            break;
        }
    }
    mu
}

/// The follower: the sets' peaks and the fixed rule base.
#[derive(Clone, Debug, PartialEq)]
pub struct FuzzyFollower {
    /// Peaks of d_R's sets, metres from the robot's centre.
    pub side_peaks_m: [f64; 5],
    /// Peaks of d_F's sets, metres from the robot's centre.
    pub front_peaks_m: [f64; 5],
}

impl FuzzyFollower {
    pub fn new(side_peaks_m: [f64; 5], front_peaks_m: [f64; 5]) -> FuzzyFollower {
        FuzzyFollower {
            side_peaks_m,
            front_peaks_m,
        }
    }

    /// The command for a wall on the right, from d_R and d_F (`None`: nothing
    /// seen in that sector, read as far).
    pub fn command(&self, d_side_m: Option<f64>, d_front_m: Option<f64>) -> VelocityCommand {
        let ms = memberships(&self.side_peaks_m, d_side_m.unwrap_or(f64::INFINITY));
        let mf = memberships(&self.front_peaks_m, d_front_m.unwrap_or(f64::INFINITY));
        let (mut wsum, mut v, mut w) = (0.0, 0.0, 0.0);
        for (i, &a) in ms.iter().enumerate() {
            for (j, &b) in mf.iter().enumerate() {
                let fire = a * b;
                if fire > 0.0 {
                    wsum += fire;
                    v += fire * RULES[i][j].v.mps();
                    w += fire * RULES[i][j].w.radps();
                }
            }
        }
        if wsum <= 0.0 {
            // Unreachable with a partition of unity; stand still if it happens.
            return VelocityCommand::STOP;
        }
        VelocityCommand {
            v_mps: v / wsum,
            omega_radps: w / wsum,
        }
    }
}

/// The rule table as markdown (what `docs/control.md` shows).
pub fn rule_table_markdown() -> String {
    let mut s = String::new();
    s.push_str("| d_R \\ d_F |");
    for f in FRONT_SETS {
        let _ = write!(s, " {f} |");
    }
    s.push_str("\n|---|");
    for _ in FRONT_SETS {
        s.push_str("---|");
    }
    s.push('\n');
    for (i, row) in RULES.iter().enumerate() {
        let _ = write!(s, "| **{}** |", SIDE_SETS[i]);
        for rule in row {
            let _ = write!(s, " {} / {} |", rule.v.name(), rule.w.name());
        }
        s.push('\n');
    }
    s
}

/// The input sets and output singletons as markdown, for these peaks.
pub fn sets_markdown(side_peaks_m: &[f64; 5], front_peaks_m: &[f64; 5]) -> String {
    let mut s = String::new();
    let mut input = |title: &str, names: &[&str; 5], p: &[f64; 5]| {
        let _ = writeln!(s, "{title}\n");
        s.push_str("| set | meaning | 0 at or below (m) | 1 at (m) | 0 at or above (m) |\n");
        s.push_str("|---|---|---|---|---|\n");
        for i in 0..5 {
            let meaning = SET_MEANINGS
                .iter()
                .find(|(n, _)| *n == names[i])
                .map_or("", |(_, m)| m);
            let lo = if i == 0 {
                "-".to_string()
            } else {
                format!("{:.3}", p[i - 1])
            };
            let peak = match i {
                0 => format!("≤ {:.3}", p[0]),
                4 => format!("≥ {:.3}", p[4]),
                _ => format!("{:.3}", p[i]),
            };
            let hi = if i == 4 {
                "-".to_string()
            } else {
                format!("{:.3}", p[i + 1])
            };
            let _ = writeln!(s, "| {} | {meaning} | {lo} | {peak} | {hi} |", names[i]);
        }
        s.push('\n');
    };
    input("Side distance d_R (−70° … −90°):", &SIDE_SETS, side_peaks_m);
    input(
        "Front distance d_F (0° … −20°):",
        &FRONT_SETS,
        front_peaks_m,
    );
    s.push_str(
        "Output singletons:\n\n| v | S | MS | M | MF | F |\n|---|---|---|---|---|---|\n| m/s |",
    );
    for v in Speed::ALL {
        let _ = write!(s, " {:.2} |", v.mps());
    }
    s.push_str("\n\n| ω | NB | NS | Z | PS | PB |\n|---|---|---|---|---|---|\n| rad/s |");
    for w in Turn::ALL {
        let _ = write!(s, " {:+.2} |", w.radps());
    }
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_follower() -> FuzzyFollower {
        FuzzyFollower::new(side_peaks(0.8, 0.203), front_peaks(0.8, 0.203))
    }

    #[test]
    fn memberships_sum_to_one_everywhere_and_peak_at_their_set() {
        let p = side_peaks(0.8, 0.203);
        for k in 0..400 {
            let x = k as f64 * 0.01;
            let mu = memberships(&p, x);
            let sum: f64 = mu.iter().sum();
            assert!((sum - 1.0).abs() < 1e-12, "x={x} sum={sum}");
            assert!(mu.iter().all(|m| (0.0..=1.0).contains(m)));
        }
        for (i, &peak) in p.iter().enumerate() {
            assert_eq!(memberships(&p, peak)[i], 1.0);
        }
        assert_eq!(memberships(&p, f64::INFINITY), [0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(memberships(&p, 0.0), [1.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn parallel_at_the_target_distance_goes_straight_at_full_follow_speed() {
        let f = default_follower();
        let d_f = 0.8 / 20f64.to_radians().sin();
        let c = f.command(Some(0.8), Some(d_f));
        assert_eq!(c.omega_radps, 0.0);
        assert_eq!(c.v_mps, Speed::F.mps());
    }

    #[test]
    fn too_near_turns_left_too_far_turns_right() {
        let f = default_follower();
        let aligned = |d: f64| d / 20f64.to_radians().sin();
        assert!(f.command(Some(0.6), Some(aligned(0.6))).omega_radps > 0.1);
        assert!(f.command(Some(1.05), Some(aligned(1.05))).omega_radps < -0.1);
    }

    #[test]
    fn pointing_at_the_wall_turns_left_pointing_away_turns_right() {
        let f = default_follower();
        let d_f = |psi_deg: f64| 0.8 / (20.0 - psi_deg).to_radians().sin();
        assert!(f.command(Some(0.8), Some(d_f(-8.0))).omega_radps > 0.05);
        assert!(f.command(Some(0.8), Some(d_f(6.0))).omega_radps < -0.05);
    }

    #[test]
    fn wall_ahead_turns_left_hard_and_slow_wall_lost_turns_right() {
        let f = default_follower();
        let c = f.command(Some(0.8), Some(0.5));
        assert_eq!(c.omega_radps, Turn::PB.radps());
        assert_eq!(c.v_mps, Speed::S.mps());
        let c = f.command(None, None);
        assert_eq!(c.omega_radps, Turn::NS.radps());
        assert!(c.v_mps > 0.0);
    }

    #[test]
    fn output_is_continuous_in_both_inputs() {
        let f = default_follower();
        let mut prev: Option<VelocityCommand> = None;
        for k in 0..300 {
            let d = 0.3 + k as f64 * 0.005;
            let c = f.command(Some(d), Some(2.0 * d));
            if let Some(p) = prev {
                assert!((c.v_mps - p.v_mps).abs() < 0.02, "jump in v at {d}");
                assert!(
                    (c.omega_radps - p.omega_radps).abs() < 0.05,
                    "jump in ω at {d}"
                );
            }
            prev = Some(c);
        }
    }

    #[test]
    fn docs_publish_the_code_tables() {
        let doc = include_str!("../../docs/control.md");
        let rules = rule_table_markdown();
        assert!(
            doc.contains(&rules),
            "docs/control.md's rule table differs from fuzzy::RULES; regenerate it with:\n{rules}"
        );
        let sets = sets_markdown(&side_peaks(0.8, 0.203), &front_peaks(0.8, 0.203));
        assert!(
            doc.contains(&sets),
            "docs/control.md's sets differ from the code's defaults; regenerate with:\n{sets}"
        );
    }
}
