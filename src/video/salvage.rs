//! Salvaging an MP4 / MOV cut before its `moov` index (a power cut while recording): its
//! `mdat` still holds the H.264 access units, length-prefixed as the muxer wrote them. They
//! are found by walking the NAL units (stopping at the first that is incomplete or malformed),
//! grouped into access units, and decoded with the codec configuration (`avcC`) and frame rate
//! of another file of the same camera in the same folder, or with the parameter sets the
//! stream carries in-band; frames are timed from the file's start at the camera's frame rate.
//!
//! H.264 and H.265 (`avcC` / `hvcC`). Access units are fed in decode order with decode-order
//! times; the decoder reorders B-frames into presentation order and the frames come out at
//! the camera's frame rate (a test compares a cut B-frame file's frames with the whole
//! file's). Limits: in-band parameter sets are used for H.264 only (an H.265 file needs a
//! neighbour of the same camera for its `hvcC`).

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// The codec of a salvaged stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Codec {
    /// H.264 (`avc1` / `avc3`, with `avcC`).
    H264,
    /// H.265 (`hvc1` / `hev1`, with `hvcC`).
    H265,
}

impl Codec {
    /// The NAL unit type, from a NAL unit's first byte.
    fn kind(self, b0: u8) -> u8 {
        match self {
            Codec::H264 => b0 & 0x1F,
            Codec::H265 => (b0 >> 1) & 0x3F,
        }
    }

    /// The bytes of a NAL unit's header: the first slice flag is the top bit of the next.
    fn header_len(self) -> usize {
        match self {
            Codec::H264 => 1,
            Codec::H265 => 2,
        }
    }

    /// A slice of a picture.
    fn is_vcl(self, kind: u8) -> bool {
        match self {
            Codec::H264 => matches!(kind, 1 | 5),
            Codec::H265 => kind <= 31,
        }
    }

    /// A slice of a key frame (IDR; for H.265 any IRAP picture).
    fn is_key(self, kind: u8) -> bool {
        match self {
            Codec::H264 => kind == 5,
            Codec::H265 => (16..=23).contains(&kind),
        }
    }

    /// A NAL unit that, after a slice, starts the next access unit (delimiters, parameter sets,
    /// prefix SEI and the types reserved for them).
    fn starts_unit(self, kind: u8) -> bool {
        match self {
            Codec::H264 => matches!(kind, 6..=9 | 14..=18),
            Codec::H265 => matches!(kind, 32..=39 | 41..=44 | 48..=55),
        }
    }

    /// The GStreamer caps name.
    pub fn caps_name(self) -> &'static str {
        match self {
            Codec::H264 => "video/x-h264",
            Codec::H265 => "video/x-h265",
        }
    }

    /// The position of the NAL length size (minus one, low two bits) in the configuration
    /// record.
    fn length_size_at(self) -> usize {
        match self {
            Codec::H264 => 4,
            Codec::H265 => 21,
        }
    }
}

/// What decoding a cut file needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Salvage {
    /// The codec.
    pub codec: Codec,
    /// The sample entry's stream format for the caps: `avc` / `avc3` or `hvc1` / `hev1`.
    pub stream_format: &'static str,
    /// The `avcC` / `hvcC` record (codec configuration) to decode with.
    pub codec_data: Vec<u8>,
    /// Frame size.
    pub width: i32,
    /// Frame size.
    pub height: i32,
    /// Frame rate, as a fraction.
    pub fps: (i32, i32),
    /// Each access unit's byte range in the cut file, in decode order; the bool: a key frame.
    pub units: Vec<(u64, u64, bool)>,
    /// Where the configuration came from (for the message).
    pub config_from: String,
}

impl Salvage {
    /// Seconds of video recovered.
    pub fn seconds(&self) -> f64 {
        self.units.len() as f64 * self.fps.1 as f64 / self.fps.0.max(1) as f64
    }
}

/// The codec configuration of a complete file: `avcC` / `hvcC`, size and frame rate.
#[derive(Debug, Clone, PartialEq)]
struct Config {
    codec: Codec,
    stream_format: &'static str,
    codec_data: Vec<u8>,
    width: i32,
    height: i32,
    fps: (i32, i32),
}

/// Top-level boxes of an ISO BMFF file: (type, body start, body end) with `end` clamped to the
/// file (a cut file's last box says it is longer than what is left).
fn boxes(f: &mut File, from: u64, to: u64) -> Vec<([u8; 4], u64, u64)> {
    let mut out = Vec::new();
    let mut at = from;
    while at + 8 <= to {
        let mut h = [0u8; 16];
        if f.seek(SeekFrom::Start(at)).is_err() || f.read_exact(&mut h[..8]).is_err() {
            break;
        }
        let size = u32::from_be_bytes(h[..4].try_into().expect("4")) as u64;
        let kind: [u8; 4] = h[4..8].try_into().expect("4");
        let (body, size) = match size {
            1 => {
                if f.read_exact(&mut h[8..16]).is_err() {
                    break;
                }
                (at + 16, u64::from_be_bytes(h[8..16].try_into().expect("8")))
            }
            0 => (at + 8, to - at),
            s => (at + 8, s),
        };
        if size < body - at {
            break;
        }
        let end = (at + size).min(to);
        out.push((kind, body, end));
        if at + size > to {
            break;
        }
        at += size;
    }
    out
}

fn read_at(f: &mut File, at: u64, len: u64) -> Option<Vec<u8>> {
    if len > 64 << 20 {
        return None;
    }
    let mut v = vec![0u8; len as usize];
    f.seek(SeekFrom::Start(at)).ok()?;
    f.read_exact(&mut v).ok()?;
    Some(v)
}

fn child(f: &mut File, (from, to): (u64, u64), kind: &[u8; 4]) -> Option<(u64, u64)> {
    boxes(f, from, to).into_iter().find(|b| &b.0 == kind).map(|b| (b.1, b.2))
}

fn be32(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_be_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

/// The first video track of a complete file: the open file, its media timescale and its
/// sample table (`stbl`) box.
fn video_track(path: &Path) -> Option<(File, u32, (u64, u64))> {
    let mut f = File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let moov = boxes(&mut f, 0, len).into_iter().find(|b| &b.0 == b"moov").map(|b| (b.1, b.2))?;
    for (kind, a, b) in boxes(&mut f, moov.0, moov.1) {
        if &kind != b"trak" {
            continue;
        }
        let mdia = child(&mut f, (a, b), b"mdia")?;
        let hdlr = child(&mut f, mdia, b"hdlr")?;
        if read_at(&mut f, hdlr.0 + 8, 4)? != b"vide" {
            continue;
        }
        let mdhd = child(&mut f, mdia, b"mdhd")?;
        let head = read_at(&mut f, mdhd.0, (mdhd.1 - mdhd.0).min(32))?;
        let timescale = if head.first() == Some(&1) { be32(&head, 20)? } else { be32(&head, 12)? };
        let minf = child(&mut f, mdia, b"minf")?;
        let stbl = child(&mut f, minf, b"stbl")?;
        return Some((f, timescale, stbl));
    }
    None
}

/// The H.264 or H.265 configuration of the first video track of a complete file.
fn config_of(path: &Path) -> Option<Config> {
    let (mut f, timescale, stbl) = video_track(path)?;
    let stts = child(&mut f, stbl, b"stts")?;
    let stts = read_at(&mut f, stts.0, (stts.1 - stts.0).min(16))?;
    let delta = be32(&stts, 12)?;
    let stsd = child(&mut f, stbl, b"stsd")?;
    let entry = boxes(&mut f, stsd.0 + 8, stsd.1).into_iter().next()?;
    let (codec, stream_format, record) = match &entry.0 {
        b"avc1" => (Codec::H264, "avc", b"avcC"),
        b"avc3" => (Codec::H264, "avc3", b"avcC"),
        b"hvc1" => (Codec::H265, "hvc1", b"hvcC"),
        b"hev1" => (Codec::H265, "hev1", b"hvcC"),
        _ => return None,
    };
    let head = read_at(&mut f, entry.1, 78)?;
    let (width, height) = (u16::from_be_bytes([head[24], head[25]]), u16::from_be_bytes([head[26], head[27]]));
    let rec = child(&mut f, (entry.1 + 78, entry.2), record)?;
    let codec_data = read_at(&mut f, rec.0, rec.1 - rec.0)?;
    if codec_data.len() <= codec.length_size_at() + 2 || timescale == 0 || delta == 0 {
        return None;
    }
    let g = gcd(timescale, delta);
    Some(Config {
        codec,
        stream_format,
        codec_data,
        width: width as i32,
        height: height as i32,
        fps: ((timescale / g) as i32, (delta / g) as i32),
    })
}

/// The longest time between two consecutive frames of the first video track of a complete
/// MP4 / MOV, in seconds, from its `stts` table (a camera clock jump shows as one huge entry).
pub fn longest_frame_interval_s(path: &Path) -> Option<f64> {
    let (mut f, timescale, stbl) = video_track(path)?;
    let stts = child(&mut f, stbl, b"stts")?;
    let table = read_at(&mut f, stts.0, stts.1 - stts.0)?;
    let n = be32(&table, 4)? as usize;
    let longest = (0..n).filter_map(|i| be32(&table, 12 + 8 * i)).max()?;
    (timescale > 0).then(|| longest as f64 / timescale as f64)
}

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// The other files of the folder with the same extension, nearest by name first (earlier
/// files before later ones at the same distance).
fn siblings(path: &Path) -> Vec<PathBuf> {
    let (Some(dir), Some(ext)) = (path.parent(), path.extension()) else { return Vec::new() };
    let mut all: Vec<PathBuf> =
        std::fs::read_dir(dir).map(|r| r.filter_map(|e| e.ok()).map(|e| e.path()).collect()).unwrap_or_default();
    // Regular files only: opening a FIFO named like a video would block.
    all.retain(|p| {
        p != path
            && p.extension().is_some_and(|e| e.eq_ignore_ascii_case(ext))
            && std::fs::metadata(p).is_ok_and(|m| m.is_file())
    });
    all.sort();
    let me = all.partition_point(|p| p.as_path() < path);
    let mut out = Vec::new();
    let (mut lo, mut hi) = (me, me);
    while lo > 0 || hi < all.len() {
        if lo > 0 {
            lo -= 1;
            out.push(all[lo].clone());
        }
        if hi < all.len() {
            out.push(all[hi].clone());
            hi += 1;
        }
    }
    out
}

/// What the `mdat` of a cut file holds.
#[derive(Debug, Default)]
struct Scan {
    /// Access units: (start, end, key frame).
    units: Vec<(u64, u64, bool)>,
    /// The first SPS and PPS met in-band (H.264).
    sps: Option<Vec<u8>>,
    pps: Option<Vec<u8>>,
    /// The PPS id of the first slice (H.264): what a configuration from elsewhere must have.
    slice_pps: Option<u32>,
}

/// The access units of the `mdat` of a cut file, NAL lengths of `len_size` bytes, and what
/// its stream says of its parameter sets.
fn units(path: &Path, codec: Codec, len_size: usize) -> Option<Scan> {
    let mut f = File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let mdat = boxes(&mut f, 0, len).into_iter().find(|b| &b.0 == b"mdat")?;
    let mut r = std::io::BufReader::with_capacity(1 << 20, f);
    r.seek(SeekFrom::Start(mdat.1)).ok()?;
    let (mut at, end) = (mdat.1, mdat.2);
    let (mut out, mut sps, mut pps, mut slice_pps) = (Vec::new(), None, None, None);
    // The access unit being gathered: start, whether it has a slice yet, whether a key frame.
    let mut au: Option<(u64, bool, bool)> = None;
    let mut nal = Vec::new();
    // Whether the unit being gathered is known to be whole where the data stop.
    let mut whole = false;
    loop {
        let mut l = [0u8; 4];
        if at + len_size as u64 > end || r.read_exact(&mut l[4 - len_size..]).is_err() {
            whole = at == end;
            break;
        }
        let n = u32::from_be_bytes(l) as u64;
        if n == 0 || at + len_size as u64 + n > end {
            // Cut inside this NAL unit: the unit before is whole if this one would start a
            // new one (its header is there to read).
            let mut h = [0u8; 3];
            let hl = codec.header_len();
            whole = n > 0
                && at + len_size as u64 + (hl as u64) < end
                && r.read_exact(&mut h[..hl + 1]).is_ok()
                && h[0] & 0x80 == 0
                && {
                    let kind = codec.kind(h[0]);
                    codec.starts_unit(kind) || (codec.is_vcl(kind) && h[hl] & 0x80 != 0)
                };
            break;
        }
        // Only the first bytes of a NAL are looked at (all of a parameter set).
        let look = n.min(256) as usize;
        nal.resize(look, 0);
        if r.read_exact(&mut nal).is_err() || r.seek_relative((n - look as u64) as i64).is_err() {
            break;
        }
        if nal[0] & 0x80 != 0 {
            break; // forbidden_zero_bit: not a NAL unit, the data end here
        }
        let kind = codec.kind(nal[0]);
        let vcl = codec.is_vcl(kind);
        let first_slice = vcl && nal.get(codec.header_len()).is_some_and(|b| b & 0x80 != 0);
        let starts = match au {
            Some((_, has_slice, _)) => has_slice && (first_slice || codec.starts_unit(kind)),
            None => true,
        };
        if starts {
            if let Some((s, true, key)) = au {
                out.push((s, at, key));
            }
            au = Some((at, false, false));
        }
        if let Some(a) = au.as_mut() {
            a.1 |= vcl;
            a.2 |= codec.is_key(kind);
        }
        if codec == Codec::H264 && first_slice && slice_pps.is_none() {
            // first_mb_in_slice, slice_type, pic_parameter_set_id.
            slice_pps = ExpGolomb::new(&nal[1..]).and_then(|mut g| (g.ue()?, g.ue()?, g.ue()?).2.into());
        }
        if codec == Codec::H264 && kind == 7 && sps.is_none() && n as usize == look {
            sps = Some(nal.clone());
        }
        if codec == Codec::H264 && kind == 8 && pps.is_none() && n as usize == look {
            pps = Some(nal.clone());
        }
        at += len_size as u64 + n;
    }
    if let Some((s, true, key)) = au
        && whole
    {
        out.push((s, at, key));
    }
    Some(Scan { units: out, sps, pps, slice_pps })
}

/// Exp-Golomb codes of an H.264 NAL unit's payload (emulation prevention bytes removed).
struct ExpGolomb {
    bits: Vec<u8>,
    at: usize,
}

impl ExpGolomb {
    fn new(payload: &[u8]) -> Option<Self> {
        let mut bits = Vec::with_capacity(payload.len());
        let mut zeros = 0;
        for &b in payload {
            if zeros >= 2 && b == 3 {
                zeros = 0;
                continue;
            }
            zeros = if b == 0 { zeros + 1 } else { 0 };
            bits.push(b);
        }
        Some(Self { bits, at: 0 })
    }

    fn bit(&mut self) -> Option<u32> {
        let b = self.bits.get(self.at / 8)? >> (7 - self.at % 8) & 1;
        self.at += 1;
        Some(b as u32)
    }

    /// An unsigned Exp-Golomb code.
    fn ue(&mut self) -> Option<u32> {
        let mut zeros = 0;
        while self.bit()? == 0 {
            zeros += 1;
            if zeros > 31 {
                return None;
            }
        }
        let mut v = 1u64;
        for _ in 0..zeros {
            v = v << 1 | self.bit()? as u64;
        }
        u32::try_from(v - 1).ok()
    }
}

/// An `avcC` record's SPS ids, and its PPS ids with the SPS id each names.
type AvccIds = (Vec<u32>, Vec<(u32, u32)>);

/// The parameter set ids of an `avcC` record: its SPS ids and, per PPS id, the SPS it names.
fn avcc_ids(avcc: &[u8]) -> Option<AvccIds> {
    let mut at = 5;
    let sets = |n: usize, at: &mut usize| -> Option<Vec<Vec<u8>>> {
        let mut v = Vec::new();
        for _ in 0..n {
            let len = u16::from_be_bytes([*avcc.get(*at)?, *avcc.get(*at + 1)?]) as usize;
            v.push(avcc.get(*at + 2..*at + 2 + len)?.to_vec());
            *at += 2 + len;
        }
        Some(v)
    };
    let n_sps = (*avcc.get(at)? & 0x1F) as usize;
    at += 1;
    let sps = sets(n_sps, &mut at)?;
    let n_pps = *avcc.get(at)? as usize;
    at += 1;
    let pps = sets(n_pps, &mut at)?;
    // SPS: header, profile, constraints, level, then its id; PPS: header, its id, the SPS id.
    let sps_ids = sps.iter().filter_map(|s| ExpGolomb::new(s.get(4..)?)?.ue()).collect();
    let pps_ids = pps
        .iter()
        .filter_map(|p| {
            let mut g = ExpGolomb::new(p.get(1..)?)?;
            Some((g.ue()?, g.ue()?))
        })
        .collect();
    Some((sps_ids, pps_ids))
}

/// Whether an H.264 configuration from another file can decode a stream whose first slice
/// names PPS `slice_pps`: the record has that PPS, and the SPS it names.
fn fits(config: &Config, slice_pps: Option<u32>) -> bool {
    if config.codec != Codec::H264 {
        return true;
    }
    let (Some(want), Some((sps, pps))) = (slice_pps, avcc_ids(&config.codec_data)) else { return false };
    pps.iter().any(|(p, s)| *p == want && sps.contains(s))
}

/// An `avcC` record from in-band parameter sets (4-byte NAL lengths).
fn avcc(sps: &[u8], pps: &[u8]) -> Option<Vec<u8>> {
    if sps.len() < 4 || sps.len() > 0xFFFF || pps.len() > 0xFFFF {
        return None;
    }
    let mut v = vec![1, sps[1], sps[2], sps[3], 0xFF, 0xE1];
    v.extend_from_slice(&(sps.len() as u16).to_be_bytes());
    v.extend_from_slice(sps);
    v.push(1);
    v.extend_from_slice(&(pps.len() as u16).to_be_bytes());
    v.extend_from_slice(pps);
    Some(v)
}

/// How to decode the cut file at `path`, or why it cannot be. Its codec configuration and
/// frame rate come from another file of the same drive (`drive_files`, nearest by name first;
/// empty for a file opened on its own: the other files of its folder): never from another
/// drive's files, so that a drive's output depends on the drive alone; and
/// an H.264 configuration only if it holds the parameter sets the cut stream's slices name.
pub fn plan(path: &Path, drive_files: &[PathBuf]) -> Result<Salvage, String> {
    let mut rejected = Vec::new();
    let mut found = None;
    // Empty: a file opened on its own (not as part of a drive), whose folder is its context.
    for p in siblings(path).into_iter().filter(|p| drive_files.is_empty() || drive_files.contains(p)) {
        let Some(config) = config_of(&p) else { continue };
        let len_size = (config.codec_data[config.codec.length_size_at()] & 0x3) as usize + 1;
        let Some(scan) = units(path, config.codec, len_size) else { continue };
        if fits(&config, scan.slice_pps) || (scan.sps.is_some() && scan.pps.is_some() && len_size == 4) {
            found = Some((config, p, scan, len_size));
            break;
        }
        rejected.push(p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default());
    }
    let Some((config, from, scan, len_size)) = found else {
        let why = if rejected.is_empty() {
            "no other file of the drive from the same camera gives its codec configuration and frame rate".to_string()
        } else {
            format!(
                "the codec configuration of {} does not name the parameter sets its stream uses",
                rejected.join(", ")
            )
        };
        return Err(why);
    };
    let codec = config.codec;
    let name = if codec == Codec::H264 { "H.264" } else { "H.265" };
    let Scan { units, sps, pps, .. } = scan;
    if units.is_empty() {
        return Err(format!("no complete {name} access unit in its `mdat`"));
    }
    // In-band parameter sets describe this file's stream best; else the other file's.
    let (codec_data, config_from) = match (sps, pps) {
        (Some(s), Some(p)) if len_size == 4 => {
            (avcc(&s, &p).unwrap_or(config.codec_data.clone()), "its in-band parameter sets".to_string())
        }
        _ => (config.codec_data.clone(), format!("{}", from.display())),
    };
    Ok(Salvage {
        codec,
        stream_format: config.stream_format,
        codec_data,
        width: config.width,
        height: config.height,
        fps: config.fps,
        units,
        config_from,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    // Salvage took the SPS/PPS of another drive's file, of another encoder, and decoded
    // garbage that depended on which drives were in the run. A configuration is used only if
    // it holds the PPS the stream's slices name (and the SPS that PPS names), and only from a
    // file of the same drive.
    #[test]
    fn a_borrowed_configuration_must_name_the_streams_parameter_sets() {
        // SPS id 0 (ue "1"), PPS id 0 naming SPS 0 ("1", "1"); another with PPS id 1 ("010").
        let sps = [0x67, 0x42, 0xC0, 0x1E, 0b1000_0000];
        let record = |pps: &[u8]| {
            let mut v = vec![1, 0x42, 0xC0, 0x1E, 0xFF, 0xE1];
            v.extend((sps.len() as u16).to_be_bytes());
            v.extend(sps);
            v.push(1);
            v.extend((pps.len() as u16).to_be_bytes());
            v.extend(pps);
            v
        };
        let config = |pps: &[u8]| Config {
            codec: Codec::H264,
            stream_format: "avc",
            codec_data: record(pps),
            width: 64,
            height: 48,
            fps: (5, 1),
        };
        let pps0 = config(&[0x68, 0b1100_0000]);
        let pps1 = config(&[0x68, 0b0101_0000]);
        assert_eq!(avcc_ids(&pps0.codec_data), Some((vec![0], vec![(0, 0)])));
        assert_eq!(avcc_ids(&pps1.codec_data), Some((vec![0], vec![(1, 0)])));
        assert!(fits(&pps0, Some(0)));
        assert!(!fits(&pps1, Some(0)), "the stream names PPS 0; the record has PPS 1 only");
        assert!(!fits(&pps0, None), "no slice header read: nothing to check against");
        // Only the drive's own files are asked.
        let tmp = tempfile::tempdir().unwrap();
        let (cut, other) = (tmp.path().join("a.mp4"), tmp.path().join("b.mp4"));
        std::fs::write(&cut, b"\0\0\0\x08mdat").unwrap();
        std::fs::write(&other, b"not read").unwrap();
        let err = plan(&cut, std::slice::from_ref(&cut)).err().unwrap();
        assert!(err.contains("no other file of the drive"), "{err}");
    }

    #[test]
    fn access_units_group_nal_units_and_stop_at_the_cut() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("cut.mp4");
        let nal = |kind: u8, first: bool, n: usize| {
            let mut v = vec![kind, if first { 0x80 } else { 0x00 }];
            v.resize(n, 0x11);
            let mut out = (v.len() as u32).to_be_bytes().to_vec();
            out.extend(v);
            out
        };
        let mut mdat = Vec::new();
        mdat.extend(nal(7, false, 8)); // SPS
        mdat.extend(nal(8, false, 4)); // PPS
        mdat.extend(nal(5, true, 50)); // IDR, first slice
        mdat.extend(nal(5, false, 50)); // IDR, second slice: same unit
        mdat.extend(nal(1, true, 30)); // P
        mdat.extend(nal(1, true, 30)); // P
        let cut = nal(1, true, 30);
        mdat.extend(&cut[..20]); // cut off mid-NAL
        let mut file = vec![0, 0, 0, 16, b'f', b't', b'y', b'p', b'i', b's', b'o', b'm', 0, 0, 0, 0];
        file.extend(((8 + mdat.len() + 1000) as u32).to_be_bytes());
        file.extend(b"mdat");
        file.extend(&mdat);
        std::fs::write(&p, &file).unwrap();
        let Scan { units, sps, pps, slice_pps } = units(&p, Codec::H264, 4).unwrap();
        assert!(slice_pps.is_some(), "the first slice's PPS id");
        assert_eq!(units.len(), 3, "{units:?}");
        assert!(units[0].2 && !units[1].2);
        assert_eq!(units[1].1 - units[1].0, 34);
        assert_eq!(sps.unwrap().len(), 8);
        assert_eq!(pps.unwrap().len(), 4);
        let a = avcc(&[0x67, 0x42, 0xC0, 0x1E], &[0x68, 1]).unwrap();
        assert_eq!(a[..6], [1, 0x42, 0xC0, 0x1E, 0xFF, 0xE1]);
    }
}
