//! Reading an uploaded MCAP recording before it is accepted: one streaming pass over the file
//! (bounded memory, chunk CRCs checked) that collects channels, message counts and times, the
//! `episode` metadata record, and the quality checks run on ingest.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// No single record (a chunk, an image) may be larger than this.
const MAX_RECORD_BYTES: usize = 64 * 1024 * 1024;
const MAX_CHANNELS: usize = 64;

#[derive(Debug, Clone, PartialEq)]
pub struct ChannelStats {
    pub topic: String,
    pub schema: String,
    pub messages: u64,
}

/// What a valid recording contains.
#[derive(Debug, Clone)]
pub struct Inspection {
    pub channels: BTreeMap<u16, ChannelStats>,
    pub metadata: BTreeMap<String, String>,
    pub messages: u64,
    /// Quality problems found; empty when the recording passed every check.
    pub problems: Vec<String>,
}

impl Inspection {
    pub fn messages_on(&self, topic: &str) -> u64 {
        self.channels.values().filter(|c| c.topic == topic).map(|c| c.messages).sum()
    }
}

/// Reads the file at `path`. An error means it is not an acceptable recording at all
/// (not MCAP, corrupt, truncated, no `episode` metadata); quality problems of a readable
/// recording are listed in [`Inspection::problems`] instead.
pub fn inspect(path: &Path) -> Result<Inspection, String> {
    let mut file = std::fs::File::open(path).map_err(|e| format!("reading the upload: {e}"))?;
    let options = LinearReaderOptions::default()
        .with_record_length_limit(MAX_RECORD_BYTES)
        .with_validate_chunk_crcs(true)
        .with_validate_summary_section_crc(true);
    let mut reader = LinearReader::new_with_options(options);
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: BTreeMap<u16, ChannelStats> = BTreeMap::new();
    let mut last_time: HashMap<u16, u64> = HashMap::new();
    let mut metadata = None;
    let mut statistics = None;
    let mut messages = 0u64;
    let mut problems = Vec::new();
    let mut seen_footer = false;
    let mut motion = super::qa::Motion::default();
    let note = |problems: &mut Vec<String>, p: String| {
        if problems.len() < 20 && !problems.contains(&p) {
            problems.push(p);
        }
    };
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| format!("not a valid MCAP file: {e}"))?;
        let (opcode, data) = match event {
            LinearReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need)).map_err(|e| format!("reading the upload: {e}"))?;
                reader.notify_read(n);
                continue;
            }
            LinearReadEvent::Record { opcode, data } => (opcode, data),
        };
        let record = mcap::parse_record(opcode, data).map_err(|e| format!("not a valid MCAP file: {e}"))?;
        match record {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                if !channels.contains_key(&c.id) && channels.len() >= MAX_CHANNELS {
                    return Err(format!("more than {MAX_CHANNELS} channels"));
                }
                let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                channels.entry(c.id).or_insert(ChannelStats { topic: c.topic, schema, messages: 0 });
            }
            Record::Message { header, data } => {
                messages += 1;
                let Some(channel) = channels.get_mut(&header.channel_id) else {
                    return Err(format!("a message on channel {} that was never defined", header.channel_id));
                };
                channel.messages += 1;
                let last = last_time.entry(header.channel_id).or_insert(0);
                if header.log_time < *last {
                    note(&mut problems, format!("timestamps go backwards on {}", channel.topic));
                }
                *last = header.log_time;
                check_message(&channel.topic, &data, &mut |p| note(&mut problems, p));
                motion.observe(&channel.topic, header.log_time, &data);
            }
            Record::Metadata(m) if m.name == "episode" => {
                let duplicate = metadata.is_some();
                metadata = Some(m.metadata);
                if duplicate {
                    return Err("more than one `episode` metadata record".into());
                }
            }
            Record::Statistics(s) => statistics = Some(s.message_count),
            Record::Footer(_) => seen_footer = true,
            _ => {}
        }
    }
    if !seen_footer {
        return Err("the recording is truncated (no footer)".into());
    }
    let Some(metadata) = metadata else {
        return Err("the recording has no `episode` metadata record".into());
    };
    match statistics {
        None => note(&mut problems, "no summary statistics".into()),
        Some(n) if n != messages => note(&mut problems, format!("the summary counts {n} messages; the file holds {messages}")),
        _ => {}
    }
    if metadata.get("source").map(String::as_str) == Some("teleop") {
        for p in motion.teleop_problems(&metadata) {
            note(&mut problems, p);
        }
    }
    let mut inspection = Inspection { channels, metadata, messages, problems };
    for topic in ["/robot/joint_states", "/robot/command"] {
        if inspection.messages_on(topic) == 0 {
            inspection.problems.push(format!("no messages on {topic}"));
        }
    }
    let has_camera =
        inspection.channels.values().any(|c| c.topic.ends_with("/rgb") && c.messages > 0 && c.schema == "foxglove.CompressedImage");
    if !has_camera {
        inspection.problems.push("no camera images".into());
    }
    Ok(inspection)
}

/// Per-message checks: decodable JSON, finite joint values, image formats.
fn check_message(topic: &str, data: &[u8], note: &mut dyn FnMut(String)) {
    let finite_array = |v: &serde_json::Value, n: usize| {
        v.as_array().is_some_and(|a| a.len() == n && a.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)))
    };
    match topic {
        "/robot/joint_states" | "/robot/command" => match serde_json::from_slice::<serde_json::Value>(data) {
            Ok(v) if finite_array(&v["position"], 7) => {}
            Ok(_) => note(format!("{topic}: a message without 7 finite joint positions")),
            Err(_) => note(format!("{topic}: a message that is not JSON")),
        },
        t if t.starts_with("/camera/") => match serde_json::from_slice::<serde_json::Value>(data) {
            Ok(v) if matches!(v["format"].as_str(), Some("jpeg" | "png")) && v["data"].is_string() => {}
            _ => note(format!("{topic}: a message that is not a JPEG or PNG CompressedImage")),
        },
        _ => {}
    }
}
