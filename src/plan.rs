//! A pipeline file validated into a plan: paths resolved, every stage's inputs resolved to
//! earlier stages' output ports and checked against what the stage kind reads, each stage built
//! from its keys (its output schemas computed from its input schemas). Parsing stops at the
//! first YAML syntax error; validation collects every problem, each with line, column and stage.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use crate::config::de::{self, from_node, suggest};
use crate::config::yaml::{self, Node, NodeKind, Pos};
use crate::config::{Ctx, Diagnostic, Diagnostics, DriveLayout, DrivesSpec, Problems, unknown};
use crate::stage::{InputMode, InputSlot, Port, Stage};
use crate::stages::{self, StageKind};

/// The `output` section.
#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct OutputSpec {
    /// The output folder (relative to the pipeline file): the run's own files (manifest,
    /// quarantine, summary, statistics) and, in the `parquet` format, the tables.
    path: PathBuf,
    /// `parquet` (default): Hive-partitioned Parquet folders under `path`, each drive committed
    /// by a rename; `delta`: Delta Lake tables, each drive one transaction (the format for
    /// object storage, see `tables`).
    #[serde(default)]
    format: FormatName,
    /// With `format: delta`, where the tables go: a URL (`s3://bucket/prefix`, `gs://`, `az://`,
    /// `file://`) or a folder (relative to the pipeline file); by default the output folder.
    #[serde(default)]
    tables: Option<String>,
}

/// The names of `output.format`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
enum FormatName {
    /// Hive-partitioned Parquet folders.
    #[default]
    Parquet,
    /// Delta Lake tables.
    Delta,
}

/// The JSON Schema (draft 07) of a pipeline file, from the configuration types themselves:
/// the top-level keys, the `drives` and `output` sections, and per stage kind (selected by
/// `type`) its keys with their types, defaults and allowed values. What `dashflow
/// pipeline-schema` prints, for editors' YAML language servers: [`types_schema`], where every
/// number and boolean also takes a `${VAR}` string.
pub fn json_schema() -> serde_json::Value {
    let mut schema = types_schema();
    allow_env_vars(&mut schema);
    schema
}

/// The schema of the configuration types as they are read, after `${VAR}` expansion (what the
/// reference in docs/PIPELINES.md describes).
pub fn types_schema() -> serde_json::Value {
    use serde_json::{Value, json};
    let mut g = schemars::generate::SchemaSettings::draft07().into_generator();
    let mut drives = g.subschema_for::<DrivesSpec>().to_value();
    drives["description"] = json!("Where the drives are and how their files are recognised.");
    let mut output = g.subschema_for::<OutputSpec>().to_value();
    output["description"] = json!("Where the tables are written.");
    let kinds = stages::registry();
    let mut cases = Vec::new();
    for k in kinds {
        let mut s = (k.keys)(&mut g).to_value();
        let obj = s.as_object_mut().expect("a stage's keys are an object");
        let props = obj.entry("properties").or_insert_with(|| json!({}));
        let props = props.as_object_mut().expect("properties");
        props.insert(
            "id".into(),
            json!({"type": "string", "description": "The stage's name: what later stages give as their input."}),
        );
        props.insert("type".into(), json!({"const": k.name}));
        let port =
            json!({"type": "string", "description": "An earlier stage: `stage` (its first output) or `stage.port`."});
        if k.inputs.len() == 1 {
            props.insert("input".into(), port.clone());
        }
        if !k.inputs.is_empty() {
            let slots: serde_json::Map<String, Value> =
                k.inputs.iter().map(|i| (i.name.to_string(), port.clone())).collect();
            let names: Vec<&str> = k.inputs.iter().map(|i| i.name).collect();
            let about = format!("The inputs by name ({}): each an earlier stage's output.", names.join(", "));
            props.insert(
                "inputs".into(),
                json!({"type": "object", "properties": slots, "additionalProperties": false, "description": about}),
            );
        }
        obj.insert("additionalProperties".into(), Value::Bool(false));
        obj.insert("title".into(), json!(format!("`{}` stage", k.name)));
        cases.push(json!({"if": {"properties": {"type": {"const": k.name}}, "required": ["type"]}, "then": s}));
    }
    let names: Vec<&str> = kinds.iter().map(|k| k.name).collect();
    let stage = json!({
        "type": "object",
        "required": ["id", "type"],
        "properties": {"type": {"enum": names, "description": "The stage kind."}},
        "allOf": cases,
    });
    json!({
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "dashflow pipeline",
        "type": "object",
        "additionalProperties": false,
        "required": ["drives", "output", "stages"],
        "properties": {
            "name": {"type": "string", "description": "The pipeline's name (default: the file's stem)."},
            "description": {"type": "string", "description": "What the pipeline is for."},
            "drives": drives,
            "output": output,
            "stages": {"type": "array", "items": stage, "description": "The stages, in order: each reads the drives or earlier stages' outputs."},
        },
        "definitions": g.take_definitions(true),
    })
}

/// What a number or a boolean may also be written as: `${VAR}` or `${VAR:-default}`, expanded
/// before the file is read.
const ENV_PATTERN: &str = r"^\$\{[A-Za-z_][A-Za-z0-9_]*(:-[^}]*)?\}$";

/// Every number and boolean of the schema also takes a `${VAR}` string (the file's variables are
/// expanded in every scalar before it is read).
fn allow_env_vars(v: &mut serde_json::Value) {
    use serde_json::{Value, json};
    match v {
        Value::Object(map) => {
            let scalar = |t: &Value| matches!(t.as_str(), Some("integer" | "number" | "boolean"));
            let wrap = map.get("type").is_some_and(|t| scalar(t) || t.as_array().is_some_and(|a| a.iter().any(scalar)));
            for x in map.values_mut() {
                allow_env_vars(x);
            }
            if wrap {
                // The type and its bounds become the first choice; what describes the key
                // (description, default, title) stays beside the choices.
                let mut typed = serde_json::Map::new();
                for key in ["type", "format", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "enum"] {
                    if let Some(v) = map.remove(key) {
                        typed.insert(key.into(), v);
                    }
                }
                map.insert("anyOf".into(), json!([typed, {"type": "string", "pattern": ENV_PATTERN}]));
            }
        }
        Value::Array(items) => items.iter_mut().for_each(allow_env_vars),
        _ => {}
    }
}

/// A reference to a stage's output port: `stage` or `stage.port`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputRef {
    /// Index of the producing stage in [`Pipeline::stages`].
    pub stage: usize,
    /// Output port index of that stage.
    pub port: usize,
    /// Streamed or buffered (from the stage kind's input slot).
    pub mode: InputMode,
}

/// A validated stage declaration.
#[derive(Debug, Clone)]
pub struct StageDecl {
    /// Unique id.
    pub id: String,
    /// Its kind.
    pub kind: &'static StageKind,
    /// Where it is declared.
    pub pos: Pos,
    /// Its inputs, in the order of its kind's input slots (empty for a source).
    pub inputs: Vec<InputRef>,
    /// The built stage.
    pub stage: Arc<dyn Stage>,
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
    /// How the tables are written, and where.
    pub tables: crate::config::TableFormat,
    /// Stages in declaration order (inputs always refer to earlier stages).
    pub stages: Vec<StageDecl>,
    /// Warnings found while validating (DBC constructs not decoded, ...), for the run summary.
    pub warnings: Vec<String>,
    /// Fingerprint of what the pipeline does to a drive (its stages' settings and the files
    /// they name, `manifest::fingerprint`): a committed drive made under another is redone.
    pub fingerprint: String,
}

impl Pipeline {
    /// The fingerprint of what the pipeline does to `drive`: [`Pipeline::fingerprint`], and
    /// what its stages decided about the drive from the fleet ([`Stage::drive_state`], such as
    /// a split balanced over the fleet's hours). A committed drive made under another is redone.
    pub fn drive_fingerprint(&self, drive: &str) -> String {
        let states: Vec<(String, String)> =
            self.stages.iter().filter_map(|d| Some((d.id.clone(), d.stage.drive_state(drive)?))).collect();
        if states.is_empty() {
            return self.fingerprint.clone();
        }
        let mut h = blake3::Hasher::new();
        h.update(self.fingerprint.as_bytes());
        for (id, state) in states {
            h.update(format!("\n{id}:{state}").as_bytes());
        }
        h.finalize().to_hex().to_string()
    }

    /// Whether a stage decided something from the drives found at validation
    /// ([`Stage::depends_on_fleet`]): a long-lived run validates again before each round.
    pub fn depends_on_fleet(&self) -> bool {
        self.stages.iter().any(|d| d.stage.depends_on_fleet())
    }
}

const TOP_KEYS: &[&str] = &["name", "description", "drives", "output", "stages"];

/// Loads and validates a pipeline file, expanding `${VAR}` from the process environment.
pub fn load(file: &Path) -> Result<Pipeline, Diagnostics> {
    let text = std::fs::read_to_string(file).map_err(|e| Diagnostics {
        file: file.into(),
        items: vec![Diagnostic { pos: None, stage: None, message: format!("cannot read the pipeline file: {e}") }],
    })?;
    load_str(&text, file, &|k| std::env::var(k).ok())
}

/// The top-level keys of a pipeline file, parsed.
struct Top<'n> {
    name: Option<String>,
    drives: Option<DrivesSpec>,
    output: Option<PathBuf>,
    tables: crate::config::TableFormat,
    stages: Option<&'n Node>,
}

/// Changes to a pipeline file's `output` and `drives` made when loading it (for a dry run over a
/// sample of its drives).
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// Another output folder.
    pub output: Option<PathBuf>,
    /// Only these drives (globs over drive folder or file names), instead of `drives.include`.
    pub include: Option<Vec<String>>,
}

/// [`load`] with `overrides` applied.
pub fn load_with(file: &Path, overrides: &Overrides) -> Result<Pipeline, Diagnostics> {
    let text = std::fs::read_to_string(file).map_err(|e| Diagnostics {
        file: file.into(),
        items: vec![Diagnostic { pos: None, stage: None, message: format!("cannot read the pipeline file: {e}") }],
    })?;
    load_str_with(&text, file, &|k| std::env::var(k).ok(), overrides)
}

/// Validates pipeline text; `file` locates relative paths and names the file in messages.
pub fn load_str(text: &str, file: &Path, env: &dyn Fn(&str) -> Option<String>) -> Result<Pipeline, Diagnostics> {
    load_str_with(text, file, env, &Overrides::default())
}

/// [`load_str`] with `overrides` applied.
// long: validation in the file's order (sections, then each stage: kind, id, inputs, keys),
// collecting every problem into one list rather than stopping at the first.
pub fn load_str_with(
    text: &str,
    file: &Path,
    env: &dyn Fn(&str) -> Option<String>,
    overrides: &Overrides,
) -> Result<Pipeline, Diagnostics> {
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
    let dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
    let Some(mut top) = top_level(&root, &dir, &mut problems) else { return Err(fail(problems)) };
    if let Some(o) = &overrides.output {
        top.output = Some(o.clone());
        // A dry run's tables go to its own folder too, never to the real tables.
        if let crate::config::TableFormat::Delta { root } = &mut top.tables {
            *root = o.to_string_lossy().into_owned();
        }
    }
    if let (Some(inc), Some(d)) = (&overrides.include, top.drives.as_mut()) {
        d.include = inc.clone();
    }
    let start = Pos { line: 1, col: 1 };
    let drives = top.drives.clone().unwrap_or_else(placeholder_drives);
    let output = top.output.clone().unwrap_or_default();
    let mut dbc_cache = HashMap::new();
    let mut warnings = Vec::new();
    let mut stages = Vec::new();
    match top.stages {
        None => problems.at(start, "missing key `stages`"),
        Some(v) => match &v.kind {
            NodeKind::Seq(items) => {
                let mut ctx = Ctx {
                    dir: &dir,
                    problems: &mut problems,
                    dbc_cache: &mut dbc_cache,
                    drives: &drives,
                    output: &output,
                    tables: &top.tables,
                    warnings: &mut warnings,
                };
                stages = validate_stages(items, &mut ctx);
            }
            _ => problems.at(v.pos, format!("`stages` is a list of stages; found {}", v.shape())),
        },
    }
    if problems.items.is_empty() && !stages.iter().any(|s| s.stage.writes().is_some()) {
        problems.at(start, "no `parquet_sink` stage: the pipeline would write nothing");
    }
    if !problems.items.is_empty() {
        problems.items.sort_by_key(|d| d.pos);
        return Err(fail(problems));
    }
    let name =
        top.name.unwrap_or_else(|| file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default());
    let fingerprint = crate::run::manifest::fingerprint(top.stages.expect("checked"), &drives, &dir);
    warnings.sort();
    warnings.dedup();
    Ok(Pipeline {
        file: file.into(),
        name,
        drives: top.drives.expect("checked"),
        output: top.output.expect("checked"),
        tables: top.tables,
        stages,
        warnings,
        fingerprint,
    })
}

/// Stages of a pipeline whose `drives:` is broken are still checked, against this.
fn placeholder_drives() -> DrivesSpec {
    DrivesSpec {
        path: PathBuf::new(),
        can: Vec::new(),
        video: Vec::new(),
        metadata: "drive.json".into(),
        include: Vec::new(),
        layout: DriveLayout::Folders,
    }
}

/// Where and how the tables are written, from `output.format` and `output.tables`.
fn output_tables(
    format: &FormatName,
    tables: Option<String>,
    output: &Path,
    dir: &Path,
    pos: &dyn Fn(&str) -> Pos,
    problems: &mut Problems,
) -> crate::config::TableFormat {
    use crate::config::TableFormat;
    match (format, tables) {
        (FormatName::Parquet, None) => TableFormat::Parquet,
        (FormatName::Parquet, Some(t)) => {
            problems.at(
                pos("tables"),
                format!("`tables: {t}` needs `format: delta` (Parquet folders are written under `path`)"),
            );
            TableFormat::Parquet
        }
        (FormatName::Delta, None) => TableFormat::Delta { root: output.to_string_lossy().into_owned() },
        (FormatName::Delta, Some(t)) if crate::run::store::is_url(Path::new(&t)) => {
            let f = TableFormat::Delta { root: t.clone() };
            let quarantine = crate::domain::schema::TableKind::Quarantine.name();
            if let Some(Err(e)) = f.delta_table(quarantine) {
                problems.at(pos("tables"), format!("cannot use `{t}`: {}", e.message));
            }
            f
        }
        (FormatName::Delta, Some(t)) => {
            let p = Path::new(&t);
            let p = crate::config::normalize(&if p.is_absolute() { p.to_path_buf() } else { dir.join(p) });
            TableFormat::Delta { root: p.to_string_lossy().into_owned() }
        }
    }
}

fn top_level<'n>(root: &'n Node, dir: &Path, problems: &mut Problems) -> Option<Top<'n>> {
    let Some(entries) = root.entries() else {
        problems.at(
            root.pos,
            format!("a pipeline file is a mapping with keys {}; found {}", de::list(TOP_KEYS), root.shape()),
        );
        return None;
    };
    let mut top = Top { name: None, drives: None, output: None, tables: Default::default(), stages: None };
    let (mut has_drives, mut has_output) = (false, false);
    let start = Pos { line: 1, col: 1 };
    for (k, v) in entries {
        match k.as_str().unwrap_or("") {
            "name" => top.name = v.as_str().map(String::from),
            "description" => {}
            "drives" => {
                has_drives = true;
                match from_node::<DrivesSpec>(v) {
                    Ok(mut d) => {
                        let pos = v.get("path").map_or(v.pos, |(_, p)| p.pos);
                        if crate::run::store::is_url(&d.path) {
                            // A fleet in object storage: listed when the run starts.
                            if let Err(e) = crate::run::store::client(&d.path.display().to_string()) {
                                problems.at(pos, format!("drives: {e}"));
                            }
                        } else {
                            d.path = crate::config::normalize(&if d.path.is_absolute() {
                                d.path
                            } else {
                                dir.join(&d.path)
                            });
                            problems.require_path(pos, "drives folder", &d.path, true);
                        }
                        for g in d.can.iter().chain(&d.video).chain(&d.include) {
                            if let Err(e) = globset::Glob::new(g) {
                                problems.at(pos, format!("bad glob `{g}`: {e}"));
                            }
                        }
                        top.drives = Some(d);
                    }
                    Err(e) => problems.de(e, v),
                }
            }
            "output" => {
                has_output = true;
                match from_node::<OutputSpec>(v) {
                    Ok(o) => {
                        let pos = |k: &str| v.get(k).map_or(v.pos, |(_, n)| n.pos);
                        if crate::run::store::is_url(&o.path) {
                            problems.at(
                                pos("path"),
                                format!(
                                    "`output.path` is a local folder (the run's manifest, summary and statistics); to write the tables to `{}`, set `format: delta` and `tables: {}`",
                                    o.path.display(),
                                    o.path.display()
                                ),
                            );
                        }
                        let p = if o.path.is_absolute() { o.path } else { dir.join(o.path) };
                        let p = crate::config::normalize(&p);
                        top.tables = output_tables(&o.format, o.tables, &p, dir, &pos, problems);
                        top.output = Some(p)
                    }
                    Err(e) => problems.de(e, v),
                }
            }
            "stages" => top.stages = Some(v),
            other => problems.at(k.pos, unknown(other, "key", TOP_KEYS)),
        }
    }
    if !has_drives {
        problems.at(start, "missing key `drives` (the folder of drives to process)");
    }
    if !has_output {
        problems.at(start, "missing key `output` (the folder datasets are written to)");
    }
    Some(top)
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
        if let Some(table) = s.stage.writes()
            && let Some(prev) = tables.insert(table, s.id.as_str())
        {
            ctx.problems.stage = Some(s.id.clone());
            ctx.problems.at(s.pos, format!("table `{table}` is already written by stage `{prev}`"));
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
    // The stage's own keys are checked even when its inputs are bad, so every problem is
    // listed at once.
    let inputs = resolve_inputs(node, kind, out, declared, ctx.problems);
    let ports: Vec<&Port> = match &inputs {
        Some(refs) => refs.iter().map(|r| &out[r.stage].stage.outputs()[r.port]).collect(),
        None => Vec::new(),
    };
    let built = (kind.parse)(node, ctx, &ports);
    let decl = match (built, inputs) {
        (Some(stage), Some(inputs)) => Some(StageDecl { id: id.clone(), kind, pos: node.pos, inputs, stage }),
        _ => None,
    };
    (id, decl)
}

/// Resolves `input: ref` (one slot; default the previous stage) or `inputs: {slot: ref}`.
fn resolve_inputs(
    node: &Node,
    kind: &StageKind,
    earlier: &[StageDecl],
    declared: &[(String, Option<usize>)],
    problems: &mut Problems,
) -> Option<Vec<InputRef>> {
    if kind.inputs.is_empty() {
        for key in ["input", "inputs"] {
            if let Some((k, _)) = node.get(key) {
                problems.at(k.pos, format!("a `{}` stage reads the drives and takes no `{key}`", kind.name));
                return None;
            }
        }
        return Some(Vec::new());
    }
    let mut texts: Vec<(Pos, Option<String>)> = Vec::new();
    match (node.get("input"), node.get("inputs")) {
        (Some((k, _)), Some(_)) => {
            problems.at(k.pos, "give either `input` or `inputs`, not both");
            return None;
        }
        (Some((_, v)), None) if kind.inputs.len() == 1 => texts.push((v.pos, v.as_str().map(String::from))),
        (Some((k, _)), None) => {
            let names: Vec<&str> = kind.inputs.iter().map(|s| s.name).collect();
            problems.at(
                k.pos,
                format!("a `{}` stage has several inputs: give `inputs:` with {}", kind.name, de::list(&names)),
            );
            return None;
        }
        (None, Some((_, v))) => {
            let Some(entries) = v.entries() else {
                problems.at(v.pos, format!("`inputs` maps input names to stages; found {}", v.shape()));
                return None;
            };
            let names: Vec<&str> = kind.inputs.iter().map(|s| s.name).collect();
            for (k, _) in entries {
                let name = k.as_str().unwrap_or("");
                if !names.contains(&name) {
                    problems.at(k.pos, unknown(name, &format!("input of a `{}` stage", kind.name), &names));
                    return None;
                }
            }
            for slot in kind.inputs {
                match v.get(slot.name) {
                    Some((_, r)) => texts.push((r.pos, r.as_str().map(String::from))),
                    None => {
                        problems.at(v.pos, format!("missing input `{}` of a `{}` stage", slot.name, kind.name));
                        return None;
                    }
                }
            }
        }
        (None, None) if kind.inputs.len() == 1 => texts.push((node.pos, declared.last().map(|s| s.0.clone()))),
        (None, None) => {
            let names: Vec<&str> = kind.inputs.iter().map(|s| s.name).collect();
            problems.at(node.pos, format!("a `{}` stage needs `inputs:` with {}", kind.name, de::list(&names)));
            return None;
        }
    }
    let mut refs = Vec::new();
    let mut ok = true;
    for ((pos, text), slot) in texts.into_iter().zip(kind.inputs) {
        match text {
            None => {
                problems.at(pos, "this stage needs an `input` and no stage comes before it");
                ok = false;
            }
            Some(text) => match resolve_input(&text, pos, earlier, declared, kind, slot, problems) {
                Some(r) => refs.push(r),
                None => ok = false,
            },
        }
    }
    ok.then_some(refs)
}

fn resolve_input(
    text: &str,
    pos: Pos,
    earlier: &[StageDecl],
    declared: &[(String, Option<usize>)],
    kind: &StageKind,
    slot: &InputSlot,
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
    let ports = earlier[idx].stage.outputs();
    let port_idx = match port {
        None => 0,
        Some(p) => match ports.iter().position(|q| q.name == p) {
            Some(i) => i,
            None => {
                let names: Vec<&str> = ports.iter().map(|q| q.name.as_str()).collect();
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
    if let Some(accepts) = slot.tables
        && !accepts.contains(&produced)
    {
        let what = if kind.inputs.len() > 1 {
            format!("input `{}` of a `{}` stage", slot.name, kind.name)
        } else {
            format!("a `{}` stage", kind.name)
        };
        problems.at(
            pos,
            format!(
                "{what} reads {}, but `{text}` produces {produced}",
                accepts.iter().map(|k| k.name()).collect::<Vec<_>>().join(" or ")
            ),
        );
        return None;
    }
    Some(InputRef { stage: idx, port: port_idx, mode: slot.mode })
}
