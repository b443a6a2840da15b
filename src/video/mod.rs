//! Video decoding with GStreamer: any container and codec the installed plugins can demux and
//! decode becomes RGB frames of a fixed size at a fixed rate, timed by presentation timestamps.
//!
//! Output time `k` is exactly `k / fps` after the first decoded frame; it is filled with the
//! latest decoded frame whose timestamp is at or before it, so variable frame rates and dropped
//! frames never shift the output clock. The last output time is at or before the last frame.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;

use crate::stage::Reason;

mod bus;
pub mod encode;
mod gate;
mod probe;
pub mod salvage;
mod segment;
mod skip;

pub use bus::package_for;
use bus::*;
use probe::*;
pub use probe::{iso_bmff_has_moov, mp4_duration_ns};
use segment::*;

use gate::{Gate, gate_drops, rebase};

/// How to decode.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoOptions {
    /// Output rate numerator (frames per second = num / den).
    pub fps_num: u64,
    /// Output rate denominator.
    pub fps_den: u64,
    /// Output width.
    pub width: u32,
    /// Output height.
    pub height: u32,
    /// Decoder threads (0: the decoder's default).
    pub threads: u32,
    /// Decoded frames queued ahead of the consumer (appsink `max-buffers`): the memory bound.
    pub max_buffers: u32,
    /// A decoder that produces nothing for this long is stopped.
    pub stall_timeout: Duration,
    /// How the frame is fitted to the output size.
    pub resize: Resize,
    /// Raw RGB, or each frame encoded as an image.
    pub encoding: Encoding,
    /// Which video stream of a file with several (0: the first).
    pub video_stream: u32,
    /// Whether a rotation tag of the file (a phone recording upright) is applied.
    pub rotation: Rotation,
    /// The other files of the file's drive: a file cut before its index is salvaged with the
    /// codec configuration of one of them, never of another drive's ([`salvage::plan`]).
    pub drive_files: Vec<PathBuf>,
    /// Pictures no output time falls on are not decoded when no other picture references them
    /// (H.264 `nal_ref_idc` 0, H.265 sub-layer non-reference pictures), and marked
    /// `DECODE_ONLY` when one does (GStreamer 1.22 ignores the flag: it still pushes them, and
    /// the gate drops them). The frames out are the same either way.
    pub skip_unshown: bool,
}

/// What to do with a file's rotation tag (the MP4 track matrix a phone writes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Rotation {
    /// Turn the frames as the tag says, as players (and ffmpeg) show them.
    #[default]
    Auto,
    /// Keep the frames as the camera stored them.
    Ignore,
}

/// How frames are stored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Encoding {
    /// Raw RGB bytes, `height * width * 3`.
    #[default]
    Tensor,
    /// JPEG (GStreamer's jpegenc, quality 90).
    Jpeg,
    /// PNG (GStreamer's pngenc), lossless.
    Png,
}

/// How a frame is fitted to the output size.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Resize {
    /// Stretched to the output size, like the paper's square frames.
    #[default]
    Stretch,
    /// Scaled to fit inside, keeping the aspect ratio, with black borders.
    Letterbox,
    /// The centre cut to the output aspect ratio, then scaled.
    CenterCrop,
}

impl Default for VideoOptions {
    fn default() -> Self {
        Self {
            fps_num: 5,
            fps_den: 1,
            width: 256,
            height: 256,
            threads: 0,
            max_buffers: 4,
            stall_timeout: Duration::from_secs(30),
            resize: Resize::Stretch,
            encoding: Encoding::Tensor,
            video_stream: 0,
            rotation: Rotation::Auto,
            drive_files: Vec::new(),
            skip_unshown: true,
        }
    }
}

/// Pictures no output time fell on, kept from the decoder ([`VideoOptions::skip_unshown`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Skipped {
    /// Left out before decoding: no other picture references them.
    pub left_out: u64,
    /// Reference pictures marked `DECODE_ONLY` (decoded; GStreamer 1.22 still pushes them).
    pub decode_only: u64,
    /// Kept from the decoder though the output needed them: 0, unless the rule that decides
    /// is wrong (the output then differs from decoding every picture).
    pub misjudged: u64,
}

impl Skipped {
    fn add(&mut self, o: Skipped) {
        self.left_out += o.left_out;
        self.decode_only += o.decode_only;
        self.misjudged += o.misjudged;
    }
}

/// Why a file could not be (fully) decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}: {message}")]
pub struct VideoError {
    /// The file.
    pub path: PathBuf,
    /// Reason code for the quarantine table.
    pub code: Reason,
    /// What happened.
    pub message: String,
}

/// One output frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Output index from 0.
    pub index: u64,
    /// Presentation time from the file start, ns: the first frame's plus `index / fps`.
    pub pts_ns: i64,
    /// Presentation time of the decoded frame shown (the latest at or before `pts_ns`), ns.
    pub source_pts_ns: i64,
    /// RGB bytes (`height * width * 3`), or the encoded image with [`Encoding::Jpeg`] or
    /// [`Encoding::Png`].
    pub pixels: Vec<u8>,
    /// Why the row is not a clean picture of its time: [`Reason::DecodeErrors`] (decoded after
    /// decoder errors, until the next key frame) or [`Reason::Frozen`] (the frame shown is more
    /// than [`FROZEN_PERIODS`] source frame periods older than `pts_ns`).
    pub fault: Option<Reason>,
}

/// Damaged rows of a file: see [`Frame::fault`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Damage {
    /// Errors the decoder logged.
    pub decoder_errors: u64,
    /// Rows flagged `decode_errors`.
    pub decode_error_rows: u64,
    /// Rows flagged `frozen`.
    pub frozen_rows: u64,
}

/// A row showing a frame more than this many source frame periods older than its time is
/// flagged [`Reason::Frozen`].
pub const FROZEN_PERIODS: i64 = 3;

pub(crate) fn init() -> Result<(), String> {
    static INIT: OnceLock<Result<(), String>> = OnceLock::new();
    INIT.get_or_init(|| {
        gst::init().map_err(|e| e.to_string())?;
        count_decoder_errors();
        Ok(())
    })
    .clone()
}

thread_local! {
    /// The decoder error counter of the pipeline whose decoder last took a buffer on this
    /// thread (set by a probe on the decoder's input).
    static DECODER_ERRORS: RefCell<Option<Arc<AtomicU64>>> = const { RefCell::new(None) };
}

/// Chunks decoded at once are at least this long (they restart at a key frame, which costs up
/// to a GOP each) and at most [`MAX_CHUNK_S`] (the pipelines ahead of the one being read queue
/// at most `(threads - 1)^2 / threads` chunks between them: the memory bound).
const MIN_CHUNK_S: i64 = 10;
const MAX_CHUNK_S: i64 = 30;

/// Streams the frames of one video file.
///
/// With `threads >= 2` an MP4/MOV file of at least two minimum chunks is decoded as
/// consecutive chunks by `threads` pipelines at once, each with a single-threaded decoder and
/// each seeking exactly to its chunk; the frames come out in order and equal a sequential
/// decode (a test compares them). Independent chunks scale across cores better than a
/// decoder's frame threads, which GStreamer serialises with copying every picture out.
/// Other files, and `threads` below 2, use one pipeline with the decoder's own threads.
pub struct VideoReader {
    path: PathBuf,
    opts: VideoOptions,
    segments: std::collections::VecDeque<Slot>,
    /// How the file is cut into chunks, when it is.
    plan: Option<Plan>,
    /// The first chunk not opened yet.
    next_chunk: u64,
    error: Option<VideoError>,
    created_ns: Option<i64>,
    /// Decoded frames seen.
    pub decoded: u64,
    /// Pictures kept from the decoder, from the finished segments.
    skipped: Skipped,
    /// Forward jumps of the timestamps, from the finished segments.
    jumps: Vec<(i64, i64)>,
    /// Damaged rows, from the finished segments.
    damage: Damage,
    /// The cores the worker may use now ([`Self::share_cores`]), and whether the file's last
    /// stretch was split off to a pipeline of its own already (or cannot be).
    share: Option<Box<dyn Fn() -> usize + Send>>,
    split: bool,
    /// The output frame the split-off stretch starts at.
    split_at: Option<u64>,
    /// Output frames handed out.
    handed: u64,
    /// The progress of the file's pipelines, shared by its segments.
    activity: Activity,
    /// The file is decoded again from its start by one pipeline ([`Self::redecode`]).
    redecoded: bool,
    /// The output index after the last frame handed out (indices skip a timestamp jump).
    next_out: u64,
}

/// How a file is cut into chunks. Every pipeline computes it from its own preroll of the file,
/// so they agree.
///
/// The first `threads - 1` chunks are shorter (chunk `i` is `(i + 1) / threads` of a chunk),
/// so that the pipelines, which all start together, finish their chunks one after the other
/// instead of all at once. Started in step, the pipelines behind the one being read would each
/// queue a whole chunk before the reader reached it; staggered, they queue half of that on
/// average (one drive of 600 s: 21 chunks against 20).
#[derive(Debug, Clone, Copy)]
struct Plan {
    chunks: u64,
    /// Output frames per (full) chunk.
    per_chunk: u64,
    /// Pipelines decoding at once: the stagger.
    threads: u64,
    /// The first frame's presentation time, ns: the output grid's origin.
    first_pts: i64,
    /// Stream time minus presentation time, ns.
    offset: i64,
}

impl Plan {
    fn new(seg: &Segment, opts: &VideoOptions) -> Option<Self> {
        let (pts, stream, duration) = seg.preroll_times()?;
        let duration = duration?;
        if duration < 2 * MIN_CHUNK_S * 1_000_000_000 {
            return None;
        }
        let period = 1e9 * opts.fps_den.max(1) as f64 / opts.fps_num.max(1) as f64;
        let threads = opts.threads.max(1) as u64;
        let chunk_s = (duration / 1_000_000_000 / threads as i64).clamp(MIN_CHUNK_S, MAX_CHUNK_S);
        let per_chunk = ((chunk_s as f64 * 1e9) / period).round().max(1.0) as u64;
        let frames = (duration as f64 / period).round() as u64;
        let plan = Self::cut(frames, per_chunk, threads, pts, stream - pts);
        (plan.chunks > 1).then_some(plan)
    }

    /// The plan for `frames` output frames (an estimate, from the header's duration: the last
    /// chunk runs to the end of the file whatever its length). A chunk is cut when at least
    /// half of it is left.
    fn cut(frames: u64, per_chunk: u64, threads: u64, first_pts: i64, offset: i64) -> Self {
        let mut plan = Self { chunks: 1, per_chunk, threads: threads.max(1), first_pts, offset };
        while plan.first_frame(plan.chunks) + plan.len(plan.chunks).div_ceil(2) <= frames {
            plan.chunks += 1;
        }
        plan
    }

    /// The first output frame of chunk `c`.
    fn first_frame(&self, c: u64) -> u64 {
        let t = self.threads;
        if c < t {
            self.per_chunk * c * (c + 1) / (2 * t)
        } else {
            self.per_chunk * (t - 1) / 2 + (c + 1 - t) * self.per_chunk
        }
    }

    /// Output frames in chunk `c` (as planned: the last one runs to the end of the file).
    fn len(&self, c: u64) -> u64 {
        self.first_frame(c + 1) - self.first_frame(c)
    }

    /// Chunk `c`.
    fn chunk(&self, c: u64) -> Chunk {
        Chunk {
            first_pts: self.first_pts,
            k0: self.first_frame(c),
            k1: (c + 1 < self.chunks).then(|| self.first_frame(c + 1)),
        }
    }

    /// Starts `seg` decoding chunk `c`. Its queue holds `(threads - 1) / threads` of a chunk:
    /// what a pipeline decodes ahead of the one being read while they are staggered, so that
    /// it does not wait while decoding is the slower side. When reading is the slower side,
    /// the pipelines ahead wait on their full queues (and the stagger comes back): this, and
    /// not the chunk length, bounds the frames a file holds in memory.
    fn start(&self, seg: Segment, c: u64) -> Result<Segment, VideoError> {
        let ahead = self.per_chunk * (self.threads - 1) / self.threads + 2;
        let queue = seg.opts.max_buffers.max(ahead as u32);
        seg.start_chunk(self.chunk(c), self.offset, queue)
    }
}

impl VideoReader {
    /// Starts decoding `path`. Opening runs on a thread of its own: a file whose reads do not
    /// return (a hung network mount) is abandoned once nothing was read and no frame decoded
    /// for twice `stall_timeout` and a second, and reported `stalled`, while its thread is left
    /// to finish on its own. (The pipelines themselves give up after `stall_timeout` without
    /// progress; this is for a read that blocks before them, in the file's own checks.)
    pub fn open(path: &Path, opts: &VideoOptions) -> Result<Self, VideoError> {
        let (tx, rx) = std::sync::mpsc::channel();
        let (p, o, activity) = (path.to_path_buf(), opts.clone(), Activity::new());
        let watched = activity.clone();
        std::thread::Builder::new()
            .name("video-open".into())
            .spawn(move || {
                let _ = tx.send(Self::open_here(&p, &o, watched));
            })
            .map_err(|_| thread_failed(path))?;
        let limit = opts.stall_timeout * 2 + Duration::from_secs(1);
        let since = Instant::now();
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(r) => return r,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) if activity.idle_since(since) > limit => {
                    return Err(VideoError {
                        path: path.into(),
                        code: Reason::Stalled,
                        message: format!(
                            "nothing read and no frame for {limit:?} while opening the file: abandoned (do its reads block?)"
                        ),
                    });
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return Err(thread_failed(path)),
            }
        }
    }

    /// [`Self::open`], on this thread.
    fn open_here(path: &Path, opts: &VideoOptions, activity: Activity) -> Result<Self, VideoError> {
        // Worth cutting into chunks: MP4/MOV (exact seeks) long enough by its header.
        // Not a file whose timestamps jump (its chunks would be cut over the jump's empty time).
        let parallel = opts.threads >= 2
            && mp4_duration_ns(path).is_some_and(|d| d >= 2 * MIN_CHUNK_S * 1_000_000_000)
            && salvage::longest_frame_interval_s(path).is_none_or(|s| s < 1.0);
        let single = VideoOptions { threads: if parallel { 1 } else { opts.threads }, ..opts.clone() };
        // The pipelines of the other chunks open at the same time as the first, each on a
        // thread: opening (plugins, typefinding, the first decode) is most of a second's work
        // on a short file, which one core would otherwise do alone.
        let mut helpers = Vec::new();
        if parallel {
            for c in 1..opts.threads as u64 {
                let (path, opts, single, activity) =
                    (path.to_path_buf(), opts.clone(), single.clone(), activity.clone());
                helpers.push(std::thread::spawn(move || -> Option<Result<Segment, VideoError>> {
                    let seg = match Segment::open(&path, &single, &activity) {
                        Ok(s) => s,
                        Err(e) => return Some(Err(e)),
                    };
                    let plan = Plan::new(&seg, &opts)?;
                    (c < plan.chunks).then(|| plan.start(seg, c))
                }));
            }
        }
        let mut first = Segment::open(path, &single, &activity)?;
        let mut reader = Self {
            path: path.into(),
            opts: opts.clone(),
            segments: Default::default(),
            plan: None,
            next_chunk: 0,
            error: None,
            created_ns: None,
            decoded: 0,
            skipped: Skipped::default(),
            jumps: Vec::new(),
            damage: Damage::default(),
            share: None,
            split: false,
            split_at: None,
            handed: 0,
            activity: activity.clone(),
            redecoded: false,
            next_out: 0,
        };
        let plan = if parallel { Plan::new(&first, opts) } else { None };
        if let Some(plan) = plan {
            // The gate starts again as on a fresh pipeline: the chunk's pictures then go to the
            // decoder as they do when one pipeline decodes the whole file (which a damaged
            // stretch's concealment depends on).
            first.reset_gate(None, 0);
            if first.seek_chunk(plan.chunk(0), plan.offset) {
                reader.plan = Some(plan);
                reader.next_chunk = opts.threads as u64;
            } else {
                // Fall back to decoding the file in one piece.
                drop(first);
                helpers.clear();
                first = Segment::open(path, opts, &activity)?;
            }
        }
        first.play();
        reader.segments.push_back(Slot::Ready(Ok(first)));
        if reader.plan.is_some() {
            let path = reader.path.clone();
            for h in helpers {
                match h.join() {
                    Ok(Some(seg)) => reader.segments.push_back(Slot::Ready(seg)),
                    Ok(None) => {}
                    Err(_) => reader.segments.push_back(Slot::Ready(Err(thread_failed(&path)))),
                }
            }
        }
        Ok(reader)
    }

    /// Lets a file decoded by one single-threaded pipeline take a core that frees up while it
    /// is decoded (another worker ran out of drives): `share` says how many cores the worker
    /// may use now. When it says two or more, the last stretch of the file (half of what is
    /// left, at most 30 s) is split off to a pipeline of its own that seeks there
    /// and decodes it ahead, as a chunk; the frames are the same.
    pub fn share_cores(&mut self, share: impl Fn() -> usize + Send + 'static) {
        self.share = Some(Box::new(share));
    }

    /// The output frame from which a pipeline of its own decoded the rest of the file, when a
    /// core that freed up was taken ([`Self::share_cores`]).
    pub fn split_at(&self) -> Option<u64> {
        self.split_at
    }

    /// See [`Self::share_cores`]: splits the rest of the file when a core is free.
    fn split_off_the_rest(&mut self) {
        let Some(share) = &self.share else { return };
        if self.split || self.plan.is_some() || self.segments.len() != 1 || self.opts.threads > 1 || share() < 2 {
            return;
        }
        // Once: a file whose header states no duration, or whose timestamps jump, stays whole.
        self.split = true;
        let Some(duration) = mp4_duration_ns(&self.path) else { return };
        if salvage::longest_frame_interval_s(&self.path).is_some_and(|s| s >= 1.0) {
            return;
        }
        let Some(Slot::Ready(Ok(seg))) = self.segments.front_mut() else { return };
        let (Some(first_pts), Some(offset)) = (seg.first_pts, seg.shift) else { return };
        if seg.end_index.is_some() || seg.salvaged.is_some() {
            return;
        }
        let period = 1e9 * self.opts.fps_den.max(1) as f64 / self.opts.fps_num.max(1) as f64;
        let total = (duration as f64 / period).round() as u64;
        let per_s = 1e9 / period;
        let left = total.saturating_sub(seg.next_index);
        if (left as f64) < 2.0 * MIN_CHUNK_S as f64 * per_s {
            return;
        }
        let tail = (left / 2).min((MAX_CHUNK_S as f64 * per_s) as u64);
        let k0 = total - tail;
        seg.end_at(k0);
        self.split_at = Some(k0);
        tracing::debug!(file = %self.path.display(), from = k0, "a core is free: the rest of the file split off");
        let chunk = Chunk { first_pts, k0, k1: None };
        let (path, opts) = (self.path.clone(), VideoOptions { threads: 1, ..self.opts.clone() });
        let activity = self.activity.clone();
        // It decodes its whole stretch ahead while the pipeline before it finishes.
        self.segments.push_back(Slot::Opening(std::thread::spawn(move || {
            Segment::open(&path, &opts, &activity)?.start_chunk(chunk, offset, tail as u32 + 2)
        })));
    }

    /// Opens the next chunk of the plan (it decodes ahead into its queue), in `reuse` if given;
    /// false when none is left.
    fn open_next_chunk(&mut self, reuse: Option<Segment>) -> bool {
        let Some(plan) = self.plan else { return false };
        if self.next_chunk >= plan.chunks {
            return false;
        }
        let c = self.next_chunk;
        self.next_chunk += 1;
        tracing::trace!(file = %self.path.display(), chunk = c, reused = reuse.is_some(), "opening a chunk");
        let (path, opts) = (self.path.clone(), VideoOptions { threads: 1, ..self.opts.clone() });
        let activity = self.activity.clone();
        // Opened (or re-seeked) on a thread of its own: a pipeline takes tens of milliseconds
        // to preroll and seek, time the consumer spends reading the chunk before.
        self.segments.push_back(Slot::Opening(std::thread::spawn(move || {
            if let Some(s) = reuse
                && let Ok(s) = plan.start(s, c)
            {
                return Ok(s);
            }
            plan.start(Segment::open(&path, &opts, &activity)?, c)
        })));
        true
    }

    /// The next output frame; `None` at the end of the file or at a fault. After `None`,
    /// [`Self::take_error`] says whether the file ended with a fault: every frame returned
    /// before it is good (a truncated file keeps what was decoded).
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            let segment = match self.segments.front_mut()?.get(&self.path) {
                Ok(s) => s,
                Err(e) => {
                    self.error = Some(e.clone());
                    self.segments.clear();
                    return None;
                }
            };
            let frame = segment.next_frame();
            // Checked after the frame is taken: an error logged while it was waited for may
            // be one the frame was decoded after (it is then not handed out).
            if !segment.from_start && segment.errors() > 0 && !self.redecoded {
                self.redecode();
                continue;
            }
            if let Some(f) = frame {
                self.handed += 1;
                self.next_out = f.index + 1;
                match f.fault {
                    Some(Reason::DecodeErrors) => self.damage.decode_error_rows += 1,
                    Some(Reason::Frozen) => self.damage.frozen_rows += 1,
                    _ => {}
                }
                if self.handed.is_multiple_of(25) {
                    self.split_off_the_rest();
                }
                return Some(f);
            }
            self.created_ns = self.created_ns.or(segment.created_ns);
            self.decoded += segment.decoded;
            self.skipped.add(segment.take_skipped());
            self.jumps.append(&mut segment.jumps);
            self.damage.decoder_errors += std::mem::take(&mut segment.decoder_errors);
            let error = segment.error.take();
            let done = match self.segments.pop_front() {
                Some(Slot::Ready(Ok(s))) if s.chunk_done => Some(s),
                _ => None,
            };
            if let Some(mut e) = error {
                // A fault ends the file: what came before it is kept. A later chunk without a
                // single frame (every chunk starts well before the stated end) means the data
                // stops there.
                if e.code == Reason::NoVideo && self.decoded > 0 {
                    e.code = Reason::Truncated;
                    e.message = "no frames after the first chunks: the file was cut off".into();
                }
                self.segments.clear();
                self.plan = None;
                self.error = Some(e);
                return None;
            }
            self.open_next_chunk(done);
        }
    }

    /// A pipeline that did not start at the file's first picture (a chunk, or the rest of the
    /// file split off) met decoder errors: its frames may differ from those of one decode of
    /// the file (concealing damage at or after the key frame it started from, it has no earlier
    /// picture to draw on), and so would depend on the cores free when the file was cut. The
    /// file is decoded again from its start by one single-threaded pipeline, whose rows from
    /// the next one to hand out on replace the others'; its decoder errors and timestamp jumps
    /// are the file's (every earlier count overlaps it). Clean files never come here: their
    /// chunks' frames equal one decode's (a test compares them), and the check is one counter
    /// read per frame.
    fn redecode(&mut self) {
        self.redecoded = true;
        self.split = true;
        self.plan = None;
        // Those still opening are waited for, so that their pipelines stop here.
        for mut slot in self.segments.drain(..) {
            if let Ok(s) = slot.get(&self.path) {
                self.decoded += s.decoded;
                self.skipped.add(s.take_skipped());
            }
        }
        self.damage.decoder_errors = 0;
        self.jumps.clear();
        tracing::debug!(file = %self.path.display(), from = self.next_out, "decoder errors in a chunk: decoded again from the start");
        let opts = VideoOptions { threads: 1, ..self.opts.clone() };
        let from = self.next_out;
        let seg = Segment::open(&self.path, &opts, &self.activity).and_then(|mut s| {
            if !s.resume_at(from) {
                return Err(VideoError {
                    path: self.path.clone(),
                    code: Reason::DecodeError,
                    message: format!("could not decode the file again from its start for output frame {from}"),
                });
            }
            s.play();
            Ok(s)
        });
        self.segments.push_back(Slot::Ready(seg));
    }

    /// The container's creation time (ns since the epoch), once the file's tags have been read:
    /// available after the first frame.
    pub fn created_ns(&self) -> Option<i64> {
        self.created_ns.or_else(|| match self.segments.front() {
            Some(Slot::Ready(Ok(s))) => s.created_ns,
            _ => None,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The jumps of the file's timestamps met so far (forward, or backward where `after` is
    /// the smaller), (last frame before, first after)
    /// in ns from the file's first frame (once).
    pub fn take_jumps(&mut self) -> Vec<(i64, i64)> {
        std::mem::take(&mut self.jumps)
    }

    /// The rows flagged as damaged so far, and the decoder's errors, over the finished parts
    /// of the file (all of it after the last frame).
    pub fn damage(&self) -> Damage {
        self.damage
    }

    /// The fault the file ended with, if any (once).
    pub fn take_error(&mut self) -> Option<VideoError> {
        self.error.take()
    }

    /// How many chunks the file is decoded in, when it is decoded by parallel pipelines.
    pub fn parallel_chunks(&self) -> Option<u64> {
        self.plan.map(|p| p.chunks)
    }

    /// The chunks the file is decoded in at once (1: in one piece), by the plan made when it
    /// was opened (a stretch split off later by [`Self::share_cores`] is not counted).
    pub fn chunks(&self) -> u64 {
        self.plan.map_or(1, |p| p.chunks)
    }

    /// The pictures no output needed that were kept from the decoder, over the finished parts
    /// of the file (all of it after the last frame).
    pub fn skipped(&self) -> Skipped {
        self.skipped
    }

    /// Decoded frames seen so far.
    pub fn decoded(&self) -> u64 {
        let ready = self.segments.iter().filter_map(|s| match s {
            Slot::Ready(Ok(s)) => Some(s.decoded),
            _ => None,
        });
        self.decoded + ready.sum::<u64>()
    }
}

/// A segment of a [`VideoReader`], ready or still being opened on a thread.
#[allow(clippy::large_enum_variant)] // at most `threads` of them per file
enum Slot {
    Ready(Result<Segment, VideoError>),
    Opening(std::thread::JoinHandle<Result<Segment, VideoError>>),
}

impl Slot {
    /// The segment, waiting for it to open if needed.
    fn get(&mut self, path: &Path) -> &mut Result<Segment, VideoError> {
        if let Slot::Opening(_) = self {
            let Slot::Opening(handle) = std::mem::replace(self, Slot::Ready(Err(thread_failed(path)))) else {
                unreachable!("checked above")
            };
            *self = Slot::Ready(handle.join().unwrap_or_else(|_| Err(thread_failed(path))));
        }
        match self {
            Slot::Ready(r) => r,
            Slot::Opening(_) => unreachable!("replaced above"),
        }
    }
}

fn thread_failed(path: &Path) -> VideoError {
    VideoError { path: path.into(), code: Reason::DecodeError, message: "the thread opening a chunk failed".into() }
}

/// Copies rows out of a buffer whose rows are padded to a stride.
fn strip_stride(data: &[u8], width: usize, height: usize) -> Vec<u8> {
    let row = width * 3;
    let stride = data.len().checked_div(height).unwrap_or(row);
    let mut out = Vec::with_capacity(row * height);
    for y in 0..height {
        out.extend_from_slice(&data[y * stride..y * stride + row.min(stride)]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The decoder chosen for a parsed stream is the one decodebin would choose: libav's for
    /// H.264 and H.265, jpegdec for Motion JPEG; audio streams get no video decoder.
    #[test]
    fn decoders_are_chosen_by_rank_for_the_caps() {
        init().unwrap();
        let first = |caps: &str| decoders_for(&caps.parse().unwrap()).first().map(|f| f.name().to_string());
        let h264 = "video/x-h264, stream-format=(string)avc, alignment=(string)au";
        assert_eq!(first(h264).as_deref(), Some("avdec_h264"));
        let h265 = "video/x-h265, stream-format=(string)hvc1, alignment=(string)au";
        assert_eq!(first(h265).as_deref(), Some("avdec_h265"));
        assert_eq!(first("image/jpeg, parsed=(boolean)true").as_deref(), Some("jpegdec"));
        assert_eq!(first("audio/mpeg, mpegversion=(int)4"), None);
        // Every candidate takes the caps, best rank first.
        let all = decoders_for(&h264.parse().unwrap());
        let names: Vec<_> = all.iter().map(|f| f.name()).collect();
        assert!(all.windows(2).all(|w| w[0].rank() >= w[1].rank()), "{names:?}");
    }

    /// Chunks tile the frames in order; the first `threads - 1` are a share of a chunk each,
    /// so the pipelines that start together finish one after the other.
    #[test]
    fn chunks_are_staggered_then_full() {
        let starts = |p: &Plan| (0..p.chunks).map(|c| p.chunk(c).k0).collect::<Vec<_>>();
        // 60 s at 5 fps on 2 threads: half a chunk, a chunk, and the half left.
        let p = Plan::cut(300, 150, 2, 0, 0);
        assert_eq!(starts(&p), vec![0, 75, 225]);
        assert_eq!(p.chunk(2).k1, None);
        assert_eq!(p.chunk(1).k1, Some(225));
        // 600 s: 21 chunks, the last one half.
        assert_eq!(Plan::cut(3000, 150, 2, 0, 0).chunks, 21);
        // 3 threads: a third, two thirds, then full chunks.
        let p = Plan::cut(235, 75, 3, 0, 0);
        assert_eq!(starts(&p), vec![0, 25, 75, 150]);
        // Less than half a chunk left is not a chunk of its own.
        assert_eq!(starts(&Plan::cut(299, 150, 2, 0, 0)), vec![0, 75]);
    }
}
