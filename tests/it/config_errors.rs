//! `dashflow validate` on broken pipeline files, held against snapshot files: every problem is
//! listed with file:line:column and the stage id. `DASHFLOW_BLESS=1` rewrites the snapshots.

use std::path::Path;

use crate::common::{dashflow, root};

fn snapshot(name: &str) {
    let rel = Path::new("tests/config_errors").join(format!("{name}.yaml"));
    let out = dashflow().current_dir(root()).arg("validate").arg(&rel).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{name}: exit status");
    let got = String::from_utf8(out.stderr).unwrap();
    let snap = root().join("tests/config_errors").join(format!("{name}.expected"));
    if std::env::var_os("DASHFLOW_BLESS").is_some() {
        std::fs::write(&snap, &got).unwrap();
    }
    let want = std::fs::read_to_string(&snap).unwrap_or_default();
    assert_eq!(got, want, "{name}: validate output differs from {}", snap.display());
}

macro_rules! snapshots {
    ($($name:ident),* $(,)?) => {$(
        #[test]
        fn $name() { snapshot(stringify!($name)); }
    )*};
}

snapshots!(
    misspelt_key,
    unknown_stage_type,
    missing_dbc,
    duplicate_stage_id,
    bad_drives_path,
    bad_input_reference,
    unknown_signal,
    yaml_syntax,
    unset_variable,
    several_problems,
    wrong_dbc,
    output_in_object_storage,
);

#[test]
fn shipped_pipelines_validate() {
    for e in std::fs::read_dir(root().join("pipelines")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "yaml") {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            // These read the shared data folder; validate them only where that exists.
            if ["rav4_can.yaml", "highway_video.yaml", "rav4_events.yaml"].contains(&name.as_str())
                && crate::common::shared_data().is_none()
            {
                continue;
            }
            let mut cmd = dashflow();
            // synth_drives.yaml reads drives made by `dashflow synth`: make a small one.
            let tmp = tempfile::tempdir().unwrap();
            if [
                "synth_drives.yaml",
                "dataset.yaml",
                "bench.yaml",
                "bench_trained.yaml",
                "events.yaml",
                "events_v1.yaml",
            ]
            .contains(&name.as_str())
            {
                let drives = tmp.path().join("drives");
                let video = dashflow::synth::VideoSpec { width: 160, height: 96, fps: 10, file_seconds: 5 };
                let cfg =
                    dashflow::synth::SynthConfig { drives: 1, minutes: 0.2, video: Some(video), ..Default::default() };
                dashflow::synth::generate(&drives, &cfg).unwrap();
                cmd.env("DASHFLOW_SYNTH", &drives).env("DASHFLOW_OUT", tmp.path().join("out"));
                // bench.yaml opens its models (scripts/models/make_models.py's) when it is validated.
                cmd.env("DASHFLOW_MODELS", crate::infer::models());
                // bench_trained.yaml opens trained models: the reference models and the
                // two-frame stand-ins have their contracts.
                cmd.env("DASHFLOW_FRAME_MODELS", crate::infer::models());
            }
            let out = cmd.arg("validate").arg(&p).output().unwrap();
            assert!(out.status.success(), "{}: {}", p.display(), String::from_utf8_lossy(&out.stderr));
            if name == "synth_drives.yaml" {
                // And it runs: kinematics and frames of the generated drive.
                let mut run = dashflow();
                run.env("DASHFLOW_SYNTH", tmp.path().join("drives")).env("DASHFLOW_OUT", tmp.path().join("out"));
                crate::common::ok(run.arg("run").arg(&p));
                let summary = crate::common::summary(&tmp.path().join("out"));
                assert!(summary["rows"]["kinematics"].as_u64().unwrap() > 100, "{summary}");
                // 12 s at 10 fps from the first whole second of the camera clock: 11 or 12 s of
                // frames at 5 fps.
                let frames = summary["rows"]["video_frames"].as_u64().unwrap();
                assert!((55..=60).contains(&frames), "{summary}");
            }
        }
    }
}

#[test]
fn schema_contracts_match_the_code() {
    for kind in dashflow::domain::schema::TableKind::contracted() {
        let t = kind.name();
        let want = dashflow::domain::schema::contract_json(kind, &kind.contract().unwrap());
        let file = std::fs::read_to_string(root().join(format!("schemas/{t}.json"))).unwrap();
        assert_eq!(file, want, "schemas/{t}.json is out of date (dashflow schema {t})");
    }
}
