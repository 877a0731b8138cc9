//! Running one episode on any [`Robot`] and recording it: the same loop for the simulator and
//! a real arm, whoever acts (the scripted expert now; policies and operators use it too).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use portal_protocol::worker::{Controller, EpisodeConditions};

use crate::recording::{EpisodeRecorder, RecordingError};
use crate::robot::{Action, Robot, RobotError};

/// Video and observation frames are rendered at this rate.
pub const VIDEO_HZ: f32 = 10.0;
/// No episode runs longer than this, whatever the controller does.
pub const MAX_EPISODE_S: f32 = 90.0;

#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
}

/// What came of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    pub reward_g: Option<f32>,
    pub success: Option<bool>,
    pub duration_s: f32,
    pub steps: u64,
    pub frames: u64,
}

/// Who ran the episode, for the recording's metadata.
#[derive(Debug, Clone)]
pub struct Provenance {
    /// The robot's name, e.g. `sim-pouring`.
    pub robot: String,
    /// The policy or operator that acted, e.g. `scripted-expert`.
    pub actor: String,
}

/// Runs an episode of `controller` on `robot` under `conditions`, recording it to `path`.
pub fn run<R: Robot + ?Sized>(
    robot: &mut R,
    controller: Controller,
    conditions: &EpisodeConditions,
    provenance: &Provenance,
    path: &Path,
) -> Result<EpisodeOutcome, EpisodeError> {
    let started = Instant::now();
    let hz = robot.control_hz();
    let every = (hz / VIDEO_HZ).round().max(1.0) as u64;
    let task: portal_protocol::Task = conditions.task.parse().map_err(RobotError::Unsupported)?;
    let max_steps = match controller {
        Controller::Expert => (MAX_EPISODE_S * hz) as u64,
        Controller::Zero => (task.horizon_s() * hz).round() as u64,
    };
    let cameras = robot.describe().cameras;
    robot.reset(conditions)?;
    let mut rec = EpisodeRecorder::create(path)?;
    let (mut steps, mut frames, mut t) = (0u64, 0u64, 0u64);
    let mut cmd_latency_max_ms = 0f64;
    let mut hold = None;
    while steps < max_steps {
        let obs = robot.observe(steps % every == 0)?;
        t = obs.time_ns;
        rec.joint_state(t, &obs.joints, obs.gripper)?;
        for (name, frame) in &obs.frames {
            rec.camera(t, name, frame)?;
        }
        frames += u64::from(!obs.frames.is_empty());
        let action = match controller {
            Controller::Expert => robot.expert_action()?,
            Controller::Zero => Some(*hold.get_or_insert(Action { joints: obs.joints, gripper: obs.gripper })),
        };
        let Some(action) = action else { break };
        rec.action(t, &action.joints, action.gripper)?;
        let sent = Instant::now();
        robot.step(&action)?;
        cmd_latency_max_ms = cmd_latency_max_ms.max(sent.elapsed().as_secs_f64() * 1e3);
        steps += 1;
    }
    let measured = robot.finish()?;
    let end = t + (1e9 / hz as f64) as u64;
    if let Some(g) = measured.reward_g {
        rec.reward(end, g)?;
    }
    let success = measured.reward_g.map(|g| g > measured.success_threshold_g);
    let duration_s = steps as f32 / hz;
    let c = conditions;
    let opt = |v: Option<String>| v.unwrap_or_default();
    let meta = [
        ("task", c.task.clone()),
        ("target", c.target.clone()),
        ("material", c.material.clone()),
        ("location", c.location.clone()),
        ("lighting_intensity", c.lighting_intensity.to_string()),
        ("lighting_azimuth_deg", c.lighting_azimuth_deg.to_string()),
        ("seed", c.seed.to_string()),
        // Collection method in the catalogue's terms: built-in baselines are policies.
        ("source", match controller { Controller::Expert => "expert", Controller::Zero => "policy" }.to_owned()),
        ("actor", provenance.actor.clone()),
        ("robot", provenance.robot.clone()),
        ("cameras", cameras.join(",")),
        ("control_hz", hz.to_string()),
        ("video_hz", VIDEO_HZ.to_string()),
        ("steps", steps.to_string()),
        ("frames", frames.to_string()),
        ("duration_s", format!("{duration_s:.3}")),
        ("reward_g", opt(measured.reward_g.map(|g| format!("{g:.3}")))),
        ("success_threshold_g", measured.success_threshold_g.to_string()),
        ("success", opt(success.map(|s| s.to_string()))),
        ("step_latency_max_ms", format!("{cmd_latency_max_ms:.3}")),
        ("wall_time_ms", started.elapsed().as_millis().to_string()),
    ];
    rec.finish(meta.into_iter().map(|(k, v)| (k.to_owned(), v)).collect::<BTreeMap<_, _>>())?;
    Ok(EpisodeOutcome { reward_g: measured.reward_g, success, duration_s, steps, frames })
}
