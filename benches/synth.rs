//! Generated drives: rendering one 720p dashcam frame, and generating 10 s of a drive (720p at
//! 30 fps rendered and encoded as H.264 MP4, plus its CAN log and truth). For the hour-long
//! figure, see `scripts/bench/bench_synth.py`.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use dashflow::synth::render::{Renderer, View};
use dashflow::synth::{SynthConfig, VideoSpec, generate};

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("synth");
    g.throughput(Throughput::Elements(1));
    let mut r = Renderer::new(1280, 720);
    let mut frame = vec![0u8; r.frame_bytes()];
    let mut view =
        View { distance_m: 0.0, heading_rad: 0.0, speed_ms: 25.0, yaw_rate_rads: 0.05, lead_m: Some(30.0), counter: 0 };
    g.bench_function("render_720p_frame", |b| {
        b.iter(|| {
            view.distance_m += 0.8;
            view.heading_rad += 0.002;
            view.counter += 1;
            r.draw(&view, &mut frame);
        })
    });
    g.sample_size(10);
    g.throughput(Throughput::Elements(300));
    g.bench_function("drive_10s_720p30_frames", |b| {
        b.iter(|| {
            let tmp = tempfile::tempdir().unwrap();
            let cfg = SynthConfig {
                drives: 1,
                minutes: 10.0 / 60.0,
                video: Some(VideoSpec::default()),
                ..Default::default()
            };
            generate(tmp.path(), &cfg).unwrap();
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
