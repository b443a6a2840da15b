//! Helpers shared by the integration tests.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The crate root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `../shared/data`, or `None` (with a note) when this checkout has no shared folder. CI always
/// has it: with `CI` set, a missing folder fails the test instead of skipping it.
pub fn shared_data() -> Option<PathBuf> {
    let p = std::env::var_os("DASHFLOW_DATA").map(PathBuf::from).unwrap_or_else(|| root().join("../shared/data"));
    let missing = format!("the shared data folder {} (set DASHFLOW_DATA)", p.display());
    required(p.join("can").is_dir(), &missing).then_some(p)
}

/// Whether a test may go on: `present`; else, under CI (which always has what the tests
/// need), a failure naming what is `missing`; elsewhere `false`, with a note that it skips.
pub fn required(present: bool, missing: &str) -> bool {
    if !present && std::env::var_os("CI").is_some() {
        panic!("CI is set but {missing} is missing");
    }
    if !present {
        eprintln!("skipping: no {missing}");
    }
    present
}

/// The `dashflow` binary built for these tests.
pub fn dashflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dashflow"))
}

/// Runs a command, panicking with its output if it fails.
pub fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{cmd:?} failed ({}):\n{text}", out.status);
    text
}

/// Runs `dashflow run ...` that must complete with some drives failed or quarantined whole
/// (exit status 1), panicking with its output otherwise; returns the output.
pub fn drives_failed(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(1), "{cmd:?}: expected exit status 1 (drives failed):\n{text}");
    text
}

/// Every file under `dir` (relative path, bytes), sorted, skipping the run summary and the
/// manifest (whose entries carry the time they were written).
pub fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                if p.file_name().unwrap() != "_manifest" {
                    walk(base, &p, out);
                }
            } else if p.file_name().unwrap() != "_dashflow_summary.json" {
                out.push((p.strip_prefix(base).unwrap().to_path_buf(), std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// A local TCP port free now (for a host file of processes on this host).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Writes a pipeline file into `dir` and returns its path.
pub fn write_pipeline(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// The run summary a run wrote into `out` (`_dashflow_summary.json`).
pub fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("_dashflow_summary.json")).unwrap()).unwrap()
}
