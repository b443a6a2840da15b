//! Generated drives with known ground truth: a scripted trajectory; CAN frames encoded through a
//! DBC at the real RAV4 logs' message rates and habits; the dashcam view of the same drive
//! rendered and encoded as H.264 MP4 files named after their start time on the camera's clock;
//! the true kinematics and events as Parquet, and `synth.json` with the clocks and the files.
//! Deterministic from the seed: two runs write the same bytes.
//!
//! Each drive folder holds:
//! - `can.csv` (libpanda CSV) and/or `can.log` (candump), see [`CanFormat`];
//! - `front_YYYY-MM-DD_HH-MM-SS.mp4`, one per [`VideoSpec::file_seconds`];
//! - `ground_truth.parquet` (the truth on the CAN clock's 2 ms grid), `events.parquet`;
//! - `synth.json`: the CAN clock's start, the camera clock's offset from it (camera time = CAN
//!   time + `camera_offset_ns`), and each video file's start, first frame and frame count.
//!
//! Frame `i` of the drive (counting across files, burned into its top-left corner, see
//! [`render`]) shows the truth at CAN time `video_start_ns + i * 1e9 / fps - camera_offset_ns`
//! (integer ns, rounded down).

pub mod render;
pub mod video;

use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, StringArray, TimestampNanosecondArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;

use crate::can::dbc::{Database, DbcLoadError, MessageLayout};
use crate::can::encode;
use crate::can::time_type;
pub use video::VideoSpec;

/// The project's own DBC with the RAV4 layouts of the five signals.
pub const DEFAULT_DBC: &str = include_str!("../../pipelines/demo/dashflow_demo.dbc");

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// Number of drives.
    pub drives: usize,
    /// Minutes per drive.
    pub minutes: f64,
    /// Seed of everything random.
    pub seed: u64,
    /// A DBC to encode through (default: [`DEFAULT_DBC`]); it must define SPEED.SPEED,
    /// KINEMATICS.YAW_RATE and DSU_CRUISE.LEAD_DISTANCE / REL_SPEED like the RAV4's.
    pub dbc: Option<PathBuf>,
    /// Inject faults: malformed lines in every log; a power cut on the last drive (its CAN log
    /// cut mid-line, its last video file cut before the `moov` index); the first drive's second
    /// video file (or only one) missing.
    pub faults: bool,
    /// The dashcam video; `None` writes none.
    pub video: Option<VideoSpec>,
    /// Which CAN log formats each drive gets.
    pub can_format: CanFormat,
    /// Files encoded at once (0: one per core).
    pub threads: usize,
    /// What the drives do, see [`Script`].
    pub script: Script,
}

/// The kind of drive scripted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Script {
    /// Cruising at one speed per drive (70 to 110 km/h), broken by the scripted events.
    #[default]
    Highway,
    /// Straight on at one speed: no turns, stops or other events (nothing a clock alignment
    /// could match).
    Cruise,
    /// The scripted events over a speed that varies within the drive (accelerations to and
    /// from cruise speeds drawn from 0 to 130 km/h, slow traffic), gentle curves of either hand
    /// between the events (not events: under the turn rules' heading change), and scenery
    /// drawn from the seed (colours, lane markings, roadside posts): data to learn from, where
    /// a model cannot score by recognising the drive.
    Varied,
    /// Town driving at 25 to 55 km/h: junction turns at 10 to 25 km/h, lane changes at 40 to
    /// 55 km/h, stops at lights with creeping in the queue, and the manoeuvres that are no
    /// event of the default rules (negatives in `events.parquet`): S-bends at 3 to 40 km/h,
    /// the slow bends of a parking manoeuvre, creeping at 1 to 1.8 km/h.
    Urban,
    /// Highway drives and urban drives in turn (the first highway).
    Mixed,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            drives: 2,
            minutes: 1.0,
            seed: 1,
            dbc: None,
            faults: false,
            video: Some(VideoSpec::default()),
            can_format: CanFormat::Alternate,
            threads: 0,
            script: Script::Highway,
        }
    }
}

/// CAN log formats of the generated drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum CanFormat {
    /// libpanda CSV for even drives, candump for odd ones.
    #[default]
    Alternate,
    /// libpanda CSV (`can.csv`) only.
    Csv,
    /// candump (`can.log`) only.
    Candump,
    /// Both, with the same frames.
    Both,
}

/// Errors while generating.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SynthError {
    /// Writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The DBC could not be used.
    #[error(transparent)]
    Dbc(#[from] DbcLoadError),
    /// The DBC lacks a message or signal the generator writes.
    #[error("the DBC has no {0}")]
    Missing(String),
    /// Parquet failure.
    #[error(transparent)]
    Parquet(#[from] parquet::errors::ParquetError),
    /// Encoding a video file failed.
    #[error("{path}: {message}")]
    Video {
        /// The video file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The configuration cannot be generated.
    #[error("{0}")]
    Config(String),
}

/// splitmix64: small, fast and fully determined by the seed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }
}

/// A scripted event of a drive, or a manoeuvre that is none (a negative).
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// `stop`, `start`, `hard_brake`, `left_turn`, `right_turn`, `lane_change_left`,
    /// `lane_change_right`, `lead_appears`, `lead_closes_in`, `overtake`, `lead_disappears`; of
    /// a negative `s_bend`, `parking` or `creep`.
    pub kind: &'static str,
    /// Start, seconds from the drive start.
    pub start_s: f64,
    /// End, seconds from the drive start.
    pub end_s: f64,
    /// A manoeuvre during which no event of the default rules holds.
    pub negative: bool,
}

impl Event {
    fn new(kind: &'static str, start_s: f64, end_s: f64) -> Self {
        Self { kind, start_s, end_s, negative: false }
    }
}

/// The true kinematics at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// km/h.
    pub speed_kmh: f64,
    /// deg/s, positive is a right turn.
    pub yaw_rate_dps: f64,
    /// Lead car distance in m, `None` without a lead car.
    pub lead_distance_m: Option<f64>,
    /// Lead relative speed in km/h (lead minus ego), `None` without a lead car.
    pub lead_rel_speed_kmh: Option<f64>,
}

/// A drive's script: a list of events and the trajectory they make.
#[derive(Debug, Clone)]
pub struct Trajectory {
    /// Length in seconds.
    pub seconds: f64,
    /// Events in time order.
    pub events: Vec<Event>,
    cruise_kmh: f64,
    /// Knots `(s, km/h)` of a speed that varies (smoothstep between them); empty: `cruise_kmh`.
    profile: Vec<(f64, f64)>,
    /// Gentle curves between the events, `(start s, end s, peak deg/s)`: not events. (Of an
    /// urban drive, every yaw lobe.)
    curves: Vec<(f64, f64, f64)>,
    /// The speed and yaw rate come from `profile` and `curves` alone, not from the events.
    urban: bool,
}

fn smooth(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl Trajectory {
    /// A random script of `seconds`: cruising broken by stops, hard braking, turns, lane
    /// changes, and a lead car that appears, follows, closes in, is overtaken and disappears.
    pub fn new(seconds: f64, rng: &mut Rng) -> Self {
        let mut events = Vec::new();
        let mut t = rng.range(3.0, 8.0);
        let kinds = ["stop", "hard_brake", "left_turn", "right_turn", "lane_change_left", "lane_change_right", "lead"];
        while t < seconds - 10.0 {
            let kind = kinds[(rng.next_u64() % kinds.len() as u64) as usize];
            let len = match kind {
                "stop" => rng.range(8.0, 14.0),
                "hard_brake" => rng.range(2.0, 3.0),
                "left_turn" | "right_turn" => rng.range(4.0, 7.0),
                "lane_change_left" | "lane_change_right" => rng.range(3.0, 5.0),
                _ => rng.range(12.0, 20.0),
            };
            let end = (t + len).min(seconds - 1.0);
            if kind == "lead" {
                let q = (end - t) / 4.0;
                events.push(Event::new("lead_appears", t, t + q));
                events.push(Event::new("lead_closes_in", t + q, t + 2.0 * q));
                events.push(Event::new("overtake", t + 2.0 * q, t + 3.0 * q));
                events.push(Event::new("lead_disappears", t + 3.0 * q, end));
            } else {
                events.push(Event::new(kind, t, end));
                if kind == "stop" {
                    // Pulling away: the last 35 % of the stop (see `at`).
                    events.push(Event::new("start", t + 0.65 * (end - t), end));
                }
            }
            t = end + rng.range(2.0, 6.0);
        }
        let cruise_kmh = rng.range(70.0, 110.0);
        Self { seconds, events, cruise_kmh, profile: Vec::new(), curves: Vec::new(), urban: false }
    }

    /// A town drive of `seconds` (see [`Script::Urban`]).
    pub fn urban(seconds: f64, rng: &mut Rng) -> Self {
        let mut town = Town::new(rng.range(25.0, 50.0));
        town.hold(rng.range(3.0, 8.0));
        // Every manoeuvre ends within 40 s.
        while town.t < seconds - 40.0 {
            match rng.next_u64() % 6 {
                0 => town.junction_turn(rng),
                1 => town.lane_change(rng),
                2 => town.stop(rng, false),
                3 => town.stop(rng, true),
                4 => town.bends(rng, "s_bend", (3.0, 40.0), 2..4, (18.0, 28.0), (2.5, 4.5)),
                _ => town.bends(rng, "parking", (3.0, 15.0), 2..5, (5.0, 15.0), (1.5, 3.0)),
            }
            town.hold(rng.range(2.0, 6.0));
            if rng.f64() < 0.5 {
                town.go(rng.range(25.0, 55.0), rng.range(0.8, 1.6));
                town.hold(rng.range(1.0, 3.0));
            }
        }
        town.hold(seconds - town.t + 1.0);
        town.events.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
        Self { seconds, events: town.events, cruise_kmh: 0.0, profile: town.profile, curves: town.curves, urban: true }
    }

    /// Straight on at one speed for `seconds`: no events.
    pub fn cruise(seconds: f64, rng: &mut Rng) -> Self {
        let cruise_kmh = rng.range(70.0, 110.0);
        Self { seconds, events: Vec::new(), cruise_kmh, profile: Vec::new(), curves: Vec::new(), urban: false }
    }

    /// The events of [`Self::new`] over a speed that varies within the drive, with gentle
    /// curves between the events (see [`Script::Varied`]).
    pub fn varied(seconds: f64, rng: &mut Rng) -> Self {
        let mut traj = Self::new(seconds, rng);
        // Hold a speed for 8 to 35 s, then go to another at 0.8 to 2.5 m/s^2: cruise speeds
        // from 0 to 130 km/h, one time in five slow traffic under 30 km/h.
        let (mut t, mut v) = (0.0, rng.range(0.0, 130.0));
        traj.profile.push((0.0, v));
        while t < seconds {
            t += rng.range(8.0, 35.0);
            traj.profile.push((t, v));
            let next = if rng.f64() < 0.2 { rng.range(0.0, 30.0) } else { rng.range(0.0, 130.0) };
            t += ((next - v).abs() / 3.6 / rng.range(0.8, 2.5)).max(2.0);
            v = next;
            traj.profile.push((t, v));
        }
        // Curves of 1 to 4 deg/s at their peak over 6 to 20 s: at most 20 degrees in 5 s, a
        // bend of the road, not a turn; never within a second of an event.
        let mut t = rng.range(2.0, 10.0);
        while t < seconds - 6.0 {
            let end = (t + rng.range(6.0, 20.0)).min(seconds);
            let peak = rng.range(1.0, 4.0) * if rng.f64() < 0.5 { -1.0 } else { 1.0 };
            if !traj.events.iter().any(|e| e.start_s < end + 1.0 && e.end_s > t - 1.0) {
                traj.curves.push((t, end, peak));
            }
            t = end + rng.range(4.0, 25.0);
        }
        traj
    }

    /// The speed before events, km/h.
    fn base_kmh(&self, t: f64) -> f64 {
        let k = self.profile.partition_point(|p| p.0 <= t);
        match (k.checked_sub(1).and_then(|i| self.profile.get(i)), self.profile.get(k)) {
            (Some(&(t0, v0)), Some(&(t1, v1))) => v0 + (v1 - v0) * smooth((t - t0) / (t1 - t0)),
            (Some(&(_, v)), None) | (None, Some(&(_, v))) => v,
            (None, None) => self.cruise_kmh,
        }
    }

    /// The truth at `t` seconds from the start.
    pub fn at(&self, t: f64) -> Truth {
        let mut speed = self.base_kmh(t);
        let mut yaw = 0.0;
        for &(a, b, peak) in &self.curves {
            if t >= a && t <= b {
                yaw = peak * (std::f64::consts::PI * (t - a) / (b - a)).sin();
            }
        }
        let mut lead = None;
        for e in self.events.iter().filter(|_| !self.urban) {
            if t < e.start_s || t > e.end_s {
                continue;
            }
            let u = (t - e.start_s) / (e.end_s - e.start_s);
            match e.kind {
                // Slow to a standstill, wait, pull away.
                "stop" => speed *= 1.0 - smooth((u / 0.35).min(1.0)) + smooth(((u - 0.65) / 0.35).max(0.0)),
                "hard_brake" => speed *= 1.0 - 0.6 * smooth(u * 2.0) + 0.6 * smooth(u * 2.0 - 1.0),
                "left_turn" => yaw = -18.0 * (std::f64::consts::PI * u).sin(),
                "right_turn" => yaw = 18.0 * (std::f64::consts::PI * u).sin(),
                "lane_change_left" => yaw = -4.0 * (2.0 * std::f64::consts::PI * u).sin(),
                "lane_change_right" => yaw = 4.0 * (2.0 * std::f64::consts::PI * u).sin(),
                "lead_appears" => lead = Some((80.0 - 30.0 * u, -2.0)),
                "lead_closes_in" => lead = Some((50.0 - 35.0 * u, -8.0)),
                "overtake" => lead = Some((15.0 + 10.0 * u, 6.0)),
                "lead_disappears" => lead = Some((25.0 + 60.0 * u, 12.0)),
                _ => {}
            }
        }
        Truth {
            speed_kmh: speed.max(0.0),
            yaw_rate_dps: yaw,
            lead_distance_m: lead.map(|l| l.0),
            lead_rel_speed_kmh: lead.map(|l| l.1),
        }
    }
}

/// An urban script as it is written: the time so far, the speed there, and the knots, yaw
/// lobes and events of the manoeuvres.
struct Town {
    t: f64,
    v: f64,
    profile: Vec<(f64, f64)>,
    curves: Vec<(f64, f64, f64)>,
    events: Vec<Event>,
}

impl Town {
    fn new(v: f64) -> Self {
        Self { t: 0.0, v, profile: vec![(0.0, v)], curves: Vec::new(), events: Vec::new() }
    }

    /// Holds the speed for `s` seconds.
    fn hold(&mut self, s: f64) {
        self.t += s;
        self.profile.push((self.t, self.v));
    }

    /// Goes to `v` km/h at `accel` m/s^2 on average (at least 1.5 s): smoothstep, which peaks
    /// at 1.5 times that (under 1.6 on average, no braking but a stop's is a hard brake's
    /// 2.7 m/s^2).
    fn go(&mut self, v: f64, accel: f64) {
        self.t += ((v - self.v).abs() / 3.6 / accel).max(1.5);
        self.v = v;
        self.profile.push((self.t, v));
    }

    /// A yaw lobe (half a sine) from now, of `s` seconds, turning by `deg` (negative: left).
    fn lobe(&mut self, s: f64, deg: f64) {
        self.curves.push((self.t, self.t + s, deg * std::f64::consts::PI / (2.0 * s)));
        self.hold(s);
    }

    fn event(&mut self, kind: &'static str, start_s: f64, negative: bool) {
        self.events.push(Event { kind, start_s, end_s: self.t, negative });
    }

    /// Slows to 10 to 25 km/h and turns by 60 to 95 degrees over 5 to 9 s.
    fn junction_turn(&mut self, rng: &mut Rng) {
        self.go(rng.range(10.0, 25.0), rng.range(0.8, 1.6));
        self.hold(0.5);
        let left = rng.f64() < 0.5;
        let (start, s, deg) = (self.t, rng.range(5.0, 9.0), rng.range(60.0, 95.0));
        self.lobe(s, if left { -deg } else { deg });
        self.event(if left { "left_turn" } else { "right_turn" }, start, false);
        self.hold(0.5);
        self.go(rng.range(30.0, 50.0), rng.range(0.8, 1.6));
    }

    /// At 40 to 55 km/h, 3.5 m to one side over 4 to 5.5 s: two opposite lobes whose sizes
    /// that displacement and the speed give.
    fn lane_change(&mut self, rng: &mut Rng) {
        self.go(rng.range(40.0, 55.0), rng.range(0.8, 1.6));
        self.hold(1.0);
        let left = rng.f64() < 0.5;
        let s = rng.range(4.0, 5.5);
        // A yaw rate A sin(2 pi t / s) moves the car sideways by v A s^2 / (2 pi).
        let amp = (2.0 * std::f64::consts::PI * 3.5 / (self.v / 3.6 * s * s)).to_degrees();
        let deg = amp * s / std::f64::consts::PI;
        let start = self.t;
        let sign = if left { -1.0 } else { 1.0 };
        self.lobe(s / 2.0, sign * deg);
        self.lobe(s / 2.0, -sign * deg);
        self.event(if left { "lane_change_left" } else { "lane_change_right" }, start, false);
    }

    /// Brakes to rest at 1.5 to 3 m/s^2, waits, in a queue creeping up to 1 to 1.8 km/h one to
    /// three times (negatives: no start), and pulls away at 1.5 to 2.5 m/s^2.
    fn stop(&mut self, rng: &mut Rng, queue: bool) {
        let start = self.t;
        self.go(0.0, rng.range(1.5, 3.0));
        self.hold(rng.range(2.5, 6.0));
        for _ in 0..if queue { 1 + rng.next_u64() % 3 } else { 0 } {
            let creep = self.t;
            self.go(rng.range(1.0, 1.8), 1.0);
            self.go(0.0, 1.0);
            self.event("creep", creep, true);
            self.hold(rng.range(1.5, 3.0));
        }
        let away = self.t;
        self.go(rng.range(30.0, 50.0), rng.range(1.5, 2.5));
        self.event("stop", start, false);
        self.event("start", away, false);
    }

    /// At a speed in `kmh`, `lobes` alternating bends of `deg` degrees over `secs` seconds
    /// each: a negative named `kind`.
    fn bends(
        &mut self,
        rng: &mut Rng,
        kind: &'static str,
        kmh: (f64, f64),
        lobes: std::ops::Range<u64>,
        deg: (f64, f64),
        secs: (f64, f64),
    ) {
        self.go(rng.range(kmh.0, kmh.1), rng.range(0.8, 1.6));
        self.hold(0.5);
        let start = self.t;
        let mut sign = if rng.f64() < 0.5 { -1.0 } else { 1.0 };
        for _ in 0..lobes.start + rng.next_u64() % (lobes.end - lobes.start) {
            let (s, d) = (rng.range(secs.0, secs.1), rng.range(deg.0, deg.1));
            self.lobe(s, sign * d);
            sign = -sign;
        }
        self.event(kind, start, true);
        self.hold(0.5);
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io { path: path.to_path_buf(), source }
}

fn message<'a>(db: &'a Database, name: &str, signals: &[&str]) -> Result<(&'a MessageLayout, Vec<usize>), SynthError> {
    let m = db.message_by_name(name).ok_or_else(|| SynthError::Missing(format!("message {name}")))?;
    let idx = signals
        .iter()
        .map(|s| {
            m.signals.iter().position(|x| x.name == *s).ok_or_else(|| SynthError::Missing(format!("signal {name}.{s}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((m, idx))
}

/// The interface's read period: frame times are multiples of it, and the ground truth is
/// sampled on the same grid.
const READ_S: f64 = 0.002;
const READ_NS: i64 = 2_000_000;

/// Message rates of the real RAV4 logs (frames per second): SPEED, KINEMATICS, DSU_CRUISE.
pub const RATES_HZ: [f64; 3] = [10.4, 13.3, 2.1];

/// Writes `cfg.drives` drive folders under `out`. Returns the drive folders.
pub fn generate(out: &Path, cfg: &SynthConfig) -> Result<Vec<PathBuf>, SynthError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let dbc_path = out.join("dashflow_synth.dbc");
    let db = match &cfg.dbc {
        Some(p) => {
            std::fs::copy(p, &dbc_path).map_err(io(&dbc_path))?;
            Database::load(p)?
        }
        None => {
            std::fs::write(&dbc_path, DEFAULT_DBC).map_err(io(&dbc_path))?;
            Database::parse(DEFAULT_DBC, &dbc_path)?
        }
    };
    let speed = message(&db, "SPEED", &["SPEED"])?;
    let kin = message(&db, "KINEMATICS", &["YAW_RATE"])?;
    let dsu = message(&db, "DSU_CRUISE", &["LEAD_DISTANCE", "REL_SPEED"])?;
    if let Some(v) = &cfg.video
        && (v.width < 16
            || v.height < 16
            || !v.width.is_multiple_of(2)
            || !v.height.is_multiple_of(2)
            || v.fps == 0
            || v.file_seconds == 0)
    {
        return Err(SynthError::Config(format!(
            "video {}x{} at {} fps in {} s files: sizes must be even and at least 16, rates and lengths positive",
            v.width, v.height, v.fps, v.file_seconds
        )));
    }
    let mut rng = Rng::new(cfg.seed);
    let layouts = Layouts { speed, kin, dsu };
    let (mut dirs, mut jobs, mut truncated) = (Vec::new(), Vec::new(), Vec::new());
    for d in 0..cfg.drives {
        let drive = write_drive(out, cfg, d, &layouts, &mut rng)?;
        jobs.extend(drive.video);
        truncated.extend(drive.truncated);
        dirs.push(drive.dir);
    }
    if let Some(spec) = &cfg.video {
        encode_all(&jobs, spec, cfg.threads)?;
    }
    // The power cut: the recorder never wrote the index at the end of its last file.
    for path in truncated {
        let len = std::fs::metadata(&path).map_err(io(&path))?.len();
        std::fs::OpenOptions::new().write(true).open(&path).and_then(|f| f.set_len(len * 2 / 3)).map_err(io(&path))?;
    }
    Ok(dirs)
}

/// The DBC layouts of the three messages the generator writes, with their signals' indices.
struct Layouts<'a> {
    speed: (&'a MessageLayout, Vec<usize>),
    kin: (&'a MessageLayout, Vec<usize>),
    dsu: (&'a MessageLayout, Vec<usize>),
}

/// What [`write_drive`] wrote, and the video files still to encode.
struct DriveOut {
    dir: PathBuf,
    video: Vec<video::FileJob>,
    /// The file a power cut leaves without its index (cut after encoding).
    truncated: Option<PathBuf>,
}

/// Drive `d`: its script, CAN logs, truth, events and `synth.json`, and the plan of its video
/// files (encoded later, all drives' at once).
fn write_drive(
    out: &Path,
    cfg: &SynthConfig,
    d: usize,
    layouts: &Layouts<'_>,
    rng: &mut Rng,
) -> Result<DriveOut, SynthError> {
    let mut truncated = None;
    let mut jobs = Vec::new();
    let dir = out.join(format!("drive_{d:03}"));
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let seconds = cfg.minutes * 60.0;
    let traj = match cfg.script {
        Script::Highway => Trajectory::new(seconds, rng),
        Script::Mixed if d.is_multiple_of(2) => Trajectory::new(seconds, rng),
        Script::Cruise => Trajectory::cruise(seconds, rng),
        Script::Varied => Trajectory::varied(seconds, rng),
        Script::Urban | Script::Mixed => Trajectory::urban(seconds, rng),
    };
    let scenery = match cfg.script {
        Script::Varied => render::Scenery::drawn(rng),
        _ => render::Scenery::default(),
    };
    // The CAN clock (ns since the epoch): a fixed day per drive plus a whole number of
    // microseconds, so every logged time is exact in the log's 6 decimals.
    let t0_ns = (1_580_765_471 + d as i64 * 86_400) * 1_000_000_000 + (rng.next_u64() % 1_000_000) as i64 * 1000;
    let frames = can_frames(&traj, layouts, seconds, rng);
    let power_cut = cfg.faults && d + 1 == cfg.drives;
    let formats: &[bool] = match cfg.can_format {
        CanFormat::Alternate => &[d.is_multiple_of(2)],
        CanFormat::Csv => &[true],
        CanFormat::Candump => &[false],
        CanFormat::Both => &[true, false],
    };
    for &csv in formats {
        write_can(&dir, csv, &frames, t0_ns, cfg.faults, power_cut)?;
    }
    write_truth(&dir, &traj, t0_ns)?;
    // The camera's clock runs off the CAN clock by up to 2.5 s; recording starts on a whole
    // second of it, so the file names carry exact start times.
    let camera_offset_ns = (rng.next_u64() % 5_001) as i64 * 1_000_000 - 2_500_000_000;
    let mut record = serde_json::json!({
        "drive": dir.file_name().map(|n| n.to_string_lossy().into_owned()),
        "can_start_ns": t0_ns,
        "seconds": seconds,
        "camera_offset_ns": camera_offset_ns,
    });
    if let Some(spec) = &cfg.video {
        let (files, info) = plan_video(&dir, &traj, &scenery, t0_ns, camera_offset_ns, spec, cfg.faults && d == 0);
        record["video"] = info;
        if power_cut && let Some(last) = files.last() {
            truncated = Some(last.path.clone());
        }
        jobs.extend(files);
    }
    let path = dir.join("synth.json");
    let text = serde_json::to_string_pretty(&record).expect("json") + "\n";
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(DriveOut { dir, video: jobs, truncated })
}

/// A CAN frame as the generator logs it: read index (2 ms steps), bus, id, payload.
type Frame = (i64, u8, u32, Vec<u8>);

/// The drive's CAN frames in log order: each message at its rate with jitter, reads of the USB
/// interface (every 2 ms) grouping frames under one timestamp, one logger dropout of 0.3 to
/// 1.5 s per minute, and background traffic the DBC does not know on bus 1.
fn can_frames(traj: &Trajectory, layouts: &Layouts<'_>, seconds: f64, rng: &mut Rng) -> Vec<Frame> {
    let Layouts { speed, kin, dsu } = layouts;
    let mut frames: Vec<Frame> = Vec::new();
    let gaps: Vec<(f64, f64)> = (0..(seconds / 60.0).ceil() as usize)
        .map(|_| {
            let s = rng.range(5.0, seconds.max(6.0) - 1.0);
            (s, s + rng.range(0.3, 1.5))
        })
        .collect();
    for (mi, (m, sig)) in [&speed, &kin, &dsu].iter().enumerate() {
        let period = 1.0 / RATES_HZ[mi];
        let mut t = rng.range(0.0, period);
        while t < seconds {
            let ri = (t / READ_S).ceil() as i64;
            let read = ri as f64 * READ_S;
            if !gaps.iter().any(|&(a, b)| read >= a && read < b) {
                let truth = traj.at(read);
                let mut p = vec![0u8; m.size];
                match mi {
                    0 => encode::put(&m.signals[sig[0]], truth.speed_kmh, &mut p),
                    1 => encode::put(&m.signals[sig[0]], truth.yaw_rate_dps, &mut p),
                    _ => {
                        encode::put(&m.signals[sig[0]], truth.lead_distance_m.unwrap_or(252.0), &mut p);
                        encode::put(&m.signals[sig[1]], truth.lead_rel_speed_kmh.unwrap_or(0.0) / 3.6, &mut p);
                    }
                }
                frames.push((ri, 0, m.id, p));
            }
            t += period * rng.range(0.9, 1.1);
        }
    }
    // Background traffic the DBC does not know, on bus 1.
    let mut t = 0.0;
    while t < seconds {
        frames.push(((t / READ_S).ceil() as i64, 1, 0x2C1, (0..8).map(|_| rng.next_u64() as u8).collect()));
        t += 0.05;
    }
    frames.sort_by(|a, b| a.0.cmp(&b.0).then(a.2.cmp(&b.2)));
    frames
}

/// Writes one CAN log, as libpanda CSV or candump.
fn write_can(dir: &Path, csv: bool, frames: &[Frame], t0_ns: i64, faults: bool, cut: bool) -> Result<(), SynthError> {
    let mut text = String::with_capacity(frames.len() * 48);
    if csv {
        text.push_str("Time,Bus,MessageID,Message,MessageLength\r\n");
    }
    let mut hex = String::with_capacity(16);
    for (i, (ri, bus, id, p)) in frames.iter().enumerate() {
        hex.clear();
        for b in p {
            let _ = if csv { write!(hex, "{b:02x}") } else { write!(hex, "{b:02X}") };
        }
        let ns = t0_ns + ri * READ_NS;
        let (s, us) = (ns / 1_000_000_000, ns % 1_000_000_000 / 1000);
        if csv {
            let _ = write!(text, "{s}.{us:06},{bus},{id},{hex},{}\r\n", p.len());
        } else {
            let _ = writeln!(text, "({s}.{us:06}) can{bus} {id:03X}#{hex}");
        }
        if faults && i % 997 == 500 {
            text.push_str(if csv { "1580765471.5,0,180,zz,8\r\n" } else { "(1580765471.5) can0 0B4#ZZ\n" });
        }
    }
    if cut {
        // Mid-way through a line two thirds into the file, as a power cut leaves it.
        let at = text.len() * 2 / 3;
        let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
        let end = text[at..].find('\n').map_or(text.len(), |i| at + i);
        text.truncate(start + (end - start) / 2);
    }
    let log = dir.join(if csv { "can.csv" } else { "can.log" });
    std::fs::write(&log, text).map_err(io(&log))
}

/// Distance travelled (m) and heading (rad) on a 10 ms grid from the drive start, integrated
/// with the trapezoid rule from the truth.
struct Odometry {
    distance: Vec<f64>,
    heading: Vec<f64>,
}

const ODO_S: f64 = 0.01;

impl Odometry {
    fn new(traj: &Trajectory) -> Self {
        let n = (traj.seconds / ODO_S).ceil() as usize + 2;
        let (mut distance, mut heading) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let (mut s, mut h) = (0.0, 0.0);
        let mut prev = traj.at(0.0);
        for i in 0..n {
            if i > 0 {
                let now = traj.at(i as f64 * ODO_S);
                s += 0.5 * (prev.speed_kmh + now.speed_kmh) / 3.6 * ODO_S;
                h += 0.5 * (prev.yaw_rate_dps + now.yaw_rate_dps).to_radians() * ODO_S;
                prev = now;
            }
            distance.push(s);
            heading.push(h);
        }
        Self { distance, heading }
    }

    fn at(&self, t: f64) -> (f64, f64) {
        let x = (t / ODO_S).clamp(0.0, (self.distance.len() - 1) as f64);
        let i = (x as usize).min(self.distance.len() - 2);
        let u = x - i as f64;
        let lerp = |v: &[f64]| v[i] + (v[i + 1] - v[i]) * u;
        (lerp(&self.distance), lerp(&self.heading))
    }
}

/// The video files of one drive and what each frame shows; `missing` leaves one file out (the
/// second, or the only one) as a fault.
fn plan_video(
    dir: &Path,
    traj: &Trajectory,
    scenery: &render::Scenery,
    t0_ns: i64,
    camera_offset_ns: i64,
    spec: &VideoSpec,
    missing: bool,
) -> (Vec<video::FileJob>, serde_json::Value) {
    let start_s = (t0_ns + camera_offset_ns).div_euclid(1_000_000_000) + 1;
    // Drive time (s from the CAN clock's start) of the first frame, in [0, 1] s.
    let first_ns = start_s * 1_000_000_000 - camera_offset_ns - t0_ns;
    let total = ((traj.seconds - first_ns as f64 / 1e9) * spec.fps as f64).floor().max(0.0) as u64;
    let per_file = spec.file_seconds as u64 * spec.fps as u64;
    let odo = Odometry::new(traj);
    let count = total.div_ceil(per_file);
    let skip = missing.then_some(u64::from(count >= 2));
    let (mut jobs, mut files) = (Vec::new(), Vec::new());
    for k in 0..count {
        let (a, b) = (k * per_file, ((k + 1) * per_file).min(total));
        let file_start = start_s + (k * spec.file_seconds as u64) as i64;
        let name = format!("front_{}.mp4", video::stamp(file_start));
        files.push(serde_json::json!({
            "file": name,
            "start_ns": file_start * 1_000_000_000,
            "first_frame": a,
            "frames": b - a,
            "missing": skip == Some(k),
        }));
        if skip == Some(k) {
            continue;
        }
        let views = (a..b)
            .map(|i| {
                let t = (first_ns + video::pts_ns(i, spec.fps) as i64) as f64 / 1e9;
                let truth = traj.at(t);
                let (distance_m, heading_rad) = odo.at(t);
                render::View {
                    distance_m,
                    heading_rad,
                    speed_ms: truth.speed_kmh / 3.6,
                    yaw_rate_rads: truth.yaw_rate_dps.to_radians(),
                    lead_m: truth.lead_distance_m,
                    counter: i as u32,
                }
            })
            .collect();
        jobs.push(video::FileJob { path: dir.join(&name), start_s: file_start, views, scenery: scenery.clone() });
    }
    let info = serde_json::json!({
        "width": spec.width,
        "height": spec.height,
        "fps": spec.fps,
        "start_ns": start_s * 1_000_000_000,
        "frames": total,
        "files": files,
    });
    (jobs, info)
}

/// Encodes the files on `threads` threads (0: one per core); the first failure is returned.
fn encode_all(jobs: &[video::FileJob], spec: &VideoSpec, threads: usize) -> Result<(), SynthError> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    let next = AtomicUsize::new(0);
    let failure = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..threads.min(jobs.len()) {
            s.spawn(|| {
                while let Some(job) = jobs.get(next.fetch_add(1, Ordering::Relaxed)) {
                    if let Err(e) = video::encode(job, spec) {
                        failure.lock().expect("failure").get_or_insert(e);
                        break;
                    }
                }
            });
        }
    });
    failure.into_inner().expect("failure").map_or(Ok(()), Err)
}

/// Schema of `ground_truth.parquet`.
pub fn truth_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("time", time_type(), false),
        Field::new("speed_kmh", DataType::Float64, false),
        Field::new("yaw_rate_dps", DataType::Float64, false),
        Field::new("lead_present", DataType::Boolean, false),
        Field::new("lead_distance_m", DataType::Float64, true),
        Field::new("lead_rel_speed_kmh", DataType::Float64, true),
    ]))
}

/// The truth on the CAN log's 2 ms grid (500 Hz), so every frame's time has a truth row.
fn write_truth(dir: &Path, traj: &Trajectory, t0_ns: i64) -> Result<(), SynthError> {
    let n = (traj.seconds / READ_S) as usize + 1;
    let rows: Vec<Truth> = (0..n).map(|i| traj.at(i as f64 * READ_S)).collect();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(
            TimestampNanosecondArray::from_iter_values((0..n).map(|i| t0_ns + i as i64 * READ_NS)).with_timezone("UTC"),
        ),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.speed_kmh))),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.yaw_rate_dps))),
        Arc::new(BooleanArray::from(rows.iter().map(|r| r.lead_distance_m.is_some()).collect::<Vec<_>>())),
        Arc::new(Float64Array::from(rows.iter().map(|r| r.lead_distance_m).collect::<Vec<_>>())),
        Arc::new(Float64Array::from(rows.iter().map(|r| r.lead_rel_speed_kmh).collect::<Vec<_>>())),
    ];
    write_parquet(
        &dir.join("ground_truth.parquet"),
        RecordBatch::try_new(truth_schema(), cols).expect("truth schema"),
    )?;
    let ev = &traj.events;
    let schema = Arc::new(Schema::new(vec![
        Field::new("event", DataType::Utf8, false),
        Field::new("start", time_type(), false),
        Field::new("end", time_type(), false),
        Field::new("negative", DataType::Boolean, false),
    ]));
    let ns = |s: f64| t0_ns + (s * 1e9).round() as i64;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(ev.iter().map(|e| e.kind))),
        Arc::new(TimestampNanosecondArray::from_iter_values(ev.iter().map(|e| ns(e.start_s))).with_timezone("UTC")),
        Arc::new(TimestampNanosecondArray::from_iter_values(ev.iter().map(|e| ns(e.end_s))).with_timezone("UTC")),
        Arc::new(BooleanArray::from(ev.iter().map(|e| e.negative).collect::<Vec<_>>())),
    ];
    write_parquet(&dir.join("events.parquet"), RecordBatch::try_new(schema, cols).expect("events schema"))
}

fn write_parquet(path: &Path, batch: RecordBatch) -> Result<(), SynthError> {
    let file = File::create(path).map_err(io(path))?;
    let mut w = ArrowWriter::try_new(file, batch.schema(), None)?;
    w.write(&batch)?;
    w.close()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varied_drives_cover_every_speed_and_curve_only_between_events() {
        let mut rng = Rng::new(21);
        let mut bins = [0u32; 14];
        for _ in 0..8 {
            let traj = Trajectory::varied(300.0, &mut rng);
            for &(a, b, peak) in &traj.curves {
                assert!((1.0..=4.0).contains(&peak.abs()), "{peak}");
                assert!(!traj.events.iter().any(|e| e.start_s < b + 1.0 && e.end_s > a - 1.0), "curve over an event");
            }
            let mut t = 0.0;
            while t < traj.seconds {
                let v = traj.at(t).speed_kmh;
                assert!((0.0..=131.0).contains(&v), "{v} km/h");
                bins[((v / 10.0) as usize).min(13)] += 1;
                t += 0.5;
            }
        }
        // Every 10 km/h band from 0 to 130 km/h holds at least 1 % of the time.
        let total: u32 = bins.iter().sum();
        for (k, n) in bins.iter().enumerate().take(13) {
            assert!(*n * 100 >= total, "{}-{} km/h: {n} of {total} samples", k * 10, k * 10 + 10);
        }
    }

    #[test]
    fn the_highway_script_draws_what_it_drew_before_and_varied_is_deterministic() {
        let a = Trajectory::new(120.0, &mut Rng::new(5));
        assert!(a.profile.is_empty() && a.curves.is_empty());
        let (b, c) = (Trajectory::varied(120.0, &mut Rng::new(5)), Trajectory::varied(120.0, &mut Rng::new(5)));
        assert_eq!(a.events, b.events, "varied keeps the same events");
        assert_eq!((b.profile.clone(), b.curves.clone()), (c.profile, c.curves));
        assert_eq!(render::Scenery::drawn(&mut Rng::new(3)), render::Scenery::drawn(&mut Rng::new(3)));
        assert_ne!(render::Scenery::drawn(&mut Rng::new(3)), render::Scenery::drawn(&mut Rng::new(4)));
    }

    #[test]
    fn urban_drives_script_town_manoeuvres_and_the_negatives_between_them() {
        let a = Trajectory::urban(600.0, &mut Rng::new(9));
        let b = Trajectory::urban(600.0, &mut Rng::new(9));
        assert_eq!(a.events, b.events, "deterministic");
        let kinds: std::collections::BTreeSet<&str> = a.events.iter().map(|e| e.kind).collect();
        for k in [
            "left_turn",
            "right_turn",
            "lane_change_left",
            "lane_change_right",
            "stop",
            "start",
            "creep",
            "s_bend",
            "parking",
        ] {
            assert!(kinds.contains(k), "no {k} in {kinds:?}");
        }
        assert!(a.events.windows(2).all(|w| w[0].start_s <= w[1].start_s), "in time order");
        for e in &a.events {
            assert_eq!(e.negative, ["creep", "s_bend", "parking"].contains(&e.kind), "{e:?}");
            let v = |t: f64| a.at(t).speed_kmh;
            let mid = (e.start_s + e.end_s) / 2.0;
            // Heading change and sideways movement over the manoeuvre, at 10 ms steps.
            let (mut heading, mut side, mut t) = (0.0f64, 0.0f64, e.start_s);
            while t < e.end_s {
                let x = a.at(t);
                heading += x.yaw_rate_dps * 0.01;
                side += x.speed_kmh / 3.6 * heading.to_radians().sin() * 0.01;
                t += 0.01;
            }
            match e.kind {
                "left_turn" | "right_turn" => {
                    assert!(
                        (60.0..=95.5).contains(&heading.abs()) && (10.0..=25.5).contains(&v(mid)),
                        "{e:?} {heading}"
                    )
                }
                "lane_change_left" | "lane_change_right" => {
                    assert!(heading.abs() < 0.5 && (side.abs() - 3.5).abs() < 0.2, "{e:?}: {heading} deg, {side} m");
                    assert!((40.0..=55.5).contains(&v(mid)), "{e:?}");
                }
                "creep" => assert!(v(mid) <= 1.8 && v(mid) >= 0.9, "{e:?} {}", v(mid)),
                // Pulling away from rest at the end of its stop.
                "start" => {
                    assert!(
                        v(e.start_s) < 0.01 && a.events.iter().any(|s| s.kind == "stop" && s.end_s == e.end_s),
                        "{e:?}"
                    )
                }
                _ => {}
            }
        }
        assert!(a.events.iter().all(|e| a.at(e.start_s).speed_kmh >= 0.0));
    }
}
