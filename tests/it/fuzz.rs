//! Parsers that survive anything: property-based fuzzing of the strym CSV and candump readers,
//! the DBC loader (and decoding through whatever it accepts), the pipeline YAML loader and the
//! MP4 box walker, with random bytes and with mutations of valid files (bytes flipped,
//! inserted, deleted, lines duplicated, the file cut anywhere). Each case must end, within a
//! deadline, in a value or a clear error: never a panic or a hang.
//!
//! The suite runs a few thousand cases per parser; `DASHFLOW_FUZZ_CASES=N` runs N per parser
//! (the long run in the README: `DASHFLOW_FUZZ_CASES=300000 cargo test --release --test it
//! fuzz`).

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::mpsc;
use std::time::Duration;

use proptest::prelude::*;

use crate::common::root;

fn cases(default: u32) -> u32 {
    std::env::var("DASHFLOW_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Runs `f` on a thread; a panic or more than 60 s is a failure with `what` in the message.
/// (A case takes milliseconds; 60 s is a hang, not a machine busy with the other tests.)
fn survives(what: &str, f: impl FnOnce() + Send + 'static) -> Result<(), TestCaseError> {
    let (tx, rx) = mpsc::channel();
    let handle = std::thread::spawn(move || {
        f();
        let _ = tx.send(());
    });
    match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(()) => {
            let _ = handle.join();
            Ok(())
        }
        Err(mpsc::RecvTimeoutError::Disconnected) => Err(TestCaseError::fail(format!("{what}: panicked"))),
        Err(mpsc::RecvTimeoutError::Timeout) => Err(TestCaseError::fail(format!("{what}: no answer in 60 s (a hang)"))),
    }
}

/// A mutation of `base`: a few edits at seeded positions.
#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Duplicate(usize, usize),
    Cut(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Flip(p, b)),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16)).prop_map(|(p, v)| Edit::Insert(p, v)),
        (any::<usize>(), 1usize..64).prop_map(|(p, n)| Edit::Delete(p, n)),
        (any::<usize>(), 1usize..200).prop_map(|(p, n)| Edit::Duplicate(p, n)),
        any::<usize>().prop_map(Edit::Cut),
    ]
}

fn mutate(base: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut v = base.to_vec();
    for e in edits {
        let at = |p: usize, v: &Vec<u8>| if v.is_empty() { 0 } else { p % (v.len() + 1) };
        match e {
            Edit::Flip(p, b) if !v.is_empty() => {
                let i = p % v.len();
                v[i] ^= b | 1;
            }
            Edit::Flip(..) => {}
            Edit::Insert(p, bytes) => {
                let i = at(*p, &v);
                v.splice(i..i, bytes.iter().copied());
            }
            Edit::Delete(p, n) => {
                let i = at(*p, &v);
                let j = (i + n).min(v.len());
                v.drain(i..j);
            }
            Edit::Duplicate(p, n) => {
                let i = at(*p, &v);
                let j = (i + n).min(v.len());
                let copy: Vec<u8> = v[i..j].to_vec();
                v.splice(j..j, copy);
            }
            Edit::Cut(p) => {
                let i = at(*p, &v);
                v.truncate(i);
            }
        }
    }
    v
}

/// Inputs: bytes of a valid file mutated, or random bytes.
fn input(base: &'static [u8]) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        3 => proptest::collection::vec(edit(), 1..6).prop_map(move |e| mutate(base, &e)),
        1 => proptest::collection::vec(any::<u8>(), 0..2048),
    ]
}

fn read_log(bytes: Vec<u8>) {
    use dashflow::can::reader::{LogFormat, LogReader};
    for format in [LogFormat::Auto, LogFormat::StrymCsv, LogFormat::Candump] {
        let r = LogReader::from_reader(Path::new("fuzz.log"), Box::new(Cursor::new(bytes.clone())), format, 64);
        let Ok(mut r) = r else { continue };
        while let Ok(Some(b)) = r.next_batch() {
            assert!(b.num_rows() <= 64);
        }
        let _ = r.report().bad_summary();
    }
}

fn file(path: &Path) -> &'static [u8] {
    Box::leak(std::fs::read(path).unwrap().into_boxed_slice())
}

fn csv() -> &'static [u8] {
    static B: OnceLock<&'static [u8]> = OnceLock::new();
    B.get_or_init(|| {
        let all = file(&root().join("pipelines/demo/drives/drive_a/can.csv"));
        &all[..all.len().min(6000)]
    })
}

fn candump() -> &'static [u8] {
    static B: OnceLock<&'static [u8]> = OnceLock::new();
    B.get_or_init(|| {
        let all = file(&root().join("pipelines/demo/drives/drive_b/can.log"));
        &all[..all.len().min(6000)]
    })
}

fn dbc() -> &'static [u8] {
    static B: OnceLock<&'static [u8]> = OnceLock::new();
    B.get_or_init(|| file(&root().join("pipelines/demo/dashflow_demo.dbc")))
}

fn yaml() -> &'static [u8] {
    static B: OnceLock<&'static [u8]> = OnceLock::new();
    B.get_or_init(|| file(&root().join("pipelines/events.yaml")))
}

/// A small MP4 made once by the generator (160 x 96, 3 s).
fn mp4() -> &'static [u8] {
    static B: OnceLock<&'static [u8]> = OnceLock::new();
    B.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("dashflow-fuzz-mp4-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let video = dashflow::synth::VideoSpec { width: 160, height: 96, fps: 10, file_seconds: 3 };
        let cfg = dashflow::synth::SynthConfig { drives: 1, minutes: 0.05, video: Some(video), ..Default::default() };
        dashflow::synth::generate(&dir, &cfg).unwrap();
        let mp4: PathBuf = std::fs::read_dir(dir.join("drive_000"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|x| x == "mp4"))
            .expect("an mp4");
        file(&mp4)
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(1500), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn fuzz_strym_csv_reader(bytes in input(csv())) {
        survives("the CSV reader", move || read_log(bytes))?;
    }

    #[test]
    fn fuzz_candump_reader(bytes in input(candump())) {
        survives("the candump reader", move || read_log(bytes))?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(1000), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn fuzz_dbc_loader_and_decoding(bytes in input(dbc()), payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..12), 1..8)) {
        survives("the DBC loader", move || {
            let text = String::from_utf8_lossy(&bytes).into_owned();
            let Ok(db) = dashflow::can::dbc::Database::parse(&text, Path::new("fuzz.dbc")) else { return };
            // Decode random frames of every message it accepted.
            let ids: Vec<u32> = db.messages.iter().map(|m| m.id).collect();
            let mut lines = String::from("Time,Bus,MessageID,Message,MessageLength\n");
            for (i, id) in ids.iter().enumerate() {
                let p = &payloads[i % payloads.len()];
                let hex: String = p.iter().map(|b| format!("{b:02x}")).collect();
                lines.push_str(&format!("{}.0,0,{id},{hex},{}\n", 1000 + i, p.len()));
            }
            let mut r = dashflow::can::reader::LogReader::from_reader(
                Path::new("f.csv"),
                Box::new(Cursor::new(lines.into_bytes())),
                dashflow::can::reader::LogFormat::Auto,
                64,
            )
            .unwrap();
            let table = dashflow::can::SignalTable::new(&db);
            while let Ok(Some(b)) = r.next_batch() {
                let view = dashflow::can::frame_view(&b);
                let decoded = dashflow::can::decode::decode_all(&db, &view, None);
                let _ = table.build(&view, &decoded);
            }
        })?;
    }

    #[test]
    fn fuzz_pipeline_yaml_loader(bytes in input(yaml())) {
        survives("the YAML loader", move || {
            let text = String::from_utf8_lossy(&bytes).into_owned();
            let dir = root().join("pipelines/fuzz.yaml");
            let _ = dashflow::plan::load_str(&text, &dir, &|_| None);
        })?;
    }

    #[test]
    fn fuzz_mp4_box_walker(bytes in input(mp4())) {
        survives("the MP4 box walker", move || {
            let path = std::env::temp_dir().join(format!("dashflow-fuzz-{}-{:?}.mp4", std::process::id(), std::thread::current().id()));
            std::fs::write(&path, &bytes).unwrap();
            let _ = dashflow::video::mp4_duration_ns(&path);
            let _ = std::fs::remove_file(&path);
        })?;
    }
}
