//! `map.png`: a map for a person to read at a glance.
//!
//! Owns the picture only: each cell a square of [`PngLayout::scale`] pixels
//! (so a 5 cm cell is visible), free white, unknown grey, what the laser
//! holds occupied black, what only the sonar holds occupied purple (as the
//! paper's figures draw it, `docs/model.md` "Two maps and selective
//! fusion"), the trajectory as a red line, the map origin as two short axes
//! (x red, y green) and, in a white strip below the map, a scale bar with
//! its length in metres and a legend. It never changes a map; the file goes
//! through [`crate::io::atomic`]. Text is drawn with a 3 × 5 pixel font of
//! the few characters the labels need.

use std::collections::HashSet;
use std::path::Path;

use anyhow::{ensure, Context};

use crate::hal::sample::Pose2;
use crate::io::atomic::write_atomic_with;
use crate::mapping::{CellIndex, CellRect, Occupancy, OccupancyGrid};

/// PNG colours (RGB).
pub const PNG_FREE: [u8; 3] = [255, 255, 255];
pub const PNG_UNKNOWN: [u8; 3] = [200, 200, 200];
pub const PNG_OCCUPIED: [u8; 3] = [0, 0, 0];
/// Cells only sonar marked occupied: purple, as in the paper's figures.
pub const PNG_SONAR_ONLY: [u8; 3] = [150, 40, 200];
pub const PNG_TRAJECTORY: [u8; 3] = [230, 40, 20];
const AXIS_X: [u8; 3] = [220, 0, 0];
const AXIS_Y: [u8; 3] = [0, 160, 0];
const INK: [u8; 3] = [0, 0, 0];

/// The long side of the map part of the image is scaled up to about this
/// many pixels (each cell at least one pixel, at most [`MAX_SCALE`]).
pub const TARGET_LONG_SIDE_PX: usize = 2400;
/// The largest number of pixels per cell.
pub const MAX_SCALE: usize = 8;
/// Height of the strip below the map with the scale bar and legend.
pub const STRIP_PX: usize = 40;
/// Most pixels an image may have.
const MAX_IMAGE_PIXELS: usize = 1 << 27;

/// Where things go in the image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PngLayout {
    /// The cells shown.
    pub rect: CellRect,
    /// Pixels per cell.
    pub scale: usize,
    pub width: usize,
    pub height: usize,
    cell_size_m: f64,
    /// Whether the map frame's origin is in the picture (else the strip
    /// says it is off the map).
    pub shows_origin: bool,
}

impl PngLayout {
    /// The layout for `map` and `trajectory` (the image covers both).
    pub fn of(map: &OccupancyGrid, trajectory: &[Pose2]) -> PngLayout {
        PngLayout::traced(map, trajectory, None)
    }

    /// The layout for `map`, `trajectory` and the older path `trace`.
    pub fn traced(
        map: &OccupancyGrid,
        trajectory: &[Pose2],
        trace: Option<&PathTrace>,
    ) -> PngLayout {
        let mut known = map.bounds();
        let mut add = |r: CellRect| known = Some(known.map_or(r, |k| k.union(&r)));
        for p in trajectory {
            let c = map.cell_of(p.x_m, p.y_m);
            add(CellRect { min: c, max: c });
        }
        if let Some(b) = trace.and_then(|t| t.bounds) {
            add(b);
        }
        // Nothing known and no path: the origin alone.
        let origin = CellRect {
            min: CellIndex::new(0, 0),
            max: CellIndex::new(0, 0),
        };
        let mut rect = known.unwrap_or(origin);
        // The map and the trajectory are always in the picture; the origin
        // when it lies near them (at most half the picture's long side
        // away). A log in an odometry frame whose zero lies hundreds of
        // metres off would otherwise be a picture of empty space with the
        // building in a corner; the strip then says so.
        let reach = rect.width().max(rect.height()) as i64 / 2;
        let off = |v: i32, lo: i32, hi: i32| {
            (i64::from(lo) - i64::from(v))
                .max(i64::from(v) - i64::from(hi))
                .max(0)
        };
        let shows_origin =
            off(0, rect.min.ix, rect.max.ix).max(off(0, rect.min.iy, rect.max.iy)) <= reach;
        if shows_origin {
            rect = rect.union(&origin);
        }
        let long = rect.width().max(rect.height()).max(1);
        let scale = (TARGET_LONG_SIDE_PX / long).clamp(1, MAX_SCALE);
        let width = (rect.width() * scale).max(200);
        PngLayout {
            rect,
            scale,
            width,
            height: rect.height() * scale + STRIP_PX,
            cell_size_m: map.cell_size_m(),
            shows_origin,
        }
    }

    /// The pixel (column, row) of the top-left corner of cell `c`'s square.
    pub fn cell_pixel(&self, c: CellIndex) -> (usize, usize) {
        (
            (c.ix - self.rect.min.ix) as usize * self.scale,
            (self.rect.max.iy - c.iy) as usize * self.scale,
        )
    }

    /// The pixel (column, row), possibly outside the image, of a point in
    /// the map frame.
    pub fn point_pixel(&self, x_m: f64, y_m: f64) -> (i64, i64) {
        let s = self.scale as f64;
        let fx = x_m / self.cell_size_m - f64::from(self.rect.min.ix);
        let fy = f64::from(self.rect.max.iy) + 1.0 - y_m / self.cell_size_m;
        ((fx * s).floor() as i64, (fy * s).floor() as i64)
    }

    /// Height of the map part (the strip is below it).
    fn map_height(&self) -> usize {
        self.rect.height() * self.scale
    }
}

/// The path drawn on the PNG where the trajectory is not held whole: the
/// cells (of the map's size) that the path between consecutive poses
/// crossed. It grows with the area driven over, never with the run's
/// length (a robot going round the same rooms for a week adds nothing).
#[derive(Clone, Debug)]
pub struct PathTrace {
    cell_m: f64,
    cells: HashSet<(i32, i32)>,
    bounds: Option<CellRect>,
    last: Option<(f64, f64)>,
}

/// The most cells one step between two poses adds (a jump across a wild
/// pose is not drawn past this).
const MAX_TRACE_STEP_CELLS: usize = 4096;

impl PathTrace {
    pub fn new(cell_m: f64) -> PathTrace {
        PathTrace {
            cell_m: cell_m.max(1e-6),
            cells: HashSet::new(),
            bounds: None,
            last: None,
        }
    }

    /// Adds the next pose: the cells on the line from the previous one.
    pub fn add(&mut self, p: &Pose2) {
        let to = (p.x_m, p.y_m);
        if !(to.0.is_finite() && to.1.is_finite()) {
            return;
        }
        let from = self.last.unwrap_or(to);
        self.last = Some(to);
        let d = (to.0 - from.0).hypot(to.1 - from.1);
        let n = ((2.0 * d / self.cell_m).ceil() as usize).min(MAX_TRACE_STEP_CELLS);
        for k in 0..=n {
            let f = if n == 0 { 1.0 } else { k as f64 / n as f64 };
            let x = from.0 + f * (to.0 - from.0);
            let y = from.1 + f * (to.1 - from.1);
            let c = (
                (x / self.cell_m).floor().clamp(-1e9, 1e9) as i32,
                (y / self.cell_m).floor().clamp(-1e9, 1e9) as i32,
            );
            if self.cells.insert(c) {
                let ci = CellIndex::new(c.0, c.1);
                let r = CellRect { min: ci, max: ci };
                self.bounds = Some(self.bounds.map_or(r, |b| b.union(&r)));
            }
        }
    }

    /// Cells in the trace.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }
}

/// An RGB image being drawn on; drawing outside it is ignored.
struct Canvas {
    w: usize,
    h: usize,
    /// One palette index a pixel (the picture has a handful of colours:
    /// a third of the memory of RGB, and an indexed PNG).
    px: Vec<u8>,
    /// The colours in use, in order of first use; at most 256.
    palette: Vec<[u8; 3]>,
}

impl Canvas {
    fn new(w: usize, h: usize, fill: [u8; 3]) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![0; w * h],
            palette: vec![fill],
        }
    }

    /// The palette index of colour `c`, added when new (the last entry is
    /// reused once the palette is full: never reached with the fixed
    /// colours drawn here).
    fn index_of(&mut self, c: [u8; 3]) -> u8 {
        if let Some(i) = self.palette.iter().position(|&p| p == c) {
            return i as u8;
        }
        if self.palette.len() < 256 {
            self.palette.push(c);
        }
        (self.palette.len() - 1) as u8
    }

    /// The colour at pixel (x, y), if inside.
    #[cfg(test)]
    fn colour(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        let i = *self.px.get(y.checked_mul(self.w)?.checked_add(x)?)?;
        (x < self.w).then(|| self.palette[usize::from(i)])
    }

    fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: [u8; 3]) {
        let k = self.index_of(c);
        let (x0, x1) = (x.max(0), (x + w).min(self.w as i64));
        let (y0, y1) = (y.max(0), (y + h).min(self.h as i64));
        if x0 >= x1 {
            return;
        }
        for yy in y0..y1 {
            let row = yy as usize * self.w;
            self.px[row + x0 as usize..row + x1 as usize].fill(k);
        }
    }

    /// A line `thick` pixels wide (a square pen), both ends included.
    fn line(&mut self, a: (i64, i64), b: (i64, i64), thick: i64, c: [u8; 3]) {
        let (mut x, mut y) = a;
        let (dx, dy) = ((b.0 - x).abs(), -(b.1 - y).abs());
        let (sx, sy) = (if x < b.0 { 1 } else { -1 }, if y < b.1 { 1 } else { -1 });
        let mut err = dx + dy;
        let off = thick / 2;
        // A line longer than the image is far longer than any map; the bound
        // keeps a wild point from looping for long.
        for _ in 0..=(dx - dy).min(1 << 20) {
            self.rect(x - off, y - off, thick, thick, c);
            if (x, y) == b {
                return;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text in the 3 × 5 font, each font pixel `px` pixels; returns the
    /// width drawn.
    fn text(&mut self, x: i64, y: i64, s: &str, px: i64, c: [u8; 3]) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let rows = glyph(ch);
            for (r, bits) in rows.iter().enumerate() {
                for k in 0..3 {
                    if bits & (4 >> k) != 0 {
                        self.rect(cx + k * px, y + r as i64 * px, px, px, c);
                    }
                }
            }
            cx += 4 * px;
        }
        cx - x
    }
}

/// The 3 × 5 glyph of a character (rows top first, bit 2 the left pixel);
/// characters without one are blank.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        'M' => [5, 7, 7, 5, 5],
        'A' => [2, 5, 7, 5, 5],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [7, 4, 5, 5, 7],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'L' => [4, 4, 4, 4, 7],
        'N' => [6, 5, 5, 5, 5],
        'O' => [7, 5, 5, 5, 7],
        'P' => [6, 5, 6, 4, 4],
        'R' => [6, 5, 6, 5, 5],
        'S' => [7, 4, 7, 1, 7],
        'T' => [7, 2, 2, 2, 2],
        'W' => [5, 5, 7, 7, 5],
        'Y' => [5, 5, 2, 2, 2],
        'X' => [5, 5, 2, 5, 5],
        _ => [0; 5],
    }
}

/// The scale bar's length: the longest of 1-2-5 × 10ⁿ metres that fits in
/// a quarter of the image's width.
fn bar_length_m(layout: &PngLayout) -> f64 {
    let px_per_m = layout.scale as f64 / layout.cell_size_m;
    let max_m = (layout.width as f64 / 4.0) / px_per_m;
    let mut best = 0.1;
    for e in -1..=4 {
        for m in [1.0, 2.0, 5.0] {
            let v = m * 10f64.powi(e);
            if v <= max_m {
                best = v;
            }
        }
    }
    best
}

/// Writes a PNG of `map` for people (see the module's doc); where
/// `laser_only` is given, cells occupied in `map` but not in it are drawn
/// as sonar-only.
pub fn write_png(
    path: &Path,
    map: &OccupancyGrid,
    laser_only: Option<&OccupancyGrid>,
    trajectory: &[Pose2],
) -> anyhow::Result<()> {
    write_png_traced(path, map, laser_only, trajectory, None)
}

/// [`write_png`] with the path also drawn from `trace` (the cells a
/// trajectory crossed, where the trajectory itself is not held).
pub fn write_png_traced(
    path: &Path,
    map: &OccupancyGrid,
    laser_only: Option<&OccupancyGrid>,
    trajectory: &[Pose2],
    trace: Option<&PathTrace>,
) -> anyhow::Result<()> {
    let layout = PngLayout::traced(map, trajectory, trace);
    let (w, h) = (layout.width, layout.height);
    ensure!(
        w.checked_mul(h).is_some_and(|n| n <= MAX_IMAGE_PIXELS),
        "a PNG of {w} × {h} pixels is too large"
    );
    let mut cv = Canvas::new(w, h, PNG_FREE);
    let s = layout.scale as i64;
    let rect = layout.rect;
    for iy in rect.min.iy..=rect.max.iy {
        for ix in rect.min.ix..=rect.max.ix {
            let c = CellIndex::new(ix, iy);
            let colour = match map.occupancy(c) {
                Occupancy::Occupied => match laser_only {
                    Some(l) if l.occupancy(c) != Occupancy::Occupied => PNG_SONAR_ONLY,
                    _ => PNG_OCCUPIED,
                },
                Occupancy::Free => continue,
                Occupancy::Unknown => PNG_UNKNOWN,
            };
            let (x, y) = layout.cell_pixel(c);
            cv.rect(x as i64, y as i64, s, s, colour);
        }
    }
    // The trajectory, about a third of a cell wide (at least a pixel).
    let thick = (s / 3).max(1);
    if let Some(trace) = trace {
        let centre = |c: (i32, i32)| {
            layout.point_pixel(
                (f64::from(c.0) + 0.5) * trace.cell_m,
                (f64::from(c.1) + 0.5) * trace.cell_m,
            )
        };
        for &c in &trace.cells {
            let a = centre(c);
            cv.line(a, a, thick, PNG_TRAJECTORY);
            // Joined to the neighbours it touches, so the path reads as a
            // line: each pair once.
            for d in [(1, 0), (0, 1), (1, 1), (1, -1)] {
                let n = (c.0 + d.0, c.1 + d.1);
                if trace.cells.contains(&n) {
                    cv.line(a, centre(n), thick, PNG_TRAJECTORY);
                }
            }
        }
    }
    let pts: Vec<(i64, i64)> = trajectory
        .iter()
        .map(|p| layout.point_pixel(p.x_m, p.y_m))
        .collect();
    if let [only] = pts.as_slice() {
        cv.line(*only, *only, thick, PNG_TRAJECTORY);
    }
    for seg in pts.windows(2) {
        cv.line(seg[0], seg[1], thick, PNG_TRAJECTORY);
    }
    // The origin: x and y axes half a metre long.
    if layout.shows_origin {
        let o = layout.point_pixel(0.0, 0.0);
        let half = layout.point_pixel(0.5, 0.5);
        let axis = (half.0 - o.0).max(6);
        let t = (s / 2).max(2);
        cv.line(o, (o.0 + axis, o.1), t, AXIS_X);
        cv.line(o, (o.0, o.1 - axis), t, AXIS_Y);
        cv.rect(o.0 - t, o.1 - t, 2 * t + 1, 2 * t + 1, INK);
    }
    // The strip: the scale bar with ticks at its ends and its length, then
    // the legend.
    let top = layout.map_height() as i64;
    cv.rect(0, top, w as i64, 1, INK);
    let bar_m = bar_length_m(&layout);
    let bar_px = (bar_m / layout.cell_size_m * layout.scale as f64).round() as i64;
    let (bx, by) = (10, top + 22);
    cv.rect(bx, by, bar_px, 4, INK);
    cv.rect(bx, by - 8, 2, 12, INK);
    cv.rect(bx + bar_px - 2, by - 8, 2, 12, INK);
    let label = if bar_m >= 1.0 {
        format!("{bar_m:.0} M")
    } else {
        format!("{bar_m:.1} M")
    };
    let mut x = bx + bar_px + 12;
    x += cv.text(x, by - 6, &label, 2, INK) + 24;
    let axes: &[([u8; 3], &str)] = if layout.shows_origin {
        &[(AXIS_X, "X"), (AXIS_Y, "Y")]
    } else {
        &[]
    };
    for &(swatch, name) in [
        (PNG_OCCUPIED, "LASER"),
        (PNG_SONAR_ONLY, "SONAR"),
        (PNG_TRAJECTORY, "PATH"),
    ]
    .iter()
    .chain(axes)
    {
        cv.rect(x, by - 6, 10, 10, swatch);
        x += 16;
        x += cv.text(x, by - 6, name, 2, INK) + 16;
    }
    if !layout.shows_origin {
        cv.text(x, by - 6, "ORIGIN OFF MAP", 2, INK);
    }
    let (w32, h32) = (
        u32::try_from(w).context("PNG width")?,
        u32::try_from(h).context("PNG height")?,
    );
    let palette: Vec<u8> = cv.palette.iter().flatten().copied().collect();
    write_atomic_with(path, |out| {
        let mut enc = png::Encoder::new(out, w32, h32);
        enc.set_color(png::ColorType::Indexed);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_palette(palette);
        let mut writer = enc.write_header().map_err(std::io::Error::other)?;
        writer
            .write_image_data(&cv.px)
            .map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)
    })
    .with_context(|| format!("writing {}", path.display()))
}

/// Writes `rgb` (8-bit RGB, row by row from the top) as a `w` × `h` PNG
/// at `path`, atomically.
pub fn write_rgb_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> anyhow::Result<()> {
    write_atomic_with(path, |out| {
        let mut enc = png::Encoder::new(out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(std::io::Error::other)?;
        writer
            .write_image_data(rgb)
            .map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)
    })
    .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_path_trace_grows_with_the_area_driven_not_with_the_laps() {
        let lap = |t: &mut PathTrace| {
            for i in 0..400 {
                let a = f64::from(i) / 400.0 * std::f64::consts::TAU;
                t.add(&Pose2::new(2.0 * a.cos(), 2.0 * a.sin(), a));
            }
        };
        let mut t = PathTrace::new(0.05);
        lap(&mut t);
        let one = t.len();
        // A 2 m circle at 5 cm cells: about 2π·2/0.05 cells, 8-connected.
        assert!((250..=600).contains(&one), "{one} cells");
        for _ in 0..50 {
            lap(&mut t);
        }
        assert_eq!(t.len(), one, "fifty more laps add no cell");
    }
    use crate::mapping::GridParams;

    #[test]
    fn scale_bar_is_a_round_length_within_a_quarter_of_the_width() {
        let mut g = OccupancyGrid::new(&GridParams::default());
        // 20 m × 5 m of cells.
        g.add_units(g.cell_of(0.0, 0.0), 100);
        g.add_units(g.cell_of(19.99, 4.99), 100);
        let l = PngLayout::of(&g, &[]);
        assert_eq!((l.rect.width(), l.rect.height()), (400, 100));
        assert_eq!(l.scale, 6);
        assert_eq!(l.width, 2400);
        assert_eq!(l.height, 600 + STRIP_PX);
        // 2400 px = 20 m, a quarter is 5 m.
        assert_eq!(bar_length_m(&l), 5.0);
    }

    #[test]
    fn a_thick_line_covers_both_ends_and_stays_connected() {
        let mut cv = Canvas::new(40, 30, PNG_FREE);
        cv.line((3, 4), (30, 20), 3, INK);
        let at = |cv: &Canvas, x: usize, y: usize| cv.colour(x, y).expect("inside")[0];
        for (x, y) in [(2, 3), (3, 4), (4, 5), (30, 20), (31, 21)] {
            assert_eq!(at(&cv, x, y), 0, "({x}, {y})");
        }
        // Every column between the ends has ink.
        for x in 3..=30 {
            assert!((0..30).any(|y| at(&cv, x, y) == 0), "column {x}");
        }
        assert_eq!(at(&cv, 20, 28), 255);
        assert_eq!(at(&cv, 5, 5), 0);
        // Far outside the image: drawn where it crosses, no panic.
        cv.line((-1000, -1000), (1000, 1000), 1, INK);
        assert_eq!(at(&cv, 20, 20), 0);
    }

    #[test]
    fn every_label_character_has_a_glyph() {
        for c in "0123456789.M LASER SONAR PATH X Y ORIGIN OFF MAP".chars() {
            assert!(c == ' ' || glyph(c) != [0; 5], "{c}");
        }
    }

    #[test]
    fn the_origin_joins_the_picture_only_when_it_lies_near_the_map() {
        // 20 m × 5 m of cells, 10 m from the origin: the origin is in.
        let mut g = OccupancyGrid::new(&GridParams::default());
        g.add_units(g.cell_of(10.0, 0.0), 100);
        g.add_units(g.cell_of(29.99, 4.99), 100);
        let l = PngLayout::of(&g, &[]);
        assert!(l.shows_origin);
        assert_eq!(l.rect.min.ix, 0);
        // The same 20 m, 500 m off (a log's odometry frame): the picture is
        // the map, and the strip says where the origin went.
        let mut g = OccupancyGrid::new(&GridParams::default());
        g.add_units(g.cell_of(500.0, 0.0), 100);
        g.add_units(g.cell_of(519.99, 4.99), 100);
        let l = PngLayout::of(&g, &[Pose2::new(505.0, 2.0, 0.0)]);
        assert!(!l.shows_origin);
        assert_eq!((l.rect.width(), l.rect.height()), (400, 100));
        // Nothing mapped yet, the robot 500 m out: the picture is the path.
        let empty = OccupancyGrid::new(&GridParams::default());
        let l = PngLayout::of(
            &empty,
            &[Pose2::new(500.0, 0.0, 0.0), Pose2::new(502.0, 1.0, 0.0)],
        );
        assert!(!l.shows_origin);
        assert!(l.rect.width() <= 41, "{:?}", l.rect);
    }
}
