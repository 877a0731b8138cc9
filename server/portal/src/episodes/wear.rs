//! What an episode cost its cell in wear, counted from its recording on ingest (TriFinger's
//! cluster logs count the same per robot): control steps, the time the arm was in motion, and
//! gripper cycles. A robot's totals are the sums over its recordings (`robots::wear`).

use portal_recording::{JointState, Topic};
use portal_sim::kinematics::DOF;

/// A joint step smaller than this (rad) is the arm standing still.
const STILL_RAD: f64 = 1e-3;
/// A gap between joint states longer than this (a paused take) counts as no motion.
const MAX_STEP_NS: u64 = 1_000_000_000;
/// The gripper (0 open … 1 closed) closes when it passes `CLOSED` after being below `OPEN`:
/// the gap keeps a gripper hovering at one value from counting cycles.
const CLOSED: f64 = 0.6;
const OPEN: f64 = 0.4;

/// Counted in the one reading pass over a recording, in constant memory.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Wear {
    pub control_steps: u64,
    pub motion_ns: u64,
    pub gripper_cycles: u64,
    last: Option<(u64, [f64; DOF])>,
    gripper_open: bool,
}

impl Wear {
    pub fn observe(&mut self, topic: &Topic, log_time: u64, data: &[u8]) {
        if *topic != Topic::JointStates {
            return;
        }
        let Ok(state) = serde_json::from_slice::<JointState>(data) else { return };
        let Ok(q) = <[f64; DOF]>::try_from(state.position) else { return };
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
        self.last = Some((log_time, q));
        let g = state.gripper;
        if g.is_finite() {
            if g < OPEN {
                self.gripper_open = true;
            } else if g > CLOSED && self.gripper_open {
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
    use super::*;

    fn state(q0: f32, gripper: f32) -> Vec<u8> {
        serde_json::to_vec(&JointState::new(0, &[q0, 0.0, 0.0, -2.0, 0.0, 1.5, 0.7], gripper)).unwrap()
    }

    #[test]
    fn counts_steps_motion_and_full_gripper_cycles_only() {
        let mut w = Wear::default();
        let ms = 1_000_000u64;
        // 10 steps 100 ms apart: still for 3, moving for 4, still again.
        let q0 = [0.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.4, 0.4];
        // Open, closed, hovering at the threshold, open, closed: two cycles.
        let g = [0.0, 0.9, 0.55, 0.65, 0.59, 0.1, 0.2, 1.0, 1.0, 0.9];
        for i in 0..10 {
            w.observe(&Topic::JointStates, i as u64 * 100 * ms, &state(q0[i], g[i]));
        }
        assert_eq!((w.control_steps, w.motion_ms(), w.gripper_cycles), (10, 400, 2));
        // Other topics, undecodable, short or non-finite states count nothing; a long pause is no motion.
        w.observe(&Topic::Command, 0, &state(1.0, 0.0));
        w.observe(&Topic::JointStates, 2_000 * ms, b"{");
        w.observe(&Topic::JointStates, 2_000 * ms, br#"{"position":[1,2],"gripper":0}"#);
        w.observe(&Topic::JointStates, 2_000 * ms, br#"{"position":[null,0,0,0,0,0,0],"gripper":0}"#);
        w.observe(&Topic::JointStates, 9_000 * ms, &state(3.0, 0.0));
        assert_eq!((w.control_steps, w.motion_ms(), w.gripper_cycles), (11, 400, 2));
    }
}
