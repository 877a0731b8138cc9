//! `policy.toml`: what a policy needs and produces (`docs/policy-format.md`).

use portal_protocol::Task;
use serde::{Deserialize, Serialize};

/// The control rate of every cell; a policy's rate must divide it.
pub const CELL_HZ: u32 = 30;
pub const MAX_CHUNK: usize = 64;
pub const MIN_SIDE: u32 = 8;
pub const MAX_SIDE: u32 = 512;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// `[1, 3, height, width]`
    Nchw,
    /// `[1, height, width, 3]`
    Nhwc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// Joint targets in radians.
    Absolute,
    /// Added to the joint positions observed when the chunk was predicted.
    Delta,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Format version; 1.
    pub format: u32,
    pub task: Task,
    pub model: ModelSection,
    pub observation: ObservationSection,
    pub action: ActionSection,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// The ONNX file inside the package.
    pub file: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSection {
    pub image: ImageInput,
    pub joints: JointsInput,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageInput {
    /// Name of the model input.
    pub input: String,
    #[serde(default = "front")]
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub layout: Layout,
}

fn front() -> String {
    "front".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointsInput {
    /// Name of the model input: `[1, 7]` joint positions in radians.
    pub input: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSection {
    /// Name of the model output: `[1, chunk, 8]` (7 joints + gripper), or `[1, 8]` when
    /// `chunk` is 1.
    pub output: String,
    /// Actions predicted per query, executed before the next query (TOTO's quasi open-loop).
    pub chunk: usize,
    /// Actions per second; 30 must be a multiple of it.
    pub rate_hz: u32,
    #[serde(default = "absolute")]
    pub mode: ActionMode,
}

fn absolute() -> ActionMode {
    ActionMode::Absolute
}

impl Manifest {
    /// Parses and checks `policy.toml`; the error says what is wrong and how to fix it.
    pub fn parse(text: &str) -> Result<Manifest, String> {
        let m: Manifest = toml::from_str(text).map_err(|e| format!("policy.toml: {}", e.to_string().trim()))?;
        m.check()?;
        Ok(m)
    }

    fn check(&self) -> Result<(), String> {
        if self.format != 1 {
            return Err(format!("policy.toml: format {} is not supported; use format = 1", self.format));
        }
        let name_ok = |n: &str| !n.is_empty() && n.len() <= 128 && !n.chars().any(char::is_control);
        if !name_ok(&self.model.file) || self.model.file.contains('/') || self.model.file.contains('\\') {
            return Err("policy.toml: model.file must name a file at the top of the package".into());
        }
        for (what, n) in [
            ("observation.image.input", &self.observation.image.input),
            ("observation.joints.input", &self.observation.joints.input),
            ("action.output", &self.action.output),
        ] {
            if !name_ok(n) {
                return Err(format!("policy.toml: {what} must be 1 to 128 printable characters"));
            }
        }
        if self.observation.image.input == self.observation.joints.input {
            return Err("policy.toml: the image and joints inputs must be different model inputs".into());
        }
        if self.observation.image.camera != "front" {
            return Err(format!("policy.toml: the cells have one camera, \"front\", not {:?}", self.observation.image.camera));
        }
        let img = &self.observation.image;
        for (side, v) in [("width", img.width), ("height", img.height)] {
            if !(MIN_SIDE..=MAX_SIDE).contains(&v) {
                return Err(format!("policy.toml: observation.image.{side} must be between {MIN_SIDE} and {MAX_SIDE}, not {v}"));
            }
        }
        if !(1..=MAX_CHUNK).contains(&self.action.chunk) {
            return Err(format!("policy.toml: action.chunk must be between 1 and {MAX_CHUNK}, not {}", self.action.chunk));
        }
        let r = self.action.rate_hz;
        if r == 0 || r > CELL_HZ || !CELL_HZ.is_multiple_of(r) {
            return Err(format!("policy.toml: action.rate_hz must divide {CELL_HZ} (1, 2, 3, 5, 6, 10, 15 or 30), not {r}"));
        }
        Ok(())
    }

    /// The shape the image input must have.
    pub fn image_shape(&self) -> [usize; 4] {
        let i = &self.observation.image;
        match i.layout {
            Layout::Nchw => [1, 3, i.height as usize, i.width as usize],
            Layout::Nhwc => [1, i.height as usize, i.width as usize, 3],
        }
    }

    /// Cell control steps each action is held for.
    pub fn steps_per_action(&self) -> u32 {
        CELL_HZ / self.action.rate_hz
    }

    /// A manifest for `task` around a model with the fixtures' conventions.
    pub fn example(task: Task) -> Manifest {
        Manifest {
            format: 1,
            task,
            model: ModelSection { file: "model.onnx".into() },
            observation: ObservationSection {
                image: ImageInput { input: "image".into(), camera: "front".into(), width: 64, height: 64, layout: Layout::Nchw },
                joints: JointsInput { input: "joints".into() },
            },
            action: ActionSection { output: "actions".into(), chunk: 8, rate_hz: 10, mode: ActionMode::Absolute },
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("manifests serialise")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_round_trips_and_bad_values_are_explained() {
        let text = Manifest::example(Task::Pouring).to_toml();
        assert_eq!(Manifest::parse(&text).unwrap(), Manifest::example(Task::Pouring));
        for (from, to, says) in [
            ("rate_hz = 10", "rate_hz = 7", "must divide 30"),
            ("chunk = 8", "chunk = 0", "action.chunk"),
            ("width = 64", "width = 4", "between 8 and 512"),
            ("format = 1", "format = 2", "format 2"),
            ("task = \"pouring\"", "task = \"juggling\"", "policy.toml"),
            ("file = \"model.onnx\"", "file = \"../x.onnx\"", "top of the package"),
            ("layout = \"nchw\"", "layout = \"chw\"", "policy.toml"),
        ] {
            assert!(text.contains(from), "{from} in {text}");
            let err = Manifest::parse(&text.replace(from, to)).unwrap_err();
            assert!(err.contains(says), "{to}: {err}");
        }
        assert!(Manifest::parse(&format!("{text}\nsurprise = 1\n")).unwrap_err().contains("surprise"));
        assert!(Manifest::parse("not toml at all [").is_err());
    }
}
