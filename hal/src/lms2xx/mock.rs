//! A mock SICK LMS 291: the telegram codec used from the scanner's end.
//!
//! Owns a simulated scanner behind a byte link. It decodes host telegrams
//! with [`FrameDecoder::for_requests`], answers each with the ACK byte and
//! the reply telegram (or a bare NAK for a bad CRC or an impossible length),
//! keeps the device state a driver can change (line rate, operating mode,
//! variant, the 34-byte configuration, installation mode), switches its own
//! line rate only after the `A0` of a baud change has gone out at the old
//! rate, and in continuous mode streams `B0` scans at the pace a real unit
//! would: scans complete on a 75 Hz mirror (one, two or four turns per
//! scan by resolution), and whenever the line is free the newest complete
//! scan goes out, so one telegram arrives every max(scan period, line
//! time) (`firmware-notes/lms291.md` §6). Output is paced at the emulated
//! rate on an absolute schedule (a late wake-up sends more bytes at once,
//! it never delays what follows), because neither a pty nor the in-memory
//! link paces anything. Host telegrams heard during a scan are answered
//! when it ends, before the next one. Ranges come from a [`RangeWorld`] seen
//! from `PoseSource::true_pose() ⊕ mount`, with Gaussian noise. The state
//! lives in [`MockLmsHandle`], so a test can read the truth, inject faults,
//! and plug the same unit into a new link (it stays powered, like a scanner
//! whose USB adapter vanished). It must never panic on host bytes and never
//! reuse the host's codec state. Implements `firmware-notes/lms291.md` §10
//! (the mock).

use std::sync::Arc;
use std::time::Duration;

use tokio::io::AsyncWriteExt;
use tokio::time::Instant;

use super::frame::{Frame, FrameDecoder, ACK, NAK};
use super::message::{
    code, transmission_time, BaudRate, DeviceStatus, ErrorEntry, LmsConfig, MeasuredValues,
    ModeResult, OperatingMode, RealTimeIndices, Reduction, Reply, ReplyBody, Request, ScanVariant,
    StatusBlock, StatusSummary, StreamMode, DEFAULT_PASSWORD, MIRROR_HZ,
};
use crate::mock::{read_chunk, Handle, State};
use crate::rng::Rng;
use crate::sample::Pose2;
use crate::transport::Link;
use crate::world::{PoseSource, RangeWorld};

/// Operating-mode bytes the mock keeps in its state (the `20` codes).
pub mod mode {
    /// `00`: installation mode (configuration writes allowed).
    pub const INSTALLATION: u8 = 0x00;
    /// `10`: diagnostic mode.
    pub const DIAGNOSTIC: u8 = 0x10;
    /// `24`: streaming every value of each complete scan.
    pub const CONTINUOUS_ALL: u8 = 0x24;
    /// `25`: values only on request (the power-on mode).
    pub const ON_REQUEST: u8 = 0x25;
    /// `2A`: streaming interlaced partial scans.
    pub const CONTINUOUS_PARTIAL: u8 = 0x2A;
    /// `26`: streaming means.
    pub const MEAN: u8 = 0x26;
    /// `27`: streaming a range of beams.
    pub const SUBRANGE: u8 = 0x27;
    /// `28`: streaming means of a range of beams.
    pub const MEAN_SUBRANGE: u8 = 0x28;

    /// True for the modes in which the unit streams on its own.
    pub fn is_streaming(raw_mode: u8) -> bool {
        matches!(
            raw_mode,
            CONTINUOUS_ALL | CONTINUOUS_PARTIAL | MEAN | SUBRANGE | MEAN_SUBRANGE
        )
    }
}

/// How the mock scanner is built and how it behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct MockLmsConfig {
    /// Seed of the range noise; the same seed gives the same run.
    pub seed: u64,
    /// The rate the unit talks at when the mock starts. Anything but 9600
    /// also becomes its permanent rate (the unit keeps it over resets).
    pub start_baud: BaudRate,
    /// Start streaming, as a unit left in mode 24 by a previous program.
    pub start_streaming: bool,
    /// Variant at start (a real unit powers up at 180°/0.5°).
    pub start_variant: ScanVariant,
    /// The EEPROM configuration block at start.
    pub config: LmsConfig,
    /// Standard deviation of the range noise.
    pub range_noise_m: f64,
    /// Where the scanner sits on the robot.
    pub mount: Pose2,
    /// Device address; replies come from 0x80 | address.
    pub unit_address: u8,
    /// The installation-mode password it accepts.
    pub password: [u8; 8],
    /// The `BA` type text.
    pub type_text: Vec<u8>,
    /// Time from the end of a host telegram to the ACK byte (< 60 ms on a
    /// real unit).
    pub reply_delay: Duration,
    /// Extra time a `77` takes (a real unit writes EEPROM for seconds).
    pub config_write_delay: Duration,
    /// From the `91` after a reset to the `90` power-on telegram.
    pub reset_duration: Duration,
}

impl Default for MockLmsConfig {
    fn default() -> Self {
        MockLmsConfig {
            seed: 1,
            start_baud: BaudRate::B9600,
            start_streaming: false,
            start_variant: ScanVariant::POWER_ON,
            config: LmsConfig::mock_default(),
            range_noise_m: 0.005,
            mount: Pose2::IDENTITY,
            unit_address: 0,
            password: DEFAULT_PASSWORD,
            type_text: b"LMS291;S05".to_vec(),
            reply_delay: Duration::from_millis(2),
            config_write_delay: Duration::from_millis(300),
            reset_duration: Duration::from_millis(500),
        }
    }
}

/// What tests can see and change while the mock runs.
#[derive(Debug)]
pub struct MockLmsState {
    /// The rate the unit talks at now.
    pub baud: BaudRate,
    /// The rate it returns to after a reset or power cycle.
    pub permanent_baud: BaudRate,
    /// The current `20` mode byte (see [`mode`]).
    pub raw_mode: u8,
    /// What the unit streams in modes 24, 26, 27 and 28.
    pub stream: StreamMode,
    /// Field of view and resolution now.
    pub variant: ScanVariant,
    /// The configuration block in EEPROM.
    pub config: LmsConfig,
    /// The status byte that ends every telegram (0x10 when healthy).
    pub status_byte: DeviceStatus,
    /// What `32` answers with.
    pub error_log: Vec<ErrorEntry>,
    /// Every request decoded, in order (bounded to the newest 10 000).
    pub requests: Vec<Request>,
    /// Noise-free ranges of the last scan sent (`None`: no return).
    pub last_scan_truth_m: Vec<Option<f64>>,
    /// Fault injection: answer the next n host telegrams with NAK only.
    pub nak_next: u32,
    /// Fault injection: (command code, times) answered with `92` instead.
    pub refuse: Vec<(u8, u32)>,
    /// Ask for a power cycle (handled at the mock's next tick).
    pub power_cycle: bool,
    /// Measurement telegrams sent.
    pub scans_sent: u64,
    /// Telegrams of any kind sent.
    pub telegrams_sent: u64,
    /// ACK bytes sent.
    pub acks_sent: u64,
    /// NAK bytes sent.
    pub naks_sent: u64,
    /// Times the line rate changed.
    pub baud_changes: u64,
    /// Mirror-complete scans, sent or not (the real-time scan index).
    pub scans_completed: u64,
}

/// A handle on a mock scanner: truth and fault injection.
pub type MockLmsHandle = Handle<MockLmsState>;

impl Handle<MockLmsState> {
    /// The rate the unit talks at now.
    pub fn baud(&self) -> BaudRate {
        self.state().baud
    }

    /// The current `20` mode byte (see [`mode`]).
    pub fn raw_mode(&self) -> u8 {
        self.state().raw_mode
    }

    /// True in any streaming mode (24, 26, 27, 28, 2A).
    pub fn is_streaming(&self) -> bool {
        mode::is_streaming(self.state().raw_mode)
    }

    /// Every request decoded so far (the newest 10 000 at most).
    pub fn requests(&self) -> Vec<Request> {
        self.state().requests.clone()
    }

    /// Puts the unit at `baud` now and makes that its permanent rate, as a
    /// unit configured by another program would be.
    pub fn set_start_baud(&self, baud: BaudRate) {
        let mut st = self.state();
        st.baud = baud;
        st.permanent_baud = baud;
    }

    /// Leaves the unit streaming (mode 24) or not, as a previous run would.
    pub fn set_streaming(&self, on: bool) {
        let mut st = self.state();
        st.stream = StreamMode::All;
        st.raw_mode = if on {
            mode::CONTINUOUS_ALL
        } else {
            mode::ON_REQUEST
        };
    }

    /// Answers the next `n` host telegrams with a NAK byte only.
    pub fn nak_next(&self, n: u32) {
        self.state().nak_next += n;
    }

    /// Answers the next `times` requests with command `code` with `92`
    /// (incorrect command), as a unit that does not implement it would.
    pub fn refuse(&self, code: u8, times: u32) {
        self.state().refuse.push((code, times));
    }

    /// The status byte every telegram ends with from now on.
    pub fn set_status_byte(&self, status: DeviceStatus) {
        self.state().status_byte = status;
    }

    /// Simulates a power cycle: back to the permanent rate, mode 25 and the
    /// power-on variant, then a `90` telegram.
    pub fn power_cycle(&self) {
        self.state().power_cycle = true;
    }
}

/// Reads the line rate the host set, for links that do not carry rates
/// (a pty: the mock asks its own slave end, which shares the termios).
pub type HostRate = Box<dyn Fn() -> Option<u32> + Send>;

/// A mock LMS 291, ready to run on a link. Cheap to clone; clones share
/// the unit's state.
#[derive(Clone)]
pub struct MockLms {
    cfg: MockLmsConfig,
    world: Arc<dyn RangeWorld>,
    pose: Arc<dyn PoseSource>,
    handle: MockLmsHandle,
}

/// One item of the mock's output, in order.
enum Out {
    Byte(u8),
    /// Injected garbage, sent as is.
    Raw(Vec<u8>),
    Telegram(Reply),
    /// A streamed telegram and when its scan was complete: it goes out at
    /// that moment or as soon as the line is free, on the line's schedule.
    Scan(Reply, Instant),
    Pause(Duration),
    /// Change the line rate once everything before has gone out.
    Switch(BaudRate),
}

/// Output is written in slices of at least this much line time.
const PACE_SLICE: Duration = Duration::from_millis(2);
/// Longest gap between the bytes of one host telegram (notes §1).
const IDLE_GAP: Duration = Duration::from_millis(15);
/// How often the mock looks at its handle when nothing else happens.
const HOUSEKEEPING: Duration = Duration::from_millis(10);

impl MockLms {
    /// A unit measuring `world` from where `pose` says the robot is, powered up as `cfg` says; run it with [`run`](Self::run) or [`run_pty`](Self::run_pty).
    pub fn new(
        cfg: MockLmsConfig,
        world: Arc<dyn RangeWorld>,
        pose: Arc<dyn PoseSource>,
    ) -> MockLms {
        let permanent = cfg.start_baud;
        let state = MockLmsState {
            baud: cfg.start_baud,
            permanent_baud: permanent,
            raw_mode: if cfg.start_streaming {
                mode::CONTINUOUS_ALL
            } else {
                mode::ON_REQUEST
            },
            stream: StreamMode::All,
            variant: cfg.start_variant,
            config: cfg.config.clone(),
            status_byte: DeviceStatus::OK,
            error_log: Vec::new(),
            requests: Vec::new(),
            last_scan_truth_m: Vec::new(),
            nak_next: 0,
            refuse: Vec::new(),
            power_cycle: false,
            scans_sent: 0,
            telegrams_sent: 0,
            acks_sent: 0,
            naks_sent: 0,
            baud_changes: 0,
            scans_completed: 0,
        };
        MockLms {
            cfg,
            world,
            pose,
            handle: Handle::new(state),
        }
    }

    /// A handle on the unit's state, for truth and fault injection.
    pub fn handle(&self) -> MockLmsHandle {
        self.handle.clone()
    }

    /// Serves a link that carries line rates itself (the in-memory link):
    /// the mock sets its own end to the unit's rate, so a host at another
    /// rate hears garbage and is not understood.
    pub async fn run<L: Link>(self, link: L) -> std::io::Result<()> {
        self.serve(link, None).await
    }

    /// Serves the master end of a pty. Quirk of ptys: bytes pass intact
    /// whatever rate either side set, so the mock reads the host's rate from
    /// `host_rate` and, when it differs from the unit's, ignores what it
    /// hears and scrambles what it says, as a real UART pair would.
    pub async fn run_pty<L: Link>(self, master: L, host_rate: HostRate) -> std::io::Result<()> {
        self.serve(master, Some(host_rate)).await
    }

    async fn serve<L: Link>(self, mut link: L, host_rate: Option<HostRate>) -> std::io::Result<()> {
        let mut dev = Device {
            cfg: &self.cfg,
            world: self.world.as_ref(),
            pose: self.pose.as_ref(),
            rng: Rng::new(self.cfg.seed),
            origin: Instant::now(),
            telegram_index: 0,
        };
        let mut line = Line {
            host_rate,
            free_at: Instant::now(),
            noise: 0x2545_F491,
        };
        let mut ear = Ear {
            decoder: FrameDecoder::for_requests(),
            last_rx: None,
        };
        let mut buf = [0u8; 512];
        let mut next_scan: Option<Instant> = None;
        let mut power_on_at: Option<Instant> = None;
        let start_baud = {
            let mut st = self.handle.state();
            st.faults.unplugged = false;
            st.baud
        };
        if line.host_rate.is_none() {
            link.set_baud(start_baud.bps())?;
        }
        loop {
            let mut out: Vec<Out> = Vec::new();
            let mut scanned: Option<Instant> = None;
            // Wait for the host or for what is due next. What the host said
            // is answered before anything else goes out, so a stream (which
            // leaves no gap of its own) cannot starve it.
            let mut wake = Instant::now() + HOUSEKEEPING;
            for t in [next_scan, power_on_at, ear.last_rx.map(|t| t + IDLE_GAP)]
                .into_iter()
                .flatten()
            {
                wake = wake.min(t);
            }
            tokio::select! {
                // Polled in order, not at random: simulated runs repeat exactly.
                biased;
                r = read_chunk(&mut link, &mut buf) => match r? {
                    None => return Ok(()),
                    Some(n) => self.hear(&mut ear, &buf[..n], &line, &mut dev, power_on_at.is_some(), &mut out),
                },
                _ = tokio::time::sleep_until(wake) => {}
            }
            let now = Instant::now();
            {
                let mut st = self.handle.state();
                if st.faults.unplugged {
                    return Ok(());
                }
                if st.power_cycle {
                    st.power_cycle = false;
                    power_on_at = Some(now + self.cfg.reset_duration);
                    st.raw_mode = mode::ON_REQUEST;
                }
                if power_on_at.is_some_and(|t| now >= t) {
                    power_on_at = None;
                    let rate = st.permanent_baud;
                    dev.power_on(&mut st);
                    out.push(Out::Switch(rate));
                    out.push(Out::Telegram(dev.power_on_telegram(&st)));
                }
                let streaming = mode::is_streaming(st.raw_mode);
                if !streaming || power_on_at.is_some() {
                    next_scan = None;
                } else if next_scan.is_none() {
                    next_scan = Some(dev.next_boundary(now, &st));
                }
                if let Some(t) = next_scan {
                    if now >= t && !st.faults.silent {
                        out.push(Out::Scan(dev.scan(&mut st, t), t));
                        scanned = Some(t);
                    }
                }
                if !st.faults.garbage.is_empty() && !st.faults.silent {
                    out.push(Out::Raw(std::mem::take(&mut st.faults.garbage)));
                }
            }
            if ear.last_rx.is_some_and(|t| now >= t + IDLE_GAP) {
                ear.last_rx = None;
                ear.decoder.mark_idle();
                self.take_requests(&mut dev, &mut ear.decoder, power_on_at.is_some(), &mut out);
            }
            self.emit(&mut link, &mut line, &mut dev, out).await?;
            let st = self.handle.state();
            if let Some(sent) = scanned {
                // The next scan to go out is the newest one the mirror has
                // completed when the line is free again, or the next one to
                // complete: all on the mirror's and the line's own clocks,
                // never on when this loop happened to wake up.
                next_scan = Some(dev.next_scan(sent, line.free_at, &st));
            } else if next_scan.is_some() && st.faults.silent {
                // A silent unit keeps turning its mirror.
                next_scan = Some(dev.next_boundary(Instant::now(), &st));
            }
        }
    }

    /// Bytes from the host: decoded and answered, unless the unit is silent
    /// or the host talks at another rate.
    fn hear(
        &self,
        ear: &mut Ear,
        bytes: &[u8],
        line: &Line,
        dev: &mut Device<'_>,
        resetting: bool,
        out: &mut Vec<Out>,
    ) {
        let heard = {
            let st = self.handle.state();
            !st.faults.silent && line.understands(st.baud)
        };
        if !heard {
            return;
        }
        ear.last_rx = Some(Instant::now());
        let mut rest = bytes;
        while !rest.is_empty() {
            let k = ear.decoder.push(rest);
            rest = &rest[k..];
            self.take_requests(dev, &mut ear.decoder, resetting, out);
        }
    }

    /// Pulls every complete host telegram out of the decoder and answers it.
    fn take_requests(
        &self,
        dev: &mut Device<'_>,
        decoder: &mut FrameDecoder,
        resetting: bool,
        out: &mut Vec<Out>,
    ) {
        loop {
            let before = rejected(decoder);
            let ev = decoder.next_frame();
            if rejected(decoder) > before && !self.handle.state().faults.silent {
                // Notes §3: a bad CRC or impossible length gets the NAK byte and
                // nothing else.
                out.push(Out::Byte(NAK));
                self.handle.state().naks_sent += 1;
            }
            let Some(ev) = ev else {
                return;
            };
            let Frame::Telegram(t) = ev else {
                continue;
            };
            let mut st = self.handle.state();
            if st.faults.silent || resetting {
                // Quirk (assumed): a unit busy resetting hears nothing.
                continue;
            }
            dev.on_telegram(t.payload(), &mut st, out);
        }
    }

    async fn emit<L: Link>(
        &self,
        link: &mut L,
        line: &mut Line,
        dev: &mut Device<'_>,
        out: Vec<Out>,
    ) -> std::io::Result<()> {
        for item in out {
            if self.handle.state().faults.silent {
                continue;
            }
            let bytes = match item {
                Out::Byte(b) => vec![b],
                Out::Raw(bytes) => bytes,
                Out::Pause(d) => {
                    line.free_at = line.free_at.max(Instant::now()) + d;
                    tokio::time::sleep_until(line.free_at).await;
                    continue;
                }
                Out::Scan(reply, due) => {
                    let (bytes, baud) = {
                        let mut st = self.handle.state();
                        (dev.frame(reply, &mut st), st.baud)
                    };
                    line.send(link, &bytes, baud, due).await?;
                    continue;
                }
                Out::Switch(rate) => {
                    // Quirk (notes §4.2): the unit answers a baud change at the
                    // old rate and switches once that is out.
                    tokio::time::sleep_until(line.free_at).await;
                    {
                        let mut st = self.handle.state();
                        if st.baud != rate {
                            st.baud_changes += 1;
                        }
                        st.baud = rate;
                    }
                    if line.host_rate.is_none() {
                        link.set_baud(rate.bps())?;
                    }
                    continue;
                }
                Out::Telegram(reply) => {
                    let mut st = self.handle.state();
                    dev.frame(reply, &mut st)
                }
            };
            if bytes.is_empty() {
                continue;
            }
            let baud = self.handle.state().baud;
            line.send(link, &bytes, baud, Instant::now()).await?;
        }
        Ok(())
    }
}

/// The mock's receiving side: its decoder and when it last heard a byte.
struct Ear {
    decoder: FrameDecoder,
    last_rx: Option<Instant>,
}

/// Candidates the decoder threw out for a bad CRC or length.
fn rejected(d: &FrameDecoder) -> u64 {
    let s = d.stats();
    s.crc_errors + s.oversize + s.undersize
}

/// The wire: pacing and (for ptys) rate mismatch.
struct Line {
    host_rate: Option<HostRate>,
    free_at: Instant,
    noise: u32,
}

impl Line {
    /// True when the host listens at the unit's rate (always, when the link
    /// garbles mismatches itself).
    fn understands(&self, baud: BaudRate) -> bool {
        match &self.host_rate {
            None => true,
            Some(f) => f().is_none_or(|r| r == baud.bps()),
        }
    }

    /// Writes `bytes` paced at `baud`, starting when the line is free but
    /// not before `not_before`. The schedule is absolute: byte i is due when
    /// its last bit would leave a real UART, counted from the start, and
    /// each wake-up writes every byte due by then. A late wake-up therefore
    /// sends more at once instead of pushing the rest of the telegram (and
    /// every later one) back, so the reader sees each telegram end when a
    /// real unit's would.
    async fn send<L: Link>(
        &mut self,
        link: &mut L,
        bytes: &[u8],
        baud: BaudRate,
        not_before: Instant,
    ) -> std::io::Result<()> {
        let bps = baud.bps();
        let start = self.free_at.max(not_before);
        let per_slice = ((u128::from(bps) * PACE_SLICE.as_micros()) / 10_000_000).max(1);
        let per_slice = usize::try_from(per_slice).unwrap_or(usize::MAX);
        let mut sent = 0;
        while sent < bytes.len() {
            let target = (sent + per_slice).min(bytes.len());
            tokio::time::sleep_until(start + transmission_time(target, bps)).await;
            let elapsed = Instant::now().saturating_duration_since(start);
            let due = usize::try_from(elapsed.as_nanos() * u128::from(bps) / 10_000_000_000)
                .unwrap_or(usize::MAX)
                .clamp(target, bytes.len());
            self.write(link, &bytes[sent..due], baud).await?;
            sent = due;
        }
        self.free_at = start + transmission_time(bytes.len(), bps);
        Ok(())
    }

    /// Writes as is, or scrambled when the host listens at another rate.
    async fn write<L: Link>(
        &mut self,
        link: &mut L,
        chunk: &[u8],
        baud: BaudRate,
    ) -> std::io::Result<()> {
        if self.understands(baud) {
            link.write_all(chunk).await
        } else {
            let scrambled: Vec<u8> = chunk
                .iter()
                .map(|b| {
                    self.noise = self
                        .noise
                        .wrapping_mul(1_664_525)
                        .wrapping_add(1_013_904_223);
                    b ^ (self.noise >> 24) as u8 ^ 0x5A
                })
                .collect();
            link.write_all(&scrambled).await
        }
    }
}

/// Which beams one telegram carries, and how much noise they get.
#[derive(Clone, Copy, Debug)]
struct Beams {
    n: usize,
    /// Angle of the first beam in the scanner frame.
    first_rad: f64,
    inc_rad: f64,
    /// The partial-scan number p of mode 2A.
    partial: Option<u8>,
    /// Noise relative to one measurement (a mean of n has 1/√n of it).
    noise_scale: f64,
}

impl Beams {
    /// Every beam of a complete scan.
    fn all(v: ScanVariant) -> Beams {
        Beams {
            n: v.beam_count(),
            first_rad: v.angle_min_rad(),
            inc_rad: v.resolution_rad(),
            partial: None,
            noise_scale: 1.0,
        }
    }
}

/// The sample counts a unit averages over (TK accepts 2..=250).
fn samples_ok(r: Reduction) -> bool {
    match r {
        Reduction::Mean { samples } | Reduction::MeanSubrange { samples, .. } => {
            (2..=250).contains(&samples)
        }
        Reduction::Subrange { .. } => true,
    }
}

/// The simulated unit's behaviour (its state lives in the handle).
struct Device<'a> {
    cfg: &'a MockLmsConfig,
    world: &'a dyn RangeWorld,
    pose: &'a dyn PoseSource,
    rng: Rng,
    /// Mirror phase origin: complete scans end on multiples of the scan
    /// period from here.
    origin: Instant,
    telegram_index: u8,
}

impl Device<'_> {
    fn power_on(&self, st: &mut MockLmsState) {
        st.baud = st.permanent_baud;
        st.raw_mode = mode::ON_REQUEST;
        st.stream = StreamMode::All;
        st.variant = ScanVariant::POWER_ON;
    }

    fn power_on_telegram(&self, st: &MockLmsState) -> Reply {
        // Quirk: the real text is unknown; N3 gives the payload 23 bytes,
        // i.e. 21 bytes of text between the code and the status.
        let mut raw_text = b"LMS291;S05 X01.27 mock".to_vec();
        raw_text.resize(21, b' ');
        Reply {
            body: ReplyBody::PowerOn { raw_text },
            status: st.status_byte,
        }
    }

    /// Time between two streamed telegrams' scans: one mirror turn for the
    /// partial scans of mode 2A, else a complete scan (one, two or four
    /// turns), times the scans a mean of mode 26 or 28 takes.
    fn stream_period(&self, st: &MockLmsState) -> Duration {
        if st.raw_mode == mode::CONTINUOUS_PARTIAL {
            Duration::from_secs_f64(1.0 / MIRROR_HZ)
        } else {
            st.variant.scan_period() * st.stream.samples()
        }
    }

    /// The end of the `k`-th streamed scan from the mirror's origin, for
    /// the `k` that `round` picks from the (fractional) count at `t`.
    fn boundary(&self, t: Instant, st: &MockLmsState, round: fn(u128, u128) -> u128) -> Instant {
        let p = self.stream_period(st).as_nanos().max(1);
        let since = t.saturating_duration_since(self.origin).as_nanos();
        let nanos = u64::try_from(round(since, p) * p).unwrap_or(u64::MAX);
        self.origin + Duration::from_nanos(nanos)
    }

    /// The end of the first scan at or after `t`.
    fn next_boundary(&self, t: Instant, st: &MockLmsState) -> Instant {
        self.boundary(t, st, u128::div_ceil)
    }

    /// After the scan completed at `sent` went out, with the line free at
    /// `free`: the newest scan complete by then if it is a new one (it goes
    /// out at once), else the next one to complete. So a line-limited stream
    /// sends one telegram per line time, a mirror-limited one per scan.
    fn next_scan(&self, sent: Instant, free: Instant, st: &MockLmsState) -> Instant {
        let newest = self.boundary(free, st, |a, b| a / b);
        if newest > sent {
            newest
        } else {
            self.next_boundary(sent + Duration::from_nanos(1), st)
        }
    }

    /// Frames a reply, applying the telegram-level fault injection.
    fn frame(&mut self, reply: Reply, st: &mut State<MockLmsState>) -> Vec<u8> {
        let next = st.faults.next_frame();
        let mut bytes = next.garbage;
        if !next.send {
            return bytes;
        }
        let Ok(mut framed) = reply.to_bytes(self.cfg.unit_address) else {
            return bytes;
        };
        if next.corrupt {
            if let Some(last) = framed.last_mut() {
                *last ^= 0x5A;
            }
        }
        st.telegrams_sent += 1;
        bytes.extend_from_slice(&framed);
        bytes
    }

    fn reply(&self, st: &MockLmsState, body: ReplyBody) -> Reply {
        Reply {
            body,
            status: st.status_byte,
        }
    }

    fn status_block(&self, st: &MockLmsState) -> StatusBlock {
        StatusBlock::from_summary(&StatusSummary {
            software_version: *b"X01.27 ",
            raw_operating_mode: st.raw_mode,
            raw_device_status: 0,
            raw_measuring_mode: st.config.measuring_mode().raw(),
            raw_angle_deg: st.variant.fov().degrees(),
            raw_resolution_cdeg: st.variant.resolution().centidegrees(),
            raw_baud_code: st.baud.raw_status_code(),
            permanent_baud: st.permanent_baud != BaudRate::B9600,
            address: self.cfg.unit_address,
            raw_unit: st.config.raw()[6],
        })
    }

    /// Answers one host telegram (payload = the bytes LEN counts).
    fn on_telegram(&mut self, payload: &[u8], st: &mut MockLmsState, out: &mut Vec<Out>) {
        if st.nak_next > 0 {
            st.nak_next -= 1;
            st.naks_sent += 1;
            out.push(Out::Byte(NAK));
            return;
        }
        out.push(Out::Pause(self.cfg.reply_delay));
        out.push(Out::Byte(ACK));
        st.acks_sent += 1;
        let request = match Request::decode_payload(payload) {
            Ok(r) => r,
            Err(_) => {
                // Quirk (assumed): Player 3 writes only the first 7 bytes
                // of the configuration. Whether a real unit accepts that is
                // unknown; the mock takes the prefix so Player can start.
                if payload.first() == Some(&code::WRITE_CONFIG) && payload.len() > 7 {
                    self.write_config_prefix(&payload[1..], st, out);
                } else {
                    out.push(Out::Telegram(self.reply(
                        st,
                        ReplyBody::IncorrectCommand {
                            raw_data: Vec::new(),
                        },
                    )));
                }
                return;
            }
        };
        if st.requests.len() >= 10_000 {
            st.requests.drain(..5_000);
        }
        st.requests.push(request.clone());
        if let Some(slot) = st
            .refuse
            .iter_mut()
            .find(|(c, n)| *c == request.code() && *n > 0)
        {
            slot.1 -= 1;
            out.push(Out::Telegram(self.reply(
                st,
                ReplyBody::IncorrectCommand {
                    raw_data: Vec::new(),
                },
            )));
            return;
        }
        let streaming = mode::is_streaming(st.raw_mode);
        let body = match request {
            Request::Reset => {
                out.push(Out::Telegram(self.reply(st, ReplyBody::ResetAck)));
                st.power_cycle = true;
                return;
            }
            Request::SetMode(m) => {
                // Quirk (assumed, after N3's simulator): modes the mock does
                // not emulate (minima, fields, reflectivity) are refused
                // with result 01 rather than silently ignored, and so are
                // means and ranges TK would not send (2..=250 samples, a
                // range inside the scan). A wrong password is 01 too.
                let accepted = match &m {
                    OperatingMode::Installation { password } => *password == self.cfg.password,
                    OperatingMode::Reduced(r) => {
                        StreamMode::Reduced(*r).beams(st.variant).is_some() && samples_ok(*r)
                    }
                    OperatingMode::Other { .. } => false,
                    _ => true,
                };
                let mut switch = None;
                if accepted {
                    match m {
                        // The rate changes once the answer is out.
                        OperatingMode::SetBaud(b) => switch = Some(b),
                        OperatingMode::ContinuousAll => {
                            st.raw_mode = m.raw_mode();
                            st.stream = StreamMode::All;
                        }
                        OperatingMode::Reduced(r) => {
                            st.raw_mode = m.raw_mode();
                            st.stream = StreamMode::Reduced(r);
                        }
                        _ => st.raw_mode = m.raw_mode(),
                    }
                }
                let result = if accepted {
                    ModeResult::Ok
                } else {
                    ModeResult::BadPassword
                };
                out.push(Out::Telegram(
                    self.reply(st, ReplyBody::ModeChanged(result)),
                ));
                if let Some(b) = switch {
                    out.push(Out::Switch(b));
                }
                return;
            }
            Request::RequestScan => {
                let all = Beams::all(st.variant);
                ReplyBody::MeasuredValues(self.scan_body(st, all))
            }
            Request::RequestStatus => ReplyBody::Status(self.status_block(st)),
            Request::RequestErrors => ReplyBody::Errors(st.error_log.clone()),
            Request::RequestOperatingData => ReplyBody::OperatingData {
                raw_operating_time: 1234,
                raw_switch_ons: 56,
            },
            Request::RequestType => ReplyBody::DeviceType {
                raw_text: self.cfg.type_text.clone(),
            },
            Request::SetVariant {
                raw_angle_deg,
                raw_resolution_cdeg,
            } => {
                // Quirk: a variant change while streaming stops a real
                // unit's output (TK); the mock refuses it instead.
                let v = ScanVariant::from_raw(raw_angle_deg, raw_resolution_cdeg);
                let accepted = match v {
                    Some(v) if !streaming => {
                        st.variant = v;
                        true
                    }
                    _ => false,
                };
                ReplyBody::Variant {
                    accepted,
                    raw_angle_deg,
                    raw_resolution_cdeg,
                }
            }
            Request::RequestConfig => ReplyBody::Config(st.config.clone()),
            Request::WriteConfig(c) => {
                let accepted = st.raw_mode == mode::INSTALLATION;
                if accepted {
                    st.config = c.clone();
                    out.push(Out::Pause(self.cfg.config_write_delay));
                }
                ReplyBody::ConfigWritten {
                    accepted,
                    config: c,
                }
            }
            Request::Other { .. } => ReplyBody::IncorrectCommand {
                raw_data: Vec::new(),
            },
        };
        out.push(Out::Telegram(self.reply(st, body)));
    }

    fn write_config_prefix(&self, data: &[u8], st: &mut MockLmsState, out: &mut Vec<Out>) {
        let accepted = st.raw_mode == mode::INSTALLATION && data.len() <= st.config.raw().len();
        let mut raw = st.config.raw().to_vec();
        if accepted {
            raw[..data.len()].copy_from_slice(data);
            if let Ok(c) = LmsConfig::from_raw(&raw) {
                st.config = c;
            }
            out.push(Out::Pause(self.cfg.config_write_delay));
        }
        let config = st.config.clone();
        out.push(Out::Telegram(
            self.reply(st, ReplyBody::ConfigWritten { accepted, config }),
        ));
    }

    /// The next streamed telegram: a complete scan in mode 24, the next
    /// interlaced partial scan in mode 2A.
    fn scan(&mut self, st: &mut MockLmsState, done: Instant) -> Reply {
        let turns = st.variant.resolution().turns_per_scan();
        let since = done.saturating_duration_since(self.origin);
        // `done` ends a turn; rounding keeps nanosecond steps from landing
        // it in the turn before.
        let turn = (since.as_secs_f64() * MIRROR_HZ).round() as u64;
        st.scans_completed = turn / u64::from(turns.max(1));
        let v = st.variant;
        let body = if st.raw_mode == mode::CONTINUOUS_PARTIAL {
            // Partial scan p starts p × 0.25° in; a 0.5° variant uses
            // offsets 0 and 2, a 0.25° variant all four.
            let step = 4 / turns.max(1);
            let p = ((turn % u64::from(turns.max(1))) as u32 * step) as u8;
            let beams = Beams {
                n: usize::from(v.fov().degrees()) + 1,
                first_rad: v.angle_min_rad() + f64::from(p) * 0.25f64.to_radians(),
                inc_rad: 1f64.to_radians(),
                partial: Some(p),
                noise_scale: 1.0,
            };
            ReplyBody::MeasuredValues(self.scan_body(st, beams))
        } else {
            // The means of modes 26 and 28 average the noise of `samples`
            // scans of a robot standing still (the truth is cast once).
            let out = st.stream;
            let mut beams = Beams::all(v);
            beams.noise_scale = 1.0 / f64::from(out.samples()).sqrt();
            if let StreamMode::Reduced(r) = out {
                if let Some((first, _)) = r.range() {
                    beams.n = out.beams(v).unwrap_or(0);
                    beams.first_rad += f64::from(first.saturating_sub(1)) * beams.inc_rad;
                }
            }
            let values = self.scan_body(st, beams);
            match out {
                StreamMode::All => ReplyBody::MeasuredValues(values),
                StreamMode::Reduced(reduction) => ReplyBody::Reduced { reduction, values },
            }
        };
        st.scans_sent += 1;
        Reply {
            body,
            status: st.status_byte,
        }
    }

    /// Ray-casts the beams of one telegram from the scanner's world pose.
    fn scan_body(&mut self, st: &mut MockLmsState, beams: Beams) -> MeasuredValues {
        let Beams {
            n,
            first_rad,
            inc_rad: inc,
            partial,
            noise_scale,
        } = beams;
        let mm = st.config.measuring_mode();
        let raw_unit = st.config.raw()[6];
        let scale = if raw_unit == 1 { 0.001 } else { 0.01 };
        let bits = mm.distance_bits().unwrap_or(13);
        let no_return = ((1u32 << bits) - 1) as u16;
        let max_raw = mm.max_raw_distance().unwrap_or(u32::from(no_return) - 9);
        let max_m = f64::from(max_raw) * scale;
        let pose = self.pose.true_pose().compose(&self.cfg.mount);
        let mut truth = Vec::with_capacity(n);
        let mut raw_values = Vec::with_capacity(n);
        for i in 0..n {
            let a = pose.theta_rad + first_rad + i as f64 * inc;
            let hit = self.world.laser_range_m((pose.x_m, pose.y_m), a, max_m);
            truth.push(hit);
            let raw = match hit {
                Some(r) => {
                    let noisy = r + noise_scale * self.cfg.range_noise_m * self.rng.gaussian();
                    let units = (noisy / scale).round().clamp(0.0, f64::from(max_raw));
                    units as u16
                }
                None => no_return,
            };
            raw_values.push(raw);
        }
        st.last_scan_truth_m = truth;
        let indices = st.config.real_time_indices().then(|| {
            self.telegram_index = self.telegram_index.wrapping_add(1);
            RealTimeIndices {
                scan: (st.scans_completed & 0xFF) as u8,
                telegram: self.telegram_index,
            }
        });
        MeasuredValues {
            partial: partial.is_some(),
            partial_index: partial.unwrap_or(0),
            raw_unit_bits: raw_unit & 0b11,
            raw_values,
            indices,
        }
    }
}
