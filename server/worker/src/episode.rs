//! Running one episode on any [`Robot`] and recording it: the same loop for the simulator and
//! a real arm, whoever acts (the scripted expert now; policies and operators use it too).

use std::path::Path;
use std::time::Instant;

use portal_protocol::worker::{Controller, EpisodeConditions};
use portal_recording::metadata::{self as meta, EpisodeMetadata};
use portal_recording::{EpisodeRecorder, RecordingError, RgbdImage};
use portal_sim::camera::RgbdFrame;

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
    /// The policy broke: its fault, not the cell's. Mid-episode, [`run_with`] records it in
    /// the episode's outcome instead (the recording is the evidence).
    #[error("the policy failed: {0}")]
    Policy(String),
    /// The policy would not load: it failed before the first control step, so there is no
    /// recording, only the runner's verdict.
    #[error("the policy failed to load: {0}")]
    PolicyLoad(String),
    /// A remote policy's server could not be reached at the start: nothing ran, nobody's fault
    /// is known, nothing counts.
    #[error("the policy server could not be reached: {0}")]
    Unreachable(String),
    #[error("the episode was cancelled")]
    Cancelled,
}

/// Who acts, at run time.
pub enum Driver {
    Expert,
    /// Holds the pose it first saw.
    Zero(Option<Action>),
    Random(Box<RandomDriver>),
    Policy(Box<PolicyDriver>),
}

impl Driver {
    /// A built-in controller; `seed` makes the random baseline repeatable per trial.
    pub fn builtin(c: Controller, seed: u64) -> Self {
        match c {
            Controller::Expert => Driver::Expert,
            Controller::Zero => Driver::Zero(None),
            Controller::Random => Driver::Random(Box::new(RandomDriver::new(seed))),
        }
    }

    /// Whether the next action needs the cameras (a policy about to be queried).
    pub fn needs_frames(&self) -> bool {
        matches!(self, Driver::Policy(p) if p.needs_query())
    }

    /// The next action on `obs`; `None` once the driver is done (the expert's plan ended). A
    /// policy's new query waits in [`Driver::take_query`] for the caller to record.
    pub fn next_action<R: Robot + ?Sized>(&mut self, robot: &mut R, obs: &crate::Observation) -> Result<Option<Action>, EpisodeError> {
        Ok(match self {
            Driver::Expert => robot.expert_action()?,
            Driver::Zero(hold) => Some(*hold.get_or_insert(Action { joints: obs.joints, gripper: obs.gripper })),
            Driver::Random(r) => Some(r.act(obs)),
            Driver::Policy(p) => Some(p.act(obs)?),
        })
    }

    /// The policy's newest query, once: its latency, the actions it returned and the remote
    /// evidence.
    pub fn take_query(&mut self) -> Option<(f64, usize, Option<portal_policy::RemoteTiming>)> {
        let Driver::Policy(p) = self else { return None };
        let (actions, remote) = p.last_query.take()?;
        Some((*p.latencies_ms.last().expect("measured with the query"), actions, remote))
    }

    pub fn mean_latency_ms(&self) -> Option<f64> {
        match self {
            Driver::Policy(p) => Some(p.mean_latency_ms()),
            _ => None,
        }
    }

    /// What an episode's metadata says of a remote policy's queries: the round trip's median
    /// and 99th percentile and the bytes each way (nothing for any other driver).
    pub fn remote_metadata(&self) -> Vec<(&'static str, String)> {
        let Driver::Policy(p) = self else { return Vec::new() };
        if p.remote.is_empty() {
            return Vec::new();
        }
        let mut trips: Vec<f64> = p.remote.iter().map(|r| r.round_trip_ms).collect();
        trips.sort_by(f64::total_cmp);
        let at = |q: f64| trips[((trips.len() - 1) as f64 * q).round() as usize];
        vec![
            (meta::REMOTE_ROUND_TRIP_MS_P50, format!("{:.3}", at(0.5))),
            (meta::REMOTE_ROUND_TRIP_MS_P99, format!("{:.3}", at(0.99))),
            (meta::REMOTE_SENT_BYTES, p.remote.iter().map(|r| r.sent_bytes).sum::<u64>().to_string()),
            (meta::REMOTE_RECEIVED_BYTES, p.remote.iter().map(|r| r.received_bytes).sum::<u64>().to_string()),
        ]
    }

    /// What an episode's metadata says of the policy's queries: their mean latency and number
    /// (empty for a built-in controller).
    pub fn query_metadata(&self) -> [(&'static str, String); 2] {
        let (mean, queries) = match self {
            Driver::Policy(p) => (format!("{:.3}", p.mean_latency_ms()), p.latencies_ms.len().to_string()),
            _ => (String::new(), String::new()),
        };
        [(meta::INFERENCE_MS_MEAN, mean), (meta::POLICY_QUERIES, queries)]
    }
}

/// The random baseline: every few steps a new target a small random step away from the
/// current joints, inside the arm's limits, and a random gripper command.
pub struct RandomDriver {
    rng: rand_chacha::ChaCha8Rng,
    current: Option<Action>,
    hold: u32,
}

impl RandomDriver {
    /// Steps a target is held for, and the largest change per joint per target (rad).
    const HOLD_STEPS: u32 = 6;
    const MAX_STEP_RAD: f32 = 0.08;

    pub fn new(seed: u64) -> Self {
        use rand::SeedableRng;
        RandomDriver { rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7261_6e64_6f6d), current: None, hold: 0 }
    }

    fn act(&mut self, obs: &crate::Observation) -> Action {
        use rand::Rng;
        if self.hold == 0 {
            let mut joints = obs.joints;
            for (i, q) in joints.iter_mut().enumerate() {
                let step = self.rng.random_range(-Self::MAX_STEP_RAD..=Self::MAX_STEP_RAD);
                *q = (*q + step).clamp(portal_sim::kinematics::LOWER[i], portal_sim::kinematics::UPPER[i]);
            }
            self.current = Some(Action { joints, gripper: self.rng.random_range(0.0..=1.0) });
            self.hold = Self::HOLD_STEPS;
        }
        self.hold -= 1;
        self.current.expect("set above")
    }
}

/// Runs an ONNX policy quasi open-loop (TOTO): predict a chunk of actions from the current
/// image and joints, execute them at the manifest's rate, then predict again. The policy runs
/// wherever `Act` puts it: on a cell, in its own limited process (`portal_policy::isolated`).
pub struct PolicyDriver {
    policy: Box<dyn portal_policy::Act>,
    pending: std::collections::VecDeque<[f32; 8]>,
    /// Control steps the current action is still held for.
    hold: u32,
    current: Option<Action>,
    base: [f32; 7],
    pub latencies_ms: Vec<f64>,
    /// Each remote query's evidence, in order (none for ONNX policies).
    pub remote: Vec<portal_policy::RemoteTiming>,
    /// The newest query's action count and evidence, until it is recorded.
    last_query: Option<(usize, Option<portal_policy::RemoteTiming>)>,
}

impl PolicyDriver {
    pub fn new(policy: Box<dyn portal_policy::Act>) -> Self {
        PolicyDriver {
            policy,
            pending: Default::default(),
            hold: 0,
            current: None,
            base: [0.0; 7],
            latencies_ms: Vec::new(),
            remote: Vec::new(),
            last_query: None,
        }
    }

    fn needs_query(&self) -> bool {
        self.hold == 0 && self.pending.is_empty()
    }

    fn act(&mut self, obs: &crate::Observation) -> Result<Action, EpisodeError> {
        let execution = self.policy.execution();
        if self.hold == 0 {
            if self.pending.is_empty() {
                let frames: Vec<portal_policy::Frame<'_>> = obs
                    .frames
                    .iter()
                    .map(|(camera, f)| portal_policy::Frame { camera, rgb: &f.rgb, width: f.width, height: f.height })
                    .collect();
                let seen = portal_policy::Observation { frames: &frames, joints: obs.joints, gripper: obs.gripper };
                let q = self.policy.act(&seen).map_err(|f| match f {
                    portal_policy::Failure::Policy(why) => EpisodeError::Policy(why),
                    // The host failed the policy (too busy to give it its time): the cell's fault.
                    portal_policy::Failure::Host(why) => EpisodeError::Robot(RobotError::Fault(why)),
                })?;
                self.latencies_ms.push(q.latency_ms);
                self.last_query = Some((q.actions.len(), q.remote));
                if let Some(r) = q.remote {
                    self.remote.push(r);
                }
                self.base = obs.joints;
                self.pending.extend(q.actions);
            }
            let a = self.pending.pop_front().expect("a chunk has at least one action");
            let mut joints = [0f32; 7];
            for (i, j) in joints.iter_mut().enumerate() {
                *j = match execution.mode {
                    portal_policy::ActionMode::Absolute => a[i],
                    portal_policy::ActionMode::Delta => self.base[i] + a[i],
                };
            }
            self.current = Some(Action { joints, gripper: a[7].clamp(0.0, 1.0) });
            self.hold = execution.steps_per_action;
        }
        self.hold -= 1;
        Ok(self.current.expect("set above"))
    }

    pub fn mean_latency_ms(&self) -> f64 {
        if self.latencies_ms.is_empty() { 0.0 } else { self.latencies_ms.iter().sum::<f64>() / self.latencies_ms.len() as f64 }
    }
}

pub fn remote_query(r: portal_policy::RemoteTiming) -> portal_recording::messages::RemoteQuery {
    portal_recording::messages::RemoteQuery {
        round_trip_ms: r.round_trip_ms,
        server_infer_ms: r.server_infer_ms,
        policy_infer_ms: r.policy_infer_ms,
        sent_bytes: r.sent_bytes,
        received_bytes: r.received_bytes,
    }
}

/// What came of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    /// Why the cell stopped the episode early, if it did.
    pub stop: Option<portal_protocol::worker::Stop>,
    /// The policy failed at this step: the episode ended there, and its recording says so.
    pub policy_error: Option<String>,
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
    /// More metadata, e.g. the trial and submission ids.
    pub extra: Vec<(String, String)>,
}

/// The `episode` metadata naming what recorded an episode: the cell's class and software and
/// this worker's build (a trial adds its policy), the same for every kind of episode.
pub fn produced_by<R: Robot + ?Sized>(robot: &R) -> Vec<(&'static str, String)> {
    let d = robot.describe();
    let class = portal_protocol::CellClass::of(&d.robot_type, d.sim).map(|c| c.to_string()).unwrap_or(d.robot_type);
    let mut out = vec![(meta::CELL_CLASS, class)];
    out.extend(meta::software(&robot.software()));
    out.extend(meta::worker_build(&portal_protocol::build::Build::this()));
    out
}

/// The id of a recording a portal asked for (a built-in controller under given conditions).
/// On a simulated cell it is derived from the physics fingerprint, the controller and the
/// conditions, because the episode is a function of them: every install of one portal version
/// records its starter release under the same ids, so the release's split and files are the
/// same everywhere (`docs/datasets.md`). A real cell never repeats an episode: a random id.
pub fn recording_id<R: Robot + ?Sized>(robot: &R, controller: Controller, conditions: &EpisodeConditions) -> String {
    const NAMESPACE: uuid::Uuid = uuid::Uuid::from_u128(0x8c1f_7a52_4d0e_4b6a_9e3d_2f61_c0b8_5a17);
    match robot.software() {
        portal_protocol::provenance::CellSoftware::Simulator { fingerprint, .. } => {
            let key = serde_json::to_string(&(fingerprint, controller.as_str(), conditions)).expect("plain data serialises");
            uuid::Uuid::new_v5(&NAMESPACE, key.as_bytes()).to_string()
        }
        portal_protocol::provenance::CellSoftware::Driver { .. } => uuid::Uuid::new_v4().to_string(),
    }
}

/// The `episode` metadata naming an episode's conditions, the same for every kind of episode.
pub fn conditions_metadata(c: &EpisodeConditions) -> [(&'static str, String); 7] {
    [
        (meta::TASK, c.task.clone()),
        (meta::TARGET, c.target.clone()),
        (meta::MATERIAL, c.material.clone()),
        (meta::LOCATION, c.location.clone()),
        (meta::LIGHTING_INTENSITY, c.lighting_intensity.to_string()),
        (meta::LIGHTING_AZIMUTH_DEG, c.lighting_azimuth_deg.to_string()),
        (meta::SEED, c.seed.to_string()),
    ]
}

/// A camera frame as the recorder takes it.
pub fn rgbd(frame: &RgbdFrame) -> RgbdImage<'_> {
    RgbdImage { width: frame.width, height: frame.height, rgb: &frame.rgb, depth_mm: &frame.depth_mm }
}

/// Why an episode ended early, as its recording names it: the cell's stop, or the policy's
/// failure.
pub fn stop_cause(stop: Option<&portal_protocol::worker::Stop>, policy_error: Option<&str>) -> Option<portal_protocol::worker::TrialCause> {
    stop.map(|s| s.cause).or(policy_error.map(|_| portal_protocol::worker::TrialCause::PolicyError))
}

/// Runs an episode of `controller` on `robot` under `conditions`, recording it to `path`.
pub fn run<R: Robot + ?Sized>(
    robot: &mut R,
    controller: Controller,
    conditions: &EpisodeConditions,
    provenance: &Provenance,
    path: &Path,
) -> Result<EpisodeOutcome, EpisodeError> {
    run_with(robot, &mut Driver::builtin(controller, conditions.seed), conditions, provenance, path, None)
}

/// [`run`] with any driver, stopping early when `cancel` turns true.
pub fn run_with<R: Robot + ?Sized>(
    robot: &mut R,
    driver: &mut Driver,
    conditions: &EpisodeConditions,
    provenance: &Provenance,
    path: &Path,
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> Result<EpisodeOutcome, EpisodeError> {
    let started = Instant::now();
    let hz = robot.control_hz();
    let every = (hz / VIDEO_HZ).round().max(1.0) as u64;
    let task: portal_protocol::Task = conditions.task.parse().map_err(RobotError::Unsupported)?;
    let max_steps = match driver {
        Driver::Expert => (MAX_EPISODE_S * hz) as u64,
        Driver::Zero(_) | Driver::Random(_) | Driver::Policy(_) => (task.horizon_s() * hz).round() as u64,
    };
    let cameras = robot.describe().cameras;
    robot.reset(conditions)?;
    let mut rec = EpisodeRecorder::create(path)?;
    let (mut steps, mut frames, mut t) = (0u64, 0u64, 0u64);
    let mut cmd_latency_max_ms = 0f64;
    let mut stop = None;
    let mut policy_error = None;
    while steps < max_steps {
        if cancel.is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed)) {
            return Err(EpisodeError::Cancelled);
        }
        let obs = robot.observe(steps % every == 0 || driver.needs_frames())?;
        t = obs.time_ns;
        rec.joint_state(t, &obs.joints, obs.gripper)?;
        // The video frame goes first, so a reader meets the video channel before the camera's.
        for (name, frame) in &obs.video {
            rec.video(t, name, &rgbd(frame))?;
        }
        for (name, frame) in &obs.frames {
            rec.camera(t, name, &rgbd(frame))?;
        }
        frames += u64::from(!obs.frames.is_empty());
        let action = match driver.next_action(robot, &obs) {
            Ok(action) => action,
            // The episode ends here; what the policy did so far is recorded and uploaded, as
            // the evidence of its failure.
            Err(EpisodeError::Policy(why)) => {
                policy_error = Some(why);
                break;
            }
            Err(e) => return Err(e),
        };
        if let Some((latency, actions, remote)) = driver.take_query() {
            rec.policy_query(t, latency, actions, remote.map(remote_query))?;
        }
        let Some(action) = action else { break };
        rec.action(t, &action.joints, action.gripper)?;
        let sent = Instant::now();
        let stepped = robot.step(&action);
        cmd_latency_max_ms = cmd_latency_max_ms.max(sent.elapsed().as_secs_f64() * 1e3);
        steps += 1;
        // The reward so far after this step, at the step's time: a dataset row carries what
        // its action earned (LeRobot's `next.reward`), not only the episode's total.
        if let Some(g) = robot.reward_so_far() {
            rec.reward(t, g)?;
        }
        match stepped {
            Ok(()) => {}
            // The episode ends where the cell stopped it; what happened so far is recorded
            // and measured like any other ending.
            Err(RobotError::Stopped(s)) => {
                stop = Some(s);
                break;
            }
            Err(e) => return Err(e.into()),
        }
    }
    let measured = robot.finish()?;
    let end = t + (1e9 / hz as f64) as u64;
    if let Some(g) = measured.reward_g {
        rec.reward(end, g)?;
    }
    let success = measured.reward_g.map(|g| stop.is_none() && policy_error.is_none() && g > measured.success_threshold_g);
    let duration_s = steps as f32 / hz;
    let c = conditions;
    let is_trial = provenance.extra.iter().any(|(k, _)| k == meta::TRIAL_ID);
    let opt = |v: Option<String>| v.unwrap_or_default();
    let mut metadata: EpisodeMetadata = conditions_metadata(c).into_iter().collect();
    metadata.extend([
        // Collection method in the catalogue's terms: an evaluation trial is a policy rollout
        // whoever acts (the expert baseline too); otherwise the scripted expert's episodes are
        // demonstrations and the built-in baselines are policies.
        (meta::SOURCE, if matches!(driver, Driver::Expert) && !is_trial { "expert" } else { "policy" }.to_owned()),
        (meta::ACTOR, provenance.actor.clone()),
        (meta::ROBOT, provenance.robot.clone()),
        (meta::CAMERAS, cameras.join(",")),
        (meta::CONTROL_HZ, hz.to_string()),
        (meta::VIDEO_HZ, VIDEO_HZ.to_string()),
        (meta::STEPS, steps.to_string()),
        (meta::FRAMES, frames.to_string()),
        (meta::DURATION_S, format!("{duration_s:.3}")),
        (meta::REWARD_G, opt(measured.reward_g.map(|g| format!("{g:.3}")))),
        (meta::SUCCESS_THRESHOLD_G, measured.success_threshold_g.to_string()),
        (meta::SUCCESS, opt(success.map(|s| s.to_string()))),
        (meta::STEP_LATENCY_MAX_MS, format!("{cmd_latency_max_ms:.3}")),
        (meta::WALL_TIME_MS, started.elapsed().as_millis().to_string()),
        (meta::DEEPEST_CONTACT, measured.deepest_contact.clone().unwrap_or_default()),
        (meta::STRONGEST_CONTACT, measured.strongest_contact.clone().unwrap_or_default()),
        (meta::STOP_CAUSE, stop_cause(stop.as_ref(), policy_error.as_deref()).map(|c| c.to_string()).unwrap_or_default()),
        (meta::STOP_DETAIL, stop.as_ref().map(|s| s.detail.clone()).or(policy_error.clone()).unwrap_or_default()),
    ]);
    metadata.extend(driver.query_metadata());
    metadata.extend(driver.remote_metadata());
    metadata.extend(produced_by(robot));
    metadata.extend(provenance.extra.iter().cloned());
    rec.finish(metadata)?;
    Ok(EpisodeOutcome { stop, policy_error, reward_g: measured.reward_g, success, duration_s, steps, frames })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conditions(seed: u64) -> EpisodeConditions {
        EpisodeConditions {
            task: "pouring".into(),
            target: "white-square-bowl".into(),
            material: "beans".into(),
            location: "front-left".into(),
            seed,
            lighting_intensity: 1.0,
            lighting_azimuth_deg: 30.0,
        }
    }

    #[test]
    fn a_simulated_recording_is_named_by_its_physics_controller_and_conditions() {
        let robot = crate::SimRobot::new(portal_protocol::Task::Pouring);
        let id = recording_id(&robot, Controller::Expert, &conditions(7));
        assert_eq!(recording_id(&robot, Controller::Expert, &conditions(7)), id, "the same recording, the same id");
        assert_eq!(uuid::Uuid::parse_str(&id).unwrap().get_version_num(), 5);
        assert_ne!(recording_id(&robot, Controller::Expert, &conditions(8)), id);
        assert_ne!(recording_id(&robot, Controller::Random, &conditions(7)), id);
    }
}
