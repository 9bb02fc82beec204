//! Sans-IO LMS 2xx session: start-up, streaming supervision and shutdown as
//! a state machine.
//!
//! Owns the procedure of `firmware-notes/lms291.md` §7: probing the four
//! line rates (a unit may be at any of them, possibly still streaming),
//! switching to the configured rate with `20 4x` and its `A0`, settling,
//! then type, configuration, variant and continuous output, stall detection
//! while streaming, and the stop sequence. It also owns the reply decoder
//! and the idle-line rule of §1 (after `idle_gap` of silence a half-received
//! telegram is abandoned). Input is the bytes that arrived with their
//! arrival time on the daemon clock, and `now`; output is
//! [`Action`](crate::device::Action)s and [`Event`]s through the
//! [`device::Session`] trait. It must never do I/O, read a clock, sleep, or
//! look at bytes below the telegram level itself (that is `frame`).
//!
//! Policy on retries (notes §4.2, §7): reads and the idempotent mode changes
//! (`20 24`, `20 25`) are retried on timeout; commands that change state
//! (baud, variant, installation, `77`) are not, because a lost answer leaves
//! the device state unknown: the session reprobes instead. A NAK means the
//! device did not act on the telegram, so any request is resent after it.

use std::convert::Infallible;
use std::time::Duration;

use thiserror::Error;

use super::frame::{Frame, FrameDecoder, FrameStats};
use super::message::{
    code, transmission_time, BaudRate, DeviceStatus, LmsConfig, MeasuringMode, ModeResult,
    OperatingMode, Reply, ReplyBody, Request, ScanContext, ScanVariant, StatusSummary, StreamMode,
    Unit, DEFAULT_PASSWORD, INCORRECT_COMMAND_MEANING, NAK_MEANING,
};
use crate::device::{self, LinkStats, Outbox};
use crate::sample::{LaserScan, Pose2, Stamp};

/// What the LMS driver publishes.
pub type Event = device::Event<LaserScan, Fault>;

/// What the session wants from the LMS and how patient it is.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionConfig {
    /// Line rate to run at.
    pub baud: BaudRate,
    /// Try 500 kbaud while probing (only works over RS-422).
    pub probe_500k: bool,
    /// Field of view and resolution to scan with.
    pub variant: ScanVariant,
    /// Unit of the measured values (configuration byte 6).
    pub unit: Unit,
    /// How a value word splits into distance and flags (configuration byte 5).
    pub measuring_mode: MeasuringMode,
    /// Ask for the two real-time index bytes in every scan.
    pub real_time_indices: bool,
    /// What to stream: every value (`20 24`), means (`26`), a range of
    /// beams (`27`) or both (`28`).
    pub stream: StreamMode,
    /// Installation-mode password.
    pub password: [u8; 8],
    /// The scanner's pose in the robot frame, copied into every scan.
    pub mount: Pose2,
    /// Device address of the unit (replies come from 0x80 | address).
    pub unit_address: u8,
    /// Line silence after which a half-received telegram is abandoned
    /// (the LMS leaves at most about 14 ms between bytes, notes §1).
    pub idle_gap: Duration,
    /// Patience for ordinary replies (`31`, `3A`, `74`).
    pub reply_timeout: Duration,
    /// Patience for `A0` after a `20` (also bounds each probed rate).
    pub mode_timeout: Duration,
    /// Patience for `F7` (the LMS writes EEPROM).
    pub config_write_timeout: Duration,
    /// Pause after the host changes rate, before checking the link.
    pub baud_settle: Duration,
    /// Sends of one retryable request before giving up.
    pub max_tries: u32,
    /// Pause before resending after a NAK.
    pub nak_backoff: Duration,
    /// A stream is stalled after this many expected periods without a scan.
    pub stall_periods: u32,
    /// On shutdown, put the unit back to 9600 baud for the next program.
    pub restore_9600_on_shutdown: bool,
}

impl Default for SessionConfig {
    fn default() -> SessionConfig {
        SessionConfig {
            baud: BaudRate::B38400,
            probe_500k: false,
            variant: ScanVariant::POWER_ON,
            unit: Unit::Mm,
            measuring_mode: MeasuringMode::R13FieldsAbDazzle,
            real_time_indices: false,
            stream: StreamMode::All,
            password: DEFAULT_PASSWORD,
            mount: Pose2::IDENTITY,
            unit_address: 0,
            idle_gap: Duration::from_millis(15),
            reply_timeout: Duration::from_secs(1),
            mode_timeout: Duration::from_secs(3),
            config_write_timeout: Duration::from_secs(15),
            baud_settle: Duration::from_millis(300),
            max_tries: 3,
            nak_backoff: Duration::from_millis(30),
            stall_periods: 5,
            restore_9600_on_shutdown: true,
        }
    }
}

/// What went wrong, for logs and health.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum Fault {
    /// A whole probe cycle found nobody.
    #[error("no LMS answered at any of {rates_tried} line rates; probing again")]
    NoDevice {
        /// How many rates the cycle tried.
        rates_tried: usize,
    },
    /// A request went unanswered.
    #[error("no reply {expected_reply:#04x} within {timeout_ms} ms after {tries} tries")]
    Timeout {
        /// The reply code that was awaited.
        expected_reply: u8,
        /// Patience per send.
        timeout_ms: u64,
        /// Sends made.
        tries: u32,
    },
    /// Too many NAKs in a row for one request.
    #[error("{naks} NAKs for command {command:#04x}: {}", NAK_MEANING)]
    Nak {
        /// The command code.
        command: u8,
        /// NAKs received for it.
        naks: u32,
    },
    /// A `92` answer.
    #[error("command {command:#04x} refused: {}", INCORRECT_COMMAND_MEANING)]
    Refused {
        /// The command code.
        command: u8,
    },
    /// An `A0` with a result other than success.
    #[error("operating mode {raw_mode:#04x}: {}", .result.meaning())]
    ModeRefused {
        /// The mode byte asked for.
        raw_mode: u8,
        /// What the unit answered.
        result: ModeResult,
    },
    /// A `BB` refusing the variant or echoing another one.
    #[error("variant {angle_deg} deg / {resolution_cdeg}/100 deg refused or not echoed")]
    VariantRefused {
        /// Field of view asked for.
        angle_deg: u16,
        /// Resolution asked for, hundredths of a degree.
        resolution_cdeg: u16,
    },
    /// An `F7` refusing the block, or a read-back that differs.
    #[error("configuration write refused or read back different")]
    ConfigRejected,
    /// The status after a rate change names another rate.
    #[error("LMS does not confirm {bps} baud after the switch")]
    BaudSwitchFailed {
        /// The rate switched to.
        bps: u32,
    },
    /// No scan for too long while streaming.
    #[error("no scan for {silent_ms} ms (one expected every {period_ms} ms); re-initialising")]
    Stalled {
        /// Time since the last scan.
        silent_ms: u64,
        /// The expected telegram period.
        period_ms: u64,
    },
    /// An unhealthy status byte (reported once per change).
    #[error("LMS status: {0}")]
    Status(DeviceStatus),
    /// A `90` after start-up.
    #[error("LMS sent a power-on telegram (it reset); re-initialising")]
    DeviceRestarted,
    /// The link failed; the driver is reopening it.
    #[error("LMS link lost: {reason}")]
    Disconnected {
        /// What the link said.
        reason: String,
    },
}

/// Counters for health reporting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SessionStats {
    /// Scans handed to the daemon.
    pub scans_published: u64,
    /// `B0`s that did not fit the variant or measuring mode.
    pub scans_rejected: u64,
    /// `B0`s seen while not streaming (a unit left streaming, or the tail
    /// of the stream after `20 25`).
    pub scans_ignored: u64,
    /// Replies that matched no pending request.
    pub stray_replies: u64,
    /// Telegrams the message layer could not decode.
    pub undecodable: u64,
    /// Bare ACK bytes received.
    pub acks: u64,
    /// Bare NAK bytes received.
    pub naks: u64,
    /// Complete probe cycles started.
    pub probe_cycles: u64,
    /// Stalls detected while streaming.
    pub stalls: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Idle,
    /// `20 25` sent at `rates[index]`.
    ProbeStop,
    /// `31` sent at `rates[index]`.
    ProbeStatus,
    /// `20 4x` sent at the old rate.
    SwitchCommand,
    /// Host switched; waiting `baud_settle` before checking.
    SwitchSettle,
    /// `31` sent at the new rate.
    SwitchVerify,
    ReadType,
    ReadConfig,
    SetVariant,
    EnterInstall,
    WriteConfig,
    LeaveInstall,
    VerifyConfig,
    StartStream,
    Streaming,
    StopStream,
    RestoreBaud,
    Stopped,
    Failed,
}

#[derive(Clone, Debug)]
struct Pending {
    request: Request,
    expect: u8,
    timeout: Duration,
    deadline: Stamp,
    tries: u32,
    naks: u32,
    resend_at: Option<Stamp>,
}

/// The LMS start-up / streaming / shutdown state machine.
#[derive(Debug)]
pub struct Session {
    cfg: SessionConfig,
    phase: Phase,
    pending: Option<Pending>,
    settle_until: Option<Stamp>,
    rates: Vec<BaudRate>,
    rate_index: usize,
    baud: BaudRate,
    status: Option<StatusSummary>,
    device_type: Option<Vec<u8>>,
    config: Option<LmsConfig>,
    wanted_config: Option<LmsConfig>,
    context: Option<ScanContext>,
    last_scan: Stamp,
    /// The stamp of the last scan published (stamps strictly increase).
    last_scan_stamp: Option<Stamp>,
    /// When the last byte of the frame being handled arrived, if earlier
    /// than the call's time (several frames in one read).
    frame_end: Option<Stamp>,
    last_status: DeviceStatus,
    decoder: FrameDecoder,
    last_rx: Option<Stamp>,
    rate_changes: u64,
    out: Outbox<LaserScan, Fault>,
    stats: SessionStats,
}

impl From<SessionConfig> for Session {
    fn from(cfg: SessionConfig) -> Session {
        Session {
            decoder: FrameDecoder::for_replies(cfg.unit_address),
            cfg,
            phase: Phase::Idle,
            pending: None,
            settle_until: None,
            rates: Vec::new(),
            rate_index: 0,
            baud: BaudRate::B9600,
            status: None,
            device_type: None,
            config: None,
            wanted_config: None,
            context: None,
            last_scan: Stamp::ZERO,
            last_scan_stamp: None,
            frame_end: None,
            last_status: DeviceStatus::OK,
            last_rx: None,
            rate_changes: 0,
            out: Outbox::default(),
            stats: SessionStats::default(),
        }
    }
}

impl device::Session for Session {
    // A sensor: the daemon has nothing to tell it.
    type Command = Infallible;
    type Sample = LaserScan;
    type Fault = Fault;

    /// Begins (or restarts) initialisation from probing.
    fn start(&mut self, now: Stamp) {
        self.decoder.reset();
        self.last_rx = None;
        self.probe_from(self.cfg.baud, now);
    }

    fn receive(&mut self, bytes: &[u8], at: Stamp) {
        self.last_rx = Some(at);
        let mut rest = bytes;
        while !rest.is_empty() {
            let k = self.decoder.push(rest);
            rest = &rest[k..];
            if self.drain_decoder(at, rest.len()) {
                // The rate changed: what follows was sent at the other rate.
                return;
            }
        }
    }

    fn command(&mut self, cmd: Infallible, _now: Stamp) {
        match cmd {}
    }

    /// Advances timers: the idle line, retries, timeouts, settling, stalls.
    fn poll(&mut self, now: Stamp) {
        if let Some(t) = self.last_rx {
            if now >= t.plus(self.cfg.idle_gap) {
                self.last_rx = None;
                self.decoder.mark_idle();
                self.drain_decoder(now, 0);
            }
        }
        self.tick(now);
    }

    fn next_deadline(&self) -> Option<Stamp> {
        let pending = self
            .pending
            .as_ref()
            .map(|p| p.resend_at.unwrap_or(p.deadline));
        let stall = (self.phase == Phase::Streaming).then(|| {
            self.last_scan
                .plus(self.expected_period() * self.cfg.stall_periods.max(1))
                .plus(Duration::from_millis(1))
        });
        let idle = self.last_rx.map(|t| t.plus(self.cfg.idle_gap));
        [pending, self.settle_until, stall, idle]
            .into_iter()
            .flatten()
            .min()
    }

    /// Begins the stop sequence from whatever state the session is in
    /// (failed included: the unit may still stream, or sit at another
    /// rate): `20 25`, then `20 42` if asked to restore 9600, each tried
    /// even when the one before went unanswered. Only a session that never
    /// started has nothing to say.
    fn begin_shutdown(&mut self, now: Stamp) {
        match self.phase {
            Phase::Idle | Phase::Stopped => {
                self.phase = Phase::Stopped;
                self.pending = None;
            }
            Phase::StopStream | Phase::RestoreBaud => {}
            _ => {
                self.settle_until = None;
                self.send(
                    Phase::StopStream,
                    Request::SetMode(OperatingMode::MonitorOnRequest),
                    self.cfg.mode_timeout,
                    now,
                );
            }
        }
    }

    fn is_done(&self) -> bool {
        self.phase == Phase::Stopped
    }

    fn is_failed(&self) -> bool {
        self.phase == Phase::Failed
    }

    fn link_lost(&mut self, reason: &str, _now: Stamp) {
        self.pending = None;
        self.settle_until = None;
        self.context = None;
        if !matches!(self.phase, Phase::Stopped | Phase::Failed) {
            self.phase = Phase::Idle;
        }
        self.out.clear_actions();
        self.out.down(Fault::Disconnected {
            reason: reason.to_string(),
        });
    }

    fn outbox(&mut self) -> &mut Outbox<LaserScan, Fault> {
        &mut self.out
    }

    fn link_stats(&self) -> LinkStats {
        (*self.decoder.stats()).into()
    }
}

impl Session {
    /// A session that has not started.
    pub fn new(cfg: SessionConfig) -> Session {
        Session::from(cfg)
    }

    /// Feeds one decoded frame that arrived at `now`.
    pub fn on_frame(&mut self, frame: &Frame, now: Stamp) {
        match frame {
            Frame::Ack => self.stats.acks += 1,
            Frame::Nak => self.on_nak(now),
            Frame::Telegram(t) => match Reply::decode(t) {
                Ok(r) => self.on_reply(r, t.wire_len(), now),
                Err(_) => self.stats.undecodable += 1,
            },
        }
    }

    /// Protocol counters.
    pub fn stats(&self) -> SessionStats {
        self.stats
    }

    /// The reply decoder's counters.
    pub fn decoder_stats(&self) -> FrameStats {
        *self.decoder.stats()
    }

    /// True while scans are being published.
    pub fn is_streaming(&self) -> bool {
        self.phase == Phase::Streaming
    }

    /// The rate the host is (or should be) at.
    pub fn baud(&self) -> BaudRate {
        self.baud
    }

    /// The last status block read.
    pub fn status(&self) -> Option<&StatusSummary> {
        self.status.as_ref()
    }

    /// The type string (`BA`) read at start-up.
    pub fn device_type(&self) -> Option<&[u8]> {
        self.device_type.as_deref()
    }

    /// The configuration in force.
    pub fn config(&self) -> Option<&LmsConfig> {
        self.config.as_ref()
    }

    /// Time between telegrams the stream should deliver.
    pub fn expected_period(&self) -> Duration {
        self.cfg
            .stream
            .telegram_period(self.cfg.variant, self.baud, self.cfg.real_time_indices)
    }

    // -- internals ---------------------------------------------------------

    /// Hands every complete frame in the decoder to the session; true when
    /// one of them changed the line rate (the decoder was reset).
    /// Handles the frames the decoder holds, `unpushed` bytes of the read
    /// at `at` not yet given to it. A frame's last byte arrived before every
    /// byte behind it (those still buffered and those not pushed), so a
    /// read that brings two scans stamps the first one earlier by the
    /// second's transmission time, not both the same.
    fn drain_decoder(&mut self, at: Stamp, unpushed: usize) -> bool {
        while let Some(frame) = self.decoder.next_frame() {
            let epoch = self.rate_changes;
            let behind = self.decoder.buffered() + unpushed;
            self.frame_end =
                (behind > 0).then(|| at.minus(transmission_time(behind, self.baud.bps())));
            self.on_frame(&frame, at);
            self.frame_end = None;
            if self.rate_changes != epoch {
                return true;
            }
        }
        false
    }

    /// Timers: retries, timeouts, settling, stall detection.
    fn tick(&mut self, now: Stamp) {
        if let Some(until) = self.settle_until {
            if now >= until {
                self.settle_until = None;
                self.send(
                    Phase::SwitchVerify,
                    Request::RequestStatus,
                    self.cfg.reply_timeout,
                    now,
                );
            }
        }
        let mut resend = None;
        let mut timed_out = false;
        if let Some(p) = &mut self.pending {
            match p.resend_at {
                Some(at) if now >= at => {
                    p.resend_at = None;
                    p.deadline = now.plus(p.timeout);
                    resend = p.request.to_bytes().ok();
                }
                Some(_) => {}
                None => timed_out = now >= p.deadline,
            }
        }
        if let Some(bytes) = resend {
            self.out.send(bytes);
        }
        if timed_out {
            self.on_timeout(now);
        }
        if self.phase == Phase::Streaming {
            let period = self.expected_period();
            let limit = period * self.cfg.stall_periods.max(1);
            let silent = now.since(self.last_scan);
            if silent > limit {
                self.stats.stalls += 1;
                self.out.down(Fault::Stalled {
                    silent_ms: silent.as_millis() as u64,
                    period_ms: period.as_millis() as u64,
                });
                self.probe_from(self.baud, now);
            }
        }
    }

    fn send(&mut self, phase: Phase, request: Request, timeout: Duration, now: Stamp) {
        self.phase = phase;
        match request.to_bytes() {
            Ok(bytes) => self.out.send(bytes),
            // Cannot happen for the requests the session builds (at most 35
            // bytes); fail loudly rather than wait forever.
            Err(_) => {
                self.fail(Fault::ConfigRejected);
                return;
            }
        }
        self.pending = Some(Pending {
            expect: request.reply_code(),
            request,
            timeout,
            deadline: now.plus(timeout),
            tries: 1,
            naks: 0,
            resend_at: None,
        });
    }

    fn fail(&mut self, fault: Fault) {
        self.out.down(fault);
        self.pending = None;
        self.settle_until = None;
        self.phase = Phase::Failed;
    }

    /// Changes the rate the host listens at; bytes buffered or still to
    /// come from the same read were sent at the old rate and are dropped.
    fn set_baud(&mut self, rate: BaudRate) {
        self.baud = rate;
        self.rate_changes += 1;
        self.out.set_baud(rate.bps());
        self.decoder.reset();
    }

    /// Starts a probe cycle with `first`, then the configured rate, then
    /// 9600, 38400, 19200 and (if allowed) 500 k.
    fn probe_from(&mut self, first: BaudRate, now: Stamp) {
        let mut rates = Vec::with_capacity(5);
        let mut candidates = vec![
            first,
            self.cfg.baud,
            BaudRate::B9600,
            BaudRate::B38400,
            BaudRate::B19200,
        ];
        if self.cfg.probe_500k || self.cfg.baud == BaudRate::B500000 {
            candidates.push(BaudRate::B500000);
        }
        for r in candidates {
            if !rates.contains(&r) {
                rates.push(r);
            }
        }
        self.rates = rates;
        self.stats.probe_cycles += 1;
        self.settle_until = None;
        self.context = None;
        self.probe_rate(0, now);
    }

    fn probe_rate(&mut self, index: usize, now: Stamp) {
        let Some(&rate) = self.rates.get(index) else {
            self.out.down(Fault::NoDevice {
                rates_tried: self.rates.len(),
            });
            let first = self.rates.first().copied().unwrap_or(self.cfg.baud);
            self.probe_from(first, now);
            return;
        };
        self.rate_index = index;
        self.set_baud(rate);
        // `20 25` first: it also silences a unit left streaming.
        self.send(
            Phase::ProbeStop,
            Request::SetMode(OperatingMode::MonitorOnRequest),
            self.cfg.mode_timeout,
            now,
        );
    }

    fn next_rate(&mut self, now: Stamp) {
        self.probe_rate(self.rate_index + 1, now);
    }

    /// Reads and the idempotent mode changes; never baud, variant,
    /// installation or configuration writes.
    fn retryable(request: &Request) -> bool {
        matches!(
            request,
            Request::RequestStatus
                | Request::RequestType
                | Request::RequestConfig
                | Request::RequestErrors
                | Request::RequestOperatingData
                | Request::SetMode(
                    OperatingMode::ContinuousAll
                        | OperatingMode::MonitorOnRequest
                        | OperatingMode::Reduced(_)
                )
        )
    }

    fn on_timeout(&mut self, now: Stamp) {
        let Some(p) = self.pending.take() else {
            return;
        };
        if Self::retryable(&p.request)
            && p.tries < self.cfg.max_tries
            && self.phase != Phase::ProbeStop
        {
            if let Ok(bytes) = p.request.to_bytes() {
                self.out.send(bytes);
            }
            self.pending = Some(Pending {
                tries: p.tries + 1,
                deadline: now.plus(p.timeout),
                ..p
            });
            return;
        }
        match self.phase {
            // Nobody at this rate (or only garbage): try the next one.
            Phase::ProbeStop | Phase::ProbeStatus => self.next_rate(now),
            Phase::StopStream | Phase::RestoreBaud => {
                self.out.warn(self.timeout_fault(&p));
                self.next_stop_step(now);
            }
            _ => {
                self.out.down(self.timeout_fault(&p));
                self.probe_from(self.baud, now);
            }
        }
    }

    fn timeout_fault(&self, p: &Pending) -> Fault {
        Fault::Timeout {
            expected_reply: p.expect,
            timeout_ms: p.timeout.as_millis() as u64,
            tries: p.tries,
        }
    }

    fn on_nak(&mut self, now: Stamp) {
        self.stats.naks += 1;
        let Some(p) = &mut self.pending else {
            return;
        };
        p.naks += 1;
        if p.naks < self.cfg.max_tries {
            // The LMS did not act on the telegram, so resending is safe.
            p.resend_at = Some(now.plus(self.cfg.nak_backoff));
            return;
        }
        let fault = Fault::Nak {
            command: p.request.code(),
            naks: p.naks,
        };
        self.out.warn(fault);
        self.pending = None;
        if matches!(self.phase, Phase::StopStream | Phase::RestoreBaud) {
            self.next_stop_step(now);
        } else {
            self.probe_from(self.baud, now);
        }
    }

    fn on_reply(&mut self, r: Reply, wire_len: usize, now: Stamp) {
        let code = r.code();
        if code == code::POWER_ON {
            // Quirk: after a reset or power cycle the unit is back in mode
            // 25 at 9600 (or its permanent rate) with the power-on variant.
            if !matches!(
                self.phase,
                Phase::Idle
                    | Phase::ProbeStop
                    | Phase::ProbeStatus
                    | Phase::Stopped
                    | Phase::Failed
            ) {
                self.out.down(Fault::DeviceRestarted);
                self.probe_from(self.baud, now);
            }
            return;
        }
        if r.body.is_scan() {
            if self.phase == Phase::Streaming {
                self.on_scan(&r.body, r.status, wire_len, now);
            } else {
                self.stats.scans_ignored += 1;
            }
            return;
        }
        let Some(p) = &self.pending else {
            self.stats.stray_replies += 1;
            return;
        };
        if code == code::INCORRECT_COMMAND {
            let command = p.request.code();
            self.pending = None;
            self.on_refused(command, now);
            return;
        }
        if code != p.expect {
            self.stats.stray_replies += 1;
            return;
        }
        self.pending = None;
        self.advance(r, now);
    }

    fn on_scan(&mut self, body: &ReplyBody, status: DeviceStatus, wire_len: usize, now: Stamp) {
        self.last_scan = now;
        if status != self.last_status {
            if !status.is_healthy() {
                self.out.warn(Fault::Status(status));
            }
            self.last_status = status;
        }
        let Some(ctx) = self.context else {
            self.stats.scans_rejected += 1;
            return;
        };
        // The scan was complete when its telegram started to arrive; and
        // after the one before (a clock that steps back must not reorder).
        let end = self.frame_end.unwrap_or(now);
        let mut stamp = end.minus(transmission_time(wire_len, self.baud.bps()));
        if let Some(prev) = self.last_scan_stamp {
            if stamp <= prev {
                stamp = prev.plus(Duration::from_nanos(1));
            }
        }
        self.last_scan_stamp = Some(stamp);
        match body.to_laser_scan(&ctx, stamp) {
            Some(Ok(scan)) => {
                self.stats.scans_published += 1;
                self.out.data(scan);
            }
            Some(Err(_)) | None => self.stats.scans_rejected += 1,
        }
    }

    fn advance(&mut self, r: Reply, now: Stamp) {
        let cfg_reply = self.cfg.reply_timeout;
        let cfg_mode = self.cfg.mode_timeout;
        match (self.phase, r.body) {
            (Phase::ProbeStop, _) => {
                self.send(Phase::ProbeStatus, Request::RequestStatus, cfg_reply, now)
            }
            (Phase::ProbeStatus, ReplyBody::Status(block)) => {
                let s = block.summary();
                // A stale reply to something sent at another rate would
                // name that other rate.
                if s.baud() != Some(self.baud) {
                    self.next_rate(now);
                    return;
                }
                self.status = Some(s);
                if self.baud == self.cfg.baud {
                    self.send(Phase::ReadType, Request::RequestType, cfg_reply, now);
                } else {
                    self.send(
                        Phase::SwitchCommand,
                        Request::SetMode(OperatingMode::SetBaud(self.cfg.baud)),
                        cfg_mode,
                        now,
                    );
                }
            }
            (Phase::SwitchCommand, ReplyBody::ModeChanged(ModeResult::Ok)) => {
                // The LMS answered at the old rate and switches now.
                self.set_baud(self.cfg.baud);
                self.phase = Phase::SwitchSettle;
                self.settle_until = Some(now.plus(self.cfg.baud_settle));
            }
            (Phase::SwitchVerify, ReplyBody::Status(block)) => {
                let s = block.summary();
                if s.baud() == Some(self.cfg.baud) {
                    self.status = Some(s);
                    self.send(Phase::ReadType, Request::RequestType, cfg_reply, now);
                } else {
                    self.out.down(Fault::BaudSwitchFailed {
                        bps: self.cfg.baud.bps(),
                    });
                    self.probe_from(self.baud, now);
                }
            }
            (Phase::ReadType, ReplyBody::DeviceType { raw_text }) => {
                self.device_type = Some(raw_text);
                self.send(Phase::ReadConfig, Request::RequestConfig, cfg_reply, now);
            }
            (Phase::ReadConfig, ReplyBody::Config(c)) => {
                let mut wanted = c.clone();
                wanted.set_unit(self.cfg.unit);
                wanted.set_measuring_mode(self.cfg.measuring_mode);
                wanted.set_real_time_indices(self.cfg.real_time_indices);
                self.config = Some(c);
                self.wanted_config = Some(wanted);
                self.set_variant_or_go_on(now);
            }
            (
                Phase::SetVariant,
                ReplyBody::Variant {
                    accepted,
                    raw_angle_deg,
                    raw_resolution_cdeg,
                },
            ) => {
                let v = self.cfg.variant;
                let echo_ok = raw_angle_deg == v.fov().degrees()
                    && raw_resolution_cdeg == v.resolution().centidegrees();
                if accepted && echo_ok {
                    self.configure_or_stream(now);
                } else {
                    self.fail(Fault::VariantRefused {
                        angle_deg: v.fov().degrees(),
                        resolution_cdeg: v.resolution().centidegrees(),
                    });
                }
            }
            (Phase::EnterInstall, ReplyBody::ModeChanged(ModeResult::Ok)) => {
                match self.wanted_config.clone() {
                    Some(w) => self.send(
                        Phase::WriteConfig,
                        Request::WriteConfig(w),
                        self.cfg.config_write_timeout,
                        now,
                    ),
                    None => self.fail(Fault::ConfigRejected),
                }
            }
            (Phase::WriteConfig, ReplyBody::ConfigWritten { accepted, config }) => {
                if accepted && Some(&config) == self.wanted_config.as_ref() {
                    self.send(
                        Phase::LeaveInstall,
                        Request::SetMode(OperatingMode::MonitorOnRequest),
                        cfg_mode,
                        now,
                    );
                } else {
                    self.fail(Fault::ConfigRejected);
                }
            }
            (Phase::LeaveInstall, ReplyBody::ModeChanged(ModeResult::Ok)) => {
                self.send(Phase::VerifyConfig, Request::RequestConfig, cfg_reply, now)
            }
            (Phase::VerifyConfig, ReplyBody::Config(c)) => {
                if Some(&c) == self.wanted_config.as_ref() {
                    self.config = Some(c);
                    self.start_stream(now);
                } else {
                    self.fail(Fault::ConfigRejected);
                }
            }
            (Phase::StartStream, ReplyBody::ModeChanged(ModeResult::Ok)) => {
                let mode = self
                    .config
                    .as_ref()
                    .map(LmsConfig::measuring_mode)
                    .unwrap_or(self.cfg.measuring_mode);
                self.context = Some(ScanContext {
                    variant: self.cfg.variant,
                    measuring_mode: mode,
                    mount: self.cfg.mount,
                });
                self.phase = Phase::Streaming;
                self.last_scan = now;
                let (baud, variant, stream) = (self.baud, self.cfg.variant, self.cfg.stream);
                self.out.up(|| match stream {
                    StreamMode::All => format!("{baud}, {variant}"),
                    _ => format!("{baud}, {variant}, {stream}"),
                });
            }
            (Phase::StopStream, ReplyBody::ModeChanged(_)) => self.next_stop_step(now),
            (Phase::RestoreBaud, ReplyBody::ModeChanged(result)) => {
                if result == ModeResult::Ok {
                    self.set_baud(BaudRate::B9600);
                }
                self.phase = Phase::Stopped;
            }
            (phase, ReplyBody::ModeChanged(result)) => {
                let raw_mode = match phase {
                    Phase::SwitchCommand => self.cfg.baud.mode_code(),
                    Phase::EnterInstall => 0x00,
                    _ => self.cfg.stream.operating_mode().raw_mode(),
                };
                let fault = Fault::ModeRefused { raw_mode, result };
                if phase == Phase::EnterInstall {
                    // A wrong password will not fix itself.
                    self.fail(fault);
                } else {
                    self.out.down(fault);
                    self.probe_from(self.baud, now);
                }
            }
            (_, _) => {
                // The expected code with a body we cannot use (cannot happen
                // with the pairs above); start over rather than hang.
                self.stats.stray_replies += 1;
                self.probe_from(self.baud, now);
            }
        }
    }

    /// A `92` to the pending request. Optional reads are skipped (the type
    /// is only logged; without the configuration nothing is written and the
    /// configured measuring mode is assumed); anything else fails.
    fn on_refused(&mut self, command: u8, now: Stamp) {
        let refused = Fault::Refused { command };
        match self.phase {
            // Player accepts a 92 as proof of life while probing.
            Phase::ProbeStop => self.send(
                Phase::ProbeStatus,
                Request::RequestStatus,
                self.cfg.reply_timeout,
                now,
            ),
            Phase::ReadType => {
                self.out.warn(refused);
                self.send(
                    Phase::ReadConfig,
                    Request::RequestConfig,
                    self.cfg.reply_timeout,
                    now,
                );
            }
            Phase::ReadConfig => {
                self.out.warn(refused);
                self.config = None;
                self.wanted_config = None;
                self.set_variant_or_go_on(now);
            }
            Phase::VerifyConfig => {
                // The `F7` echoed the block, so it was written.
                self.out.warn(refused);
                self.config = self.wanted_config.clone();
                self.start_stream(now);
            }
            Phase::StopStream | Phase::RestoreBaud => {
                self.out.warn(refused);
                self.next_stop_step(now);
            }
            _ => self.fail(refused),
        }
    }

    /// The stop sequence after `20 25` (answered or not): `20 42` if the
    /// unit is to go back to 9600 and is not there, else done.
    fn next_stop_step(&mut self, now: Stamp) {
        if self.phase == Phase::StopStream
            && self.cfg.restore_9600_on_shutdown
            && self.baud != BaudRate::B9600
        {
            self.send(
                Phase::RestoreBaud,
                Request::SetMode(OperatingMode::SetBaud(BaudRate::B9600)),
                self.cfg.mode_timeout,
                now,
            );
        } else {
            self.pending = None;
            self.phase = Phase::Stopped;
        }
    }

    /// After the configuration: `3B` if the variant differs, then on.
    fn set_variant_or_go_on(&mut self, now: Stamp) {
        let current = self.status.as_ref().and_then(StatusSummary::variant);
        if current == Some(self.cfg.variant) {
            self.configure_or_stream(now);
        } else {
            self.send(
                Phase::SetVariant,
                Request::set_variant(self.cfg.variant),
                self.cfg.reply_timeout,
                now,
            );
        }
    }

    fn configure_or_stream(&mut self, now: Stamp) {
        if self.wanted_config.is_some() && self.wanted_config != self.config {
            self.send(
                Phase::EnterInstall,
                Request::SetMode(OperatingMode::Installation {
                    password: self.cfg.password,
                }),
                self.cfg.mode_timeout,
                now,
            );
        } else {
            self.start_stream(now);
        }
    }

    fn start_stream(&mut self, now: Stamp) {
        self.send(
            Phase::StartStream,
            Request::SetMode(self.cfg.stream.operating_mode()),
            self.cfg.mode_timeout,
            now,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::{Action, Session as _};
    use crate::lms2xx::frame::{decode_telegram, Direction, Telegram, HOST_ADDRESS};
    use crate::lms2xx::message::{MeasuredValues, StatusBlock};

    /// A minimal scripted LMS: answers host telegrams only when the host is
    /// at its rate, and keeps baud, mode, variant and configuration.
    struct FakeLms {
        baud: BaudRate,
        streaming: bool,
        installation: bool,
        variant: ScanVariant,
        config: LmsConfig,
        refuse_variant: bool,
        silent: bool,
        nak_next: u32,
        /// Command codes answered with `92`.
        refuse: Vec<u8>,
        sent_codes: Vec<u8>,
    }

    impl FakeLms {
        fn new(baud: BaudRate) -> FakeLms {
            FakeLms {
                baud,
                streaming: false,
                installation: false,
                variant: ScanVariant::POWER_ON,
                config: LmsConfig::mock_default(),
                refuse_variant: false,
                silent: false,
                nak_next: 0,
                refuse: Vec::new(),
                sent_codes: Vec::new(),
            }
        }

        fn status(&self) -> StatusBlock {
            StatusBlock::from_summary(&StatusSummary {
                software_version: *b"X01.27 ",
                raw_operating_mode: if self.streaming { 0x24 } else { 0x25 },
                raw_device_status: 0,
                raw_measuring_mode: self.config.measuring_mode().raw(),
                raw_angle_deg: self.variant.fov().degrees(),
                raw_resolution_cdeg: self.variant.resolution().centidegrees(),
                raw_baud_code: self.baud.raw_status_code(),
                permanent_baud: false,
                address: 0,
                raw_unit: self.config.unit().map(Unit::raw).unwrap_or(0),
            })
        }

        fn scan(&self) -> Frame {
            let m = MeasuredValues {
                partial: false,
                partial_index: 0,
                raw_unit_bits: 1,
                raw_values: vec![1234; self.variant.beam_count()],
                indices: None,
            };
            reply_event(ReplyBody::MeasuredValues(m))
        }

        /// Events the host sees after sending `bytes` at `host_baud`, and
        /// whether the fake switches rate afterwards.
        fn receive(&mut self, bytes: &[u8], host_baud: u32) -> Vec<Frame> {
            if host_baud != self.baud.bps() || self.silent {
                return Vec::new();
            }
            let t = decode_telegram(bytes, Direction::ToDevice, HOST_ADDRESS).expect("host frame");
            let req = Request::decode(&t).expect("host request");
            self.sent_codes.push(req.code());
            if self.nak_next > 0 {
                self.nak_next -= 1;
                return vec![Frame::Nak];
            }
            let mut ev = vec![Frame::Ack];
            if self.refuse.contains(&req.code()) {
                ev.push(reply_event(ReplyBody::IncorrectCommand {
                    raw_data: vec![],
                }));
                return ev;
            }
            let body = match req {
                Request::SetMode(OperatingMode::MonitorOnRequest) => {
                    self.streaming = false;
                    self.installation = false;
                    ReplyBody::ModeChanged(ModeResult::Ok)
                }
                Request::SetMode(OperatingMode::ContinuousAll) => {
                    self.streaming = true;
                    ReplyBody::ModeChanged(ModeResult::Ok)
                }
                Request::SetMode(OperatingMode::SetBaud(b)) => {
                    ev.push(reply_event(ReplyBody::ModeChanged(ModeResult::Ok)));
                    self.baud = b;
                    return ev;
                }
                Request::SetMode(OperatingMode::Installation { password }) => {
                    let ok = password == DEFAULT_PASSWORD;
                    self.installation = ok;
                    ReplyBody::ModeChanged(if ok {
                        ModeResult::Ok
                    } else {
                        ModeResult::BadPassword
                    })
                }
                Request::RequestStatus => ReplyBody::Status(self.status()),
                Request::RequestType => ReplyBody::DeviceType {
                    raw_text: b"LMS291;S05".to_vec(),
                },
                Request::RequestConfig => ReplyBody::Config(self.config.clone()),
                Request::WriteConfig(c) if self.installation => {
                    self.config = c.clone();
                    ReplyBody::ConfigWritten {
                        accepted: true,
                        config: c,
                    }
                }
                Request::SetVariant {
                    raw_angle_deg,
                    raw_resolution_cdeg,
                } => {
                    let v = ScanVariant::from_raw(raw_angle_deg, raw_resolution_cdeg);
                    let accepted = v.is_some() && !self.refuse_variant && !self.streaming;
                    if let (true, Some(v)) = (accepted, v) {
                        self.variant = v;
                    }
                    ReplyBody::Variant {
                        accepted,
                        raw_angle_deg,
                        raw_resolution_cdeg,
                    }
                }
                _ => ReplyBody::IncorrectCommand { raw_data: vec![] },
            };
            ev.push(reply_event(body));
            ev
        }
    }

    fn reply_event(body: ReplyBody) -> Frame {
        let t: Telegram = Reply::ok(body).to_telegram(0).expect("fits");
        Frame::Telegram(t)
    }

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    fn secs(s: i64) -> Stamp {
        Stamp(s * 1_000_000_000)
    }

    /// Wires a session to a fake: replies arrive 5 ms after each send; when
    /// nothing is in flight, time jumps to the session's next deadline.
    struct Rig {
        session: Session,
        lms: FakeLms,
        now: Stamp,
        host_baud: u32,
        inbox: Vec<Frame>,
        actions: Vec<Action>,
        events: Vec<Event>,
    }

    impl Rig {
        fn new(cfg: SessionConfig, lms: FakeLms) -> Rig {
            Rig {
                session: Session::new(cfg),
                lms,
                now: Stamp::ZERO,
                host_baud: 0,
                inbox: Vec::new(),
                actions: Vec::new(),
                events: Vec::new(),
            }
        }

        /// What the session queued, taken out.
        fn take(&mut self) -> (Vec<Action>, Vec<Event>) {
            let a = std::iter::from_fn(|| self.session.next_action()).collect();
            let e = std::iter::from_fn(|| self.session.next_event()).collect();
            (a, e)
        }

        fn apply(&mut self, actions: Vec<Action>, events: Vec<Event>) {
            for a in actions {
                match &a {
                    Action::Send(bytes) => {
                        let ev = self.lms.receive(bytes, self.host_baud);
                        self.inbox.extend(ev);
                    }
                    Action::SetBaud(b) => {
                        self.host_baud = *b;
                        // The driver discards input on a rate change.
                        self.inbox.clear();
                    }
                }
                self.actions.push(a);
            }
            self.events.extend(events);
        }

        fn pump(&mut self) {
            let (a, e) = self.take();
            self.apply(a, e);
        }

        /// Runs until `done` holds or `limit` of simulated time passes.
        fn run_until(&mut self, limit: Stamp, done: impl Fn(&Rig) -> bool) {
            while !done(self) && self.now < limit {
                if !self.inbox.is_empty() {
                    self.now = self.now.plus(ms(5));
                    let ev = self.inbox.remove(0);
                    self.session.on_frame(&ev, self.now);
                } else {
                    let next = self.session.next_deadline().unwrap_or(limit).max(self.now);
                    self.now = next;
                    self.session.poll(self.now);
                }
                self.pump();
            }
        }

        fn start(&mut self) {
            self.session.start(self.now);
            self.pump();
        }

        /// A rig whose session has failed at the unit's refusal of the
        /// variant it needs.
        fn failed(lms: FakeLms, variant: ScanVariant) -> Rig {
            let cfg = SessionConfig {
                variant,
                ..SessionConfig::default()
            };
            let mut rig = Rig::new(cfg, lms);
            rig.start();
            rig.run_until(secs(30), |r| r.session.is_failed());
            assert!(rig.session.is_failed(), "{:?}", rig.events);
            rig
        }

        /// Runs the shutdown sequence to its end; the requests it sent.
        fn shut_down(&mut self) -> Vec<Request> {
            let before = self.actions.len();
            self.session.begin_shutdown(self.now);
            self.pump();
            self.run_until(secs(60), |r| r.session.is_done());
            assert!(self.session.is_done());
            requests(&self.actions[before..])
        }

        fn faults(&self) -> Vec<&Fault> {
            self.events
                .iter()
                .filter_map(|e| match e {
                    Event::Down(f) | Event::Warning(f) => Some(f),
                    _ => None,
                })
                .collect()
        }
    }

    #[test]
    fn session_finds_unit_at_9600_and_switches_to_38400() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B9600));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming(), "actions: {:?}", rig.actions);
        assert_eq!(rig.lms.baud, BaudRate::B38400);
        assert_eq!(rig.session.baud(), BaudRate::B38400);
        assert_eq!(rig.host_baud, 38400);
        assert!(rig.lms.streaming);
        assert_eq!(rig.session.device_type(), Some(&b"LMS291;S05"[..]));
        assert!(rig.faults().is_empty(), "{:?}", rig.faults());
        assert_eq!(
            rig.events,
            vec![Event::Up("38400 baud, 180°/0.5°".into())],
            "the session itself says it is up, and how"
        );
    }

    #[test]
    fn session_finds_a_unit_left_streaming_at_500k() {
        let mut lms = FakeLms::new(BaudRate::B500000);
        lms.streaming = true;
        let cfg = SessionConfig {
            baud: BaudRate::B500000,
            probe_500k: true,
            ..SessionConfig::default()
        };
        let mut rig = Rig::new(cfg, lms);
        // Scans from the previous run arrive before anything else.
        let stale = rig.lms.scan();
        rig.start();
        rig.inbox.insert(0, stale);
        rig.run_until(secs(30), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming());
        assert_eq!(rig.session.baud(), BaudRate::B500000);
        assert_eq!(rig.session.stats().scans_ignored, 1);
    }

    #[test]
    fn session_probes_every_rate_from_19200() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B19200));
        rig.start();
        rig.run_until(secs(60), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming());
        // 38400 (configured) and 9600 timed out, each after the mode timeout.
        let rates: Vec<u32> = rig
            .actions
            .iter()
            .filter_map(|a| match a {
                Action::SetBaud(b) => Some(*b),
                _ => None,
            })
            .collect();
        assert_eq!(rates[..4], [38400, 9600, 19200, 38400]);
        assert!(rig.now >= secs(6));
    }

    #[test]
    fn session_publishes_scans_stamped_before_arrival() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let scan = rig.lms.scan();
        let at = rig.now.plus(ms(200));
        rig.session.on_frame(&scan, at);
        let (_, events) = rig.take();
        let Some(Event::Data(s)) = events.first() else {
            panic!("no scan: {events:?}");
        };
        assert_eq!(s.len(), 361);
        // 732 bytes at 38400 baud take 190.6 ms.
        assert_eq!(s.stamp, Stamp(at.0 - 190_625_000));
        assert!((s.ranges_m[0] - 1.234).abs() < 1e-6);
    }

    #[test]
    fn two_scans_in_one_read_are_stamped_a_transmission_apart() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let Frame::Telegram(t) = rig.lms.scan() else {
            panic!("a telegram");
        };
        let mut bytes = t.to_bytes();
        bytes.extend(t.to_bytes());
        // Both 732-byte telegrams arrive in one read (a process that was
        // not scheduled for 0.4 s): the second began 190.6 ms before the
        // read, the first 190.6 ms before that.
        let at = rig.now.plus(ms(400));
        device::Session::receive(&mut rig.session, &bytes, at);
        let (_, events) = rig.take();
        let stamps: Vec<Stamp> = events
            .iter()
            .filter_map(|e| match e {
                Event::Data(s) => Some(s.stamp),
                _ => None,
            })
            .collect();
        assert_eq!(
            stamps,
            [Stamp(at.0 - 2 * 190_625_000), Stamp(at.0 - 190_625_000)]
        );
        // The same scan again, stamped (by a clock that stepped back)
        // before the last: after it all the same.
        rig.session.on_frame(&rig.lms.scan(), at.minus(ms(100)));
        let (_, events) = rig.take();
        let Some(Event::Data(s)) = events.first() else {
            panic!("no scan: {events:?}");
        };
        assert!(s.stamp > stamps[1], "{:?} after {:?}", s.stamp, stamps[1]);
    }

    #[test]
    fn session_reports_a_stall_and_reprobes() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let t0 = rig.now;
        let deadline = rig.session.next_deadline().expect("stall deadline");
        // Five periods of 190.6 ms, plus the 1 ms margin.
        assert!(deadline.since(t0) > ms(950));
        assert!(deadline.since(t0) < ms(960));
        rig.session.poll(deadline);
        let (actions, events) = rig.take();
        assert!(
            matches!(events.first(), Some(Event::Down(Fault::Stalled { .. }))),
            "{events:?}"
        );
        assert!(actions.contains(&Action::SetBaud(38400)));
        assert!(!rig.session.is_streaming());
        rig.now = deadline;
        rig.apply(actions, events);
        rig.run_until(secs(60), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming());
        assert_eq!(rig.session.stats().stalls, 1);
        assert!(
            matches!(rig.events.last(), Some(Event::Up(_))),
            "up again after the stall: {:?}",
            rig.events
        );
    }

    #[test]
    fn session_sets_variant_and_writes_config_only_when_different() {
        let cfg = SessionConfig {
            variant: ScanVariant::from_raw(180, 100).expect("variant"),
            unit: Unit::Cm,
            ..SessionConfig::default()
        };
        let mut rig = Rig::new(cfg, FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(60), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming(), "{:?}", rig.faults());
        assert_eq!(rig.lms.variant.beam_count(), 181);
        assert_eq!(rig.lms.config.unit(), Some(Unit::Cm));
        let codes = &rig.lms.sent_codes;
        assert!(codes.contains(&0x3B) && codes.contains(&0x77));

        // Second start against the now-matching unit: no 3B, no 77.
        let lms = FakeLms {
            sent_codes: Vec::new(),
            streaming: false,
            ..rig.lms
        };
        let mut again = Rig::new(rig.session.cfg.clone(), lms);
        again.start();
        again.run_until(secs(60), |r| r.session.is_streaming());
        assert!(again.session.is_streaming());
        assert!(!again.lms.sent_codes.contains(&0x3B));
        assert!(!again.lms.sent_codes.contains(&0x77));
    }

    #[test]
    fn session_fails_when_the_variant_is_refused() {
        let mut lms = FakeLms::new(BaudRate::B38400);
        lms.refuse_variant = true;
        let rig = Rig::failed(lms, ScanVariant::from_raw(100, 25).expect("variant"));
        assert!(matches!(rig.faults()[..], [Fault::VariantRefused { .. }]));
        assert!(matches!(
            rig.events[..],
            [Event::Down(Fault::VariantRefused { .. })]
        ));
    }

    #[test]
    fn refused_type_and_configuration_requests_are_not_fatal() {
        // A unit that answers `3A` and `74` with `92` still streams: the type
        // is only logged, and without the configuration nothing is written.
        let mut lms = FakeLms::new(BaudRate::B38400);
        lms.refuse = vec![0x3A, 0x74];
        let cfg = SessionConfig {
            unit: Unit::Cm,
            ..SessionConfig::default()
        };
        let mut rig = Rig::new(cfg, lms);
        rig.start();
        rig.run_until(secs(30), |r| {
            r.session.is_streaming() || r.session.is_failed()
        });
        assert!(rig.session.is_streaming(), "{:?}", rig.events);
        assert_eq!(rig.session.device_type(), None);
        assert!(!rig.lms.sent_codes.contains(&0x77), "no blind write");
        assert!(matches!(
            rig.events[..],
            [
                Event::Warning(Fault::Refused { command: 0x3A }),
                Event::Warning(Fault::Refused { command: 0x74 }),
                Event::Up(_)
            ]
        ));
    }

    #[test]
    fn a_refused_variant_fails_and_a_new_start_tries_again() {
        let mut lms = FakeLms::new(BaudRate::B38400);
        lms.refuse = vec![0x3B];
        let mut rig = Rig::failed(lms, ScanVariant::from_raw(180, 100).expect("variant"));
        assert!(matches!(
            rig.events[..],
            [Event::Down(Fault::Refused { command: 0x3B })]
        ));
        // Nothing is timed while failed: the driver decides when to retry.
        assert_eq!(rig.session.next_deadline(), None);
        rig.lms.refuse.clear();
        rig.start();
        rig.run_until(secs(60), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming());
    }

    #[test]
    fn session_resends_after_a_nak() {
        let mut lms = FakeLms::new(BaudRate::B38400);
        lms.nak_next = 1;
        let mut rig = Rig::new(SessionConfig::default(), lms);
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming());
        assert_eq!(rig.session.stats().naks, 1);
        // The first 20 25 was sent twice.
        assert_eq!(rig.lms.sent_codes[..2], [0x20, 0x20]);
    }

    #[test]
    fn session_reports_no_device_after_a_full_cycle() {
        let mut lms = FakeLms::new(BaudRate::B9600);
        lms.silent = true;
        let mut rig = Rig::new(SessionConfig::default(), lms);
        rig.start();
        rig.run_until(secs(10), |r| !r.faults().is_empty());
        assert!(matches!(
            rig.faults()[..],
            [Fault::NoDevice { rates_tried: 3 }]
        ));
        assert_eq!(rig.session.stats().probe_cycles, 2);
    }

    #[test]
    fn shutdown_stops_the_stream_and_returns_to_9600() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B9600));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        rig.shut_down();
        assert!(!rig.lms.streaming);
        assert_eq!(rig.lms.baud, BaudRate::B9600);
        assert_eq!(rig.host_baud, 9600);
        assert_eq!(rig.actions.last(), Some(&Action::SetBaud(9600)));
    }

    /// The host requests among `actions`, decoded.
    fn requests(actions: &[Action]) -> Vec<Request> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Send(b) => decode_telegram(b, Direction::ToDevice, HOST_ADDRESS)
                    .ok()
                    .and_then(|t| Request::decode(&t).ok()),
                Action::SetBaud(_) => None,
            })
            .collect()
    }

    #[test]
    fn shutdown_from_the_failed_state_stops_the_stream_and_returns_to_9600() {
        // Failed at 38400 (the variant is refused), then told to stop.
        let mut lms = FakeLms::new(BaudRate::B9600);
        lms.refuse = vec![0x3B];
        let mut rig = Rig::failed(lms, ScanVariant::from_raw(180, 100).expect("variant"));
        assert_eq!(rig.lms.baud, BaudRate::B38400);
        assert_eq!(
            rig.shut_down(),
            vec![
                Request::SetMode(OperatingMode::MonitorOnRequest),
                Request::SetMode(OperatingMode::SetBaud(BaudRate::B9600)),
            ]
        );
        assert_eq!(rig.lms.baud, BaudRate::B9600);
        assert_eq!(rig.host_baud, 9600);
    }

    #[test]
    fn shutdown_tries_the_rate_restore_even_when_the_stop_is_not_answered() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        rig.lms.silent = true;
        let stop = Request::SetMode(OperatingMode::MonitorOnRequest);
        let restore = Request::SetMode(OperatingMode::SetBaud(BaudRate::B9600));
        assert_eq!(
            rig.shut_down(),
            vec![stop.clone(), stop.clone(), stop, restore],
            "three tries of 20 25, then 20 42 all the same"
        );
    }

    #[test]
    fn power_on_telegram_while_streaming_restarts_initialisation() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let ev = reply_event(ReplyBody::PowerOn {
            raw_text: b"LMS291".to_vec(),
        });
        rig.session.on_frame(&ev, rig.now);
        let (_, events) = rig.take();
        assert!(matches!(
            events.first(),
            Some(Event::Down(Fault::DeviceRestarted))
        ));
        assert!(!rig.session.is_streaming());
    }

    #[test]
    fn unhealthy_status_is_reported_once() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let Frame::Telegram(t) = rig.lms.scan() else {
            panic!("scan is a telegram");
        };
        let mut r = Reply::decode(&t).expect("reply");
        r.status = DeviceStatus(0x92);
        let ev = Frame::Telegram(r.to_telegram(0).expect("fits"));
        let count = |v: &[Event]| {
            v.iter()
                .filter(|a| matches!(a, Event::Warning(Fault::Status(_))))
                .count()
        };
        rig.session.on_frame(&ev, rig.now);
        let (_, first) = rig.take();
        rig.session.on_frame(&ev, rig.now);
        let (_, second) = rig.take();
        assert_eq!((count(&first), count(&second)), (1, 0));
    }

    #[test]
    fn bytes_split_anywhere_and_an_idle_line_give_the_same_session() {
        // The session's own decoder: a reply cut in two reads, then a false
        // start that only the idle line resolves, then the real reply.
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let Frame::Telegram(t) = rig.lms.scan() else {
            panic!("scan is a telegram");
        };
        let wire = t.to_bytes();
        let t0 = rig.now;
        rig.session.receive(&wire[..100], t0);
        rig.session.receive(&wire[100..], t0.plus(ms(5)));
        rig.session
            .receive(&[0x02, 0x80, 0x2C, 0x01], t0.plus(ms(6)));
        assert_eq!(rig.session.stats().scans_published, 1);
        let idle = rig.session.next_deadline().expect("idle deadline");
        assert_eq!(idle, t0.plus(ms(6)).plus(ms(15)));
        rig.session.poll(idle);
        rig.session.receive(&wire, idle.plus(ms(1)));
        assert_eq!(rig.session.stats().scans_published, 2);
        assert_eq!(rig.session.decoder_stats().truncated, 1);
    }
}
