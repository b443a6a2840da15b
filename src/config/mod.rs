//! Pipeline files, the layer below the stages: the YAML tree with positions, typed
//! deserialization, the problems a validation collects, the `drives:` section, and the context a
//! stage kind parses its keys in. Whole-file validation, which needs the stage registry, is in
//! [`crate::plan`].

pub mod de;
pub mod yaml;

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use de::{DeError, from_map_without, suggest};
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
    pub(crate) items: Vec<Diagnostic>,
    /// The stage problems are tagged with.
    pub(crate) stage: Option<String>,
    /// Positions of values with an unset `${VAR}`: their paths are not checked (reported once).
    pub(crate) unresolved: std::collections::HashSet<Pos>,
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

/// `unknown key `x`, did you mean `y`?`, or the list of what is known.
pub fn unknown(word: &str, what: &str, known: &[&str]) -> String {
    match suggest(word, known.iter().copied()) {
        Some(s) => format!("unknown {what} `{word}`, did you mean `{s}`?"),
        None => format!("unknown {what} `{word}`; expected one of {}", de::list(known)),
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
#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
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
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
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

/// Context stages validate in.
pub struct Ctx<'a> {
    /// Folder paths are relative to.
    pub dir: &'a Path,
    /// Problems found.
    pub problems: &'a mut Problems,
    /// DBC files already loaded (by resolved path).
    pub dbc_cache: &'a mut HashMap<PathBuf, Result<Arc<crate::can::dbc::Database>, String>>,
    /// The pipeline's `drives:` (source stages take their default globs from it).
    pub drives: &'a DrivesSpec,
    /// The pipeline's output folder (sinks write under it).
    pub output: &'a Path,
    /// How the tables are written (`output.format`).
    pub tables: &'a TableFormat,
    /// Warnings that do not stop the pipeline (DBC constructs not decoded, ...), for the run
    /// summary.
    pub warnings: &'a mut Vec<String>,
}

/// How a pipeline's tables are written (`output.format`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum TableFormat {
    /// Hive-partitioned Parquet folders under the output folder, committed by renames.
    #[default]
    Parquet,
    /// Delta Lake tables (`crate::run::delta`) under `root`: a URL (`s3://bucket/prefix`) or
    /// an absolute folder (by default the output folder).
    Delta {
        /// Where the tables are.
        root: String,
    },
}

impl TableFormat {
    /// Where the Delta table `name` is (`None` for Parquet folders).
    pub fn delta_location(&self, name: &str) -> Option<String> {
        match self {
            TableFormat::Parquet => None,
            TableFormat::Delta { root } if crate::run::store::is_url(Path::new(root)) => {
                Some(format!("{}/{name}", root.trim_end_matches('/')))
            }
            TableFormat::Delta { root } => Some(Path::new(root).join(name).to_string_lossy().into_owned()),
        }
    }

    /// The Delta table `name` (`None` for Parquet folders).
    pub fn delta_table(
        &self,
        name: &str,
    ) -> Option<Result<Arc<crate::run::delta::Table>, crate::run::delta::DeltaError>> {
        self.delta_location(name).map(|l| crate::run::delta::open(&l))
    }
}

impl Ctx<'_> {
    /// Resolves a path from the pipeline file relative to the file's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        let joined = if p.is_absolute() { p.to_path_buf() } else { self.dir.join(p) };
        normalize(&joined)
    }
}

/// `./x/./y` reads `x/y` and `pipelines/../data` reads `data`, in messages and tables. A `..`
/// takes back the folder before it only where that folder is not a symbolic link (through a
/// link, `..` leads to the link target's parent, so it stays).
pub fn normalize(joined: &Path) -> PathBuf {
    let mut clean = PathBuf::new();
    for c in joined.components() {
        use std::path::Component as C;
        match c {
            C::CurDir => {}
            C::ParentDir
                if matches!(clean.components().next_back(), Some(C::Normal(_)))
                    && !std::fs::symlink_metadata(&clean).is_ok_and(|m| m.file_type().is_symlink()) =>
            {
                clean.pop();
            }
            c => clean.push(c),
        }
    }
    if clean.as_os_str().is_empty() { PathBuf::from(".") } else { clean }
}

/// Parses a stage's own keys (all but `id`, `type`, `input`) into `T`, recording problems.
pub fn stage_config<T: for<'de> Deserialize<'de>>(node: &Node, problems: &mut Problems) -> Option<T> {
    const COMMON_STAGE_KEYS: &[&str] = &["id", "type", "input", "inputs"];
    match from_map_without::<T>(node, COMMON_STAGE_KEYS) {
        Ok(t) => Some(t),
        Err(e) => {
            problems.de(e, node);
            None
        }
    }
}

/// Runs `f` in a validation context over `drives` (a `drives:` section, as JSON) with `output`
/// as the pipeline's output, for the unit tests of stage kinds; returns what `f` returned and
/// the problems recorded.
#[cfg(test)]
pub(crate) fn with_test_ctx<R>(
    drives: serde_json::Value,
    output: &Path,
    f: impl FnOnce(&mut Ctx<'_>) -> R,
) -> (R, Vec<String>) {
    let mut problems = Problems::default();
    let (mut dbc_cache, mut warnings) = (HashMap::new(), Vec::new());
    let drives: DrivesSpec = serde_json::from_value(drives).expect("a drives section");
    let mut ctx = Ctx {
        dir: Path::new("."),
        problems: &mut problems,
        dbc_cache: &mut dbc_cache,
        drives: &drives,
        output,
        tables: &TableFormat::Parquet,
        warnings: &mut warnings,
    };
    let r = f(&mut ctx);
    (r, problems.items.into_iter().map(|d| d.message).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolved_paths_drop_dot_and_dot_dot_except_through_a_link() {
        let tmp = tempfile::tempdir().unwrap();
        let base = tmp.path();
        std::fs::create_dir_all(base.join("pipelines")).unwrap();
        std::fs::create_dir_all(base.join("deep/x")).unwrap();
        std::os::unix::fs::symlink(base.join("deep/x"), base.join("link")).unwrap();
        let mut problems = Problems::default();
        let (mut cache, mut warnings) = (HashMap::new(), Vec::new());
        let drives: DrivesSpec = serde_json::from_value(serde_json::json!({"path": "."})).unwrap();
        let dir = base.join("pipelines");
        let ctx = Ctx {
            dir: &dir,
            problems: &mut problems,
            dbc_cache: &mut cache,
            drives: &drives,
            output: base,
            tables: &TableFormat::Parquet,
            warnings: &mut warnings,
        };
        assert_eq!(ctx.resolve(Path::new("../data/./a.dbc")), base.join("data/a.dbc"));
        assert_eq!(ctx.resolve(Path::new("/abs/../x")), PathBuf::from("/x"));
        // Through a link `..` is the link target's parent: it stays.
        assert_eq!(ctx.resolve(Path::new("../link/../y")), base.join("link/../y"));
    }
}
