//! What the mock devices share: the [`Handle`] on a device's state, and
//! what a test can do to its line (garbage between frames, frames with a
//! wrong checksum, frames dropped, silence, an unplugged cable).
//!
//! Owns the fault counters and how they apply to the next outgoing frame,
//! and the handle's fault-injection methods. It never encodes a frame
//! itself: each mock corrupts its own checksum.

use std::io;
use std::ops::{Deref, DerefMut};
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::io::{AsyncRead, AsyncReadExt};

/// One read from a mock's link: the bytes read, `None` at the end of the
/// stream (the host closed its end).
pub(crate) async fn read_chunk<L: AsyncRead + Unpin>(
    link: &mut L,
    buf: &mut [u8],
) -> io::Result<Option<usize>> {
    let n = link.read(buf).await?;
    Ok((n > 0).then_some(n))
}

/// The faults waiting to be applied, kept in a mock's state.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LineFaults {
    /// Bytes to write before the next frame.
    pub garbage: Vec<u8>,
    /// Send the next n frames with a wrong checksum.
    pub corrupt_next: u32,
    /// Silently drop the next n frames.
    pub drop_next: u32,
    /// Send nothing while true (and, for a scanner, hear nothing).
    pub silent: bool,
    /// Set to end the mock's run: it drops its link, like an unplugged
    /// cable, and keeps its state for the next run.
    pub unplugged: bool,
}

/// How the next frame goes out.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Outgoing {
    /// Injected garbage to write first.
    pub garbage: Vec<u8>,
    /// Send the frame at all.
    pub send: bool,
    /// Send it with a wrong checksum.
    pub corrupt: bool,
}

impl LineFaults {
    /// Takes what applies to the next frame: the pending garbage, and one
    /// drop or one corruption if any is due.
    pub fn next_frame(&mut self) -> Outgoing {
        let garbage = std::mem::take(&mut self.garbage);
        if self.drop_next > 0 {
            self.drop_next -= 1;
            return Outgoing {
                garbage,
                send: false,
                corrupt: false,
            };
        }
        let corrupt = self.corrupt_next > 0;
        if corrupt {
            self.corrupt_next -= 1;
        }
        Outgoing {
            garbage,
            send: true,
            corrupt,
        }
    }
}

/// A mock device's state and the faults injected on its line. It reads
/// as the device's own state (`Deref`), so `state().baud` and
/// `state().faults` both work through a [`Handle`].
#[derive(Debug, Default)]
pub struct State<T> {
    /// The faults waiting to be applied.
    pub faults: LineFaults,
    /// The device's own state.
    pub device: T,
}

impl<T> Deref for State<T> {
    type Target = T;

    fn deref(&self) -> &T {
        &self.device
    }
}

impl<T> DerefMut for State<T> {
    fn deref_mut(&mut self) -> &mut T {
        &mut self.device
    }
}

/// A handle on a mock device's state, shared with the running mock: a test
/// reads the truth and injects faults through it, and can plug the same
/// device into a new link. Cheap to clone.
#[derive(Debug)]
pub struct Handle<T> {
    state: Arc<Mutex<State<T>>>,
}

impl<T> Clone for Handle<T> {
    fn clone(&self) -> Self {
        Handle {
            state: self.state.clone(),
        }
    }
}

impl<T> Handle<T> {
    /// A handle on a device in state `device`, no fault pending.
    pub fn new(device: T) -> Handle<T> {
        Handle {
            state: Arc::new(Mutex::new(State {
                faults: LineFaults::default(),
                device,
            })),
        }
    }

    /// Locks the state for reading or changing.
    pub fn state(&self) -> MutexGuard<'_, State<T>> {
        // A poisoned lock only means a test thread panicked.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Writes these bytes before the next frame (garbage on the line).
    pub fn inject_garbage(&self, bytes: &[u8]) {
        self.state().faults.garbage.extend_from_slice(bytes);
    }

    /// Sends the next `n` frames with a wrong checksum.
    pub fn corrupt_next(&self, n: u32) {
        self.state().faults.corrupt_next += n;
    }

    /// Drops the next `n` frames silently.
    pub fn drop_next(&self, n: u32) {
        self.state().faults.drop_next += n;
    }

    /// Stops (or resumes) sending anything.
    pub fn set_silent(&self, silent: bool) {
        self.state().faults.silent = silent;
    }

    /// Ends the mock's run; its link is dropped, its state kept.
    pub fn unplug(&self) {
        self.state().faults.unplugged = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_drop_takes_the_garbage_and_spares_the_corruption() {
        let mut f = LineFaults {
            garbage: vec![1, 2],
            corrupt_next: 1,
            drop_next: 1,
            ..LineFaults::default()
        };
        let first = f.next_frame();
        assert_eq!((first.garbage, first.send), (vec![1, 2], false));
        let second = f.next_frame();
        assert!(second.send && second.corrupt && second.garbage.is_empty());
        assert!(!f.next_frame().corrupt);
    }
}
