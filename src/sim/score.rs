//! How good a map is, measured against the world the simulator knows.
//!
//! Owns two figures per map (m_l and m_f of `docs/model.md`, "Two maps and
//! selective fusion"), both at a tolerance of [`ScoreParams::tolerance_m`]
//! (0.15 m):
//!
//! - **precision**: of the map's occupied cells, the share whose centre lies
//!   within the tolerance of a true surface (any material). A sonar arc drawn
//!   across free space, or a person who walked on, counts against it.
//! - **recall**: of the true surfaces the robot could have sensed from its
//!   true trajectory, the share (by length, in samples every
//!   [`ScoreParams::sample_step_m`]) that has an occupied cell within the
//!   tolerance. Also per material: walls, glass, low obstacles.
//!
//! "Could have sensed" is decided per material, by the sensor that can see
//! it. A wall sample counts when, from some pose of the trajectory, it lies
//! in the laser's half plane ahead, within the laser's range, not hidden by
//! another wall, and seen steeply enough that the laser's beams fall on it
//! no more than [`ScoreParams::laser_spacing_m`] apart (range × beam step ÷
//! cos(incidence)). A glass or low sample counts when some front sonar, at
//! some pose of the trajectory, had its nearest echo within the tolerance of
//! it: a sonar reports one range per ping, the nearest thing in its cone
//! that echoes (met within the critical angle of its normal, beyond which
//! the sound glances off; `src/sim/physics.rs`), so a table edge that is
//! never the nearest echo was never measured by any sonar. The cone is
//! searched ray by ray as the simulator does. Glass and low samples within
//! [`ScoreParams::wall_margin_m`] of a wall (the ends of a glass door in its
//! jambs) are not counted: the wall's cells would find them. So m_l, which never holds
//! glass or low obstacles, scores a recall below one wherever the world has
//! them, and zero for them alone.
//!
//! Everything is in the map frame (the start pose's frame): the caller
//! hands in the world and the true trajectory, and the world's surfaces are
//! moved into that frame here. Pure: no I/O, no clock.

use serde::Serialize;

use super::world::{point_segment_distance_m, Material, World};
use crate::hal::sample::{wrap_angle, Pose2, Stamp};
use crate::mapping::grid::{CellIndex, Occupancy, OccupancyGrid};

/// How the score is taken.
#[derive(Clone, Debug, PartialEq)]
pub struct ScoreParams {
    /// A cell within this of a surface, or a surface within this of a cell,
    /// counts, metres.
    pub tolerance_m: f64,
    /// Surfaces are sampled this often along their length, metres.
    pub sample_step_m: f64,
    /// The laser's range, metres (8.18 m in mm mode, 81.8 m in cm mode).
    pub laser_range_m: f64,
    /// Angle between two laser beams, radians.
    pub laser_step_rad: f64,
    /// Beams may fall at most this far apart on a wall for it to count as
    /// seen, metres.
    pub laser_spacing_m: f64,
    /// The sonars' usable range, metres.
    pub sonar_range_m: f64,
    /// The front sonars (those whose whole cone lies inside the laser's
    /// field, the ones Eq. 8 uses) in the robot frame.
    pub sonar_mounts: Vec<Pose2>,
    /// Half opening of each sonar's cone, degrees.
    pub sonar_half_angle_deg: f64,
    /// Rays cast across each cone to find its nearest echo.
    pub sonar_rays: usize,
    /// Beyond this angle from a surface's normal a sonar ray glances off.
    pub sonar_critical_deg: f64,
    /// The trajectory is thinned to a pose every this many metres…
    pub pose_step_m: f64,
    /// …or this much turn, radians.
    pub pose_turn_rad: f64,
    /// Glass and low samples nearer than this to a wall are not counted
    /// (the wall's cells, up to a cell or two off its line, lie within the
    /// tolerance of them), metres.
    pub wall_margin_m: f64,
}

impl Default for ScoreParams {
    fn default() -> Self {
        ScoreParams {
            tolerance_m: 0.15,
            sample_step_m: 0.05,
            laser_range_m: 8.18,
            laser_step_rad: 0.5f64.to_radians(),
            laser_spacing_m: 0.2,
            sonar_range_m: 5.0,
            sonar_mounts: front_sonars(
                &crate::hal::rflex::SonarLayout::magellan_pro().poses,
                15.0,
                90.0,
            ),
            sonar_half_angle_deg: 15.0,
            sonar_rays: 31,
            sonar_critical_deg: 60.0,
            pose_step_m: 0.2,
            pose_turn_rad: 10f64.to_radians(),
            wall_margin_m: 0.25,
        }
    }
}

/// One map's score.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MapScore {
    /// Occupied cells within the tolerance of a true surface, share.
    pub precision: f64,
    /// Surface samples in view with an occupied cell near, share (all
    /// materials).
    pub recall: f64,
    /// The same over walls only.
    pub recall_wall: Option<f64>,
    /// Over glass only (`None`: the world has no glass in view).
    pub recall_glass: Option<f64>,
    /// Over low obstacles only.
    pub recall_low: Option<f64>,
    pub occupied_cells: u64,
    /// Occupied cells farther than the tolerance from every surface.
    pub stray_cells: u64,
    /// Surface samples in view.
    pub samples_in_view: u64,
}

/// Both maps' scores, for `summary.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MapScores {
    /// m_l, the laser map.
    pub laser: MapScore,
    /// m_f, the fused map.
    pub fused: MapScore,
    /// Cells occupied in m_f but not in m_l: what only the sonar added.
    pub sonar_only_cells: u64,
    /// Of those, the ones farther than the tolerance from every surface.
    pub sonar_only_stray: u64,
}

/// A surface in the map frame.
struct Seg {
    a: (f64, f64),
    b: (f64, f64),
    material: Material,
}

/// A sample of a surface in view: where, and of what.
struct Sample {
    p: (f64, f64),
    material: Material,
}

/// The world's surfaces and the samples of them the trajectory had in view,
/// worked out once for scoring any number of maps.
pub struct Truth {
    params: ScoreParams,
    segs: Vec<Seg>,
    in_view: Vec<Sample>,
}

impl Truth {
    /// The world's surfaces in the map frame and the samples of them in view
    /// of `trajectory` (true poses in the map frame).
    pub fn new(world: &World, trajectory: &[(Stamp, Pose2)], params: ScoreParams) -> Truth {
        let to_map = world.start().inverse();
        let segs: Vec<Seg> = world
            .surfaces()
            .iter()
            .map(|s| Seg {
                a: to_map.transform_point(s.a_m.0, s.a_m.1),
                b: to_map.transform_point(s.b_m.0, s.b_m.1),
                material: s.material,
            })
            .collect();
        let poses = thin(trajectory, params.pose_step_m, params.pose_turn_rad);
        let step = params.sample_step_m.max(1e-3);
        // Every surface's samples, and whether a sensor had them in view.
        let mut samples: Vec<Vec<((f64, f64), bool)>> = segs
            .iter()
            .map(|s| {
                let len = (s.b.0 - s.a.0).hypot(s.b.1 - s.a.1);
                let n = ((len / step).ceil() as usize).max(1);
                (0..n)
                    .map(|i| {
                        let f = (i as f64 + 0.5) / n as f64;
                        let p = (s.a.0 + f * (s.b.0 - s.a.0), s.a.1 + f * (s.b.1 - s.a.1));
                        (p, false)
                    })
                    .collect()
            })
            .collect();
        // Walls: in the laser's view.
        for (k, s) in segs.iter().enumerate() {
            if !s.material.laser_visible() {
                continue;
            }
            let len = (s.b.0 - s.a.0).hypot(s.b.1 - s.a.1);
            let normal = ((s.a.1 - s.b.1) / len, (s.b.0 - s.a.0) / len);
            for sample in samples[k].iter_mut() {
                sample.1 = poses
                    .iter()
                    .any(|pose| laser_sees(&params, &segs, k, sample.0, normal, pose));
            }
        }
        // Glass and low obstacles: near the nearest echo of a front sonar.
        let tol = params.tolerance_m;
        for pose in &poses {
            for mount in &params.sonar_mounts {
                let Some((k, q)) = nearest_echo(&params, &segs, &pose.compose(mount)) else {
                    continue;
                };
                if segs[k].material.laser_visible() {
                    continue;
                }
                for sample in samples[k].iter_mut() {
                    if !sample.1
                        && (sample.0 .0 - q.0).hypot(sample.0 .1 - q.1) <= tol
                        && !near_laser_surface(&segs, sample.0, params.wall_margin_m)
                    {
                        sample.1 = true;
                    }
                }
            }
        }
        let in_view = segs
            .iter()
            .zip(&samples)
            .flat_map(|(s, v)| {
                v.iter().filter(|x| x.1).map(|x| Sample {
                    p: x.0,
                    material: s.material,
                })
            })
            .collect();
        Truth {
            params,
            segs,
            in_view,
        }
    }

    /// Surface samples in view, all materials.
    pub fn samples_in_view(&self) -> usize {
        self.in_view.len()
    }

    /// Distance from a point to the nearest true surface.
    pub fn distance_to_surface_m(&self, p: (f64, f64)) -> f64 {
        self.segs
            .iter()
            .map(|s| point_segment_distance_m(p, s.a, s.b))
            .fold(f64::INFINITY, f64::min)
    }

    /// True when `p` lies within the tolerance of a true surface.
    fn near_surface(&self, p: (f64, f64)) -> bool {
        let tol = self.params.tolerance_m;
        self.segs.iter().any(|s| {
            // A cheap box test before the distance.
            let (x0, x1) = (s.a.0.min(s.b.0) - tol, s.a.0.max(s.b.0) + tol);
            let (y0, y1) = (s.a.1.min(s.b.1) - tol, s.a.1.max(s.b.1) + tol);
            p.0 >= x0
                && p.0 <= x1
                && p.1 >= y0
                && p.1 <= y1
                && point_segment_distance_m(p, s.a, s.b) <= tol
        })
    }

    /// Cells occupied in `fused` but not in `laser`, and how many of them
    /// are stray.
    pub fn sonar_only(&self, laser: &OccupancyGrid, fused: &OccupancyGrid) -> (u64, u64) {
        let (mut n, mut stray) = (0u64, 0u64);
        fused.for_each_known(|c, u| {
            if fused.classify_units(u) == Occupancy::Occupied
                && laser.occupancy(c) != Occupancy::Occupied
            {
                n += 1;
                if !self.near_surface(fused.cell_center(c)) {
                    stray += 1;
                }
            }
        });
        (n, stray)
    }

    /// One map's precision and recall.
    pub fn score(&self, grid: &OccupancyGrid) -> MapScore {
        let tol = self.params.tolerance_m;
        let (mut occupied, mut stray) = (0u64, 0u64);
        grid.for_each_known(|c, u| {
            if grid.classify_units(u) != Occupancy::Occupied {
                return;
            }
            occupied += 1;
            if !self.near_surface(grid.cell_center(c)) {
                stray += 1;
            }
        });
        let mut found = [(0u64, 0u64); 3];
        let slot = |m: Material| match m {
            Material::Wall => 0,
            Material::Glass => 1,
            Material::Low => 2,
        };
        for s in &self.in_view {
            let f = &mut found[slot(s.material)];
            f.1 += 1;
            if occupied_within(grid, s.p, tol) {
                f.0 += 1;
            }
        }
        let share = |(hit, of): (u64, u64)| (of > 0).then(|| hit as f64 / of as f64);
        let all = found.iter().fold((0, 0), |(h, n), &(a, b)| (h + a, n + b));
        MapScore {
            precision: if occupied > 0 {
                (occupied - stray) as f64 / occupied as f64
            } else {
                1.0
            },
            recall: share(all).unwrap_or(1.0),
            recall_wall: share(found[0]),
            recall_glass: share(found[1]),
            recall_low: share(found[2]),
            occupied_cells: occupied,
            stray_cells: stray,
            samples_in_view: all.1,
        }
    }
}

/// Both maps scored against `world` along the true `trajectory`.
pub fn score_maps(
    world: &World,
    trajectory: &[(Stamp, Pose2)],
    laser_map: &OccupancyGrid,
    fused_map: &OccupancyGrid,
    params: ScoreParams,
) -> MapScores {
    let truth = Truth::new(world, trajectory, params);
    let (sonar_only_cells, sonar_only_stray) = truth.sonar_only(laser_map, fused_map);
    MapScores {
        laser: truth.score(laser_map),
        fused: truth.score(fused_map),
        sonar_only_cells,
        sonar_only_stray,
    }
}

/// A pose every `step_m` of travel or `turn_rad` of turn.
fn thin(trajectory: &[(Stamp, Pose2)], step_m: f64, turn_rad: f64) -> Vec<Pose2> {
    let mut out: Vec<Pose2> = Vec::new();
    for (_, p) in trajectory {
        let keep = out.last().is_none_or(|q| {
            (p.x_m - q.x_m).hypot(p.y_m - q.y_m) >= step_m
                || wrap_angle(p.theta_rad - q.theta_rad).abs() >= turn_rad
        });
        if keep {
            out.push(*p);
        }
    }
    out
}

/// The front sonars of `layout`: those whose cone (half opening
/// `half_angle_deg`) lies within `field_half_deg` of straight ahead.
pub fn front_sonars(layout: &[Pose2], half_angle_deg: f64, field_half_deg: f64) -> Vec<Pose2> {
    layout
        .iter()
        .filter(|m| m.theta_rad.to_degrees().abs() + half_angle_deg <= field_half_deg + 1e-9)
        .copied()
        .collect()
}

/// True when the laser could have measured wall point `p` (on surface
/// `own`, unit normal `normal`) from `pose`: ahead, within range, not behind
/// another wall, and hit by beams no farther apart than the spacing.
fn laser_sees(
    params: &ScoreParams,
    segs: &[Seg],
    own: usize,
    p: (f64, f64),
    normal: (f64, f64),
    pose: &Pose2,
) -> bool {
    let d = (p.0 - pose.x_m, p.1 - pose.y_m);
    let r = d.0.hypot(d.1);
    if r < 1e-6 || r > params.laser_range_m {
        return false;
    }
    let bearing = wrap_angle(d.1.atan2(d.0) - pose.theta_rad).abs();
    if bearing > std::f64::consts::FRAC_PI_2 {
        return false;
    }
    let cos_inc = ((d.0 * normal.0 + d.1 * normal.1) / r).abs();
    if r * params.laser_step_rad > params.laser_spacing_m * cos_inc {
        return false;
    }
    // The ends of the segment from the pose to `p`, where surfaces meet, do
    // not count as hiding it.
    let o = (pose.x_m, pose.y_m);
    !segs
        .iter()
        .enumerate()
        .any(|(k, s)| k != own && s.material.laser_visible() && crosses(o, p, s.a, s.b))
}

/// The surface and point of a sonar's nearest echo from `sensor`: the first
/// surface each ray of the cone meets, if met within the critical angle,
/// the nearest of those within range.
fn nearest_echo(params: &ScoreParams, segs: &[Seg], sensor: &Pose2) -> Option<(usize, (f64, f64))> {
    let half = params.sonar_half_angle_deg.to_radians();
    let n = params.sonar_rays.max(1);
    let cos_crit = params.sonar_critical_deg.to_radians().cos();
    let o = (sensor.x_m, sensor.y_m);
    let mut best: Option<(f64, usize, (f64, f64))> = None;
    for i in 0..n {
        let a = sensor.theta_rad - half + 2.0 * half * (i as f64 + 0.5) / n as f64;
        let d = (a.cos(), a.sin());
        let mut first: Option<(f64, usize)> = None;
        for (k, s) in segs.iter().enumerate() {
            if let Some(t) = ray_hit(o, d, s.a, s.b) {
                if t <= params.sonar_range_m && first.is_none_or(|f| t < f.0) {
                    first = Some((t, k));
                }
            }
        }
        let Some((t, k)) = first else { continue };
        let s = &segs[k];
        let len = (s.b.0 - s.a.0).hypot(s.b.1 - s.a.1);
        let cos_inc = ((d.0 * (s.a.1 - s.b.1) + d.1 * (s.b.0 - s.a.0)) / len).abs();
        if cos_inc < cos_crit {
            continue;
        }
        if best.is_none_or(|b| t < b.0) {
            best = Some((t, k, (o.0 + t * d.0, o.1 + t * d.1)));
        }
    }
    best.map(|(_, k, q)| (k, q))
}

/// Where along ray o + t·d (t > 0) segment a–b is met, if it is.
fn ray_hit(o: (f64, f64), d: (f64, f64), a: (f64, f64), b: (f64, f64)) -> Option<f64> {
    crate::hal::world::ray_hit(o, d, a, b).filter(|&t| t > 1e-9)
}

/// True when `p` lies within `tol` of a surface the laser sees: a glass or
/// low sample there is not counted, since the wall's own cells would
/// find it (the ends of a glass door in its jambs).
fn near_laser_surface(segs: &[Seg], p: (f64, f64), tol: f64) -> bool {
    segs.iter()
        .any(|s| s.material.laser_visible() && point_segment_distance_m(p, s.a, s.b) <= tol)
}

/// True when segment o–p crosses segment a–b strictly inside both (a
/// micrometre spared at p's end, where p's own surface meets its
/// neighbours).
fn crosses(o: (f64, f64), p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> bool {
    let d = (p.0 - o.0, p.1 - o.1);
    let len = d.0.hypot(d.1);
    crate::hal::world::line_crossing(o, d, a, b)
        .is_some_and(|(t, u)| t > 0.0 && t < 1.0 - 1e-6 / len.max(1e-6) && (0.0..=1.0).contains(&u))
}

/// True when some occupied cell's centre lies within `r` of `p`.
fn occupied_within(grid: &OccupancyGrid, p: (f64, f64), r: f64) -> bool {
    let c = grid.cell_of(p.0, p.1);
    let n = (r / grid.cell_size_m()).ceil() as i32 + 1;
    for dy in -n..=n {
        for dx in -n..=n {
            let cc = CellIndex::new(c.ix + dx, c.iy + dy);
            let q = grid.cell_center(cc);
            if (q.0 - p.0).hypot(q.1 - p.1) <= r && grid.occupancy(cc) == Occupancy::Occupied {
                return true;
            }
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::grid::GridParams;

    /// The world of `body` (TOML without its `[start]`), the robot starting
    /// at the origin facing +x.
    fn world_from_origin(body: &str, name: &str) -> World {
        let toml = format!("[start]\nx_m = 0.0\ny_m = 0.0\nheading_deg = 0.0\n{body}");
        World::from_toml_str(&toml, name).expect("test world")
    }

    /// A 6 m × 4 m room with a glass pane and a low box, the robot at its
    /// centre facing +x (world frame = map frame: start at the origin).
    fn room() -> World {
        world_from_origin(
            r#"
            [[polyline]]
            points = [[-3, -2], [3, -2], [3, 2], [-3, 2]]
            closed = true
            [[wall]]
            from = [1.5, -1.0]
            to = [1.5, 1.0]
            material = "glass"
            [[rect]]
            min = [1.0, 1.2]
            max = [1.4, 1.6]
            material = "low"
            "#,
            "<test room>",
        )
    }

    fn trajectory() -> Vec<(Stamp, Pose2)> {
        (0..8)
            .map(|k| {
                let a = f64::from(k) * std::f64::consts::FRAC_PI_4;
                (Stamp::from_secs_f64(f64::from(k)), Pose2::new(0.0, 0.0, a))
            })
            .collect()
    }

    /// Marks occupied every cell within half a cell of a surface whose
    /// material passes `keep`.
    fn draw(world: &World, keep: fn(Material) -> bool) -> OccupancyGrid {
        let mut g = OccupancyGrid::new(&GridParams::default());
        for s in world.surfaces().iter().filter(|s| keep(s.material)) {
            let n = (s.length_m() / 0.01).ceil() as usize;
            for i in 0..=n {
                let f = i as f64 / n as f64;
                let p = (
                    s.a_m.0 + f * (s.b_m.0 - s.a_m.0),
                    s.a_m.1 + f * (s.b_m.1 - s.a_m.1),
                );
                let c = g.cell_of(p.0, p.1);
                if g.units(c) == 0 {
                    g.add_units(c, 3000);
                }
            }
        }
        g
    }

    #[test]
    fn a_perfect_map_scores_one_and_a_laser_map_misses_glass_and_low() {
        let w = room();
        let truth = Truth::new(&w, &trajectory(), ScoreParams::default());
        assert!(truth.samples_in_view() > 300);
        let all = truth.score(&draw(&w, |_| true));
        assert_eq!(all.precision, 1.0, "{all:?}");
        assert_eq!(all.recall, 1.0, "{all:?}");
        assert_eq!(all.recall_glass, Some(1.0));
        assert_eq!(all.recall_low, Some(1.0));
        let laser = truth.score(&draw(&w, Material::laser_visible));
        assert_eq!(laser.precision, 1.0);
        assert_eq!(laser.recall_glass, Some(0.0), "{laser:?}");
        // The low box's far sides are hidden; the wall behind the glass is
        // in the laser's view through it.
        assert!(laser.recall_low.is_some_and(|r| r < 0.2), "{laser:?}");
        assert_eq!(laser.recall_wall, Some(1.0), "{laser:?}");
        assert!(laser.recall < 0.95, "{laser:?}");
    }

    #[test]
    fn glass_in_a_doorway_is_not_found_by_its_jambs() {
        // A 0.9 m glass door across a doorway between 0.15 m jambs.
        let w = world_from_origin(
            r#"
            [[polyline]]
            points = [[-1, -2], [2.0, -2], [2.0, -0.45], [2.15, -0.45], [2.15, -2],
                      [4, -2], [4, 2], [2.15, 2], [2.15, 0.45], [2.0, 0.45], [2.0, 2],
                      [-1, 2]]
            closed = true
            [[wall]]
            from = [2.075, -0.45]
            to = [2.075, 0.45]
            material = "glass"
            "#,
            "<doorway>",
        );
        // Close enough that the glass, not the jambs' faces, is the front
        // sonars' nearest echo; turning, so every part of it is.
        let t: Vec<(Stamp, Pose2)> = (-6..=6)
            .map(|k| {
                let a = f64::from(k).to_radians() * 5.0;
                (
                    Stamp::from_secs_f64(f64::from(k + 6)),
                    Pose2::new(1.2, 0.0, a),
                )
            })
            .collect();
        let truth = Truth::new(&w, &t, ScoreParams::default());
        let walls = truth.score(&draw(&w, Material::laser_visible));
        assert_eq!(walls.recall_glass, Some(0.0), "{walls:?}");
        let all = truth.score(&draw(&w, |_| true));
        assert_eq!(all.recall_glass, Some(1.0), "{all:?}");
    }

    #[test]
    fn a_stray_arc_lowers_precision_by_its_share() {
        let w = room();
        let truth = Truth::new(&w, &trajectory(), ScoreParams::default());
        let mut g = draw(&w, |_| true);
        let before = truth.score(&g);
        // 20 cells in free space, 0.5 m from every surface.
        for i in 0..20 {
            g.add_units(g.cell_of(-1.0 + 0.05 * f64::from(i), 0.5), 3000);
        }
        let after = truth.score(&g);
        assert_eq!(after.stray_cells, 20);
        assert_eq!(after.occupied_cells, before.occupied_cells + 20);
        let want = before.occupied_cells as f64 / after.occupied_cells as f64;
        assert!((after.precision - want).abs() < 1e-12, "{after:?}");
        assert_eq!(after.recall, before.recall);
    }

    #[test]
    fn surfaces_out_of_every_sensor_s_view_are_not_counted() {
        let w = room();
        // Facing +x only: the west wall (x = −3) is behind the laser and
        // the glass is in view; the far sides of the low box are not.
        let t = vec![(Stamp::ZERO, Pose2::new(0.0, 0.0, 0.0))];
        let truth = Truth::new(&w, &t, ScoreParams::default());
        let empty = OccupancyGrid::new(&GridParams::default());
        let s = truth.score(&empty);
        assert_eq!(s.recall, 0.0);
        assert_eq!(s.precision, 1.0);
        assert!(truth.in_view.iter().all(|p| p.p.0 > -2.9), "west wall out");
        assert!(truth.in_view.iter().any(|p| p.material == Material::Glass));
        // A map with only the west wall drawn gains nothing in recall.
        let mut g = OccupancyGrid::new(&GridParams::default());
        for i in 0..80 {
            g.add_units(g.cell_of(-3.0, -2.0 + 0.05 * f64::from(i)), 3000);
        }
        assert_eq!(truth.score(&g).recall, 0.0);
    }
}
