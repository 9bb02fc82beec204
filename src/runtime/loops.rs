//! The loop-closure thread: the back end ([`crate::loops::Backend`]) off
//! the real-time threads.
//!
//! Owns the thread's loop: take the nodes and sweeps the mapping thread
//! sent (never blocking it: the channel is unbounded and the mapping side
//! only sends), search them for loops, optimise when a loop was accepted,
//! and hand the solution back through a latest-value slot that the mapping
//! thread reads on its next scan. The thread never touches the disk and
//! never holds a lock the loops need. At the end of a run it gives the
//! back end back ([`rejoin`]) for the final solve and the redraw. Under
//! simulated time the back end is not moved here: it stays inline and is
//! stepped after each mapping tick ([`step_simulated`]), not inside it, so
//! a run repeats exactly and the tick's timing is the frontend's.

use std::thread;
use std::time::Duration;

use anyhow::Context;
use crossbeam_channel::{bounded, unbounded, Receiver, RecvTimeoutError, Sender};
use tracing::{info, warn};

use crate::hal::latest::{latest, LatestSender};
use crate::loops::front::{Link, LiveRedraw, ToBackend};
use crate::loops::{Backend, LoopStats, Solution};
use crate::mapping::MapperConfig;
use crate::pipeline::Pipeline;

/// The running thread.
pub struct LoopThread {
    handle: thread::JoinHandle<Backend>,
}

/// Moves `pipeline`'s inline back end onto its own thread. `None` without
/// loop closure.
pub fn spawn(pipeline: &mut Pipeline) -> anyhow::Result<Option<LoopThread>> {
    // Resumed from pictures without a graph: the loaded maps have no
    // scans to redraw them from.
    let mapper_cfg = pipeline.live_redraw_config();
    let Some(front) = pipeline.loops_mut() else {
        return Ok(None);
    };
    let (tx, rx) = unbounded::<ToBackend>();
    let (sol_tx, sol_rx) = latest::<Solution>();
    let (stats_tx, stats_rx) = bounded::<LoopStats>(1);
    let (redraw_tx, redraw_rx) = latest::<LiveRedraw>();
    let remote = Link::Remote {
        tx,
        solutions: sol_rx,
        stats: stats_rx,
        last_stats: Box::default(),
        redraws: redraw_rx,
    };
    let Some(backend) = front.replace_link(remote) else {
        return Ok(None);
    };
    let handle = thread::Builder::new()
        .name("fusemap-loops".into())
        .spawn(move || {
            serve(
                backend,
                rx,
                Replies {
                    solutions: sol_tx,
                    stats: stats_tx,
                    redraws: redraw_tx,
                    mapper: mapper_cfg,
                },
            )
        })
        .context("starting the loop-closure thread")?;
    Ok(Some(LoopThread { handle }))
}

/// Simulated time: the back end stays inline but is stepped by
/// [`step_simulated`] after each mapping tick instead of inside it.
pub fn defer(pipeline: &mut Pipeline) {
    if let Some(front) = pipeline.loops_mut() {
        front.defer_steps();
    }
}

/// Simulated time: the searches and the solve waiting since the last
/// tick, outside the tick (so its timing is the frontend's alone).
pub fn step_simulated(pipeline: &mut Pipeline) {
    let solved = pipeline
        .loops_mut()
        .is_some_and(|front| front.step_inline());
    if solved {
        pipeline.redraw_live();
    }
}

/// Ends the thread (the mapping loop has stopped) and puts its back end,
/// with everything sent to it, back inline in `pipeline`.
pub fn rejoin(pipeline: &mut Pipeline, t: Option<LoopThread>) {
    let Some(t) = t else { return };
    let Some(front) = pipeline.loops_mut() else {
        return;
    };
    // A closed sender ends the thread once it has drained the channel.
    let (dead, _) = unbounded();
    let _ = front.close_sender(dead);
    match t.handle.join() {
        Ok(backend) => {
            info!(
                nodes = backend.node_count(),
                loops = backend.stats().loops_accepted,
                "loop closure: the back end is back for the final solve"
            );
            front.replace_link(Link::Inline(Box::new(backend)));
        }
        Err(_) => warn!("the loop-closure thread panicked: the online trajectory stands"),
    }
}

/// Where the thread's results go.
struct Replies {
    solutions: LatestSender<Solution>,
    stats: Sender<LoopStats>,
    redraws: LatestSender<LiveRedraw>,
    /// The mapping core's settings for redrawing the live maps; `None`
    /// when they are not to be redrawn.
    mapper: Option<MapperConfig>,
}

fn serve(mut backend: Backend, rx: Receiver<ToBackend>, out: Replies) -> Backend {
    loop {
        // Take everything that is there, then work; wait when idle.
        let first = match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(m) => Some(m),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        for m in first.into_iter().chain(rx.try_iter()) {
            take(&mut backend, m);
        }
        if let Some(s) = backend.step() {
            out.solutions.send(s);
            if let Some((mapper, nodes, frame)) =
                out.mapper.as_ref().and_then(|cfg| backend.redraw_live(cfg))
            {
                out.redraws.send(LiveRedraw {
                    mapper,
                    nodes,
                    frame,
                });
            }
        }
        let _ = out.stats.try_send(backend.stats());
    }
    for m in rx.try_iter() {
        take(&mut backend, m);
    }
    backend
}

fn take(backend: &mut Backend, m: ToBackend) {
    match m {
        ToBackend::Node {
            stamp,
            online,
            scan,
            information,
        } => {
            backend.add_node(stamp, online, information, scan);
        }
        ToBackend::Sweep(kept) => backend.add_kept_sweep(kept),
    }
}
