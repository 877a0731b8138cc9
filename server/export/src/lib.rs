//! Release exports derived from the MCAP masters (SPEC §6). Today one format: the LeRobot v3
//! dataset layout, so researchers load a release with the tools they already use:
//!
//! ```text
//! meta/info.json   meta/stats.json   meta/tasks.parquet   meta/episodes/chunk-000/file-000.parquet
//! data/chunk-000/file-000.parquet    videos/observation.images.<camera>/chunk-000/file-000.mp4
//! ```
//!
//! One row per step of a fixed-rate grid at the release's rate, drawn from the recorded
//! command times (`/robot/command`; [`portal_recording::series::grid`]): a loop that kept its
//! rate gives one row per command, a slowed one repeats the command nearest each grid time, and
//! how far the picked commands were from their grid times is in `meta/episodes`
//! (`portal/resampling_error_max_ms`, `_mean_ms`). Each row holds the joint state at or
//! before its command (`observation.state`, 7 joints + gripper), the command (`action`, the same 8
//! values), the reward so far after it (`next.reward`: the newest `/task/reward` at or before
//! the step; the simulator records one per step, a real cell only the final one), whether it is
//! the last step (`next.done`), on the last step only, whether the episode succeeded
//! (`next.success`), and, in a release that holds a policy-assisted take, whether the operator
//! drove the step (`intervention`: the newest `/teleop/command` at or before the step said so;
//! false in every other episode). A release without one has no such column: a feature that
//! never varies is a broken sensor to LeRobot's checks. Timestamps are `frame_index /
//! fps`, as LeRobot requires; the recorded times stay in the MCAP files. Video frame `k` of an
//! episode is the newest camera image at or before step `k`, encoded at exactly `k / fps`.
//! Episodes are appended to the current data and video files until a file holds
//! [`ROWS_PER_DATA_FILE`] rows or [`FRAMES_PER_VIDEO_FILE`] frames, so memory stays bounded by
//! one episode and one video file whatever the size of the release.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{FixedSizeListBuilder, Float32Builder, ListBuilder, StringBuilder};
use arrow_array::{ArrayRef, BooleanArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use portal_media::{Clip, ClipEncoder, ConstantRateMp4, RgbFrame};
use portal_recording::series::{grid, newest, newest_index};
use portal_recording::{JointCommand, JointState, Reader, Reward, TeleopCommand, Topic};
use serde_json::json;

/// The LeRobot dataset format version written.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Values per state and action row: seven joints and the gripper.
pub const DIMS: usize = 8;
pub const NAMES: [&str; DIMS] = ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "joint_7", "gripper"];
pub const ROWS_PER_DATA_FILE: usize = 500_000;
pub const FRAMES_PER_VIDEO_FILE: u32 = 18_000;
const CHUNK: usize = 0;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("episode {episode}: {why}")]
    Episode { episode: String, why: String },
    // The inner errors are in the messages, not exposed as sources, so a printed chain does
    // not say them twice.
    #[error("writing parquet: {0}")]
    Parquet(parquet::errors::ParquetError),
    #[error("building columns: {0}")]
    Arrow(arrow_schema::ArrowError),
    #[error("encoding video: {0}")]
    Media(portal_media::MediaError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

impl From<parquet::errors::ParquetError> for ExportError {
    fn from(e: parquet::errors::ParquetError) -> Self {
        ExportError::Parquet(e)
    }
}

impl From<arrow_schema::ArrowError> for ExportError {
    fn from(e: arrow_schema::ArrowError) -> Self {
        ExportError::Arrow(e)
    }
}

impl From<portal_media::MediaError> for ExportError {
    fn from(e: portal_media::MediaError) -> Self {
        ExportError::Media(e)
    }
}

/// An episode's catalogue attributes, written beside LeRobot's own columns in
/// `meta/episodes` (prefixed `portal/`), so a split or a material can be selected without the
/// portal.
#[derive(Debug, Clone, PartialEq)]
pub struct Attributes {
    pub id: String,
    pub task: String,
    pub split: String,
    pub source: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub success: Option<bool>,
    pub reward_g: Option<f64>,
    /// The review state that let it in (`accepted`), for readers who filter on it.
    pub review: String,
    /// The quality metrics named in [`QUALITY_METRICS`], in that order (`None`: not measured).
    pub quality: [Option<f64>; QUALITY_METRICS.len()],
}

/// The per-episode quality metrics in `meta/episodes`, each as `portal/quality_<name>`
/// (the portal's `EpisodeQuality` fields of the same names).
pub const QUALITY_METRICS: [&str; 7] =
    ["duration_ratio", "jerk_rms", "idle_share", "dropped_frame_share", "latency_spike_share", "rtt_p99_ms", "intervention_share"];

/// What one episode became.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    pub index: i64,
    pub rows: usize,
}

/// The H.264 encoder's smallest side, in pixels.
const MIN_SIDE: u32 = 16;

/// A camera smaller than the encoder takes is enlarged by a whole factor (nearest neighbour),
/// so every pixel stays as recorded; `meta/info.json` gives the size written.
fn enlarge_to_encode(frame: RgbFrame) -> RgbFrame {
    let side = frame.width.min(frame.height).max(1);
    if side >= MIN_SIDE {
        return frame;
    }
    let k = MIN_SIDE.div_ceil(side);
    let (w, h) = (frame.width * k, frame.height * k);
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        let row = ((y / k) * frame.width * 3) as usize;
        for x in 0..w {
            let at = row + ((x / k) * 3) as usize;
            rgb.extend_from_slice(&frame.rgb[at..at + 3]);
        }
    }
    RgbFrame { t_ns: frame.t_ns, width: w, height: h, rgb }
}

/// One recording's control steps, read from its MCAP master.
struct Steps {
    /// Per grid row: the picked command's time (ns), state, action.
    rows: Vec<(u64, [f32; DIMS], [f32; DIMS])>,
    /// How far the picked commands were from their grid times: largest and mean (ns).
    resampling_error_ns: (u64, u64),
    rewards: Vec<(u64, f32)>,
    /// Per grid row: the operator drove it (an assisted take's intervention).
    interventions: Vec<bool>,
    /// Per camera: image messages (time, raw message) in time order, decoded on demand.
    images: BTreeMap<String, Vec<(u64, Vec<u8>)>>,
}

/// Seven joints and the gripper (0 when not finite: the expert's fixed gripper has none).
fn eight(joints: Option<[f32; 7]>, gripper: f64) -> Option<[f32; DIMS]> {
    let q = joints?;
    let mut out = [0f32; DIMS];
    out[..7].copy_from_slice(&q);
    out[7] = if gripper.is_finite() { gripper as f32 } else { 0.0 };
    Some(out)
}

/// A grid may hold this many rows per recorded command, plus [`GRID_SLACK_S`] of rows: more
/// means the recording's times span far more than its commands (an hour-long gap), which no
/// fixed-rate row could honestly stand for.
const GRID_ROWS_PER_COMMAND: usize = 4;
const GRID_SLACK_S: f64 = 10.0;

/// The fixed-rate grid at `hz` an export draws from the sorted command `times` (ns), within
/// the export's bound; `None` where no grid could honestly stand for them. Teleop QA judges a
/// take by the same grid.
pub fn command_grid(times: &[u64], hz: f64) -> Option<portal_recording::series::Grid> {
    grid(times, hz, times.len() * GRID_ROWS_PER_COMMAND + (GRID_SLACK_S * hz) as usize)
}

fn read_steps(mcap: &[u8], fps: u32) -> Result<Steps, String> {
    let mut joints: Vec<(u64, [f32; DIMS])> = Vec::new();
    let mut commands: Vec<(u64, [f32; DIMS])> = Vec::new();
    let mut rewards = Vec::new();
    let mut teleop: Vec<(u64, bool)> = Vec::new();
    let mut images: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    let mut reader = Reader::new(mcap);
    while let Some(m) = reader.next_message().map_err(|e| e.to_string())? {
        match m.topic() {
            Topic::JointStates => {
                let s: JointState = m.decode()?;
                joints.push((m.log_time, eight(s.joints(), s.gripper).ok_or("a joint state without 7 finite positions")?));
            }
            Topic::Command => {
                let c: JointCommand = m.decode()?;
                commands.push((m.log_time, eight(c.joints(), c.gripper).ok_or("a command without 7 finite positions")?));
            }
            Topic::Reward => {
                let grams = m.decode::<Reward>().map_or(f64::NAN, |r| r.grams);
                rewards.push((m.log_time, if grams.is_finite() { grams as f32 } else { 0.0 }));
            }
            Topic::CameraRgb(camera) => images.entry(camera.clone()).or_default().push((m.log_time, m.data.to_vec())),
            Topic::TeleopCommand => teleop.push((m.log_time, m.decode::<TeleopCommand>().is_ok_and(|c| c.intervention))),
            _ => {}
        }
    }
    teleop.sort_by_key(|c| c.0);
    if commands.is_empty() {
        return Err(format!("the recording has no commands ({})", Topic::Command));
    }
    if joints.is_empty() {
        return Err(format!("the recording has no joint states ({})", Topic::JointStates));
    }
    for series in [&mut joints, &mut commands] {
        series.sort_by_key(|s| s.0);
    }
    rewards.sort_by_key(|r| r.0);
    for frames in images.values_mut() {
        frames.sort_by_key(|f| f.0);
    }
    let times: Vec<u64> = commands.iter().map(|c| c.0).collect();
    let Some(g) = command_grid(&times, f64::from(fps)) else {
        let span = (times[times.len() - 1] - times[0]) as f64 / 1e9;
        return Err(format!("its {} commands span {span:.1} s: more than a {fps} Hz grid can stand for", commands.len()));
    };
    let rows: Vec<(u64, [f32; DIMS], [f32; DIMS])> = g
        .picks
        .iter()
        .map(|&j| {
            let (t, action) = commands[j];
            (t, *newest(&joints, t).unwrap_or(&joints[0].1), action)
        })
        .collect();
    let interventions = rows.iter().map(|(t, _, _)| newest(&teleop, *t).copied().unwrap_or(false)).collect();
    Ok(Steps { rows, resampling_error_ns: (g.max_error_ns, g.mean_error_ns), rewards, interventions, images })
}

/// The std `meta/stats.json` gives a constant dimension (see [`Stat::json`]).
pub const CONSTANT_STD: f64 = 1e-6;

/// Running per-dimension statistics for `meta/stats.json`.
#[derive(Clone)]
struct Stat {
    min: Vec<f64>,
    max: Vec<f64>,
    sum: Vec<f64>,
    sumsq: Vec<f64>,
    count: u64,
}

impl Stat {
    fn new(dims: usize) -> Self {
        Stat { min: vec![f64::INFINITY; dims], max: vec![f64::NEG_INFINITY; dims], sum: vec![0.0; dims], sumsq: vec![0.0; dims], count: 0 }
    }

    fn add(&mut self, values: impl IntoIterator<Item = f64>) {
        for (i, v) in values.into_iter().enumerate() {
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
            self.sum[i] += v;
            self.sumsq[i] += v * v;
        }
        self.count += 1;
    }

    /// Adds `other`'s values after this one's: the order episodes are appended in, so the
    /// sums do not depend on which thread read which episode.
    fn merge(&mut self, other: &Stat) {
        for i in 0..self.min.len() {
            self.min[i] = self.min[i].min(other.min[i]);
            self.max[i] = self.max[i].max(other.max[i]);
            self.sum[i] += other.sum[i];
            self.sumsq[i] += other.sumsq[i];
        }
        self.count += other.count;
    }

    /// `nest` wraps each value as `[[v]]`, the shape LeRobot gives image statistics (C×1×1).
    /// A dimension the data never varies (`min == max`, the expert's fixed gripper) gets
    /// [`CONSTANT_STD`] as its std: normalising by it leaves the value at 0 and unnormalising
    /// gives the constant back, where a std of 0 would divide by zero.
    fn json(&self, nest: bool) -> serde_json::Value {
        let n = self.count.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = self
            .sumsq
            .iter()
            .zip(&mean)
            .zip(self.min.iter().zip(&self.max))
            .map(|((q, m), (lo, hi))| if lo == hi { CONSTANT_STD } else { (q / n - m * m).max(0.0).sqrt() })
            .collect();
        let shape = |v: &[f64]| if nest { json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>()) } else { json!(v) };
        json!({"min": shape(&self.min), "max": shape(&self.max), "mean": shape(&mean), "std": shape(&std), "count": [self.count]})
    }
}

/// Per-channel statistics of camera pixels, in integer levels: exact, so they add up in any
/// order. Reported as fractions of 255, as LeRobot's image statistics are.
#[derive(Clone)]
struct ImageStat {
    min: [u8; 3],
    max: [u8; 3],
    sum: [u64; 3],
    sumsq: [u64; 3],
    count: u64,
}

impl Default for ImageStat {
    /// No pixels yet: merging into it gives the other's values.
    fn default() -> Self {
        ImageStat { min: [u8::MAX; 3], max: [0; 3], sum: [0; 3], sumsq: [0; 3], count: 0 }
    }
}

impl ImageStat {
    /// `frame`'s sampled pixels (every 8th: cheap and representative), counted `times` times
    /// (the rows that show it).
    fn sample(frame: &RgbFrame, times: u64) -> ImageStat {
        let mut s = ImageStat::default();
        for px in frame.rgb.chunks_exact(3).step_by(8) {
            for (c, &v) in px.iter().enumerate() {
                s.min[c] = s.min[c].min(v);
                s.max[c] = s.max[c].max(v);
                s.sum[c] += u64::from(v);
                s.sumsq[c] += u64::from(v) * u64::from(v);
            }
            s.count += 1;
        }
        for c in 0..3 {
            s.sum[c] *= times;
            s.sumsq[c] *= times;
        }
        s.count *= times;
        s
    }

    fn merge(&mut self, other: &ImageStat) {
        for c in 0..3 {
            self.min[c] = self.min[c].min(other.min[c]);
            self.max[c] = self.max[c].max(other.max[c]);
            self.sum[c] += other.sum[c];
            self.sumsq[c] += other.sumsq[c];
        }
        self.count += other.count;
    }

    fn stat(&self) -> Stat {
        Stat {
            min: self.min.iter().map(|v| f64::from(*v) / 255.0).collect(),
            max: self.max.iter().map(|v| f64::from(*v) / 255.0).collect(),
            sum: self.sum.iter().map(|v| *v as f64 / 255.0).collect(),
            sumsq: self.sumsq.iter().map(|v| *v as f64 / (255.0 * 255.0)).collect(),
            count: self.count,
        }
    }
}

/// What one episode adds to `meta/stats.json`.
struct EpisodeStats {
    state: Stat,
    action: Stat,
    reward: Stat,
    done: Stat,
    success: Stat,
    intervention: Stat,
    images: BTreeMap<String, ImageStat>,
}

/// An episode read, resampled and encoded, ready to be appended: everything but its place in
/// the release's files. Made by [`EpisodeEncoder::prepare`], on any thread.
pub struct PreparedEpisode {
    attributes: Attributes,
    task_index: i64,
    /// Per row: the picked command's time (ns), state, action.
    rows: Vec<(u64, [f32; DIMS], [f32; DIMS])>,
    resampling_error_ns: (u64, u64),
    rewards: Vec<f32>,
    interventions: Vec<bool>,
    clips: BTreeMap<String, Clip>,
    stats: EpisodeStats,
}

/// What preparing an episode needs of its release: cheap to clone, one per worker thread.
#[derive(Clone)]
pub struct EpisodeEncoder {
    fps: u32,
    tasks: Arc<Vec<String>>,
    cameras: Arc<Vec<String>>,
}

impl EpisodeEncoder {
    /// Reads the recording `mcap` (the whole MCAP file), draws its rows on the release's grid
    /// and encodes each camera's clip: each distinct image once, a repeat as a skipped frame.
    pub fn prepare(&self, mcap: &[u8], attributes: Attributes) -> Result<PreparedEpisode, ExportError> {
        let bad = |why: String| ExportError::Episode { episode: attributes.id.clone(), why };
        let task_index = self
            .tasks
            .iter()
            .position(|t| *t == attributes.task)
            .ok_or_else(|| bad(format!("task {} is not in the release", attributes.task)))? as i64;
        let steps = read_steps(mcap, self.fps).map_err(bad)?;
        for camera in self.cameras.iter() {
            if steps.images.get(camera).is_none_or(|f| f.is_empty()) {
                return Err(bad(format!("no images from camera {camera}")));
            }
        }
        let mut clips = BTreeMap::new();
        let mut images = BTreeMap::new();
        for camera in self.cameras.iter() {
            let frames = &steps.images[camera];
            let mut encoder: Option<ClipEncoder> = None;
            let mut stat = ImageStat::default();
            // The image on show and the rows that showed it, counted when the next one comes.
            let mut shown: Option<(usize, RgbFrame, u64)> = None;
            for (t, _, _) in &steps.rows {
                let i = newest_index(frames, *t);
                if let Some((j, _, rows)) = &mut shown
                    && *j == i
                {
                    *rows += 1;
                    encoder.as_mut().expect("encoding since the first image").repeat()?;
                    continue;
                }
                let frame = portal_media::decode_image_message(&frames[i].1).map_err(|e| bad(format!("camera {camera}: {e}")))?;
                let frame = enlarge_to_encode(frame);
                let enc = match &mut encoder {
                    Some(e) => e,
                    None => encoder.insert(ClipEncoder::new(frame.width, frame.height, self.fps)?),
                };
                enc.push(&frame).map_err(|e| bad(format!("camera {camera}: {e}")))?;
                if let Some((_, before, rows)) = shown.take() {
                    stat.merge(&ImageStat::sample(&before, rows));
                }
                shown = Some((i, frame, 1));
            }
            if let Some((_, last, rows)) = shown {
                stat.merge(&ImageStat::sample(&last, rows));
            }
            let encoder = encoder.ok_or_else(|| bad(format!("no rows to show camera {camera} in")))?;
            clips.insert(camera.clone(), encoder.finish()?);
            images.insert(camera.clone(), stat);
        }

        let n = steps.rows.len();
        let rewards: Vec<f32> = steps.rows.iter().map(|(t, _, _)| *newest(&steps.rewards, *t).unwrap_or(&0.0)).collect();
        let mut stats = EpisodeStats {
            state: Stat::new(DIMS),
            action: Stat::new(DIMS),
            reward: Stat::new(1),
            done: Stat::new(1),
            success: Stat::new(1),
            intervention: Stat::new(1),
            images,
        };
        for (_, state, action) in &steps.rows {
            stats.state.add(state.iter().map(|v| f64::from(*v)));
            stats.action.add(action.iter().map(|v| f64::from(*v)));
        }
        let succeeded = attributes.success == Some(true);
        for (k, r) in rewards.iter().enumerate() {
            let last = k + 1 == n;
            stats.reward.add([f64::from(*r)]);
            stats.done.add([f64::from(u8::from(last))]);
            stats.success.add([f64::from(u8::from(last && succeeded))]);
        }
        for i in &steps.interventions {
            stats.intervention.add([f64::from(u8::from(*i))]);
        }
        // The camera messages are encoded now; only the rows go on.
        let Steps { rows, resampling_error_ns, interventions, .. } = steps;
        Ok(PreparedEpisode { attributes, task_index, rows, resampling_error_ns, rewards, interventions, clips, stats })
    }
}

struct DataFile {
    writer: ArrowWriter<File>,
    rows: usize,
}

struct EpisodeRow {
    index: i64,
    task: String,
    length: usize,
    from: i64,
    data_file: usize,
    /// Per camera: (file index, from frame) in that file.
    videos: BTreeMap<String, (usize, u32)>,
    resampling_error_ns: (u64, u64),
    /// Rows the operator drove (an assisted take's interventions).
    interventions: usize,
    attributes: Attributes,
}

/// Writes a LeRobot v3 dataset under `root`, one episode at a time.
pub struct LeRobotWriter {
    root: PathBuf,
    fps: u32,
    tasks: Vec<String>,
    robot_type: String,
    schema: SchemaRef,
    data: Option<DataFile>,
    data_index: usize,
    cameras: BTreeMap<String, (u32, u32)>,
    videos: BTreeMap<String, ConstantRateMp4>,
    video_index: BTreeMap<String, usize>,
    episodes: Vec<EpisodeRow>,
    next_row: i64,
    state_stats: Stat,
    action_stats: Stat,
    reward_stats: Stat,
    done_stats: Stat,
    success_stats: Stat,
    /// `Some` when the export has the `intervention` column.
    intervention_stats: Option<Stat>,
    image_stats: BTreeMap<String, ImageStat>,
    written: Vec<PathBuf>,
}

fn data_schema(interventions: bool) -> SchemaRef {
    let vector = || DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), DIMS as i32);
    let mut fields = vec![
        Field::new("observation.state", vector(), false),
        Field::new("action", vector(), false),
        Field::new("timestamp", DataType::Float32, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("index", DataType::Int64, false),
        Field::new("task_index", DataType::Int64, false),
        Field::new("next.reward", DataType::Float32, false),
        Field::new("next.done", DataType::Boolean, false),
        Field::new("next.success", DataType::Boolean, false),
    ];
    if interventions {
        fields.push(Field::new("intervention", DataType::Boolean, false));
    }
    Arc::new(Schema::new(fields))
}

fn props() -> WriterProperties {
    WriterProperties::builder().set_compression(Compression::SNAPPY).set_created_by("robot-benchmark-portal".into()).build()
}

fn vectors(rows: impl Iterator<Item = [f32; DIMS]>) -> ArrayRef {
    let mut b =
        FixedSizeListBuilder::new(Float32Builder::new(), DIMS as i32).with_field(Arc::new(Field::new("item", DataType::Float32, true)));
    for r in rows {
        b.values().append_slice(&r);
        b.append(true);
    }
    Arc::new(b.finish())
}

impl LeRobotWriter {
    /// `tasks` gives each task its `task_index` (its position); every episode's task must be one
    /// of them. `cameras` are the RGB cameras every episode must have.
    pub fn new(root: &Path, fps: u32, tasks: Vec<String>, cameras: Vec<String>, robot_type: &str) -> Result<Self, ExportError> {
        std::fs::create_dir_all(root)?;
        Ok(LeRobotWriter {
            root: root.to_owned(),
            fps: fps.max(1),
            tasks,
            robot_type: robot_type.to_owned(),
            schema: data_schema(false),
            data: None,
            data_index: 0,
            cameras: cameras.into_iter().map(|c| (c, (0, 0))).collect(),
            videos: BTreeMap::new(),
            video_index: BTreeMap::new(),
            episodes: Vec::new(),
            next_row: 0,
            state_stats: Stat::new(DIMS),
            action_stats: Stat::new(DIMS),
            reward_stats: Stat::new(1),
            done_stats: Stat::new(1),
            success_stats: Stat::new(1),
            intervention_stats: None,
            image_stats: BTreeMap::new(),
            written: Vec::new(),
        })
    }

    /// With the `intervention` column (a release that holds a policy-assisted take); set it
    /// before the first episode.
    pub fn with_interventions(mut self, on: bool) -> Self {
        self.schema = data_schema(on);
        self.intervention_stats = on.then(|| Stat::new(1));
        self
    }

    fn path(&mut self, relative: String) -> Result<PathBuf, ExportError> {
        let full = self.root.join(&relative);
        if let Some(dir) = full.parent() {
            std::fs::create_dir_all(dir)?;
        }
        self.written.push(PathBuf::from(relative));
        Ok(full)
    }

    fn video_key(camera: &str) -> String {
        format!("observation.images.{camera}")
    }

    /// What preparing this release's episodes needs, for other threads.
    pub fn encoder(&self) -> EpisodeEncoder {
        EpisodeEncoder { fps: self.fps, tasks: Arc::new(self.tasks.clone()), cameras: Arc::new(self.cameras.keys().cloned().collect()) }
    }

    /// Appends the recording `mcap` (the whole MCAP file) as the next episode.
    pub fn add_episode(&mut self, mcap: &[u8], attributes: Attributes) -> Result<EpisodeSummary, ExportError> {
        let prepared = self.encoder().prepare(mcap, attributes)?;
        self.append(prepared)
    }

    /// Appends a prepared episode as the next one. Episodes are numbered, placed and counted in
    /// the order they are appended, whatever order they were prepared in.
    pub fn append(&mut self, episode: PreparedEpisode) -> Result<EpisodeSummary, ExportError> {
        let PreparedEpisode { attributes, task_index, rows, resampling_error_ns, rewards, interventions, clips, stats } = episode;
        let bad = |why: String| ExportError::Episode { episode: attributes.id.clone(), why };
        let index = self.episodes.len() as i64;
        let n = rows.len();
        // Checked before anything is written: a camera that changed size fails the episode alone.
        for (camera, clip) in &clips {
            let size = self.cameras.get(camera).ok_or_else(|| bad(format!("camera {camera} is not in the release")))?;
            if *size != (0, 0) && *size != clip.size() {
                let (w, h) = clip.size();
                return Err(bad(format!("camera {camera} is {w}×{h}, earlier episodes {}×{}", size.0, size.1)));
            }
            if clip.frames() as usize != n {
                return Err(bad(format!("camera {camera}'s clip has {} frames for {n} rows", clip.frames())));
            }
        }
        if clips.len() != self.cameras.len() {
            return Err(bad("its cameras are not the release's".into()));
        }

        let mut placements = BTreeMap::new();
        for (camera, clip) in clips {
            if self.videos.get(&camera).is_some_and(|v| v.frames() + n as u32 > FRAMES_PER_VIDEO_FILE && v.frames() > 0) {
                self.finish_video(&camera)?;
            }
            *self.cameras.get_mut(&camera).expect("checked above") = clip.size();
            let fps = self.fps;
            let video = self.videos.entry(camera.clone()).or_insert_with(|| ConstantRateMp4::new(fps));
            placements.insert(camera.clone(), (*self.video_index.get(&camera).unwrap_or(&0), video.frames()));
            video.append(clip)?;
        }
        for (camera, s) in &stats.images {
            self.image_stats.entry(camera.clone()).or_default().merge(s);
        }
        self.state_stats.merge(&stats.state);
        self.action_stats.merge(&stats.action);
        self.reward_stats.merge(&stats.reward);
        self.done_stats.merge(&stats.done);
        self.success_stats.merge(&stats.success);
        if let Some(s) = &mut self.intervention_stats {
            s.merge(&stats.intervention);
        }

        if self.data.as_ref().is_some_and(|d| d.rows > 0 && d.rows + n > ROWS_PER_DATA_FILE) {
            self.finish_data()?;
        }
        if self.data.is_none() {
            let path = self.path(format!("data/chunk-{CHUNK:03}/file-{:03}.parquet", self.data_index))?;
            let writer = ArrowWriter::try_new(File::create(path)?, self.schema.clone(), Some(props()))?;
            self.data = Some(DataFile { writer, rows: 0 });
        }
        let from = self.next_row;
        let succeeded = attributes.success == Some(true);
        let mut columns: Vec<ArrayRef> = vec![
            vectors(rows.iter().map(|r| r.1)),
            vectors(rows.iter().map(|r| r.2)),
            Arc::new(Float32Array::from_iter_values((0..n).map(|k| (k as f64 / f64::from(self.fps)) as f32))),
            Arc::new(Int64Array::from_iter_values(0..n as i64)),
            Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(index, n))),
            Arc::new(Int64Array::from_iter_values(from..from + n as i64)),
            Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(task_index, n))),
            Arc::new(Float32Array::from(rewards)),
            Arc::new(BooleanArray::from_iter((0..n).map(|k| Some(k + 1 == n)))),
            Arc::new(BooleanArray::from_iter((0..n).map(|k| Some(k + 1 == n && succeeded)))),
        ];
        if self.intervention_stats.is_some() {
            columns.push(Arc::new(BooleanArray::from_iter(interventions.iter().map(|i| Some(*i)))));
        }
        let batch = RecordBatch::try_new(self.schema.clone(), columns)?;
        let data = self.data.as_mut().expect("opened above");
        data.writer.write(&batch)?;
        // One row group per episode: the writer never buffers more than one episode.
        data.writer.flush()?;
        data.rows += n;
        self.next_row += n as i64;
        self.episodes.push(EpisodeRow {
            index,
            task: attributes.task.clone(),
            length: n,
            from,
            data_file: self.data_index,
            videos: placements,
            resampling_error_ns,
            interventions: interventions.iter().filter(|i| **i).count(),
            attributes,
        });
        Ok(EpisodeSummary { index, rows: n })
    }

    fn finish_data(&mut self) -> Result<(), ExportError> {
        if let Some(d) = self.data.take() {
            d.writer.close()?;
            self.data_index += 1;
        }
        Ok(())
    }

    fn finish_video(&mut self, camera: &str) -> Result<(), ExportError> {
        if let Some(v) = self.videos.remove(camera) {
            let index = self.video_index.entry(camera.to_owned()).or_insert(0);
            let file = *index;
            *index += 1;
            let bytes = v.finish()?;
            let path = self.path(format!("videos/{}/chunk-{CHUNK:03}/file-{file:03}.mp4", Self::video_key(camera)))?;
            std::fs::write(path, bytes)?;
        }
        Ok(())
    }

    /// Closes the data and video files and writes the metadata. Returns every file written,
    /// relative to the root. `splits` maps a split name to its episode index range.
    pub fn finish(mut self, splits: BTreeMap<String, (i64, i64)>) -> Result<Vec<PathBuf>, ExportError> {
        self.finish_data()?;
        for camera in self.cameras.keys().cloned().collect::<Vec<_>>() {
            self.finish_video(&camera)?;
        }
        self.write_tasks()?;
        self.write_episodes()?;
        self.write_stats()?;
        self.write_info(splits)?;
        Ok(self.written)
    }

    fn write_tasks(&mut self) -> Result<(), ExportError> {
        // LeRobot reads this with pandas and looks tasks up by the index, so the `task`
        // column carries pandas' index metadata.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "robot-benchmark-portal", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.0"
        });
        let schema = Arc::new(
            Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)])
                .with_metadata(std::collections::HashMap::from([("pandas".to_owned(), pandas.to_string())])),
        );
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
                Arc::new(StringArray::from_iter_values(self.tasks.iter())),
            ],
        )?;
        let path = self.path("meta/tasks.parquet".into())?;
        let mut w = ArrowWriter::try_new(File::create(path)?, schema, Some(props()))?;
        w.write(&batch)?;
        w.close()?;
        Ok(())
    }

    fn write_episodes(&mut self) -> Result<(), ExportError> {
        let eps = &self.episodes;
        let ints = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef { Arc::new(Int64Array::from_iter_values(eps.iter().map(f))) };
        let texts = |f: &dyn Fn(&EpisodeRow) -> &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(eps.iter().map(f))) };
        let mut fields = vec![
            Field::new("episode_index", DataType::Int64, false),
            Field::new("tasks", DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))), false),
            Field::new("length", DataType::Int64, false),
            Field::new("dataset_from_index", DataType::Int64, false),
            Field::new("dataset_to_index", DataType::Int64, false),
            Field::new("data/chunk_index", DataType::Int64, false),
            Field::new("data/file_index", DataType::Int64, false),
        ];
        let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new("item", DataType::Utf8, true)));
        for e in eps {
            tasks.values().append_value(&e.task);
            tasks.append(true);
        }
        let mut columns: Vec<ArrayRef> = vec![
            ints(&|e| e.index),
            Arc::new(tasks.finish()),
            ints(&|e| e.length as i64),
            ints(&|e| e.from),
            ints(&|e| e.from + e.length as i64),
            ints(&|_| CHUNK as i64),
            ints(&|e| e.data_file as i64),
        ];
        let fps = f64::from(self.fps);
        for camera in self.cameras.keys() {
            let key = Self::video_key(camera);
            for (name, dtype) in [
                ("chunk_index", DataType::Int64),
                ("file_index", DataType::Int64),
                ("from_timestamp", DataType::Float64),
                ("to_timestamp", DataType::Float64),
            ] {
                fields.push(Field::new(format!("videos/{key}/{name}"), dtype, false));
            }
            let at = |e: &EpisodeRow| e.videos.get(camera).copied().unwrap_or((0, 0));
            columns.push(ints(&|_| CHUNK as i64));
            columns.push(ints(&|e| at(e).0 as i64));
            columns.push(Arc::new(Float64Array::from_iter_values(eps.iter().map(|e| f64::from(at(e).1) / fps))));
            columns.push(Arc::new(Float64Array::from_iter_values(eps.iter().map(|e| (f64::from(at(e).1) + e.length as f64) / fps))));
        }
        fields.push(Field::new("meta/episodes/chunk_index", DataType::Int64, false));
        fields.push(Field::new("meta/episodes/file_index", DataType::Int64, false));
        columns.push(ints(&|_| CHUNK as i64));
        columns.push(ints(&|_| 0));
        for name in ["portal/episode_id", "portal/split", "portal/source", "portal/target", "portal/material", "portal/location"] {
            fields.push(Field::new(name, DataType::Utf8, false));
        }
        columns.push(texts(&|e| &e.attributes.id));
        columns.push(texts(&|e| &e.attributes.split));
        columns.push(texts(&|e| &e.attributes.source));
        columns.push(texts(&|e| &e.attributes.target));
        columns.push(texts(&|e| &e.attributes.material));
        columns.push(texts(&|e| &e.attributes.location));
        fields.push(Field::new("portal/success", DataType::Boolean, true));
        fields.push(Field::new("portal/reward_g", DataType::Float64, true));
        columns.push(Arc::new(BooleanArray::from_iter(eps.iter().map(|e| e.attributes.success))));
        columns.push(Arc::new(Float64Array::from_iter(eps.iter().map(|e| e.attributes.reward_g))));
        fields.push(Field::new("portal/resampling_error_max_ms", DataType::Float64, false));
        fields.push(Field::new("portal/resampling_error_mean_ms", DataType::Float64, false));
        columns.push(Arc::new(Float64Array::from_iter_values(eps.iter().map(|e| e.resampling_error_ns.0 as f64 / 1e6))));
        columns.push(Arc::new(Float64Array::from_iter_values(eps.iter().map(|e| e.resampling_error_ns.1 as f64 / 1e6))));
        if self.intervention_stats.is_some() {
            fields.push(Field::new("portal/interventions", DataType::Int64, false));
            columns.push(ints(&|e| e.interventions as i64));
        }
        fields.push(Field::new("portal/review", DataType::Utf8, false));
        columns.push(texts(&|e| &e.attributes.review));
        for (i, name) in QUALITY_METRICS.iter().enumerate() {
            fields.push(Field::new(format!("portal/quality_{name}"), DataType::Float64, true));
            columns.push(Arc::new(Float64Array::from_iter(eps.iter().map(|e| e.attributes.quality[i]))));
        }
        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema.clone(), columns)?;
        let path = self.path(format!("meta/episodes/chunk-{CHUNK:03}/file-000.parquet"))?;
        let mut w = ArrowWriter::try_new(File::create(path)?, schema, Some(props()))?;
        w.write(&batch)?;
        w.close()?;
        Ok(())
    }

    fn write_stats(&mut self) -> Result<(), ExportError> {
        let rows = self.next_row.max(0) as u64;
        let index_stat = |max: f64| json!({"min": [0], "max": [max], "mean": [max / 2.0], "std": [0.0], "count": [rows]});
        let mut stats = serde_json::Map::new();
        stats.insert("observation.state".into(), self.state_stats.json(false));
        stats.insert("action".into(), self.action_stats.json(false));
        stats.insert("next.reward".into(), self.reward_stats.json(false));
        stats.insert("next.done".into(), self.done_stats.json(false));
        stats.insert("next.success".into(), self.success_stats.json(false));
        if let Some(s) = &self.intervention_stats {
            stats.insert("intervention".into(), s.json(false));
        }
        let longest = self.episodes.iter().map(|e| e.length).max().unwrap_or(1).saturating_sub(1) as f64;
        stats.insert("frame_index".into(), index_stat(longest));
        stats.insert("timestamp".into(), index_stat(longest / f64::from(self.fps)));
        stats.insert("episode_index".into(), index_stat(self.episodes.len().saturating_sub(1) as f64));
        stats.insert("index".into(), index_stat(rows.saturating_sub(1) as f64));
        stats.insert("task_index".into(), index_stat(self.tasks.len().saturating_sub(1) as f64));
        for (camera, s) in &self.image_stats {
            stats.insert(Self::video_key(camera), s.stat().json(true));
        }
        let path = self.path("meta/stats.json".into())?;
        std::fs::write(path, serde_json::to_vec_pretty(&serde_json::Value::Object(stats)).expect("JSON"))?;
        Ok(())
    }

    fn write_info(&mut self, splits: BTreeMap<String, (i64, i64)>) -> Result<(), ExportError> {
        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        let mut features = serde_json::Map::new();
        features.insert("observation.state".into(), json!({"dtype": "float32", "shape": [DIMS], "names": NAMES}));
        features.insert("action".into(), json!({"dtype": "float32", "shape": [DIMS], "names": NAMES}));
        for (camera, (w, h)) in &self.cameras {
            features.insert(
                Self::video_key(camera),
                json!({
                    "dtype": "video",
                    "shape": [h, w, 3],
                    "names": ["height", "width", "channels"],
                    "info": {
                        "video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false, "video.fps": self.fps, "video.channels": 3, "has_audio": false
                    }
                }),
            );
        }
        for (name, dtype) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
            ("next.reward", "float32"),
            ("next.done", "bool"),
            ("next.success", "bool"),
        ] {
            features.insert(name.into(), scalar(dtype));
        }
        if self.intervention_stats.is_some() {
            features.insert("intervention".into(), scalar("bool"));
        }
        let info = json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": self.episodes.len(),
            "total_frames": self.next_row,
            "total_tasks": self.tasks.len(),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": self.fps,
            "splits": splits.iter().map(|(k, (a, b))| (k.clone(), json!(format!("{a}:{b}")))).collect::<serde_json::Map<_, _>>(),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": if self.cameras.is_empty() { serde_json::Value::Null } else { json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4") },
            "features": features,
        });
        let path = self.path("meta/info.json".into())?;
        std::fs::write(path, serde_json::to_vec_pretty(&info).expect("JSON"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::Array;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    /// A recording with one joint state, camera image, command, console command and reward at
    /// each of `times`; command `i`'s first joint is `i`, so the rows show which command they
    /// hold, and the operator drove commands 3, 4 and 5 (an assisted take's intervention).
    fn record(path: &Path, times: &[u64], hz: &str) -> Vec<u8> {
        let mut rec = portal_recording::EpisodeRecorder::create(path).unwrap();
        let (rgb, depth) = (vec![90u8; 32 * 24 * 3], vec![500u16; 32 * 24]);
        for (i, &t) in times.iter().enumerate() {
            let q = [i as f32, 0.0, 0.0, -2.0, 0.0, 2.0, 0.8];
            rec.joint_state(t, &q, 0.0).unwrap();
            rec.camera(t, "front", &portal_recording::RgbdImage { width: 32, height: 24, rgb: &rgb, depth_mm: &depth }).unwrap();
            rec.action(t, &q, 0.0).unwrap();
            let intervention = (3..6).contains(&i);
            rec.teleop_command(t, portal_recording::TeleopCommand { intervention, deadman: intervention, ..Default::default() }).unwrap();
            rec.reward(t, i as f32).unwrap();
        }
        rec.finish([("control_hz", hz)].into_iter().collect()).unwrap();
        std::fs::read(path).unwrap()
    }

    fn attributes(id: &str) -> Attributes {
        Attributes {
            id: id.into(),
            task: "pouring".into(),
            split: "train".into(),
            source: "teleop".into(),
            target: "t".into(),
            material: "m".into(),
            location: "l".into(),
            success: None,
            reward_g: None,
            review: "accepted".into(),
            quality: [Some(1.0), Some(42.0), None, None, None, None, None],
        }
    }

    fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> &'a T {
        batch.column_by_name(name).unwrap_or_else(|| panic!("no {name}")).as_any().downcast_ref::<T>().expect(name)
    }

    #[test]
    fn a_slowed_take_is_drawn_on_the_grid_and_says_how_far_its_steps_were() {
        // Ten commands at 10 Hz, a stall (the next one 400 ms late), five more at 10 Hz.
        let dir = tempfile::tempdir().unwrap();
        let mut times: Vec<u64> = (0..10u64).map(|k| 1_000 + k * 100_000_000).collect();
        times.extend((0..5u64).map(|k| 1_000 + 1_300_000_000 + k * 100_000_000));
        let mcap = record(&dir.path().join("take.mcap"), &times, "10");
        let root = dir.path().join("out");
        let mut w = LeRobotWriter::new(&root, 10, vec!["pouring".into()], vec!["front".into()], "panda").unwrap().with_interventions(true);
        let summary = w.add_episode(&mcap, attributes("e1")).unwrap();
        assert_eq!(summary.rows, 18, "0 … 1.7 s at 10 Hz");
        w.finish(BTreeMap::from([("train".into(), (0, 1))])).unwrap();

        let read = |path: &str| {
            let file = File::open(root.join(path)).unwrap();
            ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap().next().unwrap().unwrap()
        };
        let data = read("data/chunk-000/file-000.parquet");
        let actions = column::<arrow_array::FixedSizeListArray>(&data, "action");
        let picked: Vec<f32> =
            (0..data.num_rows()).map(|k| actions.value(k).as_any().downcast_ref::<Float32Array>().unwrap().value(0)).collect();
        assert_eq!(picked, [0., 1., 2., 3., 4., 5., 6., 7., 8., 9., 9., 9., 10., 10., 11., 12., 13., 14.]);
        // Each row says whether the operator drove the command it holds.
        let driven = column::<BooleanArray>(&data, "intervention");
        let rows: Vec<usize> = (0..data.num_rows()).filter(|&k| driven.value(k)).collect();
        assert_eq!(rows, [3, 4, 5]);
        let stamps = column::<Float32Array>(&data, "timestamp");
        assert_eq!((stamps.value(0), stamps.value(17)), (0.0, 1.7));
        let episodes = read("meta/episodes/chunk-000/file-000.parquet");
        assert_eq!(column::<Int64Array>(&episodes, "length").value(0), 18);
        assert_eq!(column::<Float64Array>(&episodes, "portal/resampling_error_max_ms").value(0), 200.0);
        assert_eq!(column::<StringArray>(&episodes, "portal/review").value(0), "accepted");
        assert_eq!(column::<Int64Array>(&episodes, "portal/interventions").value(0), 3);
        let stats: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join("meta/stats.json")).unwrap()).unwrap();
        let mean = stats["intervention"]["mean"][0].as_f64().unwrap();
        assert!((mean - 3.0 / 18.0).abs() < 1e-9, "{}", stats["intervention"]);
        let info: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["features"]["intervention"]["dtype"], "bool");
        let jerk = column::<Float64Array>(&episodes, "portal/quality_jerk_rms");
        assert_eq!((jerk.value(0), column::<Float64Array>(&episodes, "portal/quality_idle_share").is_null(0)), (42.0, true));
        let mean = column::<Float64Array>(&episodes, "portal/resampling_error_mean_ms").value(0);
        assert!((mean - 400.0 / 18.0).abs() < 1e-6, "{mean}");
    }

    #[test]
    fn a_release_without_assisted_takes_has_no_intervention_column() {
        let dir = tempfile::tempdir().unwrap();
        let times: Vec<u64> = (0..10u64).map(|k| k * 100_000_000).collect();
        let mcap = record(&dir.path().join("take.mcap"), &times, "10");
        let root = dir.path().join("out");
        let mut w = LeRobotWriter::new(&root, 10, vec!["pouring".into()], vec!["front".into()], "panda").unwrap();
        w.add_episode(&mcap, attributes("e1")).unwrap();
        w.finish(BTreeMap::from([("train".into(), (0, 1))])).unwrap();
        let file = File::open(root.join("data/chunk-000/file-000.parquet")).unwrap();
        let data = ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap().next().unwrap().unwrap();
        assert!(data.column_by_name("intervention").is_none() && data.column_by_name("next.success").is_some());
        let info: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join("meta/info.json")).unwrap()).unwrap();
        assert!(info["features"].get("intervention").is_none(), "{}", info["features"]);
    }

    #[test]
    fn a_recording_whose_times_no_grid_can_hold_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let mcap = record(&dir.path().join("gap.mcap"), &[0, 3_600_000_000_000], "30");
        let mut w = LeRobotWriter::new(&dir.path().join("out"), 30, vec!["pouring".into()], vec!["front".into()], "panda").unwrap();
        let e = w.add_episode(&mcap, attributes("gap")).unwrap_err().to_string();
        assert_eq!(e, "episode gap: its 2 commands span 3600.0 s: more than a 30 Hz grid can stand for");
    }

    #[test]
    fn small_cameras_are_enlarged_by_a_whole_factor() {
        let rgb: Vec<u8> = (0..16 * 12 * 3).map(|i| (i % 251) as u8).collect();
        let big = enlarge_to_encode(RgbFrame { t_ns: 5, width: 16, height: 12, rgb: rgb.clone() });
        assert_eq!((big.width, big.height, big.t_ns, big.rgb.len()), (32, 24, 5, 32 * 24 * 3));
        // Pixel (x, y) of the original is the 2×2 block at (2x, 2y).
        for (x, y) in [(0u32, 0u32), (15, 11), (7, 3)] {
            let src = ((y * 16 + x) * 3) as usize;
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let dst = (((2 * y + dy) * 32 + 2 * x + dx) * 3) as usize;
                assert_eq!(big.rgb[dst..dst + 3], rgb[src..src + 3]);
            }
        }
        let same = enlarge_to_encode(RgbFrame { t_ns: 0, width: 128, height: 96, rgb: vec![0; 128 * 96 * 3] });
        assert_eq!((same.width, same.height), (128, 96));
    }
}
