//! Quality checks of teleoperated takes, run on ingest beside the checks every recording gets
//! (`inspect`): achieved control rate against nominal (ALOHA re-records below 84 %), minimum
//! length, joint jumps between steps, joint limits, idle time at the start and the end, and
//! the share of the operator's commands the portal dropped on the way (malformed, out of
//! range or over the rate), and how far its commands were from the fixed-rate grid a dataset
//! export draws its rows on (a stalled loop). A failing take is flagged, never dropped.

use portal_protocol::EpisodeQuality;
use portal_recording::metadata::{self as keys, EpisodeMetadata};
use portal_recording::{CompressedImage, JointState, TeleopCommand, Topic};
use portal_sim::kinematics::{DOF, LOWER, MAX_VELOCITY, UPPER};

/// Below this share of the nominal control rate a take is flagged (ALOHA's threshold).
pub const MIN_RATE_SHARE: f64 = 0.84;
pub const MIN_LENGTH_S: f64 = 1.0;
/// Longest stillness tolerated at either end of a take.
pub const MAX_IDLE_S: f64 = 3.0;
/// Joint motion below this counts as still (rad).
pub const STILL_RAD: f64 = 1e-3;
/// Joint states kept for the checks (an hour at 30 Hz); later ones are only counted.
const MAX_STATES: usize = 108_000;
/// Above this share of the operator's commands dropped by the portal, the take did not get
/// what the operator sent.
pub const MAX_DROPPED_SHARE: f64 = 0.05;
/// Farthest a command may be from its grid time (the loop stalled for about twice this): the
/// export would repeat one command for that long and call it motion at the nominal rate.
pub const MAX_RESAMPLING_ERROR_S: f64 = 0.25;

/// Joint states and command counts collected in the one reading pass, and the wear every
/// joint state adds to.
#[derive(Debug, Default)]
pub struct Motion {
    states: Vec<(u64, [f64; DOF])>,
    commands: Vec<u64>,
    images: u64,
    empty_images: u64,
    /// Steps on `/teleop/command`, and those the operator drove in an assisted take.
    teleop_steps: u64,
    interventions: u64,
    wear: super::wear::Wear,
}

impl Motion {
    pub fn observe(&mut self, topic: &Topic, log_time: u64, data: &[u8]) {
        match topic {
            Topic::JointStates => {
                let Ok(state) = serde_json::from_slice::<JointState>(data) else { return };
                let Ok(q) = <[f64; DOF]>::try_from(state.position) else { return };
                self.wear.step(log_time, &q, state.gripper);
                if self.states.len() < MAX_STATES {
                    self.states.push((log_time, q));
                }
            }
            Topic::Command if self.commands.len() < MAX_STATES => self.commands.push(log_time),
            Topic::TeleopCommand => {
                self.teleop_steps += 1;
                self.interventions += u64::from(serde_json::from_slice::<TeleopCommand>(data).is_ok_and(|c| c.intervention));
            }
            Topic::CameraRgb(_) => {
                self.images += 1;
                let empty = serde_json::from_slice::<CompressedImage>(data).map_or(0, |i| i.data.len()) < 16;
                self.empty_images += u64::from(empty);
            }
            _ => {}
        }
    }

    /// What the recording cost its cell.
    pub fn wear(&self) -> &super::wear::Wear {
        &self.wear
    }

    /// The take's commands on the grid at its nominal rate, as an export draws them.
    pub fn resampling(&self, meta: &EpisodeMetadata) -> Option<portal_recording::series::Grid> {
        let mut times = self.commands.clone();
        times.sort_unstable();
        portal_export::command_grid(&times, meta.control_hz()?)
    }

    /// The episode's quality metrics that the recording alone gives (`duration_ratio` needs
    /// the catalogue and is left to the caller).
    pub fn quality(&self, meta: &EpisodeMetadata) -> EpisodeQuality {
        let mut q = EpisodeQuality::default();
        let s = &self.states;
        let hz = meta.control_hz();
        if s.len() >= 2 {
            let still = |a: &[f64; DOF], b: &[f64; DOF]| (0..DOF).all(|i| (a[i] - b[i]).abs() <= STILL_RAD);
            let idle = s.windows(2).filter(|w| still(&w[0].1, &w[1].1)).count();
            q.idle_share = Some(share(idle, s.len() - 1));
            if let Some(hz) = hz {
                let late = s.windows(2).filter(|w| (w[1].0.saturating_sub(w[0].0)) as f64 / 1e9 > 2.0 / hz).count();
                q.latency_spike_share = Some(share(late, s.len() - 1));
            }
        }
        // Jerk on the step sequence at the nominal period: the motion a learner is shown, and
        // free of the timestamps' jitter, which a third difference would amplify.
        if let Some(hz) = hz
            && s.len() >= 4
        {
            let sum: f64 = s
                .windows(4)
                .map(|w| (0..DOF).map(|i| (w[3].1[i] - 3.0 * w[2].1[i] + 3.0 * w[1].1[i] - w[0].1[i]).powi(2)).sum::<f64>())
                .sum();
            q.jerk_rms = Some(round3((sum / (s.len() - 3) as f64).sqrt() * hz.powi(3)));
        }
        let count = |key| meta.number(key).filter(|x| x.is_finite() && *x >= 0.0);
        if let (Some(dropped), Some(delivered)) = (count(keys::FRAMES_DROPPED), count(keys::FRAMES_DELIVERED))
            && dropped + delivered > 0.0
        {
            q.dropped_frame_share = Some(round3(dropped / (dropped + delivered)));
        }
        q.rtt_p99_ms = count(keys::RTT_P99_MS);
        // Who drove is in each step's command, not in what the file says of itself.
        if meta.source() == Some(portal_protocol::EpisodeSource::Assisted) && self.teleop_steps > 0 {
            q.intervention_share = Some(round3(self.interventions as f64 / self.teleop_steps as f64));
            q.intervention_steps = Some(self.interventions);
        }
        if let Some(g) = self.resampling(meta) {
            q.resampling_error_max_ms = Some(round3(g.max_error_ns as f64 / 1e6));
            q.resampling_error_mean_ms = Some(round3(g.mean_error_ns as f64 / 1e6));
        }
        q
    }

    /// Problems of a teleoperated take, given its `episode` metadata.
    pub fn teleop_problems(&self, meta: &EpisodeMetadata) -> Vec<String> {
        let mut out = Vec::new();
        let hz = meta.control_hz();
        let s = &self.states;
        if s.len() < 2 {
            out.push("fewer than two joint states".into());
            return out;
        }
        let span = (s[s.len() - 1].0.saturating_sub(s[0].0)) as f64 / 1e9;
        if span < MIN_LENGTH_S {
            out.push(format!("the take is {span:.2} s long; at least {MIN_LENGTH_S} s is needed"));
        }
        if let Some(hz) = hz
            && span > 0.0
        {
            let achieved = (s.len() - 1) as f64 / span;
            if achieved < MIN_RATE_SHARE * hz {
                out.push(format!(
                    "control rate {achieved:.1} Hz is {:.0}% of the nominal {hz} Hz (below {:.0}%)",
                    achieved / hz * 100.0,
                    MIN_RATE_SHARE * 100.0
                ));
            }
        }
        let nominal_dt = hz.map(|h| 1.0 / h).unwrap_or(1.0 / 30.0);
        'pairs: for w in s.windows(2) {
            let dt = ((w[1].0.saturating_sub(w[0].0)) as f64 / 1e9).max(nominal_dt);
            for (i, max) in MAX_VELOCITY.iter().enumerate() {
                let d = (w[1].1[i] - w[0].1[i]).abs();
                if !d.is_finite() || d > f64::from(*max) * dt * 1.5 + 1e-3 {
                    out.push(format!("joint {} jumped {d:.3} rad in one step", i + 1));
                    break 'pairs;
                }
            }
        }
        if let Some(i) = (0..DOF).find(|&i| s.iter().any(|(_, q)| q[i] < f64::from(LOWER[i]) - 0.01 || q[i] > f64::from(UPPER[i]) + 0.01)) {
            out.push(format!("joint {} left its limits", i + 1));
        }
        let moved = |a: &[f64; DOF], b: &[f64; DOF]| (0..DOF).any(|i| (a[i] - b[i]).abs() > STILL_RAD);
        let first_move = s.iter().position(|(_, q)| moved(q, &s[0].1));
        let last_move = s.iter().rposition(|(_, q)| moved(q, &s[s.len() - 1].1));
        match (first_move, last_move) {
            (None, _) | (_, None) => out.push("the arm never moved".into()),
            (Some(a), Some(b)) => {
                let idle_start = (s[a].0 - s[0].0) as f64 / 1e9;
                let idle_end = (s[s.len() - 1].0 - s[b].0) as f64 / 1e9;
                if idle_start > MAX_IDLE_S {
                    out.push(format!("idle for {idle_start:.1} s at the start"));
                }
                if idle_end > MAX_IDLE_S {
                    out.push(format!("idle for {idle_end:.1} s at the end"));
                }
            }
        }
        // The link statistics the portal measured (never what the browser says): commands it
        // dropped before they reached the cell.
        let count = |key| meta.number(key).unwrap_or(0.0).max(0.0);
        let (dropped, applied) = (count(keys::COMMANDS_DROPPED), count(keys::COMMANDS_APPLIED));
        if dropped > 0.0 && dropped / (dropped + applied) > MAX_DROPPED_SHARE {
            out.push(format!(
                "the portal dropped {dropped:.0} of {:.0} operator commands (malformed, out of range or over the rate; at most {:.0}%)",
                dropped + applied,
                MAX_DROPPED_SHARE * 100.0
            ));
        }
        if let Some(hz) = hz
            && !self.commands.is_empty()
        {
            match self.resampling(meta) {
                None => out.push(format!("the commands' times span far more than a {hz} Hz grid of them can stand for")),
                Some(g) if g.max_error_ns as f64 / 1e9 > MAX_RESAMPLING_ERROR_S => out.push(format!(
                    "a command was {:.0} ms from its time on the {hz} Hz grid (at most {:.0} ms; mean {:.1} ms): the control loop stalled",
                    g.max_error_ns as f64 / 1e6,
                    MAX_RESAMPLING_ERROR_S * 1e3,
                    g.mean_error_ns as f64 / 1e6
                )),
                Some(_) => {}
            }
        }
        if self.images == 0 || self.empty_images > 0 {
            out.push(format!("{} of {} camera frames are empty", self.empty_images, self.images));
        }
        out
    }
}

fn share(n: usize, of: usize) -> f64 {
    round3(n as f64 / of.max(1) as f64)
}

/// Three decimals: the metrics are read by people and compared with thresholds, and the JSON
/// stays short.
pub(crate) fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn take(times_ms: impl Iterator<Item = u64>, q: impl Fn(usize) -> f64) -> Motion {
        let mut m = Motion::default();
        for (i, t) in times_ms.enumerate() {
            let mut pos = portal_sim::kinematics::HOME.map(f64::from);
            pos[0] += q(i);
            let data = serde_json::json!({"position": pos}).to_string();
            m.observe(&Topic::JointStates, t * 1_000_000, data.as_bytes());
            m.observe(&Topic::Command, t * 1_000_000, data.as_bytes());
        }
        m.observe(&Topic::CameraRgb("front".into()), 0, br#"{"data":"/9j/4AAQSkZJRgABAQAAAQABAAD","format":"jpeg"}"#);
        m
    }

    fn meta() -> EpisodeMetadata {
        [(portal_recording::metadata::CONTROL_HZ, "30")].into_iter().collect()
    }

    #[test]
    fn a_take_whose_commands_the_portal_dropped_is_flagged() {
        let m = take((0..90).map(|i| i * 33), |i| i as f64 * 0.01);
        let with = |dropped: &str, applied: &str| -> EpisodeMetadata {
            [(keys::CONTROL_HZ, "30"), (keys::COMMANDS_DROPPED, dropped), (keys::COMMANDS_APPLIED, applied)].into_iter().collect()
        };
        assert_eq!(m.teleop_problems(&with("2", "98")), Vec::<String>::new(), "a few dropped are fine");
        let problems = m.teleop_problems(&with("30", "70"));
        assert!(problems.iter().any(|p| p.contains("the portal dropped 30 of 100 operator commands")), "{problems:?}");
    }

    #[test]
    fn a_stalled_loop_is_flagged_with_how_far_its_commands_were_from_the_grid() {
        // 30 Hz with a 600 ms stall in the middle, the rate otherwise kept (above 84 %).
        let times = (0..90u64).map(|i| i * 33).chain((90..200u64).map(|i| 600 + i * 33));
        let m = take(times, |i| i as f64 * 0.005);
        let g = m.resampling(&meta()).unwrap();
        assert_eq!((g.picks.len(), g.max_error_ns / 1_000), (216, 303_333), "{g:?}");
        let problems = m.teleop_problems(&meta());
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert!(problems[0].starts_with("a command was 3") && problems[0].contains("the control loop stalled"), "{problems:?}");
        // The same take without the stall passes: its commands come every 33 ms, not 33.3, so
        // the grid skips two of them, none farther than half a step from its time.
        let steady = take((0..200u64).map(|i| i * 33), |i| i as f64 * 0.005);
        assert_eq!(steady.teleop_problems(&meta()), Vec::<String>::new());
        let g = steady.resampling(&meta()).unwrap();
        assert_eq!((g.picks.len(), g.max_error_ns / 1_000), (198, 16_333));
    }

    #[test]
    fn quality_metrics_of_a_steady_a_shaking_and_a_still_take() {
        let steady = take((0..90).map(|i| i * 33), |i| i as f64 * 0.01).quality(&meta());
        assert_eq!((steady.jerk_rms, steady.idle_share, steady.latency_spike_share), (Some(0.0), Some(0.0), Some(0.0)), "{steady:?}");
        assert_eq!((steady.resampling_error_max_ms, steady.dropped_frame_share), (Some(16.333), None), "{steady:?}");
        // A joint shaking by 0.02 rad every step: third differences of 0.08 rad at 30 Hz.
        let shaking = take((0..90).map(|i| i * 33), |i| if i % 2 == 0 { 0.0 } else { 0.02 }).quality(&meta());
        assert_eq!(shaking.jerk_rms, Some(2160.0));
        assert!(crate::episodes::review::flags(&shaking).iter().any(|f| f.contains("jerky")), "{shaking:?}");
        let still = take((0..90).map(|i| i * 33), |i| if i < 80 { 0.0 } else { (i - 80) as f64 * 0.01 }).quality(&meta());
        assert_eq!(still.idle_share, Some(round3(80.0 / 89.0)));
        // Late steps: a 100 ms gap in a 30 Hz loop.
        let late = take((0..60).map(|i| i * 33 + if i >= 30 { 100 } else { 0 }), |i| i as f64 * 0.01).quality(&meta());
        assert_eq!(late.latency_spike_share, Some(round3(1.0 / 59.0)));
        let with_link: EpisodeMetadata =
            [(keys::CONTROL_HZ, "30"), (keys::FRAMES_DROPPED, "5"), (keys::FRAMES_DELIVERED, "15"), (keys::RTT_P99_MS, "42.5")]
                .into_iter()
                .collect();
        let q = take((0..90).map(|i| i * 33), |i| i as f64 * 0.01).quality(&with_link);
        assert_eq!((q.dropped_frame_share, q.rtt_p99_ms), (Some(0.25), Some(42.5)));
    }

    #[test]
    fn a_good_take_passes() {
        let m = take((0..90).map(|i| i * 33), |i| i as f64 * 0.01);
        assert_eq!(m.teleop_problems(&meta()), Vec::<String>::new());
    }

    #[test]
    fn slow_short_jumpy_and_idle_takes_are_flagged() {
        let slow = take((0..60).map(|i| i * 50), |i| i as f64 * 0.01);
        assert!(slow.teleop_problems(&meta()).iter().any(|p| p.contains("control rate")), "{:?}", slow.teleop_problems(&meta()));
        let short = take((0..10).map(|i| i * 33), |i| i as f64 * 0.01);
        assert!(short.teleop_problems(&meta()).iter().any(|p| p.contains("long")));
        let jumpy = take((0..90).map(|i| i * 33), |i| if i == 40 { 1.0 } else { i as f64 * 0.01 });
        assert!(jumpy.teleop_problems(&meta()).iter().any(|p| p.contains("jumped")));
        let idle = take((0..300).map(|i| i * 33), |i| if i < 150 { 0.0 } else { (i - 150) as f64 * 0.01 });
        assert!(idle.teleop_problems(&meta()).iter().any(|p| p.contains("at the start")));
        let still = take((0..90).map(|i| i * 33), |_| 0.0);
        assert!(still.teleop_problems(&meta()).iter().any(|p| p.contains("never moved")));
    }
}
