//! RFLEX framing: `1B 02 | port id opcode len data… chk | 1B 03`, sans-IO.
//!
//! Owns the delimiters, the receive-side escapes (`1B 00` is a data 0x1B,
//! `1B 01` is dropped), the XOR checksum, the exact length check, the body
//! bound and the resync after garbage, with counters of everything dropped.
//! It never does I/O, never reads a clock, never allocates beyond its fixed
//! buffer and never panics on any input. Implements `firmware-notes/rflex.md`
//! §Framing.

use thiserror::Error;

/// Escape byte, first byte of every delimiter.
pub const ESC: u8 = 0x1B;
/// Start of frame (after ESC).
pub const STX: u8 = 0x02;
/// End of frame (after ESC).
pub const ETX: u8 = 0x03;
/// After ESC: a literal 0x1B data byte.
pub const ESC_LITERAL: u8 = 0x00;
/// After ESC: no content (dropped by receivers).
pub const ESC_NOTHING: u8 = 0x01;
/// Largest payload: LEN is one byte.
pub const MAX_DATA: usize = 255;
/// Logical body: port, id, opcode, len, data, checksum.
const MAX_BODY: usize = MAX_DATA + 5;

/// One RFLEX frame, delimiters and escapes removed.
#[derive(Clone, PartialEq, Eq)]
pub struct Frame {
    /// The subsystem: system, motor, joystick, sonar, digital I/O, IR.
    pub port: u8,
    /// A packet counter the base ignores (the host may pick any value).
    pub id: u8,
    /// What the message is, within its port.
    pub opcode: u8,
    len: u8,
    data: [u8; MAX_DATA],
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Frame {{ port: {}, id: {}, opcode: {}, data: {:02X?} }}",
            self.port,
            self.id,
            self.opcode,
            self.data()
        )
    }
}

impl Frame {
    /// A frame with `data` as payload; `None` if the payload is over 255 bytes.
    pub fn new(port: u8, id: u8, opcode: u8, data: &[u8]) -> Option<Frame> {
        if data.len() > MAX_DATA {
            return None;
        }
        let mut buf = [0u8; MAX_DATA];
        buf[..data.len()].copy_from_slice(data);
        Some(Frame {
            port,
            id,
            opcode,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// A frame with at most the first 255 bytes of `data`.
    pub fn new_truncated(port: u8, id: u8, opcode: u8, data: &[u8]) -> Frame {
        let n = data.len().min(MAX_DATA);
        let mut buf = [0u8; MAX_DATA];
        buf[..n].copy_from_slice(&data[..n]);
        Frame {
            port,
            id,
            opcode,
            len: n as u8,
            data: buf,
        }
    }

    /// The payload.
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    /// The XOR of port, id, opcode, len and every data byte.
    pub fn checksum(&self) -> u8 {
        self.data()
            .iter()
            .fold(self.port ^ self.id ^ self.opcode ^ self.len, |a, b| a ^ b)
    }

    fn logical_body(&self, chk: u8) -> impl Iterator<Item = u8> + '_ {
        [self.port, self.id, self.opcode, self.len]
            .into_iter()
            .chain(self.data().iter().copied())
            .chain(std::iter::once(chk))
    }

    /// Encodes as the host must send it: no 0x1B anywhere in the body.
    ///
    /// Quirk: the controller misreads a bare 0x1B from the host, and no public
    /// driver stuffs its commands (notes §Host to device). The message layer
    /// nudges 32-bit values off 0x1B bytes; here, if the checksum itself comes
    /// out as 0x1B, the id byte (which the base ignores) is changed until it
    /// does not. A 0x1B left in the header or data is an error.
    pub fn encode_host(&self) -> Result<Vec<u8>, EncodeError> {
        let mut frame = self.clone();
        let mut step = 0u8;
        while frame.checksum() == ESC || frame.id == ESC {
            step = step.wrapping_add(1);
            frame.id = self.id.wrapping_add(step);
        }
        if let Some(pos) = [frame.port, frame.id, frame.opcode, frame.len]
            .iter()
            .chain(frame.data().iter())
            .position(|&b| b == ESC)
        {
            return Err(EncodeError::EscapeInBody { offset: pos + 2 });
        }
        let mut out = Vec::with_capacity(frame.len as usize + 9);
        out.extend_from_slice(&[ESC, STX]);
        out.extend(frame.logical_body(frame.checksum()));
        out.extend_from_slice(&[ESC, ETX]);
        Ok(out)
    }

    /// Encodes with every 0x1B between the delimiters stuffed as `1B 00`:
    /// what the controller itself sends (and the experimental host option).
    pub fn encode_stuffed(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.len as usize + 12);
        out.extend_from_slice(&[ESC, STX]);
        for b in self.logical_body(self.checksum()) {
            out.push(b);
            if b == ESC {
                out.push(ESC_LITERAL);
            }
        }
        out.extend_from_slice(&[ESC, ETX]);
        out
    }
}

/// Why a frame could not be encoded for the host direction.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EncodeError {
    /// A 0x1B byte the host may not send.
    #[error(
        "byte 0x1B at frame offset {offset} would need stuffing, which the base may not accept"
    )]
    EscapeInBody {
        /// Where in the frame, counting the `1B 02` start.
        offset: usize,
    },
}

/// Why bytes were dropped by the decoder.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FrameError {
    /// The XOR checksum does not match.
    #[error("checksum mismatch: frame says 0x{expected:02X}, computed 0x{computed:02X}")]
    Checksum {
        /// The checksum byte the frame carries.
        expected: u8,
        /// The checksum of the bytes received.
        computed: u8,
    },
    /// LEN disagrees with the bytes between the delimiters.
    #[error("length mismatch: LEN says {declared} data bytes, frame holds {available}")]
    Length {
        /// What LEN says.
        declared: usize,
        /// Data bytes actually received.
        available: usize,
    },
    /// Fewer bytes than the header and checksum need.
    #[error("frame too short: {len} body bytes, at least 5 needed")]
    TooShort {
        /// Body bytes received.
        len: usize,
    },
    /// A new `1B 02` arrived before the end delimiter.
    #[error("frame truncated after {len} body bytes by a new start of frame")]
    Truncated {
        /// Body bytes received before the new start.
        len: usize,
    },
    /// `1B` followed by a byte that is no escape.
    #[error("invalid escape 1B {byte:02X} inside a frame")]
    BadEscape {
        /// The byte after the `1B`.
        byte: u8,
    },
    /// No end delimiter within the largest possible body.
    #[error("frame body over {max} bytes without an end delimiter", max = MAX_BODY)]
    Overflow,
}

/// Counts of what the decoder saw and dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Valid frames returned.
    pub frames: u64,
    /// Bytes discarded while hunting for a start of frame.
    pub bytes_skipped: u64,
    /// Frames dropped for a wrong checksum.
    pub checksum_errors: u64,
    /// Frames dropped for a length that does not add up.
    pub length_errors: u64,
    /// Frames cut short by a new start.
    pub truncated: u64,
    /// Frames dropped for an invalid escape.
    pub bad_escapes: u64,
    /// Frames dropped for running past the largest body.
    pub overflows: u64,
}

impl From<DecoderStats> for crate::device::LinkStats {
    fn from(s: DecoderStats) -> Self {
        crate::device::LinkStats {
            frames: s.frames,
            frames_rejected: s.frames_dropped(),
            bytes_skipped: s.bytes_skipped,
        }
    }
}

impl DecoderStats {
    /// All frames dropped for any reason.
    pub fn frames_dropped(&self) -> u64 {
        self.checksum_errors
            + self.length_errors
            + self.truncated
            + self.bad_escapes
            + self.overflows
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Hunt,
    HuntEsc,
    Body,
    BodyEsc,
}

/// A streaming RFLEX frame decoder: push bytes in, frames and errors come out.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    state: State,
    body: [u8; MAX_BODY],
    len: usize,
    stats: DecoderStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// A decoder hunting for the first start of frame.
    pub fn new() -> FrameDecoder {
        FrameDecoder {
            state: State::Hunt,
            body: [0; MAX_BODY],
            len: 0,
            stats: DecoderStats::default(),
        }
    }

    /// What has been seen and dropped so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Forgets any partial frame (after a communication error or reconnect).
    pub fn reset(&mut self) {
        self.state = State::Hunt;
        self.len = 0;
    }

    /// Feeds a chunk; calls `out` with every frame or error it completes.
    pub fn feed(&mut self, bytes: &[u8], mut out: impl FnMut(Result<Frame, FrameError>)) {
        for &b in bytes {
            if let Some(r) = self.push(b) {
                out(r);
            }
        }
    }

    /// Feeds one byte; returns a frame or an error when one completes.
    pub fn push(&mut self, byte: u8) -> Option<Result<Frame, FrameError>> {
        match self.state {
            State::Hunt => {
                if byte == ESC {
                    self.state = State::HuntEsc;
                } else {
                    self.stats.bytes_skipped += 1;
                }
                None
            }
            State::HuntEsc => {
                match byte {
                    STX => {
                        self.state = State::Body;
                        self.len = 0;
                    }
                    // `1B 1B 02` still synchronises: the second ESC restarts.
                    ESC => self.stats.bytes_skipped += 1,
                    _ => {
                        self.stats.bytes_skipped += 2;
                        self.state = State::Hunt;
                    }
                }
                None
            }
            State::Body => {
                if byte == ESC {
                    self.state = State::BodyEsc;
                    None
                } else {
                    self.append(byte)
                }
            }
            State::BodyEsc => match byte {
                ESC_LITERAL => {
                    self.state = State::Body;
                    self.append(ESC)
                }
                ESC_NOTHING => {
                    self.state = State::Body;
                    None
                }
                ETX => {
                    self.state = State::Hunt;
                    Some(self.finish())
                }
                STX => {
                    // A new frame began before this one ended.
                    let len = self.len;
                    self.len = 0;
                    self.state = State::Body;
                    self.stats.truncated += 1;
                    Some(Err(FrameError::Truncated { len }))
                }
                _ => {
                    self.stats.bad_escapes += 1;
                    self.len = 0;
                    // A second ESC may begin the next frame (`1B 1B 02`).
                    self.state = if byte == ESC {
                        State::HuntEsc
                    } else {
                        State::Hunt
                    };
                    Some(Err(FrameError::BadEscape { byte }))
                }
            },
        }
    }

    fn append(&mut self, byte: u8) -> Option<Result<Frame, FrameError>> {
        if self.len == MAX_BODY {
            self.stats.overflows += 1;
            self.len = 0;
            self.state = State::Hunt;
            return Some(Err(FrameError::Overflow));
        }
        self.body[self.len] = byte;
        self.len += 1;
        None
    }

    fn finish(&mut self) -> Result<Frame, FrameError> {
        let len = std::mem::take(&mut self.len);
        let body = &self.body[..len];
        if len < 5 {
            self.stats.length_errors += 1;
            return Err(FrameError::TooShort { len });
        }
        let declared = body[3] as usize;
        if len != declared + 5 {
            self.stats.length_errors += 1;
            return Err(FrameError::Length {
                declared,
                available: len.saturating_sub(5),
            });
        }
        let expected = body[len - 1];
        let computed = body[..len - 1].iter().fold(0u8, |a, b| a ^ b);
        if expected != computed {
            self.stats.checksum_errors += 1;
            return Err(FrameError::Checksum { expected, computed });
        }
        self.stats.frames += 1;
        let mut data = [0u8; MAX_DATA];
        data[..declared].copy_from_slice(&body[4..4 + declared]);
        Ok(Frame {
            port: body[0],
            id: body[1],
            opcode: body[2],
            len: declared as u8,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_all(bytes: &[u8]) -> (Vec<Frame>, Vec<FrameError>) {
        let mut d = FrameDecoder::new();
        let (mut ok, mut err) = (vec![], vec![]);
        d.feed(bytes, |r| match r {
            Ok(f) => ok.push(f),
            Err(e) => err.push(e),
        });
        (ok, err)
    }

    #[test]
    fn host_encoding_changes_id_when_checksum_would_be_escape() {
        // port 1 ^ id 0 ^ opcode 0x1A ^ len 0 = 0x1B: the id must move.
        let f = Frame::new(1, 0, 0x1A, &[]).expect("frame");
        assert_eq!(f.checksum(), ESC);
        let bytes = f.encode_host().expect("encodable");
        assert!(!bytes[2..bytes.len() - 2].contains(&ESC));
        let (frames, errs) = decode_all(&bytes);
        assert!(errs.is_empty());
        assert_eq!(frames[0].opcode, 0x1A);
        assert_ne!(frames[0].id, 0);
    }

    #[test]
    fn host_encoding_refuses_escape_in_data() {
        let f = Frame::new(2, 0, 7, &[0, 0x1B]).expect("frame");
        assert_eq!(
            f.encode_host(),
            Err(EncodeError::EscapeInBody { offset: 7 })
        );
    }

    #[test]
    fn decoder_resyncs_after_escape_escape_start() {
        let mut bytes = vec![0x55, ESC, ESC];
        bytes.extend(Frame::new(1, 0, 1, &[]).expect("f").encode_stuffed()[1..].iter());
        let (frames, errs) = decode_all(&bytes);
        assert_eq!(frames.len(), 1);
        assert!(errs.is_empty());
    }

    #[test]
    fn decoder_reports_bad_escape_and_recovers() {
        let mut bytes = vec![ESC, STX, 1, 0, ESC, 0x42];
        bytes.extend(Frame::new(1, 0, 1, &[]).expect("f").encode_stuffed());
        let (frames, errs) = decode_all(&bytes);
        assert_eq!(errs, vec![FrameError::BadEscape { byte: 0x42 }]);
        assert_eq!(frames.len(), 1);
    }

    #[test]
    fn frame_right_after_a_stray_escape_inside_a_frame_is_found() {
        // A frame whose end was lost, a stray ESC, then `1B 02 …` at once.
        let mut bytes = vec![ESC, STX, 1, 0, ESC];
        bytes.extend(Frame::new(1, 0, 1, &[]).expect("f").encode_stuffed());
        let (frames, errs) = decode_all(&bytes);
        assert_eq!(errs, vec![FrameError::BadEscape { byte: ESC }]);
        assert_eq!(frames.len(), 1);
    }

    #[test]
    fn decoder_rejects_overlong_body_without_end() {
        let mut bytes = vec![ESC, STX];
        bytes.extend(std::iter::repeat_n(0x11u8, MAX_BODY + 1));
        let (frames, errs) = decode_all(&bytes);
        assert!(frames.is_empty());
        assert_eq!(errs, vec![FrameError::Overflow]);
    }
}
