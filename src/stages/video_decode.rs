//! `video_decode`: each drive's video files, decoded by GStreamer into a frames table at a fixed
//! rate and size (see [`crate::video`]).

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use arrow::array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Int64Array, StringArray, TimestampNanosecondArray, UInt8Array,
    UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use serde::Deserialize;

use super::StageSpec;
use crate::can::time_type;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::engine::Item;
use crate::engine::operators::{FileSource, Opener, issue};
use crate::video::{Encoding, Resize, VideoError, VideoOptions, VideoReader};

/// `video_decode` configuration.
#[derive(Debug, Clone, Deserialize)]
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
    /// Decoder threads per file (0: the decoder's default).
    #[serde(default)]
    pub threads: u32,
    /// Decoded frames queued ahead of the dataflow (the per-file memory bound).
    #[serde(default = "default_queue")]
    pub queue_frames: u32,
    /// Output frames per record batch.
    #[serde(default = "default_batch")]
    pub batch_frames: usize,
    /// Seconds without a decoded frame after which a stuck decoder is stopped.
    #[serde(default = "default_stall")]
    pub stall_timeout_s: u64,
    /// `stretch` (default, like the paper), `letterbox` or `center_crop`.
    #[serde(default)]
    pub resize: Resize,
    /// `tensor` (default: raw RGB as `arrow.fixed_shape_tensor`), `jpeg` or `png` (an `image`
    /// binary column instead).
    #[serde(default)]
    pub encoding: Encoding,
    /// Which video stream of files with several, from 0 (default: the first).
    #[serde(default)]
    pub video_stream: u32,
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

pub(crate) fn parse(node: &Node, ctx: &mut Ctx<'_>, _up: Option<&StageSpec>) -> Option<StageSpec> {
    let spec: VideoDecodeSpec = stage_config(node, ctx.problems)?;
    let pos = |k: &str| node.get(k).map_or(node.pos, |(_, v)| v.pos);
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
    ok.then_some(StageSpec::VideoDecode(spec))
}

/// Schema of the frames table of encoded images: `image` (binary) instead of `pixels`, with the
/// format and shape in the field's metadata.
pub fn encoded_frames_schema(height: u32, width: u32, encoding: Encoding) -> SchemaRef {
    let format = if encoding == Encoding::Png { "png" } else { "jpeg" };
    let image = Field::new("image", DataType::Binary, false).with_metadata(HashMap::from([
        ("dashflow.image_format".to_string(), format.to_string()),
        ("dashflow.shape".to_string(), format!("[{height},{width},3]")),
    ]));
    let base = frames_schema(height, width);
    let mut fields: Vec<Field> = base.fields()[..5].iter().map(|f| f.as_ref().clone()).collect();
    fields.push(image);
    fields.push(file_fault_field());
    Arc::new(Schema::new(fields))
}

/// The frames schema for a spec.
pub fn schema_for(height: u32, width: u32, encoding: Encoding) -> SchemaRef {
    match encoding {
        Encoding::Tensor => frames_schema(height, width),
        _ => encoded_frames_schema(height, width, encoding),
    }
}

/// Schema of the frames table for `height x width` RGB frames: the pixels are Arrow's canonical
/// `arrow.fixed_shape_tensor` extension (uint8, shape [H, W, 3]).
pub fn frames_schema(height: u32, width: u32) -> SchemaRef {
    let n = (height * width * 3) as i32;
    // The item field is nullable in the canonical storage type; pyarrow drops the extension
    // from a file whose storage type differs.
    let item = Arc::new(Field::new("item", DataType::UInt8, true));
    let pixels = Field::new("pixels", DataType::FixedSizeList(item, n), false).with_metadata(HashMap::from([
        ("ARROW:extension:name".to_string(), "arrow.fixed_shape_tensor".to_string()),
        ("ARROW:extension:metadata".to_string(), format!("{{\"shape\":[{height},{width},3]}}")),
    ]));
    Arc::new(Schema::new(vec![
        Field::new("source_file", DataType::Utf8, false),
        Field::new("frame_index", DataType::UInt64, false),
        Field::new("pts_ns", DataType::Int64, false),
        Field::new("decoded_pts_ns", DataType::Int64, false),
        Field::new("time", time_type(), true),
        pixels,
        file_fault_field(),
    ]))
}

/// `file_fault`: null, or the reason code of the fault the frame's source file ended with
/// (the frames decoded before a mid-stream fault are kept and flagged; the sink fills it in
/// when the drive is committed).
fn file_fault_field() -> Field {
    Field::new("file_fault", DataType::Utf8, true)
}

/// The contract schema (default 256 x 256).
pub fn default_frames_schema() -> SchemaRef {
    static S: OnceLock<SchemaRef> = OnceLock::new();
    S.get_or_init(|| frames_schema(256, 256)).clone()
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
pub fn start_order(metadata_file: &str) -> crate::engine::operators::Order {
    let metadata_file = metadata_file.to_string();
    Box::new(move |files: &mut Vec<std::path::PathBuf>| {
        files.sort_by_cached_key(|p| (file_start_ns(p, &metadata_file).unwrap_or(i64::MAX), p.clone()));
    })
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

struct VideoFile {
    reader: VideoReader,
    schema: SchemaRef,
    file: String,
    start_ns: Option<i64>,
    batch_frames: usize,
    frames: u64,
    /// Presentation time of the last frame out, ns from the file start.
    last_pts: Option<i64>,
    /// Output frame period, ns.
    period_ns: i64,
    /// Per drive: the previous video file and when its frames ended (ns since the epoch).
    ends: VideoEnds,
}

/// Per drive: the last video file decoded and when its frames ended.
type VideoEnds = Arc<std::sync::Mutex<HashMap<Arc<str>, (String, i64)>>>;

/// A drive's videos that leave more than this between one file's last frame and the next
/// file's start are reported (`video_gap`): a file is missing, or failed.
pub const GAP_NS: i64 = 2_000_000_000;

impl FileSource for VideoFile {
    fn next_batch(&mut self) -> Option<RecordBatch> {
        let mut frames = Vec::with_capacity(self.batch_frames);
        while frames.len() < self.batch_frames {
            match self.reader.next_frame() {
                Some(f) => frames.push(f),
                None => break,
            }
        }
        if frames.is_empty() {
            return None;
        }
        self.frames += frames.len() as u64;
        self.last_pts = frames.last().map(|f| f.pts_ns);
        if self.start_ns.is_none() {
            self.start_ns = self.reader.created_ns();
        }
        let n = frames.len();
        let image: ArrayRef = match self.schema.field(5).data_type().clone() {
            DataType::FixedSizeList(item, size) => {
                let pixels: Vec<u8> = frames.iter().flat_map(|f| f.pixels.iter().copied()).collect();
                Arc::new(FixedSizeListArray::new(item, size, Arc::new(UInt8Array::from(pixels)), None))
            }
            _ => Arc::new(BinaryArray::from_iter_values(frames.iter().map(|f| f.pixels.as_slice()))),
        };
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![self.file.as_str(); n])),
            Arc::new(UInt64Array::from_iter_values(frames.iter().map(|f| f.index))),
            Arc::new(Int64Array::from_iter_values(frames.iter().map(|f| f.pts_ns))),
            Arc::new(Int64Array::from_iter_values(frames.iter().map(|f| f.source_pts_ns))),
            Arc::new(
                TimestampNanosecondArray::from(
                    frames.iter().map(|f| self.start_ns.map(|s| s + f.pts_ns)).collect::<Vec<_>>(),
                )
                .with_timezone("UTC"),
            ),
            image,
            arrow::array::new_null_array(&DataType::Utf8, n),
        ];
        Some(RecordBatch::try_new(self.schema.clone(), cols).expect("frames schema"))
    }

    fn finish(mut self: Box<Self>, drive: &Arc<str>, stage: &str) -> Vec<Item> {
        let mut items =
            vec![Item::Stat("video_frames".into(), self.frames as i64), Item::Stat("files/videos".into(), 1)];
        if let Some(VideoError { path, code, message, .. }) = self.reader.take_error() {
            let kept = if self.frames > 0 {
                format!(" ({} frames before the fault are kept)", self.frames)
            } else {
                String::new()
            };
            items.push(issue(drive, Some(&path), stage, code, format!("{message}{kept}"), None));
        }
        // A gap in the drive's video since the previous file's last frame. It lies between
        // files, so the issue names both in its message and no file of its own (the frames of
        // either file are fine).
        if let (Some(start), Some(last)) = (self.start_ns, self.last_pts) {
            let mut ends = self.ends.lock().expect("video ends");
            if let Some((prev, prev_end)) = ends.get(drive)
                && start - prev_end > GAP_NS
            {
                let message = format!(
                    "no video for {:.1} s between the end of {prev} and the start of {} (a file missing or failed?)",
                    (start - prev_end) as f64 / 1e9,
                    self.file
                );
                items.push(issue(drive, None, stage, "video_gap", message, None));
            }
            ends.insert(drive.clone(), (self.file.clone(), start + last + self.period_ns));
        }
        items
    }
}

impl VideoDecodeSpec {
    /// The globs to use given the pipeline's drive defaults.
    pub fn globs<'a>(&'a self, defaults: &'a [String]) -> &'a [String] {
        super::globs_or(&self.files, defaults)
    }

    /// Decoder options.
    pub fn options(&self) -> VideoOptions {
        VideoOptions {
            fps_num: self.fps as u64,
            fps_den: 1,
            width: self.width,
            height: self.height,
            threads: self.threads,
            max_buffers: self.queue_frames,
            stall_timeout: Duration::from_secs(self.stall_timeout_s),
            resize: self.resize,
            encoding: self.encoding,
            video_stream: self.video_stream,
        }
    }

    /// Opens each video of a drive.
    pub fn opener(&self, metadata_file: &str) -> Opener {
        let (opts, batch_frames) = (self.options(), self.batch_frames);
        let schema = schema_for(self.height, self.width, self.encoding);
        let metadata_file = metadata_file.to_string();
        let ends: VideoEnds = Arc::default();
        let period_ns = (1_000_000_000 * opts.fps_den.max(1) / opts.fps_num.max(1)) as i64;
        Box::new(move |path: &Path| match VideoReader::open(path, &opts) {
            Ok(reader) => Ok(Box::new(VideoFile {
                reader,
                schema: schema.clone(),
                file: path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
                start_ns: file_start_ns(path, &metadata_file),
                batch_frames,
                frames: 0,
                last_pts: None,
                period_ns,
                ends: ends.clone(),
            }) as Box<dyn FileSource>),
            Err(e) => Err((e.code, e.message)),
        })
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
