//! Fuzz targets on stable Rust: a mutation loop over the crate's own
//! encoders, one target per decoder and per session.
//!
//! Each case builds valid input with the crate's encoders (frames,
//! telegrams, a whole start-up conversation), mutates it (bit flips, byte
//! swaps, insertions of delimiters and handshake bytes, deletions,
//! duplications, truncations) and feeds it in. Asserted: no panic; buffers
//! and output queues stay bounded; whatever decodes is a real frame that
//! re-encodes to itself; a session's deadline after a poll lies in the
//! future (so a driver can never spin); and valid input after the garbage is
//! recovered (the next good frame decodes, the session streams again).
//!
//! A short run by default (about half a second per target). Longer runs:
//! `HAL_FUZZ_SECONDS=600 cargo test -p fusemap-hal --release --test fuzz`
//! (seconds per target); `HAL_FUZZ_SEED=<u64>` picks another stream of
//! cases. A failing case prints its own seed, which reproduces it alone
//! with `HAL_FUZZ_CASE=<seed>`.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use fusemap_hal::device::{Action, Event, EventOf, Session as _};
use fusemap_hal::lms2xx::frame::{
    decode_telegram, Direction, Frame as LmsFrame, FrameDecoder as LmsDecoder, HOST_ADDRESS,
    MAX_TELEGRAM_BYTES,
};
use fusemap_hal::lms2xx::message::{
    BaudRate, DeviceStatus, ErrorEntry, LmsConfig, MeasuredValues, ModeResult, OperatingMode,
    Reduction, Reply, ReplyBody, Request, ScanVariant, StatusBlock, StatusSummary,
    DEFAULT_PASSWORD,
};
use fusemap_hal::rflex::message::{Axis, Command, IrBank, Report};
use fusemap_hal::rflex::{Frame as RflexFrame, FrameDecoder as RflexDecoder};
use fusemap_hal::sample::{Stamp, VelocityCommand};
use fusemap_hal::{lms2xx, rflex};

// ---------------------------------------------------------------------------
// The loop

/// SplitMix64: small, fast, reproducible.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    fn chance(&mut self, per_mille: u64) -> bool {
        self.next() % 1000 < per_mille
    }

    fn byte(&mut self) -> u8 {
        self.next() as u8
    }
}

fn env_f64(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// Runs `case` on fresh seeds until the time budget is spent (or only the
/// one case `HAL_FUZZ_CASE` names); a panic names the case's seed.
fn fuzz(target: &str, case: impl Fn(&mut Rng)) {
    if let Some(seed) = std::env::var("HAL_FUZZ_CASE")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        case(&mut Rng(seed));
        return;
    }
    let budget = Duration::from_secs_f64(env_f64("HAL_FUZZ_SECONDS").unwrap_or(0.5));
    let master = std::env::var("HAL_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0x00F0_5E3D_u64);
    let mut seeds = Rng(master ^ target.len() as u64 ^ target.as_bytes()[0] as u64);
    let start = Instant::now();
    let mut cases = 0u64;
    while cases < 20 || start.elapsed() < budget {
        let seed = seeds.next();
        let r = catch_unwind(AssertUnwindSafe(|| case(&mut Rng(seed))));
        if r.is_err() {
            panic!("{target}: case failed; reproduce with HAL_FUZZ_CASE={seed}");
        }
        cases += 1;
    }
    eprintln!("{target}: {cases} cases in {:.2?}", start.elapsed());
}

/// Bytes that mean something to one of the codecs.
const SPECIAL: [u8; 8] = [0x1B, 0x02, 0x03, 0x00, 0x01, 0x80, 0x06, 0x15];
const MAX_INPUT: usize = 8192;

/// One to four random edits.
fn mutate(rng: &mut Rng, data: &mut Vec<u8>) {
    for _ in 0..1 + rng.below(4) {
        let len = data.len();
        let at = rng.below(len + 1);
        match rng.below(9) {
            0 if len > 0 => data[at.min(len - 1)] ^= 1 << rng.below(8),
            1 if len > 0 => data[at.min(len - 1)] = rng.byte(),
            2 => {
                let junk: Vec<u8> = (0..1 + rng.below(16)).map(|_| rng.byte()).collect();
                data.splice(at..at, junk);
            }
            3 => data.insert(at, SPECIAL[rng.below(SPECIAL.len())]),
            4 if len > 0 => {
                let end = (at + 1 + rng.below(32)).min(len);
                data.drain(at.min(len - 1)..end);
            }
            5 if len > 0 => {
                let from = rng.below(len);
                let end = (from + 1 + rng.below(64)).min(len);
                let piece = data[from..end].to_vec();
                data.splice(at..at, piece);
            }
            6 => data.truncate(at),
            7 => {
                let b = SPECIAL[rng.below(SPECIAL.len())];
                data.splice(at..at, std::iter::repeat_n(b, 1 + rng.below(8)));
            }
            _ => {
                // Swap two bytes.
                if len > 1 {
                    let other = rng.below(len);
                    data.swap(at.min(len - 1), other);
                }
            }
        }
    }
    data.truncate(MAX_INPUT);
}

/// Splits `data` at random points (what successive reads return).
fn chunks<'a>(rng: &mut Rng, data: &'a [u8]) -> Vec<&'a [u8]> {
    let mut out = Vec::new();
    let mut rest = data;
    while !rest.is_empty() {
        let n = (1 + rng.below(300)).min(rest.len());
        let (head, tail) = rest.split_at(n);
        out.push(head);
        rest = tail;
    }
    out
}

// ---------------------------------------------------------------------------
// RFLEX

fn random_report(rng: &mut Rng) -> Report {
    match rng.below(6) {
        0 => Report::SysStatus {
            raw_timestamp: rng.next() as u32,
            raw_voltage: rng.next() as u32 % 4000,
            brake_engaged: rng.chance(500),
        },
        1 | 2 => Report::Motor {
            raw_rv: 0,
            raw_timestamp: rng.next() as u32,
            axis: rng.below(2) as u8,
            raw_position: rng.next() as i32,
            raw_velocity: rng.next() as i32 % 10_000,
            raw_acceleration: rng.next() as u32,
            raw_torque: rng.next() as u32,
        },
        3 => Report::Sonar {
            raw_retval: 0,
            raw_timestamp: rng.next() as u32,
            readings: (0..rng.below(20))
                .map(|_| (rng.byte() % 40, rng.next() as u16))
                .collect(),
        },
        4 => Report::Dio {
            raw_timestamp: rng.next() as u32,
            address: 0x40 + rng.byte() % 3,
            raw_value: rng.next() as u16,
        },
        _ => Report::Ir {
            banks: (0..1 + rng.below(2))
                .map(|_| IrBank {
                    raw_timestamp: rng.next() as u32,
                    raw_values: [rng.byte(); 8],
                })
                .collect(),
        },
    }
}

fn random_command(rng: &mut Rng) -> Command {
    match rng.below(6) {
        0 => Command::SysStatusRequest,
        1 => Command::MotBrakeRelease,
        2 => Command::MotAxisSetDir {
            axis: if rng.chance(500) {
                Axis::Rotation
            } else {
                Axis::Translation
            },
            raw_velocity: rng.next() as u32,
            raw_acceleration: rng.next() as u32,
            raw_torque: rng.next() as u32,
            positive: rng.chance(500),
        },
        3 => Command::MotSystemReportReq {
            raw_period_us: rng.next() as u32,
            axis_mask: 3,
        },
        4 => Command::SonarRun {
            raw_echo_delay_us: rng.next() as u32,
            raw_ping_delay_us: rng.next() as u32,
            raw_set_delay_us: 0,
            mode: 2,
        },
        _ => Command::DioReportsReq {
            raw_period_us: rng.next() as u32,
        },
    }
}

/// Every frame and error `bytes` gives a fresh decoder.
fn rflex_decode(bytes: &[u8]) -> Vec<RflexFrame> {
    let mut d = RflexDecoder::new();
    let mut out = Vec::new();
    d.feed(bytes, |r| out.extend(r.ok()));
    out
}

#[test]
fn fuzz_rflex_frame_decoder_and_messages() {
    fuzz("rflex decoder", |rng| {
        let mut stream = Vec::new();
        for _ in 0..1 + rng.below(6) {
            if rng.chance(500) {
                stream.extend(random_report(rng).to_frame(rng.byte()).encode_stuffed());
            } else {
                stream.extend(random_command(rng).encode());
            }
        }
        mutate(rng, &mut stream);
        let mut d = RflexDecoder::new();
        let mut frames = Vec::new();
        for c in chunks(rng, &stream) {
            d.feed(c, |r| frames.extend(r.ok()));
        }
        for f in &frames {
            // What came out of garbage is a real frame: it survives its own
            // encoding, and its messages decode to what they encode.
            assert_eq!(rflex_decode(&f.encode_stuffed()), vec![f.clone()]);
            if let Ok(r) = Report::from_frame(f) {
                assert_eq!(Report::from_frame(&r.to_frame(f.id)), Ok(r));
            }
            if let Ok(c) = Command::from_frame(f) {
                assert_eq!(Command::from_frame(&c.to_frame()), Ok(c));
            }
        }
        let s = d.stats();
        assert!(s.frames + s.frames_dropped() <= stream.len() as u64);
        // A valid frame after the garbage is found.
        let good = random_report(rng).to_frame(7);
        let mut after = Vec::new();
        d.feed(&good.encode_stuffed(), |r| after.extend(r.ok()));
        assert_eq!(after.last(), Some(&good));
    });
}

/// A base's reports: odometry pairs moving slowly, sonar, bumpers, status.
fn rflex_traffic(rng: &mut Rng, step: i32, pos: &mut (i32, i32)) -> Vec<u8> {
    let mut out = Vec::new();
    pos.0 = pos.0.wrapping_add(step);
    pos.1 = pos.1.wrapping_add(step / 10);
    for (axis, p) in [(0u8, pos.0), (1, pos.1)] {
        out.extend(
            Report::Motor {
                raw_rv: 0,
                raw_timestamp: 0,
                axis,
                raw_position: p,
                raw_velocity: step,
                raw_acceleration: 0,
                raw_torque: 0,
            }
            .to_frame(rng.byte())
            .encode_stuffed(),
        );
    }
    if rng.chance(300) {
        out.extend(random_report(rng).to_frame(rng.byte()).encode_stuffed());
    }
    out
}

/// What a session queued.
type Outputs<S> = (Vec<Action>, Vec<EventOf<S>>);

fn drain<S: fusemap_hal::device::Session>(s: &mut S) -> Outputs<S> {
    let a = std::iter::from_fn(|| s.next_action()).collect();
    let e = std::iter::from_fn(|| s.next_event()).collect();
    (a, e)
}

#[test]
fn fuzz_rflex_session() {
    fuzz("rflex session", |rng| {
        let mut s = rflex::Session::new(rflex::SessionConfig::default());
        let mut now = Stamp::ZERO;
        let mut pos = (rng.next() as i32, rng.next() as i32);
        s.start(now);
        for _ in 0..200 {
            now = now.plus(Duration::from_millis(rng.below(120) as u64));
            if rng.chance(50) {
                now = now.plus(Duration::from_secs(2));
            }
            match rng.below(4) {
                0 => {
                    let mut b = rflex_traffic(rng, 300, &mut pos);
                    mutate(rng, &mut b);
                    s.receive(&b, now);
                    let (a, e) = drain(&mut s);
                    assert!(a.is_empty(), "frames from the base send nothing");
                    assert!(
                        e.len() <= 2 + b.len() / 5,
                        "{} events from {} bytes",
                        e.len(),
                        b.len()
                    );
                }
                1 => {
                    let v = [f64::NAN, f64::INFINITY, -1e9, 0.3, 0.0];
                    s.command(
                        VelocityCommand {
                            v_mps: v[rng.below(v.len())],
                            omega_radps: v[rng.below(v.len())],
                        },
                        now,
                    );
                }
                _ => {
                    s.poll(now);
                    let (a, e) = drain(&mut s);
                    assert!(a.len() <= 1 && e.len() <= 1, "{a:?} {e:?}");
                    if let Some(d) = s.next_deadline() {
                        assert!(d > now, "deadline {d:?} not after {now:?}");
                    }
                }
            }
        }
        // Clean reports again: odometry flows.
        let mut odometry = 0;
        for _ in 0..40 {
            now = now.plus(Duration::from_millis(100));
            let b = rflex_traffic(rng, 300, &mut pos);
            s.receive(&b, now);
            s.poll(now);
            let (_, e) = drain(&mut s);
            odometry += e
                .iter()
                .filter(|e| matches!(e, Event::Data(rflex::Sample::Odometry(_))))
                .count();
        }
        assert!(
            odometry > 10,
            "{odometry} odometry samples after the garbage"
        );
    });
}

// ---------------------------------------------------------------------------
// LMS 2xx

fn random_values(rng: &mut Rng, n: usize) -> MeasuredValues {
    MeasuredValues {
        partial: rng.chance(100),
        partial_index: rng.byte() % 4,
        raw_unit_bits: rng.byte() % 2,
        raw_values: (0..n).map(|_| rng.next() as u16).collect(),
        indices: None,
    }
}

fn random_reply(rng: &mut Rng) -> Reply {
    let body = match rng.below(9) {
        0 => ReplyBody::ModeChanged(ModeResult::from_raw(rng.byte() % 3)),
        1 => {
            let n = [5, 181, 361][rng.below(3)];
            ReplyBody::MeasuredValues(random_values(rng, n))
        }
        2 => ReplyBody::Status(StatusBlock::from_summary(&StatusSummary {
            software_version: *b"X01.27 ",
            raw_operating_mode: 0x25,
            raw_device_status: 0,
            raw_measuring_mode: 0,
            raw_angle_deg: 180,
            raw_resolution_cdeg: 50,
            raw_baud_code: BaudRate::ALL[rng.below(4)].raw_status_code(),
            permanent_baud: false,
            address: 0,
            raw_unit: 1,
        })),
        3 => ReplyBody::DeviceType {
            raw_text: b"LMS291;S05".to_vec(),
        },
        4 => ReplyBody::Config(LmsConfig::mock_default()),
        5 => ReplyBody::Errors(vec![ErrorEntry {
            raw_type: rng.byte(),
            raw_code: rng.byte(),
        }]),
        6 => ReplyBody::Reduced {
            reduction: Reduction::Subrange { first: 1, last: 5 },
            values: random_values(rng, 5),
        },
        7 => ReplyBody::Reduced {
            reduction: Reduction::Mean {
                samples: rng.byte(),
            },
            values: random_values(rng, 181),
        },
        _ => ReplyBody::IncorrectCommand { raw_data: vec![] },
    };
    Reply {
        body,
        status: DeviceStatus(if rng.chance(900) { 0x10 } else { rng.byte() }),
    }
}

fn random_request(rng: &mut Rng) -> Request {
    match rng.below(8) {
        0 => Request::RequestStatus,
        1 => Request::RequestType,
        2 => Request::SetMode(OperatingMode::MonitorOnRequest),
        3 => Request::SetMode(OperatingMode::SetBaud(BaudRate::ALL[rng.below(4)])),
        4 => Request::SetMode(OperatingMode::Installation {
            password: DEFAULT_PASSWORD,
        }),
        5 => Request::set_variant(ScanVariant::POWER_ON),
        6 => Request::WriteConfig(LmsConfig::mock_default()),
        _ => Request::SetMode(OperatingMode::Reduced(Reduction::MeanSubrange {
            samples: rng.byte(),
            first: rng.next() as u16,
            last: rng.next() as u16,
        })),
    }
}

#[test]
fn fuzz_lms_frame_decoder_and_messages() {
    fuzz("lms decoder", |rng| {
        let replies = rng.chance(500);
        let mut stream = Vec::new();
        let mut payloads = Vec::new();
        for _ in 0..1 + rng.below(5) {
            if rng.chance(300) {
                stream.push(0x06);
            }
            let p = if replies {
                random_reply(rng).payload()
            } else {
                random_request(rng).payload()
            };
            let addr = if replies { 0x80 } else { HOST_ADDRESS };
            stream.extend(
                fusemap_hal::lms2xx::Telegram::new(addr, &p).map_or(vec![], |t| t.to_bytes()),
            );
            payloads.push(p);
        }
        mutate(rng, &mut stream);
        let mut d = if replies {
            LmsDecoder::for_replies(0)
        } else {
            LmsDecoder::for_requests()
        };
        let (dir, addr) = if replies {
            (Direction::ToHost, 0x80)
        } else {
            (Direction::ToDevice, HOST_ADDRESS)
        };
        let mut telegrams = Vec::new();
        for c in chunks(rng, &stream) {
            d.feed(c, |f| {
                if let LmsFrame::Telegram(t) = f {
                    telegrams.push(t);
                }
            });
            assert!(d.buffered() <= MAX_TELEGRAM_BYTES);
            if rng.chance(200) {
                d.mark_idle();
            }
        }
        for t in &telegrams {
            // Whatever came out is a whole, checked telegram.
            assert_eq!(decode_telegram(&t.to_bytes(), dir, addr).as_ref(), Ok(t));
            if replies {
                if let Ok(r) = Reply::decode(t) {
                    assert_eq!(Reply::decode_payload(&r.payload()), Ok(r));
                }
            } else if let Ok(r) = Request::decode(t) {
                assert_eq!(Request::decode_payload(&r.payload()), Ok(r));
            }
        }
        // Mutated payloads alone: no panic, and a decode is a fixed point.
        for mut p in payloads {
            mutate(rng, &mut p);
            if let Ok(r) = Reply::decode_payload(&p) {
                assert_eq!(Reply::decode_payload(&r.payload()), Ok(r));
            }
            if let Ok(r) = Request::decode_payload(&p) {
                assert_eq!(Request::decode_payload(&r.payload()), Ok(r));
            }
        }
        // After a silence, a valid telegram is found.
        d.mark_idle();
        while d.next_frame().is_some() {}
        let good = if replies {
            random_reply(rng).payload()
        } else {
            random_request(rng).payload()
        };
        let wire = fusemap_hal::lms2xx::Telegram::new(addr, &good)
            .expect("fits")
            .to_bytes();
        let mut after = Vec::new();
        d.feed(&wire, |f| {
            if let LmsFrame::Telegram(t) = f {
                after.push(t.payload().to_vec());
            }
        });
        assert_eq!(after.last(), Some(&good));
    });
}

/// A plain LMS 291 answering the session's start-up and stream, built from
/// the crate's own encoders.
struct Unit {
    baud: BaudRate,
    streaming: bool,
    decoder: LmsDecoder,
}

impl Unit {
    fn answer(&mut self, bytes: &[u8], host_bps: u32) -> Vec<u8> {
        if host_bps != self.baud.bps() {
            return Vec::new();
        }
        let mut out = Vec::new();
        let mut requests = Vec::new();
        self.decoder.feed(bytes, |f| {
            if let LmsFrame::Telegram(t) = f {
                requests.extend(Request::decode(&t).ok());
            }
        });
        for r in requests {
            out.push(0x06);
            let mut switch = None;
            let body = match r {
                Request::SetMode(OperatingMode::MonitorOnRequest) => {
                    self.streaming = false;
                    ReplyBody::ModeChanged(ModeResult::Ok)
                }
                Request::SetMode(OperatingMode::ContinuousAll) => {
                    self.streaming = true;
                    ReplyBody::ModeChanged(ModeResult::Ok)
                }
                Request::SetMode(OperatingMode::SetBaud(b)) => {
                    switch = Some(b);
                    ReplyBody::ModeChanged(ModeResult::Ok)
                }
                Request::RequestStatus => {
                    ReplyBody::Status(StatusBlock::from_summary(&StatusSummary {
                        software_version: *b"X01.27 ",
                        raw_operating_mode: if self.streaming { 0x24 } else { 0x25 },
                        raw_device_status: 0,
                        raw_measuring_mode: 0,
                        raw_angle_deg: 180,
                        raw_resolution_cdeg: 50,
                        raw_baud_code: self.baud.raw_status_code(),
                        permanent_baud: false,
                        address: 0,
                        raw_unit: 1,
                    }))
                }
                Request::RequestType => ReplyBody::DeviceType {
                    raw_text: b"LMS291;S05".to_vec(),
                },
                Request::RequestConfig => ReplyBody::Config(LmsConfig::mock_default()),
                _ => ReplyBody::IncorrectCommand { raw_data: vec![] },
            };
            out.extend(Reply::ok(body).to_bytes(0).expect("fits"));
            if let Some(b) = switch {
                self.baud = b;
            }
        }
        out
    }

    fn scan(&self, rng: &mut Rng) -> Vec<u8> {
        let mut v = random_values(rng, 361);
        v.partial = false;
        v.raw_unit_bits = 1;
        Reply::ok(ReplyBody::MeasuredValues(v))
            .to_bytes(0)
            .expect("fits")
    }
}

#[test]
fn fuzz_lms_session() {
    fuzz("lms session", |rng| {
        let mut s = lms2xx::Session::new(lms2xx::SessionConfig {
            probe_500k: true,
            ..lms2xx::SessionConfig::default()
        });
        let mut unit = Unit {
            baud: BaudRate::ALL[rng.below(4)],
            streaming: rng.chance(500),
            decoder: LmsDecoder::for_requests(),
        };
        let mut host_bps = 9600;
        let mut now = Stamp::ZERO;
        let mut inbox: Vec<u8> = Vec::new();
        let garbage_until = 60 + rng.below(200);
        let mut scans = 0;
        s.start(now);
        for step in 0..2000 {
            let noisy = step < garbage_until;
            let (actions, events) = drain(&mut s);
            assert!(actions.len() <= 8, "{actions:?}");
            for a in actions {
                match a {
                    Action::Send(b) => inbox.extend(unit.answer(&b, host_bps)),
                    Action::SetBaud(b) => {
                        host_bps = b;
                        inbox.clear();
                    }
                }
            }
            if !noisy {
                scans += events
                    .iter()
                    .filter(|e| matches!(e, Event::Data(_)))
                    .count();
                if scans >= 3 {
                    return;
                }
            }
            if unit.streaming && rng.chance(300) {
                inbox.extend(unit.scan(rng));
            }
            now = now.plus(Duration::from_millis(1 + rng.below(20) as u64));
            if s.is_failed() {
                // What the driver does, after its backoff.
                now = now.plus(Duration::from_millis(250));
                s.start(now);
                continue;
            }
            if !inbox.is_empty() && rng.chance(700) {
                let mut bytes = std::mem::take(&mut inbox);
                if noisy {
                    mutate(rng, &mut bytes);
                }
                for c in chunks(rng, &bytes) {
                    s.receive(c, now);
                }
            } else {
                let next = s.next_deadline().unwrap_or(now).max(now);
                now = next;
                s.poll(now);
                if let Some(d) = s.next_deadline() {
                    assert!(d > now, "deadline {d:?} not after {now:?}");
                }
            }
        }
        panic!("no clean stream after the garbage ({scans} scans)");
    });
}
