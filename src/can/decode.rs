//! Vectorised signal decoding: frames are grouped by message id, their payloads laid out in one
//! padded buffer, and each signal is extracted over the whole column with one shift and mask per
//! frame, never through per-frame maps.

use super::dbc::{Database, Endian, MessageLayout, Mux, RawKind, SignalLayout, big_endian_linear};

/// Column views of a batch of frames (see [`super::frames_schema`]).
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    /// Frame times, ns since the epoch.
    pub time_ns: &'a [i64],
    /// Bus numbers.
    pub bus: &'a [u8],
    /// Frame ids.
    pub id: &'a [u32],
    /// Payload offsets into `data` (len = frames + 1).
    pub offsets: &'a [i32],
    /// Concatenated payload bytes.
    pub data: &'a [u8],
}

impl FrameView<'_> {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.id.len()
    }
    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.id.is_empty()
    }
    /// Payload of frame `i`.
    #[inline]
    pub fn payload(&self, i: usize) -> &[u8] {
        &self.data[self.offsets[i] as usize..self.offsets[i + 1] as usize]
    }
}

/// The decoded values of one signal over a message's frames.
#[derive(Debug, Clone, Default)]
pub struct SignalColumn {
    /// Physical values (`raw * factor + offset`); meaningless where not valid.
    pub values: Vec<f64>,
    /// Whether each frame carries the signal (long enough, multiplexor matching); `None` when
    /// every frame does, the common case, which then costs nothing.
    pub valid: Option<Vec<bool>>,
}

impl SignalColumn {
    /// Whether frame `k` carries the signal.
    #[inline]
    pub fn is_valid(&self, k: usize) -> bool {
        self.valid.as_ref().is_none_or(|v| v[k])
    }

    /// Number of frames that carry the signal.
    pub fn count(&self) -> usize {
        self.valid.as_ref().map_or(self.values.len(), |v| v.iter().filter(|x| **x).count())
    }
}

/// All signals of one message decoded over the frames that carry it.
#[derive(Debug, Clone)]
pub struct MessageColumns {
    /// Index of the message in the database.
    pub message: usize,
    /// Row indices (into the frame batch) of this message's frames, ascending.
    pub rows: Vec<u32>,
    /// One column per signal, in DBC order.
    pub signals: Vec<SignalColumn>,
}

const WINDOW: usize = 16;

/// Row indices of each known message in the batch, optionally restricted to some buses.
pub fn group_by_message(db: &Database, frames: &FrameView<'_>, buses: Option<&[u8]>) -> Vec<(usize, Vec<u32>)> {
    let mut rows: Vec<Vec<u32>> = vec![Vec::new(); db.messages.len()];
    for (r, (&id, bus)) in frames.id.iter().zip(frames.bus).enumerate() {
        let m = db.index_of_raw(id);
        if m != u32::MAX && buses.is_none_or(|b| b.contains(bus)) {
            rows[m as usize].push(r as u32);
        }
    }
    rows.into_iter().enumerate().filter(|(_, r)| !r.is_empty()).collect()
}

/// Decodes every signal of `message` for the given frame rows.
pub fn decode_message(msg: &MessageLayout, message: usize, frames: &FrameView<'_>, rows: Vec<u32>) -> MessageColumns {
    let n = rows.len();
    let max_b0 = msg.signals.iter().map(|s| s.byte_span().0).max().unwrap_or(0);
    let (mut max_len, mut min_len) = (0usize, usize::MAX);
    let mut lens = Vec::with_capacity(n);
    for &r in &rows {
        let l = frames.payload(r as usize).len();
        max_len = max_len.max(l);
        min_len = min_len.min(l);
        lens.push(l as u8);
    }
    let classic = max_len <= 8 && msg.signals.iter().all(|s| s.byte_span().1 < 8);
    let payloads = if classic {
        // Classic CAN: one 64-bit word per frame (zero-padded), in both byte orders the
        // message's signals use; every signal is then one shift and mask over a word column.
        let word = |r: &u32| {
            let p = frames.payload(*r as usize);
            // Full 8-byte frames (nearly all) without a variable-length copy.
            <[u8; 8]>::try_from(p).unwrap_or_else(|_| {
                let mut w = [0u8; 8];
                w[..p.len()].copy_from_slice(p);
                w
            })
        };
        let has = |e: Endian| msg.signals.iter().any(|s| s.endian == e);
        Payloads::Words {
            be: if has(Endian::Big) { rows.iter().map(|r| u64::from_be_bytes(word(r))).collect() } else { Vec::new() },
            le: if has(Endian::Little) {
                rows.iter().map(|r| u64::from_le_bytes(word(r))).collect()
            } else {
                Vec::new()
            },
        }
    } else {
        let stride = max_len.max(max_b0 + WINDOW);
        let mut buf = vec![0u8; stride * n];
        for (k, &r) in rows.iter().enumerate() {
            let p = frames.payload(r as usize);
            buf[k * stride..k * stride + p.len()].copy_from_slice(p);
        }
        Payloads::Padded { buf, stride }
    };
    let mut cols: Vec<SignalColumn> = Vec::with_capacity(msg.signals.len());
    let mut raws: Vec<u64> = vec![0; n];
    let k = msg.signals.len();
    let mut presence =
        Presence { msg, payloads: &payloads, lens: &lens, min_len, memo: vec![None; k], raws: vec![None; k] };
    for (i, s) in msg.signals.iter().enumerate() {
        let valid = presence.of(i);
        let values = match word_column(s, &payloads) {
            // Classic frames: extraction and scaling in one pass over the words.
            Some((words, shift, mask)) => physical_iter(s, words.iter().map(|&w| (w >> shift) & mask)),
            None => {
                extract_raw(s, &payloads, &mut raws);
                physical_iter(s, raws.iter().copied())
            }
        };
        cols.push(SignalColumn { values, valid });
    }
    MessageColumns { message, rows, signals: cols }
}

/// Which frames carry each signal of a message: long enough, and, for a multiplexed signal,
/// its switch present with a matching value (recursively, for cascaded switches). `None` means
/// every frame. Computed once per signal.
struct Presence<'a> {
    msg: &'a MessageLayout,
    payloads: &'a Payloads,
    lens: &'a [u8],
    min_len: usize,
    memo: Vec<Option<Option<Vec<bool>>>>,
    /// The raw values of the switches, extracted once each however many signals they control.
    raws: Vec<Option<Vec<u64>>>,
}

impl Presence<'_> {
    fn of(&mut self, i: usize) -> Option<Vec<bool>> {
        if let Some(v) = &self.memo[i] {
            return v.clone();
        }
        // Guards against a circle the loader did not break: absent while being worked out.
        self.memo[i] = Some(Some(vec![false; self.lens.len()]));
        let s = &self.msg.signals[i];
        let need = s.byte_span().1 + 1;
        let long_enough = |k: usize| self.lens[k] as usize >= need;
        let under = |this: &mut Self, sw: usize, hit: &dyn Fn(u64) -> bool| -> Option<Vec<bool>> {
            this.of(sw);
            if this.raws[sw].is_none() {
                let mut raw = vec![0u64; this.lens.len()];
                extract_raw(&this.msg.signals[sw], this.payloads, &mut raw);
                this.raws[sw] = Some(raw);
            }
            let (parent, raw) = (this.memo[sw].as_ref().and_then(|p| p.as_ref()), this.raws[sw].as_deref()?);
            Some((0..raw.len()).map(|k| long_enough(k) && parent.is_none_or(|p| p[k]) && hit(raw[k])).collect())
        };
        let v = match (&s.mux, self.msg.switch) {
            (Mux::When(v), Some(sw)) => under(self, sw, &|x| x == *v),
            (Mux::When(_), None) => Some(vec![false; self.lens.len()]),
            (Mux::Under { switch, ranges }, _) if *switch != i => {
                let ranges = ranges.clone();
                under(self, *switch, &|x| ranges.iter().any(|&(a, b)| a <= x && x <= b))
            }
            (Mux::Under { .. }, _) => Some(vec![false; self.lens.len()]),
            _ if self.min_len >= need => None,
            _ => Some((0..self.lens.len()).map(long_enough).collect()),
        };
        self.memo[i] = Some(v.clone());
        v
    }
}

/// A message's payloads laid out for extraction.
enum Payloads {
    /// Classic frames (at most 8 bytes): one word per frame, big- and/or little-endian.
    Words { be: Vec<u64>, le: Vec<u64> },
    /// CAN-FD: zero-padded payloads at a fixed stride, read through 16-byte windows.
    Padded { buf: Vec<u8>, stride: usize },
}

/// Extracts the raw (unscaled, not sign-extended) bits of `s` from every payload.
#[inline]
fn extract_raw(s: &SignalLayout, payloads: &Payloads, out: &mut [u64]) {
    let (b0, _) = s.byte_span();
    let mask128: u128 = if s.size == 64 { u64::MAX as u128 } else { (1u128 << s.size) - 1 };
    let mask = mask128 as u64;
    match (payloads, s.endian) {
        (Payloads::Words { le, .. }, Endian::Little) => {
            let shift = s.start_bit;
            for (o, &w) in out.iter_mut().zip(le) {
                *o = (w >> shift) & mask;
            }
        }
        (Payloads::Words { be, .. }, Endian::Big) => {
            // Bit 0 of the linear numbering is the word's most significant bit.
            let lsb = big_endian_linear(s.start_bit) + s.size - 1;
            let shift = 63 - lsb;
            for (o, &w) in out.iter_mut().zip(be) {
                *o = (w >> shift) & mask;
            }
        }
        (Payloads::Padded { buf, stride }, Endian::Little) => {
            let shift = s.start_bit as usize - 8 * b0;
            for (o, chunk) in out.iter_mut().zip(buf.chunks_exact(*stride)) {
                let w = u128::from_le_bytes(chunk[b0..b0 + WINDOW].try_into().expect("window"));
                *o = ((w >> shift) & mask128) as u64;
            }
        }
        (Payloads::Padded { buf, stride }, Endian::Big) => {
            let lsb = big_endian_linear(s.start_bit) as usize + s.size as usize - 1;
            let shift = 127 - (lsb - 8 * b0);
            for (o, chunk) in out.iter_mut().zip(buf.chunks_exact(*stride)) {
                let w = u128::from_be_bytes(chunk[b0..b0 + WINDOW].try_into().expect("window"));
                *o = ((w >> shift) & mask128) as u64;
            }
        }
    }
}

/// Raw bits to physical values.
#[inline]
fn physical_iter(s: &SignalLayout, raws: impl ExactSizeIterator<Item = u64>) -> Vec<f64> {
    let (f, o) = (s.factor, s.offset);
    match s.kind {
        RawKind::Unsigned => raws.map(|r| r as f64 * f + o).collect(),
        RawKind::Signed => {
            let sh = 64 - s.size;
            raws.map(|r| (((r << sh) as i64) >> sh) as f64 * f + o).collect()
        }
        RawKind::Float32 => raws.map(|r| f32::from_bits(r as u32) as f64 * f + o).collect(),
        RawKind::Float64 => raws.map(|r| f64::from_bits(r) * f + o).collect(),
    }
}

/// For classic frames: the word column a signal reads, its shift and its mask.
#[inline]
fn word_column<'a>(s: &SignalLayout, payloads: &'a Payloads) -> Option<(&'a [u64], u32, u64)> {
    let mask = if s.size == 64 { u64::MAX } else { (1u64 << s.size) - 1 };
    match (payloads, s.endian) {
        (Payloads::Words { le, .. }, Endian::Little) => Some((le, s.start_bit, mask)),
        (Payloads::Words { be, .. }, Endian::Big) => {
            Some((be, 63 - (big_endian_linear(s.start_bit) + s.size - 1), mask))
        }
        _ => None,
    }
}

/// Decodes every known message of a frame batch.
pub fn decode_all(db: &Database, frames: &FrameView<'_>, buses: Option<&[u8]>) -> Vec<MessageColumns> {
    group_by_message(db, frames, buses)
        .into_iter()
        .map(|(m, rows)| decode_message(&db.messages[m], m, frames, rows))
        .collect()
}
