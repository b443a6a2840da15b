//! What a user sees while a run goes: live bars under a terminal (a pseudo-terminal made by
//! `script`), structured progress lines when standard error is a pipe (text or JSON), nothing
//! with `--quiet`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::common::{dashflow, write_pipeline};

/// Two generated 30 s drives at 320 x 192, made once per test process.
fn fleet() -> &'static Path {
    static FLEET: OnceLock<PathBuf> = OnceLock::new();
    FLEET.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("dashflow-ux-fleet-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let video = dashflow::synth::VideoSpec { width: 320, height: 192, fps: 10, file_seconds: 10 };
        let cfg =
            dashflow::synth::SynthConfig { drives: 2, minutes: 0.5, seed: 5, video: Some(video), ..Default::default() };
        dashflow::synth::generate(&dir, &cfg).unwrap();
        dir
    })
}

fn pipeline(dir: &Path) -> PathBuf {
    let text = format!(
        "drives:\n  path: {f}\n  can: [\"can.csv\", \"can.log\"]\noutput:\n  path: {o}\nstages:\n  - id: read\n    type: can_read\n  - id: frames\n    type: video_decode\n  - id: can_sink\n    type: parquet_sink\n    input: read\n    table: can_frames\n  - id: sink\n    type: parquet_sink\n    input: frames\n    table: video_frames\n",
        f = fleet().display(),
        o = dir.join("out").display()
    );
    write_pipeline(dir, "p.yaml", &text)
}

#[test]
fn a_run_under_a_terminal_draws_progress_bars() {
    let tmp = tempfile::tempdir().unwrap();
    let p = pipeline(tmp.path());
    let exe = env!("CARGO_BIN_EXE_dashflow");
    // `script` gives the command a pseudo-terminal and copies what it draws to our stdout.
    let out = Command::new("script")
        .arg("-qec")
        .arg(format!("{exe} run {} --workers 1", p.display()))
        .arg("/dev/null")
        .env("TERM", "xterm")
        .output()
        .expect("script (util-linux) runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    // The bar's line: drives done of total, rates, ETA, quarantined; redrawn in place.
    assert!(text.contains("/2 drives"), "{text}");
    for part in ["frames/s", "CAN/s", "x real time", "ETA", "quarantined 0"] {
        assert!(text.contains(part), "{part} missing: {text}");
    }
    assert!(text.contains("\x1b[2K"), "the bar is redrawn in place: {text}");
    // Cleared before the summary, which follows it.
    assert!(text.trim_end().ends_with("rows/s written)"), "{text}");
}

#[test]
fn a_run_into_a_pipe_logs_progress_lines_and_quiet_logs_none() {
    let tmp = tempfile::tempdir().unwrap();
    let p = pipeline(tmp.path());
    let out = dashflow()
        .arg("run")
        .arg(&p)
        .args(["--workers", "1", "--progress-every", "0.05", "--log-format", "json"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<serde_json::Value> = err
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: not JSON: {l}")))
        .filter(|v: &serde_json::Value| v["target"] == "dashflow::run::progress")
        .collect();
    assert!(!lines.is_empty(), "no progress line: {err}");
    let last = lines.last().unwrap();
    assert_eq!(last["drives_total"], 2, "{last}");
    assert!(last["video_frames"].as_u64().unwrap() > 0 || last["can_frames"].as_u64().unwrap() > 0, "{last}");
    for w in lines.windows(2) {
        assert!(w[1]["video_frames"].as_u64() >= w[0]["video_frames"].as_u64(), "counters only grow: {err}");
    }
    // Text lines by default; nothing on stderr with --quiet.
    // (`--force`: the drives are committed, and a plain rerun would skip them.)
    let out =
        dashflow().arg("run").arg(&p).args(["--workers", "1", "--progress-every", "0.05", "--force"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.lines().any(|l| l.contains("INFO") && l.contains("/2 drives,")), "{err}");
    assert!(!err.contains('\x1b'), "no colours into a pipe: {err}");
    let out = dashflow()
        .arg("run")
        .arg(&p)
        .args(["--workers", "1", "--progress-every", "0.05", "--quiet", "--force"])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(out.stderr.is_empty(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("drives:"), "the summary is still printed");
}

/// `dashflow pipeline-schema`: every shipped pipeline validates against it (Python `jsonschema`,
/// the way an editor's YAML language server checks a file), and mistakes that
/// `dashflow validate` refuses are refused by the schema too.
#[test]
fn the_pipeline_schema_accepts_the_shipped_pipelines_and_refuses_mistakes() {
    let tmp = tempfile::tempdir().unwrap();
    let schema = tmp.path().join("pipeline.schema.json");
    std::fs::write(&schema, crate::common::ok(dashflow().arg("pipeline-schema"))).unwrap();
    let mut good: Vec<PathBuf> = std::fs::read_dir(crate::common::root().join("pipelines"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    good.sort();
    assert!(good.len() >= 9, "{good:?}");
    let head = "drives:\n  path: d\noutput:\n  path: o\nstages:\n";
    let mistakes = [
        (
            "typo_key",
            "  - id: v\n    type: video_decode\n  - id: s\n    type: parquet_sink\n    input: v\n    tabel: t\n",
        ),
        ("wrong_type", "  - id: v\n    type: video_decode\n    fps: five\n"),
        ("unknown_kind", "  - id: v\n    type: video_decoder\n"),
        ("bad_choice", "  - id: r\n    type: can_read\n    format: xml\n"),
        (
            "two_inputs",
            "  - id: v\n    type: video_decode\n  - id: a\n    type: align\n    inputs: { frames: v, kinematic: v }\n",
        ),
    ];
    let mut bad = Vec::new();
    for (name, stages) in mistakes {
        let p = write_pipeline(tmp.path(), &format!("{name}.yaml"), &format!("{head}{stages}"));
        let v = dashflow().arg("validate").arg(&p).output().unwrap();
        assert_eq!(v.status.code(), Some(2), "{name}: dashflow validate accepts it");
        bad.push(p);
    }
    let top = write_pipeline(tmp.path(), "top_typo.yaml", &format!("{head}  - id: r\n    type: can_read\nstage: []\n"));
    bad.push(top);
    let out = Command::new("python3")
        .arg(crate::common::root().join("tests/py/check_pipeline_schema.py"))
        .arg(&schema)
        .args(&good)
        .arg("--bad")
        .args(&bad)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    eprintln!("{text}");
}

/// `dashflow inspect` on generated drives with faults, against what the generator wrote
/// (`synth.json`) and what ffprobe reads from the same files.
#[test]
fn inspect_reports_what_the_drives_hold_and_their_faults() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    let video = dashflow::synth::VideoSpec { width: 320, height: 192, fps: 10, file_seconds: 10 };
    let cfg = dashflow::synth::SynthConfig {
        drives: 2,
        minutes: 0.5,
        seed: 8,
        faults: true,
        video: Some(video),
        ..Default::default()
    };
    dashflow::synth::generate(&fleet, &cfg).unwrap();
    let dbc = fleet.join("dashflow_synth.dbc");
    let text = crate::common::ok(dashflow().arg("inspect").arg(&fleet).arg("--dbc").arg(&dbc).arg("--json"));
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    let drives = report["drives"].as_array().unwrap();
    assert_eq!(drives.len(), 2, "{text}");
    for d in drives {
        let dir = PathBuf::from(d["dir"].as_str().unwrap());
        let truth: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("synth.json")).unwrap()).unwrap();
        assert_eq!(d["camera_offset_ns"], truth["camera_offset_ns"]);
        let files: Vec<&serde_json::Value> =
            truth["video"]["files"].as_array().unwrap().iter().filter(|f| f["missing"] != true).collect();
        let videos = d["videos"].as_array().unwrap();
        assert_eq!(videos.len(), files.len(), "{d}");
        for (v, f) in videos.iter().zip(&files) {
            assert!(v["path"].as_str().unwrap().ends_with(f["file"].as_str().unwrap()), "start order: {d}");
            assert_eq!(v["start_ns"], f["start_ns"], "{v}");
            assert_eq!(v["start_from"], "file name");
            let faults = v["faults"].as_array().unwrap();
            let cut = faults.iter().any(|x| x.as_str().unwrap().starts_with("no moov index"));
            if cut {
                continue;
            }
            assert!(faults.is_empty(), "{v}");
            // What ffprobe reads from the file.
            let probe = std::process::Command::new("ffprobe")
                .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
                .args(["stream=width,height,avg_frame_rate:format=duration", "-of", "json"])
                .arg(v["path"].as_str().unwrap())
                .output()
                .unwrap();
            let p: serde_json::Value = serde_json::from_slice(&probe.stdout).unwrap();
            assert_eq!(v["width"], p["streams"][0]["width"], "{v}");
            assert_eq!(v["height"], p["streams"][0]["height"], "{v}");
            let (n, den) = p["streams"][0]["avg_frame_rate"].as_str().unwrap().split_once('/').unwrap();
            let fps = n.parse::<f64>().unwrap() / den.parse::<f64>().unwrap();
            assert!((v["fps"].as_f64().unwrap() - fps).abs() < 0.01, "{v} / {p}");
            let dur: f64 = p["format"]["duration"].as_str().unwrap().parse().unwrap();
            assert!((v["duration_s"].as_f64().unwrap() - dur).abs() < 0.15, "{v} / {p}");
            assert!(v["codec"].as_str().unwrap().starts_with("H.264"), "{v}");
        }
        let can = &d["can_logs"][0];
        assert!(can["bad_lines"].as_u64().unwrap() > 0, "the faults' malformed lines: {can}");
        let known = can["ids_known"].as_u64().unwrap();
        assert!(known >= 3 && known <= can["ids"].as_array().unwrap().len() as u64, "{can}");
        let ids = can["ids"].as_array().unwrap();
        let speed = ids.iter().find(|i| i["message"] == "SPEED").unwrap();
        assert!(speed["rate_hz"].as_f64().unwrap() > 1.0, "{speed}");
        let frames: u64 = ids.iter().map(|i| i["frames"].as_u64().unwrap()).sum();
        assert_eq!(frames, can["frames"].as_u64().unwrap());
        assert!(d["overlap_s"].as_f64().unwrap() > 10.0, "{d}");
    }
    // The first drive's missing file is a gap between its files; the last drive's cut file is
    // reported with what a run would salvage.
    assert!(!drives[0]["video_gaps"].as_array().unwrap().is_empty(), "{}", drives[0]);
    let last = drives[1]["videos"].as_array().unwrap().last().unwrap();
    assert!(last["faults"][0].as_str().unwrap().contains("can be salvaged"), "{last}");
    // The table form names the same things.
    let table = crate::common::ok(dashflow().arg("inspect").arg(&fleet).arg("--dbc").arg(&dbc));
    for part in ["drive drive_000", "H.264", "(file name)", "no video for", "no moov index", "SPEED"] {
        assert!(table.contains(part), "{part}: {table}");
    }
}

/// Rows of the part files of `table` for `drive` (any split).
fn drive_rows(table: &Path, drive: &str) -> usize {
    let mut n = 0;
    let mut dirs = vec![table.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().path()) {
            if e.is_dir() {
                dirs.push(e);
            } else if e.extension().is_some_and(|x| x == "parquet") && d.ends_with(format!("drive={drive}")) {
                let r = parquet::file::reader::SerializedFileReader::new(std::fs::File::open(&e).unwrap()).unwrap();
                n += parquet::file::reader::FileReader::metadata(&r).file_metadata().num_rows() as usize;
            }
        }
    }
    n
}

/// `dashflow plan` of the shipped dataset pipeline over generated drives with faults, then the
/// real run: the plan's sample drive wrote what the run writes for that drive, its problems are
/// the run's for that drive, and no drive makes more clips than the plan allows.
#[test]
fn plan_forecasts_the_run_from_a_sample_drive() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    let video = dashflow::synth::VideoSpec { width: 320, height: 192, fps: 10, file_seconds: 30 };
    let cfg = dashflow::synth::SynthConfig {
        drives: 3,
        minutes: 1.5,
        seed: 12,
        faults: true,
        video: Some(video),
        ..Default::default()
    };
    dashflow::synth::generate(&fleet, &cfg).unwrap();
    let out = tmp.path().join("out");
    let shipped = crate::common::root().join("pipelines/dataset.yaml");
    let env = |c: &mut Command| {
        c.env("DASHFLOW_SYNTH", &fleet).env("DASHFLOW_OUT", &out);
    };
    let mut plan = dashflow();
    env(plan.arg("plan").arg(&shipped).arg("--json"));
    let text = crate::common::ok(&mut plan);
    let f: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(!out.exists(), "a plan writes nothing into the output");
    let drives = f["drives"].as_array().unwrap();
    assert_eq!(drives.len(), 3, "{text}");
    let mut run = dashflow();
    env(run.arg("run").arg(&shipped));
    crate::common::ok(&mut run);
    let s = crate::common::summary(&out);
    for d in drives {
        let video_s = d["video_s"].as_f64().unwrap();
        assert_eq!(d["frames"].as_u64().unwrap(), (video_s * 5.0).floor() as u64, "{d}");
    }
    // Full windows inside the seconds of both: at most what the plan counts (a gap splits a
    // span into blocks, which can only lose windows).
    let planned: u64 = drives.iter().map(|d| d["clips"].as_u64().unwrap()).sum();
    let made = s["clips"].as_u64().unwrap_or_else(|| panic!("{s}"));
    assert!(made > 0 && made <= planned, "{made} clips made, {planned} planned: {text}");
    let sample = &f["sample"];
    let id = sample["drive"].as_str().unwrap();
    for table in ["frames", "clips", "coverage"] {
        assert_eq!(
            sample["rows"][table].as_u64().unwrap_or(0) as usize,
            drive_rows(&out.join(table), id),
            "{table}: {sample}"
        );
    }
    let mut reasons: Vec<String> = sample["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap().split(':').next().unwrap().to_string())
        .collect();
    let mut run_reasons: Vec<String> = s["issues"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|i| i["drive"] == id)
        .map(|i| i["reason"].as_str().unwrap().to_string())
        .collect();
    reasons.sort();
    run_reasons.sort();
    assert_eq!(reasons, run_reasons, "{sample}");
    assert!(
        f["estimated_wall_s"].as_f64().unwrap() > 0.0 && f["estimated_output_bytes"].as_u64().unwrap() > 0,
        "{text}"
    );
    // The table form.
    let mut plan = dashflow();
    env(plan.arg("plan").arg(&shipped));
    let table = crate::common::ok(&mut plan);
    eprintln!("{table}");
    for part in ["drive_000", "video frames, at most", "sample: ", "estimate: "] {
        assert!(table.contains(part), "{part}: {table}");
    }
}

/// docs/PIPELINES.md's reference is what the configuration types say (a key added or removed
/// without it fails), and every key has a doc comment (an undocumented key fails).
#[test]
fn the_pipeline_reference_documents_every_key_of_the_configuration_types() {
    let missing = dashflow::cli::pipeline_schema::undocumented();
    assert!(missing.is_empty(), "keys without a doc comment on their field: {missing:?}");
    let doc = std::fs::read_to_string(crate::common::root().join("docs/PIPELINES.md")).unwrap();
    let generated = dashflow::cli::pipeline_schema::markdown();
    let at = doc
        .find("<!-- Generated by `dashflow pipeline-schema --markdown`")
        .expect("the reference in docs/PIPELINES.md");
    assert!(
        doc[at..] == generated,
        "docs/PIPELINES.md's reference is not current: run `dashflow pipeline-schema --markdown` and put it there"
    );
    // Every stage kind has its section.
    for k in dashflow::stages::kind_names() {
        assert!(generated.contains(&format!("\n### `{k}`\n")), "{k}");
    }
}

/// docs/TABLES.md lists every table kind with the columns its stages write.
#[test]
fn the_tables_reference_is_current() {
    let doc = std::fs::read_to_string(crate::common::root().join("docs/TABLES.md")).unwrap();
    let generated = dashflow::domain::schema::tables_markdown();
    let at = doc.find("<!-- Generated by `dashflow schema --markdown`").expect("the generated part of docs/TABLES.md");
    assert!(doc[at..] == generated, "docs/TABLES.md is not current: put `dashflow schema --markdown` there");
    for t in dashflow::domain::schema::TableKind::contracted() {
        assert!(generated.contains(&format!("\n## `{t}`\n")), "{t}");
    }
}

/// Output into a pipe whose reader has gone (`dashflow validate p.yaml | head -0`): a normal
/// exit, no panic on the broken pipe.
#[test]
fn a_closed_standard_output_is_a_normal_exit() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let tmp = tempfile::tempdir().unwrap();
    let text = format!(
        "drives:\n  path: {d}\noutput:\n  path: {d}/out\nstages:\n  - id: frames\n    type: video_decode\n  - id: sink\n    type: parquet_sink\n    table: video_frames\n",
        d = tmp.path().display()
    );
    let pipeline = write_pipeline(tmp.path(), "p.yaml", &text);
    let out =
        dashflow().arg("validate").arg(&pipeline).stdout(writer).stderr(std::process::Stdio::piped()).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {stderr}", out.status);
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// docs/ARCHITECTURE.md's map names every module of `src/lib.rs` (as `name/` or `name.rs`) and
/// every file of the folders it maps file by file (`run/`, `domain/`, `cli/`).
#[test]
fn the_architecture_map_names_every_module() {
    let root = crate::common::root();
    let doc = std::fs::read_to_string(root.join("docs/ARCHITECTURE.md")).unwrap();
    let map = &doc[doc.find("## Where things are").expect("the map")..];
    let map = &map[map.find("```\n").expect("the map's code block") + 4..];
    let map = &map[..map.find("\n```").expect("the end of the map's code block")];
    let named = |entry: &str| map.lines().any(|l| l.trim_start().starts_with(entry));
    let lib = std::fs::read_to_string(root.join("src/lib.rs")).unwrap();
    let modules: Vec<&str> = lib.lines().filter_map(|l| l.strip_prefix("pub mod ")?.strip_suffix(';')).collect();
    assert!(modules.len() >= 10, "{modules:?}");
    for m in &modules {
        assert!(named(&format!("{m}/")) || named(&format!("{m}.rs")), "docs/ARCHITECTURE.md does not map `{m}`");
    }
    for folder in ["run", "domain", "cli"] {
        for e in std::fs::read_dir(root.join("src").join(folder)).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            if name != "mod.rs" {
                assert!(named(&name), "docs/ARCHITECTURE.md does not map src/{folder}/{name}");
            }
        }
    }
}
