//! Reading an uploaded MCAP recording before it is accepted: one streaming pass over the file
//! with the recording crate's reader (bounded memory, chunk and summary CRCs checked) that
//! collects channels, message counts and times, the `episode` metadata record, and the quality
//! checks run on ingest.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use portal_recording::{CompressedImage, EpisodeMetadata, Event, JointCommand, JointState, Reader, Topic, topics};

#[derive(Debug, Clone, PartialEq)]
pub struct ChannelStats {
    pub topic: Topic,
    pub schema: String,
    pub messages: u64,
}

/// What a valid recording contains.
#[derive(Debug, Clone)]
pub struct Inspection {
    pub channels: BTreeMap<u16, ChannelStats>,
    pub metadata: EpisodeMetadata,
    pub messages: u64,
    /// Quality problems found; empty when the recording passed every check.
    pub problems: Vec<String>,
    /// What the episode cost the cell.
    pub wear: super::wear::Wear,
    /// Its quality metrics, from the recording alone.
    pub quality: portal_protocol::EpisodeQuality,
}

impl Inspection {
    pub fn messages_on(&self, topic: &Topic) -> u64 {
        self.channels.values().filter(|c| c.topic == *topic).map(|c| c.messages).sum()
    }
}

/// Reads the file at `path`. An error means it is not an acceptable recording at all
/// (not MCAP, corrupt, truncated, no `episode` metadata); quality problems of a readable
/// recording are listed in [`Inspection::problems`] instead.
pub fn inspect(path: &Path) -> Result<Inspection, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("reading the upload: {e}"))?;
    let mut reader = Reader::new(std::io::BufReader::new(file));
    let mut channels: BTreeMap<u16, ChannelStats> = BTreeMap::new();
    let mut last_time: HashMap<u16, u64> = HashMap::new();
    let mut metadata = None;
    let mut statistics = None;
    let mut messages = 0u64;
    let mut problems = Vec::new();
    let mut motion = super::qa::Motion::default();
    let note = |problems: &mut Vec<String>, p: String| {
        if problems.len() < 20 && !problems.contains(&p) {
            problems.push(p);
        }
    };
    while let Some(event) = reader.next().map_err(|e| e.to_string())? {
        match event {
            Event::Channel(c) => {
                channels.insert(c.id, ChannelStats { topic: c.topic.clone(), schema: c.schema.clone(), messages: 0 });
            }
            Event::Message(m) => {
                messages += 1;
                let channel = channels.get_mut(&m.channel.id).expect("the reader refuses messages on undefined channels");
                channel.messages += 1;
                let last = last_time.entry(m.channel.id).or_insert(0);
                if m.log_time < *last {
                    note(&mut problems, format!("timestamps go backwards on {}", channel.topic));
                }
                *last = m.log_time;
                check_message(&m, &mut |p| note(&mut problems, p));
                motion.observe(m.topic(), m.log_time, m.data);
            }
            Event::Metadata { name, entries } if name == topics::EPISODE_METADATA => {
                if metadata.replace(EpisodeMetadata::from(entries)).is_some() {
                    return Err("more than one `episode` metadata record".into());
                }
            }
            Event::Metadata { .. } => {}
            Event::Statistics { message_count } => statistics = Some(message_count),
        }
    }
    let Some(metadata) = metadata else {
        return Err("the recording has no `episode` metadata record".into());
    };
    match statistics {
        None => note(&mut problems, "no summary statistics".into()),
        Some(n) if n != messages => note(&mut problems, format!("the summary counts {n} messages; the file holds {messages}")),
        _ => {}
    }
    if metadata.is_take() {
        for p in motion.teleop_problems(&metadata) {
            note(&mut problems, p);
        }
    }
    let wear = motion.wear().clone();
    let quality = motion.quality(&metadata);
    let mut inspection = Inspection { channels, metadata, messages, problems, wear, quality };
    for topic in [Topic::JointStates, Topic::Command] {
        if inspection.messages_on(&topic) == 0 {
            inspection.problems.push(format!("no messages on {topic}"));
        }
    }
    let has_camera = inspection.channels.values().any(|c| {
        matches!(c.topic, Topic::CameraRgb(_) | Topic::VideoRgb(_)) && c.messages > 0 && c.schema == topics::COMPRESSED_IMAGE_SCHEMA
    });
    if !has_camera {
        inspection.problems.push("no camera images".into());
    }
    Ok(inspection)
}

/// Per-message checks: decodable messages, finite joint values, image formats.
fn check_message(m: &portal_recording::Message, note: &mut dyn FnMut(String)) {
    let topic = m.topic();
    let joints = match topic {
        Topic::JointStates => m.decode::<JointState>().map(|s| s.joints()),
        Topic::Command => m.decode::<JointCommand>().map(|c| c.joints()),
        Topic::CameraRgb(_) | Topic::CameraDepth(_) => {
            if !m.decode::<CompressedImage>().is_ok_and(|i| matches!(i.format.as_ref(), "jpeg" | "png")) {
                note(format!("{topic}: a message that is not a JPEG or PNG CompressedImage"));
            }
            return;
        }
        _ => return,
    };
    match joints {
        Ok(Some(_)) => {}
        Ok(None) => note(format!("{topic}: a message without 7 finite joint positions")),
        Err(_) => note(format!("{topic}: a message that is not a {}", topic.schema().unwrap_or("message"))),
    }
}
