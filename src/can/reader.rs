//! CAN log readers: libpanda/strym CSV (with or without the `Buffer` column) and candump `-l`
//! logs, classic and CAN-FD. Both stream the file in bounded batches of frames; malformed lines
//! are skipped, counted and the first few reported by line number.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, BinaryArray, TimestampNanosecondArray, UInt8Array, UInt32Array};
use arrow::buffer::{OffsetBuffer, ScalarBuffer};
use arrow::record_batch::RecordBatch;

use super::frames_schema;

/// How many bad line numbers a report keeps.
pub const KEEP_BAD_LINES: usize = 5;

/// Log formats the readers understand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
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
    pub fn code(&self) -> &'static str {
        match self {
            ReadError::Io { .. } => "io_error",
            ReadError::NotACanLog { .. } => "not_a_can_log",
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
    /// Not `(time) iface id#data`.
    Syntax,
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
            BadLine::Syntax => "not a candump frame",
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
    input: BufReader<Box<dyn Read + Send>>,
    format: Parsed,
    batch_rows: usize,
    line_no: u64,
    line: Vec<u8>,
    builder: FrameBuilder,
    report: ReadReport,
    done: bool,
    ifaces: Vec<Vec<u8>>,
}

#[derive(Debug, Clone, Copy)]
enum Parsed {
    Strym { cols: usize, time: usize, bus: usize, id: usize, msg: usize, len: Option<usize> },
    Candump,
}

impl LogReader {
    /// Opens `path`, detecting or checking its format from the first line.
    pub fn open(path: &Path, format: LogFormat, batch_rows: usize) -> Result<Self, ReadError> {
        let io = |source| ReadError::Io { path: path.into(), source };
        let file = File::open(path).map_err(io)?;
        let mut input: BufReader<Box<dyn Read + Send>> = BufReader::with_capacity(1 << 20, Box::new(file));
        let head = input.fill_buf().map_err(io)?;
        let not = |why: String| ReadError::NotACanLog { path: path.into(), why };
        if head.is_empty() {
            return Err(not("the file is empty".into()));
        }
        if head.iter().take(4096).any(|&b| b == 0) {
            return Err(not("binary content".into()));
        }
        let first_end = head.iter().position(|&b| b == b'\n').unwrap_or(head.len());
        let first = String::from_utf8_lossy(&head[..first_end]).trim().to_string();
        let shown: String = first.chars().take(60).collect();
        let detected = if first.starts_with('(') {
            Parsed::Candump
        } else {
            let names: Vec<&str> = first.split(',').map(str::trim).collect();
            let find = |n: &str| names.iter().position(|c| c.eq_ignore_ascii_case(n));
            match (find("Time"), find("Bus"), find("MessageID"), find("Message")) {
                (Some(time), Some(bus), Some(id), Some(msg)) => {
                    Parsed::Strym { cols: names.len(), time, bus, id, msg, len: find("MessageLength") }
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
            (LogFormat::Candump, Parsed::Strym { .. }) => {
                return Err(not("expected a candump log, found a CSV header".into()));
            }
            _ => {}
        }
        let mut r = Self {
            path: path.into(),
            input,
            format: detected,
            batch_rows: batch_rows.max(1),
            line_no: 0,
            line: Vec::with_capacity(256),
            builder: FrameBuilder::with_capacity(batch_rows.clamp(1, 1 << 16)),
            report: ReadReport { path: path.into(), ..Default::default() },
            done: false,
            ifaces: Vec::new(),
        };
        if let Parsed::Strym { .. } = detected {
            r.line.clear();
            r.input.read_until(b'\n', &mut r.line).map_err(io)?;
            r.line_no = 1;
        }
        Ok(r)
    }

    /// The report so far (complete once the iterator is exhausted).
    pub fn report(&self) -> &ReadReport {
        &self.report
    }

    /// The file being read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads the next batch; `Ok(None)` at the end of the file.
    pub fn next_batch(&mut self) -> Result<Option<RecordBatch>, ReadError> {
        if self.done {
            return Ok(None);
        }
        while self.builder.len() < self.batch_rows {
            self.line.clear();
            let n = self
                .input
                .read_until(b'\n', &mut self.line)
                .map_err(|source| ReadError::Io { path: self.path.clone(), source })?;
            if n == 0 {
                self.done = true;
                break;
            }
            self.line_no += 1;
            let mut l: &[u8] = &self.line;
            while let [rest @ .., b'\n' | b'\r'] = l {
                l = rest;
            }
            if l.is_empty() {
                continue;
            }
            self.report.lines += 1;
            let res = match self.format {
                Parsed::Strym { cols, time, bus, id, msg, len } => {
                    parse_strym(l, cols, time, bus, id, msg, len, &mut self.builder)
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
    let (int, frac) = match s.iter().position(|&b| b == b'.') {
        Some(p) => (&s[..p], &s[p + 1..]),
        None => (s, &[][..]),
    };
    if int.is_empty() || int.len() > 11 || frac.len() > 18 {
        return None;
    }
    let mut secs: i64 = 0;
    for &b in int {
        if !b.is_ascii_digit() {
            return None;
        }
        secs = secs * 10 + (b - b'0') as i64;
    }
    let mut ns: i64 = 0;
    for (i, &b) in frac.iter().enumerate() {
        if !b.is_ascii_digit() {
            return None;
        }
        if i < 9 {
            ns = ns * 10 + (b - b'0') as i64;
        }
    }
    for _ in frac.len()..9 {
        ns *= 10;
    }
    Some(secs * 1_000_000_000 + ns)
}

#[inline]
fn parse_uint(s: &[u8]) -> Option<u64> {
    let s = trim(s);
    if let Some(hex) = s.strip_prefix(b"0x").or_else(|| s.strip_prefix(b"0X")) {
        return parse_hex_u64(hex);
    }
    if s.is_empty() || s.len() > 19 {
        return None;
    }
    let mut v: u64 = 0;
    for &b in s {
        if !b.is_ascii_digit() {
            return None;
        }
        v = v * 10 + (b - b'0') as u64;
    }
    Some(v)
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

/// Appends hex bytes to `out`; `false` if not hex or too long.
#[inline]
fn push_hex(hex: &[u8], out: &mut Vec<u8>) -> bool {
    if hex.len() % 2 != 0 || hex.len() > 128 {
        return false;
    }
    let start = out.len();
    for pair in hex.chunks_exact(2) {
        match (hex_val(pair[0]), hex_val(pair[1])) {
            (Some(h), Some(l)) => out.push(h << 4 | l),
            _ => {
                out.truncate(start);
                return false;
            }
        }
    }
    true
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn parse_strym(
    line: &[u8],
    cols: usize,
    time: usize,
    bus: usize,
    id: usize,
    msg: usize,
    len: Option<usize>,
    b: &mut FrameBuilder,
) -> Result<bool, BadLine> {
    let mut fields: [&[u8]; 8] = [&[]; 8];
    let mut n = 0;
    for f in line.split(|&c| c == b',') {
        if n < fields.len() {
            fields[n] = f;
        }
        n += 1;
    }
    if n != cols || n > fields.len() {
        return Err(BadLine::ColumnCount);
    }
    let t = parse_seconds_ns(trim(fields[time])).ok_or(BadLine::Time)?;
    let bus_v = parse_uint(fields[bus]).filter(|&v| v <= 255).ok_or(BadLine::Number)?;
    let id_v = parse_uint(fields[id]).filter(|&v| v <= 0x1FFF_FFFF).ok_or(BadLine::Number)?;
    let hex = trim(fields[msg]);
    if let Some(li) = len {
        let l = parse_uint(fields[li]).filter(|&v| v <= 64).ok_or(BadLine::Number)?;
        if hex.len() as u64 > 2 * l {
            return Err(BadLine::LongerThanLength);
        }
    }
    if !push_hex(hex, &mut b.data) {
        return Err(BadLine::Payload);
    }
    b.time.push(t);
    b.bus.push(bus_v as u8);
    b.id.push(id_v as u32);
    b.offsets.push(b.data.len() as i32);
    Ok(true)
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
    if digits > 0 {
        if let Some(v) = parse_uint(&iface[iface.len() - digits..]).filter(|&v| v <= 255) {
            return v as u8;
        }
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
        assert_eq!(frames, 2);
        assert_eq!(rep.bad_lines, 4);
        assert_eq!(
            rep.first_bad,
            vec![
                (3, "non-hex payload"),
                (4, "wrong column count"),
                (5, "unparsable time"),
                (6, "payload longer than its length field")
            ]
        );
        let last = batches.last().unwrap();
        assert_eq!(last.column(3).as_binary::<i32>().value(0), &[0x00, 0x11]);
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

    #[test]
    fn garbage_is_not_a_can_log() {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(b"hello,world\n1,2\n").unwrap();
        let err = LogReader::open(f.path(), LogFormat::Auto, 10).err().unwrap();
        assert_eq!(err.code(), "not_a_can_log");
        assert!(err.to_string().contains("hello,world"), "{err}");
    }
}
