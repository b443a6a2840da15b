//! The LeRobot dataset v3.0 layout, assembled from the clips `lerobot_export` staged:
//!
//! ```text
//! ROOT/meta/info.json                       codebase_version v3.0, fps, features, splits, paths
//! ROOT/meta/stats.json                      min, max, mean, std, count per feature
//! ROOT/meta/tasks.parquet                   one task ("drive"), index = task string
//! ROOT/meta/episodes/chunk-000/file-000.parquet   one row per episode: length, where its rows
//!                                           and video are, and the dashflow clip it is
//! ROOT/data/chunk-CCC/file-000.parquet      the frames' rows: timestamp (= frame_index / fps),
//!                                           frame_index, episode_index, index, task_index,
//!                                           observation.state [speed, yaw rate, lead distance,
//!                                           lead relative speed], observation.lead_present,
//!                                           can_time_ns (the capture time on the CAN clock)
//! ROOT/videos/observation.images.front/chunk-CCC/file-FFF.mp4   one H.264 file per episode
//! ```
//!
//! Episodes are numbered in split order (train, validation, test, then others by name), then by
//! clip id; episode `e` is in chunk `e / 1000`, file `e % 1000`. Videos are hard links to the
//! staged files, so assembling again (after a rerun of some drives) costs no encoding.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray, RecordBatch,
    StringArray,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::video::encode::Mp4Spec;

/// Episodes per chunk folder.
pub const CHUNK: usize = 1000;
/// The camera's feature key.
pub const VIDEO_KEY: &str = "observation.images.front";
/// The names of `observation.state`'s axes.
pub const STATE_NAMES: [&str; 4] = ["speed_kmh", "yaw_rate_dps", "lead_distance_m", "lead_rel_speed_kmh"];

/// One frame's row, as staged.
#[derive(Debug, Clone, PartialEq)]
pub struct StagedRow {
    /// Position in the clip.
    pub frame_index: i64,
    /// Capture time on the CAN clock.
    pub can_time_ns: Option<i64>,
    /// `observation.state` (NaN where a label is unknown).
    pub state: [f32; 4],
    /// `observation.lead_present`.
    pub lead_present: Option<bool>,
}

/// Per-channel pixel statistics of a clip, on the [0, 1] scale LeRobot normalises images to.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ImageStats {
    /// Pixels per channel.
    pub count: u64,
    /// Sum per channel (of bytes).
    pub sum: [f64; 3],
    /// Sum of squares per channel (of bytes).
    pub sumsq: [f64; 3],
    /// Minimum per channel.
    pub min: [u8; 3],
    /// Maximum per channel.
    pub max: [u8; 3],
}

impl ImageStats {
    /// Adds one RGB frame: a histogram per channel (one increment a byte), folded into the
    /// sums, minimum and maximum (exactly what summing pixel by pixel gives, at under half the
    /// CPU: 3.2 % of a LeRobot export's run before, 1.5 % after).
    pub fn add(&mut self, rgb: &[u8]) {
        if self.count == 0 {
            self.min = [255; 3];
        }
        let mut h = [[0u32; 256]; 3];
        for px in rgb.chunks_exact(3) {
            h[0][px[0] as usize] += 1;
            h[1][px[1] as usize] += 1;
            h[2][px[2] as usize] += 1;
        }
        for (c, h) in h.iter().enumerate() {
            let (mut s, mut q) = (0u64, 0u64);
            for (v, &n) in h.iter().enumerate().filter(|(_, n)| **n > 0) {
                let (v, n) = (v as u64, n as u64);
                s += v * n;
                q += v * v * n;
                self.min[c] = self.min[c].min(v as u8);
                self.max[c] = self.max[c].max(v as u8);
            }
            self.sum[c] += s as f64;
            self.sumsq[c] += q as f64;
        }
        self.count += (rgb.len() / 3) as u64;
    }

    fn merge(&mut self, o: &ImageStats) {
        if o.count == 0 {
            return;
        }
        for c in 0..3 {
            self.min[c] = if self.count == 0 { o.min[c] } else { self.min[c].min(o.min[c]) };
            self.max[c] = self.max[c].max(o.max[c]);
            self.sum[c] += o.sum[c];
            self.sumsq[c] += o.sumsq[c];
        }
        self.count += o.count;
    }
}

/// What is staged beside a clip's video.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipMeta {
    /// The clip.
    pub clip_id: String,
    /// Its drive.
    pub drive: String,
    /// Its split, if the frames had one.
    pub split: Option<String>,
    /// `flip`, `reverse`, or none.
    pub augmentation: Option<String>,
    /// The clip an augmented one was made from.
    pub origin_clip: Option<String>,
    /// Frames.
    pub length: u64,
    /// Pixel statistics.
    pub image: ImageStats,
}

fn staged_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("frame_index", DataType::Int64, false),
        Field::new("can_time_ns", DataType::Int64, true),
        Field::new("observation.state", state_type(), false),
        Field::new("observation.lead_present", DataType::Boolean, true),
    ]))
}

fn state_type() -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), 4)
}

fn io(p: &Path) -> impl Fn(std::io::Error) -> String + '_ {
    move |e| format!("{}: {e}", p.display())
}

fn write_parquet(path: &Path, batch: &RecordBatch, kv: Option<Vec<KeyValue>>) -> Result<(), String> {
    let pq = |e: parquet::errors::ParquetError| format!("{}: {e}", path.display());
    let file = fs::File::create(path).map_err(io(path))?;
    let props = WriterProperties::builder().set_key_value_metadata(kv).build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(pq)?;
    w.write(batch).map_err(pq)?;
    w.close().map_err(pq)?;
    Ok(())
}

fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, String> {
    let pq = |e: parquet::errors::ParquetError| format!("{}: {e}", path.display());
    let r = ParquetRecordBatchReaderBuilder::try_new(fs::File::open(path).map_err(io(path))?).map_err(pq)?;
    r.build().map_err(pq)?.map(|b| b.map_err(|e| format!("{}: {e}", path.display()))).collect()
}

/// Writes a clip's rows (`<id>.parquet`) and metadata (`<id>.json`) into `dir`, beside its
/// video.
pub fn write_staged(dir: &Path, meta: &ClipMeta, rows: &[StagedRow]) -> Result<(), String> {
    let stem = crate::run::drive::partition_value(&meta.clip_id);
    let values: Vec<f32> = rows.iter().flat_map(|r| r.state).collect();
    let state = FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, true)),
        4,
        Arc::new(Float32Array::from(values)),
        None,
    )
    .map_err(|e| e.to_string())?;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.frame_index))),
        Arc::new(rows.iter().map(|r| r.can_time_ns).collect::<Int64Array>()),
        Arc::new(state),
        Arc::new(rows.iter().map(|r| r.lead_present).collect::<BooleanArray>()),
    ];
    let batch = RecordBatch::try_new(staged_schema(), cols).map_err(|e| e.to_string())?;
    write_parquet(&dir.join(format!("{stem}.parquet")), &batch, None)?;
    let path = dir.join(format!("{stem}.json"));
    fs::write(&path, serde_json::to_string(meta).expect("json")).map_err(io(&path))
}

/// A staged clip found when assembling.
struct Staged {
    meta: ClipMeta,
    dir: PathBuf,
    stem: String,
}

fn split_rank(split: Option<&str>) -> (u8, String) {
    let s = split.unwrap_or("");
    let rank = match s {
        "train" => 0,
        "validation" => 1,
        "test" => 2,
        _ => 3,
    };
    (rank, s.to_string())
}

fn staged(dir: &Path) -> Result<Vec<Staged>, String> {
    let mut out = Vec::new();
    let Ok(drives) = fs::read_dir(dir) else { return Ok(out) };
    for d in drives.filter_map(|e| e.ok()).map(|e| e.path()) {
        if !d.file_name().is_some_and(|n| n.to_string_lossy().starts_with("drive=")) {
            continue;
        }
        for f in fs::read_dir(&d).map_err(io(&d))?.filter_map(|e| e.ok()).map(|e| e.path()) {
            if f.extension().is_some_and(|e| e == "json") {
                let text = fs::read_to_string(&f).map_err(io(&f))?;
                let meta: ClipMeta = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", f.display()))?;
                let stem = f.file_stem().expect("a file").to_string_lossy().into_owned();
                out.push(Staged { meta, dir: d.clone(), stem });
            }
        }
    }
    out.sort_by(|a, b| {
        (split_rank(a.meta.split.as_deref()), &a.meta.clip_id)
            .cmp(&(split_rank(b.meta.split.as_deref()), &b.meta.clip_id))
    });
    Ok(out)
}

/// The statistics of a vector feature, one [`crate::domain::stats::Part`] per axis (Chan's merge, the
/// dataset statistics' own arithmetic): exact where the values hardly vary, as `can_time_ns`
/// (about 1.6e18 with a spread of seconds), where a naive sum of squares is all rounding.
#[derive(Debug, Clone)]
struct VecStats(Vec<crate::domain::stats::Part>);

impl VecStats {
    fn new(n: usize) -> Self {
        Self(vec![crate::domain::stats::Part::empty(0); n])
    }

    fn add(&mut self, k: usize, x: f64) {
        if !x.is_nan() {
            self.0[k].add(x, None);
        }
    }

    /// LeRobot's `stats.json` entry: per axis min, max, mean, the population std (numpy's
    /// default, as LeRobot computes it) and the count of values, which differs per axis where
    /// labels are missing (lead distance only with a lead car).
    fn json(&self) -> Value {
        let fin = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
        let (mut min, mut max, mut mean, mut std, mut count) = (vec![], vec![], vec![], vec![], vec![]);
        for p in &self.0 {
            let (m, _, lo, hi) = p.moments();
            min.push(fin(lo));
            max.push(fin(hi));
            mean.push(fin(m));
            std.push(fin(p.population_std()));
            count.push(json!(p.count));
        }
        json!({"min": min, "max": max, "mean": mean, "std": std, "count": count})
    }
}

/// Assembles the layout at `root` from every drive staged in `staging`; returns the
/// episodes. The new tree is built beside the old one and exchanged with it in one step
/// ([`crate::run::commit::replace_dir`]): a reader, or a kill, sees the old dataset or the new one,
/// never a mix.
// long: the LeRobot layout's files written in the order the format lists them, into one
// build folder that is exchanged at the end; the steps share the episode index being built.
pub fn assemble(root: &Path, staging: &Path, mp4: &Mp4Spec, robot_type: &str) -> Result<usize, String> {
    let clips = staged(staging)?;
    let build = crate::run::commit::build_path(root);
    if build.exists() {
        fs::remove_dir_all(&build).map_err(io(&build))?;
    }
    let fps = mp4.fps as f64;
    let mut episodes = EpisodeColumns::default();
    let mut data: BTreeMap<usize, Vec<RecordBatch>> = BTreeMap::new();
    let mut splits: BTreeMap<(u8, String), (usize, usize)> = BTreeMap::new();
    let mut state = VecStats::new(4);
    let mut lead = VecStats::new(1);
    let mut scalar: BTreeMap<&str, VecStats> =
        ["timestamp", "frame_index", "episode_index", "index", "task_index", "can_time_ns"]
            .map(|k| (k, VecStats::new(1)))
            .into();
    let mut image = ImageStats::default();
    let mut index = 0i64;
    for (e, c) in clips.iter().enumerate() {
        let (chunk, file) = (e / CHUNK, e % CHUNK);
        let video = build.join(format!("videos/{VIDEO_KEY}/chunk-{chunk:03}/file-{file:03}.mp4"));
        fs::create_dir_all(video.parent().expect("a folder")).map_err(io(&video))?;
        let staged_video = c.dir.join(format!("{}.mp4", c.stem));
        if fs::hard_link(&staged_video, &video).is_err() {
            fs::copy(&staged_video, &video).map_err(io(&staged_video))?;
        }
        let rows = read_parquet(&c.dir.join(format!("{}.parquet", c.stem)))?;
        let n: usize = rows.iter().map(|b| b.num_rows()).sum();
        for b in rows {
            let batch = episode_rows(&b, e as i64, index, fps)?;
            accumulate(&batch, &mut state, &mut lead, &mut scalar);
            index += b.num_rows() as i64;
            data.entry(chunk).or_default().push(batch);
        }
        image.merge(&c.meta.image);
        let span = splits.entry(split_rank(c.meta.split.as_deref())).or_insert((e, e));
        span.1 = e + 1;
        episodes.push(e, c, n, index, fps);
    }
    for (chunk, batches) in &data {
        let path = build.join(format!("data/chunk-{chunk:03}/file-000.parquet"));
        fs::create_dir_all(path.parent().expect("a folder")).map_err(io(&path))?;
        let all = arrow::compute::concat_batches(&batches[0].schema(), batches).map_err(|e| e.to_string())?;
        write_parquet(&path, &all, None)?;
    }
    let meta = build.join("meta");
    fs::create_dir_all(meta.join("episodes/chunk-000")).map_err(io(&meta))?;
    write_parquet(&meta.join("episodes/chunk-000/file-000.parquet"), &episodes.batch()?, None)?;
    write_tasks(&meta.join("tasks.parquet"))?;
    let total_frames = index;
    let splits_json: BTreeMap<String, String> = splits
        .into_iter()
        .map(|((_, name), (a, b))| (if name.is_empty() { "train".into() } else { name }, format!("{a}:{b}")))
        .collect();
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": clips.len(),
        "total_frames": total_frames,
        "total_tasks": 1,
        "chunks_size": CHUNK,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": mp4.fps,
        "splits": splits_json,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features(mp4),
    });
    let write_json =
        |p: PathBuf, v: &Value| fs::write(&p, serde_json::to_string_pretty(v).expect("json") + "\n").map_err(io(&p));
    write_json(meta.join("info.json"), &info)?;
    let mut stats = serde_json::Map::new();
    stats.insert("observation.state".into(), state.json());
    stats.insert("observation.lead_present".into(), lead.json());
    for (k, v) in &scalar {
        stats.insert((*k).into(), v.json());
    }
    stats.insert(VIDEO_KEY.into(), image_json(&image));
    write_json(meta.join("stats.json"), &Value::Object(stats))?;
    crate::run::commit::replace_dir(&build, root).map_err(|e| e.to_string())?;
    Ok(clips.len())
}

/// A staged batch with the episode's columns, in LeRobot's column order.
fn episode_rows(b: &RecordBatch, episode: i64, first_index: i64, fps: f64) -> Result<RecordBatch, String> {
    use arrow::array::AsArray;
    let n = b.num_rows();
    let frame = b.column(0).as_primitive::<arrow::datatypes::Int64Type>();
    let schema = Arc::new(Schema::new(vec![
        Field::new("observation.state", state_type(), false),
        Field::new("observation.lead_present", DataType::Boolean, true),
        Field::new("can_time_ns", DataType::Int64, true),
        Field::new("timestamp", DataType::Float32, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("index", DataType::Int64, false),
        Field::new("task_index", DataType::Int64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        b.column(2).clone(),
        b.column(3).clone(),
        b.column(1).clone(),
        Arc::new(Float32Array::from_iter_values(frame.values().iter().map(|&f| (f as f64 / fps) as f32))),
        b.column(0).clone(),
        Arc::new(Int64Array::from(vec![episode; n])),
        Arc::new(Int64Array::from_iter_values(first_index..first_index + n as i64)),
        Arc::new(Int64Array::from(vec![0; n])),
    ];
    RecordBatch::try_new(schema, cols).map_err(|e| e.to_string())
}

fn accumulate(b: &RecordBatch, state: &mut VecStats, lead: &mut VecStats, scalar: &mut BTreeMap<&str, VecStats>) {
    use arrow::array::{Array, AsArray};
    let st = b.column(0).as_fixed_size_list();
    let values = st.values().as_primitive::<arrow::datatypes::Float32Type>();
    for i in 0..b.num_rows() {
        for k in 0..4 {
            let j = i * 4 + k;
            if values.is_valid(j) {
                state.add(k, values.value(j) as f64);
            }
        }
    }
    let lp = b.column(1).as_boolean();
    for i in (0..b.num_rows()).filter(|&i| lp.is_valid(i)) {
        lead.add(0, if lp.value(i) { 1.0 } else { 0.0 });
    }
    for (name, s) in scalar.iter_mut() {
        let col = b.column_by_name(name).expect("episode column");
        let f: Vec<Option<f64>> = match col.data_type() {
            DataType::Float32 => {
                col.as_primitive::<arrow::datatypes::Float32Type>().iter().map(|v| v.map(f64::from)).collect()
            }
            _ => col.as_primitive::<arrow::datatypes::Int64Type>().iter().map(|v| v.map(|x| x as f64)).collect(),
        };
        for v in f.into_iter().flatten() {
            s.add(0, v);
        }
    }
}

fn image_json(s: &ImageStats) -> Value {
    let n = s.count.max(1) as f64;
    let ch = |f: &dyn Fn(usize) -> f64| (0..3).map(|c| json!([[f(c)]])).collect::<Vec<_>>();
    json!({
        "min": ch(&|c| s.min[c] as f64 / 255.0),
        "max": ch(&|c| s.max[c] as f64 / 255.0),
        "mean": ch(&|c| s.sum[c] / n / 255.0),
        "std": ch(&|c| ((s.sumsq[c] / n - (s.sum[c] / n).powi(2)).max(0.0)).sqrt() / 255.0),
        "count": [s.count],
    })
}

fn features(mp4: &Mp4Spec) -> Value {
    let scalar = |t: &str| json!({"dtype": t, "shape": [1], "names": null});
    json!({
        VIDEO_KEY: {
            "dtype": "video",
            "shape": [mp4.height, mp4.width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": mp4.height,
                "video.width": mp4.width,
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": false,
                "video.fps": mp4.fps,
                "video.channels": 3,
                "has_audio": false,
            },
        },
        "observation.state": {"dtype": "float32", "shape": [4], "names": STATE_NAMES},
        "observation.lead_present": scalar("bool"),
        "can_time_ns": scalar("int64"),
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    })
}

/// `meta/tasks.parquet`: the one task, with pandas' metadata making the task string the index
/// (how LeRobot reads it back with `pandas.read_parquet`).
fn write_tasks(path: &Path) -> Result<(), String> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "dashflow", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    });
    // In the Arrow schema's metadata, which is where pyarrow (and so pandas) reads it from.
    let schema = Arc::new(Schema::new_with_metadata(
        vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)],
        std::collections::HashMap::from([("pandas".to_string(), pandas.to_string())]),
    ));
    let cols: Vec<ArrayRef> = vec![Arc::new(Int64Array::from(vec![0])), Arc::new(StringArray::from(vec![TASK]))];
    let batch = RecordBatch::try_new(schema, cols).map_err(|e| e.to_string())?;
    write_parquet(path, &batch, None)
}

/// The task every episode has.
pub const TASK: &str = "drive";

#[derive(Default)]
struct EpisodeColumns {
    index: Vec<i64>,
    length: Vec<i64>,
    data_chunk: Vec<i64>,
    from: Vec<i64>,
    to: Vec<i64>,
    video_chunk: Vec<i64>,
    video_file: Vec<i64>,
    to_ts: Vec<f64>,
    clip: Vec<String>,
    drive: Vec<String>,
    split: Vec<Option<String>>,
    augmentation: Vec<Option<String>>,
    origin: Vec<Option<String>>,
}

impl EpisodeColumns {
    fn push(&mut self, e: usize, c: &Staged, n: usize, end_index: i64, fps: f64) {
        self.index.push(e as i64);
        self.length.push(n as i64);
        self.data_chunk.push((e / CHUNK) as i64);
        self.from.push(end_index - n as i64);
        self.to.push(end_index);
        self.video_chunk.push((e / CHUNK) as i64);
        self.video_file.push((e % CHUNK) as i64);
        self.to_ts.push(n as f64 / fps);
        self.clip.push(c.meta.clip_id.clone());
        self.drive.push(c.meta.drive.clone());
        self.split.push(c.meta.split.clone());
        self.augmentation.push(c.meta.augmentation.clone());
        self.origin.push(c.meta.origin_clip.clone());
    }

    fn batch(&self) -> Result<RecordBatch, String> {
        let n = self.index.len();
        let i64s = |v: &[i64]| Arc::new(Int64Array::from(v.to_vec())) as ArrayRef;
        let zeros = || Arc::new(Int64Array::from(vec![0; n])) as ArrayRef;
        let task_values = StringArray::from(vec![TASK; n]);
        let offsets = arrow::buffer::OffsetBuffer::from_lengths(vec![1; n]);
        let tasks = ListArray::try_new(
            Arc::new(Field::new("item", DataType::Utf8, true)),
            offsets,
            Arc::new(task_values),
            None,
        )
        .map_err(|e| e.to_string())?;
        let v = |k: &str| format!("videos/{VIDEO_KEY}/{k}");
        let text = |v: &[String]| Arc::new(StringArray::from(v.to_vec())) as ArrayRef;
        let opt = |v: &[Option<String>]| Arc::new(StringArray::from(v.to_vec())) as ArrayRef;
        let cols: Vec<(String, ArrayRef)> = vec![
            ("episode_index".into(), i64s(&self.index)),
            ("tasks".into(), Arc::new(tasks)),
            ("length".into(), i64s(&self.length)),
            ("data/chunk_index".into(), i64s(&self.data_chunk)),
            ("data/file_index".into(), zeros()),
            ("dataset_from_index".into(), i64s(&self.from)),
            ("dataset_to_index".into(), i64s(&self.to)),
            (v("chunk_index"), i64s(&self.video_chunk)),
            (v("file_index"), i64s(&self.video_file)),
            (v("from_timestamp"), Arc::new(Float64Array::from(vec![0.0; n]))),
            (v("to_timestamp"), Arc::new(Float64Array::from(self.to_ts.clone()))),
            ("meta/episodes/chunk_index".into(), zeros()),
            ("meta/episodes/file_index".into(), zeros()),
            ("dashflow/clip_id".into(), text(&self.clip)),
            ("dashflow/drive".into(), text(&self.drive)),
            ("dashflow/split".into(), opt(&self.split)),
            ("dashflow/augmentation".into(), opt(&self.augmentation)),
            ("dashflow/origin_clip".into(), opt(&self.origin)),
        ];
        RecordBatch::try_from_iter(cols).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The histogram's sums, minimum and maximum are those of adding pixel by pixel.
    #[test]
    fn image_statistics_are_exact() {
        let frames: Vec<Vec<u8>> =
            (0..3u32).map(|f| (0..300u32).map(|i| ((i * 37 + f * 11) % 251 + (i % 3) * 2) as u8).collect()).collect();
        let mut st = ImageStats::default();
        for f in &frames {
            st.add(f);
        }
        let (mut sum, mut sq, mut min, mut max) = ([0f64; 3], [0f64; 3], [255u8; 3], [0u8; 3]);
        for px in frames.iter().flat_map(|f| f.chunks_exact(3)) {
            for c in 0..3 {
                sum[c] += px[c] as f64;
                sq[c] += (px[c] as f64).powi(2);
                min[c] = min[c].min(px[c]);
                max[c] = max[c].max(px[c]);
            }
        }
        assert_eq!((st.sum, st.sumsq, st.min, st.max, st.count), (sum, sq, min, max, 300));
    }

    // `meta/stats.json` took the std as sqrt(sum of squares / n - mean^2): for `can_time_ns`
    // (about 1.6e18, spread over seconds) that is all rounding. And it had one `count` for the
    // whole state vector, though lead distance is known only with a lead car.
    #[test]
    fn stats_are_exact_for_large_values_and_count_each_axis() {
        let mut t = VecStats::new(1);
        let n = 1000u64;
        for k in 0..n {
            t.add(0, 1.6e18 + k as f64 * 1e8);
        }
        let j = t.json();
        let want = 1e8 * (((n * n - 1) as f64) / 12.0).sqrt();
        let got = j["std"][0].as_f64().unwrap();
        assert!((got - want).abs() / want < 1e-6, "std {got} against {want}");
        let mut state = VecStats::new(4);
        for i in 0..10 {
            state.add(0, i as f64);
            state.add(1, 1.0);
            state.add(2, if i < 3 { 20.0 } else { f64::NAN });
        }
        assert_eq!(state.json()["count"], json!([10, 10, 3, 0]));
        assert_eq!(state.json()["std"][1], json!(0.0));
    }
}
