//! The mock devices on pseudo-terminals, for testing other software:
//! `fusemapd mock rflex|lms --link PATH`.
//!
//! Owns `fusemapd mock …`: it makes a pty pair, points a symlink at the
//! slave end so other software can open it like a serial port, serves the
//! mock device on the master end until SIGINT or SIGTERM, and removes the
//! symlink on the way out. The pty's slave end stays open here for the whole
//! run, so a client may close and reopen the port freely.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use fusemap_hal::rflex::{MockBase, MockBaseConfig};
use fusemap_hal::world::WallWorld;
use tokio_serial::SerialPort;
use tracing::info;

pub mod lms;

/// Makes `link` a symlink to `target`, replacing an old symlink atomically.
/// Refuses to replace anything that is not a symlink.
pub fn replace_symlink(target: &str, link: &Path) -> anyhow::Result<()> {
    if let Ok(meta) = std::fs::symlink_metadata(link) {
        if !meta.file_type().is_symlink() {
            bail!(
                "{} exists and is not a symlink; refusing to replace it",
                link.display()
            );
        }
    }
    let mut tmp_name = link
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    let tmp = link.with_file_name(tmp_name);
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)
        .with_context(|| format!("creating symlink {}", tmp.display()))?;
    std::fs::rename(&tmp, link)
        .with_context(|| format!("renaming symlink to {}", link.display()))?;
    Ok(())
}

pub(crate) async fn wait_for_signal() -> anyhow::Result<&'static str> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("installing SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("installing SIGINT handler")?;
    Ok(tokio::select! {
        _ = term.recv() => "SIGTERM",
        _ = int.recv() => "SIGINT",
    })
}

/// `fusemapd mock rflex --link PATH`: a mock Magellan Pro base on a pty.
pub fn serve_mock_rflex(link: &Path, seed: u64) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the I/O runtime")?;
    rt.block_on(async {
        let (master, slave) = tokio_serial::SerialStream::pair().context("creating a pseudo-terminal")?;
        let slave_path = slave.name().context("the pseudo-terminal has no slave path")?;
        replace_symlink(&slave_path, link)?;
        info!(link = %link.display(), pty = %slave_path, "mock rflex: Magellan Pro base at 115200 baud");
        let mock = MockBase::new(
            MockBaseConfig {
                seed,
                ..MockBaseConfig::default()
            },
            Arc::new(WallWorld::default_room()),
        );
        let handle = mock.handle();
        let served = tokio::select! {
            r = mock.run(master) => r.context("serving the mock base"),
            s = wait_for_signal() => {
                info!(signal = s?, "mock rflex: stopping");
                Ok(())
            }
        };
        let st = handle.state();
        info!(
            frames_sent = st.frames_sent,
            commands = st.commands.len(),
            pose_x_m = st.true_pose.x_m,
            pose_y_m = st.true_pose.y_m,
            "mock rflex: done"
        );
        drop(st);
        drop(slave);
        let _ = std::fs::remove_file(link);
        served
    })
}
