//! Atomic file writes: temp file in the same directory, fsync, rename, fsync dir.
//!
//! Every file the daemon writes (maps, trajectories, summaries, checkpoints)
//! goes through here. A reader (or a restart after a power cut) sees either
//! the old file or the new one, never a torn one.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh temp name beside `path`: `NAME.PID.N.tmp` (this process's id
/// and a counter), which [`temp_file_pid`] recognises.
pub fn temp_path(path: &Path) -> io::Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let mut tmp = name.to_os_string();
    tmp.push(format!(".{}.{}.tmp", std::process::id(), n));
    Ok(path.with_file_name(tmp))
}

/// Whether `name` is one of [`temp_path`]'s names, `NAME.PID.N.tmp` (NAME
/// non-empty, PID and N decimal), and the PID in it.
pub fn temp_file_pid(name: &str) -> Option<u32> {
    let rest = name.strip_suffix(".tmp")?;
    let (rest, n) = rest.rsplit_once('.')?;
    let (stem, pid) = rest.rsplit_once('.')?;
    let decimal = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if stem.is_empty() || !decimal(n) || !decimal(pid) {
        return None;
    }
    pid.parse().ok()
}

/// Writes a file atomically; `fill` writes the contents into the temp file.
///
/// On any error the temp file is removed and the old file (if any) is left
/// untouched.
pub fn write_atomic_with<F>(path: &Path, fill: F) -> io::Result<()>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let tmp = temp_path(path)?;
    let result = (|| {
        let file = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        let mut w = io::BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, path)?;
        // Make the rename itself durable.
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("fusemap-atomic-{}-{}", name, std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).expect("scratch dir");
        d
    }

    #[test]
    fn write_atomic_replaces_contents_and_leaves_no_temp_file() {
        let d = scratch("replace");
        let p = d.join("map.pgm");
        write_atomic(&p, b"old").expect("first write");
        write_atomic(&p, b"new contents").expect("second write");
        assert_eq!(fs::read(&p).expect("read"), b"new contents");
        let names: Vec<_> = fs::read_dir(&d)
            .expect("ls")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names.len(), 1, "temp files left behind: {names:?}");
        fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn temp_names_are_recognised_only_in_their_own_pattern() {
        let made = temp_path(Path::new("/x/laser.pgm")).expect("name");
        let made = made.file_name().and_then(|n| n.to_str()).expect("utf-8");
        assert_eq!(temp_file_pid(made), Some(std::process::id()));
        assert_eq!(temp_file_pid("laser.pgm.4242.7.tmp"), Some(4242));
        assert_eq!(temp_file_pid("00000003.1.0.tmp"), Some(1));
        for other in [
            "notes.tmp",
            ".1.2.tmp",
            "laser.pgm.x.7.tmp",
            "laser.pgm.12..tmp",
            "laser.pgm.12.3",
            "laser.pgm",
        ] {
            assert_eq!(temp_file_pid(other), None, "{other}");
        }
    }

    #[test]
    fn failed_fill_keeps_the_old_file() {
        let d = scratch("fail");
        let p = d.join("traj.tum");
        write_atomic(&p, b"good").expect("first write");
        let err = write_atomic_with(&p, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("disk on fire"))
        });
        assert!(err.is_err());
        assert_eq!(fs::read(&p).expect("read"), b"good");
        assert_eq!(fs::read_dir(&d).expect("ls").count(), 1);
        fs::remove_dir_all(&d).ok();
    }
}
