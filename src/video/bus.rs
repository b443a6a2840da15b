//! The pipeline's bus and what it says: errors waited for or drained, the preroll watched
//! against the stall timeout, each message read (the container's creation time, decoder error
//! counts), errors classified into quarantine reasons, and the Debian package a missing element
//! comes from.

use super::*;

/// Like [`bus_error`], waiting up to `wait` for the error to arrive.
pub(super) fn bus_error_wait(pipeline: &gst::Pipeline, wait: Duration) -> Option<(Reason, String)> {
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
pub(super) fn bus_error(pipeline: &gst::Pipeline) -> Option<(Reason, String)> {
    drain_bus(pipeline, &mut None, &AtomicU64::new(0))
}

/// Reads the bus: returns the first error, classified; records a container creation time
/// (the `datetime` tag, for example an MP4's `creation_time`) in `created_ns`, and counts a
/// decoder's warnings and QoS messages (frames it could not decode) in `errors`.
pub(super) fn drain_bus(
    pipeline: &gst::Pipeline,
    created_ns: &mut Option<i64>,
    errors: &AtomicU64,
) -> Option<(Reason, String)> {
    let bus = pipeline.bus()?;
    while let Some(msg) = bus.pop_filtered(BUS_TYPES) {
        if let Some(fault) = read_message(&msg, created_ns, errors) {
            return Some(fault);
        }
    }
    None
}

/// The bus messages [`read_message`] reads.
pub(super) const BUS_TYPES: &[gst::MessageType] = &[
    gst::MessageType::Error,
    gst::MessageType::Element,
    gst::MessageType::Tag,
    gst::MessageType::Warning,
    gst::MessageType::Qos,
];

/// How a preroll ended.
pub(super) enum Preroll {
    Done,
    Failed(Option<(Reason, String)>),
    TimedOut,
}

/// Waits for the pipeline to preroll until it has made no progress for `timeout` (see
/// [`Activity`]), reading its bus meanwhile: an error ends the wait at once.
pub(super) fn wait_preroll(
    pipeline: &gst::Pipeline,
    timeout: Duration,
    created_ns: &mut Option<i64>,
    watch: Watch,
) -> Preroll {
    let Some(bus) = pipeline.bus() else { return Preroll::Failed(None) };
    let since = Instant::now();
    let mut types = BUS_TYPES.to_vec();
    types.push(gst::MessageType::AsyncDone);
    loop {
        // An error that parsebin dropped (see [`count_decoder_errors`]) is looked for every
        // 50 ms.
        if let Some(fault) = watch.hidden.lock().expect("error slot").take() {
            // A missing plugin said on the bus is the cause of the stream errors after it
            // (which one is seen first depends on scheduling): it wins.
            while let Some(msg) = bus.pop_filtered(&types) {
                if let Some(why) = read_message(&msg, created_ns, watch.errors)
                    && why.0 == Reason::MissingPlugin
                {
                    return Preroll::Failed(Some(why));
                }
            }
            return Preroll::Failed(Some(fault));
        }
        let left = timeout.saturating_sub(watch.activity.idle_since(since));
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
        if let Some(fault) = read_message(&msg, created_ns, watch.errors) {
            return Preroll::Failed(Some(fault));
        }
    }
}

/// One bus message: an error (classified) or a missing plugin is returned; a creation time
/// tag is recorded; a decoder's warning or QoS message counts as a decoder error.
pub(super) fn read_message(
    msg: &gst::Message,
    created_ns: &mut Option<i64>,
    errors: &AtomicU64,
) -> Option<(Reason, String)> {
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
pub(super) fn classify(err: &gst::glib::Error, debug: &str) -> (Reason, String) {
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
pub(super) fn count_decoder_errors() {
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
pub(super) type ErrorSlot = Arc<Mutex<Option<(Reason, String)>>>;

/// An element of a decoding pipeline: where its error goes, and the reason code it gets.
pub(super) struct Watched {
    slot: std::sync::Weak<Mutex<Option<(Reason, String)>>>,
    code: Reason,
}

/// The elements of the decoding pipelines by name (GStreamer names them uniquely in a process),
/// with their pipeline's error slot and the reason code their errors get: a demuxer's error
/// is what [`classify`] makes of it (`truncated`, for a file it cannot read), others'
/// `decode_error`.
pub(super) static ELEMENT_ERRORS: std::sync::LazyLock<Mutex<std::collections::HashMap<String, Watched>>> =
    std::sync::LazyLock::new(Default::default);

/// An element's factory class (`Codec/Decoder/Video`, `Codec/Demuxer`, ...), or "".
pub(super) fn klass_of(element: &gst::Element) -> String {
    element.factory().map(|f| f.klass().to_string()).unwrap_or_default()
}

/// Registers `element` of a pipeline whose error slot is `slot`.
pub(super) fn watch_element_errors(element: &gst::Element, slot: &ErrorSlot) {
    let code = if klass_of(element).contains("Demux") { Reason::Truncated } else { Reason::DecodeError };
    let Ok(mut m) = ELEMENT_ERRORS.lock() else { return };
    if m.len() >= 4096 {
        m.retain(|_, w| w.slot.strong_count() > 0);
    }
    m.insert(element.name().to_string(), Watched { slot: Arc::downgrade(slot), code });
}
