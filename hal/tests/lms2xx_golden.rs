//! Golden vectors for the LMS 2xx codec.
//!
//! Every byte string here was copied by hand from the worked examples in
//! `shared/reference/lms291.md` (the § named on each vector), never produced
//! by the code under test. Those examples were themselves checked in the
//! reference against public driver sources (SL, N3, MR, TL/QM quotes).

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
            decode_telegram, encode_telegram, Direction, Event, FrameDecoder, FrameError,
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
            assert_eq!(events[0], Event::Ack);
            assert!(matches!(&events[1], Event::Telegram(t) if t.code() == 0xA0));
            assert_eq!(events[2], Event::Ack);
            assert!(matches!(&events[3], Event::Telegram(t) if t.code() == 0xBB));
        }

        #[test]
        fn decoder_reports_a_bare_nak() {
            // §2.4: bad CRC received -> 15 (NAK byte only).
            let mut dec = FrameDecoder::for_replies(0);
            let mut events = Vec::new();
            dec.feed(&hex("15"), |e| events.push(e));
            assert_eq!(events, vec![Event::Nak]);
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
            assert!(matches!(&events[0], Event::Telegram(t) if t.code() == 0xB0));
            assert_eq!(dec.stats().crc_errors, 1);
            assert_eq!(dec.stats().bytes_skipped, 8);
        }

        #[test]
        fn mock_side_decoder_reads_host_telegrams() {
            // §2.4: request status from the host, address 00, LEN 1.
            let mut dec = FrameDecoder::for_requests();
            let mut events = Vec::new();
            dec.feed(&hex("02 00 01 00 31 15 12"), |e| events.push(e));
            assert!(matches!(&events[..], [Event::Telegram(t)] if t.payload() == [0x31]));
        }
    }
}
