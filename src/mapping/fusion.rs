//! The two maps and the selective method: m_l from the laser alone, m_f fused
//! with the sonar by `docs/model.md` Eq. 8.
//!
//! Owns the decision, per sonar reading, of whether the sonar's model or the
//! laser's holds for the cells of its cone, and the bookkeeping that makes the
//! choice stick across calls. It must never feed sonar into m_l (scan matching
//! reads m_l and sonar would blur it), never let a sonar reading that is
//! longer than what the laser saw change m_f, and never do I/O.
//!
//! Eq. 8, read per cell: for the cells of an accepted sonar reading (one that
//! is shorter than every laser beam inside its cone, by a margin of the
//! sonar's own range error), m_f takes the sonar's update *instead of* the
//! laser's. Since scans and sweeps arrive in separate calls, an accepted
//! reading's cone is remembered in world coordinates until the next sweep
//! (or `sonar_hold_ms`), and laser beams leave m_f alone inside it. Otherwise
//! the laser would clear a glass door in m_f at every scan while the sonar
//! marked it at every sweep.
//!
//! Specular reflections make sonar readings long, never short, so a long
//! reading is simply not used. As a second guard, `protect_laser_walls` stops
//! an accepted reading's free part from lowering a cell that m_l holds
//! occupied (walls the laser saw earlier and cannot see from here).

use std::collections::VecDeque;

use serde::Deserialize;

use super::arcs::{ArcParams, ArcStore, Heard};
use super::beam::{integrate_beam, Beam, ClaimRange, Protect};
use super::grid::{
    logit, nats_to_units, CellIndex, GridParams, GridReader, GridWriter, Occupancy, OccupancyGrid,
};
use super::raywalk::{walk_ray, ConeTest};
use super::sensor_model::{deserialize_laser, deserialize_sonar, ReadingModel, SensorModelParams};
use super::update::{
    laser_beam, no_return_model, reading_model, sonar_cone, sonar_reading, ReadingUse, UnitsMemo,
};
use crate::hal::sample::{
    wrap_angle, BeamStatus, LaserScan, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};

/// How sonar reaches m_f.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionRule {
    /// Eq. 8: a front sonar only where it is shorter than the laser.
    Selective,
    /// Every sonar reading into m_f, no comparison (the paper's Fig. 8: for
    /// comparison only, it distorts the map).
    All,
}

/// What sonars outside the laser's field of view do to m_f.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutsideViewSonar {
    /// Nothing (the paper uses front sonars only).
    Ignore,
    /// Only the occupied part of their model: they can add obstacles, never
    /// clear anything.
    ObstaclesOnly,
}

/// Settings of the selective method.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionParams {
    pub rule: FusionRule,
    pub outside_view: OutsideViewSonar,
    /// A sonar reading z counts as shorter than the laser's minimum when
    /// z < min − shorter_by_sigmas · σ_r(z) (σ_r of the sonar), so a sonar and
    /// a laser that both see the same wall do not flip-flop on noise.
    pub shorter_by_sigmas: f64,
    /// How long an accepted sonar cone keeps the laser out of m_f when no new
    /// sweep replaces it, milliseconds (by the scans' stamps).
    pub sonar_hold_ms: u64,
    /// Accepted sonar readings never lower cells m_l holds occupied.
    pub protect_laser_walls: bool,
    /// Laser free space never lowers cells of m_f that only the sonar holds
    /// occupied (occupied in m_f, not in m_l): the laser cannot see glass
    /// or a table below its plane, so passing "through" one is no evidence.
    /// The price: an obstacle only sonar saw (a person walking by close to
    /// the robot, shorter than the laser in that cone) stays in m_f until
    /// the sonar itself clears it. m_l, used for matching, is unaffected.
    pub protect_sonar_obstacles: bool,
    /// Sonar evidence for an obstacle enters m_f at a cell only once
    /// readings from this many distinct viewpoints put the cell in their
    /// occupied band (the arcs' intersection; 1: every reading at once, as
    /// Eq. 2 alone). At most [`MAX_SONAR_VIEWS`].
    pub sonar_views: u8,
    /// Two viewpoints (transducer positions) closer than this count as one,
    /// metres.
    pub sonar_view_spacing_m: f64,
    /// A front sonar whose reading agrees with the laser (Eq. 8 lets the
    /// laser stand) still says that nothing nearer echoed in its cone: its
    /// free part, times this weight, lowers cells of m_f that hold sonar
    /// evidence (above zero) and that m_l does not hold occupied. It never
    /// makes a cell free that the sonar did not mark before, and never
    /// touches m_l. 0 turns it off.
    pub sonar_carve_weight: f64,
    /// The occupied part of a sonar reading's update in m_f is scaled by
    /// this, its free part is not: a reading says that the nearest echo is
    /// somewhere on its arc (one cell of it, not all), but that every cell
    /// before the arc is free. So an arc cell turns occupied only when
    /// several readings agree, and one reading that sees through it clears
    /// what several put there. 1: Eq. 2 as it is.
    pub sonar_occupied_weight: f64,
    /// Eq. 8's Θ leaves out laser end points on a surface the sonar's ray
    /// meets more than this far from the surface's normal, degrees: sound
    /// that meets a smooth surface that obliquely glances off it and never
    /// comes back, so such a point cannot be what the sonar heard (the side
    /// walls of a corridor inside the cone of a sonar looking down it, in
    /// front of a glass door the sonar did hear). The surface's direction
    /// at a point is the line through its neighbouring beams' end points
    /// (within [`GLANCING_NEIGHBOUR_M`]); a point without such neighbours
    /// always counts. 90: every point counts (the paper's Eq. 8).
    pub sonar_glancing_deg: f64,
    /// Eq. 8's "instead of" for what the laser wrote before: where an
    /// accepted (shorter) reading puts obstacle evidence, m_f first drops
    /// the free evidence the laser gave the cell (m_l's value there, when
    /// below zero), so that the cell starts from what the sonar alone said
    /// (at most unknown). The laser passes through glass and over tables a
    /// hundred times before a sonar comes near enough to hear them, and
    /// without this one or two readings from a robot that only looks from
    /// afar cannot outweigh that. Off: the sonar's evidence is added to the
    /// laser's.
    pub sonar_replaces_laser_free: bool,
    /// [`FusionParams::sonar_replaces_laser_free`] acts only on readings
    /// this many σ_r(z) shorter than Θ's nearest laser point (Eq. 8 itself
    /// accepts at `shorter_by_sigmas`): a reading short by its own noise
    /// adds to the laser's evidence, one that clearly contradicts the laser
    /// replaces it.
    pub sonar_replace_by_sigmas: f64,
    /// [`FusionParams::sonar_replaces_laser_free`] acts only on readings
    /// taken within this many milliseconds of the laser scan they are
    /// judged against: something that moved between the two (a person
    /// walking towards the robot at 1.2 m/s while it drives at 0.4 m/s is
    /// 0.3 m nearer to its sonar after one 0.19 s scan, more than the
    /// margin at 3 m) is no contradiction, and its echo adds to the laser's
    /// evidence instead of replacing it. Glass and tables stand still, and
    /// are heard again and again. In `people` seed 1, before the stored
    /// arcs, without it a person left an obstacle that closed the robot's
    /// way home; 40 ms lost the glass door in two of six runs. The stored
    /// arcs take a person's arc back with the first reading that hears
    /// past, so the default, 200 ms, is about one scan period (0.19 s at
    /// 38400 Bd): only readings judged against a scan older than the one
    /// before them (a scan lost) are kept from replacing. 100 ms left half
    /// the readings of a table's sides adding to the laser's free evidence
    /// (`docs/mapping.md`, "Sonar in m_f").
    pub sonar_replace_within_ms: f64,
    /// An accepted reading's obstacle evidence stays off cells that lie,
    /// seen from the sonar, more than [`BEHIND_LASER_MARGIN_M`] behind the
    /// farthest laser end point in their direction (within a degree): the
    /// sonar cannot hear through a wall the laser sees. Its arc at a glass
    /// door heard down a corridor otherwise reaches through the side walls.
    pub sonar_not_behind_laser: bool,
    /// Sonar arcs resolved against each other by the sonar's forward model
    /// (`super::arcs`): a cell of an accepted reading's arc takes obstacle
    /// evidence only while no other stored reading contradicts it (the cell
    /// inside that reading's cone, [`FusionParams::sonar_arc_sigmas`]
    /// nearer than its range, looked at from within
    /// [`FusionParams::sonar_arc_within_deg`] of the arc's own line of
    /// sight), and a later reading that contradicts a live arc cell takes
    /// the sonar's evidence back off it. Off: every arc cell keeps what
    /// Eq. 2 gave it.
    pub sonar_arcs: bool,
    /// How much nearer than a reading's range, in σ_r(z), a cell must lie
    /// inside its cone to contradict an arc there.
    pub sonar_arc_sigmas: f64,
    /// The largest angle at a cell between an arc's line of sight and a
    /// contradicting reading's, degrees: a surface one sonar heard is
    /// taken to face another only when the two look at it from nearly the
    /// same direction (smooth surfaces glance sound off).
    pub sonar_arc_within_deg: f64,
    /// Readings with no echo contradict too (nothing echoed within the
    /// window).
    pub sonar_arc_no_echo: bool,
    /// Only the inner part of a cone, this far off its axis, contradicts,
    /// degrees (at most the sonar's cone half-angle): near its rim a
    /// sonar's sensitivity is low, and a surface there heard at grazing
    /// incidence by one reading glances off for the next.
    pub sonar_arc_cone_deg: f64,
    /// Readings kept for [`FusionParams::sonar_arcs`] (a ring, the oldest
    /// dropped first); arcs kept: a quarter of it, at most [`MAX_ARCS`].
    /// A robot that comes back to a place after minutes hears it again from
    /// afar: the readings of its first visit must still be there to tell
    /// which parts of the new arcs nothing echoed from.
    pub sonar_arc_readings: u32,
}

/// The most arcs [`FusionParams::sonar_arcs`] keeps: every reading tests
/// them all (by a disc each), so their number is each sweep's cost.
pub const MAX_ARCS: usize = 256;

/// See [`FusionParams::sonar_not_behind_laser`], metres.
pub const BEHIND_LASER_MARGIN_M: f64 = 0.15;

/// The store's settings from the fusion's.
fn arc_params(config: &MapperConfig) -> ArcParams {
    let f = &config.fusion;
    let readings = f.sonar_arc_readings.max(1) as usize;
    ArcParams {
        contradict_sigmas: f.sonar_arc_sigmas.max(0.0),
        cos_within: f.sonar_arc_within_deg.clamp(0.0, 90.0).to_radians().cos(),
        no_echo: f.sonar_arc_no_echo,
        half_rad: f.sonar_arc_cone_deg.clamp(0.0, 90.0).to_radians(),
        max_heard: readings,
        max_arcs: (readings / 4).clamp(1, MAX_ARCS),
    }
}

/// The store for [`FusionParams::sonar_arcs`], when on.
fn arc_store(config: &MapperConfig) -> Option<ArcStore> {
    config
        .fusion
        .sonar_arcs
        .then(|| ArcStore::new(arc_params(config), config.grid.cell_size_m))
}

/// Two end points of neighbouring beams farther apart than this do not
/// belong to one surface (for [`FusionParams::sonar_glancing_deg`]), metres.
pub const GLANCING_NEIGHBOUR_M: f64 = 0.3;

/// The most viewpoints [`FusionParams::sonar_views`] may ask for.
pub const MAX_SONAR_VIEWS: u8 = 4;

impl Default for FusionParams {
    fn default() -> Self {
        FusionParams {
            rule: FusionRule::Selective,
            outside_view: OutsideViewSonar::Ignore,
            shorter_by_sigmas: 2.0,
            sonar_hold_ms: 1000,
            protect_laser_walls: true,
            protect_sonar_obstacles: true,
            sonar_views: 1,
            sonar_view_spacing_m: 0.3,
            sonar_carve_weight: 1.0,
            sonar_occupied_weight: 1.0,
            sonar_glancing_deg: 70.0,
            sonar_replaces_laser_free: true,
            sonar_replace_by_sigmas: 5.0,
            sonar_replace_within_ms: 200.0,
            sonar_not_behind_laser: true,
            sonar_arcs: true,
            sonar_arc_sigmas: 3.0,
            sonar_arc_within_deg: 30.0,
            sonar_arc_no_echo: true,
            sonar_arc_cone_deg: 12.0,
            sonar_arc_readings: 16384,
        }
    }
}

/// Everything the mapping core is configured with.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapperConfig {
    pub grid: GridParams,
    /// A partial `[laser]` table keeps the laser's defaults for other keys.
    #[serde(deserialize_with = "deserialize_laser")]
    pub laser: SensorModelParams,
    /// A partial `[sonar]` table keeps the sonar's defaults for other keys.
    #[serde(deserialize_with = "deserialize_sonar")]
    pub sonar: SensorModelParams,
    pub fusion: FusionParams,
    pub moving: MovingParams,
}

impl Default for MapperConfig {
    fn default() -> Self {
        MapperConfig {
            grid: GridParams::default(),
            laser: SensorModelParams::laser(),
            sonar: SensorModelParams::sonar(),
            fusion: FusionParams::default(),
            moving: MovingParams::default(),
        }
    }
}

/// `[mapping.moving]`: what keeps people out of the fused map m_f. A
/// laser hit that lands where m_f holds the cell and its neighbours well
/// free (below −`free_nats`) is held back from m_f: the map had seen
/// through that place, so something new stands there, often someone
/// walking. A later scan, at least `confirm_after_s` on, decides: if one of
/// its beams towards the point ends within `confirm_within_m` of it, the
/// obstacle stayed and the held beam goes into m_f whole; otherwise (seen
/// through, moved on, out of view) only its free part does. A person
/// walking away from the laser, whose points the recent scans never saw
/// through (the matcher's news test), leaves no trail in m_f this way; a
/// door that shut enters m_f `confirm_after_s` late. m_l takes every such
/// hit at once: the matcher asks m_l what it has seen free, and must hear
/// of a new obstacle from the next scan on.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MovingParams {
    /// Nats; 0 turns holding off (every hit enters at once, as Eq. 6).
    pub free_nats: f64,
    /// Every cell within this many metres of the hit must be that free: a
    /// wall seen again from a pose that has drifted lands a little in front
    /// of where m_f has it, next to its occupied cells, and is not held
    /// (holding it would only draw it later, or not at all).
    pub clear_m: f64,
    pub confirm_after_s: f64,
    pub confirm_within_m: f64,
}

impl Default for MovingParams {
    fn default() -> Self {
        MovingParams {
            free_nats: 2.0,
            clear_m: 0.3,
            confirm_after_s: 1.0,
            confirm_within_m: 0.1,
        }
    }
}

/// Most scans with held beams waiting ([`MovingParams`]); past it the
/// oldest is decided at once (only its free part), so a stalled clock
/// cannot grow the queue.
const MAX_HELD_SCANS: usize = 256;

/// How one beam of a scan enters the maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BeamUse {
    Whole,
    /// Its free part only, into both maps: it ended on something that was
    /// not there a moment ago.
    FreeOnly,
    /// Whole into m_l, not into m_f yet: held back ([`MovingParams`]).
    LaserOnly,
}

/// A scan with beams held back ([`MovingParams`]): what drawing them
/// later needs.
#[derive(Clone, Debug)]
struct Held {
    scan: LaserScan,
    pose: Pose2,
    /// The held beams' indices and end points (map frame).
    beams: Vec<(usize, (f64, f64))>,
}

/// What Eq. 8 made of one sonar reading.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SonarDecision {
    /// Shorter than every laser beam in its cone: the sonar's model holds
    /// for the cone's cells in m_f.
    Shorter { laser_min_m: f64 },
    /// The laser saw something as near or nearer in the cone: the laser's
    /// update stands (this is where specular readings end up).
    LaserStands { laser_min_m: f64 },
    /// Not comparable: the cone is outside the laser's field of view, no
    /// scan was given, or no valid beam falls inside the cone.
    OutsideView,
    /// Unusable (maximum range with the `Drop` policy, or a bad range).
    Dropped,
}

/// Which of the two maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MapLayer {
    /// m_l, laser only.
    Laser,
    /// m_f, fused.
    Fused,
}

/// Running counts, for logs and health.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MapperStats {
    pub scans: u64,
    pub beams_hit: u64,
    pub beams_free_only: u64,
    /// Hits on news (someone walking) that added only their free part
    /// (counted among `beams_hit` too).
    pub beams_news: u64,
    /// Hits held back as possibly moving ([`MovingParams`]), and of those
    /// the ones a later scan confirmed (drawn whole) and the ones it did
    /// not (drawn free only).
    pub beams_held: u64,
    pub held_confirmed: u64,
    pub held_dropped: u64,
    pub beams_skipped: u64,
    pub sweeps: u64,
    pub sonar_shorter: u64,
    pub sonar_laser_stands: u64,
    pub sonar_outside_view: u64,
    pub sonar_dropped: u64,
    /// Scans and sweeps taken from so far out that nothing of them could
    /// land inside the map's extent: left out.
    pub out_of_extent: u64,
    /// Laser-occupied cells lowered by a beam with no return
    /// ([`SensorModelParams::no_return_retract_m`]).
    pub cells_retracted: u64,
    /// Arc cells of m_f whose sonar evidence a later reading contradicted
    /// ([`FusionParams::sonar_arcs`]).
    pub arc_cells_contradicted: u64,
}

/// An accepted sonar cone, in world coordinates, that keeps the laser's
/// updates out of m_f until it expires.
#[derive(Clone, Copy, Debug)]
struct SonarClaim {
    cone: ConeTest,
}

/// The distinct viewpoints whose sonar readings put one cell in their
/// occupied band, up to [`MAX_SONAR_VIEWS`] of them.
#[derive(Clone, Copy, Debug, Default)]
struct Support {
    views: u8,
    at: [(f32, f32); MAX_SONAR_VIEWS as usize],
}

impl Support {
    /// Counts viewpoint `p` unless one already counted lies within
    /// `spacing_m`; returns the number of distinct viewpoints.
    fn add(&mut self, p: (f64, f64), spacing_m: f64) -> u8 {
        let n = usize::from(self.views);
        if n >= self.at.len() {
            return self.views;
        }
        let (x, y) = (p.0 as f32, p.1 as f32);
        let s2 = (spacing_m * spacing_m) as f32;
        let near = self.at[..n].iter().any(|&(ax, ay)| {
            let (dx, dy) = (ax - x, ay - y);
            dx * dx + dy * dy < s2
        });
        if !near {
            self.at[n] = (x, y);
            self.views += 1;
        }
        self.views
    }
}

/// Per cell, the viewpoints that saw an obstacle there by sonar (only cells
/// some accepted reading put in its occupied band have an entry).
type SupportMap = std::collections::HashMap<CellIndex, Support>;

/// Builds m_l and m_f from laser scans and sonar sweeps at given poses.
#[derive(Clone, Debug)]
pub struct Mapper {
    config: MapperConfig,
    laser_map: OccupancyGrid,
    fused_map: OccupancyGrid,
    /// Sonar support per cell, for [`FusionParams::sonar_views`].
    support: SupportMap,
    /// Stored readings and arcs, for [`FusionParams::sonar_arcs`].
    arcs: Option<ArcStore>,
    claims: Vec<SonarClaim>,
    claims_stamp: Stamp,
    /// Scratch: the latest scan's beam end points in the robot frame.
    endpoints: Vec<(f64, f64)>,
    /// Cache: `sin_cos` of each beam angle of the scans' geometry (angle of
    /// beam 0, increment and count, as bits), which rarely changes.
    beam_dirs: Vec<(f64, f64)>,
    beam_dirs_key: (u64, u64, usize),
    stats: MapperStats,
    /// Scans with beams held back, oldest first ([`MovingParams`]).
    held: VecDeque<Held>,
}

impl Mapper {
    pub fn new(config: MapperConfig) -> Mapper {
        Mapper {
            laser_map: OccupancyGrid::new(&config.grid),
            fused_map: OccupancyGrid::new(&config.grid),
            arcs: arc_store(&config),
            config,
            support: SupportMap::new(),
            claims: Vec::new(),
            claims_stamp: Stamp::ZERO,
            endpoints: Vec::new(),
            beam_dirs: Vec::new(),
            beam_dirs_key: (0, 0, 0),
            stats: MapperStats::default(),
            held: VecDeque::new(),
        }
    }

    pub fn config(&self) -> &MapperConfig {
        &self.config
    }

    /// Becomes `redrawn` (both maps and what goes with them, drawn again
    /// at corrected poses), keeping this run's counts; the next changes
    /// taken hold the whole of both maps, tiles only the old maps had as
    /// unknown.
    pub fn adopt(&mut self, mut redrawn: Mapper) {
        redrawn.laser_map.supersede(&self.laser_map);
        redrawn.fused_map.supersede(&self.fused_map);
        redrawn.stats = std::mem::take(&mut self.stats);
        *self = redrawn;
    }

    /// Runs `draw` (readings these maps drew already, drawn again into
    /// maps that lacked them) without counting them a second time: the
    /// counts are those from before.
    pub fn redraw_uncounted(&mut self, draw: impl FnOnce(&mut Mapper)) {
        let stats = self.stats;
        draw(self);
        self.stats = stats;
    }

    /// m_l: laser only (what scan matching uses).
    pub fn laser_map(&self) -> &OccupancyGrid {
        &self.laser_map
    }

    /// m_f: fused (what navigation and the obstacle display use).
    pub fn fused_map(&self) -> &OccupancyGrid {
        &self.fused_map
    }

    /// Either map.
    pub fn map(&self, layer: MapLayer) -> &OccupancyGrid {
        match layer {
            MapLayer::Laser => &self.laser_map,
            MapLayer::Fused => &self.fused_map,
        }
    }

    pub fn stats(&self) -> &MapperStats {
        &self.stats
    }

    /// Both maps, (m_l, m_f), for loading a checkpoint into them (resuming
    /// a run); mapping itself goes through `integrate_*`.
    pub fn maps_mut(&mut self) -> (&mut OccupancyGrid, &mut OccupancyGrid) {
        (&mut self.laser_map, &mut self.fused_map)
    }

    /// True when m_f holds the cell occupied and m_l does not: only sonar can
    /// have made it so (the two maps get identical laser updates elsewhere).
    pub fn sonar_only_occupied(&self, c: CellIndex) -> bool {
        self.fused_map.occupancy(c) == Occupancy::Occupied
            && self.laser_map.occupancy(c) != Occupancy::Occupied
    }

    /// Counts a scan and lets the claims expire that are older than
    /// `sonar_hold_ms` by its stamp.
    fn begin_scan(&mut self, scan: &LaserScan) {
        self.stats.scans += 1;
        let hold_s = self.config.fusion.sonar_hold_ms as f64 * 1e-3;
        if !self.claims.is_empty() && scan.stamp.secs_since(self.claims_stamp).abs() > hold_s {
            self.claims.clear();
        }
    }

    /// Counts a sweep: a new sweep replaces the claims of the last one.
    fn begin_sweep(&mut self, sweep: &SonarSweep) {
        self.stats.sweeps += 1;
        self.claims.clear();
        self.claims_stamp = sweep.stamp;
    }

    /// Adds one laser scan taken at `robot_pose` to m_l and m_f.
    ///
    /// Beams flagged dazzled or in error are skipped; returns at or past the
    /// usable maximum follow the laser's `max_range` policy, beams with no
    /// return its `no_return_free_m` (by default they change nothing).
    pub fn integrate_laser(&mut self, scan: &LaserScan, robot_pose: &Pose2) {
        self.integrate_laser_news(scan, robot_pose, &[]);
    }

    /// [`Mapper::integrate_laser`], where the beams `news` flags (by index;
    /// missing ones count as false) ended on something that was not there a
    /// moment ago: they add their free part to both maps and no obstacle.
    /// Hits in space m_f has seen free are held back from m_f
    /// ([`MovingParams`]).
    pub fn integrate_laser_news(&mut self, scan: &LaserScan, robot_pose: &Pose2, news: &[bool]) {
        self.begin_scan(scan);
        let mut uses: Vec<BeamUse> = (0..scan.ranges_m.len())
            .map(|i| {
                if news.get(i).copied().unwrap_or(false) {
                    BeamUse::FreeOnly
                } else {
                    BeamUse::Whole
                }
            })
            .collect();
        let held = self.hold(scan, robot_pose, &mut uses);
        self.integrate_beams(scan, robot_pose, &uses);
        self.decide_held(scan, robot_pose);
        if let Some(h) = held {
            self.held.push_back(h);
        }
    }

    /// Marks `Skip` the beams of `scan` to hold back ([`MovingParams`]),
    /// and returns them.
    fn hold(&mut self, scan: &LaserScan, robot_pose: &Pose2, uses: &mut [BeamUse]) -> Option<Held> {
        let moving = &self.config.moving;
        if moving.free_nats <= 0.0 {
            return None;
        }
        let params = &self.config.laser;
        let device_max = f64::from(scan.max_range_m);
        let sensor = robot_pose.compose(&scan.mount);
        let cell = self.laser_map.cell_size_m();
        let mut beams = Vec::new();
        for (i, (&range, &status)) in scan.ranges_m.iter().zip(&scan.status).enumerate() {
            let r = f64::from(range);
            if uses.get(i) != Some(&BeamUse::Whole)
                || status != BeamStatus::Valid
                || !(r.is_finite() && r > 0.0)
                || params.is_max_range(r, device_max)
            {
                continue;
            }
            let (s, c) = scan.beam_angle_rad(i).sin_cos();
            let p = sensor.transform_point(r * c, r * s);
            // Asked of m_f, which held hits have not reached: a person
            // standing a moment stays held in every scan until decided. The
            // cell, its neighbours, then the square out to `clear_m` (most
            // hits, on walls, fail at the first).
            let free = |r: f64| {
                self.fused_map
                    .seen_free_around(p.0, p.1, r, -moving.free_nats)
            };
            if free(0.0) && free(cell) && free(moving.clear_m.max(cell)) {
                uses[i] = BeamUse::LaserOnly;
                beams.push((i, p));
            }
        }
        if beams.is_empty() {
            return None;
        }
        self.stats.beams_held += beams.len() as u64;
        Some(Held {
            scan: scan.clone(),
            pose: *robot_pose,
            beams,
        })
    }

    /// Decides the held scans at least `confirm_after_s` older than
    /// `scan` (all of them if the clock went back, the oldest past
    /// [`MAX_HELD_SCANS`]) and draws their held beams.
    fn decide_held(&mut self, scan: &LaserScan, robot_pose: &Pose2) {
        let moving = self.config.moving.clone();
        let laser = robot_pose.compose(&scan.mount).inverse();
        while let Some(front) = self.held.front() {
            let age = scan.stamp.secs_since(front.scan.stamp);
            let judge = age >= moving.confirm_after_s;
            if !(judge || age < 0.0 || self.held.len() > MAX_HELD_SCANS) {
                break;
            }
            let Some(h) = self.held.pop_front() else {
                break;
            };
            let decided: Vec<(usize, bool)> = h
                .beams
                .iter()
                .map(|&(i, p)| {
                    let stayed = judge && still_there(scan, &laser, p, moving.confirm_within_m);
                    if stayed {
                        self.stats.held_confirmed += 1;
                    } else {
                        self.stats.held_dropped += 1;
                    }
                    (i, stayed)
                })
                .collect();
            self.draw_fused_only(&h.scan, &h.pose, &decided);
        }
    }

    /// Draws beams of `scan` (taken at `robot_pose`) into m_f alone, cell by
    /// cell as the reference walk gives them: `(index, true)` whole,
    /// `(index, false)` its free part only. As for any beam, m_f keeps what
    /// only the sonar holds occupied and the cells of accepted sonar cones.
    fn draw_fused_only(&mut self, scan: &LaserScan, robot_pose: &Pose2, beams: &[(usize, bool)]) {
        let sensor = robot_pose.compose(&scan.mount);
        let origin = (sensor.x_m, sensor.y_m);
        let device_max = f64::from(scan.max_range_m);
        let Mapper {
            config,
            laser_map,
            fused_map,
            claims,
            ..
        } = self;
        let params = &config.laser;
        let cell = fused_map.cell_size_m();
        let protect = config.fusion.protect_sonar_obstacles.then(|| Protect {
            fused_occ: fused_map.occupied_above_units(),
        });
        for &(i, whole) in beams {
            let (Some(&range), Some(&status)) = (scan.ranges_m.get(i), scan.status.get(i)) else {
                continue;
            };
            if status != BeamStatus::Valid {
                continue;
            }
            let (_, Some(model)) = reading_model(params, cell, f64::from(range), device_max) else {
                continue;
            };
            let model = if whole || model.is_free_only() {
                model
            } else if model.free_end_m() > 0.0 {
                ReadingModel::free_only(params, model.free_end_m(), cell)
            } else {
                continue;
            };
            let heading = sensor.theta_rad + scan.beam_angle_rad(i);
            laser_beam(params, cell, origin, heading, &model, |c, u| {
                let kept = u < 0
                    && Protect::keeps(
                        protect,
                        i32::from(fused_map.units(c)),
                        i32::from(laser_map.units(c)),
                    );
                let centre = fused_map.cell_center(c);
                if !kept && !claims.iter().any(|k| k.cone.contains(centre.0, centre.1)) {
                    fused_map.add_units(c, u);
                }
            });
        }
    }

    /// Draws the beams of `scan` taken at `robot_pose` as `uses` says.
    fn integrate_beams(&mut self, scan: &LaserScan, robot_pose: &Pose2, uses: &[BeamUse]) {
        let sensor = robot_pose.compose(&scan.mount);
        let origin = (sensor.x_m, sensor.y_m);
        let cell = self.laser_map.cell_size_m();
        let device_max = f64::from(scan.max_range_m);
        // A scan from so far out that none of it can land inside the map's
        // extent changes nothing (and must not walk cell indices there).
        if !self
            .laser_map
            .within_reach(sensor.x_m, sensor.y_m, device_max.max(0.0))
        {
            self.stats.out_of_extent += 1;
            return;
        }
        let Mapper {
            config,
            laser_map,
            fused_map,
            claims,
            stats,
            ..
        } = self;
        let params = &config.laser;
        let n0 = params.n_theta(0.0);
        let margin = cell * std::f64::consts::FRAC_1_SQRT_2;
        let mut memo = UnitsMemo::default();
        let protect = config.fusion.protect_sonar_obstacles.then(|| Protect {
            fused_occ: fused_map.occupied_above_units(),
        });
        let retract = Retract::new(params, cell, device_max);
        for (i, (&range, &status)) in scan.ranges_m.iter().zip(scan.status.iter()).enumerate() {
            if status == BeamStatus::NoReturn {
                if let Some(r) = &retract {
                    let heading = sensor.theta_rad + scan.beam_angle_rad(i);
                    stats.cells_retracted += r.beam(laser_map, fused_map, origin, heading);
                }
            }
            let usage = uses.get(i).copied().unwrap_or(BeamUse::Whole);
            let Some(mut model) = beam_model(params, cell, device_max, range, status, stats) else {
                continue;
            };
            if usage == BeamUse::FreeOnly && !model.is_free_only() {
                stats.beams_news += 1;
                let free_m = model.free_end_m();
                if free_m <= 0.0 {
                    continue;
                }
                model = ReadingModel::free_only(params, free_m, cell);
            }
            let heading = sensor.theta_rad + scan.beam_angle_rad(i);
            let (s, c) = heading.sin_cos();
            let free_units = memo.units(&model, 0.0, n0);
            let beam = Beam {
                cell_size_m: cell,
                origin,
                dir: (c, s),
                model: &model,
                n0,
                free_units,
            };
            // Cells an accepted sonar reading claims keep the laser out of
            // m_f. Only the stretch of a beam near a claim pays for the exact
            // test: cells whose centres project onto the beam within
            // [a − margin, b + margin] (the projection never decreases along
            // the walk, so this is one contiguous stretch of the beam). A
            // held beam claims it all: m_f skips every cell.
            let stretch = if usage == BeamUse::LaserOnly {
                Some((f64::NEG_INFINITY, f64::INFINITY))
            } else {
                claimed_stretch(claims, origin, (c, s), model.reach_m(), margin)
            };
            let all = usage == BeamUse::LaserOnly;
            match stretch {
                None => integrate_beam(
                    &beam,
                    &mut memo,
                    laser_map,
                    fused_map,
                    None,
                    protect,
                    |_, _| false,
                ),
                Some((a, b)) => {
                    // The reference's test, per cell: the centre projects
                    // into [lo, hi] and lies in a claimed cone.
                    let (lo, hi) = (a - margin, b + margin);
                    let claimed = |cc: CellIndex, test_range: bool| {
                        let (x, y) = (
                            (f64::from(cc.ix) + 0.5) * cell,
                            (f64::from(cc.iy) + 0.5) * cell,
                        );
                        let near = !test_range || {
                            let t = (x - origin.0) * c + (y - origin.1) * s;
                            // `partition_point`'s two tests in the reference.
                            !t.lt(&lo) && t <= hi
                        };
                        all || near && claims.iter().any(|k| k.cone.contains(x, y))
                    };
                    // A centre projects within half a diagonal (`margin`) of
                    // its cell's chord, so a chord wholly outside
                    // [lo − margin, hi + margin] cannot hold a claimed cell,
                    // and one wholly inside [lo + margin, hi − margin] has its
                    // centre in [lo, hi] (a micrometre spare for the walk's
                    // rounding).
                    let eps = 1e-6;
                    let check = ClaimRange {
                        from: lo - margin - eps,
                        to: hi + margin + eps,
                        sure_from: lo + margin + eps,
                        sure_to: hi - margin - eps,
                    };
                    integrate_beam(
                        &beam,
                        &mut memo,
                        laser_map,
                        fused_map,
                        Some(check),
                        protect,
                        claimed,
                    );
                }
            }
        }
    }

    /// Adds one sonar sweep taken at `robot_pose` to m_f by Eq. 8, comparing
    /// each front sonar with `latest_scan` (assumed taken at the same pose;
    /// only its geometry in the robot frame is used).
    ///
    /// Returns the decision per reading, in the sweep's order.
    pub fn integrate_sonar(
        &mut self,
        sweep: &SonarSweep,
        robot_pose: &Pose2,
        latest_scan: Option<&LaserScan>,
    ) -> Vec<SonarDecision> {
        self.begin_sweep(sweep);
        let reach = sweep
            .readings
            .iter()
            .map(|r| f64::from(r.range_m).max(0.0) + r.mount.x_m.hypot(r.mount.y_m))
            .fold(0.0, f64::max);
        if !self
            .fused_map
            .within_reach(robot_pose.x_m, robot_pose.y_m, reach)
        {
            self.stats.out_of_extent += 1;
            return Vec::new();
        }
        let mut endpoints = std::mem::take(&mut self.endpoints);
        endpoints.clear();
        if let Some(scan) = latest_scan {
            let key = (
                scan.angle_min_rad.to_bits(),
                scan.angle_increment_rad.to_bits(),
                scan.len(),
            );
            if key != self.beam_dirs_key || self.beam_dirs.len() != scan.len() {
                self.beam_dirs.clear();
                self.beam_dirs
                    .extend((0..scan.len()).map(|i| scan.beam_angle_rad(i).sin_cos()));
                self.beam_dirs_key = key;
            }
            collect_endpoints_with(scan, &self.beam_dirs, &mut endpoints);
        }
        let mut decisions = Vec::with_capacity(sweep.readings.len());
        for reading in &sweep.readings {
            let (d, fresh) = self.judge_counted(reading, latest_scan, &endpoints);
            let update = self.sonar_update(reading, robot_pose, d, &endpoints, fresh);
            self.begin_arc(reading, update.as_ref());
            if let Some(u) = update {
                self.apply_sonar(u);
            }
            self.end_arc(reading, robot_pose);
            decisions.push(d);
        }
        self.endpoints = endpoints;
        decisions
    }

    /// Opens the arc of a reading whose update puts obstacle evidence into
    /// m_f ([`FusionParams::sonar_arcs`]).
    fn begin_arc(&mut self, reading: &SonarReading, update: Option<&SonarUpdate>) {
        if let (Some(arcs), Some(u)) = (&mut self.arcs, update) {
            if u.mode != SonarMode::Carve && !u.model.is_free_only() {
                arcs.begin(&u.cone, &u.model, reading.index);
            }
        }
    }

    /// What `reading` (of a sweep at `robot_pose`) says about the stored
    /// arcs, then the open arc stored ([`FusionParams::sonar_arcs`]).
    fn end_arc(&mut self, reading: &SonarReading, robot_pose: &Pose2) {
        let Some(arcs) = &mut self.arcs else {
            return;
        };
        let sensor = robot_pose.compose(&reading.mount);
        if let Some(h) = Heard::new(arcs.params(), &self.config.sonar, reading, &sensor) {
            self.stats.arc_cells_contradicted +=
                arcs.heard(h, &mut self.fused_map, &self.laser_map);
        }
        arcs.end();
    }

    /// Eq. 8 for one reading of a sweep being integrated, counted in the
    /// stats; with whether the reading is fresh enough to replace the
    /// laser's free evidence ([`fresh_for_replacing`]).
    fn judge_counted(
        &mut self,
        reading: &SonarReading,
        latest_scan: Option<&LaserScan>,
        endpoints: &[(f64, f64)],
    ) -> (SonarDecision, bool) {
        let d = judge(&self.config, reading, latest_scan, endpoints);
        let count = match d {
            SonarDecision::Shorter { .. } => &mut self.stats.sonar_shorter,
            SonarDecision::LaserStands { .. } => &mut self.stats.sonar_laser_stands,
            SonarDecision::OutsideView => &mut self.stats.sonar_outside_view,
            SonarDecision::Dropped => &mut self.stats.sonar_dropped,
        };
        *count += 1;
        (d, fresh_for_replacing(&self.config, reading, latest_scan))
    }

    /// Eq. 8 for one reading against a scan, without changing any map.
    pub fn judge_sonar(
        &self,
        reading: &SonarReading,
        latest_scan: Option<&LaserScan>,
    ) -> SonarDecision {
        let mut endpoints = Vec::new();
        if let Some(scan) = latest_scan {
            collect_endpoints(scan, &mut endpoints);
        }
        judge(&self.config, reading, latest_scan, &endpoints)
    }

    /// What `decision` lets `reading` do to m_f ([`sonar_mode`]), and when
    /// it does anything, all its cone update needs; an accepted reading's
    /// cone becomes a claim. `fresh`: taken near enough in time to the scan
    /// it was judged against ([`fresh_for_replacing`]).
    fn sonar_update(
        &mut self,
        reading: &SonarReading,
        robot_pose: &Pose2,
        decision: SonarDecision,
        endpoints: &[(f64, f64)],
        fresh: bool,
    ) -> Option<SonarUpdate> {
        let fusion = &self.config.fusion;
        let mode = sonar_mode(fusion, decision)?;
        let cell = self.fused_map.cell_size_m();
        let (usage, model) = sonar_model(&self.config.sonar, cell, reading);
        let model = model?;
        if mode == SonarMode::ObstaclesOnly && usage != ReadingUse::Hit {
            return None;
        }
        let sensor = robot_pose.compose(&reading.mount);
        let cone = sonar_cone(
            &self.config.sonar,
            (sensor.x_m, sensor.y_m),
            sensor.theta_rad,
            &model,
        );
        if fusion.rule == FusionRule::Selective && matches!(decision, SonarDecision::Shorter { .. })
        {
            self.claims.push(SonarClaim {
                cone: ConeTest::new(&cone),
            });
        }
        Some(SonarUpdate {
            mode,
            sensor,
            cone,
            model,
            cell,
            carve: fusion.sonar_carve_weight.clamp(0.0, 1.0),
            replace: fresh && replaces_laser(&self.config, reading, decision),
            profile: LaserProfile::for_reading(&self.config, reading, decision, endpoints),
        })
    }

    /// The cone update of one reading into m_f.
    fn apply_sonar(&mut self, update: SonarUpdate) {
        let SonarUpdate {
            mode,
            sensor,
            cone,
            model,
            cell,
            carve,
            replace,
            profile,
        } = update;
        let Mapper {
            laser_map,
            fused_map,
            config,
            support,
            arcs,
            ..
        } = self;
        if mode == SonarMode::Carve {
            carve_cone(
                &config.sonar,
                cell,
                &cone,
                &model,
                carve,
                fused_map,
                laser_map,
            );
            return;
        }
        let gate = Gate::new(&config.fusion, (sensor.x_m, sensor.y_m));
        // The cone comes row by row: one tile lookup per stretch of a row
        // inside one tile.
        let mut mf = GridWriter::new(fused_map);
        let mut ml = GridReader::new(laser_map);
        let occ_w = config.fusion.sonar_occupied_weight.clamp(0.0, 1.0);
        sonar_reading(&config.sonar, cell, &cone, &model, |c, u| {
            if u > 0 && profile.as_ref().is_some_and(|p| p.hides(&sensor, c, cell)) {
                return;
            }
            let u = if u > 0 && occ_w < 1.0 {
                (f64::from(u) * occ_w).round() as i16
            } else {
                u
            };
            if u == 0 {
                return;
            }
            if u > 0 && mode != SonarMode::Carve && !gate.passes(support, c) {
                return;
            }
            if u > 0 {
                if let Some(a) = arcs.as_mut() {
                    if !a.allows(c) {
                        return;
                    }
                    a.took(c);
                }
            }
            if u > 0 && replace && mode != SonarMode::ObstaclesOnly {
                let lift = laser_free_lift(mf.get(c), ml.units(c));
                if lift > 0 {
                    mf.add(c, lift);
                }
            }
            match mode {
                SonarMode::Full => mf.add(c, u),
                SonarMode::Protected => {
                    if u > 0 || ml.occupancy(c) != Occupancy::Occupied {
                        mf.add(c, u);
                    }
                }
                SonarMode::ObstaclesOnly => {
                    if u > 0 {
                        mf.add(c, u);
                    }
                }
                // Done by `carve_cone` above.
                SonarMode::Carve => {}
            }
        });
    }
}

/// The farthest laser end point per degree of an accepted reading's cone,
/// seen from the sonar, for [`FusionParams::sonar_not_behind_laser`].
struct LaserProfile {
    half_rad: f64,
    /// Farthest end point per bin from −half to +half, metres (0: none).
    far_m: Vec<f64>,
}

impl LaserProfile {
    const BIN_RAD: f64 = std::f64::consts::PI / 180.0;

    fn for_reading(
        config: &MapperConfig,
        reading: &SonarReading,
        decision: SonarDecision,
        endpoints: &[(f64, f64)],
    ) -> Option<LaserProfile> {
        let f = &config.fusion;
        if !f.sonar_not_behind_laser
            || f.rule != FusionRule::Selective
            || !matches!(decision, SonarDecision::Shorter { .. })
        {
            return None;
        }
        let half_rad = config
            .sonar
            .cone_half_angle_deg
            .to_radians()
            .clamp(0.0, 1.5);
        let bins = (2.0 * half_rad / Self::BIN_RAD).ceil() as usize + 1;
        let mut far_m = vec![0.0; bins];
        let inv = reading.mount.inverse();
        for &(x, y) in endpoints {
            let (sx, sy) = inv.transform_point(x, y);
            let a = sy.atan2(sx);
            if !a.is_finite() || a.abs() > half_rad {
                continue;
            }
            let k = ((a + half_rad) / Self::BIN_RAD) as usize;
            if let Some(v) = far_m.get_mut(k) {
                *v = f64::max(*v, sx.hypot(sy));
            }
        }
        Some(LaserProfile { half_rad, far_m })
    }

    /// True when cell `c` (size `cell` m) lies behind the laser's farthest
    /// end point in its direction from `sensor` (the sonar's pose in the
    /// map), by more than the margin.
    fn hides(&self, sensor: &Pose2, c: CellIndex, cell: f64) -> bool {
        let (cx, cy) = (
            (f64::from(c.ix) + 0.5) * cell,
            (f64::from(c.iy) + 0.5) * cell,
        );
        let (dx, dy) = (cx - sensor.x_m, cy - sensor.y_m);
        let a = wrap_angle(dy.atan2(dx) - sensor.theta_rad);
        if !a.is_finite() || a.abs() > self.half_rad {
            return false;
        }
        let k = ((a + self.half_rad) / Self::BIN_RAD) as usize;
        match self.far_m.get(k) {
            Some(&far) if far > 0.0 => dx.hypot(dy) > far + BEHIND_LASER_MARGIN_M,
            _ => false,
        }
    }
}

/// Whether `reading` was taken near enough in time to `scan` for
/// [`FusionParams::sonar_replaces_laser_free`]
/// ([`FusionParams::sonar_replace_within_ms`]).
/// What a laser beam with no return takes back
/// ([`SensorModelParams::no_return_retract_m`]): a free step off every
/// laser-occupied cell along its first `length_m`, never below unknown.
#[derive(Clone, Copy, Debug)]
struct Retract {
    cell_m: f64,
    length_m: f64,
    /// The free step, positive.
    step: i16,
}

impl Retract {
    /// `None` when switched off, or when the beam's reach is nothing.
    fn new(params: &SensorModelParams, cell_m: f64, device_max_m: f64) -> Option<Retract> {
        let length_m = params
            .no_return_retract_m
            .min(params.max_usable_range_m)
            .min(device_max_m);
        let step = nats_to_units(logit(params.p_min)).saturating_neg();
        (length_m > 0.0 && step > 0).then_some(Retract {
            cell_m,
            length_m,
            step,
        })
    }

    /// Walks one beam from `origin` along `heading_rad`; returns how many
    /// cells it lowered. In m_f only cells the laser holds occupied are
    /// touched (by as much as in m_l, never below unknown): an obstacle only
    /// the sonar holds is the sonar's to clear.
    fn beam(
        &self,
        laser: &mut OccupancyGrid,
        fused: &mut OccupancyGrid,
        origin: (f64, f64),
        heading_rad: f64,
    ) -> u64 {
        let (s, c) = heading_rad.sin_cos();
        // Reading is the walk's cost (a lowered cell is rare): one tile
        // lookup per stretch of the ray inside a tile, the writes after.
        let mut occupied: Vec<(CellIndex, i16)> = Vec::new();
        let mut ml = GridReader::new(laser);
        walk_ray(self.cell_m, origin, (c, s), self.length_m, |cell, _, _| {
            let l = ml.units(cell);
            if l > 0 {
                occupied.push((cell, l));
            }
            true
        });
        for &(cell, l) in &occupied {
            let d = self.step.min(l);
            laser.add_units(cell, -d);
            let f = fused.units(cell);
            if f > 0 {
                fused.add_units(cell, -d.min(f));
            }
        }
        occupied.len() as u64
    }
}

fn fresh_for_replacing(
    config: &MapperConfig,
    reading: &SonarReading,
    scan: Option<&LaserScan>,
) -> bool {
    let within_ns = config.fusion.sonar_replace_within_ms.max(0.0) * 1e6;
    scan.is_some_and(|s| (reading.stamp.0.abs_diff(s.stamp.0) as f64) <= within_ns)
}

/// True when `decision` accepts `reading` by a margin wide enough for
/// [`FusionParams::sonar_replaces_laser_free`].
fn replaces_laser(config: &MapperConfig, reading: &SonarReading, decision: SonarDecision) -> bool {
    let f = &config.fusion;
    let SonarDecision::Shorter { laser_min_m } = decision else {
        return false;
    };
    let z = f64::from(reading.range_m);
    f.sonar_replaces_laser_free
        && f.rule == FusionRule::Selective
        && z < laser_min_m - f.sonar_replace_by_sigmas * config.sonar.sigma_r_at(z)
}

/// How much to raise an m_f cell at `fused` (units) so that it no longer
/// holds the laser's free evidence, `laser` being m_l's value there: up to
/// `fused − laser` (what the sonar alone left), never above unknown (0),
/// never lowered; 0 where m_l holds no free evidence.
fn laser_free_lift(fused: i32, laser: i16) -> i16 {
    if laser >= 0 || fused >= 0 {
        return 0;
    }
    let target = (fused - i32::from(laser)).min(0);
    (target - fused).clamp(0, i32::from(i16::MAX)) as i16
}

/// The free part of an agreeing sonar's cone, times `weight`, into the
/// cells of m_f that hold sonar evidence (above zero) and that m_l does not
/// hold occupied. The same cells and values as Eq. 2 over the whole cone
/// filtered so, but Eq. 2 (an `atan2`, an `exp`, a `ln`) is evaluated only
/// at cells that pass the two cheap tests, which most cells of a cone fail.
fn carve_cone(
    params: &SensorModelParams,
    cell: f64,
    cone: &super::raywalk::Cone,
    model: &ReadingModel,
    weight: f64,
    fused_map: &mut OccupancyGrid,
    laser_map: &OccupancyGrid,
) {
    if weight <= 0.0 {
        return;
    }
    let n = params.gaussian();
    let mut mf = GridWriter::new(fused_map);
    let mut ml = GridReader::new(laser_map);
    super::raywalk::sweep_cone_box(cell, cone, |c, at| {
        if mf.get(c) <= 0 {
            return;
        }
        let Some((d, theta)) = at() else {
            return;
        };
        let u = model.units(d, n.at(theta));
        if u < 0 && ml.occupancy(c) != Occupancy::Occupied {
            let v = (f64::from(u) * weight).round() as i16;
            if v != 0 {
                mf.add(c, v);
            }
        }
    });
}

/// The arc-intersection gate of one reading: positive sonar evidence at a
/// cell passes once enough distinct viewpoints, this reading's included,
/// have seen an obstacle there.
struct Gate {
    views: u8,
    spacing_m: f64,
    viewpoint: (f64, f64),
}

impl Gate {
    fn new(fusion: &FusionParams, viewpoint: (f64, f64)) -> Gate {
        Gate {
            views: fusion.sonar_views.clamp(1, MAX_SONAR_VIEWS),
            spacing_m: fusion.sonar_view_spacing_m.max(0.0),
            viewpoint,
        }
    }

    /// Counts this reading's viewpoint at `c`; true when the cell has the
    /// support it needs.
    fn passes(&self, support: &mut SupportMap, c: CellIndex) -> bool {
        if self.views <= 1 {
            return true;
        }
        support
            .entry(c)
            .or_default()
            .add(self.viewpoint, self.spacing_m)
            >= self.views
    }
}

/// One sonar reading made ready for its cone update
/// ([`Mapper::sonar_update`]).
struct SonarUpdate {
    mode: SonarMode,
    /// The sonar's pose in the map.
    sensor: Pose2,
    cone: super::raywalk::Cone,
    model: ReadingModel,
    /// m_f's cell size, metres.
    cell: f64,
    /// [`FusionParams::sonar_carve_weight`], clamped to [0, 1].
    carve: f64,
    /// Fresh, and accepted by a margin that replaces the laser's free
    /// evidence where the reading puts obstacle evidence.
    replace: bool,
    /// Where the laser saw farther ([`FusionParams::sonar_not_behind_laser`]).
    profile: Option<LaserProfile>,
}

/// How one sonar reading changes m_f, by its decision and the settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SonarMode {
    /// Eq. 2 over the whole cone.
    Full,
    /// Eq. 2, but its free part never lowers a cell m_l holds occupied.
    Protected,
    /// Only the occupied part of Eq. 2.
    ObstaclesOnly,
    /// The free part lowers sonar evidence only ([`carve_cone`]).
    Carve,
}

/// What `decision` lets a reading do to m_f under `fusion`; `None`: nothing.
fn sonar_mode(fusion: &FusionParams, decision: SonarDecision) -> Option<SonarMode> {
    Some(match (fusion.rule, decision) {
        (_, SonarDecision::Dropped) => return None,
        (FusionRule::All, _) => SonarMode::Full,
        (FusionRule::Selective, SonarDecision::Shorter { .. }) => {
            if fusion.protect_laser_walls {
                SonarMode::Protected
            } else {
                SonarMode::Full
            }
        }
        (FusionRule::Selective, SonarDecision::LaserStands { .. }) => {
            if fusion.sonar_carve_weight > 0.0 {
                SonarMode::Carve
            } else {
                return None;
            }
        }
        (FusionRule::Selective, SonarDecision::OutsideView) => match fusion.outside_view {
            OutsideViewSonar::Ignore => return None,
            OutsideViewSonar::ObstaclesOnly => SonarMode::ObstaclesOnly,
        },
    })
}

/// The laser model of one beam (`range`, `status`) of a scan whose device
/// maximum is `device_max`, counted in `stats`; `None` for a beam that
/// changes nothing (dazzled, in error, or dropped by the model).
fn beam_model(
    params: &SensorModelParams,
    cell: f64,
    device_max: f64,
    range: f32,
    status: BeamStatus,
    stats: &mut MapperStats,
) -> Option<ReadingModel> {
    let (usage, model) = match status {
        BeamStatus::Valid => reading_model(params, cell, f64::from(range), device_max),
        BeamStatus::NoReturn => no_return_model(params, cell, device_max),
        BeamStatus::Dazzled | BeamStatus::Error => (ReadingUse::Dropped, None),
    };
    let Some(model) = model else {
        stats.beams_skipped += 1;
        return None;
    };
    match usage {
        ReadingUse::Hit => stats.beams_hit += 1,
        ReadingUse::FreeOnly => stats.beams_free_only += 1,
        ReadingUse::Dropped => {}
    }
    Some(model)
}

/// Whether `scan`, its laser at the inverse pose `to_laser`, saw an
/// obstacle within `within_m` of point `p`: one of the three beams nearest
/// its bearing came back within that of its distance.
fn still_there(scan: &LaserScan, to_laser: &Pose2, p: (f64, f64), within_m: f64) -> bool {
    let (lx, ly) = to_laser.transform_point(p.0, p.1);
    let r = lx.hypot(ly);
    let k = ((ly.atan2(lx) - scan.angle_min_rad) / scan.angle_increment_rad).round();
    if !(k.is_finite() && (-1.0..=scan.ranges_m.len() as f64).contains(&k)) {
        return false;
    }
    let k = k as i64;
    (k - 1..=k + 1).any(|j| {
        usize::try_from(j).ok().is_some_and(|j| {
            matches!(
                (scan.ranges_m.get(j), scan.status.get(j)),
                (Some(&range), Some(BeamStatus::Valid)) if (f64::from(range) - r).abs() <= within_m
            )
        })
    })
}

/// The stretch `[a, b]` (metres along the ray) of the ray from `origin`
/// along `dir`, out to `reach_m`, that comes within `margin` of a claimed
/// cone; the union of the claims' stretches.
fn claimed_stretch(
    claims: &[SonarClaim],
    origin: (f64, f64),
    dir: (f64, f64),
    reach_m: f64,
    margin: f64,
) -> Option<(f64, f64)> {
    let mut stretch: Option<(f64, f64)> = None;
    for k in claims {
        if let Some((a, b)) = k.cone.ray_interval(origin, dir, reach_m, margin) {
            stretch = Some(stretch.map_or((a, b), |(x, y)| (x.min(a), y.max(b))));
        }
    }
    stretch
}

/// The sonar model for a reading (no echo counts as maximum range).
fn sonar_model(
    params: &SensorModelParams,
    cell: f64,
    reading: &SonarReading,
) -> (ReadingUse, Option<ReadingModel>) {
    let range = f64::from(reading.range_m);
    let device_max = match reading.status {
        SonarStatus::Echo => f64::INFINITY,
        SonarStatus::NoEcho => range,
    };
    reading_model(params, cell, range, device_max)
}

/// End points of the usable beams of a scan, in the robot frame (beams with
/// no return end at the maximum range: the laser saw nothing nearer).
fn collect_endpoints(scan: &LaserScan, out: &mut Vec<(f64, f64)>) {
    for (i, (&r, &status)) in scan.ranges_m.iter().zip(scan.status.iter()).enumerate() {
        let r = match status {
            BeamStatus::Valid if r.is_finite() && r > 0.0 => f64::from(r),
            BeamStatus::NoReturn => f64::from(scan.max_range_m),
            _ => continue,
        };
        let (s, c) = scan.beam_angle_rad(i).sin_cos();
        out.push(scan.mount.transform_point(r * c, r * s));
    }
}

/// [`collect_endpoints`] with the beams' `sin_cos` given (the same values).
fn collect_endpoints_with(scan: &LaserScan, dirs: &[(f64, f64)], out: &mut Vec<(f64, f64)>) {
    let beams = scan.ranges_m.iter().zip(scan.status.iter()).zip(dirs);
    for ((&r, &status), &(s, c)) in beams {
        let r = match status {
            BeamStatus::Valid if r.is_finite() && r > 0.0 => f64::from(r),
            BeamStatus::NoReturn => f64::from(scan.max_range_m),
            _ => continue,
        };
        out.push(scan.mount.transform_point(r * c, r * s));
    }
}

/// True when sonar sound from `apex` meets the surface at `endpoints[k]`
/// farther from its normal than the glancing angle (`sin_glancing` its
/// sine): the surface's direction there is the line through the
/// neighbouring end points within [`GLANCING_NEIGHBOUR_M`] (both, or the
/// one there is); a point alone never glances.
fn glances(endpoints: &[(f64, f64)], k: usize, apex: (f64, f64), sin_glancing: f64) -> bool {
    let Some(&p) = endpoints.get(k) else {
        return false;
    };
    let near = |j: Option<usize>| {
        j.and_then(|j| endpoints.get(j))
            .copied()
            .filter(|q| (q.0 - p.0).hypot(q.1 - p.1) <= GLANCING_NEIGHBOUR_M)
    };
    let (a, b) = match (near(k.checked_sub(1)), near(k.checked_add(1))) {
        (Some(a), Some(b)) => (a, b),
        (Some(a), None) => (a, p),
        (None, Some(b)) => (p, b),
        (None, None) => return false,
    };
    let t = (b.0 - a.0, b.1 - a.1);
    let r = (p.0 - apex.0, p.1 - apex.1);
    let (lt, lr) = (t.0.hypot(t.1), r.0.hypot(r.1));
    if lt < 1e-9 || lr < 1e-9 {
        return false;
    }
    // |cos| of the angle between ray and surface = sin of the incidence.
    ((t.0 * r.0 + t.1 * r.1) / (lt * lr)).abs() > sin_glancing
}

/// Eq. 8's test for one reading; `endpoints` are `scan`'s, robot frame.
fn judge(
    config: &MapperConfig,
    reading: &SonarReading,
    scan: Option<&LaserScan>,
    endpoints: &[(f64, f64)],
) -> SonarDecision {
    let sonar = &config.sonar;
    let (usage, model) = sonar_model(sonar, config.grid.cell_size_m, reading);
    if model.is_none() || usage == ReadingUse::Dropped {
        return SonarDecision::Dropped;
    }
    let Some(scan) = scan else {
        return SonarDecision::OutsideView;
    };
    if scan.is_empty() {
        return SonarDecision::OutsideView;
    }
    // Front sonar: its whole cone inside the scan's angular span.
    let half = sonar.cone_half_angle_deg.to_radians();
    let a0 = scan.beam_angle_rad(0);
    let a1 = scan.beam_angle_rad(scan.len() - 1);
    let (lo, hi) = (a0.min(a1), a0.max(a1));
    let rel = wrap_angle(reading.mount.theta_rad - scan.mount.theta_rad);
    if rel - half < lo || rel + half > hi {
        return SonarDecision::OutsideView;
    }
    // Θ: laser end points inside the sonar's cone, seen from the sonar, so
    // both ranges are measured from the same origin.
    let cone = ConeTest::new(&super::raywalk::Cone {
        apex_x_m: reading.mount.x_m,
        apex_y_m: reading.mount.y_m,
        axis_rad: reading.mount.theta_rad,
        half_angle_rad: half,
        radius_m: f64::MAX.sqrt(),
    });
    // sin of the glancing angle: a point whose surface runs within
    // 90° − that angle of the sonar's ray is left out.
    let glancing = config.fusion.sonar_glancing_deg.clamp(0.0, 90.0);
    let sin_glancing = glancing.to_radians().sin();
    let apex = (reading.mount.x_m, reading.mount.y_m);
    let laser_min = endpoints
        .iter()
        .enumerate()
        .filter_map(|(k, &(x, y))| {
            let d = cone.distance(x, y)?;
            let counts = glancing >= 90.0 || !glances(endpoints, k, apex, sin_glancing);
            counts.then_some(d)
        })
        .fold(f64::INFINITY, f64::min);
    if !laser_min.is_finite() {
        return SonarDecision::OutsideView;
    }
    let z = f64::from(reading.range_m);
    if z < laser_min - config.fusion.shorter_by_sigmas * sonar.sigma_r_at(z) {
        SonarDecision::Shorter {
            laser_min_m: laser_min,
        }
    } else {
        SonarDecision::LaserStands {
            laser_min_m: laser_min,
        }
    }
}

#[cfg(test)]
mod tests {
    //! The mapper's fast paths against the straightforward code they
    //! replaced (kept here as the reference): the maps must agree cell for
    //! cell, tile for tile, after every update.

    use super::*;
    use crate::mapping::segworld::{rect, ring_sweep, scan_with, sweep, Seg};
    use crate::mapping::update::laser_beam;
    use std::f64::consts::PI;

    /// The original `integrate_laser`: each beam's increments collected by
    /// `laser_beam`, added to m_l as a run, then to m_f around the claims.
    fn reference_integrate_laser(m: &mut Mapper, scan: &LaserScan, robot_pose: &Pose2) {
        m.begin_scan(scan);
        let sensor = robot_pose.compose(&scan.mount);
        let origin = (sensor.x_m, sensor.y_m);
        let cell = m.laser_map.cell_size_m();
        let device_max = f64::from(scan.max_range_m);
        let mut run: Vec<(CellIndex, i16)> = Vec::new();
        let params = &m.config.laser;
        let retract = Retract::new(params, cell, device_max);
        for (i, (&range, &status)) in scan.ranges_m.iter().zip(scan.status.iter()).enumerate() {
            if status == BeamStatus::NoReturn {
                if let Some(r) = &retract {
                    let heading = sensor.theta_rad + scan.beam_angle_rad(i);
                    m.stats.cells_retracted +=
                        r.beam(&mut m.laser_map, &mut m.fused_map, origin, heading);
                }
            }
            let Some(model) = beam_model(params, cell, device_max, range, status, &mut m.stats)
            else {
                continue;
            };
            let heading = sensor.theta_rad + scan.beam_angle_rad(i);
            run.clear();
            laser_beam(params, cell, origin, heading, &model, |c, u| {
                run.push((c, u))
            });
            // Cells only the sonar holds occupied (m_f occupied, m_l not
            // above zero before this beam) keep the laser's free space out
            // of m_f.
            let kept: Vec<bool> = run
                .iter()
                .map(|&(cc, u)| {
                    m.config.fusion.protect_sonar_obstacles
                        && u < 0
                        && i32::from(m.fused_map.units(cc)) > m.fused_map.occupied_above_units()
                        && m.laser_map.units(cc) <= 0
                })
                .collect();
            m.laser_map.add_units_run(&run);
            let mut k = 0;
            run.retain(|_| {
                k += 1;
                !kept[k - 1]
            });
            let (s, c) = heading.sin_cos();
            let margin = cell * std::f64::consts::FRAC_1_SQRT_2;
            if let Some((a, b)) =
                claimed_stretch(&m.claims, origin, (c, s), model.reach_m(), margin)
            {
                let t_of = |cc: &CellIndex| {
                    let (x, y) = m.laser_map.cell_center(*cc);
                    (x - origin.0) * c + (y - origin.1) * s
                };
                let i0 = run.partition_point(|e| t_of(&e.0) < a - margin);
                let i1 = run.partition_point(|e| t_of(&e.0) <= b + margin).max(i0);
                m.fused_map.add_units_run(&run[..i0]);
                m.fused_map.add_units_run(&run[i1..]);
                for &(cc, u) in &run[i0..i1] {
                    let (x, y) = m.laser_map.cell_center(cc);
                    if !m.claims.iter().any(|k| k.cone.contains(x, y)) {
                        m.fused_map.add_units(cc, u);
                    }
                }
            } else {
                m.fused_map.add_units_run(&run);
            }
        }
    }

    /// The original cone update of `apply_sonar`, one `add_units` per cell.
    fn reference_integrate_sonar(
        m: &mut Mapper,
        sweep: &SonarSweep,
        robot_pose: &Pose2,
        latest_scan: Option<&LaserScan>,
    ) -> Vec<SonarDecision> {
        m.begin_sweep(sweep);
        let mut endpoints = Vec::new();
        if let Some(scan) = latest_scan {
            collect_endpoints(scan, &mut endpoints);
        }
        let mut decisions = Vec::new();
        for reading in &sweep.readings {
            let (d, fresh) = m.judge_counted(reading, latest_scan, &endpoints);
            let update = m.sonar_update(reading, robot_pose, d, &endpoints, fresh);
            m.begin_arc(reading, update.as_ref());
            if let Some(u) = update {
                reference_apply_sonar(m, u);
            }
            m.end_arc(reading, robot_pose);
            decisions.push(d);
        }
        decisions
    }

    fn reference_apply_sonar(m: &mut Mapper, up: SonarUpdate) {
        let (mode, cell, sensor) = (up.mode, up.cell, up.sensor);
        let gate = Gate::new(&m.config.fusion, (sensor.x_m, sensor.y_m));
        let occ_w = m.config.fusion.sonar_occupied_weight;
        let replace = up.replace && matches!(mode, SonarMode::Full | SonarMode::Protected);
        // Obstacle evidence of an accepted reading: the laser's free
        // evidence dropped first.
        // Positive evidence only where no stored reading contradicts it.
        let arc_takes = |a: &mut Option<ArcStore>, c: CellIndex| match a {
            Some(a) if a.allows(c) => {
                a.took(c);
                true
            }
            Some(_) => false,
            None => true,
        };
        let add_obstacle = |g: &mut OccupancyGrid,
                            l: &OccupancyGrid,
                            a: &mut Option<ArcStore>,
                            c: CellIndex,
                            v: i16| {
            if !arc_takes(a, c) {
                return;
            }
            if replace {
                let lift = laser_free_lift(i32::from(g.units(c)), l.units(c));
                if lift > 0 {
                    g.add_units(c, lift);
                }
            }
            g.add_units(c, v);
        };
        crate::mapping::update::sonar_reading(
            &m.config.sonar,
            cell,
            &up.cone,
            &up.model,
            |c, u| match mode {
                _ if u > 0
                    && up
                        .profile
                        .as_ref()
                        .is_some_and(|p| p.hides(&sensor, c, cell)) => {}
                _ if u > 0 && occ_w < 1.0 && (f64::from(u) * occ_w).round() as i16 == 0 => {}
                _ if u > 0
                    && occ_w < 1.0
                    && mode != SonarMode::Carve
                    && gate.passes(&mut m.support, c) =>
                {
                    add_obstacle(
                        &mut m.fused_map,
                        &m.laser_map,
                        &mut m.arcs,
                        c,
                        (f64::from(u) * occ_w).round() as i16,
                    )
                }
                _ if u > 0 && occ_w < 1.0 => {}
                SonarMode::Carve => {
                    if u < 0
                        && m.fused_map.units(c) > 0
                        && m.laser_map.occupancy(c) != Occupancy::Occupied
                    {
                        let v = (f64::from(u) * up.carve).round() as i16;
                        m.fused_map.add_units(c, v);
                    }
                }
                _ if u > 0 && !gate.passes(&mut m.support, c) => {}
                SonarMode::Full | SonarMode::Protected if u > 0 => {
                    add_obstacle(&mut m.fused_map, &m.laser_map, &mut m.arcs, c, u)
                }
                SonarMode::Full => m.fused_map.add_units(c, u),
                SonarMode::Protected => {
                    if m.laser_map.occupancy(c) != Occupancy::Occupied {
                        m.fused_map.add_units(c, u);
                    }
                }
                SonarMode::ObstaclesOnly => {
                    if u > 0 && arc_takes(&mut m.arcs, c) {
                        m.fused_map.add_units(c, u);
                    }
                }
            },
        );
    }

    /// A scan with a few dazzled beams and no-return beams past `max_m`.
    fn scan(world: &[Seg], robot: &Pose2, max_m: f32, stamp: Stamp, k: usize) -> LaserScan {
        let mount = Pose2::new(0.1, 0.02, 0.01);
        scan_with(world, robot, mount, max_m, stamp, |i, t| {
            if (i * 7 + k).is_multiple_of(53) {
                (f32::NAN, BeamStatus::Dazzled)
            } else if t < f64::from(max_m) {
                // A little deterministic noise, so hits land anywhere in cells.
                let noise = (((i * 31 + k * 17) % 11) as f64 - 5.0) * 0.004;
                ((t + noise) as f32, BeamStatus::Valid)
            } else {
                (max_m, BeamStatus::NoReturn)
            }
        })
    }

    fn cells(g: &OccupancyGrid) -> Vec<(CellIndex, i16)> {
        let mut v = Vec::new();
        g.for_each_known(|c, u| v.push((c, u)));
        v.sort();
        v
    }

    fn assert_same(fast: &Mapper, reference: &Mapper, when: &str) {
        for layer in [MapLayer::Laser, MapLayer::Fused] {
            let (a, b) = (fast.map(layer), reference.map(layer));
            assert_eq!(a.tile_count(), b.tile_count(), "{layer:?} tiles {when}");
            assert_eq!(a.memory_bytes(), b.memory_bytes(), "{layer:?} bytes {when}");
            assert!(cells(a) == cells(b), "{layer:?} cells differ {when}");
        }
        assert_eq!(fast.stats(), reference.stats(), "stats {when}");
    }

    fn check_config(config: MapperConfig, label: &str, poses: usize) {
        // A room with a sonar-only box and a glass pane; poses on a loop.
        let mut world = rect(0.0, 0.0, 12.0, 9.0, true);
        world.extend(rect(5.0, 4.2, 5.4, 4.6, false));
        world.push(Seg {
            a: (2.0, 1.0),
            b: (2.0, 3.0),
            laser: false,
        });
        world.extend(rect(8.0, 6.0, 8.7, 6.3, true));
        let mut fast = Mapper::new(config.clone());
        let mut reference = Mapper::new(config);
        for k in 0..poses {
            let a = k as f64 * 2.0 * PI / poses as f64;
            let pose = Pose2::new(6.0 + 3.5 * a.cos(), 4.5 + 2.5 * a.sin(), a + PI / 2.0 + 0.8);
            let t = Stamp::from_secs_f64(0.1 * k as f64);
            let s = scan(&world, &pose, 8.0, t, k);
            let w = sweep(&world, &pose, 5.0, t);
            fast.integrate_laser(&s, &pose);
            reference_integrate_laser(&mut reference, &s, &pose);
            assert_same(&fast, &reference, &format!("{label}: after scan {k}"));
            let d1 = fast.integrate_sonar(&w, &pose, Some(&s));
            let d2 = reference_integrate_sonar(&mut reference, &w, &pose, Some(&s));
            assert_eq!(d1, d2, "{label}: decisions {k}");
            assert_same(&fast, &reference, &format!("{label}: after sweep {k}"));
        }
        assert!(fast.stats().sonar_shorter > 0, "{label}: no claims tested");
    }

    #[test]
    fn fast_paths_give_the_reference_maps_exactly() {
        check_config(MapperConfig::default(), "default", 16);
        let mut c = MapperConfig::default();
        c.grid.cell_size_m = 0.1;
        c.fusion.outside_view = OutsideViewSonar::ObstaclesOnly;
        check_config(c, "0.1 m cells, obstacles only", 6);
        let mut c = MapperConfig::default();
        c.grid.cell_size_m = 0.03;
        c.grid.log_odds_min = -2.0;
        c.grid.log_odds_max = 1.5;
        c.fusion.protect_laser_walls = false;
        c.laser.max_range = crate::mapping::MaxRangePolicy::Drop;
        check_config(c, "0.03 m cells, tight clamps", 6);
        let mut c = MapperConfig::default();
        c.fusion.rule = FusionRule::All;
        c.laser.p_min = 0.4;
        c.laser.sigma_theta_deg = 30.0;
        c.laser.no_return_free_m = 3.0;
        check_config(c, "all sonar, soft laser, no-return rays", 6);
        let mut c = MapperConfig::default();
        c.fusion.sonar_views = 3;
        c.fusion.sonar_view_spacing_m = 0.2;
        c.fusion.sonar_carve_weight = 0.5;
        check_config(c, "three views, carving", 16);
        let mut c = MapperConfig::default();
        c.fusion.sonar_occupied_weight = 0.4;
        c.fusion.sonar_carve_weight = 1.0;
        check_config(c, "weak occupied part, carving", 16);
    }

    /// Cells of the glass pane at x = 5 m (|y| ≤ 0.6 m, every 5 cm) with an
    /// occupied cell within two cells along x.
    fn on_glass_now(g: &OccupancyGrid) -> usize {
        (-12..=12)
            .filter(|&i| {
                let y = 0.05 * f64::from(i);
                (-2..=2).any(|dx| {
                    let c = g.cell_of(5.0 + 0.05 * f64::from(dx), y);
                    g.occupancy(c) == Occupancy::Occupied
                })
            })
            .count()
    }

    /// As [`sweep`], but a ray that meets its first surface more than 60°
    /// from the surface's normal glances off (no echo from it).
    pub(super) fn glancing_sweep(
        world: &[Seg],
        robot: &Pose2,
        max_m: f32,
        stamp: Stamp,
    ) -> SonarSweep {
        ring_sweep(robot, max_m, stamp, |o, d| {
            let (t, seg) = world
                .iter()
                .filter_map(|w| {
                    crate::hal::world::ray_hit(o, d, w.a, w.b)
                        .filter(|&t| t > 1e-9)
                        .map(|t| (t, w))
                })
                .min_by(|x, y| x.0.total_cmp(&y.0))?;
            let e = (seg.b.0 - seg.a.0, seg.b.1 - seg.a.1);
            let sin_inc = ((d.0 * e.0 + d.1 * e.1) / e.0.hypot(e.1)).abs();
            (sin_inc <= 60f64.to_radians().sin()).then_some(t)
        })
    }

    /// A 2 m corridor down +x ending in glass 5 m ahead of the robot, a
    /// wall 2.5 m behind the glass: the exploring robot's view of the
    /// default world's glass door. Its laser looks through the glass for
    /// 8 s on the way; then it stands at the origin facing the glass and
    /// its front sonar hears it twice at 4.8 m (the side walls inside its
    /// cone meet its sound at 75° and more from their normal, so they give
    /// no echo) while the laser sees through to the far wall; then it turns
    /// round, all sonars pinging. Returns the points of the glass with an
    /// occupied cell (of 25, [`on_glass_now`]) in m_f and in m_l, and m_f's
    /// occupied cells beyond the side walls (|y| ≥ 1.15 m).
    fn glass_down_a_corridor(config: MapperConfig) -> (usize, usize, usize) {
        glass_down_a_corridor_lagged(config, 0.0)
    }

    /// [`glass_down_a_corridor`] with the two readings that hear the glass
    /// taken `lag_s` after the scan they are judged against.
    fn glass_down_a_corridor_lagged(config: MapperConfig, lag_s: f64) -> (usize, usize, usize) {
        let world = vec![
            Seg {
                a: (-2.0, -1.0),
                b: (7.5, -1.0),
                laser: true,
            },
            Seg {
                a: (-2.0, 1.0),
                b: (7.5, 1.0),
                laser: true,
            },
            Seg {
                a: (7.5, -1.0),
                b: (7.5, 1.0),
                laser: true,
            },
            Seg {
                a: (5.0, -1.0),
                b: (5.0, 1.0),
                laser: false,
            },
        ];
        let robot = Pose2::new(0.0, 0.0, 0.0);
        let mut m = Mapper::new(config);
        // Coming down the corridor the laser passed through the glass many
        // times before the sonar was near enough to hear it.
        for k in 0..40u64 {
            let far = Pose2::new(-0.05 * k as f64, 0.0, 0.0);
            let t = Stamp::from_secs_f64(-20.0 + 0.2 * k as f64);
            m.integrate_laser(&scan(&world, &far, 8.18, t, k as usize), &far);
        }
        for k in 0..2u64 {
            let t = Stamp::from_secs_f64(0.25 * k as f64);
            m.integrate_laser(&scan(&world, &robot, 8.18, t, k as usize), &robot);
            let t = Stamp::from_secs_f64(0.25 * k as f64 + 0.1);
            let sweep = SonarSweep {
                stamp: t,
                readings: vec![SonarReading {
                    stamp: t,
                    index: 0,
                    mount: Pose2::new(0.2, 0.0, 0.0),
                    range_m: 4.8 + 0.01 * (k % 3) as f32,
                    status: SonarStatus::Echo,
                }],
            };
            let last = scan(
                &world,
                &robot,
                8.18,
                Stamp::from_secs_f64(0.25 * k as f64 + 0.1 - lag_s),
                k as usize,
            );
            m.integrate_sonar(&sweep, &robot, Some(&last));
        }
        // The robot turns round in 4 s: scans every 0.2 s, sweeps of all
        // sixteen sonars (with glancing) every 0.25 s.
        for k in 0..20u64 {
            let t = 3.0 + 0.2 * k as f64;
            let pose = Pose2::new(0.0, 0.0, PI * f64::from(k as u32 + 1) / 20.0);
            let st = Stamp::from_secs_f64(t);
            let sc = scan(&world, &pose, 8.18, st, k as usize);
            m.integrate_laser(&sc, &pose);
            if k % 5 != 4 {
                let sw = glancing_sweep(&world, &pose, 5.0, Stamp::from_secs_f64(t + 0.1));
                m.integrate_sonar(&sw, &pose, Some(&sc));
            }
        }
        let mut beyond = 0;
        m.fused_map().for_each_known(|c, u| {
            let (_, y) = m.fused_map().cell_center(c);
            if y.abs() >= 1.15 && m.fused_map().classify_units(u) == Occupancy::Occupied {
                beyond += 1;
            }
        });
        (
            on_glass_now(m.fused_map()),
            on_glass_now(m.laser_map()),
            beyond,
        )
    }

    #[test]
    fn readings_drawn_again_into_redrawn_maps_are_not_counted_twice() {
        let wall_at = |x: f64| {
            vec![Seg {
                a: (x, -2.0),
                b: (x, 2.0),
                laser: true,
            }]
        };
        let robot = Pose2::new(0.0, 0.0, 0.0);
        let first = scan(&wall_at(3.0), &robot, 8.18, Stamp::from_secs_f64(0.0), 0);
        let later = scan(&wall_at(2.0), &robot, 8.18, Stamp::from_secs_f64(0.2), 1);
        let mut m = Mapper::new(MapperConfig::default());
        m.integrate_laser(&first, &robot);
        let counted = *m.stats();
        assert_eq!(counted.scans, 1);
        // The most occupied cell round the middle of a wall at x.
        let wall = |m: &Mapper, x: f64| {
            (-3..=3)
                .map(|k| {
                    let g = m.laser_map();
                    g.log_odds(g.cell_of(x + 0.02 * f64::from(k), 0.0))
                })
                .fold(f64::MIN, f64::max)
        };
        assert!(wall(&m, 2.0) <= 0.0);
        m.redraw_uncounted(|m| m.integrate_laser(&later, &robot));
        assert!(wall(&m, 2.0) > 0.0, "drawn");
        assert_eq!(*m.stats(), counted, "not counted");
    }

    #[test]
    fn glass_heard_down_a_corridor_enters_m_f_and_not_m_l() {
        let (f, l, beyond) = glass_down_a_corridor(MapperConfig::default());
        assert!(f >= 20, "glass in m_f at {f} of 25 points");
        assert_eq!(l, 0, "m_l never holds glass");
        assert_eq!(beyond, 0, "the arc stops at the side walls");
        // Without that stop its arc reaches through them.
        let mut c = MapperConfig::default();
        c.fusion.sonar_not_behind_laser = false;
        let (f, _, beyond) = glass_down_a_corridor(c);
        assert!(f >= 20 && beyond > 10, "{f} {beyond}");
        // Eq. 8 as the paper has it: the side walls inside the cone are
        // nearer than the glass, so every reading is the laser's.
        let mut c = MapperConfig::default();
        c.fusion.sonar_glancing_deg = 90.0;
        let (f, _, beyond) = glass_down_a_corridor(c);
        assert_eq!((f, beyond), (0, 0), "paper's Θ");
        // Two readings added to what a long look through the glass left.
        let mut c = MapperConfig::default();
        c.fusion.sonar_replaces_laser_free = false;
        let (f, _, _) = glass_down_a_corridor(c);
        assert_eq!(f, 0, "added to the laser's free evidence");
        // Readings judged against a scan older than one scan period do not
        // replace (something may have moved, a scan was lost); within one,
        // they do.
        let (f, _, _) = glass_down_a_corridor_lagged(MapperConfig::default(), 0.25);
        assert_eq!(f, 0, "250 ms after the scan: added, not replacing");
        let (f, _, _) = glass_down_a_corridor_lagged(MapperConfig::default(), 0.15);
        assert!(f >= 20, "150 ms after: glass in m_f at {f} of 25 points");
    }
}

#[cfg(test)]
mod arc_tests {
    //! [`FusionParams::sonar_arcs`] on the view the exploring robot has of
    //! the default world's lab tables: heard from its doorway only.

    use super::*;
    use crate::mapping::segworld::{rect, scan_with, Seg};
    use std::f64::consts::PI;

    /// The distance from `p` to segment `s`.
    fn to_segment(p: (f64, f64), s: &Seg) -> f64 {
        let (dx, dy) = (s.b.0 - s.a.0, s.b.1 - s.a.1);
        let l2 = dx * dx + dy * dy;
        let t = (((p.0 - s.a.0) * dx + (p.1 - s.a.1) * dy) / l2).clamp(0.0, 1.0);
        (p.0 - s.a.0 - t * dx).hypot(p.1 - s.a.1 - t * dy)
    }

    /// A sweep in which a ray meeting its first surface more than 60° from
    /// the surface's normal hears nothing (as the simulator's sonar).
    fn sweep(world: &[Seg], robot: &Pose2, stamp: Stamp) -> SonarSweep {
        super::tests::glancing_sweep(world, robot, 5.0, stamp)
    }

    /// One scan of `laser_world` (the LMS 10 cm ahead of the centre, mm
    /// mode) at `t` and one sweep of `sonar_world` 50 ms later, from `pose`,
    /// into `m`.
    fn look(m: &mut Mapper, laser_world: &[Seg], sonar_world: &[Seg], pose: &Pose2, t: f64) {
        let sc = scan_with(
            laser_world,
            pose,
            Pose2::new(0.1, 0.0, 0.0),
            8.18,
            Stamp::from_secs_f64(t),
            |_, r| (r as f32, BeamStatus::Valid),
        );
        m.integrate_laser(&sc, pose);
        let sw = sweep(sonar_world, pose, Stamp::from_secs_f64(t + 0.05));
        m.integrate_sonar(&sw, pose, Some(&sc));
    }

    /// A 12 m × 9 m room, two low tables 1.8 m apart that only the sonar
    /// hears; the robot stands 2.6 m north of them, between the two, and
    /// turns 90° in 6 s, scanning and pinging. Returns m_f's occupied cells
    /// more than 0.15 m from every surface, the points of the tables'
    /// north faces (every 5 cm) with an occupied cell within 0.15 m, and
    /// m_l's occupied cells within 0.15 m of a table.
    fn tables_from_a_doorway(config: MapperConfig) -> (usize, usize, usize) {
        let mut world = rect(0.0, 0.0, 12.0, 9.0, true);
        let tables = [(3.0, 3.0, 4.6, 3.8), (6.4, 3.0, 8.0, 3.8)];
        for &(x0, y0, x1, y1) in &tables {
            world.extend(rect(x0, y0, x1, y1, false));
        }
        let mut m = Mapper::new(config);
        for k in 0..30u64 {
            let a = -PI / 2.0 + (k as f64 / 29.0 - 0.5) * PI / 2.0;
            let pose = Pose2::new(5.5, 6.4, a);
            look(&mut m, &world, &world, &pose, 0.2 * k as f64);
        }
        let (f, l) = (m.fused_map(), m.laser_map());
        let mut stray = 0;
        let mut on_tables = 0;
        f.for_each_known(|c, u| {
            let p = f.cell_center(c);
            let near = world.iter().any(|s| to_segment(p, s) <= 0.15);
            if f.classify_units(u) == Occupancy::Occupied && !near {
                stray += 1;
            }
            let near_table = world
                .iter()
                .filter(|s| !s.laser)
                .any(|s| to_segment(p, s) <= 0.15);
            if l.occupancy(c) == Occupancy::Occupied && near_table {
                on_tables += 1;
            }
        });
        let mut faces = 0;
        for &(x0, _, x1, y1) in &tables {
            let n = ((x1 - x0) / 0.05).round() as i32;
            for i in 0..=n {
                let x = x0 + 0.05 * f64::from(i);
                let covered = (-3..=3).any(|dx| {
                    (-3..=3).any(|dy| {
                        let (cx, cy) = (x + 0.05 * f64::from(dx), y1 + 0.05 * f64::from(dy));
                        let c = f.cell_of(cx, cy);
                        let q = f.cell_center(c);
                        (q.0 - x).hypot(q.1 - y1) <= 0.15 && f.occupancy(c) == Occupancy::Occupied
                    })
                });
                faces += usize::from(covered);
            }
        }
        (stray, faces, on_tables)
    }

    /// A person the laser does not see (below its plane, or between two
    /// scans) stands 2 m ahead of a robot for three sweeps, then walks
    /// off; the robot, standing still, scans and pings once more. Returns
    /// m_f's occupied cells within 0.3 m of where the person stood, while
    /// there and after.
    fn person_walks_off(config: MapperConfig) -> (usize, usize) {
        let room = rect(0.0, 0.0, 12.0, 9.0, true);
        let mut with_person = rect(0.0, 0.0, 12.0, 9.0, true);
        with_person.extend(rect(4.0, 4.3, 4.3, 4.7, false));
        let pose = Pose2::new(2.0, 4.5, 0.0);
        let mut m = Mapper::new(config);
        let near = |m: &Mapper| {
            let f = m.fused_map();
            let mut n = 0;
            f.for_each_known(|c, u| {
                let p = f.cell_center(c);
                let d = (p.0 - 4.15).hypot(p.1 - 4.5);
                if d <= 0.3 && f.classify_units(u) == Occupancy::Occupied {
                    n += 1;
                }
            });
            n
        };
        let mut there = 0;
        for k in 0..4u64 {
            let world = if k < 3 { &with_person } else { &room };
            look(&mut m, &room, world, &pose, 0.25 * k as f64);
            if k == 2 {
                there = near(&m);
            }
        }
        (there, near(&m))
    }

    #[test]
    fn a_person_only_the_sonar_heard_leaves_m_f_when_the_sonar_hears_past() {
        let (there, after) = person_walks_off(MapperConfig::default());
        assert!(there > 0, "the person is in m_f while there");
        assert_eq!(after, 0, "one sweep past the person clears it");
        // Without the store, the agreeing sonars' carving lowers it by
        // Eq. 2's free part only, which one sweep does not undo.
        let mut off = MapperConfig::default();
        off.fusion.sonar_arcs = false;
        let (there, after) = person_walks_off(off);
        assert!(there > 0 && after > 0, "{there} {after}");
    }

    #[test]
    fn stored_arcs_keep_the_tables_and_drop_what_their_arcs_drew_between() {
        let mut off = MapperConfig::default();
        off.fusion.sonar_arcs = false;
        let (stray_off, faces_off, _) = tables_from_a_doorway(off);
        let (stray_on, faces_on, laser) = tables_from_a_doorway(MapperConfig::default());
        // Measured: 1001 stray cells and all 66 face points without the
        // store, 102 and 66 with it.
        assert_eq!(laser, 0, "m_l never holds a table");
        assert_eq!(faces_off, 66, "Eq. 2's arcs find every face point");
        assert!(stray_off > 500, "the arcs drew {stray_off} stray cells");
        assert!(
            faces_on * 100 >= faces_off * 95,
            "tables kept at {faces_on} of {faces_off} points"
        );
        assert!(
            stray_on * 5 <= stray_off,
            "stray cells {stray_on} with the store, {stray_off} without"
        );
    }
}

#[cfg(test)]
mod moving_tests {
    //! People out of the maps: hits on news, and hits held back from m_f
    //! ([`MovingParams`]).

    use super::*;
    use crate::mapping::segworld::{rect, scan_with, Seg};

    /// A 7 m × 3 m corridor (its end within the laser's 8.18 m, so the
    /// laser sees its middle free), and a person: a 0.4 m square at (x, 1.5).
    fn corridor() -> Vec<Seg> {
        rect(0.0, 0.0, 7.0, 3.0, true)
    }

    fn person(x: f64) -> Vec<Seg> {
        rect(x - 0.2, 1.3, x + 0.2, 1.7, true)
    }

    /// The robot's view at 5 Hz: scan `k` at 0.2·k s from (1, 1.5) facing
    /// along the corridor.
    fn scan(world: &[Seg], k: u32) -> LaserScan {
        scan_from(world, &robot(), k)
    }

    /// Scan `k` (at 0.2·k s) taken from `at`; beyond the laser's 8.18 m no
    /// return.
    fn scan_from(world: &[Seg], at: &Pose2, k: u32) -> LaserScan {
        scan_with(
            world,
            at,
            Pose2::new(0.0, 0.0, 0.0),
            8.18,
            Stamp::from_secs_f64(0.2 * f64::from(k)),
            |_, t| {
                if t < 8.18 {
                    (t as f32, BeamStatus::Valid)
                } else {
                    (8.18, BeamStatus::NoReturn)
                }
            },
        )
    }

    fn robot() -> Pose2 {
        Pose2::new(1.0, 1.5, 0.0)
    }

    /// Occupied cells within 0.3 m of (x, 1.5) in `g`.
    fn occupied_near(g: &OccupancyGrid, x: f64) -> usize {
        let mut n = 0;
        for dx in -6..=6 {
            for dy in -6..=6 {
                let c = g.cell_of(x + 0.05 * f64::from(dx), 1.5 + 0.05 * f64::from(dy));
                n += usize::from(g.occupancy(c) == Occupancy::Occupied);
            }
        }
        n
    }

    /// Ten scans of the empty corridor (the middle seen free many times),
    /// then `then(k)` for the scans after.
    fn run(config: MapperConfig, scans: u32, then: impl Fn(u32) -> Vec<Seg>) -> Mapper {
        let mut m = Mapper::new(config);
        let empty = corridor();
        for k in 0..10 {
            m.integrate_laser(&scan(&empty, k), &robot());
        }
        for k in 10..10 + scans {
            m.integrate_laser(&scan(&then(k), k), &robot());
        }
        m
    }

    fn with_person_at(x: impl Fn(u32) -> f64) -> impl Fn(u32) -> Vec<Seg> {
        move |k| {
            let mut w = corridor();
            w.extend(person(x(k)));
            w
        }
    }

    /// [`run`] with someone walking away at 1 m/s from x = 4 for 2 s, then
    /// the robot turned round (the laser no longer sees them) for 2 s.
    fn walk_away_then_look_away(config: MapperConfig) -> Mapper {
        let mut m = run(
            config,
            10,
            with_person_at(|k| 4.0 + 0.2 * f64::from(k - 10)),
        );
        let back = Pose2::new(1.0, 1.5, std::f64::consts::PI);
        for k in 20..30 {
            m.integrate_laser(&scan_from(&corridor(), &back, k), &back);
        }
        m
    }

    #[test]
    fn someone_walking_away_leaves_m_l_behind_and_never_enters_m_f() {
        // The recent scans never saw through the person's back (they walk
        // away from the laser), so only the hold keeps them out of m_f.
        let m = walk_away_then_look_away(MapperConfig::default());
        // m_l has where the laser last saw them; m_f has no place of theirs.
        assert!(
            occupied_near(m.laser_map(), 5.6) > 0,
            "m_l keeps the last view"
        );
        for x in [4.0, 4.4, 4.8, 5.2, 5.6] {
            assert_eq!(occupied_near(m.fused_map(), x), 0, "m_f at {x}");
        }
        let s = m.stats();
        assert!(s.beams_held > 0 && s.held_dropped > 0, "{s:?}");
        assert_eq!(s.held_confirmed, 0, "{s:?}");
        assert!(m.held.is_empty(), "all decided");
        // Without the hold m_f keeps the last view too.
        let mut c = MapperConfig::default();
        c.moving.free_nats = 0.0;
        let m = walk_away_then_look_away(c);
        assert!(occupied_near(m.fused_map(), 5.6) > 0);
        assert_eq!(m.stats().beams_held, 0);
    }

    #[test]
    fn something_that_stays_enters_m_f_a_moment_later() {
        // A box put down at x = 5 (where the corridor was seen free).
        let stays = with_person_at(|_| 5.0);
        let m = run(MapperConfig::default(), 3, &stays);
        assert!(occupied_near(m.laser_map(), 4.8) > 0, "m_l at once");
        assert_eq!(occupied_near(m.fused_map(), 4.8), 0, "m_f not yet (0.4 s)");
        let m = run(MapperConfig::default(), 10, &stays);
        assert!(occupied_near(m.fused_map(), 4.8) > 0, "m_f after 2 s");
        assert!(m.stats().held_confirmed > 0, "{:?}", m.stats());
    }

    #[test]
    fn walls_seen_before_are_never_held() {
        // The empty corridor again and again: every hit lands on a wall the
        // map holds occupied, and both maps are those without the hold.
        let m = run(MapperConfig::default(), 10, |_| corridor());
        assert_eq!(m.stats().beams_held, 0);
        let mut c = MapperConfig::default();
        c.moving.free_nats = 0.0;
        let off = run(c, 10, |_| corridor());
        let cells = |g: &OccupancyGrid| {
            let mut v = Vec::new();
            g.for_each_known(|c, u| v.push((c, u)));
            v
        };
        assert_eq!(cells(m.fused_map()), cells(off.fused_map()));
        assert_eq!(cells(m.laser_map()), cells(off.laser_map()));
    }

    /// [`run`]'s empty corridor, then ten scans taken 0.15 m north of
    /// where the robot believes it is: both side walls land 0.15 m off
    /// their cells, in space m_f has seen free.
    fn seen_from_a_drifted_pose(config: MapperConfig) -> Mapper {
        let mut m = run(config, 0, |_| corridor());
        let drifted = Pose2::new(1.0, 1.65, 0.0);
        for k in 10..20 {
            m.integrate_laser(&scan_from(&corridor(), &drifted, k), &robot());
        }
        m
    }

    #[test]
    fn a_wall_seen_again_from_a_drifted_pose_is_not_held() {
        // Beside walls m_f holds (`clear_m`): drawn at once, as before.
        let m = seen_from_a_drifted_pose(MapperConfig::default());
        assert_eq!(m.stats().beams_held, 0, "{:?}", m.stats());
        // With no clearance asked, the same hits are held.
        let mut c = MapperConfig::default();
        c.moving.clear_m = 0.0;
        let m = seen_from_a_drifted_pose(c);
        assert!(m.stats().beams_held > 0, "{:?}", m.stats());
    }

    #[test]
    fn beams_on_news_add_their_free_part_only() {
        let mut c = MapperConfig::default();
        c.moving.free_nats = 0.0;
        let world = with_person_at(|_| 5.0)(0);
        let sc = scan(&world, 0);
        let news: Vec<bool> = (0..sc.ranges_m.len()).map(|_| true).collect();
        let mut flagged = Mapper::new(c.clone());
        flagged.integrate_laser_news(&sc, &robot(), &news);
        let mut plain = Mapper::new(c);
        plain.integrate_laser(&sc, &robot());
        for g in [flagged.laser_map(), flagged.fused_map()] {
            assert_eq!(occupied_near(g, 4.8), 0, "no obstacle from news");
            // The free space before the person is there all the same.
            assert_eq!(g.occupancy(g.cell_of(3.0, 1.5)), Occupancy::Free);
        }
        assert!(occupied_near(plain.laser_map(), 4.8) > 0);
        assert!(occupied_near(plain.fused_map(), 4.8) > 0);
        assert!(flagged.stats().beams_news > 0);
    }

    #[test]
    fn a_clock_that_goes_back_decides_what_is_held() {
        let mut m = run(MapperConfig::default(), 2, with_person_at(|_| 5.0));
        assert!(!m.held.is_empty());
        // A scan stamped before the held ones: they are drawn free only.
        m.integrate_laser(&scan(&corridor(), 0), &robot());
        assert!(m.held.is_empty());
        assert_eq!(occupied_near(m.fused_map(), 4.8), 0);
    }
}
