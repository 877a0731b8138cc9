//! `policy.toml` format 2: a policy its owner serves (`docs/remote-policies.md`). Instead of
//! a model file the manifest declares the policy's contract, openpi-style: which observation
//! keys it reads (each camera resized to its size), the key and shape of its actions, how many
//! of each chunk run before the next query, and where it is served.

use std::collections::BTreeMap;

use portal_protocol::Task;
use serde::{Deserialize, Serialize};

use crate::manifest::{ActionMode, CELL_HZ, MAX_CHUNK};

/// The cells' cameras, by the names recordings use.
pub const CAMERAS: [&str; 1] = ["front"];
pub const MAX_SIDE: u32 = 1024;
pub const MAX_SESSIONS: u32 = 16;
const MAX_PROMPT_CHARS: usize = 1000;
/// The arm's 7 joint targets and the gripper.
pub const ACTION_DIM: usize = 8;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteManifest {
    /// Format version; 2.
    pub format: u32,
    pub task: Task,
    pub remote: Endpoint,
    pub observation: Observation,
    pub action: Action,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Endpoint {
    /// `ws://` or `wss://`: an openpi-compatible server the owner runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub url: Option<String>,
    /// The owner runs `portal-client serve-policy`, which dials out to the portal.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub agent: bool,
    /// Trials at once.
    #[serde(default = "one")]
    pub max_sessions: u32,
}

fn one() -> u32 {
    1
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    /// By camera name.
    pub images: BTreeMap<String, Image>,
    pub joints: Keyed,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gripper: Option<Keyed>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt: Option<Prompt>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resize {
    /// Scaled to fit, keeping its aspect ratio, and padded with black (openpi's `resize_with_pad`).
    Pad,
    /// Scaled to the size, aspect ratio and all.
    Stretch,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Image {
    pub key: String,
    pub width: u32,
    pub height: u32,
    pub resize: Resize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Keyed {
    pub key: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Prompt {
    #[serde(default = "prompt_key")]
    pub key: String,
    pub text: String,
}

fn prompt_key() -> String {
    "prompt".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Action {
    pub key: String,
    /// Actions per reply: the reply's array is `[chunk, 8]`.
    pub chunk: usize,
    /// Actions of each chunk executed before the next query.
    pub horizon: usize,
    pub rate_hz: u32,
    #[serde(default = "absolute")]
    pub mode: ActionMode,
}

fn absolute() -> ActionMode {
    ActionMode::Absolute
}

impl RemoteManifest {
    pub fn parse(text: &str) -> Result<RemoteManifest, String> {
        let m: RemoteManifest = toml::from_str(text).map_err(|e| format!("policy.toml: {}", e.to_string().trim()))?;
        m.check()?;
        Ok(m)
    }

    fn check(&self) -> Result<(), String> {
        if self.format != 2 {
            return Err(format!("policy.toml: a [remote] policy is format = 2, not {}", self.format));
        }
        match (&self.remote.url, self.remote.agent) {
            (Some(_), true) => return Err("policy.toml: [remote] takes either url or agent = true, not both".into()),
            (None, false) => return Err("policy.toml: [remote] needs url = \"wss://…\" or agent = true".into()),
            (Some(url), false) => check_url(url)?,
            (None, true) => {}
        }
        if !(1..=MAX_SESSIONS).contains(&self.remote.max_sessions) {
            return Err(format!("policy.toml: remote.max_sessions must be between 1 and {MAX_SESSIONS}, not {}", self.remote.max_sessions));
        }
        let o = &self.observation;
        if o.images.is_empty() {
            return Err("policy.toml: declare at least one camera, e.g. [observation.images.front]".into());
        }
        let mut keys: Vec<(&str, &str)> = Vec::new();
        for (camera, image) in &o.images {
            if !CAMERAS.contains(&camera.as_str()) {
                return Err(format!("policy.toml: the cells' cameras are {CAMERAS:?}; there is no camera {camera:?}"));
            }
            for (side, v) in [("width", image.width), ("height", image.height)] {
                if !(crate::manifest::MIN_SIDE..=MAX_SIDE).contains(&v) {
                    return Err(format!(
                        "policy.toml: observation.images.{camera}.{side} must be between {} and {MAX_SIDE}, not {v}",
                        crate::manifest::MIN_SIDE
                    ));
                }
            }
            keys.push(("an image", &image.key));
        }
        keys.push(("observation.joints.key", &o.joints.key));
        if let Some(g) = &o.gripper {
            keys.push(("observation.gripper.key", &g.key));
        }
        if let Some(p) = &o.prompt {
            keys.push(("observation.prompt.key", &p.key));
            if p.text.chars().count() > MAX_PROMPT_CHARS || p.text.chars().any(char::is_control) {
                return Err(format!("policy.toml: observation.prompt.text must be at most {MAX_PROMPT_CHARS} printable characters"));
            }
        }
        for (i, (what, key)) in keys.iter().enumerate() {
            if key.is_empty() || key.len() > 128 || key.chars().any(char::is_control) {
                return Err(format!("policy.toml: {what} key must be 1 to 128 printable characters"));
            }
            if keys[..i].iter().any(|(_, k)| k == key) {
                return Err(format!("policy.toml: the observation key {key:?} is used twice"));
            }
        }
        let a = &self.action;
        if a.key.is_empty() || a.key.len() > 128 || a.key.chars().any(char::is_control) {
            return Err("policy.toml: action.key must be 1 to 128 printable characters".into());
        }
        if !(1..=MAX_CHUNK).contains(&a.chunk) {
            return Err(format!("policy.toml: action.chunk must be between 1 and {MAX_CHUNK}, not {}", a.chunk));
        }
        if !(1..=a.chunk).contains(&a.horizon) {
            return Err(format!("policy.toml: action.horizon must be between 1 and action.chunk ({}), not {}", a.chunk, a.horizon));
        }
        let r = a.rate_hz;
        if r == 0 || r > CELL_HZ || !CELL_HZ.is_multiple_of(r) {
            return Err(format!("policy.toml: action.rate_hz must divide {CELL_HZ} (1, 2, 3, 5, 6, 10, 15 or 30), not {r}"));
        }
        Ok(())
    }

    /// The reply's action array shape.
    pub fn action_shape(&self) -> [usize; 2] {
        [self.action.chunk, ACTION_DIM]
    }

    pub fn steps_per_action(&self) -> u32 {
        CELL_HZ / self.action.rate_hz
    }

    pub fn execution(&self) -> crate::Execution {
        crate::Execution {
            rate_hz: self.action.rate_hz,
            steps_per_action: self.steps_per_action(),
            mode: self.action.mode,
            per_query: self.action.horizon,
        }
    }

    /// The period of one open-loop horizon: the natural bound on a query's round trip.
    pub fn horizon_ms(&self) -> f64 {
        self.action.horizon as f64 * 1000.0 / f64::from(self.action.rate_hz)
    }

    /// A manifest for `task` served at `url`: one 224×224 padded front image, joints, gripper.
    pub fn example(task: Task, url: &str) -> RemoteManifest {
        RemoteManifest {
            format: 2,
            task,
            remote: Endpoint { url: Some(url.into()), agent: false, max_sessions: 1 },
            observation: Observation {
                images: [("front".to_owned(), Image { key: "observation/image".into(), width: 224, height: 224, resize: Resize::Pad })]
                    .into(),
                joints: Keyed { key: "observation/joint_position".into() },
                gripper: Some(Keyed { key: "observation/gripper_position".into() }),
                prompt: None,
            },
            action: Action { key: "actions".into(), chunk: 8, horizon: 8, rate_hz: 10, mode: ActionMode::Absolute },
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("manifests serialise")
    }
}

/// `ws://` or `wss://` with a host and nothing that would send secrets elsewhere.
fn check_url(url: &str) -> Result<(), String> {
    let u = url::Url::parse(url).map_err(|e| format!("policy.toml: remote.url {url:?} is not a URL: {e}"))?;
    if !matches!(u.scheme(), "ws" | "wss") {
        return Err(format!("policy.toml: remote.url must be ws:// or wss://, not {}://", u.scheme()));
    }
    if u.host_str().is_none_or(str::is_empty) {
        return Err("policy.toml: remote.url has no host".into());
    }
    if !u.username().is_empty() || u.password().is_some() {
        return Err("policy.toml: remote.url may not carry a user or password; give an API key with the submission instead".into());
    }
    if u.fragment().is_some() {
        return Err("policy.toml: remote.url may not have a #fragment".into());
    }
    Ok(())
}

/// Only the format number, read before the rest decides which manifest it is.
#[derive(Deserialize)]
struct FormatOnly {
    format: Option<i64>,
}

/// Which format a `policy.toml` is: 1 (an ONNX package) or 2 (a remote policy).
pub fn format_of(text: &str) -> Result<i64, String> {
    let f: FormatOnly = toml::from_str(text).map_err(|e| format!("policy.toml: {}", e.to_string().trim()))?;
    f.format.ok_or_else(|| "policy.toml: it needs format = 1 (an ONNX model) or format = 2 (a remote policy)".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    const ISSUE_EXAMPLE: &str = r#"
format = 2
task = "pouring"

[remote]
url = "ws://127.0.0.1:8000"   # or: agent = true
max_sessions = 1

[observation.images.front]    # one table per camera the policy wants
key = "observation/image"
width = 224
height = 224
resize = "pad"

[observation.joints]
key = "observation/joint_position"

[observation.gripper]
key = "observation/gripper_position"

[observation.prompt]
text = "pour the beans into the bowl"

[action]
key = "actions"
chunk = 8
horizon = 8
rate_hz = 10
mode = "absolute"
"#;

    #[test]
    fn the_documented_manifest_parses_and_round_trips() {
        let m = RemoteManifest::parse(ISSUE_EXAMPLE).unwrap();
        assert_eq!(m.observation.prompt.as_ref().unwrap().key, "prompt");
        assert_eq!(m.action_shape(), [8, 8]);
        assert_eq!(m.horizon_ms(), 800.0);
        assert_eq!(RemoteManifest::parse(&m.to_toml()).unwrap(), m);
        assert_eq!(format_of(ISSUE_EXAMPLE), Ok(2));
        let example = RemoteManifest::example(Task::Scooping, "wss://policy.example.org/x");
        assert_eq!(RemoteManifest::parse(&example.to_toml()).unwrap(), example);
    }

    #[test]
    fn bad_manifests_are_explained() {
        for (from, to, says) in [
            ("format = 2", "format = 3", "format = 2"),
            ("url = \"ws://127.0.0.1:8000\"", "url = \"http://127.0.0.1:8000\"", "ws:// or wss://"),
            ("url = \"ws://127.0.0.1:8000\"", "url = \"ws://u:p@host:8000\"", "user or password"),
            ("url = \"ws://127.0.0.1:8000\"", "agent = true\nurl = \"ws://h\"", "not both"),
            ("url = \"ws://127.0.0.1:8000\"", "", "needs url"),
            ("max_sessions = 1", "max_sessions = 0", "max_sessions"),
            ("[observation.images.front]", "[observation.images.wrist]", "no camera \"wrist\""),
            ("width = 224", "width = 4096", "between 8 and 1024"),
            ("resize = \"pad\"", "resize = \"crop\"", "policy.toml"),
            ("key = \"observation/gripper_position\"", "key = \"observation/image\"", "used twice"),
            ("horizon = 8", "horizon = 9", "action.horizon"),
            ("chunk = 8", "chunk = 0", "action.chunk"),
            ("rate_hz = 10", "rate_hz = 7", "must divide 30"),
            ("mode = \"absolute\"", "mode = \"velocity\"", "policy.toml"),
        ] {
            assert!(ISSUE_EXAMPLE.contains(from), "{from}");
            let err = RemoteManifest::parse(&ISSUE_EXAMPLE.replacen(from, to, 1)).unwrap_err();
            assert!(err.contains(says), "{to}: {err}");
        }
        let unknown = ISSUE_EXAMPLE.replace("[action]", "[action]\nsurprise = 1");
        assert!(RemoteManifest::parse(&unknown).unwrap_err().contains("surprise"));
        assert!(format_of("task = \"pouring\"").unwrap_err().contains("format = 2"));
    }
}
