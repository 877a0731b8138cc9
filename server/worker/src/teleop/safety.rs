//! The safety filter every teleop command passes on the worker, whoever sent it (SPEC §5):
//! deadman, watchdog, speed limits, the workspace box, a per-step end-effector limit, joint
//! position and velocity limits, and re-arming after a stop or a collision.
//!
//! It maps an end-effector velocity to joint targets with the arm's inverse kinematics and
//! answers, once per control step, what the arm does: follow, or hold where it is.

use std::time::{Duration, Instant};

use portal_protocol::teleop::{HoldReason, Limits, OperatorCommand};
use portal_sim::glam::{Mat4, Quat, Vec3};
use portal_sim::kinematics::{self, DOF, Joints};

use crate::robot::Action;

/// Joint targets stay this far inside the joint limits (rad).
const JOINT_MARGIN_RAD: f32 = 0.02;
/// A joint moves at most this share of its velocity limit under teleop.
const VELOCITY_SHARE: f32 = 0.5;
/// IK that cannot get the flange within this of the requested pose refuses the step.
const MAX_IK_ERROR_M: f32 = 0.004;

/// A command as the worker received it.
#[derive(Debug, Clone, Copy)]
pub struct Received {
    pub command: OperatorCommand,
    pub at: Instant,
}

impl Received {
    /// Puts `command`, arrived `at`, in the newest-command slot if its sequence number is
    /// strictly newer: an older one never replaces a newer one, and a repeated one (a resend,
    /// a replay) never refreshes the arrival time the watchdog counts from, so it cannot keep
    /// the arm moving past the watchdog. `true` when it was kept.
    pub fn keep_newer(slot: &mut Option<Received>, command: OperatorCommand, at: Instant) -> bool {
        let newer = slot.is_none_or(|l| l.command.seq < command.seq);
        if newer {
            *slot = Some(Received { command, at });
        }
        newer
    }
}

/// What the arm does this step.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub action: Action,
    /// `None` when the arm follows the command.
    pub holding: Option<HoldReason>,
    /// What was limited, e.g. `speed`, `workspace`, `joint velocity`.
    pub clamped: Vec<String>,
}

pub struct SafetyFilter {
    limits: Limits,
    period: Duration,
    /// After a stop or a collision, nothing moves until the deadman is seen released.
    disarmed: Option<HoldReason>,
    last_seq: Option<u64>,
    /// What the arm was last told to go to: where a hold keeps it.
    target: Option<Joints>,
}

impl SafetyFilter {
    pub fn new(limits: Limits, control_hz: f32) -> Self {
        SafetyFilter { limits, period: Duration::from_secs_f32(1.0 / control_hz), disarmed: None, last_seq: None, target: None }
    }

    /// The stop button, an e-stop or the cell's collision stop.
    pub fn disarm(&mut self, why: HoldReason) {
        self.disarmed = Some(why);
        // Held where it stopped, not at the target that may have driven it into something.
        self.target = None;
    }

    pub fn is_disarmed(&self) -> bool {
        self.disarmed.is_some()
    }

    /// A command is used only if it is still fresh at the end of the step it drives, so the
    /// arm is still no later than the watchdog after the last fresh command.
    fn fresh(&self, now: Instant, r: &Received) -> bool {
        now.saturating_duration_since(r.at) + self.period <= Duration::from_millis(self.limits.watchdog_ms)
    }

    /// Decides one control step from the arm's measured `joints` and `gripper` and the latest
    /// command. Holding keeps the last target (the measured position when there is none): an
    /// arm under impedance control told each step to be where it is measured coasts, since
    /// nothing then resists its motion. `re_armed` is set when this call cleared a stop (the
    /// cell must then accept motion again).
    pub fn decide(&mut self, now: Instant, latest: Option<&Received>, joints: &Joints, gripper: f32) -> (Decision, bool) {
        let (decision, re_armed) = self.decide_from(now, latest, joints, gripper);
        self.target = Some(decision.action.joints);
        (decision, re_armed)
    }

    fn decide_from(&mut self, now: Instant, latest: Option<&Received>, joints: &Joints, gripper: f32) -> (Decision, bool) {
        let held = self.target.unwrap_or(*joints);
        let hold = |why| Decision { action: Action { joints: held, gripper }, holding: Some(why), clamped: Vec::new() };
        let Some(r) = latest else { return (hold(HoldReason::Watchdog), false) };
        let c = &r.command;
        if !c.is_finite() {
            return (hold(HoldReason::Refused), false);
        }
        if let Some(why) = self.disarmed {
            if c.deadman {
                return (hold(why), false);
            }
            self.disarmed = None;
            return (hold(HoldReason::Deadman), true);
        }
        // A command older than one already applied is stale, whatever its arrival time.
        let current = self.fresh(now, r) && self.last_seq.is_none_or(|s| c.seq >= s);
        if !c.deadman {
            // The deadman guards the arm's motion; opening or closing the gripper in place
            // follows a current command without it (never while stopped, above).
            let mut d = hold(HoldReason::Deadman);
            if current {
                d.action.gripper = c.gripper.clamp(0.0, 1.0);
            }
            return (d, false);
        }
        if !current {
            return (hold(HoldReason::Watchdog), false);
        }
        self.last_seq = Some(c.seq);
        let mut clamped = Vec::new();
        let gripper_target = c.gripper.clamp(0.0, 1.0);
        let dt = self.period.as_secs_f32();
        let mut v = Vec3::from_array(c.linear);
        if v.length() > self.limits.max_linear_m_s {
            v = v.normalize() * self.limits.max_linear_m_s;
            clamped.push("speed".to_owned());
        }
        let mut w = Vec3::from_array(c.angular);
        if w.length() > self.limits.max_angular_rad_s {
            w = w.normalize() * self.limits.max_angular_rad_s;
            clamped.push("turn rate".to_owned());
        }
        if v.length() < 1e-6 && w.length() < 1e-6 {
            return (Decision { action: Action { joints: held, gripper: gripper_target }, holding: None, clamped }, false);
        }
        let (_, rot, pos) = kinematics::flange(joints).to_scale_rotation_translation();
        let (lo, hi) = (Vec3::from_array(self.limits.workspace_min), Vec3::from_array(self.limits.workspace_max));
        let wanted = pos + v * dt;
        let boxed = wanted.clamp(lo, hi);
        if boxed != wanted {
            clamped.push("workspace".to_owned());
        }
        let mut step = boxed - pos;
        if step.length() > self.limits.max_step_m {
            step = step.normalize() * self.limits.max_step_m;
            clamped.push("step".to_owned());
        }
        let turn = if w.length() > 0.0 { Quat::from_scaled_axis(w * dt) } else { Quat::IDENTITY };
        let target = Mat4::from_rotation_translation((turn * rot).normalize(), pos + step);
        let (q, err) = kinematics::solve_ik(joints, target, Mat4::IDENTITY, 12);
        if err > MAX_IK_ERROR_M + step.length() * 0.5 {
            let mut d = hold(HoldReason::Refused);
            d.clamped.push("unreachable".to_owned());
            return (d, false);
        }
        let q = limit_joint_step(joints, &q, dt, &mut clamped);
        clamped.dedup();
        (Decision { action: Action { joints: q, gripper: gripper_target }, holding: None, clamped }, false)
    }

    /// A policy's step of an assisted take, through the same limits as the operator's: it
    /// drives only while the operator's console is there (a fresh, valid command with the
    /// deadman released, else the arm holds as at the watchdog) and the filter is armed, and
    /// its joint target is kept to [`limit_target`]. The operator holding the deadman is the
    /// caller's to route to [`SafetyFilter::decide`] instead.
    pub fn follow(&mut self, now: Instant, latest: Option<&Received>, action: &Action, joints: &Joints, gripper: f32) -> Decision {
        let held = self.target.unwrap_or(*joints);
        let hold = |why| Decision { action: Action { joints: held, gripper }, holding: Some(why), clamped: Vec::new() };
        let decision = match (self.disarmed, latest) {
            (Some(why), _) => hold(why),
            (None, None) => hold(HoldReason::Watchdog),
            (None, Some(r)) if !r.command.is_finite() => hold(HoldReason::Refused),
            (None, Some(r)) if !self.fresh(now, r) => hold(HoldReason::Watchdog),
            (None, Some(_)) if !(action.joints.iter().all(|q| q.is_finite()) && action.gripper.is_finite()) => hold(HoldReason::Refused),
            (None, Some(_)) => {
                let (q, clamped) = limit_target(&self.limits, joints, &action.joints, self.period.as_secs_f32());
                Decision { action: Action { joints: q, gripper: action.gripper.clamp(0.0, 1.0) }, holding: None, clamped }
            }
        };
        self.target = Some(decision.action.joints);
        decision
    }
}

/// Scales the whole step from `joints` to `q` so no joint exceeds its share of the velocity
/// limit in `dt` (the flange keeps its direction, only slower), and keeps every joint inside
/// its limits with a margin (never pushing one that is already outside further out).
fn limit_joint_step(joints: &Joints, q: &Joints, dt: f32, clamped: &mut Vec<String>) -> Joints {
    let mut scale = 1.0f32;
    for i in 0..DOF {
        let max = kinematics::MAX_VELOCITY[i] * VELOCITY_SHARE * dt;
        let d = (q[i] - joints[i]).abs();
        if d > max {
            scale = scale.min(max / d);
        }
    }
    if scale < 1.0 {
        clamped.push("joint velocity".to_owned());
    }
    let mut out = *q;
    for i in 0..DOF {
        let lo = kinematics::LOWER[i] + JOINT_MARGIN_RAD;
        let hi = kinematics::UPPER[i] - JOINT_MARGIN_RAD;
        let goal = joints[i] + (q[i] - joints[i]) * scale;
        out[i] = goal.clamp(lo.min(joints[i]), hi.max(joints[i]));
        if out[i] != goal {
            clamped.push("joint limit".to_owned());
        }
    }
    out
}

/// How far `p` is outside the box (0 inside).
fn outside(limits: &Limits, p: Vec3) -> f32 {
    let (lo, hi) = (Vec3::from_array(limits.workspace_min), Vec3::from_array(limits.workspace_max));
    (p - p.clamp(lo, hi)).length()
}

/// The limits a policy's joint target gets (on a real cell, and in a policy-assisted take), the
/// same as an operator's command: each joint within its share of the velocity limit and inside
/// its limits, the flange at most `max_step_m` per step and no faster than `max_linear_m_s`,
/// turning no faster than `max_angular_rad_s`, and never leaving the workspace box (a flange
/// already outside may only come back). The whole joint step is scaled, so the flange keeps
/// its direction. Returns the target kept and what was limited.
pub fn limit_target(limits: &Limits, joints: &Joints, target: &Joints, dt: f32) -> (Joints, Vec<String>) {
    let mut clamped = Vec::new();
    let mut q = limit_joint_step(joints, target, dt, &mut clamped);
    let pose = |q: &Joints| {
        let (_, rot, pos) = kinematics::flange(q).to_scale_rotation_translation();
        (rot, pos)
    };
    let ((r0, from), (r1, to)) = (pose(joints), pose(&q));
    let (step, turn) = ((to - from).length(), r0.angle_between(r1));
    let (max_step, max_turn) = (limits.max_step_m.min(limits.max_linear_m_s * dt), limits.max_angular_rad_s * dt);
    let mut scale = 1.0f32;
    if step > max_step {
        scale = scale.min(max_step / step);
        clamped.push("step".to_owned());
    }
    if turn > max_turn {
        scale = scale.min(max_turn / turn);
        clamped.push("turn rate".to_owned());
    }
    if scale < 1.0 {
        for i in 0..DOF {
            q[i] = joints[i] + (q[i] - joints[i]) * scale;
        }
    }
    if outside(limits, pose(&q).1) > outside(limits, from).max(0.0) + 1e-4 {
        clamped.push("workspace".to_owned());
        q = *joints;
    }
    clamped.dedup();
    (q, clamped)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_policy_target_on_a_real_cell_keeps_the_operators_limits() {
        use super::*;
        let home = kinematics::HOME;
        let dt = 1.0 / 30.0;
        // A small move passes as it is.
        let mut near = home;
        near[0] += 0.01;
        assert_eq!(limit_target(&Limits::PANDA, &home, &near, dt), (near, Vec::new()));
        // A leap is slowed to the joints' share of their speed, and the flange to 1 cm a step.
        let mut far = home;
        far[0] += 1.0;
        let (q, clamped) = limit_target(&Limits::PANDA, &home, &far, dt);
        assert!(clamped.contains(&"joint velocity".to_owned()), "{clamped:?}");
        let moved = (kinematics::flange(&q).w_axis - kinematics::flange(&home).w_axis).truncate().length();
        assert!(moved <= Limits::PANDA.max_step_m + 1e-4, "{moved}");
        // So is the flange's speed (0.25 m/s is under 1 cm at 30 Hz) and its turn (1 rad/s).
        assert!(moved <= Limits::PANDA.max_linear_m_s * dt + 1e-4, "{moved}");
        let mut wrist = home;
        wrist[6] += 0.2;
        let (q, clamped) = limit_target(&Limits::PANDA, &home, &wrist, dt);
        let rot = |q: &Joints| kinematics::flange(q).to_scale_rotation_translation().1;
        let turned = rot(&home).angle_between(rot(&q));
        assert!(clamped.contains(&"turn rate".to_owned()) && turned <= Limits::PANDA.max_angular_rad_s * dt + 1e-3, "{turned} {clamped:?}");
        // A target that takes the flange out of the box is held.
        let mut low = Limits::PANDA;
        low.workspace_max[2] = kinematics::flange(&home).w_axis.z + 0.001;
        let up = [(1, -0.02), (1, 0.02), (3, 0.02), (3, -0.02)]
            .into_iter()
            .map(|(j, d)| {
                let mut q = home;
                q[j] += d;
                q
            })
            .find(|q| kinematics::flange(q).w_axis.z > low.workspace_max[2])
            .expect("some joint raises the flange");
        let (q, clamped) = limit_target(&low, &home, &up, dt);
        assert_eq!((q, clamped.contains(&"workspace".to_owned())), (home, true), "{clamped:?}");
    }

    #[test]
    fn a_policy_drives_only_while_the_operators_console_is_there_and_within_the_same_limits() {
        use super::*;
        let home = kinematics::HOME;
        let mut f = SafetyFilter::new(Limits::PANDA, 30.0);
        let t0 = Instant::now();
        let idle = |seq| Received {
            command: OperatorCommand { seq, sent_ms: 0.0, linear: [0.0; 3], angular: [0.0; 3], gripper: 0.0, deadman: false, rtt_ms: None },
            at: t0,
        };
        let mut near = home;
        near[0] += 0.01;
        let policy = Action { joints: near, gripper: 1.0 };
        // No console, or one gone quiet past the watchdog: the arm holds where it was.
        assert_eq!(f.follow(t0, None, &policy, &home, 0.0).holding, Some(HoldReason::Watchdog));
        let late = t0 + Duration::from_millis(Limits::PANDA.watchdog_ms);
        assert_eq!(f.follow(late, Some(&idle(1)), &policy, &home, 0.0).holding, Some(HoldReason::Watchdog));
        // With it there the policy's target is followed, gripper and all.
        let d = f.follow(t0, Some(&idle(2)), &policy, &home, 0.0);
        assert_eq!((d.holding, d.action), (None, policy));
        // A leap is limited as the operator's would be; a target that is not a number is refused.
        let mut far = home;
        far[1] += 1.0;
        let d = f.follow(t0, Some(&idle(3)), &Action { joints: far, gripper: 0.0 }, &home, 0.0);
        assert!(d.holding.is_none() && d.clamped.contains(&"joint velocity".to_owned()) && d.action.joints != far, "{d:?}");
        let mut nan = home;
        nan[2] = f32::NAN;
        assert_eq!(f.follow(t0, Some(&idle(4)), &Action { joints: nan, gripper: 0.0 }, &home, 0.0).holding, Some(HoldReason::Refused));
        // After a stop nothing the policy says moves the arm.
        f.disarm(HoldReason::Stopped);
        let d = f.follow(t0, Some(&idle(5)), &policy, &home, 0.0);
        assert_eq!((d.holding, d.action.joints), (Some(HoldReason::Stopped), home));
    }

    #[test]
    fn only_a_strictly_newer_sequence_number_refreshes_the_command() {
        use super::*;
        let c = |seq| OperatorCommand {
            seq,
            sent_ms: 0.0,
            linear: [0.1, 0.0, 0.0],
            angular: [0.0; 3],
            gripper: 0.0,
            deadman: true,
            rtt_ms: None,
        };
        let t0 = Instant::now();
        let mut slot = None;
        assert!(Received::keep_newer(&mut slot, c(5), t0));
        let later = t0 + Duration::from_millis(200);
        assert!(!Received::keep_newer(&mut slot, c(5), later), "a repeat is not kept");
        assert_eq!(slot.unwrap().at, t0, "and does not refresh the watchdog");
        assert!(!Received::keep_newer(&mut slot, c(4), later));
        assert!(Received::keep_newer(&mut slot, c(6), later));
        assert_eq!((slot.unwrap().command.seq, slot.unwrap().at), (6, later));
        // The repeated command is therefore stale once its first arrival is: the arm holds.
        let mut filter = SafetyFilter::new(Limits::PANDA, 30.0);
        let mut slot = None;
        Received::keep_newer(&mut slot, c(9), t0);
        Received::keep_newer(&mut slot, c(9), later);
        let home = portal_sim::kinematics::HOME;
        let (d, _) = filter.decide(later, slot.as_ref(), &home, 0.0);
        assert_eq!(d.holding, Some(HoldReason::Watchdog));
    }

    use super::*;

    fn cmd(seq: u64, linear: [f32; 3], deadman: bool) -> Received {
        Received {
            command: OperatorCommand { seq, sent_ms: 0.0, linear, angular: [0.0; 3], gripper: 0.0, deadman, rtt_ms: None },
            at: Instant::now(),
        }
    }

    fn flange_pos(q: &Joints) -> Vec3 {
        kinematics::flange(q).to_scale_rotation_translation().2
    }

    fn filter() -> SafetyFilter {
        SafetyFilter::new(Limits::PANDA, 30.0)
    }

    #[test]
    fn a_command_moves_the_flange_its_way_and_only_with_the_deadman() {
        let mut f = filter();
        let q = kinematics::HOME;
        let (d, _) = f.decide(Instant::now(), Some(&cmd(1, [0.1, 0.0, 0.0], true)), &q, 0.0);
        assert_eq!(d.holding, None);
        let moved = flange_pos(&d.action.joints) - flange_pos(&q);
        assert!((moved.x - 0.1 / 30.0).abs() < 5e-4 && moved.y.abs() < 5e-4 && moved.z.abs() < 5e-4, "{moved}");
        // Held at the target it was just given (the arm, measured at `q`, is on its way there).
        let target = d.action.joints;
        let (d, _) = f.decide(Instant::now(), Some(&cmd(2, [0.1, 0.0, 0.0], false)), &q, 0.0);
        assert_eq!((d.holding, d.action.joints), (Some(HoldReason::Deadman), target));
    }

    #[test]
    fn stale_missing_refused_and_out_of_order_commands_hold() {
        let mut f = filter();
        let q = kinematics::HOME;
        assert_eq!(f.decide(Instant::now(), None, &q, 0.0).0.holding, Some(HoldReason::Watchdog));
        let old = cmd(1, [0.1, 0.0, 0.0], true);
        // Fresh until 100 ms minus one step have passed, then held.
        assert_eq!(f.decide(old.at + Duration::from_millis(60), Some(&old), &q, 0.0).0.holding, None);
        assert_eq!(f.decide(old.at + Duration::from_millis(70), Some(&old), &q, 0.0).0.holding, Some(HoldReason::Watchdog));
        let mut nan = cmd(5, [0.1, 0.0, 0.0], true);
        nan.command.linear[1] = f32::INFINITY;
        assert_eq!(f.decide(Instant::now(), Some(&nan), &q, 0.0).0.holding, Some(HoldReason::Refused));
        let mut f = filter();
        f.decide(Instant::now(), Some(&cmd(9, [0.1, 0.0, 0.0], true)), &q, 0.0);
        assert_eq!(f.decide(Instant::now(), Some(&cmd(3, [0.1, 0.0, 0.0], true)), &q, 0.0).0.holding, Some(HoldReason::Watchdog));
    }

    #[test]
    fn huge_commands_are_clamped_to_the_limits_and_the_box() {
        let mut f = filter();
        let mut q = kinematics::HOME;
        let (d, _) = f.decide(Instant::now(), Some(&cmd(1, [1e6, -1e6, 1e6], true)), &q, 0.0);
        let step = (flange_pos(&d.action.joints) - flange_pos(&q)).length();
        assert!(step <= Limits::PANDA.max_step_m + 1e-3, "{step}");
        assert!(d.clamped.contains(&"speed".to_owned()), "{:?}", d.clamped);
        for (i, max) in kinematics::MAX_VELOCITY.iter().enumerate() {
            assert!((d.action.joints[i] - q[i]).abs() <= max / 30.0 + 1e-6);
        }
        // Driven down for long, the flange stops at the box's floor.
        for seq in 2..400 {
            let (d, _) = f.decide(Instant::now(), Some(&cmd(seq, [0.0, 0.0, -0.25], true)), &q, 0.0);
            q = d.action.joints;
        }
        let z = flange_pos(&q).z;
        assert!((z - Limits::PANDA.workspace_min[2]).abs() < 0.01, "{z}");
    }

    #[test]
    fn a_stop_holds_until_the_deadman_is_released() {
        let mut f = filter();
        let q = kinematics::HOME;
        f.disarm(HoldReason::Collision);
        let (d, re) = f.decide(Instant::now(), Some(&cmd(1, [0.1, 0.0, 0.0], true)), &q, 0.0);
        assert_eq!((d.holding, re), (Some(HoldReason::Collision), false));
        let (d, re) = f.decide(Instant::now(), Some(&cmd(2, [0.0; 3], false)), &q, 0.0);
        assert_eq!((d.holding, re), (Some(HoldReason::Deadman), true));
        assert_eq!(f.decide(Instant::now(), Some(&cmd(3, [0.1, 0.0, 0.0], true)), &q, 0.0).0.holding, None);
    }

    #[test]
    fn the_gripper_follows_a_current_command_without_the_deadman_but_never_while_stopped() {
        let mut f = filter();
        let q = kinematics::HOME;
        let close = |seq, deadman| {
            let mut r = cmd(seq, [0.1, 0.0, 0.0], deadman);
            r.command.gripper = 1.0;
            r
        };
        // No motion key held: the arm holds where it is, the gripper closes.
        let (d, _) = f.decide(Instant::now(), Some(&close(1, false)), &q, 0.0);
        assert_eq!((d.holding, d.action.joints, d.action.gripper), (Some(HoldReason::Deadman), q, 1.0));
        // A stale command moves nothing, the gripper neither.
        let mut stale = close(2, false);
        stale.at = Instant::now() - Duration::from_secs(1);
        assert_eq!(f.decide(Instant::now(), Some(&stale), &q, 0.3).0.action.gripper, 0.3);
        // Stopped: the gripper stays as measured until the stop is cleared.
        f.disarm(HoldReason::Stopped);
        let (d, _) = f.decide(Instant::now(), Some(&close(3, true)), &q, 0.0);
        assert_eq!((d.holding, d.action.gripper), (Some(HoldReason::Stopped), 0.0));
    }
}
