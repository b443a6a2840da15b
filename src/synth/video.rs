//! Encoding a generated drive's dashcam view: frames from [`Renderer`] pushed through
//! `appsrc ! openh264enc ! h264parse ! mp4mux ! filesink`, one pipeline per file, files split
//! like a dashcam's (one minute by default) and named after their start time on the camera's
//! clock. Files are encoded in parallel, each by a single-threaded encoder, so the bytes do not
//! depend on scheduling.

use std::path::{Path, PathBuf};

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;

use super::SynthError;
use super::render::{Renderer, Scenery, View};

/// The dashcam side of a generated drive.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpec {
    /// Frame width, pixels (even).
    pub width: usize,
    /// Frame height, pixels (even).
    pub height: usize,
    /// Frames per second.
    pub fps: u32,
    /// Length of one file, seconds (the last file of a drive may be shorter).
    pub file_seconds: u32,
}

impl Default for VideoSpec {
    fn default() -> Self {
        Self { width: 1280, height: 720, fps: 30, file_seconds: 60 }
    }
}

/// One video file to encode: which frames of the drive it holds and what they show.
#[derive(Debug, Clone)]
pub(crate) struct FileJob {
    pub path: PathBuf,
    /// Start on the camera clock, whole seconds since the epoch.
    pub start_s: i64,
    /// The views of its frames, in order.
    pub views: Vec<View>,
    /// What the drive's road looks like.
    pub scenery: Scenery,
}

/// Presentation time of frame `i` at `fps`, ns.
pub(crate) fn pts_ns(i: u64, fps: u32) -> u64 {
    i * 1_000_000_000 / fps as u64
}

fn err(path: &Path, message: impl std::fmt::Display) -> SynthError {
    SynthError::Video { path: path.to_path_buf(), message: message.to_string() }
}

/// Encodes one file.
pub(crate) fn encode(job: &FileJob, spec: &VideoSpec) -> Result<(), SynthError> {
    let path = job.path.as_path();
    crate::video::init().map_err(|e| err(path, e))?;
    let make = |name: &str| crate::video::encode::element(name).map_err(|e| err(path, e));
    let caps = gst::Caps::builder("video/x-raw")
        .field("format", "I420")
        .field("width", spec.width as i32)
        .field("height", spec.height as i32)
        .field("framerate", gst::Fraction::new(spec.fps as i32, 1))
        .field("pixel-aspect-ratio", gst::Fraction::new(1, 1))
        .build();
    let src = gst_app::AppSrc::builder().caps(&caps).format(gst::Format::Time).block(true).is_live(false).build();
    src.set_property("max-buffers", 4u64);
    let enc = make("openh264enc")?;
    // One thread per encoder: files are encoded in parallel instead, and the output does not
    // depend on thread timing. A key frame every second, like a dashcam's.
    enc.set_property("multi-thread", 1u32);
    enc.set_property_from_str("complexity", "low");
    enc.set_property("gop-size", spec.fps);
    enc.set_property("bitrate", (spec.width * spec.height * spec.fps as usize / 8).min(u32::MAX as usize) as u32);
    let parse = make("h264parse")?;
    let mux = make("mp4mux")?;
    let sink = make("filesink")?;
    sink.set_property("location", path.to_string_lossy().as_ref());
    let pipeline = gst::Pipeline::new();
    pipeline.add_many([src.upcast_ref(), &enc, &parse, &mux, &sink]).map_err(|e| err(path, e))?;
    gst::Element::link_many([src.upcast_ref(), &enc, &parse, &mux, &sink]).map_err(|e| err(path, e))?;
    let encoded = crate::video::encode::count_encoded(&enc, &parse);
    let pool = gst::BufferPool::new();
    let mut renderer = Renderer::new(spec.width, spec.height).with_scenery(&job.scenery);
    let size = renderer.frame_bytes();
    let mut config = pool.config();
    config.set_params(Some(&caps), size as u32, 6, 0);
    pool.set_config(config).map_err(|e| err(path, e))?;
    pool.set_active(true).map_err(|e| err(path, e))?;
    pipeline.set_state(gst::State::Playing).map_err(|e| err(path, e))?;
    let result = (|| {
        for (i, view) in job.views.iter().enumerate() {
            let mut buffer = pool.acquire_buffer(None).map_err(|e| err(path, e))?;
            {
                let b = buffer.get_mut().expect("a pooled buffer is writable");
                let t = pts_ns(i as u64, spec.fps);
                b.set_pts(gst::ClockTime::from_nseconds(t));
                b.set_duration(gst::ClockTime::from_nseconds(pts_ns(i as u64 + 1, spec.fps) - t));
                let mut map = b.map_writable().map_err(|e| err(path, e))?;
                renderer.draw(view, map.as_mut_slice());
            }
            if src.push_buffer(buffer).is_err() {
                break; // The error is on the bus.
            }
        }
        crate::video::encode::finish_after_encoder(&pipeline, &parse, &encoded, job.views.len() as u64)
            .map_err(|e| err(path, e))
    })();
    let _ = pipeline.set_state(gst::State::Null);
    let _ = pool.set_active(false);
    result?;
    set_creation_time(path, job.start_s)
}

/// Seconds from 1904-01-01 (the ISO-BMFF epoch) to 1970-01-01.
const MP4_EPOCH_OFFSET: i64 = 2_082_844_800;

/// Sets the creation and modification times of the `mvhd`, `tkhd` and `mdhd` boxes to the
/// file's start: mp4mux writes the wall-clock time there, which would make the bytes differ
/// between runs, and a dashcam writes its recording time.
fn set_creation_time(path: &Path, start_s: i64) -> Result<(), SynthError> {
    let mut data = std::fs::read(path).map_err(|e| err(path, e))?;
    let when = (start_s + MP4_EPOCH_OFFSET) as u64;
    fn walk(data: &mut [u8], when: u64, found: &mut usize) {
        let mut pos = 0usize;
        while pos + 8 <= data.len() {
            let size = u32::from_be_bytes(data[pos..pos + 4].try_into().expect("4 bytes")) as usize;
            let (size, header) = match size {
                0 => (data.len() - pos, 8),
                1 if pos + 16 <= data.len() => {
                    (u64::from_be_bytes(data[pos + 8..pos + 16].try_into().expect("8 bytes")) as usize, 16)
                }
                s => (s, 8),
            };
            if size < header || pos + size > data.len() {
                return;
            }
            let kind: [u8; 4] = data[pos + 4..pos + 8].try_into().expect("4 bytes");
            let body = &mut data[pos + header..pos + size];
            match &kind {
                b"moov" | b"trak" | b"mdia" => walk(body, when, found),
                b"mvhd" | b"tkhd" | b"mdhd" if body.len() >= 20 => {
                    if body[0] == 1 {
                        body[4..12].copy_from_slice(&when.to_be_bytes());
                        body[12..20].copy_from_slice(&when.to_be_bytes());
                    } else {
                        body[4..8].copy_from_slice(&(when as u32).to_be_bytes());
                        body[8..12].copy_from_slice(&(when as u32).to_be_bytes());
                    }
                    *found += 1;
                }
                _ => {}
            }
            pos += size;
        }
    }
    let mut found = 0;
    walk(&mut data, when, &mut found);
    if found < 3 {
        return Err(err(path, "the muxer wrote no mvhd/tkhd/mdhd boxes"));
    }
    std::fs::write(path, data).map_err(|e| err(path, e))
}

/// `YYYY-MM-DD_HH-MM-SS` of epoch seconds (UTC), as dashcams name their files.
pub(crate) fn stamp(secs: i64) -> String {
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}_{:02}-{:02}-{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_name_stamps_read_back() {
        for secs in [700_000_000, 1_580_740_271, 951_782_400 /* 2000-02-29 */, 4_102_444_799] {
            let name = format!("front_{}.mp4", stamp(secs));
            assert_eq!(crate::stages::video_decode::start_from_name(&name), Some(secs * 1_000_000_000), "{name}");
        }
        assert_eq!(stamp(1_580_740_271), "2020-02-03_14-31-11");
    }
}
