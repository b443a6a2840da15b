//! Event rules end to end: the shipped default rule set (`pipelines/events.yaml`) over a
//! generated fleet with faults, checked against the generator's script by an independent
//! reader (`tests/py/check_events.py`); the real RAV4 logs' stop, start and lack of turns
//! (`tests/py/check_rav4_events.py`); bad rules refused at validate time.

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
