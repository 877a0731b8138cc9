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
