//! Golden vectors for the LMS 2xx codec.
//!
//! Every byte string here was copied by hand from the worked examples of the
//! project's clean-room LMS 2xx reference, the document
//! `firmware-notes/lms291.md` distils (the § named on each vector is the
//! reference's), never produced by the code under test. Those examples were
//! checked there against public driver sources (the SL, N3, MR and TL/QM of
//! `firmware-notes/lms291.md`, Sources).

mod lms2xx {
    /// Parses "02 00 01 00 31 15 12" into bytes.
    pub fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).expect("hex byte"))
            .collect()
    }

    mod crc {
        use super::hex;
        use fusemap_hal::lms2xx::frame::crc16;

        /// Splits a whole telegram into (bytes the CRC covers, CRC sent LE).
        fn split(t: &[u8]) -> (&[u8], u16) {
            let n = t.len();
            (&t[..n - 2], u16::from_le_bytes([t[n - 2], t[n - 1]]))
        }

        #[test]
        fn crc_matches_the_hand_trace_for_variant_180_half() {
            // §2.2 worked trace: CRC over 02 00 05 00 3B B4 00 32 00 is 0x1F3B.
            assert_eq!(crc16(&hex("02 00 05 00 3B B4 00 32 00")), 0x1F3B);
        }

        #[test]
        fn crc_of_status_header_differs_from_textbook_crcs() {
            // §2.2: the header 02 00 01 00 31 gives 0x1215.
            assert_eq!(crc16(&hex("02 00 01 00 31")), 0x1215);
        }

        #[test]
        fn crc_matches_every_worked_telegram() {
            let vectors = [
                // §2.2 check table / §2.4 host -> LMS table.
                "02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 BE C5",
                "02 00 01 00 31 15 12",
                "02 00 01 00 32 16 12",
                "02 00 01 00 3A 1E 12",
                "02 00 01 00 74 50 12",
                "02 00 01 00 10 34 12",
                "02 00 02 00 20 40 50 08",
                "02 00 02 00 20 41 51 08",
                "02 00 02 00 20 42 52 08",
                "02 00 02 00 20 48 58 08",
                "02 00 02 00 20 24 34 08",
                "02 00 02 00 20 25 35 08",
                "02 00 05 00 3B B4 00 64 00 97 49",
                "02 00 05 00 3B B4 00 32 00 3B 1F",
                "02 00 05 00 3B 64 00 64 00 1D 0F",
                "02 00 05 00 3B 64 00 32 00 B1 59",
                "02 00 05 00 3B 64 00 19 00 E7 72",
                "02 00 02 00 30 01 31 18",
                "02 00 06 00 20 27 01 00 05 00 72 B8",
                "02 00 03 00 20 26 0A 76 3E",
                "02 00 03 00 35 00 00 64 32",
                // §2.4 LMS -> host table.
                "02 80 03 00 A0 00 10 16 0A",
                "02 81 03 00 A0 00 10 36 1A",
                "02 80 03 00 A0 01 10 14 0B",
                "02 80 07 00 BB 01 B4 00 32 00 10 03 9D",
                "02 80 07 00 BB 01 64 00 19 00 10 BB 46",
                "02 80 07 00 BB 00 B4 00 19 00 10 8F DB",
                "02 80 02 00 92 10 7F 33",
                "02 80 02 00 91 10 79 30",
                "02 80 0C 00 BA 4C 4D 53 32 39 31 3B 53 30 35 10 E2 25",
                // §2.4 small measured-values replies.
                "02 80 0E 00 B0 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 10 2E 92",
                "02 80 0E 00 B0 05 00 64 00 96 00 FF 1F FA 20 FE 1F 10 81 FB",
                "02 80 10 00 B0 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 2A 07 10 C9 DF",
                "02 80 12 00 B7 01 00 05 00 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 10 4D 19",
            ];
            for v in vectors {
                let t = hex(v);
                let (body, sent) = split(&t);
                assert_eq!(crc16(body), sent, "vector {v}");
            }
        }
    }

    mod frame {
        use super::hex;
        use fusemap_hal::lms2xx::frame::{
            decode_telegram, encode_telegram, Direction, Frame, FrameDecoder, FrameError,
        };

        #[test]
        fn encode_gives_the_status_request_bytes() {
            // §2.4: request status (31) is 02 00 01 00 31 15 12.
            let mut out = Vec::new();
            encode_telegram(0x00, &[0x31], &mut out).expect("encode");
            assert_eq!(out, hex("02 00 01 00 31 15 12"));
        }

        #[test]
        fn encode_gives_the_installation_mode_bytes() {
            // §2.4: installation mode with password SICK_LMS.
            let mut out = Vec::new();
            encode_telegram(0x00, &hex("20 00 53 49 43 4B 5F 4C 4D 53"), &mut out).expect("encode");
            assert_eq!(out, hex("02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 BE C5"));
        }

        #[test]
        fn encode_reply_counts_status_in_len() {
            // §2.4: mode-switch success reply; LEN 3 = A0, result 00, status 10.
            let mut out = Vec::new();
            encode_telegram(0x80, &hex("A0 00 10"), &mut out).expect("encode");
            assert_eq!(out, hex("02 80 03 00 A0 00 10 16 0A"));
        }

        #[test]
        fn decode_accepts_reply_from_unit_one() {
            // §2.4 / QM example: a unit at address 1 replies from 0x81.
            let t = decode_telegram(&hex("02 81 03 00 A0 00 10 36 1A"), Direction::ToHost, 0x81)
                .expect("decode");
            assert_eq!(t.payload(), &hex("A0 00 10")[..]);
        }

        #[test]
        fn decode_rejects_a_flipped_crc_with_both_numbers() {
            // §2.4 reply with its CRC low byte changed from 16 to 17.
            let err = decode_telegram(&hex("02 80 03 00 A0 00 10 17 0A"), Direction::ToHost, 0x80)
                .expect_err("bad crc");
            assert_eq!(
                err,
                FrameError::Crc {
                    expected: 0x0A17,
                    computed: 0x0A16
                }
            );
            assert!(err.to_string().contains("0x0a17"), "{err}");
        }

        #[test]
        fn decoder_splits_ack_and_replies_from_the_stream() {
            // §2.4: "06 then 02 80 03 00 A0 00 10 16 0A", then a variant reply.
            let mut stream = hex("06 02 80 03 00 A0 00 10 16 0A");
            stream.extend(hex("06 02 80 07 00 BB 01 B4 00 32 00 10 03 9D"));
            let mut dec = FrameDecoder::for_replies(0);
            let mut events = Vec::new();
            dec.feed(&stream, |e| events.push(e));
            assert_eq!(events.len(), 4);
            assert_eq!(events[0], Frame::Ack);
            assert!(matches!(&events[1], Frame::Telegram(t) if t.code() == 0xA0));
            assert_eq!(events[2], Frame::Ack);
            assert!(matches!(&events[3], Frame::Telegram(t) if t.code() == 0xBB));
        }

        #[test]
        fn decoder_reports_a_bare_nak() {
            // §2.4: bad CRC received -> 15 (NAK byte only).
            let mut dec = FrameDecoder::for_replies(0);
            let mut events = Vec::new();
            dec.feed(&hex("15"), |e| events.push(e));
            assert_eq!(events, vec![Frame::Nak]);
        }

        #[test]
        fn decoder_resyncs_after_false_start_inside_scan_data() {
            // §7.3.1: 02 80 occur in range data. A false "02 80 05 00" prefix
            // whose CRC cannot match, then the §2.4 five-value B0 telegram.
            let mut stream = hex("E8 03 02 80 05 00 DC 05");
            stream.extend(hex(
                "02 80 0E 00 B0 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 10 2E 92",
            ));
            let mut dec = FrameDecoder::for_replies(0);
            let mut events = Vec::new();
            dec.feed(&stream, |e| events.push(e));
            assert_eq!(events.len(), 1);
            assert!(matches!(&events[0], Frame::Telegram(t) if t.code() == 0xB0));
            assert_eq!(dec.stats().crc_errors, 1);
            assert_eq!(dec.stats().bytes_skipped, 8);
        }

        #[test]
        fn mock_side_decoder_reads_host_telegrams() {
            // §2.4: request status from the host, address 00, LEN 1.
            let mut dec = FrameDecoder::for_requests();
            let mut events = Vec::new();
            dec.feed(&hex("02 00 01 00 31 15 12"), |e| events.push(e));
            assert!(matches!(&events[..], [Frame::Telegram(t)] if t.payload() == [0x31]));
        }
    }

    mod message {
        use super::hex;
        use fusemap_hal::lms2xx::frame::{decode_telegram, Direction};
        use fusemap_hal::lms2xx::message::{
            b0_wire_len, transmission_time, BaudRate, DeviceStatus, LmsConfig, MeasuredValues,
            MeasuringMode, ModeResult, OperatingMode, RealTimeIndices, Reduction, Reply, ReplyBody,
            Request, ScanContext, ScanVariant, DEFAULT_PASSWORD,
        };
        use fusemap_hal::{BeamStatus, Pose2, Stamp};
        use std::time::Duration;

        /// §3.6: the synthetic 34-byte configuration block.
        const CONFIG_HEX: &str = "00 00 46 00 00 00 01 00 00 02 02 02 00 00 0A 0A 50 64 00 0A 0A 50 64 00 0A 0A 50 64 00 00 00 00 02 00";

        fn reply(bytes: &str) -> Reply {
            let b = hex(bytes);
            let t = decode_telegram(&b, Direction::ToHost, b[1]).expect("frame");
            Reply::decode(&t).expect("reply")
        }

        fn variant(angle: u16, res: u16) -> ScanVariant {
            ScanVariant::from_raw(angle, res).expect("valid variant")
        }

        #[test]
        fn requests_encode_to_the_worked_telegrams() {
            // §2.4 host -> LMS table, every row the message layer models.
            let cases: Vec<(Request, &str)> = vec![
                (Request::RequestStatus, "02 00 01 00 31 15 12"),
                (Request::RequestErrors, "02 00 01 00 32 16 12"),
                (Request::RequestType, "02 00 01 00 3A 1E 12"),
                (Request::RequestConfig, "02 00 01 00 74 50 12"),
                (Request::Reset, "02 00 01 00 10 34 12"),
                (
                    Request::SetMode(OperatingMode::SetBaud(BaudRate::B38400)),
                    "02 00 02 00 20 40 50 08",
                ),
                (
                    Request::SetMode(OperatingMode::SetBaud(BaudRate::B19200)),
                    "02 00 02 00 20 41 51 08",
                ),
                (
                    Request::SetMode(OperatingMode::SetBaud(BaudRate::B9600)),
                    "02 00 02 00 20 42 52 08",
                ),
                (
                    Request::SetMode(OperatingMode::SetBaud(BaudRate::B500000)),
                    "02 00 02 00 20 48 58 08",
                ),
                (
                    Request::SetMode(OperatingMode::ContinuousAll),
                    "02 00 02 00 20 24 34 08",
                ),
                (
                    Request::SetMode(OperatingMode::MonitorOnRequest),
                    "02 00 02 00 20 25 35 08",
                ),
                (
                    Request::SetMode(OperatingMode::Installation {
                        password: DEFAULT_PASSWORD,
                    }),
                    "02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 BE C5",
                ),
                (
                    Request::set_variant(variant(180, 100)),
                    "02 00 05 00 3B B4 00 64 00 97 49",
                ),
                (
                    Request::set_variant(variant(180, 50)),
                    "02 00 05 00 3B B4 00 32 00 3B 1F",
                ),
                (
                    Request::set_variant(variant(100, 100)),
                    "02 00 05 00 3B 64 00 64 00 1D 0F",
                ),
                (
                    Request::set_variant(variant(100, 50)),
                    "02 00 05 00 3B 64 00 32 00 B1 59",
                ),
                (
                    Request::set_variant(variant(100, 25)),
                    "02 00 05 00 3B 64 00 19 00 E7 72",
                ),
                (Request::RequestScan, "02 00 02 00 30 01 31 18"),
                (
                    Request::SetMode(OperatingMode::Reduced(Reduction::Subrange {
                        first: 1,
                        last: 5,
                    })),
                    "02 00 06 00 20 27 01 00 05 00 72 B8",
                ),
                (
                    Request::SetMode(OperatingMode::Reduced(Reduction::Mean { samples: 10 })),
                    "02 00 03 00 20 26 0A 76 3E",
                ),
                (Request::RequestOperatingData, "02 00 03 00 35 00 00 64 32"),
            ];
            for (req, wire) in cases {
                let bytes = req.to_bytes().expect("encode");
                assert_eq!(bytes, hex(wire), "{req:?}");
                let t = decode_telegram(&bytes, Direction::ToDevice, 0x00).expect("frame");
                assert_eq!(Request::decode(&t).expect("decode"), req, "{wire}");
            }
        }

        #[test]
        fn mode_replies_decode_with_their_result() {
            // §2.4 LMS -> host table: success, QM unit-1 success, refusal.
            let ok = reply("02 80 03 00 A0 00 10 16 0A");
            assert_eq!(ok.body, ReplyBody::ModeChanged(ModeResult::Ok));
            assert_eq!(ok.status, DeviceStatus(0x10));
            assert!(ok.status.is_healthy());
            let unit1 = reply("02 81 03 00 A0 00 10 36 1A");
            assert_eq!(unit1.body, ReplyBody::ModeChanged(ModeResult::Ok));
            let refused = reply("02 80 03 00 A0 01 10 14 0B");
            assert_eq!(
                refused.body,
                ReplyBody::ModeChanged(ModeResult::BadPassword)
            );
            assert_eq!(
                Reply::ok(ReplyBody::ModeChanged(ModeResult::Ok))
                    .to_bytes(1)
                    .expect("encode"),
                hex("02 81 03 00 A0 00 10 36 1A")
            );
        }

        #[test]
        fn variant_replies_decode_accepted_and_refused() {
            // §2.4: BB 01 echo for 180/0.5 and 100/0.25, BB 00 for 180/0.25.
            let cases = [
                ("02 80 07 00 BB 01 B4 00 32 00 10 03 9D", true, 180, 50),
                ("02 80 07 00 BB 01 64 00 19 00 10 BB 46", true, 100, 25),
                ("02 80 07 00 BB 00 B4 00 19 00 10 8F DB", false, 180, 25),
            ];
            for (wire, accepted, a, r) in cases {
                let expected = Reply::ok(ReplyBody::Variant {
                    accepted,
                    raw_angle_deg: a,
                    raw_resolution_cdeg: r,
                });
                assert_eq!(reply(wire), expected, "{wire}");
                assert_eq!(expected.to_bytes(0).expect("encode"), hex(wire));
            }
        }

        #[test]
        fn short_replies_decode() {
            // §2.4: incorrect command 92, reset acknowledged 91, type string.
            assert_eq!(
                reply("02 80 02 00 92 10 7F 33").body,
                ReplyBody::IncorrectCommand { raw_data: vec![] }
            );
            assert_eq!(reply("02 80 02 00 91 10 79 30").body, ReplyBody::ResetAck);
            let t = reply("02 80 0C 00 BA 4C 4D 53 32 39 31 3B 53 30 35 10 E2 25");
            assert_eq!(
                t.body,
                ReplyBody::DeviceType {
                    raw_text: b"LMS291;S05".to_vec()
                }
            );
            assert_eq!(Request::Reset.reply_code(), 0x91);
            assert_eq!(Request::RequestStatus.reply_code(), 0xB1);
        }

        #[test]
        fn config_telegrams_match_the_synthetic_block() {
            // §3.6: reply to 74, the 77 write, and the F7 success reply.
            let block = hex(CONFIG_HEX);
            let config = LmsConfig::from_raw(&block).expect("34 bytes");
            assert_eq!(LmsConfig::mock_default(), config);
            assert_eq!(config.unit(), Some(fusemap_hal::lms2xx::Unit::Mm));
            assert_eq!(config.measuring_mode(), MeasuringMode::R13FieldsAbDazzle);
            assert!(!config.real_time_indices());

            let f4 = format!("02 80 24 00 F4 {CONFIG_HEX} 10 0A 2F");
            assert_eq!(reply(&f4), Reply::ok(ReplyBody::Config(config.clone())));

            let w77 = format!("02 00 23 00 77 {CONFIG_HEX} 0A E2");
            assert_eq!(
                Request::WriteConfig(config.clone())
                    .to_bytes()
                    .expect("encode"),
                hex(&w77)
            );

            let f7 = format!("02 80 25 00 F7 01 {CONFIG_HEX} 10 F3 AE");
            assert_eq!(
                reply(&f7),
                Reply::ok(ReplyBody::ConfigWritten {
                    accepted: true,
                    config
                })
            );
        }

        fn five_values_mm() -> MeasuredValues {
            MeasuredValues {
                partial: false,
                partial_index: 0,
                raw_unit_bits: 0b01,
                raw_values: vec![0x03E8, 0x05DC, 0x1FFF, 0x29C4, 0x1FFE],
                indices: None,
            }
        }

        #[test]
        fn five_value_scan_in_mm_decodes_codes_and_flags() {
            // §2.4 small measured-values reply, unit mm, no indices.
            let wire = "02 80 0E 00 B0 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 10 2E 92";
            let r = reply(wire);
            let ReplyBody::MeasuredValues(m) = &r.body else {
                panic!("not B0: {r:?}");
            };
            assert_eq!(*m, five_values_mm());
            assert_eq!(m.raw_count_word(), 0x4005);
            assert_eq!(
                Reply::ok(r.body.clone()).to_bytes(0).expect("encode"),
                hex(wire)
            );

            let d = m
                .decode_ranges(MeasuringMode::R13FieldsAbDazzle)
                .expect("ranges");
            assert_eq!(
                d.status,
                vec![
                    BeamStatus::Valid,
                    BeamStatus::Valid,
                    BeamStatus::NoReturn,
                    BeamStatus::Valid,
                    BeamStatus::Dazzled
                ]
            );
            assert!((d.ranges_m[0] - 1.0).abs() < 1e-6);
            assert!((d.ranges_m[1] - 1.5).abs() < 1e-6);
            // 0x29C4: distance 0x09C4 = 2500 mm, bit 13 = field A flag.
            assert!((d.ranges_m[3] - 2.5).abs() < 1e-6);
            let v = MeasuringMode::R13FieldsAbDazzle
                .decode_value(0x29C4)
                .expect("range");
            assert_eq!((v.raw_distance, v.raw_flags), (2500, 0b001));
            // No return reads as the max range, never clamped to a number.
            assert_eq!(d.ranges_m[2], d.max_range_m);
            assert!((d.max_range_m - 8.182).abs() < 1e-4);
            assert!(d.ranges_m[4].is_nan());
        }

        #[test]
        fn five_value_scan_in_cm_decodes_to_the_same_metres() {
            // §2.4: the same scan in cm, unit bits 00.
            let r = reply("02 80 0E 00 B0 05 00 64 00 96 00 FF 1F FA 20 FE 1F 10 81 FB");
            let ReplyBody::MeasuredValues(m) = &r.body else {
                panic!("not B0: {r:?}");
            };
            assert_eq!(m.raw_unit_bits, 0);
            let d = m
                .decode_ranges(MeasuringMode::R13FieldsAbDazzle)
                .expect("ranges");
            assert!((d.ranges_m[0] - 1.0).abs() < 1e-6);
            assert!((d.ranges_m[1] - 1.5).abs() < 1e-6);
            assert!((d.ranges_m[3] - 2.5).abs() < 1e-6);
            assert!((d.max_range_m - 81.82).abs() < 1e-3);
        }

        #[test]
        fn scan_with_real_time_indices_decodes_them() {
            // §2.4: indices enabled, scan index 0x2A, telegram index 0x07.
            let r = reply("02 80 10 00 B0 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 2A 07 10 C9 DF");
            let mut expected = five_values_mm();
            expected.indices = Some(RealTimeIndices {
                scan: 0x2A,
                telegram: 0x07,
            });
            assert_eq!(r.body, ReplyBody::MeasuredValues(expected));
        }

        #[test]
        fn subrange_telegram_decodes_its_range_and_values() {
            // §2.4: B7 continuous-subrange reply, beams 1..=5 in mm.
            let wire = "02 80 12 00 B7 01 00 05 00 05 40 E8 03 DC 05 FF 1F C4 29 FE 1F 10 4D 19";
            let r = reply(wire);
            assert_eq!(
                r.body,
                ReplyBody::Reduced {
                    reduction: Reduction::Subrange { first: 1, last: 5 },
                    values: five_values_mm()
                }
            );
            assert_eq!(Reply::ok(r.body).to_bytes(0).expect("encode"), hex(wire));
        }

        #[test]
        fn mean_and_mean_subrange_telegrams_decode_by_the_layout() {
            // §4.5 layouts around the same five values (count word 05 40):
            // B6 = samples, values; BF = samples, first, last, values.
            let values = "05 40 E8 03 DC 05 FF 1F C4 29 FE 1F";
            let b6 = hex(&format!("B6 0A {values} 10"));
            assert_eq!(
                Reply::decode_payload(&b6).expect("B6").body,
                ReplyBody::Reduced {
                    reduction: Reduction::Mean { samples: 10 },
                    values: five_values_mm()
                }
            );
            let bf = hex(&format!("BF 04 5B 00 5F 00 {values} 10"));
            assert_eq!(
                Reply::decode_payload(&bf).expect("BF").body,
                ReplyBody::Reduced {
                    reduction: Reduction::MeanSubrange {
                        samples: 4,
                        first: 91,
                        last: 95
                    },
                    values: five_values_mm()
                }
            );
            // A subrange scan is placed from its first beam: 180°/1°, beams
            // 91..=95 start straight ahead.
            let ctx = ScanContext {
                variant: variant(180, 100),
                measuring_mode: MeasuringMode::R13FieldsAbDazzle,
                mount: Pose2::IDENTITY,
            };
            let ReplyBody::Reduced {
                reduction: Reduction::MeanSubrange { first, last, .. },
                values,
            } = Reply::decode_payload(&bf).expect("BF").body
            else {
                panic!("not BF");
            };
            let scan = values
                .to_subrange_scan(&ctx, first, last, Stamp::ZERO)
                .expect("scan");
            assert!(scan.angle_min_rad.abs() < 1e-12);
            assert!((scan.ranges_m[1] - 1.5).abs() < 1e-6);
            assert!(values.to_subrange_scan(&ctx, 0, 4, Stamp::ZERO).is_err());
            assert!(values
                .to_subrange_scan(&ctx, 178, 182, Stamp::ZERO)
                .is_err());
            assert!(values.to_subrange_scan(&ctx, 91, 96, Stamp::ZERO).is_err());
        }

        #[test]
        fn full_scan_header_matches_the_declared_size() {
            // §2.4: a 180/0.5 scan starts 02 80 D6 02 B0 69 41 and is 732 bytes.
            let h = hex("02 80 D6 02 B0 69 41");
            let len = usize::from(u16::from_le_bytes([h[2], h[3]]));
            let count = u16::from_le_bytes([h[5], h[6]]);
            assert_eq!(len, 726);
            assert_eq!(usize::from(count & 0x3FF), variant(180, 50).beam_count());
            assert_eq!(count >> 14, 0b01);
            assert_eq!(b0_wire_len(361, false), len + 6);
            assert_eq!(b0_wire_len(361, false), 732);
            // §5 table: 401 values, 812 bytes; indices add two.
            assert_eq!(b0_wire_len(401, false), 812);
            assert_eq!(b0_wire_len(401, true), 814);
        }

        #[test]
        fn line_times_match_the_table() {
            // §5 line-time table (ms), 10 bits per byte at 8N1.
            let cases = [
                (212, 9600, 220.8),
                (412, 19200, 214.6),
                (812, 38400, 211.5),
                (372, 500_000, 7.44),
                (732, 38400, 190.6),
                (732, 500_000, 14.64),
            ];
            for (bytes, baud, ms) in cases {
                let got = transmission_time(bytes, baud).as_secs_f64() * 1e3;
                assert!(
                    (got - ms).abs() < 0.06,
                    "{bytes} B at {baud}: {got} ms, table {ms}"
                );
            }
        }

        #[test]
        fn scan_periods_follow_the_mirror_and_interlacing() {
            // §5: 75 Hz mirror; 1, 2, 4 turns at 1, 0.5, 0.25 deg.
            let p = |a, r| variant(a, r).scan_period().as_secs_f64();
            assert!((p(180, 100) - 1.0 / 75.0).abs() < 1e-9);
            assert!((p(180, 50) - 2.0 / 75.0).abs() < 1e-9);
            assert!((p(100, 25) - 4.0 / 75.0).abs() < 1e-9);
            // At 38400 the line, not the mirror, limits 180/0.5 (5.25 Hz).
            let t = variant(180, 50).telegram_period(BaudRate::B38400, false);
            assert!((t.as_secs_f64() - 0.1906).abs() < 1e-3);
            // At 500k the mirror limits 180/0.5 (37.5 Hz).
            let t = variant(180, 50).telegram_period(BaudRate::B500000, false);
            assert!((t.as_secs_f64() - 2.0 / 75.0).abs() < 1e-9);
            assert!(t > Duration::ZERO);
        }

        #[test]
        fn beam_counts_follow_the_variant_table() {
            // §4.4: N per variant.
            assert_eq!(variant(180, 100).beam_count(), 181);
            assert_eq!(variant(180, 50).beam_count(), 361);
            assert_eq!(variant(100, 100).beam_count(), 101);
            assert_eq!(variant(100, 50).beam_count(), 201);
            assert_eq!(variant(100, 25).beam_count(), 401);
        }

        #[test]
        fn laser_scan_runs_counter_clockwise_from_the_right() {
            // §4.4: index 0 right-most; 180 deg covers -90..+90, 100 deg -50..+50.
            let deg = std::f64::consts::PI / 180.0;
            for (a, r, lo) in [(180u16, 100u16, -90.0), (100, 50, -50.0)] {
                let v = variant(a, r);
                let m = MeasuredValues {
                    partial: false,
                    partial_index: 0,
                    raw_unit_bits: 1,
                    raw_values: vec![1000; v.beam_count()],
                    indices: None,
                };
                let ctx = ScanContext {
                    variant: v,
                    measuring_mode: MeasuringMode::R13FieldsAbDazzle,
                    mount: Pose2::IDENTITY,
                };
                let s = m.to_laser_scan(&ctx, Stamp(5)).expect("scan");
                assert_eq!(s.stamp, Stamp(5));
                assert!((s.beam_angle_rad(0) - lo * deg).abs() < 1e-12);
                assert!((s.beam_angle_rad(s.len() - 1) + lo * deg).abs() < 1e-9);
                assert!(s.angle_increment_rad > 0.0);
                assert!(s.status.iter().all(|b| *b == BeamStatus::Valid));
            }
        }

        #[test]
        fn laser_scan_refuses_a_count_that_does_not_fit_the_variant() {
            // §4.4: N must be angle/res + 1; the 5-value example is not a full scan.
            let ctx = ScanContext {
                variant: variant(180, 50),
                measuring_mode: MeasuringMode::R13FieldsAbDazzle,
                mount: Pose2::IDENTITY,
            };
            assert!(five_values_mm().to_laser_scan(&ctx, Stamp::ZERO).is_err());
        }

        #[test]
        fn baud_codes_match_both_tables() {
            // §1.3 mode codes and §3.3 status baud words.
            let cases = [
                (BaudRate::B9600, 0x42, 0x8067),
                (BaudRate::B19200, 0x41, 0x8033),
                (BaudRate::B38400, 0x40, 0x8019),
                (BaudRate::B500000, 0x48, 0x8001),
            ];
            for (b, mode, status) in cases {
                assert_eq!(b.mode_code(), mode);
                assert_eq!(b.raw_status_code(), status);
                assert_eq!(BaudRate::from_bps(b.bps()), Some(b));
            }
        }
    }
}
