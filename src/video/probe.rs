//! The container probe: the top-level boxes of an ISO base media file (MP4, MOV), read before
//! GStreamer sees the file, to tell a file cut inside or before its `moov` index, and the
//! duration its `mvhd` states.

use super::*;

/// The top-level layout of an ISO base media file (MP4, MOV: starts with an `ftyp` box).
pub(super) struct IsoLayout {
    file: std::fs::File,
    /// Where the `moov` box's body lies (cut at the end of the file), if there is one.
    pub(super) moov: Option<std::ops::Range<u64>>,
    /// The `moov` box's stated size, when it runs past the end of the file (the file was cut
    /// inside its index), and the bytes of it present.
    pub(super) moov_cut: Option<(u64, u64)>,
    /// The boxes tile the file exactly, to its last byte: nothing is cut off.
    pub(super) complete: bool,
}

/// The layout of an ISO base media file; `None` for other files (and for what is not a regular
/// file, such as a pipe, whose bytes are read once, by the decoder).
pub(super) fn iso_layout(path: &Path) -> Option<IsoLayout> {
    use std::io::{Read, Seek, SeekFrom};
    // Not opened unless regular: opening a pipe to look would take its bytes from the decoder.
    let meta = std::fs::metadata(path).ok()?;
    if !meta.is_file() {
        return None;
    }
    let mut file = std::fs::File::open(path).ok()?;
    let len = meta.len();
    let (mut pos, mut moov, mut moov_cut) = (0u64, None, None);
    while pos + 8 <= len {
        file.seek(SeekFrom::Start(pos)).ok()?;
        let mut h = [0u8; 16];
        file.read_exact(&mut h[..8]).ok()?;
        let kind: [u8; 4] = h[4..8].try_into().ok()?;
        if pos == 0 && &kind != b"ftyp" {
            return None;
        }
        let (size, header) = match u32::from_be_bytes(h[..4].try_into().ok()?) as u64 {
            0 => (len - pos, 8),
            1 => {
                file.read_exact(&mut h[8..16]).ok()?;
                (u64::from_be_bytes(h[8..16].try_into().ok()?), 16)
            }
            s => (s, 8),
        };
        if &kind == b"moov" && moov.is_none() {
            moov = Some(pos + header..(pos + size).min(len));
            if pos + size > len {
                moov_cut = Some((size, len - pos));
            }
        }
        if size < header {
            return Some(IsoLayout { file, moov, moov_cut, complete: false });
        }
        pos = pos.saturating_add(size);
    }
    Some(IsoLayout { file, moov, moov_cut, complete: pos == len })
}

/// For an ISO base media file: the open file and where its top-level `moov` box's body lies
/// (`None` without one); `None` for other files.
pub(super) fn moov_box(path: &Path) -> Option<(std::fs::File, Option<std::ops::Range<u64>>)> {
    iso_layout(path).map(|l| (l.file, l.moov))
}

/// For an ISO base media file, whether a top-level `moov` box is present; `None` for other
/// files.
pub fn iso_bmff_has_moov(path: &Path) -> Option<bool> {
    moov_box(path).map(|(_, moov)| moov.is_some())
}

/// The movie duration an MP4/MOV's `mvhd` box states, ns.
pub fn mp4_duration_ns(path: &Path) -> Option<i64> {
    use std::io::{Read, Seek, SeekFrom};
    let (mut f, moov) = moov_box(path)?;
    let moov = moov?;
    // Look through the moov box's children for mvhd (usually the first).
    let mut child = moov.start;
    while child + 8 <= moov.end {
        f.seek(SeekFrom::Start(child)).ok()?;
        let mut c = [0u8; 40];
        let n = f.read(&mut c).ok()?;
        if n < 8 {
            return None;
        }
        let size = u32::from_be_bytes(c[..4].try_into().ok()?) as u64;
        if &c[4..8] == b"mvhd" && n >= 40 {
            let (scale, dur) = if c[8] == 1 {
                (u32::from_be_bytes(c[28..32].try_into().ok()?) as u64, u64::from_be_bytes(c[32..40].try_into().ok()?))
            } else {
                (
                    u32::from_be_bytes(c[20..24].try_into().ok()?) as u64,
                    u32::from_be_bytes(c[24..28].try_into().ok()?) as u64,
                )
            };
            return (scale > 0).then(|| (dur as u128 * 1_000_000_000 / scale as u128) as i64);
        }
        if size < 8 {
            return None;
        }
        child += size;
    }
    None
}
