//! Scripted experts: a waypoint plan for the tool container, followed through inverse
//! kinematics. They produce demonstrations and serve as the "expert" baseline.

use portal_protocol::Task;
use rapier3d::glamx::glam::{Mat4, Quat, Vec3};

use crate::cell::{Action, SOURCE_BOWL, Sim};
use crate::kinematics;

/// A pose of the tool container: position of its bottom centre and tilt (rad) about the plan's
/// tilt axis.
#[derive(Debug, Clone, Copy)]
struct Waypoint {
    at: Vec3,
    tilt: f32,
    /// Seconds to get here from the previous waypoint.
    duration: f32,
}

const POUR_Z: f32 = 0.21;
/// The least clearance above the table the expert keeps its arm and tool at.
const TABLE_MARGIN_M: f32 = 0.004;

pub struct Expert {
    plan: Vec<Waypoint>,
    start: Waypoint,
    yaw: Quat,
    /// World axis the container tilts about.
    tilt_axis: Vec3,
}

fn wp(x: f32, y: f32, z: f32, tilt_deg: f32, duration: f32) -> Waypoint {
    Waypoint { at: Vec3::new(x, y, z), tilt: tilt_deg.to_radians(), duration }
}

impl Expert {
    pub fn new(sim: &Sim) -> Expert {
        let tool = sim.tool_pose();
        let (_, rot, pos) = tool.to_scale_rotation_translation();
        // Keep the container's heading as it starts; only tilt it.
        let x = rot * Vec3::X;
        let yaw = Quat::from_rotation_z(x.y.atan2(x.x));
        let t = sim.target_frame().w_axis.truncate();
        let mut tilt_axis = Vec3::Y;
        let plan = match sim.conditions.task {
            Task::Scooping => {
                let (sx, sy) = SOURCE_BOWL;
                vec![
                    wp(sx - 0.03, sy, 0.15, 0.0, 1.2),
                    wp(sx - 0.03, sy, 0.011, -20.0, 1.6),
                    wp(sx + 0.03, sy, 0.011, -20.0, 1.0),
                    wp(sx + 0.03, sy, 0.011, 0.0, 0.4),
                    wp(sx + 0.02, sy, 0.16, 0.0, 1.5),
                    wp(t.x, t.y, 0.16, 0.0, 2.0),
                    wp(t.x, t.y, 0.11, 0.0, 0.8),
                    wp(t.x, t.y, 0.11, 145.0, 1.0),
                    wp(t.x, t.y, 0.11, 145.0, 1.2),
                    wp(t.x, t.y, 0.18, 0.0, 1.0),
                ]
            }
            Task::Pouring => {
                // Pour away from the robot in the front row; far targets are easier to pour
                // into sideways (towards +y) than at the edge of the arm's reach.
                let (bx, by) = if t.x < 0.5 {
                    (t.x - 0.07, t.y)
                } else {
                    tilt_axis = -Vec3::X;
                    (t.x, t.y - 0.085)
                };
                // High enough that the wrist, which leads the cup's mouth when it tips, clears
                // the table; upright again before rising.
                let h = POUR_Z;
                vec![
                    wp(bx, by, h + 0.04, 0.0, 2.0),
                    wp(bx, by, h, 0.0, 0.8),
                    wp(bx, by, h, 60.0, 1.5),
                    wp(bx, by, h, 118.0, 2.5),
                    wp(bx, by, h, 118.0, 1.5),
                    wp(bx, by, h, 0.0, 1.2),
                    wp(bx, by, h + 0.04, 0.0, 0.6),
                ]
            }
        };
        Expert { plan, start: Waypoint { at: pos, tilt: 0.0, duration: 0.0 }, yaw, tilt_axis }
    }

    /// Episode length of the plan.
    pub fn duration(&self) -> f32 {
        self.plan.iter().map(|w| w.duration).sum()
    }

    fn target_at(&self, t: f32) -> (Vec3, f32) {
        let mut prev = self.start;
        let mut elapsed = 0.0;
        for w in &self.plan {
            if t <= elapsed + w.duration {
                let f = ((t - elapsed) / w.duration).clamp(0.0, 1.0);
                let s = f * f * (3.0 - 2.0 * f);
                return (prev.at.lerp(w.at, s), prev.tilt + (w.tilt - prev.tilt) * s);
            }
            elapsed += w.duration;
            prev = *w;
        }
        (prev.at, prev.tilt)
    }

    /// The next command, given the cell's state.
    pub fn act(&self, sim: &Sim) -> Action {
        let (at, tilt) = self.target_at(sim.time() + 1.0 / crate::CONTROL_HZ);
        let rot = Quat::from_axis_angle(self.tilt_axis, tilt) * self.yaw;
        let target = Mat4::from_rotation_translation(rot, at);
        let (joints, _) = kinematics::solve_ik(&sim.joints(), target, sim.tool_in_flange(), 30);
        // Where the inverse kinematics cannot follow the plan it may swing the wrist or the
        // tool down into the table: hold instead (a careful operator would stop too).
        let now = sim.table_clearance(&sim.joints());
        let next = sim.table_clearance(&joints);
        if next < TABLE_MARGIN_M && next < now {
            return Action { joints: sim.joints(), gripper: 1.0 };
        }
        Action { joints, gripper: 1.0 }
    }

    pub fn done(&self, sim: &Sim) -> bool {
        sim.time() >= self.duration()
    }
}

/// Runs the expert for a whole episode and returns the final reward (grams).
pub fn run_episode(sim: &mut Sim) -> f32 {
    let expert = Expert::new(sim);
    while !expert.done(sim) {
        let a = expert.act(sim);
        sim.step(&a);
    }
    sim.reward_g()
}
