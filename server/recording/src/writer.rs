//! Writing recordings: [`RecordingWriter`] puts typed messages on topics (declaring each channel
//! and schema on first use), and [`EpisodeRecorder`], the worker's recorder, adds what an
//! episode records: joint states, commands, policy queries, operator commands, the reward, and
//! camera frames encoded as JPEG (colour) and 16-bit PNG (depth in millimetres). Files are
//! zstd-chunked with a summary and indexes.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use serde::Serialize;

use crate::messages::{CompressedImage, JointCommand, JointState, PolicyQuery, RemoteQuery, Reward, Stamp, TeleopCommand, json_schema};
use crate::metadata::EpisodeMetadata;
use crate::topics::{self, Topic};

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("writing the recording: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("encoding an image: {0}")]
    Image(String),
    #[error("{0} is not a topic of the recording format")]
    UnknownTopic(String),
}

/// A camera frame to record: `width × height` RGB bytes and depth in millimetres.
#[derive(Debug, Clone, Copy)]
pub struct RgbdImage<'a> {
    pub width: u32,
    pub height: u32,
    pub rgb: &'a [u8],
    pub depth_mm: &'a [u16],
}

/// Typed messages onto the recording's topics.
pub struct RecordingWriter<W: Write + Seek> {
    writer: Writer<W>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<Topic, u16>,
    sequence: u32,
    last_time: u64,
}

impl<W: Write + Seek> RecordingWriter<W> {
    pub fn new(out: W) -> Result<Self, RecordingError> {
        Self::with_chunk_size(out, None)
    }

    /// With chunks of about `chunk_bytes` (`None`: the MCAP writer's default). A chunk reaches
    /// the file whole only once it is closed, so this bounds what a crash can lose.
    pub fn with_chunk_size(out: W, chunk_bytes: Option<u64>) -> Result<Self, RecordingError> {
        let mut options = WriteOptions::new().compression(Some(Compression::Zstd));
        if let Some(n) = chunk_bytes {
            options = options.chunk_size(Some(n));
        }
        let writer = options.create(out)?;
        Ok(RecordingWriter { writer, schemas: HashMap::new(), channels: HashMap::new(), sequence: 0, last_time: 0 })
    }

    fn schema(&mut self, name: &'static str) -> Result<u16, RecordingError> {
        if let Some(id) = self.schemas.get(name) {
            return Ok(*id);
        }
        let id = self.writer.add_schema(name, "jsonschema", json_schema(name).as_bytes())?;
        self.schemas.insert(name, id);
        Ok(id)
    }

    /// The channel of `topic`, declared (with its schema) the first time it is used.
    fn channel(&mut self, topic: &Topic) -> Result<u16, RecordingError> {
        if let Some(id) = self.channels.get(topic) {
            return Ok(*id);
        }
        let name = topic.schema().ok_or_else(|| RecordingError::UnknownTopic(topic.to_string()))?;
        let schema = self.schema(name)?;
        let id = self.writer.add_channel(schema, &topic.to_string(), "json", &Default::default())?;
        self.channels.insert(topic.clone(), id);
        Ok(id)
    }

    /// Writes `message` on `topic` at `t_ns`. Log times never go backwards, whatever the
    /// caller's clock did.
    pub fn write<M: Serialize>(&mut self, topic: &Topic, t_ns: u64, message: &M) -> Result<(), RecordingError> {
        let data = serde_json::to_vec(message).expect("recording messages serialise");
        self.write_encoded(topic, t_ns, &data)
    }

    /// Writes a message already encoded as JSON (a salvaged recording's, copied as it was).
    pub(crate) fn write_encoded(&mut self, topic: &Topic, t_ns: u64, data: &[u8]) -> Result<(), RecordingError> {
        let channel_id = self.channel(topic)?;
        let t = t_ns.max(self.last_time);
        self.last_time = t;
        self.sequence += 1;
        self.writer.write_to_known_channel(&MessageHeader { channel_id, sequence: self.sequence, log_time: t, publish_time: t }, data)?;
        Ok(())
    }

    /// Writes the `episode` metadata record and the summary, and closes the file.
    pub fn finish(mut self, metadata: EpisodeMetadata) -> Result<(), RecordingError> {
        self.writer.write_metadata(&Metadata { name: topics::EPISODE_METADATA.into(), metadata: metadata.into_entries() })?;
        self.writer.finish()?;
        Ok(())
    }
}

/// Records one episode to a file.
pub struct EpisodeRecorder {
    out: RecordingWriter<BufWriter<File>>,
}

fn jpeg(image: &RgbdImage, quality: u8) -> Result<Vec<u8>, RecordingError> {
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, quality)
        .encode(image.rgb, image.width as u16, image.height as u16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| RecordingError::Image(e.to_string()))?;
    Ok(out)
}

fn depth_png(image: &RgbdImage) -> Result<Vec<u8>, RecordingError> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, image.width, image.height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    // fdeflate: half the recorder's time went to the default level's deflate, a fresh
    // compressor (zeroed tables) per frame included; this one is a few percent larger.
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header().map_err(|e| RecordingError::Image(e.to_string()))?;
    let be: Vec<u8> = image.depth_mm.iter().flat_map(|d| d.to_be_bytes()).collect();
    writer.write_image_data(&be).map_err(|e| RecordingError::Image(e.to_string()))?;
    writer.finish().map_err(|e| RecordingError::Image(e.to_string()))?;
    Ok(out)
}

impl EpisodeRecorder {
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        Self::create_with_chunk_size(path, None)
    }

    /// A recorder whose file is written in chunks of about `chunk_bytes`: what a crash loses
    /// is the unfinished chunk ([`crate::salvage`]).
    pub fn create_with_chunk_size(path: &Path, chunk_bytes: Option<u64>) -> Result<Self, RecordingError> {
        let mut out = RecordingWriter::with_chunk_size(BufWriter::new(File::create(path)?), chunk_bytes)?;
        // Every episode has these; declared up front, in the order recordings always had them.
        for schema in [topics::COMPRESSED_IMAGE_SCHEMA, topics::JOINT_STATE_SCHEMA, topics::JOINT_COMMAND_SCHEMA, topics::REWARD_SCHEMA] {
            out.schema(schema)?;
        }
        for topic in [Topic::JointStates, Topic::Command, Topic::Reward] {
            out.channel(&topic)?;
        }
        Ok(EpisodeRecorder { out })
    }

    pub fn joint_state(&mut self, t_ns: u64, q: &[f32; 7], gripper: f32) -> Result<(), RecordingError> {
        self.out.write(&Topic::JointStates, t_ns, &JointState::new(t_ns, q, gripper))
    }

    pub fn action(&mut self, t_ns: u64, q: &[f32; 7], gripper: f32) -> Result<(), RecordingError> {
        self.out.write(&Topic::Command, t_ns, &JointCommand::new(t_ns, q, gripper))
    }

    /// One policy query: how long inference took and how many actions it returned.
    pub fn policy_query(&mut self, t_ns: u64, latency_ms: f64, actions: usize, remote: Option<RemoteQuery>) -> Result<(), RecordingError> {
        self.out.write(&Topic::PolicyQuery, t_ns, &PolicyQuery { actions, latency_ms, timestamp: Stamp::from_ns(t_ns), remote })
    }

    /// The operator command a control step saw (`/teleop/command`), stamped here with `t_ns`.
    pub fn teleop_command(&mut self, t_ns: u64, mut command: TeleopCommand) -> Result<(), RecordingError> {
        command.timestamp = Stamp::from_ns(t_ns);
        self.out.write(&Topic::TeleopCommand, t_ns, &command)
    }

    pub fn reward(&mut self, t_ns: u64, grams: f32) -> Result<(), RecordingError> {
        self.out.write(&Topic::Reward, t_ns, &Reward::new(t_ns, grams))
    }

    /// One camera frame: `/camera/<name>/rgb` (JPEG) and `/camera/<name>/depth` (PNG, mm).
    pub fn camera(&mut self, t_ns: u64, name: &str, image: &RgbdImage) -> Result<(), RecordingError> {
        let (rgb, depth) = (Topic::CameraRgb(name.to_owned()), Topic::CameraDepth(name.to_owned()));
        // Both channels exist before the first message, as they always have.
        self.out.channel(&rgb)?;
        self.out.channel(&depth)?;
        let (jpeg, png) = (jpeg(image, 90)?, depth_png(image)?);
        let frame_id = format!("{name}_camera");
        self.out.write(&rgb, t_ns, &CompressedImage::new(t_ns, frame_id.clone(), "jpeg", &jpeg))?;
        self.out.write(&depth, t_ns, &CompressedImage::new(t_ns, frame_id, "png", &png))
    }

    /// One frame of the evaluation video: `/video/<name>/rgb` (JPEG), for people to judge the
    /// episode by; not an observation.
    pub fn video(&mut self, t_ns: u64, name: &str, image: &RgbdImage) -> Result<(), RecordingError> {
        let jpeg = jpeg(image, 85)?;
        self.out.write(&Topic::VideoRgb(name.to_owned()), t_ns, &CompressedImage::new(t_ns, format!("{name}_video"), "jpeg", &jpeg))
    }

    /// Writes the `episode` metadata record and the summary, and closes the file.
    pub fn finish(self, metadata: EpisodeMetadata) -> Result<(), RecordingError> {
        self.out.finish(metadata)
    }
}
