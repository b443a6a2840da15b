//! Whole runs of the binary: the demo, read back by pyarrow; independence from the number of
//! workers and processes; bad input quarantined while the rest is committed; reruns.

use std::path::Path;

use crate::common::{dashflow, ok, root, shared_data, summary, tree, write_pipeline};

fn demo_pipeline(dir: &Path) -> std::path::PathBuf {
    demo_pipeline_over(dir, &root().join("pipelines/demo/drives"))
}

/// The demo pipeline, written into `dir`, reading the drives in `drives`.
fn demo_pipeline_over(dir: &Path, drives: &Path) -> std::path::PathBuf {
    let demo = root().join("pipelines/demo");
    let text = std::fs::read_to_string(root().join("pipelines/demo.yaml"))
        .unwrap()
        .replace("path: demo/drives", &format!("path: {}", drives.display()))
        .replace("dbc: demo/dashflow_demo.dbc", &format!("dbc: {}", demo.join("dashflow_demo.dbc").display()));
    write_pipeline(dir, "demo.yaml", &text)
}

fn pyarrow_check(out: &Path) -> String {
    ok(std::process::Command::new("python3")
        .arg(root().join("tests/py/check_dataset.py"))
        .arg(out)
        .arg(root().join("schemas")))
}

#[test]
fn demo_reads_back_in_pyarrow_with_contract_schemas() {
    let tmp = tempfile::tempdir().unwrap();
    let p = demo_pipeline(tmp.path());
    let out = tmp.path().join("out");
    let text = ok(dashflow().arg("run").arg(&p).args(["--workers", "2"]).env("DASHFLOW_OUT", &out));
    assert!(text.contains("drives:      3"), "{text}");
    let s = summary(&out);
    assert_eq!(s["rows"]["kinematics"], 11700, "{s}");
    assert_eq!(s["bad_lines"], 4);
    let checked = pyarrow_check(&out);
    for t in ["can_signals", "kinematics", "quarantine"] {
        assert!(checked.contains(&format!("{t}: ")), "{checked}");
    }
}

#[test]
fn bad_input_is_quarantined_and_the_rest_committed() {
    let tmp = tempfile::tempdir().unwrap();
    let p = demo_pipeline(tmp.path());
    let out = tmp.path().join("out");
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    let issues = summary(&out)["issues"].as_array().unwrap().clone();
    let reasons: Vec<(&str, &str)> =
        issues.iter().map(|i| (i["drive"].as_str().unwrap(), i["reason"].as_str().unwrap())).collect();
    assert_eq!(reasons, vec![("drive_c", "malformed_lines"), ("drive_c", "not_a_can_log")]);
    let malformed = &issues[0];
    assert_eq!(malformed["bad_lines"], 4);
    assert_eq!(
        malformed["message"],
        "4 malformed lines skipped (line 13: non-hex payload, line 24: wrong column count, line 35: unparsable time, line 46: payload longer than its length field)"
    );
    // drive_c's good lines are still decoded and committed, as are the other drives.
    for d in ["drive_a", "drive_b", "drive_c"] {
        assert!(out.join(format!("kinematics/drive={d}/part-00000.parquet")).is_file(), "{d}");
    }
    assert!(out.join("quarantine/drive=drive_c/part-00000.parquet").is_file());
    // No temporary folders are left behind.
    let leftovers: Vec<_> = tree(&out).into_iter().filter(|(p, _)| p.to_string_lossy().contains(".tmp-")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn output_does_not_depend_on_workers_or_processes() {
    let tmp = tempfile::tempdir().unwrap();
    let p = demo_pipeline(tmp.path());
    let run = |name: &str, workers: &str| {
        let out = tmp.path().join(name);
        ok(dashflow().arg("run").arg(&p).args(["--workers", workers]).env("DASHFLOW_OUT", &out));
        tree(&out)
    };
    let one = run("w1", "1");
    let two = run("w2", "2");
    // Two processes of one worker each, talking over loopback.
    let out = tmp.path().join("p2");
    let hosts = tmp.path().join("hosts");
    std::fs::write(
        &hosts,
        format!("127.0.0.1:{}\n127.0.0.1:{}\n", crate::common::free_port(), crate::common::free_port()),
    )
    .unwrap();
    let spawn = |i: &str| {
        dashflow()
            .arg("run")
            .arg(&p)
            .args(["--workers", "1", "--processes", "2", "--process", i, "--hostfile"])
            .arg(&hosts)
            .env("DASHFLOW_OUT", &out)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn("0"), spawn("1"));
    for c in [a, b] {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // The summary counts every process's drives, not process 0's only.
    let s = summary(&out);
    assert_eq!(s["incremental"]["committed"], 3, "{s:#}");
    assert_eq!(s["incremental"]["left"], serde_json::json!([]), "{s:#}");
    let procs = tree(&out);
    assert!(one.len() >= 7, "{:?}", one.iter().map(|f| &f.0).collect::<Vec<_>>());
    // Byte-identical files, not just equal tables.
    assert!(one == two, "1 vs 2 workers differ");
    assert!(one == procs, "1 worker vs 2 processes differ");
}

#[test]
fn rerun_replaces_a_drive_atomically() {
    let tmp = tempfile::tempdir().unwrap();
    let p = demo_pipeline(tmp.path());
    let out = tmp.path().join("out");
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    let first = tree(&out);
    // A stale extra part from an older run must not survive the rerun.
    std::fs::write(out.join("kinematics/drive=drive_a/part-00009.parquet"), b"stale").unwrap();
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    assert!(first == tree(&out));
}

/// A drive that gives no rows for a table on a rerun (its log became unreadable) loses that
/// table's old partition instead of keeping rows from the earlier run.
#[test]
fn rerun_removes_a_partition_that_no_longer_has_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let d = drives.join("drive_x");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::copy(root().join("pipelines/demo/drives/drive_a/can.csv"), d.join("can.csv")).unwrap();
    let p = demo_pipeline_over(tmp.path(), &drives);
    let out = tmp.path().join("out");
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    for t in ["kinematics", "can_signals"] {
        assert!(out.join(t).join("drive=drive_x").is_dir(), "{t}");
    }
    std::fs::write(d.join("can.csv"), "this is no longer a CAN log\n".repeat(10)).unwrap();
    // Nothing of the drive but quarantine rows: exit status 1.
    let status = dashflow().arg("--quiet").arg("run").arg(&p).env("DASHFLOW_OUT", &out).status().unwrap();
    assert_eq!(status.code(), Some(1));
    for t in ["kinematics", "can_signals"] {
        assert!(!out.join(t).join("drive=drive_x").exists(), "{t}: the old partition is still there");
    }
    assert!(out.join("quarantine/drive=drive_x").is_dir());
}

#[test]
fn shipped_rav4_pipeline_runs_on_the_real_logs() {
    let Some(data) = shared_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let text = ok(dashflow()
        .arg("run")
        .arg(root().join("pipelines/rav4_can.yaml"))
        .env("DASHFLOW_DATA", &data)
        .env("DASHFLOW_OUT", &out));
    assert!(text.contains("drives:      2"), "{text}");
    let s = summary(&out);
    // cantools decodes 206448 + 127350 values from these logs (../shared/data/reference).
    assert_eq!(s["rows"]["can_signals"], 206_448 + 127_350, "{s}");
    // The DBC's warnings reach the summary and its JSON.
    assert!(text.contains("warning: ") && text.contains("VAL_ 295 GEAR"), "{text}");
    let warnings = s["warnings"].as_array().unwrap();
    assert!(warnings.iter().any(|w| w.as_str().unwrap().contains("VAL_ 295 GEAR")), "{s}");
    pyarrow_check(&out);
}

/// The 252 sentinel: `lead_present = false` with null distance and relative speed; a lead car
/// gives both values, relative speed converted from m/s to km/h.
#[test]
fn no_lead_sentinel_gives_nulls_and_lead_values_are_converted() {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::Float64Type;
    let tmp = tempfile::tempdir().unwrap();
    let p = demo_pipeline(tmp.path());
    let out = tmp.path().join("out");
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    let file = std::fs::File::open(out.join("kinematics/drive=drive_a/part-00000.parquet")).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let (mut with_lead, mut without) = (0, 0);
    for b in reader {
        let b = b.unwrap();
        let present = b.column_by_name("lead_present").unwrap().as_boolean();
        let dist = b.column_by_name("lead_distance_m").unwrap().as_primitive::<Float64Type>();
        let rel = b.column_by_name("lead_rel_speed_kmh").unwrap().as_primitive::<Float64Type>();
        for i in 0..b.num_rows() {
            if present.is_null(i) {
                // Rows of other messages carry no lead columns.
                assert!(dist.is_null(i) && rel.is_null(i));
            } else if present.value(i) {
                with_lead += 1;
                assert!((0.0..=60.0).contains(&dist.value(i)), "{}", dist.value(i));
                // scripts/demo/make_demo_drives.py closes in at 1.6 m/s; REL_SPEED's step is 0.01785 m/s.
                assert!((rel.value(i) + 1.6 * 3.6).abs() <= 0.01785 * 3.6, "{}", rel.value(i));
            } else {
                without += 1;
                assert!(dist.is_null(i) && rel.is_null(i), "row {i}: no lead car but values");
            }
        }
    }
    // 10 Hz DSU_CRUISE over 40 s, a lead car from 8 s to 32 s.
    assert!((235..=245).contains(&with_lead), "{with_lead}");
    assert!((155..=165).contains(&without), "{without}");
}

/// A drive quarantined on one run and clean on the next kept its old quarantine rows: every
/// drive commits its quarantine partition, empty or not.
#[test]
fn a_drive_clean_on_a_rerun_loses_its_old_quarantine_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let d = drives.join("drive_x");
    std::fs::create_dir_all(&d).unwrap();
    let good = std::fs::read_to_string(root().join("pipelines/demo/drives/drive_a/can.csv")).unwrap();
    std::fs::write(d.join("can.csv"), format!("{good}not,a,line\n1.0,x,y\n")).unwrap();
    let p = demo_pipeline_over(tmp.path(), &drives);
    let out = tmp.path().join("out");
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    assert!(out.join("quarantine/drive=drive_x").is_dir());
    std::fs::write(d.join("can.csv"), good).unwrap();
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    assert!(!out.join("quarantine/drive=drive_x").exists(), "stale quarantine rows survived the rerun");
    assert!(out.join("kinematics/drive=drive_x").is_dir());
}

/// A crash between the steps of a commit left `.drive=X.old-PID` (and temporary folders)
/// behind for good; the next run removes them before writing.
#[test]
fn leftovers_of_an_interrupted_run_are_removed() {
    let tmp = tempfile::tempdir().unwrap();
    let p = demo_pipeline(tmp.path());
    let out = tmp.path().join("out");
    for left in ["kinematics/.drive=drive_a.old-4242", "can_signals/.drive=drive_b.tmp-4242"] {
        std::fs::create_dir_all(out.join(left)).unwrap();
        std::fs::write(out.join(left).join("part-00000.parquet"), b"half written").unwrap();
    }
    ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    let hidden: Vec<_> = tree(&out).into_iter().filter(|(p, _)| p.to_string_lossy().contains("/.drive=")).collect();
    assert!(hidden.is_empty(), "{:?}", hidden.iter().map(|h| &h.0).collect::<Vec<_>>());
}

/// With `layout: files`, `a.csv` and `a.log` were two drives named `a` that overwrote each
/// other's partition; files with one stem are now one drive, read whole.
#[test]
fn files_with_one_stem_are_one_drive_in_the_files_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("loose");
    std::fs::create_dir_all(&drives).unwrap();
    let demo = root().join("pipelines/demo/drives");
    std::fs::copy(demo.join("drive_a/can.csv"), drives.join("trip.csv")).unwrap();
    std::fs::copy(demo.join("drive_b/can.log"), drives.join("trip.log")).unwrap();
    let text = std::fs::read_to_string(demo_pipeline_over(tmp.path(), &drives)).unwrap();
    let p = write_pipeline(tmp.path(), "files.yaml", &text.replace("  can: [", "  layout: files\n  can: ["));
    let out = tmp.path().join("out");
    let one = ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    assert!(one.contains("drives:      1"), "{one}");
    let s = summary(&out);
    assert_eq!(s["can_logs"], 2, "{s}");
    // Both logs' rows are in the one partition: as many as the two logs give as two drives.
    let sep = tmp.path().join("sep");
    for (d, f) in [("drive_a", "can.csv"), ("drive_b", "can.log")] {
        std::fs::create_dir_all(sep.join(d)).unwrap();
        std::fs::copy(demo.join(d).join(f), sep.join(d).join(f)).unwrap();
    }
    let sep_out = tmp.path().join("sep_out");
    ok(dashflow().arg("run").arg(demo_pipeline_over(tmp.path(), &sep)).env("DASHFLOW_OUT", &sep_out));
    let two = summary(&sep_out)["rows"]["kinematics"].as_i64().unwrap();
    assert_eq!(s["rows"]["kinematics"].as_i64().unwrap(), two, "{s}");
    assert!(out.join("kinematics/drive=trip").is_dir());
}

/// The exit status of `dashflow run`, as the README documents it: 0 when every drive was
/// committed (quarantine rows of single files included), 1 when some drive was not committed
/// or was quarantined whole, 2 for an invalid pipeline. It was 0 in every case but the last.
#[test]
fn run_exit_statuses_say_whether_every_drive_was_committed() {
    let tmp = tempfile::tempdir().unwrap();
    let status = |p: &Path, out: &Path| {
        let o = dashflow().args(["--quiet", "run"]).arg(p).env("DASHFLOW_OUT", out).output().unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr))
    };
    // All committed: drive_c's bad lines and non-CAN file are quarantined, its good lines kept.
    let (code, text) = status(&demo_pipeline(tmp.path()), &tmp.path().join("all"));
    assert_eq!(code, Some(0), "{text}");
    // A drive whose only file is no CAN log: nothing but quarantine rows.
    let drives = tmp.path().join("drives");
    for (d, text) in [("good", None), ("junk", Some("this is not a CAN log\n\u{0}\u{1}\n"))] {
        std::fs::create_dir_all(drives.join(d)).unwrap();
        let good = std::fs::read_to_string(root().join("pipelines/demo/drives/drive_a/can.csv")).unwrap();
        std::fs::write(drives.join(d).join("can.csv"), text.map_or(good, String::from)).unwrap();
    }
    let dir = tmp.path().join("q");
    std::fs::create_dir_all(&dir).unwrap();
    let p = demo_pipeline_over(&dir, &drives);
    let out = tmp.path().join("quarantined");
    let (code, text) = status(&p, &out);
    assert_eq!(code, Some(1), "{text}");
    assert!(text.contains("1 drives quarantined whole") && text.contains("junk"), "{text}");
    assert_eq!(summary(&out)["incremental"]["quarantined"], serde_json::json!(["junk"]));
    // A drive a table cannot commit (a file stands where its partition goes): the others
    // are committed, it is left for a rerun.
    std::fs::remove_dir_all(drives.join("junk")).unwrap();
    std::fs::create_dir_all(drives.join("other")).unwrap();
    std::fs::copy(drives.join("good/can.csv"), drives.join("other/can.csv")).unwrap();
    let out = tmp.path().join("failed");
    std::fs::create_dir_all(out.join("kinematics")).unwrap();
    std::fs::write(out.join("kinematics/drive=other"), "in the way").unwrap();
    let (code, text) = status(&p, &out);
    assert_eq!(code, Some(1), "{text}");
    let s = summary(&out);
    assert_eq!(s["incremental"]["left"], serde_json::json!(["other"]), "{s:#}");
    assert_eq!(s["incremental"]["committed"], 1, "{s:#}");
    // Invalid pipeline.
    let bad = write_pipeline(tmp.path(), "bad.yaml", "name: x\nstages: [\n");
    assert_eq!(status(&bad, &tmp.path().join("none")).0, Some(2));
}

// Statistic keys were strings: a table named `videos` made `files/videos`, the key of
// `video_decode`'s file count, so a CAN-only run reported video files it never read.
#[test]
fn a_table_named_like_a_counter_does_not_add_into_it() {
    let tmp = tempfile::tempdir().unwrap();
    let text =
        std::fs::read_to_string(demo_pipeline(tmp.path())).unwrap().replace("table: kinematics", "table: videos");
    let p = write_pipeline(tmp.path(), "videos.yaml", &text);
    let out = tmp.path().join("out");
    let shown = ok(dashflow().arg("run").arg(&p).env("DASHFLOW_OUT", &out));
    assert!(!shown.contains("\nvideo: "), "{shown}");
    let s = summary(&out);
    assert!(s.get("video_files").is_none(), "no video stage, no video count: {s:#}");
    assert_eq!(s["rows"]["videos"], 11700, "{s:#}");
    assert_eq!(s["files"]["videos"], 3, "{s:#}");
}

// Production code carried a test hook: an environment variable that made the process sleep
// forever after a commit. Tests reach the same points from outside (what is on disk, /proc).
#[test]
fn production_code_has_no_test_hooks() {
    fn walk(dir: &Path, found: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()) {
            if e.is_dir() {
                walk(&e, found);
            } else if e.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&e).unwrap();
                for (i, line) in text.lines().enumerate() {
                    if line.contains("DASHFLOW_TEST") {
                        found.push(format!("{}:{}: {}", e.display(), i + 1, line.trim()));
                    }
                }
            }
        }
    }
    let mut found = Vec::new();
    walk(&root().join("src"), &mut found);
    assert!(found.is_empty(), "{found:#?}");
}
