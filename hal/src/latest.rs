//! A latest-value channel on crossbeam: the newest value wins, older ones are
//! dropped and counted.
//!
//! Owns the "only the newest matters" link between threads (velocity
//! commands, poses). Lock-free: a bounded(1) crossbeam channel whose sender
//! also holds a receiver to evict the stale value. Never blocks either side.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};

/// Sending half.
#[derive(Clone, Debug)]
pub struct LatestSender<T> {
    tx: Sender<T>,
    evict: Receiver<T>,
    replaced: Arc<AtomicU64>,
}

/// Receiving half.
#[derive(Clone, Debug)]
pub struct LatestReceiver<T> {
    rx: Receiver<T>,
    replaced: Arc<AtomicU64>,
}

/// A connected pair.
pub fn latest<T>() -> (LatestSender<T>, LatestReceiver<T>) {
    let (tx, rx) = bounded(1);
    let replaced = Arc::new(AtomicU64::new(0));
    (
        LatestSender {
            tx,
            evict: rx.clone(),
            replaced: replaced.clone(),
        },
        LatestReceiver { rx, replaced },
    )
}

impl<T> LatestSender<T> {
    /// Publishes `v`, replacing an unread older value.
    pub fn send(&self, v: T) {
        let mut v = v;
        // Two rounds suffice: after evicting, only a racing sender can refill.
        for _ in 0..3 {
            match self.tx.try_send(v) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) => {
                    if self.evict.try_recv().is_ok() {
                        self.replaced.fetch_add(1, Ordering::Relaxed);
                    }
                    v = back;
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
        self.replaced.fetch_add(1, Ordering::Relaxed);
    }
}

impl<T> LatestReceiver<T> {
    /// The newest value not yet taken, if any.
    pub fn take(&self) -> Option<T> {
        self.rx.try_recv().ok()
    }

    /// The underlying receiver, for `select!` with timeouts.
    pub fn receiver(&self) -> &Receiver<T> {
        &self.rx
    }

    /// How many values were replaced before anyone read them.
    pub fn replaced(&self) -> u64 {
        self.replaced.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_value_wins_and_replacements_are_counted() {
        let (tx, rx) = latest();
        tx.send(1);
        tx.send(2);
        tx.send(3);
        assert_eq!(rx.take(), Some(3));
        assert_eq!(rx.take(), None);
        assert_eq!(rx.replaced(), 2);
    }
}
