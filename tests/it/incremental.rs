//! Incremental runs: the manifest of committed drives. A rerun with nothing changed decodes
//! nothing; a changed CAN log redoes its drive only; a changed setting redoes every drive; a
//! drive whose folder is gone leaves no rows; the statistics kept by differences equal numpy's
//! over the final dataset; a run killed with SIGKILL at any point (while
//! decoding, in the middle of a drive's commit, between drives) and rerun ends with the files
//! of an uninterrupted run; SIGTERM stops cleanly; `watch` commits drives copied in one by one.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::common::{dashflow, ok, root, summary, tree, write_pipeline};

/// Generates `drives` drives of `minutes` at 320 x 192 (files of `file_seconds`) into a folder
/// of the temporary directory named after `name` and this test process.
fn generate_fleet(name: &str, drives: usize, minutes: f64, seed: u64, file_seconds: u32) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dashflow-incremental-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let video = dashflow::synth::VideoSpec { width: 320, height: 192, fps: 10, file_seconds };
    let cfg = dashflow::synth::SynthConfig { drives, minutes, seed, video: Some(video), ..Default::default() };
    dashflow::synth::generate(&dir, &cfg).unwrap();
    dir
}

/// Five generated 1-minute drives, made once per test process; tests copy it when they
/// change it.
fn fleet() -> &'static Path {
    static FLEET: OnceLock<PathBuf> = OnceLock::new();
    FLEET.get_or_init(|| generate_fleet("fleet", 5, 1.0, 23, 20))
}

/// Three generated 45-second drives, for the tests that run a fleet many times.
fn small_fleet() -> &'static Path {
    static FLEET: OnceLock<PathBuf> = OnceLock::new();
    FLEET.get_or_init(|| generate_fleet("small", 3, 0.75, 27, 15))
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &dest);
        } else {
            std::fs::copy(&p, &dest).unwrap();
        }
    }
}

/// The shipped dataset pipeline (clips 20 s, so 1-minute drives make some) over `drives`.
fn pipeline(dir: &Path, drives: &Path, out: &Path, gap_periods: u32) -> PathBuf {
    let shipped = std::fs::read_to_string(root().join("pipelines/dataset.yaml")).unwrap();
    let stages = &shipped[shipped.find("stages:").unwrap()..];
    let stages = stages
        .replace("${DASHFLOW_SYNTH:-../out/synth}", &drives.display().to_string())
        .replace("seconds: 40", "seconds: 20")
        .replace("gap_periods: 5", &format!("gap_periods: {gap_periods}"));
    let text = format!(
        "name: incremental\ndrives:\n  path: {d}\n  can: [\"can.csv\", \"can.log\"]\noutput:\n  path: {o}\n{stages}",
        d = drives.display(),
        o = out.display()
    );
    write_pipeline(dir, &format!("dataset-{gap_periods}.yaml"), &text)
}

/// Runs a pipeline to the end with 2 workers; the summary it wrote.
fn run(p: &Path, extra: &[&str]) -> serde_json::Value {
    ok(dashflow().args(["--quiet", "run"]).arg(p).args(["--workers", "2"]).args(extra));
    let text = std::fs::read_to_string(p).unwrap();
    let out = text.split("output:\n  path: ").nth(1).unwrap().lines().next().unwrap().to_string();
    summary(Path::new(&out))
}

fn ran(s: &serde_json::Value) -> serde_json::Value {
    s["incremental"]["run"].clone()
}

fn drive_dirs(drives: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(drives)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// The statistics kept by differences equal numpy's over the dataset on disk.
fn stats_match(out: &Path) {
    let mut cmd = Command::new("python3");
    cmd.arg(root().join("tests/py/check_incremental_stats.py")).arg(out);
    println!("{}", ok(&mut cmd));
}

/// A generated drive's CAN log (`can.csv` or `can.log`: the generator alternates formats).
fn can_log(drive: &Path) -> PathBuf {
    ["can.csv", "can.log"].iter().map(|n| drive.join(n)).find(|p| p.exists()).expect("a CAN log")
}

#[test]
fn a_rerun_redoes_only_what_changed_and_ends_as_a_fresh_run_would() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    // Four of the five drives; the fifth is added later.
    copy_dir(fleet(), &drives);
    let names = drive_dirs(&drives);
    let later = tmp.path().join("later");
    std::fs::rename(drives.join(&names[4]), &later).unwrap();
    let out = tmp.path().join("out");
    let p = pipeline(tmp.path(), &drives, &out, 5);
    // One drive gets a malformed CAN line: a quarantine row.
    let bad = can_log(&drives.join(&names[2]));
    let mut text = std::fs::read_to_string(&bad).unwrap();
    text.push_str("not,a,can,line\n");
    std::fs::write(&bad, text).unwrap();

    let first = run(&p, &[]);
    assert_eq!(ran(&first), serde_json::json!({"new": 4}), "{first:#}");
    let with_issues = first["issues"].as_array().unwrap().iter().map(|i| i["drive"].as_str().unwrap().to_string());
    let mut failed: Vec<String> = with_issues.collect();
    failed.dedup();
    assert_eq!(failed, vec![names[2].clone()], "{first:#}");
    let files = tree(&out);
    let entries = std::fs::read_dir(out.join("_manifest")).unwrap().count();
    assert_eq!(entries, 4);
    stats_match(&out);

    // Nothing changed: nothing decoded, every drive skipped, the files untouched.
    let again = run(&p, &[]);
    assert_eq!(ran(&again), serde_json::json!({}));
    assert_eq!(again["incremental"]["skipped"], 4);
    assert_eq!(again["video_frames"], 0, "decoded on a rerun: {again:#}");
    assert_eq!(again["frames"], 0);
    assert!(tree(&out) == files, "a skipped rerun changed files");

    // One drive's CAN log changes: only that drive is redone.
    let log = can_log(&drives.join(&names[1]));
    let text = std::fs::read_to_string(&log).unwrap();
    let keep = text.lines().count() * 9 / 10;
    let cut: Vec<&str> = text.lines().take(keep).collect();
    std::fs::write(&log, cut.join("\n") + "\n").unwrap();
    let changed = run(&p, &[]);
    assert_eq!(ran(&changed), serde_json::json!({"inputs changed": 1}), "{changed:#}");
    assert_eq!(changed["incremental"]["skipped"], 3);
    stats_match(&out);

    // A drive is added: only it runs.
    std::fs::rename(&later, drives.join(&names[4])).unwrap();
    let added = run(&p, &[]);
    assert_eq!(ran(&added), serde_json::json!({"new": 1}), "{added:#}");
    assert_eq!(added["incremental"]["skipped"], 4);
    stats_match(&out);

    // `--only-failed`: the drives with quarantine rows, nothing else.
    let retried = run(&p, &["--only-failed"]);
    assert_eq!(ran(&retried), serde_json::json!({"failed before": 1}), "{retried:#}");
    assert_eq!(retried["incremental"]["skipped"], 4);

    // A stage's setting changes: every drive is redone.
    let p6 = pipeline(tmp.path(), &drives, &out, 6);
    let reconfigured = run(&p6, &[]);
    assert_eq!(ran(&reconfigured), serde_json::json!({"configuration changed": 5}), "{reconfigured:#}");

    // A drive's folder is removed: its rows go from every table.
    std::fs::remove_dir_all(drives.join(&names[3])).unwrap();
    let removed = run(&p6, &[]);
    assert_eq!(removed["incremental"]["removed"].as_array().unwrap().len(), 1, "{removed:#}");
    assert_eq!(removed["incremental"]["skipped"], 4);
    stats_match(&out);
    let notes = removed["notes"].as_array().unwrap();
    assert!(notes.iter().any(|n| n.as_str().unwrap().contains("keys over 4 drives")), "{notes:?}");

    // The output is what a fresh run over the final drives writes.
    let fresh = tmp.path().join("fresh");
    std::fs::create_dir_all(tmp.path().join("x")).unwrap();
    let pf = pipeline(&tmp.path().join("x"), &drives, &fresh, 6);
    run(&pf, &[]);
    let (a, b) = (tree(&out), tree(&fresh));
    let names_of = |t: &[(PathBuf, Vec<u8>)]| t.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
    assert_eq!(names_of(&a), names_of(&b));
    for ((pa, ba), (_, bb)) in a.iter().zip(&b) {
        assert!(ba == bb, "{} differs from a fresh run's", pa.display());
    }
}

fn spawn(p: &Path, env: &[(&str, &str)]) -> Child {
    let mut cmd = dashflow();
    cmd.args(["--quiet", "run"]).arg(p).args(["--workers", "2"]).stdout(Stdio::piped()).stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.spawn().unwrap()
}

fn wait_for(child: &mut Child, what: &str, cond: impl Fn() -> bool) {
    let start = Instant::now();
    while !cond() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended ({status}) before {what}");
        }
        assert!(start.elapsed() < Duration::from_secs(120), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn committed_entries(out: &Path) -> usize {
    let Ok(rd) = std::fs::read_dir(out.join("_manifest")) else { return 0 };
    rd.filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("drive="))
        .filter(|e| std::fs::read_to_string(e.path()).is_ok_and(|t| t.contains("\"state\": \"committed\"")))
        .count()
}

fn writing(out: &Path) -> bool {
    std::fs::read_dir(out.join("frames"))
        .map(|rd| rd.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().contains(".tmp-")))
        .unwrap_or(false)
}

fn kill(child: &mut Child) {
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

fn assert_same(out: &Path, reference: &[(PathBuf, Vec<u8>)], when: &str) {
    let got = tree(out);
    let names = |t: &[(PathBuf, Vec<u8>)]| t.iter().map(|(p, _)| p.display().to_string()).collect::<Vec<_>>();
    assert_eq!(names(&got), names(reference), "killed {when}: other files");
    for ((p, a), (_, b)) in got.iter().zip(reference) {
        assert!(a == b, "killed {when}: {} differs from the uninterrupted run's", p.display());
    }
}

/// The dataset pipeline of [`pipeline`] with the LeRobot export of its frames.
fn pipeline_with_lerobot(dir: &Path, drives: &Path, out: &Path) -> PathBuf {
    let p = pipeline(dir, drives, out, 5);
    let text = std::fs::read_to_string(&p).unwrap()
        + "  - id: lerobot\n    type: lerobot_export\n    input: augment.frames\n    path: lerobot\n";
    write_pipeline(dir, "dataset-lerobot.yaml", &text)
}

/// Names of the commit protocol's temporary files and folders left anywhere under `dir`.
fn temporaries(dir: &Path) -> Vec<String> {
    let mut found = Vec::new();
    for e in walkdir(dir) {
        let name = e.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with('.') && [".tmp-", ".old-", ".build-"].iter().any(|t| name.contains(t)) {
            found.push(e.strip_prefix(dir).unwrap().display().to_string());
        }
    }
    found
}

fn walkdir(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().filter_map(|e| e.ok()) {
        let p = e.path();
        out.push(p.clone());
        if p.is_dir() {
            out.extend(walkdir(&p));
        }
    }
    out
}

/// A drive committed by some table whose manifest entry is not yet `committed`: the middle
/// of a drive's commit.
fn mid_commit(out: &Path) -> bool {
    let Ok(splits) = std::fs::read_dir(out.join("clips")) else { return false };
    splits.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("split=")).any(|s| {
        std::fs::read_dir(s.path()).is_ok_and(|rd| {
            rd.filter_map(|e| e.ok()).any(|d| {
                let name = d.file_name().to_string_lossy().into_owned();
                name.starts_with("drive=")
                    && std::fs::read_to_string(out.join("_manifest").join(format!("{name}.json")))
                        .is_ok_and(|t| t.contains("\"state\": \"started\""))
            })
        })
    })
}

// Kill -9 at 10 points of a dataset run with the LeRobot export on, each followed by a rerun:
// three chosen by what is on disk (while decoding, in the middle of a drive's commit, while
// the LeRobot tree is assembled) and seven at random times over the length of a clean run.
#[test]
fn a_run_killed_at_any_point_and_rerun_writes_what_an_uninterrupted_run_does() {
    let tmp = tempfile::tempdir().unwrap();
    let reference_out = tmp.path().join("reference");
    let p = pipeline_with_lerobot(tmp.path(), small_fleet(), &reference_out);
    let start = Instant::now();
    run(&p, &[]);
    let clean_s = start.elapsed().as_secs_f64();
    let reference = tree(&reference_out);
    assert!(reference.iter().any(|(p, _)| p.starts_with("lerobot/meta")), "no LeRobot tree");
    // The export's staging is outside its tree: the dataset root holds the layout only.
    let mut root: Vec<String> = std::fs::read_dir(reference_out.join("lerobot"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    root.sort();
    assert_eq!(root, ["data", "meta", "videos"]);
    assert_eq!(temporaries(&reference_out), Vec::<String>::new());
    type Cond = Box<dyn Fn(&Path) -> bool>;
    let mut points: Vec<(String, Cond)> = vec![
        ("while decoding the first drives".into(), Box::new(writing)),
        ("in the middle of a drive's commit".into(), Box::new(mid_commit)),
        (
            "while the LeRobot tree is assembled".into(),
            Box::new(|out: &Path| {
                std::fs::read_dir(out).is_ok_and(|rd| {
                    rd.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().starts_with(".lerobot.build-"))
                })
            }),
        ),
    ];
    // A fixed draw (xorshift), so a failure can be rerun.
    let mut x = 0x2545_f491_4f6c_dd1du64;
    for _ in 0..7 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let at = Duration::from_secs_f64((x % 1000) as f64 / 1000.0 * clean_s);
        let t0 = std::cell::Cell::new(None::<Instant>);
        points.push((
            format!("{:.2} s into the run", at.as_secs_f64()),
            Box::new(move |_: &Path| t0.get().get_or_insert_with(Instant::now).elapsed() >= at),
        ));
    }
    for (i, (when, cond)) in points.into_iter().enumerate() {
        let dir = tmp.path().join(format!("k{i}"));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("out");
        let p = pipeline_with_lerobot(&dir, small_fleet(), &out);
        let mut child = spawn(&p, &[]);
        let start = Instant::now();
        loop {
            if cond(&out) {
                break;
            }
            if child.try_wait().unwrap().is_some() {
                // The point came after the run's end (a random time past it): the run
                // completed, which is one more point.
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(120), "timed out waiting for {when}");
            std::thread::sleep(Duration::from_millis(2));
        }
        kill(&mut child);
        run(&p, &[]);
        assert_same(&out, &reference, &when);
        assert_eq!(temporaries(&out), Vec::<String>::new(), "killed {when}: temporary files left");
    }
}

#[test]
fn sigterm_abandons_the_drives_in_flight_and_a_rerun_finishes_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let reference_out = tmp.path().join("reference");
    run(&pipeline(tmp.path(), fleet(), &reference_out, 5), &[]);
    let dir = tmp.path().join("t");
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out");
    let p = pipeline(&dir, fleet(), &out, 5);
    let mut child = spawn(&p, &[]);
    wait_for(&mut child, "the first commit", || committed_entries(&out) >= 1);
    let pid = child.id().to_string();
    ok(Command::new("kill").args(["-TERM", &pid]));
    let output = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    if output.status.code() == Some(0) {
        // The run was already past its last hand-out: nothing was left to stop.
        assert!(!text.contains("stopped:"), "{text}");
    } else {
        assert_eq!(output.status.code(), Some(130), "{text}{}", String::from_utf8_lossy(&output.stderr));
        assert!(text.contains("stopped:     asked to stop;"), "{text}");
        let s = summary(&out);
        assert_eq!(s["incremental"]["stopped"], true);
        let left = s["incremental"]["left"].as_array().unwrap().len();
        assert!(left >= 1, "{s:#}");
        assert_eq!(left + s["incremental"]["committed"].as_u64().unwrap() as usize, 5, "{s:#}");
    }
    // Nothing half-written is left for a reader.
    let leftovers: Vec<_> =
        tree(&out).into_iter().filter(|(p, _)| p.display().to_string().contains(".tmp-")).map(|(p, _)| p).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let resumed = run(&p, &[]);
    assert!(resumed["incremental"]["skipped"].as_u64().unwrap() >= 1);
    assert_same(&out, &tree(&reference_out), "by SIGTERM");
}

#[test]
fn watch_commits_each_drive_copied_in_once_and_ends_as_a_batch_run() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    std::fs::create_dir_all(&drives).unwrap();
    // The DBC the pipeline names lives beside the drives.
    std::fs::copy(fleet().join("dashflow_synth.dbc"), drives.join("dashflow_synth.dbc")).unwrap();
    let out = tmp.path().join("out");
    let p = pipeline(tmp.path(), &drives, &out, 5);
    let mut child = dashflow()
        .args(["--quiet", "watch"])
        .arg(&p)
        .args(["--workers", "2", "--marker", "DONE", "--poll-s", "0.2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let names = drive_dirs(fleet());
    for (k, name) in names.iter().enumerate() {
        // Copied in under its name, the marker last, as a copy tool would.
        copy_dir(&fleet().join(name), &drives.join(name));
        std::fs::write(drives.join(name).join("DONE"), "").unwrap();
        wait_for(&mut child, &format!("drive {name} committed"), || committed_entries(&out) == k + 1);
    }
    let pid = child.id().to_string();
    ok(Command::new("kill").args(["-INT", &pid]));
    let output = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{text}{}", String::from_utf8_lossy(&output.stderr));
    // Each drive was run once: every run's summary says how many it ran.
    let runs: Vec<&str> = text.lines().filter(|l| l.starts_with("drives:")).collect();
    let total: usize = runs
        .iter()
        .map(|l| l.split(" found: ").nth(1).and_then(|r| r.split(' ').next()).unwrap().parse::<usize>().unwrap())
        .sum();
    assert_eq!(total, names.len(), "{text}");
    // The marker files are inputs of their drives: the batch run reads the same folders.
    let batch_out = tmp.path().join("batch");
    std::fs::create_dir_all(tmp.path().join("b")).unwrap();
    run(&pipeline(&tmp.path().join("b"), &drives, &batch_out, 5), &[]);
    assert_same(&out, &tree(&batch_out), "never (watch)");
}

/// Generates a CAN-only drive of `minutes` into `fleet` as `name`.
fn can_drive(fleet: &Path, name: &str, minutes: f64, seed: u64) {
    let tmp = fleet.join(format!(".gen-{name}"));
    let cfg = dashflow::synth::SynthConfig { drives: 1, minutes, seed, video: None, ..Default::default() };
    let made = dashflow::synth::generate(&tmp, &cfg).unwrap();
    std::fs::rename(&made[0], fleet.join(name)).unwrap();
    if tmp.join("dashflow_synth.dbc").exists() && !fleet.join("dashflow_synth.dbc").exists() {
        std::fs::rename(tmp.join("dashflow_synth.dbc"), fleet.join("dashflow_synth.dbc")).unwrap();
    }
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// The split of each drive in a `split=S/drive=D` table.
fn splits_of(table: &Path) -> std::collections::BTreeMap<String, String> {
    let mut out = std::collections::BTreeMap::new();
    for s in std::fs::read_dir(table).unwrap().filter_map(|e| e.ok()) {
        let split = s.file_name().to_string_lossy().trim_start_matches("split=").to_string();
        for d in std::fs::read_dir(s.path()).unwrap().filter_map(|e| e.ok()) {
            out.insert(d.file_name().to_string_lossy().trim_start_matches("drive=").to_string(), split.clone());
        }
    }
    out
}

// `by: duration` balances the fleet's hours at validation, and adding drives can move others;
// the assignment was not in the fingerprint, so an incremental rerun kept old drives in their
// old split (and the output differed from a fresh run's).
#[test]
fn a_drive_whose_balanced_split_moved_is_redone() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    std::fs::create_dir_all(&fleet).unwrap();
    for (k, (name, minutes)) in [("a", 0.5), ("b", 1.0), ("c", 1.5), ("d", 0.5)].into_iter().enumerate() {
        can_drive(&fleet, name, minutes, 40 + k as u64);
    }
    let pipeline = |out: &Path| {
        let text = format!(
            "name: balanced\ndrives:\n  path: {f}\n  can: [\"can.csv\", \"can.log\"]\noutput:\n  path: {o}\nstages:\n  - id: read\n    type: can_read\n  - id: decode\n    type: can_decode\n    dbc: {f}/dashflow_synth.dbc\n    kinematics:\n      buses: [0]\n      speed_kmh: {{ message: SPEED, signal: SPEED }}\n      yaw_rate_dps: {{ message: KINEMATICS, signal: YAW_RATE }}\n      lead_distance_m: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE }}\n      lead_rel_speed_kmh: {{ message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }}\n      lead_present: {{ message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }}\n  - id: split\n    type: split\n    input: decode.kinematics\n    by: duration\n    fractions: {{ train: 0.5, validation: 0.5 }}\n  - id: sink\n    type: parquet_sink\n    input: split\n    table: kinematics\n    partition_by: split\n",
            f = fleet.display(),
            o = out.display()
        );
        write_pipeline(tmp.path(), &format!("{}.yaml", out.file_name().unwrap().to_string_lossy()), &text)
    };
    let out = tmp.path().join("incremental");
    run(&pipeline(&out), &[]);
    let before = splits_of(&out.join("kinematics"));
    can_drive(&fleet, "e", 3.0, 50);
    let s = run(&pipeline(&out), &[]);
    let after = splits_of(&out.join("kinematics"));
    let fresh = tmp.path().join("fresh");
    run(&pipeline(&fresh), &[]);
    let want = splits_of(&fresh.join("kinematics"));
    assert_eq!(after, want, "the incremental rerun's splits are not a fresh run's");
    let moved: Vec<&String> = before.iter().filter(|(d, sp)| want.get(*d) != Some(sp)).map(|(d, _)| d).collect();
    assert!(!moved.is_empty(), "no drive moved: the test shows nothing ({before:?} -> {want:?})");
    assert_eq!(s["incremental"]["run"]["configuration changed"], moved.len(), "{s:#}");
    let (a, b) = (tree(&out), tree(&fresh));
    assert_eq!(a.len(), b.len());
    for ((pa, ba), (_, bb)) in a.iter().zip(&b) {
        assert!(ba == bb, "{} differs from a fresh run's", pa.display());
    }
}

/// Whether process `pid` has `file` open.
fn has_open(pid: u32, file: &Path) -> bool {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .is_ok_and(|rd| rd.filter_map(|e| e.ok()).any(|e| std::fs::read_link(e.path()).is_ok_and(|l| l == file)))
}

// Inputs were hashed when the drive committed, not when they were read: a CAN log appended to
// after the run had read it was recorded in its final state, and every later run skipped the
// drive, whose output stayed without the appended frames.
#[test]
fn a_file_appended_to_while_the_run_reads_it_is_redone_and_recorded_as_read() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    copy_dir(fleet(), &drives);
    let out = tmp.path().join("out");
    let p = pipeline(tmp.path(), &drives, &out, 5);
    let log = can_log(&drives.join("drive_000")).canonicalize().unwrap();
    let original = std::fs::read(&log).unwrap();
    let mut child = dashflow()
        .args(["--quiet", "run"])
        .arg(&p)
        .args(["--workers", "1"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id();
    // The drive's labelled frames are being written: its CAN log was read to its end (align
    // labels frames only with all of the drive's kinematics), and the drive is not committed.
    wait_for(&mut child, "the drive's frames to be written", || {
        std::fs::read_dir(out.join("frames")).is_ok_and(|rd| {
            rd.filter_map(|e| e.ok()).any(|e| {
                let n = e.file_name().to_string_lossy().into_owned();
                n.starts_with(".drive=drive_000.tmp-")
            })
        })
    });
    assert!(!has_open(pid, &log), "the CAN log is still open");
    let entry = || std::fs::read_to_string(out.join("_manifest/drive=drive_000.json")).unwrap();
    let appended = {
        let last = String::from_utf8_lossy(&original).lines().last().unwrap().to_string();
        format!("{last}\n")
    };
    std::fs::OpenOptions::new().append(true).open(&log).unwrap().write_all(appended.as_bytes()).unwrap();
    assert!(entry().contains("\"state\": \"started\""), "the drive committed before the append: {}", entry());
    assert!(child.wait().unwrap().success());
    let e: serde_json::Value = serde_json::from_str(&entry()).unwrap();
    let rec = e["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| Path::new(f["path"].as_str().unwrap()).canonicalize().unwrap() == log)
        .unwrap();
    assert_eq!(rec["bytes"], original.len(), "{rec}");
    assert_eq!(rec["blake3"], blake3::hash(&original).to_hex().to_string(), "the hash of the bytes read");
    // The videos, hashed as GStreamer pulled their bytes (the index, then the data), are
    // recorded with the hash of the whole file.
    let mut videos = 0;
    for f in e["inputs"].as_array().unwrap() {
        let path = Path::new(f["path"].as_str().unwrap());
        if path.extension().is_some_and(|x| x == "mp4") {
            let bytes = std::fs::read(path).unwrap();
            assert_eq!(f["bytes"], bytes.len(), "{f}");
            assert_eq!(f["blake3"], blake3::hash(&bytes).to_hex().to_string(), "{f}");
            videos += 1;
        }
    }
    assert!(videos >= 2, "{e:#}");
    let again = run(&p, &[]);
    assert_eq!(ran(&again), serde_json::json!({"inputs changed": 1}), "{again:#}");
}

// Nothing stopped two runs on one output: the second's start-up cleanup deleted the first's
// temporary folders, and their manifest entries interleaved. Now one runs; one started beside
// it refuses (exit 3, naming the holder), one started with --wait queues behind it; the output
// equals a single run's.
#[test]
fn two_runs_on_one_output_one_runs_one_refuses_and_one_waits() {
    let tmp = tempfile::tempdir().unwrap();
    let reference_out = tmp.path().join("reference");
    run(&pipeline(tmp.path(), small_fleet(), &reference_out, 5), &[]);
    let dir = tmp.path().join("shared");
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out");
    let p = pipeline(&dir, small_fleet(), &out, 5);
    let mut first = spawn(&p, &[]);
    let lock = out.join(".dashflow.lock");
    wait_for(&mut first, "the first run to lock the output", || {
        std::fs::read_to_string(&lock).is_ok_and(|t| t.starts_with("pid "))
    });
    let refused = dashflow().args(["--quiet", "run"]).arg(&p).output().unwrap();
    let text = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(3), "{text}");
    assert!(text.contains(&format!("pid {}", first.id())), "{text}");
    let mut waiting = dashflow().args(["--quiet", "run"]).arg(&p).arg("--wait").stdout(Stdio::null()).spawn().unwrap();
    let o = first.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(waiting.wait().unwrap().success());
    // The queued run found every drive committed.
    let s = summary(&out);
    assert_eq!(s["incremental"]["skipped"], 3, "{s:#}");
    assert_same(&out, &tree(&reference_out), "never");
}
