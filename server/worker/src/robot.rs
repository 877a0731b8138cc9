use portal_protocol::Task;
use portal_protocol::worker::CheckOutcome;
use portal_sim::camera::CameraConfig;

/// What a cell announces in its hello.
#[derive(Debug, Clone)]
pub struct RobotDescription {
    pub robot_type: String,
    pub tasks: Vec<Task>,
    pub cameras: Vec<String>,
    pub sim: bool,
}

/// A robot cell as the worker drives it. Implementations may block (physics, hardware I/O):
/// the worker calls them from a blocking thread.
pub trait Robot: Send + 'static {
    fn describe(&self) -> RobotDescription;
    /// Physics/hardware sanity, camera, and reaching the home pose.
    fn self_check(&mut self) -> Vec<CheckOutcome>;
}

/// The simulated TOTO cell for one task.
pub struct SimRobot {
    task: Task,
    camera: CameraConfig,
}

impl SimRobot {
    pub fn new(task: Task) -> Self {
        SimRobot { task, camera: CameraConfig::default() }
    }
}

impl Robot for SimRobot {
    fn describe(&self) -> RobotDescription {
        RobotDescription { robot_type: "panda-sim".into(), tasks: vec![self.task], cameras: vec!["front".into()], sim: true }
    }

    fn self_check(&mut self) -> Vec<CheckOutcome> {
        portal_sim::self_check::run(self.task, &self.camera)
            .into_iter()
            .map(|c| CheckOutcome { name: c.name.into(), passed: c.passed, detail: c.detail })
            .collect()
    }
}

/// What came of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    pub reward_g: f32,
    pub success: bool,
    pub duration_s: f32,
    pub steps: u64,
    pub frames: u64,
}

/// Video and observation frames are rendered at this rate (every third control step).
pub const VIDEO_HZ: f32 = 10.0;

impl SimRobot {
    /// Runs the scripted expert for one episode of `conditions`, recording it to `path`.
    pub fn record_expert_episode(
        &self,
        conditions: &portal_sim::Conditions,
        path: &std::path::Path,
    ) -> Result<EpisodeOutcome, crate::recording::RecordingError> {
        use portal_sim::{CONTROL_HZ, Sim, camera, expert::Expert};
        let started = std::time::Instant::now();
        let mut sim = Sim::new(conditions).map_err(crate::recording::RecordingError::Image)?;
        let expert = Expert::new(&sim);
        let mut rec = crate::recording::EpisodeRecorder::create(path)?;
        let every = (CONTROL_HZ / VIDEO_HZ).round().max(1.0) as u64;
        let ns = |steps: u64| (steps as f64 / CONTROL_HZ as f64 * 1e9) as u64;
        let mut frames = 0;
        while !expert.done(&sim) {
            let t = ns(sim.steps());
            rec.joint_state(t, &sim.joints(), sim.gripper())?;
            if sim.steps() % every == 0 {
                rec.camera(t, "front", &camera::render(&sim, &self.camera))?;
                frames += 1;
            }
            let action = expert.act(&sim);
            rec.action(t, &action.joints, action.gripper)?;
            sim.step(&action);
        }
        let reward_g = sim.reward_g();
        let success = reward_g > sim.success_threshold_g();
        rec.reward(ns(sim.steps()), reward_g)?;
        let c = conditions;
        let meta = [
            ("task", c.task.to_string()),
            ("target", c.target.clone()),
            ("material", c.material.clone()),
            ("location", c.location.as_str().to_owned()),
            ("lighting_intensity", c.lighting.intensity.to_string()),
            ("lighting_azimuth_deg", c.lighting.azimuth_deg.to_string()),
            ("seed", c.seed.to_string()),
            ("policy", "scripted-expert".to_owned()),
            ("control_hz", CONTROL_HZ.to_string()),
            ("video_hz", VIDEO_HZ.to_string()),
            ("steps", sim.steps().to_string()),
            ("frames", frames.to_string()),
            ("duration_s", format!("{:.3}", sim.time())),
            ("reward_g", format!("{reward_g:.3}")),
            ("success", success.to_string()),
            ("wall_time_ms", started.elapsed().as_millis().to_string()),
        ];
        rec.finish(meta.into_iter().map(|(k, v)| (k.to_owned(), v)).collect())?;
        Ok(EpisodeOutcome { reward_g, success, duration_s: sim.time(), steps: sim.steps(), frames })
    }
}
