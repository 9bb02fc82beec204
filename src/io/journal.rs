//! Append-only trajectory journals: a run's poses streamed to disk as they
//! come, so no process holds a trajectory whole (docs/outputs.md,
//! "The trajectory journal").
//!
//! Owns the journal's bytes: TUM lines ([`crate::io::tum::write_line`]),
//! appended in order and never rewritten, so the first `bytes` of a journal
//! are a valid TUM file of its first `poses` poses. A [`Mark`] names such a
//! prefix; each output generation records the mark it belongs to
//! (`journal.json`, [`crate::io::checkpoint`]), so a reader sees exactly the
//! poses of that generation however far the journal has grown since.
//! Appends go through a buffer; [`JournalWriter::sync`] flushes and fsyncs
//! them and returns the mark that is now durable. A kill or a power cut
//! can leave a torn last line (no newline): reading stops before it with a
//! warning. Any other bad line is an error that names it. Lines are at
//! most [`MAX_LINE`] bytes, so a hostile file cannot make a read allocate
//! without bound. This module never decides when to append or to sync, and
//! it is only ever called from the writer thread, the end of a run, or a
//! tool: never from the mapping or control loops.

use std::fs::{File, OpenOptions};
use std::io::{self, BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context};
use serde::{Deserialize, Serialize};
use tracing::warn;

use crate::hal::sample::{Pose2, Stamp};
use crate::io::tum;

/// The longest journal line read (a TUM line is about 75 bytes).
pub const MAX_LINE: usize = 512;

/// A prefix of a journal: its first `poses` poses, `bytes` long (always at
/// a line's end).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Mark {
    pub poses: u64,
    pub bytes: u64,
}

/// The appending end of a journal. Appends go into a buffer in memory
/// (no I/O); [`flush`](Self::flush) writes it out and
/// [`sync`](Self::sync) also fsyncs. A write that fails (a full disk) is
/// undone (the file cut back to what was written before) and its poses
/// stay buffered for the next attempt, so the file never holds a bad
/// line in its middle.
pub struct JournalWriter {
    path: PathBuf,
    file: File,
    /// Appended lines not yet in the file.
    buf: Vec<u8>,
    buf_poses: u64,
    /// What the file holds.
    written: Mark,
    /// What the last [`sync`](Self::sync) made durable.
    synced: Mark,
}

impl JournalWriter {
    /// A new, empty journal at `path` (an old file there is truncated).
    pub fn create(path: &Path) -> io::Result<JournalWriter> {
        let file = OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)?;
        Ok(JournalWriter::on(path, file, Mark::default()))
    }

    /// Continues the journal at `path` after its prefix `mark`: what lies
    /// beyond it (poses appended after the generation that recorded the
    /// mark, or a torn line) is cut off.
    pub fn resume(path: &Path, mark: Mark) -> anyhow::Result<JournalWriter> {
        let file = OpenOptions::new()
            .write(true)
            .open(path)
            .with_context(|| format!("opening the journal {}", path.display()))?;
        let len = file
            .metadata()
            .with_context(|| format!("reading {}", path.display()))?
            .len();
        ensure!(
            len >= mark.bytes,
            "{}: {len} bytes, shorter than the {} its generation records",
            path.display(),
            mark.bytes
        );
        let mut w = JournalWriter::on(path, file, mark);
        w.cut_back()
            .and_then(|()| w.file.sync_data())
            .with_context(|| format!("truncating {}", path.display()))?;
        Ok(w)
    }

    fn on(path: &Path, file: File, mark: Mark) -> JournalWriter {
        JournalWriter {
            path: path.to_path_buf(),
            file,
            buf: Vec::with_capacity(16 * 1024),
            buf_poses: 0,
            written: mark,
            synced: mark,
        }
    }

    /// Appends poses to the buffer (in the file at the next flush or sync).
    pub fn append(&mut self, poses: &[(Stamp, Pose2)]) {
        for (t, p) in poses {
            // Writing into a Vec cannot fail.
            let _ = tum::write_line(&mut self.buf, *t, p);
            self.buf_poses += 1;
        }
    }

    /// Bytes appended and not yet in the file.
    pub fn buffered_bytes(&self) -> usize {
        self.buf.len()
    }

    /// Writes the buffer into the file (no fsync). On an error the file is
    /// cut back and the buffer kept.
    pub fn flush(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        if let Err(e) = self.file.write_all(&self.buf) {
            // What part of the buffer went in is unknown: take it out.
            let _ = self.cut_back();
            return Err(e);
        }
        self.written.poses += self.buf_poses;
        self.written.bytes += self.buf.len() as u64;
        self.buf.clear();
        self.buf_poses = 0;
        Ok(())
    }

    /// Flushes and fsyncs what was appended; the durable mark.
    pub fn sync(&mut self) -> io::Result<Mark> {
        self.flush()?;
        self.file.sync_data()?;
        self.synced = self.written;
        Ok(self.synced)
    }

    /// Cuts the file back to what was written, and seeks to its end.
    fn cut_back(&mut self) -> io::Result<()> {
        self.file.set_len(self.written.bytes)?;
        io::Seek::seek(&mut self.file, io::SeekFrom::Start(self.written.bytes))?;
        Ok(())
    }

    /// The mark the last sync made durable.
    pub fn synced(&self) -> Mark {
        self.synced
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// What a read of a journal found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReadReport {
    /// The whole lines read (poses, and their bytes with comments).
    pub mark: Mark,
    /// A last line without its newline was skipped.
    pub torn: bool,
}

/// A journal (or TUM file) read pose by pose, up to a limit. A torn last
/// line is skipped with a warning; a bad line or one longer than
/// [`MAX_LINE`] is an error naming it.
pub struct JournalReader {
    path: PathBuf,
    r: BufReader<io::Take<File>>,
    line: Vec<u8>,
    n: usize,
    report: ReadReport,
    done: bool,
}

impl JournalReader {
    /// Opens `path` to read its first `limit` bytes (or all of it).
    pub fn open(path: &Path, limit: Option<u64>) -> anyhow::Result<JournalReader> {
        let file = File::open(path).with_context(|| format!("reading {}", path.display()))?;
        Ok(JournalReader {
            path: path.to_path_buf(),
            r: BufReader::with_capacity(64 * 1024, file.take(limit.unwrap_or(u64::MAX))),
            line: Vec::with_capacity(MAX_LINE + 1),
            n: 0,
            report: ReadReport::default(),
            done: false,
        })
    }

    /// The next pose and its line as written; `None` at the end.
    pub fn next_pose(&mut self) -> anyhow::Result<Option<(Stamp, Pose2, &[u8])>> {
        let path = &self.path;
        while !self.done {
            self.line.clear();
            let got = (&mut self.r)
                .take(MAX_LINE as u64 + 1)
                .read_until(b'\n', &mut self.line)
                .with_context(|| format!("reading {}", path.display()))?;
            if got == 0 {
                self.done = true;
                break;
            }
            self.n += 1;
            let n = self.n;
            if self.line.last() != Some(&b'\n') {
                ensure!(
                    self.line.len() <= MAX_LINE,
                    "{}: line {n} is longer than {MAX_LINE} bytes",
                    path.display()
                );
                // Nothing follows a line without its newline but the end.
                warn!(
                    file = %path.display(),
                    line = n,
                    bytes = self.line.len(),
                    "a torn last line (a kill during an append): skipped"
                );
                self.report.torn = true;
                self.done = true;
                break;
            }
            let pose = std::str::from_utf8(&self.line)
                .map_err(|_| anyhow::anyhow!("line {n}: not UTF-8"))
                .and_then(|s| tum::parse_line(n, s))
                .with_context(|| format!("in {}", path.display()))?;
            self.report.mark.bytes += self.line.len() as u64;
            if let Some((t, p)) = pose {
                self.report.mark.poses += 1;
                return Ok(Some((t, p, &self.line)));
            }
        }
        Ok(None)
    }

    /// What was read so far.
    pub fn report(&self) -> ReadReport {
        self.report
    }
}

/// Streams the poses of `path` (up to `limit` bytes, or all of it) into
/// `each`, with each pose's line as written (see [`JournalReader`]).
pub fn for_each_line(
    path: &Path,
    limit: Option<u64>,
    mut each: impl FnMut(Stamp, Pose2, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<ReadReport> {
    let mut r = JournalReader::open(path, limit)?;
    while let Some((t, p, line)) = r.next_pose()? {
        each(t, p, line)?;
    }
    Ok(r.report())
}

/// Streams the poses of `path` (up to `limit` bytes) into `each`.
pub fn for_each(
    path: &Path,
    limit: Option<u64>,
    mut each: impl FnMut(Stamp, Pose2),
) -> anyhow::Result<ReadReport> {
    for_each_line(path, limit, |t, p, _| {
        each(t, p);
        Ok(())
    })
}

/// Copies the whole lines of `path` (up to `limit` bytes) into `out`,
/// byte for byte, streamed.
pub fn copy_lines(path: &Path, limit: Option<u64>, out: &mut dyn Write) -> anyhow::Result<Mark> {
    let r = for_each_line(path, limit, |_, _, line| {
        out.write_all(line).context("copying the journal")
    })?;
    Ok(r.mark)
}

/// Reads a whole journal (or TUM file) into memory: for tests and tools,
/// never for a running daemon.
pub fn read_all(path: &Path, limit: Option<u64>) -> anyhow::Result<Vec<(Stamp, Pose2)>> {
    let mut v = Vec::new();
    for_each(path, limit, |t, p| v.push((t, p)))?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fusemap-journal-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("scratch");
        d
    }

    fn poses(n: usize, from: usize) -> Vec<(Stamp, Pose2)> {
        (from..from + n)
            .map(|i| {
                (
                    Stamp(i as i64 * 100_000_000),
                    Pose2::new(i as f64 * 0.01, -(i as f64) * 0.02, 0.001 * i as f64),
                )
            })
            .collect()
    }

    #[test]
    fn synced_marks_name_prefixes_that_read_back_exactly_their_poses() {
        let d = scratch("marks");
        let p = d.join("t.journal");
        let mut w = JournalWriter::create(&p).expect("create");
        w.append(&poses(5, 0));
        let m5 = w.sync().expect("sync");
        w.append(&poses(7, 5));
        let m12 = w.sync().expect("sync");
        assert_eq!(m5.poses, 5);
        assert_eq!(m12.poses, 12);
        assert_eq!(std::fs::metadata(&p).expect("meta").len(), m12.bytes);
        let first = read_all(&p, Some(m5.bytes)).expect("read");
        assert_eq!(first.len(), 5);
        assert_eq!(first[4].0, Stamp(400_000_000));
        assert_eq!(read_all(&p, None).expect("all").len(), 12);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_torn_last_line_is_skipped_and_resume_cuts_it_off() {
        let d = scratch("torn");
        let p = d.join("t.journal");
        let mut w = JournalWriter::create(&p).expect("create");
        w.append(&poses(3, 0));
        let m = w.sync().expect("sync");
        drop(w);
        // A kill in the middle of the fourth line.
        let mut f = OpenOptions::new().append(true).open(&p).expect("open");
        f.write_all(b"0.300000 0.030000 -0.06").expect("torn");
        drop(f);
        let r = for_each(&p, None, |_, _| {}).expect("read");
        assert!(r.torn);
        assert_eq!(r.mark, m);
        let mut w = JournalWriter::resume(&p, m).expect("resume");
        w.append(&poses(2, 3));
        w.sync().expect("sync");
        let all = read_all(&p, None).expect("read");
        assert_eq!(all.len(), 5);
        assert_eq!(all[3].0, Stamp(300_000_000));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_bad_line_in_the_middle_is_an_error_naming_it_and_long_lines_are_refused() {
        let d = scratch("bad");
        let p = d.join("t.journal");
        std::fs::write(
            &p,
            "1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 x 0 1\n3.0 0 0 0 0 0 0 1\n",
        )
        .expect("write");
        let e = for_each(&p, None, |_, _| {}).expect_err("bad");
        assert!(format!("{e:#}").contains("line 2"), "{e:#}");
        std::fs::write(&p, vec![b'1'; 10 * MAX_LINE]).expect("write");
        let e = for_each(&p, None, |_, _| {}).expect_err("long");
        assert!(format!("{e:#}").contains("longer than"), "{e:#}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn resuming_after_a_mark_drops_the_poses_appended_after_it() {
        let d = scratch("after");
        let p = d.join("t.journal");
        let mut w = JournalWriter::create(&p).expect("create");
        w.append(&poses(4, 0));
        let m = w.sync().expect("sync");
        w.append(&poses(4, 4));
        w.sync().expect("sync");
        drop(w);
        let w = JournalWriter::resume(&p, m).expect("resume");
        assert_eq!(w.synced(), m);
        assert_eq!(read_all(&p, None).expect("read").len(), 4);
        let short = Mark {
            poses: 9,
            bytes: m.bytes + 1000,
        };
        assert!(JournalWriter::resume(&p, short).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
