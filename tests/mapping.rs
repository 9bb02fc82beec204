//! Mapping core against synthetic worlds with known walls: the laser map's
//! accuracy, the selective fusion (glass, low obstacles, specular sonar),
//! property tests of the update, and the map files read back.
//!
//! The worlds are line segments; a segment can be visible to the laser, to
//! the sonar, or both (glass: sonar only; a low box: sonar only). The small
//! ray-caster of `tests/rig.rs` is the ground truth the maps are compared
//! with.

use std::collections::HashSet;
use std::f64::consts::PI;

use fusemap::hal::sample::{
    BeamStatus, LaserScan, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};
use fusemap::mapping::{
    CellIndex, FusionRule, GridParams, Mapper, MapperConfig, Occupancy, OccupancyGrid,
    OutsideViewSonar, SonarDecision,
};
use proptest::prelude::*;

use crate::rig::{
    self, laser_mount, scan_of, sonar_mount, sonar_only, sweep_of, wall, Seg, LASER_MAX_M,
};

// ---------------------------------------------------------------- worlds

/// A rectangular room, interior [x0, x1] × [y0, y1], its four inner faces.
/// Corners sit off the cell boundaries on purpose.
struct Room {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

impl Room {
    fn faces(&self) -> Vec<Seg> {
        let (x0, y0, x1, y1) = (self.x0, self.y0, self.x1, self.y1);
        vec![
            wall((x0, y0), (x1, y0)),
            wall((x1, y0), (x1, y1)),
            wall((x1, y1), (x0, y1)),
            wall((x0, y1), (x0, y0)),
        ]
    }

    /// True when the cell's square overlaps the 0.1 m thick wall slab around
    /// the interior (real walls have thickness, and Eq. 2's Δd3 models it).
    fn in_wall(&self, g: &OccupancyGrid, c: CellIndex) -> bool {
        let s = g.cell_size_m();
        let (cx0, cy0) = (f64::from(c.ix) * s, f64::from(c.iy) * s);
        let (cx1, cy1) = (cx0 + s, cy0 + s);
        let t = 0.1;
        let overlaps_outer =
            cx1 > self.x0 - t && cx0 < self.x1 + t && cy1 > self.y0 - t && cy0 < self.y1 + t;
        let inside_interior = cx0 >= self.x0 && cx1 <= self.x1 && cy0 >= self.y0 && cy1 <= self.y1;
        overlaps_outer && !inside_interior
    }

    /// Cells whose square the inner faces pass through: what a laser can see.
    fn face_cells(&self, g: &OccupancyGrid) -> HashSet<CellIndex> {
        let mut out = HashSet::new();
        let (x0, y0, x1, y1) = (self.x0, self.y0, self.x1, self.y1);
        let n = 2000;
        for k in 0..=n {
            let f = f64::from(k) / f64::from(n);
            let x = x0 + f * (x1 - x0);
            let y = y0 + f * (y1 - y0);
            out.insert(g.cell_of(x, y0));
            out.insert(g.cell_of(x, y1 - 1e-9));
            out.insert(g.cell_of(x0, y));
            out.insert(g.cell_of(x1 - 1e-9, y));
        }
        out
    }

    /// Cells at least `margin_m` inside the interior.
    fn deep_interior(&self, g: &OccupancyGrid, margin_m: f64) -> Vec<CellIndex> {
        let s = g.cell_size_m();
        let a = g.cell_of(self.x0 + margin_m, self.y0 + margin_m);
        let b = g.cell_of(self.x1 - margin_m, self.y1 - margin_m);
        let mut out = Vec::new();
        for iy in a.iy + 1..b.iy {
            for ix in a.ix + 1..b.ix {
                let c = CellIndex::new(ix, iy);
                let (cx, cy) = g.cell_center(c);
                debug_assert!(cx - s / 2.0 >= self.x0 && cy - s / 2.0 >= self.y0);
                out.push(c);
            }
        }
        out
    }
}

fn occupied_cells(g: &OccupancyGrid) -> Vec<CellIndex> {
    let mut v = Vec::new();
    g.for_each_known(|c, u| {
        if g.classify_units(u) == Occupancy::Occupied {
            v.push(c);
        }
    });
    v
}

fn stamp_s(t: f64) -> Stamp {
    Stamp::from_secs_f64(t)
}

/// Drives the mapper through `poses`, a scan then a sweep at each.
fn drive(mapper: &mut Mapper, world: &[Seg], poses: &[Pose2]) -> Vec<Vec<SonarDecision>> {
    poses
        .iter()
        .enumerate()
        .map(|(k, p)| drive_from(mapper, world, p, k))
        .collect()
}

fn room_poses() -> Vec<Pose2> {
    let mut v = Vec::new();
    for &(x, y) in &[(1.0, 1.0), (3.0, 2.0), (2.0, 1.5)] {
        for k in 0..4 {
            v.push(Pose2::new(x, y, f64::from(k) * PI / 2.0 + 0.1));
        }
    }
    v
}

// ---------------------------------------------------------------- laser map

#[test]
fn laser_map_of_a_synthetic_room_matches_its_walls_and_its_floor_is_free() {
    let room = Room {
        x0: 0.013,
        y0: 0.021,
        x1: 4.013,
        y1: 3.021,
    };
    let world = room.faces();
    let mut mapper = Mapper::new(MapperConfig::default());
    drive(&mut mapper, &world, &room_poses());
    let m_l = mapper.laser_map();

    let occupied = occupied_cells(m_l);
    let true_pos = occupied.iter().filter(|c| room.in_wall(m_l, **c)).count();
    let precision = true_pos as f64 / occupied.len() as f64;
    let faces = room.face_cells(m_l);
    let found = faces
        .iter()
        .filter(|c| m_l.occupancy(**c) == Occupancy::Occupied)
        .count();
    let recall = found as f64 / faces.len() as f64;
    eprintln!(
        "room: {} occupied cells, precision {precision:.3}, recall {recall:.3} ({found}/{})",
        occupied.len(),
        faces.len()
    );
    for c in occupied.iter().filter(|c| !room.in_wall(m_l, **c)).take(40) {
        let (x, y) = m_l.cell_center(*c);
        eprintln!("fp {c:?} at ({x:.3}, {y:.3}) l={:.2}", m_l.log_odds(*c));
    }
    assert!(precision > 0.95, "precision {precision:.3}");
    assert!(recall > 0.95, "recall {recall:.3}");

    let floor = room.deep_interior(m_l, 0.1);
    let free = floor
        .iter()
        .filter(|c| m_l.occupancy(**c) == Occupancy::Free)
        .count();
    assert!(floor.len() > 4000);
    assert_eq!(
        free,
        floor.len(),
        "every floor cell away from the walls is free"
    );
    // No sonar reading here is shorter than the laser: m_f is m_l.
    let mut differing = 0;
    m_l.for_each_known(|c, u| differing += usize::from(mapper.fused_map().units(c) != u));
    assert_eq!(differing, 0);
}

/// A scan decoded from an LMS `B0` telegram: beams 0–180 (the right half)
/// hit a wall 2 m away, beams 181–360 (the left half) carry the special
/// codes 0x1FF7–0x1FFF in turn.
fn coded_scan(mm: bool) -> LaserScan {
    use fusemap::hal::lms2xx::{MeasuredValues, MeasuringMode, ScanContext, ScanVariant};
    let two_m: u16 = if mm { 2000 } else { 200 };
    let raw_values = (0..361u16)
        .map(|i| if i <= 180 { two_m } else { 0x1FF7 + (i % 9) })
        .collect();
    let b0 = MeasuredValues {
        partial: false,
        partial_index: 0,
        raw_unit_bits: if mm { 0b01 } else { 0b00 },
        raw_values,
        indices: None,
    };
    let ctx = ScanContext {
        variant: ScanVariant::POWER_ON,
        measuring_mode: MeasuringMode::R13FieldsAbDazzle,
        mount: Pose2::IDENTITY,
    };
    b0.to_laser_scan(&ctx, stamp_s(0.0)).expect("a valid B0")
}

#[test]
fn lms_error_codes_never_clear_space_in_mm_or_cm_mode() {
    for mm in [true, false] {
        let scan = coded_scan(mm);
        let mut mapper = Mapper::new(MapperConfig::default());
        mapper.integrate_laser(&scan, &Pose2::IDENTITY);
        let g = mapper.laser_map();
        let mut known = 0;
        g.for_each_known(|c, _| {
            known += 1;
            let (x, y) = g.cell_center(c);
            // The right half's beams reach 2 m (plus the wall's band); the
            // coded left half leaves every cell unknown.
            assert!(
                y < 0.06 && x.hypot(y) < 2.2,
                "mm {mm}: cell at ({x:.2}, {y:.2}) changed by a beam with no return"
            );
        });
        assert!(
            known > 500,
            "mm {mm}: the valid half mapped only {known} cells"
        );
        assert!(mapper.stats().beams_free_only == 0, "{:?}", mapper.stats());
    }
}

#[test]
fn no_return_rays_clear_only_the_configured_distance() {
    let mut config = MapperConfig::default();
    config.laser.no_return_free_m = 1.5;
    let scan = coded_scan(true);
    let mut mapper = Mapper::new(config);
    mapper.integrate_laser(&scan, &Pose2::IDENTITY);
    let g = mapper.laser_map();
    let mut left_free = 0;
    g.for_each_known(|c, u| {
        let (x, y) = g.cell_center(c);
        if y > 0.1 {
            assert!(u < 0, "({x:.2}, {y:.2}) is not free: {u}");
            assert!(
                x.hypot(y) < 1.5 + 0.05,
                "({x:.2}, {y:.2}) is free beyond the 1.5 m ray"
            );
            left_free += usize::from(g.occupancy(c) == Occupancy::Free);
        }
    });
    assert!(left_free > 100, "the rays cleared only {left_free} cells");
}

/// A corridor open beyond the laser's reach (side walls at y = ±1 m out to
/// 12 m, no end wall), a closed glass door across it at x = 2 m, and, when
/// `person`, someone standing behind the glass at x = 5 m.
fn open_corridor(person: bool) -> Vec<Seg> {
    let mut w = vec![
        wall((-1.0, -1.0), (12.0, -1.0)),
        wall((-1.0, 1.0), (12.0, 1.0)),
        wall((-1.0, -1.0), (-1.0, 1.0)),
        sonar_only((2.013, -1.0), (2.013, 1.0)),
    ];
    if person {
        w.push(wall((5.013, -0.25), (5.013, 0.25)));
    }
    w
}

/// m_l and m_f after the robot looked down [`open_corridor`] with the
/// person there (three scans and sweeps), then with the person gone
/// (twelve), for a given `no_return_retract_m`; and the cells of the
/// person's face.
fn person_walks_off(retract_m: f64) -> (Mapper, Vec<CellIndex>) {
    let mut config = MapperConfig::default();
    config.laser.no_return_retract_m = retract_m;
    let mut mapper = Mapper::new(config);
    let poses: Vec<Pose2> = (0..15)
        .map(|k| Pose2::new(0.02 * f64::from(k), 0.0, 0.01 * f64::from(k % 3)))
        .collect();
    for (k, p) in poses.iter().enumerate() {
        let world = open_corridor(k < 3);
        drive_from(&mut mapper, &world, p, k);
    }
    let face = column(mapper.laser_map(), 5.02, 0.0, 0.2);
    (mapper, face)
}

/// One scan then one sweep of `world` from `p`, the `k`-th of a drive:
/// the sweep's decisions.
fn drive_from(mapper: &mut Mapper, world: &[Seg], p: &Pose2, k: usize) -> Vec<SonarDecision> {
    let t = stamp_s(0.2 * k as f64);
    let scan = scan_of(world, p, t);
    mapper.integrate_laser(&scan, p);
    let sweep = sweep_of(world, p, t);
    mapper.integrate_sonar(&sweep, p, Some(&scan))
}

#[test]
fn a_beam_with_no_return_takes_back_a_person_who_walked_off_but_frees_nothing() {
    let count = |g: &OccupancyGrid, cells: &[CellIndex], class: Occupancy| {
        cells.iter().filter(|c| g.occupancy(**c) == class).count()
    };
    // Without the rule (the old behaviour), the person stays in both maps
    // for good: nothing behind the face returns, so nothing clears it.
    let (kept, face) = person_walks_off(0.0);
    for g in [kept.laser_map(), kept.fused_map()] {
        assert!(
            count(g, &face, Occupancy::Occupied) * 2 >= face.len(),
            "the person was not mapped at all: {} of {} cells",
            count(g, &face, Occupancy::Occupied),
            face.len()
        );
    }
    let (m, face) = person_walks_off(30.0);
    assert!(m.stats().cells_retracted > 0, "{:?}", m.stats());
    for (name, g) in [("m_l", m.laser_map()), ("m_f", m.fused_map())] {
        assert_eq!(
            count(g, &face, Occupancy::Occupied),
            0,
            "{name}: the person who walked off is still there"
        );
        // Nothing ever came back from there: no free space either.
        assert_eq!(
            count(g, &face, Occupancy::Free),
            0,
            "{name}: a beam with no return made the person's place free"
        );
    }
    // The glass in front, heard by the sonar only, stays in m_f, and the
    // side walls the laser keeps seeing stay in both maps.
    let door = column(m.fused_map(), 2.02, 0.0, 0.5);
    assert!(
        count(m.fused_map(), &door, Occupancy::Occupied) * 10 >= door.len() * 9,
        "the glass door left m_f: {} of {}",
        count(m.fused_map(), &door, Occupancy::Occupied),
        door.len()
    );
    let side = |g: &OccupancyGrid| {
        (0..40)
            .filter(|i| {
                let c = g.cell_of(0.5 + 0.1 * f64::from(*i), 1.0);
                g.occupancy(c) == Occupancy::Occupied
            })
            .count()
    };
    assert_eq!(
        side(m.laser_map()),
        side(kept.laser_map()),
        "a side wall lost cells"
    );
}

// ---------------------------------------------------------------- fusion

/// A 2 m wide corridor ending at x = 6 m, with a closed glass door across it
/// at x = 3 m.
fn glass_corridor() -> Vec<Seg> {
    let (y0, y1) = (-0.989, 1.011);
    vec![
        wall((-1.0, y0), (6.013, y0)),
        wall((-1.0, y1), (6.013, y1)),
        wall((6.013, y0), (6.013, y1)),
        wall((-1.0, y0), (-1.0, y1)),
        sonar_only((3.013, y0), (3.013, y1)),
    ]
}

fn corridor_poses() -> Vec<Pose2> {
    (0..12)
        .map(|k| Pose2::new(0.2 + 0.1 * f64::from(k), 0.011, 0.0))
        .collect()
}

/// Cells of the line x = `x`, |y| < `half_m`.
fn column(g: &OccupancyGrid, x: f64, y_c: f64, half_m: f64) -> Vec<CellIndex> {
    let a = g.cell_of(x, y_c - half_m);
    let b = g.cell_of(x, y_c + half_m);
    (a.iy..=b.iy).map(|iy| CellIndex::new(a.ix, iy)).collect()
}

#[test]
fn glass_door_is_absent_from_the_laser_map_and_present_in_the_fused_map() {
    let world = glass_corridor();
    let mut mapper = Mapper::new(MapperConfig::default());
    let decisions = drive(&mut mapper, &world, &corridor_poses());
    assert!(decisions
        .iter()
        .all(|d| matches!(d[0], SonarDecision::Shorter { .. })));

    let door = column(mapper.laser_map(), 3.013, 0.011, 0.35);
    let m_l = mapper.laser_map();
    let m_f = mapper.fused_map();
    let l_free = door
        .iter()
        .filter(|c| m_l.occupancy(**c) == Occupancy::Free)
        .count();
    let l_occ = door
        .iter()
        .filter(|c| m_l.occupancy(**c) == Occupancy::Occupied)
        .count();
    let f_occ = door
        .iter()
        .filter(|c| m_f.occupancy(**c) == Occupancy::Occupied)
        .count();
    eprintln!(
        "glass: {} door cells, m_l free {l_free} occupied {l_occ}, m_f occupied {f_occ}",
        door.len()
    );
    assert_eq!(l_occ, 0, "the laser must not see glass");
    assert!(
        l_free * 10 >= door.len() * 9,
        "the laser saw through the door"
    );
    assert!(f_occ * 10 >= door.len() * 9, "m_f holds the door");
    assert!(
        door.iter()
            .filter(|c| mapper.sonar_only_occupied(**c))
            .count()
            == f_occ
    );
    // The laser saw the end wall behind the glass; it is in both maps.
    let end = column(m_l, 6.02, 0.011, 0.3);
    assert!(end.iter().all(|c| m_l.occupancy(*c) == Occupancy::Occupied));
    assert!(end.iter().all(|c| m_f.occupancy(*c) == Occupancy::Occupied));
}

#[test]
fn object_below_the_laser_plane_is_only_in_the_fused_map() {
    let room = Room {
        x0: 0.013,
        y0: -1.989,
        x1: 5.013,
        y1: 2.011,
    };
    let mut world = room.faces();
    // A 0.3 m low box 1.5 m ahead of the robot's path.
    let (bx0, bx1, by0, by1) = (2.213, 2.513, -0.139, 0.161);
    world.push(sonar_only((bx0, by0), (bx0, by1)));
    world.push(sonar_only((bx0, by1), (bx1, by1)));
    world.push(sonar_only((bx1, by1), (bx1, by0)));
    world.push(sonar_only((bx1, by0), (bx0, by0)));
    let poses: Vec<Pose2> = (0..10)
        .map(|k| Pose2::new(0.6 + 0.05 * f64::from(k), 0.011, 0.0))
        .collect();
    let mut mapper = Mapper::new(MapperConfig::default());
    drive(&mut mapper, &world, &poses);
    let face = column(mapper.laser_map(), bx0, 0.011, 0.14);
    let m_l = mapper.laser_map();
    let m_f = mapper.fused_map();
    assert!(face.iter().all(|c| m_l.occupancy(*c) == Occupancy::Free));
    let f_occ = face
        .iter()
        .filter(|c| m_f.occupancy(**c) == Occupancy::Occupied)
        .count();
    assert_eq!(f_occ, face.len(), "the box's face is an obstacle in m_f");
    // The room's walls are untouched by the sonar: m_f and m_l agree there.
    let walls = room.face_cells(m_l);
    let agree = walls
        .iter()
        .filter(|c| m_l.occupancy(**c) == m_f.occupancy(**c))
        .count();
    assert_eq!(agree, walls.len());
}

/// A wall 2 m ahead; the sonar readings pass through it (specular) and say
/// 4.5 m. Returns the mapper and the wall's cells in front of the robot.
fn specular_run(config: MapperConfig) -> (Mapper, Vec<CellIndex>, Vec<Vec<SonarDecision>>) {
    let world = vec![wall((2.113, -3.0), (2.113, 3.0))];
    let robot = Pose2::new(0.0, 0.011, 0.0);
    let mut mapper = Mapper::new(config);
    let scan = scan_of(&world, &robot, Stamp::ZERO);
    for _ in 0..5 {
        mapper.integrate_laser(&scan, &robot);
    }
    let mut decisions = Vec::new();
    for k in 0..10 {
        let t = stamp_s(0.1 * f64::from(k));
        let mut sweep = sweep_of(&[], &robot, t);
        for r in &mut sweep.readings {
            r.range_m = 4.5;
            r.status = SonarStatus::Echo;
        }
        decisions.push(mapper.integrate_sonar(&sweep, &robot, Some(&scan)));
    }
    let wall_cells = column(mapper.laser_map(), 2.113, 0.011, 0.8);
    (mapper, wall_cells, decisions)
}

#[test]
fn specular_long_sonar_readings_do_not_clear_a_laser_seen_wall() {
    let mut config = MapperConfig::default();
    config.fusion.outside_view = OutsideViewSonar::ObstaclesOnly;
    let (mapper, wall_cells, decisions) = specular_run(config);
    for d in &decisions {
        for i in [0usize, 1, 2, 14, 15] {
            assert!(
                matches!(d[i], SonarDecision::LaserStands { .. }),
                "sonar {i}: {:?}",
                d[i]
            );
        }
    }
    let m_f = mapper.fused_map();
    assert!(wall_cells
        .iter()
        .all(|c| m_f.occupancy(*c) == Occupancy::Occupied));
    // No cell the laser knows was lowered in m_f (the rear sonars may add
    // obstacles behind the robot, never remove anything).
    let mut lowered = 0;
    mapper
        .laser_map()
        .for_each_known(|c, u| lowered += usize::from(m_f.units(c) < u));
    assert_eq!(lowered, 0);
    let behind = m_f.occupancy(m_f.cell_of(-4.7, 0.011));
    assert_eq!(
        behind,
        Occupancy::Occupied,
        "obstacles-only rear sonar adds its echo"
    );
}

#[test]
fn naive_fusion_would_clear_that_wall_which_is_why_eq_8_exists() {
    let mut config = MapperConfig::default();
    config.fusion.rule = FusionRule::All;
    let (mapper, wall_cells, _) = specular_run(config);
    let m_f = mapper.fused_map();
    let still = wall_cells
        .iter()
        .filter(|c| m_f.occupancy(**c) == Occupancy::Occupied)
        .count();
    assert!(
        still * 2 < wall_cells.len(),
        "{still} of {} survive",
        wall_cells.len()
    );
    // m_l never sees sonar, whatever the rule.
    assert!(wall_cells
        .iter()
        .all(|c| mapper.laser_map().occupancy(*c) == Occupancy::Occupied));
}

#[test]
fn sonar_without_a_scan_is_not_compared_and_ignored_by_default() {
    let world = glass_corridor();
    let robot = Pose2::new(0.5, 0.011, 0.0);
    let mut mapper = Mapper::new(MapperConfig::default());
    let d = mapper.integrate_sonar(&sweep_of(&world, &robot, Stamp::ZERO), &robot, None);
    assert!(d
        .iter()
        .all(|d| matches!(d, SonarDecision::OutsideView | SonarDecision::Dropped)));
    assert_eq!(mapper.fused_map().tile_count(), 0);
}

// ---------------------------------------------------------------- properties

fn wide_config() -> MapperConfig {
    // Clamps far away, so only the order of additions could matter.
    let mut c = MapperConfig {
        grid: GridParams {
            log_odds_min: -30.0,
            log_odds_max: 30.0,
            ..GridParams::default()
        },
        ..MapperConfig::default()
    };
    c.fusion.rule = FusionRule::All;
    // Nor a beam with no return taking back what earlier scans saw (it
    // works on what is already there, so there order matters by design:
    // `a_beam_with_no_return_takes_back_a_person_who_walked_off_but_frees_nothing`).
    c.laser.no_return_retract_m = 0.0;
    // Nor the stored sonar arcs: a reading that contradicts a stored arc
    // lowers what is there, all the sonar's evidence on the cell, so there
    // too the order matters by design
    // (`mapping::fusion::arc_tests` in the library tests what they do).
    c.fusion.sonar_arcs = false;
    c
}

fn small_scan(ranges: &[f32], stamp: Stamp) -> LaserScan {
    LaserScan {
        stamp,
        mount: laser_mount(),
        angle_min_rad: -0.6,
        angle_increment_rad: 1.2 / (ranges.len().max(2) - 1) as f64,
        max_range_m: LASER_MAX_M,
        status: ranges
            .iter()
            .map(|&r| {
                if r >= LASER_MAX_M {
                    BeamStatus::NoReturn
                } else {
                    BeamStatus::Valid
                }
            })
            .collect(),
        ranges_m: ranges.to_vec(),
    }
}

fn cells_of(g: &OccupancyGrid) -> Vec<(CellIndex, i16)> {
    let mut v = Vec::new();
    g.for_each_known(|c, u| v.push((c, u)));
    v.sort();
    v
}

fn pose_strategy() -> impl Strategy<Value = Pose2> {
    (-3.0..3.0f64, -3.0..3.0f64, -PI..PI).prop_map(|(x, y, t)| Pose2::new(x, y, t))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn log_odds_updates_do_not_depend_on_their_order(
        scans in proptest::collection::vec(
            (pose_strategy(), proptest::collection::vec(0.2f32..9.0, 5..12)), 2..6),
        sonars in proptest::collection::vec((pose_strategy(), 0.3f32..4.0, 0usize..16), 1..6),
        rotate in 1usize..5,
    ) {
        let build = |order: &[usize], sonar_order: &[usize]| {
            let mut m = Mapper::new(wide_config());
            for &i in order {
                let (pose, ranges) = &scans[i];
                m.integrate_laser(&small_scan(ranges, Stamp::ZERO), pose);
            }
            for &i in sonar_order {
                let (pose, r, idx) = sonars[i];
                let sweep = SonarSweep {
                    stamp: Stamp::ZERO,
                    readings: vec![SonarReading {
                        stamp: Stamp::ZERO,
                        index: idx as u8,
                        mount: sonar_mount(idx),
                        range_m: r,
                        status: SonarStatus::Echo,
                    }],
                };
                m.integrate_sonar(&sweep, &pose, None);
            }
            m
        };
        let fwd: Vec<usize> = (0..scans.len()).collect();
        let mut perm = fwd.clone();
        perm.rotate_left(rotate % scans.len());
        perm.reverse();
        let s_fwd: Vec<usize> = (0..sonars.len()).collect();
        let mut s_perm = s_fwd.clone();
        s_perm.reverse();
        let a = build(&fwd, &s_fwd);
        let b = build(&perm, &s_perm);
        prop_assert!(!cells_of(a.laser_map()).is_empty());
        prop_assert_eq!(cells_of(a.laser_map()), cells_of(b.laser_map()));
        prop_assert_eq!(cells_of(a.fused_map()), cells_of(b.fused_map()));
    }

    #[test]
    fn one_laser_beam_touches_only_cells_its_segment_crosses(
        pose in pose_strategy(),
        range in 0.1f32..9.0,
        no_return_free in prop_oneof![Just(0.0f64), 0.5f64..7.0],
    ) {
        // A return clears up to itself and marks the bands behind it; a
        // beam with no return (range at the device maximum here) clears
        // only `no_return_free_m`, and by default nothing at all.
        let mut config = MapperConfig::default();
        config.laser.no_return_free_m = no_return_free;
        let no_return = range >= LASER_MAX_M;
        let reach = {
            let b = config.laser.bands(f64::from(range), config.grid.cell_size_m);
            if no_return { no_return_free } else { f64::from(range) + b.d3_m + b.d4_m }
        };
        let mut m = Mapper::new(config);
        let mut scan = small_scan(&[range], Stamp::ZERO);
        scan.angle_min_rad = 0.3;
        m.integrate_laser(&scan, &pose);
        let sensor = pose.compose(&scan.mount);
        let a = sensor.theta_rad + 0.3;
        let p0 = (sensor.x_m, sensor.y_m);
        let p1 = (p0.0 + reach * a.cos(), p0.1 + reach * a.sin());
        let g = m.laser_map();
        let cells = cells_of(g);
        if no_return && no_return_free == 0.0 {
            prop_assert!(cells.is_empty(), "a beam with no return changed {} cells", cells.len());
        } else {
            prop_assert!(!cells.is_empty());
        }
        for (c, u) in &cells {
            prop_assert!(segment_meets_cell(g, *c, p0, p1), "cell {:?} off the beam", c);
            if no_return {
                prop_assert!(*u < 0, "cell {:?} of a no-return beam is not free", c);
            }
        }
        if !no_return {
            let hit = g.cell_of(p0.0 + f64::from(range) * a.cos(), p0.1 + f64::from(range) * a.sin());
            prop_assert_eq!(g.occupancy(hit), Occupancy::Occupied);
        }
    }

    #[test]
    fn one_sonar_reading_touches_only_cells_inside_its_cone(
        pose in pose_strategy(),
        range in 0.2f32..4.9,
        idx in 0usize..16,
    ) {
        let config = wide_config();
        let b = config.sonar.bands(f64::from(range), config.grid.cell_size_m);
        let reach = f64::from(range) + b.d3_m + b.d4_m;
        let half = config.sonar.cone_half_angle_deg.to_radians();
        let mut m = Mapper::new(config);
        let mount = sonar_mount(idx);
        let sweep = SonarSweep {
            stamp: Stamp::ZERO,
            readings: vec![SonarReading { stamp: Stamp::ZERO, index: idx as u8, mount, range_m: range, status: SonarStatus::Echo }],
        };
        m.integrate_sonar(&sweep, &pose, None);
        let s = pose.compose(&mount);
        let g = m.fused_map();
        let cells = cells_of(g);
        prop_assert!(cells.len() > 3);
        prop_assert!(cells_of(m.laser_map()).is_empty(), "sonar never reaches m_l");
        for (c, _) in &cells {
            let (x, y) = g.cell_center(*c);
            let (dx, dy) = (x - s.x_m, y - s.y_m);
            let d = dx.hypot(dy);
            let off = fusemap::hal::sample::wrap_angle(dy.atan2(dx) - s.theta_rad);
            prop_assert!(d <= reach + 1e-9, "cell {:?} at {} beyond {}", c, d, reach);
            prop_assert!(off.abs() <= half + 1e-9, "cell {:?} at {} rad off axis", c, off);
        }
    }
}

/// Does the segment p0–p1 meet the closed square of cell `c`? (Liang–Barsky.)
fn segment_meets_cell(g: &OccupancyGrid, c: CellIndex, p0: (f64, f64), p1: (f64, f64)) -> bool {
    let s = g.cell_size_m();
    let eps = 1e-9;
    let (xmin, ymin) = (f64::from(c.ix) * s - eps, f64::from(c.iy) * s - eps);
    let (xmax, ymax) = (xmin + s + 2.0 * eps, ymin + s + 2.0 * eps);
    let (dx, dy) = (p1.0 - p0.0, p1.1 - p0.1);
    let mut t0: f64 = 0.0;
    let mut t1: f64 = 1.0;
    for (p, q) in [
        (-dx, p0.0 - xmin),
        (dx, xmax - p0.0),
        (-dy, p0.1 - ymin),
        (dy, ymax - p0.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    t0 <= t1
}

// ---------------------------------------------------------------- map files

#[test]
fn pgm_and_yaml_read_back_give_the_same_occupancy_classes() {
    use fusemap::io::mapfile::{read_ros_map, write_ros_map};
    let world = glass_corridor();
    let mut mapper = Mapper::new(MapperConfig::default());
    drive(&mut mapper, &world, &corridor_poses()[..4]);
    let dir = rig::scratch("mapping", "roundtrip");
    for (name, g) in [("m_l", mapper.laser_map()), ("m_f", mapper.fused_map())] {
        let meta = write_ros_map(&dir, name, g).expect("write");
        assert_eq!(meta.mode, "trinary");
        let loaded = read_ros_map(&dir.join(format!("{name}.yaml"))).expect("read");
        assert_eq!(loaded.meta, meta);
        let b = g.bounds().expect("bounds");
        assert_eq!((loaded.width, loaded.height), (b.width(), b.height()));
        let mut counts = [0usize; 3];
        for iy in b.min.iy..=b.max.iy {
            for ix in b.min.ix..=b.max.ix {
                let c = CellIndex::new(ix, iy);
                let (x, y) = g.cell_center(c);
                let want = g.occupancy(c);
                assert_eq!(loaded.class_at(x, y), Some(want), "{name} cell {c:?}");
                counts[want as usize] += 1;
            }
        }
        assert!(
            counts.iter().all(|&n| n > 100),
            "{name}: all three classes present {counts:?}"
        );
    }
    // The two maps differ exactly where the glass is.
    let l = read_ros_map(&dir.join("m_l.yaml")).expect("m_l");
    let f = read_ros_map(&dir.join("m_f.yaml")).expect("m_f");
    assert_eq!(l.class_at(3.02, 0.011), Some(Occupancy::Free));
    assert_eq!(f.class_at(3.02, 0.011), Some(Occupancy::Occupied));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn png_shows_sonar_only_obstacles_in_purple_and_the_trajectory_upscaled() {
    use fusemap::io::mapfile::{write_png, PNG_OCCUPIED, PNG_SONAR_ONLY, PNG_TRAJECTORY};
    use fusemap::io::mapimage::{PngLayout, STRIP_PX};
    let world = glass_corridor();
    let poses = corridor_poses();
    let mut mapper = Mapper::new(MapperConfig::default());
    drive(&mut mapper, &world, &poses);
    let dir = rig::scratch("mapping", "png");
    let path = dir.join("m_f.png");
    write_png(&path, mapper.fused_map(), Some(mapper.laser_map()), &poses).expect("png");
    let file = std::io::BufReader::new(std::fs::File::open(&path).expect("open"));
    // As a viewer sees it: palette entries expanded to RGB.
    let mut decoder = png::Decoder::new(file);
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().expect("png header");
    let mut buf = vec![0; reader.output_buffer_size().expect("size")];
    let info = reader.next_frame(&mut buf).expect("frame");
    assert_eq!(info.color_type, png::ColorType::Rgb, "expanded to RGB");
    let g = mapper.fused_map();
    // The image covers the known cells, the origin and the trajectory
    // (which starts behind the first scan's reach), each cell several
    // pixels wide, with the strip for the scale bar below.
    let origin = fusemap::mapping::CellIndex::new(0, 0);
    let mut b = g
        .bounds()
        .expect("bounds")
        .union(&fusemap::mapping::CellRect {
            min: origin,
            max: origin,
        });
    for p in &poses {
        let c = g.cell_of(p.x_m, p.y_m);
        b = b.union(&fusemap::mapping::CellRect { min: c, max: c });
    }
    assert!(b.min.ix < g.bounds().expect("bounds").min.ix);
    let layout = PngLayout::of(g, &poses);
    assert_eq!(layout.rect, b);
    assert!(
        layout.scale >= 4,
        "a 5 cm cell is visible: {}",
        layout.scale
    );
    assert_eq!(
        (info.width as usize, info.height as usize),
        (
            (b.width() * layout.scale).max(200),
            b.height() * layout.scale + STRIP_PX
        )
    );
    let w = info.width as usize;
    let pixel = |col: usize, row: usize| {
        let i = (row * w + col) * 3;
        [buf[i], buf[i + 1], buf[i + 2]]
    };
    // The middle of a cell's square.
    let cell = |x: f64, y: f64| {
        let (col, row) = layout.cell_pixel(g.cell_of(x, y));
        pixel(col + layout.scale / 2, row + layout.scale / 2)
    };
    assert_eq!(cell(3.02, 0.011), PNG_SONAR_ONLY, "glass door");
    assert_eq!(
        cell(6.02, 0.011),
        PNG_OCCUPIED,
        "end wall, seen by the laser"
    );
    let (px, py) = layout.point_pixel(0.6, 0.011);
    assert_eq!(pixel(px as usize, py as usize), PNG_TRAJECTORY);
    // The scale bar: a black bar in the strip, starting at the left.
    let strip_row = b.height() * layout.scale + 23;
    assert_eq!(pixel(10, strip_row), PNG_OCCUPIED, "scale bar");
    assert_eq!(pixel(20, strip_row), PNG_OCCUPIED, "scale bar");
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------- docs plot

/// Renders Eq. 2 along the beam axis, like the paper's Fig. 1: P(m | z, x)
/// against d − z for the sonar (on the axis and 10° off it) and the laser,
/// at z = 3 m. Pixels: x from −0.5 m to +0.5 m, P from 0 to 1; grid lines
/// every 0.1 m and every 0.1 in P, the prior 0.5 and d = z darker.
fn sensor_model_plot() -> (u32, u32, Vec<u8>) {
    use fusemap::mapping::SensorModelParams;
    let (w, h) = (800u32, 400u32);
    let (wu, hu) = (w as usize, h as usize);
    let mut rgb = vec![255u8; wu * hu * 3];
    let put = |x: usize, y: usize, c: [u8; 3], rgb: &mut Vec<u8>| {
        if x < wu && y < hu {
            let i = (y * wu + x) * 3;
            rgb[i..i + 3].copy_from_slice(&c);
        }
    };
    let px_of = |dz: f64| ((dz + 0.5) / 1.0 * f64::from(w - 1)).round() as usize;
    let py_of = |p: f64| ((1.0 - p) * f64::from(h - 1)).round() as usize;
    for k in 0..=10 {
        let grey = if k == 5 {
            [120, 120, 120]
        } else {
            [220, 220, 220]
        };
        let x = px_of(-0.5 + 0.1 * f64::from(k));
        let y = py_of(0.1 * f64::from(k));
        for t in 0..hu {
            put(x, t, grey, &mut rgb);
        }
        for t in 0..wu {
            put(t, y, grey, &mut rgb);
        }
    }
    let z = 3.0;
    let sonar = SensorModelParams::sonar();
    let laser = SensorModelParams::laser();
    let curves: [(&SensorModelParams, f64, [u8; 3]); 3] = [
        (&sonar, 0.0, [40, 70, 200]),
        (&sonar, 10f64.to_radians(), [120, 170, 240]),
        (&laser, 0.0, [210, 40, 40]),
    ];
    for (params, theta, colour) in curves {
        let mut last: Option<usize> = None;
        for x in 0..wu {
            let dz = -0.5 + x as f64 / f64::from(w - 1);
            let p = params.probability(z + dz, theta, z, 0.05);
            let y = py_of(p);
            let (a, b) = match last {
                Some(l) => (l.min(y), l.max(y)),
                None => (y, y),
            };
            for yy in a..=b {
                for t in 0..3 {
                    put(x, yy + t, colour, &mut rgb);
                }
            }
            last = Some(y);
        }
    }
    (w, h, rgb)
}

#[test]
fn sensor_model_plot_shows_the_free_ramp_occupied_and_unknown_parts() {
    let (w, h, rgb) = sensor_model_plot();
    assert_eq!(rgb.len(), (w * h * 3) as usize);
    // The sonar curve (blue) is low before the reading and high at it.
    let column_has = |x: usize, c: [u8; 3]| {
        (0..h as usize).find(|&y| {
            let i = (y * w as usize + x) * 3;
            rgb[i..i + 3] == c
        })
    };
    let blue = [40, 70, 200];
    let before = column_has(50, blue).expect("curve before the reading");
    let at = column_has(400, blue).expect("curve at the reading");
    assert!(before > at + 100, "free part below the occupied part");
}

/// Writes `docs/sensor-model.png`. Run on purpose:
/// `cargo test --test daemon mapping::write_sensor_model_plot -- --ignored`.
#[test]
#[ignore]
fn write_sensor_model_plot() {
    let (w, h, rgb) = sensor_model_plot();
    let path = rig::repo("docs/sensor-model.png");
    std::fs::create_dir_all(path.parent().expect("docs dir")).expect("mkdir docs");
    fusemap::io::mapimage::write_rgb_png(&path, w, h, &rgb).expect("write docs/sensor-model.png");
}
