//! Pipeline files: parsing (stops at the first YAML syntax error, with its location) and
//! whole-file validation (collects every problem, each with line, column and stage id).

pub mod de;
pub mod yaml;

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use crate::stages::{self, StageSpec};
use de::{DeError, from_map_without, from_node, suggest};
use yaml::{Node, NodeKind, Pos};

/// One problem in a pipeline file.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostic {
    /// Where, when known.
    pub pos: Option<Pos>,
    /// The stage the problem belongs to.
    pub stage: Option<String>,
    /// What is wrong and, where possible, how to fix it.
    pub message: String,
}

/// Every problem found in a pipeline file.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostics {
    /// The file, as the user named it.
    pub file: PathBuf,
    /// Problems in file order.
    pub items: Vec<Diagnostic>,
}

impl fmt::Display for Diagnostics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for d in &self.items {
            write!(f, "{}", self.file.display())?;
            if let Some(p) = d.pos {
                write!(f, ":{}:{}", p.line, p.col)?;
            }
            f.write_str(": error: ")?;
            if let Some(s) = &d.stage {
                write!(f, "stage `{s}`: ")?;
            }
            writeln!(f, "{}", d.message)?;
        }
        write!(
            f,
            "{} problem{} in {}",
            self.items.len(),
            if self.items.len() == 1 { "" } else { "s" },
            self.file.display()
        )
    }
}

impl std::error::Error for Diagnostics {}

/// Collects problems while validating.
#[derive(Debug, Default)]
pub struct Problems {
    items: Vec<Diagnostic>,
    stage: Option<String>,
    /// Positions of values with an unset `${VAR}`: their paths are not checked (reported once).
    unresolved: std::collections::HashSet<Pos>,
}

impl Problems {
    /// Records a problem at `pos`, tagged with the current stage.
    pub fn at(&mut self, pos: Pos, message: impl Into<String>) {
        self.items.push(Diagnostic { pos: Some(pos), stage: self.stage.clone(), message: message.into() });
    }

    /// Records a deserialization error, locating unknown keys exactly.
    pub fn de(&mut self, e: DeError, within: &Node) {
        let pos = e.unknown_key.as_deref().and_then(|k| find_key(within, k)).or(e.pos).unwrap_or(within.pos);
        self.at(pos, e.message);
    }

    /// Checks that a file or folder exists; records a problem if not.
    pub fn require_path(&mut self, pos: Pos, what: &str, path: &Path, dir: bool) -> bool {
        if self.unresolved.contains(&pos) {
            return false;
        }
        let ok = if dir { path.is_dir() } else { path.is_file() };
        if !ok {
            let why =
                if path.exists() { if dir { "is not a folder" } else { "is not a file" } } else { "does not exist" };
            self.at(pos, format!("{what} `{}` {why}", path.display()));
        }
        ok
    }
}

fn find_key(node: &Node, key: &str) -> Option<Pos> {
    match &node.kind {
        NodeKind::Map(entries) => {
            entries.iter().find_map(|(k, v)| if k.as_str() == Some(key) { Some(k.pos) } else { find_key(v, key) })
        }
        NodeKind::Seq(items) => items.iter().find_map(|n| find_key(n, key)),
        NodeKind::Scalar { .. } => None,
    }
}

/// Where the drives are and how their files are recognised.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DrivesSpec {
    /// Folder with one subfolder per drive (relative to the pipeline file).
    pub path: PathBuf,
    /// Glob(s), relative to a drive folder, of its CAN logs.
    #[serde(default = "default_can_globs")]
    pub can: Vec<String>,
    /// Glob(s) of its video files.
    #[serde(default = "default_video_globs")]
    pub video: Vec<String>,
    /// Optional per-drive metadata file name.
    #[serde(default = "default_metadata")]
    pub metadata: String,
    /// Only drives whose folder (or file) name matches one of these globs (default: all).
    #[serde(default)]
    pub include: Vec<String>,
    /// `folders`: one subfolder per drive (default); `files`: every CAN log or video directly
    /// in `path` is a drive of its own, named by the file's stem.
    #[serde(default)]
    pub layout: DriveLayout,
}

/// How drives are laid out under `drives.path`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveLayout {
    /// One subfolder per drive.
    #[default]
    Folders,
    /// One CAN log file per drive.
    Files,
}

fn default_can_globs() -> Vec<String> {
    vec!["*.csv".into(), "*.log".into()]
}
fn default_video_globs() -> Vec<String> {
    ["*.mp4", "*.MP4", "*.mov", "*.MOV", "*.mkv", "*.ts"].map(String::from).to_vec()
}
fn default_metadata() -> String {
    "drive.json".into()
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct OutputSpec {
    path: PathBuf,
}

/// A reference to a stage's output port: `stage` or `stage.port`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputRef {
    /// Index of the producing stage in [`Pipeline::stages`].
    pub stage: usize,
    /// Output port index of that stage.
    pub port: usize,
}

/// A validated stage declaration.
#[derive(Debug, Clone)]
pub struct StageDecl {
    /// Unique id.
    pub id: String,
    /// Where it is declared.
    pub pos: Pos,
    /// Its input, for stages that have one.
    pub input: Option<InputRef>,
    /// Its typed, resolved configuration.
    pub spec: StageSpec,
}

/// A validated pipeline, with paths resolved and files it needs loaded.
#[derive(Debug, Clone)]
pub struct Pipeline {
    /// The pipeline file as named by the user.
    pub file: PathBuf,
    /// Its name.
    pub name: String,
    /// Drives.
    pub drives: DrivesSpec,
    /// Output folder.
    pub output: PathBuf,
    /// Stages in declaration order (inputs always refer to earlier stages).
    pub stages: Vec<StageDecl>,
}

const TOP_KEYS: &[&str] = &["name", "description", "drives", "output", "stages"];
const COMMON_STAGE_KEYS: &[&str] = &["id", "type", "input"];

/// Context stages validate in.
pub struct Ctx<'a> {
    /// Folder paths are relative to.
    pub dir: &'a Path,
    /// Problems found.
    pub problems: &'a mut Problems,
    /// DBC files already loaded (by resolved path).
    pub dbc_cache: &'a mut HashMap<PathBuf, Result<Arc<crate::can::dbc::Database>, String>>,
}

impl Ctx<'_> {
    /// Resolves a path from the pipeline file relative to the file's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() { p.to_path_buf() } else { self.dir.join(p) }
    }
}

/// Loads and validates a pipeline file, expanding `${VAR}` from the process environment.
pub fn load(file: &Path) -> Result<Pipeline, Diagnostics> {
    let text = std::fs::read_to_string(file).map_err(|e| Diagnostics {
        file: file.into(),
        items: vec![Diagnostic { pos: None, stage: None, message: format!("cannot read the pipeline file: {e}") }],
    })?;
    load_str(&text, file, &|k| std::env::var(k).ok())
}

/// Validates pipeline text; `file` locates relative paths and names the file in messages.
pub fn load_str(text: &str, file: &Path, env: &dyn Fn(&str) -> Option<String>) -> Result<Pipeline, Diagnostics> {
    let mut problems = Problems::default();
    let fail = |problems: Problems| Diagnostics { file: file.into(), items: problems.items };
    let mut root = match yaml::parse(text) {
        Ok(Some(n)) => n,
        Ok(None) => {
            problems.at(Pos { line: 1, col: 1 }, "the file is empty");
            return Err(fail(problems));
        }
        Err(e) => {
            problems.at(e.pos, format!("YAML syntax error: {}", e.message));
            return Err(fail(problems));
        }
    };
    let mut missing = Vec::new();
    yaml::expand_env(&mut root, env, &mut missing);
    problems.unresolved = missing.iter().map(|m| m.0).collect();
    for (pos, name) in missing {
        problems.at(
            pos,
            format!("environment variable `{name}` is not set (write `${{{name}:-default}}` to give a default)"),
        );
    }
    let Some(entries) = root.entries() else {
        problems.at(
            root.pos,
            format!("a pipeline file is a mapping with keys {}; found {}", de::list(TOP_KEYS), root.shape()),
        );
        return Err(fail(problems));
    };
    let dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
    let mut name = None;
    let mut drives = None;
    let mut output = None;
    let mut stage_nodes = None;
    let (mut has_drives, mut has_output) = (false, false);
    let start = Pos { line: 1, col: 1 };
    for (k, v) in entries {
        match k.as_str().unwrap_or("") {
            "name" => name = v.as_str().map(String::from),
            "description" => {}
            "drives" => {
                has_drives = true;
                match from_node::<DrivesSpec>(v) {
                    Ok(d) => drives = Some((v.get("path").map_or(v.pos, |(_, p)| p.pos), d)),
                    Err(e) => problems.de(e, v),
                }
            }
            "output" => {
                has_output = true;
                match from_node::<OutputSpec>(v) {
                    Ok(o) => output = Some(o),
                    Err(e) => problems.de(e, v),
                }
            }
            "stages" => stage_nodes = Some((k, v)),
            other => problems.at(k.pos, unknown(other, "key", TOP_KEYS)),
        }
    }
    let name = name.unwrap_or_else(|| file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default());
    let drives = match drives {
        Some((pos, mut d)) => {
            d.path = if d.path.is_absolute() { d.path } else { dir.join(&d.path) };
            problems.require_path(pos, "drives folder", &d.path, true);
            for g in d.can.iter().chain(&d.video).chain(&d.include) {
                if let Err(e) = globset::Glob::new(g) {
                    problems.at(pos, format!("bad glob `{g}`: {e}"));
                }
            }
            Some(d)
        }
        None => {
            if !has_drives {
                problems.at(start, "missing key `drives` (the folder of drives to process)");
            }
            None
        }
    };
    let output = match output {
        Some(o) => Some(if o.path.is_absolute() { o.path } else { dir.join(o.path) }),
        None => {
            if !has_output {
                problems.at(start, "missing key `output` (the folder datasets are written to)");
            }
            None
        }
    };
    let mut dbc_cache = HashMap::new();
    let mut stages = Vec::new();
    match stage_nodes {
        None => problems.at(start, "missing key `stages`"),
        Some((_, v)) => match &v.kind {
            NodeKind::Seq(items) => {
                let mut ctx = Ctx { dir: &dir, problems: &mut problems, dbc_cache: &mut dbc_cache };
                stages = validate_stages(items, &mut ctx);
            }
            _ => problems.at(v.pos, format!("`stages` is a list of stages; found {}", v.shape())),
        },
    }
    if problems.items.is_empty() && !stages.iter().any(|s| s.spec.is_sink()) {
        problems.at(start, "no `parquet_sink` stage: the pipeline would write nothing");
    }
    if !problems.items.is_empty() {
        problems.items.sort_by_key(|d| d.pos);
        return Err(fail(problems));
    }
    Ok(Pipeline { file: file.into(), name, drives: drives.expect("checked"), output: output.expect("checked"), stages })
}

fn unknown(word: &str, what: &str, known: &[&str]) -> String {
    match suggest(word, known.iter().copied()) {
        Some(s) => format!("unknown {what} `{word}`, did you mean `{s}`?"),
        None => format!("unknown {what} `{word}`; expected one of {}", de::list(known)),
    }
}

fn validate_stages(items: &[Node], ctx: &mut Ctx<'_>) -> Vec<StageDecl> {
    let mut out: Vec<StageDecl> = Vec::new();
    // Every declared id, with its index in `out` if it is valid: a stage reading an invalid
    // one is not reported again, the cause already is.
    let mut declared: Vec<(String, Option<usize>)> = Vec::new();
    let mut ids: HashMap<String, Pos> = HashMap::new();
    for (i, node) in items.iter().enumerate() {
        ctx.problems.stage = None;
        if node.entries().is_none() {
            ctx.problems.at(node.pos, format!("a stage is a mapping with `id` and `type`; found {}", node.shape()));
            declared.push((format!("#{}", i + 1), None));
            continue;
        }
        let (id, decl) = validate_stage(i, node, ctx, &out, &declared, &mut ids);
        let index = decl.map(|d| {
            out.push(d);
            out.len() - 1
        });
        declared.push((id, index));
    }
    ctx.problems.stage = None;
    // Two sinks writing one table would overwrite each other.
    let mut tables: HashMap<&str, &str> = HashMap::new();
    for s in &out {
        if let StageSpec::ParquetSink(sink) = &s.spec
            && let Some(prev) = tables.insert(sink.table.as_str(), s.id.as_str())
        {
            ctx.problems.stage = Some(s.id.clone());
            ctx.problems.at(s.pos, format!("table `{}` is already written by stage `{prev}`", sink.table));
        }
    }
    ctx.problems.stage = None;
    if declared.iter().any(|d| d.1.is_none()) {
        out.clear();
    }
    out
}

fn validate_stage(
    i: usize,
    node: &Node,
    ctx: &mut Ctx<'_>,
    out: &[StageDecl],
    declared: &[(String, Option<usize>)],
    ids: &mut HashMap<String, Pos>,
) -> (String, Option<StageDecl>) {
    let id = match node.get("id") {
        Some((_, v)) => match v.as_str() {
            Some(s) if !s.is_empty() => s.to_string(),
            _ => {
                ctx.problems.at(v.pos, "`id` must be a non-empty name");
                format!("#{}", i + 1)
            }
        },
        None => {
            ctx.problems.at(node.pos, format!("stage {} has no `id`", i + 1));
            format!("#{}", i + 1)
        }
    };
    ctx.problems.stage = Some(id.clone());
    if let Some((k, _)) = node.get("id") {
        if let Some(first) = ids.get(&id) {
            ctx.problems.at(k.pos, format!("duplicate stage id `{id}` (first defined at line {})", first.line));
            return (id, None);
        }
        ids.insert(id.clone(), k.pos);
    }
    let Some((_, type_node)) = node.get("type") else {
        ctx.problems.at(node.pos, format!("missing key `type`; one of {}", de::list(&stages::kind_names())));
        return (id, None);
    };
    let type_name = type_node.as_str().unwrap_or("");
    let Some(kind) = stages::registry().iter().find(|k| k.name == type_name) else {
        ctx.problems.at(type_node.pos, unknown(type_name, "stage type", &stages::kind_names()));
        return (id, None);
    };
    // The input: default is the previous stage; it must be declared earlier. The stage's own
    // keys are checked even when its input is bad, so every problem is listed at once.
    let (input, input_ok) = if kind.takes_input {
        let (pos, text) = match node.get("input") {
            Some((_, v)) => (v.pos, v.as_str().map(String::from)),
            None => (node.pos, declared.last().map(|s| s.0.clone())),
        };
        match text {
            None => {
                ctx.problems.at(pos, "this stage needs an `input` and no stage comes before it");
                (None, false)
            }
            Some(text) => {
                let r = resolve_input(&text, pos, out, declared, kind, ctx.problems);
                let ok = r.is_some();
                (r, ok)
            }
        }
    } else {
        if let Some((k, _)) = node.get("input") {
            ctx.problems.at(k.pos, format!("a `{}` stage reads the drives and takes no `input`", kind.name));
        }
        (None, true)
    };
    let upstream = input.as_ref().map(|r| &out[r.stage].spec);
    let decl = (kind.parse)(node, ctx, upstream).filter(|_| input_ok).map(|spec| StageDecl {
        id: id.clone(),
        pos: node.pos,
        input,
        spec,
    });
    (id, decl)
}

fn resolve_input(
    text: &str,
    pos: Pos,
    earlier: &[StageDecl],
    declared: &[(String, Option<usize>)],
    kind: &stages::StageKind,
    problems: &mut Problems,
) -> Option<InputRef> {
    let (sid, port) = match text.split_once('.') {
        Some((s, p)) => (s, Some(p)),
        None => (text, None),
    };
    let Some(found) = declared.iter().find(|s| s.0 == sid) else {
        let names: Vec<&str> = declared.iter().map(|s| s.0.as_str()).collect();
        let hint = match suggest(sid, names.iter().copied()) {
            Some(s) => format!(", did you mean `{s}`?"),
            None if names.is_empty() => String::new(),
            None => format!("; stages declared before this one: {}", de::list(&names)),
        };
        problems.at(pos, format!("input `{sid}` is not a stage declared before this one{hint}"));
        return None;
    };
    // An invalid upstream stage has been reported already.
    let idx = found.1?;
    let up = &earlier[idx];
    let ports = up.spec.ports();
    let port_idx = match port {
        None => 0,
        Some(p) => match ports.iter().position(|q| q.name == p) {
            Some(i) => i,
            None => {
                let names: Vec<&str> = ports.iter().map(|q| q.name).collect();
                let hint = match suggest(p, names.iter().copied()) {
                    Some(s) => format!(", did you mean `{s}`?"),
                    None if names.is_empty() => String::from("; it has no outputs"),
                    None => format!("; it has {}", de::list(&names)),
                };
                problems.at(pos, format!("stage `{sid}` has no output `{p}`{hint}"));
                return None;
            }
        },
    };
    let Some(produced) = ports.get(port_idx).map(|p| p.table) else {
        problems.at(pos, format!("stage `{sid}` writes a table and has no output to read"));
        return None;
    };
    if let Some(accepts) = kind.accepts
        && !accepts.contains(&produced)
    {
        {
            problems.at(
                pos,
                format!("a `{}` stage reads {}, but `{text}` produces {produced}", kind.name, accepts.join(" or ")),
            );
            return None;
        }
    }
    Some(InputRef { stage: idx, port: port_idx })
}

/// Parses a stage's own keys (all but `id`, `type`, `input`) into `T`, recording problems.
pub fn stage_config<T: for<'de> Deserialize<'de>>(node: &Node, problems: &mut Problems) -> Option<T> {
    match from_map_without::<T>(node, COMMON_STAGE_KEYS) {
        Ok(t) => Some(t),
        Err(e) => {
            problems.de(e, node);
            None
        }
    }
}
