//! The one way to read a recording: a streaming pass over any `Read` (a file, an upload's
//! temporary file, bytes in memory) with MCAP's sans-io reader, so memory is bounded by one
//! record whatever the file's size. Chunk CRCs (and, by default, the summary's) are checked, a
//! record over [`ReadOptions::max_record_bytes`] is refused before it is buffered, a message on
//! a channel never defined is an error, and a file that ends before its footer is truncated.
//! Everything in the file is hostile: it comes from a robot's host.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Deserialize;

use crate::metadata::EpisodeMetadata;
use crate::topics::{self, Topic};

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// Not MCAP, or corrupt: a bad CRC, a record too large, an impossible length.
    #[error("not a valid MCAP file: {0}")]
    Invalid(String),
    #[error("the recording is truncated (no footer)")]
    Truncated,
    #[error("a message on channel {0} that was never defined")]
    UndefinedChannel(u16),
    #[error("more than {0} channels")]
    TooManyChannels(usize),
    #[error("reading the recording: {0}")]
    Io(#[from] std::io::Error),
}

impl From<mcap::McapError> for ReadError {
    fn from(e: mcap::McapError) -> Self {
        ReadError::Invalid(e.to_string())
    }
}

#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// No single record (a chunk, an image) may be larger than this.
    pub max_record_bytes: usize,
    pub max_channels: usize,
    pub check_summary_crc: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions { max_record_bytes: 64 * 1024 * 1024, max_channels: 64, check_summary_crc: true }
    }
}

/// A channel as the file declares it.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    pub id: u16,
    pub topic: Topic,
    /// The schema's name as written (empty when the file names no schema).
    pub schema: String,
}

/// One message, borrowed from the reader until the next event.
#[derive(Debug, Clone, Copy)]
pub struct Message<'a> {
    pub channel: &'a Channel,
    pub log_time: u64,
    pub data: &'a [u8],
}

impl<'a> Message<'a> {
    pub fn topic(&self) -> &'a Topic {
        &self.channel.topic
    }

    /// The message as `M` (see [`crate::messages`]); an error names the topic.
    pub fn decode<M: Deserialize<'a>>(&self) -> Result<M, String> {
        serde_json::from_slice(self.data).map_err(|e| format!("{}: {e}", self.channel.topic))
    }
}

/// What a pass over a recording meets, in file order.
#[derive(Debug)]
pub enum Event<'a> {
    /// A channel, the first time it is declared (the summary repeats declarations; those are
    /// not reported again).
    Channel(&'a Channel),
    Message(Message<'a>),
    /// A metadata record: its name and entries.
    Metadata {
        name: String,
        entries: BTreeMap<String, String>,
    },
    /// The summary's statistics: how many messages the writer says it wrote.
    Statistics {
        message_count: u64,
    },
}

/// A streaming reader over one recording.
pub struct Reader<R: Read> {
    input: R,
    mcap: LinearReader,
    options: ReadOptions,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, Channel>,
    /// The current message's bytes.
    data: Vec<u8>,
    footer: bool,
}

impl<R: Read> Reader<R> {
    pub fn new(input: R) -> Self {
        Self::with_options(input, ReadOptions::default())
    }

    pub fn with_options(input: R, options: ReadOptions) -> Self {
        let linear = LinearReaderOptions::default()
            .with_record_length_limit(options.max_record_bytes)
            .with_validate_chunk_crcs(true)
            .with_validate_summary_section_crc(options.check_summary_crc);
        Reader {
            input,
            mcap: LinearReader::new_with_options(linear),
            options,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            data: Vec::new(),
            footer: false,
        }
    }

    /// The next event, or `None` at the end of a complete file.
    #[allow(clippy::should_implement_trait)] // events borrow from the reader: not an Iterator
    pub fn next(&mut self) -> Result<Option<Event<'_>>, ReadError> {
        Ok(match self.advance()? {
            Next::Channel(id) => Some(Event::Channel(&self.channels[&id])),
            Next::Message(id, log_time) => Some(Event::Message(self.message(id, log_time))),
            Next::Metadata(name, entries) => Some(Event::Metadata { name, entries }),
            Next::Statistics(message_count) => Some(Event::Statistics { message_count }),
            Next::End => None,
        })
    }

    /// The next message, passing over everything else.
    pub fn next_message(&mut self) -> Result<Option<Message<'_>>, ReadError> {
        loop {
            match self.advance()? {
                Next::Message(id, log_time) => return Ok(Some(self.message(id, log_time))),
                Next::End => return Ok(None),
                _ => {}
            }
        }
    }

    fn message(&self, id: u16, log_time: u64) -> Message<'_> {
        Message { channel: &self.channels[&id], log_time, data: &self.data }
    }

    /// Reads records up to the next one worth an event. A message's bytes are copied out of
    /// the decompressed chunk into `data` (one `memcpy`): the event may then borrow the reader
    /// without holding the MCAP reader's buffer across calls.
    fn advance(&mut self) -> Result<Next, ReadError> {
        loop {
            let Some(event) = self.mcap.next_event() else {
                return if self.footer { Ok(Next::End) } else { Err(ReadError::Truncated) };
            };
            let (opcode, body) = match event? {
                LinearReadEvent::ReadRequest(need) => {
                    let n = self.input.read(self.mcap.insert(need))?;
                    self.mcap.notify_read(n);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            match mcap::parse_record(opcode, body)? {
                Record::Schema { header, .. } => {
                    self.schemas.insert(header.id, header.name);
                }
                Record::Channel(c) => {
                    if self.channels.contains_key(&c.id) {
                        continue;
                    }
                    if self.channels.len() >= self.options.max_channels {
                        return Err(ReadError::TooManyChannels(self.options.max_channels));
                    }
                    let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    self.channels.insert(c.id, Channel { id: c.id, topic: Topic::parse(&c.topic), schema });
                    return Ok(Next::Channel(c.id));
                }
                Record::Message { header, data } => {
                    if !self.channels.contains_key(&header.channel_id) {
                        return Err(ReadError::UndefinedChannel(header.channel_id));
                    }
                    self.data.clear();
                    self.data.extend_from_slice(&data);
                    return Ok(Next::Message(header.channel_id, header.log_time));
                }
                Record::Metadata(m) => return Ok(Next::Metadata(m.name, m.metadata)),
                Record::Statistics(s) => return Ok(Next::Statistics(s.message_count)),
                Record::Footer(_) => self.footer = true,
                _ => {}
            }
        }
    }
}

/// What [`Reader::advance`] found, owning nothing of the MCAP reader's buffer.
enum Next {
    Channel(u16),
    Message(u16, u64),
    Metadata(String, BTreeMap<String, String>),
    Statistics(u64),
    End,
}

/// A whole recording in memory, for tests and tools that look at small files; the portal's
/// own readers stream.
#[derive(Debug, Default)]
pub struct Contents {
    /// Channels by topic, with their schema names.
    pub channels: BTreeMap<Topic, Channel>,
    /// Every message in file order: topic, log time, bytes.
    pub messages: Vec<(Topic, u64, Vec<u8>)>,
    /// The `episode` metadata record.
    pub metadata: Option<EpisodeMetadata>,
    /// The summary's message count.
    pub statistics: Option<u64>,
}

impl Contents {
    pub fn read<R: Read>(input: R) -> Result<Contents, ReadError> {
        let mut reader = Reader::new(input);
        let mut out = Contents::default();
        while let Some(event) = reader.next()? {
            match event {
                Event::Channel(c) => {
                    out.channels.insert(c.topic.clone(), c.clone());
                }
                Event::Message(m) => out.messages.push((m.topic().clone(), m.log_time, m.data.to_vec())),
                Event::Metadata { name, entries } if name == topics::EPISODE_METADATA => out.metadata = Some(entries.into()),
                Event::Metadata { .. } => {}
                Event::Statistics { message_count } => out.statistics = Some(message_count),
            }
        }
        Ok(out)
    }

    /// Messages on `topic`, decoded, with their log times.
    pub fn decoded<'a, M: Deserialize<'a>>(&'a self, topic: &Topic) -> Result<Vec<(u64, M)>, String> {
        self.messages
            .iter()
            .filter(|(t, _, _)| t == topic)
            .map(|(_, time, data)| Ok((*time, serde_json::from_slice(data).map_err(|e| format!("{topic}: {e}"))?)))
            .collect()
    }

    /// How many messages each topic has.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        let mut counts = BTreeMap::new();
        for (t, _, _) in &self.messages {
            *counts.entry(t.to_string()).or_default() += 1;
        }
        counts
    }

    /// Each topic's schema name, by the topic's text.
    pub fn schemas(&self) -> BTreeMap<String, String> {
        self.channels.iter().map(|(t, c)| (t.to_string(), c.schema.clone())).collect()
    }
}
