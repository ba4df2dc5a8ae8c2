//! The codec on statedrive.dbc and on a DBC of hard cases: property round
//! trips, hand-checked bit layouts, checksums and counters, and the errors
//! a bad DBC gets.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use proptest::prelude::*;
use statedrive_can::database::{Database, DbcError};
use statedrive_can::e2e::{self, CounterCheck, CounterStep, Reject};
use statedrive_can::layout::{Clamp, CodecError, MessageLayout, ValueKind};

fn statedrive() -> Database {
    Database::parse(include_str!("../statedrive.dbc")).expect("statedrive.dbc")
}

fn hard() -> Database {
    Database::parse(include_str!("../tests_hard_cases.dbc")).expect("hard cases")
}

fn all_signals(db: &Database) -> Vec<(usize, usize)> {
    db.messages()
        .iter()
        .enumerate()
        .flat_map(|(m, msg)| (0..msg.signals.len()).map(move |s| (m, s)))
        .collect()
}

#[test]
fn statedrive_dbc_layout() {
    let db = statedrive();
    let names: Vec<&str> = db.messages().iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "VEHICLE_SPEED",
            "DRIVER_OVERRIDES",
            "NAV_COMMAND",
            "DRIVE_COMMAND",
            "RUNTIME_STATUS"
        ]
    );
    let cycles: Vec<Option<u32>> = db.messages().iter().map(|m| m.cycle_time_ms).collect();
    assert_eq!(cycles, [Some(10), Some(20), Some(100), Some(50), Some(100)]);
    for m in db.messages() {
        assert!(m.counter.is_some() && m.checksum.is_some(), "{}", m.name);
    }
    let (_, nav) = db.by_name("NAV_COMMAND").unwrap();
    let cmd = &nav.signals[nav.signal_index("COMMAND").unwrap()];
    assert_eq!(cmd.label(3), Some("left"));
    assert_eq!(cmd.label(5), Some("straight"));
    assert_eq!(db.by_id(0x200, false).unwrap().1.name, "DRIVE_COMMAND");
    assert!(db.by_id(0x200, true).is_none());
}

#[test]
fn hand_checked_bits() {
    let db = hard();
    let (_, m) = db.by_name("MOTOROLA_CROSSING").unwrap();
    // M12_CROSS: start 3, Motorola: bits 3..0 of byte 0 are the top nibble,
    // byte 1 the low byte.
    let mut data = [0u8; 8];
    m.encode_signal(&mut data, 0, f64::from(0xABC)).unwrap();
    assert_eq!(&data[..2], &[0x0A, 0xBC]);
    assert_eq!(m.decode_signal(0, &data).unwrap(), Some(f64::from(0xABC)));
    // M1 is the top bit of byte 7.
    m.encode_signal(&mut data, 3, 1.0).unwrap();
    assert_eq!(data[7], 0x80);
    // SIGNED_WIDTHS: S3 = -1 sets bits 1..3.
    let (_, s) = db.by_name("SIGNED_WIDTHS").unwrap();
    let mut data = [0u8; 8];
    s.encode_signal(&mut data, 1, -1.0).unwrap();
    assert_eq!(data[0], 0b1110);
    assert_eq!(s.decode_signal(1, &data).unwrap(), Some(-1.0));
    // Motorola signed 16 at start 55: bytes 6..7 big endian.
    s.encode_signal(&mut data, 4, -0.1).unwrap();
    assert_eq!(&data[6..], &[0xFF, 0xFF]);
}

#[test]
fn rounding_is_half_up_and_clamping_never_wraps() {
    let db = statedrive();
    let (_, m) = db.by_name("DRIVE_COMMAND").unwrap();
    let throttle = &m.signals[m.signal_index("THROTTLE").unwrap()];
    assert_eq!(throttle.encode(0.00005).unwrap(), (1, Clamp::None)); // exact half goes up
    assert_eq!(throttle.encode(0.000049).unwrap(), (0, Clamp::None));
    assert_eq!(throttle.encode(1.5).unwrap(), (10000, Clamp::High));
    assert_eq!(throttle.encode(-0.2).unwrap(), (0, Clamp::Low));
    assert_eq!(throttle.encode(f64::NAN), Err(CodecError::NonFinite));
    let steer = &m.signals[m.signal_index("STEER").unwrap()];
    let (raw, c) = steer.encode(-1.7).unwrap();
    assert_eq!((steer.signed(raw), c), (-10000, Clamp::Low));
    // No DBC range: clamped to what the bits hold.
    let db = hard();
    let (_, m) = db.by_name("EXTENDED_OFFSETS").unwrap();
    let tiny = &m.signals[m.signal_index("TINY").unwrap()];
    assert_eq!(tiny.encode(9.0).unwrap(), (3, Clamp::High));
    let offs = &m.signals[m.signal_index("OFFS").unwrap()];
    assert_eq!(offs.encode(-100.0).unwrap(), (0, Clamp::Low));
    assert_eq!(offs.encode(1000.0).unwrap(), (1023, Clamp::High));
    // A negative factor turns the raw clamp around: a large physical value is low raw.
    let (_, n) = db.by_name("NEGATIVE_FACTOR").unwrap();
    let neg = &n.signals[0];
    assert_eq!(neg.encode(1e9).unwrap(), (0, Clamp::High));
    assert_eq!(neg.encode(-1e9).unwrap(), (65535, Clamp::Low));
}

#[test]
fn multiplexed_signals_decode_only_on_their_page() {
    let db = hard();
    let (_, m) = db.by_name("MUXED").unwrap();
    let mut data = [0u8; 8];
    let page0_a = m.signal_index("PAGE0_A").unwrap();
    let page1_a = m.signal_index("PAGE1_A").unwrap();
    m.encode_signal(&mut data, 0, 1.0).unwrap();
    m.encode_signal(&mut data, page1_a, -12.345).unwrap();
    assert_eq!(m.decode_signal(page0_a, &data).unwrap(), None);
    let got = m.decode_signal(page1_a, &data).unwrap().unwrap();
    assert!((got + 12.345).abs() < 1e-9, "{got}");
    let mut out = [Some(0.0); 6];
    m.decode(&data, &mut out).unwrap();
    assert_eq!(out[page0_a], None);
    assert_eq!(m.signals[0].label(m.signals[0].raw(&data)), Some("page1"));
}

#[test]
fn wrong_length_is_an_error_not_a_panic() {
    let db = statedrive();
    let (_, m) = db.by_name("DRIVE_COMMAND").unwrap();
    assert_eq!(
        m.decode_signal(0, &[0; 3]),
        Err(CodecError::WrongLength {
            expected: 8,
            got: 3
        })
    );
    let mut out = [None; 9];
    assert!(m.decode(&[0; 9], &mut out).is_err());
    assert!(m.encode_signal(&mut [0u8; 2], 0, 1.0).is_err());
}

#[test]
fn checksum_and_counter_on_transmit_and_receive() {
    let db = statedrive();
    let (_, m) = db.by_name("VEHICLE_SPEED").unwrap();
    let mut check = CounterCheck::new(4, 1);
    for counter in 0..40u8 {
        let mut data = [0u8; 4];
        m.encode_signal(&mut data, 2, 7.25).unwrap();
        e2e::protect(m, &e2e::Protection::default_for(m), &mut data, counter);
        let cs = m.signals[m.checksum.unwrap()].raw(&data) as u16;
        assert_eq!(
            Some(cs),
            e2e::checksum(m, &e2e::Protection::default_for(m), &data)
        );
        let c = m.signals[m.counter.unwrap()].raw(&data) as u8;
        assert_eq!(c, counter % 16);
        assert_eq!(
            e2e::counter(m, &e2e::Protection::default_for(m), &data),
            Some(c)
        );
        assert_eq!(
            e2e::checksum_ok(m, &e2e::Protection::default_for(m), &data),
            Some(true)
        );
        assert_eq!(check.check(c), CounterStep::Accepted { lost: 0 });
        // Any single flipped bit outside the checksum byte breaks the CRC.
        for bit in 8..32 {
            let mut bad = data;
            bad[bit / 8] ^= 1 << (bit % 8);
            assert_ne!(
                e2e::checksum(m, &e2e::Protection::default_for(m), &bad),
                Some(cs),
                "bit {bit}"
            );
            assert_eq!(
                e2e::checksum_ok(m, &e2e::Protection::default_for(m), &bad),
                Some(false),
                "bit {bit}"
            );
        }
    }
    // The same payload under another ID has another checksum (the data ID is covered).
    let (_, o) = db.by_name("DRIVER_OVERRIDES").unwrap();
    let data = [0u8, 0x13, 0x01, 0x00];
    assert_ne!(
        e2e::checksum(m, &e2e::Protection::default_for(m), &data),
        e2e::checksum(o, &e2e::Protection::default_for(o), &data)
    );
    assert_eq!(Reject::ALL.len(), 6);
    // A message without a checksum or counter has no verdict and no value.
    let hard = hard();
    let (_, plain) = hard.by_name("SIGNED_WIDTHS").unwrap();
    assert_eq!(
        e2e::checksum_ok(plain, &e2e::Protection::default_for(plain), &[0u8; 8]),
        None
    );
    assert_eq!(
        e2e::counter(plain, &e2e::Protection::default_for(plain), &[0u8; 8]),
        None
    );
}

/// What is wrong with a DBC text: the file's error, or the one message the
/// codec left out (as the warning words it, with the reason's name).
fn layout_err(text: &str) -> String {
    match Database::parse(text) {
        Err(e) => e.to_string(),
        Ok(db) => {
            assert_eq!(
                db.skipped().len(),
                1,
                "one message left out: {:?}",
                db.skipped()
            );
            let s = &db.skipped()[0];
            // (A second message of one name leaves the first in place.)
            assert!(
                db.by_name(&s.message).is_none()
                    || s.reason == statedrive_can::database::SkipReason::DuplicateName
            );
            format!("{s} ({})", s.reason.name())
        }
    }
}

#[test]
fn unsupported_dbcs_are_refused_naming_message_and_signal() {
    let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
    let cases = [
        (
            "BO_ 1 FD: 10 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n",
            "message FD: 10 bytes is not a CAN length (0 to 8) or a CAN FD one",
        ),
        (
            "BO_ 1 FD: 65 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n",
            "(length)",
        ),
        (
            "BO_ 1 M: 2 A\n SG_ WIDE : 8|16@1+ (1,0) [0|0] \"\" A\n",
            "signal WIDE: bits 8|16@1 fall outside",
        ),
        (
            "BO_ 1 M: 2 A\n SG_ MOT : 0|16@0+ (1,0) [0|0] \"\" A\n",
            "signal MOT: bits 0|16@0 fall outside",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ Z : 0|0@1+ (1,0) [0|0] \"\" A\n",
            "signal Z: 0 bits",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ F : 0|8@1+ (0,0) [0|0] \"\" A\n",
            "signal F: factor 0",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ MSG_CHECKSUM : 3|20@1+ (1,0) [0|0] \"\" A\n",
            "signal MSG_CHECKSUM: a checksum must be unsigned and at most 16 bits (checksum)",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ A_COUNTER : 0|12@1+ (1,0) [0|0] \"\" A\n",
            "signal A_COUNTER: a counter must be unsigned and at most 8 bits (counter)",
        ),
        (
            "BO_ 4095 M: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n",
            "standard ID 0xfff exceeds 11 bits",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\nBO_ 1 N: 8 A\n SG_ Y : 0|8@1+ (1,0) [0|0] \"\" A\n",
            "message N: ID 0x1 is defined twice (first by M) (duplicate_id)",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ F : 0|16@1- (1,0) [0|0] \"\" A\n\nSIG_VALTYPE_ 1 F : 1;\n",
            "signal F: a float signal must be 32 bits",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ A M : 0|4@1+ (1,0) [0|0] \"\" A\n SG_ B M : 4|4@1+ (1,0) [0|0] \"\" A\n SG_ C m1 : 8|4@1+ (1,0) [0|0] \"\" A\n",
            "signal C: the message has several multiplexors (A, B) and no SG_MUL_VAL_ says which one this signal is under (multiplexing)",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ MUX M : 0|4@1+ (1,0) [0|0] \"\" A\n SG_ X : 4|4@1+ (1,0) [0|0] \"\" A\n SG_ P m1 : 8|8@1+ (1,0) [0|0] \"\" A\n\nSG_MUL_VAL_ 1 P X 1-1;\n",
            "signal P: its switch X is not a multiplexor (M or mNM) (multiplexing)",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ S1 m1M : 0|4@1+ (1,0) [0|0] \"\" A\n SG_ S2 m1M : 4|4@1+ (1,0) [0|0] \"\" A\n\nSG_MUL_VAL_ 1 S1 S2 1-1;\nSG_MUL_VAL_ 1 S2 S1 1-1;\n",
            "its multiplexors form a cycle (multiplexing)",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ X : 0|8@1+ (1,0 [0|0] \"\" A\n",
            "DBC does not parse",
        ),
    ];
    for (body, want) in cases {
        let e = layout_err(&format!("{head}{body}"));
        assert!(e.contains(want), "expected {want:?}, got {e:?}");
    }
}

#[test]
fn cycle_times_honour_the_attribute_range_and_the_runtimes_bounds() {
    let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n\
                BO_ 416 SPEED: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\n";
    let with = |def: &str, attrs: &str| format!("{head}{def}\n{attrs}\n");
    let declared = "BA_DEF_ BO_ \"GenMsgCycleTime\" INT 0 65535;";
    let undeclared = "BA_DEF_ BO_ \"GenMsgCycleTime\" INT 0 0;";
    // Accepted: inside both ranges; 0 is "not given" (the default cycle).
    let db = Database::parse(&with(declared, "BA_ \"GenMsgCycleTime\" BO_ 416 20;")).unwrap();
    assert_eq!(db.messages()[0].cycle_time_ms, Some(20));
    let db = Database::parse(&with(declared, "BA_ \"GenMsgCycleTime\" BO_ 416 0;")).unwrap();
    assert_eq!(db.messages()[0].cycle_time_ms, None);
    let db = Database::parse(&with(
        declared,
        "BA_DEF_DEF_ \"GenMsgCycleTime\" 50;\nBA_ \"GenMsgCycleTime\" BO_ 416 0;",
    ))
    .unwrap();
    assert_eq!(db.messages()[0].cycle_time_ms, Some(50));
    for (text, want) in [
        // Outside the BA_DEF_ range: message, attribute, value and range named.
        (
            with(declared, "BA_ \"GenMsgCycleTime\" BO_ 416 70000;"),
            "message SPEED: GenMsgCycleTime 70000 is outside the attribute's declared range [0, 65535]",
        ),
        (
            with(declared, "BA_DEF_DEF_ \"GenMsgCycleTime\" 70000;"),
            "attribute GenMsgCycleTime: default (BA_DEF_DEF_): GenMsgCycleTime 70000 is outside the attribute's declared range [0, 65535]",
        ),
        (
            with(declared, "BA_ \"GenMsgCycleTime\" BO_ 416 -5;"),
            "outside the attribute's declared range [0, 65535]",
        ),
        // Without a declared range, the runtime's own bounds.
        (
            with(undeclared, "BA_ \"GenMsgCycleTime\" BO_ 416 4294967295;"),
            "message SPEED: GenMsgCycleTime 4294967295 ms is outside the cycle times the runtime supports, 1..=10000 ms",
        ),
        (
            with(declared, "BA_ \"GenMsgCycleTime\" BO_ 416 20000;"),
            "GenMsgCycleTime 20000 ms is outside the cycle times the runtime supports, 1..=10000 ms",
        ),
        (
            with(undeclared, "BA_ \"GenMsgCycleTime\" BO_ 416 12.5;"),
            "GenMsgCycleTime 12.5 ms is outside",
        ),
        (
            with(undeclared, "BA_ \"GenMsgCycleTime\" BO_ 416 \"fast\";"),
            "GenMsgCycleTime \"fast\" is not a number",
        ),
        (
            with(
                undeclared,
                "BA_ \"GenMsgCycleTime\" BO_ 416 10;\nBA_ \"GenMsgCycleTime\" BO_ 416 20;",
            ),
            "message SPEED: GenMsgCycleTime is given twice",
        ),
    ] {
        let e = layout_err(&text);
        assert!(e.contains(want), "expected {want:?}, got {e:?}");
    }
}

#[test]
fn overlapping_and_duplicate_signals_and_messages_are_refused() {
    let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
    for (body, want) in [
        (
            "BO_ 1 M: 8 A\n SG_ SPEED : 16|16@1+ (1,0) [0|0] \"\" A\n SG_ X : 20|4@1+ (1,0) [0|0] \"\" A\n",
            "message M, signal X: its bits overlap signal SPEED (payload bit 20, byte 2 bit 4)",
        ),
        (
            // Motorola 7|16 covers bytes 0 and 1; Intel 8|1 is byte 1 bit 0.
            "BO_ 1 M: 8 A\n SG_ MOT : 7|16@0+ (1,0) [0|0] \"\" A\n SG_ BIT : 8|1@1+ (1,0) [0|0] \"\" A\n",
            "signal BIT: its bits overlap signal MOT",
        ),
        (
            // A multiplexed signal overlapping a plain one is present with it.
            "BO_ 1 M: 8 A\n SG_ MUX M : 0|4@1+ (1,0) [0|0] \"\" A\n SG_ P m0 : 2|4@1+ (1,0) [0|0] \"\" A\n",
            "signal P: its bits overlap signal MUX",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ MUX M : 0|4@1+ (1,0) [0|0] \"\" A\n SG_ A m1 : 8|8@1+ (1,0) [0|0] \"\" A\n SG_ B m1 : 12|8@1+ (1,0) [0|0] \"\" A\n",
            "signal B: its bits overlap signal A",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n SG_ X : 8|8@1+ (1,0) [0|0] \"\" A\n",
            "message M, signal X: defined twice in the message",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\nBO_ 2 M: 8 A\n SG_ Y : 0|8@1+ (1,0) [0|0] \"\" A\n",
            "message M: the name is used twice (IDs 0x1 and 0x2)",
        ),
        (
            "BO_ 1 M: 8 A\n SG_ P m0 : 8|8@1+ (1,0) [0|0] \"\" A\n",
            "signal P: multiplexed, but the message has no multiplexor",
        ),
        (
            // Independent multiplexors, each with its own signals: pages of
            // different switches can be present together, so they may not overlap.
            "BO_ 1 M: 8 A\n SG_ A M : 0|4@1+ (1,0) [0|0] \"\" A\n SG_ B M : 4|4@1+ (1,0) [0|0] \"\" A\n \
             SG_ PA m1 : 8|8@1+ (1,0) [0|0] \"\" A\n SG_ PB m1 : 12|8@1+ (1,0) [0|0] \"\" A\n\n\
             SG_MUL_VAL_ 1 PA A 1-1;\nSG_MUL_VAL_ 1 PB B 1-1;\n",
            "signal PB: its bits overlap signal PA",
        ),
    ] {
        let e = layout_err(&format!("{head}{body}"));
        assert!(e.contains(want), "expected {want:?}, got {e:?}");
    }
    // Signals of different pages may share bits (the hard-case DBC's MUXED).
    let db = hard();
    let (_, muxed) = db.by_name("MUXED").unwrap();
    assert!(muxed.multiplexor.is_some());
    // Standard and extended IDs are different messages.
    let two = format!(
        "{head}BO_ 1 S: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\nBO_ 2147483649 E: 8 A\n SG_ Y : 0|8@1+ (1,0) [0|0] \"\" A\n"
    );
    assert_eq!(Database::parse(&two).unwrap().messages().len(), 2);
}

#[test]
fn a_dbc_text_over_the_limit_is_refused_before_parsing() {
    use statedrive_can::database::MAX_DBC_BYTES;
    let big = " ".repeat(MAX_DBC_BYTES + 1);
    assert_eq!(
        Database::parse(&big),
        Err(DbcError::TooLarge {
            bytes: MAX_DBC_BYTES + 1,
            limit: MAX_DBC_BYTES
        })
    );
    assert!(
        layout_err(&big)
            .to_string()
            .contains("more than the limit of 16777216 bytes")
    );
}

#[test]
fn floats_clamp_to_their_range_and_report_it_never_infinity() {
    let db = hard();
    let (_, m) = db.by_name("FLOATS").unwrap();
    let (f32s, f32m) = (
        m.signal_index("F32").unwrap(),
        m.signal_index("F32M").unwrap(),
    );
    let mut data = [0u8; 8];
    for (i, value, clamp, back) in [
        (f32s, 1e300, Clamp::High, f64::from(f32::MAX)),
        (f32s, -1e300, Clamp::Low, -f64::from(f32::MAX)),
        (f32s, 1e39, Clamp::High, f64::from(f32::MAX)),
        (f32s, 3.5, Clamp::None, 3.5),
        // factor 2, offset 1: the raw float is (v - 1) / 2.
        (f32m, 1e300, Clamp::High, f64::from(f32::MAX) * 2.0 + 1.0),
    ] {
        assert_eq!(m.encode_signal(&mut data, i, value), Ok(clamp), "{value}");
        let got = m.decode_signal(i, &data).unwrap().unwrap();
        assert!(got.is_finite(), "{value} encoded as {got}");
        assert_eq!(got, back, "{value}");
    }
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        assert_eq!(
            m.encode_signal(&mut data, f32s, bad),
            Err(CodecError::NonFinite)
        );
    }
    // A double whose raw value overflows (a tiny factor) clamps too.
    let text = include_str!("../tests_hard_cases.dbc")
        .replace("SG_ F64 : 0|64@1- (1,0)", "SG_ F64 : 0|64@1- (1e-300,0)");
    let db = Database::parse(&text).unwrap();
    let (_, m) = db.by_name("DOUBLE").unwrap();
    let mut data = [0u8; 8];
    assert_eq!(m.encode_signal(&mut data, 0, 1e300), Ok(Clamp::High));
    assert!(m.decode_signal(0, &data).unwrap().unwrap().is_finite());
    // A DBC range clamps first, as for integers.
    let text = include_str!("../tests_hard_cases.dbc").replace(
        "SG_ F32 : 0|32@1- (1,0) [0|0]",
        "SG_ F32 : 0|32@1- (1,0) [-5|5]",
    );
    let db = Database::parse(&text).unwrap();
    let (_, m) = db.by_name("FLOATS").unwrap();
    let mut data = [0u8; 8];
    assert_eq!(m.encode_signal(&mut data, 0, 1e300), Ok(Clamp::High));
    assert_eq!(m.decode_signal(0, &data).unwrap(), Some(5.0));
}

/// A physical value on the signal's raw grid, drawn from the raw range.
fn on_grid(msg: &MessageLayout, sig: usize, unit: f64) -> f64 {
    let s = &msg.signals[sig];
    let (lo, hi) = s.raw_range();
    let (lo, hi) = (lo.max(-(2f64.powi(52))), hi.min(2f64.powi(52)));
    let raw = (lo + unit * (hi - lo)).round();
    raw * s.factor + s.offset
}

proptest! {
    #[test]
    fn encode_then_decode_is_within_one_step(pick in any::<prop::sample::Index>(), unit in 0.0f64..=1.0, db_pick in any::<bool>()) {
        let db = if db_pick { statedrive() } else { hard() };
        let signals = all_signals(&db);
        let (m, s) = signals[pick.index(signals.len())];
        let msg = &db.messages()[m];
        let sig = &msg.signals[s];
        let value = match sig.kind {
            ValueKind::Float32 => f64::from((unit * 2000.0 - 1000.0) as f32) * sig.factor + sig.offset,
            ValueKind::Float64 => (unit * 2e6 - 1e6) * sig.factor + sig.offset,
            _ => on_grid(msg, s, unit),
        };
        let value = if sig.has_range() { value.clamp(sig.min, sig.max) } else { value };
        let mut data = vec![0u8; usize::from(msg.dlc)];
        // Select the signal's page when it is multiplexed (every switch up its chain).
        msg.select(s, &mut data).unwrap();
        let clamp = msg.encode_signal(&mut data, s, value).unwrap();
        prop_assert_eq!(clamp, Clamp::None);
        let got = msg.decode_signal(s, &data).unwrap().unwrap();
        let tol = match sig.kind {
            ValueKind::Float32 => (value.abs() * 1e-6).max(1e-6) * sig.factor.abs(),
            ValueKind::Float64 => value.abs() * 1e-12 + 1e-12,
            _ => sig.resolution() * (1.0 + 1e-9) + value.abs() * 1e-12,
        };
        prop_assert!((got - value).abs() <= tol, "{}.{}: {} -> {}", msg.name, sig.name, value, got);
    }

    #[test]
    fn raw_bits_round_trip_and_leave_other_bits_alone(pick in any::<prop::sample::Index>(), bits in any::<u64>(), noise in any::<[u8; 8]>()) {
        let db = hard();
        let signals = all_signals(&db);
        let (m, s) = signals[pick.index(signals.len())];
        let msg = &db.messages()[m];
        let sig = &msg.signals[s];
        let n = usize::from(msg.dlc);
        let mask = if sig.size == 64 { u64::MAX } else { (1u64 << sig.size) - 1 };
        let mut data = noise[..n].to_vec();
        let before = data.clone();
        sig.put_raw(&mut data, bits & mask);
        prop_assert_eq!(sig.raw(&data), bits & mask);
        let positions: Vec<usize> = sig.bit_positions(n).unwrap().collect();
        for pos in 0..n * 8 {
            if !positions.contains(&pos) {
                prop_assert_eq!((data[pos / 8] >> (pos % 8)) & 1, (before[pos / 8] >> (pos % 8)) & 1);
            }
        }
    }

    #[test]
    fn decoding_any_payload_never_panics(id in 0u32..0x800, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
        let db = statedrive();
        if let Some((_, m)) = db.by_id(id, false) {
            let mut out = [None; 16];
            let _ = m.decode(&data, &mut out);
            let _ = e2e::checksum(m, &e2e::Protection::default_for(m), &data);
        }
    }
}

#[test]
fn a_message_the_codec_cannot_honour_is_left_out_not_the_file() {
    let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
    let text = format!(
        "{head}BO_ 1 GOOD: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 2 BAD: 8 A\n SG_ Y : 60|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 3221225472 VECTOR__INDEPENDENT_SIG_MSG: 0 Vector__XXX\n SG_ LOOSE : 0|8@1+ (1,0) [0|0] \"\" Vector__XXX\n\
         BO_ 3 ALSO_GOOD: 8 A\n SG_ Z : 0|8@1+ (1,0) [0|0] \"\" A\n"
    );
    let db = Database::parse(&text).unwrap();
    let names: Vec<&str> = db.messages().iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names, ["GOOD", "ALSO_GOOD"]);
    let skipped: Vec<(&str, &str)> = db
        .skipped()
        .iter()
        .map(|s| (s.message.as_str(), s.reason.name()))
        .collect();
    assert_eq!(
        skipped,
        [
            ("BAD", "signal_outside"),
            ("VECTOR__INDEPENDENT_SIG_MSG", "pseudo_message")
        ]
    );
    assert_eq!(
        db.skipped_named("BAD").unwrap().to_string(),
        "message BAD, signal Y: bits 60|8@1 fall outside the 8-byte message"
    );
}

#[test]
fn windows_1252_and_latin_1_dbcs_load() {
    // CANdb++ writes comments and units in Windows-1252: "°C" and "Größe".
    let mut bytes = b"VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\nBO_ 1 TEMP: 8 A\n SG_ T : 0|8@1+ (1,-40) [-40|215] \"".to_vec();
    bytes.extend_from_slice(&[0xB0, b'C']);
    bytes.extend_from_slice(b"\" A\n\nCM_ SG_ 1 T \"Gr");
    bytes.extend_from_slice(&[0xF6, 0xDF]);
    bytes.extend_from_slice(b"e \x80\";\n");
    assert!(std::str::from_utf8(&bytes).is_err());
    let db = Database::parse_bytes(&bytes).unwrap();
    assert_eq!(db.messages()[0].signals[0].unit, "°C");
    // UTF-8 is read as UTF-8 (with or without a byte-order mark).
    let utf8 = String::from_utf8_lossy(&bytes).replace('\u{fffd}', "°");
    let mut bom = "\u{feff}".as_bytes().to_vec();
    bom.extend_from_slice(utf8.as_bytes());
    assert_eq!(
        Database::parse_bytes(&bom).unwrap().messages()[0].signals[0].unit,
        "°C"
    );
}

#[test]
fn can_fd_lengths_and_the_dbcs_fd_attributes() {
    let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
    let text = format!(
        "{head}BO_ 80 LKAS: 16 A\n SG_ CHECKSUM : 0|16@1+ (1,0) [0|65535] \"\" A\n SG_ FAR : 120|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 81 SHORT_FD: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 82 BIG: 64 A\n SG_ LAST : 504|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 83 CLASSIC: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\n\
         BA_DEF_ BO_ \"VFrameFormat\" ENUM \"StandardCAN\",\"ExtendedCAN\",\"reserved\",\"J1939PG\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"StandardCAN_FD\",\"ExtendedCAN_FD\";\n\
         BA_DEF_ BO_ \"CANFD_BRS\" ENUM \"0\",\"1\";\n\
         BA_DEF_DEF_ \"VFrameFormat\" \"StandardCAN\";\n\
         BA_DEF_DEF_ \"CANFD_BRS\" \"1\";\n\
         BA_ \"VFrameFormat\" BO_ 81 14;\n\
         BA_ \"CANFD_BRS\" BO_ 82 0;\n"
    );
    let db = Database::parse(&text).unwrap();
    assert!(db.skipped().is_empty(), "{:?}", db.skipped());
    let shape = |name: &str| {
        let m = db.by_name(name).unwrap().1;
        (m.dlc, m.fd, m.brs)
    };
    assert_eq!(shape("LKAS"), (16, true, true));
    assert_eq!(shape("SHORT_FD"), (8, true, true));
    assert_eq!(shape("BIG"), (64, true, false));
    assert_eq!(shape("CLASSIC"), (8, false, false));
    // A 16-bit checksum is a checksum; the last byte of 64 decodes.
    let (_, big) = db.by_name("BIG").unwrap();
    let mut data = [0u8; 64];
    data[63] = 0xA5;
    assert_eq!(big.decode_signal(0, &data).unwrap(), Some(165.0));
    let frame = statedrive_can::frame::CanFrame::for_message(big, &data).unwrap();
    assert_eq!(
        (frame.fd, frame.flags, frame.payload().len()),
        (true, 0, 64)
    );
    assert!(db.by_name("LKAS").unwrap().1.checksum.is_some());
}

#[test]
fn frame_format_attributes_the_id_contradicts_are_kept_and_noted() {
    let head = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n";
    // 2147483748 = 100 with the extended flag (bit 31).
    let text = format!(
        "{head}BO_ 81 EXT_FD_ON_11: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 2147483748 STD_ON_29: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 83 CLASSIC_BRS: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 84 FD_BRS_2: 16 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 85 FINE: 16 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\
         BO_ 2147483749 FINE_EXT: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n\n\
         BA_DEF_ BO_ \"VFrameFormat\" ENUM \"StandardCAN\",\"ExtendedCAN\",\"reserved\",\"J1939PG\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"StandardCAN_FD\",\"ExtendedCAN_FD\";\n\
         BA_DEF_ BO_ \"CANFD_BRS\" STRING ;\n\
         BA_DEF_DEF_ \"VFrameFormat\" \"StandardCAN\";\n\
         BA_ \"VFrameFormat\" BO_ 81 15;\n\
         BA_ \"VFrameFormat\" BO_ 2147483748 0;\n\
         BA_ \"CANFD_BRS\" BO_ 83 \"1\";\n\
         BA_ \"CANFD_BRS\" BO_ 84 \"2\";\n\
         BA_ \"VFrameFormat\" BO_ 85 14;\n\
         BA_ \"CANFD_BRS\" BO_ 85 \"1\";\n\
         BA_ \"VFrameFormat\" BO_ 2147483749 1;\n"
    );
    let db = Database::parse(&text).unwrap();
    assert!(db.skipped().is_empty(), "{:?}", db.skipped());
    // Every message loads as its ID and length say.
    let shape = |name: &str| {
        let m = db.by_name(name).unwrap().1;
        (m.extended, m.fd, m.brs)
    };
    assert_eq!(shape("EXT_FD_ON_11"), (false, true, true));
    assert_eq!(shape("STD_ON_29"), (true, false, false));
    assert_eq!(shape("CLASSIC_BRS"), (false, false, false));
    assert_eq!(shape("FD_BRS_2"), (false, true, false));
    assert_eq!(shape("FINE"), (false, true, true));
    let notes: Vec<String> = db.notes().iter().map(ToString::to_string).collect();
    assert_eq!(
        notes,
        [
            "message EXT_FD_ON_11: VFrameFormat ExtendedCAN_FD on the 11-bit ID 0x51: sent and read as a standard frame (the ID decides)",
            "message STD_ON_29: VFrameFormat StandardCAN on the 29-bit ID 0x64: sent and read as an extended frame (the ID decides)",
            "message CLASSIC_BRS: CANFD_BRS 1 on a classic CAN frame: ignored (bit rate switching is CAN FD's)",
            "message FD_BRS_2: CANFD_BRS 2 is neither 0 nor 1: sent without bit rate switching",
        ]
    );
}

#[test]
fn extended_multiplexing_cascades_and_ranges() {
    // ROOT selects page 1 (SUB, a switch itself) or pages 2-3 (WIDE); SUB
    // selects LEAF for raw 0-1 or 5, and OTHER for 7; LEAF and OTHER and
    // WIDE share bits, never present together.
    let text = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n\
        BO_ 100 EXT: 8 A\n \
        SG_ ROOT M : 0|4@1+ (1,0) [0|0] \"\" A\n \
        SG_ SUB m1M : 4|4@1+ (1,0) [0|0] \"\" A\n \
        SG_ LEAF m0 : 8|16@1+ (1,0) [0|0] \"\" A\n \
        SG_ OTHER m7 : 8|8@1+ (1,0) [0|0] \"\" A\n \
        SG_ WIDE m2 : 4|20@1+ (1,0) [0|0] \"\" A\n \
        SG_ ALWAYS : 56|8@1+ (1,0) [0|0] \"\" A\n\n\
        SG_MUL_VAL_ 100 SUB ROOT 1-1;\n\
        SG_MUL_VAL_ 100 LEAF SUB 0-1, 5-5;\n\
        SG_MUL_VAL_ 100 OTHER SUB 7-7;\n\
        SG_MUL_VAL_ 100 WIDE ROOT 2-3;\n";
    let db = Database::parse(text).unwrap();
    assert!(db.skipped().is_empty(), "{:?}", db.skipped());
    let (_, m) = db.by_name("EXT").unwrap();
    let idx = |n: &str| m.signal_index(n).unwrap();
    let present = |root: u64, sub: u64| -> Vec<&str> {
        let mut data = [0u8; 8];
        m.signals[idx("ROOT")].put_raw(&mut data, root);
        if root == 1 {
            m.signals[idx("SUB")].put_raw(&mut data, sub);
        }
        let mut out = [None; 6];
        m.decode(&data, &mut out).unwrap();
        m.signals
            .iter()
            .zip(out)
            .filter(|(_, v)| v.is_some())
            .map(|(s, _)| s.name.as_str())
            .collect()
    };
    assert_eq!(present(1, 0), ["ROOT", "SUB", "LEAF", "ALWAYS"]);
    assert_eq!(present(1, 1), ["ROOT", "SUB", "LEAF", "ALWAYS"]);
    assert_eq!(present(1, 5), ["ROOT", "SUB", "LEAF", "ALWAYS"]);
    assert_eq!(present(1, 3), ["ROOT", "SUB", "ALWAYS"]);
    assert_eq!(present(1, 7), ["ROOT", "SUB", "OTHER", "ALWAYS"]);
    assert_eq!(present(2, 0), ["ROOT", "WIDE", "ALWAYS"]);
    assert_eq!(present(3, 0), ["ROOT", "WIDE", "ALWAYS"]);
    assert_eq!(present(0, 0), ["ROOT", "ALWAYS"]);
    // LEAF is absent when SUB holds 0 but ROOT does not select SUB.
    let mut data = [0u8; 8];
    m.signals[idx("ROOT")].put_raw(&mut data, 2);
    assert!(!m.is_present(idx("LEAF"), &data));
    // Selecting a signal's page sets every switch up its chain.
    let mut data = [0u8; 8];
    m.select(idx("LEAF"), &mut data).unwrap();
    m.encode_signal(&mut data, idx("LEAF"), 4242.0).unwrap();
    assert_eq!(m.decode_signal(idx("LEAF"), &data).unwrap(), Some(4242.0));
    assert_eq!(m.decode_signal(idx("ROOT"), &data).unwrap(), Some(1.0));
    assert_eq!(m.decode_signal(idx("SUB"), &data).unwrap(), Some(0.0));
    assert_eq!(m.decode_signal(idx("WIDE"), &data).unwrap(), None);
}

#[test]
fn the_fd_variant_of_statedrive_dbc_is_it_with_two_messages_fd() {
    let fd = include_str!("../statedrive_fd.dbc");
    let base = include_str!("../statedrive.dbc");
    assert!(
        fd.starts_with(base.trim_end()),
        "statedrive_fd.dbc must begin with statedrive.dbc unchanged"
    );
    let a = Database::parse(base).unwrap();
    let b = Database::parse(fd).unwrap();
    assert_eq!(a.messages().len(), b.messages().len());
    for (x, y) in a.messages().iter().zip(b.messages()) {
        let want_fd = matches!(x.name.as_str(), "VEHICLE_SPEED" | "DRIVE_COMMAND");
        assert_eq!((y.fd, y.brs), (want_fd, want_fd), "{}", x.name);
        assert_eq!((x.id, x.dlc, &x.signals), (y.id, y.dlc, &y.signals));
    }
}
