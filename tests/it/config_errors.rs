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
);

#[test]
fn shipped_pipelines_validate() {
    for e in std::fs::read_dir(root().join("pipelines")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "yaml") {
            // rav4_can.yaml reads the shared data folder; validate it only where that exists.
            if p.file_name().unwrap() == "rav4_can.yaml" && crate::common::shared_data().is_none() {
                continue;
            }
            let out = dashflow().arg("validate").arg(&p).output().unwrap();
            assert!(out.status.success(), "{}: {}", p.display(), String::from_utf8_lossy(&out.stderr));
        }
    }
}

#[test]
fn schema_contracts_match_the_code() {
    for t in dashflow::schema::TABLES {
        let want = dashflow::schema::contract_json(t, &dashflow::schema::table_schema(t).unwrap());
        let file = std::fs::read_to_string(root().join(format!("schemas/{t}.json"))).unwrap();
        assert_eq!(file, want, "schemas/{t}.json is out of date (dashflow schema {t})");
    }
}
