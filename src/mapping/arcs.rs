//! Sonar arcs resolved against each other by the sonar's forward model, for
//! m_f ([`super::FusionParams::sonar_arcs`], `docs/mapping.md`, "Sonar in
//! m_f").
//!
//! Owns a bounded store of what recent sonar readings said (filed by where
//! they were taken, so an arc is tested only against readings that can
//! reach it) and the cells each accepted reading's arc put obstacle
//! evidence on. A reading says two
//! things: the nearest thing that echoed lies somewhere on its arc, and
//! nothing that would echo lies nearer inside its cone. The second part
//! decides the first: a cell of reading A's arc that lies inside reading
//! B's cone clearly nearer than B's range would have echoed to B, had it
//! been a surface facing B, so it is not what A heard. "Facing B" is what
//! a sonar cannot promise (smooth surfaces glance sound off), so only a B
//! that looks at the cell from nearly A's direction counts: a surface A
//! heard near its normal is then near its normal for B too.
//!
//! Both orders are resolved: cells of a new arc that stored readings
//! already contradict get no obstacle evidence, and a new reading takes
//! the sonar's evidence back off the live cells of stored arcs it
//! contradicts. It never writes m_l, and never lowers a cell m_l holds
//! occupied. No I/O, no clock.

use super::grid::{CellIndex, GridWriter, Occupancy, OccupancyGrid};
use super::raywalk::Cone;
use super::sensor_model::{ReadingModel, SensorModelParams};
use crate::hal::sample::{Pose2, SonarReading, SonarStatus};

/// Two readings of one sonar whose axes lie within this of each other
/// count as taken in the same direction, radians (half a degree).
const SAME_AXIS_RAD: f64 = std::f64::consts::PI / 360.0;

/// The sonar indices a reading may carry (`SonarReading::index` is a `u8`).
const INDICES: usize = 256;

/// Side of the squares the stored readings are filed in by where they
/// were taken, metres: an arc is tested only against readings filed within
/// reach of it, however many the store holds.
const BUCKET_M: f64 = 2.0;

/// Within a square, readings are filed again by the direction of their
/// axis, in this many sectors: an arc is tested only against readings
/// that look its way (a reading contradicts a cell only inside its own
/// cone, seen from within [`ArcParams::cos_within`] of the arc's line of
/// sight, which lies inside the arc's cone).
const SECTORS: usize = 12;

/// Width of a sector, radians.
const SECTOR_RAD: f64 = std::f64::consts::TAU / SECTORS as f64;

/// The sector an axis at angle `theta_rad` is filed in (any real angle).
fn sector_at(theta_rad: f64) -> usize {
    // `as` saturates a non-finite angle into some sector; rem_euclid
    // wraps every other.
    (((theta_rad + std::f64::consts::PI) / SECTOR_RAD).floor() as i64).rem_euclid(SECTORS as i64)
        as usize
}

/// The sector of a unit axis.
fn sector_of(axis: (f64, f64)) -> usize {
    sector_at(axis.1.atan2(axis.0))
}

/// The slots of the readings taken in one square, by sector.
#[derive(Clone, Debug, Default)]
struct Square {
    by_sector: [std::collections::VecDeque<usize>; SECTORS],
}

impl Square {
    fn is_empty(&self) -> bool {
        self.by_sector.iter().all(|v| v.is_empty())
    }
}

/// The square a reading taken at `p` is filed in.
fn bucket_of(p: (f64, f64)) -> (i32, i32) {
    // `as` saturates: a far-off (or non-finite) apex lands in an edge square.
    (
        (p.0 / BUCKET_M).floor() as i32,
        (p.1 / BUCKET_M).floor() as i32,
    )
}

/// Settings of the store, from [`super::FusionParams`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct ArcParams {
    /// A cell contradicts a reading when it lies this many σ_r(z) nearer
    /// than the reading's range.
    pub contradict_sigmas: f64,
    /// cos of the largest angle, at the cell, between the two readings'
    /// lines of sight for one to contradict the other's arc.
    pub cos_within: f64,
    /// Whether a reading with no echo contradicts (nothing echoed within
    /// its window).
    pub no_echo: bool,
    /// Half-angle of the part of a cone that contradicts, radians.
    pub half_rad: f64,
    /// Readings kept.
    pub max_heard: usize,
    /// Arcs kept.
    pub max_arcs: usize,
}

/// What one reading says is not there: no surface facing it inside its
/// cone nearer than `reach_m`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Heard {
    apex: (f64, f64),
    /// Unit vector along the cone's axis.
    axis: (f64, f64),
    /// cos and sin of [`ArcParams::half_rad`].
    cos_half: f64,
    sin_half: f64,
    range_m: f64,
    reach_m: f64,
    index: u8,
}

impl Heard {
    /// What `reading`, taken by a sonar at `sensor` (its pose in the map),
    /// says is not there; `None` for a reading that says nothing usable
    /// (no echo when those do not count, a bad range, a reach of nothing).
    pub(crate) fn new(
        params: &ArcParams,
        sonar: &SensorModelParams,
        reading: &SonarReading,
        sensor: &Pose2,
    ) -> Option<Heard> {
        let z = f64::from(reading.range_m);
        if !z.is_finite() || z <= 0.0 {
            return None;
        }
        if reading.status == SonarStatus::NoEcho && !params.no_echo {
            return None;
        }
        let reach_m = z - params.contradict_sigmas * sonar.sigma_r_at(z);
        let half_rad = params
            .half_rad
            .min(sonar.cone_half_angle_deg.to_radians())
            .clamp(0.0, 1.5);
        if reach_m <= 0.0 || half_rad <= 0.0 || !sensor.x_m.is_finite() || !sensor.y_m.is_finite() {
            return None;
        }
        let (s, c) = sensor.theta_rad.sin_cos();
        Some(Heard {
            apex: (sensor.x_m, sensor.y_m),
            axis: (c, s),
            cos_half: half_rad.cos(),
            sin_half: half_rad.sin(),
            range_m: z,
            reach_m,
            index: reading.index,
        })
    }

    /// True when this reading contradicts a surface at `p` heard from
    /// `from`: `p` inside its cone nearer than its reach, seen from nearly
    /// `from`'s direction (`cos_within`).
    #[inline]
    fn contradicts(&self, p: (f64, f64), from: (f64, f64), cos_within: f64) -> bool {
        let (vx, vy) = (p.0 - self.apex.0, p.1 - self.apex.1);
        let d_sq = vx * vx + vy * vy;
        if d_sq >= self.reach_m * self.reach_m {
            return false;
        }
        let along = vx * self.axis.0 + vy * self.axis.1;
        if along <= 0.0 || along * along < self.cos_half * self.cos_half * d_sq {
            return false;
        }
        let (ux, uy) = (p.0 - from.0, p.1 - from.1);
        let u_sq = ux * ux + uy * uy;
        let dot = ux * vx + uy * vy;
        dot > 0.0 && dot * dot >= cos_within * cos_within * u_sq * d_sq
    }

    /// True when this reading's contradicting part (its cone out to its
    /// reach) may come within `r` of `c` (a test that may say yes where
    /// it does not: within `r` of both edges' half-planes and of the
    /// disc).
    #[inline]
    fn may_reach(&self, c: (f64, f64), r: f64) -> bool {
        let (wx, wy) = (c.0 - self.apex.0, c.1 - self.apex.1);
        let far = self.reach_m + r;
        if wx * wx + wy * wy >= far * far {
            return false;
        }
        // Distances of `c` beyond the two edges (outward positive): the
        // edge at ±half has the outward normal (∓sin, ±cos) rotated by the
        // axis; along·sin(h) and across·cos(h) give both.
        let along = wx * self.axis.0 + wy * self.axis.1;
        let across = wy * self.axis.0 - wx * self.axis.1;
        across.abs() * self.cos_half - along * self.sin_half <= r
    }
}

/// Readings of one sonar taken within one square of this side, metres,
/// along axes within one [`PLACE_AXIS_RAD`] sector, whose ranges agree,
/// are stored once: their cones cover nearly the same cells, and a robot
/// that stays in a room for minutes would otherwise fill the store with
/// readings that every arc there is tested against.
const PLACE_M: f64 = 0.25;

/// See [`PLACE_M`], radians (5°).
const PLACE_AXIS_RAD: f64 = std::f64::consts::PI / 36.0;

/// A sonar's index, and the square and sector of where and in which
/// direction it looked ([`PLACE_M`]).
type PlaceKey = (u8, i32, i32, i32);

fn place_key(h: &Heard) -> PlaceKey {
    let q = |v: f64, step: f64| (v / step).floor() as i32;
    (
        h.index,
        q(h.apex.0, PLACE_M),
        q(h.apex.1, PLACE_M),
        q(h.axis.1.atan2(h.axis.0), PLACE_AXIS_RAD),
    )
}

/// True when two readings were taken from within a centimetre of each
/// other along axes within [`SAME_AXIS_RAD`].
fn same_place(a: (f64, f64), a_axis: (f64, f64), b: (f64, f64), b_axis: (f64, f64)) -> bool {
    let (dx, dy) = (a.0 - b.0, a.1 - b.1);
    dx * dx + dy * dy < 1e-4 && a_axis.0 * b_axis.0 + a_axis.1 * b_axis.1 > SAME_AXIS_RAD.cos()
}

/// The live cells of one accepted reading's arc (those that took its
/// obstacle evidence and no reading contradicted since).
#[derive(Clone, Debug)]
struct Arc {
    apex: (f64, f64),
    /// Unit vector along the reading's axis, and its sonar's index.
    axis: (f64, f64),
    index: u8,
    /// A disc holding every cell of the arc.
    centre: (f64, f64),
    radius_m: f64,
    /// The reading's range, and the ranges its band of obstacle evidence
    /// spans (where the free part ends, where the reading stops).
    z_m: f64,
    band_m: (f64, f64),
    cells: Vec<CellIndex>,
    /// cos of the widest angle between the axis and the line of sight
    /// from the apex to a cell's centre (−1 for a cell at the apex).
    spread_cos: f64,
    /// A reading whose axis makes a cosine below this with the arc's
    /// cannot contradict any of its cells (set when the arc is stored).
    axis_cos: f64,
}

impl Arc {
    /// Widens [`Arc::spread_cos`] to hold cell centre `p`.
    fn spread_to(&mut self, p: (f64, f64)) {
        let (ux, uy) = (p.0 - self.apex.0, p.1 - self.apex.1);
        let n = ux.hypot(uy);
        let cos = if n > 0.0 {
            ((ux * self.axis.0 + uy * self.axis.1) / n).clamp(-1.0, 1.0)
        } else {
            -1.0
        };
        self.spread_cos = self.spread_cos.min(cos);
    }
}

/// The arc being written ([`ArcStore::begin`] … [`ArcStore::end`]).
#[derive(Clone, Debug, Default)]
struct Open {
    arc: Option<Arc>,
    /// Indices into `heard` of the readings that may contradict it.
    against: Vec<usize>,
}

/// The bounded store of readings and arcs.
#[derive(Clone, Debug)]
pub(crate) struct ArcStore {
    params: ArcParams,
    /// A ring of the latest readings, `next` the slot the next one takes.
    heard: Vec<Heard>,
    next: usize,
    /// Per sonar index, the slot of its latest reading.
    last: Vec<Option<usize>>,
    /// The slots of `heard` by the square their reading was taken in
    /// ([`BUCKET_M`]) and its axis's sector ([`SECTORS`]); empty squares
    /// are removed.
    buckets: std::collections::HashMap<(i32, i32), Square>,
    /// The longest reach of any reading stored so far, metres.
    reach_m: f64,
    /// The latest stored reading per sonar and place ([`place_key`]).
    places: std::collections::HashMap<PlaceKey, usize>,
    arcs: std::collections::VecDeque<Arc>,
    open: Open,
    cell_m: f64,
}

impl ArcStore {
    pub(crate) fn new(params: ArcParams, cell_m: f64) -> ArcStore {
        ArcStore {
            params,
            heard: Vec::new(),
            next: 0,
            last: vec![None; INDICES],
            buckets: std::collections::HashMap::new(),
            reach_m: 0.0,
            places: std::collections::HashMap::new(),
            arcs: std::collections::VecDeque::new(),
            open: Open::default(),
            cell_m,
        }
    }

    /// Starts the arc of a reading about to put obstacle evidence on the
    /// cells of `cone` by `model`: picks the stored readings that may
    /// contradict some of it.
    pub(crate) fn begin(&mut self, cone: &Cone, model: &ReadingModel, index: u8) {
        let apex = (cone.apex_x_m, cone.apex_y_m);
        let (s, c) = cone.axis_rad.sin_cos();
        let z = model.z_m();
        let centre = (apex.0 + z * c, apex.1 + z * s);
        let cos_h = cone.half_angle_rad.cos();
        // The farthest a cell of the arc (centre between the free part's
        // end and the reach, inside the half-angle) lies from `centre`,
        // plus half a cell diagonal.
        let far = |rho: f64| (rho * rho + z * z - 2.0 * rho * z * cos_h).max(0.0).sqrt();
        let radius_m = far(model.free_end_m().max(0.0)).max(far(model.reach_m())) + self.cell_m;
        self.open.against.clear();
        // A reading looks at some cell of the arc from within the allowed
        // angle of the arc's own line of sight only if it looks at the
        // centre from within that angle plus how much the lines of sight
        // to the disc's cells can turn, seen from either apex.
        let within = self.params.cos_within.clamp(-1.0, 1.0).acos();
        let (ax, ay) = (centre.0 - apex.0, centre.1 - apex.1);
        let dist_a = ax.hypot(ay);
        // The bound on the angle at the centre between the two apexes is
        // `alpha + beta`: the allowed angle plus the turn seen from this
        // apex (`alpha`), plus the turn seen from the stored reading's
        // (`beta` = asin(radius / its distance)). Compared by cosines
        // (cos(alpha + beta) from alpha's and beta's sines and cosines),
        // with a margin that only ever keeps a reading.
        let alpha = within
            + if dist_a > radius_m {
                (radius_m / dist_a).asin()
            } else {
                std::f64::consts::PI
            };
        let (sin_alpha, cos_alpha) = alpha.sin_cos();
        const KEEP_MARGIN: f64 = 1e-9;
        // A stored reading contradicts a cell of the arc only inside its
        // own cone (at most [`ArcParams::half_rad`] off its axis), from
        // within `within` of the arc's line of sight to the cell, which
        // lies inside this cone: its axis is within the sum of the three
        // of this one's (plus a degree for rounding at the cone's edge).
        let axis_rad = within
            + self.params.half_rad.clamp(0.0, 1.5)
            + cone.half_angle_rad.clamp(0.0, 89.0_f64.to_radians())
            + 1.0_f64.to_radians();
        let (sectors, cos_axis) = if axis_rad < std::f64::consts::PI {
            // One more sector each side: where an angle falls on a sector
            // boundary, rounding may file it either side.
            let k0 = (((cone.axis_rad - axis_rad + std::f64::consts::PI) / SECTOR_RAD).floor()
                as i64)
                - 1;
            let k1 = (((cone.axis_rad + axis_rad + std::f64::consts::PI) / SECTOR_RAD).floor()
                as i64)
                + 1;
            let mut on = [false; SECTORS];
            if k1 - k0 + 1 >= SECTORS as i64 {
                on = [true; SECTORS];
            } else {
                for k in k0..=k1 {
                    on[k.rem_euclid(SECTORS as i64) as usize] = true;
                }
            }
            (on, axis_rad.cos())
        } else {
            ([true; SECTORS], -2.0)
        };
        // Only readings taken within the longest reach of the disc can
        // reach it.
        let span = self.reach_m + radius_m;
        let (lo, hi) = (
            bucket_of((centre.0 - span, centre.1 - span)),
            bucket_of((centre.0 + span, centre.1 + span)),
        );
        let slots = (lo.0..=hi.0)
            .flat_map(|bx| (lo.1..=hi.1).map(move |by| (bx, by)))
            .filter_map(|b| self.buckets.get(&b))
            .flat_map(|sq| {
                sq.by_sector
                    .iter()
                    .zip(sectors)
                    .filter(|(_, on)| *on)
                    .flat_map(|(v, _)| v)
            });
        for &k in slots {
            let Some(h) = self.heard.get(k) else {
                continue;
            };
            if h.axis.0 * c + h.axis.1 * s < cos_axis - KEEP_MARGIN {
                continue;
            }
            if !h.may_reach(centre, radius_m) {
                continue;
            }
            if alpha < std::f64::consts::PI {
                let (bx, by) = (centre.0 - h.apex.0, centre.1 - h.apex.1);
                let dist_b_sq = bx * bx + by * by;
                if dist_b_sq > radius_m * radius_m {
                    let dist_b = dist_b_sq.sqrt();
                    let sin_beta = radius_m / dist_b;
                    let cos_beta = (1.0 - sin_beta * sin_beta).max(0.0).sqrt();
                    // alpha + beta < π exactly when its sine is positive
                    // (alpha < π, beta ≤ π/2).
                    let sin_bound = sin_alpha * cos_beta + cos_alpha * sin_beta;
                    let cos_bound = cos_alpha * cos_beta - sin_alpha * sin_beta;
                    if sin_bound > KEEP_MARGIN {
                        // The angle exceeds the bound when its cosine is
                        // below the bound's.
                        let dot = ax * bx + ay * by;
                        if dot < (cos_bound - KEEP_MARGIN) * dist_a * dist_b {
                            continue;
                        }
                    }
                }
            }
            self.open.against.push(k);
        }
        self.open.arc = Some(Arc {
            apex,
            axis: (c, s),
            index,
            centre,
            radius_m,
            z_m: z,
            band_m: (model.free_end_m().max(0.0), model.reach_m()),
            cells: Vec::new(),
            spread_cos: 1.0,
            axis_cos: -2.0,
        });
    }

    /// True when cell `c` of the open arc may take obstacle evidence: no
    /// stored reading contradicts it. Without an open arc, every cell may.
    pub(crate) fn allows(&self, c: CellIndex) -> bool {
        let Some(arc) = &self.open.arc else {
            return true;
        };
        let p = self.centre_of(c);
        let cw = self.params.cos_within;
        !self.open.against.iter().any(|&k| {
            self.heard
                .get(k)
                .is_some_and(|h| h.contradicts(p, arc.apex, cw))
        })
    }

    /// Records that cell `c` took the open arc's obstacle evidence.
    pub(crate) fn took(&mut self, c: CellIndex) {
        let p = self.centre_of(c);
        if let Some(arc) = &mut self.open.arc {
            arc.cells.push(c);
            arc.spread_to(p);
        }
    }

    /// [`Arc::axis_cos`] for an arc of spread `spread_cos`: a reading
    /// contradicts a cell only inside its own cone (at most
    /// [`ArcParams::half_rad`] off its axis), seen from within the allowed
    /// angle of the arc's line of sight to the cell, which is within the
    /// spread of the arc's axis; with a margin for rounding.
    fn axis_cos_for(params: &ArcParams, spread_cos: f64) -> f64 {
        let within = params.cos_within.clamp(-1.0, 1.0).acos();
        let bound =
            within + params.half_rad.clamp(0.0, 1.5) + spread_cos.clamp(-1.0, 1.0).acos() + 1e-6;
        if bound < std::f64::consts::PI {
            bound.cos()
        } else {
            -2.0
        }
    }

    /// Closes the open arc and stores it (an arc with no cell is dropped):
    /// merged into a stored arc of the same sonar from the same place whose
    /// band holds its range (a robot standing still hears one surface again
    /// and again), else as a new one. An echo from elsewhere in the cone
    /// (a person walking through it, a nearer edge) is another arc: merged,
    /// one arc's disc would grow to the whole cone and every later reading
    /// near it would test all its cells.
    pub(crate) fn end(&mut self) {
        self.open.against.clear();
        let Some(mut arc) = self.open.arc.take() else {
            return;
        };
        if arc.cells.is_empty() {
            return;
        }
        let cell_m = self.cell_m;
        let centre_of = |c: &CellIndex| {
            (
                (f64::from(c.ix) + 0.5) * cell_m,
                (f64::from(c.iy) + 0.5) * cell_m,
            )
        };
        let same = self.arcs.iter_mut().find(|a| {
            a.index == arc.index
                && same_place(a.apex, a.axis, arc.apex, arc.axis)
                && (a.band_m.0..=a.band_m.1).contains(&arc.z_m)
        });
        if let Some(old) = same {
            // The new cells as seen from the stored arc's apex.
            for c in &arc.cells {
                old.spread_to(centre_of(c));
            }
            old.cells.extend_from_slice(&arc.cells);
            old.cells.sort_unstable();
            old.cells.dedup();
            // A disc round the new centre that holds both discs.
            let shift = (old.centre.0 - arc.centre.0).hypot(old.centre.1 - arc.centre.1);
            old.radius_m = arc.radius_m.max(old.radius_m + shift);
            old.centre = arc.centre;
            let spread = old.spread_cos;
            old.axis_cos = Self::axis_cos_for(&self.params, spread);
            return;
        }
        arc.axis_cos = Self::axis_cos_for(&self.params, arc.spread_cos);
        if self.arcs.len() >= self.params.max_arcs.max(1) {
            self.arcs.pop_front();
        }
        self.arcs.push_back(arc);
    }

    /// What reading `h` says about the stored arcs: each live cell it
    /// contradicts loses the sonar's evidence in m_f (down to what m_l
    /// holds there, at most unknown; never a cell m_l holds occupied) and
    /// leaves its arc. Then `h` is stored. Returns the cells lowered.
    pub(crate) fn heard(
        &mut self,
        h: Heard,
        fused: &mut OccupancyGrid,
        laser: &OccupancyGrid,
    ) -> u64 {
        let mut lowered = 0;
        let cw = self.params.cos_within;
        let cell_m = self.cell_m;
        let centre_of = |c: CellIndex| {
            (
                (f64::from(c.ix) + 0.5) * cell_m,
                (f64::from(c.iy) + 0.5) * cell_m,
            )
        };
        let mut mf = GridWriter::new(fused);
        for arc in &mut self.arcs {
            if h.axis.0 * arc.axis.0 + h.axis.1 * arc.axis.1 < arc.axis_cos {
                continue;
            }
            if !h.may_reach(arc.centre, arc.radius_m) {
                continue;
            }
            let from = arc.apex;
            arc.cells.retain(|&c| {
                if !h.contradicts(centre_of(c), from, cw) {
                    return true;
                }
                if laser.occupancy(c) != Occupancy::Occupied {
                    let f = mf.get(c);
                    let target = f.min(i32::from(laser.units(c)).max(0));
                    if target < f {
                        mf.add(c, (target - f).max(i32::from(i16::MIN)) as i16);
                        lowered += 1;
                    }
                }
                false
            });
        }
        self.arcs.retain(|a| !a.cells.is_empty());
        self.store(h);
        lowered
    }

    /// Stores `h`: in place of a stored reading of the same sonar taken
    /// from the same place (its latest, or the one filed at that place)
    /// with a range that agrees within the contradiction margin (keeping
    /// the shorter: repeated noisy readings must not contradict more than
    /// one does, and a robot that passes one spot again and again must not
    /// fill the store with it), else in the ring's next slot.
    fn store(&mut self, h: Heard) {
        let cap = self.params.max_heard.max(1);
        let latest = self.last.get(usize::from(h.index)).copied().flatten();
        let key = place_key(&h);
        let filed = self.places.get(&key).copied();
        if latest.is_some_and(|k| self.absorb(k, &h, true))
            || filed.is_some_and(|k| self.absorb(k, &h, false))
        {
            return;
        }
        let slot = if self.heard.len() < cap {
            self.heard.push(h);
            self.heard.len() - 1
        } else {
            let slot = self.next % cap;
            if let Some(old) = self.heard.get(slot) {
                let i = usize::from(old.index);
                if self.last.get(i).copied().flatten() == Some(slot) {
                    self.last[i] = None;
                }
                let old_key = place_key(old);
                if self.places.get(&old_key) == Some(&slot) {
                    self.places.remove(&old_key);
                }
                let from = (bucket_of(old.apex), sector_of(old.axis));
                self.unfile(from, slot);
            }
            self.heard[slot] = h;
            slot
        };
        self.file((bucket_of(h.apex), sector_of(h.axis)), slot);
        self.places.insert(key, slot);
        self.reach_m = self.reach_m.max(h.reach_m);
        self.next = (slot + 1) % cap;
        if let Some(l) = self.last.get_mut(usize::from(h.index)) {
            *l = Some(slot);
        }
    }

    /// True when the reading in slot `k` already says what `h` says: the
    /// same sonar, ranges within the contradiction margin, and (`near`)
    /// from the same place within a centimetre and half a degree, or else
    /// filed at the same [`place_key`]. It then keeps the shorter of the
    /// two.
    fn absorb(&mut self, k: usize, h: &Heard, near: bool) -> bool {
        let Some(old) = self.heard.get_mut(k) else {
            return false;
        };
        let margin = h.range_m - h.reach_m;
        let place = if near {
            same_place(old.apex, old.axis, h.apex, h.axis)
        } else {
            place_key(old) == place_key(h)
        };
        if old.index != h.index || !place || (old.range_m - h.range_m).abs() > margin {
            return false;
        }
        if h.range_m < old.range_m {
            let (from, to) = (
                (bucket_of(old.apex), sector_of(old.axis)),
                (bucket_of(h.apex), sector_of(h.axis)),
            );
            let (old_key, key) = (place_key(old), place_key(h));
            *old = *h;
            if from != to {
                self.unfile(from, k);
                self.file(to, k);
            }
            if old_key != key {
                if self.places.get(&old_key) == Some(&k) {
                    self.places.remove(&old_key);
                }
                self.places.insert(key, k);
            }
        }
        true
    }

    /// Files `slot` under square and sector `at`.
    fn file(&mut self, at: ((i32, i32), usize), slot: usize) {
        if let Some(v) = self
            .buckets
            .entry(at.0)
            .or_default()
            .by_sector
            .get_mut(at.1)
        {
            v.push_back(slot);
        }
    }

    /// Takes `slot` out of the list of square and sector `at` (the ring
    /// overwrites its oldest slot, which a list holds first).
    fn unfile(&mut self, at: ((i32, i32), usize), slot: usize) {
        if let Some(sq) = self.buckets.get_mut(&at.0) {
            if let Some(v) = sq.by_sector.get_mut(at.1) {
                if v.front() == Some(&slot) {
                    v.pop_front();
                } else if let Some(i) = v.iter().position(|&x| x == slot) {
                    v.remove(i);
                }
            }
            if sq.is_empty() {
                self.buckets.remove(&at.0);
            }
        }
    }

    pub(crate) fn params(&self) -> &ArcParams {
        &self.params
    }

    fn centre_of(&self, c: CellIndex) -> (f64, f64) {
        (
            (f64::from(c.ix) + 0.5) * self.cell_m,
            (f64::from(c.iy) + 0.5) * self.cell_m,
        )
    }

    /// Readings and arcs stored, and live arc cells (for tests and logs).
    #[cfg(test)]
    pub(crate) fn sizes(&self) -> (usize, usize, usize) {
        let cells = self.arcs.iter().map(|a| a.cells.len()).sum();
        (self.heard.len(), self.arcs.len(), cells)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::sample::Stamp;

    fn params() -> ArcParams {
        ArcParams {
            contradict_sigmas: 3.0,
            cos_within: 30f64.to_radians().cos(),
            no_echo: true,
            half_rad: 12f64.to_radians(),
            max_heard: 8,
            max_arcs: 4,
        }
    }

    fn reading(index: u8, range_m: f32, status: SonarStatus) -> SonarReading {
        SonarReading {
            stamp: Stamp::ZERO,
            index,
            mount: Pose2::new(0.0, 0.0, 0.0),
            range_m,
            status,
        }
    }

    fn heard(at: Pose2, range_m: f32, status: SonarStatus) -> Heard {
        Heard::new(
            &params(),
            &SensorModelParams::sonar(),
            &reading(0, range_m, status),
            &at,
        )
        .expect("a usable reading")
    }

    #[test]
    fn a_reading_contradicts_only_what_it_would_have_heard() {
        // A sonar at the origin looking along +x reads 3 m (σ_r 0.055 m,
        // so its reach is 2.835 m); an arc heard from (0, -0.5).
        let h = heard(Pose2::new(0.0, 0.0, 0.0), 3.0, SonarStatus::Echo);
        let from = (0.0, -0.5);
        let cw = params().cos_within;
        assert!(h.contradicts((2.0, 0.0), from, cw), "inside, nearer");
        assert!(!h.contradicts((2.9, 0.0), from, cw), "within the margin");
        // 14° off the axis: outside the inner 12°.
        let a = 14f64.to_radians();
        assert!(!h.contradicts((2.0 * a.cos(), 2.0 * a.sin()), (0.0, 0.0), cw));
        // Looked at from 90° away: the surface need not face this sonar.
        assert!(!h.contradicts((2.0, 0.0), (2.0, -2.0), cw));
        // Behind the sonar.
        assert!(!h.contradicts((-2.0, 0.0), (-2.0, -0.5), cw));
        // No echo: nothing within its window.
        let n = heard(Pose2::new(0.0, 0.0, 0.0), 5.0, SonarStatus::NoEcho);
        assert!(n.contradicts((4.5, 0.0), (0.0, 0.3), cw));
        let mut p = params();
        p.no_echo = false;
        let r = reading(0, 5.0, SonarStatus::NoEcho);
        let none = Heard::new(&p, &SensorModelParams::sonar(), &r, &Pose2::default());
        assert_eq!(none, None, "no-echo readings switched off");
    }

    /// Opens, fills with `cells` and closes the arc of a 15° reading of
    /// `z` m taken at the origin along +x.
    fn arc(store: &mut ArcStore, z: f64, cells: &[(i32, i32)]) {
        let sonar = SensorModelParams::sonar();
        let (_, model) = crate::mapping::update::reading_model(&sonar, 0.05, z, f64::INFINITY);
        let model = model.expect("a usable reading");
        let cone = crate::mapping::update::sonar_cone(&sonar, (0.0, 0.0), 0.0, &model);
        store.begin(&cone, &model, 3);
        for &(ix, iy) in cells {
            store.took(CellIndex { ix, iy });
        }
        store.end();
    }

    #[test]
    fn arcs_from_one_place_merge_only_when_they_heard_the_same_range() {
        let mut store = ArcStore::new(params(), 0.05);
        arc(&mut store, 2.0, &[(40, 0), (40, 1)]);
        // The same echo again, by its noise: one arc.
        arc(&mut store, 2.02, &[(40, 0), (40, -1)]);
        assert_eq!(store.sizes(), (0, 1, 3));
        // Something nearer in the same cone: an arc of its own, so the
        // first keeps its small disc.
        arc(&mut store, 1.0, &[(20, 0)]);
        assert_eq!(store.sizes(), (0, 2, 4));
        let radii: Vec<f64> = store.arcs.iter().map(|a| a.radius_m).collect();
        assert!(radii.iter().all(|&r| r < 0.7), "{radii:?}");
    }

    #[test]
    fn every_stored_reading_is_filed_once_by_where_it_was_taken() {
        let mut store = ArcStore::new(params(), 0.05);
        let grid = crate::mapping::GridParams::default();
        let (mut f, l) = (OccupancyGrid::new(&grid), OccupancyGrid::new(&grid));
        // A walk to and fro across several squares, past the ring's size,
        // with readings repeated in place (stored once, some nearer).
        for k in 0..40 {
            let x = -3.0 + 0.37 * f64::from(k % 17);
            // Nearer each time and across a square's edge (y = 2).
            for (z, y) in [(3.0, 1.997), (2.99, 1.999), (2.98, 2.001)] {
                store.heard(
                    heard(Pose2::new(x, y, 0.3), z, SonarStatus::Echo),
                    &mut f,
                    &l,
                );
            }
            let mut filed: Vec<usize> = store
                .buckets
                .values()
                .flat_map(|sq| sq.by_sector.iter().flatten())
                .copied()
                .collect();
            filed.sort_unstable();
            let all: Vec<usize> = (0..store.heard.len()).collect();
            assert_eq!(filed, all, "after reading {k}");
            for (b, sq) in &store.buckets {
                for (sector, slots) in sq.by_sector.iter().enumerate() {
                    assert!(slots.iter().all(|&s| bucket_of(store.heard[s].apex) == *b
                        && sector_of(store.heard[s].axis) == sector));
                }
            }
            for (key, &s) in &store.places {
                assert_eq!(place_key(&store.heard[s]), *key, "after reading {k}");
            }
        }
    }

    #[test]
    fn repeated_readings_from_one_place_are_stored_once() {
        let mut store = ArcStore::new(params(), 0.05);
        let grid = crate::mapping::GridParams::default();
        let (mut f, l) = (OccupancyGrid::new(&grid), OccupancyGrid::new(&grid));
        for k in 0..20 {
            let z = 3.0 + 0.01 * (k % 3) as f32;
            store.heard(
                heard(Pose2::new(1.0, 1.0, 0.3), z, SonarStatus::Echo),
                &mut f,
                &l,
            );
        }
        assert_eq!(store.sizes().0, 1, "one place, one reading");
        // A robot passing two spots by turns: each stored once, though the
        // sonar's latest reading is always from the other spot.
        for k in 0..20 {
            let at = Pose2::new(2.0 + f64::from(k % 2), 1.0, 0.3);
            store.heard(heard(at, 3.0, SonarStatus::Echo), &mut f, &l);
        }
        assert_eq!(store.sizes().0, 3, "two more places, two more readings");
        for k in 0..20 {
            let at = Pose2::new(1.0 + 0.1 * f64::from(k), 1.0, 0.3);
            store.heard(heard(at, 3.0, SonarStatus::Echo), &mut f, &l);
        }
        assert_eq!(store.sizes().0, 8, "bounded by max_heard");
    }
}
