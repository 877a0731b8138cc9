//! Episode recording: one MCAP file per episode (zstd chunks, with summary and indexes), the
//! lossless master copy of everything the cell saw and did.
//!
//! Channels use JSON message encoding with JSON Schemas: cameras as Foxglove's well-known
//! `foxglove.CompressedImage` (RGB as JPEG, depth losslessly as 16-bit PNG in millimetres), so a
//! recording opens in Foxglove as it is; joint states, commanded actions and rewards with
//! schemas of our own. An `episode` metadata record holds the task, conditions, seed, who acted
//! (policy or operator) and timing statistics.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use portal_sim::camera::RgbdFrame;
use serde_json::json;

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("writing the recording: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("encoding an image: {0}")]
    Image(String),
}

const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","description":"A compressed image","type":"object","properties":{"timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;
const JOINT_STATE_SCHEMA: &str = r#"{"title":"portal.JointState","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"name":{"type":"array","items":{"type":"string"}},"position":{"type":"array","items":{"type":"number"}},"gripper":{"type":"number"}}}"#;
const ACTION_SCHEMA: &str = r#"{"title":"portal.JointCommand","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"position":{"type":"array","items":{"type":"number"}},"gripper":{"type":"number"}}}"#;
const INFERENCE_SCHEMA: &str = r#"{"title":"portal.PolicyQuery","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"latency_ms":{"type":"number"},"actions":{"type":"integer"}}}"#;
const TELEOP_COMMAND_SCHEMA: &str = r#"{"title":"portal.TeleopCommand","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"seq":{"type":["integer","null"]},"sent_ms":{"type":["number","null"]},"age_ms":{"type":["number","null"]},"linear":{"type":"array","items":{"type":"number"}},"angular":{"type":"array","items":{"type":"number"}},"gripper":{"type":"number"},"deadman":{"type":"boolean"},"holding":{"type":["string","null"]},"clamped":{"type":"array","items":{"type":"string"}}}}"#;
const REWARD_SCHEMA: &str = r#"{"title":"portal.Reward","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"grams":{"type":"number"}}}"#;

pub const JOINT_NAMES: [&str; 7] =
    ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"];

fn stamp(t_ns: u64) -> serde_json::Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

struct Channels {
    joints: u16,
    action: u16,
    reward: u16,
    /// Created on first use: only policy episodes have queries.
    inference: Option<u16>,
    /// Created on first use: only teleoperated episodes have operator commands.
    teleop: Option<u16>,
}

/// One `/teleop/command` message.
#[derive(Debug, Clone, Default)]
pub struct TeleopCommandRecord {
    pub seq: Option<u64>,
    pub sent_ms: Option<f64>,
    pub age_ms: Option<f64>,
    pub linear: [f32; 3],
    pub angular: [f32; 3],
    pub gripper: f32,
    pub deadman: bool,
    pub holding: Option<&'static str>,
    pub clamped: Vec<String>,
}

pub struct EpisodeRecorder {
    writer: Writer<BufWriter<File>>,
    channels: Channels,
    image_schema: u16,
    cameras: BTreeMap<String, (u16, u16)>,
    /// `/video/<name>/rgb` channels.
    videos: BTreeMap<String, u16>,
    sequence: u32,
    last_time: u64,
}

impl EpisodeRecorder {
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let file = BufWriter::new(File::create(path)?);
        let mut writer = WriteOptions::new().compression(Some(Compression::Zstd)).create(file)?;
        let none = BTreeMap::new();
        let image_schema = writer.add_schema("foxglove.CompressedImage", "jsonschema", COMPRESSED_IMAGE_SCHEMA.as_bytes())?;
        let js = writer.add_schema("portal.JointState", "jsonschema", JOINT_STATE_SCHEMA.as_bytes())?;
        let ac = writer.add_schema("portal.JointCommand", "jsonschema", ACTION_SCHEMA.as_bytes())?;
        let rw = writer.add_schema("portal.Reward", "jsonschema", REWARD_SCHEMA.as_bytes())?;
        let channels = Channels {
            joints: writer.add_channel(js, "/robot/joint_states", "json", &none)?,
            action: writer.add_channel(ac, "/robot/command", "json", &none)?,
            reward: writer.add_channel(rw, "/task/reward", "json", &none)?,
            inference: None,
            teleop: None,
        };
        Ok(Self { writer, channels, image_schema, cameras: BTreeMap::new(), videos: BTreeMap::new(), sequence: 0, last_time: 0 })
    }

    fn write(&mut self, channel_id: u16, t_ns: u64, value: &serde_json::Value) -> Result<(), RecordingError> {
        // Log times never go backwards, whatever the caller's clock did.
        let t = t_ns.max(self.last_time);
        self.last_time = t;
        self.sequence += 1;
        let data = serde_json::to_vec(value).expect("JSON values serialise");
        self.writer.write_to_known_channel(&MessageHeader { channel_id, sequence: self.sequence, log_time: t, publish_time: t }, &data)?;
        Ok(())
    }

    pub fn joint_state(&mut self, t_ns: u64, q: &[f32; 7], gripper: f32) -> Result<(), RecordingError> {
        let v = json!({"timestamp": stamp(t_ns), "name": JOINT_NAMES, "position": q, "gripper": gripper});
        self.write(self.channels.joints, t_ns, &v)
    }

    pub fn action(&mut self, t_ns: u64, q: &[f32; 7], gripper: f32) -> Result<(), RecordingError> {
        let v = json!({"timestamp": stamp(t_ns), "position": q, "gripper": gripper});
        self.write(self.channels.action, t_ns, &v)
    }

    /// One policy query: how long inference took and how many actions it returned.
    pub fn policy_query(&mut self, t_ns: u64, latency_ms: f64, actions: usize) -> Result<(), RecordingError> {
        let channel = match self.channels.inference {
            Some(c) => c,
            None => {
                let schema = self.writer.add_schema("portal.PolicyQuery", "jsonschema", INFERENCE_SCHEMA.as_bytes())?;
                let c = self.writer.add_channel(schema, "/policy/query", "json", &BTreeMap::new())?;
                self.channels.inference = Some(c);
                c
            }
        };
        let v = json!({"timestamp": stamp(t_ns), "latency_ms": latency_ms, "actions": actions});
        self.write(channel, t_ns, &v)
    }

    /// The raw operator command a control step saw (`/teleop/command`), what the safety filter
    /// made of it, and how old it was: `None` fields when no command had arrived yet.
    pub fn teleop_command(&mut self, t_ns: u64, c: &TeleopCommandRecord) -> Result<(), RecordingError> {
        let channel = match self.channels.teleop {
            Some(ch) => ch,
            None => {
                let schema = self.writer.add_schema("portal.TeleopCommand", "jsonschema", TELEOP_COMMAND_SCHEMA.as_bytes())?;
                let ch = self.writer.add_channel(schema, "/teleop/command", "json", &BTreeMap::new())?;
                self.channels.teleop = Some(ch);
                ch
            }
        };
        // JSON has no NaN: a refused non-finite command is recorded with nulls in its place.
        let finite = |v: f32| if v.is_finite() { json!(v) } else { serde_json::Value::Null };
        let v = json!({
            "timestamp": stamp(t_ns),
            "seq": c.seq,
            "sent_ms": c.sent_ms.filter(|v| v.is_finite()),
            "age_ms": c.age_ms,
            "linear": c.linear.map(finite),
            "angular": c.angular.map(finite),
            "gripper": finite(c.gripper),
            "deadman": c.deadman,
            "holding": c.holding,
            "clamped": c.clamped,
        });
        self.write(channel, t_ns, &v)
    }

    pub fn reward(&mut self, t_ns: u64, grams: f32) -> Result<(), RecordingError> {
        let v = json!({"timestamp": stamp(t_ns), "grams": grams});
        self.write(self.channels.reward, t_ns, &v)
    }

    /// One camera frame: `/camera/<name>/rgb` (JPEG) and `/camera/<name>/depth` (PNG, mm).
    pub fn camera(&mut self, t_ns: u64, name: &str, frame: &RgbdFrame) -> Result<(), RecordingError> {
        let (rgb_ch, depth_ch) = match self.cameras.get(name) {
            Some(c) => *c,
            None => {
                let none = BTreeMap::new();
                let schema = self.image_schema;
                let rgb = self.writer.add_channel(schema, &format!("/camera/{name}/rgb"), "json", &none)?;
                let depth = self.writer.add_channel(schema, &format!("/camera/{name}/depth"), "json", &none)?;
                self.cameras.insert(name.to_owned(), (rgb, depth));
                (rgb, depth)
            }
        };
        let (w, h) = (frame.width, frame.height);
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, 90)
            .encode(&frame.rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .map_err(|e| RecordingError::Image(e.to_string()))?;
        let mut png_bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut png_bytes, w, h);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            // fdeflate: half the recorder's time went to the default level's deflate, a fresh
            // compressor (zeroed tables) per frame included; this one is a few percent larger.
            enc.set_compression(png::Compression::Fast);
            let mut writer = enc.write_header().map_err(|e| RecordingError::Image(e.to_string()))?;
            let be: Vec<u8> = frame.depth_mm.iter().flat_map(|d| d.to_be_bytes()).collect();
            writer.write_image_data(&be).map_err(|e| RecordingError::Image(e.to_string()))?;
        }
        let frame_id = format!("{name}_camera");
        let rgb = json!({"timestamp": stamp(t_ns), "frame_id": frame_id, "data": STANDARD.encode(&jpeg), "format": "jpeg"});
        let depth = json!({"timestamp": stamp(t_ns), "frame_id": frame_id, "data": STANDARD.encode(&png_bytes), "format": "png"});
        self.write(rgb_ch, t_ns, &rgb)?;
        self.write(depth_ch, t_ns, &depth)
    }

    /// One frame of the evaluation video: `/video/<name>/rgb` (JPEG), the same
    /// `foxglove.CompressedImage` as the cameras but not an observation, so catalogues,
    /// QA and dataset exports (which read `/camera/*`) leave it alone.
    pub fn video(&mut self, t_ns: u64, name: &str, frame: &RgbdFrame) -> Result<(), RecordingError> {
        let channel = match self.videos.get(name) {
            Some(c) => *c,
            None => {
                let c = self.writer.add_channel(self.image_schema, &format!("/video/{name}/rgb"), "json", &BTreeMap::new())?;
                self.videos.insert(name.to_owned(), c);
                c
            }
        };
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, 85)
            .encode(&frame.rgb, frame.width as u16, frame.height as u16, jpeg_encoder::ColorType::Rgb)
            .map_err(|e| RecordingError::Image(e.to_string()))?;
        let v = json!({"timestamp": stamp(t_ns), "frame_id": format!("{name}_video"), "data": STANDARD.encode(&jpeg), "format": "jpeg"});
        self.write(channel, t_ns, &v)
    }

    /// Writes the `episode` metadata record and the summary, and closes the file.
    pub fn finish(mut self, metadata: BTreeMap<String, String>) -> Result<(), RecordingError> {
        self.writer.write_metadata(&Metadata { name: "episode".into(), metadata })?;
        self.writer.finish()?;
        Ok(())
    }
}
