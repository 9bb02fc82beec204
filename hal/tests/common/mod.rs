//! The rig the driver tests share (`rflex_driver`, `lms2xx_driver`): the
//! one driver over an in-memory link that the test plugs into a slot, in
//! paused tokio time, and the events it has published so far. Each test
//! file wraps it with its own mock device.

use std::future::Future;
use std::io;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver};
use fusemap_hal::clock::TokioClock;
use fusemap_hal::device::{Event, EventOf, Session};
use fusemap_hal::driver::{self, DriverConfig, DriverCounters, DriverIo, DriverSummary};
use fusemap_hal::latest::LatestReceiver;
use fusemap_hal::transport::MemLink;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// Where the test puts the host end of the next link the driver opens.
pub type Slot = Arc<Mutex<Option<MemLink>>>;

/// A running driver and what it has said.
pub struct DriverRig<S: Session> {
    pub events: Receiver<EventOf<S>>,
    shutdown: watch::Sender<bool>,
    driver: JoinHandle<io::Result<DriverSummary<S>>>,
    pub counters: Arc<DriverCounters>,
    pub slot: Slot,
    /// Every event taken from the channel so far, in order.
    pub seen: Vec<EventOf<S>>,
}

impl<S: Session> DriverRig<S>
where
    EventOf<S>: std::fmt::Debug,
{
    /// Starts a driver with `cfg` (and `commands`, for a device that takes
    /// them) whose opens take the link in `slot`, failing while it is empty;
    /// `spawn` runs it on the test's runtime.
    pub fn start<C>(
        slot: Slot,
        cfg: DriverConfig<C>,
        commands: Option<LatestReceiver<S::Command>>,
        spawn: impl FnOnce(DriverRun<C, S>) -> JoinHandle<io::Result<DriverSummary<S>>>,
    ) -> DriverRig<S> {
        let (ev_tx, events) = bounded(4096);
        let (shutdown, sd_rx) = watch::channel(false);
        let counters = Arc::new(DriverCounters::default());
        let io = DriverIo {
            events: ev_tx,
            commands,
            shutdown: sd_rx,
            clock: Arc::new(TokioClock::new()),
            counters: counters.clone(),
        };
        let driver = spawn(DriverRun {
            slot: slot.clone(),
            cfg,
            io,
        });
        DriverRig {
            events,
            shutdown,
            driver,
            counters,
            slot,
            seen: vec![],
        }
    }

    /// Takes what the driver published since the last look.
    pub fn take_events(&mut self) {
        self.seen.extend(self.events.try_iter());
    }

    /// Waits (simulated time) for an event after the ones seen so far.
    pub async fn wait_for(
        &mut self,
        what: &str,
        timeout: Duration,
        f: impl Fn(&EventOf<S>) -> bool,
    ) {
        let start = self.seen.len();
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            if self.seen[start..].iter().any(&f) {
                return;
            }
            assert!(
                tokio::time::Instant::now() < deadline,
                "timed out waiting for {what}; events: {:?}",
                self.seen[start..]
                    .iter()
                    .filter(|e| !matches!(e, Event::Data(_)))
                    .collect::<Vec<_>>()
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
            self.take_events();
        }
    }

    /// The faults (`Down` and `Warning`) seen so far.
    pub fn faults(&self) -> Vec<&S::Fault> {
        self.seen
            .iter()
            .filter_map(|e| match e {
                Event::Down(f) | Event::Warning(f) => Some(f),
                _ => None,
            })
            .collect()
    }

    /// Asks the driver to stop and gives its summary once it has (within
    /// `timeout`), then `settle` more so the mock acts on what was sent last.
    pub async fn stop(self, timeout: Duration, settle: Duration) -> DriverSummary<S> {
        self.shutdown.send(true).expect("driver alive");
        let s = tokio::time::timeout(timeout, self.driver)
            .await
            .expect("driver stops in time")
            .expect("no panic")
            .expect("clean stop");
        tokio::time::sleep(settle).await;
        s
    }
}

/// What [`DriverRig::start`] hands the test to spawn: a driver with its
/// configuration and channels, its opens taking the link in the slot.
pub struct DriverRun<C, S: Session> {
    slot: Slot,
    cfg: DriverConfig<C>,
    io: DriverIo<S>,
}

impl<C: Clone, S: Session + From<C>> DriverRun<C, S> {
    /// The driver's run, for `tokio::spawn`.
    pub fn run(self) -> impl Future<Output = io::Result<DriverSummary<S>>> {
        let slot = self.slot;
        let open = move || {
            let link = slot.lock().expect("slot").take();
            async move { link.ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, "no device")) }
        };
        driver::run(open, self.cfg, self.io)
    }
}
