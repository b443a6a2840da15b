//! The GStreamer video reader on the real highway clip and on files made with GStreamer here.

use std::path::{Path, PathBuf};
use std::process::Command;

use dashflow::video::{VideoOptions, VideoReader};

use crate::common::shared_data;

fn decode_all(path: &Path) -> (Vec<dashflow::video::Frame>, Option<dashflow::video::VideoError>) {
    let mut r = match VideoReader::open(path, &VideoOptions::default()) {
        Ok(r) => r,
        Err(e) => return (Vec::new(), Some(e)),
    };
    let mut frames = Vec::new();
    while let Some(f) = r.next_frame() {
        frames.push(f);
    }
    (frames, r.take_error())
}

/// Encodes a test pattern with gst-launch-1.0 (from Debian's gstreamer1.0-tools).
fn make_video(dir: &Path, name: &str, encoder: &str, seconds: u32, fps: u32) -> PathBuf {
    let out = dir.join(name);
    let frames = seconds * fps;
    let desc = format!(
        "videotestsrc num-buffers={frames} pattern=ball ! video/x-raw,width=320,height=240,framerate={fps}/1 ! videoconvert ! {encoder} filesink location={}",
        out.display()
    );
    let st = Command::new("gst-launch-1.0")
        .arg("-q")
        .args(desc.split(' '))
        .status()
        .expect("gst-launch-1.0 (gstreamer1.0-tools)");
    assert!(st.success(), "{desc}");
    out
}

#[test]
fn highway_clip_gives_45_frames_every_200_ms() {
    let Some(data) = shared_data() else { return };
    let (frames, err) = decode_all(&data.join("video/highway_960x540_25fps_audio-first.mp4"));
    assert_eq!(err, None);
    assert_eq!(frames.len(), 45);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.index, k as u64);
        assert_eq!(f.pts_ns, k as i64 * 200_000_000);
        assert!(f.source_pts_ns <= f.pts_ns && f.pts_ns - f.source_pts_ns < 40_000_000, "{k}: {}", f.source_pts_ns);
        assert_eq!(f.pixels.len(), 256 * 256 * 3);
    }
    // Real footage, not a blank frame.
    let mean = frames[10].pixels.iter().map(|&p| p as f64).sum::<f64>() / frames[10].pixels.len() as f64;
    assert!((30.0..220.0).contains(&mean), "{mean}");
}

/// Letterbox keeps the 16:9 picture whole between black bands; centre crop and stretch fill the
/// frame.
#[test]
fn letterbox_and_center_crop() {
    let Some(data) = shared_data() else { return };
    let clip = data.join("video/highway_960x540_25fps_audio-first.mp4");
    let first = |resize| {
        let opts = VideoOptions { resize, ..Default::default() };
        let mut r = VideoReader::open(&clip, &opts).unwrap();
        r.next_frame().unwrap().pixels
    };
    let row_mean =
        |p: &[u8], y: usize| p[y * 256 * 3..(y + 1) * 256 * 3].iter().map(|&v| v as f64).sum::<f64>() / 768.0;
    let boxed = first(dashflow::video::Resize::Letterbox);
    // 960x540 in 256x256: a 144-row picture, 56 black rows above and below.
    assert!(
        row_mean(&boxed, 10) < 20.0 && row_mean(&boxed, 245) < 20.0,
        "{} {}",
        row_mean(&boxed, 10),
        row_mean(&boxed, 245)
    );
    assert!(row_mean(&boxed, 128) > 40.0);
    for resize in [dashflow::video::Resize::CenterCrop, dashflow::video::Resize::Stretch] {
        let p = first(resize);
        assert!(row_mean(&p, 10) > 40.0, "{resize:?}: {}", row_mean(&p, 10));
    }
}

#[test]
fn h265_mp4_and_mjpeg_mkv_decode() {
    let tmp = tempfile::tempdir().unwrap();
    let h265 = make_video(tmp.path(), "a.mp4", "x265enc ! h265parse ! mp4mux !", 3, 25);
    let mjpeg = make_video(tmp.path(), "b.mkv", "jpegenc ! matroskamux !", 3, 10);
    let ts = make_video(tmp.path(), "c.ts", "x265enc ! h265parse ! mpegtsmux !", 3, 25);
    for p in [h265, mjpeg, ts] {
        let (frames, err) = decode_all(&p);
        assert_eq!(err, None, "{}", p.display());
        // 3 s: last frame at 2.96 s (25 fps) or 2.9 s (10 fps) -> outputs 0, 0.2, ..., 2.8.
        assert_eq!(frames.len(), 15, "{}", p.display());
    }
}

#[test]
fn damaged_files_are_reported_and_keep_what_decoded() {
    let tmp = tempfile::tempdir().unwrap();
    let good = make_video(tmp.path(), "good.mkv", "jpegenc ! matroskamux !", 4, 10);
    // Cut mid-stream, as a power cut would.
    let bytes = std::fs::read(&good).unwrap();
    let cut = tmp.path().join("cut.mkv");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (frames, err) = decode_all(&cut);
    assert!(!frames.is_empty() && frames.len() < 20, "{}", frames.len());
    // The stream ends well before the duration in the file's header.
    assert_eq!(err.expect("a fault").code, "truncated");
    // An MP4 without its moov atom (written last by mp4mux) cannot be played by GStreamer;
    // its H.265 frames are salvaged with the configuration of the complete file beside it.
    let mp4 = make_video(tmp.path(), "good.mp4", "x265enc ! h265parse ! mp4mux !", 2, 25);
    let bytes = std::fs::read(&mp4).unwrap();
    let nomoov = tmp.path().join("nomoov.mp4");
    std::fs::write(&nomoov, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let (frames, err) = decode_all(&nomoov);
    assert!(!frames.is_empty() && frames.len() < 10, "{} frames", frames.len());
    let err = err.expect("an error");
    assert_eq!(err.code, "truncated_salvaged", "{err:?}");
    // Alone in its folder, nothing gives its configuration: it stays truncated.
    let alone = tempfile::tempdir().unwrap();
    let nomoov = alone.path().join("nomoov.mp4");
    std::fs::write(&nomoov, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let (frames, err) = decode_all(&nomoov);
    assert!(frames.is_empty());
    let err = err.expect("an error");
    assert_eq!(err.code, "truncated", "{err:?}");
    // Not a video at all, and an empty file.
    let junk = tmp.path().join("junk.mp4");
    std::fs::write(&junk, b"this is not a video file, just text\n".repeat(100)).unwrap();
    let (frames, err) = decode_all(&junk);
    assert!(frames.is_empty());
    let err = err.expect("an error");
    assert_eq!(err.code, "not_a_video", "{err:?}");
    let empty = tmp.path().join("empty.mp4");
    std::fs::write(&empty, b"").unwrap();
    assert_eq!(decode_all(&empty).1.expect("an error").code, "empty_file");
}

fn video_pipeline(dir: &Path, drives: &Path, layout: &str) -> PathBuf {
    video_pipeline_with(dir, drives, layout, "")
}

/// The video pipeline with `middle` (stage declarations) between the decode and the sink.
fn video_pipeline_with(dir: &Path, drives: &Path, layout: &str, middle: &str) -> PathBuf {
    crate::common::write_pipeline(
        dir,
        "video.yaml",
        &format!(
            "drives:\n  path: {}\n  layout: {layout}\n  can: []\noutput:\n  path: {}\nstages:\n  - id: frames\n    type: video_decode\n{middle}  - id: sink\n    type: parquet_sink\n    table: video_frames\n",
            drives.display(),
            dir.join("out").display()
        ),
    )
}

/// The shipped pipeline's decode of the highway clip against ffmpeg's decode of the same source
/// frames (tests/py/psnr_vs_ffmpeg.py says how the reference is made), read back by pyarrow.
#[test]
fn highway_frames_match_ffmpeg_and_read_back_in_pyarrow() {
    let Some(data) = shared_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let root = crate::common::root();
    crate::common::ok(
        crate::common::dashflow()
            .arg("run")
            .arg(root.join("pipelines/highway_video.yaml"))
            .env("DASHFLOW_DATA", &data)
            .env("DASHFLOW_OUT", &out),
    );
    let text = crate::common::ok(
        Command::new("python3")
            .arg(root.join("tests/py/psnr_vs_ffmpeg.py"))
            .arg(out.join("video_frames"))
            .arg(data.join("video/highway_960x540_25fps_audio-first.mp4")),
    );
    assert!(text.contains("dashflow 45 frames, ffmpeg 45 frames"), "{text}");
    // No metadata and no date in the name: the MP4's creation_time, 2016-08-28 21:16:08 UTC.
    use arrow::array::AsArray;
    let file = std::fs::read_dir(out.join("video_frames")).unwrap().next().unwrap().unwrap().path();
    let file = std::fs::File::open(file.join("part-00000.parquet")).unwrap();
    let batch = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let time = batch.column_by_name("time").unwrap().as_primitive::<arrow::datatypes::TimestampNanosecondType>();
    assert_eq!(time.value(2), 1_472_418_968_000_000_000 + 400_000_000);
    crate::common::ok(
        Command::new("python3").arg(root.join("tests/py/check_dataset.py")).arg(&out).arg(root.join("schemas")),
    );
}

/// Bad videos of a drive are quarantined with their reason while the good file of the same
/// drive, and the other drives, are committed.
#[test]
fn bad_videos_are_quarantined_and_good_ones_committed() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let (a, b) = (drives.join("drive_a"), drives.join("drive_b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    make_video(&a, "front_2020-02-03_14-31-11.mp4", "x265enc ! h265parse ! mp4mux !", 2, 25);
    let good = make_video(&b, "cam_2020-02-03_15-00-00.mkv", "jpegenc ! matroskamux !", 2, 10);
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(b.join("cam_2020-02-03_15-01-00.mp4"), &bytes[..0]).unwrap();
    std::fs::write(b.join("notes.mp4"), b"not a video\n".repeat(50)).unwrap();
    let p = video_pipeline(tmp.path(), &drives, "folders");
    crate::common::ok(crate::common::dashflow().arg("run").arg(&p));
    let out = tmp.path().join("out");
    let summary = crate::common::summary(&out);
    let reasons: Vec<&str> =
        summary["issues"].as_array().unwrap().iter().map(|i| i["reason"].as_str().unwrap()).collect();
    assert_eq!(reasons, vec!["empty_file", "not_a_video"], "{summary}");
    // 2 s at 5 fps: outputs at 0.0 .. 1.8 s (the last frame is at 1.96 s or 1.9 s).
    assert_eq!(summary["rows"]["video_frames"], 20, "{summary}");
    assert!(out.join("video_frames/drive=drive_a/part-00000.parquet").is_file());
    assert!(out.join("video_frames/drive=drive_b/part-00000.parquet").is_file());
    assert!(out.join("quarantine/drive=drive_b/part-00000.parquet").is_file());
    // Absolute times: the file name's start time plus the presentation time (the encoder's
    // first frame is not at 0: times are multiples of 1/fps from the first frame).
    let file = std::fs::File::open(out.join("video_frames/drive=drive_a/part-00000.parquet")).unwrap();
    let mut r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let batch = r.next().unwrap().unwrap();
    use arrow::array::AsArray;
    let time = batch.column_by_name("time").unwrap().as_primitive::<arrow::datatypes::TimestampNanosecondType>();
    let pts = batch.column_by_name("pts_ns").unwrap().as_primitive::<arrow::datatypes::Int64Type>();
    assert_eq!(pts.value(1) - pts.value(0), 200_000_000);
    for i in 0..batch.num_rows() {
        assert_eq!(time.value(i), 1_580_740_271_000_000_000 + pts.value(i));
    }
}

/// A codec whose decoder is not installed is quarantined with the Debian package to install.
/// (The decoders are hidden from this run with GST_PLUGIN_FEATURE_RANK.)
#[test]
fn missing_decoder_names_the_debian_package() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    std::fs::create_dir_all(drives.join("d")).unwrap();
    make_video(&drives.join("d"), "a.mp4", "x265enc ! h265parse ! mp4mux !", 1, 25);
    let p = video_pipeline(tmp.path(), &drives, "folders");
    // The drive's one file cannot be decoded: quarantined whole, exit status 1.
    crate::common::drives_failed(
        crate::common::dashflow().arg("run").arg(&p).env("GST_PLUGIN_FEATURE_RANK", "avdec_h265:NONE,libde265dec:NONE"),
    );
    let summary = crate::common::summary(&tmp.path().join("out"));
    let issue = &summary["issues"][0];
    assert_eq!(issue["reason"], "missing_plugin", "{summary}");
    assert!(issue["message"].as_str().unwrap().contains("install gstreamer1.0-libav"), "{summary}");
}

/// `encoding: jpeg` and `png` store each frame as an image, at the same times as the tensors.
#[test]
fn frames_as_jpeg_or_png_images() {
    use arrow::array::AsArray;
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    std::fs::create_dir_all(drives.join("d")).unwrap();
    make_video(&drives.join("d"), "a.mkv", "jpegenc ! matroskamux !", 2, 10);
    for (encoding, magic) in [("jpeg", &b"\xFF\xD8\xFF"[..]), ("png", &b"\x89PNG"[..])] {
        let out = tmp.path().join(format!("out-{encoding}"));
        let p = crate::common::write_pipeline(
            tmp.path(),
            "enc.yaml",
            &format!(
                "drives:\n  path: {}\n  can: []\noutput:\n  path: {}\nstages:\n  - id: frames\n    type: video_decode\n    encoding: {encoding}\n  - id: sink\n    type: parquet_sink\n    table: video_frames_encoded\n",
                drives.display(),
                out.display()
            ),
        );
        crate::common::ok(crate::common::dashflow().arg("run").arg(&p));
        let root = crate::common::root();
        crate::common::ok(
            Command::new("python3").arg(root.join("tests/py/check_dataset.py")).arg(&out).arg(root.join("schemas")),
        );
        let file = std::fs::File::open(out.join("video_frames_encoded/drive=d/part-00000.parquet")).unwrap();
        let batches: Vec<_> = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap()
            .map(|b| b.unwrap())
            .collect();
        let rows: usize = batches.iter().map(|b| b.num_rows()).sum();
        assert_eq!(rows, 10, "{encoding}");
        for b in &batches {
            let images = b.column_by_name("image").unwrap().as_binary::<i32>();
            for i in 0..b.num_rows() {
                assert!(images.value(i).starts_with(magic), "{encoding} row {i}");
            }
        }
    }
}

/// A file with two video streams gives the first unless `video_stream` says otherwise.
#[test]
fn second_video_stream_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("two.mkv");
    let desc = format!(
        "matroskamux name=m ! filesink location={} \
         videotestsrc num-buffers=20 pattern=black ! video/x-raw,width=320,height=240,framerate=10/1 ! jpegenc ! m. \
         videotestsrc num-buffers=20 pattern=white ! video/x-raw,width=320,height=240,framerate=10/1 ! jpegenc ! m.",
        path.display()
    );
    let st = Command::new("gst-launch-1.0").arg("-q").args(desc.split_whitespace()).status().unwrap();
    assert!(st.success());
    let mean = |video_stream| {
        let opts = VideoOptions { video_stream, ..Default::default() };
        let mut r = VideoReader::open(&path, &opts).unwrap();
        let f = r.next_frame().unwrap();
        f.pixels.iter().map(|&p| p as f64).sum::<f64>() / f.pixels.len() as f64
    };
    assert!(mean(0) < 20.0, "{}", mean(0));
    assert!(mean(1) > 200.0, "{}", mean(1));
    // A stream it does not have is said to be missing.
    let e = VideoReader::open(&path, &VideoOptions { video_stream: 2, ..Default::default() }).err().unwrap();
    assert_eq!(
        (e.code, e.message.contains("has 2 video stream(s)")),
        (dashflow::stage::Reason::NoVideo, true),
        "{e:?}"
    );
}

/// An audio-only file says it has no video stream (not a decode error).
#[test]
fn an_audio_only_file_has_no_video_stream() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("voice.mp4");
    let desc = format!(
        "audiotestsrc num-buffers=50 ! audioconvert ! avenc_aac ! mp4mux ! filesink location={}",
        path.display()
    );
    assert!(Command::new("gst-launch-1.0").arg("-q").args(desc.split_whitespace()).status().unwrap().success());
    let e = VideoReader::open(&path, &VideoOptions::default()).err().expect("no frames");
    assert_eq!(e.code, dashflow::stage::Reason::NoVideo, "{e:?}");
    assert!(e.message.contains("no video stream"), "{e:?}");
}

/// A drive's videos are read in start-time order, not name order.
#[test]
fn videos_in_start_time_order() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("drive.json"), r#"{"video_start": {"b.mp4": 100.0, "a.mp4": 200.0}}"#).unwrap();
    let mut files = vec![
        tmp.path().join("a.mp4"),
        tmp.path().join("b.mp4"),
        tmp.path().join("c_2001-01-01_00-00-00.mp4"),
        tmp.path().join("0.mp4"),
    ];
    dashflow::stages::video_decode::start_order(&mut files, "drive.json");
    let names: Vec<_> = files.iter().map(|p| p.file_name().unwrap().to_str().unwrap().to_string()).collect();
    assert_eq!(names, vec!["b.mp4", "a.mp4", "c_2001-01-01_00-00-00.mp4", "0.mp4"]);
}

fn decode_with(path: &Path, threads: u32) -> (Vec<dashflow::video::Frame>, Option<dashflow::video::VideoError>) {
    let mut r = VideoReader::open(path, &VideoOptions { threads, ..Default::default() }).unwrap();
    // 47 s: at least two chunks of 10 to 30 s with two or more threads.
    assert_eq!(r.parallel_chunks().is_some(), threads >= 2, "{threads} threads");
    assert!(r.parallel_chunks().is_none_or(|c| c >= 2));
    let mut frames = Vec::new();
    while let Some(f) = r.next_frame() {
        frames.push(f);
    }
    (frames, r.take_error())
}

/// With two or more threads an MP4 is decoded as chunks by parallel pipelines that each seek
/// to their chunk; the frames must be exactly those of one pipeline decoding it all: H.264
/// without B-frames (openh264) and H.265 with B-frames and open GOPs (x265's defaults), whose
/// decode order differs from presentation order at every chunk boundary.
#[test]
fn parallel_chunks_equal_a_sequential_decode() {
    let tmp = tempfile::tempdir().unwrap();
    for (name, enc, fps) in [
        ("h264.mp4", "openh264enc gop-size=40 ! h264parse ! mp4mux !", 25),
        ("h265.mp4", "x265enc key-int-max=48 ! h265parse ! mp4mux !", 30),
    ] {
        let path = make_video(tmp.path(), name, enc, 47, fps);
        let (one, e1) = decode_with(&path, 1);
        assert!(e1.is_none(), "{name}: {e1:?}");
        assert_eq!(one.len(), 47 * 5, "{name}");
        for threads in [2, 3] {
            let (many, e) = decode_with(&path, threads);
            assert!(e.is_none(), "{name} {threads}: {e:?}");
            assert_eq!(many.len(), one.len(), "{name} {threads} threads");
            for (a, b) in one.iter().zip(&many) {
                assert_eq!(
                    (a.index, a.pts_ns, a.source_pts_ns),
                    (b.index, b.pts_ns, b.source_pts_ns),
                    "{name} {threads} threads"
                );
                assert!(a.pixels == b.pixels, "{name} {threads} threads: pixels of frame {}", a.index);
            }
        }
    }
}

/// Frames decoded before a mid-stream fault are kept and flagged: their `file_fault` holds the
/// reason the file's quarantine row gives, while the frames of the drive's good file have none.
#[test]
fn frames_before_a_mid_stream_fault_are_flagged() {
    frames_flagged_through("");
}

/// The fault reaches the sink through any chain of transforms (it was lost by a stage between
/// `video_decode` and the sink).
#[test]
fn file_faults_pass_through_transforms() {
    let select = "  - id: keep\n    type: select\n    columns: [source_file, frame_index, pixels, file_fault]\n";
    frames_flagged_through(select);
}

fn frames_flagged_through(middle: &str) {
    use arrow::array::{Array, AsArray};
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let d = drives.join("drive_a");
    std::fs::create_dir_all(&d).unwrap();
    let good = make_video(&d, "cam_2020-02-03_15-00-00.mkv", "jpegenc ! matroskamux !", 4, 10);
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(d.join("cam_2020-02-03_15-00-04.mkv"), &bytes[..bytes.len() / 2]).unwrap();
    let p = video_pipeline_with(tmp.path(), &drives, "folders", middle);
    crate::common::ok(crate::common::dashflow().arg("run").arg(&p));
    let out = tmp.path().join("out");
    let summary = crate::common::summary(&out);
    let issues = summary["issues"].as_array().unwrap();
    assert_eq!(issues.len(), 1, "{summary}");
    let reason = issues[0]["reason"].as_str().unwrap();
    let (mut flagged, mut clean) = (0, 0);
    let dir = out.join("video_frames/drive=drive_a");
    for part in std::fs::read_dir(&dir).unwrap() {
        let f = std::fs::File::open(part.unwrap().path()).unwrap();
        let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap();
        for b in r {
            let b = b.unwrap();
            let files = b.column_by_name("source_file").unwrap().as_string::<i32>().clone();
            let fault = b.column_by_name("file_fault").unwrap().as_string::<i32>().clone();
            for i in 0..b.num_rows() {
                if files.value(i).ends_with("15-00-04.mkv") {
                    assert_eq!(fault.value(i), reason);
                    flagged += 1;
                } else {
                    assert!(fault.is_null(i), "a good file's frame is flagged");
                    clean += 1;
                }
            }
        }
    }
    assert_eq!(clean, 20);
    assert!(flagged > 0 && flagged < 20, "{flagged}");
}

/// A 1080p file takes the halving step before the multi-tap scaler (each side at least four
/// times the output): its frames still agree with ffmpeg's decode and scaling of the same
/// source frames (the reference of tests/py/psnr_vs_ffmpeg.py) above 30 dB.
#[test]
fn large_frames_halved_first_still_match_ffmpeg() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    std::fs::create_dir_all(&drives).unwrap();
    let clip = drives.join("smpte.mp4");
    let desc = format!(
        "videotestsrc num-buffers=25 pattern=smpte ! video/x-raw,width=1920,height=1080,framerate=25/1 ! videoconvert ! openh264enc bitrate=20000000 ! h264parse ! mp4mux ! filesink location={}",
        clip.display()
    );
    let st = Command::new("gst-launch-1.0").arg("-q").args(desc.split(' ')).status().unwrap();
    assert!(st.success());
    let p = video_pipeline(tmp.path(), &drives, "files");
    crate::common::ok(crate::common::dashflow().arg("run").arg(&p));
    let text = crate::common::ok(
        Command::new("python3")
            .arg(crate::common::root().join("tests/py/psnr_vs_ffmpeg.py"))
            .arg(tmp.path().join("out/video_frames"))
            .arg(&clip),
    );
    assert!(text.contains("dashflow 5 frames, ffmpeg 5 frames"), "{text}");
}

/// A file cut mid-stream (an MP4 with its index in front, cut at 60 %) decoded in parallel
/// chunks ends with the same fault and the same frames as one pipeline: the chunks past the
/// cut do not hide it.
#[test]
fn parallel_chunks_of_a_cut_file_end_at_the_cut() {
    let tmp = tempfile::tempdir().unwrap();
    let path =
        make_video(tmp.path(), "front.mp4", "openh264enc gop-size=25 ! h264parse ! mp4mux faststart=true !", 47, 25);
    let bytes = std::fs::read(&path).unwrap();
    let cut = tmp.path().join("cut.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let (one, e1) = decode_with(&cut, 1);
    let (two, e2) = decode_with(&cut, 2);
    let (e1, e2) = (e1.expect("a fault"), e2.expect("a fault"));
    assert_eq!(e1.code, "truncated", "{e1:?}");
    assert_eq!(e2.code, "truncated", "{e2:?}");
    assert!(one.len() > 50 && one.len() < 47 * 5, "{}", one.len());
    assert_eq!(two.len(), one.len());
    assert!(one.iter().zip(&two).all(|(a, b)| a.index == b.index && a.pixels == b.pixels));
}

/// A camera whose clock jumps by an hour in the middle of a 30 s file: the output stops at the
/// jump and resumes at the new time (no hour of copies of one frame), `pts_ns` stays monotonic,
/// every row shows a frame within one output period of its time (by the counter burned into
/// it), and the jump is reported as a `video_gap`; with several threads too.
#[test]
fn a_timestamp_jump_inside_a_file_is_not_filled_with_copies() {
    use dashflow::synth::render::{Renderer, View};
    use dashflow::video::encode::{Mp4Spec, Mp4Writer};
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("jump.mp4");
    let (w, h, fps) = (320u32, 192u32, 30u32);
    let mut r = Renderer::new(w as usize, h as usize);
    let mut frame = vec![0u8; r.frame_bytes()];
    // The renderer draws I420; the writer takes RGB (BT.601, limited range).
    let rgb = |yuv: &[u8]| -> Vec<u8> {
        let (w, h) = (w as usize, h as usize);
        let (y, rest) = yuv.split_at(w * h);
        let (u, v) = rest.split_at(w * h / 4);
        let mut out = Vec::with_capacity(w * h * 3);
        for j in 0..h {
            for i in 0..w {
                let c = (j / 2) * (w / 2) + i / 2;
                let (yy, uu, vv) = (y[j * w + i] as f32 - 16.0, u[c] as f32 - 128.0, v[c] as f32 - 128.0);
                let px = |x: f32| (x.round().clamp(0.0, 255.0)) as u8;
                out.extend([
                    px(1.164 * yy + 1.596 * vv),
                    px(1.164 * yy - 0.392 * uu - 0.813 * vv),
                    px(1.164 * yy + 2.017 * uu),
                ]);
            }
        }
        out
    };
    let mut out = Mp4Writer::create(&path, Mp4Spec { width: w, height: h, fps, gop: 30, bitrate: 1_000_000 }).unwrap();
    const HOUR: u64 = 3_600_000_000_000;
    for i in 0..900u32 {
        let view = View {
            distance_m: i as f64,
            heading_rad: 0.0,
            speed_ms: 20.0,
            yaw_rate_rads: 0.0,
            lead_m: None,
            counter: i,
        };
        r.draw(&view, &mut frame);
        let pts = i as u64 * 1_000_000_000 / fps as u64 + if i >= 450 { HOUR } else { 0 };
        out.push_at(&rgb(&frame), pts).unwrap();
    }
    out.finish().unwrap();
    for threads in [1, 2] {
        let mut reader = VideoReader::open(&path, &VideoOptions { threads, ..Default::default() }).unwrap();
        let mut frames = Vec::new();
        while let Some(f) = reader.next_frame() {
            frames.push(f);
        }
        assert!(reader.take_error().is_none(), "{threads} threads");
        let jumps = reader.take_jumps();
        assert_eq!(jumps.len(), 1, "{threads} threads: {jumps:?}");
        assert!((jumps[0].1 - jumps[0].0 - HOUR as i64).abs() < 100_000_000, "{jumps:?}");
        // 15 s before the jump and 15 s after, at 5 fps.
        assert!((148..=152).contains(&frames.len()), "{threads} threads: {} rows", frames.len());
        let base = frames[0].pts_ns;
        for (k, f) in frames.iter().enumerate() {
            if k > 0 {
                assert!(f.pts_ns > frames[k - 1].pts_ns, "pts_ns not monotonic at {k}");
            }
            assert!(
                f.pts_ns - f.source_pts_ns < 200_000_000 && f.pts_ns >= f.source_pts_ns,
                "row {k}: {} vs {}",
                f.pts_ns,
                f.source_pts_ns
            );
            // The source frame shown: its counter, from its time on the camera's clock.
            let t = f.source_pts_ns - base;
            let t = if t >= HOUR as i64 { t - HOUR as i64 } else { t };
            let want = (t as f64 * fps as f64 / 1e9).round() as u32;
            assert_eq!(Renderer::read_counter(&f.pixels, 256, 256), Some(want), "row {k} at {t} ns");
        }
    }
}

/// A phone recording upright writes its frames sideways with a rotation in the track header
/// (the MP4 matrix `[0 1 -1 0]`: turn 90 degrees clockwise to show it). `rotation: auto` (the
/// default) turns the frames as players show them; `ignore` keeps them as stored.
#[test]
fn a_rotation_tag_is_honoured_unless_ignored() {
    use dashflow::video::Rotation;
    use dashflow::video::encode::{Mp4Spec, Mp4Writer};
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("phone.mp4");
    let (w, h) = (320usize, 192usize);
    // A frame that is not symmetric under any turn: a gradient plus a bright block at top left.
    let mut frame = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let p = &mut frame[(y * w + x) * 3..][..3];
            let block = x < 80 && y < 48;
            p.copy_from_slice(&[if block { 250 } else { (x * 200 / w) as u8 }, (y * 200 / h) as u8, 60]);
        }
    }
    let mut out =
        Mp4Writer::create(&path, Mp4Spec { width: w as u32, height: h as u32, fps: 10, gop: 10, bitrate: 2_000_000 })
            .unwrap();
    for _ in 0..20 {
        out.push(&frame).unwrap();
    }
    out.finish().unwrap();
    // The track header's matrix: a = 0, b = 1, c = -1, d = 0 (16.16 fixed point).
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.windows(4).position(|b| b == b"tkhd").expect("a tkhd box") + 4;
    let matrix = at + 4 + 36; // version 0: after flags, times, track id, reserved, duration, ...
    let entries: [u32; 9] = [0, 0x0001_0000, 0, 0xFFFF_0000, 0, 0, 0, 0, 0x4000_0000];
    for (i, e) in entries.iter().enumerate() {
        bytes[matrix + 4 * i..matrix + 4 * i + 4].copy_from_slice(&e.to_be_bytes());
    }
    std::fs::write(&path, &bytes).unwrap();
    let first = |rotation| {
        let opts = VideoOptions { rotation, width: 96, height: 96, ..Default::default() };
        let mut r = VideoReader::open(&path, &opts).unwrap();
        r.next_frame().unwrap().pixels
    };
    let (stored, shown) = (first(Rotation::Ignore), first(Rotation::Auto));
    let n = 96;
    let at = |img: &[u8], x: usize, y: usize| img[(y * n + x) * 3];
    // Stored: the block at the top left. Shown turned clockwise: at the top right.
    assert!(at(&stored, 5, 5) > 200 && at(&stored, 90, 5) < 200, "stored as written");
    assert!(
        at(&shown, 90, 5) > 200 && at(&shown, 5, 5) < 200,
        "turned clockwise: {} {}",
        at(&shown, 90, 5),
        at(&shown, 5, 5)
    );
    // Everywhere: shown(x, y) = stored(y, n - 1 - x) (a clockwise turn of a square output).
    let mut worst = 0i32;
    for y in 0..n {
        for x in 0..n {
            worst = worst.max((at(&shown, x, y) as i32 - at(&stored, y, n - 1 - x) as i32).abs());
        }
    }
    assert!(worst < 60, "largest difference from a clockwise turn: {worst}");
    // ffmpeg shows the file the same way: 192 wide and 320 high, the block at the top right.
    let ff = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-i"])
        .arg(&path)
        .args(["-frames:v", "1", "-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .output()
        .unwrap();
    assert!(ff.status.success() && ff.stdout.len() == 192 * 320 * 3, "{}", String::from_utf8_lossy(&ff.stderr));
    let ffpx = |x: usize, y: usize| ff.stdout[(y * 192 + x) * 3];
    assert!(ffpx(186, 5) > 200 && ffpx(5, 5) < 200, "ffmpeg shows it turned clockwise");
}

/// The bytes GStreamer reads of a video (an MP4 with its index at the end is read index
/// first, then data) are hashed as they pass: the record equals the whole file's BLAKE3, with
/// no second pass over it.
#[test]
fn a_decoded_file_is_hashed_as_its_bytes_are_read() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("drive");
    std::fs::create_dir_all(&dir).unwrap();
    // mp4mux without faststart writes the index last.
    let v = make_video(&dir, "a.mp4", "openh264enc ! h264parse ! mp4mux !", 3, 25);
    dashflow::run::commit::begin_reads(&dir, &[]);
    let (frames, err) = decode_all(&v);
    assert!(err.is_none() && !frames.is_empty(), "{err:?}");
    let r = dashflow::run::commit::take_read(&v).expect("hashed while it was read");
    let bytes = std::fs::read(&v).unwrap();
    assert_eq!(r.bytes, bytes.len() as u64);
    assert_eq!(r.blake3, blake3::hash(&bytes).to_hex().to_string());
    assert!(r.unread * 20 < r.bytes, "{} of {} bytes were not read by GStreamer", r.unread, r.bytes);
    // A copy cut before its index is salvaged from its `mdat`: its access units are hashed as
    // the salvage reads them.
    let cut = dir.join("b.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let (frames, err) = decode_all(&cut);
    assert_eq!(err.as_ref().map(|e| e.code.as_str()), Some("truncated_salvaged"), "{err:?}");
    assert!(!frames.is_empty());
    let r = dashflow::run::commit::take_read(&cut).expect("hashed while it was salvaged");
    assert_eq!(r.blake3, blake3::hash(&bytes[..bytes.len() * 2 / 3]).to_hex().to_string());
    assert!(r.unread * 10 < r.bytes, "{} of {} bytes were not read by the salvage", r.unread, r.bytes);
    dashflow::run::commit::end_reads(&dir, &[]);
    // A file of no drive whose reads are recorded is not hashed.
    let _ = decode_all(&v);
    assert_eq!(dashflow::run::commit::take_read(&v), None);
}

/// Encodes `seconds` of a moving test pattern with ffmpeg (libx264 or libx265, `args` for B-frames
/// or P pictures only) at `rate` frames per second into `name` (MP4 or MPEG-TS by its extension).
fn ffmpeg_video(dir: &Path, name: &str, codec: &str, args: &str, rate: &str, seconds: u32) -> PathBuf {
    let out = dir.join(name);
    let st = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "lavfi", "-i"])
        .arg(format!("testsrc2=size=320x240:rate={rate}"))
        .args(["-t", &seconds.to_string(), "-pix_fmt", "yuv420p", "-c:v", codec])
        .args(args.split_whitespace())
        .arg(&out)
        .status()
        .expect("ffmpeg");
    assert!(st.success(), "ffmpeg {name}");
    out
}

fn decode_opts(path: &Path, opts: &VideoOptions) -> (Vec<dashflow::video::Frame>, dashflow::video::Skipped) {
    let (frames, skipped, _) = decode_chunked(path, opts);
    (frames, skipped)
}

/// [`decode_opts`], and the chunks the file was decoded in.
fn decode_chunked(path: &Path, opts: &VideoOptions) -> (Vec<dashflow::video::Frame>, dashflow::video::Skipped, u64) {
    let mut r = VideoReader::open(path, opts).unwrap();
    let chunks = r.chunks();
    let mut frames = Vec::new();
    while let Some(f) = r.next_frame() {
        frames.push(f);
    }
    assert_eq!(r.take_error(), None, "{}", path.display());
    (frames, r.skipped(), chunks)
}

/// Pictures no output time falls on are kept from the decoder (B-frames left out, reference
/// pictures not pushed): every output frame equals, byte for byte, the frame of decoding every
/// picture, over H.264 and H.265 with B-frames (MP4 with its edit list for the reordering delay,
/// and MPEG-TS) and with P pictures only, at 30, 25 and 29.97 fps, and in parallel chunks.
#[test]
fn skipping_unshown_pictures_changes_no_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let b264 = "-bf 3 -g 48 -preset veryfast";
    let p264 = "-bf 0 -g 48 -preset veryfast";
    let b265 = "-x265-params log-level=error:bframes=3:keyint=48 -preset veryfast";
    let p265 = "-x265-params log-level=error:bframes=0:keyint=48 -preset veryfast";
    let cases = [
        ("h264_b_30.mp4", "libx264", b264, "30", 6, true),
        ("h264_b_30.ts", "libx264", b264, "30", 6, true),
        ("h264_b_25.mp4", "libx264", b264, "25", 6, true),
        ("h264_b_2997.mp4", "libx264", b264, "30000/1001", 6, true),
        ("h264_b_2997.ts", "libx264", b264, "30000/1001", 6, true),
        ("h264_p_30.mp4", "libx264", p264, "30", 6, false),
        ("h264_p_25.ts", "libx264", p264, "25", 6, false),
        ("h265_b_30.mp4", "libx265", b265, "30", 6, true),
        ("h265_b_2997.ts", "libx265", b265, "30000/1001", 6, true),
        ("h265_p_25.mp4", "libx265", p265, "25", 6, false),
        // Long enough for parallel chunks on two threads: decoded in one piece on one thread,
        // and in chunks on two (the plan depends only on the file and the thread count; the
        // test checks that it split).
        ("h264_b_long.mp4", "libx264", b264, "30", 24, true),
        ("h264_b_chunks.mp4", "libx264", b264, "30", 24, true),
    ];
    for (name, codec, args, rate, seconds, bframes) in cases {
        let path = ffmpeg_video(tmp.path(), name, codec, args, rate, seconds);
        let threads = if name.contains("chunks") { 2 } else { 1 };
        let opts = VideoOptions { threads, ..Default::default() };
        let (all, none, whole) = decode_chunked(&path, &VideoOptions { skip_unshown: false, ..opts.clone() });
        assert_eq!(none, Default::default(), "{name}: nothing is skipped when asked not to");
        let (some, skipped, chunks) = decode_chunked(&path, &opts);
        let split = if threads > 1 { whole >= 2 && chunks == whole } else { whole == 1 && chunks == 1 };
        assert!(split, "{name}: {whole} and {chunks} chunks on {threads} threads");
        assert_eq!(some.len(), all.len(), "{name}");
        assert_eq!(all.len() as u32, seconds * 5, "{name}");
        for (a, b) in all.iter().zip(&some) {
            assert_eq!(
                (a.index, a.pts_ns, a.source_pts_ns, a.fault),
                (b.index, b.pts_ns, b.source_pts_ns, b.fault),
                "{name}"
            );
            assert!(a.pixels == b.pixels, "{name}: pixels of frame {}", a.index);
        }
        assert_eq!(skipped.misjudged, 0, "{name}");
        eprintln!("{name}: {skipped:?}");
        // At 5 of 25 or 30 frames a second, most pictures fall on no output time; with B-frames
        // about half of all pictures reference none.
        let pictures =
            (seconds as f64 * rate.split('/').map(|x| x.parse::<f64>().unwrap()).reduce(|a, b| a / b).unwrap()) as u64;
        let kept = skipped.left_out + skipped.decode_only;
        // One pipeline keeps the same pictures from the decoder every time (its decoder is
        // single-threaded: its output lags its input by the same pictures, whatever the load).
        // In chunks, fewer are kept: where a chunk starts the rule keeps pictures it cannot
        // judge yet, and a chunk's pipeline decodes on past its end until it pauses, which
        // depends on scheduling (598 to 624 of 720 in 20 runs beside `stress-ng --cpu 2`).
        // Half is far below either.
        if threads == 1 {
            let (_, again, _) = decode_chunked(&path, &opts);
            assert_eq!(again, skipped, "{name}: the same pictures kept every time");
        }
        let share = if threads > 1 { 5 } else { 6 };
        assert!(kept * 10 >= pictures * share, "{name}: {skipped:?} of {pictures} pictures");
        if bframes {
            assert!(skipped.left_out * 10 >= pictures * 3, "{name}: {skipped:?} of {pictures} pictures");
        } else {
            assert_eq!(skipped.left_out, 0, "{name}: P pictures are all references");
        }
    }
}

/// A file decoded by one pipeline takes a core that frees up: the rest of the file is split
/// off to a second pipeline, and the frames equal those of one pipeline decoding it all, with
/// B-frames (x264) and without (openh264).
#[test]
fn a_core_that_frees_up_takes_the_rest_of_the_file_with_the_same_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let files = [
        ffmpeg_video(tmp.path(), "b.mp4", "libx264", "-bf 3 -g 48 -preset veryfast", "30", 47),
        make_video(tmp.path(), "p.mp4", "openh264enc gop-size=40 ! h264parse ! mp4mux !", 47, 25),
    ];
    for path in files {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let (one, _) = decode_opts(&path, &VideoOptions { threads: 1, ..Default::default() });
        let mut r = VideoReader::open(&path, &VideoOptions { threads: 1, ..Default::default() }).unwrap();
        // Busy at first; a core frees up after 10 s of output.
        let shared = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(1));
        let s = shared.clone();
        r.share_cores(move || s.load(std::sync::atomic::Ordering::Relaxed));
        let mut frames = Vec::new();
        while let Some(f) = r.next_frame() {
            if frames.len() == 50 {
                shared.store(2, std::sync::atomic::Ordering::Relaxed);
            }
            frames.push(f);
        }
        assert_eq!(r.take_error(), None, "{name}");
        let at = r.split_at().expect("split when a core freed up");
        // 235 frames; checked every 25 frames handed out: at 75, 160 were left, the last 80
        // split off.
        assert!((150..=160).contains(&at), "{name}: split at {at}");
        assert_eq!(frames.len(), one.len(), "{name}");
        for (a, b) in one.iter().zip(&frames) {
            assert_eq!(
                (a.index, a.pts_ns, a.source_pts_ns, a.fault),
                (b.index, b.pts_ns, b.source_pts_ns, b.fault),
                "{name}"
            );
            assert!(a.pixels == b.pixels, "{name}: pixels of frame {}", a.index);
        }
    }
}
