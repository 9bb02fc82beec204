//! Sans-IO framing of SICK LMS 2xx telegrams: the CRC, encoding, and a
//! streaming decoder that resynchronises on a noisy byte stream.
//!
//! Owns the bytes `02 | address | LEN (LE) | payload | CRC (LE)`, the SICK
//! CRC-16, the length bound, the address filter, and the bare ACK (0x06) /
//! NAK (0x15) handshake bytes. It must never do I/O, read a clock, allocate
//! (the decoder works in one fixed buffer), or panic on any input. It does not
//! interpret payloads: that is `message`. Implements `firmware-notes/lms291.md`
//! §2 (framing, CRC) and §3 (handshake bytes, resynchronisation).

use std::fmt;

use thiserror::Error;

/// Start of every telegram.
pub const STX: u8 = 0x02;
/// Bare acknowledge byte sent by the LMS before a reply telegram.
pub const ACK: u8 = 0x06;
/// Bare not-acknowledge byte: the LMS rejected the host telegram.
pub const NAK: u8 = 0x15;
/// Address field of every host-to-LMS telegram.
pub const HOST_ADDRESS: u8 = 0x00;
/// Largest LEN we accept. A 401-value scan with indices has LEN 808; 812 is
/// the bound the public drivers use, so anything above is a false start.
pub const MAX_LEN: usize = 812;
/// STX, address, two length bytes and two CRC bytes.
pub const OVERHEAD: usize = 6;
/// Largest whole telegram on the wire.
pub const MAX_TELEGRAM_BYTES: usize = MAX_LEN + OVERHEAD;

/// Address field of telegrams sent by the LMS with device address `unit`.
pub const fn reply_address(unit: u8) -> u8 {
    0x80 | unit
}

/// The SICK CRC-16 over `bytes` (STX up to the last byte before the CRC).
///
/// Quirk: not a textbook CRC. One shift per byte (XOR 0x8005 if bit 15 was
/// set), then the word `(previous byte << 8) | current byte` is XORed in, so
/// every byte enters twice. Start value 0, no reflection, no final XOR.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    let mut prev: u8 = 0;
    for &b in bytes {
        crc = if crc & 0x8000 != 0 {
            (crc << 1) ^ 0x8005
        } else {
            crc << 1
        };
        crc ^= u16::from_be_bytes([prev, b]);
        prev = b;
    }
    crc
}

/// Which way a telegram travels; fixes the smallest legal LEN.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Host to LMS: LEN counts the command and its parameters (at least 1).
    ToDevice,
    /// LMS to host: LEN also counts the trailing status byte (at least 2).
    ToHost,
}

impl Direction {
    /// Smallest LEN a telegram in this direction can carry.
    pub const fn min_len(self) -> usize {
        match self {
            Direction::ToDevice => 1,
            Direction::ToHost => 2,
        }
    }
}

/// Why a telegram could not be encoded or was rejected while decoding.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum FrameError {
    /// A payload too short or too long to frame.
    #[error("payload of {len} bytes is outside the legal {min}..={max}")]
    PayloadLength {
        /// Its length.
        len: usize,
        /// The smallest legal length.
        min: usize,
        /// The largest legal length.
        max: usize,
    },
    /// The first byte is not STX.
    #[error("telegram starts with {found:#04x}, not STX 0x02")]
    NoStx {
        /// The byte found instead.
        found: u8,
    },
    /// The telegram comes from (or goes to) another address.
    #[error("telegram address {found:#04x}, expected {expected:#04x}")]
    WrongAddress {
        /// The address wanted.
        expected: u8,
        /// The address found.
        found: u8,
    },
    /// LEN outside what the direction allows.
    #[error("declared LEN {declared} is outside the legal {min}..={max}")]
    BadLength {
        /// What LEN says.
        declared: usize,
        /// The smallest legal LEN in this direction.
        min: usize,
        /// The largest LEN accepted.
        max: usize,
    },
    /// Fewer bytes than LEN promises.
    #[error("telegram needs {needed} bytes, only {available} available")]
    Truncated {
        /// Bytes the whole telegram takes.
        needed: usize,
        /// Bytes there are.
        available: usize,
    },
    /// More bytes than one telegram.
    #[error("{extra} bytes follow the telegram")]
    TrailingBytes {
        /// How many.
        extra: usize,
    },
    /// The CRC does not match.
    #[error("CRC mismatch: telegram carries {expected:#06x}, bytes give {computed:#06x}")]
    Crc {
        /// The CRC the telegram carries.
        expected: u16,
        /// The CRC of the bytes received.
        computed: u16,
    },
}

/// One checked telegram: address plus payload (the bytes LEN counts, i.e.
/// command or reply code, data and, for replies, the status byte).
///
/// The payload lives inline so the decoder never allocates.
#[derive(Clone)]
pub struct Telegram {
    address: u8,
    len: u16,
    raw_payload: [u8; MAX_LEN],
}

impl Telegram {
    /// A telegram from `address` carrying `payload` (1..=812 bytes).
    pub fn new(address: u8, payload: &[u8]) -> Result<Telegram, FrameError> {
        if payload.is_empty() || payload.len() > MAX_LEN {
            return Err(FrameError::PayloadLength {
                len: payload.len(),
                min: 1,
                max: MAX_LEN,
            });
        }
        let mut raw_payload = [0u8; MAX_LEN];
        raw_payload[..payload.len()].copy_from_slice(payload);
        Ok(Telegram {
            address,
            // Cannot truncate: checked against MAX_LEN above.
            len: payload.len() as u16,
            raw_payload,
        })
    }

    /// The address byte (0x00 from the host, 0x80 | unit from the LMS).
    pub fn address(&self) -> u8 {
        self.address
    }

    /// Command or reply code (first payload byte).
    pub fn code(&self) -> u8 {
        self.raw_payload[0]
    }

    /// The bytes LEN counts.
    pub fn payload(&self) -> &[u8] {
        &self.raw_payload[..usize::from(self.len)]
    }

    /// Size on the wire, LEN + 6.
    pub fn wire_len(&self) -> usize {
        usize::from(self.len) + OVERHEAD
    }

    /// Appends the framed bytes (with CRC) to `out`.
    pub fn encode_into(&self, out: &mut Vec<u8>) {
        let start = out.len();
        out.push(STX);
        out.push(self.address);
        out.extend_from_slice(&self.len.to_le_bytes());
        out.extend_from_slice(self.payload());
        let crc = crc16(&out[start..]);
        out.extend_from_slice(&crc.to_le_bytes());
    }

    /// The framed bytes (with CRC).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.wire_len());
        self.encode_into(&mut out);
        out
    }
}

impl PartialEq for Telegram {
    fn eq(&self, other: &Telegram) -> bool {
        self.address == other.address && self.payload() == other.payload()
    }
}

impl Eq for Telegram {}

impl fmt::Debug for Telegram {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Telegram {{ address: {:#04x}, payload: [", self.address)?;
        let p = self.payload();
        for (i, b) in p.iter().take(24).enumerate() {
            if i > 0 {
                f.write_str(" ")?;
            }
            write!(f, "{b:02X}")?;
        }
        if p.len() > 24 {
            write!(f, " … ({} bytes)", p.len())?;
        }
        f.write_str("] }")
    }
}

/// Frames `payload` from `address` and appends the bytes to `out`.
pub fn encode_telegram(address: u8, payload: &[u8], out: &mut Vec<u8>) -> Result<(), FrameError> {
    Telegram::new(address, payload)?.encode_into(out);
    Ok(())
}

/// Checks that `bytes` is exactly one telegram from `address` travelling in
/// `direction`, CRC included, and returns it.
pub fn decode_telegram(
    bytes: &[u8],
    direction: Direction,
    address: u8,
) -> Result<Telegram, FrameError> {
    let available = bytes.len();
    if available < 4 {
        return Err(FrameError::Truncated {
            needed: 4,
            available,
        });
    }
    if bytes[0] != STX {
        return Err(FrameError::NoStx { found: bytes[0] });
    }
    if bytes[1] != address {
        return Err(FrameError::WrongAddress {
            expected: address,
            found: bytes[1],
        });
    }
    let declared = usize::from(u16::from_le_bytes([bytes[2], bytes[3]]));
    check_len(declared, direction)?;
    let needed = declared + OVERHEAD;
    if available < needed {
        return Err(FrameError::Truncated { needed, available });
    }
    if available > needed {
        return Err(FrameError::TrailingBytes {
            extra: available - needed,
        });
    }
    check_crc(&bytes[..needed])?;
    Telegram::new(address, &bytes[4..needed - 2])
}

fn check_len(declared: usize, direction: Direction) -> Result<(), FrameError> {
    let min = direction.min_len();
    if declared < min || declared > MAX_LEN {
        return Err(FrameError::BadLength {
            declared,
            min,
            max: MAX_LEN,
        });
    }
    Ok(())
}

/// `whole` is one complete telegram; compares its CRC with the computed one.
fn check_crc(whole: &[u8]) -> Result<(), FrameError> {
    let n = whole.len();
    if n < OVERHEAD {
        return Err(FrameError::Truncated {
            needed: OVERHEAD,
            available: n,
        });
    }
    let expected = u16::from_le_bytes([whole[n - 2], whole[n - 1]]);
    let computed = crc16(&whole[..n - 2]);
    if expected != computed {
        return Err(FrameError::Crc { expected, computed });
    }
    Ok(())
}

/// What the decoder found in the stream: a telegram or a bare handshake byte.
// Why allow: the telegram is inline so the decoder never allocates; frames
// are moved to the caller one at a time, never stored in bulk.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Frame {
    /// A telegram whose address, length and CRC all checked out.
    Telegram(Telegram),
    /// A bare 0x06 seen between telegrams.
    Ack,
    /// A bare 0x15 seen between telegrams.
    Nak,
}

/// Counters of what the decoder saw, for health reporting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Bytes accepted by `push`.
    pub bytes_in: u64,
    /// Valid telegrams returned.
    pub telegrams: u64,
    /// Bare ACK bytes returned as frames.
    pub acks: u64,
    /// Bare NAK bytes returned as frames.
    pub naks: u64,
    /// Candidates (STX + address + plausible LEN) whose CRC failed.
    pub crc_errors: u64,
    /// Candidates whose LEN was above `MAX_LEN`.
    pub oversize: u64,
    /// Candidates whose LEN was below the direction's minimum.
    pub undersize: u64,
    /// Candidates abandoned incomplete because the line went idle.
    pub truncated: u64,
    /// Bytes dropped while searching for a telegram start (junk, false STX,
    /// handshake bytes seen inside junk).
    pub bytes_skipped: u64,
    /// Buffered bytes thrown away by `reset`.
    pub bytes_discarded: u64,
}

impl From<FrameStats> for crate::device::LinkStats {
    fn from(s: FrameStats) -> Self {
        crate::device::LinkStats {
            frames: s.telegrams + s.acks + s.naks,
            frames_rejected: s.crc_errors + s.oversize + s.undersize + s.truncated,
            bytes_skipped: s.bytes_skipped,
        }
    }
}

/// Streaming telegram decoder: push bytes in, pull [`Frame`]s out.
///
/// Resynchronisation: at an STX with the expected address and a plausible
/// LEN it waits for the whole telegram and checks the CRC; on any failure it
/// drops only that STX and searches again from the next byte, so a real
/// telegram that starts inside a false one is still found. ACK/NAK bytes are
/// reported only at a telegram boundary (after a telegram, a handshake byte,
/// a reset, or an idle line); inside junk they are just junk, because they
/// carry no CRC and occur naturally in range data.
#[derive(Clone)]
pub struct FrameDecoder {
    address: u8,
    direction: Direction,
    buf: [u8; MAX_TELEGRAM_BYTES],
    start: usize,
    end: usize,
    at_boundary: bool,
    idle: bool,
    stats: FrameStats,
    last_error: Option<FrameError>,
}

impl FrameDecoder {
    /// A decoder accepting telegrams from `address` travelling in `direction`.
    pub fn new(direction: Direction, address: u8) -> FrameDecoder {
        FrameDecoder {
            address,
            direction,
            buf: [0; MAX_TELEGRAM_BYTES],
            start: 0,
            end: 0,
            at_boundary: true,
            idle: false,
            stats: FrameStats::default(),
            last_error: None,
        }
    }

    /// The host's decoder: replies from the LMS with device address `unit`
    /// (0 for the usual 0x80).
    pub fn for_replies(unit: u8) -> FrameDecoder {
        FrameDecoder::new(Direction::ToHost, reply_address(unit))
    }

    /// The mock device's decoder: host telegrams (address 0x00).
    pub fn for_requests() -> FrameDecoder {
        FrameDecoder::new(Direction::ToDevice, HOST_ADDRESS)
    }

    /// The address this decoder accepts.
    pub fn address(&self) -> u8 {
        self.address
    }

    /// Copies as much of `input` as fits into the buffer and returns how many
    /// bytes were taken. Call [`next_frame`](Self::next_frame) until it gives
    /// `None`, then push the rest; with no frame left to take there is always
    /// room for at least one byte.
    pub fn push(&mut self, input: &[u8]) -> usize {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let room = MAX_TELEGRAM_BYTES - self.end;
        let n = input.len().min(room);
        self.buf[self.end..self.end + n].copy_from_slice(&input[..n]);
        self.end += n;
        self.stats.bytes_in += n as u64;
        if n > 0 {
            self.idle = false;
        }
        n
    }

    /// Pushes all of `input`, handing every frame to `on_frame`.
    pub fn feed(&mut self, mut input: &[u8], mut on_frame: impl FnMut(Frame)) {
        loop {
            let n = self.push(input);
            input = &input[n..];
            while let Some(ev) = self.next_frame() {
                on_frame(ev);
            }
            if input.is_empty() {
                return;
            }
        }
    }

    /// Tells the decoder the line has been silent for longer than the
    /// device's largest inter-byte gap (14 ms for the LMS, see notes §1):
    /// any incomplete candidate is abandoned so a real telegram hiding
    /// behind a false STX with a large LEN is found without waiting for more
    /// bytes, and a handshake byte arriving next is trusted.
    pub fn mark_idle(&mut self) {
        self.idle = true;
        if self.start == self.end {
            self.at_boundary = true;
        }
    }

    /// Drops buffered bytes (counted in `bytes_discarded`) and starts fresh at
    /// a boundary. Call after flushing the port or changing the baud rate.
    pub fn reset(&mut self) {
        self.stats.bytes_discarded += (self.end - self.start) as u64;
        self.start = 0;
        self.end = 0;
        self.at_boundary = true;
        self.idle = false;
    }

    /// Bytes waiting for the rest of a telegram.
    pub fn buffered(&self) -> usize {
        self.end - self.start
    }

    /// What the decoder has seen so far.
    pub fn stats(&self) -> &FrameStats {
        &self.stats
    }

    /// The most recent rejection, for logging.
    pub fn last_error(&self) -> Option<&FrameError> {
        self.last_error.as_ref()
    }

    fn skip(&mut self, n: usize) {
        self.start += n;
        self.stats.bytes_skipped += n as u64;
        self.at_boundary = false;
    }

    /// The next telegram or handshake byte, or `None` when more bytes are
    /// needed.
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            let avail = &self.buf[self.start..self.end];
            let Some(&first) = avail.first() else {
                if self.idle {
                    self.at_boundary = true;
                }
                return None;
            };
            if first != STX {
                if self.at_boundary && (first == ACK || first == NAK) {
                    self.start += 1;
                    return Some(if first == ACK {
                        self.stats.acks += 1;
                        Frame::Ack
                    } else {
                        self.stats.naks += 1;
                        Frame::Nak
                    });
                }
                let junk = avail.iter().position(|&b| b == STX).unwrap_or(avail.len());
                self.skip(junk);
                continue;
            }
            match self.candidate() {
                Candidate::Good(total) => {
                    let payload = &self.buf[self.start + 4..self.start + total - 2];
                    let telegram = Telegram::new(self.address, payload);
                    self.start += total;
                    self.at_boundary = true;
                    match telegram {
                        Ok(t) => {
                            self.stats.telegrams += 1;
                            return Some(Frame::Telegram(t));
                        }
                        // Unreachable: the length was checked; kept so a
                        // bug cannot become a panic.
                        Err(e) => self.last_error = Some(e),
                    }
                }
                Candidate::Bad => self.skip(1),
                Candidate::Incomplete { needed } => {
                    if !self.idle {
                        return None;
                    }
                    self.stats.truncated += 1;
                    self.last_error = Some(FrameError::Truncated {
                        needed,
                        available: self.end - self.start,
                    });
                    self.skip(1);
                }
            }
        }
    }

    /// Judges the STX at `start`; records why it was rejected.
    fn candidate(&mut self) -> Candidate {
        let avail = &self.buf[self.start..self.end];
        let Some(&addr) = avail.get(1) else {
            return Candidate::Incomplete { needed: 2 };
        };
        if addr != self.address {
            // Not counted as an error: 02 is common in range data.
            return Candidate::Bad;
        }
        let (Some(&lo), Some(&hi)) = (avail.get(2), avail.get(3)) else {
            return Candidate::Incomplete { needed: 4 };
        };
        let declared = usize::from(u16::from_le_bytes([lo, hi]));
        if let Err(e) = check_len(declared, self.direction) {
            if declared > MAX_LEN {
                self.stats.oversize += 1;
            } else {
                self.stats.undersize += 1;
            }
            self.last_error = Some(e);
            return Candidate::Bad;
        }
        let total = declared + OVERHEAD;
        let Some(whole) = avail.get(..total) else {
            return Candidate::Incomplete { needed: total };
        };
        match check_crc(whole) {
            Ok(()) => Candidate::Good(total),
            Err(e) => {
                self.stats.crc_errors += 1;
                self.last_error = Some(e);
                Candidate::Bad
            }
        }
    }
}

impl fmt::Debug for FrameDecoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FrameDecoder")
            .field("address", &self.address)
            .field("direction", &self.direction)
            .field("buffered", &self.buffered())
            .field("at_boundary", &self.at_boundary)
            .field("stats", &self.stats)
            .finish()
    }
}

enum Candidate {
    /// A whole telegram of this many bytes checked out.
    Good(usize),
    /// This STX is not a telegram start.
    Bad,
    /// Plausible so far; `needed` bytes must be buffered to decide.
    Incomplete { needed: usize },
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn decode_all(dec: &mut FrameDecoder, bytes: &[u8]) -> Vec<Frame> {
        let mut out = Vec::new();
        dec.feed(bytes, |e| out.push(e));
        out
    }

    fn reply(payload: &[u8]) -> Vec<u8> {
        Telegram::new(0x80, payload).expect("payload").to_bytes()
    }

    #[test]
    fn crc_of_status_request_header_is_0x1215() {
        assert_eq!(crc16(&[0x02, 0x00, 0x01, 0x00, 0x31]), 0x1215);
    }

    #[test]
    fn decoder_reports_ack_then_telegram_at_boundary() {
        let mut dec = FrameDecoder::for_replies(0);
        let mut bytes = vec![ACK];
        bytes.extend(reply(&[0xA0, 0x00, 0x10]));
        let ev = decode_all(&mut dec, &bytes);
        assert_eq!(ev.len(), 2);
        assert_eq!(ev[0], Frame::Ack);
        assert!(matches!(&ev[1], Frame::Telegram(t) if t.payload() == [0xA0, 0x00, 0x10]));
    }

    #[test]
    fn decoder_treats_handshake_bytes_inside_junk_as_junk() {
        let mut dec = FrameDecoder::for_replies(0);
        let ev = decode_all(&mut dec, &[0x55, ACK, NAK, 0x77]);
        assert!(ev.is_empty());
        assert_eq!(dec.stats().bytes_skipped, 4);
        assert_eq!(dec.stats().acks, 0);
    }

    #[test]
    fn decoder_rejects_oversize_length_and_resyncs() {
        let mut dec = FrameDecoder::for_replies(0);
        let mut bytes = vec![STX, 0x80, 0x2D, 0x03]; // LEN 813
        bytes.extend(reply(&[0xB1, 0x01, 0x10]));
        let ev = decode_all(&mut dec, &bytes);
        assert_eq!(ev.len(), 1);
        assert_eq!(dec.stats().oversize, 1);
        assert_eq!(dec.stats().bytes_skipped, 4);
    }

    #[test]
    fn decoder_finds_telegram_hidden_behind_false_start_when_line_goes_idle() {
        let mut dec = FrameDecoder::for_replies(0);
        // A false start declaring LEN 300, then a real short reply, then silence.
        let mut bytes = vec![STX, 0x80, 0x2C, 0x01];
        bytes.extend(reply(&[0xA0, 0x00, 0x10]));
        assert!(decode_all(&mut dec, &bytes).is_empty());
        dec.mark_idle();
        let mut ev = Vec::new();
        while let Some(e) = dec.next_frame() {
            ev.push(e);
        }
        assert_eq!(ev.len(), 1);
        assert_eq!(dec.stats().truncated, 1);
        assert_eq!(dec.buffered(), 0);
    }

    #[test]
    fn decoder_ignores_other_unit_address() {
        let mut dec = FrameDecoder::for_replies(1);
        let bytes = reply(&[0xA0, 0x00, 0x10]);
        assert!(decode_all(&mut dec, &bytes).is_empty());
        let mut other = Telegram::new(0x81, &[0xA0, 0x00, 0x10])
            .expect("payload")
            .to_bytes();
        other.splice(0..0, bytes);
        assert_eq!(decode_all(&mut dec, &other).len(), 1);
    }

    #[test]
    fn decode_telegram_reports_crc_numbers_in_hex() {
        let mut bytes = reply(&[0xA0, 0x00, 0x10]);
        let n = bytes.len();
        bytes[n - 1] ^= 0xFF;
        let err = decode_telegram(&bytes, Direction::ToHost, 0x80).expect_err("bad crc");
        let text = err.to_string();
        assert!(matches!(err, FrameError::Crc { .. }));
        assert!(text.contains("0x"), "{text}");
    }

    #[test]
    fn encode_rejects_empty_and_oversize_payloads() {
        let mut out = Vec::new();
        assert!(encode_telegram(0, &[], &mut out).is_err());
        assert!(encode_telegram(0, &[0u8; MAX_LEN + 1], &mut out).is_err());
        assert!(out.is_empty());
        assert!(encode_telegram(0, &[0u8; MAX_LEN], &mut out).is_ok());
        assert_eq!(out.len(), MAX_TELEGRAM_BYTES);
    }

    fn payload_strategy() -> impl Strategy<Value = Vec<u8>> {
        prop_oneof![
            4 => proptest::collection::vec(any::<u8>(), 2..40),
            1 => proptest::collection::vec(any::<u8>(), 2..=MAX_LEN),
        ]
    }

    fn telegrams_of(events: &[Frame]) -> Vec<Vec<u8>> {
        events
            .iter()
            .filter_map(|e| match e {
                Frame::Telegram(t) => Some(t.payload().to_vec()),
                _ => None,
            })
            .collect()
    }

    proptest! {
        #[test]
        fn frame_round_trips_any_payload(payload in payload_strategy(), unit in 0u8..0x7F) {
            let addr = reply_address(unit);
            let bytes = Telegram::new(addr, &payload).expect("payload").to_bytes();
            let t = decode_telegram(&bytes, Direction::ToHost, addr).expect("decode");
            prop_assert_eq!(t.payload(), &payload[..]);
            let mut dec = FrameDecoder::for_replies(unit);
            let ev = decode_all(&mut dec, &bytes);
            prop_assert_eq!(telegrams_of(&ev), vec![payload]);
        }

        #[test]
        fn any_chunking_of_a_stream_gives_the_same_telegrams(
            payloads in proptest::collection::vec(payload_strategy(), 1..6),
            acks in proptest::collection::vec(any::<bool>(), 6),
            cuts in proptest::collection::vec(1usize..300, 0..40),
        ) {
            let mut stream = Vec::new();
            for (i, p) in payloads.iter().enumerate() {
                if acks[i] {
                    stream.push(ACK);
                }
                stream.extend(reply(p));
            }
            let mut whole = FrameDecoder::for_replies(0);
            let reference = decode_all(&mut whole, &stream);
            prop_assert_eq!(telegrams_of(&reference), payloads.clone());
            let n_acks = acks.iter().take(payloads.len()).filter(|a| **a).count();
            prop_assert_eq!(reference.iter().filter(|e| **e == Frame::Ack).count(), n_acks);

            let mut chunked = FrameDecoder::for_replies(0);
            let mut events = Vec::new();
            let mut rest = &stream[..];
            for c in cuts {
                if rest.is_empty() {
                    break;
                }
                let (head, tail) = rest.split_at(c.min(rest.len()));
                chunked.feed(head, |e| events.push(e));
                rest = tail;
            }
            chunked.feed(rest, |e| events.push(e));
            prop_assert_eq!(events, reference);
        }

        #[test]
        fn garbage_never_yields_a_bad_telegram_and_later_telegrams_are_found(
            garbage in proptest::collection::vec(any::<u8>(), 0..2000),
            sticky in proptest::collection::vec(prop_oneof![Just(STX), Just(0x80u8), Just(ACK)], 0..20),
            payload in payload_strategy(),
        ) {
            let mut dec = FrameDecoder::for_replies(0);
            let mut bytes = garbage.clone();
            bytes.extend(&sticky);
            let mut seen = Vec::new();
            dec.feed(&bytes, |e| seen.push(e));
            for e in &seen {
                if let Frame::Telegram(t) = e {
                    // Whatever came out of garbage must be a real telegram.
                    let wire = t.to_bytes();
                    prop_assert!(decode_telegram(&wire, Direction::ToHost, 0x80).is_ok());
                    prop_assert!(t.payload().len() >= 2 && t.payload().len() <= MAX_LEN);
                }
            }
            prop_assert!(dec.buffered() <= MAX_TELEGRAM_BYTES);
            // Silence, then a real reply: it must be found.
            dec.mark_idle();
            while dec.next_frame().is_some() {}
            let good = reply(&payload);
            let mut after = Vec::new();
            dec.feed(&good, |e| after.push(e));
            prop_assert_eq!(telegrams_of(&after), vec![payload]);
            let s = dec.stats();
            prop_assert_eq!(s.bytes_in, (bytes.len() + good.len()) as u64);
        }

        #[test]
        fn garbage_then_telegrams_are_all_found_once_the_line_idles(
            garbage in proptest::collection::vec(any::<u8>(), 0..600),
            payloads in proptest::collection::vec(payload_strategy(), 1..5),
        ) {
            // A false start in the garbage may hold back the real telegrams
            // until its declared length is buffered or the line goes idle,
            // but it can never make the decoder step over one.
            let mut dec = FrameDecoder::for_replies(0);
            let mut bytes = garbage;
            for p in &payloads {
                bytes.extend(reply(p));
            }
            let mut events = decode_all(&mut dec, &bytes);
            dec.mark_idle();
            while let Some(e) = dec.next_frame() {
                events.push(e);
            }
            let got = telegrams_of(&events);
            prop_assert!(got.ends_with(&payloads), "got {} telegrams", got.len());
            prop_assert_eq!(dec.buffered(), 0);
        }
    }
}
