//! DBC constructs decoded as cantools decodes them: simple and extended multiplexing (values
//! and ranges, a cascaded switch, two switches in one message) and long names, on a DBC and
//! random payloads written for the purpose by `tests/py/dbc_constructs.py`, which also holds
//! dashflow's signals table against cantools 45 value for value.

use std::process::Command;

use crate::common::{dashflow, ok, root, write_pipeline};

#[test]
fn extended_multiplexing_and_long_names_decode_as_cantools_does() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let script = root().join("tests/py/dbc_constructs.py");
    ok(Command::new("python3").arg(&script).arg("make").arg(dir));
    let pipeline = format!(
        "name: constructs\ndrives:\n  path: {d}\n  can: [\"*.csv\"]\noutput:\n  path: {d}/out\nstages:\n  - id: read\n    type: can_read\n  - id: decode\n    type: can_decode\n    dbc: {d}/constructs.dbc\n    choices: true\n  - id: sink\n    type: parquet_sink\n    input: decode.signals\n    table: can_signals\n",
        d = dir.display()
    );
    let p = write_pipeline(dir, "constructs.yaml", &pipeline);
    let text = ok(dashflow().arg("run").arg(&p));
    assert!(!text.contains("SG_MUL_VAL_"), "no construct left undecoded: {text}");
    let report = ok(Command::new("python3").arg(&script).arg("check").arg(dir).arg(dir.join("out")));
    assert!(report.contains("every value equals cantools'"), "{report}");
    eprintln!("{report}");
}
