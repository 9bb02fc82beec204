//! Property tests of the RFLEX codec: round trips, chunking, noise.

use fusemap_hal::rflex::frame::ESC;
use fusemap_hal::rflex::message::{nudge_off_escape, Axis, Command, Report};
use fusemap_hal::rflex::{Frame, FrameDecoder};
use proptest::prelude::*;

fn arb_frame() -> impl Strategy<Value = Frame> {
    (
        any::<u8>(),
        any::<u8>(),
        any::<u8>(),
        // Bias payloads toward 0x1B so stuffing is exercised.
        prop::collection::vec(
            prop_oneof![Just(ESC), Just(0x02u8), Just(0x03u8), any::<u8>()],
            0..=255,
        ),
    )
        .prop_map(|(p, i, o, d)| Frame::new(p, i, o, &d).expect("<= 255 bytes"))
}

fn decode(bytes: &[u8]) -> Vec<Frame> {
    let mut d = FrameDecoder::new();
    let mut out = vec![];
    d.feed(bytes, |r| {
        if let Ok(f) = r {
            out.push(f)
        }
    });
    out
}

fn arb_command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::SysStatusRequest),
        Just(Command::MotSetDefaults),
        Just(Command::MotBrakeSet),
        Just(Command::MotBrakeRelease),
        Just(Command::JoystickGetState),
        (
            any::<bool>(),
            any::<u32>(),
            any::<u32>(),
            any::<u32>(),
            any::<bool>()
        )
            .prop_map(|(rot, v, a, t, positive)| Command::MotAxisSetDir {
                axis: if rot {
                    Axis::Rotation
                } else {
                    Axis::Translation
                },
                raw_velocity: v,
                raw_acceleration: a,
                raw_torque: t,
                positive,
            }),
        (any::<u32>(), any::<u32>()).prop_map(|(p, m)| Command::MotSystemReportReq {
            raw_period_us: p,
            axis_mask: m
        }),
        (
            any::<u32>(),
            any::<u32>(),
            any::<u32>(),
            prop_oneof![Just(0u8), Just(2u8)]
        )
            .prop_map(|(e, p, s, mode)| Command::SonarRun {
                raw_echo_delay_us: e,
                raw_ping_delay_us: p,
                raw_set_delay_us: s,
                mode,
            }),
        any::<u32>().prop_map(|p| Command::DioReportsReq { raw_period_us: p }),
        (
            prop::array::uniform5(any::<u32>()),
            prop_oneof![Just(0u8), Just(2u8)]
        )
            .prop_map(|(raw_params, run)| Command::IrRun { raw_params, run }),
    ]
}

fn nudged(c: &Command) -> Command {
    let n = nudge_off_escape;
    match c.clone() {
        Command::MotAxisSetDir {
            axis,
            raw_velocity,
            raw_acceleration,
            raw_torque,
            positive,
        } => Command::MotAxisSetDir {
            axis,
            raw_velocity: n(raw_velocity),
            raw_acceleration: n(raw_acceleration),
            raw_torque: n(raw_torque),
            positive,
        },
        Command::MotSystemReportReq {
            raw_period_us,
            axis_mask,
        } => Command::MotSystemReportReq {
            raw_period_us: n(raw_period_us),
            axis_mask: n(axis_mask),
        },
        Command::SonarRun {
            raw_echo_delay_us,
            raw_ping_delay_us,
            raw_set_delay_us,
            mode,
        } => Command::SonarRun {
            raw_echo_delay_us: n(raw_echo_delay_us),
            raw_ping_delay_us: n(raw_ping_delay_us),
            raw_set_delay_us: n(raw_set_delay_us),
            mode,
        },
        Command::DioReportsReq { raw_period_us } => Command::DioReportsReq {
            raw_period_us: n(raw_period_us),
        },
        Command::IrRun { raw_params, run } => Command::IrRun {
            raw_params: raw_params.map(n),
            run,
        },
        other => other,
    }
}

proptest! {
    #[test]
    fn stuffed_encode_then_decode_is_identity(f in arb_frame()) {
        let got = decode(&f.encode_stuffed());
        prop_assert_eq!(got, vec![f]);
    }

    #[test]
    fn any_split_of_a_stream_gives_the_same_frames(
        frames in prop::collection::vec(arb_frame(), 1..6),
        cuts in prop::collection::vec(any::<prop::sample::Index>(), 0..12),
    ) {
        let stream: Vec<u8> = frames.iter().flat_map(|f| f.encode_stuffed()).collect();
        let mut points: Vec<usize> = cuts.iter().map(|i| i.index(stream.len() + 1)).collect();
        points.push(0);
        points.push(stream.len());
        points.sort_unstable();
        let mut d = FrameDecoder::new();
        let mut out = vec![];
        for w in points.windows(2) {
            d.feed(&stream[w[0]..w[1]], |r| out.push(r.expect("valid")));
        }
        prop_assert_eq!(out, frames);
    }

    #[test]
    fn decoder_never_panics_and_finds_frames_after_noise(
        noise in prop::collection::vec(any::<u8>(), 0..600),
        f in arb_frame(),
        tail_noise in prop::collection::vec(any::<u8>(), 0..100),
    ) {
        let mut d = FrameDecoder::new();
        d.feed(&noise, |_| {});
        // After arbitrary noise the decoder may sit inside a bogus frame; an
        // end delimiter closes it, and the next start of frame resyncs.
        let mut stream = vec![ESC, 0x03];
        stream.extend(f.encode_stuffed());
        stream.extend(&tail_noise);
        let mut found = vec![];
        d.feed(&stream, |r| if let Ok(g) = r { found.push(g) });
        prop_assert!(found.contains(&f));
        let s = d.stats();
        prop_assert!(s.frames >= 1);
    }

    #[test]
    fn host_commands_never_carry_a_bare_escape_and_round_trip(c in arb_command()) {
        let wire = c.encode();
        prop_assert_eq!(&wire[..2], &[ESC, 0x02][..]);
        prop_assert!(!wire[2..wire.len() - 2].contains(&ESC), "0x1B in {:02X?}", wire);
        let frames = decode(&wire);
        prop_assert_eq!(frames.len(), 1);
        prop_assert_eq!(Command::from_frame(&frames[0]).expect("decodes"), nudged(&c));
    }

    #[test]
    fn nudge_moves_values_off_escape_bytes_by_the_least_amount(v in any::<u32>()) {
        let n = nudge_off_escape(v);
        prop_assert!(!n.to_be_bytes().contains(&ESC));
        if !v.to_be_bytes().contains(&ESC) {
            prop_assert_eq!(n, v);
        } else {
            // The step from n toward v lands on an escaped value, and so
            // does the mirror point just inside the same distance on the
            // other side of v: no escape-free value is nearer.
            let has = |x: i64| (0..=u32::MAX as i64).contains(&x) && (x as u32).to_be_bytes().contains(&ESC);
            let (v, n) = (v as i64, n as i64);
            let toward = if n < v { n + 1 } else { n - 1 };
            prop_assert!(toward == v || has(toward));
            let mirror = if n < v { v + (v - n) - 1 } else { v - (n - v) + 1 };
            prop_assert!(mirror == v || has(mirror) || !(0..=u32::MAX as i64).contains(&mirror));
        }
    }

    #[test]
    fn motor_reports_round_trip(rv in any::<u32>(), ts in any::<u32>(), axis in 0u8..2,
                                pos in any::<i32>(), vel in any::<i32>(), acc in any::<u32>(), tq in any::<u32>(), id in any::<u8>()) {
        let r = Report::Motor { raw_rv: rv, raw_timestamp: ts, axis, raw_position: pos, raw_velocity: vel, raw_acceleration: acc, raw_torque: tq };
        let frames = decode(&r.to_frame(id).encode_stuffed());
        prop_assert_eq!(Report::from_frame(&frames[0]).expect("decodes"), r);
    }

    #[test]
    fn sonar_reports_round_trip(ts in any::<u32>(), readings in prop::collection::vec((any::<u8>(), any::<u16>()), 0..40)) {
        let r = Report::Sonar { raw_retval: 0, raw_timestamp: ts, readings };
        let frames = decode(&r.to_frame(7).encode_stuffed());
        prop_assert_eq!(Report::from_frame(&frames[0]).expect("decodes"), r);
    }
}
