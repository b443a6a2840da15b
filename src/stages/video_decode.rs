//! `video_decode`: each drive's video files, decoded by GStreamer into a frames table at a fixed
//! rate and size (see [`crate::video`]).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use arrow::array::{
    ArrayRef, BinaryArray, FixedSizeBinaryArray, Int64Array, StringArray, TimestampNanosecondArray, UInt64Array,
};
use arrow::buffer::{Buffer, MutableBuffer};
use arrow::datatypes::{DataType, SchemaRef};
use arrow::record_batch::RecordBatch;
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::domain::schema::TableKind;
use crate::domain::schema::{encoded_frames_schema, frames_schema};
use crate::stage::{
    CoreBudget, Counter, DriveCtx, DriveOutline, Instance, Issue, Out, Port, Progress, Reason, Report, Source, Stage,
    StageCounts, WorkerCtx, Yield,
};
use crate::video::{Encoding, Resize, VideoError, VideoOptions, VideoReader};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "video_decode",
    inputs: &[],
    parse,
    keys: super::keys_of::<VideoDecodeSpec>,
    counters: &[&VIDEO_FRAMES, &VIDEO_FILES],
};

/// Frames out of the video files.
pub static VIDEO_FRAMES: Counter = Counter { name: "video_frames", about: "video frames out" };
/// Video files read.
pub static VIDEO_FILES: Counter = Counter { name: "video_files", about: "video files read" };

/// `video_decode` configuration.
#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VideoDecodeSpec {
    /// Globs of the video files in a drive folder (default: the `drives.video` globs).
    #[serde(default)]
    pub files: Vec<String>,
    /// Output frames per second.
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// Output width (the frame is stretched to it, like the paper's square frames).
    #[serde(default = "default_size")]
    pub width: u32,
    /// Output height.
    #[serde(default = "default_size")]
    pub height: u32,
    /// Decoder threads per file: `auto` (default) shares the run's cores among the busy
    /// workers (single-threaded when every core has a drive, parallel chunks when some are
    /// idle); a number fixes it (2 or more: parallel chunks). Each libav decoder runs on one
    /// thread whatever the number, so that damaged frames do not depend on it.
    #[serde(default)]
    pub threads: Threads,
    /// Decoded frames queued ahead of the dataflow (the per-file memory bound).
    #[serde(default = "default_queue")]
    pub queue_frames: u32,
    /// Output frames per record batch.
    #[serde(default = "default_batch")]
    pub batch_frames: usize,
    /// Seconds with no byte read from the file and no frame decoded after which the file is
    /// abandoned as `stalled` (a read that does not return); a slow read or a slow decoder
    /// that goes on is waited for.
    #[serde(default = "default_stall")]
    pub stall_timeout_s: u64,
    /// `stretch` (default, like the paper), `letterbox` or `center_crop`.
    #[serde(default)]
    pub resize: Resize,
    /// `tensor` (default: raw RGB, `H * W * 3` bytes per frame), `jpeg` or `png` (an `image`
    /// binary column instead).
    #[serde(default)]
    pub encoding: Encoding,
    /// Which video stream of files with several, from 0 (default: the first).
    #[serde(default)]
    pub video_stream: u32,
    /// `auto` (default): frames turned as the file's rotation tag says (a phone recording
    /// upright comes out upright, as players show it); `ignore`: as stored.
    #[serde(default)]
    pub rotation: crate::video::Rotation,
    /// `true` (default): pictures that no output time falls on are not decoded when no other
    /// picture references them (most B-frames), and marked decode-only when one does (which
    /// GStreamer 1.22 ignores). On a clean stream the frames out are byte for byte those of
    /// `false`, which decodes every picture; in a damaged stretch (rows flagged
    /// `decode_errors`) the decoder's concealment draws on the pictures it decoded, so they
    /// may differ from `false`'s, though never with the workers or the cores.
    #[serde(default = "super::yes")]
    pub skip_unshown: bool,
}

/// `threads:` of `video_decode`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Threads {
    /// From the run's core budget, per file.
    #[default]
    Auto,
    /// Fixed: parallel chunks from 2 (0 and 1: one pipeline).
    Fixed(u32),
}

impl schemars::JsonSchema for Threads {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Threads".into()
    }

    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "description": "`auto` (from the run's core budget, per file) or a number of decoder threads",
            "anyOf": [{"const": "auto"}, {"type": "integer", "minimum": 0}]
        })
    }
}

impl<'de> Deserialize<'de> for Threads {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Threads;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("`auto` or a number of threads")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Threads, E> {
                u32::try_from(v)
                    .map(Threads::Fixed)
                    .map_err(|_| E::custom(format!("expected `auto` or a number of threads, found `{v}`")))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Threads, E> {
                u32::try_from(v)
                    .map(Threads::Fixed)
                    .map_err(|_| E::custom(format!("expected `auto` or a number of threads, found `{v}`")))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Threads, E> {
                match v {
                    "auto" => Ok(Threads::Auto),
                    _ => Err(E::custom(format!("expected `auto` or a number of threads, found `{v}`"))),
                }
            }
        }
        d.deserialize_any(V)
    }
}

impl Threads {
    /// Decoder threads for the next file, given the cores the worker may use now.
    pub fn for_file(self, cores: &CoreBudget) -> u32 {
        match self {
            Threads::Fixed(n) => n,
            Threads::Auto => cores.share() as u32,
        }
    }
}

fn default_fps() -> u32 {
    5
}
fn default_size() -> u32 {
    256
}
fn default_queue() -> u32 {
    4
}
fn default_batch() -> usize {
    8
}
fn default_stall() -> u64 {
    30
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, _inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: VideoDecodeSpec = stage_config(node, ctx.problems)?;
    let pos = |k: &str| super::pos_of(node, k);
    let mut ok = true;
    for (key, v, lo, hi) in
        [("fps", spec.fps, 1, 1000), ("width", spec.width, 8, 8192), ("height", spec.height, 8, 8192)]
    {
        if !(lo..=hi).contains(&v) {
            ctx.problems.at(pos(key), format!("`{key}` {v} is outside {lo}..={hi}"));
            ok = false;
        }
    }
    if spec.batch_frames == 0 || spec.queue_frames == 0 || spec.stall_timeout_s == 0 {
        ctx.problems.at(node.pos, "`batch_frames`, `queue_frames` and `stall_timeout_s` must be at least 1");
        ok = false;
    }
    for g in &spec.files {
        if let Err(e) = globset::Glob::new(g) {
            ctx.problems.at(pos("files"), format!("bad glob `{g}`: {e}"));
            ok = false;
        }
    }
    if !ok {
        return None;
    }
    let globs = super::globs_or(&spec.files, &ctx.drives.video);
    Some(Arc::new(VideoDecode::new(spec, globs, ctx.drives.metadata.clone())))
}

/// The validated stage.
#[derive(Debug)]
pub struct VideoDecode {
    spec: VideoDecodeSpec,
    globs: Vec<String>,
    metadata_file: String,
    ports: [Port; 1],
}

impl VideoDecode {
    /// The stage for `spec`, reading files matching `globs`, start times from `metadata_file`.
    pub fn new(spec: VideoDecodeSpec, globs: Vec<String>, metadata_file: String) -> Self {
        let (table, schema) = match spec.encoding {
            Encoding::Tensor => (TableKind::VideoFrames, frames_schema(spec.height, spec.width)),
            e => (TableKind::VideoFramesEncoded, encoded_frames_schema(spec.height, spec.width, e)),
        };
        // The frame rate travels with the schema, for the stages that cut time into frames.
        let meta = std::collections::HashMap::from([("dashflow.fps".to_string(), spec.fps.to_string())]);
        let schema = Arc::new(arrow::datatypes::Schema::new_with_metadata(schema.fields().clone(), meta));
        Self { ports: [Port::new("frames", table, schema)], spec, globs, metadata_file }
    }
}

impl Stage for VideoDecode {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let (frames, files) = (c.get(&VIDEO_FRAMES), c.get(&VIDEO_FILES));
        r.field(VIDEO_FRAMES.name, frames);
        r.field(VIDEO_FILES.name, files);
        if files > 0 {
            r.line(format!("video:       {frames} frames out from {files} files"));
        }
        r
    }

    fn forecast(&self, drive: &DriveOutline<'_>) -> Vec<Yield> {
        vec![Yield::Frames((drive.video_s * f64::from(self.spec.fps)).floor() as u64)]
    }

    fn instantiate(&self, worker: &WorkerCtx) -> Instance {
        let opts = self.spec.options();
        Instance::Source(Box::new(VideoSource {
            globs: crate::run::drive::globset(&self.globs).expect("validated globs"),
            schema: self.ports[0].schema.clone(),
            metadata_file: self.metadata_file.clone(),
            batch_frames: self.spec.batch_frames,
            threads: self.spec.threads,
            cores: worker.cores.clone(),
            period_ns: (1_000_000_000 * opts.fps_den.max(1) / opts.fps_num.max(1)) as i64,
            opts,
            files: VecDeque::new(),
            current: None,
            prev_end: None,
        }))
    }
}

/// Start time of a video file, ns since the epoch: from the drive's metadata file
/// (`{"video_start": {"file.mp4": 1580740271.5}}`, epoch seconds), else from a date and time in
/// the file name (`..._2020-02-03_14-31-11.mp4`, `20200203T143111`, taken as UTC). Without
/// either, the container's creation time is used (see `VideoFile::next_batch`).
pub fn file_start_ns(path: &Path, metadata_file: &str) -> Option<i64> {
    let name = path.file_name()?.to_string_lossy().into_owned();
    let meta = path.parent().map(|d| d.join(metadata_file));
    if let Some(text) = meta.and_then(|m| std::fs::read_to_string(m).ok())
        && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
        && let Some(secs) = v.get("video_start").and_then(|m| m.get(&name)).and_then(|s| s.as_f64())
    {
        return Some((secs * 1e9).round() as i64);
    }
    start_from_name(&name)
}

/// Orders a drive's videos by start time (metadata, then file name); files without one keep
/// their name order after those with one.
pub fn start_order(files: &mut [PathBuf], metadata_file: &str) {
    files.sort_by_cached_key(|p| (file_start_ns(p, metadata_file).unwrap_or(i64::MAX), p.clone()));
}

/// A `YYYY MM DD HH MM SS` run in a file name (any single separators, or none).
pub fn start_from_name(name: &str) -> Option<i64> {
    let bytes = name.as_bytes();
    for start in (0..bytes.len()).filter(|&i| bytes[i].is_ascii_digit()) {
        // Take 14 digits allowing one separator between groups.
        let mut got = Vec::with_capacity(14);
        let mut i = start;
        let groups = [4usize, 2, 2, 2, 2, 2];
        let mut ok = true;
        for (g, &len) in groups.iter().enumerate() {
            if g > 0 && i < bytes.len() && !bytes[i].is_ascii_digit() {
                i += 1;
            }
            for _ in 0..len {
                if i < bytes.len() && bytes[i].is_ascii_digit() {
                    got.push(bytes[i] - b'0');
                    i += 1;
                } else {
                    ok = false;
                }
            }
        }
        if !ok {
            continue;
        }
        let n = |a: usize, b: usize| got[a..b].iter().fold(0i64, |v, &d| v * 10 + d as i64);
        let (y, mo, d, h, mi, s) = (n(0, 4), n(4, 6), n(6, 8), n(8, 10), n(10, 12), n(12, 14));
        if !(1990..=2200).contains(&y)
            || !(1..=12).contains(&mo)
            || !(1..=31).contains(&d)
            || h > 23
            || mi > 59
            || s > 60
        {
            continue;
        }
        return Some((days_from_civil(y, mo, d) * 86_400 + h * 3600 + mi * 60 + s) * 1_000_000_000);
    }
    None
}

/// Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's algorithm).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// One worker's `video_decode`: a drive's files one after the other.
struct VideoSource {
    globs: globset::GlobSet,
    schema: SchemaRef,
    metadata_file: String,
    batch_frames: usize,
    threads: Threads,
    cores: Arc<CoreBudget>,
    opts: VideoOptions,
    /// Output frame period, ns.
    period_ns: i64,
    files: VecDeque<PathBuf>,
    current: Option<VideoFile>,
    /// The previous file of the drive and when its frames ended (ns since the epoch).
    prev_end: Option<(String, i64)>,
}

struct VideoFile {
    reader: VideoReader,
    file: String,
    start_ns: Option<i64>,
    frames: u64,
    /// Presentation time of the last frame out, ns from the file start.
    last_pts: Option<i64>,
}

/// A drive's videos that leave more than this between one file's last frame and the next
/// file's start are reported (`video_gap`): a file is missing, or failed.
pub const GAP_NS: i64 = 2_000_000_000;

impl Source for VideoSource {
    fn start_drive(&mut self, drive: &DriveCtx, out: &mut Out) {
        self.prev_end = None;
        self.current = None;
        let mut files = super::source_files(drive, &self.globs, Reason::NoVideoFiles, "video", out);
        start_order(&mut files, &self.metadata_file);
        self.opts.drive_files = files.clone();
        self.files = files.into();
    }

    fn poll(&mut self, drive: &DriveCtx, budget: usize, out: &mut Out) -> Progress {
        let mut emitted = 0;
        while emitted < budget {
            if self.current.is_none() {
                let Some(path) = self.files.pop_front() else { return Progress::Done };
                self.open(drive, &path, out);
                continue;
            }
            let cur = self.current.as_mut().expect("open file");
            match next_batch(cur, &self.schema, self.batch_frames) {
                Some(b) => {
                    out.batch(0, b);
                    emitted += 1;
                }
                None => {
                    let done = self.current.take().expect("open file");
                    self.finish(drive, done, out);
                    // The file's pipeline is gone: what its threads freed goes back.
                    crate::run::memory::release_free_memory();
                }
            }
        }
        if self.current.is_none() && self.files.is_empty() { Progress::Done } else { Progress::More }
    }
}

impl VideoSource {
    fn open(&mut self, drive: &DriveCtx, path: &Path, out: &mut Out) {
        let opts = VideoOptions { threads: self.threads.for_file(&self.cores), ..self.opts.clone() };
        tracing::debug!(drive = %drive.id, file = %path.display(), threads = opts.threads, "decoding video");
        match VideoReader::open(path, &opts) {
            Ok(mut reader) => {
                // A core that frees up while the file decodes on one is taken.
                if self.threads == Threads::Auto && opts.threads <= 1 {
                    let cores = self.cores.clone();
                    reader.share_cores(move || cores.share());
                }
                self.current = Some(VideoFile {
                    reader,
                    file: path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
                    start_ns: file_start_ns(path, &self.metadata_file),
                    frames: 0,
                    last_pts: None,
                })
            }
            Err(e) => out.issue(Issue::new(drive, e.code, e.message).file(path)),
        }
    }

    fn finish(&mut self, drive: &DriveCtx, mut f: VideoFile, out: &mut Out) {
        let k = f.reader.skipped();
        tracing::debug!(
            drive = %drive.id,
            file = %f.file,
            frames = f.frames,
            left_out = k.left_out,
            decode_only = k.decode_only,
            misjudged = k.misjudged,
            split_at = ?f.reader.split_at(),
            "video file done"
        );
        out.count(&VIDEO_FRAMES, f.frames as i64);
        out.count(&VIDEO_FILES, 1);
        // Timestamp jumps inside the file: no frames were filled in across them.
        for (before, after) in f.reader.take_jumps() {
            let msg = if after < before {
                format!(
                    "the timestamps jump back by {:.1} s after {:.1} s of the file (a camera clock reset); its output goes on after the last frame, nothing dropped",
                    (before - after) as f64 / 1e9,
                    before as f64 / 1e9
                )
            } else {
                format!(
                    "the timestamps jump by {:.1} s after {:.1} s of the file (a camera clock reset or a stream discontinuity); its output resumes at the new time, nothing filled in",
                    (after - before) as f64 / 1e9,
                    before as f64 / 1e9
                )
            };
            out.issue(Issue::new(drive, Reason::VideoGap, msg).file(f.reader.path()));
        }
        let damage = f.reader.damage();
        if damage.decode_error_rows + damage.frozen_rows > 0 {
            let (code, what) = if damage.decode_error_rows > 0 {
                (Reason::DecodeErrors, "damaged stream")
            } else {
                (Reason::Frozen, "frames missing from the stream")
            };
            let msg = format!(
                "{what}: {} of {} rows decoded after decoder errors ({} errors logged by the decoder), {} frozen (showing a frame over {} source frame periods old); flagged in `frame_fault`",
                damage.decode_error_rows,
                f.frames,
                damage.decoder_errors,
                damage.frozen_rows,
                crate::video::FROZEN_PERIODS
            );
            out.issue(Issue::new(drive, code, msg).file(f.reader.path()));
        }
        if let Some(VideoError { path, code, message, .. }) = f.reader.take_error() {
            let kept =
                if f.frames > 0 { format!(" ({} frames before the fault are kept)", f.frames) } else { String::new() };
            out.fault(Issue::new(drive, code, format!("{message}{kept}")).file(&path));
        }
        // A gap in the drive's video since the previous file's last frame. It lies between
        // files, so the issue names both in its message and no file of its own (the frames of
        // either file are fine).
        if let (Some(start), Some(last)) = (f.start_ns, f.last_pts) {
            if let Some((prev, prev_end)) = &self.prev_end
                && start - prev_end > GAP_NS
            {
                let message = format!(
                    "no video for {:.1} s between the end of {prev} and the start of {} (a file missing or failed?)",
                    (start - prev_end) as f64 / 1e9,
                    f.file
                );
                out.issue(Issue::new(drive, Reason::VideoGap, message));
            }
            self.prev_end = Some((f.file.clone(), start + last + self.period_ns));
        }
    }
}

/// The next batch of frames of a file, or `None` at its end.
fn next_batch(f: &mut VideoFile, schema: &SchemaRef, batch_frames: usize) -> Option<RecordBatch> {
    let mut frames = Vec::with_capacity(batch_frames);
    while frames.len() < batch_frames {
        match f.reader.next_frame() {
            Some(fr) => frames.push(fr),
            None => break,
        }
    }
    if frames.is_empty() {
        return None;
    }
    f.frames += frames.len() as u64;
    f.last_pts = frames.last().map(|fr| fr.pts_ns);
    if f.start_ns.is_none() {
        f.start_ns = f.reader.created_ns();
    }
    let n = frames.len();
    let image: ArrayRef = match schema.field(5).data_type().clone() {
        DataType::FixedSizeBinary(size) => {
            // One copy of each frame into the column's buffer.
            let mut buf = MutableBuffer::with_capacity(n * size as usize);
            for fr in &frames {
                buf.extend_from_slice(&fr.pixels);
            }
            Arc::new(FixedSizeBinaryArray::try_new(size, Buffer::from(buf), None).expect("frames of the output size"))
        }
        _ => Arc::new(BinaryArray::from_iter_values(frames.iter().map(|fr| fr.pixels.as_slice()))),
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![f.file.as_str(); n])),
        Arc::new(UInt64Array::from_iter_values(frames.iter().map(|fr| fr.index))),
        Arc::new(Int64Array::from_iter_values(frames.iter().map(|fr| fr.pts_ns))),
        Arc::new(Int64Array::from_iter_values(frames.iter().map(|fr| fr.source_pts_ns))),
        Arc::new(
            TimestampNanosecondArray::from(
                frames.iter().map(|fr| f.start_ns.map(|s| s + fr.pts_ns)).collect::<Vec<_>>(),
            )
            .with_timezone("UTC"),
        ),
        image,
        arrow::array::new_null_array(&DataType::Utf8, n),
        Arc::new(StringArray::from_iter(frames.iter().map(|fr| fr.fault.map(|r| r.as_str())))),
    ];
    Some(RecordBatch::try_new(schema.clone(), cols).expect("frames schema"))
}

impl VideoDecodeSpec {
    /// Decoder options (threads as for a fixed `threads:`; `auto` gives 0 here and is decided
    /// per file).
    pub fn options(&self) -> VideoOptions {
        VideoOptions {
            fps_num: self.fps as u64,
            fps_den: 1,
            width: self.width,
            height: self.height,
            threads: match self.threads {
                Threads::Fixed(n) => n,
                Threads::Auto => 0,
            },
            max_buffers: self.queue_frames,
            stall_timeout: Duration::from_secs(self.stall_timeout_s),
            resize: self.resize,
            encoding: self.encoding,
            video_stream: self.video_stream,
            rotation: self.rotation,
            drive_files: Vec::new(),
            skip_unshown: self.skip_unshown,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_time_from_file_names() {
        let t = start_from_name("front_2020-02-03_14-31-11.mp4").unwrap();
        assert_eq!(t, 1_580_740_271_000_000_000);
        assert_eq!(start_from_name("20200203T143111.MP4"), Some(t));
        assert_eq!(start_from_name("clip.mp4"), None);
        assert_eq!(start_from_name("cam_1234567890123456.mp4"), None);
    }
}

#[cfg(test)]
mod source_tests {
    use super::*;
    use crate::stage::harness::{run_source, stat};

    fn make_mkv(path: &Path, seconds: u32) {
        let status = std::process::Command::new("gst-launch-1.0")
            .args(["-q", "videotestsrc", &format!("num-buffers={}", seconds * 10), "!"])
            .args(["video/x-raw,width=64,height=48,framerate=10/1", "!", "jpegenc", "!", "matroskamux", "!"])
            .arg("filesink")
            .arg(format!("location={}", path.display()))
            .status()
            .expect("gst-launch-1.0 (scripts/setup.sh installs it)");
        assert!(status.success());
    }

    fn stage() -> VideoDecode {
        let spec: VideoDecodeSpec = serde_json::from_str(r#"{"width": 32, "height": 32, "batch_frames": 4}"#).unwrap();
        VideoDecode::new(spec, vec!["*.mkv".into()], "drive.json".into())
    }

    #[test]
    fn a_drive_becomes_batches_of_frames_and_a_cut_file_a_fault() {
        let tmp = tempfile::tempdir().unwrap();
        make_mkv(&tmp.path().join("cam_2020-02-03_15-00-00.mkv"), 2);
        let bytes = std::fs::read(tmp.path().join("cam_2020-02-03_15-00-00.mkv")).unwrap();
        std::fs::write(tmp.path().join("cam_2020-02-03_15-00-02.mkv"), &bytes[..bytes.len() / 2]).unwrap();
        let out = run_source(&stage(), &DriveCtx::new(0, "d", tmp.path()), 1);
        let rows: Vec<usize> = out.batches.iter().map(|(_, b)| b.num_rows()).collect();
        // 2 s at 5 fps from the whole file, then what the cut one gives before its fault.
        assert_eq!(&rows[..3], &[4, 4, 2], "{rows:?}");
        let cut = stat(&out, &VIDEO_FRAMES) - 10;
        assert!(cut > 0 && cut < 10, "{cut}");
        assert_eq!(stat(&out, &VIDEO_FILES), 2);
        assert_eq!(out.faults.len(), 1, "{:?}", out.issues);
        assert!(out.faults[0].file.as_deref().unwrap().ends_with("15-00-02.mkv"));
        assert_eq!(out.batches[0].1.schema(), stage().outputs()[0].schema);
    }

    #[test]
    fn threads_auto_shares_the_cores_among_busy_workers() {
        let cores = CoreBudget::new(4);
        assert_eq!(Threads::Auto.for_file(&cores), 4);
        for _ in 0..4 {
            cores.set_busy(true);
        }
        assert_eq!(Threads::Auto.for_file(&cores), 1);
        assert_eq!(Threads::Fixed(3).for_file(&cores), 3);
    }
}
