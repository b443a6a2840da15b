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

pub mod encode;
mod gate;
pub mod salvage;
mod skip;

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

impl Damage {
    fn add(&mut self, o: Damage) {
        self.decoder_errors += o.decoder_errors;
        self.decode_error_rows += o.decode_error_rows;
        self.frozen_rows += o.frozen_rows;
    }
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

/// libav reports a damaged stream (concealed macroblocks, missing references) only in its log,
/// which gst-libav forwards to GStreamer's debug log without naming the element, from the
/// thread that decodes. A log function counts those errors for the pipeline whose decoder
/// runs on that thread: exact for single-threaded decoders (each chunk of a file decoded in
/// parallel, and every file when the workers keep the cores busy); errors that libav's own
/// frame threads log are not attributed. Without `GST_DEBUG` set, the default log function
/// (printing to standard error) is removed, so enabling libav's errors prints nothing.
///
/// It also sees every error an element raises (GStreamer logs it as a warning, "error: ...",
/// in the element's category, before posting it), which
/// matters because parsebin drops an error raised by an element while it is still bringing
/// that element up (a race: a demuxer that fails at once on a damaged file, now and then): the
/// error is kept for the element's pipeline (see [`ELEMENT_ERRORS`]) and ends its preroll.
fn count_decoder_errors() {
    if std::env::var_os("GST_DEBUG").is_none() {
        gst::log::remove_default_log_function();
        // Warnings and errors of every category: an element's error is logged as a warning
        // of its own category.
        gst::log::set_default_threshold(gst::DebugLevel::Warning);
        gst::log::set_active(true);
    }
    gst::log::add_log_function(|cat, level, _, _, _, object, message| {
        if level == gst::DebugLevel::Error && cat.name() == "libav" {
            DECODER_ERRORS.with(|d| {
                if let Some(c) = d.borrow().as_ref() {
                    c.fetch_add(1, Ordering::Relaxed);
                }
            });
        } else if level == gst::DebugLevel::Warning
            && let Some(object) = object
            && let Some(text) = message.get()
            && let Some(text) = text.as_str().strip_prefix("error: ")
        {
            let watched = ELEMENT_ERRORS.lock().ok().and_then(|m| {
                let w = m.get(&object.to_string())?;
                Some((w.slot.upgrade()?, w.code))
            });
            if let Some((slot, code)) = watched {
                slot.lock().expect("error slot").get_or_insert((code, text.to_string()));
            }
        }
    });
}

/// An error an element of a pipeline raised: its reason code and message.
type ErrorSlot = Arc<Mutex<Option<(Reason, String)>>>;

/// An element of a decoding pipeline: where its error goes, and the reason code it gets.
struct Watched {
    slot: std::sync::Weak<Mutex<Option<(Reason, String)>>>,
    code: Reason,
}

/// The elements of the decoding pipelines by name (GStreamer names them uniquely in a process),
/// with their pipeline's error slot and the reason code their errors get: a demuxer's error
/// is what [`classify`] makes of it (`truncated`, for a file it cannot read), others'
/// `decode_error`.
static ELEMENT_ERRORS: std::sync::LazyLock<Mutex<std::collections::HashMap<String, Watched>>> =
    std::sync::LazyLock::new(Default::default);

/// An element's factory class (`Codec/Decoder/Video`, `Codec/Demuxer`, ...), or "".
fn klass_of(element: &gst::Element) -> String {
    element.factory().map(|f| f.klass().to_string()).unwrap_or_default()
}

/// Registers `element` of a pipeline whose error slot is `slot`.
fn watch_element_errors(element: &gst::Element, slot: &ErrorSlot) {
    let code = if klass_of(element).contains("Demux") { Reason::Truncated } else { Reason::DecodeError };
    let Ok(mut m) = ELEMENT_ERRORS.lock() else { return };
    if m.len() >= 4096 {
        m.retain(|_, w| w.slot.strong_count() > 0);
    }
    m.insert(element.name().to_string(), Watched { slot: Arc::downgrade(slot), code });
}

/// One decoding pipeline over a file, or over one chunk of it.
struct Segment {
    path: PathBuf,
    opts: VideoOptions,
    pipeline: gst::Pipeline,
    sink: gst_app::AppSink,
    first_pts: Option<i64>,
    /// The latest decoded frame: its time relative to `first_pts`, its pixels, and whether it
    /// was decoded after decoder errors.
    last: Option<(i64, Vec<u8>, bool)>,
    next_index: u64,
    ready: std::collections::VecDeque<Frame>,
    /// Output indices from this one on belong to the next chunk.
    end_index: Option<u64>,
    /// The probes' state.
    gate: Arc<Mutex<Gate>>,
    /// Errors the decoder logged (see [`count_decoder_errors`]).
    errors: Arc<AtomicU64>,
    /// Stream time minus presentation time (ns), from the first frame's segment: an MP4 edit
    /// list that starts the media after B-frame reordering delay puts the first frame at 0,
    /// as players (and ffmpeg) do.
    shift: Option<i64>,
    /// Damaged rows so far.
    damage: Damage,
    /// The pipeline was stopped, or left to stop on its own (a read that does not return).
    stopped: bool,
    /// An MP4/MOV whose boxes tile the file to its last byte: whatever it lacks is not cut off.
    complete: bool,
    /// The segment stopped at its chunk's end (not at the end of the file): it can be reused.
    chunk_done: bool,
    eos: bool,
    error: Option<VideoError>,
    created_ns: Option<i64>,
    /// The container's duration (ns), as its header states it.
    duration_ns: Option<i64>,
    /// Decoded frames seen.
    pub decoded: u64,
    /// A file cut before its index, decoded from its `mdat`: the seconds of access units
    /// found, and where the codec configuration came from.
    salvaged: Option<(f64, String)>,
    /// The shortest interval between two source frames seen (ns).
    src_period: Option<i64>,
    /// Jumps of the timestamps: (last frame before, first after), relative ns; `after` is the
    /// smaller for a backward jump.
    pub jumps: Vec<(i64, i64)>,
}

/// Hashes the bytes `filesrc` gives as they pass, pulled in any order or pushed
/// ([`crate::run::commit::RangeHasher`]): the manifest records the file as it was read, with no
/// second pass over it.
fn hash_as_read(src: &gst::Element, path: &Path) {
    let (Some(pad), Some(hasher)) = (src.static_pad("src"), crate::run::commit::range_hasher(path)) else { return };
    let kinds = gst::PadProbeType::BUFFER | gst::PadProbeType::PUSH | gst::PadProbeType::PULL;
    pad.add_probe(kinds, move |_, info| {
        if let Some(buf) = info.buffer() {
            let offset = buf.offset();
            let offset = if offset == u64::MAX { info.offset } else { offset };
            if let Ok(map) = buf.map_readable() {
                hasher.lock().expect("range hasher").add(offset, map.as_slice());
            }
        }
        gst::PadProbeReturn::Ok
    });
}

/// A probe on a video decoder's input: points this thread's [`DECODER_ERRORS`] at the
/// pipeline's counter (the decoder decodes on the thread that gives it a buffer), records the
/// pts of key frames, and, with `skip` (the output rate), keeps from the decoder the pictures
/// no output time falls on ([`gate::unshown`]): those no other picture references are dropped
/// here, the others marked `DECODE_ONLY` (decoded; not pushed where GStreamer honours it).
fn watch_decoder_input(
    decoder: &gst::Element,
    gate: Arc<Mutex<Gate>>,
    errors: Arc<AtomicU64>,
    skip: Option<(u64, u64)>,
) {
    let Some(pad) = decoder.static_pad("sink") else { return };
    // The stream's layout, read again when its caps change.
    let layout: Mutex<Option<(gst::Caps, Option<skip::Bitstream>)>> = Mutex::new(None);
    pad.add_probe(gst::PadProbeType::BUFFER, move |pad, info| {
        DECODER_ERRORS.with(|d| {
            let mut d = d.borrow_mut();
            if !d.as_ref().is_some_and(|c| Arc::ptr_eq(c, &errors)) {
                *d = Some(errors.clone());
            }
        });
        let Some(buf) = info.buffer() else { return gst::PadProbeReturn::Ok };
        let Some(pts) = buf.pts().map(|p| p.nseconds()) else { return gst::PadProbeReturn::Ok };
        let mut g = gate.lock().expect("gate");
        if !buf.flags().contains(gst::BufferFlags::DELTA_UNIT) {
            if g.keys.len() < 4096 {
                g.keys.push_back(pts);
            }
            return gst::PadProbeReturn::Ok;
        }
        let Some(fps) = skip else { return gst::PadProbeReturn::Ok };
        let duration = buf.duration().map(|d| d.nseconds());
        if !gate::unshown(&mut g, pts, duration, fps) {
            return gst::PadProbeReturn::Ok;
        }
        let disposable = {
            let mut layout = layout.lock().expect("layout");
            let caps = pad.current_caps();
            if layout.as_ref().map(|(c, _)| Some(c)) != Some(caps.as_ref()) {
                *layout = caps.map(|c| (c.clone(), skip::Bitstream::from_caps(&c)));
            }
            let stream = layout.as_mut().and_then(|(_, b)| b.as_mut());
            stream.is_some_and(|b| buf.map_readable().is_ok_and(|m| b.disposable(m.as_slice())))
        };
        gate::skip_picture(&mut g, pts, duration.unwrap_or(0), disposable);
        drop(g);
        if disposable {
            // Consumed here (dropping it unrefs it): the decoder never sees it.
            info.data = None;
            return gst::PadProbeReturn::Handled;
        }
        // GStreamer 1.22's decoder base class ignores the flag on its input (it pushes the
        // picture, and the gate drops it as its own); later versions need not push it.
        if let Some(buf) = info.buffer_mut() {
            buf.make_mut().set_flags(gst::BufferFlags::DECODE_ONLY);
        }
        gst::PadProbeReturn::Ok
    });
}

/// The video and image decoders that take `caps`, best first: by rank (decoders of rank
/// `NONE`, such as those `GST_PLUGIN_FEATURE_RANK` hides, are left out), then by name.
fn decoders_for(caps: &gst::Caps) -> Vec<gst::ElementFactory> {
    let mut factories: Vec<gst::ElementFactory> = gst::ElementFactory::factories_with_type(
        gst::ElementFactoryType::DECODER | gst::ElementFactoryType::MEDIA_VIDEO | gst::ElementFactoryType::MEDIA_IMAGE,
        gst::Rank::MARGINAL,
    )
    .into_iter()
    .filter(|f| f.can_sink_any_caps(caps))
    .collect();
    factories.sort_by(|a, b| b.rank().cmp(&a.rank()).then_with(|| a.name().cmp(&b.name())));
    factories
}

/// What the decoder of a segment's pipeline is set up with: its threads, and the probes that
/// watch its input and errors.
struct Plug {
    threads: u32,
    /// The output rate, when pictures no output needs are kept from the decoder.
    skip: Option<(u64, u64)>,
    gate: Arc<Mutex<Gate>>,
    errors: Arc<AtomicU64>,
    hidden: ErrorSlot,
}

impl Plug {
    /// Links `pad`, a parsed video stream of `parsebin` with `caps`, to `into` through the
    /// highest-ranked decoder that takes those caps and links (as decodebin chooses one: the
    /// `GST_PLUGIN_FEATURE_RANK` environment variable reorders or hides decoders); raw video
    /// is linked as it is. Without a decoder, a missing-plugin message and an error are posted.
    fn link(
        &self,
        pipeline: &gst::Pipeline,
        parsebin: &gst::Element,
        pad: &gst::Pad,
        caps: &gst::Caps,
        into: &gst::Pad,
    ) {
        if caps.structure(0).is_some_and(|s| s.name() == "video/x-raw") {
            let _ = pad.link(into);
            return;
        }
        for factory in decoders_for(caps) {
            let Ok(dec) = factory.create().build() else { continue };
            // Decoder threads: libav decoders call it max-threads, others n-threads.
            if self.threads > 0 {
                if dec.find_property("max-threads").is_some() {
                    dec.set_property_from_str("max-threads", &self.threads.to_string());
                } else if dec.find_property("n-threads").is_some() {
                    dec.set_property_from_str("n-threads", &self.threads.to_string());
                }
            }
            if pipeline.add(&dec).is_err() {
                continue;
            }
            let linked = dec.static_pad("src").is_some_and(|src| src.link(into).is_ok())
                && dec.sync_state_with_parent().is_ok()
                && dec.static_pad("sink").is_some_and(|sink| pad.link(&sink).is_ok());
            if linked {
                watch_element_errors(&dec, &self.hidden);
                watch_decoder_input(&dec, self.gate.clone(), self.errors.clone(), self.skip);
                return;
            }
            let _ = dec.set_state(gst::State::Null);
            let _ = pipeline.remove(&dec);
        }
        let _ = parsebin
            .post_message(gstreamer_pbutils::MissingPluginMessage::builder_for_decoder(caps).src(parsebin).build());
        gst::element_error!(parsebin, gst::CoreError::MissingPlugin, ("no decoder for {}", caps));
    }
}

/// Stops a pipeline, waiting up to `wait` for it: a pipeline whose source is blocked in a read
/// that does not return (a hung network mount) cannot stop until the read does, so it is left
/// to stop on a thread of its own.
fn stop_pipeline(pipeline: &gst::Pipeline, wait: Duration) {
    let (tx, rx) = std::sync::mpsc::channel();
    let p = pipeline.clone();
    let spawned = std::thread::Builder::new().name("video-stop".into()).spawn(move || {
        let _ = p.set_state(gst::State::Null);
        let _ = tx.send(());
    });
    match spawned {
        Ok(_) => {
            let _ = rx.recv_timeout(wait);
        }
        Err(_) => {
            let _ = pipeline.set_state(gst::State::Null);
        }
    }
}

/// A video error about `path`.
fn fail(path: &Path, code: Reason, message: String) -> VideoError {
    VideoError { path: path.into(), code, message }
}

/// A GStreamer element, or the Debian package that has it.
fn make(path: &Path, name: &str) -> Result<gst::Element, VideoError> {
    gst::ElementFactory::make(name).build().map_err(|_| {
        fail(path, Reason::MissingPlugin, format!("GStreamer element `{name}` is missing ({})", package_for(name)))
    })
}

/// A pipeline error about `path`.
fn pipeline_error<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> VideoError + '_ {
    move |e| fail(path, Reason::Pipeline, e.to_string())
}

/// The file's own checks before GStreamer sees it: that it can be read and is not empty, and,
/// for an MP4/MOV, whether its boxes are all there (`complete`) and, where its `moov` index is
/// missing, the salvage plan of what its `mdat` holds.
fn check_file(path: &Path, opts: &VideoOptions) -> Result<(bool, Option<salvage::Salvage>), VideoError> {
    init().map_err(|e| fail(path, Reason::GstreamerInit, e))?;
    let meta = std::fs::metadata(path).map_err(|e| fail(path, Reason::IoError, e.to_string()))?;
    if meta.is_file() && meta.len() == 0 {
        return Err(fail(path, Reason::EmptyFile, "the file is empty".into()));
    }
    // An MP4/MOV cut by a power loss has no `moov` index (muxers write it last); qtdemux
    // does not always say so, so look for it here, and salvage what its `mdat` holds.
    let layout = iso_layout(path);
    if let Some((size, present)) = layout.as_ref().and_then(|l| l.moov_cut) {
        return Err(fail(
            path,
            Reason::Truncated,
            format!(
                "the file was cut inside its `moov` index: {present} of its {size} bytes are in the file (cut while being written or copied)"
            ),
        ));
    }
    let complete = layout.as_ref().is_some_and(|l| l.complete && l.moov.is_some());
    let salvage = match layout.map(|l| l.moov.is_some()) {
        Some(false) => match salvage::plan(path, &opts.drive_files) {
            Ok(s) => Some(s),
            Err(why) => {
                return Err(fail(
                    path,
                    Reason::Truncated,
                    format!(
                        "MP4/MOV file without its `moov` index (cut off before the recording was closed); nothing salvaged: {why}"
                    ),
                ));
            }
        },
        _ => None,
    };
    Ok((complete, salvage))
}

/// The elements of a segment's pipeline that later steps use.
struct Chain {
    /// parsebin: demuxer and parser.
    parse: gst::Element,
    /// The first element after the decoder (where the frame gate sits).
    head: gst::Element,
    /// Where the decoder links: the first element after it, and the halving pre-scaler's
    /// capsfilter, whose size is set once the decoder's is known.
    halve_size: Option<gst::Element>,
    /// The sink.
    sink: gst_app::AppSink,
}

/// The chain from `src` to the sink: src ! parsebin, and [halving ->] [flip ->] [crop ->] scale
/// ! convert ! capsfilter [! encoder] ! appsink, added to `pipeline` and linked (the decoder
/// goes between parsebin and the head when the stream appears).
// long: the elements from parsebin to the sink, each optional one (halving, flip, crop,
// encoder) created, added and linked where it sits in the chain.
fn build_chain(
    path: &Path,
    opts: &VideoOptions,
    pipeline: &gst::Pipeline,
    src: &gst::Element,
) -> Result<Chain, VideoError> {
    // parsebin (demuxer and parser) and a decoder linked to it in the same streaming thread:
    // decodebin puts a multiqueue between the two, and handing every compressed frame from
    // the demuxer's thread to the decoder's thread cost 11 % of the CPU of a 720p H.264
    // drive decoded by one worker (thread wake-ups on an idle core; README).
    let parse = make(path, "parsebin")?;
    let convert = make(path, "videoconvert")?;
    let scale = make(path, "videoscale")?;
    // videoscale letterboxes when asked to keep the display aspect ratio, else stretches.
    scale.set_property("add-borders", opts.resize == Resize::Letterbox);
    // Multi-tap bilinear: area-aware when shrinking (41.8 dB against ffmpeg's bilinear on the
    // shared highway clip, where plain bilinear gives 37.4 dB).
    scale.set_property_from_str("method", "bilinear2");
    let caps = gst::Caps::builder("video/x-raw")
        .field("format", "RGB")
        .field("width", opts.width as i32)
        .field("height", opts.height as i32)
        .field("pixel-aspect-ratio", gst::Fraction::new(1, 1))
        .build();
    let filter = make(path, "capsfilter")?;
    filter.set_property("caps", &caps);
    let sink = gst_app::AppSink::builder().sync(false).max_buffers(opts.max_buffers.max(1)).drop(false).build();
    pipeline.add_many([src, &parse, &convert, &scale, &filter, sink.upcast_ref()]).map_err(pipeline_error(path))?;
    // Stretching a large frame: first halve each side that is at least four times the
    // output (bilinear at exactly 2:1 is the 2 x 2 area average), then the multi-tap
    // scaler, which costs in proportion to its input: a quarter less CPU at 1080p to
    // 256 x 256 for the same area-averaged result. The halved size is set once the
    // decoder's size is known (pad-added).
    let halve = if opts.resize == Resize::Stretch {
        let pre = make(path, "videoscale")?;
        pre.set_property_from_str("method", "bilinear");
        pre.set_property("add-borders", false);
        let size = make(path, "capsfilter")?;
        pipeline.add_many([&pre, &size]).map_err(pipeline_error(path))?;
        gst::Element::link_many([&pre, &size]).map_err(pipeline_error(path))?;
        Some((pre, size))
    } else {
        None
    };
    // A rotation tag turns the frames (before cropping or scaling to the output: a phone
    // recording upright comes out upright). After the halving pre-scaler, which works on
    // the stored frame's size.
    let flip = if opts.rotation == Rotation::Auto {
        let f = make(path, "videoflip")?;
        f.set_property_from_str("video-direction", "auto");
        pipeline.add(&f).map_err(pipeline_error(path))?;
        Some(f)
    } else {
        None
    };
    // Centre crop: cut to the output aspect ratio before scaling.
    let crop = if opts.resize == Resize::CenterCrop {
        let c = make(path, "aspectratiocrop")?;
        c.set_property("aspect-ratio", gst::Fraction::new(opts.width as i32, opts.height as i32));
        pipeline.add(&c).map_err(pipeline_error(path))?;
        c.link(&scale).map_err(pipeline_error(path))?;
        Some(c)
    } else {
        None
    };
    // The chain into the scaler: [halving ->] [flip ->] [crop ->] scale.
    let into_scale = crop.clone().unwrap_or_else(|| scale.clone());
    if let Some(f) = &flip {
        f.link(&into_scale).map_err(pipeline_error(path))?;
    }
    let after_halving = flip.clone().unwrap_or_else(|| into_scale.clone());
    if let Some((_, size)) = &halve {
        size.link(&after_halving).map_err(pipeline_error(path))?;
    }
    src.link(&parse).map_err(pipeline_error(path))?;
    // Scale first, in the decoder's YUV, then convert the small frame to RGB: converting a
    // full 1080p frame before scaling costs more than the decode.
    let encoder = match opts.encoding {
        Encoding::Tensor => None,
        Encoding::Jpeg => {
            let e = make(path, "jpegenc")?;
            e.set_property("quality", 90i32);
            Some(e)
        }
        Encoding::Png => Some(make(path, "pngenc")?),
    };
    if let Some(e) = &encoder {
        pipeline.add(e).map_err(pipeline_error(path))?;
        gst::Element::link_many([&scale, &convert, &filter, e, sink.upcast_ref()])
    } else {
        gst::Element::link_many([&scale, &convert, &filter, sink.upcast_ref()])
    }
    .map_err(pipeline_error(path))?;
    let head = halve.as_ref().map(|h| h.0.clone()).unwrap_or_else(|| after_halving.clone());
    Ok(Chain { parse, head, halve_size: halve.map(|h| h.1), sink })
}

/// The frame gate as a probe on the sink pad of `head`, the first element after the decoder.
/// Frames no output time falls on are dropped before scaling and conversion: a frame is kept
/// when an output time lies within [pts, pts + duration), which on a constant frame rate is
/// exactly "the latest frame at or before". A frame without a duration is always kept. (On a
/// variable frame rate with gaps longer than a frame's stated duration, a gap's output times
/// show the frame before; see docs/ARCHITECTURE.md.) A salvaged file's frames are retimed by
/// their count first.
fn add_gate_probe(head: &gst::Element, gate: &Arc<Mutex<Gate>>, errors: &Arc<AtomicU64>, opts: &VideoOptions) {
    let (fps_num, fps_den) = (opts.fps_num.max(1), opts.fps_den.max(1));
    let (probe_gate, probe_errors) = (gate.clone(), errors.clone());
    head.static_pad("sink").expect("the first element has a sink pad").add_probe(
        gst::PadProbeType::BUFFER,
        move |_, info| {
            let mut g = probe_gate.lock().expect("gate");
            if let Some(period) = g.retime
                && let Some(buf) = info.buffer_mut()
            {
                // A shallow copy at most: the frame's memory is shared.
                buf.make_mut().set_pts(gst::ClockTime::from_nseconds(g.seen * period));
            }
            g.seen += 1;
            let Some(buf) = info.buffer() else { return gst::PadProbeReturn::Ok };
            let Some(raw) = buf.pts().map(|p| p.nseconds()) else { return gst::PadProbeReturn::Ok };
            let pts = rebase(&mut g, raw, buf.duration().map(|d| d.nseconds()));
            if pts != raw
                && let Some(buf) = info.buffer_mut()
            {
                buf.make_mut().set_pts(gst::ClockTime::from_nseconds(pts));
            }
            let Some(buf) = info.buffer() else { return gst::PadProbeReturn::Ok };
            if gate_drops(
                &mut g,
                pts,
                buf.duration().map(|d| d.nseconds()),
                probe_errors.load(Ordering::Relaxed),
                (fps_num, fps_den),
            ) {
                // Consume the buffer here (dropping it unrefs it) and tell GStreamer so.
                info.data = None;
                return gst::PadProbeReturn::Handled;
            }
            gst::PadProbeReturn::Ok
        },
    );
}

/// What parsebin exposed: video streams and other streams (counted as they appear).
#[derive(Default, Clone)]
struct Streams {
    videos: Arc<std::sync::atomic::AtomicU32>,
    others: Arc<std::sync::atomic::AtomicU32>,
}

/// Links the decoder (through `plug`) when parsebin exposes the wanted video stream, and sets
/// the halving pre-scaler's size from the stream's. Only that stream is linked; audio (which may
/// come first) and further video streams stay unlinked, which demuxers accept while one stream
/// flows. parsebin exposes a file's streams together, in the demuxer's order: the n-th video pad
/// is the n-th video stream.
fn link_on_pad_added(pipeline: &gst::Pipeline, chain: &Chain, opts: &VideoOptions, plug: Plug) -> Streams {
    let head_weak = chain.head.downgrade();
    let size_weak = chain.halve_size.as_ref().map(|h| h.downgrade());
    let (out_w, out_h) = (opts.width as i32, opts.height as i32);
    let wanted = opts.video_stream;
    let streams = Streams::default();
    let (seen, others) = (streams.videos.clone(), streams.others.clone());
    let pipeline_weak = pipeline.downgrade();
    chain.parse.connect_pad_added(move |parsebin, pad| {
        let (Some(head), Some(pipeline)) = (head_weak.upgrade(), pipeline_weak.upgrade()) else { return };
        let caps = pad.current_caps().unwrap_or_else(|| pad.query_caps(None));
        // Parsed streams: compressed video, images (Motion JPEG), or raw video.
        let is_video =
            caps.structure(0).is_some_and(|s| s.name().starts_with("video/") || s.name().starts_with("image/"));
        if !is_video {
            others.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            return;
        }
        if seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst) != wanted {
            return;
        }
        if let Some(size) = size_weak.as_ref().and_then(|w| w.upgrade()) {
            let dims =
                caps.structure(0).and_then(|st| Some((st.get::<i32>("width").ok()?, st.get::<i32>("height").ok()?)));
            // Otherwise the same size: the halving scaler passes frames through untouched.
            let half = |x: i32, out: i32| if x >= 4 * out { x / 2 } else { x };
            let caps = match dims {
                Some((w, h)) => {
                    gst::Caps::builder("video/x-raw").field("width", half(w, out_w)).field("height", half(h, out_h))
                }
                None => gst::Caps::builder("video/x-raw"),
            };
            size.set_property("caps", caps.build());
        }
        let sinkpad = head.static_pad("sink").expect("the first element has a sink pad");
        if !sinkpad.is_linked() {
            plug.link(&pipeline, parsebin, pad, &caps, &sinkpad);
        }
    });
    streams
}

/// Waits for preroll (the first frame at the sink, or a failure) so that files that cannot be
/// played fail here, with the bus's reason; returns the container's creation time where the bus
/// said it. The bus is watched while waiting, so a file GStreamer rejects fails as soon as it
/// says why, however long the pipeline's state change would take to give up.
fn preroll(
    path: &Path,
    opts: &VideoOptions,
    pipeline: &gst::Pipeline,
    complete: bool,
    streams: &Streams,
    errors: &Arc<AtomicU64>,
    hidden: &ErrorSlot,
) -> Result<Option<i64>, VideoError> {
    let mut created_ns = None;
    let preroll = match pipeline.set_state(gst::State::Paused) {
        Ok(gst::StateChangeSuccess::Async) => {
            wait_preroll(pipeline, opts.stall_timeout, &mut created_ns, errors, hidden)
        }
        Ok(_) => Preroll::Done,
        Err(_) => Preroll::Failed(bus_error_wait(pipeline, Duration::from_secs(1))),
    };
    if !matches!(preroll, Preroll::Done) {
        let timed_out = matches!(preroll, Preroll::TimedOut);
        let why = match preroll {
            // A demuxer that gives up on a file whose boxes are all there: its index is
            // damaged, the file is not cut off.
            Preroll::Failed(Some((Reason::Truncated, msg))) if complete => (
                Reason::DecodeError,
                format!("{msg} (the file is complete, to its last box: its `moov` index is damaged)"),
            ),
            Preroll::Failed(Some(why)) => why,
            Preroll::TimedOut => (
                Reason::Stalled,
                format!("no frame within {:?}: the file was abandoned (do its reads block?)", opts.stall_timeout),
            ),
            _ => (Reason::DecodeError, "the pipeline could not start decoding".into()),
        };
        // A pipeline that did not preroll in time may be blocked in a read: left to stop.
        stop_pipeline(pipeline, if timed_out { Duration::ZERO } else { STOP_WAIT });
        // Whatever the pipeline said, a file whose streams are all something else has no
        // video to decode; one with fewer video streams than asked for lacks that one.
        let (videos, others) = (
            streams.videos.load(std::sync::atomic::Ordering::SeqCst),
            streams.others.load(std::sync::atomic::Ordering::SeqCst),
        );
        if videos == 0 && others > 0 {
            return Err(fail(
                path,
                Reason::NoVideo,
                format!("the file has no video stream (only {others} other stream(s), such as audio)"),
            ));
        }
        if videos > 0 && videos <= opts.video_stream {
            return Err(fail(
                path,
                Reason::NoVideo,
                format!(
                    "the file has {videos} video stream(s); `video_stream: {}` asks for another",
                    opts.video_stream
                ),
            ));
        }
        return Err(fail(path, why.0, why.1));
    }
    Ok(created_ns)
}

/// How long a pipeline that is not stuck may take to stop.
const STOP_WAIT: Duration = Duration::from_secs(2);

/// A gap between two source frames of more than this many of their periods is a jump.
const JUMP_FRAMES: i64 = 5;

/// A chunk of a file: output indices `k0..k1` (`k1` `None`: to the end) of the grid that starts
/// at the file's first frame, presentation time `first_pts` (ns).
#[derive(Debug, Clone, Copy)]
struct Chunk {
    first_pts: i64,
    k0: u64,
    k1: Option<u64>,
}

impl Segment {
    /// Builds the pipeline for `path` and waits for preroll, in PAUSED; [`Self::play`] starts it
    /// (or [`Self::restart`] on a chunk). The steps: the file's own checks ([`check_file`]),
    /// the source, the chain from parsebin to the sink ([`build_chain`]), the frame gate on the
    /// chain's first element ([`add_gate_probe`]), the decoder linked when parsebin exposes the
    /// stream ([`link_on_pad_added`]), and the preroll ([`preroll`]).
    fn open(path: &Path, opts: &VideoOptions) -> Result<Self, VideoError> {
        let (complete, salvage) = check_file(path, opts)?;
        let pipeline = gst::Pipeline::new();
        let src = match &salvage {
            Some(plan) => salvage_source(path, plan),
            None => {
                let src = make(path, "filesrc")?;
                src.set_property("location", path.to_string_lossy().as_ref());
                hash_as_read(&src, path);
                src
            }
        };
        let chain = build_chain(path, opts, &pipeline, &src)?;
        let retime = salvage.as_ref().map(|p| 1_000_000_000u64 * p.fps.1.max(1) as u64 / p.fps.0.max(1) as u64);
        let (gate, errors) = (Arc::new(Mutex::new(Gate { retime, ..Gate::default() })), Arc::new(AtomicU64::new(0)));
        let hidden: ErrorSlot = Arc::default();
        let watched = hidden.clone();
        chain.parse.connect("deep-element-added", false, move |args| {
            let el = args.get(2).and_then(|v| v.get::<gst::Element>().ok())?;
            watch_element_errors(&el, &watched);
            None
        });
        add_gate_probe(&chain.head, &gate, &errors, opts);
        let skip = opts.skip_unshown.then_some((opts.fps_num.max(1), opts.fps_den.max(1)));
        let plug =
            Plug { threads: opts.threads, skip, gate: gate.clone(), errors: errors.clone(), hidden: hidden.clone() };
        let streams = link_on_pad_added(&pipeline, &chain, opts, plug);
        let created_ns = preroll(path, opts, &pipeline, complete, &streams, &errors, &hidden)?;
        let duration_ns = pipeline.query_duration::<gst::ClockTime>().map(|d| d.nseconds() as i64);
        Ok(Self {
            path: path.into(),
            opts: opts.clone(),
            pipeline,
            sink: chain.sink,
            first_pts: None,
            last: None,
            next_index: 0,
            end_index: None,
            gate,
            errors,
            shift: None,
            damage: Damage::default(),
            stopped: false,
            complete,
            chunk_done: false,
            ready: Default::default(),
            eos: false,
            error: None,
            created_ns,
            duration_ns,
            decoded: 0,
            salvaged: salvage.map(|p| (p.seconds(), p.config_from)),
            src_period: None,
            jumps: Vec::new(),
        })
    }

    /// Starts streaming after [`Self::open`] (and [`Self::seek_chunk`]).
    fn play(&mut self) {
        if self.pipeline.set_state(gst::State::Playing).is_err() {
            let why = bus_error_wait(&self.pipeline, Duration::from_secs(1))
                .unwrap_or((Reason::DecodeError, "the pipeline could not start decoding".into()));
            self.finish(Some(why));
        }
    }

    /// Presentation time (ns) and stream time (ns) of the prerolled first frame, and the
    /// stream's duration (ns) if known.
    fn preroll_times(&self) -> Option<(i64, i64, Option<i64>)> {
        let sample = self.sink.pull_preroll().ok()?;
        let pts = sample.buffer()?.pts()?;
        let segment = sample.segment()?.downcast_ref::<gst::ClockTime>()?;
        let stream = segment.to_stream_time(pts)?;
        let duration = self.pipeline.query_duration::<gst::ClockTime>().map(|d| d.nseconds() as i64);
        Some((pts.nseconds() as i64, stream.nseconds() as i64, duration))
    }

    /// Seeks to `chunk` (exact: from the key frame before it, frames before its start are
    /// decoded but not output), `stream_offset` converting presentation to stream time.
    fn seek_chunk(&mut self, chunk: Chunk, stream_offset: i64) -> bool {
        let at = |k: u64| {
            let t = chunk.first_pts + self.out_time(k) + stream_offset;
            gst::ClockTime::from_nseconds(t.max(0) as u64)
        };
        // Past the chunk's end by half a second: frames come out of the demuxer in decode
        // order, so a picture shown just before the end may come after one shown after it.
        let stop = chunk.k1.map(|k| at(k) + gst::ClockTime::from_mseconds(500));
        let start = at(chunk.k0);
        self.end_index = chunk.k1;
        let flags = gst::SeekFlags::FLUSH | gst::SeekFlags::ACCURATE;
        let ok = self.pipeline.seek(1.0, flags, gst::SeekType::Set, start, gst::SeekType::Set, stop).is_ok();
        // The seek is asynchronous in PAUSED: wait for the new preroll.
        let wait = gst::ClockTime::from_nseconds(self.opts.stall_timeout.as_nanos() as u64);
        ok && matches!(self.pipeline.state(wait).0, Ok(gst::StateChangeSuccess::Success))
    }

    /// Reuses a segment that finished its chunk for another chunk of the same file (cheaper
    /// than a new pipeline, and memory stays put).
    fn restart(&mut self, chunk: Chunk, stream_offset: i64) -> bool {
        let mut gate = self.gate.lock().expect("gate");
        *gate = Gate {
            retime: gate.retime,
            first: Some(chunk.first_pts as u64),
            next: chunk.k0,
            seen_errors: self.errors.load(Ordering::Relaxed),
            ..Gate::default()
        };
        drop(gate);
        self.first_pts = Some(chunk.first_pts);
        self.next_index = chunk.k0;
        self.last = None;
        self.ready.clear();
        self.eos = false;
        self.chunk_done = false;
        self.error = None;
        self.decoded = 0;
        if !self.seek_chunk(chunk, stream_offset) {
            return false;
        }
        self.play();
        true
    }

    /// Starts the segment decoding `chunk` ([`Self::restart`]) with room for `queue` output
    /// frames ahead of the reader.
    fn start_chunk(mut self, chunk: Chunk, stream_offset: i64, queue: u32) -> Result<Segment, VideoError> {
        self.sink.set_max_buffers(queue);
        if self.restart(chunk, stream_offset) {
            return Ok(self);
        }
        Err(VideoError {
            path: self.path.clone(),
            code: Reason::DecodeError,
            message: format!("could not seek to output frame {}", chunk.k0),
        })
    }

    /// The pictures kept from the decoder since the last call.
    fn take_skipped(&mut self) -> Skipped {
        std::mem::take(&mut self.gate.lock().expect("gate").counts)
    }

    fn out_time(&self, k: u64) -> i64 {
        (k as u128 * 1_000_000_000u128 * self.opts.fps_den as u128 / self.opts.fps_num.max(1) as u128) as i64
    }

    /// A forward jump of the timestamps (a camera clock reset, a stream discontinuity): more
    /// than [`JUMP_FRAMES`] source frame periods (and two output periods) since the last
    /// frame. The last frame is shown for one source period, the output times of the jump are
    /// skipped rather than filled with copies of it, and the jump is recorded. Not when the
    /// frame after the gap comes after decoder errors (`damaged`): then the frames between were
    /// lost to damage, and the gap's rows show the last frame, flagged `frozen`.
    fn skip_jump(&mut self, rel: i64, damaged: bool) {
        let Some((last, _, _)) = &self.last else { return };
        let (last, delta) = (*last, rel - *last);
        let period = self.src_period.unwrap_or(delta);
        if delta > 0 && delta <= period.max(1) * 2 {
            self.src_period = Some(self.src_period.map_or(delta, |p| p.min(delta)));
        }
        if damaged || delta <= (JUMP_FRAMES * period).max(2 * self.out_time(1)) {
            return;
        }
        self.emit_until(last + period, false);
        while self.end_index.is_none_or(|end| self.next_index < end) && self.out_time(self.next_index) < rel {
            self.next_index += 1;
        }
        self.jumps.push((last, rel));
    }

    /// Emits every output time before `until` (relative ns), filled with the last frame.
    fn emit_until(&mut self, until: i64, inclusive: bool) {
        let Some((src_pts, pixels, damaged)) = self.last.as_ref() else { return };
        let first = self.first_pts.unwrap_or(0) + self.shift.unwrap_or(0);
        while self.end_index.is_none_or(|end| self.next_index < end) {
            let t = self.out_time(self.next_index);
            if t < until || (inclusive && t == until) {
                let frozen = self.src_period.is_some_and(|p| t - src_pts > FROZEN_PERIODS * p);
                let fault = if *damaged {
                    self.damage.decode_error_rows += 1;
                    Some(Reason::DecodeErrors)
                } else if frozen {
                    self.damage.frozen_rows += 1;
                    Some(Reason::Frozen)
                } else {
                    None
                };
                self.ready.push_back(Frame {
                    index: self.next_index,
                    pts_ns: first + t,
                    source_pts_ns: first + *src_pts,
                    pixels: pixels.clone(),
                    fault,
                });
                self.next_index += 1;
            } else {
                break;
            }
        }
    }

    /// The next output frame; `None` at the end of the segment or at a fault.
    fn next_frame(&mut self) -> Option<Frame> {
        let mut waited = Instant::now();
        loop {
            if let Some(f) = self.ready.pop_front() {
                return Some(f);
            }
            if self.eos {
                return None;
            }
            if let Some((code, message)) = drain_bus(&self.pipeline, &mut self.created_ns, &self.errors) {
                self.finish(Some((code, message)));
                continue;
            }
            match self.sink.try_pull_sample(gst::ClockTime::from_mseconds(100)) {
                Some(sample) => {
                    waited = Instant::now();
                    let Some(buffer) = sample.buffer() else { continue };
                    let Some(pts) = buffer.pts() else { continue };
                    if self.shift.is_none() {
                        let stream =
                            sample.segment().and_then(|s| s.downcast_ref::<gst::ClockTime>()?.to_stream_time(pts));
                        self.shift = Some(stream.map_or(0, |t| t.nseconds() as i64 - pts.nseconds() as i64));
                    }
                    let pts = pts.nseconds() as i64;
                    let damaged = {
                        let mut g = self.gate.lock().expect("gate");
                        while g.damaged_pts.front().is_some_and(|&d| d < pts as u64) {
                            g.damaged_pts.pop_front();
                        }
                        g.damaged_pts.front() == Some(&(pts as u64))
                    };
                    let Ok(map) = buffer.map_readable() else { continue };
                    let (w, h) = (self.opts.width as usize, self.opts.height as usize);
                    let pixels = if map.len() == w * h * 3 || self.opts.encoding != Encoding::Tensor {
                        map.as_slice().to_vec()
                    } else {
                        strip_stride(map.as_slice(), w, h)
                    };
                    self.decoded += 1;
                    let first = *self.first_pts.get_or_insert(pts);
                    let rel = pts - first;
                    self.skip_jump(rel, damaged);
                    self.emit_until(rel, false);
                    self.last = Some((rel, pixels, damaged));
                    if self.end_index == Some(self.next_index) {
                        // The rest belongs to the next chunk: pause, to be reused.
                        self.eos = true;
                        self.chunk_done = true;
                        let _ = self.pipeline.set_state(gst::State::Paused);
                    }
                }
                None if self.sink.is_eos() => self.finish(None),
                None if waited.elapsed() > self.opts.stall_timeout => {
                    // The pipeline may be blocked in a read that does not return: left to stop
                    // on its own, so the drive goes on to its other files.
                    let why = format!(
                        "no frame for {:?}: the file was abandoned there (do its reads block?)",
                        self.opts.stall_timeout
                    );
                    self.stopped = true;
                    stop_pipeline(&self.pipeline, Duration::ZERO);
                    self.finish(Some((Reason::Stalled, why)));
                }
                None => {}
            }
        }
    }

    fn finish(&mut self, fault: Option<(Reason, String)>) {
        self.eos = true;
        if let Some((rel, _, _)) = &self.last {
            let rel = *rel;
            self.emit_until(rel, true);
        }
        self.damage.decoder_errors = self.errors.load(Ordering::Relaxed);
        // Backward jumps, relative to the first frame: (before, after) with after < before.
        let first = self.first_pts.unwrap_or(0);
        let back = std::mem::take(&mut self.gate.lock().expect("gate").back_jumps);
        self.jumps.extend(back.into_iter().map(|(b, a)| (b as i64 - first, a as i64 - first)));
        if !self.stopped {
            stop_pipeline(&self.pipeline, STOP_WAIT);
            self.stopped = true;
        }
        // A stream that ends well before the duration its container states was cut off (a
        // file cut in transfer, or a recorder's index written ahead of its data); tolerance
        // for an audio track that outlasts the video: a second, and 5 %.
        let last_end =
            self.last.as_ref().map(|(rel, _, _)| self.first_pts.unwrap_or(0) + self.shift.unwrap_or(0) + rel);
        let fault = fault.or_else(|| match (self.duration_ns, last_end) {
            (Some(d), Some(end)) if d - end > (d / 20).max(1_000_000_000) => Some((
                Reason::Truncated,
                format!(
                    "the video ends at {:.2} s of the {:.2} s the container states (the file was cut off)",
                    end as f64 / 1e9,
                    d as f64 / 1e9
                ),
            )),
            _ => None,
        });
        // A salvaged file's frames are kept, and flagged: it is still a cut file.
        let fault = fault.or_else(|| {
            let (secs, from) = self.salvaged.as_ref()?;
            let shown = self.last.as_ref().map_or(0.0, |(rel, _, _)| *rel as f64 / 1e9);
            Some((
                Reason::TruncatedSalvaged,
                format!(
                    "MP4/MOV file cut before its `moov` index: {secs:.1} s of video salvaged from its `mdat` (frames to {shown:.1} s; codec configuration from {from})"
                ),
            ))
        });
        // A file whose boxes are all there was not cut off: its index does not match its data.
        let fault = fault.map(|(code, message)| match code {
            Reason::Truncated if self.complete => (
                Reason::DecodeError,
                format!("{message}; but the file is complete, to its last box: its `moov` index is damaged"),
            ),
            _ => (code, message),
        });
        self.error = fault.map(|(code, message)| VideoError { path: self.path.clone(), code, message });
        if self.error.is_none() && self.decoded == 0 {
            // A header that states a duration, and not one frame: the file was cut off
            // before its first frame.
            let (code, message) = match self.duration_ns.filter(|&d| d > 0) {
                Some(d) if self.complete => (
                    Reason::DecodeError,
                    format!(
                        "no frame could be decoded of the {:.2} s the header states, though the file is complete, to its last box: its `moov` index is damaged",
                        d as f64 / 1e9
                    ),
                ),
                Some(d) => (
                    Reason::Truncated,
                    format!(
                        "the file ends before its first frame, of the {:.2} s its header states (cut off)",
                        d as f64 / 1e9
                    ),
                ),
                None => (Reason::NoVideo, "no video frames in the file".into()),
            };
            self.error = Some(VideoError { path: self.path.clone(), code, message });
        }
    }
}

impl Drop for Segment {
    fn drop(&mut self) {
        if !self.stopped {
            stop_pipeline(&self.pipeline, STOP_WAIT);
            self.stopped = true;
        }
    }
}

/// An `appsrc` that feeds the access units of a cut file's `mdat`, timed at the camera's frame
/// rate from 0, from a thread of its own (bounded: it blocks while 8 MiB wait downstream, and
/// stops when the pipeline does).
fn salvage_source(path: &Path, plan: &salvage::Salvage) -> gst::Element {
    let caps = gst::Caps::builder(plan.codec.caps_name())
        .field("stream-format", plan.stream_format)
        .field("alignment", "au")
        .field("codec_data", gst::Buffer::from_slice(plan.codec_data.clone()))
        .field("width", plan.width)
        .field("height", plan.height)
        .field("framerate", gst::Fraction::new(plan.fps.0, plan.fps.1))
        .build();
    let app = gst_app::AppSrc::builder().caps(&caps).format(gst::Format::Time).block(true).max_bytes(8 << 20).build();
    let (path, units, fps) = (path.to_path_buf(), plan.units.clone(), plan.fps);
    // The access units are hashed as they are read, like what `filesrc` gives.
    let hasher = crate::run::commit::range_hasher(&path);
    let feeder = app.clone();
    std::thread::spawn(move || {
        use std::io::{Read, Seek, SeekFrom};
        let period = 1_000_000_000u64 * fps.1.max(1) as u64 / fps.0.max(1) as u64;
        let Ok(mut f) = std::fs::File::open(&path) else {
            let _ = feeder.end_of_stream();
            return;
        };
        for (k, &(a, b, key)) in units.iter().enumerate() {
            let mut bytes = vec![0u8; (b - a) as usize];
            if f.seek(SeekFrom::Start(a)).is_err() || f.read_exact(&mut bytes).is_err() {
                break;
            }
            if let Some(h) = &hasher {
                h.lock().expect("range hasher").add(a, &bytes);
            }
            let mut buf = gst::Buffer::from_mut_slice(bytes);
            {
                let buf = buf.get_mut().expect("a new buffer is writable");
                // Times in decode order: with B-frames presentation order differs, so the
                // decoded frames are retimed as they come out (see `Gate::retime`).
                let t = gst::ClockTime::from_nseconds(k as u64 * period);
                buf.set_pts(t);
                buf.set_dts(t);
                buf.set_duration(gst::ClockTime::from_nseconds(period));
                if !key {
                    buf.set_flags(gst::BufferFlags::DELTA_UNIT);
                }
            }
            if feeder.push_buffer(buf).is_err() {
                return; // the pipeline stopped
            }
        }
        let _ = feeder.end_of_stream();
    });
    app.upcast()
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
    /// return (a hung network mount) is abandoned after twice `stall_timeout` and a second, and
    /// reported `stalled`, while its thread is left to finish on its own.
    pub fn open(path: &Path, opts: &VideoOptions) -> Result<Self, VideoError> {
        let (tx, rx) = std::sync::mpsc::channel();
        let (p, o) = (path.to_path_buf(), opts.clone());
        std::thread::Builder::new()
            .name("video-open".into())
            .spawn(move || {
                let _ = tx.send(Self::open_here(&p, &o));
            })
            .map_err(|_| thread_failed(path))?;
        let limit = opts.stall_timeout * 2 + Duration::from_secs(1);
        match rx.recv_timeout(limit) {
            Ok(r) => r,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Err(VideoError {
                path: path.into(),
                code: Reason::Stalled,
                message: format!("opening the file took more than {limit:?}: abandoned (do its reads block?)"),
            }),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => Err(thread_failed(path)),
        }
    }

    /// [`Self::open`], on this thread.
    fn open_here(path: &Path, opts: &VideoOptions) -> Result<Self, VideoError> {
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
                let (path, opts, single) = (path.to_path_buf(), opts.clone(), single.clone());
                helpers.push(std::thread::spawn(move || -> Option<Result<Segment, VideoError>> {
                    let seg = match Segment::open(&path, &single) {
                        Ok(s) => s,
                        Err(e) => return Some(Err(e)),
                    };
                    let plan = Plan::new(&seg, &opts)?;
                    (c < plan.chunks).then(|| plan.start(seg, c))
                }));
            }
        }
        let mut first = Segment::open(path, &single)?;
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
        };
        let plan = if parallel { Plan::new(&first, opts) } else { None };
        if let Some(plan) = plan {
            if first.seek_chunk(plan.chunk(0), plan.offset) {
                reader.plan = Some(plan);
                reader.next_chunk = opts.threads as u64;
            } else {
                // Fall back to decoding the file in one piece.
                drop(first);
                helpers.clear();
                first = Segment::open(path, opts)?;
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
        seg.end_index = Some(k0);
        self.split_at = Some(k0);
        tracing::debug!(file = %self.path.display(), from = k0, "a core is free: the rest of the file split off");
        let chunk = Chunk { first_pts, k0, k1: None };
        let (path, opts) = (self.path.clone(), VideoOptions { threads: 1, ..self.opts.clone() });
        // It decodes its whole stretch ahead while the pipeline before it finishes.
        self.segments.push_back(Slot::Opening(std::thread::spawn(move || {
            Segment::open(&path, &opts)?.start_chunk(chunk, offset, tail as u32 + 2)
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
        // Opened (or re-seeked) on a thread of its own: a pipeline takes tens of milliseconds
        // to preroll and seek, time the consumer spends reading the chunk before.
        self.segments.push_back(Slot::Opening(std::thread::spawn(move || {
            if let Some(s) = reuse
                && let Ok(s) = plan.start(s, c)
            {
                return Ok(s);
            }
            plan.start(Segment::open(&path, &opts)?, c)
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
            if let Some(f) = segment.next_frame() {
                self.handed += 1;
                if self.handed.is_multiple_of(25) {
                    self.split_off_the_rest();
                }
                return Some(f);
            }
            self.created_ns = self.created_ns.or(segment.created_ns);
            self.decoded += segment.decoded;
            self.skipped.add(segment.take_skipped());
            self.jumps.append(&mut segment.jumps);
            self.damage.add(std::mem::take(&mut segment.damage));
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

/// The top-level layout of an ISO base media file (MP4, MOV: starts with an `ftyp` box).
struct IsoLayout {
    file: std::fs::File,
    /// Where the `moov` box's body lies (cut at the end of the file), if there is one.
    moov: Option<std::ops::Range<u64>>,
    /// The `moov` box's stated size, when it runs past the end of the file (the file was cut
    /// inside its index), and the bytes of it present.
    moov_cut: Option<(u64, u64)>,
    /// The boxes tile the file exactly, to its last byte: nothing is cut off.
    complete: bool,
}

/// The layout of an ISO base media file; `None` for other files (and for what is not a regular
/// file, such as a pipe, whose bytes are read once, by the decoder).
fn iso_layout(path: &Path) -> Option<IsoLayout> {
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
fn moov_box(path: &Path) -> Option<(std::fs::File, Option<std::ops::Range<u64>>)> {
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

/// Like [`bus_error`], waiting up to `wait` for the error to arrive.
fn bus_error_wait(pipeline: &gst::Pipeline, wait: Duration) -> Option<(Reason, String)> {
    let t = Instant::now();
    loop {
        if let Some(e) = bus_error(pipeline) {
            return Some(e);
        }
        if t.elapsed() > wait {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The first error on the pipeline's bus, classified.
fn bus_error(pipeline: &gst::Pipeline) -> Option<(Reason, String)> {
    drain_bus(pipeline, &mut None, &AtomicU64::new(0))
}

/// Reads the bus: returns the first error, classified; records a container creation time
/// (the `datetime` tag, for example an MP4's `creation_time`) in `created_ns`, and counts a
/// decoder's warnings and QoS messages (frames it could not decode) in `errors`.
fn drain_bus(pipeline: &gst::Pipeline, created_ns: &mut Option<i64>, errors: &AtomicU64) -> Option<(Reason, String)> {
    let bus = pipeline.bus()?;
    while let Some(msg) = bus.pop_filtered(BUS_TYPES) {
        if let Some(fault) = read_message(&msg, created_ns, errors) {
            return Some(fault);
        }
    }
    None
}

/// The bus messages [`read_message`] reads.
const BUS_TYPES: &[gst::MessageType] = &[
    gst::MessageType::Error,
    gst::MessageType::Element,
    gst::MessageType::Tag,
    gst::MessageType::Warning,
    gst::MessageType::Qos,
];

/// How a preroll ended.
enum Preroll {
    Done,
    Failed(Option<(Reason, String)>),
    TimedOut,
}

/// Waits up to `timeout` for the pipeline to preroll, reading its bus meanwhile: an error
/// ends the wait at once.
fn wait_preroll(
    pipeline: &gst::Pipeline,
    timeout: Duration,
    created_ns: &mut Option<i64>,
    errors: &AtomicU64,
    hidden: &ErrorSlot,
) -> Preroll {
    let Some(bus) = pipeline.bus() else { return Preroll::Failed(None) };
    let deadline = Instant::now() + timeout;
    let mut types = BUS_TYPES.to_vec();
    types.push(gst::MessageType::AsyncDone);
    loop {
        // An error that parsebin dropped (see [`count_decoder_errors`]) is looked for every
        // 50 ms.
        if let Some(fault) = hidden.lock().expect("error slot").take() {
            return Preroll::Failed(Some(fault));
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return match pipeline.state(gst::ClockTime::ZERO).0 {
                Ok(gst::StateChangeSuccess::Success | gst::StateChangeSuccess::NoPreroll) => Preroll::Done,
                _ => Preroll::TimedOut,
            };
        }
        let wait = left.min(Duration::from_millis(50));
        let Some(msg) = bus.timed_pop_filtered(gst::ClockTime::from_nseconds(wait.as_nanos() as u64), &types) else {
            continue;
        };
        if let gst::MessageView::AsyncDone(_) = msg.view() {
            if msg.src().is_some_and(|s| s == pipeline.upcast_ref::<gst::Object>()) {
                return Preroll::Done;
            }
            continue;
        }
        if let Some(fault) = read_message(&msg, created_ns, errors) {
            return Preroll::Failed(Some(fault));
        }
    }
}

/// One bus message: an error (classified) or a missing plugin is returned; a creation time
/// tag is recorded; a decoder's warning or QoS message counts as a decoder error.
fn read_message(msg: &gst::Message, created_ns: &mut Option<i64>, errors: &AtomicU64) -> Option<(Reason, String)> {
    let from_decoder =
        || msg.src().and_then(|s| s.downcast_ref::<gst::Element>()).is_some_and(|e| klass_of(e).contains("Decoder"));
    match msg.view() {
        gst::MessageView::Tag(t) => {
            if let Some(dt) = t.tags().get::<gst::tags::DateTime>()
                && let Ok(g) = dt.get().to_g_date_time()
            {
                created_ns.get_or_insert(g.to_unix() * 1_000_000_000 + g.microsecond() as i64 * 1000);
            }
        }
        gst::MessageView::Error(e) => {
            let details = e.debug().map(|d| d.to_string()).unwrap_or_default();
            let (code, message) = classify(&e.error(), &details);
            tracing::debug!("GStreamer error: {message} ({details})");
            return Some((code, message));
        }
        gst::MessageView::Warning(w) if from_decoder() => {
            tracing::debug!("decoder warning: {}", w.error());
            errors.fetch_add(1, Ordering::Relaxed);
        }
        gst::MessageView::Qos(_) if from_decoder() => {
            errors.fetch_add(1, Ordering::Relaxed);
        }
        gst::MessageView::Element(el) => {
            if let Some(s) = el.structure()
                && s.name() == "missing-plugin"
            {
                let detail = s.get::<String>("name").unwrap_or_default();
                let caps = s.get::<gst::Caps>("detail").map(|c| c.to_string()).unwrap_or_default();
                return Some((
                    Reason::MissingPlugin,
                    format!("no GStreamer plugin for {detail} {caps}: install {}", package_for(&caps)),
                ));
            }
        }
        _ => {}
    }
    None
}

/// Classifies a bus error by its GStreamer error domain and code, not by its text (which is
/// translated under other locales).
fn classify(err: &gst::glib::Error, debug: &str) -> (Reason, String) {
    let text = err.to_string();
    let code = if let Some(k) = err.kind::<gst::StreamError>() {
        match k {
            // Typefinding found nothing: not a container any plugin knows.
            gst::StreamError::TypeNotFound | gst::StreamError::WrongType => Reason::NotAVideo,
            gst::StreamError::CodecNotFound => Reason::MissingPlugin,
            // A demuxer that cannot read its container: in a recorded drive, a file cut off
            // (qtdemux's "no moov", "incomplete", "no playable streams").
            gst::StreamError::Demux | gst::StreamError::Format => Reason::Truncated,
            _ => Reason::DecodeError,
        }
    } else if let Some(k) = err.kind::<gst::CoreError>() {
        match k {
            gst::CoreError::MissingPlugin => Reason::MissingPlugin,
            _ => Reason::DecodeError,
        }
    } else if let Some(k) = err.kind::<gst::ResourceError>() {
        match k {
            gst::ResourceError::NotFound | gst::ResourceError::OpenRead | gst::ResourceError::Read => Reason::IoError,
            _ => Reason::DecodeError,
        }
    } else {
        Reason::DecodeError
    };
    let hint = if code == Reason::MissingPlugin {
        format!(" (install {})", package_for(&format!("{text} {debug}")))
    } else {
        String::new()
    };
    (code, format!("{text}{hint}"))
}

/// The Debian package that brings a GStreamer element or a decoder for a caps string.
pub fn package_for(what: &str) -> &'static str {
    let w = what.to_lowercase();
    if w.contains("h264") || w.contains("h265") || w.contains("hevc") || w.contains("mpeg") || w.contains("av1") {
        "gstreamer1.0-libav"
    } else if w.contains("parsebin")
        || w.contains("decodebin")
        || w.contains("videoconvert")
        || w.contains("videoscale")
        || w.contains("theora")
    {
        "gstreamer1.0-plugins-base"
    } else if w.contains("jpeg")
        || w.contains("matroska")
        || w.contains("qtdemux")
        || w.contains("vp8")
        || w.contains("vp9")
    {
        "gstreamer1.0-plugins-good"
    } else {
        "gstreamer1.0-plugins-good, gstreamer1.0-plugins-bad and gstreamer1.0-libav"
    }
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
