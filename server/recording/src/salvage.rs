//! Salvaging a recording its writer never finished (the worker was killed or lost power
//! mid-take): every message of the chunks that reached the disk is copied, in order, into a
//! new, complete file with its summary and an `episode` metadata record, so what was recorded
//! becomes a readable recording rather than a corrupt one. What was still in the writer's
//! unfinished chunk is lost; the salvage says how much it kept.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use crate::Reward;
use crate::metadata::EpisodeMetadata;
use crate::reader::{Event, ReadError, Reader};
use crate::topics::Topic;
use crate::writer::{RecordingError, RecordingWriter};

/// What a salvage kept.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Salvaged {
    /// Messages copied, per topic.
    pub messages: BTreeMap<String, u64>,
    /// Log times of the first and the last message copied.
    pub first_ns: u64,
    pub last_ns: u64,
    /// The newest reward recorded, grams.
    pub last_reward_g: Option<f32>,
    /// Why reading the unfinished file stopped (it is unfinished, so it always does).
    pub stopped: String,
}

impl Salvaged {
    pub fn count(&self, topic: &Topic) -> u64 {
        self.messages.get(&topic.to_string()).copied().unwrap_or(0)
    }

    pub fn span_s(&self) -> f64 {
        self.last_ns.saturating_sub(self.first_ns) as f64 / 1e9
    }
}

/// Copies the readable part of the unfinished recording at `partial` into a complete one at
/// `out`, with the metadata `metadata` makes of what was kept. Messages on topics the format
/// does not know are left out. An error when nothing at all could be kept.
pub fn salvage(partial: &Path, out: &Path, metadata: impl FnOnce(&Salvaged) -> EpisodeMetadata) -> Result<Salvaged, RecordingError> {
    let mut reader = Reader::new(BufReader::new(File::open(partial)?));
    let mut writer = RecordingWriter::new(BufWriter::new(File::create(out)?))?;
    let mut kept = Salvaged::default();
    loop {
        match reader.next() {
            Ok(Some(Event::Message(m))) => {
                if m.topic().schema().is_none() {
                    continue;
                }
                if kept.messages.is_empty() {
                    kept.first_ns = m.log_time;
                }
                if *m.topic() == Topic::Reward {
                    kept.last_reward_g = m.decode::<Reward>().ok().map(|r| r.grams as f32).or(kept.last_reward_g);
                }
                writer.write_encoded(m.topic(), m.log_time, m.data)?;
                kept.last_ns = kept.last_ns.max(m.log_time);
                *kept.messages.entry(m.topic().to_string()).or_default() += 1;
            }
            Ok(Some(_)) => {}
            Ok(None) => {
                kept.stopped = "the recording was complete".into();
                break;
            }
            Err(ReadError::Io(e)) => return Err(RecordingError::Io(e)),
            Err(e) => {
                kept.stopped = e.to_string();
                break;
            }
        }
    }
    if kept.messages.is_empty() {
        drop(writer);
        let _ = std::fs::remove_file(out);
        return Err(RecordingError::Io(std::io::Error::other(format!("nothing in the recording could be read ({})", kept.stopped))));
    }
    writer.finish(metadata(&kept))?;
    Ok(kept)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EpisodeRecorder;

    fn recorded(path: &Path, steps: u64) {
        let mut rec = EpisodeRecorder::create(path).unwrap();
        let rgb = vec![90u8; 64 * 48 * 3];
        let depth = vec![700u16; 64 * 48];
        let image = crate::RgbdImage { width: 64, height: 48, rgb: &rgb, depth_mm: &depth };
        for i in 0..steps {
            let t = i * 33_333_333;
            let q = [0.01 * i as f32, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8];
            rec.joint_state(t, &q, 0.0).unwrap();
            rec.action(t, &q, 0.0).unwrap();
            rec.camera(t, "front", &image).unwrap();
            rec.reward(t, i as f32 * 0.5).unwrap();
        }
        rec.finish([("task", "pouring")].into_iter().collect()).unwrap();
    }

    #[test]
    fn a_recording_cut_short_keeps_its_whole_chunks_and_reads_back_complete() {
        let dir = tempfile::tempdir().unwrap();
        let whole = dir.path().join("whole.mcap");
        recorded(&whole, 3000);
        let bytes = std::fs::read(&whole).unwrap();
        // The writer was killed two thirds of the way through: no footer, a chunk cut in half.
        let cut = dir.path().join("cut.mcap.partial");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        assert!(crate::reader::Contents::read(&std::fs::read(&cut).unwrap()[..]).is_err(), "a cut file must not read as whole");

        let out = dir.path().join("salvaged.mcap");
        let kept = salvage(&cut, &out, |k| [("steps", k.count(&Topic::JointStates).to_string())].into_iter().collect()).unwrap();
        let states = kept.count(&Topic::JointStates);
        assert!(states > 1000 && states < 2500, "{kept:?}");
        assert_eq!(kept.count(&Topic::Command), states, "commands and states are recorded together");
        assert_eq!(kept.first_ns, 0);
        // A chunk may end between a step's joint state and its reward.
        let newest = kept.last_reward_g.unwrap();
        assert!([states - 1, states - 2].map(|s| s as f32 * 0.5).contains(&newest), "the newest reward kept: {newest} for {states} states");
        assert!(kept.stopped.contains("truncated") || kept.stopped.contains("valid"), "{}", kept.stopped);
        // The salvaged file is complete: summary, CRCs, the metadata it was given.
        let contents = crate::reader::Contents::read(&std::fs::read(&out).unwrap()[..]).unwrap();
        assert_eq!(contents.counts().get("/robot/joint_states").copied(), Some(states));
        assert_eq!(contents.metadata.as_ref().and_then(|m| m.get("steps")), Some(states.to_string().as_str()));
    }

    #[test]
    fn nothing_readable_is_an_error_and_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let cut = dir.path().join("cut.mcap.partial");
        std::fs::write(&cut, b"\x89MCAP0\r\n").unwrap();
        let out = dir.path().join("salvaged.mcap");
        assert!(salvage(&cut, &out, |_| EpisodeMetadata::new()).is_err());
        assert!(!out.exists());
    }
}
