//! Stopping on SIGINT and SIGTERM, for every subcommand that runs long.
//!
//! Owns the signal thread: a small current-thread tokio runtime that sets a
//! shared flag on the first signal (the caller stops, stopping the robot
//! first and writing what it has) and exits at once, status 130, on a
//! second, for a run that does not stop soon enough.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;

/// A stop flag set by SIGINT or SIGTERM; `what` ends the line printed on
/// the first signal ("writing what the replay has so far").
pub fn stop_on_signals(what: &'static str) -> anyhow::Result<Arc<AtomicBool>> {
    use tokio::signal::unix::{signal, SignalKind};
    let flag = Arc::new(AtomicBool::new(false));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the signal thread's runtime")?;
    // Registered before returning, so a signal straight after is caught.
    let (mut int, mut term) = {
        let _guard = rt.enter();
        (
            signal(SignalKind::interrupt()).context("listening for SIGINT")?,
            signal(SignalKind::terminate()).context("listening for SIGTERM")?,
        )
    };
    let f = Arc::clone(&flag);
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            rt.block_on(async move {
                loop {
                    tokio::select! {
                        _ = int.recv() => {}
                        _ = term.recv() => {}
                    }
                    if f.swap(true, Ordering::SeqCst) {
                        std::process::exit(130);
                    }
                    eprintln!("fusemapd: stopping; {what}");
                }
            })
        })
        .context("spawning the signal thread")?;
    Ok(flag)
}
