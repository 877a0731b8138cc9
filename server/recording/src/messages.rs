//! One typed message per channel, with its JSON Schema. Fields are declared in alphabetical
//! order: recordings were first written from `serde_json` maps, which sort their keys, and
//! declaring them so keeps every message byte for byte what it was.
//!
//! Values are `f64`, widened from the cell's `f32` as the first recorder's JSON values widened
//! them (so `0.1f32` is written `0.10000000149011612`); readers narrow them back. JSON has no
//! NaN: `serde_json` writes a non-finite value as `null`, and the readers here take `null` back
//! as NaN, so a recording's non-finite value is seen (and refused by QA) rather than making the
//! whole message unreadable.

use std::borrow::Cow;

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use serde::{Deserialize, Deserializer, Serialize};

/// Joints of the Panda arm, in the order every joint vector uses.
pub const JOINT_NAMES: [&str; 7] =
    ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"];

/// Foxglove's `time`: whole seconds and nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stamp {
    pub nsec: u64,
    pub sec: u64,
}

impl Stamp {
    pub fn from_ns(t_ns: u64) -> Stamp {
        Stamp { nsec: t_ns % 1_000_000_000, sec: t_ns / 1_000_000_000 }
    }
}

fn nullable<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn nullables<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    Ok(Vec::<Option<f64>>::deserialize(d)?.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

fn widen(q: &[f32]) -> Vec<f64> {
    q.iter().map(|v| f64::from(*v)).collect()
}

/// Seven finite joint values, narrowed to the cell's `f32`, or `None`.
fn seven(position: &[f64]) -> Option<[f32; 7]> {
    let q: [f64; 7] = position.try_into().ok()?;
    q.iter().all(|v| v.is_finite()).then(|| q.map(|v| v as f32))
}

/// `/robot/joint_states` (`portal.JointState`): the arm as observed at a control step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    #[serde(default, deserialize_with = "nullable")]
    pub gripper: f64,
    #[serde(default)]
    pub name: Vec<String>,
    #[serde(deserialize_with = "nullables")]
    pub position: Vec<f64>,
    #[serde(default)]
    pub timestamp: Stamp,
}

impl JointState {
    pub fn new(t_ns: u64, q: &[f32; 7], gripper: f32) -> Self {
        JointState {
            gripper: gripper.into(),
            name: JOINT_NAMES.map(str::to_owned).to_vec(),
            position: widen(q),
            timestamp: Stamp::from_ns(t_ns),
        }
    }

    /// The seven joint positions, when there are seven and all are finite.
    pub fn joints(&self) -> Option<[f32; 7]> {
        seven(&self.position)
    }
}

/// `/robot/command` (`portal.JointCommand`): the joint targets sent to the arm at a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointCommand {
    #[serde(default, deserialize_with = "nullable")]
    pub gripper: f64,
    #[serde(deserialize_with = "nullables")]
    pub position: Vec<f64>,
    #[serde(default)]
    pub timestamp: Stamp,
}

impl JointCommand {
    pub fn new(t_ns: u64, q: &[f32; 7], gripper: f32) -> Self {
        JointCommand { gripper: gripper.into(), position: widen(q), timestamp: Stamp::from_ns(t_ns) }
    }

    pub fn joints(&self) -> Option<[f32; 7]> {
        seven(&self.position)
    }
}

/// `/task/reward` (`portal.Reward`): the task's reward, grams of material in the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reward {
    #[serde(deserialize_with = "nullable")]
    pub grams: f64,
    #[serde(default)]
    pub timestamp: Stamp,
}

impl Reward {
    pub fn new(t_ns: u64, grams: f32) -> Self {
        Reward { grams: grams.into(), timestamp: Stamp::from_ns(t_ns) }
    }
}

/// `/policy/query` (`portal.PolicyQuery`): one query of the policy, how long it took and how
/// many actions it returned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyQuery {
    pub actions: usize,
    pub latency_ms: f64,
    #[serde(default)]
    pub timestamp: Stamp,
    /// A remote policy's query: the round trip, the server's own timings and the bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteQuery>,
}

/// The evidence of one query of a remote policy (`docs/remote-policies.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RemoteQuery {
    pub round_trip_ms: f64,
    /// openpi's `server_timing.infer_ms` and `policy_timing.infer_ms`, when the server sent them.
    pub server_infer_ms: Option<f64>,
    pub policy_infer_ms: Option<f64>,
    pub sent_bytes: u64,
    pub received_bytes: u64,
}

/// `/teleop/command` (`portal.TeleopCommand`): the raw operator command a control step saw,
/// what the safety filter made of it and how old it was; `None` fields before any command
/// arrived, and in place of non-finite values (which the cell refused).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TeleopCommand {
    pub age_ms: Option<f64>,
    pub angular: [Option<f64>; 3],
    pub clamped: Vec<String>,
    pub deadman: bool,
    pub gripper: Option<f64>,
    /// Why the step held still instead of moving, if it did.
    pub holding: Option<String>,
    pub linear: [Option<f64>; 3],
    pub sent_ms: Option<f64>,
    pub seq: Option<u64>,
    /// A policy-assisted take: the operator drove this step (held the deadman), not the policy.
    #[serde(default)]
    pub intervention: bool,
    /// A policy-assisted take: what the policy commanded this step (seven joint targets and the
    /// gripper, before the safety filter), whoever drove; absent once it finished or failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<Vec<f64>>,
    #[serde(default)]
    pub timestamp: Stamp,
}

/// `Some(v)` for a finite value: how a command's values are recorded.
pub fn finite(v: f32) -> Option<f64> {
    v.is_finite().then_some(v.into())
}

/// `foxglove.CompressedImage`, on `/camera/<name>/rgb` (JPEG), `/camera/<name>/depth` (16-bit
/// PNG, millimetres) and `/video/<name>/rgb` (JPEG). Read without copying the image's base64.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage<'a> {
    #[serde(borrow)]
    pub data: Cow<'a, str>,
    #[serde(borrow)]
    pub format: Cow<'a, str>,
    #[serde(borrow, default)]
    pub frame_id: Cow<'a, str>,
    #[serde(default)]
    pub timestamp: Stamp,
}

impl CompressedImage<'_> {
    pub fn new(t_ns: u64, frame_id: String, format: &'static str, image: &[u8]) -> CompressedImage<'static> {
        CompressedImage {
            data: Cow::Owned(STANDARD.encode(image)),
            format: Cow::Borrowed(format),
            frame_id: Cow::Owned(frame_id),
            timestamp: Stamp::from_ns(t_ns),
        }
    }

    /// The encoded image (JPEG or PNG bytes).
    pub fn bytes(&self) -> Result<Vec<u8>, base64::DecodeError> {
        STANDARD.decode(self.data.as_bytes())
    }
}

/// The JSON Schema each channel is declared with, by schema name.
pub(crate) fn json_schema(name: &str) -> &'static str {
    use crate::topics::*;
    match name {
        COMPRESSED_IMAGE_SCHEMA => {
            r#"{"title":"foxglove.CompressedImage","description":"A compressed image","type":"object","properties":{"timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#
        }
        JOINT_STATE_SCHEMA => {
            r#"{"title":"portal.JointState","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"name":{"type":"array","items":{"type":"string"}},"position":{"type":"array","items":{"type":"number"}},"gripper":{"type":"number"}}}"#
        }
        JOINT_COMMAND_SCHEMA => {
            r#"{"title":"portal.JointCommand","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"position":{"type":"array","items":{"type":"number"}},"gripper":{"type":"number"}}}"#
        }
        POLICY_QUERY_SCHEMA => {
            r#"{"title":"portal.PolicyQuery","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"latency_ms":{"type":"number"},"actions":{"type":"integer"},"remote":{"type":"object","properties":{"round_trip_ms":{"type":"number"},"server_infer_ms":{"type":["number","null"]},"policy_infer_ms":{"type":["number","null"]},"sent_bytes":{"type":"integer"},"received_bytes":{"type":"integer"}}}}}"#
        }
        TELEOP_COMMAND_SCHEMA => {
            r#"{"title":"portal.TeleopCommand","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"seq":{"type":["integer","null"]},"sent_ms":{"type":["number","null"]},"age_ms":{"type":["number","null"]},"linear":{"type":"array","items":{"type":"number"}},"angular":{"type":"array","items":{"type":"number"}},"gripper":{"type":"number"},"deadman":{"type":"boolean"},"holding":{"type":["string","null"]},"clamped":{"type":"array","items":{"type":"string"}},"intervention":{"type":"boolean"},"policy":{"type":"array","items":{"type":"number"}}}}"#
        }
        REWARD_SCHEMA => {
            r#"{"title":"portal.Reward","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"grams":{"type":"number"}}}"#
        }
        _ => "{}",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_written_with_sorted_keys_and_nulls_for_non_finite_values() {
        let js = serde_json::to_string(&JointState::new(1_500_000_000, &[0.5, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0], 0.5)).unwrap();
        assert!(js.starts_with(r#"{"gripper":0.5,"name":["panda_joint1","#), "{js}");
        assert!(js.ends_with(r#""position":[0.5,null,0.0,0.0,0.0,0.0,0.0],"timestamp":{"nsec":500000000,"sec":1}}"#), "{js}");
        let back: JointState = serde_json::from_str(&js).unwrap();
        assert!(back.position[1].is_nan() && back.joints().is_none());
        // f32 values are widened as the first recorder's JSON values widened them.
        let widened = serde_json::to_string(&Reward::new(0, 0.1)).unwrap();
        assert_eq!(widened, r#"{"grams":0.10000000149011612,"timestamp":{"nsec":0,"sec":0}}"#);
        let ok = JointCommand::new(0, &[0.1; 7], 0.0);
        assert_eq!(serde_json::from_str::<JointCommand>(&serde_json::to_string(&ok).unwrap()).unwrap().joints(), Some([0.1; 7]));
        let short: JointCommand = serde_json::from_str(r#"{"position":[1,2],"timestamp":{"sec":0,"nsec":0}}"#).unwrap();
        assert_eq!(short.joints(), None);
    }

    #[test]
    fn teleop_commands_record_refused_values_as_null() {
        let c = TeleopCommand { linear: [finite(f32::INFINITY), finite(0.5), None], gripper: finite(f32::NAN), ..Default::default() };
        let text = serde_json::to_string(&c).unwrap();
        assert!(text.contains(r#""gripper":null"#) && text.contains(r#""linear":[null,0.5,null]"#), "{text}");
        assert_eq!(serde_json::from_str::<TeleopCommand>(&text).unwrap(), c);
    }

    #[test]
    fn images_borrow_their_data_and_decode_it() {
        let msg = serde_json::to_vec(&CompressedImage::new(7, "front_camera".into(), "jpeg", &[1, 2, 3])).unwrap();
        let img: CompressedImage = serde_json::from_slice(&msg).unwrap();
        assert!(matches!(img.data, Cow::Borrowed(_)));
        assert_eq!((img.format.as_ref(), img.bytes().unwrap()), ("jpeg", vec![1, 2, 3]));
        assert!(serde_json::from_slice::<CompressedImage>(br#"{"data":"!!","format":"png"}"#).unwrap().bytes().is_err());
    }
}
