//! Video files as they come from real cameras: damage inside a stream flagged per row, variable
//! frame rates with a bogus nominal rate, B-frame MP4s with an edit list, rejected and damaged
//! files reported the same way every time, and files whose reads block abandoned on time.
//! The files are made with ffmpeg (Debian's ffmpeg package, installed by scripts/setup.sh).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use dashflow::video::{Frame, VideoError, VideoOptions, VideoReader};

/// Runs ffmpeg with `args` (quiet, overwriting).
fn ffmpeg(args: &str) {
    let st = Command::new("ffmpeg")
        .args(["-v", "error", "-y"])
        .args(args.split(' '))
        .status()
        .expect("ffmpeg (Debian's ffmpeg package)");
    assert!(st.success(), "ffmpeg {args}");
}

/// A test pattern encoded by x264 into `name` with extra output `opts`.
fn x264(dir: &Path, name: &str, size: &str, fps: u32, seconds: u32, opts: &str) -> PathBuf {
    let out = dir.join(name);
    ffmpeg(&format!(
        "-f lavfi -i testsrc2=size={size}:rate={fps} -t {seconds} -c:v libx264 -pix_fmt yuv420p {opts} {}",
        out.display()
    ));
    out
}

fn decode(path: &Path, opts: &VideoOptions) -> (Vec<Frame>, Option<VideoError>, dashflow::video::Damage) {
    let mut r = match VideoReader::open(path, opts) {
        Ok(r) => r,
        Err(e) => return (Vec::new(), Some(e), Default::default()),
    };
    let mut frames = Vec::new();
    while let Some(f) = r.next_frame() {
        frames.push(f);
    }
    (frames, r.take_error(), r.damage())
}

/// The presentation times of a file's frames, as ffprobe reads them, ns.
fn ffprobe_pts(path: &Path) -> Vec<i64> {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v", "-show_entries", "frame=pts_time", "-of", "csv=p=0"])
        .arg(path)
        .output()
        .expect("ffprobe");
    let text = String::from_utf8_lossy(&out.stdout);
    let mut pts: Vec<i64> = text
        .split_whitespace()
        .filter_map(|l| l.trim_end_matches(',').parse::<f64>().ok())
        .map(|s| (s * 1e9).round() as i64)
        .collect();
    pts.sort();
    pts
}

/// A damaged stream (a zeroed megabyte, as a bad sector gives; flipped bytes) decodes without an
/// error from GStreamer: libav conceals the damage or drops the frames. The rows decoded after
/// decoder errors are flagged `decode_errors` and those showing a frame much older than their
/// time `frozen`; the clean copy has none, and the rows before the damage stay clean.
#[test]
fn damage_inside_a_stream_is_flagged_per_row() {
    let tmp = tempfile::tempdir().unwrap();
    let clean = x264(tmp.path(), "clean.mp4", "640x360", 25, 8, "-bf 0 -g 50 -b:v 4M -movflags +faststart");
    let bytes = std::fs::read(&clean).unwrap();
    let n = bytes.len();
    let mut zeroed = bytes.clone();
    zeroed[n / 2..n / 2 + n / 5].fill(0);
    let mut flipped = bytes.clone();
    let mut x = 12345u64;
    for _ in 0..60 {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let at = n / 2 + (x >> 33) as usize % (n / 3);
        flipped[at] ^= 0xff;
    }
    let (zp, fp) = (tmp.path().join("zeroed.mp4"), tmp.path().join("flipped.mp4"));
    std::fs::write(&zp, &zeroed).unwrap();
    std::fs::write(&fp, &flipped).unwrap();
    let opts = VideoOptions { threads: 1, ..Default::default() };
    let (frames, err, damage) = decode(&clean, &opts);
    assert!(err.is_none(), "{err:?}");
    assert_eq!(frames.len(), 40);
    assert!(frames.iter().all(|f| f.fault.is_none()), "a clean file has no flagged row");
    assert_eq!(damage, Default::default());
    for (path, what) in [(&zp, "zeroed"), (&fp, "flipped")] {
        let (frames, err, damage) = decode(path, &opts);
        assert!(err.is_none(), "{what}: {err:?}");
        let flagged: Vec<usize> = (0..frames.len()).filter(|&k| frames[k].fault.is_some()).collect();
        assert!(!flagged.is_empty(), "{what}: no row flagged ({damage:?})");
        assert_eq!(flagged.len() as u64, damage.decode_error_rows + damage.frozen_rows, "{what}");
        assert!(damage.decoder_errors > 0, "{what}: {damage:?}");
        // The damage is in the second half of the file: the first quarter's rows are clean.
        assert!(flagged[0] >= frames.len() / 4, "{what}: row {} flagged", flagged[0]);
        // A flagged frozen row shows a frame over three source periods (40 ms) old.
        for f in frames.iter().filter(|f| f.fault == Some(dashflow::stage::Reason::Frozen)) {
            assert!(f.pts_ns - f.source_pts_ns > 120_000_000, "{what}: {} {}", f.pts_ns, f.source_pts_ns);
        }
    }
    // Through a run: the rows carry `frame_fault`, and the file gets a `decode_errors` row.
    let drives = tmp.path().join("drives/d");
    std::fs::create_dir_all(&drives).unwrap();
    std::fs::copy(&zp, drives.join("cam_2020-02-03_14-31-11.mp4")).unwrap();
    let p = crate::common::write_pipeline(
        tmp.path(),
        "p.yaml",
        &format!(
            "drives:\n  path: {}\n  layout: folders\n  can: []\noutput:\n  path: {}\nstages:\n  - id: frames\n    type: video_decode\n    threads: 1\n  - id: sink\n    type: parquet_sink\n    table: video_frames\n",
            tmp.path().join("drives").display(),
            tmp.path().join("out").display()
        ),
    );
    crate::common::ok(crate::common::dashflow().arg("run").arg(&p));
    let summary = crate::common::summary(&tmp.path().join("out"));
    let issue = summary["issues"].as_array().unwrap().iter().find(|i| i["reason"] == "decode_errors");
    assert!(issue.is_some_and(|i| i["message"].as_str().unwrap().contains("flagged in `frame_fault`")), "{summary}");
    let text = crate::common::ok(Command::new("python3").arg("-c").arg(format!(
        "import pyarrow.dataset as ds, collections\nt = ds.dataset('{}', partitioning='hive').to_table()\nprint(dict(collections.Counter(t['frame_fault'].to_pylist())))",
        tmp.path().join("out/video_frames").display()
    )));
    assert!(text.contains("None") && (text.contains("'decode_errors'") || text.contains("'frozen'")), "{text}");
}

/// A variable-frame-rate stream whose container states 1 ms per frame (nominal rate 1000/1, as
/// phones write them) while its frames come about 33 ms apart: every row shows the latest frame
/// at or before its time, as ffprobe lists the frames (before, frames were dropped as if they
/// lasted 1 ms and most rows showed an older one).
#[test]
fn a_variable_frame_rate_with_a_bogus_nominal_rate_shows_the_latest_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("vfr.mkv");
    ffmpeg(&format!(
        "-f lavfi -i testsrc=size=320x240:rate=30 -t 9 -vf setpts='N/30/TB+if(gt(N\\,30)\\,N*0.01/TB\\,0)' -fps_mode vfr -r 1000 -c:v libx264 -bf 0 -f matroska {}",
        path.display()
    ));
    let src = ffprobe_pts(&path);
    assert!(src.len() > 200, "{} frames", src.len());
    let (frames, err, _) = decode(&path, &VideoOptions::default());
    assert!(err.is_none(), "{err:?}");
    assert!(frames.len() > 40, "{} rows", frames.len());
    let wrong: Vec<_> = frames
        .iter()
        .filter(|f| {
            let latest = src[src.partition_point(|&p| p <= f.pts_ns) - 1];
            (latest - f.source_pts_ns).abs() > 1_000_000
        })
        .map(|f| (f.pts_ns, f.source_pts_ns))
        .collect();
    assert!(
        wrong.is_empty(),
        "{} of {} rows show an older frame than the latest: {wrong:?}",
        wrong.len(),
        frames.len()
    );
}

/// x264 with B-frames in an MP4: the first frame's timestamp is the reordering delay (80 ms),
/// and the edit list starts the media there. Players, and ffmpeg, put the first frame at 0; so
/// does dashflow, sequentially and in parallel chunks alike.
#[test]
fn b_frames_with_an_edit_list_start_at_zero() {
    let tmp = tempfile::tempdir().unwrap();
    let path = x264(tmp.path(), "bf.mp4", "320x240", 25, 24, "-bf 2 -g 25");
    assert_eq!(ffprobe_pts(&path)[0], 0, "ffmpeg's first frame");
    let (seq, err, _) = decode(&path, &VideoOptions { threads: 1, ..Default::default() });
    assert!(err.is_none(), "{err:?}");
    assert_eq!((seq[0].pts_ns, seq[0].source_pts_ns), (0, 0));
    assert_eq!(seq.len(), 120);
    let (par, err, _) = decode(&path, &VideoOptions { threads: 2, ..Default::default() });
    assert!(err.is_none(), "{err:?}");
    assert_eq!(par.len(), seq.len());
    for (a, b) in seq.iter().zip(&par) {
        assert_eq!((a.index, a.pts_ns, a.source_pts_ns), (b.index, b.pts_ns, b.source_pts_ns));
        assert!(a.pixels == b.pixels, "row {}", a.index);
    }
}

/// Two recordings in one MPEG-TS file, both starting at the same timestamps (a camera clock
/// reset, as concatenated dashcam segments give): the demuxer rebases the second, and all the
/// rows of both come out in order, none filled in.
#[test]
fn an_mpeg_ts_discontinuity_keeps_both_recordings() {
    let tmp = tempfile::tempdir().unwrap();
    let a = x264(tmp.path(), "a.ts", "320x240", 25, 4, "-bf 0 -g 25");
    let b = x264(tmp.path(), "b.ts", "320x240", 25, 4, "-bf 0 -g 25");
    let both = tmp.path().join("both.ts");
    std::fs::write(&both, [std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap()].concat()).unwrap();
    let (frames, err, _) = decode(&both, &VideoOptions::default());
    assert!(err.is_none(), "{err:?}");
    assert!((39..=41).contains(&frames.len()), "{} rows", frames.len());
    for w in frames.windows(2) {
        assert_eq!(w[1].pts_ns - w[0].pts_ns, 200_000_000);
        assert!(w[1].pts_ns - w[1].source_pts_ns <= 200_000_000, "within one output period");
    }
}

/// Copies of files GStreamer rejects, decoded by competing workers, get the same reason every
/// time: never `stalled` (decodebin drops a demuxer's error raised while it brings the demuxer
/// up, now and then; the error is caught from the log). A cut inside the `moov` index is
/// `truncated`; a complete file whose index is damaged is a `decode_error`, not cut off.
#[test]
fn every_copy_of_a_rejected_file_gets_the_same_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let good = x264(tmp.path(), "good.mp4", "320x240", 25, 2, "-bf 0 -movflags +faststart");
    let bytes = std::fs::read(&good).unwrap();
    let mut damaged = bytes.clone();
    let at = damaged.windows(4).position(|w| w == b"stsz").unwrap();
    damaged[at + 4..at + 40].fill(0xff);
    let drives = tmp.path().join("drives");
    for i in 0..12 {
        let d = drives.join(format!("d{i:02}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("cam_2020-02-03_14-31-11.mp4"), &bytes[..1024]).unwrap();
        std::fs::write(d.join("cam_2020-02-03_14-32-11.mp4"), &damaged).unwrap();
    }
    let p = crate::common::write_pipeline(
        tmp.path(),
        "p.yaml",
        &format!(
            "drives:\n  path: {}\n  layout: folders\n  can: []\noutput:\n  path: {}\nstages:\n  - id: frames\n    type: video_decode\n    stall_timeout_s: 20\n  - id: sink\n    type: parquet_sink\n    table: video_frames\n",
            drives.display(),
            tmp.path().join("out").display()
        ),
    );
    // Every drive here is one rejected file: quarantined whole, exit status 1.
    crate::common::drives_failed(crate::common::dashflow().args(["run", "--workers", "6"]).arg(&p));
    let text = crate::common::ok(Command::new("python3").arg("-c").arg(format!(
        "import pyarrow.parquet as pq, collections\nt = pq.read_table('{}')\nprint(sorted(collections.Counter((r['file'][-9:], r['reason']) for r in t.to_pylist()).items()))",
        tmp.path().join("out/quarantine").display()
    )));
    assert_eq!(
        text.trim(),
        "[(('31-11.mp4', 'truncated'), 12), (('32-11.mp4', 'decode_error'), 12)]",
        "every copy the same reason"
    );
}

/// Makes a FIFO at `path` and runs `write` into it from a thread. GStreamer opens a file twice
/// (`filesrc` is started once to answer a scheduling query, stopped, and started again), so
/// a write that finds the first reader gone (broken pipe) closes the FIFO and starts again
/// for the second: nothing written before is left in it.
fn fifo(path: &Path, write: impl Fn(&mut std::fs::File) -> std::io::Result<()> + Send + 'static) {
    let st = Command::new("mkfifo").arg(path).status().expect("mkfifo (coreutils)");
    assert!(st.success());
    let path = path.to_path_buf();
    std::thread::spawn(move || {
        loop {
            let mut f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
            match write(&mut f) {
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => continue,
                r => return r.unwrap(),
            }
        }
    });
}

/// Writes `head` into a new FIFO at `path`, then holds the pipe open without writing for
/// `hold` (a read that blocks, as on a network mount that stopped answering).
fn blocking_file(path: &Path, head: Vec<u8>, hold: Duration) {
    fifo(path, move |f| {
        use std::io::Write;
        f.write_all(&head)?;
        std::thread::sleep(hold);
        Ok(())
    });
}

/// A file whose reads stop returning is abandoned at the stall timeout, with the frames read
/// before kept, instead of waiting for the read; one that blocks before its first frame fails
/// `stalled` on time too. (The pipe is held for two minutes; the reader is done long before.)
#[test]
fn a_file_whose_reads_block_is_abandoned_at_the_stall_timeout() {
    let tmp = tempfile::tempdir().unwrap();
    let mkv = x264(tmp.path(), "a.mkv", "320x240", 25, 20, "-bf 0 -g 25 -b:v 500k");
    let bytes = std::fs::read(&mkv).unwrap();
    let hold = Duration::from_secs(120);
    // The stall is measured against reads and decoded frames, not the clock alone: a loaded
    // machine slows the decoder, but the bytes of the first half are read at once, so the
    // timeout runs only once the read blocks. (CI failed here once with no frame at all: the
    // writer had lost its pipe to GStreamer's first open of the file; see [`fifo`].)
    let opts = VideoOptions { stall_timeout: Duration::from_secs(3), ..Default::default() };
    let half = tmp.path().join("half.mkv");
    blocking_file(&half, bytes[..bytes.len() / 2].to_vec(), hold);
    let t = Instant::now();
    let (frames, err, _) = decode(&half, &opts);
    let took = t.elapsed();
    assert!(took < hold / 4, "returned after {took:?}: it waited for the blocked read");
    assert_eq!(err.as_ref().map(|e| e.code.as_str()), Some("stalled"), "{err:?}");
    // The frames decoded before the block are kept.
    assert!(!frames.is_empty(), "no frame before the block: {err:?} after {took:?}");
    let nothing = tmp.path().join("nothing.mkv");
    blocking_file(&nothing, Vec::new(), hold);
    let t = Instant::now();
    let (frames, err, _) = decode(&nothing, &opts);
    let took = t.elapsed();
    assert!(took < hold / 4, "returned after {took:?}");
    assert!(frames.is_empty());
    assert_eq!(err.as_ref().map(|e| e.code.as_str()), Some("stalled"), "{err:?}");
}

/// A read that is slow but goes on (a network mount at 40 kB/s) is not a stall, even where a
/// key frame takes twice the stall timeout to arrive: the file decodes whole, to the frames of
/// the file on disk. The pauses between pieces (0.1 s) are far below the timeout (1.5 s), so a
/// loaded machine cannot make them one.
#[test]
fn a_slow_read_that_goes_on_is_waited_for() {
    let tmp = tempfile::tempdir().unwrap();
    // Noise, lossless and every frame a key frame: about 115 kB a frame.
    let mkv = tmp.path().join("intra.mkv");
    ffmpeg(&format!(
        "-f lavfi -i testsrc2=size=320x240:rate=5 -t 0.6 -vf noise=alls=80:allf=t -c:v libx264 -pix_fmt yuv420p -g 1 -qp 0 {}",
        mkv.display()
    ));
    let bytes = std::fs::read(&mkv).unwrap();
    assert!(bytes.len() > 300_000, "{} bytes", bytes.len());
    let slow = tmp.path().join("slow.mkv");
    let pieces = bytes.clone();
    fifo(&slow, move |f| {
        use std::io::Write;
        for piece in pieces.chunks(4096) {
            f.write_all(piece)?;
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    });
    let opts =
        VideoOptions { stall_timeout: Duration::from_millis(1500), width: 160, height: 120, ..Default::default() };
    let t = Instant::now();
    let (frames, err, _) = decode(&slow, &opts);
    let took = t.elapsed();
    assert!(err.is_none(), "after {took:?}: {err:?}");
    assert!(took > opts.stall_timeout * 4, "{took:?}: the reads were not slow");
    let (whole, err, _) = decode(&mkv, &opts);
    assert!(err.is_none(), "{err:?}");
    assert_eq!(frames.len(), 3);
    assert_eq!(frames.len(), whole.len());
    for (a, b) in whole.iter().zip(&frames) {
        assert_eq!((a.index, a.pts_ns), (b.index, b.pts_ns));
        assert!(a.pixels == b.pixels, "frame {}", a.index);
    }
}

/// A recording cut before its `moov` index (the power went off), with B-frames, in H.264 and
/// in H.265: the salvaged frames are the whole recording's frames, row for row, at the
/// camera's full rate (B-frames reordered by the decoder, times from the file's start).
#[test]
fn cut_recordings_with_b_frames_in_h264_and_h265_are_salvaged_frame_for_frame() {
    let tmp = tempfile::tempdir().unwrap();
    for (codec, opts) in
        [("h264", "-c:v libx264 -bf 2"), ("h265", "-c:v libx265 -x265-params log-level=error:bframes=3")]
    {
        let dir = tmp.path().join(codec);
        std::fs::create_dir_all(&dir).unwrap();
        let whole = dir.join("cam_2020-02-03_14-31-11.mp4");
        ffmpeg(&format!(
            "-f lavfi -i testsrc2=size=320x240:rate=25 -t 12 -g 25 -pix_fmt yuv420p {opts} {}",
            whole.display()
        ));
        let bytes = std::fs::read(&whole).unwrap();
        let cut = dir.join("cam_2020-02-03_14-31-23.mp4");
        std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
        let opts = VideoOptions { fps_num: 25, width: 160, height: 120, threads: 1, ..Default::default() };
        let (all, err, _) = decode(&whole, &opts);
        assert!(err.is_none(), "{codec}: {err:?}");
        assert_eq!(all.len(), 300, "{codec}");
        let (salvaged, err, _) = decode(&cut, &opts);
        assert_eq!(err.as_ref().map(|e| e.code.as_str()), Some("truncated_salvaged"), "{codec}: {err:?}");
        assert!(salvaged.len() >= 150, "{codec}: {} frames salvaged", salvaged.len());
        for (a, b) in all.iter().zip(&salvaged) {
            assert_eq!((a.index, a.pts_ns, a.source_pts_ns), (b.index, b.pts_ns, b.source_pts_ns), "{codec}");
            let diff: u64 = a.pixels.iter().zip(&b.pixels).map(|(x, y)| x.abs_diff(*y) as u64).sum();
            assert!(diff < a.pixels.len() as u64, "{codec}: frame {} differs ({diff})", a.index);
        }
    }
}

/// Damaged recordings (bytes flipped in the H.264 data, a zeroed stretch as a bad sector
/// leaves, a file cut before its index) give the same bytes in every output table however
/// they are decoded: one worker with two cores (parallel chunks), two workers (one core
/// each, and the rest of a file split off when a core frees up), one core, two processes on
/// one host, and each drive in a run of its own. A damaged frame's pixels and its
/// `frame_fault` do not depend on the decoder's threads or on where a file was cut.
#[test]
fn damaged_files_give_the_same_tables_for_any_workers_processes_and_chunks() {
    let tmp = tempfile::tempdir().unwrap();
    // 24 s: long enough for two chunks; B-frames, as dashcams record.
    let base = x264(tmp.path(), "base.mp4", "320x240", 30, 24, "-bf 3 -g 60 -b:v 1500k");
    let bytes = std::fs::read(&base).unwrap();
    let n = bytes.len();
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let mut flipped = |count: usize| {
        let mut b = bytes.clone();
        for _ in 0..count {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            // In the middle 80 %: the media data, clear of the header and the index at the end.
            let at = n / 10 + (x % (n as u64 * 8 / 10)) as usize;
            b[at] ^= 1 << (x >> 61);
        }
        b
    };
    let mut zeroed = bytes.clone();
    zeroed[n * 4 / 10..n * 4 / 10 + n / 8].fill(0);
    // A cut file is salvaged with the codec configuration of the drive's file before it.
    let files: Vec<(&str, Vec<u8>)> = vec![
        ("clean", bytes.clone()),
        ("cut", bytes[..n * 6 / 10].to_vec()),
        ("flip100", flipped(100)),
        ("flip3000", flipped(3000)),
        ("zeroed", zeroed),
    ];
    // Every file of an output but the lock (it names the process that held it).
    let tables = |out: &Path| -> Vec<(PathBuf, Vec<u8>)> {
        crate::common::tree(out).into_iter().filter(|(p, _)| p != Path::new(".dashflow.lock")).collect()
    };
    // The drives, once: each output's tables are compared byte for byte.
    let fleet = |root: &Path, names: &[&str]| {
        for (name, b) in files.iter().filter(|(name, _)| names.contains(name)) {
            let d = root.join(name);
            std::fs::create_dir_all(&d).unwrap();
            if *name == "cut" {
                std::fs::write(d.join("cam_2020-02-03_14-31-11.mp4"), &bytes).unwrap();
                std::fs::write(d.join("cam_2020-02-03_14-31-35.mp4"), b).unwrap();
            } else {
                std::fs::write(d.join("cam_2020-02-03_14-31-11.mp4"), b).unwrap();
            }
        }
    };
    let pipeline = |drives: &Path, out: &Path| {
        crate::common::write_pipeline(
            out.parent().unwrap(),
            &format!("{}.yaml", out.file_name().unwrap().to_string_lossy()),
            &format!(
                "drives:\n  path: {}\n  layout: folders\n  can: []\noutput:\n  path: {}\nstages:\n  - id: frames\n    type: video_decode\n    width: 64\n    height: 48\n  - id: sink\n    type: parquet_sink\n    table: video_frames\n",
                drives.display(),
                out.display()
            ),
        )
    };
    let all: Vec<&str> = files.iter().map(|(name, _)| *name).collect();
    let drives = tmp.path().join("drives");
    fleet(&drives, &all);
    let run = |name: &str, args: &[&str]| {
        let out = tmp.path().join(name);
        let p = pipeline(&drives, &out);
        // The damaged drives are committed, with quarantine rows.
        crate::common::ok(crate::common::dashflow().arg("--quiet").arg("run").arg(&p).args(args));
        tables(&out)
    };
    let reference = run("w1", &["--workers", "1", "--cores", "2"]);
    let listed = || reference.iter().map(|f| f.0.display().to_string()).collect::<Vec<_>>();
    let frames = reference.iter().filter(|(p, _)| p.starts_with("video_frames")).count();
    let quarantined = reference.iter().filter(|(p, _)| p.starts_with("quarantine")).count();
    assert!(frames == all.len() && quarantined == all.len() - 1, "{:?}", listed());
    let differ = |other: &[(PathBuf, Vec<u8>)]| -> Vec<String> {
        let mut d: Vec<String> = reference
            .iter()
            .filter(|f| !other.contains(f))
            .chain(other.iter().filter(|f| !reference.contains(f)))
            .map(|(p, _)| p.display().to_string())
            .collect();
        d.sort();
        d.dedup();
        d
    };
    for (name, args) in [
        ("w2", &["--workers", "2", "--cores", "2"][..]),
        ("c1", &["--workers", "1", "--cores", "1"][..]),
        ("w2c4", &["--workers", "2", "--cores", "4"][..]),
    ] {
        let tree = run(name, args);
        assert_eq!(differ(&tree), Vec::<String>::new(), "{name} ({args:?}) against one worker on two cores");
    }
    // Two processes of one worker each, on one host.
    let out = tmp.path().join("p2");
    let p = pipeline(&drives, &out);
    let hosts = tmp.path().join("hosts");
    let port = crate::common::free_port;
    std::fs::write(&hosts, format!("127.0.0.1:{}\n127.0.0.1:{}\n", port(), port())).unwrap();
    let procs: Vec<_> = ["0", "1"]
        .into_iter()
        .map(|i| {
            crate::common::dashflow()
                .arg("run")
                .arg(&p)
                .args(["--workers", "1", "--processes", "2", "--process", i, "--hostfile"])
                .arg(&hosts)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for c in procs {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(differ(&tables(&out)), Vec::<String>::new(), "two processes");
    // Each drive alone (the drives folder holding it only, at the same path: the quarantine
    // names files by their path): its own files are those of the fleet's run.
    for name in &all {
        std::fs::remove_dir_all(&drives).unwrap();
        fleet(&drives, &[name]);
        let out = tmp.path().join(format!("alone-{name}"));
        let _ = crate::common::dashflow().arg("--quiet").arg("run").arg(pipeline(&drives, &out)).output().unwrap();
        let part = format!("drive={name}");
        let own = |t: &[(PathBuf, Vec<u8>)]| -> Vec<(PathBuf, Vec<u8>)> {
            t.iter().filter(|(p, _)| p.components().any(|c| c.as_os_str() == part.as_str())).cloned().collect()
        };
        let alone = own(&tables(&out));
        assert!(!alone.is_empty(), "{name}: no files");
        assert!(alone == own(&reference), "{name} alone differs from the fleet's run");
    }
}
