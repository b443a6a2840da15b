//! The vectorised decoder against a naive bit-by-bit reference on generated layouts and payloads.

use std::sync::Arc;

use arrow::array::{ArrayRef, BinaryArray, TimestampNanosecondArray, UInt8Array, UInt32Array};
use arrow::record_batch::RecordBatch;
use dashflow::can::dbc::{Database, Endian, MessageLayout, Mux, RawKind, SignalLayout};
use dashflow::can::{decode, frame_view, frames_schema};
use proptest::prelude::*;

/// Reads a signal one bit at a time, walking the DBC bit numbering directly.
fn naive_raw(s: &SignalLayout, payload: &[u8]) -> Option<u64> {
    let bit = |pos: u32| -> Option<u64> {
        let byte = *payload.get((pos / 8) as usize)?;
        Some(((byte >> (pos % 8)) & 1) as u64)
    };
    let mut raw = 0u64;
    match s.endian {
        Endian::Little => {
            for i in 0..s.size {
                raw |= bit(s.start_bit + i)? << i;
            }
        }
        Endian::Big => {
            // Motorola: start at the MSB, move towards bit 0 of the byte, then to bit 7 of the next.
            let mut pos = s.start_bit;
            for _ in 0..s.size {
                raw = (raw << 1) | bit(pos)?;
                pos = if pos.is_multiple_of(8) { pos + 15 } else { pos - 1 };
            }
        }
    }
    Some(raw)
}

fn naive_value(s: &SignalLayout, payload: &[u8]) -> Option<f64> {
    let raw = naive_raw(s, payload)?;
    let x = match s.kind {
        RawKind::Unsigned => raw as f64,
        RawKind::Signed => {
            let v = if s.size < 64 && raw >> (s.size - 1) & 1 == 1 {
                (raw as i128 - (1i128 << s.size)) as i64
            } else {
                raw as i64
            };
            v as f64
        }
        RawKind::Float32 => f32::from_bits(raw as u32) as f64,
        RawKind::Float64 => f64::from_bits(raw),
    };
    Some(x * s.factor + s.offset)
}

fn layout() -> impl Strategy<Value = (SignalLayout, usize)> {
    (1u32..=64, any::<bool>(), 0u8..3, 1usize..=64, any::<u32>(), -3i32..3, -1000i32..1000).prop_filter_map(
        "fits",
        |(size, big, kind, len, pick, fexp, off)| {
            let bits = 8 * len as u32;
            if size > bits {
                return None;
            }
            let lo = pick % (bits - size + 1);
            let start_bit = if big { (lo / 8) * 8 + (7 - lo % 8) } else { lo };
            let kind = match kind {
                0 => RawKind::Unsigned,
                1 => RawKind::Signed,
                _ if size == 32 => RawKind::Float32,
                _ if size == 64 => RawKind::Float64,
                _ => RawKind::Signed,
            };
            let s = SignalLayout {
                name: "S".into(),
                start_bit,
                size,
                endian: if big { Endian::Big } else { Endian::Little },
                kind,
                factor: 10f64.powi(fexp) * 0.7,
                offset: off as f64 * 0.25,
                unit: String::new(),
                mux: Mux::Plain,
            };
            s.check().ok()?;
            Some((s, len))
        },
    )
}

fn frames(payloads: &[Vec<u8>], id: u32) -> RecordBatch {
    let n = payloads.len();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(TimestampNanosecondArray::from((0..n as i64).collect::<Vec<_>>()).with_timezone("UTC")),
        Arc::new(UInt8Array::from(vec![0u8; n])),
        Arc::new(UInt32Array::from(vec![id; n])),
        Arc::new(BinaryArray::from_iter_values(payloads.iter())),
    ];
    RecordBatch::try_new(frames_schema(), cols).unwrap()
}

fn same(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn vectorised_equals_bit_by_bit((sig, len) in layout(), seed in any::<u64>(), nframes in 1usize..40) {
        // Payloads of the DBC length, and some shorter (the decoder must not read past them).
        let mut rng = seed;
        let mut next = || { rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17; rng };
        let payloads: Vec<Vec<u8>> = (0..nframes)
            .map(|i| {
                let l = if i % 5 == 4 { (next() as usize) % (len + 1) } else { len };
                (0..l).map(|_| next() as u8).collect()
            })
            .collect();
        let msg = MessageLayout { id: 0x123, extended: false, name: "M".into(), size: len, signals: vec![sig.clone()], switch: None };
        let db = Database::from_messages(vec![msg]);
        let batch = frames(&payloads, 0x123);
        let view = frame_view(&batch);
        let decoded = decode::decode_all(&db, &view, None);
        prop_assert_eq!(decoded.len(), 1);
        let col = &decoded[0].signals[0];
        for (i, p) in payloads.iter().enumerate() {
            match naive_value(&sig, p) {
                Some(want) => {
                    prop_assert!(col.is_valid(i), "frame {} should decode", i);
                    prop_assert!(same(col.values[i], want), "frame {}: {} != {} for {:?} payload {:02x?}", i, col.values[i], want, sig, p);
                }
                None => prop_assert!(!col.is_valid(i), "frame {} is too short for {:?}", i, sig),
            }
        }
    }
}

/// Multiplexed signals decode only under their switch value, CAN-FD payloads past 8 bytes
/// decode, and frames shorter than the DBC length keep the signals they do carry.
#[test]
fn multiplexing_fd_and_short_frames() {
    let sig = |name: &str, start, size, endian, mux| SignalLayout {
        name: name.into(),
        start_bit: start,
        size,
        endian,
        kind: RawKind::Unsigned,
        factor: 1.0,
        offset: 0.0,
        unit: String::new(),
        mux,
    };
    let msg = MessageLayout {
        id: 0x18FF_0001,
        extended: true,
        name: "FD".into(),
        size: 64,
        signals: vec![
            sig("PAGE", 0, 8, Endian::Little, Mux::Switch),
            sig("A", 8, 16, Endian::Little, Mux::When(0)),
            sig("B", 8, 16, Endian::Little, Mux::When(1)),
            sig("TAIL", 496, 16, Endian::Little, Mux::Plain),
        ],
        switch: Some(0),
    };
    let db = Database::from_messages(vec![msg]);
    let mut p0 = vec![0u8; 64];
    p0[1] = 0x34;
    p0[2] = 0x12;
    p0[62] = 0xCD;
    p0[63] = 0xAB;
    let p1 = vec![1u8, 0x78, 0x56];
    let batch = frames(&[p0, p1], 0x18FF_0001);
    let view = frame_view(&batch);
    let d = decode::decode_all(&db, &view, None);
    let s = &d[0].signals;
    assert_eq!((s[1].valid.clone(), s[1].values[0]), (Some(vec![true, false]), 0x1234 as f64));
    assert_eq!((s[2].valid.clone(), s[2].values[1]), (Some(vec![false, true]), 0x5678 as f64));
    assert_eq!((s[3].valid.clone(), s[3].values[0]), (Some(vec![true, false]), 0xABCD as f64));
    // The switch itself is in every frame: no validity vector at all.
    assert_eq!(s[0].valid, None);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1000))]

    /// Encoding then decoding gives the value back within half a quantisation step (for values
    /// in range), and leaves the other bits of the payload alone.
    #[test]
    fn encode_then_decode_round_trips((sig, len) in layout(), seed in any::<u64>(), x in 0.0f64..1.0) {
        prop_assume!(matches!(sig.kind, RawKind::Unsigned | RawKind::Signed));
        let mut rng = seed;
        let mut payload: Vec<u8> = (0..len).map(|_| { rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1); (rng >> 56) as u8 }).collect();
        let before = payload.clone();
        let (lo, hi) = match sig.kind {
            RawKind::Unsigned => (0.0, ((1u128 << sig.size) - 1) as f64),
            _ => (-((1u128 << (sig.size - 1)) as f64), ((1u128 << (sig.size - 1)) - 1) as f64),
        };
        // A value inside the representable range, away from the f64 precision limit.
        let raw = (lo + (hi - lo) * x).round().clamp(-9.0e15, 9.0e15);
        let value = raw * sig.factor + sig.offset;
        dashflow::can::encode::put(&sig, value, &mut payload);
        let back = naive_value(&sig, &payload).unwrap();
        prop_assert!((back - value).abs() <= sig.factor.abs() * 0.5 + value.abs() * 1e-12, "{} vs {} for {:?}", back, value, sig);
        // Bits outside the signal are untouched: clear the signal in both and compare.
        let mut a = before.clone();
        let mut b = payload.clone();
        dashflow::can::encode::put_raw(&sig, 0, &mut a);
        dashflow::can::encode::put_raw(&sig, 0, &mut b);
        prop_assert_eq!(a, b);
    }
}
