//! ONNX Runtime behind the `infer` stage: finding and loading the library (dynamically, so the
//! build never downloads one), opening a model with the run's thread budget and execution
//! provider, describing what a model takes and gives, and running it on float tensors.
//! No timely and no configuration parsing here.
//!
//! The library is looked for, in order: the path a pipeline gives (`runtime:`), the
//! `ORT_DYLIB_PATH` environment variable, the `onnxruntime` Python wheel that `python3` imports
//! (`onnxruntime/capi/libonnxruntime.so.*`, what `scripts/setup.sh` installs), and the system's
//! library folders. One library is loaded per process: the first one found wins.

pub mod prep;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{Tensor, ValueType};

/// The oldest ONNX Runtime this build talks to (`ort`'s `api-31`).
pub const MIN_VERSION: &str = "1.31";

/// The loaded library: where it came from, its version, and the environment sessions share.
pub struct Runtime {
    /// The library file.
    pub path: PathBuf,
    /// Its version string (`1.31.1`).
    pub version: String,
    env: Environment,
}

impl fmt::Debug for Runtime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ONNX Runtime {} ({})", self.version, self.path.display())
    }
}

static RUNTIME: OnceLock<Result<Runtime, String>> = OnceLock::new();
static LOADING: Mutex<()> = Mutex::new(());

/// Candidates for the library, in the order they are tried, each with where it came from.
fn candidates(explicit: Option<&Path>) -> Vec<(String, PathBuf)> {
    let mut c = Vec::new();
    if let Some(p) = explicit {
        c.push(("the pipeline's `runtime:`".to_string(), p.to_path_buf()));
        return c;
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        c.push(("ORT_DYLIB_PATH".into(), PathBuf::from(p)));
        return c;
    }
    if let Some(dir) = wheel_dir() {
        c.extend(newest_library(&dir.join("capi")).map(|p| ("the onnxruntime wheel of python3".into(), p)));
        if c.is_empty() {
            c.push(("the onnxruntime wheel of python3".into(), dir.join("capi/libonnxruntime.so.*")));
        }
    }
    for dir in ["/usr/local/lib", "/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib"] {
        c.extend(newest_library(Path::new(dir)).map(|p| ("the system library folders".into(), p)));
    }
    c
}

/// The `onnxruntime` package folder of `python3`, if it has one.
fn wheel_dir() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args(["-c", "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let dir = String::from_utf8(out.stdout).ok()?;
    (out.status.success() && !dir.trim().is_empty()).then(|| PathBuf::from(dir.trim()))
}

/// The `libonnxruntime.so*` of `dir` with the highest version.
fn newest_library(dir: &Path) -> Option<PathBuf> {
    let mut libs: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("libonnxruntime.so")))
        .collect();
    libs.sort_by_key(|p| {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        name.trim_start_matches("libonnxruntime.so")
            .split('.')
            .filter_map(|v| v.parse::<u32>().ok())
            .collect::<Vec<_>>()
    });
    libs.pop()
}

/// Loads ONNX Runtime (once per process) from `explicit`, or from where it is looked for. A
/// missing or too old library is an error that names every place looked at.
pub fn runtime(explicit: Option<&Path>) -> Result<&'static Runtime, String> {
    let _guard = LOADING.lock().unwrap_or_else(|e| e.into_inner());
    let loaded = RUNTIME.get_or_init(|| load(explicit));
    let rt = loaded.as_ref().map_err(Clone::clone)?;
    if let Some(p) = explicit {
        let same = std::fs::canonicalize(p).ok() == std::fs::canonicalize(&rt.path).ok();
        if !same {
            return Err(format!(
                "ONNX Runtime is already loaded from {} in this process; `runtime: {}` cannot load a second one",
                rt.path.display(),
                p.display()
            ));
        }
    }
    Ok(rt)
}

fn load(explicit: Option<&Path>) -> Result<Runtime, String> {
    let tried = candidates(explicit);
    let mut why = Vec::new();
    for (from, path) in &tried {
        if !path.is_file() {
            why.push(format!("{} ({from}): no such file", path.display()));
            continue;
        }
        match ort::init_from(path) {
            Ok(builder) => {
                let env = builder
                    .with_name("dashflow")
                    .build()
                    .map_err(|e| format!("ONNX Runtime {}: {e}", path.display()))?;
                return Ok(Runtime { path: path.clone(), version: version_of(path), env });
            }
            Err(e) => why.push(format!("{} ({from}): {e}", path.display())),
        }
    }
    if tried.is_empty() {
        why.push("ORT_DYLIB_PATH is not set, python3 imports no onnxruntime, and no libonnxruntime.so* is in /usr/local/lib or /usr/lib".into());
    }
    Err(format!(
        "no usable ONNX Runtime {MIN_VERSION} or newer: {}. Install the PyPI wheel (`pip install onnxruntime==1.31.1`, as scripts/setup.sh does), or point ORT_DYLIB_PATH or the stage's `runtime:` at libonnxruntime.so",
        why.join("; ")
    ))
}

/// The version a library's file name says (`libonnxruntime.so.1.31.1`, or what a link points
/// to); `ort` has already refused one older than [`MIN_VERSION`].
fn version_of(path: &Path) -> String {
    let real = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let name = real.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    match name.strip_prefix("libonnxruntime.so.") {
        Some(v) if !v.is_empty() => v.to_string(),
        _ => format!("{MIN_VERSION} or newer"),
    }
}

/// Where a model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    /// ONNX Runtime's CPU kernels.
    Cpu,
    /// NVIDIA GPUs, where the library was built with CUDA (the PyPI `onnxruntime-gpu` wheel).
    Cuda,
}

/// A tensor a model takes or gives: name, element type, and shape (`-1` where dynamic).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorInfo {
    /// Name.
    pub name: String,
    /// Element type (`f32`, `i64`, ...), or what the value is when it is no tensor.
    pub dtype: String,
    /// Dimensions, `-1` for a dynamic one.
    pub shape: Vec<i64>,
}

impl fmt::Display for TensorInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let dims: Vec<String> = self.shape.iter().map(|d| if *d < 0 { "?".into() } else { d.to_string() }).collect();
        write!(f, "`{}` {} [{}]", self.name, self.dtype, dims.join(", "))
    }
}

/// Lists tensors for an error message.
pub fn list(tensors: &[TensorInfo]) -> String {
    tensors.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
}

fn info(name: &str, ty: &ValueType) -> TensorInfo {
    match ty {
        ValueType::Tensor { ty, shape, .. } => {
            TensorInfo { name: name.into(), dtype: ty.to_string(), shape: shape.iter().copied().collect() }
        }
        other => TensorInfo { name: name.into(), dtype: other.to_string(), shape: Vec::new() },
    }
}

/// An output of a run: its name, shape and values.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// Output name.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub values: Vec<f32>,
}

/// An open model: one ONNX Runtime session (`run` takes `&mut self`: one per worker).
pub struct Model {
    session: Session,
    /// The model file.
    pub path: PathBuf,
    /// What it takes.
    pub inputs: Vec<TensorInfo>,
    /// What it gives.
    pub outputs: Vec<TensorInfo>,
}

impl fmt::Debug for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Model({}: inputs {}; outputs {})", self.path.display(), list(&self.inputs), list(&self.outputs))
    }
}

impl Model {
    /// Opens `path` with `threads` intra-op threads (the worker's share of the cores; idle
    /// threads sleep instead of spinning, so they leave the cores to decoding) on `provider`.
    pub fn open(rt: &Runtime, path: &Path, threads: usize, provider: Provider) -> Result<Model, String> {
        if !path.is_file() {
            let why = if path.exists() { "is not a file" } else { "does not exist" };
            return Err(format!("model `{}` {why}", path.display()));
        }
        let fail = |e: &dyn fmt::Display| format!("model `{}`: {e}", path.display());
        let mut b = Session::builder(&rt.env).map_err(|e| fail(&e))?;
        b = b.with_optimization_level(GraphOptimizationLevel::Level3).map_err(|e| fail(&e))?;
        b = b.with_intra_threads(threads.max(1)).map_err(|e| fail(&e))?;
        b = b.with_inter_threads(1).map_err(|e| fail(&e))?;
        b = b.with_intra_op_spinning(false).map_err(|e| fail(&e))?;
        if provider == Provider::Cuda {
            b = b.with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()]).map_err(|e| {
                format!(
                    "{}; the CUDA provider needs a library built with it (the PyPI `onnxruntime-gpu` wheel) and a GPU",
                    fail(&e)
                )
            })?;
        }
        let session = b.commit_from_file(path).map_err(|e| fail(&e))?;
        let inputs = session.inputs().iter().map(|o| info(o.name(), o.dtype())).collect();
        let outputs = session.outputs().iter().map(|o| info(o.name(), o.dtype())).collect();
        Ok(Model { session, path: path.to_path_buf(), inputs, outputs })
    }

    /// The input called `name`.
    pub fn input(&self, name: &str) -> Option<&TensorInfo> {
        self.inputs.iter().find(|t| t.name == name)
    }

    /// The output called `name`.
    pub fn output(&self, name: &str) -> Option<&TensorInfo> {
        self.outputs.iter().find(|t| t.name == name)
    }

    /// Runs the model on one float input, returning the float outputs called `wanted`.
    pub fn run(
        &mut self,
        input: &str,
        shape: &[usize],
        values: Vec<f32>,
        wanted: &[String],
    ) -> Result<Vec<Output>, String> {
        let fail = |e: &dyn fmt::Display| format!("model `{}`: {e}", self.path.display());
        let dims: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        let tensor = Tensor::from_array((dims, values)).map_err(|e| fail(&e))?;
        let outputs = self.session.run(ort::inputs![input => tensor]).map_err(|e| fail(&e))?;
        wanted
            .iter()
            .map(|name| {
                let v = outputs.get(name).ok_or_else(|| fail(&format!("gave no output `{name}`")))?;
                let (shape, data) = v.try_extract_tensor::<f32>().map_err(|e| fail(&e))?;
                Ok(Output {
                    name: name.clone(),
                    shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                    values: data.to_vec(),
                })
            })
            .collect()
    }
}
