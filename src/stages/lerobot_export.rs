//! `lerobot_export`: the clips in the LeRobot dataset v3.0 layout (what Hugging Face's
//! robot-learning tools read), one episode per clip, train and validation as its splits.
//!
//! ```yaml
//! - id: lerobot
//!   type: lerobot_export
//!   input: augment.frames       # clip frames with decoded pixels
//!   path: lerobot               # under the pipeline's output
//!   gop: 5                      # frames from one key frame to the next
//!   bitrate_kbps: 1000
//!   robot_type: car
//! ```
//!
//! While the run goes, each worker encodes its drives' clips (H.264 MP4, yuv420p, the index at
//! the front) and their label rows into a staging folder, committed per drive like a table
//! (`OUT/_staging/<path>/drive=D/`, outside the dataset's tree). After the run, the layout is assembled from every staged
//! drive (see [`crate::sinks::lerobot`]): episodes numbered in split order, then clip id, so
//! the export is the same for any number of workers.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float64Type, TimestampNanosecondType, UInt32Type};
use serde::Deserialize;

use super::StageKind;
use crate::config::yaml::Node;
use crate::config::{Ctx, stage_config};
use crate::run::drive::partition_value;
use crate::sinks::lerobot::{ClipMeta, ImageStats, StagedRow};
use crate::stage::{
    Counter, DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage, StageCounts, WorkerCtx,
};
use crate::video::encode::{Mp4Spec, Mp4Writer};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "lerobot_export",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<ExportSpec>,
    counters: &[&EPISODES],
};

/// Episodes written.
pub static EPISODES: Counter = Counter { name: "lerobot_episodes", about: "episodes written to the LeRobot dataset" };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct ExportSpec {
    /// The dataset's folder, under the pipeline's output.
    #[serde(default = "default_path")]
    path: PathBuf,
    /// Frames from one key frame to the next in the episodes' videos.
    #[serde(default = "default_gop")]
    gop: u32,
    /// The episodes' video bitrate.
    #[serde(default = "default_kbps")]
    bitrate_kbps: u32,
    /// `robot_type` in `meta/info.json`.
    #[serde(default = "default_robot")]
    robot_type: String,
}

fn default_path() -> PathBuf {
    "lerobot".into()
}
fn default_gop() -> u32 {
    5
}
fn default_kbps() -> u32 {
    1000
}
fn default_robot() -> String {
    "car".into()
}

/// Columns the export reads.
const NEEDED: [&str; 9] = [
    "clip_id",
    "clip_frame",
    "can_time",
    "speed_kmh",
    "yaw_rate_dps",
    "lead_present",
    "lead_distance_m",
    "lead_rel_speed_kmh",
    "pixels",
];

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: ExportSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    let mut ok = true;
    for col in NEEDED {
        if input.schema.field_with_name(col).is_err() {
            ctx.problems.at(
                node.pos,
                format!("input `{}` has no `{col}`: export the `frames` of a `clip` (or `augment`) stage with decoded pixels", input.name),
            );
            ok = false;
        }
    }
    let shape = input.schema.field_with_name("pixels").ok().and_then(|f| {
        let v: Vec<u32> = serde_json::from_str(f.metadata().get("dashflow.shape")?).ok()?;
        matches!(v[..], [_, _, 3]).then(|| (v[0], v[1]))
    });
    let fps = input.schema.metadata().get("dashflow.fps").and_then(|f| f.parse::<f64>().ok());
    let fps = match fps {
        Some(f) if f >= 1.0 && f.fract() == 0.0 => Some(f as u32),
        _ => {
            ctx.problems.at(
                node.pos,
                format!("input `{}` has no whole frame rate (`dashflow.fps`): LeRobot needs one", input.name),
            );
            None
        }
    };
    if spec.gop == 0 || spec.bitrate_kbps == 0 {
        ctx.problems.at(node.pos, "`gop` and `bitrate_kbps` must be at least 1");
        ok = false;
    }
    let (Some((height, width)), Some(fps), true) = (shape, fps, ok) else { return None };
    if height % 2 == 1 || width % 2 == 1 {
        ctx.problems.at(node.pos, format!("frames of {width} x {height}: H.264 in yuv420p needs even sizes"));
        return None;
    }
    let root = ctx.output.join(&spec.path);
    let staging = crate::run::commit::staging_dir(ctx.output, &root);
    let mp4 = Mp4Spec { width, height, fps, gop: spec.gop, bitrate: spec.bitrate_kbps.saturating_mul(1000) };
    Some(Arc::new(LerobotExport { root, staging, mp4, robot_type: spec.robot_type, ports: [] }))
}

/// The validated stage.
#[derive(Debug)]
pub struct LerobotExport {
    root: PathBuf,
    /// Where drives are staged (`OUT/_staging/<path>/drive=D`), outside the dataset's tree.
    staging: PathBuf,
    mp4: Mp4Spec,
    robot_type: String,
    ports: [Port; 0],
}

impl Stage for LerobotExport {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = Report::default();
        let n = c.get(&EPISODES);
        r.field(EPISODES.name, n);
        r.line(format!("episodes:    {n} in the LeRobot dataset"));
        r
    }

    fn instantiate(&self, worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(ExportOp {
            staging: self.staging.clone(),
            mp4: self.mp4,
            drives: HashMap::new(),
            stop: worker.stop.clone(),
        }))
    }

    fn finish_run(&self) -> Result<Option<String>, String> {
        let n = crate::sinks::lerobot::assemble(&self.root, &self.staging, &self.mp4, &self.robot_type)?;
        Ok(Some(format!("LeRobot v3.0 dataset of {n} episodes in {}", self.root.display())))
    }
}

/// A clip being encoded.
struct OpenClip {
    meta: ClipMeta,
    writer: Mp4Writer,
    rows: Vec<StagedRow>,
    stats: ImageStats,
}

/// A drive being staged.
struct Staging {
    tmp: PathBuf,
    clip: Option<OpenClip>,
    failed: bool,
    clips: usize,
    /// Clips left out, and why (reported at the drive's end).
    left_out: Vec<String>,
}

struct ExportOp {
    staging: PathBuf,
    mp4: Mp4Spec,
    drives: HashMap<u64, Staging>,
    stop: crate::stage::StopFlag,
}

impl ExportOp {
    fn staging(&mut self, drive: &DriveCtx) -> &mut Staging {
        let tmp = crate::run::commit::tmp_path(&self.staging, &format!("drive={}", partition_value(&drive.id)));
        self.drives.entry(drive.seq).or_insert_with(|| Staging {
            tmp,
            clip: None,
            failed: false,
            clips: 0,
            left_out: Vec::new(),
        })
    }

    fn rows(&mut self, drive: &DriveCtx, batch: &RecordBatch) -> Result<(), String> {
        let mp4 = self.mp4;
        let s = self.staging(drive);
        if s.failed {
            return Ok(());
        }
        let col = |n: &str| batch.column_by_name(n);
        let ids = col("clip_id").expect("checked").as_string::<i32>();
        let frame = col("clip_frame").expect("checked").as_primitive::<UInt32Type>();
        let can = col("can_time").expect("checked").as_primitive::<TimestampNanosecondType>();
        let num = |n: &str| col(n).expect("checked").as_primitive::<Float64Type>().clone();
        let (speed, yaw, dist, rel) =
            (num("speed_kmh"), num("yaw_rate_dps"), num("lead_distance_m"), num("lead_rel_speed_kmh"));
        let lead = col("lead_present").expect("checked").as_boolean();
        let pixels = col("pixels").expect("checked").as_fixed_size_binary();
        let text = |n: &str, i: usize| {
            col(n).and_then(|c| c.as_string_opt::<i32>()).filter(|c| c.is_valid(i)).map(|c| c.value(i).to_string())
        };
        for i in 0..batch.num_rows() {
            let id = ids.value(i);
            if s.clip.as_ref().is_none_or(|c| c.meta.clip_id != id) {
                if let Some(done) = s.clip.take() {
                    close(s, done)?;
                }
                std::fs::create_dir_all(&s.tmp).map_err(|e| format!("{}: {e}", s.tmp.display()))?;
                let file = s.tmp.join(format!("{}.mp4", partition_value(id)));
                s.clip = Some(OpenClip {
                    meta: ClipMeta {
                        clip_id: id.to_string(),
                        drive: drive.id.to_string(),
                        split: text("split", i),
                        augmentation: text("augmentation", i),
                        origin_clip: text("origin_clip", i),
                        length: 0,
                        image: ImageStats::default(),
                    },
                    writer: Mp4Writer::create(&file, mp4)?,
                    rows: Vec::new(),
                    stats: ImageStats::default(),
                });
            }
            let c = s.clip.as_mut().expect("open clip");
            let f = |a: &arrow::array::Float64Array| if a.is_valid(i) { a.value(i) as f32 } else { f32::NAN };
            c.rows.push(StagedRow {
                frame_index: frame.value(i) as i64,
                can_time_ns: can.is_valid(i).then(|| can.value(i)),
                state: [f(&speed), f(&yaw), f(&dist), f(&rel)],
                lead_present: lead.is_valid(i).then(|| lead.value(i)),
            });
            let px = pixels.value(i);
            c.stats.add(px);
            c.writer.push(px)?;
        }
        Ok(())
    }
}

/// Finishes a clip's video and writes its rows and metadata beside it; a clip with a frame
/// whose `lead_present` is unknown is left out (its video removed) and noted: LeRobot's readers
/// take `observation.lead_present` as a tensor, and one null crashes a PyTorch `DataLoader`
/// over the whole dataset.
fn close(s: &mut Staging, mut c: OpenClip) -> Result<(), String> {
    c.writer.finish()?;
    let unknown = c.rows.iter().filter(|r| r.lead_present.is_none()).count();
    if unknown > 0 {
        let video = s.tmp.join(format!("{}.mp4", partition_value(&c.meta.clip_id)));
        std::fs::remove_file(&video).map_err(|e| format!("{}: {e}", video.display()))?;
        s.left_out.push(format!(
            "clip {} not exported: {unknown} of its {} frames have no `lead_present` (LeRobot readers take it as a tensor)",
            c.meta.clip_id,
            c.rows.len()
        ));
        return Ok(());
    }
    c.meta.length = c.rows.len() as u64;
    c.meta.image = c.stats;
    crate::sinks::lerobot::write_staged(&s.tmp, &c.meta, &c.rows)?;
    s.clips += 1;
    Ok(())
}

impl Operator for ExportOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, out: &mut Out) {
        if let Err(e) = self.rows(drive, batch) {
            let s = self.staging(drive);
            s.failed = true;
            s.clip = None;
            out.issue(Issue::new(drive, Reason::WriteFailed, e));
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(mut s) = self.drives.remove(&drive.seq) else { return };
        let dest = self.staging.join(format!("drive={}", partition_value(&drive.id)));
        let result = (|| {
            if s.failed || self.stop.is_set() {
                return Err(String::new());
            }
            if let Some(c) = s.clip.take() {
                close(&mut s, c)?;
            }
            if s.clips == 0 {
                if dest.exists() {
                    std::fs::remove_dir_all(&dest).map_err(|e| format!("{}: {e}", dest.display()))?;
                }
                return Ok(());
            }
            crate::run::commit::replace_dir(&s.tmp, &dest).map_err(|e| e.to_string())
        })();
        for why in std::mem::take(&mut s.left_out) {
            out.issue(Issue::new(drive, Reason::StageFailed, why));
        }
        match result {
            Ok(()) => out.count(&EPISODES, s.clips as i64),
            Err(e) => {
                let _ = std::fs::remove_dir_all(&s.tmp);
                if !e.is_empty() {
                    out.issue(Issue::new(drive, Reason::CommitFailed, e));
                }
            }
        }
    }
}
