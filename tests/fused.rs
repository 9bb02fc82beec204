//! The fused map m_f against the true world: every library world as a user
//! runs it (`fusemapd sim`, the shipped config/sim.toml: exploration, the
//! robot's LMS 291 in mm mode, 8.18 m), scored by `src/sim/score.rs`
//! (precision and recall at 0.15 m, recall per material). The limits come
//! from `fusemapd bench sim --seeds 1-6 --duration 600` (release; the
//! figures in `BENCHMARKS.md`, "The fused map"), with a margin.

use std::sync::{Mutex, OnceLock};

use fusemap::config::Config;
use fusemap::control::DriveMode;
use fusemap::hal::lms2xx::Unit;
use fusemap::runtime::simrun::{run_sim, SIM_CONFIG_TOML};
use fusemap::sim::score::MapScores;
use fusemap::sim::World;

use crate::rig;

/// The shipped sim config (plus, for measurements only, `FUSED_EXTRA`'s
/// TOML, `;` for new lines).
fn shipped_config() -> Config {
    let mut text = SIM_CONFIG_TOML.to_string();
    if let Ok(extra) = std::env::var("FUSED_EXTRA") {
        text = format!("{text}\n{}\n", extra.replace(';', "\n"));
    }
    let cfg = rig::sim_config_from(&text);
    assert_eq!(cfg.laser.unit, Unit::Mm, "the laser runs in mm mode");
    assert_eq!(cfg.control.mode, DriveMode::Explore, "the robot explores");
    cfg
}

/// Simulated seconds at most of each scored run: exploration ends the run
/// when the building is explored and the robot is home (every library world
/// within 431 s on seeds 1-3).
const RUN_S: f64 = 600.0;

/// The scores of one run of library world `name` on `seed`, computed once,
/// with the run's trajectory RMS error.
fn scores(name: &str, seed: u64) -> (MapScores, f64) {
    type Cache = Mutex<Vec<((String, u64), (MapScores, f64))>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
    if let Some((_, s)) = cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .find(|(k, _)| k.0 == name && k.1 == seed)
    {
        return s.clone();
    }
    let dir = rig::out_dir("fused", &format!("{name}-{seed}"));
    let opts = rig::seeded(rig::library_world(name), RUN_S, seed, dir.clone());
    let o = run_sim(&shipped_config(), &opts).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    if std::env::var("FUSED_KEEP").is_err() {
        let _ = std::fs::remove_dir_all(&dir);
    } else {
        println!("kept {}", dir.display());
    }
    let sim = o.summary.sim.expect("sim report");
    let s = (sim.maps, sim.trajectory_rms_m);
    cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(((name.to_string(), seed), s.clone()));
    s
}

/// Prints the scores of every library world on seeds 1-3 (a measurement,
/// not a test: `cargo test --test daemon fused::measure -- --ignored
/// --nocapture`).
#[test]
#[ignore]
fn measure() {
    let seeds: Vec<u64> = std::env::var("FUSED_SEEDS")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| vec![1, 2, 3]);
    let names: Vec<String> = std::env::var("FUSED_WORLDS")
        .ok()
        .map(|s| s.split(',').map(str::to_string).collect())
        .unwrap_or_else(|| World::library_names().map(str::to_string).collect());
    println!(
        "{:22} {:>4} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "world",
        "seed",
        "l prec",
        "l rec",
        "f prec",
        "f rec",
        "f wall",
        "f glass",
        "f low",
        "l glow",
        "son/str",
        "rms m"
    );
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
    for name in &names {
        for &seed in &seeds {
            let (s, rms) = scores(name, seed);
            let lg = match (s.laser.recall_glass, s.laser.recall_low) {
                (None, None) => None,
                (a, b) => Some(a.unwrap_or(0.0).max(b.unwrap_or(0.0))),
            };
            println!(
                "{:22} {:>4} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7.3}",
                name,
                seed,
                s.laser.precision,
                s.laser.recall,
                s.fused.precision,
                s.fused.recall,
                opt(s.fused.recall_wall),
                opt(s.fused.recall_glass),
                opt(s.fused.recall_low),
                opt(lg),
                format!("{}/{}", s.sonar_only_cells, s.sonar_only_stray),
                rms,
            );
        }
    }
}

/// What every world's run must show, seed 1. `material_floor` is the
/// least recall of glass and of low obstacles in m_f where the world has
/// them in view (`None`: not asserted, with the reason at the call);
/// `precision_cost` the most that sonar may lower m_f's precision below
/// m_l's; `stray_share` the most of the sonar-only cells (occupied in m_f,
/// not in m_l) that may lie off every true surface, where there are 50 of
/// them or more.
///
/// The figures in the comments at the calls are seeds 1-6 of `fusemapd
/// bench sim --seeds 1-6 --duration 600` (or `cargo test --test daemon
/// fused::measure -- --ignored --nocapture` with `FUSED_SEEDS=1,2,3,4,5,6`,
/// the same runs): m_f precision against m_l's, and sonar-only cells
/// stray / all. Each limit holds on all six seeds.
fn check(name: &str, material_floor: Option<f64>, precision_cost: f64, stray_share: f64) {
    let (s, _) = scores(name, 1);
    let (l, f) = (&s.laser, &s.fused);
    // m_l never holds what the laser cannot see.
    for r in [l.recall_glass, l.recall_low].into_iter().flatten() {
        assert!(r <= 0.05, "{name}: m_l holds glass or low obstacles: {l:?}");
    }
    // m_f keeps every wall m_l has, and adds.
    assert!(f.recall >= l.recall, "{name}: m_f {f:?} m_l {l:?}");
    if let (Some(a), Some(b)) = (f.recall_wall, l.recall_wall) {
        assert!(a >= b - 0.005, "{name}: walls lost in m_f: {a} < {b}");
    }
    assert!(
        f.precision >= l.precision - precision_cost,
        "{name}: sonar costs m_f more than {precision_cost} of precision: {} vs {}",
        f.precision,
        l.precision
    );
    if let Some(floor) = material_floor {
        for r in [f.recall_glass, f.recall_low].into_iter().flatten() {
            assert!(
                r >= floor,
                "{name}: glass or low recall in m_f {r} < {floor}: {f:?}"
            );
        }
    }
    if s.sonar_only_cells >= 50 {
        let share = s.sonar_only_stray as f64 / s.sonar_only_cells as f64;
        assert!(
            share <= stray_share,
            "{name}: {share:.3} of sonar-only cells stray: {s:?}"
        );
    }
}

// The worlds with glass or low obstacles once paid for them in precision
// (a sonar heard from one or two places drew its whole arc); the stored
// arcs, resolved against the other readings (`docs/mapping.md`, "Sonar in
// m_f"), keep little of that. Figures before them in brackets.

#[test]
fn fused_default() {
    // Glass 1.0, low 1.0; precision 0.974-0.989 (0.871-0.895) against
    // m_l's 1.0, stray 49/587-120/707 (0.08-0.17; was 0.48-0.53).
    check("default", Some(0.95), 0.03, 0.2);
}

#[test]
fn fused_long_corridor_open() {
    // The glass at the far end is 45 m from the start: the pose drifts
    // along the corridor (rms 0.03-0.06 m), so walls and glass land off
    // their true place in both maps (a matching limit, not a sonar one):
    // the glass is not asserted. Precision 0.943-0.992 against m_l's
    // 0.950-1.000 (at most 0.014 lower); stray 37/198-82/269 (0.17-0.31).
    check("long-corridor-open", None, 0.02, 0.35);
}

#[test]
fn fused_featureless_corridor() {
    // Precision 1.0 (m_l 1.0); 0-2 sonar-only cells.
    check("featureless-corridor", Some(0.9), 0.02, 0.45);
}

#[test]
fn fused_hall_pillars() {
    // Low 1.0; precision 0.986-0.997 (0.859-0.902: arcs of the pillars'
    // corners and of the low box) against m_l's 1.0; stray 15/149-71/271
    // (0.10-0.26; was 0.73-0.80). With 1024 stored readings seed 4 had
    // 0.944: arcs heard from afar on the way back, beside the low box.
    check("hall-pillars", Some(0.95), 0.02, 0.3);
}

#[test]
fn fused_offices() {
    // Glass 1.0, low 0.969-1.000 (1.0; 0.937 in seed 4 with 1024 stored
    // readings and the 100 ms replacement window); precision 0.993-0.997
    // (0.908-0.933) against m_l's 1.0; stray 25/279-50/317 (0.09-0.16;
    // was 0.64-0.69).
    check("offices", Some(0.95), 0.02, 0.2);
}

#[test]
fn fused_ring() {
    // No sonar-only surfaces; m_f = m_l's precision (0.946-0.999, the
    // pose error), 0-19 sonar-only cells, none stray.
    check("ring", Some(0.9), 0.02, 0.45);
}

#[test]
fn fused_dead_end_glass() {
    // Glass 1.0; precision 0.994-1.000 (0.998) against m_l's 1.0; stray
    // 0/149-18/219 (0-0.08).
    check("dead-end-glass", Some(0.95), 0.02, 0.15);
}

#[test]
fn fused_dead_end_wall() {
    check("dead-end-wall", Some(0.9), 0.02, 0.45);
}

#[test]
fn fused_opening_right() {
    check("opening-right", Some(0.9), 0.02, 0.45);
}

#[test]
fn fused_narrow() {
    check("narrow", Some(0.9), 0.02, 0.45);
}

#[test]
fn fused_t_junction() {
    check("t-junction", Some(0.9), 0.02, 0.45);
}

#[test]
fn fused_people() {
    // m_f precision 0.978-0.990 against m_l's 0.964-0.985 (0.948-0.968
    // and 0.946-0.967 while people walked through both maps: the hits on
    // what the recent scans saw through add only free space, and m_f holds
    // back hits in space it had seen free until a scan a second later
    // finds them still there; 0.977-0.994 over seeds 1-30); a few
    // sonar-only cells, most of them people who walked on: not asserted
    // (1.0).
    check("people", Some(0.9), 0.02, 1.0);
    // The bar for m_f, which people walking must not lower.
    let (s, _) = scores("people", 1);
    assert!(
        s.fused.precision >= 0.97,
        "people stay in m_f: precision {:.3}",
        s.fused.precision
    );
}

#[test]
fn every_library_world_is_scored() {
    let src = include_str!("fused.rs");
    for name in World::library_names() {
        assert!(
            src.contains(&format!("check(\"{name}\"")),
            "no fused-map test for {name}"
        );
    }
}

#[test]
fn the_summary_carries_both_maps_scores() {
    let (s, _) = scores("dead-end-glass", 1);
    assert!(s.laser.occupied_cells > 500 && s.fused.occupied_cells > s.laser.occupied_cells);
    assert!(s.fused.samples_in_view > 500, "{s:?}");
    assert_eq!(s.fused.samples_in_view, s.laser.samples_in_view);
    // The glass door: heard, and in m_f only.
    assert!(s.fused.recall_glass.is_some_and(|r| r >= 0.95), "{s:?}");
    assert!(s.laser.recall_glass.is_some_and(|r| r <= 0.05), "{s:?}");
}
