//! Scripted experts: a waypoint plan for the tool container, followed through inverse
//! kinematics. They produce demonstrations and serve as the "expert" baseline.

use portal_protocol::Task;
use rapier3d::glamx::glam::{Mat4, Quat, Vec3};

use crate::cell::{Action, SOURCE_BOWL, Sim};
use crate::kinematics;

/// A pose of the tool container: position of its bottom centre and orientation.
#[derive(Debug, Clone, Copy)]
struct Waypoint {
    at: Vec3,
    rot: Quat,
    /// Seconds to get here from the previous waypoint.
    duration: f32,
}

const POUR_Z: f32 = 0.21;
/// The least clearance above the table the expert keeps its arm and tool at.
const TABLE_MARGIN_M: f32 = 0.004;

pub struct Expert {
    plan: Vec<Waypoint>,
    start: Waypoint,
}

/// The container upright, its x axis along heading `yaw`, pitched (mouth towards +x) and then
/// rolled (mouth towards -y of the heading), degrees.
fn orient(yaw: f32, pitch_deg: f32, roll_deg: f32) -> Quat {
    Quat::from_rotation_z(yaw) * Quat::from_rotation_x(roll_deg.to_radians()) * Quat::from_rotation_y(pitch_deg.to_radians())
}

fn wp(at: Vec3, rot: Quat, duration: f32) -> Waypoint {
    Waypoint { at, rot, duration }
}

impl Expert {
    pub fn new(sim: &Sim) -> Expert {
        let tool = sim.tool_pose();
        let (_, rot, pos) = tool.to_scale_rotation_translation();
        let t = sim.target_frame().w_axis.truncate();
        let plan = match sim.conditions.task {
            Task::Scooping => scooping_plan(Vec3::new(SOURCE_BOWL.0, SOURCE_BOWL.1, 0.0), t),
            Task::Pouring => {
                // Keep the cup's heading as it starts; only tilt it.
                let x = rot * Vec3::X;
                let yaw = Quat::from_rotation_z(x.y.atan2(x.x));
                // Pour away from the robot in the front row; far targets are easier to pour
                // into sideways (towards +y) than at the edge of the arm's reach.
                let (b, axis) =
                    if t.x < 0.5 { (Vec3::new(t.x - 0.07, t.y, 0.0), Vec3::Y) } else { (Vec3::new(t.x, t.y - 0.085, 0.0), -Vec3::X) };
                let tilted = |deg: f32| Quat::from_axis_angle(axis, deg.to_radians()) * yaw;
                // High enough that the wrist, which leads the cup's mouth when it tips, clears
                // the table; upright again before rising.
                let (low, high) = (b.with_z(POUR_Z), b.with_z(POUR_Z + 0.04));
                vec![
                    wp(high, tilted(0.0), 2.0),
                    wp(low, tilted(0.0), 0.8),
                    wp(low, tilted(60.0), 1.5),
                    wp(low, tilted(118.0), 2.5),
                    wp(low, tilted(118.0), 1.5),
                    wp(low, tilted(0.0), 1.2),
                    wp(high, tilted(0.0), 0.6),
                ]
            }
        };
        Expert { plan, start: Waypoint { at: pos, rot, duration: 0.0 } }
    }

    /// Episode length of the plan.
    pub fn duration(&self) -> f32 {
        self.plan.iter().map(|w| w.duration).sum()
    }

    /// Where the plan wants the tool at episode time `t`.
    pub fn target_at(&self, t: f32) -> (Vec3, Quat) {
        let mut prev = self.start;
        let mut elapsed = 0.0;
        for w in &self.plan {
            if t <= elapsed + w.duration {
                let f = ((t - elapsed) / w.duration).clamp(0.0, 1.0);
                let s = f * f * (3.0 - 2.0 * f);
                return (prev.at.lerp(w.at, s), prev.rot.slerp(w.rot, s));
            }
            elapsed += w.duration;
            prev = *w;
        }
        (prev.at, prev.rot)
    }

    /// The next command, given the cell's state.
    pub fn act(&self, sim: &Sim) -> Action {
        let (at, rot) = self.target_at(sim.time() + 1.0 / crate::CONTROL_HZ);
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

/// Scooping with the scoop on its handle (`cell::SCOOP_HANDLE_M`), heading along +y the whole
/// time so the scoop stays square to the source bowl: lower it onto the bowl's floor with its
/// low leading edge (`cell::SCOOP_LIP_M`) pitched forward, drag it across so the material
/// flows in over the edge, level it, lift it tilted back so nothing spills over the edge,
/// carry it over the target, then roll it about the handle so the material falls out on the
/// side away from the robot.
fn scooping_plan(source: Vec3, target: Vec3) -> Vec<Waypoint> {
    let heading = std::f32::consts::FRAC_PI_2;
    let along = Vec3::Y;
    // The scoop (8.2 cm outside) has ±2.9 cm to travel in the 14 cm bowl; keep clear of its walls.
    let (from, to) = (source - 0.025 * along, source + 0.025 * along);
    // Commanded 2 to 3 mm below where the pitched edge meets the floor: the arm yields and the
    // edge slides along the floor pressing with a few newtons (the reflex trips at 40).
    let dig = 0.012;
    let pitch = 15.0;
    // Tilted back while carried: the material rests against the handle's wall, not the edge.
    let carry = -10.0;
    let dump = target.with_z(0.12);
    vec![
        wp(from.with_z(0.15), orient(heading, 0.0, 0.0), 1.2),
        wp(from.with_z(dig), orient(heading, pitch, 0.0), 1.6),
        wp(to.with_z(dig), orient(heading, pitch, 0.0), 1.6),
        wp(to.with_z(dig + 0.03), orient(heading, 0.0, 0.0), 0.5),
        wp(to.with_z(0.16), orient(heading, carry, 0.0), 1.4),
        wp(dump.with_z(0.16), orient(heading, carry, 0.0), 2.0),
        wp(dump, orient(heading, carry, 0.0), 0.7),
        wp(dump, orient(heading, carry, 150.0), 1.0),
        wp(dump, orient(heading, carry, 150.0), 1.0),
        wp(dump.with_z(0.18), orient(heading, 0.0, 0.0), 1.0),
    ]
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
