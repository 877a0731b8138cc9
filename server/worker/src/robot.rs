//! The [`Robot`] trait every cell implements, and the simulated cell.

use portal_protocol::Task;
use portal_protocol::worker::{CheckOutcome, EpisodeConditions, Stop, TrialCause};
use portal_sim::camera::{CameraConfig, Renderer, RgbdFrame};
use portal_sim::expert::Expert;
use portal_sim::{Conditions, Lighting, Location, Sim};

pub use portal_sim::Action;

/// What a cell announces in its hello.
#[derive(Debug, Clone)]
pub struct RobotDescription {
    pub robot_type: String,
    pub tasks: Vec<Task>,
    pub cameras: Vec<String>,
    pub sim: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The request cannot be served by this cell (unknown condition, no expert, ...).
    #[error("{0}")]
    Unsupported(String),
    /// The robot or its driver misbehaved; the cell should be checked before more work.
    #[error("robot fault: {0}")]
    Fault(String),
    /// The cell stopped the arm because of the commands it was given (a collision, a
    /// protective stop, physics driven into a blow-up): the episode ends there and the
    /// controller is to blame, unless the self-check that follows fails.
    #[error("{}: {}", .0.cause, .0.detail)]
    Stopped(Stop),
}

/// What the cell senses at one control step.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Episode time (from `reset`), nanoseconds.
    pub time_ns: u64,
    pub joints: [f32; 7],
    pub gripper: f32,
    /// Only when asked for: (camera name, frame).
    pub frames: Vec<(String, RgbdFrame)>,
    /// With the frames, while [`Robot::set_video`] is on: the evaluation video's frames, by
    /// the camera they show.
    pub video: Vec<(String, RgbdFrame)>,
}

/// How an episode ended, as the cell measured it.
#[derive(Debug, Clone, PartialEq)]
pub struct Measured {
    /// Grams in the target (`None` when the cell cannot weigh it, e.g. a real cell without a
    /// scale; someone enters it later).
    pub reward_g: Option<f32>,
    pub success_threshold_g: f32,
    /// The deepest the arm or tool went into the table or a container, where the cell
    /// measures it (the simulator), e.g. "the tool hit the table with 3 N (12 mm deep) at 4.1 s".
    pub deepest_contact: Option<String>,
    /// The strongest contact force on the arm from the table or a container, where the cell
    /// measures it, e.g. "the tool hit the source bowl with 6 N (2 mm deep) at 3.1 s".
    pub strongest_contact: Option<String>,
}

/// A robot cell as the worker drives it: the simulator or a real arm behind the driver bridge,
/// through the same calls (TriFinger's identical code paths). Implementations may block
/// (physics, hardware I/O): the worker calls them from a blocking thread.
pub trait Robot: Send + 'static {
    fn describe(&self) -> RobotDescription;
    /// The software that moves the cell, as its recordings name it (a simulator's physics
    /// fingerprint, a driver's declared version and calibration). Called where blocking is
    /// fine: the simulator's fingerprint is computed on first use, once the first episode is
    /// written (not at start, where it would compete with the self-check's step timing).
    fn software(&self) -> portal_protocol::provenance::CellSoftware;
    /// Physics/hardware sanity, camera, and reaching the home pose.
    fn self_check(&mut self) -> Vec<CheckOutcome>;
    /// Control rate of [`Robot::step`], Hz.
    fn control_hz(&self) -> f32;
    /// Sets the scene up for an episode and puts the arm at its start pose.
    fn reset(&mut self, conditions: &EpisodeConditions) -> Result<(), RobotError>;
    /// The current state, with camera frames when `cameras` is set.
    fn observe(&mut self, cameras: bool) -> Result<Observation, RobotError>;
    /// Evaluation trials also record a video for people to judge them by, at a higher
    /// resolution than policies observe (`Observation::video`). Cells without a video camera
    /// record none; the portal then makes the video from the first camera.
    fn set_video(&mut self, _on: bool) {}
    /// Which way the camera a console streams looks (the video camera's view when the cell
    /// has one), so the console can drive the arm the way its picture shows; `None` when the
    /// cell does not know.
    fn screen_axes(&self) -> Option<portal_protocol::teleop::ScreenAxes> {
        None
    }
    /// Applies one joint-position command and returns after one control period;
    /// [`RobotError::Stopped`] when the cell stopped the arm instead.
    fn step(&mut self, action: &Action) -> Result<(), RobotError>;
    /// The scripted expert's next command, or `None` when it is done.
    fn expert_action(&mut self) -> Result<Option<Action>, RobotError> {
        Err(RobotError::Unsupported("this cell has no scripted expert".into()))
    }
    /// Ends the episode and measures its outcome.
    fn finish(&mut self) -> Result<Measured, RobotError>;
    /// Clears a stop the cell made ([`RobotError::Stopped`]) so the arm follows commands
    /// again: teleop re-arms this way once the operator released the deadman.
    fn acknowledge_stop(&mut self) {}
    /// The task's reward so far, where the cell can measure it during an episode (the
    /// simulator can; a real cell's scale says it at the end, in [`Robot::finish`]).
    fn reward_so_far(&mut self) -> Option<f32> {
        None
    }
}

/// A fault a simulated cell can be given on purpose (fault drills, tests of quarantine): it
/// stays with the cell, as a real defect would.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimFault {
    /// Every scene's friction is scaled by this factor: the cell drifted, yet passes its
    /// self-check and declares the same physics fingerprint.
    Friction(f32),
    /// The camera looks at nothing.
    BlindCamera,
    /// Every scene the cell builds has a corrupted (NaN) physics state.
    CorruptPhysics,
    /// The camera is knocked away during the first episode: the cell passes its first
    /// self-check and fails the one after that episode.
    BlindAfterEpisode,
}

/// The simulated TOTO cell for one task.
pub struct SimRobot {
    task: Task,
    camera: CameraConfig,
    /// The evaluation video's camera, while a trial records one.
    video: Option<CameraConfig>,
    /// This episode's renderers (front camera, video camera), which keep the fixed scene
    /// between frames; made at the first frame after `reset`.
    renderers: (Option<Renderer>, Option<Renderer>),
    episode: Option<(Sim, Expert)>,
    /// The scene the last episode left, which the self-check examines.
    last: Option<Sim>,
    fault: Option<SimFault>,
}

impl SimRobot {
    pub fn new(task: Task) -> Self {
        SimRobot { task, camera: CameraConfig::default(), video: None, renderers: (None, None), episode: None, last: None, fault: None }
    }

    /// A cell with a standing fault.
    pub fn with_fault(task: Task, fault: SimFault) -> Self {
        let mut robot = SimRobot::new(task);
        if fault == SimFault::BlindCamera {
            robot.camera = CameraConfig { eye: [0.0, 0.0, 3.0], look_at: [0.0, 0.0, 10.0], ..robot.camera };
        }
        robot.fault = Some(fault);
        robot
    }

    fn build(&self, conditions: &Conditions) -> Result<Sim, String> {
        let mut sim = Sim::new(conditions)?;
        match self.fault {
            Some(SimFault::CorruptPhysics) => sim.inject_nan(),
            Some(SimFault::Friction(factor)) => sim.scale_friction(factor),
            _ => {}
        }
        Ok(sim)
    }

    fn sim(&mut self) -> Result<&mut (Sim, Expert), RobotError> {
        self.episode.as_mut().ok_or_else(no_episode)
    }
}

fn no_episode() -> RobotError {
    RobotError::Unsupported("no episode is running (reset first)".into())
}

/// The simulator's conditions for a wire request, refusing names it does not know.
pub fn sim_conditions(task: Task, c: &EpisodeConditions) -> Result<Conditions, RobotError> {
    let unsupported = RobotError::Unsupported;
    if c.task != task.as_str() {
        return Err(unsupported(format!("this cell runs {task}, not {:.40}", c.task)));
    }
    let location = Location::parse(&c.location).ok_or_else(|| unsupported(format!("unknown location {:.40}", c.location)))?;
    let light_ok = c.lighting_intensity.is_finite() && (0.2..=2.0).contains(&c.lighting_intensity) && c.lighting_azimuth_deg.is_finite();
    if !light_ok {
        return Err(unsupported("lighting intensity must be between 0.2 and 2".into()));
    }
    let mut conditions = Conditions::new(task, &c.target, &c.material, location, c.seed);
    conditions.lighting = Lighting { intensity: c.lighting_intensity, azimuth_deg: c.lighting_azimuth_deg };
    conditions.target_object().map_err(unsupported)?;
    conditions.material_spec().map_err(unsupported)?;
    Ok(conditions)
}

impl Robot for SimRobot {
    fn describe(&self) -> RobotDescription {
        RobotDescription { robot_type: "panda-sim".into(), tasks: vec![self.task], cameras: vec!["front".into()], sim: true }
    }

    fn software(&self) -> portal_protocol::provenance::CellSoftware {
        use portal_sim::fingerprint;
        portal_protocol::provenance::CellSoftware::Simulator {
            name: fingerprint::SIMULATOR.into(),
            version: fingerprint::VERSION.into(),
            fingerprint: fingerprint::physics().into(),
        }
    }

    fn self_check(&mut self) -> Vec<CheckOutcome> {
        let fresh = portal_sim::self_check::fresh_scene(self.task).map(|s| s.conditions.clone());
        let mut current = self.episode.take().map(|(sim, _)| sim).or_else(|| self.last.take());
        let checks = {
            let robot = &*self;
            portal_sim::self_check::check_cell(current.as_mut(), &robot.camera, || robot.build(fresh.as_ref().map_err(Clone::clone)?))
        };
        self.last = current;
        checks.into_iter().map(|c| CheckOutcome { name: c.name.into(), passed: c.passed, detail: c.detail }).collect()
    }

    fn control_hz(&self) -> f32 {
        portal_sim::CONTROL_HZ
    }

    fn reset(&mut self, conditions: &EpisodeConditions) -> Result<(), RobotError> {
        let conditions = sim_conditions(self.task, conditions)?;
        let sim = self.build(&conditions).map_err(RobotError::Unsupported)?;
        let expert = Expert::new(&sim);
        self.episode = Some((sim, expert));
        // A new scene: nothing of the last one's fixed parts may be reused.
        self.renderers = (None, None);
        Ok(())
    }

    fn observe(&mut self, cameras: bool) -> Result<Observation, RobotError> {
        let (camera, video) = (self.camera, self.video);
        // Not `self.sim()`: the renderers are borrowed beside the scene.
        let (sim, _) = self.episode.as_ref().ok_or_else(no_episode)?;
        let time_ns = (sim.steps() as f64 / portal_sim::CONTROL_HZ as f64 * 1e9) as u64;
        let (front, hd) = &mut self.renderers;
        let frames =
            if cameras { vec![("front".to_owned(), front.get_or_insert_with(|| Renderer::new(camera)).render(sim))] } else { Vec::new() };
        let video = match video {
            Some(v) if cameras => vec![("front".to_owned(), hd.get_or_insert_with(|| Renderer::new(v)).render(sim))],
            _ => Vec::new(),
        };
        Ok(Observation { time_ns, joints: sim.joints(), gripper: sim.gripper(), frames, video })
    }

    fn set_video(&mut self, on: bool) {
        // A blind cell's video is as blind as its camera.
        self.video = on.then_some(self.camera.at_video_size());
        self.renderers.1 = None;
    }

    fn screen_axes(&self) -> Option<portal_protocol::teleop::ScreenAxes> {
        self.video.unwrap_or(self.camera).screen_axes()
    }

    fn step(&mut self, action: &Action) -> Result<(), RobotError> {
        let (sim, _) = self.sim()?;
        sim.step(action);
        if let Some(contact) = sim.collision() {
            return Err(RobotError::Stopped(Stop { cause: TrialCause::Collision, detail: format!("collision: {contact}") }));
        }
        match sim.physics_problem() {
            None => Ok(()),
            // The commands did this; the self-check after the episode tells whether the cell
            // itself is broken (then it is a robot fault after all).
            Some(why) => Err(RobotError::Stopped(Stop {
                cause: TrialCause::UnstablePhysics,
                detail: format!("the physics state became invalid: {why}"),
            })),
        }
    }

    fn expert_action(&mut self) -> Result<Option<Action>, RobotError> {
        let (sim, expert) = self.sim()?;
        Ok(if expert.done(sim) { None } else { Some(expert.act(sim)) })
    }

    fn acknowledge_stop(&mut self) {
        if let Some((sim, _)) = self.episode.as_mut() {
            sim.acknowledge_stop();
        }
    }

    fn reward_so_far(&mut self) -> Option<f32> {
        self.episode.as_ref().map(|(sim, _)| sim.reward_g())
    }

    fn finish(&mut self) -> Result<Measured, RobotError> {
        let (sim, _) = self.episode.take().ok_or_else(|| RobotError::Unsupported("no episode is running".into()))?;
        let measured = Measured {
            reward_g: Some(sim.reward_g()),
            success_threshold_g: sim.success_threshold_g(),
            deepest_contact: sim.deepest_contact().map(|c| c.to_string()),
            strongest_contact: sim.strongest_contact().map(|c| c.to_string()),
        };
        self.last = Some(sim);
        if self.fault == Some(SimFault::BlindAfterEpisode) {
            self.camera = CameraConfig { eye: [0.0, 0.0, 3.0], look_at: [0.0, 0.0, 10.0], ..self.camera };
        }
        Ok(measured)
    }
}
