//! Map files: the ROS map_server pair `NAME.pgm` + `NAME.yaml` (for m_l or
//! m_f) and a reader for that pair; the colour PNG for people is
//! [`crate::io::mapimage`]'s.
//!
//! Owns the file formats only; it never changes a map and never decides
//! which map to write or when. Every file goes through
//! [`crate::io::atomic`], so a crash leaves the old map or the new one,
//! never half of either. The classes written are the grid's own
//! (`docs/model.md` "Bayesian update": log-odds turned into probability only for
//! output).
//!
//! The PGM is trinary as map_saver writes it: occupied 0, free 254, unknown
//! 205, with `negate: 0`, `occupied_thresh: 0.65`, `free_thresh: 0.196` in the
//! YAML. Those thresholds describe the pixels, not the grid: map_server reads
//! p = (255 − pixel) / 255, so 0 → 1.0 (occupied), 254 → 0.004 (free) and
//! 205 → 0.196… (neither), whatever thresholds the grid classified with.
//! Row 0 of the image is the top (largest y); `origin` is the world pose of
//! the lower-left pixel's lower-left corner.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context};

use crate::io::atomic::write_atomic_with;
use crate::mapping::{CellIndex, CellRect, Occupancy, OccupancyGrid};

/// Pixel values of the trinary PGM.
pub const PGM_OCCUPIED: u8 = 0;
pub const PGM_FREE: u8 = 254;
pub const PGM_UNKNOWN: u8 = 205;

/// The thresholds written into the YAML (map_server's defaults).
pub const YAML_OCCUPIED_THRESH: f64 = 0.65;
pub const YAML_FREE_THRESH: f64 = 0.196;

/// The PNG for people is drawn in [`crate::io::mapimage`].
pub use crate::io::mapimage::{
    write_png, PNG_FREE, PNG_OCCUPIED, PNG_SONAR_ONLY, PNG_TRAJECTORY, PNG_UNKNOWN,
};

/// A refusal to read an image bigger than this many pixels (a hostile or
/// corrupt header must not make us allocate gigabytes).
const MAX_PIXELS: usize = 1 << 28;

/// The contents of a map_server YAML file.
#[derive(Clone, Debug, PartialEq)]
pub struct RosMapMeta {
    /// Image file name, relative to the YAML's directory.
    pub image: String,
    /// Metres per pixel.
    pub resolution_m: f64,
    /// World pose (x m, y m, yaw rad) of the image's lower-left corner.
    pub origin: [f64; 3],
    pub occupied_thresh: f64,
    pub free_thresh: f64,
    pub negate: bool,
    /// `trinary` for the files written here.
    pub mode: String,
}

/// A map read back from a PGM/YAML pair.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadedMap {
    pub meta: RosMapMeta,
    pub width: usize,
    pub height: usize,
    /// Row-major, row 0 at the top (largest y).
    pub classes: Vec<Occupancy>,
}

impl LoadedMap {
    /// Class of the pixel holding world point (x, y); `None` outside.
    pub fn class_at(&self, x_m: f64, y_m: f64) -> Option<Occupancy> {
        let res = self.meta.resolution_m;
        let col = ((x_m - self.meta.origin[0]) / res).floor();
        let row_from_bottom = ((y_m - self.meta.origin[1]) / res).floor();
        if col < 0.0 || row_from_bottom < 0.0 {
            return None;
        }
        let (col, rb) = (col as usize, row_from_bottom as usize);
        if col >= self.width || rb >= self.height {
            return None;
        }
        Some(self.classes[(self.height - 1 - rb) * self.width + col])
    }

    /// World coordinates of the centre of every occupied pixel.
    pub fn occupied_centres(&self) -> Vec<(f64, f64)> {
        self.centres_of(|c| c == Occupancy::Occupied)
    }

    /// World coordinates of the centre of every pixel whose class `keep`
    /// holds.
    pub fn centres_of(&self, keep: impl Fn(Occupancy) -> bool) -> Vec<(f64, f64)> {
        self.centres_where(|i| keep(self.classes[i]))
    }

    /// The centres of the occupied pixels that face free space (one of
    /// their four neighbours free): the cells the laser's returns fell in.
    /// A wall drawn two or three cells thick (range noise, or the same wall
    /// seen from poses a little apart) has its surface in that first layer;
    /// the layers behind it lie up to a cell or two behind the surface, and
    /// matching a new scan to them would pull the pose that far.
    pub fn surface_centres(&self) -> Vec<(f64, f64)> {
        let (w, h) = (self.width, self.height);
        let free = |row: usize, col: usize| self.classes[row * w + col] == Occupancy::Free;
        self.centres_where(|i| {
            let (row, col) = (i / w, i % w);
            self.classes[i] == Occupancy::Occupied
                && ((row > 0 && free(row - 1, col))
                    || (row + 1 < h && free(row + 1, col))
                    || (col > 0 && free(row, col - 1))
                    || (col + 1 < w && free(row, col + 1)))
        })
    }

    fn centres_where(&self, keep: impl Fn(usize) -> bool) -> Vec<(f64, f64)> {
        let res = self.meta.resolution_m;
        (0..self.classes.len())
            .filter(|&i| keep(i))
            .map(|i| {
                let (row, col) = (i / self.width, i % self.width);
                let rb = self.height - 1 - row;
                (
                    self.meta.origin[0] + (col as f64 + 0.5) * res,
                    self.meta.origin[1] + (rb as f64 + 0.5) * res,
                )
            })
            .collect()
    }
}

/// The rectangle a map file covers: the grid's known cells, or one unknown
/// cell at the origin for an empty grid.
fn extent(grid: &OccupancyGrid) -> CellRect {
    grid.bounds().unwrap_or(CellRect {
        min: CellIndex::new(0, 0),
        max: CellIndex::new(0, 0),
    })
}

/// Writes `dir/NAME.pgm` and `dir/NAME.yaml` for `grid`; returns what the
/// YAML says. The image is written first, so a YAML never names a missing
/// image.
pub fn write_ros_map(dir: &Path, name: &str, grid: &OccupancyGrid) -> anyhow::Result<RosMapMeta> {
    ensure!(
        !name.is_empty() && !name.contains(['/', '\\']),
        "map name {name:?} must be a plain file stem"
    );
    let rect = extent(grid);
    let (w, h) = (rect.width(), rect.height());
    let res = grid.cell_size_m();
    let meta = RosMapMeta {
        image: format!("{name}.pgm"),
        resolution_m: res,
        origin: [
            f64::from(rect.min.ix) * res,
            f64::from(rect.min.iy) * res,
            0.0,
        ],
        occupied_thresh: YAML_OCCUPIED_THRESH,
        free_thresh: YAML_FREE_THRESH,
        negate: false,
        mode: "trinary".to_string(),
    };
    let pgm_path = dir.join(&meta.image);
    write_atomic_with(&pgm_path, |out| {
        write!(
            out,
            "P5\n# fusemap occupancy grid, {res} m/cell\n{w} {h}\n255\n"
        )?;
        // Row by row, top first: a row's buffer, not the whole image's.
        let mut row = Vec::with_capacity(w);
        for iy in (rect.min.iy..=rect.max.iy).rev() {
            row.clear();
            row.extend((rect.min.ix..=rect.max.ix).map(|ix| {
                match grid.occupancy(CellIndex::new(ix, iy)) {
                    Occupancy::Occupied => PGM_OCCUPIED,
                    Occupancy::Free => PGM_FREE,
                    Occupancy::Unknown => PGM_UNKNOWN,
                }
            }));
            out.write_all(&row)?;
        }
        Ok(())
    })
    .with_context(|| format!("writing {}", pgm_path.display()))?;
    let yaml_path = dir.join(format!("{name}.yaml"));
    let yaml = format!(
        "image: {}\nmode: {}\nresolution: {}\norigin: [{}, {}, {}]\nnegate: {}\noccupied_thresh: {}\nfree_thresh: {}\n",
        meta.image,
        meta.mode,
        meta.resolution_m,
        meta.origin[0],
        meta.origin[1],
        meta.origin[2],
        u8::from(meta.negate),
        meta.occupied_thresh,
        meta.free_thresh
    );
    write_atomic_with(&yaml_path, |out| out.write_all(yaml.as_bytes()))
        .with_context(|| format!("writing {}", yaml_path.display()))?;
    Ok(meta)
}

/// Parses the map_server YAML keys this project writes (one `key: value` per
/// line; `origin` as a flow list). Unknown keys are ignored, as map_server
/// does; missing required keys are errors.
pub fn parse_ros_yaml(text: &str) -> anyhow::Result<RosMapMeta> {
    let mut image = None;
    let mut resolution = None;
    let mut origin = None;
    let mut occ = None;
    let mut free = None;
    let mut negate = false;
    let mut mode = "trinary".to_string();
    for (n, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let Some((key, value)) = line.split_once(':') else {
            bail!("line {}: expected `key: value`, got {raw:?}", n + 1);
        };
        let value = value.trim().trim_matches(|c| c == '"' || c == '\'');
        let num = |v: &str| -> anyhow::Result<f64> {
            v.trim()
                .parse::<f64>()
                .with_context(|| format!("line {}: {key} = {v:?} is not a number", n + 1))
        };
        match key.trim() {
            "image" => image = Some(value.to_string()),
            "resolution" => resolution = Some(num(value)?),
            "occupied_thresh" => occ = Some(num(value)?),
            "free_thresh" => free = Some(num(value)?),
            "negate" => negate = num(value)? != 0.0,
            "mode" => mode = value.to_string(),
            "origin" => {
                let inner = value
                    .strip_prefix('[')
                    .and_then(|v| v.strip_suffix(']'))
                    .with_context(|| format!("line {}: origin must be [x, y, yaw]", n + 1))?;
                let parts: Vec<f64> = inner.split(',').map(num).collect::<anyhow::Result<_>>()?;
                ensure!(
                    parts.len() == 3,
                    "line {}: origin has {} values, expected 3",
                    n + 1,
                    parts.len()
                );
                origin = Some([parts[0], parts[1], parts[2]]);
            }
            _ => {}
        }
    }
    let meta = RosMapMeta {
        image: image.context("missing key `image`")?,
        resolution_m: resolution.context("missing key `resolution`")?,
        origin: origin.context("missing key `origin`")?,
        occupied_thresh: occ.context("missing key `occupied_thresh`")?,
        free_thresh: free.context("missing key `free_thresh`")?,
        negate,
        mode,
    };
    ensure!(
        meta.resolution_m > 0.0 && meta.resolution_m.is_finite(),
        "resolution {} must be positive",
        meta.resolution_m
    );
    Ok(meta)
}

/// Parses a binary PGM (P5, maxval < 256): width, height, pixels.
pub fn parse_pgm(bytes: &[u8]) -> anyhow::Result<(usize, usize, Vec<u8>)> {
    let mut pos = 0;
    let mut tokens = Vec::with_capacity(4);
    while tokens.len() < 4 {
        // Skip whitespace and comments between header tokens.
        while pos < bytes.len() && (bytes[pos].is_ascii_whitespace() || bytes[pos] == b'#') {
            if bytes[pos] == b'#' {
                while pos < bytes.len() && bytes[pos] != b'\n' {
                    pos += 1;
                }
            } else {
                pos += 1;
            }
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        ensure!(
            pos > start,
            "PGM header ends after {} of 4 fields",
            tokens.len()
        );
        tokens.push(std::str::from_utf8(&bytes[start..pos]).context("PGM header is not text")?);
    }
    ensure!(tokens[0] == "P5", "not a binary PGM: magic {:?}", tokens[0]);
    let w: usize = tokens[1]
        .parse()
        .with_context(|| format!("PGM width {:?}", tokens[1]))?;
    let h: usize = tokens[2]
        .parse()
        .with_context(|| format!("PGM height {:?}", tokens[2]))?;
    let maxval: u32 = tokens[3]
        .parse()
        .with_context(|| format!("PGM maxval {:?}", tokens[3]))?;
    ensure!(
        (1..256).contains(&maxval),
        "PGM maxval {maxval} needs one byte per pixel"
    );
    let n = w.checked_mul(h).filter(|&n| n <= MAX_PIXELS);
    let n = n.with_context(|| format!("PGM of {w} × {h} pixels is too large"))?;
    // Exactly one whitespace byte separates the header from the pixels.
    pos += 1;
    let available = bytes.len().saturating_sub(pos);
    ensure!(
        available >= n,
        "PGM declares {n} pixels, {available} bytes follow the header"
    );
    Ok((w, h, bytes[pos..pos + n].to_vec()))
}

/// Reads a map_server pair back, classifying each pixel as map_server does
/// in trinary mode.
pub fn read_ros_map(yaml_path: &Path) -> anyhow::Result<LoadedMap> {
    let text = fs::read_to_string(yaml_path)
        .with_context(|| format!("reading {}", yaml_path.display()))?;
    let meta = parse_ros_yaml(&text).with_context(|| format!("parsing {}", yaml_path.display()))?;
    let image: PathBuf = match yaml_path.parent() {
        Some(dir) => dir.join(&meta.image),
        None => PathBuf::from(&meta.image),
    };
    let bytes = fs::read(&image).with_context(|| format!("reading {}", image.display()))?;
    let (width, height, pixels) =
        parse_pgm(&bytes).with_context(|| format!("parsing {}", image.display()))?;
    let classes = pixels
        .iter()
        .map(|&v| {
            let p = if meta.negate {
                f64::from(v) / 255.0
            } else {
                f64::from(255 - v) / 255.0
            };
            if p > meta.occupied_thresh {
                Occupancy::Occupied
            } else if p < meta.free_thresh {
                Occupancy::Free
            } else {
                Occupancy::Unknown
            }
        })
        .collect();
    Ok(LoadedMap {
        meta,
        width,
        height,
        classes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn surface_centres_are_the_occupied_layer_facing_free_space() {
        // Three rows of free cells above a wall three cells thick, unknown
        // below it; a pillar of one occupied cell in the free rows.
        use Occupancy::{Free as F, Occupied as O, Unknown as U};
        let rows = [
            [F, F, F, F],
            [F, O, F, F],
            [F, F, F, F],
            [O, O, O, O],
            [O, O, O, O],
            [O, O, O, U],
        ];
        let map = LoadedMap {
            meta: RosMapMeta {
                image: "m.pgm".into(),
                resolution_m: 0.5,
                origin: [10.0, 20.0, 0.0],
                occupied_thresh: YAML_OCCUPIED_THRESH,
                free_thresh: YAML_FREE_THRESH,
                negate: false,
                mode: "trinary".into(),
            },
            width: 4,
            height: rows.len(),
            classes: rows.iter().flatten().copied().collect(),
        };
        assert_eq!(map.occupied_centres().len(), 12);
        let mut s = map.surface_centres();
        s.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
        // The wall's top row is 2 rows above the bottom: y = 20 + 2.5 * 0.5.
        let mut want = vec![(10.75, 22.25)];
        want.extend((0..4).map(|c| (10.25 + 0.5 * f64::from(c), 21.25)));
        want.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
        assert_eq!(s, want);
    }

    #[test]
    fn pgm_parser_skips_comments_and_refuses_short_or_huge_images() {
        let (w, h, px) =
            parse_pgm(b"P5\n# a comment\n3 2\n# another\n255\n\x00\x01\x02\x03\x04\x05")
                .expect("parse");
        assert_eq!((w, h), (3, 2));
        assert_eq!(px, vec![0, 1, 2, 3, 4, 5]);
        let short = parse_pgm(b"P5 3 2 255\n\x00\x01").expect_err("short");
        assert!(
            format!("{short:#}").contains("6 pixels, 2 bytes"),
            "{short:#}"
        );
        assert!(parse_pgm(b"P5 100000 100000 255\n").is_err());
        assert!(parse_pgm(b"P2 1 1 255\n0").is_err());
    }

    #[test]
    fn yaml_parser_reads_what_map_saver_writes() {
        let m = parse_ros_yaml(
            "image: lab.pgm\nresolution: 0.050000\norigin: [-12.2, -3.5, 0.000000]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .expect("parse");
        assert_eq!(m.image, "lab.pgm");
        assert_eq!(m.origin, [-12.2, -3.5, 0.0]);
        assert!(!m.negate);
        let e = parse_ros_yaml("image: a.pgm\nresolution: 0.05\n").expect_err("missing");
        assert!(format!("{e:#}").contains("origin"), "{e:#}");
    }
}
