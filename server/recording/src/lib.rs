//! The episode recording format (SPEC §2, "Recordings"): one MCAP file per episode, the lossless
//! master copy of everything a cell saw and did. This crate owns it whole: the topic and schema
//! names ([`topics`]), a typed message for every channel ([`messages`]), the `episode` metadata
//! record's keys ([`metadata`]), the writer the worker records with ([`writer`]), the salvage of
//! a recording its writer never finished ([`salvage`]), and the one
//! streaming reader (bounded memory, CRCs checked) that ingest, QA, media, exports and the offline
//! metric read with ([`reader`]). No other crate depends on `mcap`; a new recorded channel is a
//! topic, a message and a writer method here.
//!
//! Channels use JSON message encoding with JSON Schemas. Cameras are Foxglove's well-known
//! `foxglove.CompressedImage` (RGB as JPEG, depth losslessly as 16-bit PNG in millimetres), so a
//! recording opens in Foxglove as it is; joint states, commands, rewards, policy queries and
//! operator commands have schemas of our own (`portal.*`).

pub mod messages;
pub mod metadata;
pub mod reader;
pub mod salvage;
pub mod series;
pub mod topics;
pub mod writer;

pub use messages::{CompressedImage, JointCommand, JointState, PolicyQuery, Reward, Stamp, TeleopCommand};
pub use metadata::EpisodeMetadata;
pub use reader::{Channel, Event, Message, ReadError, ReadOptions, Reader};
pub use salvage::{Salvaged, salvage};
pub use topics::Topic;
pub use writer::{EpisodeRecorder, RecordingError, RgbdImage};
