//! The dynamic arm: the Panda's links as dynamic bodies on a rapier multibody (reduced
//! coordinates, so the chain never drifts apart), each revolute joint driven towards its
//! commanded target by a joint-space impedance controller with the Panda's torque limits.
//!
//! The controller is what a real Panda runs under joint impedance control: a spring and a
//! damper per joint towards the interpolated target, with the target's velocity fed forward,
//! and gravity compensated (the links are not pulled by gravity: a real controller cancels
//! their weight with a model, so only contacts and what the tool carries load the joints). A
//! contact therefore produces force, and the arm yields: it presses on the bowl and slides
//! along it instead of going through it. The springs are the solver's implicit joint motors,
//! stable at any stiffness.

use rapier3d::glamx::glam::{Mat4, Vec3};
use rapier3d::prelude::*;

use crate::kinematics::{self, DOF, Joints};

/// Link masses (kg), links 1 to 7, from Franka's robot description (`franka_description`);
/// link 7 carries the hand's 0.73 kg too.
pub const LINK_MASS_KG: [f32; DOF] = [4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74 + 0.73];
/// The tool's mass (scoop or cup), kg.
pub const TOOL_MASS_KG: f32 = 0.25;
/// Joint torque limits (N·m), Franka's datasheet.
pub const MAX_TORQUE_NM: [f32; DOF] = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0];
/// Joint stiffness (N·m/rad) and damping (N·m·s/rad) of the impedance controller: libfranka's
/// `joint_impedance_control` example's gains. With the target's velocity fed forward and
/// gravity compensated, free motion follows the commands to a few milliradians; in contact the
/// arm is as compliant as a Panda under those gains (about 1 N per millimetre at the tool).
pub const STIFFNESS: [f32; DOF] = [600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0];
pub const DAMPING: [f32; DOF] = [50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0];
/// Viscous joint friction (N·m·s/rad): what stops an arm that is told, step after step, to be
/// where it is (its targets then carry its own velocity, and the controller resists nothing).
const FRICTION: [f32; DOF] = [1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5];
/// Reflected rotor inertia per joint (kg·m²): the gearboxes' share of each joint's inertia,
/// which keeps the light distal links from being flung by a contact.
const ARMATURE: [f32; DOF] = [0.3, 0.3, 0.3, 0.3, 0.1, 0.1, 0.1];

/// The arm in the world: its bodies (base, links 1 to 7) and joints.
pub struct Arm {
    /// Index 0 is the base (fixed), 1..=7 the moving links; link 7 carries the tool.
    bodies: Vec<RigidBodyHandle>,
    joints: Vec<MultibodyJointHandle>,
    /// Each joint's link in the multibody, and its index among the generalised coordinates.
    links: [(usize, usize); DOF],
    /// The commanded target the controller tracks, per joint (what it was told last).
    setpoint: Joints,
    /// Held by the brakes after a collision reflex: commands are ignored.
    braked: bool,
}

/// Frame of joint `i`'s axis (z) in the previous link's frame: the Craig DH transform before
/// the joint's rotation.
fn axis_in_parent(i: usize) -> Mat4 {
    let (a, _, alpha) = kinematics::DH[i];
    Mat4::from_rotation_x(alpha) * Mat4::from_translation(Vec3::new(a, 0.0, 0.0))
}

fn pose_of(m: Mat4) -> Pose {
    let (_, r, t) = m.to_scale_rotation_translation();
    Pose::from_parts(t, r.normalize())
}

impl Arm {
    /// Builds the arm at joints `q`. `link_collider(i, local_end)` makes link `i`'s collider
    /// (a segment from its origin to `local_end`, in its frame); `tool` are the tool's parts in
    /// link 7's frame. Returns the arm and, per collider made, its handle and link index.
    pub fn build(
        world: &mut PhysicsWorld,
        q: &Joints,
        link_collider: impl Fn(usize, Vec3) -> Option<ColliderBuilder>,
        tool: Vec<ColliderBuilder>,
    ) -> (Arm, Vec<(ColliderHandle, usize)>) {
        let frames = kinematics::frames(q);
        let mut bodies = Vec::with_capacity(DOF + 1);
        let mut colliders = Vec::new();
        let mut prev = Mat4::IDENTITY;
        for (i, frame) in frames.iter().enumerate() {
            let body = if i == 0 {
                RigidBodyBuilder::fixed().pose(pose_of(prev))
            } else {
                let m = LINK_MASS_KG[i - 1];
                let end = prev.inverse().transform_point3(frame.w_axis.truncate());
                // A rod of the link's mass along its segment (a point mass near the joint for
                // the links that have none).
                let len = end.length().max(0.05);
                let inertia = m * (len * len / 12.0 + 0.05 * 0.05 / 4.0);
                let props = MassProperties::new(end * 0.5, m, Vec3::splat(inertia));
                RigidBodyBuilder::dynamic().pose(pose_of(prev)).gravity_scale(0.0).additional_mass_properties(props)
            };
            let handle = world.insert_body(body);
            let local_end = prev.inverse().transform_point3(frame.w_axis.truncate());
            if let Some(c) = link_collider(i, local_end) {
                colliders.push((world.insert_collider(c.density(0.0), Some(handle)), i));
            }
            bodies.push(handle);
            prev = *frame;
        }
        let last = bodies[DOF];
        let tool_props = MassProperties::new(Vec3::new(0.0, 0.0, 0.15), TOOL_MASS_KG, Vec3::splat(TOOL_MASS_KG * 0.003));
        world.bodies[last].set_additional_mass_properties(
            MassProperties::new(Vec3::ZERO, LINK_MASS_KG[DOF - 1], Vec3::splat(LINK_MASS_KG[DOF - 1] * 0.002)) + tool_props,
            true,
        );
        for c in tool {
            colliders.push((world.insert_collider(c.density(0.0), Some(last)), DOF + 1));
        }
        let mut joints = Vec::with_capacity(DOF);
        for i in 0..DOF {
            let (_, d, _) = kinematics::DH[i];
            // A revolute joint about z: every axis locked but the rotation about z.
            let mut joint = GenericJointBuilder::new(JointAxesMask::LIN_AXES | JointAxesMask::ANG_X | JointAxesMask::ANG_Y)
                .local_frame1(pose_of(axis_in_parent(i)))
                .local_frame2(pose_of(Mat4::from_translation(Vec3::new(0.0, 0.0, -d))))
                .motor_model(JointAxis::AngZ, MotorModel::ForceBased)
                .motor_max_force(JointAxis::AngZ, MAX_TORQUE_NM[i])
                .build();
            joint.set_motor(JointAxis::AngZ, q[i], 0.0, STIFFNESS[i], DAMPING[i]);
            joint.set_contacts_enabled(false);
            let h = world.insert_multibody_joint(bodies[i], bodies[i + 1], joint).expect("a chain, not a loop");
            joints.push(h);
        }
        let links = std::array::from_fn(|i| {
            let (mb, link) = world.multibody_joints.get(joints[i]).expect("the arm");
            (link, mb.link(link).expect("its link").assembly_id())
        });
        let arm = Arm { bodies, joints, links, setpoint: *q, braked: false };
        // The multibody starts at zero joint angles: move it to `q`.
        {
            let (mb, _) = world.multibody_joints.get_mut(arm.joints[0]).expect("the arm");
            mb.set_self_contacts_enabled(false);
            let mut disp = vec![0.0; mb.ndofs()];
            for (i, (_, dof)) in arm.links.iter().enumerate() {
                disp[*dof] = q[i];
                mb.armature_mut()[*dof] = ARMATURE[i];
                mb.damping_mut()[*dof] = FRICTION[i];
            }
            mb.apply_displacements(&disp);
            mb.forward_kinematics(&world.bodies, false);
            mb.update_rigid_bodies(&mut world.bodies, false);
        }
        (arm, colliders)
    }

    /// The measured joint angles.
    pub fn joints(&self, world: &PhysicsWorld) -> Joints {
        let (mb, _) = world.multibody_joints.get(self.joints[0]).expect("the arm");
        std::array::from_fn(|i| mb.link(self.links[i].0).expect("its link").joint().coords()[5])
    }

    /// The measured joint velocities.
    pub fn velocities(&self, world: &PhysicsWorld) -> Joints {
        let (mb, _) = world.multibody_joints.get(self.joints[0]).expect("the arm");
        let v = mb.generalized_velocity();
        // Sized by the first physics step.
        std::array::from_fn(|i| v.get(self.links[i].1).copied().unwrap_or(0.0))
    }

    pub fn setpoint(&self) -> Joints {
        self.setpoint
    }

    /// Tells the controller to track `target`, moving at `velocity` (fed forward), until the
    /// next call. Ignored while braked.
    pub fn command(&mut self, world: &mut PhysicsWorld, target: &Joints, velocity: &Joints) {
        if self.braked {
            return;
        }
        self.setpoint = *target;
        for (i, h) in self.joints.iter().enumerate() {
            if let Some((mb, link)) = world.multibody_joints.get_mut(*h) {
                let joint = &mut mb.link_mut(link).expect("its link").joint.data;
                joint.set_motor(JointAxis::AngZ, target[i], velocity[i], STIFFNESS[i], DAMPING[i]);
            }
        }
        world.wake_up(self.bodies[DOF], true);
    }

    /// The collision reflex: the brakes hold every joint where it stands (its controller's
    /// target frozen there, at rest), and commands are ignored until [`Arm::release`].
    pub fn brake(&mut self, world: &mut PhysicsWorld) {
        let q = self.joints(world);
        self.command(world, &q, &[0.0; DOF]);
        self.braked = true;
    }

    /// Releases the brakes (an operator's recovery move); the arm follows commands again.
    pub fn release(&mut self) {
        self.braked = false;
    }
}
