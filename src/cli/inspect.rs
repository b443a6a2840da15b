//! `dashflow inspect PATH`: what a drive, a folder of drives or one file holds, before any
//! pipeline runs. Per video file: container, codec, size, frame rate, duration (GStreamer's
//! discoverer), start time and where it came from (the drive's metadata file, the file name, or
//! the container's creation time), and faults (empty, no `moov` index with the seconds a
//! salvage would recover, unreadable). Per CAN log: format, frames, malformed lines, time span,
//! message ids with their rates (and whether a DBC knows them), gaps. Per drive: the spans of
//! video and of CAN on the CAN clock (the camera offset from the drive's metadata where it
//! gives one) and their overlap.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow::array::AsArray;
use arrow::datatypes::{TimestampNanosecondType, UInt8Type, UInt32Type};
use serde::Serialize;

use crate::can::dbc::Database;
use crate::can::reader::{LogFormat, LogReader};

/// File name extensions taken as video.
pub const VIDEO_EXTENSIONS: &[&str] = &["mp4", "mov", "m4v", "mkv", "avi", "ts", "webm", "h264", "h265"];
/// File name extensions taken as CAN logs.
pub const CAN_EXTENSIONS: &[&str] = &["csv", "log"];

/// How to inspect.
#[derive(Debug, Clone)]
pub struct Options {
    /// The DBC whose messages the CAN ids are checked against.
    pub dbc: Option<std::sync::Arc<Database>>,
    /// A silence between two CAN frames longer than this is a gap, seconds.
    pub gap_s: f64,
    /// The per-drive metadata file (video start times, camera offset).
    pub metadata_file: String,
}

impl Default for Options {
    fn default() -> Self {
        Self { dbc: None, gap_s: 1.0, metadata_file: "drive.json".into() }
    }
}

/// One video file.
#[derive(Debug, Clone, Serialize, Default)]
pub struct VideoReport {
    /// The file.
    pub path: PathBuf,
    /// Container format, as GStreamer names it.
    pub container: Option<String>,
    /// Video codec.
    pub codec: Option<String>,
    /// Frame size.
    pub width: Option<u32>,
    /// Frame size.
    pub height: Option<u32>,
    /// Frames per second the stream states.
    pub fps: Option<f64>,
    /// Duration, seconds.
    pub duration_s: Option<f64>,
    /// Start, ns since the epoch (camera clock).
    pub start_ns: Option<i64>,
    /// The start in UTC, ISO 8601.
    pub start: Option<String>,
    /// Where the start came from: `metadata`, `file name` or `container`.
    pub start_from: Option<&'static str>,
    /// What is wrong with it.
    pub faults: Vec<String>,
}

/// Frames of one message id in a CAN log.
#[derive(Debug, Clone, Serialize)]
pub struct IdReport {
    /// Bus.
    pub bus: u8,
    /// Frame id.
    pub id: u32,
    /// Frames.
    pub frames: u64,
    /// Mean rate over its own first to last frame, Hz.
    pub rate_hz: Option<f64>,
    /// The DBC's message of this id (with a DBC).
    pub message: Option<String>,
}

/// A silence in a CAN log.
#[derive(Debug, Clone, Serialize)]
pub struct Gap {
    /// Last frame before, ns.
    pub from_ns: i64,
    /// First frame after, ns.
    pub to_ns: i64,
    /// Seconds.
    pub seconds: f64,
}

/// One CAN log.
#[derive(Debug, Clone, Serialize, Default)]
pub struct CanReport {
    /// The file.
    pub path: PathBuf,
    /// `strym_csv` or `candump`.
    pub format: Option<&'static str>,
    /// Frames read.
    pub frames: u64,
    /// Lines skipped as malformed.
    pub bad_lines: u64,
    /// First and last frame, ns since the epoch.
    pub first_ns: Option<i64>,
    /// Last frame.
    pub last_ns: Option<i64>,
    /// Ids seen, by bus and id.
    pub ids: Vec<IdReport>,
    /// Of the ids seen, those the DBC knows (with a DBC).
    pub ids_known: Option<usize>,
    /// Silences longer than the gap threshold.
    pub gaps: Vec<Gap>,
    /// Why the file could not be read, if it could not.
    pub error: Option<String>,
}

/// One drive.
#[derive(Debug, Clone, Serialize, Default)]
pub struct DriveReport {
    /// Drive id (its folder's name).
    pub drive: String,
    /// Its folder.
    pub dir: PathBuf,
    /// Video files in start order.
    pub videos: Vec<VideoReport>,
    /// CAN logs.
    pub can_logs: Vec<CanReport>,
    /// Camera clock minus CAN clock, ns, from the metadata (`camera_offset_ns`).
    pub camera_offset_ns: Option<i64>,
    /// Seconds of video.
    pub video_s: f64,
    /// Seconds from the first to the last CAN frame.
    pub can_s: f64,
    /// Seconds where both exist (video spans moved onto the CAN clock).
    pub overlap_s: Option<f64>,
    /// Silences of more than a second between one video file's end and the next one's start
    /// (camera clock).
    pub video_gaps: Vec<Gap>,
    /// The spans where both exist, on the CAN clock, ns: video files less than a second apart
    /// joined, cut to the CAN logs' spans.
    pub both: Vec<(i64, i64)>,
}

/// What a path holds.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Report {
    /// The drives found (a file alone is a drive of one file).
    pub drives: Vec<DriveReport>,
}

/// Inspects `path`: a video file or CAN log, a drive folder (files directly in it), or a folder
/// of drive folders.
pub fn inspect(path: &Path, opts: &Options) -> Result<Report, String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if meta.is_file() {
        let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        return Ok(Report { drives: vec![drive(&dir, vec![path.to_path_buf()], opts)] });
    }
    let mut own = Vec::new();
    let mut subdirs = Vec::new();
    let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| format!("{}: {e}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            subdirs.push(p);
        } else if kind(&p).is_some() {
            own.push(p);
        }
    }
    let mut drives = Vec::new();
    if !own.is_empty() {
        drives.push(drive(path, own, opts));
    }
    for d in subdirs {
        let files = drive_files(&d);
        if !files.is_empty() {
            drives.push(drive(&d, files, opts));
        }
    }
    if drives.is_empty() {
        return Err(format!("{}: no video file or CAN log in it or in its subfolders", path.display()));
    }
    Ok(Report { drives })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Video,
    Can,
}

fn kind(p: &Path) -> Option<Kind> {
    let ext = p.extension()?.to_string_lossy().to_ascii_lowercase();
    if VIDEO_EXTENSIONS.contains(&ext.as_str()) {
        Some(Kind::Video)
    } else if CAN_EXTENSIONS.contains(&ext.as_str()) {
        Some(Kind::Can)
    } else {
        None
    }
}

fn drive_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file() && kind(p).is_some()).collect())
        .unwrap_or_default();
    files.sort();
    files
}

/// A number from a drive's metadata file (or, for generated drives, `synth.json`).
fn metadata_value(dir: &Path, opts: &Options, key: &str) -> Option<serde_json::Value> {
    [opts.metadata_file.as_str(), "synth.json"].iter().find_map(|f| {
        let text = std::fs::read_to_string(dir.join(f)).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        v.get(key).cloned()
    })
}

/// The report of the drive in `dir` made of `files` (video files and CAN logs, by extension).
pub fn drive(dir: &Path, files: Vec<PathBuf>, opts: &Options) -> DriveReport {
    let mut r = DriveReport {
        drive: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        dir: dir.to_path_buf(),
        camera_offset_ns: metadata_value(dir, opts, "camera_offset_ns").and_then(|v| v.as_i64()),
        ..Default::default()
    };
    for f in &files {
        match kind(f) {
            Some(Kind::Video) => r.videos.push(video(f, &files, opts)),
            Some(Kind::Can) => r.can_logs.push(can_log(f, opts)),
            None => {}
        }
    }
    r.videos.sort_by_key(|v| (v.start_ns.unwrap_or(i64::MAX), v.path.clone()));
    // Spans on the CAN clock: video start minus the camera offset.
    let offset = r.camera_offset_ns.unwrap_or(0);
    let video: Vec<(i64, i64)> = r
        .videos
        .iter()
        .filter_map(|v| {
            let s = v.start_ns? - offset;
            Some((s, s + (v.duration_s? * 1e9) as i64))
        })
        .collect();
    let can: Vec<(i64, i64)> = r.can_logs.iter().filter_map(|c| Some((c.first_ns?, c.last_ns?))).collect();
    for w in video.windows(2) {
        if w[1].0 - w[0].1 > 1_000_000_000 {
            let (from_ns, to_ns) = (w[0].1 + offset, w[1].0 + offset);
            r.video_gaps.push(Gap { from_ns, to_ns, seconds: (to_ns - from_ns) as f64 / 1e9 });
        }
    }
    // (+ 0.0: an empty sum is -0.0.)
    r.video_s = r.videos.iter().filter_map(|v| v.duration_s).sum::<f64>() + 0.0;
    r.can_s = can.iter().map(|(a, b)| (b - a) as f64 / 1e9).sum::<f64>() + 0.0;
    // Video files less than a second apart make one span.
    let mut joined: Vec<(i64, i64)> = Vec::new();
    for &(a, b) in &video {
        match joined.last_mut() {
            Some(last) if a - last.1 <= 1_000_000_000 => last.1 = last.1.max(b),
            _ => joined.push((a, b)),
        }
    }
    r.both = joined
        .iter()
        .flat_map(|v| can.iter().map(move |c| (v.0.max(c.0), v.1.min(c.1))))
        .filter(|(a, b)| b > a)
        .collect();
    if !video.is_empty() && !can.is_empty() {
        r.overlap_s = Some(r.both.iter().map(|(a, b)| (b - a) as f64 / 1e9).sum::<f64>() + 0.0);
    }
    r
}

/// Inspects one video file of a drive whose files are `drive_files` (a cut file is salvaged with
/// the configuration of one of them, as a run does).
pub fn video(path: &Path, drive_files: &[PathBuf], opts: &Options) -> VideoReport {
    let mut r = VideoReport { path: path.to_path_buf(), ..Default::default() };
    match std::fs::metadata(path) {
        Ok(m) if m.len() == 0 => {
            r.faults.push("empty file".into());
            return r;
        }
        Ok(_) => {}
        Err(e) => {
            r.faults.push(format!("unreadable: {e}"));
            return r;
        }
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let from_meta = path
        .parent()
        .and_then(|d| metadata_value(d, opts, "video_start"))
        .and_then(|m| m.get(&name).and_then(|s| s.as_f64()))
        .map(|s| (s * 1e9).round() as i64);
    (r.start_ns, r.start_from) = match (from_meta, crate::stages::video_decode::start_from_name(&name)) {
        (Some(t), _) => (Some(t), Some("metadata")),
        (None, Some(t)) => (Some(t), Some("file name")),
        _ => (None, None),
    };
    if crate::video::iso_bmff_has_moov(path) == Some(false) {
        // GStreamer cannot open it; a run salvages what its `mdat` holds.
        match crate::video::salvage::plan(path, drive_files) {
            Ok(s) => {
                r.duration_s = Some(s.seconds());
                (r.width, r.height) = (Some(s.width as u32), Some(s.height as u32));
                r.faults.push(format!(
                    "no moov index (cut before the recording was closed): {:.1} s of frames can be salvaged",
                    s.seconds()
                ));
            }
            Err(why) => r
                .faults
                .push(format!("no moov index (cut before the recording was closed); nothing salvageable: {why}")),
        }
    } else if let Err(e) = discover(path, &mut r) {
        r.faults.push(e);
    }
    r.start = r.start_ns.map(iso);
    r
}

/// Container, codec, size, rate, duration and creation time through GStreamer's discoverer.
fn discover(path: &Path, r: &mut VideoReport) -> Result<(), String> {
    use gstreamer as gst;
    use gstreamer_pbutils as pbutils;
    use gstreamer_pbutils::prelude::*;
    gst::init().map_err(|e| format!("GStreamer: {e}"))?;
    let abs = std::fs::canonicalize(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let uri = gst::glib::filename_to_uri(&abs, None).map_err(|e| format!("{}: {e}", path.display()))?;
    let d = pbutils::Discoverer::new(gst::ClockTime::from_seconds(20)).map_err(|e| e.to_string())?;
    let info = d.discover_uri(&uri).map_err(|e| format!("unreadable by GStreamer: {e}"))?;
    r.duration_s = info.duration().map(|d| d.nseconds() as f64 / 1e9);
    let container = info.stream_info().and_then(|s| s.downcast::<pbutils::DiscovererContainerInfo>().ok());
    r.container =
        container.as_ref().and_then(|c| c.caps()).map(|c| pbutils::pb_utils_get_codec_description(&c).to_string());
    let videos = info.video_streams();
    let Some(v) = videos.first() else {
        r.faults.push(format!("no video stream ({} audio stream(s))", info.audio_streams().len()));
        return Ok(());
    };
    r.codec = v.caps().map(|c| pbutils::pb_utils_get_codec_description(&c).to_string());
    (r.width, r.height) = (Some(v.width()), Some(v.height()));
    let fr = v.framerate();
    r.fps = (fr.numer() > 0 && fr.denom() > 0).then(|| fr.numer() as f64 / fr.denom() as f64);
    if r.start_ns.is_none()
        && let Some(dt) = container
            .as_ref()
            .and_then(|c| c.tags())
            .or_else(|| v.tags())
            .and_then(|t| t.get::<gst::tags::DateTime>().map(|d| d.get().clone()))
        && let Ok(g) = dt.to_g_date_time()
    {
        r.start_ns = Some(g.to_unix() * 1_000_000_000 + i64::from(g.microsecond()) * 1000);
        r.start_from = Some("container");
    }
    Ok(())
}

/// Inspects one CAN log.
pub fn can_log(path: &Path, opts: &Options) -> CanReport {
    let mut r = CanReport { path: path.to_path_buf(), ..Default::default() };
    let mut reader = match LogReader::open(path, LogFormat::Auto, 1 << 16) {
        Ok(x) => x,
        Err(e) => {
            r.error = Some(e.to_string());
            return r;
        }
    };
    r.format = Some(match reader.format() {
        LogFormat::Candump => "candump",
        _ => "strym_csv",
    });
    // (bus, id) -> (frames, first, last)
    let mut ids: BTreeMap<(u8, u32), (u64, i64, i64)> = BTreeMap::new();
    let mut last: Option<i64> = None;
    let gap_ns = (opts.gap_s * 1e9) as i64;
    loop {
        let b = match reader.next_batch() {
            Ok(Some(b)) => b,
            Ok(None) => break,
            Err(e) => {
                r.error = Some(e.to_string());
                break;
            }
        };
        let (Some(t), Some(bus), Some(id)) = (
            b.column(0).as_primitive_opt::<TimestampNanosecondType>(),
            b.column(1).as_primitive_opt::<UInt8Type>(),
            b.column(2).as_primitive_opt::<UInt32Type>(),
        ) else {
            break;
        };
        for i in 0..b.num_rows() {
            let ts = t.value(i);
            if let Some(l) = last
                && ts - l > gap_ns
            {
                r.gaps.push(Gap { from_ns: l, to_ns: ts, seconds: (ts - l) as f64 / 1e9 });
            }
            last = Some(last.map_or(ts, |l| l.max(ts)));
            r.first_ns = Some(r.first_ns.map_or(ts, |f| f.min(ts)));
            let e = ids.entry((bus.value(i), id.value(i))).or_insert((0, ts, ts));
            e.0 += 1;
            e.1 = e.1.min(ts);
            e.2 = e.2.max(ts);
        }
        r.frames += b.num_rows() as u64;
    }
    r.last_ns = last;
    r.bad_lines = reader.report().bad_lines;
    let db = opts.dbc.as_deref();
    r.ids = ids
        .into_iter()
        .map(|((bus, id), (n, a, b))| IdReport {
            bus,
            id,
            frames: n,
            rate_hz: (n > 1 && b > a).then(|| (n - 1) as f64 / ((b - a) as f64 / 1e9)),
            message: db.and_then(|d| d.index_of(id)).map(|m| db.expect("db").messages[m].name.clone()),
        })
        .collect();
    r.ids_known = db.map(|_| r.ids.iter().filter(|i| i.message.is_some()).count());
    r
}

/// ns since the epoch in UTC, ISO 8601 to the millisecond.
pub fn iso(ns: i64) -> String {
    let secs = ns.div_euclid(1_000_000_000);
    let ms = ns.rem_euclid(1_000_000_000) / 1_000_000;
    let s = crate::synth::video::stamp(secs);
    format!("{}T{}.{ms:03}Z", &s[..10], s[11..].replace('-', ":"))
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let opt = |x: Option<f64>, unit: &str| x.map_or("-".to_string(), |v| format!("{v:.1}{unit}"));
        for d in &self.drives {
            writeln!(f, "drive {} ({})", d.drive, d.dir.display())?;
            for v in &d.videos {
                let name = v.path.file_name().unwrap_or_default().to_string_lossy();
                let size = match (v.width, v.height) {
                    (Some(w), Some(h)) => format!("{w}x{h}"),
                    _ => "-".into(),
                };
                writeln!(
                    f,
                    "  video {name}: {} / {}, {size}, {} fps, {}, start {} ({})",
                    v.container.as_deref().unwrap_or("-"),
                    v.codec.as_deref().unwrap_or("-"),
                    v.fps.map_or("-".into(), |x| format!("{x:.2}")),
                    opt(v.duration_s, " s"),
                    v.start.as_deref().unwrap_or("-"),
                    v.start_from.unwrap_or("unknown"),
                )?;
                for fault in &v.faults {
                    writeln!(f, "    fault: {fault}")?;
                }
            }
            for c in &d.can_logs {
                let name = c.path.file_name().unwrap_or_default().to_string_lossy();
                if let Some(e) = &c.error {
                    writeln!(f, "  can   {name}: {e}")?;
                    if c.frames == 0 {
                        continue;
                    }
                }
                let span = match (c.first_ns, c.last_ns) {
                    (Some(a), Some(b)) => format!("{} to {} ({:.1} s)", iso(a), iso(b), (b - a) as f64 / 1e9),
                    _ => "-".into(),
                };
                let known = c.ids_known.map_or(String::new(), |k| format!(", {k} in the DBC"));
                let longest = c.gaps.iter().map(|g| g.seconds).fold(0.0, f64::max);
                writeln!(
                    f,
                    "  can   {name}: {}, {} frames, {} malformed lines, {span}, {} ids{known}, {} gaps over the threshold{}",
                    c.format.unwrap_or("-"),
                    c.frames,
                    c.bad_lines,
                    c.ids.len(),
                    c.gaps.len(),
                    if c.gaps.is_empty() { String::new() } else { format!(" (longest {longest:.1} s)") },
                )?;
                for i in &c.ids {
                    writeln!(
                        f,
                        "    bus {} 0x{:03x} {:<24} {:>8} frames {:>8}",
                        i.bus,
                        i.id,
                        i.message.as_deref().unwrap_or(if c.ids_known.is_some() { "(not in the DBC)" } else { "" }),
                        i.frames,
                        i.rate_hz.map_or("-".into(), |r| format!("{r:.1} Hz")),
                    )?;
                }
            }
            for g in &d.video_gaps {
                writeln!(f, "  no video for {:.1} s from {} (between two files)", g.seconds, iso(g.from_ns))?;
            }
            let offset =
                d.camera_offset_ns.map_or("none in its metadata".to_string(), |o| format!("{:+.3} s", o as f64 / 1e9));
            writeln!(
                f,
                "  video {:.1} s, CAN {:.1} s, both {} (camera offset {offset})",
                d.video_s,
                d.can_s,
                opt(d.overlap_s, " s")
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso_times() {
        assert_eq!(iso(1_580_740_271_500_000_000), "2020-02-03T14:31:11.500Z");
        assert_eq!(iso(0), "1970-01-01T00:00:00.000Z");
    }

    #[test]
    fn a_candump_log_gives_its_ids_rates_and_gaps() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("can.log");
        let mut text = String::new();
        for k in 0..100 {
            // 0x0b4 at 10 Hz, 0x2e4 at 5 Hz, and a 3 s silence after 5 s.
            let t = 1000.0 + k as f64 * 0.1 + if k >= 50 { 3.0 } else { 0.0 };
            text += &format!("({t:.6}) can0 0B4#0102030405060708\n");
            if k % 2 == 0 {
                text += &format!("({:.6}) can0 2E4#0102\n", t + 0.01);
            }
        }
        text += "garbage\n";
        std::fs::write(&p, text).unwrap();
        let r = can_log(&p, &Options::default());
        assert_eq!(r.format, Some("candump"));
        assert_eq!((r.frames, r.bad_lines, r.ids.len()), (150, 1, 2), "{r:?}");
        assert!((r.ids[0].rate_hz.unwrap() - 99.0 / 12.9).abs() < 1e-6, "{:?}", r.ids[0]);
        assert_eq!(r.gaps.len(), 1);
        assert!((r.gaps[0].seconds - 3.1).abs() < 1e-6, "{:?}", r.gaps);
        assert_eq!(r.ids_known, None);
    }
}
