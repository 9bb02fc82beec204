//! State files: what a generation holds besides its pictures so that
//! `--resume` continues losslessly (docs/outputs.md, "State files").
//!
//! Owns two binary formats and their checks. `maps.state` holds both
//! grids' log-odds exactly (every allocated tile's `i16` values, as
//! `crate::mapping::grid` stores them), where the PGM keeps only each
//! cell's class. `graph.state` holds loop closure's pose graph
//! ([`GraphState`]: the nodes' inputs and scans, the kept sweeps, the
//! latest solution with every edge and its information, the counts, the
//! node of each scan).
//!
//! Both files are framed alike, little-endian:
//!
//! | bytes | what |
//! |---|---|
//! | 8 | magic: `FUSEMAPM` (maps) or `FUSEMAPG` (graph) |
//! | 4 | format version (1) |
//! | 4 | zero |
//! | n | payload |
//! | 8 | n |
//! | 4 | CRC-32 (IEEE 802.3, as zlib's `crc32`) of the payload |
//! | 4 | `FMND` |
//!
//! The length and checksum come last so the file is written in one pass
//! (atomically, fsync'd, through [`crate::io::atomic`]); a torn file lacks
//! the trailer, a damaged one fails the checksum, and either is refused
//! with a message saying which and the numbers. Every count in a payload
//! is checked against the bytes left before anything is allocated for it,
//! so no file, however made, asks for more memory than its own size.
//! Never decides what a refused file means (the resume falls back to the
//! PGM picture: [`crate::io::checkpoint::read`]).

use std::fs;
use std::io::{self, Write};
use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, ensure, Context};
use nalgebra::Matrix3;

use crate::graph::{Edge, EdgeKind};
use crate::hal::sample::{
    BeamStatus, LaserScan, Pose2, SonarReading, SonarStatus, SonarSweep, Stamp,
};
use crate::io::atomic::write_atomic_with;
use crate::loops::{GraphState, KeptSweep, LoopStats, NodeInput, Solution};
use crate::mapping::grid::{TILE_CELLS, TILE_SIDE, UNITS_PER_NAT};
use crate::mapping::OccupancyGrid;

/// A generation's exact maps.
pub const MAPS_STATE: &str = "maps.state";
/// A generation's pose graph (with loop closure).
pub const GRAPH_STATE: &str = "graph.state";

const MAPS_MAGIC: &[u8; 8] = b"FUSEMAPM";
const GRAPH_MAGIC: &[u8; 8] = b"FUSEMAPG";
const END_MAGIC: &[u8; 4] = b"FMND";
const VERSION: u32 = 1;
const HEADER: usize = 16;
const TRAILER: usize = 16;

/// The largest state file read, bytes (a 1 km × 1 km map at 5 cm fully
/// known is 1.6 GB for both grids).
pub const MAX_STATE_BYTES: u64 = 4 << 30;
/// Beams per scan and readings per sweep a graph file may hold.
const MAX_BEAMS: usize = 10_000;
const MAX_READINGS: usize = 1_024;

/// The counts of [`LoopStats`] a graph file holds, in this order (a later
/// version may add to the end; a reader takes those it knows).
fn stats_counts(s: &mut LoopStats) -> [&mut u64; 16] {
    [
        &mut s.nodes,
        &mut s.submaps,
        &mut s.searches_skipped_turning,
        &mut s.loops_tried,
        &mut s.loops_accepted,
        &mut s.loops_rejected,
        &mut s.rejected_score,
        &mut s.rejected_ambiguous,
        &mut s.rejected_crossing,
        &mut s.rejected_unconfirmed,
        &mut s.rejected_refine,
        &mut s.rejected_after_solve,
        &mut s.optimisations,
        &mut s.redraws,
        &mut s.sweeps_not_kept,
        &mut s.memory_bytes,
    ]
}

/// ... and its times and distances.
fn stats_figures(s: &mut LoopStats) -> [&mut f64; 6] {
    [
        &mut s.optimisation_ms_total,
        &mut s.optimisation_ms_max,
        &mut s.optimisation_ms_last,
        &mut s.search_ms_total,
        &mut s.redraw_ms_total,
        &mut s.last_correction_m,
    ]
}

// ------------------------------------------------------------------ CRC-32

const CRC_TABLE: [u32; 256] = crc_table();

const fn crc_table() -> [u32; 256] {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

/// Continues a CRC-32 (reflected, polynomial 0x04C11DB7) over `bytes`;
/// start from 0.
pub fn crc32(crc: u32, bytes: &[u8]) -> u32 {
    let mut c = !crc;
    for &b in bytes {
        c = CRC_TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

/// A writer that counts and checksums what goes through it.
struct Summing<'a> {
    w: &'a mut dyn Write,
    crc: u32,
    len: u64,
}

impl Write for Summing<'_> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.w.write(buf)?;
        self.crc = crc32(self.crc, &buf[..n]);
        self.len += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.w.flush()
    }
}

/// Writes `path` atomically: header, the payload `fill` writes, trailer.
/// Returns the file's size.
fn write_framed(
    path: &Path,
    magic: &[u8; 8],
    fill: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<u64> {
    let mut size = 0;
    write_atomic_with(path, |w| {
        w.write_all(magic)?;
        w.write_all(&VERSION.to_le_bytes())?;
        w.write_all(&0u32.to_le_bytes())?;
        let mut s = Summing { w, crc: 0, len: 0 };
        fill(&mut s)?;
        let (crc, len) = (s.crc, s.len);
        w.write_all(&len.to_le_bytes())?;
        w.write_all(&crc.to_le_bytes())?;
        w.write_all(END_MAGIC)?;
        size = (HEADER + TRAILER) as u64 + len;
        Ok(())
    })?;
    Ok(size)
}

/// Reads `path` whole and checks its frame; the payload.
fn read_framed(path: &Path, magic: &[u8; 8]) -> anyhow::Result<Vec<u8>> {
    let meta = fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    ensure!(
        meta.len() <= MAX_STATE_BYTES,
        "{}: {} bytes, more than the {} a state file may have",
        path.display(),
        meta.len(),
        MAX_STATE_BYTES
    );
    let bytes = fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let n = bytes.len();
    ensure!(
        n >= HEADER + TRAILER,
        "{}: {n} bytes, shorter than a state file's frame ({} bytes): torn",
        path.display(),
        HEADER + TRAILER
    );
    ensure!(
        &bytes[..8] == magic,
        "{}: not a {} state file (magic {:02x?})",
        path.display(),
        String::from_utf8_lossy(magic),
        &bytes[..8]
    );
    let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    ensure!(
        version == VERSION,
        "{}: format version {version}, this build reads {VERSION}",
        path.display()
    );
    let t = &bytes[n - TRAILER..];
    ensure!(
        &t[12..16] == END_MAGIC,
        "{}: no end mark: torn (cut off while written, or truncated)",
        path.display()
    );
    let mut len8 = [0u8; 8];
    len8.copy_from_slice(&t[..8]);
    let declared = u64::from_le_bytes(len8);
    let available = (n - HEADER - TRAILER) as u64;
    ensure!(
        declared == available,
        "{}: the trailer declares {declared} payload bytes, the file holds {available}",
        path.display()
    );
    let expected = u32::from_le_bytes([t[8], t[9], t[10], t[11]]);
    let payload = &bytes[HEADER..n - TRAILER];
    let computed = crc32(0, payload);
    ensure!(
        expected == computed,
        "{}: checksum mismatch (recorded {expected:#010x}, computed {computed:#010x}): damaged",
        path.display()
    );
    let mut bytes = bytes;
    bytes.truncate(n - TRAILER);
    bytes.drain(..HEADER);
    Ok(bytes)
}

// ------------------------------------------------------------ the readers

/// Reads little-endian values off a payload, refusing to run past it.
struct Cursor<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> anyhow::Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let Some(end) = end else {
            bail!(
                "{n} bytes wanted at byte {} of a {}-byte payload",
                self.at,
                self.b.len()
            );
        };
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn left(&self) -> usize {
        self.b.len() - self.at
    }

    fn arr<const N: usize>(&mut self) -> anyhow::Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> anyhow::Result<u8> {
        Ok(self.arr::<1>()?[0])
    }
    fn u32(&mut self) -> anyhow::Result<u32> {
        Ok(u32::from_le_bytes(self.arr()?))
    }
    fn u64(&mut self) -> anyhow::Result<u64> {
        Ok(u64::from_le_bytes(self.arr()?))
    }
    fn i16(&mut self) -> anyhow::Result<i16> {
        Ok(i16::from_le_bytes(self.arr()?))
    }
    fn i32(&mut self) -> anyhow::Result<i32> {
        Ok(i32::from_le_bytes(self.arr()?))
    }
    fn i64(&mut self) -> anyhow::Result<i64> {
        Ok(i64::from_le_bytes(self.arr()?))
    }
    fn f32(&mut self) -> anyhow::Result<f32> {
        Ok(f32::from_le_bytes(self.arr()?))
    }
    fn f64(&mut self) -> anyhow::Result<f64> {
        Ok(f64::from_le_bytes(self.arr()?))
    }

    fn pose(&mut self) -> anyhow::Result<Pose2> {
        Ok(Pose2 {
            x_m: self.f64()?,
            y_m: self.f64()?,
            theta_rad: self.f64()?,
        })
    }

    fn matrix(&mut self) -> anyhow::Result<Matrix3<f64>> {
        let mut m = Matrix3::zeros();
        for v in m.iter_mut() {
            *v = self.f64()?;
        }
        Ok(m)
    }

    /// A count of records of at least `min_bytes` each, checked against
    /// the bytes left (so it never allocates beyond the file).
    fn count(&mut self, what: &str, min_bytes: usize) -> anyhow::Result<usize> {
        let n = self.u32()? as usize;
        ensure!(
            n.saturating_mul(min_bytes) <= self.left(),
            "{n} {what} of at least {min_bytes} bytes each in the {} bytes left",
            self.left()
        );
        Ok(n)
    }
}

fn put_pose(w: &mut dyn Write, p: &Pose2) -> io::Result<()> {
    for v in [p.x_m, p.y_m, p.theta_rad] {
        w.write_all(&v.to_le_bytes())?;
    }
    Ok(())
}

fn put_matrix(w: &mut dyn Write, m: &Matrix3<f64>) -> io::Result<()> {
    for v in m.iter() {
        w.write_all(&v.to_le_bytes())?;
    }
    Ok(())
}

fn put_count(w: &mut dyn Write, n: usize) -> io::Result<()> {
    let n = u32::try_from(n).map_err(|_| io::Error::other("more than 2^32 records"))?;
    w.write_all(&n.to_le_bytes())
}

// -------------------------------------------------------------- maps.state

/// One grid's tiles as a state file holds them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GridTiles {
    /// The clamp bounds of the grid that wrote them, units.
    pub clamp_units: (i16, i16),
    pub tiles: Vec<(i32, i32, Box<[i16; TILE_CELLS]>)>,
}

impl GridTiles {
    /// Sets each tile in `grid` exactly; the tiles beyond its extent are
    /// counted and left out.
    pub fn load_into(&self, grid: &mut OccupancyGrid) -> usize {
        self.tiles
            .iter()
            .filter(|(tx, ty, cells)| !grid.load_tile(*tx, *ty, cells))
            .count()
    }
}

/// Both grids, exactly.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MapsState {
    pub cell_size_m: f64,
    pub laser: GridTiles,
    pub fused: GridTiles,
}

/// Writes both grids' log-odds to `path` (every allocated tile that holds
/// anything but the prior); the file's size.
pub fn write_maps(path: &Path, laser: &OccupancyGrid, fused: &OccupancyGrid) -> io::Result<u64> {
    write_framed(path, MAPS_MAGIC, |w| {
        w.write_all(&laser.cell_size_m().to_le_bytes())?;
        w.write_all(&UNITS_PER_NAT.to_le_bytes())?;
        w.write_all(&(TILE_SIDE as u32).to_le_bytes())?;
        w.write_all(&2u32.to_le_bytes())?;
        let mut buf = vec![0u8; TILE_CELLS * 2];
        for g in [laser, fused] {
            let (lo, hi) = g.clamp_units();
            w.write_all(&(lo as i16).to_le_bytes())?;
            w.write_all(&(hi as i16).to_le_bytes())?;
            let mut n = 0usize;
            g.for_each_tile(|_, _, cells| n += usize::from(cells.iter().any(|&v| v != 0)));
            put_count(w, n)?;
            let mut result = Ok(());
            g.for_each_tile(|tx, ty, cells| {
                if result.is_err() || cells.iter().all(|&v| v == 0) {
                    return;
                }
                for (d, v) in buf.chunks_exact_mut(2).zip(cells.iter()) {
                    d.copy_from_slice(&v.to_le_bytes());
                }
                result = w
                    .write_all(&tx.to_le_bytes())
                    .and_then(|()| w.write_all(&ty.to_le_bytes()))
                    .and_then(|()| w.write_all(&buf));
            });
            result?;
        }
        Ok(())
    })
}

/// Reads a `maps.state`; errors say what is wrong with it.
pub fn read_maps(path: &Path) -> anyhow::Result<MapsState> {
    let payload = read_framed(path, MAPS_MAGIC)?;
    decode_maps(&payload).with_context(|| format!("in {}", path.display()))
}

fn decode_maps(payload: &[u8]) -> anyhow::Result<MapsState> {
    let mut c = Cursor { b: payload, at: 0 };
    let cell_size_m = c.f64()?;
    ensure!(
        cell_size_m.is_finite() && cell_size_m > 0.0,
        "cell size {cell_size_m} m"
    );
    let upn = c.f64()?;
    ensure!(
        upn == UNITS_PER_NAT,
        "{upn} units per nat, this build stores {UNITS_PER_NAT}"
    );
    let side = c.u32()?;
    ensure!(
        side as usize == TILE_SIDE,
        "tiles of {side} cells a side, this build's are {TILE_SIDE}"
    );
    let grids = c.u32()?;
    ensure!(grids == 2, "{grids} grids, not 2 (m_l and m_f)");
    let read_grid = |c: &mut Cursor<'_>| -> anyhow::Result<GridTiles> {
        let clamp_units = (c.i16()?, c.i16()?);
        let n = c.count("tiles", 8 + TILE_CELLS * 2)?;
        let mut tiles = Vec::with_capacity(n);
        for _ in 0..n {
            let (tx, ty) = (c.i32()?, c.i32()?);
            let raw = c.take(TILE_CELLS * 2)?;
            let mut cells = Box::new([0i16; TILE_CELLS]);
            for (v, b) in cells.iter_mut().zip(raw.chunks_exact(2)) {
                *v = i16::from_le_bytes([b[0], b[1]]);
            }
            tiles.push((tx, ty, cells));
        }
        Ok(GridTiles { clamp_units, tiles })
    };
    let laser = read_grid(&mut c)?;
    let fused = read_grid(&mut c)?;
    ensure!(c.left() == 0, "{} bytes after the last tile", c.left());
    Ok(MapsState {
        cell_size_m,
        laser,
        fused,
    })
}

// ------------------------------------------------------------- graph.state

fn beam_code(s: BeamStatus) -> u8 {
    match s {
        BeamStatus::Valid => 0,
        BeamStatus::NoReturn => 1,
        BeamStatus::Dazzled => 2,
        BeamStatus::Error => 3,
    }
}

fn beam_status(c: u8) -> anyhow::Result<BeamStatus> {
    Ok(match c {
        0 => BeamStatus::Valid,
        1 => BeamStatus::NoReturn,
        2 => BeamStatus::Dazzled,
        3 => BeamStatus::Error,
        _ => bail!("beam status {c}"),
    })
}

/// Writes the pose graph `g` to `path`; the file's size.
pub fn write_graph(path: &Path, g: &GraphState) -> io::Result<u64> {
    let mut stats = g.stats.clone();
    write_framed(path, GRAPH_MAGIC, |w| {
        w.write_all(&g.solution.generation.to_le_bytes())?;
        w.write_all(&(g.searched as u64).to_le_bytes())?;
        w.write_all(&g.first_scan.to_le_bytes())?;
        let counts = stats_counts(&mut stats).map(|v| *v);
        put_count(w, counts.len())?;
        for v in counts {
            w.write_all(&v.to_le_bytes())?;
        }
        let figures = stats_figures(&mut stats).map(|v| *v);
        put_count(w, figures.len())?;
        for v in figures {
            w.write_all(&v.to_le_bytes())?;
        }
        put_count(w, g.nodes.len())?;
        for n in &g.nodes {
            w.write_all(&n.stamp.0.to_le_bytes())?;
            put_pose(w, &n.online)?;
            put_matrix(w, &n.information)?;
            let s = n.scan.scan();
            w.write_all(&s.stamp.0.to_le_bytes())?;
            put_pose(w, &s.mount)?;
            w.write_all(&s.angle_min_rad.to_le_bytes())?;
            w.write_all(&s.angle_increment_rad.to_le_bytes())?;
            w.write_all(&s.max_range_m.to_le_bytes())?;
            let beams = s.ranges_m.len().min(s.status.len());
            put_count(w, beams)?;
            let mut buf = Vec::with_capacity(beams * 5);
            for r in &s.ranges_m[..beams] {
                buf.extend_from_slice(&r.to_le_bytes());
            }
            buf.extend(s.status[..beams].iter().map(|&b| beam_code(b)));
            w.write_all(&buf)?;
        }
        put_count(w, g.sweeps.len())?;
        for s in &g.sweeps {
            put_count(w, s.node)?;
            let sweep = s.sweep.sweep();
            w.write_all(&sweep.stamp.0.to_le_bytes())?;
            put_count(w, sweep.readings.len())?;
            for r in &sweep.readings {
                w.write_all(&r.stamp.0.to_le_bytes())?;
                w.write_all(&[r.index])?;
                put_pose(w, &r.mount)?;
                w.write_all(&r.range_m.to_le_bytes())?;
                w.write_all(&[match r.status {
                    SonarStatus::Echo => 0,
                    SonarStatus::NoEcho => 1,
                }])?;
            }
        }
        put_count(w, g.solution.poses.len())?;
        for p in &g.solution.poses {
            put_pose(w, p)?;
        }
        put_count(w, g.solution.edges.len())?;
        for e in g.solution.edges.iter() {
            put_count(w, e.from)?;
            put_count(w, e.to)?;
            put_pose(w, &e.z)?;
            put_matrix(w, &e.information)?;
            let kind = match e.kind {
                EdgeKind::Sequential => 0u8,
                EdgeKind::Loop => 1,
            };
            w.write_all(&[kind, u8::from(e.robust)])?;
        }
        put_count(w, g.solution.last_loop.len())?;
        for l in g.solution.last_loop.iter() {
            let v = l
                .map_or(Ok(u32::MAX), u32::try_from)
                .map_err(io::Error::other)?;
            w.write_all(&v.to_le_bytes())?;
        }
        put_count(w, g.scan_runs.len())?;
        for &(node, count) in &g.scan_runs {
            w.write_all(&node.to_le_bytes())?;
            w.write_all(&count.to_le_bytes())?;
        }
        Ok(())
    })
}

/// Reads a `graph.state`; errors say what is wrong with it (a graph whose
/// parts do not refer to each other consistently included).
pub fn read_graph(path: &Path) -> anyhow::Result<GraphState> {
    let payload = read_framed(path, GRAPH_MAGIC)?;
    let g = decode_graph(&payload).with_context(|| format!("in {}", path.display()))?;
    if let Err(e) = g.check() {
        bail!("{}: an inconsistent graph: {e}", path.display());
    }
    Ok(g)
}

fn decode_graph(payload: &[u8]) -> anyhow::Result<GraphState> {
    let mut c = Cursor { b: payload, at: 0 };
    let generation = c.u64()?;
    let searched = usize::try_from(c.u64()?).unwrap_or(usize::MAX);
    let first_scan = c.u64()?;
    let mut stats = LoopStats::default();
    let n = c.count("counts", 8)?;
    let mut counts = Vec::with_capacity(n);
    for _ in 0..n {
        counts.push(c.u64()?);
    }
    for (slot, v) in stats_counts(&mut stats).into_iter().zip(counts) {
        *slot = v;
    }
    let n = c.count("figures", 8)?;
    let mut figures = Vec::with_capacity(n);
    for _ in 0..n {
        figures.push(c.f64()?);
    }
    for (slot, v) in stats_figures(&mut stats).into_iter().zip(figures) {
        *slot = v;
    }
    // A node: stamp, pose, information, the scan's fixed part and count.
    let node_bytes = 8 + 24 + 72 + 8 + 24 + 16 + 4 + 4;
    let n = c.count("nodes", node_bytes)?;
    let mut nodes = Vec::with_capacity(n);
    for k in 0..n {
        let stamp = Stamp(c.i64()?);
        let online = c.pose()?;
        let information = c.matrix()?;
        let scan_stamp = Stamp(c.i64()?);
        let mount = c.pose()?;
        let angle_min_rad = c.f64()?;
        let angle_increment_rad = c.f64()?;
        let max_range_m = c.f32()?;
        let beams = c.count("beams", 5)?;
        ensure!(beams <= MAX_BEAMS, "node {k}: {beams} beams");
        let ranges_m = c
            .take(beams * 4)?
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let status = c
            .take(beams)?
            .iter()
            .map(|&b| beam_status(b))
            .collect::<anyhow::Result<Vec<_>>>()
            .with_context(|| format!("node {k}"))?;
        nodes.push(NodeInput {
            stamp,
            online,
            information,
            scan: Arc::new(
                LaserScan {
                    stamp: scan_stamp,
                    mount,
                    angle_min_rad,
                    angle_increment_rad,
                    max_range_m,
                    ranges_m,
                    status,
                }
                .into(),
            ),
        });
    }
    let n = c.count("sweeps", 16)?;
    let mut sweeps = Vec::with_capacity(n);
    for _ in 0..n {
        let node = c.u32()? as usize;
        let stamp = Stamp(c.i64()?);
        let m = c.count("readings", 8 + 1 + 24 + 4 + 1)?;
        ensure!(m <= MAX_READINGS, "a sweep of {m} readings");
        let mut readings = Vec::with_capacity(m);
        for _ in 0..m {
            readings.push(SonarReading {
                stamp: Stamp(c.i64()?),
                index: c.u8()?,
                mount: c.pose()?,
                range_m: c.f32()?,
                status: match c.u8()? {
                    0 => SonarStatus::Echo,
                    1 => SonarStatus::NoEcho,
                    s => bail!("sonar status {s}"),
                },
            });
        }
        sweeps.push(KeptSweep {
            node,
            sweep: Arc::new(SonarSweep { stamp, readings }.into()),
        });
    }
    let n = c.count("solved poses", 24)?;
    let mut poses = Vec::with_capacity(n);
    for _ in 0..n {
        poses.push(c.pose()?);
    }
    let n = c.count("edges", 4 + 4 + 24 + 72 + 2)?;
    let mut edges = Vec::with_capacity(n);
    for _ in 0..n {
        let from = c.u32()? as usize;
        let to = c.u32()? as usize;
        let z = c.pose()?;
        let information = c.matrix()?;
        let kind = match c.u8()? {
            0 => EdgeKind::Sequential,
            1 => EdgeKind::Loop,
            k => bail!("edge kind {k}"),
        };
        let robust = match c.u8()? {
            0 => false,
            1 => true,
            r => bail!("edge robustness {r}"),
        };
        edges.push(Edge {
            from,
            to,
            z,
            information,
            kind,
            robust,
        });
    }
    let n = c.count("submaps", 4)?;
    let mut last_loop = Vec::with_capacity(n);
    for _ in 0..n {
        let v = c.u32()?;
        last_loop.push((v != u32::MAX).then_some(v as usize));
    }
    let n = c.count("runs of scans", 8)?;
    let mut scan_runs = Vec::with_capacity(n);
    for _ in 0..n {
        scan_runs.push((c.u32()?, c.u32()?));
    }
    ensure!(
        c.left() == 0,
        "{} bytes after the last run of scans",
        c.left()
    );
    Ok(GraphState {
        nodes,
        sweeps,
        solution: Arc::new(Solution {
            generation,
            poses,
            edges: Arc::new(edges),
            last_loop: Arc::new(last_loop),
        }),
        searched,
        stats,
        scan_runs,
        first_scan,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::{CellIndex, GridParams};

    fn scratch(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("fusemap-state-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).expect("scratch");
        d
    }

    #[test]
    fn crc32_of_the_check_string_is_the_standard_value() {
        // The CRC-32 catalogue's check value for "123456789".
        assert_eq!(crc32(0, b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(crc32(0, b"12345"), b"6789"), 0xCBF4_3926);
    }

    fn grids() -> (OccupancyGrid, OccupancyGrid) {
        let mut l = OccupancyGrid::new(&GridParams::default());
        let mut f = OccupancyGrid::new(&GridParams::default());
        for i in -300..300 {
            l.add_units(CellIndex::new(i, i / 3), (i * 7 % 4000) as i16);
            f.add_units(CellIndex::new(-i, 2 * i), -((i * 13) % 3000) as i16);
        }
        // A tile touched but back at the prior everywhere.
        l.add_units(CellIndex::new(5000, 5000), 10);
        l.add_units(CellIndex::new(5000, 5000), -10);
        (l, f)
    }

    #[test]
    fn maps_written_and_read_load_into_grids_equal_unit_for_unit() {
        let d = scratch("maps");
        let (l, f) = grids();
        let p = d.join(MAPS_STATE);
        let size = write_maps(&p, &l, &f).expect("write");
        assert_eq!(size, fs::metadata(&p).expect("meta").len());
        let m = read_maps(&p).expect("read");
        assert_eq!(m.cell_size_m, 0.05);
        let mut l2 = OccupancyGrid::new(&GridParams::default());
        let mut f2 = OccupancyGrid::new(&GridParams::default());
        assert_eq!(m.laser.load_into(&mut l2), 0);
        assert_eq!(m.fused.load_into(&mut f2), 0);
        for (a, b) in [(&l, &l2), (&f, &f2)] {
            let mut n = 0;
            a.for_each_known(|c, v| {
                assert_eq!(b.units(c), v, "{c:?}");
                n += 1;
            });
            let mut m = 0;
            b.for_each_known(|_, _| m += 1);
            assert_eq!(n, m);
        }
        // The all-prior tile is not written.
        assert_eq!(m.laser.tiles.len() + 1, l.tile_count());
        // A grid with a smaller extent takes what lies inside it and counts
        // the rest.
        let small = GridParams {
            max_extent_m: 5.0,
            ..GridParams::default()
        };
        let mut l3 = OccupancyGrid::new(&small);
        let beyond = m.laser.load_into(&mut l3);
        assert!(beyond > 0 && beyond < m.laser.tiles.len(), "{beyond}");
        assert_eq!(l3.tile_count() + beyond, m.laser.tiles.len());
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_torn_or_damaged_state_file_is_refused_with_a_reason() {
        let d = scratch("torn");
        let (l, f) = grids();
        let p = d.join(MAPS_STATE);
        write_maps(&p, &l, &f).expect("write");
        let whole = fs::read(&p).expect("bytes");
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (whole[..whole.len() - 5].to_vec(), "torn"),
            (whole[..whole.len() / 2].to_vec(), "torn"),
            (whole[..10].to_vec(), "torn"),
            (Vec::new(), "torn"),
            (
                {
                    let mut b = whole.clone();
                    b[HEADER + 100] ^= 0x10;
                    b
                },
                "checksum mismatch",
            ),
            (
                {
                    let mut b = whole.clone();
                    b[0] = b'X';
                    b
                },
                "not a",
            ),
            (
                {
                    let mut b = whole.clone();
                    b[8] = 9;
                    b
                },
                "format version 9",
            ),
        ];
        for (bytes, why) in cases {
            fs::write(&p, &bytes).expect("write");
            let e = format!("{:#}", read_maps(&p).expect_err("refused"));
            assert!(e.contains(why), "{why}: {e}");
        }
        // A graph file is not a maps file.
        write_graph(&p, &GraphState::default()).expect("graph");
        assert!(read_maps(&p).is_err());
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_frame_whose_counts_claim_more_than_the_file_is_refused_without_allocating() {
        // A valid frame around a payload whose tile count is absurd.
        let d = scratch("counts");
        let p = d.join(MAPS_STATE);
        write_framed(&p, MAPS_MAGIC, |w| {
            w.write_all(&0.05f64.to_le_bytes())?;
            w.write_all(&UNITS_PER_NAT.to_le_bytes())?;
            w.write_all(&64u32.to_le_bytes())?;
            w.write_all(&2u32.to_le_bytes())?;
            w.write_all(&0i16.to_le_bytes())?;
            w.write_all(&0i16.to_le_bytes())?;
            w.write_all(&u32::MAX.to_le_bytes())
        })
        .expect("write");
        let e = format!("{:#}", read_maps(&p).expect_err("refused"));
        assert!(e.contains("4294967295 tiles"), "{e}");
        fs::remove_dir_all(&d).ok();
    }

    fn scan(k: usize) -> LaserScan {
        let n = 181;
        LaserScan {
            stamp: Stamp(k as i64 * 1_000_000),
            mount: Pose2::new(0.1, 0.0, 0.0),
            angle_min_rad: -1.5,
            angle_increment_rad: 3.0 / 180.0,
            max_range_m: 8.18,
            ranges_m: (0..n).map(|i| 1.0 + (i + k) as f32 * 0.01).collect(),
            status: (0..n)
                .map(|i| match i % 7 {
                    0 => BeamStatus::NoReturn,
                    1 => BeamStatus::Dazzled,
                    _ => BeamStatus::Valid,
                })
                .collect(),
        }
    }

    /// The payload of a small graph file.
    fn graph_payload() -> Vec<u8> {
        let d = scratch("payload");
        let p = d.join(GRAPH_STATE);
        write_graph(&p, &small_graph()).expect("write");
        let bytes = fs::read(&p).expect("bytes");
        fs::remove_dir_all(&d).ok();
        bytes[HEADER..bytes.len() - TRAILER].to_vec()
    }

    proptest::proptest! {
        /// The checksum keeps damage out; behind it the decoder still
        /// never panics, whatever the payload says (cut anywhere, bytes
        /// overwritten), and what it accepts is checked before use.
        #[test]
        fn any_damage_behind_a_valid_checksum_is_refused_or_checked_never_a_panic(
            cut in 0usize..4000,
            edits in proptest::collection::vec((0usize..4000, proptest::num::u8::ANY), 0..8),
        ) {
            let mut b = graph_payload();
            for (at, v) in edits {
                let n = b.len();
                b[at % n] = v;
            }
            b.truncate(cut.min(b.len()));
            if let Ok(g) = decode_graph(&b) {
                let _ = g.check();
            }
            let _ = decode_maps(&b);
        }
    }

    #[test]
    fn a_graph_written_and_read_is_the_same_graph() {
        let d = scratch("graph");
        let g = small_graph();
        let p = d.join(GRAPH_STATE);
        write_graph(&p, &g).expect("write");
        let back = read_graph(&p).expect("read");
        assert_eq!(back, g);
        // Damaged, it is refused.
        let mut bytes = fs::read(&p).expect("bytes");
        let k = bytes.len() / 2;
        bytes[k] ^= 1;
        fs::write(&p, &bytes).expect("write");
        assert!(format!("{:#}", read_graph(&p).expect_err("refused")).contains("checksum"));
        fs::remove_dir_all(&d).ok();
    }

    fn small_graph() -> GraphState {
        let nodes: Vec<NodeInput> = (0..5)
            .map(|k| NodeInput {
                stamp: Stamp(k as i64 * 1_000_000 + 3),
                online: Pose2::new(0.2 * k as f64, 0.01, 0.1 * k as f64),
                information: Matrix3::new(1.0, 0.5, 0.0, 0.5, 2.0, 0.1, 0.0, 0.1, 3.0),
                scan: Arc::new(scan(k).into()),
            })
            .collect();
        let sweep = SonarSweep {
            stamp: Stamp(77),
            readings: vec![SonarReading {
                stamp: Stamp(70),
                index: 3,
                mount: Pose2::new(0.1, 0.2, 0.3),
                range_m: 1.25,
                status: SonarStatus::NoEcho,
            }],
        };
        GraphState {
            nodes,
            sweeps: vec![
                KeptSweep {
                    node: 1,
                    sweep: Arc::new(sweep.clone().into()),
                },
                KeptSweep {
                    node: 4,
                    sweep: Arc::new(sweep.into()),
                },
            ],
            solution: Arc::new(Solution {
                generation: 7,
                poses: vec![Pose2::new(0.0, 0.0, 0.0), Pose2::new(0.21, 0.0, 0.1)],
                edges: Arc::new(vec![Edge {
                    from: 0,
                    to: 1,
                    z: Pose2::new(0.2, 0.0, 0.1),
                    information: Matrix3::identity() * 4.0,
                    kind: EdgeKind::Loop,
                    robust: true,
                }]),
                last_loop: Arc::new(vec![None, Some(1)]),
            }),
            searched: 4,
            stats: LoopStats {
                nodes: 5,
                loops_accepted: 1,
                optimisation_ms_total: 1.5,
                ..LoopStats::default()
            },
            scan_runs: vec![(0, 3), (1, 1), (4, 2)],
            first_scan: 12,
        }
    }
}
