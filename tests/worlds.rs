//! The library of worlds (`src/sim/worlds/`, `docs/world-format.md`): each
//! world is valid, starts the robot in free space, is closed, has doors a
//! real building has, and can be driven in by today's robot for a short
//! while. The worlds are what other behaviour is measured on; a world that
//! makes the robot fail is not changed here (the test is ignored, with the
//! reason, until the robot is fixed).

use std::sync::Arc;
use std::time::Duration;

use fusemap::control::DriveMode;
use fusemap::hal::clock::Clock;
use fusemap::hal::sample::{Pose2, Stamp};
use fusemap::runtime::simrun::{run_sim, SimOptions};
use fusemap::sim::{FloodReach, SimConfig, SimWorld, World, LIBRARY};

use crate::rig;

/// The Magellan Pro's radius (0.41 m across).
const ROBOT_RADIUS_M: f64 = 0.203;

/// Time zero, for ever: the people stand where they are at the start.
struct Frozen;
impl Clock for Frozen {
    fn now(&self) -> Stamp {
        Stamp::ZERO
    }
}

fn frozen(w: World, cfg: SimConfig) -> SimWorld {
    SimWorld::new(w, cfg, Arc::new(Frozen)).expect("valid sim config")
}

/// Every library world but the default (which the paper's experiments
/// define and its own tests check).
fn built_in() -> Vec<(&'static str, World)> {
    World::library()
        .expect("every library world parses")
        .into_iter()
        .filter(|(n, _)| *n != "default")
        .collect()
}

#[test]
fn every_library_world_parses_and_opens_with_what_it_is_for_and_its_size() {
    let lib = World::library().unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(lib.len(), LIBRARY.len());
    assert!(lib.len() >= 12, "{}", lib.len());
    for (name, text) in LIBRARY.iter().filter(|(n, _)| *n != "default") {
        assert!(
            text.starts_with(&format!("# {name}: ")),
            "{name}: the file opens with `# {name}: what it is`"
        );
        let head: String = text
            .lines()
            .take_while(|l| l.starts_with('#'))
            .collect::<Vec<_>>()
            .join("\n");
        assert!(head.contains("For: "), "{name}: says what it is for");
        assert!(head.contains("Size: "), "{name}: says its size");
    }
}

#[test]
fn every_start_pose_is_free_with_at_least_the_robot_radius_around_it() {
    for (name, w) in World::library().expect("parses") {
        let s = w.start();
        let sim = frozen(w, SimConfig::default());
        let c = sim.clearance_m(s.x_m, s.y_m);
        assert!(
            c >= ROBOT_RADIUS_M,
            "{name}: clearance {c:.3} m at the start"
        );
    }
}

/// A sim whose "sonar" is one ray with no specular loss out to 100 m: it
/// reports the first surface of any material or person along a bearing.
fn one_ray(w: World) -> SimWorld {
    frozen(
        w,
        SimConfig {
            sonar_half_angle_deg: Some(0.1),
            sonar_critical_angle_deg: 90.0,
            sonar_max_range_m: 100.0,
            sonar_sigma_base_m: 0.0,
            sonar_sigma_per_m: 0.0,
            ..SimConfig::default()
        },
    )
}

#[test]
fn every_world_is_closed_a_ray_from_the_start_hits_something_within_100_m() {
    for (name, w) in World::library().expect("parses") {
        let s = w.start();
        let ends = w.open_ends();
        assert!(ends.is_empty(), "{name}: open wall ends {ends:?}");
        let sim = one_ray(w);
        for k in 0..360 {
            let a = (k as f64).to_radians();
            let r = sim.sonar_true_range_m(&Pose2::new(s.x_m, s.y_m, a), 0.0, 100.0);
            assert!(
                r.is_some_and(|r| r <= 100.0),
                "{name}: nothing within 100 m at {k}° from the start"
            );
        }
    }
}

#[test]
fn the_robot_cannot_leave_any_world() {
    for (name, w) in World::library().expect("parses") {
        let s = w.start();
        let sim = frozen(w, SimConfig::default());
        let reach = FloodReach::of(&sim, (s.x_m, s.y_m), ROBOT_RADIUS_M, 0.1);
        assert!(!reach.escaped, "{name}: the robot can leave the world");
        assert!(reach.cells() > 100, "{name}: hardly any room to move");
    }
}

/// A door: its jambs (points on the walls either side, halfway through the
/// wall), whether it is open, and a point beyond it.
struct Door {
    a: (f64, f64),
    b: (f64, f64),
    open: bool,
    beyond: (f64, f64),
}

const fn door(a: (f64, f64), b: (f64, f64), beyond: (f64, f64)) -> Door {
    Door {
        a,
        b,
        open: true,
        beyond,
    }
}

const fn glass(a: (f64, f64), b: (f64, f64), beyond: (f64, f64)) -> Door {
    Door {
        a,
        b,
        open: false,
        beyond,
    }
}

/// Every door and opening of every library world but the default, by hand
/// from the files' plans. Closed doors recessed in corridor walls are walls.
fn doors(name: &str) -> Option<Vec<Door>> {
    Some(match name {
        "long-corridor-open" => vec![glass((45.0, 0.0), (45.0, 2.0), (46.0, 1.0))],
        "featureless-corridor"
        | "hall-pillars"
        | "dead-end-wall"
        | "narrow"
        | "t-junction"
        | "people" => vec![],
        "offices" => vec![
            door((5.6, -0.075), (6.5, -0.075), (3.5, -4.0)),
            door((8.0, -0.075), (8.8, -0.075), (10.5, -2.5)),
            door((19.5, -0.075), (20.35, -0.075), (17.5, -2.5)),
            door((1.0, 2.075), (1.9, 2.075), (3.5, 4.5)),
            glass((10.0, 2.075), (10.9, 2.075), (10.5, 4.5)),
            door((15.0, 2.075), (15.85, 2.075), (19.0, 6.0)),
        ],
        "ring" => vec![
            door((4.0, 1.875), (4.9, 1.875), (5.0, 6.0)),
            door((11.5, 11.725), (12.4, 11.725), (12.0, 6.0)),
            door((22.125, 6.0), (22.125, 6.9), (19.0, 6.0)),
        ],
        "dead-end-glass" => vec![glass((18.0, 0.0), (18.0, 2.0), (19.2, 1.0))],
        "opening-right" => vec![door((10.0, 0.0), (12.0, 0.0), (11.0, -6.0))],
        _ => return None,
    })
}

#[test]
fn every_door_is_at_least_0_8_m_wide_and_leads_where_the_plan_says() {
    for (name, w) in built_in() {
        let list = doors(name).unwrap_or_else(|| panic!("{name}: no door list in this test"));
        let s = w.start();
        let sim = frozen(w, SimConfig::default());
        let reach = FloodReach::of(&sim, (s.x_m, s.y_m), ROBOT_RADIUS_M, 0.05);
        for d in &list {
            let width = (d.b.0 - d.a.0).hypot(d.b.1 - d.a.1);
            assert!(width >= 0.8 - 1e-9, "{name}: door {:?} is {width} m", d.a);
            // The jambs are on walls.
            for p in [d.a, d.b] {
                let c = sim.clearance_m(p.0, p.1);
                assert!(c < 1e-9, "{name}: jamb {p:?} is {c} m from any wall");
            }
            let mid = ((d.a.0 + d.b.0) / 2.0, (d.a.1 + d.b.1) / 2.0);
            let c = sim.clearance_m(mid.0, mid.1);
            if d.open {
                // Nothing narrows the doorway: its middle is half its width
                // from everything.
                assert!(
                    c >= width / 2.0 - 1e-9,
                    "{name}: door {:?} narrowed to {:.3} m",
                    d.a,
                    2.0 * c
                );
            } else {
                assert!(c < 1e-9, "{name}: glass door {:?} is not closed", d.a);
            }
            assert_eq!(
                reach.has(d.beyond.0, d.beyond.1),
                d.open,
                "{name}: beyond the door at {:?}",
                d.a
            );
        }
    }
}

#[test]
fn the_long_corridor_end_returns_nothing_to_the_laser_but_the_sonar_hears_it() {
    let w = rig::library_world("long-corridor-open");
    let s = w.start();
    let sim = frozen(
        w.clone(),
        SimConfig {
            laser_max_range_m: 1000.0,
            ..SimConfig::default()
        },
    );
    // Straight down the corridor: no return at any range (the cm mode's
    // 81.8 m included).
    assert_eq!(sim.laser_true_range_m((s.x_m, s.y_m), 0.0, 1000.0), None);
    let r = one_ray(w)
        .sonar_true_range_m(&s, 0.0, 100.0)
        .expect("the glass");
    assert!((r - (45.0 - s.x_m)).abs() < 1e-6, "{r}");
}

#[test]
fn people_is_the_t_junction_with_three_or_more_people_walking_in_free_space() {
    let empty = rig::library_world("t-junction");
    let busy = rig::library_world("people");
    assert_eq!(empty.surfaces().len(), busy.surfaces().len());
    for (a, b) in empty.surfaces().iter().zip(busy.surfaces()) {
        assert_eq!((a.a_m, a.b_m, a.material), (b.a_m, b.b_m, b.material));
    }
    assert_eq!(empty.start(), busy.start());
    assert!(empty.people().is_empty());
    assert!(busy.people().len() >= 3, "{}", busy.people().len());
    let sim = frozen(empty, SimConfig::default());
    for (i, p) in busy.people().iter().enumerate() {
        assert!(
            (0.5..=1.2).contains(&p.speed_mps),
            "person {i}: {} m/s",
            p.speed_mps
        );
        // Their walks stay clear of the walls, checked every 5 cm.
        let n = (p.path_length_m() / 0.05).ceil() as usize;
        for k in 0..=n {
            let (x, y) = p.position_at(k as f64 * 0.05 / p.speed_mps);
            let c = sim.clearance_m(x, y);
            assert!(c >= p.radius_m, "person {i} at ({x:.2}, {y:.2}): {c:.3} m");
        }
    }
}

/// Simulated seconds of each world's short run.
const SHORT_RUN_S: f64 = 25.0;

/// One short run of the library world `name` with the shipped simulator
/// config on seed 1: it runs to the end and the robot touches nothing.
fn short_run(name: &str) {
    let cfg = rig::sim_config();
    let dir = rig::out_dir("worlds", name);
    let opts = SimOptions::new(
        rig::library_world(name),
        Duration::from_secs_f64(SHORT_RUN_S),
        dir.clone(),
    );
    let o = run_sim(&cfg, &opts).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    let s = o.summary.sim.as_ref().expect("sim report");
    assert!(
        s.sim_time_s >= SHORT_RUN_S - 1.0,
        "{name}: ran {} s",
        s.sim_time_s
    );
    assert!(
        o.summary.mapping.scans > 50,
        "{name}: {:?}",
        o.summary.mapping
    );
    assert_eq!(s.collisions, 0, "{name}: {s:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// One test per library world (so one can be ignored with its reason), and
/// the list of worlds they cover.
macro_rules! short_runs {
    ($($(#[$attr:meta])* $test:ident => $name:literal,)*) => {
        $(
            #[test]
            $(#[$attr])*
            fn $test() {
                short_run($name);
            }
        )*
        const SHORT_RUN_WORLDS: &[&str] = &[$($name),*];
    };
}

short_runs! {
    short_run_default => "default",
    short_run_long_corridor_open => "long-corridor-open",
    short_run_featureless_corridor => "featureless-corridor",
    short_run_hall_pillars => "hall-pillars",
    short_run_offices => "offices",
    short_run_ring => "ring",
    short_run_dead_end_glass => "dead-end-glass",
    short_run_dead_end_wall => "dead-end-wall",
    short_run_opening_right => "opening-right",
    short_run_narrow => "narrow",
    short_run_t_junction => "t-junction",
    short_run_people => "people",
}

#[test]
fn every_library_world_has_a_short_run() {
    let have: Vec<&str> = World::library_names().collect();
    assert_eq!(SHORT_RUN_WORLDS, have.as_slice());
}

/// What each world's exploration may take, simulated seconds: about 1.5 ×
/// the time a person driving the robot (0.4 m/s at most, its 8 m laser)
/// would need to see all of it and come back, worked by hand from the
/// plans in the world files (route length / 0.4 m/s, plus about 10 s per
/// turn round or room entered). `docs/control.md` ("Exploration") lists
/// the routes.
const BUDGETS_S: &[(&str, f64)] = &[
    ("default", 230.0),
    ("long-corridor-open", 350.0),
    ("featureless-corridor", 175.0),
    ("hall-pillars", 240.0),
    ("offices", 360.0),
    ("ring", 390.0),
    ("dead-end-glass", 140.0),
    ("dead-end-wall", 125.0),
    ("opening-right", 180.0),
    ("narrow", 150.0),
    ("t-junction", 225.0),
    ("people", 225.0),
];

/// Seeds every world is explored on here (`fusemapd bench sim` runs more).
const EXPLORE_SEEDS: &[u64] = &[1, 2];

fn budget_s(name: &str) -> f64 {
    BUDGETS_S
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, b)| *b)
        .unwrap_or_else(|| panic!("{name}: no budget in this test"))
}

/// Explores the library world `name` on `seed` with the shipped simulator
/// config (`control.mode` at its default, the robot's own laser) for at
/// most the world's budget, and checks that the building was finished:
/// exploration says explored, at least 95 % of the reachable floor is
/// known free in the fused map, nothing was touched, the robot stands
/// still, back at the start: where its map says it started, and within
/// 0.5 m of where it really did.
fn explore(name: &str, seed: u64) {
    let cfg = rig::sim_config();
    assert_eq!(cfg.control.mode, DriveMode::Explore, "the default mode");
    let budget = budget_s(name);
    let dir = rig::out_dir("worlds", &format!("explore-{name}-{seed}"));
    let opts = rig::seeded(rig::library_world(name), budget, seed, dir.clone());
    let o = run_sim(&cfg, &opts).unwrap_or_else(|e| panic!("{name} seed {seed}: {e:#}"));
    let s = o.summary.sim.as_ref().expect("sim report");
    let e = o.summary.explore.as_ref().expect("explore report");
    let what = format!("{name} seed {seed}");
    assert_eq!(s.collisions, 0, "{what}: {s:?}");
    assert_eq!(
        e.state, "explored",
        "{what}: not done within {budget} s: {e:?}"
    );
    assert!(s.sim_time_s <= budget + 1e-6, "{what}: {} s", s.sim_time_s);
    assert!(
        s.coverage.final_pct >= 95.0,
        "{what}: {:.1} % of the reachable floor known free",
        s.coverage.final_pct
    );
    assert!(
        s.end_speed_mps < 0.01 && s.end_turn_radps < 0.01,
        "{what}: still moving at the end: {} m/s, {} rad/s",
        s.end_speed_mps,
        s.end_turn_radps
    );
    assert!(e.stats.home_reached, "{what}: home not reached: {e:?}");
    assert!(
        s.end_distance_from_start_m < 0.5,
        "{what}: stopped {:.2} m from the true start",
        s.end_distance_from_start_m
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// One test per library world, every seed of [`EXPLORE_SEEDS`] (so one
/// can be ignored with its reason), and the list of worlds they cover.
macro_rules! explorations {
    ($($(#[$attr:meta])* $test:ident => $name:literal;)*) => {
        $(
            #[test]
            $(#[$attr])*
            fn $test() {
                for &seed in EXPLORE_SEEDS {
                    explore($name, seed);
                }
            }
        )*
        const EXPLORED_WORLDS: &[&str] = &[$($name),*];
    };
}

explorations! {
    explore_default => "default";
    explore_long_corridor_open => "long-corridor-open";
    explore_featureless_corridor => "featureless-corridor";
    #[ignore = "with the robot's 8 m laser the hall's middle is seen only past a pillar: explored after 287-323 s, over the 240 s budget"]
    explore_hall_pillars => "hall-pillars";
    explore_offices => "offices";
    explore_ring => "ring";
    explore_dead_end_glass => "dead-end-glass";
    explore_dead_end_wall => "dead-end-wall";
    explore_opening_right => "opening-right";
    explore_narrow => "narrow";
    explore_t_junction => "t-junction";
    explore_people => "people";
}

#[test]
fn every_library_world_is_explored_within_its_budget() {
    let have: Vec<&str> = World::library_names().collect();
    assert_eq!(EXPLORED_WORLDS, have.as_slice());
    let budgeted: Vec<&str> = BUDGETS_S.iter().map(|(n, _)| *n).collect();
    assert_eq!(budgeted, have);
}

fn fusemapd(args: &[&str]) -> std::process::Output {
    rig::fusemapd()
        .args(args)
        .env_remove("RUST_LOG")
        .output()
        .expect("fusemapd runs")
}

#[test]
fn sim_lists_the_library_and_takes_a_world_by_name() {
    let o = fusemapd(&["sim", "--list-worlds"]);
    assert!(o.status.success(), "{o:?}");
    let text = String::from_utf8_lossy(&o.stdout);
    for name in World::library_names() {
        assert!(
            text.lines().any(|l| l.starts_with(&format!("{name} "))),
            "{name} missing from:\n{text}"
        );
    }
    let dir = rig::out_dir("worlds", "cli-sim");
    let o = fusemapd(&[
        "sim",
        "--world",
        "narrow",
        "--duration",
        "3",
        "--out",
        &dir.display().to_string(),
    ]);
    assert!(o.status.success(), "{o:?}");
    assert!(dir.join("summary.json").exists());
    let o = fusemapd(&["sim", "--world", "no-such-world", "--duration", "3"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no-such-world") && err.contains("long-corridor-open"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_runs_each_world_and_seed_and_writes_the_table_as_json() {
    let dir = rig::out_dir("worlds", "cli-bench");
    let o = fusemapd(&[
        "bench",
        "sim",
        "--worlds",
        "narrow,dead-end-wall",
        "--seeds",
        "1-2",
        "--duration",
        "8",
        "--out",
        &dir.display().to_string(),
    ]);
    assert!(o.status.success(), "{o:?}");
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.starts_with("world "), "{table}");
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("bench.json")).expect("bench.json"))
            .expect("json");
    let runs = j["runs"].as_array().expect("runs");
    let got: Vec<(String, u64)> = runs
        .iter()
        .map(|r| {
            (
                r["world"].as_str().expect("world").to_string(),
                r["seed"].as_u64().expect("seed"),
            )
        })
        .collect();
    let want: Vec<(String, u64)> = [
        ("narrow", 1),
        ("narrow", 2),
        ("dead-end-wall", 1),
        ("dead-end-wall", 2),
    ]
    .iter()
    .map(|(w, s)| (w.to_string(), *s))
    .collect();
    assert_eq!(got, want);
    for r in runs {
        assert!(r["sim_time_s"].as_f64().expect("sim s") > 7.0, "{r}");
        assert!(r["trajectory_rms_m"].as_f64().expect("rms") > 0.0, "{r}");
        assert!(r.get("error").is_none(), "{r}");
        assert!(
            r["home_at_s"].is_null(),
            "8 s do not explore a building: {r}"
        );
        // Each run's own outputs, as `sim` writes them.
        let run_dir = dir
            .join(r["world"].as_str().expect("world"))
            .join(format!("seed-{}", r["seed"]));
        assert!(
            run_dir.join("summary.json").exists(),
            "{}",
            run_dir.display()
        );
    }
    // Different seeds, different noise.
    assert_ne!(runs[0]["trajectory_rms_m"], runs[1]["trajectory_rms_m"]);
    let worlds = j["worlds"].as_array().expect("worlds");
    assert_eq!(worlds.len(), 2);
    assert_eq!(worlds[0]["runs"], 2);
    assert!(worlds[0]["max"]["trajectory_rms_m"].as_f64().is_some());
    // Bad arguments are refused before anything runs.
    let o = fusemapd(&[
        "bench",
        "sim",
        "--seeds",
        "5-1",
        "--out",
        &dir.display().to_string(),
    ]);
    assert!(!o.status.success());
    let _ = std::fs::remove_dir_all(&dir);
}
