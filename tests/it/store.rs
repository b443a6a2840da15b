//! Fleets in object storage: generated drives uploaded to a local S3 server (moto's standalone
//! server behind a proxy that counts bytes and injects faults, `tests/py/s3_server.py`), read
//! from it by `drives.path: s3://...`, against the same drives read from a local folder.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use crate::common::{dashflow, ok, required, root, summary, tree, write_pipeline};

/// The local S3 server, stopped when dropped.
struct S3 {
    child: Child,
    port: u16,
    /// The address it listens on.
    host: String,
}

impl S3 {
    /// Starts the server with `faults` (JSON, see `s3_server.py`); `None` (or a failure under
    /// CI) without moto.
    fn start(dir: &Path, faults: &str) -> Option<S3> {
        S3::start_on(dir, faults, "127.0.0.1")
    }

    /// [`S3::start`], listening on `host`.
    fn start_on(dir: &Path, faults: &str, host: &str) -> Option<S3> {
        let has_moto =
            Command::new("python3").args(["-c", "import moto.server, boto3"]).status().is_ok_and(|s| s.success());
        if !required(has_moto, "Python moto[server] (scripts/setup.sh installs it)") {
            return None;
        }
        let faults_file = dir.join("faults.json");
        std::fs::write(&faults_file, faults).unwrap();
        let mut child = Command::new("python3")
            .arg(root().join("tests/py/s3_server.py"))
            .arg("--faults")
            .arg(&faults_file)
            .args(["--host", host])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("python3");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let port = line.split_whitespace().nth(1).unwrap_or_else(|| panic!("s3_server.py said {line:?}"));
        let port = port.parse().unwrap();
        Some(S3 { child, port, host: host.to_string() })
    }

    /// The environment a run against this server needs, as the AWS tools read it.
    fn env<'c>(&self, cmd: &'c mut Command) -> &'c mut Command {
        cmd.env("AWS_ENDPOINT_URL", self.endpoint())
            .env("AWS_ACCESS_KEY_ID", "test")
            .env("AWS_SECRET_ACCESS_KEY", "test")
            .env("AWS_DEFAULT_REGION", "us-east-1")
    }

    fn endpoint(&self) -> String {
        format!("http://{}:{}", self.host, self.port)
    }

    /// Uploads every file under `dir` to `s3://bucket/prefix/...` (boto3; multipart above
    /// 8 MiB), making the bucket.
    fn upload(&self, dir: &Path, bucket: &str, prefix: &str) {
        let script = r#"
import boto3, os, sys
from boto3.s3.transfer import TransferConfig
endpoint, bucket, prefix, root = sys.argv[1:5]
s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key="test", region_name="us-east-1")
s3.create_bucket(Bucket=bucket)
config = TransferConfig(multipart_threshold=8 << 20, multipart_chunksize=8 << 20)
for d, _, files in os.walk(root):
    for f in files:
        p = os.path.join(d, f)
        s3.upload_file(p, bucket, prefix + "/" + os.path.relpath(p, root), Config=config)
"#;
        let endpoint = self.endpoint();
        ok(Command::new("python3").args(["-c", script, &endpoint, bucket, prefix]).arg(dir));
    }

    /// Makes an empty bucket (boto3).
    fn make_bucket(&self, bucket: &str) {
        let script = r#"
import boto3, sys
endpoint, bucket = sys.argv[1:3]
boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key="test", region_name="us-east-1").create_bucket(Bucket=bucket)
"#;
        ok(Command::new("python3").args(["-c", script, &self.endpoint(), bucket]));
    }

    /// An object's bytes, as text (boto3).
    fn get(&self, bucket: &str, key: &str) -> String {
        let script = r#"
import boto3, sys
endpoint, bucket, key = sys.argv[1:4]
s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key="test", region_name="us-east-1")
sys.stdout.write(s3.get_object(Bucket=bucket, Key=key)["Body"].read().decode())
"#;
        ok(Command::new("python3").args(["-c", script, &self.endpoint(), bucket, key]))
    }

    /// A request to the proxy itself; the body of its answer.
    fn ask(&self, method: &str, path: &str, body: &str) -> String {
        let mut s = std::net::TcpStream::connect((self.host.as_str(), self.port)).unwrap();
        let head = format!(
            "{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
            body.len()
        );
        s.write_all((head + body).as_bytes()).unwrap();
        let mut text = String::new();
        std::io::Read::read_to_string(&mut s, &mut text).unwrap();
        text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default()
    }

    /// What the proxy served: per object key (`/bucket/key`), GETs and bytes.
    fn served(&self) -> serde_json::Value {
        serde_json::from_str(&self.ask("GET", "/__stats", "")).unwrap()
    }

    /// Replaces the faults the proxy injects.
    fn faults(&self, faults: &str) {
        self.ask("PUT", "/__faults", faults);
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Generated drives with video (an MP4 each, its index at the end of the file) and CAN logs.
fn fleet(dir: &Path) -> PathBuf {
    let fleet = dir.join("fleet");
    ok(dashflow()
        .arg("synth")
        .arg(&fleet)
        .args(["--drives", "3", "--minutes", "0.5", "--seed", "31"])
        .args(["--width", "320", "--height", "180"]));
    fleet
}

/// The shipped `synth_drives` pipeline over `drives`, into `out`.
fn pipeline(dir: &Path, name: &str, drives: &str, dbc: &Path, out: &Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join("pipelines/synth_drives.yaml"))
        .unwrap()
        .replace("${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc", &dbc.display().to_string())
        .replace("${DASHFLOW_SYNTH:-../out/synth}", drives)
        .replace("${DASHFLOW_OUT:-../out/synth_dataset}", &out.display().to_string());
    write_pipeline(dir, name, &text)
}

/// A server with `faults`, a generated fleet uploaded to it and run from its local folder, and
/// the same pipeline over `s3://`.
struct Setup {
    s3: S3,
    fleet: PathBuf,
    local_out: PathBuf,
    s3_out: PathBuf,
    /// The pipeline over `s3://fleet/drives/`, into `s3_out`.
    remote: PathBuf,
}

fn setup(dir: &Path, faults: &str) -> Option<Setup> {
    let s3 = S3::start(dir, faults)?;
    let fleet = fleet(dir);
    s3.upload(&fleet, "fleet", "drives");
    let dbc = fleet.join("dashflow_synth.dbc");
    let (local_out, s3_out) = (dir.join("local"), dir.join("s3"));
    let local = pipeline(dir, "local.yaml", &fleet.display().to_string(), &dbc, &local_out);
    let remote = pipeline(dir, "s3.yaml", "s3://fleet/drives/", &dbc, &s3_out);
    ok(dashflow().arg("run").arg(&local));
    Some(Setup { s3, fleet, local_out, s3_out, remote })
}

#[test]
fn a_fleet_in_object_storage_gives_what_the_same_fleet_on_disk_gives() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(Setup { s3, fleet, local_out, s3_out, remote }) = setup(tmp.path(), "[]") else { return };
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    assert!(text.contains("drives:      3 found: 3 run"), "{text}");
    // Row for row, byte for byte.
    let (a, b) = (tree(&local_out), tree(&s3_out));
    assert_eq!(a.iter().map(|f| &f.0).collect::<Vec<_>>(), b.iter().map(|f| &f.0).collect::<Vec<_>>());
    for ((path, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{} differs", path.display());
    }
    assert!(a.iter().any(|(p, _)| p.starts_with("video_frames")), "{:?}", a.iter().map(|f| &f.0).collect::<Vec<_>>());
    // Every byte of each MP4 (its index at the end) was read once: the drive is copied whole.
    let served = s3.served();
    for entry in std::fs::read_dir(&fleet).unwrap() {
        let d = entry.unwrap().path();
        for f in std::fs::read_dir(&d).into_iter().flatten() {
            let f = f.unwrap().path();
            if f.extension().is_some_and(|e| e == "mp4") {
                let key = format!(
                    "/fleet/drives/{}/{}",
                    d.file_name().unwrap().to_string_lossy(),
                    f.file_name().unwrap().to_string_lossy()
                );
                let size = f.metadata().unwrap().len();
                eprintln!("{key}: {} of {size} bytes read", served[&key]["bytes"]);
                assert_eq!(served[&key]["bytes"].as_u64(), Some(size), "{key}: {served}");
            }
        }
    }
    // A rerun compares the objects' ETags and sizes, and reads nothing.
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    assert!(text.contains("0 run, 3 unchanged (skipped)"), "{text}");
    let objects = |v: serde_json::Value| -> Vec<(String, serde_json::Value)> {
        v.as_object()
            .unwrap()
            .iter()
            .filter(|(k, _)| k.starts_with("/fleet/drives/"))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    };
    assert_eq!(objects(s3.served()), objects(served), "the rerun only listed the fleet, and read no object");
    let s = summary(&s3_out);
    assert_eq!(s["incremental"]["skipped"], 3, "{s:#}");
}

#[test]
fn objects_that_fail_are_retried_and_one_that_fails_every_try_is_named_for_its_drive_alone() {
    let tmp = tempfile::tempdir().unwrap();
    // drive_000's log is throttled twice, drive_001's video breaks off once in the middle, and
    // drive_002's log answers 500 to every try.
    let faults = r#"[
        {"key": "drive_000/can", "kind": "throttle", "times": 2},
        {"key": "drive_001/front", "kind": "reset", "times": 1},
        {"key": "drive_002/can", "kind": "error", "times": -1}
    ]"#;
    let Some(Setup { s3, local_out, s3_out, remote, .. }) = setup(tmp.path(), faults) else { return };
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    let served = s3.served();
    let faults = |key: &str| {
        let (k, v) =
            served.as_object().unwrap().iter().find(|(k, _)| k.contains(key)).unwrap_or_else(|| panic!("{served}"));
        eprintln!("{k}: {v}");
        v["faults"].as_u64().unwrap_or(0)
    };
    assert_eq!(faults("drive_000/can"), 2, "throttled twice, then read");
    assert_eq!(faults("drive_001/front"), 1, "broken off once, then resumed");
    assert_eq!(faults("drive_002/can"), 1 + dashflow::run::store::RETRIES as u64, "tried, then retried each time");
    let s = summary(&s3_out);
    // The object that failed every try is named, in its drive's quarantine.
    let issues = s["issues"].as_array().unwrap();
    let failed: Vec<&serde_json::Value> = issues.iter().filter(|i| i["reason"] == "io_error").collect();
    assert_eq!(failed.len(), 1, "{text}");
    assert_eq!(failed[0]["drive"], "drive_002");
    let file = failed[0]["file"].as_str().unwrap();
    assert!(file.starts_with("s3://fleet/drives/drive_002/can."), "{file}");
    // The rest of the fleet is what the local run wrote.
    let of = |t: &[(PathBuf, Vec<u8>)], drive: &str| -> Vec<(PathBuf, Vec<u8>)> {
        t.iter().filter(|(p, _)| !p.starts_with("quarantine") && p.to_string_lossy().contains(drive)).cloned().collect()
    };
    let (a, b) = (tree(&local_out), tree(&s3_out));
    for drive in ["drive_000", "drive_001"] {
        assert!(!of(&a, drive).is_empty() && of(&a, drive) == of(&b, drive), "{drive}: {text}");
    }
    // drive_002 kept its video, and has no kinematics.
    assert!(of(&b, "drive_002").iter().any(|(p, _)| p.starts_with("video_frames")), "{text}");
    assert!(!of(&b, "drive_002").iter().any(|(p, _)| p.starts_with("kinematics")), "{text}");
    // The server answers again: a rerun redoes that drive alone, and it equals the local run.
    s3.faults("[]");
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    assert!(text.contains("1 run (1 inputs changed), 2 unchanged (skipped)"), "{text}");
    let b = tree(&s3_out);
    assert!(of(&a, "drive_002") == of(&b, "drive_002"), "{text}");
}

/// `python3 tests/py/SCRIPT ARGS` against the server; its output.
fn python(s3: &S3, script: &str, args: &[&str]) -> String {
    ok(s3.env(Command::new("python3").arg(root().join("tests/py").join(script)).args(args)))
}

/// The shipped dataset pipeline (`pipelines/dataset.yaml`, frames at 64 x 64) over `drives`,
/// its run's files in `out` and its tables in Delta tables under `tables` (`None`: Parquet
/// folders in `out`).
fn dataset_pipeline(dir: &Path, name: &str, drives: &str, dbc: &Path, out: &Path, tables: Option<&str>) -> PathBuf {
    let text = std::fs::read_to_string(root().join("pipelines/dataset.yaml"))
        .unwrap()
        .replace("${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc", &dbc.display().to_string())
        .replace("${DASHFLOW_SYNTH:-../out/synth}", drives)
        .replace("${DASHFLOW_SIZE:-256}", "64")
        .replace("${DASHFLOW_OUT:-../out/dataset}", &out.display().to_string());
    let text = match tables {
        Some(t) => with_delta_tables(&text, t),
        None => text,
    };
    write_pipeline(dir, name, &text)
}

/// A pipeline file's text with its tables as Delta tables under `tables` (`output.format`).
fn with_delta_tables(text: &str, tables: &str) -> String {
    let at = text.find("stages:").unwrap();
    format!("{}\n  format: delta\n  tables: {tables}\n{}", &text[..at - 1], &text[at..])
}

/// The tables of the dataset pipeline whose rows do not name the drive's files (the
/// quarantine names them by path or by URL).
const DATASET_TABLES: [&str; 4] = ["frames", "clips", "coverage", "alignment"];

#[test]
fn the_dataset_committed_to_object_storage_as_delta_tables_equals_the_local_run_even_after_a_kill() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(s3) = S3::start(tmp.path(), "[]") else { return };
    let fleet = tmp.path().join("fleet");
    // Three drives, each long enough for a 40 s clip.
    ok(dashflow().arg("synth").arg(&fleet).args(["--drives", "3", "--minutes", "1", "--seed", "7"]));
    s3.upload(&fleet, "fleet", "drives");
    s3.make_bucket("out");
    let dbc = fleet.join("dashflow_synth.dbc");
    let local_out = tmp.path().join("local");
    let local = dataset_pipeline(tmp.path(), "local.yaml", &fleet.display().to_string(), &dbc, &local_out, None);
    ok(dashflow().arg("run").arg(&local));
    let state = tmp.path().join("state");
    let remote = dataset_pipeline(tmp.path(), "s3.yaml", "s3://fleet/drives/", &dbc, &state, Some("s3://out/dataset"));
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    assert!(text.contains("drives:      3 found: 3 run"), "{text}");
    let mut args = vec![local_out.to_str().unwrap(), "s3://out/dataset"];
    args.extend(DATASET_TABLES);
    let equal = python(&s3, "delta_equal.py", &args);
    eprintln!("{equal}");
    assert!(equal.contains("clips: ") && !equal.contains("clips: 0 rows"), "{equal}");
    // `describe: true` described the Delta table as it describes the folder.
    let described = s3.get("out", "dataset/frames/_dataset.json");
    let local_described = std::fs::read_to_string(local_out.join("frames/_dataset.json")).unwrap();
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&described).unwrap_or_else(|e| panic!("{e}: {described}")),
        serde_json::from_str::<serde_json::Value>(&local_described).unwrap()
    );
    // The run's own files stay in its folder; no table is there.
    assert!(state.join("_manifest").is_dir() && !state.join("frames/_delta_log").exists());
    // Each MP4 (its index at the end) was read once, whole.
    let served = s3.served();
    let mp4s: Vec<(&String, &serde_json::Value)> =
        served.as_object().unwrap().iter().filter(|(k, _)| k.ends_with(".mp4")).collect();
    assert!(!mp4s.is_empty());
    for (key, v) in mp4s {
        let local = fleet.join(key.trim_start_matches("/fleet/drives/"));
        let size = local.metadata().unwrap().len();
        eprintln!("{key}: {} of {size} bytes read in {} GETs", v["bytes"], v["gets"]);
        assert_eq!(v["bytes"].as_u64(), Some(size), "{key}");
    }
    // A rerun finds the tables' logs hold what the manifest recorded: nothing to do.
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    assert!(text.contains("0 run, 3 unchanged (skipped)"), "{text}");

    // Killed in the middle of a commit: the frames table's next log entry is held by the
    // server, after the drive's files are uploaded, and the writer is killed (SIGKILL) then.
    s3.faults(r#"[{"key": "/out/dataset/frames/_delta_log/", "kind": "hold", "method": "PUT", "times": 1}]"#);
    let mut child = s3
        .env(dashflow().arg("run").arg(&remote).args(["--force", "--workers", "1"]))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let held = |s: &serde_json::Value| s.as_object().unwrap().values().any(|v| v["held"].as_u64().unwrap_or(0) > 0);
    let start = std::time::Instant::now();
    while !held(&s3.served()) {
        assert!(start.elapsed().as_secs() < 300, "no commit was held: {}", s3.served());
        assert!(child.try_wait().unwrap().is_none(), "the run ended before a commit was held");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    s3.faults("[]");
    // Readers see each drive whole, at its old version or its new, never both nor half: the
    // tables still equal the local run, and the files the killed commit uploaded are named by
    // no version.
    let equal = python(&s3, "delta_equal.py", &args);
    eprintln!("after the kill: {equal}");
    let files = python(&s3, "delta_files.py", &["s3://out/dataset/frames"]);
    eprintln!("{files}");
    assert!(files.contains("unnamed: ") && !files.contains("unnamed: 0"), "{files}");
    // The rerun redoes the drives the killed run had started, and the tables equal the local
    // run again.
    let text = ok(s3.env(dashflow().arg("run").arg(&remote)));
    assert!(text.contains("3 run (3 unfinished)"), "{text}");
    python(&s3, "delta_equal.py", &args);
}

/// Two network namespaces on a bridge of this host, as two hosts on a LAN with the S3 server
/// on the bridge's address; removed when dropped.
struct Lan {
    ns: [String; 2],
    bridge: String,
    /// The bridge's address (the server's), then each host's.
    addrs: [String; 3],
}

impl Lan {
    fn make() -> Option<Lan> {
        let root_user = Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout == b"0\n");
        let has_ip = Command::new("ip").args(["netns", "list"]).output().is_ok_and(|o| o.status.success());
        if !required(root_user && has_ip, "root and iproute2's `ip netns` (two network namespaces as two hosts)") {
            return None;
        }
        let n = std::process::id() % 10_000;
        let net = format!("10.213.{}", n % 250);
        let lan = Lan {
            ns: [format!("dfa{n}"), format!("dfb{n}")],
            bridge: format!("dfbr{n}"),
            addrs: [format!("{net}.1"), format!("{net}.2"), format!("{net}.3")],
        };
        let mut script = format!(
            "set -e\nip link add {b} type bridge\nip addr add {a}/24 dev {b}\nip link set {b} up\n",
            b = lan.bridge,
            a = lan.addrs[0]
        );
        for (i, ns) in lan.ns.iter().enumerate() {
            script += &format!(
                "ip netns add {ns}\nip link add {ns}h type veth peer name {ns}n\nip link set {ns}n netns {ns}\n\
                 ip link set {ns}h master {b}\nip link set {ns}h up\nip -n {ns} addr add {a}/24 dev {ns}n\n\
                 ip -n {ns} link set {ns}n up\nip -n {ns} link set lo up\n",
                b = lan.bridge,
                a = lan.addrs[i + 1]
            );
        }
        ok(Command::new("sh").args(["-c", &script]));
        Some(lan)
    }

    /// `dashflow` on host `i`.
    fn dashflow(&self, i: usize) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns[i], env!("CARGO_BIN_EXE_dashflow")]);
        c
    }
}

impl Drop for Lan {
    fn drop(&mut self) {
        for ns in &self.ns {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
        let _ = Command::new("ip").args(["link", "del", &self.bridge]).status();
    }
}

#[test]
fn two_hosts_run_one_pipeline_over_a_fleet_in_object_storage_as_one_host_does() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(lan) = Lan::make() else { return };
    let Some(s3) = S3::start_on(tmp.path(), "[]", &lan.addrs[0]) else { return };
    let fleet = fleet(tmp.path());
    s3.upload(&fleet, "fleet", "drives");
    s3.make_bucket("out");
    let dbc = fleet.join("dashflow_synth.dbc");
    let local_out = tmp.path().join("local");
    ok(dashflow().arg("run").arg(pipeline(tmp.path(), "local.yaml", &fleet.display().to_string(), &dbc, &local_out)));
    // The same pipeline with its tables in the server, and its run's files in `state` (each
    // host has its own disk: the second host's is another folder).
    let remote = |name: &str, state: &Path, tables: &str| {
        let p = pipeline(tmp.path(), name, "s3://fleet/drives/", &dbc, state);
        write_pipeline(tmp.path(), name, &with_delta_tables(&std::fs::read_to_string(&p).unwrap(), tables))
    };
    let one = remote("one.yaml", &tmp.path().join("one"), "s3://out/one");
    ok(s3.env(dashflow().arg("run").arg(&one).args(["--workers", "2"])));
    let two = remote("two.yaml", &tmp.path().join("host0"), "s3://out/two");
    let hosts = tmp.path().join("hosts");
    std::fs::write(&hosts, format!("{}:2101\n{}:2101\n", lan.addrs[1], lan.addrs[2])).unwrap();
    let spawn = |i: usize| {
        let spool = tmp.path().join(format!("spool{i}"));
        std::fs::create_dir_all(&spool).unwrap();
        let text = std::fs::read_to_string(&two).unwrap().replace("host0", &format!("host{i}"));
        let p = write_pipeline(tmp.path(), &format!("two_{i}.yaml"), &text);
        let mut c = lan.dashflow(i);
        s3.env(c.arg("run").arg(p).args(["--workers", "1", "--processes", "2", "--process", &i.to_string()]))
            .arg("--hostfile")
            .arg(&hosts)
            .env("TMPDIR", &spool)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(0), spawn(1));
    for c in [a, b] {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    }
    // One summary, on the first host, counts the drives of both.
    let s = summary(&tmp.path().join("host0"));
    assert_eq!(s["incremental"]["committed"], 3, "{s:#}");
    assert_eq!(s["tables"]["kinematics"]["rows"], summary(&tmp.path().join("one"))["tables"]["kinematics"]["rows"]);
    // The manifest is the first host's, with every drive; the second host's disk has none.
    let entries = std::fs::read_dir(tmp.path().join("host0/_manifest")).unwrap().count();
    assert_eq!(entries, 3);
    assert!(
        !tmp.path().join("host1/_manifest").exists()
            || std::fs::read_dir(tmp.path().join("host1/_manifest")).unwrap().count() == 0
    );
    // Both hosts committed drives, and the tables equal the one-host run's and the local run's.
    for tables in ["s3://out/one", "s3://out/two"] {
        let equal = python(&s3, "delta_equal.py", &[local_out.to_str().unwrap(), tables, "kinematics", "video_frames"]);
        eprintln!("{tables}: {equal}");
    }
    let files = python(&s3, "delta_files.py", &["s3://out/two/kinematics"]);
    eprintln!("{files}");
    assert!(files.contains("writers: 2"), "{files}");
}

#[test]
fn delta_tables_in_a_local_folder_rerun_replace_each_drive_and_are_read_at_their_last_version() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = tmp.path().join("fleet");
    ok(dashflow().arg("synth").arg(&fleet).args(["--drives", "2", "--minutes", "1", "--seed", "3"]));
    let dbc = fleet.join("dashflow_synth.dbc");
    let (out, tables) = (tmp.path().join("out"), tmp.path().join("tables"));
    let drives = fleet.display().to_string();
    let p = dataset_pipeline(tmp.path(), "d.yaml", &drives, &dbc, &out, Some(&tables.display().to_string()));
    let stats = || ok(dashflow().arg("stats").arg(&tables));
    ok(dashflow().arg("run").arg(&p));
    let first = stats();
    assert!(first.contains("| train |") || first.contains("| validation |"), "{first}");
    ok(dashflow().arg("run").arg(&p).arg("--force"));
    // The replaced files are still in the folders (for readers of the old version), but the
    // statistics read the last version's alone: nothing is counted twice.
    assert_eq!(stats(), first);
    let parquet_files =
        |t: &str| walk(&tables.join(t)).into_iter().filter(|p| p.extension().is_some_and(|e| e == "parquet")).count();
    assert_eq!(parquet_files("coverage"), 4, "two versions of two drives");
    // The run's folder holds its own files only: no table, no empty folder of one.
    let names: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(names.iter().all(|n| n.starts_with('_') || n.starts_with('.')), "{names:?}");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}
