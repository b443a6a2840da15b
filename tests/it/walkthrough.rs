//! docs/WALKTHROUGH.md runs as written: every `sh` block after a `<!-- walkthrough -->` marker
//! (the setup block, which clones and builds, is the user's), in order, in one bash, on a fresh
//! folder `W`, with this build's `dashflow` first on the PATH; then what it wrote is checked.

use std::path::Path;
use std::process::Command;

use crate::common::root;

/// The shell blocks that follow `<!-- walkthrough -->` markers.
fn blocks(doc: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = doc;
    while let Some(i) = rest.find("<!-- walkthrough -->") {
        rest = &rest[i..];
        let start = rest.find("```sh\n").expect("a sh block after the marker") + 6;
        let end = rest[start..].find("```").expect("the block's end") + start;
        out.push(rest[start..end].to_string());
        rest = &rest[end..];
    }
    out
}

#[test]
fn the_walkthrough_runs_as_written() {
    let doc = std::fs::read_to_string(root().join("docs/WALKTHROUGH.md")).unwrap();
    let blocks = blocks(&doc);
    assert!(blocks.len() >= 6, "{blocks:?}");
    let tmp = tempfile::tempdir().unwrap();
    let w = tmp.path().join("walk");
    let bin = Path::new(env!("CARGO_BIN_EXE_dashflow")).parent().unwrap();
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    let script = format!("set -euxo pipefail\n{}", blocks.join("\n"));
    let out = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .current_dir(root())
        .env("PATH", path)
        .env("W", &w)
        .env_remove("DASHFLOW_SYNTH")
        .env_remove("DASHFLOW_OUT")
        .env_remove("DASHFLOW_MODELS")
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the walkthrough failed:\n{stdout}\n{stderr}");
    // What the prose says came out did.
    for part in ["drive drive_002", "can be salvaged", "no video for", "estimate: ", "sample: "] {
        assert!(stdout.contains(part), "{part} missing:\n{stdout}");
    }
    let inspected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(w.join("drive_002.json")).unwrap()).unwrap();
    assert_eq!(inspected["drives"][0]["drive"], "drive_002");
    for t in ["alignment", "clips", "coverage", "frames", "quarantine"] {
        assert!(w.join("dataset").join(t).is_dir(), "{t}");
    }
    let s = crate::common::summary(&w.join("dataset"));
    let reasons: Vec<&str> = s["issues"].as_array().unwrap().iter().map(|i| i["reason"].as_str().unwrap()).collect();
    for r in ["video_gap", "truncated_salvaged", "malformed_lines"] {
        assert!(reasons.contains(&r), "{r}: {reasons:?}");
    }
    for label in ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"] {
        assert!(w.join("plots").join(format!("{label}.png")).is_file(), "{label}");
    }
    assert!(std::fs::read_to_string(w.join("stats.md")).unwrap().contains("## speed_kmh (km/h)"));
    let report = std::fs::read_to_string(w.join("bench/metrics/_report.md")).unwrap();
    assert!(report.contains("| Score | baseline | gru | lstm | transformer |"), "{report}");
    assert!(stdout.contains("| Score | baseline | gru | lstm | transformer |"), "cat printed the report");
    let clips = std::fs::read_dir(w.join("bench_plots"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("clip_"));
    // Up to two clips (as many as have predictions).
    let n = clips.count();
    assert!((1..=2).contains(&n), "{n} clip figures");
}
