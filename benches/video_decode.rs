//! Video decoding throughput (output frames/s at 256 x 256, 5 fps) of generated H.264 clips
//! (GStreamer's videotestsrc + openh264enc, made once under target/bench-videos).
#![allow(missing_docs)] // criterion_group! generates undocumented items

use std::path::{Path, PathBuf};
use std::process::Command;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use dashflow::video::{VideoOptions, VideoReader};

fn clip(w: u32, h: u32, seconds: u32) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/bench-videos");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("h264_{h}p_{seconds}s.mp4"));
    if !path.exists() {
        let desc = format!(
            "videotestsrc num-buffers={} pattern=ball ! video/x-raw,width={w},height={h},framerate=25/1 ! videoconvert ! openh264enc bitrate={} ! h264parse ! mp4mux ! filesink location={}",
            seconds * 25,
            w * h * 4,
            path.display()
        );
        let st = Command::new("gst-launch-1.0").arg("-q").args(desc.split(' ')).status().expect("gst-launch-1.0");
        assert!(st.success());
    }
    path
}

fn decode(path: &Path, threads: u32) -> u64 {
    let mut r = VideoReader::open(path, &VideoOptions { threads, ..Default::default() }).expect("open");
    let mut n = 0;
    while let Some(f) = r.next_frame() {
        std::hint::black_box(&f.pixels);
        n += 1;
    }
    assert!(r.take_error().is_none());
    n
}

fn bench(c: &mut Criterion) {
    for (w, h) in [(1280, 720), (1920, 1080)] {
        let path = clip(w, h, 10);
        let frames = decode(&path, 0);
        let mut g = c.benchmark_group(format!("video/h264_{h}p"));
        g.sample_size(10);
        g.throughput(Throughput::Elements(frames));
        g.bench_function("decode_256x256_5fps", |b| b.iter(|| decode(&path, 0)));
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
