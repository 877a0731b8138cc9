//! Teleoperation wire types (SPEC §5): the console's WebSocket, `portal.teleop.v1`
//! (`GET /api/v1/robots/{id}/teleop`), the teleop messages of the worker protocol that the
//! portal relays them over, and the binary camera frame both links carry.
//!
//! Safety never depends on these being respected by the sender: the worker clamps or refuses
//! every command ([`Limits`]) whoever sent it, and holds the arm when commands stop.

use serde::{Deserialize, Serialize};

use crate::worker::{Controller, EpisodeConditions, TrialPolicy};

pub const SUBPROTOCOL: &str = "portal.teleop.v1";
/// Largest text message the console may send (a command is about 200 bytes).
pub const MAX_CLIENT_TEXT_BYTES: usize = 4096;
/// Commands faster than this are dropped by the portal (the worker keeps only the latest).
pub const MAX_COMMAND_HZ: u32 = 100;
/// The console's default command rate.
pub const DEFAULT_COMMAND_HZ: u32 = 30;
/// The arm is still no later than this after the last fresh valid command (the watchdog).
pub const WATCHDOG_MS: u64 = 100;
/// A control lock lives this long without a heartbeat from its console.
pub const LOCK_TTL_MS: i64 = 10_000;
/// Operator notes are at most this long.
pub const MAX_NOTES_CHARS: usize = 2000;

/// What the worker applies to every command: speeds are clamped, the flange is kept inside a
/// box in the robot's base frame (x forward, y left, z up, metres), and each control step
/// moves the flange at most `max_step_m` and each joint within its velocity limit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub max_linear_m_s: f32,
    pub max_angular_rad_s: f32,
    pub max_step_m: f32,
    pub workspace_min: [f32; 3],
    pub workspace_max: [f32; 3],
    pub watchdog_ms: u64,
}

impl Limits {
    pub const PANDA: Limits = Limits {
        max_linear_m_s: 0.25,
        max_angular_rad_s: 1.0,
        max_step_m: 0.01,
        workspace_min: [0.15, -0.5, 0.05],
        workspace_max: [0.85, 0.5, 0.8],
        watchdog_ms: WATCHDOG_MS,
    };
}

/// One operator command: an end-effector velocity (base frame), the gripper, and the deadman.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorCommand {
    /// Increasing per console connection; older or repeated numbers are ignored.
    pub seq: u64,
    /// The console's clock when it sent this, milliseconds (echoed back to measure the round trip).
    pub sent_ms: f64,
    /// m/s along x, y, z of the robot base.
    pub linear: [f32; 3],
    /// rad/s about x, y, z of the robot base.
    pub angular: [f32; 3],
    /// 0 open … 1 closed.
    pub gripper: f32,
    /// No motion unless true.
    pub deadman: bool,
    /// The console's last measured round trip, for the episode's latency statistics.
    #[serde(default)]
    pub rtt_ms: Option<f32>,
}

impl OperatorCommand {
    /// Every number is finite (the worker refuses the command otherwise).
    pub fn is_finite(&self) -> bool {
        self.sent_ms.is_finite() && self.linear.iter().chain(&self.angular).all(|v| v.is_finite()) && self.gripper.is_finite()
    }
}

/// The labels of a demonstration (training conditions only; the portal refuses held-out ones).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Labels {
    pub task: String,
    pub target: String,
    pub material: String,
    pub location: String,
}

/// How the operator closes a take.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Verdict {
    /// The operator's judgement; the cell's measurement when absent.
    #[serde(default)]
    pub success: Option<bool>,
    /// Entered grams, used when the cell cannot weigh the target.
    #[serde(default)]
    pub reward_g: Option<f32>,
    #[serde(default)]
    pub notes: String,
}

/// Console → portal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum FromConsole {
    Command(OperatorCommand),
    /// Start recording a take: the cell resets its scene to these labels. With `policy`, a
    /// policy-assisted take: the policy drives while the operator holds no deadman.
    StartEpisode {
        labels: Labels,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        policy: Option<AssistChoice>,
    },
    /// End the take and keep it.
    StopEpisode {
        verdict: Verdict,
    },
    /// End the take and throw it away.
    DiscardEpisode {},
    /// The stop button: hold now; motion needs the deadman released and pressed again.
    Stop {},
}

/// The policy a console asks to drive an assisted take.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum AssistChoice {
    /// A finished submission the operator may run (an upload or a board's baseline entry).
    Submission { id: i64 },
    /// A controller the cell has built in.
    Baseline { controller: Controller },
}

/// A policy the console may offer for assisted takes (in the welcome).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssistOption {
    pub choice: AssistChoice,
    /// As the console lists it, e.g. "#12 bc-resnet (scooping)".
    pub label: String,
}

/// The policy of an assisted take, portal → worker: what the cell runs, and its name in the
/// recording (`submission #12`, `builtin:expert`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Assist {
    pub name: String,
    pub policy: TrialPolicy,
}

/// An assisted take's state, in each step's [`State`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssistState {
    /// The policy's name, e.g. `submission #12`.
    pub policy: String,
    /// The operator drove the last step (held the deadman): an intervention.
    pub intervention: bool,
    /// Why the policy did not drive the last step when the operator did not either (loading,
    /// paused after a stop, finished, failed); `None` while it drives.
    #[serde(default)]
    pub paused: Option<String>,
    /// What the policy commands now: the flange velocity its target implies (m/s, base frame)
    /// and its gripper (0 open … 1 closed), before the safety filter.
    pub linear: [f32; 3],
    pub gripper: f32,
    /// Steps of the take so far, and those the operator drove.
    pub steps: u64,
    pub intervention_steps: u64,
}

/// Link statistics of a take, measured by the portal and written into its recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkStats {
    /// Console-measured round trip (command → state echo), milliseconds.
    pub rtt_p50_ms: Option<f32>,
    pub rtt_p95_ms: Option<f32>,
    pub rtt_p99_ms: Option<f32>,
    pub rtt_samples: u32,
    /// Camera frames the worker produced that never reached the operator.
    pub frames_dropped: u64,
    pub frames_delivered: u64,
    /// Commands the portal dropped (over the rate limit, malformed).
    pub commands_dropped: u64,
}

text_enum! {
    /// Why the arm is holding still, when it is.
    pub enum HoldReason ("hold reason") {
        /// The deadman is released.
        Deadman => "deadman",
        /// No fresh valid command within the watchdog.
        Watchdog => "watchdog",
        /// The stop button or an admin's e-stop; release the deadman to re-arm.
        Stopped => "stopped",
        /// The cell stopped the arm (a collision); release the deadman to re-arm.
        Collision => "collision",
        /// The last command was refused (non-finite numbers).
        Refused => "refused",
    }
}

/// A take being recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recording {
    pub take: u32,
    pub elapsed_s: f32,
    pub labels: Labels,
}

/// Which way the operator camera looks, in the robot's base frame, flattened onto the table:
/// unit vectors of the screen's right and of "away from the viewer" (into the picture). A
/// console that drives "as the screen shows" turns its keys into base-frame motion with them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScreenAxes {
    pub right: [f32; 2],
    pub away: [f32; 2],
}

impl ScreenAxes {
    /// The axes of a camera at `eye` looking at `look_at`; `None` for one looking straight
    /// down or up (no direction on the table is "away" then).
    pub fn of_camera(eye: [f32; 3], look_at: [f32; 3]) -> Option<ScreenAxes> {
        let (dx, dy) = (look_at[0] - eye[0], look_at[1] - eye[1]);
        let n = (dx * dx + dy * dy).sqrt();
        if !n.is_finite() || n < 1e-3 {
            return None;
        }
        let away = [dx / n, dy / n];
        // The forward direction crossed with up (+z), as the renderer builds its right vector.
        Some(ScreenAxes { right: [away[1], -away[0]], away })
    }
}

/// The robot's state once per control step (worker → portal → consoles).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct State {
    /// The worker's step counter in this session.
    pub step: u64,
    /// The last command applied or refused, and its `sent_ms` (the console's round trip).
    pub ack_seq: Option<u64>,
    pub echo_sent_ms: Option<f64>,
    pub joints: [f32; 7],
    pub gripper: f32,
    /// Flange position (m) and orientation (quaternion x, y, z, w) in the base frame.
    pub ee_position: [f32; 3],
    pub ee_orientation: [f32; 4],
    /// `None` while the arm follows the operator.
    pub holding: Option<HoldReason>,
    /// What the safety filter changed about the last command (clamped speed, workspace edge, …).
    #[serde(default)]
    pub clamped: Vec<String>,
    pub recording: Option<Recording>,
    /// e.g. "collision: the tool hit the table with 52 N (3 mm deep) at 4.2 s".
    #[serde(default)]
    pub detail: String,
    /// Where the streamed camera looks, when the cell knows (a simulated cell does).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view: Option<ScreenAxes>,
    /// A policy-assisted take running: who drives and what the policy commands.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub assist: Option<AssistState>,
}

text_enum! {
    /// A take's outcome.
    pub enum TakeOutcome ("take outcome") {
        /// Stopped by the operator and kept.
        Saved => "saved",
        Discarded => "discarded",
        /// The link to the console was lost mid-take: kept, marked interrupted.
        Interrupted => "interrupted",
        /// Could not be recorded or uploaded.
        Failed => "failed",
    }
}

/// Portal → console.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ToConsole {
    /// First message: who this connection is and what the cell offers.
    Welcome {
        /// True for the operator holding the lock; false for a read-only watcher.
        control: bool,
        robot_id: i64,
        robot: String,
        session_id: Option<String>,
        /// The lock's holder, e.g. "ada@example.org since 2026-12-16T10:00:00Z".
        operator: String,
        cameras: Vec<String>,
        control_hz: f32,
        limits: Limits,
        tasks: Vec<String>,
        /// What may drive an assisted take here (the operator's and the boards' finished
        /// entries for the robot's tasks, and the cell's built-in controllers).
        #[serde(default)]
        policies: Vec<AssistOption>,
    },
    State(State),
    /// A take started, ended or was checked.
    Episode {
        take: u32,
        outcome: Option<TakeOutcome>,
        episode_id: Option<String>,
        /// `passed` or `failed`, once the portal checked the recording.
        qa_status: Option<String>,
        #[serde(default)]
        qa_detail: String,
        #[serde(default)]
        detail: String,
    },
    /// Something the console should show (a refused message, a lost lock, an e-stop).
    Notice {
        level: NoticeLevel,
        text: String,
    },
    /// Who drives changed: sent to every console of the robot when a session starts or ends,
    /// and to a driving console whose control ended (before the portal closes it). A console
    /// whose own `session_id` (from its welcome) is not `session_id` no longer drives.
    Control {
        /// The session driving now; `None` when no one drives.
        session_id: Option<String>,
        /// Who drives now, e.g. "ada@example.org"; empty when no one does.
        operator: String,
        /// What happened and who did it, e.g. "taken over by admin@example.org".
        #[serde(default)]
        detail: String,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoticeLevel {
    Info,
    Warning,
    Error,
}

/// Portal → worker teleop requests, inside [`crate::worker::ServerMessage::Teleop`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum WorkerRequest {
    /// A console took control: set the scene up under `conditions` and stream state and frames.
    Open {
        operator: String,
        conditions: EpisodeConditions,
        /// The number the session's first take gets: takes are numbered on from the operator's
        /// kept takes on the robot, not from 1 in every session.
        #[serde(default)]
        first_take: u32,
    },
    Command(OperatorCommand),
    StartEpisode {
        labels: Labels,
        seed: u64,
        /// A policy-assisted take (version 9): the cell loads this policy, and it drives while
        /// the operator holds no deadman.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        assist: Option<Assist>,
    },
    StopEpisode {
        verdict: Verdict,
        link: LinkStats,
    },
    DiscardEpisode {},
    Stop {},
    /// The console went away (`interrupted` ends a running take and keeps it).
    Close {
        reason: String,
        link: LinkStats,
    },
}

/// Worker → portal teleop reports, inside [`crate::worker::WorkerMessage::Teleop`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum WorkerReport {
    State(Box<State>),
    /// A take started (`outcome` absent) or ended; an ended, kept take is uploaded first.
    Episode {
        take: u32,
        outcome: Option<TakeOutcome>,
        episode_id: Option<String>,
        #[serde(default)]
        detail: String,
    },
    /// The session ended on the worker (after `close`, or because the cell failed).
    Closed {
        reason: String,
    },
}

/// Camera frames are binary WebSocket frames: this header, then one JPEG image.
///
/// | bytes | field |
/// |---|---|
/// | 0–3 | magic `PTF1` |
/// | 4 | camera index (in the hello's camera list) |
/// | 5–7 | reserved, zero |
/// | 8–11 | frame sequence, big-endian u32 |
/// | 12–19 | capture time, microseconds since the Unix epoch, big-endian u64 |
/// | 20–21, 22–23 | width, height, big-endian u16 |
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    pub camera: u8,
    pub sequence: u32,
    pub captured_us: u64,
    pub width: u16,
    pub height: u16,
}

pub const FRAME_MAGIC: &[u8; 4] = b"PTF1";
pub const FRAME_HEADER_BYTES: usize = 24;
/// Largest camera frame either link accepts.
pub const MAX_FRAME_BYTES: usize = 2 * 1024 * 1024;

impl FrameHeader {
    pub fn encode(&self, jpeg: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(FRAME_HEADER_BYTES + jpeg.len());
        out.extend_from_slice(FRAME_MAGIC);
        out.extend_from_slice(&[self.camera, 0, 0, 0]);
        out.extend_from_slice(&self.sequence.to_be_bytes());
        out.extend_from_slice(&self.captured_us.to_be_bytes());
        out.extend_from_slice(&self.width.to_be_bytes());
        out.extend_from_slice(&self.height.to_be_bytes());
        out.extend_from_slice(jpeg);
        out
    }

    /// The header of a frame, refusing anything that is not one (or is too large).
    pub fn decode(frame: &[u8]) -> Result<FrameHeader, String> {
        if frame.len() > MAX_FRAME_BYTES {
            return Err(format!("a camera frame of {} bytes exceeds the {MAX_FRAME_BYTES}-byte limit", frame.len()));
        }
        if frame.len() < FRAME_HEADER_BYTES + 2 || &frame[..4] != FRAME_MAGIC {
            return Err("not a camera frame (expected the PTF1 header and a JPEG image)".into());
        }
        let be16 = |i: usize| u16::from_be_bytes([frame[i], frame[i + 1]]);
        let header = FrameHeader {
            camera: frame[4],
            sequence: u32::from_be_bytes(frame[8..12].try_into().expect("4 bytes")),
            captured_us: u64::from_be_bytes(frame[12..20].try_into().expect("8 bytes")),
            width: be16(20),
            height: be16(22),
        };
        if frame[FRAME_HEADER_BYTES..FRAME_HEADER_BYTES + 2] != [0xFF, 0xD8] {
            return Err("the camera frame's image is not a JPEG".into());
        }
        if header.width == 0 || header.height == 0 {
            return Err("the camera frame has no size".into());
        }
        Ok(header)
    }
}

impl FromConsole {
    pub fn decode(text: &str) -> Result<Self, crate::worker::DecodeError> {
        if text.len() > MAX_CLIENT_TEXT_BYTES {
            return Err(crate::worker::DecodeError::TooLarge(text.len()));
        }
        serde_json::from_str(text).map_err(|e| crate::worker::DecodeError::Malformed(e.to_string()))
    }
    pub fn encode(&self) -> String {
        serde_json::to_string(self).expect("console messages serialise")
    }
}

impl ToConsole {
    pub fn encode(&self) -> String {
        serde_json::to_string(self).expect("console messages serialise")
    }
    pub fn decode(text: &str) -> Result<Self, crate::worker::DecodeError> {
        serde_json::from_str(text).map_err(|e| crate::worker::DecodeError::Malformed(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command() -> OperatorCommand {
        OperatorCommand { seq: 4, sent_ms: 1234.5, linear: [0.1, 0.0, 0.0], angular: [0.0; 3], gripper: 0.0, deadman: true, rtt_ms: None }
    }

    #[test]
    fn console_messages_round_trip() {
        let c = FromConsole::Command(command());
        let text = c.encode();
        assert!(text.starts_with(r#"{"type":"command","seq":4"#), "{text}");
        assert_eq!(FromConsole::decode(&text).unwrap(), c);
        let start =
            r#"{"type":"start_episode","labels":{"task":"scooping","target":"blue-round-bowl","material":"rice","location":"front-left"}}"#;
        assert!(matches!(FromConsole::decode(start).unwrap(), FromConsole::StartEpisode { .. }));
        let stop = r#"{"type":"stop_episode","verdict":{"success":true,"notes":"clean"}}"#;
        assert!(matches!(FromConsole::decode(stop).unwrap(), FromConsole::StopEpisode { verdict: Verdict { success: Some(true), .. } }));
        let s = ToConsole::Notice { level: NoticeLevel::Warning, text: "x".into() };
        assert_eq!(ToConsole::decode(&s.encode()).unwrap(), s);
        let c = ToConsole::Control { session_id: None, operator: String::new(), detail: "taken over by b@example.org".into() };
        assert!(c.encode().starts_with(r#"{"type":"control","session_id":null"#), "{}", c.encode());
        assert_eq!(ToConsole::decode(&c.encode()).unwrap(), c);
    }

    #[test]
    fn hostile_console_messages_are_refused() {
        let ok = FromConsole::Command(command()).encode();
        for bad in [
            "",
            "{}",
            r#"{"type":"command"}"#,
            r#"{"type":"fire"}"#,
            &ok.replace(r#""deadman":true"#, r#""deadman":"yes""#),
            &ok.replace(r#""seq":4"#, r#""seq":-4"#),
            &ok.replace(r#""gripper":0.0"#, r#""gripper":0.0,"boost":9"#),
            &ok.replace("[0.1,0.0,0.0]", "[0.1,0.0]"),
            &ok.replace("1234.5", "NaN"),
        ] {
            assert!(FromConsole::decode(bad).is_err(), "{bad}");
        }
        let huge = format!(r#"{{"type":"stop_episode","verdict":{{"notes":"{}"}}}}"#, "x".repeat(MAX_CLIENT_TEXT_BYTES));
        assert!(matches!(FromConsole::decode(&huge), Err(crate::worker::DecodeError::TooLarge(_))));
        // JSON cannot carry NaN, but a huge number overflows f32 to infinity: refused later.
        let inf = ok.replace("[0.1,0.0,0.0]", "[1e300,0.0,0.0]");
        if let Ok(FromConsole::Command(c)) = FromConsole::decode(&inf) {
            assert!(!c.is_finite());
        }
    }

    #[test]
    fn frame_headers_round_trip_and_refuse_garbage() {
        let h = FrameHeader { camera: 1, sequence: 77, captured_us: 1_700_000_000_000_000, width: 128, height: 96 };
        let bytes = h.encode(&[0xFF, 0xD8, 0xFF, 0xD9]);
        assert_eq!(bytes.len(), FRAME_HEADER_BYTES + 4);
        assert_eq!(FrameHeader::decode(&bytes).unwrap(), h);
        assert!(FrameHeader::decode(b"PTF1").is_err());
        assert!(FrameHeader::decode(&h.encode(b"GIF89a")).is_err());
        let mut wrong = bytes.clone();
        wrong[0] = b'X';
        assert!(FrameHeader::decode(&wrong).is_err());
        assert!(FrameHeader::decode(&vec![0u8; MAX_FRAME_BYTES + 1]).is_err());
    }
}
