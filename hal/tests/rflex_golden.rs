//! Golden RFLEX byte vectors.
//!
//! Every hex string below is copied from the worked examples of the
//! project's clean-room RFLEX reference, the document
//! `firmware-notes/rflex.md` distils (section named on each vector), where
//! the checksums were worked by hand. None is produced by the code under
//! test.

use fusemap_hal::rflex::message::{Axis, Command, Conversions, IrBank, Report};
use fusemap_hal::rflex::{Frame, FrameDecoder};

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("hex byte"))
        .collect()
}

fn decode_one(bytes: &[u8]) -> Frame {
    let mut d = FrameDecoder::new();
    let mut frames = vec![];
    d.feed(bytes, |r| frames.push(r.expect("valid frame")));
    assert_eq!(frames.len(), 1, "exactly one frame in {bytes:02X?}");
    frames.pop().expect("one frame")
}

/// Host commands: (provenance, command, wire bytes).
fn host_vectors() -> Vec<(&'static str, Command, &'static str)> {
    let c = Conversions::default();
    let [trans, rot] = c.velocity_pair(0.30, 0.50, 0.1, 0.0);
    let rot = match rot {
        // §2.5(c): rotation uses the fixed raw acceleration 100000.
        Command::MotAxisSetDir {
            axis,
            raw_velocity,
            raw_torque,
            positive,
            ..
        } => Command::MotAxisSetDir {
            axis,
            raw_velocity,
            raw_acceleration: 100_000,
            raw_torque,
            positive,
        },
        other => other,
    };
    vec![
        ("§2.5(a) system status request", Command::SysStatusRequest, "1B 02 01 00 01 00 00 1B 03"),
        (
            "§2.5(b) sonar on, Magellan Pro timing",
            Command::SonarRun {
                raw_echo_delay_us: 30_000,
                raw_ping_delay_us: 1_250,
                raw_set_delay_us: 0,
                mode: 2,
            },
            "1B 02 04 04 00 0D 00 00 75 30 00 00 04 E2 00 00 00 00 02 AC 1B 03",
        ),
        (
            "§2.5(b) sonar on, CARMEN/DTU default",
            Command::SonarRun {
                raw_echo_delay_us: 30_000,
                raw_ping_delay_us: 0,
                raw_set_delay_us: 0,
                mode: 2,
            },
            "1B 02 04 04 00 0D 00 00 75 30 00 00 00 00 00 00 00 00 02 4A 1B 03",
        ),
        (
            "§2.5(b) sonar off",
            Command::SonarRun {
                raw_echo_delay_us: 0,
                raw_ping_delay_us: 0,
                raw_set_delay_us: 0,
                mode: 0,
            },
            "1B 02 04 04 00 0D 00 00 00 00 00 00 00 00 00 00 00 00 00 0D 1B 03",
        ),
        (
            "§2.5(c) 0.30 m/s translation",
            trans,
            "1B 02 02 00 07 0E 00 00 00 24 A5 00 00 0C 37 00 00 75 30 01 F5 1B 03",
        ),
        (
            "§2.5(c) 0.50 rad/s counter-clockwise",
            rot,
            "1B 02 02 00 07 0E 01 00 00 09 48 00 01 86 A0 00 00 88 B8 01 5D 1B 03",
        ),
        (
            "§2.5(c) clockwise at the same rate",
            Command::MotAxisSetDir {
                axis: Axis::Rotation,
                raw_velocity: 2376,
                raw_acceleration: 100_000,
                raw_torque: 35_000,
                positive: false,
            },
            "1B 02 02 00 07 0E 01 00 00 09 48 00 01 86 A0 00 00 88 B8 00 5C 1B 03",
        ),
        (
            "§2.5(c) stop, translation",
            Command::MotAxisSetDir {
                axis: Axis::Translation,
                raw_velocity: 0,
                raw_acceleration: 3127,
                raw_torque: 30_000,
                positive: true,
            },
            "1B 02 02 00 07 0E 00 00 00 00 00 00 00 0C 37 00 00 75 30 01 74 1B 03",
        ),
        (
            "§2.5(c) stop, rotation",
            Command::MotAxisSetDir {
                axis: Axis::Rotation,
                raw_velocity: 0,
                raw_acceleration: 100_000,
                raw_torque: 35_000,
                positive: true,
            },
            "1B 02 02 00 07 0E 01 00 00 00 00 00 01 86 A0 00 00 88 B8 01 1C 1B 03",
        ),
        (
            "§2.5(d) odometry reports on",
            Command::MotSystemReportReq {
                raw_period_us: 100_000,
                axis_mask: 3,
            },
            "1B 02 02 00 22 08 00 01 86 A0 00 00 00 03 0C 1B 03",
        ),
        (
            "§2.5(d) odometry reports off",
            Command::MotSystemReportReq {
                raw_period_us: 0,
                axis_mask: 0,
            },
            "1B 02 02 00 22 08 00 00 00 00 00 00 00 00 28 1B 03",
        ),
        ("§2.5(e) MOT_SET_DEFAULTS", Command::MotSetDefaults, "1B 02 02 00 0A 00 08 1B 03"),
        ("§2.5(e) MOT_BRAKE_SET", Command::MotBrakeSet, "1B 02 02 00 0B 00 09 1B 03"),
        ("§2.5(e) MOT_BRAKE_RELEASE", Command::MotBrakeRelease, "1B 02 02 00 0C 00 0E 1B 03"),
        (
            "§2.5(e) DIO reports on",
            Command::DioReportsReq {
                raw_period_us: 100_000,
            },
            "1B 02 05 00 00 04 00 01 86 A0 26 1B 03",
        ),
        ("§2.5(e) joystick state request", Command::JoystickGetState, "1B 02 03 00 00 00 03 1B 03"),
        (
            "§2.5(e) IR on",
            Command::IrRun {
                raw_params: [0, 70, 10, 20, 150],
                run: 2,
            },
            "1B 02 06 00 00 15 00 00 00 00 00 00 00 46 00 00 00 0A 00 00 00 14 00 00 00 96 02 DF 1B 03",
        ),
        (
            "§2.5(e) IR off",
            Command::IrRun {
                raw_params: [0; 5],
                run: 0,
            },
            "1B 02 06 00 00 15 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 13 1B 03",
        ),
        (
            "§7.1 Player init pair, translation (0.1 m/s² with Player's 31387 units/m)",
            Command::MotAxisSetDir {
                axis: Axis::Translation,
                raw_velocity: 0,
                raw_acceleration: 3138,
                raw_torque: 0,
                positive: false,
            },
            "1B 02 02 00 07 0E 00 00 00 00 00 00 00 0C 42 00 00 00 00 00 45 1B 03",
        ),
        (
            "§7.1 Player init pair, rotation (0.1 rad/s² with 4654.2 units/rad)",
            Command::MotAxisSetDir {
                axis: Axis::Rotation,
                raw_velocity: 0,
                raw_acceleration: 465,
                raw_torque: 0,
                positive: false,
            },
            "1B 02 02 00 07 0E 01 00 00 00 00 00 00 01 D1 00 00 00 00 00 DA 1B 03",
        ),
    ]
}

#[test]
fn every_host_command_encodes_to_the_reference_bytes() {
    for (what, cmd, wire) in host_vectors() {
        assert_eq!(cmd.encode(), hex(wire), "{what}");
    }
}

#[test]
fn every_host_command_decodes_from_the_reference_bytes() {
    for (what, cmd, wire) in host_vectors() {
        let f = decode_one(&hex(wire));
        assert_eq!(Command::from_frame(&f).expect(what), cmd, "{what}");
    }
}

#[test]
fn player_init_pair_uses_player_constants() {
    // §7.1: with Player's Magellan constants the init pair is 3138 / 465.
    let c = Conversions {
        dist_units_per_m: 31_387.0,
        angle_units_per_rad: 4_654.2,
        ..Conversions::default()
    };
    let pair = c.init_pair(0.1, 0.1);
    let vectors = host_vectors();
    assert_eq!(pair[0], vectors[18].1);
    assert_eq!(pair[1], vectors[19].1);
}

#[test]
// The reference's worked figure is −1.5707 rad, written as such.
#[allow(clippy::approx_constant)]
fn motor_report_decodes_to_the_worked_values() {
    // §2.5(f), translation axis.
    let f = decode_one(&hex(
        "1B 02 02 17 21 19 00 00 00 00 00 01 23 45 00 00 02 62 C7 00 00 24 A5 00 00 0C 37 00 00 75 30 12 1B 03",
    ));
    assert_eq!(f.id, 0x17);
    let r = Report::from_frame(&f).expect("motor report");
    assert_eq!(
        r,
        Report::Motor {
            raw_rv: 0,
            raw_timestamp: 0x12345,
            axis: 0,
            raw_position: 156_359,
            raw_velocity: 9381,
            raw_acceleration: 3127,
            raw_torque: 30_000,
        }
    );
    let c = Conversions::default();
    assert!((c.distance_m(156_359) - 5.000).abs() < 5e-4);
    assert!((c.distance_m(9381) - 0.300).abs() < 5e-4);
    // §2.5(f): rotation −7465 and −2376 decode to −1.5707 rad and −0.4999 rad/s.
    assert!((c.angle_rad(-7465) + 1.5707).abs() < 1e-4);
    assert!((c.angle_rad(-2376) + 0.4999).abs() < 1e-4);
    assert_eq!(r.to_frame(0x17).encode_stuffed(), hex(
        "1B 02 02 17 21 19 00 00 00 00 00 01 23 45 00 00 02 62 C7 00 00 24 A5 00 00 0C 37 00 00 75 30 12 1B 03",
    ));
}

#[test]
fn stuffed_sonar_report_decodes_and_reencodes_to_the_wire_bytes() {
    // §2.5(g): packet id 0x1B, one reading (sensor 5, range 0x011B).
    let wire = hex("1B 02 04 1B 00 02 0B 00 00 00 00 00 01 23 45 05 01 1B 00 6E 1B 03");
    let f = decode_one(&wire);
    assert_eq!(f.id, 0x1B);
    let r = Report::from_frame(&f).expect("sonar report");
    assert_eq!(
        r,
        Report::Sonar {
            raw_retval: 0,
            raw_timestamp: 0x12345,
            readings: vec![(5, 0x011B)],
        }
    );
    assert_eq!(r.to_frame(0x1B).encode_stuffed(), wire);
}

#[test]
fn two_bank_ir_report_has_stuffed_length_byte() {
    // §2.5(g) and §6.2: a two-bank IR report has LEN 27 = 0x1B, sent as 1B 00.
    let r = Report::Ir {
        banks: vec![
            IrBank {
                raw_timestamp: 1,
                raw_values: [1, 2, 3, 4, 5, 6, 7, 8],
            },
            IrBank {
                raw_timestamp: 2,
                raw_values: [9, 10, 11, 12, 13, 14, 15, 16],
            },
        ],
    };
    let wire = r.to_frame(0x20).encode_stuffed();
    assert_eq!(&wire[..7], &hex("1B 02 06 20 01 1B 00")[..]);
    // Logical frame is 36 bytes; one stuffing byte makes 37 on the wire
    // (no other 0x1B in this payload or its checksum).
    assert_eq!(wire.len(), 37);
    assert_eq!(Report::from_frame(&decode_one(&wire)).expect("ir"), r);
}

#[test]
fn escape_one_sequences_are_dropped_anywhere_in_a_frame() {
    // §2.3: `1B 01` carries nothing; the §2.5(a) frame with two of them inserted.
    let f = decode_one(&hex("1B 02 01 1B 01 00 01 00 1B 01 00 1B 03"));
    assert_eq!(Command::from_frame(&f), Ok(Command::SysStatusRequest));
}
