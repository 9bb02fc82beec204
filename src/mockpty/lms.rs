//! `fusemapd mock lms`: the mock SICK LMS 291 on a pseudo-terminal.
//!
//! Owns the stand-alone laser mock: it makes a pty pair, points a symlink
//! at the slave end so any LMS 2xx driver (ours, sicktoolbox, Player,
//! GearBox) can open it like a serial port, and serves [`MockLms`] on the
//! master end until SIGINT or SIGTERM, removing the symlink on the way out.
//! The slave end stays open here for the whole run, both so a client may
//! close and reopen the port and because the mock reads the client's line
//! rate from it (a pty shares one termios between its ends' users, and does
//! not garble bytes sent at the wrong rate, so the mock emulates that). It
//! never touches the rflex mock; it reuses [`super`]'s symlink and signal
//! helpers. Behaviour: `firmware-notes/lms291.md` §10.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use fusemap_hal::lms2xx::message::BaudRate;
use fusemap_hal::lms2xx::{HostRate, MockLms, MockLmsConfig};
use fusemap_hal::sample::Pose2;
use fusemap_hal::world::{FixedPose, WallWorld};
use tokio_serial::SerialPort;
use tracing::info;

use super::{replace_symlink, wait_for_signal};

/// `fusemapd mock lms --link PATH [--baud B]`: a mock LMS 291 on a pty,
/// talking at `start_baud` (9600, 19200, 38400 or 500000) until told
/// otherwise; a rate other than 9600 is also its permanent rate.
pub fn serve_mock_lms(link: &Path, seed: u64, start_baud: u32) -> anyhow::Result<()> {
    let Some(baud) = BaudRate::from_bps(start_baud) else {
        bail!("--baud {start_baud}: an LMS 2xx talks at 9600, 19200, 38400 or 500000");
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the I/O runtime")?;
    rt.block_on(async {
        let (master, slave) =
            tokio_serial::SerialStream::pair().context("creating a pseudo-terminal")?;
        let slave_path = slave
            .name()
            .context("the pseudo-terminal has no slave path")?;
        replace_symlink(&slave_path, link)?;
        info!(link = %link.display(), pty = %slave_path, %baud, "mock lms: SICK LMS 291");
        let mock = MockLms::new(
            MockLmsConfig {
                seed,
                start_baud: baud,
                ..MockLmsConfig::default()
            },
            Arc::new(WallWorld::default_room()),
            Arc::new(FixedPose(Pose2::IDENTITY)),
        );
        let handle = mock.handle();
        // The slave end moves into the mock, which keeps it open for the
        // run and asks it for the rate the client set.
        let host_rate: HostRate = Box::new(move || slave.baud_rate().ok());
        let served = tokio::select! {
            r = mock.run_pty(master, host_rate) => r.context("serving the mock laser"),
            s = wait_for_signal() => {
                info!(signal = s?, "mock lms: stopping");
                Ok(())
            }
        };
        let st = handle.state();
        info!(
            scans_sent = st.scans_sent,
            requests = st.requests.len(),
            baud = %st.baud,
            "mock lms: done"
        );
        drop(st);
        let _ = std::fs::remove_file(link);
        served
    })
}
