//! Sans-IO LMS 2xx session: start-up, streaming supervision and shutdown as
//! a state machine.
//!
//! Owns the procedure of `firmware-notes/lms291.md` §7: probing the four
//! line rates (a unit may be at any of them, possibly still streaming),
//! switching to the configured rate with `20 4x` and its `A0`, settling,
//! then type, configuration, variant and continuous output, stall detection
//! while streaming, and the stop sequence. Input is decoded frame events and
//! `now` (time since the driver started, on the daemon clock); output is a
//! list of [`Action`]s for the driver to carry out. It must never do I/O,
//! read a clock, sleep, or touch bytes below the telegram level.
//!
//! Policy on retries (notes §4.2, §7): reads and the idempotent mode changes
//! (`20 24`, `20 25`) are retried on timeout; commands that change state
//! (baud, variant, installation, `77`) are not, because a lost answer leaves
//! the device state unknown: the session reprobes instead. A NAK means the
//! device did not act on the telegram, so any request is resent after it.

use std::time::Duration;

use thiserror::Error;

use super::frame::Event;
use super::message::{
    code, transmission_time, BaudRate, DeviceStatus, LmsConfig, MeasuringMode, ModeResult,
    OperatingMode, Reply, ReplyBody, Request, ScanContext, ScanVariant, StatusSummary, Unit,
    DEFAULT_PASSWORD,
};
use crate::sample::{LaserScan, Pose2, Stamp};

/// What the session wants from the LMS and how patient it is.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionConfig {
    /// Line rate to run at.
    pub baud: BaudRate,
    /// Try 500 kbaud while probing (only works over RS-422).
    pub probe_500k: bool,
    pub variant: ScanVariant,
    pub unit: Unit,
    pub measuring_mode: MeasuringMode,
    /// Ask for the two real-time index bytes in every scan.
    pub real_time_indices: bool,
    /// Installation-mode password.
    pub password: [u8; 8],
    /// The scanner's pose in the robot frame, copied into every scan.
    pub mount: Pose2,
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
            password: DEFAULT_PASSWORD,
            mount: Pose2::IDENTITY,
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

/// Something the driver must do, in order.
#[derive(Clone, Debug, PartialEq)]
pub enum Action {
    /// Write these bytes.
    Send(Vec<u8>),
    /// Set the host line rate, discard pending input, and reset the
    /// `FrameDecoder` (bytes at the old rate are garbage now).
    SetBaud(u32),
    /// A complete scan, stamped at the moment its telegram started to arrive.
    Publish(LaserScan),
    /// Report this; the session has already decided how to recover.
    Fault(Fault),
    /// Call [`Session::tick`] at this time (since driver start) unless an
    /// event comes first.
    Wait(Duration),
    /// The stop sequence is over; the port can be closed.
    Stopped,
}

/// What went wrong, for logs and health.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum Fault {
    #[error("no LMS answered at any of {rates_tried} line rates; probing again")]
    NoDevice { rates_tried: usize },
    #[error("no reply {expected_reply:#04x} within {timeout_ms} ms after {tries} tries")]
    Timeout {
        expected_reply: u8,
        timeout_ms: u64,
        tries: u32,
    },
    #[error("LMS sent NAK for command {command:#04x} {naks} times")]
    Nak { command: u8, naks: u32 },
    #[error("LMS refused command {command:#04x} with an incorrect-command telegram (0x92)")]
    Refused { command: u8 },
    #[error("operating mode {raw_mode:#04x}: {}", .result.meaning())]
    ModeRefused { raw_mode: u8, result: ModeResult },
    #[error("variant {angle_deg} deg / {resolution_cdeg}/100 deg refused or not echoed")]
    VariantRefused {
        angle_deg: u16,
        resolution_cdeg: u16,
    },
    #[error("configuration write refused or read back different")]
    ConfigRejected,
    #[error("LMS does not confirm {bps} baud after the switch")]
    BaudSwitchFailed { bps: u32 },
    #[error("no scan for {silent_ms} ms (one expected every {period_ms} ms); re-initialising")]
    Stalled { silent_ms: u64, period_ms: u64 },
    #[error("LMS status: {0}")]
    Status(DeviceStatus),
    #[error("LMS sent a power-on telegram (it reset); re-initialising")]
    DeviceRestarted,
}

/// Counters for health reporting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SessionStats {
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
    pub acks: u64,
    pub naks: u64,
    /// Complete probe cycles started.
    pub probe_cycles: u64,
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
    deadline: Duration,
    tries: u32,
    naks: u32,
    resend_at: Option<Duration>,
}

/// The LMS start-up / streaming / shutdown state machine.
#[derive(Clone, Debug)]
pub struct Session {
    cfg: SessionConfig,
    phase: Phase,
    pending: Option<Pending>,
    settle_until: Option<Duration>,
    rates: Vec<BaudRate>,
    rate_index: usize,
    baud: BaudRate,
    status: Option<StatusSummary>,
    device_type: Option<Vec<u8>>,
    config: Option<LmsConfig>,
    wanted_config: Option<LmsConfig>,
    context: Option<ScanContext>,
    last_scan: Duration,
    last_status: DeviceStatus,
    stats: SessionStats,
}

impl Session {
    pub fn new(cfg: SessionConfig) -> Session {
        Session {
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
            last_scan: Duration::ZERO,
            last_status: DeviceStatus::OK,
            stats: SessionStats::default(),
        }
    }

    /// Begins (or restarts) initialisation from probing.
    pub fn start(&mut self, now: Duration) -> Vec<Action> {
        let mut out = Vec::new();
        self.probe_from(self.cfg.baud, now, &mut out);
        self.finish(&mut out);
        out
    }

    /// Begins the stop sequence from whatever state the session is in.
    pub fn shutdown(&mut self, now: Duration) -> Vec<Action> {
        let mut out = Vec::new();
        match self.phase {
            Phase::Idle | Phase::Stopped | Phase::Failed => {
                self.phase = Phase::Stopped;
                self.pending = None;
                out.push(Action::Stopped);
            }
            _ => {
                self.settle_until = None;
                self.send(
                    Phase::StopStream,
                    Request::SetMode(OperatingMode::MonitorOnRequest),
                    self.cfg.mode_timeout,
                    now,
                    &mut out,
                );
            }
        }
        self.finish(&mut out);
        out
    }

    /// Feeds one decoded frame event that arrived at `now`.
    pub fn handle(&mut self, event: &Event, now: Duration) -> Vec<Action> {
        let mut out = Vec::new();
        match event {
            Event::Ack => self.stats.acks += 1,
            Event::Nak => self.on_nak(now, &mut out),
            Event::Telegram(t) => match Reply::decode(t) {
                Ok(r) => self.on_reply(r, t.wire_len(), now, &mut out),
                Err(_) => self.stats.undecodable += 1,
            },
        }
        self.finish(&mut out);
        out
    }

    /// Advances timers: retries, timeouts, settling, stall detection.
    pub fn tick(&mut self, now: Duration) -> Vec<Action> {
        let mut out = Vec::new();
        if let Some(until) = self.settle_until {
            if now >= until {
                self.settle_until = None;
                self.send(
                    Phase::SwitchVerify,
                    Request::RequestStatus,
                    self.cfg.reply_timeout,
                    now,
                    &mut out,
                );
            }
        }
        let mut resend = None;
        let mut timed_out = false;
        if let Some(p) = &mut self.pending {
            match p.resend_at {
                Some(at) if now >= at => {
                    p.resend_at = None;
                    p.deadline = now + p.timeout;
                    resend = p.request.to_bytes().ok();
                }
                Some(_) => {}
                None => timed_out = now >= p.deadline,
            }
        }
        if let Some(bytes) = resend {
            out.push(Action::Send(bytes));
        }
        if timed_out {
            self.on_timeout(now, &mut out);
        }
        if self.phase == Phase::Streaming {
            let period = self.expected_period();
            let limit = period * self.cfg.stall_periods.max(1);
            let silent = now.saturating_sub(self.last_scan);
            if silent > limit {
                self.stats.stalls += 1;
                out.push(Action::Fault(Fault::Stalled {
                    silent_ms: silent.as_millis() as u64,
                    period_ms: period.as_millis() as u64,
                }));
                self.probe_from(self.baud, now, &mut out);
            }
        }
        self.finish(&mut out);
        out
    }

    /// When the driver should call `tick` next, if anything is timed.
    pub fn deadline(&self) -> Option<Duration> {
        let pending = self
            .pending
            .as_ref()
            .map(|p| p.resend_at.unwrap_or(p.deadline));
        let stall = (self.phase == Phase::Streaming).then(|| {
            self.last_scan
                + self.expected_period() * self.cfg.stall_periods.max(1)
                + Duration::from_millis(1)
        });
        [pending, self.settle_until, stall]
            .into_iter()
            .flatten()
            .min()
    }

    /// True while scans are being published.
    pub fn is_streaming(&self) -> bool {
        self.phase == Phase::Streaming
    }

    /// True once the stop sequence has finished.
    pub fn is_stopped(&self) -> bool {
        self.phase == Phase::Stopped
    }

    /// True after a fault that retrying cannot fix (refused variant or
    /// configuration, wrong password); `start` again to retry anyway.
    pub fn is_failed(&self) -> bool {
        self.phase == Phase::Failed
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

    pub fn stats(&self) -> &SessionStats {
        &self.stats
    }

    /// Time between `B0`s the stream should deliver.
    pub fn expected_period(&self) -> Duration {
        self.cfg
            .variant
            .telegram_period(self.baud, self.cfg.real_time_indices)
    }

    // -- internals ---------------------------------------------------------

    fn finish(&self, out: &mut Vec<Action>) {
        if let Some(d) = self.deadline() {
            out.push(Action::Wait(d));
        }
    }

    fn send(
        &mut self,
        phase: Phase,
        request: Request,
        timeout: Duration,
        now: Duration,
        out: &mut Vec<Action>,
    ) {
        self.phase = phase;
        match request.to_bytes() {
            Ok(bytes) => out.push(Action::Send(bytes)),
            // Cannot happen for the requests the session builds (at most 35
            // bytes); fail loudly rather than wait forever.
            Err(_) => {
                self.fail(Fault::ConfigRejected, out);
                return;
            }
        }
        self.pending = Some(Pending {
            expect: request.reply_code(),
            request,
            timeout,
            deadline: now + timeout,
            tries: 1,
            naks: 0,
            resend_at: None,
        });
    }

    fn fail(&mut self, fault: Fault, out: &mut Vec<Action>) {
        out.push(Action::Fault(fault));
        self.pending = None;
        self.settle_until = None;
        self.phase = Phase::Failed;
    }

    /// Starts a probe cycle with `first`, then the configured rate, then
    /// 9600, 38400, 19200 and (if allowed) 500 k.
    fn probe_from(&mut self, first: BaudRate, now: Duration, out: &mut Vec<Action>) {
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
        self.probe_rate(0, now, out);
    }

    fn probe_rate(&mut self, index: usize, now: Duration, out: &mut Vec<Action>) {
        let Some(&rate) = self.rates.get(index) else {
            out.push(Action::Fault(Fault::NoDevice {
                rates_tried: self.rates.len(),
            }));
            let first = self.rates.first().copied().unwrap_or(self.cfg.baud);
            self.probe_from(first, now, out);
            return;
        };
        self.rate_index = index;
        self.baud = rate;
        out.push(Action::SetBaud(rate.bps()));
        // `20 25` first: it also silences a unit left streaming.
        self.send(
            Phase::ProbeStop,
            Request::SetMode(OperatingMode::MonitorOnRequest),
            self.cfg.mode_timeout,
            now,
            out,
        );
    }

    fn next_rate(&mut self, now: Duration, out: &mut Vec<Action>) {
        self.probe_rate(self.rate_index + 1, now, out);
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
                | Request::SetMode(OperatingMode::ContinuousAll | OperatingMode::MonitorOnRequest)
        )
    }

    fn on_timeout(&mut self, now: Duration, out: &mut Vec<Action>) {
        let Some(p) = self.pending.take() else {
            return;
        };
        if Self::retryable(&p.request)
            && p.tries < self.cfg.max_tries
            && self.phase != Phase::ProbeStop
        {
            if let Ok(bytes) = p.request.to_bytes() {
                out.push(Action::Send(bytes));
            }
            self.pending = Some(Pending {
                tries: p.tries + 1,
                deadline: now + p.timeout,
                ..p
            });
            return;
        }
        match self.phase {
            // Nobody at this rate (or only garbage): try the next one.
            Phase::ProbeStop | Phase::ProbeStatus => self.next_rate(now, out),
            Phase::StopStream | Phase::RestoreBaud => {
                out.push(Action::Fault(self.timeout_fault(&p)));
                self.phase = Phase::Stopped;
                out.push(Action::Stopped);
            }
            _ => {
                out.push(Action::Fault(self.timeout_fault(&p)));
                self.probe_from(self.baud, now, out);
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

    fn on_nak(&mut self, now: Duration, out: &mut Vec<Action>) {
        self.stats.naks += 1;
        let Some(p) = &mut self.pending else {
            return;
        };
        p.naks += 1;
        if p.naks < self.cfg.max_tries {
            // The LMS did not act on the telegram, so resending is safe.
            p.resend_at = Some(now + self.cfg.nak_backoff);
            return;
        }
        let fault = Fault::Nak {
            command: p.request.code(),
            naks: p.naks,
        };
        out.push(Action::Fault(fault));
        self.pending = None;
        if matches!(self.phase, Phase::StopStream | Phase::RestoreBaud) {
            self.phase = Phase::Stopped;
            out.push(Action::Stopped);
        } else {
            self.probe_from(self.baud, now, out);
        }
    }

    fn on_reply(&mut self, r: Reply, wire_len: usize, now: Duration, out: &mut Vec<Action>) {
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
                out.push(Action::Fault(Fault::DeviceRestarted));
                self.probe_from(self.baud, now, out);
            }
            return;
        }
        if let ReplyBody::MeasuredValues(m) = &r.body {
            if self.phase == Phase::Streaming {
                self.on_scan(m, r.status, wire_len, now, out);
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
            if self.phase == Phase::ProbeStop {
                // Player accepts a 92 as proof of life while probing.
                self.pending = None;
                self.send(
                    Phase::ProbeStatus,
                    Request::RequestStatus,
                    self.cfg.reply_timeout,
                    now,
                    out,
                );
            } else {
                self.fail(Fault::Refused { command }, out);
            }
            return;
        }
        if code != p.expect {
            self.stats.stray_replies += 1;
            return;
        }
        self.pending = None;
        self.advance(r, now, out);
    }

    fn on_scan(
        &mut self,
        m: &super::message::MeasuredValues,
        status: DeviceStatus,
        wire_len: usize,
        now: Duration,
        out: &mut Vec<Action>,
    ) {
        self.last_scan = now;
        if status != self.last_status {
            if !status.is_healthy() {
                out.push(Action::Fault(Fault::Status(status)));
            }
            self.last_status = status;
        }
        let Some(ctx) = self.context else {
            self.stats.scans_rejected += 1;
            return;
        };
        // The scan was complete when its telegram started to arrive.
        let started = now.saturating_sub(transmission_time(wire_len, self.baud.bps()));
        let stamp = Stamp(i64::try_from(started.as_nanos()).unwrap_or(i64::MAX));
        match m.to_laser_scan(&ctx, stamp) {
            Ok(scan) => {
                self.stats.scans_published += 1;
                out.push(Action::Publish(scan));
            }
            Err(_) => self.stats.scans_rejected += 1,
        }
    }

    fn advance(&mut self, r: Reply, now: Duration, out: &mut Vec<Action>) {
        let cfg_reply = self.cfg.reply_timeout;
        let cfg_mode = self.cfg.mode_timeout;
        match (self.phase, r.body) {
            (Phase::ProbeStop, _) => self.send(
                Phase::ProbeStatus,
                Request::RequestStatus,
                cfg_reply,
                now,
                out,
            ),
            (Phase::ProbeStatus, ReplyBody::Status(block)) => {
                let s = block.summary();
                // A stale reply to something sent at another rate would
                // name that other rate.
                if s.baud() != Some(self.baud) {
                    self.next_rate(now, out);
                    return;
                }
                self.status = Some(s);
                if self.baud == self.cfg.baud {
                    self.send(Phase::ReadType, Request::RequestType, cfg_reply, now, out);
                } else {
                    self.send(
                        Phase::SwitchCommand,
                        Request::SetMode(OperatingMode::SetBaud(self.cfg.baud)),
                        cfg_mode,
                        now,
                        out,
                    );
                }
            }
            (Phase::SwitchCommand, ReplyBody::ModeChanged(ModeResult::Ok)) => {
                // The LMS answered at the old rate and switches now.
                self.baud = self.cfg.baud;
                out.push(Action::SetBaud(self.baud.bps()));
                self.phase = Phase::SwitchSettle;
                self.settle_until = Some(now + self.cfg.baud_settle);
            }
            (Phase::SwitchVerify, ReplyBody::Status(block)) => {
                let s = block.summary();
                if s.baud() == Some(self.cfg.baud) {
                    self.status = Some(s);
                    self.send(Phase::ReadType, Request::RequestType, cfg_reply, now, out);
                } else {
                    out.push(Action::Fault(Fault::BaudSwitchFailed {
                        bps: self.cfg.baud.bps(),
                    }));
                    self.probe_from(self.baud, now, out);
                }
            }
            (Phase::ReadType, ReplyBody::DeviceType { raw_text }) => {
                self.device_type = Some(raw_text);
                self.send(
                    Phase::ReadConfig,
                    Request::RequestConfig,
                    cfg_reply,
                    now,
                    out,
                );
            }
            (Phase::ReadConfig, ReplyBody::Config(c)) => {
                let mut wanted = c.clone();
                wanted.set_unit(self.cfg.unit);
                wanted.set_measuring_mode(self.cfg.measuring_mode);
                wanted.set_real_time_indices(self.cfg.real_time_indices);
                self.config = Some(c);
                self.wanted_config = Some(wanted);
                let current = self.status.as_ref().and_then(StatusSummary::variant);
                if current == Some(self.cfg.variant) {
                    self.configure_or_stream(now, out);
                } else {
                    self.send(
                        Phase::SetVariant,
                        Request::set_variant(self.cfg.variant),
                        cfg_reply,
                        now,
                        out,
                    );
                }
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
                    self.configure_or_stream(now, out);
                } else {
                    self.fail(
                        Fault::VariantRefused {
                            angle_deg: v.fov().degrees(),
                            resolution_cdeg: v.resolution().centidegrees(),
                        },
                        out,
                    );
                }
            }
            (Phase::EnterInstall, ReplyBody::ModeChanged(ModeResult::Ok)) => {
                match self.wanted_config.clone() {
                    Some(w) => self.send(
                        Phase::WriteConfig,
                        Request::WriteConfig(w),
                        self.cfg.config_write_timeout,
                        now,
                        out,
                    ),
                    None => self.fail(Fault::ConfigRejected, out),
                }
            }
            (Phase::WriteConfig, ReplyBody::ConfigWritten { accepted, config }) => {
                if accepted && Some(&config) == self.wanted_config.as_ref() {
                    self.send(
                        Phase::LeaveInstall,
                        Request::SetMode(OperatingMode::MonitorOnRequest),
                        cfg_mode,
                        now,
                        out,
                    );
                } else {
                    self.fail(Fault::ConfigRejected, out);
                }
            }
            (Phase::LeaveInstall, ReplyBody::ModeChanged(ModeResult::Ok)) => self.send(
                Phase::VerifyConfig,
                Request::RequestConfig,
                cfg_reply,
                now,
                out,
            ),
            (Phase::VerifyConfig, ReplyBody::Config(c)) => {
                if Some(&c) == self.wanted_config.as_ref() {
                    self.config = Some(c);
                    self.start_stream(now, out);
                } else {
                    self.fail(Fault::ConfigRejected, out);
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
            }
            (Phase::StopStream, ReplyBody::ModeChanged(_)) => {
                if self.cfg.restore_9600_on_shutdown && self.baud != BaudRate::B9600 {
                    self.send(
                        Phase::RestoreBaud,
                        Request::SetMode(OperatingMode::SetBaud(BaudRate::B9600)),
                        cfg_mode,
                        now,
                        out,
                    );
                } else {
                    self.phase = Phase::Stopped;
                    out.push(Action::Stopped);
                }
            }
            (Phase::RestoreBaud, ReplyBody::ModeChanged(result)) => {
                if result == ModeResult::Ok {
                    self.baud = BaudRate::B9600;
                    out.push(Action::SetBaud(self.baud.bps()));
                }
                self.phase = Phase::Stopped;
                out.push(Action::Stopped);
            }
            (phase, ReplyBody::ModeChanged(result)) => {
                let raw_mode = match phase {
                    Phase::SwitchCommand => self.cfg.baud.mode_code(),
                    Phase::EnterInstall => 0x00,
                    _ => 0x24,
                };
                let fault = Fault::ModeRefused { raw_mode, result };
                if phase == Phase::EnterInstall {
                    // A wrong password will not fix itself.
                    self.fail(fault, out);
                } else {
                    out.push(Action::Fault(fault));
                    self.probe_from(self.baud, now, out);
                }
            }
            (_, _) => {
                // The expected code with a body we cannot use (cannot happen
                // with the pairs above); start over rather than hang.
                self.stats.stray_replies += 1;
                self.probe_from(self.baud, now, out);
            }
        }
    }

    fn configure_or_stream(&mut self, now: Duration, out: &mut Vec<Action>) {
        if self.wanted_config.is_some() && self.wanted_config != self.config {
            self.send(
                Phase::EnterInstall,
                Request::SetMode(OperatingMode::Installation {
                    password: self.cfg.password,
                }),
                self.cfg.mode_timeout,
                now,
                out,
            );
        } else {
            self.start_stream(now, out);
        }
    }

    fn start_stream(&mut self, now: Duration, out: &mut Vec<Action>) {
        self.send(
            Phase::StartStream,
            Request::SetMode(OperatingMode::ContinuousAll),
            self.cfg.mode_timeout,
            now,
            out,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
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

        fn scan(&self) -> Event {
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
        fn receive(&mut self, bytes: &[u8], host_baud: u32) -> Vec<Event> {
            if host_baud != self.baud.bps() || self.silent {
                return Vec::new();
            }
            let t = decode_telegram(bytes, Direction::ToDevice, HOST_ADDRESS).expect("host frame");
            let req = Request::decode(&t).expect("host request");
            self.sent_codes.push(req.code());
            if self.nak_next > 0 {
                self.nak_next -= 1;
                return vec![Event::Nak];
            }
            let mut ev = vec![Event::Ack];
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

    fn reply_event(body: ReplyBody) -> Event {
        let t: Telegram = Reply::ok(body).to_telegram(0).expect("fits");
        Event::Telegram(t)
    }

    /// Wires a session to a fake: replies arrive 5 ms after each send; when
    /// nothing is in flight, time jumps to the session's next deadline.
    struct Rig {
        session: Session,
        lms: FakeLms,
        now: Duration,
        host_baud: u32,
        inbox: Vec<Event>,
        actions: Vec<Action>,
    }

    impl Rig {
        fn new(cfg: SessionConfig, lms: FakeLms) -> Rig {
            Rig {
                session: Session::new(cfg),
                lms,
                now: Duration::ZERO,
                host_baud: 0,
                inbox: Vec::new(),
                actions: Vec::new(),
            }
        }

        fn apply(&mut self, actions: Vec<Action>) {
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
                    _ => {}
                }
                self.actions.push(a);
            }
        }

        /// Runs until `done` holds or `limit` of simulated time passes.
        fn run_until(&mut self, limit: Duration, done: impl Fn(&Rig) -> bool) {
            while !done(self) && self.now < limit {
                if !self.inbox.is_empty() {
                    self.now += Duration::from_millis(5);
                    let ev = self.inbox.remove(0);
                    let a = self.session.handle(&ev, self.now);
                    self.apply(a);
                } else {
                    let next = self.session.deadline().unwrap_or(limit).max(self.now);
                    self.now = next;
                    let a = self.session.tick(self.now);
                    self.apply(a);
                }
            }
        }

        fn start(&mut self) {
            let a = self.session.start(self.now);
            self.apply(a);
        }

        fn faults(&self) -> Vec<&Fault> {
            self.actions
                .iter()
                .filter_map(|a| match a {
                    Action::Fault(f) => Some(f),
                    _ => None,
                })
                .collect()
        }
    }

    fn secs(s: u64) -> Duration {
        Duration::from_secs(s)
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
        let at = rig.now + Duration::from_millis(200);
        let out = rig.session.handle(&scan, at);
        let Some(Action::Publish(s)) = out.first() else {
            panic!("no publish: {out:?}");
        };
        assert_eq!(s.len(), 361);
        // 732 bytes at 38400 baud take 190.6 ms.
        let line = Duration::from_nanos(190_625_000);
        assert_eq!(
            s.stamp,
            Stamp(i64::try_from((at - line).as_nanos()).expect("fits"))
        );
        assert!((s.ranges_m[0] - 1.234).abs() < 1e-6);
    }

    #[test]
    fn session_reports_a_stall_and_reprobes() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let t0 = rig.now;
        let deadline = rig.session.deadline().expect("stall deadline");
        // Five periods of 190.6 ms, plus the 1 ms margin.
        assert!(deadline - t0 > Duration::from_millis(950));
        assert!(deadline - t0 < Duration::from_millis(960));
        let out = rig.session.tick(deadline);
        assert!(
            matches!(out.first(), Some(Action::Fault(Fault::Stalled { .. }))),
            "{out:?}"
        );
        assert!(out.contains(&Action::SetBaud(38400)));
        assert!(!rig.session.is_streaming());
        rig.now = deadline;
        rig.apply(out);
        rig.run_until(secs(60), |r| r.session.is_streaming());
        assert!(rig.session.is_streaming());
        assert_eq!(rig.session.stats().stalls, 1);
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
        let cfg = SessionConfig {
            variant: ScanVariant::from_raw(100, 25).expect("variant"),
            ..SessionConfig::default()
        };
        let mut rig = Rig::new(cfg, lms);
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_failed());
        assert!(rig.session.is_failed());
        assert!(matches!(rig.faults()[..], [Fault::VariantRefused { .. }]));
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
        let out = rig.session.shutdown(rig.now);
        rig.apply(out);
        rig.run_until(secs(60), |r| r.session.is_stopped());
        assert!(rig.session.is_stopped());
        assert!(!rig.lms.streaming);
        assert_eq!(rig.lms.baud, BaudRate::B9600);
        assert_eq!(rig.host_baud, 9600);
        assert_eq!(rig.actions.last(), Some(&Action::Stopped));
    }

    #[test]
    fn power_on_telegram_while_streaming_restarts_initialisation() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let ev = reply_event(ReplyBody::PowerOn {
            raw_text: b"LMS291".to_vec(),
        });
        let out = rig.session.handle(&ev, rig.now);
        assert!(matches!(
            out.first(),
            Some(Action::Fault(Fault::DeviceRestarted))
        ));
        assert!(!rig.session.is_streaming());
    }

    #[test]
    fn unhealthy_status_is_reported_once() {
        let mut rig = Rig::new(SessionConfig::default(), FakeLms::new(BaudRate::B38400));
        rig.start();
        rig.run_until(secs(30), |r| r.session.is_streaming());
        let Event::Telegram(t) = rig.lms.scan() else {
            panic!("scan is a telegram");
        };
        let mut r = Reply::decode(&t).expect("reply");
        r.status = DeviceStatus(0x92);
        let ev = Event::Telegram(r.to_telegram(0).expect("fits"));
        let first = rig.session.handle(&ev, rig.now);
        let second = rig.session.handle(&ev, rig.now);
        let count = |v: &[Action]| {
            v.iter()
                .filter(|a| matches!(a, Action::Fault(Fault::Status(_))))
                .count()
        };
        assert_eq!((count(&first), count(&second)), (1, 0));
    }
}
