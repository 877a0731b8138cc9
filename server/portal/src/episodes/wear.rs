//! What an episode cost its cell in wear, counted from its recording on ingest (TriFinger's
//! cluster logs count the same per robot): control steps, the time the arm was in motion, and
//! gripper cycles. The QA pass (`qa::Motion`) feeds it each joint state it decodes; a robot's
//! totals are the sums over its recordings (`RobotStore::robot_wear`).

use portal_sim::kinematics::DOF;

use super::qa::STILL_RAD;

/// A gap between joint states longer than this (a paused take) counts as no motion.
const MAX_STEP_NS: u64 = 1_000_000_000;
/// The gripper (0 open … 1 closed) closes when it passes `CLOSED` after being below `OPEN`:
/// the gap keeps a gripper hovering at one value from counting cycles.
const CLOSED: f64 = 0.6;
const OPEN: f64 = 0.4;

/// Counted over a recording's joint states, in constant memory.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Wear {
    pub control_steps: u64,
    pub motion_ns: u64,
    pub gripper_cycles: u64,
    last: Option<(u64, [f64; DOF])>,
    gripper_open: bool,
}

impl Wear {
    /// One joint state at `log_time`; a state with a non-finite joint counts nothing.
    pub fn step(&mut self, log_time: u64, q: &[f64; DOF], gripper: f64) {
        if q.iter().any(|v| !v.is_finite()) {
            return;
        }
        self.control_steps += 1;
        if let Some((t, prev)) = self.last {
            let dt = log_time.saturating_sub(t);
            if dt <= MAX_STEP_NS && (0..DOF).any(|i| (q[i] - prev[i]).abs() > STILL_RAD) {
                self.motion_ns += dt;
            }
        }
        self.last = Some((log_time, *q));
        if gripper.is_finite() {
            if gripper < OPEN {
                self.gripper_open = true;
            } else if gripper > CLOSED && self.gripper_open {
                self.gripper_open = false;
                self.gripper_cycles += 1;
            }
        }
    }

    pub fn motion_ms(&self) -> i64 {
        (self.motion_ns / 1_000_000) as i64
    }
}

#[cfg(test)]
mod tests {
    use portal_recording::{JointState, Topic};

    fn state(q0: f32, gripper: f32) -> Vec<u8> {
        serde_json::to_vec(&JointState::new(0, &[q0, 0.0, 0.0, -2.0, 0.0, 1.5, 0.7], gripper)).unwrap()
    }

    #[test]
    fn counts_steps_motion_and_full_gripper_cycles_only() {
        // Through the QA pass, as ingest counts it.
        let mut m = crate::episodes::qa::Motion::default();
        let ms = 1_000_000u64;
        // 10 steps 100 ms apart: still for 3, moving for 4, still again.
        let q0 = [0.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.4, 0.4];
        // Open, closed, hovering at the threshold, open, closed: two cycles.
        let g = [0.0, 0.9, 0.55, 0.65, 0.59, 0.1, 0.2, 1.0, 1.0, 0.9];
        for i in 0..10 {
            m.observe(&Topic::JointStates, i as u64 * 100 * ms, &state(q0[i], g[i]));
        }
        let w = m.wear();
        assert_eq!((w.control_steps, w.motion_ms(), w.gripper_cycles), (10, 400, 2));
        // Other topics, undecodable, short or non-finite states count nothing; a long pause is no motion.
        m.observe(&Topic::Command, 0, &state(1.0, 0.0));
        m.observe(&Topic::JointStates, 2_000 * ms, b"{");
        m.observe(&Topic::JointStates, 2_000 * ms, br#"{"position":[1,2],"gripper":0}"#);
        m.observe(&Topic::JointStates, 2_000 * ms, br#"{"position":[null,0,0,0,0,0,0],"gripper":0}"#);
        m.observe(&Topic::JointStates, 9_000 * ms, &state(3.0, 0.0));
        let w = m.wear();
        assert_eq!((w.control_steps, w.motion_ms(), w.gripper_cycles), (11, 400, 2));
    }
}
