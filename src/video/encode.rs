//! Encoding RGB frames to an H.264 MP4 file with GStreamer:
//! `appsrc (RGB) ! videoconvert ! openh264enc ! h264parse ! mp4mux faststart=true ! filesink`:
//! yuv420p, a key frame every `gop` frames, the index (`moov`) at the front of the file so a
//! reader seeks without scanning it.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;

/// An MP4 file being written, frame by frame.
pub struct Mp4Writer {
    path: PathBuf,
    pipeline: gst::Pipeline,
    src: gst_app::AppSrc,
    parse: gst::Element,
    encoded: Arc<Encoded>,
    frames: u64,
    fps: u32,
    frame_bytes: usize,
}

/// Settings of an [`Mp4Writer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mp4Spec {
    /// Frame width, pixels (even).
    pub width: u32,
    /// Frame height, pixels (even).
    pub height: u32,
    /// Frames per second.
    pub fps: u32,
    /// Frames from one key frame to the next.
    pub gop: u32,
    /// Target bit rate, bits per second.
    pub bitrate: u32,
}

fn err(path: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", path.display())
}

/// A GStreamer element, or what is missing and which Debian package has it.
pub(crate) fn element(name: &str) -> Result<gst::Element, String> {
    gst::ElementFactory::make(name)
        .build()
        .map_err(|_| format!("GStreamer element `{name}` is missing ({})", super::package_for(name)))
}

/// Counts the buffers an encoding chain puts out, for [`finish_after_encoder`]: those leaving
/// the encoder and those leaving the parser after it.
#[derive(Debug, Default)]
pub(crate) struct Encoded {
    encoder: AtomicU64,
    parser: AtomicU64,
}

/// Counts the buffers leaving `enc` and `parse` (the element after it).
pub(crate) fn count_encoded(enc: &gst::Element, parse: &gst::Element) -> Arc<Encoded> {
    let counts = Arc::new(Encoded::default());
    for (element, which) in [(enc, 0), (parse, 1)] {
        let seen = counts.clone();
        let pad = element.static_pad("src").expect("an encoder and a parser have a src pad");
        pad.add_probe(gst::PadProbeType::BUFFER, move |_, _| {
            let c = if which == 0 { &seen.encoder } else { &seen.parser };
            c.fetch_add(1, Ordering::Release);
            gst::PadProbeReturn::Ok
        });
    }
    counts
}

/// How long the parser may sit on frames the encoder has put out before end-of-stream is sent
/// anyway (it drains what it holds on end-of-stream).
const PARSER_HOLD: std::time::Duration = std::time::Duration::from_millis(500);

/// Ends an encoding pipeline once all `frames` went through the encoder and the parser after
/// it, and waits for the file: end-of-stream goes in after the encoder (at `parse`), not
/// through it, because openh264enc's drain at end-of-stream makes libopenh264 print a spurious
/// "cmInitParaError", and the encoder has no look-ahead, so nothing is left to drain.
///
/// It waits for the parser's count, not only the encoder's: the encoder's count goes up as a
/// buffer leaves it, before the parser has taken it, and an end-of-stream sent in between
/// overtakes the last frame (a 199-frame file for 200 frames, now and then). Once the parser
/// has put a buffer out it holds the stream lock that the end-of-stream waits for.
pub(crate) fn finish_after_encoder(
    pipeline: &gst::Pipeline,
    parse: &gst::Element,
    encoded: &Encoded,
    frames: u64,
) -> Result<(), String> {
    let bus = pipeline.bus().expect("a pipeline has a bus");
    let mut eos_sent = false;
    let mut all_encoded_at: Option<std::time::Instant> = None;
    loop {
        if !eos_sent {
            let parsed = encoded.parser.load(Ordering::Acquire) >= frames;
            if all_encoded_at.is_none() && encoded.encoder.load(Ordering::Acquire) >= frames {
                all_encoded_at = Some(std::time::Instant::now());
            }
            if parsed || all_encoded_at.is_some_and(|t| t.elapsed() >= PARSER_HOLD) {
                parse.static_pad("sink").expect("a parser has a sink pad").send_event(gst::event::Eos::new());
                eos_sent = true;
            }
        }
        let wait = if eos_sent { gst::ClockTime::NONE } else { Some(gst::ClockTime::from_mseconds(2)) };
        match bus.timed_pop_filtered(wait, &[gst::MessageType::Eos, gst::MessageType::Error]) {
            Some(msg) => match msg.view() {
                gst::MessageView::Error(e) => return Err(format!("encoding failed: {}", e.error())),
                _ => return Ok(()),
            },
            None if eos_sent => return Err("the pipeline ended without end-of-stream".into()),
            None => {}
        }
    }
}

impl Mp4Writer {
    /// Starts writing `path`.
    pub fn create(path: &Path, spec: Mp4Spec) -> Result<Self, String> {
        super::init().map_err(|e| err(path, e))?;
        let make = |name: &str| element(name).map_err(|e| err(path, e));
        let caps = gst::Caps::builder("video/x-raw")
            .field("format", "RGB")
            .field("width", spec.width as i32)
            .field("height", spec.height as i32)
            .field("framerate", gst::Fraction::new(spec.fps as i32, 1))
            .field("pixel-aspect-ratio", gst::Fraction::new(1, 1))
            .build();
        let src = gst_app::AppSrc::builder().caps(&caps).format(gst::Format::Time).block(true).is_live(false).build();
        src.set_property("max-buffers", 4u64);
        let convert = make("videoconvert")?;
        let i420 = make("capsfilter")?;
        i420.set_property("caps", gst::Caps::builder("video/x-raw").field("format", "I420").build());
        let enc = make("openh264enc")?;
        // One thread: files are encoded in parallel by the workers instead.
        enc.set_property("multi-thread", 1u32);
        enc.set_property_from_str("complexity", "low");
        enc.set_property("gop-size", spec.gop.max(1));
        enc.set_property("bitrate", spec.bitrate);
        let parse = make("h264parse")?;
        let mux = make("mp4mux")?;
        mux.set_property("faststart", true);
        mux.set_property("faststart-file", format!("{}.moov-tmp", path.display()));
        let sink = make("filesink")?;
        sink.set_property("location", path.to_string_lossy().as_ref());
        let pipeline = gst::Pipeline::new();
        let chain = [src.upcast_ref(), &convert, &i420, &enc, &parse, &mux, &sink];
        pipeline.add_many(chain).map_err(|e| err(path, e))?;
        gst::Element::link_many(chain).map_err(|e| err(path, e))?;
        let encoded = count_encoded(&enc, &parse);
        pipeline.set_state(gst::State::Playing).map_err(|e| err(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            pipeline,
            src,
            parse,
            encoded,
            frames: 0,
            fps: spec.fps,
            frame_bytes: (spec.width * spec.height * 3) as usize,
        })
    }

    /// Appends one frame (`height * width * 3` RGB bytes, row-major).
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), String> {
        let pts = self.frames * 1_000_000_000 / self.fps as u64;
        self.push_at(rgb, pts)
    }

    /// Appends one frame at presentation time `pts_ns` (increasing; a camera whose clock jumps
    /// writes such files).
    pub fn push_at(&mut self, rgb: &[u8], pts_ns: u64) -> Result<(), String> {
        if rgb.len() != self.frame_bytes {
            return Err(err(&self.path, format!("a frame of {} bytes, not {}", rgb.len(), self.frame_bytes)));
        }
        let mut buffer = gst::Buffer::from_slice(rgb.to_vec());
        {
            let b = buffer.get_mut().expect("a new buffer is writable");
            b.set_pts(gst::ClockTime::from_nseconds(pts_ns));
            b.set_duration(gst::ClockTime::from_nseconds(1_000_000_000 / self.fps as u64));
        }
        self.frames += 1;
        self.src.push_buffer(buffer).map_err(|e| err(&self.path, format!("encoding failed: {e:?}")))?;
        Ok(())
    }

    /// Ends the stream and waits for the file to be complete.
    pub fn finish(self) -> Result<u64, String> {
        let result = finish_after_encoder(&self.pipeline, &self.parse, &self.encoded, self.frames);
        let _ = self.pipeline.set_state(gst::State::Null);
        result.map_err(|e| err(&self.path, e))?;
        clear_header_times(&self.path).map_err(|e| err(&self.path, e))?;
        Ok(self.frames)
    }
}

/// mp4mux stamps the movie, track and media headers with the wall clock. The same frames must
/// give the same bytes (a rerun's export equals the first run's, and a drive's output depends
/// on the drive alone), so those creation and modification times are set to 0, "not set", as
/// ffmpeg writes them without a `creation_time`.
fn clear_header_times(path: &Path) -> std::io::Result<()> {
    use std::io::{Read, Seek, SeekFrom, Write};
    let mut f = std::fs::OpenOptions::new().read(true).write(true).open(path)?;
    let len = f.metadata()?.len();
    let mut pos = 0u64;
    while pos + 8 <= len {
        let mut h = [0u8; 8];
        f.seek(SeekFrom::Start(pos))?;
        f.read_exact(&mut h)?;
        let size = match u32::from_be_bytes([h[0], h[1], h[2], h[3]]) as u64 {
            0 => len - pos,
            1 => {
                let mut l = [0u8; 8];
                f.read_exact(&mut l)?;
                u64::from_be_bytes(l)
            }
            n => n,
        };
        if size < 8 {
            break;
        }
        if &h[4..8] == b"moov" {
            let mut moov = vec![0u8; size as usize];
            f.seek(SeekFrom::Start(pos))?;
            f.read_exact(&mut moov)?;
            clear_times_in(&mut moov[8..]);
            f.seek(SeekFrom::Start(pos))?;
            f.write_all(&moov)?;
            return f.sync_all();
        }
        pos += size;
    }
    Ok(())
}

/// Clears the times of the `mvhd`, `tkhd` and `mdhd` boxes among `boxes`, in `trak` and `mdia`.
fn clear_times_in(boxes: &mut [u8]) {
    let mut at = 0usize;
    while at + 8 <= boxes.len() {
        let size = u32::from_be_bytes([boxes[at], boxes[at + 1], boxes[at + 2], boxes[at + 3]]) as usize;
        if size < 8 || at + size > boxes.len() {
            return;
        }
        let kind: [u8; 4] = boxes[at + 4..at + 8].try_into().expect("4 bytes");
        let body = &mut boxes[at + 8..at + size];
        match &kind {
            b"mvhd" | b"tkhd" | b"mdhd" if !body.is_empty() => {
                // Version and flags, then creation and modification time: 32 bits each in
                // version 0, 64 in version 1.
                let end = if body[0] == 1 { 20 } else { 12 };
                if body.len() >= end {
                    body[4..end].fill(0);
                }
            }
            b"trak" | b"mdia" => clear_times_in(body),
            _ => {}
        }
        at += size;
    }
}

impl Drop for Mp4Writer {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_go_in_and_the_index_comes_first() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("a.mp4");
        let spec = Mp4Spec { width: 64, height: 48, fps: 5, gop: 5, bitrate: 200_000 };
        let mut w = Mp4Writer::create(&path, spec).unwrap();
        for i in 0..12u8 {
            w.push(&vec![i * 20; 64 * 48 * 3]).unwrap();
        }
        assert_eq!(w.finish().unwrap(), 12);
        let data = std::fs::read(&path).unwrap();
        // The same frames, the same bytes: no wall-clock time in the headers.
        std::thread::sleep(std::time::Duration::from_millis(1100));
        let again = tmp.path().join("b.mp4");
        let mut w = Mp4Writer::create(&again, spec).unwrap();
        for i in 0..12u8 {
            w.push(&vec![i * 20; 64 * 48 * 3]).unwrap();
        }
        w.finish().unwrap();
        assert!(data == std::fs::read(&again).unwrap(), "two encodings of the same frames differ");
        let (moov, mdat) = (find(&data, b"moov"), find(&data, b"mdat"));
        assert!(moov.unwrap() < mdat.unwrap(), "moov after mdat");
        // Decoded back: 12 frames.
        let opts = crate::video::VideoOptions { fps_num: 5, fps_den: 1, width: 64, height: 48, ..Default::default() };
        let mut r = crate::video::VideoReader::open(&path, &opts).unwrap();
        let mut n = 0;
        while r.next_frame().is_some() {
            n += 1;
        }
        assert_eq!(n, 12);
    }

    fn find(data: &[u8], kind: &[u8; 4]) -> Option<usize> {
        data.windows(4).position(|w| w == kind)
    }
}
