//! Event rules end to end: the shipped default rule set (`pipelines/events.yaml`) over a
//! generated fleet with faults, checked against the generator's script by an independent
//! reader (`tests/py/check_events.py`); over a fleet of highway and urban drives, where the
//! first rule set (`pipelines/events_v1.yaml`) finds events on the manoeuvres that are none and
//! contradictory events at once, and the default one does not; the real RAV4 logs' stop, start
//! and lack of turns (`tests/py/check_rav4_events.py`); bad rules refused at validate time.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::{dashflow, ok, root, summary, tree, write_pipeline};

/// Ten generated 3-minute drives without video from two seeds, with faults (malformed CAN
/// lines, logger dropouts, each seed's last log cut by a power cut).
fn fleet(dir: &Path) -> PathBuf {
    let drives = dir.join("drives");
    for (seed, prefix) in [(5, "a"), (6, "b")] {
        let part = dir.join(format!("seed{seed}"));
        let cfg = dashflow::synth::SynthConfig {
            drives: 5,
            minutes: 3.0,
            seed,
            faults: true,
            video: None,
            ..Default::default()
        };
        dashflow::synth::generate(&part, &cfg).unwrap();
        std::fs::create_dir_all(&drives).unwrap();
        for e in std::fs::read_dir(&part).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let to = if p.is_dir() { drives.join(format!("{prefix}_{name}")) } else { drives.join(&name) };
            std::fs::rename(&p, &to).unwrap();
        }
    }
    drives
}

fn python(script: &str, args: &[&Path]) -> String {
    let mut cmd = Command::new("python3");
    cmd.arg(root().join("tests/py").join(script)).args(args);
    ok(&mut cmd)
}

#[test]
fn every_scripted_event_of_a_faulty_fleet_is_found_on_time_and_nothing_else() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = fleet(tmp.path());
    let run = |out: &Path, workers: &str| {
        ok(dashflow()
            .env("DASHFLOW_SYNTH", &drives)
            .env("DASHFLOW_OUT", out)
            .args(["run", "--workers", workers])
            .arg(root().join("pipelines/events.yaml")))
    };
    let out = tmp.path().join("out");
    let text = run(&out, "2");
    assert!(text.contains("event report in"), "{text}");
    assert!(text.contains("| stop |"), "{text}");
    let s = summary(&out);
    assert_eq!(s["drives"], 10, "{text}");
    assert!(s["events"]["events"]["left_turn"].as_i64().unwrap() > 5, "{s}");
    eprintln!("{}", python("check_events.py", &[&out, &drives]));
    // The same events from one worker.
    let one = tmp.path().join("one");
    run(&one, "1");
    for table in ["events", "event_matches", "event_spans"] {
        assert!(tree(&out.join(table)) == tree(&one.join(table)), "{table} differs between 1 and 2 workers");
    }
}

#[test]
fn on_highway_and_urban_drives_the_default_rules_find_every_event_and_none_on_the_negatives() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    let cfg = dashflow::synth::SynthConfig {
        drives: 12,
        minutes: 4.0,
        seed: 29,
        faults: true,
        video: None,
        script: dashflow::synth::Script::Mixed,
        ..Default::default()
    };
    dashflow::synth::generate(&drives, &cfg).unwrap();
    let run = |rules: &str| {
        let out = tmp.path().join(rules);
        ok(dashflow()
            .env("DASHFLOW_SYNTH", &drives)
            .env("DASHFLOW_OUT", &out)
            .arg("run")
            .arg(root().join(format!("pipelines/{rules}.yaml"))));
        out
    };
    let new = run("events");
    // Every scripted event on time, nothing on the 42 negatives, no exclusive overlap.
    let text = python("check_events.py", &[&new, &drives, Path::new("--negatives"), Path::new("40")]);
    assert!(text.contains("problems: 0 (spurious 0, on negatives 0 of 42, exclusive overlaps 0)"), "{text}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(new.join("event_matches/_report.json")).unwrap()).unwrap();
    for row in report["events"].as_array().unwrap() {
        assert_eq!((row["precision"].as_f64(), row["recall"].as_f64()), (Some(1.0), Some(1.0)), "{row}");
    }
    for row in report["negatives"].as_array().unwrap() {
        assert_eq!(row["with_an_event"], 0, "{row}");
    }
    // The first rule set: starts on the creeping, lane changes on the bends, both sides at once.
    let old = run("events_v1");
    let text = python("check_events.py", &[&old, &drives, Path::new("--allow-problems")]);
    let count = |what: &str| -> u64 {
        let at = text.find(what).unwrap_or_else(|| panic!("{what}: {text}")) + what.len();
        text[at..].split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    assert!(count("on negatives ") >= 20 && count("exclusive overlaps ") >= 5, "{text}");
    eprintln!("{text}");
    // The lead car's rules did not change: the same events, timed the same.
    let rows = |out: &Path| -> Vec<serde_json::Value> {
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("event_matches/_report.json")).unwrap()).unwrap();
        r["events"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["event"].as_str().unwrap().contains("lead") || e["event"] == "overtake")
            .cloned()
            .collect()
    };
    let lead = rows(&new);
    assert_eq!(lead.len(), 4, "{lead:?}");
    assert_eq!(lead, rows(&old));
}

#[test]
fn the_rav4_log_has_its_stop_and_start_and_no_turn() {
    let Some(data) = crate::common::shared_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    ok(dashflow()
        .env("DASHFLOW_DATA", &data)
        .env("DASHFLOW_OUT", &out)
        .arg("run")
        .arg(root().join("pipelines/rav4_events.yaml")));
    eprintln!("{}", python("check_rav4_events.py", &[&out, &data]));
}

#[test]
fn bad_rules_are_refused_with_the_rule_name_and_the_position_in_the_expression() {
    let tmp = tempfile::tempdir().unwrap();
    let drives = tmp.path().join("drives");
    dashflow::synth::generate(&drives, &dashflow::synth::SynthConfig { drives: 1, minutes: 0.2, ..Default::default() })
        .unwrap();
    let shipped = std::fs::read_to_string(root().join("pipelines/events.yaml")).unwrap();
    let validate = |from: &str, to: &str| {
        assert!(shipped.contains(from), "{from}");
        let p = write_pipeline(tmp.path(), "events.yaml", &shipped.replace(from, to));
        let out = dashflow().env("DASHFLOW_SYNTH", &drives).arg("validate").arg(&p).output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = validate("enter: speed_kmh < 1\n", "enter: speed_kmh < 1 AND yaw_rte_dps > 2\n");
    assert!(e.contains("rule `stop`, `enter`: unknown column `yaw_rte_dps`, did you mean `yaw_rate_dps`?"), "{e}");
    assert!(e.contains("(at column 19 of the expression)"), "{e}");
    // At the line and column of the expression in the pipeline file.
    let line = shipped[..shipped.find("enter: speed_kmh < 1\n").unwrap()].lines().count();
    assert!(e.contains(&format!("events.yaml:{line}:16: error: stage `events`: rule `stop`")), "{e}");
    let e = validate("exit: yaw_rate_dps >= -1\n", "exit: yaw_rate_dps >= \n");
    assert!(e.contains("rule `left_turn`, `exit`: cannot parse"), "{e}");
    let e = validate("peak: -accel_mps2\n", "peak: accel_mps2 < 0\n");
    assert!(e.contains("rule `hard_brake`, `peak`: `accel_mps2 < 0` is a boolean, where a number is needed"), "{e}");
    let e = validate("integral(yaw_rate_dps, 5)", "integrate(yaw_rate_dps, 5)");
    assert!(e.contains("derived signal `heading_5s_deg`: unknown function `integrate`"), "{e}");
    let e = validate("enter: lead_present AND lead_rel_speed_kmh > 9", "enter: lead_present + 1 > 9");
    assert!(
        e.contains("rule `lead_disappears`, `enter`: `lead_present` is a boolean, where a number is needed"),
        "{e}"
    );
}
