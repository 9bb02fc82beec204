//! The MCAP file of a run: one schema and channel per entry of
//! [`super::foxglove::CHANNELS`], JSON messages in chunks.
//!
//! Owns the `mcap` crate's writer and its settings. A chunk is closed (and
//! handed to the kernel) at every [`McapFile::flush`], which the recorder
//! calls once a second, so a run killed mid-way leaves a file whose chunks
//! up to the last second read back (`mcap recover`); [`McapFile::finish`]
//! writes the summary and footer of a run that ends normally. Chunks are
//! compressed with zstd when the crate is built with the `mcap-zstd`
//! feature and the config asks for it (see `BENCHMARKS.md` for what it
//! costs and saves).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use anyhow::Context;

use super::foxglove::{Channel, CHANNELS};

/// Chunk compression.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    /// Plain chunks.
    None,
    /// zstd chunks (the `mcap-zstd` feature).
    Zstd,
}

impl Default for Compression {
    /// zstd when built in.
    fn default() -> Self {
        Compression::best_available()
    }
}

impl Compression {
    /// True when this build can write it.
    pub fn available(self) -> bool {
        match self {
            Compression::None => true,
            Compression::Zstd => cfg!(feature = "mcap-zstd"),
        }
    }

    /// The best this build can do.
    pub fn best_available() -> Compression {
        if Compression::Zstd.available() {
            Compression::Zstd
        } else {
            Compression::None
        }
    }

    fn to_mcap(self) -> Option<mcap::Compression> {
        match self {
            Compression::None => None,
            #[cfg(feature = "mcap-zstd")]
            Compression::Zstd => Some(mcap::Compression::Zstd),
            #[cfg(not(feature = "mcap-zstd"))]
            Compression::Zstd => None,
        }
    }
}

/// An MCAP file being written.
pub struct McapFile {
    writer: mcap::Writer<BufWriter<File>>,
    /// The MCAP channel id of each of [`CHANNELS`].
    ids: Vec<u16>,
    sequence: u32,
}

/// The largest chunk before one is closed anyway (the recorder closes one
/// every second; this bounds a burst).
const CHUNK_BYTES: u64 = 4 * 1024 * 1024;

impl McapFile {
    /// Creates (or replaces) `path`, with every schema and channel.
    pub fn create(path: &Path, compression: Compression) -> anyhow::Result<McapFile> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let file = File::create(path)?;
        let mut writer = mcap::WriteOptions::new()
            .compression(compression.to_mcap())
            .chunk_size(Some(CHUNK_BYTES))
            .profile("")
            .library(concat!("fusemapd ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(256 * 1024, file))?;
        let mut ids = Vec::with_capacity(CHANNELS.len());
        for c in &CHANNELS {
            let schema = writer.add_schema(c.schema_name, "jsonschema", c.schema.as_bytes())?;
            ids.push(writer.add_channel(schema, c.topic, "json", &BTreeMap::new())?);
        }
        Ok(McapFile {
            writer,
            ids,
            sequence: 0,
        })
    }

    /// Writes one message on `ch`, at `t_ns` since the epoch.
    pub fn write(&mut self, ch: Channel, t_ns: u64, data: &[u8]) -> anyhow::Result<()> {
        let id = self.ids[ch as usize];
        self.sequence = self.sequence.wrapping_add(1);
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: self.sequence,
                log_time: t_ns,
                publish_time: t_ns,
            },
            data,
        )?;
        Ok(())
    }

    /// Closes the chunk being filled and hands the file's buffer to the
    /// kernel.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.writer.flush()?;
        Ok(())
    }

    /// Writes the summary and the footer; the file's size.
    pub fn finish(mut self) -> anyhow::Result<u64> {
        self.writer.finish()?;
        let mut inner = self.writer.into_inner();
        inner.flush()?;
        let bytes = inner.stream_position()?;
        inner.get_ref().sync_all()?;
        Ok(bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_writer_leaves_every_flushed_chunk_readable() {
        let dir = std::env::temp_dir().join(format!("fusemap-mcap-kill-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("run.mcap");
        let mut f = McapFile::create(&path, Compression::best_available()).expect("create");
        for i in 0..50u64 {
            f.write(Channel::Pose, i * 1_000_000, br#"{"a":1}"#)
                .expect("write");
        }
        f.flush().expect("flush");
        for i in 50..60u64 {
            f.write(Channel::Pose, i * 1_000_000, br#"{"a":2}"#)
                .expect("write");
        }
        // Killed: no summary, no footer, the open chunk never written.
        std::mem::forget(f);
        let bytes = std::fs::read(&path).expect("read");
        let mut ok = 0;
        for m in mcap::MessageStream::new(&bytes).expect("starts as MCAP") {
            match m {
                Ok(m) => {
                    assert_eq!(m.channel.topic, "/pose");
                    assert_eq!(m.log_time, ok * 1_000_000);
                    ok += 1;
                }
                Err(_) => break,
            }
        }
        assert_eq!(ok, 50);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
