//! CAN log readers: libpanda/strym CSV (with or without the `Buffer` column) and candump `-l`
//! logs, classic and CAN-FD. Both stream the file in bounded batches of frames; malformed lines
//! are skipped, counted and the first few reported by line number.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, BinaryArray, TimestampNanosecondArray, UInt8Array, UInt32Array};
use arrow::buffer::{OffsetBuffer, ScalarBuffer};
use arrow::record_batch::RecordBatch;

use super::frames_schema;

/// How many bad line numbers a report keeps.
pub const KEEP_BAD_LINES: usize = 5;

/// Log formats the readers understand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Detect from the first line.
    Auto,
    /// libpanda / strym CSV.
    StrymCsv,
    /// candump `-l` log.
    Candump,
}

/// Errors that make a whole file unreadable.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadError {
    /// I/O failure.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not a CAN log in any format the readers know.
    #[error("{path}: not a CAN log ({why})")]
    NotACanLog {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        why: String,
    },
}

impl ReadError {
    /// Short machine-readable reason code.
    pub fn code(&self) -> crate::stage::Reason {
        match self {
            ReadError::Io { .. } => crate::stage::Reason::IoError,
            ReadError::NotACanLog { .. } => crate::stage::Reason::NotACanLog,
        }
    }
}

/// Why a line was skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BadLine {
    /// Not the header's number of columns.
    ColumnCount,
    /// Time is not a decimal number of seconds.
    Time,
    /// Bus, id or length is not a number in range.
    Number,
    /// Payload is not hex, or longer than 64 bytes.
    Payload,
    /// Payload longer than the line's length field.
    LongerThanLength,
    /// Payload shorter than the line's length field (and not repaired).
    ShorterThanLength,
    /// Not `(time) iface id#data`.
    Syntax,
    /// The file's last line has no line end: the file was cut off while it was written.
    CutOff,
}

impl BadLine {
    /// Short text for reports.
    pub fn as_str(self) -> &'static str {
        match self {
            BadLine::ColumnCount => "wrong column count",
            BadLine::Time => "unparsable time",
            BadLine::Number => "bad bus/id/length",
            BadLine::Payload => "non-hex payload",
            BadLine::LongerThanLength => "payload longer than its length field",
            BadLine::ShorterThanLength => "payload shorter than its length field",
            BadLine::Syntax => "not a candump frame",
            BadLine::CutOff => "last line cut off (no line end)",
        }
    }
}

/// What a reader saw in one file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReadReport {
    /// The file.
    pub path: PathBuf,
    /// Lines read (excluding the header).
    pub lines: u64,
    /// Frames produced.
    pub frames: u64,
    /// Lines skipped as malformed.
    pub bad_lines: u64,
    /// The first few skipped lines: (1-based line number, reason).
    pub first_bad: Vec<(u64, &'static str)>,
    /// Lines whose payload was shorter than their length field, left-padded with zeros (with
    /// `pad_short_payloads`).
    pub repaired_lines: u64,
}

impl ReadReport {
    fn bad(&mut self, line: u64, why: BadLine) {
        self.bad_lines += 1;
        if self.first_bad.len() < KEEP_BAD_LINES {
            self.first_bad.push((line, why.as_str()));
        }
    }

    /// One-line description of the skipped lines, e.g. `3 malformed lines (line 7: non-hex payload, ...)`.
    pub fn bad_summary(&self) -> String {
        let first: Vec<String> = self.first_bad.iter().map(|(l, w)| format!("line {l}: {w}")).collect();
        let more = if self.bad_lines > self.first_bad.len() as u64 { ", ..." } else { "" };
        format!("{} malformed lines skipped ({}{more})", self.bad_lines, first.join(", "))
    }
}

/// Accumulates frames into Arrow columns.
#[derive(Default)]
struct FrameBuilder {
    time: Vec<i64>,
    bus: Vec<u8>,
    id: Vec<u32>,
    offsets: Vec<i32>,
    data: Vec<u8>,
}

impl FrameBuilder {
    fn with_capacity(n: usize) -> Self {
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0);
        Self {
            time: Vec::with_capacity(n),
            bus: Vec::with_capacity(n),
            id: Vec::with_capacity(n),
            offsets,
            data: Vec::with_capacity(n * 8),
        }
    }
    fn len(&self) -> usize {
        self.id.len()
    }
    fn finish(&mut self) -> RecordBatch {
        let cap = self.len().max(1024);
        let b = std::mem::replace(self, FrameBuilder::with_capacity(cap));
        let offsets = OffsetBuffer::new(ScalarBuffer::from(b.offsets));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(TimestampNanosecondArray::from(b.time).with_timezone("UTC")),
            Arc::new(UInt8Array::from(b.bus)),
            Arc::new(UInt32Array::from(b.id)),
            Arc::new(BinaryArray::new(offsets, b.data.into(), None)),
        ];
        RecordBatch::try_new(frames_schema(), cols).expect("frames schema")
    }
}

/// Streams a CAN log file as batches of frames (schema [`frames_schema`]).
pub struct LogReader {
    path: PathBuf,
    input: Box<dyn Read + Send>,
    /// Read buffer: `buf[pos..len]` is unparsed input.
    buf: Vec<u8>,
    pos: usize,
    len: usize,
    eof: bool,
    format: Parsed,
    batch_rows: usize,
    line_no: u64,
    builder: FrameBuilder,
    report: ReadReport,
    done: bool,
    pad_short: bool,
    ifaces: Vec<Vec<u8>>,
}

const CHUNK: usize = 1 << 18;

#[derive(Debug, Clone, Copy)]
enum Parsed {
    Strym([Col; 8], usize),
    Candump,
}

impl LogReader {
    /// Opens `path`, detecting or checking its format from the first line.
    pub fn open(path: &Path, format: LogFormat, batch_rows: usize) -> Result<Self, ReadError> {
        // Hashed as it is read: the manifest records the bytes this run decoded.
        let file = crate::run::commit::HashingReader::open(path)
            .map_err(|source| ReadError::Io { path: path.into(), source })?;
        Self::from_reader(path, Box::new(file), format, batch_rows)
    }

    /// Reads a log from any byte stream; `path` names it in reports.
    // long: the format sniffed from the first bytes and each format's reader set up with its
    // header rules; the arms share the sniffed prefix.
    pub fn from_reader(
        path: &Path,
        input: Box<dyn Read + Send>,
        format: LogFormat,
        batch_rows: usize,
    ) -> Result<Self, ReadError> {
        let mut r = Self {
            path: path.into(),
            input,
            buf: vec![0; CHUNK],
            pos: 0,
            len: 0,
            eof: false,
            format: Parsed::Candump,
            batch_rows: batch_rows.max(1),
            line_no: 0,
            builder: FrameBuilder::with_capacity(batch_rows.clamp(1, 1 << 16)),
            report: ReadReport { path: path.into(), ..Default::default() },
            done: false,
            pad_short: false,
            ifaces: Vec::new(),
        };
        r.fill()?;
        let head = &r.buf[..r.len];
        let not = |why: String| ReadError::NotACanLog { path: path.into(), why };
        if head.is_empty() {
            return Err(not("the file is empty".into()));
        }
        if head.iter().take(4096).any(|&b| b == 0) {
            return Err(not("binary content".into()));
        }
        let first_end = memchr::memchr(b'\n', head).unwrap_or(head.len());
        let first = String::from_utf8_lossy(&head[..first_end]).trim().to_string();
        let shown: String = first.chars().take(60).collect();
        let detected = if first.starts_with('(') {
            Parsed::Candump
        } else {
            let names: Vec<&str> = first.split(',').map(str::trim).collect();
            let find = |n: &str| names.iter().position(|c| c.eq_ignore_ascii_case(n));
            match (find("Time"), find("Bus"), find("MessageID"), find("Message")) {
                (Some(time), Some(bus), Some(id), Some(msg)) => {
                    let len = find("MessageLength");
                    if names.len() > 8 {
                        return Err(not(format!("a strym CSV has at most 8 columns; `{shown}` has {}", names.len())));
                    }
                    let mut cols = [Col::Skip; 8];
                    for (k, c) in cols.iter_mut().enumerate().take(names.len()) {
                        *c = match k {
                            _ if k == time => Col::Time,
                            _ if k == bus => Col::Bus,
                            _ if k == id => Col::Id,
                            _ if k == msg => Col::Msg,
                            _ if Some(k) == len => Col::Len,
                            _ => Col::Skip,
                        };
                    }
                    Parsed::Strym(cols, names.len())
                }
                _ => {
                    return Err(not(format!(
                        "first line `{shown}` is neither a strym CSV header (Time,Bus,MessageID,Message,MessageLength) nor a candump frame"
                    )));
                }
            }
        };
        match (format, detected) {
            (LogFormat::StrymCsv, Parsed::Candump) => {
                return Err(not("expected strym CSV, found a candump log".into()));
            }
            (LogFormat::Candump, Parsed::Strym(..)) => {
                return Err(not("expected a candump log, found a CSV header".into()));
            }
            _ => {}
        }
        r.format = detected;
        if let Parsed::Strym(..) = detected {
            r.pos = (first_end + 1).min(r.len);
            r.line_no = 1;
        }
        Ok(r)
    }

    /// Left-pads a CSV payload shorter than its length field with zero bytes (an export that
    /// wrote payloads as numbers drops their leading zeros), counting each in
    /// `repaired_lines`, instead of skipping the line as malformed.
    pub fn pad_short_payloads(mut self, yes: bool) -> Self {
        self.pad_short = yes;
        self
    }

    /// The report so far (complete once the iterator is exhausted).
    pub fn report(&self) -> &ReadReport {
        &self.report
    }

    /// The format of the file (as detected, or as given).
    pub fn format(&self) -> LogFormat {
        match self.format {
            Parsed::Strym(..) => LogFormat::StrymCsv,
            Parsed::Candump => LogFormat::Candump,
        }
    }

    /// The file being read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Moves unparsed bytes to the front and reads more; grows the buffer for very long lines.
    fn fill(&mut self) -> Result<(), ReadError> {
        self.buf.copy_within(self.pos..self.len, 0);
        self.len -= self.pos;
        self.pos = 0;
        if self.len == self.buf.len() {
            self.buf.resize(self.buf.len() * 2, 0);
        }
        while !self.eof && self.len < self.buf.len() {
            match self.input.read(&mut self.buf[self.len..]) {
                Ok(0) => self.eof = true,
                Ok(n) => {
                    self.len += n;
                    if self.len >= CHUNK / 2 {
                        break;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => return Err(ReadError::Io { path: self.path.clone(), source }),
            }
        }
        Ok(())
    }

    /// The next line as a range of `buf`, without its line ending, and whether it had one.
    #[inline]
    fn next_line(&mut self) -> Result<Option<(usize, usize, bool)>, ReadError> {
        loop {
            if let Some(i) = memchr::memchr(b'\n', &self.buf[self.pos..self.len]) {
                let (s, e) = (self.pos, self.pos + i);
                self.pos = e + 1;
                return Ok(Some((s, e, true)));
            }
            if self.eof {
                if self.pos < self.len {
                    let s = self.pos;
                    self.pos = self.len;
                    return Ok(Some((s, self.len, false)));
                }
                return Ok(None);
            }
            self.fill()?;
        }
    }

    /// Reads the next batch; `Ok(None)` at the end of the file.
    pub fn next_batch(&mut self) -> Result<Option<RecordBatch>, ReadError> {
        if self.done {
            return Ok(None);
        }
        let canonical = matches!(self.format, Parsed::Strym(c, 5) if c[..5] == CANONICAL);
        while self.builder.len() < self.batch_rows {
            if canonical {
                if self.len - self.pos < FAST_WINDOW && !self.eof {
                    self.fill()?;
                }
                // A tight loop over the buffer while lines are well formed, with counters in
                // registers; the first line it cannot take goes to the general parser below.
                let room = self.batch_rows - self.builder.len();
                let end = if self.eof { self.len } else { self.len - FAST_WINDOW.min(self.len) };
                let (mut pos, mut n) = (self.pos, 0u64);
                while pos < end.max(self.pos + 1) && (n as usize) < room {
                    match fast_strym(&self.buf[pos..self.len], &mut self.builder) {
                        Some(k) => {
                            pos += k;
                            n += 1;
                        }
                        None => break,
                    }
                }
                self.pos = pos;
                self.line_no += n;
                self.report.lines += n;
                self.report.frames += n;
                if n > 0 {
                    continue;
                }
            }
            let Some((s, mut e, terminated)) = self.next_line()? else {
                self.done = true;
                break;
            };
            self.line_no += 1;
            while e > s && matches!(self.buf[e - 1], b'\r' | b' ' | b'\t') {
                e -= 1;
            }
            if e == s {
                continue;
            }
            self.report.lines += 1;
            if !terminated {
                // Loggers end every line; a last line without an end was cut off mid-write (a
                // power cut), and may look like a valid, shorter frame: it is not trusted.
                self.report.bad(self.line_no, BadLine::CutOff);
                continue;
            }
            let l = &self.buf[s..e];
            let res = match self.format {
                Parsed::Strym(cols, n) => {
                    let repaired = self.pad_short.then_some(&mut self.report.repaired_lines);
                    parse_strym(l, &cols[..n], &mut self.builder, repaired)
                }
                Parsed::Candump => parse_candump(l, &mut self.ifaces, &mut self.builder),
            };
            match res {
                Ok(true) => self.report.frames += 1,
                Ok(false) => {}
                Err(why) => self.report.bad(self.line_no, why),
            }
        }
        if self.builder.len() == 0 {
            return Ok(None);
        }
        Ok(Some(self.builder.finish()))
    }
}

/// Parses decimal seconds (`1580765471.6766222`) to integer nanoseconds, exactly.
#[inline]
pub fn parse_seconds_ns(s: &[u8]) -> Option<i64> {
    let mut i = 0;
    let t = seconds_at(s, &mut i)?;
    (i == s.len()).then_some(t)
}

/// Decimal seconds at `line[*i..]` to nanoseconds: digits, optionally `.` and 1 to 18 more
/// (truncated to nanoseconds). The one time parser behind every log format.
#[inline]
fn seconds_at(line: &[u8], i: &mut usize) -> Option<i64> {
    let (secs, n) = digit_run(line, i);
    if n == 0 || n > 19 || secs > MAX_SECS {
        return None;
    }
    let mut ns = 0i64;
    if line.get(*i) == Some(&b'.') {
        *i += 1;
        let (frac, n) = digit_run(line, i);
        if n == 0 || n > 18 {
            return None;
        }
        ns = if n <= 9 { frac as i64 * POW10[9 - n] } else { (frac / 10u64.pow((n - 9) as u32)) as i64 };
    }
    Some(secs as i64 * 1_000_000_000 + ns)
}

/// Latest time a log may carry (year 2255): nanoseconds since the epoch must fit an i64.
const MAX_SECS: u64 = 9_000_000_000;

#[inline]
fn parse_uint(s: &[u8]) -> Option<u64> {
    let s = trim(s);
    if let Some(hex) = s.strip_prefix(b"0x").or_else(|| s.strip_prefix(b"0X")) {
        return parse_hex_u64(hex);
    }
    let mut i = 0;
    let v = digits(s, &mut i)?;
    (i == s.len()).then_some(v)
}

#[inline]
fn parse_hex_u64(s: &[u8]) -> Option<u64> {
    if s.is_empty() || s.len() > 16 {
        return None;
    }
    let mut v = 0u64;
    for &b in s {
        v = (v << 4) | hex_val(b)? as u64;
    }
    Some(v)
}

#[inline]
fn hex_val(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

#[inline]
fn trim(mut s: &[u8]) -> &[u8] {
    while let [b' ' | b'\t', rest @ ..] = s {
        s = rest;
    }
    while let [rest @ .., b' ' | b'\t'] = s {
        s = rest;
    }
    s
}

/// Nibble values of hex digits; 0x10 marks a byte that is not one.
const HEX: [u8; 256] = {
    let mut t = [0x10u8; 256];
    let mut i = 0;
    while i < 10 {
        t[b'0' as usize + i] = i as u8;
        i += 1;
    }
    let mut i = 0;
    while i < 6 {
        t[b'a' as usize + i] = 10 + i as u8;
        t[b'A' as usize + i] = 10 + i as u8;
        i += 1;
    }
    t
};

/// Per byte of `x` (all below 0x80): 0x80 where the byte is in `lo..=hi`, else 0.
#[inline(always)]
fn bytes_in_range(x: u64, lo: u8, hi: u8) -> u64 {
    const ONES: u64 = 0x0101_0101_0101_0101;
    let ge = x.wrapping_add(ONES * (0x80 - lo) as u64);
    let gt = x.wrapping_add(ONES * (0x7F - hi) as u64);
    ge & !gt & (ONES * 0x80)
}

/// Eight hex characters (little-endian word) to four bytes, or `None` if any is not hex. SWAR:
/// classify all eight at once, then fold nibble pairs into bytes.
#[inline(always)]
fn hex8(w: u64) -> Option<u32> {
    const ONES: u64 = 0x0101_0101_0101_0101;
    if w & (ONES * 0x80) != 0 {
        return None;
    }
    let digit = bytes_in_range(w, b'0', b'9');
    let alpha = bytes_in_range(w | (ONES * 0x20), b'a', b'f');
    if digit | alpha != ONES * 0x80 {
        return None;
    }
    let nib = (w & (ONES * 0x0F)) + (alpha >> 7) * 9;
    let t = ((nib & 0x000F_000F_000F_000F) << 4) | ((nib & 0x0F00_0F00_0F00_0F00) >> 8);
    let t = (t | (t >> 8)) & 0x0000_FFFF_0000_FFFF;
    Some((t | (t >> 16)) as u32)
}

/// Sixteen hex characters to eight bytes.
#[inline(always)]
fn hex16(s: &[u8]) -> Option<[u8; 8]> {
    let a = hex8(u64::from_le_bytes(s[..8].try_into().ok()?))?;
    let b = hex8(u64::from_le_bytes(s[8..16].try_into().ok()?))?;
    let mut out = [0u8; 8];
    out[..4].copy_from_slice(&a.to_le_bytes());
    out[4..].copy_from_slice(&b.to_le_bytes());
    Some(out)
}

/// Appends hex bytes to `out`; `false` if not hex or too long.
#[inline]
fn push_hex(hex: &[u8], out: &mut Vec<u8>) -> bool {
    if hex.len() == 16 {
        return match hex16(hex) {
            Some(b) => {
                out.extend_from_slice(&b);
                true
            }
            None => false,
        };
    }
    if !hex.len().is_multiple_of(2) || hex.len() > 128 {
        return false;
    }
    let mut bytes = [0u8; 64];
    let n = hex.len() / 2;
    let mut bad = 0u8;
    for (o, p) in bytes[..n].iter_mut().zip(hex.chunks_exact(2)) {
        let (h, l) = (HEX[p[0] as usize], HEX[p[1] as usize]);
        bad |= h | l;
        *o = (h << 4) | (l & 0x0F);
    }
    if bad & 0x10 != 0 {
        return false;
    }
    // A fixed-size copy for classic frames compiles to one store instead of a memmove call.
    if n == 8 {
        out.extend_from_slice(&bytes[..8]);
    } else {
        out.extend_from_slice(&bytes[..n]);
    }
    true
}

const POW10: [i64; 10] = [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000, 100_000_000, 1_000_000_000];

/// The column order libpanda writes, which gets a fast path.
const CANONICAL: [Col; 5] = [Col::Time, Col::Bus, Col::Id, Col::Msg, Col::Len];

/// Bytes kept in the buffer ahead of the fast path, longer than any well-formed line.
const FAST_WINDOW: usize = 256;

/// A small unsigned number (up to `max_digits`) followed by `sep`.
#[inline(always)]
fn small_uint(s: &[u8], i: &mut usize, max_digits: usize, sep: u8) -> Option<u64> {
    let start = *i;
    let v = digits(s, i)?;
    if *i - start > max_digits || s.get(*i) != Some(&sep) {
        return None;
    }
    *i += 1;
    Some(v)
}

/// Fast path for a well-formed line in libpanda's own column order
/// (`1580765471.6766222,0,37,00000fff2000005b,8\n`). Returns the bytes consumed, newline
/// included, after appending the frame; `None` (having appended nothing) sends the line to the
/// general parser, which accepts and rejects exactly what this accepts and more.
#[inline]
fn fast_strym(s: &[u8], b: &mut FrameBuilder) -> Option<usize> {
    if s.len() < 40 {
        return None;
    }
    let word = |at: usize| u64::from_le_bytes(s[at..at + 8].try_into().expect("8 bytes"));
    // Seconds: 8 digits, then up to 2 more (epoch seconds have 10 until 2286).
    let (hi, n1) = swar8(word(0));
    if n1 != 8 {
        return None;
    }
    let (lo, n2) = swar8(word(8));
    if n2 > 2 || s[8 + n2] != b'.' {
        return None;
    }
    let secs = hi * POW10U[n2] + lo;
    let mut i = 9 + n2;
    // Fraction: 1 to 8 digits in one window (9 go to the general parser).
    let (frac, nf) = swar8(word(i));
    if nf == 0 || nf == 8 || secs > MAX_SECS || s[i + nf] != b',' {
        return None;
    }
    i += nf + 1;
    let bus = small_uint(s, &mut i, 3, b',')?;
    // Ids have 1 to 4 digits, varying line to line: a loop would mispredict its exit, the SWAR
    // window does not branch on the count.
    let id = if i + 8 <= s.len() {
        let (v, n) = swar8(u64::from_le_bytes(s[i..i + 8].try_into().expect("8 bytes")));
        if n == 0 || n == 8 || s[i + n] != b',' {
            return None;
        }
        i += n + 1;
        v
    } else {
        small_uint(s, &mut i, 9, b',')?
    };
    let h0 = i;
    if s.get(h0 + 16) == Some(&b',') {
        // Classic 8-byte frames: no scan (a comma inside would fail the hex check below).
        i = h0 + 16;
    } else {
        while i < s.len() && s[i] != b',' && s[i] != b'\n' {
            i += 1;
        }
    }
    let hex = &s[h0..i];
    if s.get(i) != Some(&b',') {
        return None;
    }
    i += 1;
    // libpanda writes CRLF line ends.
    let len = if let Some(v) = small_uint(s, &mut i, 2, b'\r') {
        if s.get(i) != Some(&b'\n') {
            return None;
        }
        i += 1;
        v
    } else {
        small_uint(s, &mut i, 2, b'\n')?
    };
    if bus > 255 || id > 0x1FFF_FFFF || len > 64 || hex.len() as u64 != 2 * len {
        return None;
    }
    if hex.len() == 16 {
        b.data.extend_from_slice(&hex16(hex)?);
    } else if !push_hex(hex, &mut b.data) {
        return None;
    }
    b.time.push(secs as i64 * 1_000_000_000 + frac as i64 * POW10[9 - nf]);
    b.bus.push(bus as u8);
    b.id.push(id as u32);
    b.offsets.push(b.data.len() as i32);
    Some(i)
}

/// What a strym CSV column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Col {
    Time,
    Bus,
    Id,
    Msg,
    Len,
    Skip,
}

/// Up to 8 leading decimal digits of an 8-byte little-endian window: (value, digit count).
/// SWAR: all eight bytes are classified and combined with three multiplications.
#[inline(always)]
fn swar8(w: u64) -> (u64, usize) {
    let d = w.wrapping_sub(0x3030_3030_3030_3030);
    let non_digit = (d.wrapping_add(0x7676_7676_7676_7676) | d) & 0x8080_8080_8080_8080;
    let n = (non_digit.trailing_zeros() / 8) as usize;
    if n == 0 {
        return (0, 0);
    }
    // Left-align the n digits so the missing ones read as leading zeros.
    let mut v = if n == 8 { d } else { d << (8 * (8 - n)) };
    v = (v.wrapping_mul(10)).wrapping_add(v >> 8);
    v = ((v & 0x0000_00FF_0000_00FF).wrapping_mul(100 + (1_000_000 << 32))
        + ((v >> 16) & 0x0000_00FF_0000_00FF).wrapping_mul(1 + (10_000 << 32)))
        >> 32;
    (v, n)
}

/// A run of decimal digits at `line[*i..]`: (value, count), using 8-byte windows where the line
/// is long enough. Values of more than 19 digits are not meaningful (callers reject them).
#[inline(always)]
fn digit_run(line: &[u8], i: &mut usize) -> (u64, usize) {
    let start = *i;
    let mut v: u64 = 0;
    while *i + 8 <= line.len() {
        let w = u64::from_le_bytes(line[*i..*i + 8].try_into().expect("8 bytes"));
        let (x, n) = swar8(w);
        v = v.wrapping_mul(POW10U[n]).wrapping_add(x);
        *i += n;
        if n < 8 {
            return (v, *i - start);
        }
    }
    while let Some(&c) = line.get(*i) {
        let d = c.wrapping_sub(b'0');
        if d > 9 {
            break;
        }
        v = v.wrapping_mul(10).wrapping_add(d as u64);
        *i += 1;
    }
    (v, *i - start)
}

const POW10U: [u64; 9] = [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000, 100_000_000];

/// Parses unsigned decimal digits at `line[*i..]`; stops at the first non-digit. Scalar: bus,
/// id and length fields are a few digits, where a SWAR window costs more than it saves.
#[inline(always)]
fn digits(line: &[u8], i: &mut usize) -> Option<u64> {
    let start = *i;
    let mut v: u64 = 0;
    while let Some(&c) = line.get(*i) {
        let d = c.wrapping_sub(b'0');
        if d > 9 {
            break;
        }
        v = v.wrapping_mul(10).wrapping_add(d as u64);
        *i += 1;
    }
    (*i > start && *i - start <= 19).then_some(v)
}

/// Skips spaces, then requires a field end (`,` or end of line).
#[inline(always)]
fn field_end(line: &[u8], i: &mut usize) -> bool {
    while line.get(*i) == Some(&b' ') {
        *i += 1;
    }
    matches!(line.get(*i), None | Some(b','))
}

/// One pass over a strym CSV line, field by field, without splitting it first.
#[inline]
// long: one pass over the line's bytes, field by field, without splitting it first (the CSV
// reader's hot loop: 2.4 M lines per second); a call per field costs in that loop.
fn parse_strym_fields(
    line: &[u8],
    cols: &[Col],
    b: &mut FrameBuilder,
    repaired: Option<&mut u64>,
) -> Result<(), BadLine> {
    let mut i = 0;
    let (mut t, mut bus, mut id, mut len) = (0i64, 0u64, 0u64, None);
    let mut hex: &[u8] = &[];
    for (k, col) in cols.iter().enumerate() {
        if k > 0 {
            if line.get(i) != Some(&b',') {
                return Err(BadLine::ColumnCount);
            }
            i += 1;
        }
        while line.get(i) == Some(&b' ') {
            i += 1;
        }
        match col {
            Col::Time => {
                t = seconds_at(line, &mut i).filter(|_| field_end(line, &mut i)).ok_or(BadLine::Time)?;
            }
            Col::Bus | Col::Id | Col::Len => {
                let v = if line[i..].starts_with(b"0x") || line[i..].starts_with(b"0X") {
                    let start = i + 2;
                    i = start;
                    while line.get(i).is_some_and(|c| c.is_ascii_hexdigit()) {
                        i += 1;
                    }
                    parse_hex_u64(&line[start..i])
                } else {
                    digits(line, &mut i)
                };
                let v = v.filter(|_| field_end(line, &mut i)).ok_or(BadLine::Number)?;
                match col {
                    Col::Bus => bus = v,
                    Col::Id => id = v,
                    _ => len = Some(v),
                }
            }
            Col::Msg => {
                // A payload is at most 128 characters: a plain scan beats a memchr call.
                let start = i;
                while i < line.len() && line[i] != b',' {
                    i += 1;
                }
                hex = trim(&line[start..i]);
            }
            Col::Skip => i += memchr::memchr(b',', &line[i..]).unwrap_or(line.len() - i),
        }
    }
    if i != line.len() {
        return Err(BadLine::ColumnCount);
    }
    if bus > 255 || id > 0x1FFF_FFFF || len.is_some_and(|l| l > 64) {
        return Err(BadLine::Number);
    }
    if len.is_some_and(|l| hex.len() as u64 > 2 * l) {
        return Err(BadLine::LongerThanLength);
    }
    let padded;
    let hex = match (len, repaired) {
        (Some(l), None) if (hex.len() as u64) < 2 * l => return Err(BadLine::ShorterThanLength),
        // An export that wrote the payload as a number drops its leading zero bytes.
        (Some(l), Some(count)) if (hex.len() as u64) < 2 * l => {
            *count += 1;
            padded = [&vec![b'0'; 2 * l as usize - hex.len()][..], hex].concat();
            &padded[..]
        }
        _ => hex,
    };
    if !push_hex(hex, &mut b.data) {
        return Err(BadLine::Payload);
    }
    b.time.push(t);
    b.bus.push(bus as u8);
    b.id.push(id as u32);
    b.offsets.push(b.data.len() as i32);
    Ok(())
}

#[inline]
fn parse_strym(line: &[u8], cols: &[Col], b: &mut FrameBuilder, repaired: Option<&mut u64>) -> Result<bool, BadLine> {
    match parse_strym_fields(line, cols, b, repaired) {
        Ok(()) => Ok(true),
        // A line with the wrong number of fields says so, whatever field it failed in.
        Err(_) if memchr::memchr_iter(b',', line).count() + 1 != cols.len() => Err(BadLine::ColumnCount),
        Err(e) => Err(e),
    }
}

#[inline]
fn parse_candump(line: &[u8], ifaces: &mut Vec<Vec<u8>>, b: &mut FrameBuilder) -> Result<bool, BadLine> {
    let line = trim(line);
    let close = line.iter().position(|&c| c == b')').ok_or(BadLine::Syntax)?;
    if line.first() != Some(&b'(') {
        return Err(BadLine::Syntax);
    }
    let t = parse_seconds_ns(&line[1..close]).ok_or(BadLine::Time)?;
    let mut parts = line[close + 1..].split(|&c| c == b' ' || c == b'\t').filter(|p| !p.is_empty());
    let iface = parts.next().ok_or(BadLine::Syntax)?;
    let frame = parts.next().ok_or(BadLine::Syntax)?;
    let hash = frame.iter().position(|&c| c == b'#').ok_or(BadLine::Syntax)?;
    let id_hex = &frame[..hash];
    let id_v = parse_hex_u64(id_hex).ok_or(BadLine::Number)?;
    if id_v > 0x1FFF_FFFF {
        // Error frames carry CAN_ERR_FLAG (0x2000_0000): not data, not malformed.
        return Ok(false);
    }
    let rest = &frame[hash + 1..];
    let payload = if let Some(fd) = rest.strip_prefix(b"#") {
        // CAN-FD: one flags nibble, then the data.
        let (flags, data) = fd.split_first().ok_or(BadLine::Syntax)?;
        hex_val(*flags).ok_or(BadLine::Payload)?;
        data
    } else if rest.first() == Some(&b'R') {
        &[][..]
    } else {
        rest
    };
    if !push_hex(payload, &mut b.data) {
        return Err(BadLine::Payload);
    }
    let bus = interface_bus(iface, ifaces);
    b.time.push(t);
    b.bus.push(bus);
    b.id.push(id_v as u32);
    b.offsets.push(b.data.len() as i32);
    Ok(true)
}

/// `can0` -> 0, `vcan3` -> 3; interfaces without a number get numbers in order of appearance.
fn interface_bus(iface: &[u8], seen: &mut Vec<Vec<u8>>) -> u8 {
    let digits = iface.iter().rev().take_while(|c| c.is_ascii_digit()).count();
    if digits > 0
        && let Some(v) = parse_uint(&iface[iface.len() - digits..]).filter(|&v| v <= 255)
    {
        return v as u8;
    }
    if let Some(p) = seen.iter().position(|s| s == iface) {
        return p as u8;
    }
    seen.push(iface.to_vec());
    (seen.len() - 1) as u8
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::AsArray;
    use std::io::Write;

    fn read_all(text: &str) -> (Vec<RecordBatch>, ReadReport) {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(text.as_bytes()).unwrap();
        let mut r = LogReader::open(f.path(), LogFormat::Auto, 2).unwrap();
        let mut out = Vec::new();
        while let Some(b) = r.next_batch().unwrap() {
            out.push(b);
        }
        (out, r.report().clone())
    }

    #[test]
    fn seconds_are_exact() {
        assert_eq!(parse_seconds_ns(b"1580765471.6766222"), Some(1_580_765_471_676_622_200));
        assert_eq!(parse_seconds_ns(b"12"), Some(12_000_000_000));
        assert_eq!(parse_seconds_ns(b"1.5e3"), None);
    }

    #[test]
    fn a_last_line_cut_off_is_not_trusted() {
        // A power cut mid-payload leaves what would parse as a shorter frame.
        let (batches, rep) = read_all("(1.0) can0 0B4#0011223344556677\n(1.1) can0 0B4#001122");
        assert_eq!(batches.iter().map(|b| b.num_rows()).sum::<usize>(), 1);
        assert_eq!(rep.first_bad, vec![(2, "last line cut off (no line end)")]);
        let (batches, rep) =
            read_all("Time,Bus,MessageID,Message,MessageLength\r\n1.0,0,180,0011,2\r\n1.1,0,180,0011,2");
        assert_eq!((batches.iter().map(|b| b.num_rows()).sum::<usize>(), rep.bad_lines), (1, 1));
    }

    #[test]
    fn strym_bad_lines_are_skipped_and_counted() {
        let text = "Time,Bus,MessageID,Message,MessageLength\n\
                    1.0,0,180,00000000310ef7f2,8\n\
                    1.1,0,180,zz000000310ef7f2,8\n\
                    1.2,0,180,00000000310ef7f2\n\
                    x,0,180,00000000310ef7f2,8\n\
                    1.3,0,180,00000000310ef7f2aa,8\n\
                    1.4,1,36,0011,8\n";
        let (batches, rep) = read_all(text);
        let frames: usize = batches.iter().map(|b| b.num_rows()).sum();
        assert_eq!(frames, 1);
        assert_eq!(rep.bad_lines, 5);
        assert_eq!(
            rep.first_bad,
            vec![
                (3, "non-hex payload"),
                (4, "wrong column count"),
                (5, "unparsable time"),
                (6, "payload longer than its length field"),
                (7, "payload shorter than its length field")
            ]
        );
        // Repaired where asked: the leading zero bytes an export as a number dropped.
        let mut r = LogReader::from_reader(
            Path::new("t.csv"),
            Box::new(std::io::Cursor::new(text.as_bytes().to_vec())),
            LogFormat::Auto,
            100,
        )
        .unwrap()
        .pad_short_payloads(true);
        let mut all = Vec::new();
        while let Some(b) = r.next_batch().unwrap() {
            all.push(b);
        }
        assert_eq!((r.report().bad_lines, r.report().repaired_lines), (4, 1));
        let all = arrow::compute::concat_batches(&frames_schema(), &all).unwrap();
        assert_eq!(all.column(3).as_binary::<i32>().value(1), &[0, 0, 0, 0, 0, 0, 0x00, 0x11]);
        assert_eq!(all.column(2).as_primitive::<arrow::datatypes::UInt32Type>().values(), &[180, 36]);
    }

    #[test]
    fn candump_classic_and_fd() {
        let text = "(1580765471.675426) can0 2C1#0011223344556677\n\
                    (1580765471.675500) can1 12345678##1AABB\n\
                    (1580765471.675600) vcan2 123#R\n\
                    (1580765471.675700) can0 2C1#00112\n";
        let (batches, rep) = read_all(text);
        assert_eq!(rep.frames, 3);
        assert_eq!(rep.first_bad, vec![(4, "non-hex payload")]);
        let b = arrow::compute::concat_batches(&frames_schema(), &batches).unwrap();
        assert_eq!(b.column(2).as_primitive::<arrow::datatypes::UInt32Type>().values(), &[0x2C1, 0x1234_5678, 0x123]);
        assert_eq!(b.column(1).as_primitive::<arrow::datatypes::UInt8Type>().values(), &[0, 1, 2]);
        assert_eq!(b.column(3).as_binary::<i32>().value(1), &[0xAA, 0xBB]);
    }

    /// SWAR hex decoding equals the table decoder for every byte value at every position.
    #[test]
    fn hex16_equals_table_decoding() {
        let good = *b"00112233aAbBcCfF";
        for pos in 0..16 {
            for c in 0..=255u8 {
                let mut s = good;
                s[pos] = c;
                let table: Option<Vec<u8>> = s.chunks(2).map(|p| Some(hex_val(p[0])? << 4 | hex_val(p[1])?)).collect();
                assert_eq!(hex16(&s).map(|b| b.to_vec()), table, "{pos} {c:#x}");
            }
        }
    }

    /// The fast path and the general parser agree on every line: mutations of a good line
    /// (each byte replaced, dropped or doubled) either both fail or give the same frame.
    #[test]
    fn fast_path_agrees_with_general_parser() {
        let good = b"1580765471.6766222,0,37,00000fff2000005b,8";
        let mut variants: Vec<Vec<u8>> =
            vec![good.to_vec(), b"12.5,255,2047,,0".to_vec(), b"1.123456789,1,1,ab,1".to_vec()];
        for i in 0..good.len() {
            for c in [b'0', b'9', b',', b'.', b'a', b'G', b' ', b'\r', b'x'] {
                let mut v = good.to_vec();
                v[i] = c;
                variants.push(v);
            }
            let mut v = good.to_vec();
            v.remove(i);
            variants.push(v);
            let mut v = good.to_vec();
            v.insert(i, good[i]);
            variants.push(v);
        }
        for v in variants {
            let mut fast = FrameBuilder::with_capacity(4);
            let mut line = v.clone();
            line.push(b'\n');
            let f = fast_strym(&line, &mut fast);
            let mut slow = FrameBuilder::with_capacity(4);
            let mut trimmed: &[u8] = &v;
            while let [rest @ .., b'\r' | b' ' | b'\t'] = trimmed {
                trimmed = rest;
            }
            let g = parse_strym(trimmed, &CANONICAL, &mut slow, None);
            let text = String::from_utf8_lossy(&v);
            if let Some(k) = f {
                assert_eq!(k, line.len(), "{text}");
                assert_eq!(g, Ok(true), "fast accepted what the general parser refuses: {text}");
                assert_eq!(
                    (fast.time, fast.bus, fast.id, fast.data),
                    (slow.time, slow.bus, slow.id, slow.data),
                    "{text}"
                );
            } else {
                assert!(fast.len() == 0 && fast.data.is_empty(), "fast path left a partial frame: {text}");
            }
        }
    }

    #[test]
    fn garbage_is_not_a_can_log() {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(b"hello,world\n1,2\n").unwrap();
        let err = LogReader::open(f.path(), LogFormat::Auto, 10).err().unwrap();
        assert_eq!(err.code(), "not_a_can_log");
        assert!(err.to_string().contains("hello,world"), "{err}");
    }
}
