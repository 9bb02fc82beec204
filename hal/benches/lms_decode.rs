//! Bench: decoding a stream of 361-value `B0` telegrams (180°/0.5°, mm)
//! through `FrameDecoder` and `MeasuredValues::to_laser_scan`, as the LMS
//! driver does at 500 kbaud.
//!
//! Owns nothing but the measurement: a tiny `Instant` harness (no
//! criterion), median over runs. Reports telegrams/s and MB/s; the line
//! delivers at most 37.5 such telegrams/s (68/s of line capacity at
//! 500 kbaud), so the margin is the point. Run with
//! `cargo bench -p fusemap-hal --bench lms_decode`. Figures go to
//! `BENCHMARKS.md`; facts in `firmware-notes/lms291.md` §5.

use std::hint::black_box;
use std::time::Instant;

use fusemap_hal::lms2xx::frame::{Frame, FrameDecoder};
use fusemap_hal::lms2xx::message::{
    MeasuredValues, MeasuringMode, Reply, ReplyBody, ScanContext, ScanVariant,
};
use fusemap_hal::sample::{Pose2, Stamp};

const TELEGRAMS: usize = 2_000;
const RUNS: usize = 31;
/// What one read from the port returns at most.
const READ_CHUNK: usize = 1024;

fn stream() -> Vec<u8> {
    let mut out = Vec::new();
    for k in 0..TELEGRAMS {
        // Ranges that wander, with some no-return and dazzle codes, so the
        // per-value classification is exercised.
        let raw_values = (0..361)
            .map(|i| match (i + k) % 97 {
                0 => 0x1FFF,
                1 => 0x1FFE,
                n => (500 + 37 * n + (k % 13) * 3) as u16,
            })
            .collect();
        let m = MeasuredValues {
            partial: false,
            partial_index: 0,
            raw_unit_bits: 1,
            raw_values,
            indices: None,
        };
        let bytes = Reply::ok(ReplyBody::MeasuredValues(m))
            .to_bytes(0)
            .expect("a 361-value telegram fits");
        out.extend_from_slice(&bytes);
    }
    out
}

fn decode(bytes: &[u8], ctx: &ScanContext) -> (usize, usize) {
    let mut dec = FrameDecoder::for_replies(0);
    let mut scans = 0;
    let mut beams = 0;
    for chunk in bytes.chunks(READ_CHUNK) {
        dec.feed(chunk, |ev| {
            if let Frame::Telegram(t) = ev {
                if let Ok(Reply {
                    body: ReplyBody::MeasuredValues(m),
                    ..
                }) = Reply::decode(&t)
                {
                    if let Ok(scan) = m.to_laser_scan(ctx, Stamp(0)) {
                        scans += 1;
                        beams += black_box(scan).len();
                    }
                }
            }
        });
    }
    (scans, beams)
}

fn main() {
    let bytes = stream();
    let ctx = ScanContext {
        variant: ScanVariant::POWER_ON,
        measuring_mode: MeasuringMode::R13FieldsAbDazzle,
        mount: Pose2::IDENTITY,
    };
    // Warm-up, and a check that nothing is lost.
    let (scans, beams) = decode(&bytes, &ctx);
    assert_eq!((scans, beams), (TELEGRAMS, TELEGRAMS * 361));
    let mut secs: Vec<f64> = (0..RUNS)
        .map(|_| {
            let t = Instant::now();
            black_box(decode(black_box(&bytes), &ctx));
            t.elapsed().as_secs_f64()
        })
        .collect();
    secs.sort_by(f64::total_cmp);
    let median = secs[RUNS / 2];
    let (best, worst) = (secs[0], secs[RUNS - 1]);
    println!(
        "lms_decode: {TELEGRAMS} telegrams of 361 values ({} bytes each, {:.2} MB), {RUNS} runs",
        bytes.len() / TELEGRAMS,
        bytes.len() as f64 / 1e6
    );
    println!(
        "  median {:.2} ms: {:.0} telegrams/s, {:.1} MB/s (best {:.2} ms, worst {:.2} ms)",
        median * 1e3,
        TELEGRAMS as f64 / median,
        bytes.len() as f64 / median / 1e6,
        best * 1e3,
        worst * 1e3
    );
}
