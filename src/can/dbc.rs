//! DBC loading: parse with `can-dbc`, tolerate the quirks of real-world files, and compile every
//! message into a layout the vectorised decoder can use directly.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use can_dbc::{ByteOrder, MultiplexIndicator, SignalExtendedValueType, ValueType};

/// Errors while loading a DBC file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DbcLoadError {
    /// The file could not be read.
    #[error("cannot read DBC {path}: {source}")]
    Io {
        /// The DBC file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not a DBC the parser accepts.
    #[error("{path}:{line}:{column}: not a valid DBC file: {message}")]
    Parse {
        /// The DBC file.
        path: PathBuf,
        /// 1-based line of the first error.
        line: usize,
        /// 1-based column of the first error.
        column: usize,
        /// What the parser expected.
        message: String,
    },
}

/// Whether a signal's value is a plain integer or an IEEE float bit pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawKind {
    /// Unsigned integer.
    Unsigned,
    /// Two's complement signed integer.
    Signed,
    /// IEEE 754 single (32-bit signals).
    Float32,
    /// IEEE 754 double (64-bit signals).
    Float64,
}

/// A signal's role in multiplexing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mux {
    /// Always present.
    Plain,
    /// The multiplexor switch of its message (simple multiplexing's `M`).
    Switch,
    /// Present only when the message's switch has this raw value (simple multiplexing's `m3`).
    When(u64),
    /// Extended multiplexing (`SG_MUL_VAL_`): present only when the signal at index `switch`
    /// of the message is present and has a raw value in one of `ranges` (inclusive). That
    /// switch may itself be multiplexed (cascaded), and a message may have several switches.
    Under {
        /// Index of the controlling switch in the message's signals.
        switch: usize,
        /// Raw values of the switch, as inclusive ranges.
        ranges: Vec<(u64, u64)>,
    },
}

/// Byte order of a signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endian {
    /// Intel: start bit is the least significant bit.
    Little,
    /// Motorola: start bit is the most significant bit, in DBC sawtooth numbering.
    Big,
}

/// A signal layout, independent of the DBC parser's types.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalLayout {
    /// Signal name.
    pub name: String,
    /// DBC start bit (LSB for little endian, MSB in sawtooth numbering for big endian).
    pub start_bit: u32,
    /// Length in bits, 1 to 64.
    pub size: u32,
    /// Byte order.
    pub endian: Endian,
    /// Integer or float interpretation.
    pub kind: RawKind,
    /// Scale.
    pub factor: f64,
    /// Offset.
    pub offset: f64,
    /// Unit string from the DBC.
    pub unit: String,
    /// Multiplexing role.
    pub mux: Mux,
}

impl SignalLayout {
    /// The first and last payload byte the signal occupies.
    pub fn byte_span(&self) -> (usize, usize) {
        match self.endian {
            Endian::Little => {
                let lo = self.start_bit as usize;
                (lo / 8, (lo + self.size as usize - 1) / 8)
            }
            Endian::Big => {
                let msb = big_endian_linear(self.start_bit) as usize;
                (msb / 8, (msb + self.size as usize - 1) / 8)
            }
        }
    }

    /// Checks that the layout is decodable; returns the reason when not.
    pub fn check(&self) -> Result<(), String> {
        if self.size == 0 || self.size > 64 {
            return Err(format!("length {} is outside 1..=64", self.size));
        }
        let (_, last) = self.byte_span();
        if last >= 64 {
            return Err(format!("ends in byte {last}, past the 64-byte CAN-FD maximum"));
        }
        if self.endian == Endian::Big && big_endian_linear(self.start_bit) + self.size > 512 {
            return Err("runs past the end of a 64-byte payload".into());
        }
        match self.kind {
            RawKind::Float32 if self.size != 32 => Err("IEEE float signal must be 32 bits".into()),
            RawKind::Float64 if self.size != 64 => Err("IEEE double signal must be 64 bits".into()),
            _ => Ok(()),
        }
    }
}

/// Motorola start bit (sawtooth numbering) to a linear index where 0 is the MSB of byte 0.
pub fn big_endian_linear(start_bit: u32) -> u32 {
    (start_bit / 8) * 8 + (7 - start_bit % 8)
}

/// A message with its compiled signals.
#[derive(Debug, Clone, PartialEq)]
pub struct MessageLayout {
    /// Frame id without the extended-frame flag.
    pub id: u32,
    /// Whether the DBC declares an extended (29-bit) id.
    pub extended: bool,
    /// Message name.
    pub name: String,
    /// Declared payload length in bytes.
    pub size: usize,
    /// Signals in DBC order.
    pub signals: Vec<SignalLayout>,
    /// Index of the multiplexor switch in `signals`, if any.
    pub switch: Option<usize>,
}

/// A loaded DBC: the messages the decoder knows, by id.
#[derive(Debug, Clone, Default)]
pub struct Database {
    /// Messages in DBC order.
    pub messages: Vec<MessageLayout>,
    by_id: HashMap<u32, usize>,
    /// Message index + 1 by standard (11-bit) id, 0 for unknown: the decoder's hot lookup.
    dense: Vec<u32>,
    /// Things the loader tolerated (one line each), for the run report.
    pub warnings: Vec<String>,
    /// Value tables (`VAL_`): by (message index, signal index), raw value to its name.
    pub choices: HashMap<(usize, usize), HashMap<i64, String>>,
}

impl Database {
    /// Loads and compiles a DBC file.
    pub fn load(path: &Path) -> Result<Self, DbcLoadError> {
        let bytes = std::fs::read(path).map_err(|source| DbcLoadError::Io { path: path.into(), source })?;
        // DBC files are commonly cp1252; bytes above 0x7f only ever appear in comments and units.
        let text: String = match String::from_utf8(bytes) {
            Ok(s) => s,
            Err(e) => e.into_bytes().iter().map(|&b| b as char).collect(),
        };
        Self::parse(&text, path)
    }

    /// Parses DBC text; `path` is used in messages only.
    // long: one pass over the DBC's statements, a match arm per statement kind over the same
    // parser state and warnings; split per kind, each piece would take all of that state.
    pub fn parse(text: &str, path: &Path) -> Result<Self, DbcLoadError> {
        let (clean, mut warnings) = tolerate(text);
        let dbc = can_dbc::Dbc::try_from(clean.as_str()).map_err(|e| {
            let (line, column, message) = match &e {
                can_dbc::DbcError::Pest(p) => {
                    let (line, column) = match p.line_col {
                        pest_line_col::Pos((l, c)) => (l, c),
                        pest_line_col::Span((l, c), _) => (l, c),
                    };
                    let text: String =
                        text.lines().nth(line.saturating_sub(1)).unwrap_or("").trim().chars().take(60).collect();
                    let what = match p.variant.message().as_ref() {
                        "expected file" => "not a DBC statement (VERSION, NS_, BU_, BO_, SG_, ...)".to_string(),
                        m => format!("the parser {m}"),
                    };
                    (line, column, format!("{what}, at `{text}`"))
                }
                other => (0, 0, other.to_string()),
            };
            DbcLoadError::Parse { path: path.into(), line, column, message }
        })?;
        if dbc.messages.is_empty() {
            return Err(DbcLoadError::Parse {
                path: path.into(),
                line: 1,
                column: 1,
                message: "no BO_ message definitions found".into(),
            });
        }
        let float_kinds: HashMap<(u32, &str), SignalExtendedValueType> = dbc
            .signal_extended_value_type_list
            .iter()
            .map(|v| ((v.message_id.raw() & 0x1FFF_FFFF, v.signal_name.as_str()), v.signal_extended_value_type))
            .collect();
        let mut messages = Vec::with_capacity(dbc.messages.len());
        let mut by_id = HashMap::new();
        let mut choices = HashMap::new();
        for m in &dbc.messages {
            let raw = m.id.raw();
            let (id, extended) = (raw & 0x1FFF_FFFF, raw & (1 << 31) != 0);
            // Vector's "VECTOR__INDEPENDENT_SIG_MSG" pseudo-message holds unplaced signals.
            if raw == 0xC000_0000 {
                if !m.signals.is_empty() {
                    let names: Vec<&str> = m.signals.iter().map(|s| s.name.as_str()).collect();
                    warnings.push(format!(
                        "signals in no message (VECTOR__INDEPENDENT_SIG_MSG): {}; not decoded",
                        names.join(", ")
                    ));
                }
                continue;
            }
            let mut signals = Vec::with_capacity(m.signals.len());
            let mut switch = None;
            for s in &m.signals {
                let kind = match float_kinds.get(&(id, s.name.as_str())) {
                    Some(SignalExtendedValueType::IEEEfloat32Bit) => RawKind::Float32,
                    Some(SignalExtendedValueType::IEEEdouble64bit) => RawKind::Float64,
                    _ => match s.value_type {
                        ValueType::Signed => RawKind::Signed,
                        ValueType::Unsigned => RawKind::Unsigned,
                    },
                };
                let mux = match s.multiplexer_indicator {
                    MultiplexIndicator::Plain => Mux::Plain,
                    MultiplexIndicator::Multiplexor => Mux::Switch,
                    // Without a SG_MUL_VAL_ line (resolved below), a cascaded switch `m1M`
                    // follows the top-level switch like any `m1`.
                    MultiplexIndicator::MultiplexedSignal(v)
                    | MultiplexIndicator::MultiplexorAndMultiplexedSignal(v) => Mux::When(v),
                };
                let layout = SignalLayout {
                    name: s.name.clone(),
                    start_bit: s.start_bit as u32,
                    size: s.size as u32,
                    endian: match s.byte_order {
                        ByteOrder::LittleEndian => Endian::Little,
                        ByteOrder::BigEndian => Endian::Big,
                    },
                    kind,
                    factor: s.factor,
                    offset: s.offset,
                    unit: s.unit.clone(),
                    mux,
                };
                if let Err(reason) = layout.check() {
                    // Never silently missing: the signal is left out, and said so.
                    warnings.push(format!("message {} signal {}: {reason}; not decoded", m.name, s.name));
                    continue;
                }
                if layout.mux == Mux::Switch && switch.is_none() {
                    switch = Some(signals.len());
                }
                signals.push(layout);
            }
            let mul_val: Vec<&can_dbc::ExtendedMultiplex> =
                dbc.extended_multiplex.iter().filter(|x| x.message_id.raw() & 0x1FFF_FFFF == id).collect();
            extended_mux(&m.name, &mut signals, &mul_val, &mut warnings);
            if signals.iter().any(|s| matches!(s.mux, Mux::When(_))) && switch.is_none() {
                warnings.push(format!(
                    "message {} has multiplexed signals but no multiplexor; they are never decoded",
                    m.name
                ));
            }
            // Value tables, by the signals' short names.
            for vd in &dbc.value_descriptions {
                if let can_dbc::ValueDescription::Signal { message_id, name, value_descriptions } = vd
                    && message_id.raw() == raw
                    && let Some(si) = signals.iter().position(|s| &s.name == name)
                {
                    let table = value_descriptions.iter().map(|d| (d.id, d.description.clone())).collect();
                    choices.insert((messages.len(), si), table);
                }
            }
            // Names longer than 32 characters live in attributes, as cantools reads them.
            for a in dbc.attribute_values_signal.iter().filter(|a| a.message_id.raw() == raw) {
                if let (true, can_dbc::AttributeValue::String(long)) = (a.name == "SystemSignalLongSymbol", &a.value)
                    && let Some(sig) = signals.iter_mut().find(|s| s.name == a.signal_name)
                {
                    sig.name = long.clone();
                }
            }
            let name = dbc
                .attribute_values_message
                .iter()
                .find(|a| a.message_id.raw() == raw && a.name == "SystemMessageLongSymbol")
                .and_then(|a| match &a.value {
                    can_dbc::AttributeValue::String(long) => Some(long.clone()),
                    _ => None,
                })
                .unwrap_or_else(|| m.name.clone());
            if by_id.insert(id, messages.len()).is_some() {
                warnings.push(format!("message id {id} ({name}) is defined twice; the last one is used"));
            }
            messages.push(MessageLayout { id, extended, name, size: m.size as usize, signals, switch });
        }
        // Value tables for signals that do not exist (strym's rav4 files have `VAL_ 295 GEAR`)
        // are harmless to decoding; say so rather than refuse the file.
        for vd in &dbc.value_descriptions {
            if let can_dbc::ValueDescription::Signal { message_id, name, .. } = vd {
                let id = message_id.raw() & 0x1FFF_FFFF;
                let known =
                    by_id.get(&id).is_some_and(|&i| messages[i].signals.iter().any(|s: &SignalLayout| &s.name == name));
                if !known {
                    warnings.push(format!("VAL_ {id} {name}: value table for a signal the message lacks, ignored"));
                }
            }
        }
        let dense = dense_index(&messages);
        Ok(Self { messages, by_id, dense, warnings, choices })
    }

    /// Builds a database from layouts directly (tests, generators).
    pub fn from_messages(messages: Vec<MessageLayout>) -> Self {
        let by_id = messages.iter().enumerate().map(|(i, m)| (m.id, i)).collect();
        let dense = dense_index(&messages);
        Self { messages, by_id, dense, warnings: Vec::new(), choices: HashMap::new() }
    }

    /// Index of the message with this frame id, or `u32::MAX`; no hashing for standard ids.
    #[inline]
    pub fn index_of_raw(&self, id: u32) -> u32 {
        match self.dense.get(id as usize) {
            Some(&d) => d.wrapping_sub(1),
            None => self.by_id.get(&id).map_or(u32::MAX, |&i| i as u32),
        }
    }

    /// Index of the message with this frame id.
    #[inline]
    pub fn index_of(&self, id: u32) -> Option<usize> {
        self.by_id.get(&id).copied()
    }

    /// The message with this name.
    pub fn message_by_name(&self, name: &str) -> Option<&MessageLayout> {
        self.messages.iter().find(|m| m.name == name)
    }
}

/// Applies a message's `SG_MUL_VAL_` lines: each names a signal, the switch it depends on and
/// the switch values (ranges) it is present for. A line naming a signal or switch the message
/// lacks, or switches that depend on each other in a circle, is a warning, and the signals it
/// concerns are never decoded.
fn extended_mux(
    message: &str,
    signals: &mut [SignalLayout],
    lines: &[&can_dbc::ExtendedMultiplex],
    warnings: &mut Vec<String>,
) {
    let index = |name: &str, signals: &[SignalLayout]| signals.iter().position(|s| s.name == name);
    for x in lines {
        let (Some(sig), Some(sw)) = (index(&x.signal_name, signals), index(&x.multiplexor_signal_name, signals)) else {
            warnings.push(format!(
                "message {message}: SG_MUL_VAL_ for signal {} under switch {}: no such signal; not decoded",
                x.signal_name, x.multiplexor_signal_name
            ));
            if let Some(sig) = index(&x.signal_name, signals) {
                signals[sig].mux = Mux::Under { switch: sig, ranges: Vec::new() };
            }
            continue;
        };
        let ranges = x.mappings.iter().map(|r| (r.min_value, r.max_value)).collect();
        signals[sig].mux = Mux::Under { switch: sw, ranges };
    }
    // A signal whose chain of switches does not end at an unmultiplexed one is never present.
    for i in 0..signals.len() {
        let (mut at, mut steps) = (i, 0);
        while let Mux::Under { switch, .. } = &signals[at].mux {
            at = *switch;
            steps += 1;
            if steps > signals.len() {
                warnings.push(format!(
                    "message {message}: signal {} depends on a circle of multiplexors; not decoded",
                    signals[i].name
                ));
                signals[i].mux = Mux::Under { switch: i, ranges: Vec::new() };
                break;
            }
        }
    }
}

fn dense_index(messages: &[MessageLayout]) -> Vec<u32> {
    let mut dense = vec![0u32; 2048];
    for (i, m) in messages.iter().enumerate() {
        if m.id < 2048 {
            dense[m.id as usize] = i as u32 + 1;
        }
    }
    dense
}

mod pest_line_col {
    pub use pest::error::LineColLocation::{Pos, Span};
}

/// Rewrites the quirks real DBC files have into what the grammar accepts, line for line (so
/// parse errors keep their line numbers). Returns the text and a note of each quirk met.
fn tolerate(text: &str) -> (String, Vec<String>) {
    let mut out = String::with_capacity(text.len() + 64);
    let mut notes = Vec::new();
    let mut comment_lines = 0usize;
    for line in text.lines() {
        let trimmed = line.trim_start();
        if trimmed.starts_with("//") {
            comment_lines += 1;
            out.push('\n');
            continue;
        }
        let mut l = line.trim_end_matches('\r').to_string();
        if trimmed.starts_with("BO_ ") {
            // `BO_ 869 DSU_CRUISE : 7` -> `BO_ 869 DSU_CRUISE: 7`
            if let Some(colon) = l.find(':') {
                let before = l[..colon].trim_end().to_string();
                l = format!("{before}{}", &l[colon..]);
            }
        } else if trimmed.starts_with("SG_ ") {
            // `(1, 0)[0|255]` -> `(1,0) [0|255]`
            if let (Some(open), Some(close)) = (l.find('('), l.find(')'))
                && open < close
            {
                {
                    let inner: String = l[open + 1..close].chars().filter(|c| !c.is_whitespace()).collect();
                    let rest = l[close + 1..].to_string();
                    let rest = if rest.starts_with('[') { format!(" {rest}") } else { rest };
                    l = format!("{}({inner}){rest}", &l[..open]);
                }
            }
        }
        out.push_str(&l);
        out.push('\n');
    }
    if comment_lines > 0 {
        notes.push(format!("{comment_lines} `//` comment lines skipped"));
    }
    (out, notes)
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUIRKY: &str = r#"VERSION ""

NS_ :

BS_:

BU_: XXX DSU

BO_ 180 SPEED: 8 XXX
 SG_ ENCODER : 39|8@0+ (1,0) [0|255] "" XXX
 SG_ SPEED : 47|16@0+ (0.01,0) [0|250] "kph" XXX
// SG_ OLD : 1|10@0+ (0.25,-128) [0|65535] "" XXX

BO_ 869 DSU_CRUISE : 7 DSU
 SG_ LEAD_DISTANCE : 39|8@0+ (1, 0)[0|255] "m" XXX
 SG_ REL_SPEED : 47|12@0- (0.01785,0) [-100|100] "m/s" XXX

VAL_ 295 GEAR 0 "P" 1 "R" ;
"#;

    #[test]
    fn tolerates_strym_quirks() {
        let db = Database::parse(QUIRKY, Path::new("q.dbc")).unwrap();
        assert_eq!(db.messages.len(), 2);
        let dsu = db.message_by_name("DSU_CRUISE").unwrap();
        assert_eq!(dsu.size, 7);
        assert_eq!(dsu.signals[1].kind, RawKind::Signed);
        assert_eq!(dsu.signals[0].factor, 1.0);
        assert!(db.warnings.iter().any(|w| w.contains("VAL_ 295 GEAR")), "{:?}", db.warnings);
    }

    #[test]
    fn parse_error_names_line() {
        let bad = "VERSION \"\"\n\nBO_ 12 X: 8 XXX\n SG_ A : 0|8@1+ (1,0) [0|1] \"\" XXX\n garbage here\n";
        let err = Database::parse(bad, Path::new("bad.dbc")).unwrap_err().to_string();
        assert!(err.starts_with("bad.dbc:"), "{err}");
    }

    #[test]
    fn big_endian_byte_span() {
        let s = SignalLayout {
            name: "S".into(),
            start_bit: 47,
            size: 16,
            endian: Endian::Big,
            kind: RawKind::Unsigned,
            factor: 1.0,
            offset: 0.0,
            unit: String::new(),
            mux: Mux::Plain,
        };
        assert_eq!(s.byte_span(), (5, 6));
    }

    #[test]
    fn a_signal_that_cannot_be_decoded_is_left_out_with_a_warning() {
        let text = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: E\n\nBO_ 1 M: 8 E\n SG_ OK : 0|8@1+ (1,0) [0|255] \"\" E\n SG_ HUGE : 0|65@1+ (1,0) [0|1] \"\" E\n";
        let db = Database::parse(text, Path::new("x.dbc")).unwrap();
        assert_eq!(db.messages[0].signals.len(), 1);
        assert!(
            db.warnings.iter().any(|w| w.contains("message M signal HUGE: length 65 is outside 1..=64; not decoded")),
            "{:?}",
            db.warnings
        );
    }

    #[test]
    fn sg_mul_val_gives_switches_and_ranges_and_bad_lines_are_warnings() {
        let text = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: E\n\nBO_ 200 EXT: 8 E\n SG_ SW M : 0|4@1+ (1,0) [0|15] \"\" E\n SG_ SUB m2M : 4|4@1+ (1,0) [0|15] \"\" E\n SG_ X m1 : 8|8@1+ (1,0) [0|255] \"\" E\n SG_ Q m1 : 16|8@1+ (1,0) [0|255] \"\" E\n SG_ Z m1 : 24|8@1+ (1,0) [0|255] \"\" E\n\nSG_MUL_VAL_ 200 X SW 1-1, 7-9;\nSG_MUL_VAL_ 200 SUB SW 2-2;\nSG_MUL_VAL_ 200 Q SUB 1-5;\nSG_MUL_VAL_ 200 Z NOPE 0-0;\n";
        let db = Database::parse(text, Path::new("x.dbc")).unwrap();
        let m = &db.messages[0];
        assert_eq!(m.signals[2].mux, Mux::Under { switch: 0, ranges: vec![(1, 1), (7, 9)] });
        assert_eq!(m.signals[1].mux, Mux::Under { switch: 0, ranges: vec![(2, 2)] });
        assert_eq!(m.signals[3].mux, Mux::Under { switch: 1, ranges: vec![(1, 5)] });
        assert!(
            db.warnings.iter().any(|w| w.contains("signal Z under switch NOPE: no such signal; not decoded")),
            "{:?}",
            db.warnings
        );
    }
}
