//! The decode pipeline of one file or chunk of a file (a [`Segment`]): the file's checks, the
//! GStreamer chain from parsebin to the appsink, the decoder linked when its stream appears
//! (with the pictures no output needs kept from it), the frame gate, preroll, seeks to a chunk,
//! and the frames pulled from the sink with their damage flags.

use super::*;

/// One decoding pipeline over a file, or over one chunk of it.
pub(super) struct Segment {
    pub(super) path: PathBuf,
    pub(super) opts: VideoOptions,
    pub(super) pipeline: gst::Pipeline,
    pub(super) sink: gst_app::AppSink,
    pub(super) first_pts: Option<i64>,
    /// The latest decoded frame: its time relative to `first_pts`, its pixels, and whether it
    /// was decoded after decoder errors.
    pub(super) last: Option<(i64, Vec<u8>, bool)>,
    pub(super) next_index: u64,
    pub(super) ready: std::collections::VecDeque<Frame>,
    /// Output indices from this one on belong to the next chunk.
    pub(super) end_index: Option<u64>,
    /// The probes' state.
    pub(super) gate: Arc<Mutex<Gate>>,
    /// Errors the decoder logged (see [`count_decoder_errors`]).
    pub(super) errors: Arc<AtomicU64>,
    /// Stream time minus presentation time (ns), from the first frame's segment: an MP4 edit
    /// list that starts the media after B-frame reordering delay puts the first frame at 0,
    /// as players (and ffmpeg) do.
    pub(super) shift: Option<i64>,
    /// The decoder's errors when the segment finished (its rows are counted by the reader
    /// as they are handed out).
    pub(super) decoder_errors: u64,
    /// The pipeline was stopped, or left to stop on its own (a read that does not return).
    pub(super) stopped: bool,
    /// An MP4/MOV whose boxes tile the file to its last byte: whatever it lacks is not cut off.
    pub(super) complete: bool,
    /// The segment stopped at its chunk's end (not at the end of the file): it can be reused.
    pub(super) chunk_done: bool,
    pub(super) eos: bool,
    pub(super) error: Option<VideoError>,
    pub(super) created_ns: Option<i64>,
    /// The container's duration (ns), as its header states it.
    pub(super) duration_ns: Option<i64>,
    /// Decoded frames seen.
    pub decoded: u64,
    /// A file cut before its index, decoded from its `mdat`: the seconds of access units
    /// found, and where the codec configuration came from.
    pub(super) salvaged: Option<(f64, String)>,
    /// The shortest interval between two source frames seen (ns).
    pub(super) src_period: Option<i64>,
    /// The source frame period as of the latest frame, from the gate ([`Gate::periods`]).
    pub(super) frozen_period: Option<i64>,
    /// Rows before this output index are not put out ([`Self::resume_at`]).
    pub(super) keep_from: u64,
    /// Jumps of the timestamps: (last frame before, first after), relative ns; `after` is the
    /// smaller for a backward jump.
    pub jumps: Vec<(i64, i64)>,
    /// When the file's pipelines last read bytes or decoded a frame: what the stall timeout
    /// is measured against.
    pub(super) activity: Activity,
    /// The decoder started at the file's first picture (the whole file, or its first chunk),
    /// not at a key frame it was seeked to: its frames are those of one decode of the file,
    /// damaged or not.
    pub(super) from_start: bool,
}

/// When the pipelines of one file last made progress: bytes read from the file, or a frame
/// decoded. A stall is `stall_timeout` without either, not without a frame: a decoder slowed
/// by a loaded machine, or a slow read of a large key frame, still reads or decodes, while a
/// read that does not return (a hung network mount) stops both. Shared by the segments of one
/// file (its chunks), so that progress in any of them counts while it opens.
#[derive(Clone, Debug)]
pub(super) struct Activity(Arc<AtomicU64>);

/// The origin of [`Activity`]'s times.
static EPOCH: std::sync::LazyLock<Instant> = std::sync::LazyLock::new(Instant::now);

impl Activity {
    /// Activity now.
    pub(super) fn new() -> Self {
        let a = Self(Arc::new(AtomicU64::new(0)));
        a.touch();
        a
    }

    /// Progress, now.
    pub(super) fn touch(&self) {
        self.0.fetch_max(EPOCH.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }

    /// How long since the latest progress, or since `since` if that is later (a wait that
    /// began after the pipeline was idle on purpose, its sink full, is counted from the wait).
    pub(super) fn idle_since(&self, since: Instant) -> Duration {
        let last = *EPOCH + Duration::from_nanos(self.0.load(Ordering::Relaxed));
        Instant::now().saturating_duration_since(last.max(since))
    }

    /// Counts each buffer that leaves `src` (the file's source) as progress.
    fn watch(&self, src: &gst::Element) {
        let Some(pad) = src.static_pad("src") else { return };
        let a = self.clone();
        let kinds = gst::PadProbeType::BUFFER
            | gst::PadProbeType::BUFFER_LIST
            | gst::PadProbeType::PUSH
            | gst::PadProbeType::PULL;
        pad.add_probe(kinds, move |_, _| {
            a.touch();
            gst::PadProbeReturn::Ok
        });
    }
}

/// Hashes the bytes `filesrc` gives as they pass, pulled in any order or pushed
/// ([`crate::run::commit::RangeHasher`]): the manifest records the file as it was read, with no
/// second pass over it.
pub(super) fn hash_as_read(src: &gst::Element, path: &Path) {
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
pub(super) fn watch_decoder_input(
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
pub(super) fn decoders_for(caps: &gst::Caps) -> Vec<gst::ElementFactory> {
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
pub(super) struct Plug {
    pub(super) threads: u32,
    /// The output rate, when pictures no output needs are kept from the decoder.
    pub(super) skip: Option<(u64, u64)>,
    pub(super) gate: Arc<Mutex<Gate>>,
    pub(super) errors: Arc<AtomicU64>,
    pub(super) hidden: ErrorSlot,
}

impl Plug {
    /// Links `pad`, a parsed video stream of `parsebin` with `caps`, to `into` through the
    /// highest-ranked decoder that takes those caps and links (as decodebin chooses one: the
    /// `GST_PLUGIN_FEATURE_RANK` environment variable reorders or hides decoders); raw video
    /// is linked as it is. Without a decoder, a missing-plugin message and an error are posted.
    pub(super) fn link(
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
            // Decoder threads. A libav decoder (`max-threads`) gets one whatever the budget: with
            // frame threads, how it conceals damage and which of its threads logs the errors
            // (what flags a row damaged) depend on scheduling, and its output lags its input by
            // a varying amount (what the gate can judge). Cores go to chunks of the file instead
            // ([`super::VideoReader`]). Other decoders (`n-threads`) get the budget.
            if dec.find_property("max-threads").is_some() {
                dec.set_property_from_str("max-threads", "1");
            } else if self.threads > 0 && dec.find_property("n-threads").is_some() {
                dec.set_property_from_str("n-threads", &self.threads.to_string());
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
pub(super) fn stop_pipeline(pipeline: &gst::Pipeline, wait: Duration) {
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
pub(super) fn fail(path: &Path, code: Reason, message: String) -> VideoError {
    VideoError { path: path.into(), code, message }
}

/// A GStreamer element, or the Debian package that has it.
pub(super) fn make(path: &Path, name: &str) -> Result<gst::Element, VideoError> {
    gst::ElementFactory::make(name).build().map_err(|_| {
        fail(path, Reason::MissingPlugin, format!("GStreamer element `{name}` is missing ({})", package_for(name)))
    })
}

/// A pipeline error about `path`.
pub(super) fn pipeline_error<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> VideoError + '_ {
    move |e| fail(path, Reason::Pipeline, e.to_string())
}

/// The file's own checks before GStreamer sees it: that it can be read and is not empty, and,
/// for an MP4/MOV, whether its boxes are all there (`complete`) and, where its `moov` index is
/// missing, the salvage plan of what its `mdat` holds.
pub(super) fn check_file(path: &Path, opts: &VideoOptions) -> Result<(bool, Option<salvage::Salvage>), VideoError> {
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
pub(super) struct Chain {
    /// parsebin: demuxer and parser.
    pub(super) parse: gst::Element,
    /// The first element after the decoder (where the frame gate sits).
    pub(super) head: gst::Element,
    /// Where the decoder links: the first element after it, and the halving pre-scaler's
    /// capsfilter, whose size is set once the decoder's is known.
    pub(super) halve_size: Option<gst::Element>,
    /// The sink.
    pub(super) sink: gst_app::AppSink,
}

/// The chain from `src` to the sink: src ! parsebin, and [halving ->] [flip ->] [crop ->] scale
/// ! convert ! capsfilter [! encoder] ! appsink, added to `pipeline` and linked (the decoder
/// goes between parsebin and the head when the stream appears).
// long: the elements from parsebin to the sink, each optional one (halving, flip, crop,
// encoder) created, added and linked where it sits in the chain.
pub(super) fn build_chain(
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
pub(super) fn add_gate_probe(
    head: &gst::Element,
    gate: &Arc<Mutex<Gate>>,
    errors: &Arc<AtomicU64>,
    opts: &VideoOptions,
    activity: &Activity,
) {
    let (fps_num, fps_den) = (opts.fps_num.max(1), opts.fps_den.max(1));
    let (probe_gate, probe_errors, decoded) = (gate.clone(), errors.clone(), activity.clone());
    head.static_pad("sink").expect("the first element has a sink pad").add_probe(
        gst::PadProbeType::BUFFER,
        move |_, info| {
            decoded.touch();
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
pub(super) struct Streams {
    pub(super) videos: Arc<std::sync::atomic::AtomicU32>,
    pub(super) others: Arc<std::sync::atomic::AtomicU32>,
}

/// Links the decoder (through `plug`) when parsebin exposes the wanted video stream, and sets
/// the halving pre-scaler's size from the stream's. Only that stream is linked; audio (which may
/// come first) and further video streams stay unlinked, which demuxers accept while one stream
/// flows. parsebin exposes a file's streams together, in the demuxer's order: the n-th video pad
/// is the n-th video stream.
pub(super) fn link_on_pad_added(pipeline: &gst::Pipeline, chain: &Chain, opts: &VideoOptions, plug: Plug) -> Streams {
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

/// What a preroll watches besides the bus: the decoder's error count, an error parsebin
/// dropped, and the file's progress.
pub(super) struct Watch<'a> {
    pub(super) errors: &'a AtomicU64,
    pub(super) hidden: &'a ErrorSlot,
    pub(super) activity: &'a Activity,
}

/// Waits for preroll (the first frame at the sink, or a failure) so that files that cannot be
/// played fail here, with the bus's reason; returns the container's creation time where the bus
/// said it. The bus is watched while waiting, so a file GStreamer rejects fails as soon as it
/// says why, however long the pipeline's state change would take to give up.
pub(super) fn preroll(
    path: &Path,
    opts: &VideoOptions,
    pipeline: &gst::Pipeline,
    complete: bool,
    streams: &Streams,
    watch: Watch,
) -> Result<Option<i64>, VideoError> {
    let mut created_ns = None;
    let preroll = match pipeline.set_state(gst::State::Paused) {
        Ok(gst::StateChangeSuccess::Async) => wait_preroll(pipeline, opts.stall_timeout, &mut created_ns, watch),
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
                format!(
                    "nothing read and no frame for {:?} before the first frame: the file was abandoned (do its reads block?)",
                    opts.stall_timeout
                ),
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
pub(super) const STOP_WAIT: Duration = Duration::from_secs(2);

/// A gap between two source frames of more than this many of their periods is a jump.
pub(super) const JUMP_FRAMES: i64 = 5;

/// A chunk of a file: output indices `k0..k1` (`k1` `None`: to the end) of the grid that starts
/// at the file's first frame, presentation time `first_pts` (ns).
#[derive(Debug, Clone, Copy)]
pub(super) struct Chunk {
    pub(super) first_pts: i64,
    pub(super) k0: u64,
    pub(super) k1: Option<u64>,
}

impl Segment {
    /// Builds the pipeline for `path` and waits for preroll, in PAUSED; [`Self::play`] starts it
    /// (or [`Self::restart`] on a chunk). The steps: the file's own checks ([`check_file`]),
    /// the source, the chain from parsebin to the sink ([`build_chain`]), the frame gate on the
    /// chain's first element ([`add_gate_probe`]), the decoder linked when parsebin exposes the
    /// stream ([`link_on_pad_added`]), and the preroll ([`preroll`]).
    /// `activity` is the file's ([`Activity`]): a new one for a file's first segment.
    pub(super) fn open(path: &Path, opts: &VideoOptions, activity: &Activity) -> Result<Self, VideoError> {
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
        activity.watch(&src);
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
        add_gate_probe(&chain.head, &gate, &errors, opts, activity);
        let skip = opts.skip_unshown.then_some((opts.fps_num.max(1), opts.fps_den.max(1)));
        let plug =
            Plug { threads: opts.threads, skip, gate: gate.clone(), errors: errors.clone(), hidden: hidden.clone() };
        let streams = link_on_pad_added(&pipeline, &chain, opts, plug);
        let watch = Watch { errors: &errors, hidden: &hidden, activity };
        let created_ns = preroll(path, opts, &pipeline, complete, &streams, watch)?;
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
            decoder_errors: 0,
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
            frozen_period: None,
            keep_from: 0,
            jumps: Vec::new(),
            activity: activity.clone(),
            from_start: true,
        })
    }

    /// Starts streaming after [`Self::open`] (and [`Self::seek_chunk`]).
    pub(super) fn play(&mut self) {
        if self.pipeline.set_state(gst::State::Playing).is_err() {
            let why = bus_error_wait(&self.pipeline, Duration::from_secs(1))
                .unwrap_or((Reason::DecodeError, "the pipeline could not start decoding".into()));
            self.finish(Some(why));
        }
    }

    /// Presentation time (ns) and stream time (ns) of the prerolled first frame, and the
    /// stream's duration (ns) if known.
    pub(super) fn preroll_times(&self) -> Option<(i64, i64, Option<i64>)> {
        let sample = self.sink.pull_preroll().ok()?;
        let pts = sample.buffer()?.pts()?;
        let segment = sample.segment()?.downcast_ref::<gst::ClockTime>()?;
        let stream = segment.to_stream_time(pts)?;
        let duration = self.pipeline.query_duration::<gst::ClockTime>().map(|d| d.nseconds() as i64);
        Some((pts.nseconds() as i64, stream.nseconds() as i64, duration))
    }

    /// Seeks to `chunk` (exact: from the key frame before it, frames before its start are
    /// decoded but not output), `stream_offset` converting presentation to stream time.
    pub(super) fn seek_chunk(&mut self, chunk: Chunk, stream_offset: i64) -> bool {
        let at = |k: u64| {
            let t = chunk.first_pts + self.out_time(k) + stream_offset;
            gst::ClockTime::from_nseconds(t.max(0) as u64)
        };
        // Past the chunk's end by half a second: frames come out of the demuxer in decode
        // order, so a picture shown just before the end may come after one shown after it.
        let stop = chunk.k1.map(|k| at(k) + gst::ClockTime::from_mseconds(500));
        let start = at(chunk.k0);
        self.end_index = chunk.k1;
        self.gate.lock().expect("gate").end = chunk.k1;
        let flags = gst::SeekFlags::FLUSH | gst::SeekFlags::ACCURATE;
        let ok = self.pipeline.seek(1.0, flags, gst::SeekType::Set, start, gst::SeekType::Set, stop).is_ok();
        // The seek is asynchronous in PAUSED: wait for the new preroll.
        let wait = gst::ClockTime::from_nseconds(self.opts.stall_timeout.as_nanos() as u64);
        ok && matches!(self.pipeline.state(wait).0, Ok(gst::StateChangeSuccess::Success))
    }

    /// Reuses a segment that finished its chunk for another chunk of the same file (cheaper
    /// than a new pipeline, and memory stays put).
    pub(super) fn restart(&mut self, chunk: Chunk, stream_offset: i64) -> bool {
        self.reset_gate(Some(chunk.first_pts), chunk.k0);
        self.first_pts = Some(chunk.first_pts);
        self.next_index = chunk.k0;
        self.last = None;
        self.ready.clear();
        self.eos = false;
        self.chunk_done = false;
        self.error = None;
        self.decoded = 0;
        self.from_start = chunk.k0 == 0;
        if !self.seek_chunk(chunk, stream_offset) {
            return false;
        }
        self.play();
        true
    }

    /// Makes a segment just opened (prerolled, not yet playing) decode the file again from
    /// its start, as a fresh pipeline decoding the whole file does (the same pictures to the
    /// decoder, the same frames through the gate, the same rows), and keep the rows from
    /// output frame `k` on. False if the seek back to the start failed.
    pub(super) fn resume_at(&mut self, k: u64) -> bool {
        self.reset_gate(None, 0);
        self.keep_from = k;
        let flags = gst::SeekFlags::FLUSH | gst::SeekFlags::ACCURATE;
        let wait = gst::ClockTime::from_nseconds(self.opts.stall_timeout.as_nanos() as u64);
        self.pipeline.seek_simple(flags, gst::ClockTime::ZERO).is_ok()
            && matches!(self.pipeline.state(wait).0, Ok(gst::StateChangeSuccess::Success))
    }

    /// Decoder errors so far.
    pub(super) fn errors(&self) -> u64 {
        self.errors.load(Ordering::Relaxed)
    }

    /// Resets the gate and the decoder error count, before a seek: output from frame `next`
    /// on, on the grid of a file whose first frame is at `first` (`None`: the first frame
    /// decoded, as on a fresh pipeline).
    pub(super) fn reset_gate(&mut self, first: Option<i64>, next: u64) {
        self.errors.store(0, Ordering::Relaxed);
        self.frozen_period = None;
        let mut gate = self.gate.lock().expect("gate");
        *gate = Gate { retime: gate.retime, first: first.map(|f| f as u64), next, ..Gate::default() };
    }

    /// Ends the segment's output before output frame `k` (a pipeline of its own decodes the
    /// rest); its gate counts no misjudged picture from there on.
    pub(super) fn end_at(&mut self, k: u64) {
        self.end_index = Some(k);
        self.gate.lock().expect("gate").end = Some(k);
    }

    /// Starts the segment decoding `chunk` ([`Self::restart`]) with room for `queue` output
    /// frames ahead of the reader.
    pub(super) fn start_chunk(mut self, chunk: Chunk, stream_offset: i64, queue: u32) -> Result<Segment, VideoError> {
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
    pub(super) fn take_skipped(&mut self) -> Skipped {
        std::mem::take(&mut self.gate.lock().expect("gate").counts)
    }

    pub(super) fn out_time(&self, k: u64) -> i64 {
        (k as u128 * 1_000_000_000u128 * self.opts.fps_den as u128 / self.opts.fps_num.max(1) as u128) as i64
    }

    /// A forward jump of the timestamps (a camera clock reset, a stream discontinuity): more
    /// than [`JUMP_FRAMES`] source frame periods (and two output periods) since the last
    /// frame. The last frame is shown for one source period, the output times of the jump are
    /// skipped rather than filled with copies of it, and the jump is recorded. Not when the
    /// frame after the gap comes after decoder errors (`damaged`): then the frames between were
    /// lost to damage, and the gap's rows show the last frame, flagged `frozen`.
    pub(super) fn skip_jump(&mut self, rel: i64, damaged: bool) {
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
    pub(super) fn emit_until(&mut self, until: i64, inclusive: bool) {
        let Some((src_pts, pixels, damaged)) = self.last.as_ref() else { return };
        let first = self.first_pts.unwrap_or(0) + self.shift.unwrap_or(0);
        while self.end_index.is_none_or(|end| self.next_index < end) {
            let t = self.out_time(self.next_index);
            if t < until || (inclusive && t == until) {
                let frozen = self.frozen_period.or(self.src_period).is_some_and(|p| t - src_pts > FROZEN_PERIODS * p);
                let fault = if *damaged {
                    Some(Reason::DecodeErrors)
                } else if frozen {
                    Some(Reason::Frozen)
                } else {
                    None
                };
                if self.next_index >= self.keep_from {
                    self.ready.push_back(Frame {
                        index: self.next_index,
                        pts_ns: first + t,
                        source_pts_ns: first + *src_pts,
                        pixels: pixels.clone(),
                        fault,
                    });
                }
                self.next_index += 1;
            } else {
                break;
            }
        }
    }

    /// The next output frame; `None` at the end of the segment or at a fault.
    pub(super) fn next_frame(&mut self) -> Option<Frame> {
        // Idle time before this call is the consumer's, not a stall (the sink was full).
        let waited = Instant::now();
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
                    self.activity.touch();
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
                        while g.periods.front().is_some_and(|&(p, _)| p < pts as u64) {
                            g.periods.pop_front();
                        }
                        if let Some(&(p, period)) = g.periods.front()
                            && p == pts as u64
                        {
                            self.frozen_period = Some(period as i64);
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
                None if self.activity.idle_since(waited) > self.opts.stall_timeout => {
                    // The pipeline may be blocked in a read that does not return: left to stop
                    // on its own, so the drive goes on to its other files.
                    let why = format!(
                        "nothing read and no frame for {:?}: the file was abandoned there (do its reads block?)",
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

    pub(super) fn finish(&mut self, fault: Option<(Reason, String)>) {
        self.eos = true;
        if let Some((rel, _, _)) = &self.last {
            let rel = *rel;
            self.emit_until(rel, true);
        }
        self.decoder_errors = self.errors.load(Ordering::Relaxed);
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
pub(super) fn salvage_source(path: &Path, plan: &salvage::Salvage) -> gst::Element {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Idle time runs from the latest progress, or from the start of a wait begun later; a
    /// touch starts it again. (Bounds only, that no scheduling delay can cross.)
    #[test]
    fn activity_counts_idle_time_from_the_latest_progress_or_the_wait() {
        let early = Instant::now();
        let a = Activity::new();
        std::thread::sleep(Duration::from_millis(30));
        assert!(a.idle_since(early) >= Duration::from_millis(30));
        let late = Instant::now();
        let idle = a.idle_since(late);
        assert!(idle <= late.elapsed(), "counted from the wait, begun after the progress");
        let t = Instant::now();
        a.clone().touch();
        let idle = a.idle_since(early);
        assert!(idle <= t.elapsed(), "a touch through a clone counts");
    }
}
