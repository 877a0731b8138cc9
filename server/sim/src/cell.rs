//! The simulated cell: a Panda-like arm under joint impedance control carrying a scoop or a
//! cup, bowls on a table, and granular material made of many small rigid spheres.
//!
//! The arm is dynamic ([`crate::arm`]): its links are driven towards the commanded targets by
//! joint springs with the Panda's torque limits, so it pushes the material and the containers
//! with real forces and yields on contact. A contact force past the reflex threshold, held
//! for a moment, stops it as a Panda's collision reflex does ([`Reflex`]). The world is z-up,
//! in metres, with the robot base at the origin on the table top (z = 0).

use portal_protocol::Task;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::glam::{Mat4, Quat, Vec3};
use rapier3d::prelude::*;

use crate::arm::Arm;
use crate::conditions::{Conditions, Shape, TargetObject};
use crate::kinematics::{self, DOF, Joints};

pub const CONTROL_HZ: f32 = 30.0;
const SUBSTEPS: usize = 3;
/// Time the material gets to settle before the episode starts (not part of the episode).
const SETTLE_S: f32 = 0.8;
const WALL: f32 = 0.006;
const TABLE_HALF: f32 = 0.8;
const TABLE_CENTRE_X: f32 = 0.4;
/// The arm's links are capsules of this radius around the segments between joint frames.
const LINK_RADIUS: f32 = 0.045;

/// Colour of each collider for the camera, kept in `user_data`.
pub(crate) fn rgb_data(c: [u8; 3]) -> u128 {
    (u128::from(c[0]) << 16) | (u128::from(c[1]) << 8) | u128::from(c[2])
}

/// One control step's command: 7 joint position targets (rad) and the gripper (0 open, 1
/// closed; the tool is fixed to the flange, so the gripper is recorded but moves nothing).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    pub joints: Joints,
    pub gripper: f32,
}

/// The collision reflex: when the arm stops itself, as a Panda's does. A contact of the arm or
/// tool with the table or a container whose force stays past `force_n` for `hold_s` is a
/// collision, as is a penetration past `safety_depth_m` (which a stiff contact never reaches:
/// a safety net under the force reflex). Scraping the source bowl's floor, as scooping does,
/// presses with a few newtons.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reflex {
    pub force_n: f32,
    pub hold_s: f32,
    pub safety_depth_m: f32,
}

impl Default for Reflex {
    /// 40 N: the upper nominal Cartesian force threshold of Franka's default collision
    /// behaviour in `franka_ros2` (`{40, 40, 40, 35, 35, 35}`, N and N·m, with torque
    /// thresholds from 35 N·m at the base to 24 N·m at the wrist), held for 20 ms (two
    /// physics steps: a single step's impulse is not a sustained force).
    fn default() -> Self {
        Reflex { force_n: 40.0, hold_s: 0.02, safety_depth_m: 0.02 }
    }
}

/// A contact of the arm or tool with the table or a container: the strongest of an episode,
/// or the collision that stopped it.
#[derive(Debug, Clone, PartialEq)]
pub struct Contact {
    /// `link 3` … `link 7`, or `tool`.
    pub part: String,
    /// `table`, `target` or `source bowl`.
    pub obstacle: &'static str,
    /// Contact force on the arm from that obstacle, newtons.
    pub force_n: f32,
    /// Penetration depth, metres.
    pub depth_m: f32,
    /// Episode time of the contact, seconds.
    pub at_s: f32,
}

impl std::fmt::Display for Contact {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the {} hit the {} with {:.0} N ({:.0} mm deep) at {:.1} s",
            self.part,
            self.obstacle,
            self.force_n,
            self.depth_m * 1000.0,
            self.at_s
        )
    }
}

/// A container open at the top (+z of its frame), bottom at z = 0: bowls, the scoop, the cup.
fn container_parts(shape: Shape, inner_width: f32, height: f32) -> Vec<(Pose, SharedShape)> {
    container_parts_with_lip(shape, inner_width, height, None)
}

/// [`container_parts`] whose +x wall is only `lip` high, if given: the scoop's leading edge,
/// over which the material flows in as it is dragged mouth forward (a dustpan, not a box).
fn container_parts_with_lip(shape: Shape, inner_width: f32, height: f32, lip: Option<f32>) -> Vec<(Pose, SharedShape)> {
    let a = inner_width / 2.0;
    let mut parts = vec![(Pose::from_translation(Vec3::new(0.0, 0.0, -WALL / 2.0)), SharedShape::cuboid(a + WALL, a + WALL, WALL / 2.0))];
    let sides = match shape {
        Shape::Square => 4,
        Shape::Octagon => 8,
    };
    // Side length of the polygon with apothem `a`, plus overlap at the corners.
    let half_len = a * (std::f32::consts::PI / sides as f32).tan() + WALL;
    for i in 0..sides {
        let angle = i as f32 * std::f32::consts::TAU / sides as f32;
        let rot = Quat::from_rotation_z(angle);
        let h = if i == 0 { lip.unwrap_or(height) } else { height };
        let centre = rot * Vec3::new(a + WALL / 2.0, 0.0, h / 2.0);
        parts.push((Pose::from_parts(centre, rot), SharedShape::cuboid(WALL / 2.0, half_len, h / 2.0)));
    }
    parts
}

/// Whether a point (in the container's frame) is inside the container's walls.
fn inside_container(shape: Shape, inner_width: f32, height: f32, p: Vec3) -> bool {
    let a = inner_width / 2.0;
    if p.z < -0.001 || p.z > height + 0.01 || p.x.abs() > a || p.y.abs() > a {
        return false;
    }
    match shape {
        Shape::Square => true,
        Shape::Octagon => (p.x + p.y).abs() <= a * std::f32::consts::SQRT_2 && (p.x - p.y).abs() <= a * std::f32::consts::SQRT_2,
    }
}

/// What the arm carries.
#[derive(Debug, Clone, Copy)]
struct Tool {
    shape: Shape,
    inner_width: f32,
    height: f32,
    /// The leading (+x) wall's height, when lower than the others.
    lip: Option<f32>,
    /// Container frame (bottom centre, opening +z) in the flange frame.
    in_flange: Mat4,
}

fn tool_for(task: Task) -> Tool {
    match task {
        Task::Scooping => {
            let height = 0.025;
            Tool { shape: Shape::Square, inner_width: 0.07, height, lip: Some(SCOOP_LIP_M), in_flange: scoop_in_flange(height) }
        }
        Task::Pouring => Tool {
            shape: Shape::Octagon,
            inner_width: 0.07,
            height: 0.09,
            lip: None,
            // Opening towards the flange (as in TOTO): the bottom farther out along its z axis.
            in_flange: Mat4::from_translation(Vec3::new(0.0, 0.0, 0.20)) * Mat4::from_rotation_x(std::f32::consts::PI),
        },
    }
}

/// The scoop is held like a spoon: at the end of a horizontal handle `SCOOP_HANDLE_M` long
/// along the flange axis, its mouth across that axis. The arm empties it by rolling the wrist
/// about the handle, so the material falls beside the scoop and never onto the arm, which
/// stays level with it instead of passing under it.
pub const SCOOP_HANDLE_M: f32 = 0.17;

/// The scoop's frame (bottom centre, mouth +z) in the flange frame: the handle's axis runs
/// along the scoop's +x through its centre.
fn scoop_in_flange(height: f32) -> Mat4 {
    // The flange frame in the scoop's frame: z along the handle towards the scoop, x up.
    let (x, z) = (Vec3::Z, Vec3::X);
    let at = Vec3::new(-SCOOP_HANDLE_M, 0.0, height / 2.0);
    Mat4::from_cols(x.extend(0.0), z.cross(x).extend(0.0), z.extend(0.0), at.extend(1.0)).inverse()
}

/// The scoop's leading edge: its wall away from the handle is this high, the others 25 mm, so
/// material dragged against it flows in (with four 25 mm walls the arm, pressed on the bowl's
/// floor as a real arm is, gathered about a fifth of what it does with the edge).
pub const SCOOP_LIP_M: f32 = 0.004;

/// Where the scooping task's source bowl stands.
pub const SOURCE_BOWL: (f32, f32) = (0.45, -0.24);
const SOURCE_WIDTH: f32 = 0.14;
const SOURCE_HEIGHT: f32 = 0.06;
/// The source bowl holds the same volume of grains of every material (that of 360 beans of
/// 5.5 mm radius), so finer material comes in more, smaller grains.
const SOURCE_FILL_M3: f32 = 360.0 * sphere_volume(0.0055);

const fn sphere_volume(r: f32) -> f32 {
    4.0 / 3.0 * std::f32::consts::PI * r * r * r
}

fn pose_of(m: Mat4) -> Pose {
    let (_, r, t) = m.to_scale_rotation_translation();
    Pose::from_parts(t, r.normalize())
}

pub struct Sim {
    world: PhysicsWorld,
    pub conditions: Conditions,
    target: &'static TargetObject,
    tool: Tool,
    /// The measured joints, after the last physics step.
    q: Joints,
    gripper: f32,
    arm: Arm,
    particles: Vec<RigidBodyHandle>,
    particle_mass_g: f32,
    target_frame: Mat4,
    steps: u64,
    /// The arm's and tool's colliders, and what each is called in a collision report.
    arm_parts: Vec<(ColliderHandle, String)>,
    /// What the arm must not drive into.
    obstacles: Vec<(ColliderHandle, &'static str)>,
    /// The strongest contact so far.
    strongest: Option<Contact>,
    /// The deepest penetration so far.
    deepest: Option<Contact>,
    /// The contact that tripped the reflex and stopped the arm, if any.
    collision: Option<Contact>,
    reflex: Reflex,
    /// Seconds the contact force has been past the reflex threshold without a break.
    over_force_s: f32,
    /// Off once a stop was acknowledged for a recovery move (the self-check's homing).
    collision_stops: bool,
}

impl Sim {
    /// Builds the scene for `conditions` and lets the material settle.
    pub fn new(conditions: &Conditions) -> Result<Sim, String> {
        let target = conditions.target_object()?;
        let material = conditions.material_spec()?;
        let mut rng = ChaCha8Rng::seed_from_u64(conditions.seed);
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = 1.0 / (CONTROL_HZ * SUBSTEPS as f32);
        // Objects are centimetres, not metres: scale rapier's tolerances and sleep thresholds.
        world.integration_parameters.length_unit = 0.02;
        world.integration_parameters.num_solver_iterations = 2;

        // Table.
        let table = world.insert_body(RigidBodyBuilder::fixed());
        let mut obstacles = Vec::new();
        let table_top = world.insert_collider(
            // Thick, so that fast particles cannot tunnel through it in one step.
            ColliderBuilder::cuboid(TABLE_HALF, TABLE_HALF, 0.1)
                .translation(Vec3::new(TABLE_CENTRE_X, 0.0, -0.1))
                .friction(0.8)
                .user_data(rgb_data([150, 120, 90])),
            Some(table),
        );
        obstacles.push((table_top, "table"));

        // The room's floor, where material knocked off the table ends up; as thick as the
        // table is high, so material flung down hard cannot tunnel through it.
        world.insert_collider(
            ColliderBuilder::cuboid(5.0, 5.0, 0.75).translation(Vec3::new(0.0, 0.0, -1.5)).user_data(rgb_data([90, 90, 90])),
            Some(table),
        );

        // The target container at its location.
        let (tx, ty) = conditions.location.position();
        let target_frame = Mat4::from_translation(Vec3::new(tx, ty, 0.0));
        let bowl = world.insert_body(RigidBodyBuilder::fixed().pose(pose_of(target_frame)));
        for (pose, shape) in container_parts(target.shape, target.inner_width, target.wall_height) {
            let h = world
                .insert_collider(ColliderBuilder::new(shape).position(pose).friction(0.5).user_data(rgb_data(target.colour)), Some(bowl));
            obstacles.push((h, "target"));
        }

        // The arm: one capsule per link around the segment to the next joint, and the tool on
        // the flange.
        let mut q = kinematics::HOME;
        for (i, qi) in q.iter_mut().enumerate() {
            *qi = (*qi + rng.random_range(-0.06..0.06)).clamp(kinematics::LOWER[i], kinematics::UPPER[i]);
        }
        let tool = tool_for(conditions.task);
        let frames = kinematics::frames(&q);
        let tool_pose = frames[DOF] * tool.in_flange;
        let link_collider = |_: usize, end: Vec3| {
            (end.length() > 1e-4).then(|| {
                ColliderBuilder::capsule_from_endpoints(Vec3::ZERO, end, LINK_RADIUS).friction(0.5).user_data(rgb_data([230, 230, 235]))
            })
        };
        // The tool's parts in link 7's frame (the flange is FLANGE_D along its z axis).
        let in_link7 = frames[DOF - 1].inverse() * tool_pose;
        let tool_parts = container_parts_with_lip(tool.shape, tool.inner_width, tool.height, tool.lip)
            .into_iter()
            .map(|(pose, shape)| {
                ColliderBuilder::new(shape).position(pose_of(in_link7) * pose).friction(0.5).user_data(rgb_data([90, 90, 100]))
            })
            .collect();
        let (arm, colliders) = Arm::build(&mut world, &q, link_collider, tool_parts);
        let mut arm_parts = Vec::new();
        for (h, link) in colliders {
            // The base link stands on the table: it is bolted there, not colliding. Franka's
            // numbering: the segment ending at the flange is link 7.
            match link {
                0 => {}
                l if l <= DOF => arm_parts.push((h, format!("link {l}"))),
                _ => arm_parts.push((h, "tool".to_owned())),
            }
        }

        // Granular material: jittered layers inside its starting container.
        let r = material.radius;
        let (spawn_frame, width, count) = match conditions.task {
            Task::Scooping => {
                let f = Mat4::from_translation(Vec3::new(SOURCE_BOWL.0, SOURCE_BOWL.1, 0.0));
                let source = world.insert_body(RigidBodyBuilder::fixed().pose(pose_of(f)));
                for (pose, shape) in container_parts(Shape::Square, SOURCE_WIDTH, SOURCE_HEIGHT) {
                    let h = world
                        .insert_collider(ColliderBuilder::new(shape).position(pose).user_data(rgb_data([200, 200, 200])), Some(source));
                    obstacles.push((h, "source bowl"));
                }
                (f, SOURCE_WIDTH, (SOURCE_FILL_M3 / sphere_volume(r)).round() as usize)
            }
            Task::Pouring => (tool_pose, tool.inner_width, 150),
        };
        let spacing = 2.0 * r * 1.08;
        let per_row = ((width - 2.0 * r) / spacing).floor().max(1.0) as usize;
        let mut particles = Vec::with_capacity(count);
        for i in 0..count {
            let layer = i / (per_row * per_row);
            let k = i % (per_row * per_row);
            let (gx, gy) = ((k % per_row) as f32, (k / per_row) as f32);
            let half = (per_row as f32 - 1.0) / 2.0;
            let local = Vec3::new(
                (gx - half) * spacing + rng.random_range(-0.1..0.1) * r,
                (gy - half) * spacing + rng.random_range(-0.1..0.1) * r,
                r * 1.2 + layer as f32 * spacing,
            );
            let p = spawn_frame.transform_point3(local);
            let body = world.insert_body(RigidBodyBuilder::dynamic().translation(p).linear_damping(0.2).angular_damping(0.5));
            world.insert_collider(
                ColliderBuilder::ball(r)
                    .density(material.density)
                    .friction(material.friction)
                    .restitution(0.1)
                    .user_data(rgb_data(material.colour)),
                Some(body),
            );
            particles.push(body);
        }
        let particle_mass_g = material.density * 4.0 / 3.0 * std::f32::consts::PI * r * r * r * 1000.0;

        let mut sim = Sim {
            world,
            conditions: conditions.clone(),
            target,
            tool,
            q,
            gripper: 1.0,
            arm,
            particles,
            particle_mass_g,
            target_frame,
            steps: 0,
            arm_parts,
            obstacles,
            strongest: None,
            deepest: None,
            collision: None,
            reflex: Reflex::default(),
            over_force_s: 0.0,
            collision_stops: true,
        };
        for _ in 0..(SETTLE_S * CONTROL_HZ * SUBSTEPS as f32) as usize {
            sim.world.step();
        }
        Ok(sim)
    }

    pub fn joints(&self) -> Joints {
        self.q
    }

    pub fn gripper(&self) -> f32 {
        self.gripper
    }

    /// Seconds since the episode started.
    pub fn time(&self) -> f32 {
        self.steps as f32 / CONTROL_HZ
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The tool container's frame (bottom centre, opening along +z), world coordinates.
    pub fn tool_pose(&self) -> Mat4 {
        kinematics::flange(&self.q) * self.tool.in_flange
    }

    pub fn tool_in_flange(&self) -> Mat4 {
        self.tool.in_flange
    }

    pub fn target_frame(&self) -> Mat4 {
        self.target_frame
    }

    pub fn target(&self) -> &'static TargetObject {
        self.target
    }

    pub(crate) fn world(&self) -> &PhysicsWorld {
        &self.world
    }

    /// Advances one control period towards `action`'s joint targets: the controller's target
    /// moves there within the joint and velocity limits, interpolated over the physics steps,
    /// and the arm follows it as far as contacts let it. Non-finite targets hold the current
    /// target.
    pub fn step(&mut self, action: &Action) {
        let dt = 1.0 / CONTROL_HZ;
        let start = self.arm.setpoint();
        let mut goal = start;
        for (i, g) in goal.iter_mut().enumerate() {
            let t = action.joints[i];
            if t.is_finite() {
                let t = t.clamp(kinematics::LOWER[i], kinematics::UPPER[i]);
                let max = kinematics::MAX_VELOCITY[i] * dt;
                *g = start[i] + (t - start[i]).clamp(-max, max);
            }
        }
        if action.gripper.is_finite() {
            self.gripper = action.gripper.clamp(0.0, 1.0);
        }
        let velocity: Joints = std::array::from_fn(|i| (goal[i] - start[i]) / dt);
        for s in 1..=SUBSTEPS {
            // Stopped: the brakes hold the arm where the collision happened; the material
            // settles.
            if self.collision.is_none() {
                let f = s as f32 / SUBSTEPS as f32;
                let target: Joints = std::array::from_fn(|i| start[i] + (goal[i] - start[i]) * f);
                self.arm.command(&mut self.world, &target, &velocity);
            }
            self.world.step();
            self.q = self.arm.joints(&self.world);
            self.measure_contacts();
        }
        self.steps += 1;
    }

    /// The collision that stopped the arm in this episode, if any. Once stopped, the arm no
    /// longer follows commands: the episode is over.
    pub fn collision(&self) -> Option<&Contact> {
        self.collision.as_ref()
    }

    /// Acknowledges a collision stop so the arm can be moved out again, as an operator jogs an
    /// arm out of a collision: the brakes release, the arm follows commands again and contacts
    /// no longer stop it in this scene (episodes always start on a new one). Returns the stop
    /// it cleared.
    pub fn acknowledge_stop(&mut self) -> Option<Contact> {
        self.collision_stops = false;
        self.arm.release();
        self.collision.take()
    }

    /// Sets the collision reflex (a cell configured with other thresholds).
    pub fn set_reflex(&mut self, reflex: Reflex) {
        self.reflex = reflex;
    }

    /// After a physics step: the contact forces the table and the containers put on the arm
    /// and how deep it went into them, the strongest and deepest kept, and the reflex.
    fn measure_contacts(&mut self) {
        let dt = self.world.integration_parameters.dt;
        let mut total = Vec3::ZERO;
        let mut strongest: Option<(f32, usize, usize)> = None;
        for (ai, (a, _)) in self.arm_parts.iter().enumerate() {
            for pair in self.world.narrow_phase.contact_pairs_with(*a) {
                let other = if pair.collider1 == *a { pair.collider2 } else { pair.collider1 };
                let Some(oi) = self.obstacles.iter().position(|(o, _)| *o == other) else { continue };
                let force = pair.total_impulse() / dt;
                total += if pair.collider1 == *a { force } else { -force };
                let magnitude = force.length();
                if magnitude > 0.0 && strongest.is_none_or(|(m, _, _)| magnitude > m) {
                    strongest = Some((magnitude, ai, oi));
                }
            }
        }
        let mut deepest: Option<(f32, usize, usize)> = None;
        for (ai, (a, _)) in self.arm_parts.iter().enumerate() {
            let ca = &self.world.colliders[*a];
            let aabb = ca.compute_aabb();
            for (oi, (o, _)) in self.obstacles.iter().enumerate() {
                let co = &self.world.colliders[*o];
                if !aabb.intersects(&co.compute_aabb()) {
                    continue;
                }
                let contact = rapier3d::parry::query::contact(ca.position(), ca.shape(), co.position(), co.shape(), 0.0);
                if let Ok(Some(c)) = contact
                    && c.dist < 0.0
                    && deepest.is_none_or(|(d, _, _)| -c.dist > d)
                {
                    deepest = Some((-c.dist, ai, oi));
                }
            }
        }
        let force = total.length();
        let depth = deepest.map_or(0.0, |d| d.0);
        self.over_force_s = if force > self.reflex.force_n { self.over_force_s + dt } else { 0.0 };
        let tripped = self.over_force_s >= self.reflex.hold_s - 1e-6 || depth > self.reflex.safety_depth_m;
        let (parts, obstacles, at_s) = (&self.arm_parts, &self.obstacles, self.time());
        let scooping = self.conditions.task == Task::Scooping;
        let colliders = &self.world.colliders;
        // The source bowl's floor lies on the table top: a part pressing on it inside the
        // bowl presses on the bowl, whichever of the two coplanar surfaces the solver chose.
        let named = |ai: usize, oi: usize| {
            let c = colliders[parts[ai].0].compute_aabb().center();
            let in_source = (c.x - SOURCE_BOWL.0).abs() < SOURCE_WIDTH / 2.0 && (c.y - SOURCE_BOWL.1).abs() < SOURCE_WIDTH / 2.0;
            if scooping && in_source && obstacles[oi].1 == "table" { "source bowl" } else { obstacles[oi].1 }
        };
        let contact = |(_, ai, oi): (f32, usize, usize)| Contact {
            part: parts[ai].1.clone(),
            obstacle: named(ai, oi),
            force_n: force,
            depth_m: depth,
            at_s,
        };
        let hit = (tripped && self.collision.is_none() && self.collision_stops)
            .then(|| if self.over_force_s > 0.0 { strongest.or(deepest) } else { deepest.or(strongest) }.map(contact))
            .flatten();
        let stronger = strongest.filter(|_| self.strongest.as_ref().is_none_or(|c| force > c.force_n)).map(contact);
        let deeper = deepest.filter(|_| self.deepest.as_ref().is_none_or(|c| depth > c.depth_m)).map(contact);
        if let Some(hit) = hit {
            self.collision = Some(hit);
            self.arm.brake(&mut self.world);
        }
        if stronger.is_some() {
            self.strongest = stronger;
        }
        if deeper.is_some() {
            self.deepest = deeper;
        }
    }

    /// The strongest contact force the table or a container put on the arm so far.
    pub fn strongest_contact(&self) -> Option<&Contact> {
        self.strongest.as_ref()
    }

    /// How far above the table top the arm's links (beside the base) and the tool's outer
    /// box (outside the source bowl) would be at joints `q`, metres (negative: into the
    /// table). For planners.
    pub fn table_clearance(&self, q: &Joints) -> f32 {
        let frames = kinematics::frames(q);
        let links = frames.iter().skip(1).map(|f| f.w_axis.z - LINK_RADIUS).fold(f32::INFINITY, f32::min);
        let tool = frames[DOF] * self.tool.in_flange;
        let half = self.tool.inner_width / 2.0 + WALL;
        let mut lowest = f32::INFINITY;
        for (x, y, z) in
            [(-1.0, -1.0, 0), (-1.0, 1.0, 0), (1.0, -1.0, 0), (1.0, 1.0, 0), (-1.0, -1.0, 1), (-1.0, 1.0, 1), (1.0, -1.0, 1), (1.0, 1.0, 1)]
        {
            let local = Vec3::new(x * half, y * half, if z == 0 { -WALL } else { self.tool.height });
            let p = tool.transform_point3(local);
            // Scraping the source bowl's floor is how scooping works, not a table contact.
            let in_source = self.conditions.task == Task::Scooping
                && (p.x - SOURCE_BOWL.0).abs() < SOURCE_WIDTH / 2.0
                && (p.y - SOURCE_BOWL.1).abs() < SOURCE_WIDTH / 2.0;
            if !in_source {
                lowest = lowest.min(p.z);
            }
        }
        links.min(lowest)
    }

    /// The deepest contact of the arm or tool with the table or a container so far.
    pub fn deepest_contact(&self) -> Option<&Contact> {
        self.deepest.as_ref()
    }

    /// Grams of material inside the target container.
    pub fn reward_g(&self) -> f32 {
        let inv = self.target_frame.inverse();
        let inside = self
            .particles
            .iter()
            .filter(|h| {
                let p = inv.transform_point3(self.world.bodies[**h].translation());
                inside_container(self.target.shape, self.target.inner_width, self.target.wall_height, p)
            })
            .count();
        inside as f32 * self.particle_mass_g
    }

    /// Grams of material inside the tool container.
    pub fn material_in_tool_g(&self) -> f32 {
        let inv = self.tool_pose().inverse();
        let inside = self
            .particles
            .iter()
            .filter(|h| {
                inside_container(
                    self.tool.shape,
                    self.tool.inner_width,
                    self.tool.height,
                    inv.transform_point3(self.world.bodies[**h].translation()),
                )
            })
            .count();
        inside as f32 * self.particle_mass_g
    }

    /// Grams of material in the scene.
    pub fn total_material_g(&self) -> f32 {
        self.particles.len() as f32 * self.particle_mass_g
    }

    /// Particles still whole: finite position and velocity, inside the room.
    pub fn sound_particles(&self) -> usize {
        self.particles
            .iter()
            .map(|h| &self.world.bodies[*h])
            .filter(|b| b.translation().is_finite() && b.linvel().is_finite() && b.translation().z > -1.2 && b.translation().z < 2.0)
            .count()
    }

    /// A fault drill: makes one particle's state NaN, as a corrupted physics state would.
    /// Scales the friction of every collider in the scene: a drifted cell (a worn gripper, a
    /// dusty table) for fault drills and the tests that must catch one. Its physics
    /// fingerprint, computed from the simulator's own probe scenes, does not change: like a
    /// real cell's drift, only its results show it.
    pub fn scale_friction(&mut self, factor: f32) {
        for (_, c) in self.world.colliders.iter_mut() {
            c.set_friction(c.friction() * factor);
        }
    }

    pub fn inject_nan(&mut self) {
        if let Some(h) = self.particles.first() {
            self.world.bodies[*h].set_translation(Vec3::splat(f32::NAN), true);
        }
    }

    pub fn particle_count(&self) -> usize {
        self.particles.len()
    }

    /// Grams the task counts as a success.
    pub fn success_threshold_g(&self) -> f32 {
        success_threshold_g(self.conditions.task)
    }

    /// Particles below the table top within its footprint: they tunnelled through it.
    pub fn lost_particles(&self) -> usize {
        self.particles
            .iter()
            .map(|h| self.world.bodies[*h].translation())
            .filter(|p| p.z < -0.03 && (p.x - TABLE_CENTRE_X).abs() < TABLE_HALF && p.y.abs() < TABLE_HALF)
            .count()
    }

    /// The physics sanity check: every particle finite, in the room, not flying off, and
    /// almost none lost through the table.
    pub fn physics_sane(&self) -> bool {
        self.physics_problem().is_none()
    }

    /// What is wrong with the physics state, if anything (for fault reports).
    pub fn physics_problem(&self) -> Option<String> {
        for h in &self.particles {
            let b = &self.world.bodies[*h];
            let (p, v) = (b.translation(), b.linvel());
            if !(p.is_finite() && v.is_finite()) {
                return Some("a particle's state is not finite".into());
            }
            if p.z <= -1.2 || p.z >= 2.0 {
                return Some(format!("a particle left the room (z = {:.2} m)", p.z));
            }
            if v.length() >= 20.0 {
                return Some(format!("a particle moves at {:.1} m/s", v.length()));
            }
        }
        let lost = self.lost_particles();
        (lost * 20 > self.particles.len()).then(|| format!("{lost} of {} particles fell through the table", self.particles.len()))
    }

    /// A fingerprint of the whole dynamic state (positions and velocities, bit for bit).
    pub fn state_digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |x: f32| {
            h ^= u64::from(x.to_bits());
            h = h.wrapping_mul(0x0100_0000_01b3);
        };
        for q in self.q {
            eat(q);
        }
        for v in self.arm.velocities(&self.world) {
            eat(v);
        }
        for handle in &self.particles {
            let b = &self.world.bodies[*handle];
            let (p, v) = (b.translation(), b.linvel());
            for x in [p.x, p.y, p.z, v.x, v.y, v.z] {
                eat(x);
            }
        }
        h
    }
}

/// Reward (grams in the target) above which a trial counts as a success.
pub fn success_threshold_g(task: Task) -> f32 {
    task.success_threshold_g()
}

/// Joint targets that drive the tool down through the table in front of the robot, as the
/// `dive.onnx` test policy (`tests/fixtures/policies/make_fixtures.py`) commands them.
#[cfg(test)]
pub(crate) const DIVE: Joints = [0.0, 1.0, 0.0, -2.5, 0.0, 3.5, 0.785];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conditions::Location;

    #[test]
    fn material_settles_in_its_container_and_nothing_scores_without_motion() {
        for task in Task::ALL {
            let c = Conditions::new(task, "white-square-bowl", "beans", Location::FrontCentre, 1);
            let mut sim = Sim::new(&c).unwrap();
            assert!(sim.particle_count() >= 100);
            let hold = Action { joints: sim.joints(), gripper: 1.0 };
            for _ in 0..30 {
                sim.step(&hold);
            }
            assert!(sim.physics_sane());
            assert_eq!(sim.reward_g(), 0.0, "{task}: nothing in the target without motion");
        }
    }

    #[test]
    fn motion_respects_velocity_and_joint_limits() {
        let c = Conditions::new(Task::Pouring, "white-square-bowl", "rice", Location::BackLeft, 2);
        let mut sim = Sim::new(&c).unwrap();
        let before = sim.joints();
        let wild = Action { joints: [10.0, -10.0, f32::NAN, 10.0, -10.0, 10.0, f32::INFINITY], gripper: f32::NAN };
        sim.step(&wild);
        let after = sim.joints();
        // The controller's target moves within the limits; the arm follows it closely.
        let target = sim.arm.setpoint();
        for i in 0..DOF {
            let moved = (target[i] - before[i]).abs();
            assert!(moved <= kinematics::MAX_VELOCITY[i] / CONTROL_HZ + 1e-5, "joint {i}'s target moved {moved}");
            assert!((after[i] - before[i]).abs() <= kinematics::MAX_VELOCITY[i] / CONTROL_HZ * 1.1, "joint {i}");
            assert!(target[i] >= kinematics::LOWER[i] && target[i] <= kinematics::UPPER[i]);
        }
        assert_eq!(target[2], before[2], "NaN targets hold the target");
        assert_eq!(sim.gripper(), 1.0);
    }

    #[test]
    fn the_source_bowl_holds_the_same_volume_of_every_material() {
        for (material, grains) in [("beans", 360), ("lentils", 479), ("rice", 657), ("pasta", 218)] {
            let sim = Sim::new(&Conditions::new(Task::Scooping, "white-square-bowl", material, Location::FrontLeft, 1)).unwrap();
            assert_eq!(sim.particle_count(), grains, "{material}");
        }
    }

    #[test]
    fn the_reflex_threshold_decides_what_is_a_collision() {
        // The expert presses the scoop on the source bowl's floor with 5 to 6 N: under the
        // default reflex, a collision for one set at 3 N.
        let c = Conditions::new(Task::Scooping, "white-square-bowl", "beans", Location::FrontLeft, 11);
        let mut gentle = Sim::new(&c).unwrap();
        gentle.set_reflex(Reflex { force_n: 3.0, ..Reflex::default() });
        let reward = crate::expert::run_episode(&mut gentle);
        let hit = gentle.collision().expect("a 3 N reflex trips on the scrape").clone();
        assert_eq!((hit.part.as_str(), hit.obstacle), ("tool", "source bowl"), "{hit}");
        assert!(hit.force_n > 3.0 && hit.force_n < Reflex::default().force_n, "{hit}");
        let mut default = Sim::new(&c).unwrap();
        assert!(crate::expert::run_episode(&mut default) > reward && default.collision().is_none());
    }

    #[test]
    fn driving_into_the_table_is_a_collision_that_stops_the_arm_there() {
        for task in Task::ALL {
            let c = Conditions::new(task, "white-square-bowl", "beans", Location::BackRight, 3);
            let mut sim = Sim::new(&c).unwrap();
            let dive = Action { joints: DIVE, gripper: 1.0 };
            let mut steps = 0;
            while sim.collision().is_none() {
                sim.step(&dive);
                steps += 1;
                assert!(steps < 90, "{task}: no collision after 3 s");
            }
            let hit = sim.collision().unwrap().clone();
            // The force reflex caught it: past the threshold, before it went far in.
            assert!(hit.force_n > Reflex::default().force_n && hit.depth_m < Reflex::default().safety_depth_m, "{task}: {hit}");
            // Down through the target bowl or beside it into the table.
            assert!(["table", "target"].contains(&hit.obstacle), "{task}: {hit}");
            assert!(hit.to_string().contains(&format!("hit the {} with", hit.obstacle)), "{hit}");
            // Stopped: it comes to rest within a centimetre or two of where it hit, and stays
            // there, whatever is commanded.
            let at_hit = kinematics::flange(&sim.joints()).w_axis.truncate();
            for _ in 0..15 {
                sim.step(&dive);
            }
            let rest = sim.joints();
            let drift = (kinematics::flange(&rest).w_axis.truncate() - at_hit).length();
            assert!(drift < 0.02, "{task}: the flange moved {:.1} mm after the stop", drift * 1e3);
            sim.step(&dive);
            let moved = sim.joints().iter().zip(rest).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(moved < 1e-3, "{task}: still moving {moved} rad per step after the stop");
            assert!(sim.physics_sane());
        }
    }
}
