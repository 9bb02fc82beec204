//! Byte transports: the serial port, a pseudo-terminal, or an in-memory link.
//!
//! Owns the one seam between the drivers and the operating system: a byte
//! stream (`AsyncRead + AsyncWrite`) plus [`LineControl`] (baud rate, flush).
//! Two implementations, used by the same generic drivers and mocks:
//! [`tokio_serial::SerialStream`] (a real port or one end of a pty pair) and
//! [`MemLink`] (an in-memory pair for fast deterministic tests, with baud
//! mismatch garbling and an unplug switch). It never frames or parses bytes.

use std::collections::VecDeque;
use std::io;
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll, Waker};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio_serial::{SerialPort, SerialPortBuilderExt, SerialStream};

/// Control of the line beneath a byte stream.
pub trait LineControl {
    /// Changes the line rate (both directions).
    fn set_baud(&mut self, baud: u32) -> io::Result<()>;
    /// The current line rate.
    fn baud(&self) -> io::Result<u32>;
    /// Drops whatever input is buffered and not yet read.
    fn discard_input(&mut self) -> io::Result<()>;
}

/// A full-duplex byte link with line control: what a driver or mock runs on.
pub trait Link: AsyncRead + AsyncWrite + LineControl + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + LineControl + Unpin + Send> Link for T {}

impl LineControl for SerialStream {
    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        self.set_baud_rate(baud).map_err(io::Error::from)
    }

    fn baud(&self) -> io::Result<u32> {
        self.baud_rate().map_err(io::Error::from)
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.clear(tokio_serial::ClearBuffer::Input)
            .map_err(io::Error::from)
    }
}

/// Opens a serial device (or a pty slave by path) raw, 8N1, no flow control.
///
/// Must be called inside a tokio runtime.
pub fn open_serial(path: &str, baud: u32) -> io::Result<SerialStream> {
    let mut port = tokio_serial::new(path, baud)
        .data_bits(tokio_serial::DataBits::Eight)
        .parity(tokio_serial::Parity::None)
        .stop_bits(tokio_serial::StopBits::One)
        .flow_control(tokio_serial::FlowControl::None)
        .open_native_async()
        .map_err(io::Error::from)?;
    // Quirk: serialport opens with exclusive access; keep the default. Raw mode
    // (cfmakeraw) is applied by serialport on open, which is what the RFLEX
    // notes ask for (no CR/LF translation, no XON/XOFF).
    port.discard_input()?;
    Ok(port)
}

/// One direction of an in-memory link.
#[derive(Debug, Default)]
struct Pipe {
    /// Bytes in flight, each tagged with the writer's baud when it was written.
    bytes: VecDeque<(u8, u32)>,
    reader: Option<Waker>,
}

#[derive(Debug)]
struct Shared {
    /// `pipes[0]` carries a -> b, `pipes[1]` carries b -> a.
    pipes: [Pipe; 2],
    baud: [u32; 2],
    unplugged: bool,
    /// Which ends were dropped (closed gracefully: bytes sent still arrive).
    closed: [bool; 2],
    /// A tiny generator for garbling bytes sent at the wrong rate.
    noise: u32,
}

/// One end of an in-memory serial link.
///
/// Each end has its own baud rate. Bytes written at one rate and read at
/// another come out as garbage (about as many bytes as the rates' ratio
/// allows), which is what a real UART does closely enough for baud probing
/// tests. [`MemLinkHandle::unplug`] makes both ends fail like a vanished USB
/// adapter.
#[derive(Debug)]
pub struct MemLink {
    shared: Arc<Mutex<Shared>>,
    side: usize,
}

/// A handle a test keeps to cut or inspect a [`MemLink`] pair.
#[derive(Clone, Debug)]
pub struct MemLinkHandle {
    shared: Arc<Mutex<Shared>>,
}

impl MemLinkHandle {
    /// Both ends fail from now on: reads return EOF, writes `BrokenPipe`.
    pub fn unplug(&self) {
        let mut s = lock(&self.shared);
        s.unplugged = true;
        for p in s.pipes.iter_mut() {
            if let Some(w) = p.reader.take() {
                w.wake();
            }
        }
    }

    /// The baud rate each end is set to (`[a, b]`).
    pub fn bauds(&self) -> [u32; 2] {
        lock(&self.shared).baud
    }
}

fn lock(shared: &Arc<Mutex<Shared>>) -> MutexGuard<'_, Shared> {
    // A poisoned lock only means a test thread panicked; the data is plain bytes.
    shared.lock().unwrap_or_else(|e| e.into_inner())
}

impl MemLink {
    /// A connected pair, both ends at `baud`, plus the test's handle.
    pub fn pair(baud: u32) -> (MemLink, MemLink, MemLinkHandle) {
        let shared = Arc::new(Mutex::new(Shared {
            pipes: [Pipe::default(), Pipe::default()],
            baud: [baud, baud],
            unplugged: false,
            closed: [false; 2],
            noise: 0x1234_5678,
        }));
        (
            MemLink {
                shared: shared.clone(),
                side: 0,
            },
            MemLink {
                shared: shared.clone(),
                side: 1,
            },
            MemLinkHandle { shared },
        )
    }
}

impl AsyncRead for MemLink {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let side = self.side;
        let mut s = lock(&self.shared);
        if s.unplugged {
            return Poll::Ready(Ok(()));
        }
        let my_baud = s.baud[side];
        // This end reads what the other end wrote.
        let inbound = 1 - side;
        if s.pipes[inbound].bytes.is_empty() && s.closed[inbound] {
            return Poll::Ready(Ok(()));
        }
        if s.pipes[inbound].bytes.is_empty() {
            s.pipes[inbound].reader = Some(cx.waker().clone());
            return Poll::Pending;
        }
        let filled_before = buf.filled().len();
        while buf.remaining() > 0 {
            let Some((byte, baud)) = s.pipes[inbound].bytes.pop_front() else {
                break;
            };
            if baud == my_baud {
                buf.put_slice(&[byte]);
            } else {
                // Quirk of UARTs at the wrong rate: framing errors and wrong
                // bits. Keep roughly one byte in (ratio) and scramble it.
                s.noise = s.noise.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let keep = if baud > my_baud {
                    (s.noise >> 8).is_multiple_of((baud / my_baud.max(1)).max(1))
                } else {
                    true
                };
                if keep {
                    buf.put_slice(&[byte ^ (s.noise >> 24) as u8 ^ 0xA5]);
                }
            }
        }
        if buf.filled().len() == filled_before {
            // Every byte was lost to the rate mismatch. Returning now would
            // read as EOF (0 bytes), so wait for more instead.
            s.pipes[inbound].reader = Some(cx.waker().clone());
            return Poll::Pending;
        }
        Poll::Ready(Ok(()))
    }
}

impl AsyncWrite for MemLink {
    fn poll_write(
        self: Pin<&mut Self>,
        _cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<io::Result<usize>> {
        let side = self.side;
        let mut s = lock(&self.shared);
        if s.unplugged || s.closed[1 - side] {
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::BrokenPipe,
                "in-memory link unplugged",
            )));
        }
        let baud = s.baud[side];
        let pipe = &mut s.pipes[side];
        pipe.bytes.extend(data.iter().map(|&b| (b, baud)));
        if let Some(w) = pipe.reader.take() {
            w.wake();
        }
        Poll::Ready(Ok(data.len()))
    }

    fn poll_flush(self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }

    fn poll_shutdown(self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }
}

impl LineControl for MemLink {
    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        if baud == 0 {
            return Err(io::Error::new(io::ErrorKind::InvalidInput, "baud 0"));
        }
        lock(&self.shared).baud[self.side] = baud;
        Ok(())
    }

    fn baud(&self) -> io::Result<u32> {
        Ok(lock(&self.shared).baud[self.side])
    }

    fn discard_input(&mut self) -> io::Result<()> {
        let side = self.side;
        lock(&self.shared).pipes[1 - side].bytes.clear();
        Ok(())
    }
}

impl Drop for MemLink {
    fn drop(&mut self) {
        // Dropping one end closes it: what it wrote can still be read, then
        // the other end sees EOF, as with a closed port.
        let side = self.side;
        let mut s = lock(&self.shared);
        s.closed[side] = true;
        for p in s.pipes.iter_mut() {
            if let Some(w) = p.reader.take() {
                w.wake();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[tokio::test]
    async fn mem_link_carries_bytes_both_ways_at_equal_baud() {
        let (mut a, mut b, _h) = MemLink::pair(115_200);
        a.write_all(b"hello").await.expect("write");
        let mut got = [0u8; 5];
        b.read_exact(&mut got).await.expect("read");
        assert_eq!(&got, b"hello");
        b.write_all(&[0x1B, 0x02]).await.expect("write back");
        let mut back = [0u8; 2];
        a.read_exact(&mut back).await.expect("read back");
        assert_eq!(back, [0x1B, 0x02]);
    }

    #[tokio::test]
    async fn mem_link_garbles_bytes_at_mismatched_baud() {
        let (mut a, mut b, h) = MemLink::pair(9600);
        b.set_baud(38_400).expect("baud");
        assert_eq!(h.bauds(), [9600, 38_400]);
        let sent = [0x02u8, 0x80, 0x03, 0x00, 0x20, 0x40, 0x50, 0x08];
        a.write_all(&sent).await.expect("write");
        let mut got = vec![0u8; 64];
        let n = b.read(&mut got).await.expect("read");
        assert_ne!(
            &got[..n],
            &sent[..],
            "bytes must not pass a baud mismatch intact"
        );
    }

    #[tokio::test]
    async fn unplug_gives_eof_and_broken_pipe() {
        let (mut a, mut b, h) = MemLink::pair(115_200);
        h.unplug();
        let mut buf = [0u8; 4];
        assert_eq!(b.read(&mut buf).await.expect("eof"), 0);
        let e = a.write_all(b"x").await.expect_err("write after unplug");
        assert_eq!(e.kind(), io::ErrorKind::BrokenPipe);
    }
}
