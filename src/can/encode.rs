//! Signal encoding, the inverse of [`super::decode`]: physical values to raw bits in a payload,
//! for generated drives and tests.

use super::dbc::{Endian, RawKind, SignalLayout, big_endian_linear};

/// The raw integer a physical value encodes to: `round((value - offset) / factor)`, clamped to
/// the signal's range (two's complement bits for signed signals).
pub fn raw_for(s: &SignalLayout, value: f64) -> u64 {
    let mask = if s.size == 64 { u64::MAX } else { (1u64 << s.size) - 1 };
    match s.kind {
        RawKind::Float32 => (((value - s.offset) / s.factor) as f32).to_bits() as u64,
        RawKind::Float64 => ((value - s.offset) / s.factor).to_bits(),
        RawKind::Unsigned => {
            let r = ((value - s.offset) / s.factor).round();
            (r.clamp(0.0, mask as f64) as u64) & mask
        }
        RawKind::Signed => {
            let r = ((value - s.offset) / s.factor).round();
            let (lo, hi) = if s.size == 64 {
                (i64::MIN as f64, i64::MAX as f64)
            } else {
                (-((1i64 << (s.size - 1)) as f64), ((1i64 << (s.size - 1)) - 1) as f64)
            };
            (r.clamp(lo, hi) as i64 as u64) & mask
        }
    }
}

/// Writes `raw` (the low `size` bits) into `payload` at the signal's position, leaving other
/// bits as they are. The payload must hold the signal's bytes.
pub fn put_raw(s: &SignalLayout, raw: u64, payload: &mut [u8]) {
    let mask: u128 = if s.size == 64 { u64::MAX as u128 } else { (1u128 << s.size) - 1 };
    let (b0, b1) = s.byte_span();
    let mut window = [0u8; 16];
    let n = (b1 - b0 + 1).min(16);
    window[..n].copy_from_slice(&payload[b0..b0 + n]);
    let shift = match s.endian {
        Endian::Little => s.start_bit as usize - 8 * b0,
        Endian::Big => 127 - (big_endian_linear(s.start_bit) as usize + s.size as usize - 1 - 8 * b0),
    };
    let w = match s.endian {
        Endian::Little => u128::from_le_bytes(window),
        Endian::Big => u128::from_be_bytes(window),
    };
    let w = (w & !(mask << shift)) | (((raw as u128) & mask) << shift);
    let bytes = match s.endian {
        Endian::Little => w.to_le_bytes(),
        Endian::Big => w.to_be_bytes(),
    };
    payload[b0..b0 + n].copy_from_slice(&bytes[..n]);
}

/// Encodes a physical value into `payload`.
pub fn put(s: &SignalLayout, value: f64, payload: &mut [u8]) {
    put_raw(s, raw_for(s, value), payload);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::dbc::Mux;

    #[test]
    fn rav4_speed_and_rel_speed_layouts() {
        let sig = |start_bit, size, kind, factor| SignalLayout {
            name: "S".into(),
            start_bit,
            size,
            endian: Endian::Big,
            kind,
            factor,
            offset: 0.0,
            unit: String::new(),
            mux: Mux::Plain,
        };
        let mut p = [0u8; 8];
        put(&sig(47, 16, RawKind::Unsigned, 0.01), 123.45, &mut p);
        assert_eq!(p, [0, 0, 0, 0, 0, 0x30, 0x39, 0]);
        // REL_SPEED 47|12@0- (0.01785): -1.6 m/s is raw -90 = 0xFA6 in 12 bits.
        let mut p = [0u8; 7];
        put(&sig(47, 12, RawKind::Signed, 0.01785), -1.6, &mut p);
        assert_eq!((p[5], p[6] >> 4), (0xFA, 0x6));
    }
}
