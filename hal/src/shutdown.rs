//! The drivers' shutdown signal: a tokio watch of `bool`.
//!
//! Owns the two questions every driver loop asks: "was shutdown asked for?"
//! (also true once the sender is gone, so a driver whose owner died stops
//! rather than spinning) and "wake me when it is". Never blocks.

use tokio::sync::watch;

/// True once shutdown was asked for, or whoever could ask has gone away.
pub fn shutdown_requested(rx: &watch::Receiver<bool>) -> bool {
    *rx.borrow() || rx.has_changed().is_err()
}

/// Completes when shutdown is asked for; never, when `listen` is false or it
/// already was (the caller checks [`shutdown_requested`] at the top of its
/// loop, so a signal that came while it was busy is not missed).
pub async fn shutdown_signal(rx: &mut watch::Receiver<bool>, listen: bool) {
    if listen && !shutdown_requested(rx) {
        let _ = rx.changed().await;
    } else {
        std::future::pending::<()>().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dropped_sender_counts_as_shutdown() {
        let (tx, rx) = watch::channel(false);
        assert!(!shutdown_requested(&rx));
        tx.send(true).expect("receiver alive");
        assert!(shutdown_requested(&rx));
        let (tx2, rx2) = watch::channel(false);
        drop(tx2);
        assert!(shutdown_requested(&rx2));
        drop(tx);
    }
}
