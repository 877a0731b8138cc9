//! The robot worker protocol, `portal.worker.v1`.
//!
//! A worker (a robot cell: the simulator or a real robot's host) connects out to
//! `GET /api/v1/worker` as a WebSocket with subprotocol [`SUBPROTOCOL`] and
//! `Authorization: Bearer <robot token>`. Control messages are JSON text frames tagged by
//! `type`; camera frames of a teleop session are binary frames ([`crate::teleop::FrameHeader`]). `docs/protocol.md` documents every message.

use serde::{Deserialize, Serialize};

/// The read buffer a WebSocket end of this protocol or the console's keeps: tungstenite zeroes
/// the free part of it before every read (128 KiB by default, a sixth of the relay's CPU at 20
/// consoles), and larger messages grow it as they need.
pub const READ_BUFFER_BYTES: usize = 8 * 1024;

pub const SUBPROTOCOL: &str = "portal.worker.v1";
/// Bumped on any incompatible change; a worker announcing another version is refused.
pub const VERSION: u32 = 9;
/// Largest control message either side accepts.
pub const MAX_CONTROL_BYTES: usize = 64 * 1024;
/// Recordings are uploaded with `PUT /api/v1/worker/episodes/{id}` (robot token), the file's
/// SHA-256 in this header as 64 hex digits; the server stores the file only if it matches.
pub const SHA256_HEADER: &str = "x-content-sha256";
/// Robot tokens carry this prefix so they are never mistaken for personal API tokens.
pub const ROBOT_TOKEN_PREFIX: &str = "rbt_";

/// WebSocket close codes the server uses (4000–4999 are free for applications).
pub mod close {
    /// The worker speaks another protocol version.
    pub const UNSUPPORTED_VERSION: u16 = 4000;
    /// A message could not be decoded or broke the protocol (e.g. no `hello` first).
    pub const BAD_MESSAGE: u16 = 4001;
    /// A newer connection for the same robot took over.
    pub const REPLACED: u16 = 4002;
    /// The robot's token was revoked or the robot removed.
    pub const REVOKED: u16 = 4003;
    /// No heartbeat arrived in time.
    pub const HEARTBEAT_TIMEOUT: u16 = 4004;
    /// The server is shutting down; reconnect later.
    pub const GOING_AWAY: u16 = 1001;
}

/// Worker → server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum WorkerMessage {
    /// First message on every connection.
    Hello {
        protocol: u32,
        /// e.g. `panda-sim` or `panda`.
        robot_type: String,
        /// Tasks this cell can run right now (a subset of what the robot is registered for).
        tasks: Vec<String>,
        /// Camera names, e.g. `["front"]`.
        cameras: Vec<String>,
        /// True for a simulated cell.
        sim: bool,
        /// Free text naming the worker software, e.g. `portal-worker 0.1.0`.
        agent: String,
    },
    /// Sent every `heartbeat_interval_ms` (from `welcome`).
    Heartbeat { seq: u64, busy: bool },
    /// Outcome of a self-check (asked for by `run_self_check`, or run on the worker's own
    /// schedule between jobs with `request_id` absent).
    SelfCheck {
        #[serde(default)]
        request_id: Option<u64>,
        passed: bool,
        checks: Vec<CheckOutcome>,
    },
    /// An episode asked for by `record_episode` ended and its recording was uploaded (the
    /// server confirmed the upload before this is sent).
    EpisodeRecorded {
        request_id: u64,
        /// The recording's id, as used in its upload.
        episode_id: String,
        /// `null` when the cell cannot measure it (a real cell without a scale).
        reward_g: Option<f32>,
        success: Option<bool>,
    },
    /// An episode asked for by `record_episode` could not be run or recorded.
    EpisodeFailed { request_id: u64, error: String },
    /// How a leased trial ended (sent once the recording, if any, is uploaded).
    TrialResult { trial_id: i64, lease_id: String, report: TrialReport },
    /// A report of the teleop session `session_id` (version 4).
    Teleop { session_id: String, report: crate::teleop::WorkerReport },
}

/// The end of a trial, from the worker's side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "snake_case", deny_unknown_fields)]
pub enum TrialReport {
    /// The episode ran: to its end, or until the cell stopped the arm because of what the
    /// policy did (`stop`: a collision or protective stop; the reward is what the cell
    /// measured at that moment and the trial is not a success).
    Finished {
        episode_id: String,
        reward_g: Option<f32>,
        success: Option<bool>,
        duration_ms: u64,
        /// Mean policy inference time per query; absent for built-in policies, which run
        /// no inference.
        #[serde(default)]
        inference_ms: Option<f32>,
        #[serde(default)]
        stop: Option<Stop>,
    },
    /// The policy broke (non-finite actions, inference error, or physics it drove into a
    /// blow-up): a failure of the policy, reward 0. The recording of the episode up to the
    /// failure (`episode_id`) is its evidence; only a policy that failed `loading`, before the
    /// first control step, has none.
    PolicyFailed {
        error: String,
        #[serde(default)]
        episode_id: Option<String>,
        /// `policy_error` when absent.
        #[serde(default)]
        cause: Option<TrialCause>,
        /// It failed while loading: no step ran, nothing was recorded.
        #[serde(default)]
        loading: bool,
    },
    /// The cell broke; the trial is retried elsewhere and never counts against the policy.
    RobotFault { error: String },
    /// A remote policy's server could not be reached when the trial started (version 8):
    /// nothing ran, nothing counts; the trial is queued again.
    PolicyUnreachable { error: String },
}

text_enum! {
    /// Why a trial ended before its time (or failed), when the policy's actions caused it.
    /// Faults the policy cannot cause are robot faults instead and never count against it.
    pub enum TrialCause ("trial cause") {
        /// The arm or tool hit the table, a container or the source bowl (simulated cells).
        Collision => "collision",
        /// A real arm's controller stopped it (force, speed or workspace limits).
        ProtectiveStop => "protective_stop",
        /// Inference failed or produced unusable actions.
        PolicyError => "policy_error",
        /// The simulation blew up under the policy's actions while the cell itself stayed sound.
        UnstablePhysics => "unstable_physics",
    }
}

/// The cell stopped the arm mid-episode because of the policy's actions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stop {
    /// `collision` or `protective_stop`.
    pub cause: TrialCause,
    /// What happened, e.g. "collision: the tool hit the table with 52 N (3 mm deep) at 4.2 s".
    pub detail: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckOutcome {
    pub name: String,
    pub passed: bool,
    #[serde(default)]
    pub detail: String,
}

/// Server → worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ServerMessage {
    /// Answer to `hello`: the connection is accepted.
    Welcome { robot_id: i64, name: String, heartbeat_interval_ms: u64 },
    /// Run the self-check now and answer with `self_check`.
    RunSelfCheck { request_id: u64 },
    /// Run one episode under `conditions` with `controller`, record it, upload the recording
    /// and answer with `episode_recorded` (or `episode_failed`).
    RecordEpisode { request_id: u64, controller: Controller, conditions: EpisodeConditions },
    /// Run a trial of a submission's policy under `conditions`, record and upload the
    /// episode, and answer with `trial_result`. Heartbeats renew the lease meanwhile.
    /// `grid_version` (version 7) names the task's grid of trial conditions the trial is
    /// part of; the recording carries it.
    RunTrial { trial_id: i64, lease_id: String, submission_id: i64, policy: TrialPolicy, conditions: EpisodeConditions, grid_version: u32 },
    /// Stop the trial now (its submission was cancelled); no result is expected.
    CancelTrial { trial_id: i64 },
    /// An admin's e-stop (version 6): whatever moves the arm stops at once and nothing moves it
    /// again by itself. A running trial or episode ends with no result and no self-check (which
    /// would move the arm), a console session holds as after its stop button. The portal
    /// holds the robot until an admin clears it.
    EStop { reason: String },
    /// The portal has decided on this `trial_result` (recorded, refused, or for a lease no
    /// longer valid) and will not lose it: the worker may forget it (version 6). Until then the
    /// worker keeps the result and sends it again, to this server or the next.
    ResultAck { trial_id: i64, lease_id: String },
    /// A request of the teleop session `session_id` (version 4): open it, a command, a take,
    /// a stop, close it.
    Teleop { session_id: String, request: crate::teleop::WorkerRequest },
}

/// What acts in a trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TrialPolicy {
    /// An uploaded package: download it from `url` (same server, robot token) and check its
    /// SHA-256 before loading it.
    Package { url: String, sha256: String },
    /// A built-in baseline run by the cell itself.
    Builtin { controller: Controller },
    /// A policy its owner serves (version 8, `docs/remote-policies.md`): the package at `url`
    /// (checked against `sha256`) holds the `policy.toml` that says where and how; the cell
    /// connects for the trial, sends `api_key` (if any) to that host only, and gives each
    /// query `query_timeout_ms`. `allow_private` is the portal's
    /// `--allow-private-policy-hosts`. A policy served by its owner's agent (`agent = true`) is
    /// reached through `relay` instead: a WebSocket path on this portal (robot token), which the
    /// portal relays to the agent.
    Remote {
        url: String,
        sha256: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        api_key: Option<String>,
        query_timeout_ms: u64,
        #[serde(default)]
        allow_private: bool,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        relay: Option<String>,
    },
}

impl TrialPolicy {
    /// What a recording names as its policy: the package's SHA-256, or `builtin:<controller>`.
    pub fn id(&self) -> String {
        match self {
            TrialPolicy::Package { sha256, .. } | TrialPolicy::Remote { sha256, .. } => sha256.clone(),
            TrialPolicy::Builtin { controller } => format!("builtin:{}", controller.as_str()),
        }
    }
}

/// Who acts during an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Controller {
    /// The cell's scripted expert (simulated cells only).
    Expert,
    /// Holds the start pose for the task's horizon: the zero-action baseline, and a safe way
    /// to exercise a real cell end to end.
    Zero,
    /// A seeded random walk of the joints and gripper within the arm's limits: the random
    /// baseline.
    Random,
}

impl Controller {
    pub const ALL: [Controller; 3] = [Controller::Expert, Controller::Zero, Controller::Random];

    /// The name used for baselines, in the catalogue and on the leaderboard.
    pub fn as_str(self) -> &'static str {
        match self {
            Controller::Expert => "expert",
            Controller::Zero => "zero",
            Controller::Random => "random",
        }
    }

    pub fn parse(s: &str) -> Option<Controller> {
        Controller::ALL.into_iter().find(|c| c.as_str() == s)
    }
}

/// The variation factors of one episode (TOTO §3.2): names from the task's catalogue
/// (`docs/simulator.md`), a location such as `front-left`, and the seed of everything random.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeConditions {
    pub task: String,
    pub target: String,
    pub material: String,
    pub location: String,
    pub seed: u64,
    #[serde(default = "one")]
    pub lighting_intensity: f32,
    #[serde(default = "thirty")]
    pub lighting_azimuth_deg: f32,
}

fn one() -> f32 {
    1.0
}
fn thirty() -> f32 {
    30.0
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeError {
    TooLarge(usize),
    Malformed(String),
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::TooLarge(n) => {
                write!(f, "message of {n} bytes exceeds the {MAX_CONTROL_BYTES}-byte limit")
            }
            DecodeError::Malformed(m) => write!(f, "malformed message: {m}"),
        }
    }
}

impl std::error::Error for DecodeError {}

fn decode<T: for<'de> Deserialize<'de>>(text: &str) -> Result<T, DecodeError> {
    if text.len() > MAX_CONTROL_BYTES {
        return Err(DecodeError::TooLarge(text.len()));
    }
    serde_json::from_str(text).map_err(|e| DecodeError::Malformed(e.to_string()))
}

impl WorkerMessage {
    pub fn decode(text: &str) -> Result<Self, DecodeError> {
        decode(text)
    }
    pub fn encode(&self) -> String {
        serde_json::to_string(self).expect("worker messages always serialise")
    }
}

impl ServerMessage {
    pub fn decode(text: &str) -> Result<Self, DecodeError> {
        decode(text)
    }
    pub fn encode(&self) -> String {
        serde_json::to_string(self).expect("server messages always serialise")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn round_trips_and_wire_shape() {
        let hello = WorkerMessage::Hello {
            protocol: VERSION,
            robot_type: "panda-sim".into(),
            tasks: vec!["pouring".into()],
            cameras: vec!["front".into()],
            sim: true,
            agent: "test".into(),
        };
        let text = hello.encode();
        assert!(text.starts_with(r#"{"type":"hello","protocol":9"#), "{text}");
        assert_eq!(WorkerMessage::decode(&text).unwrap(), hello);
        let hb = WorkerMessage::decode(r#"{"type":"heartbeat","seq":3,"busy":false}"#).unwrap();
        assert_eq!(hb, WorkerMessage::Heartbeat { seq: 3, busy: false });
        let w = ServerMessage::Welcome { robot_id: 1, name: "a".into(), heartbeat_interval_ms: 5 };
        assert_eq!(ServerMessage::decode(&w.encode()).unwrap(), w);
        let ack = ServerMessage::decode(r#"{"type":"result_ack","trial_id":9,"lease_id":"l-1"}"#).unwrap();
        assert_eq!(ack, ServerMessage::ResultAck { trial_id: 9, lease_id: "l-1".into() });
        assert!(ServerMessage::decode(r#"{"type":"result_ack","trial_id":9}"#).is_err(), "the lease is part of it");
    }

    #[test]
    fn episode_messages() {
        let text = r#"{"type":"record_episode","request_id":7,"controller":"expert","conditions":{"task":"pouring","target":"blue-round-bowl","material":"rice","location":"front-left","seed":3}}"#;
        let ServerMessage::RecordEpisode { request_id: 7, controller: Controller::Expert, conditions } =
            ServerMessage::decode(text).unwrap()
        else {
            panic!("not decoded as record_episode")
        };
        assert_eq!((conditions.seed, conditions.lighting_intensity, conditions.lighting_azimuth_deg), (3, 1.0, 30.0));
        let done = WorkerMessage::EpisodeRecorded { request_id: 7, episode_id: "e".into(), reward_g: Some(41.5), success: Some(true) };
        assert_eq!(WorkerMessage::decode(&done.encode()).unwrap(), done);
        assert!(ServerMessage::decode(&text.replace("expert", "telepathy")).is_err());
    }

    #[test]
    fn trial_policies_on_the_wire() {
        let c = r#""conditions":{"task":"pouring","target":"blue-round-bowl","material":"rice","location":"front-left","seed":3},"grid_version":1"#;
        let builtin = format!(
            r#"{{"type":"run_trial","trial_id":1,"lease_id":"l","submission_id":2,"policy":{{"kind":"builtin","controller":"random"}},{c}}}"#
        );
        let ServerMessage::RunTrial { policy: TrialPolicy::Builtin { controller: Controller::Random }, grid_version: 1, .. } =
            ServerMessage::decode(&builtin).unwrap()
        else {
            panic!("not a built-in trial")
        };
        let package = format!(
            r#"{{"type":"run_trial","trial_id":1,"lease_id":"l","submission_id":2,"policy":{{"kind":"package","url":"/p","sha256":"ab"}},{c}}}"#
        );
        assert!(matches!(ServerMessage::decode(&package).unwrap(), ServerMessage::RunTrial { policy: TrialPolicy::Package { .. }, .. }));
        // Version 1's shape, unknown kinds and controllers are refused.
        let v1 =
            format!(r#"{{"type":"run_trial","trial_id":1,"lease_id":"l","submission_id":2,"package_url":"/p","package_sha256":"ab",{c}}}"#);
        assert!(ServerMessage::decode(&v1).is_err());
        assert!(ServerMessage::decode(&builtin.replace("builtin", "remote")).is_err());
        assert!(ServerMessage::decode(&builtin.replace("random", "oracle")).is_err());
        // Version 6's, without the grid version, and a negative one.
        assert!(ServerMessage::decode(&builtin.replace(r#","grid_version":1"#, "")).is_err());
        assert!(ServerMessage::decode(&builtin.replace(r#""grid_version":1"#, r#""grid_version":-1"#)).is_err());
        assert_eq!(Controller::ALL.map(Controller::as_str).map(|s| Controller::parse(s).unwrap()), Controller::ALL);
    }

    #[test]
    fn trial_reports_carry_their_cause() {
        let stopped = WorkerMessage::TrialResult {
            trial_id: 1,
            lease_id: "l".into(),
            report: TrialReport::Finished {
                episode_id: "e".into(),
                reward_g: Some(3.0),
                success: Some(false),
                duration_ms: 4200,
                inference_ms: None,
                stop: Some(Stop { cause: TrialCause::Collision, detail: "the tool hit the table".into() }),
            },
        };
        let text = stopped.encode();
        assert!(text.contains(r#""stop":{"cause":"collision""#), "{text}");
        assert_eq!(WorkerMessage::decode(&text).unwrap(), stopped);
        // Version 2's reports still decode: no stop, and a policy failure's cause defaults.
        let v2 = r#"{"type":"trial_result","trial_id":1,"lease_id":"l","report":{"outcome":"policy_failed","error":"NaN"}}"#;
        assert!(matches!(
            WorkerMessage::decode(v2).unwrap(),
            WorkerMessage::TrialResult { report: TrialReport::PolicyFailed { cause: None, .. }, .. }
        ));
        for bad in [text.replace("collision", "meteor"), text.replace(r#""detail""#, r#""details""#)] {
            assert!(WorkerMessage::decode(&bad).is_err(), "{bad}");
        }
        for &c in TrialCause::ALL {
            assert_eq!(c.as_str().parse::<TrialCause>().unwrap(), c);
        }
    }

    #[test]
    fn refuses_unknown_malformed_and_oversized() {
        for bad in [
            "",
            "null",
            "{}",
            r#"{"type":"launch_missiles"}"#,
            r#"{"type":"heartbeat","seq":-1,"busy":false}"#,
            r#"{"type":"heartbeat","seq":1,"busy":false,"extra":1}"#,
            r#"{"type":"hello"}"#,
            "[1,2,3]",
        ] {
            assert!(matches!(WorkerMessage::decode(bad), Err(DecodeError::Malformed(_))), "{bad}");
        }
        let huge = format!(r#"{{"type":"heartbeat","seq":1,"busy":false,"pad":"{}"}}"#, "x".repeat(MAX_CONTROL_BYTES));
        assert!(matches!(WorkerMessage::decode(&huge), Err(DecodeError::TooLarge(_))));
    }

    #[test]
    fn teleop_messages_nest_their_requests() {
        use crate::teleop::{OperatorCommand, WorkerReport, WorkerRequest};
        let cmd = ServerMessage::Teleop {
            session_id: "s".into(),
            request: WorkerRequest::Command(OperatorCommand {
                seq: 1,
                sent_ms: 2.0,
                linear: [0.0; 3],
                angular: [0.0; 3],
                gripper: 1.0,
                deadman: false,
                rtt_ms: Some(3.0),
            }),
        };
        let text = cmd.encode();
        assert!(text.starts_with(r#"{"type":"teleop","session_id":"s","request":{"op":"command","seq":1"#), "{text}");
        assert_eq!(ServerMessage::decode(&text).unwrap(), cmd);
        let closed = WorkerMessage::Teleop { session_id: "s".into(), report: WorkerReport::Closed { reason: "bye".into() } };
        assert_eq!(WorkerMessage::decode(&closed.encode()).unwrap(), closed);
        assert!(ServerMessage::decode(&text.replace(r#""op":"command""#, r#""op":"self_destruct""#)).is_err());
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_text_never_panics(s in ".{0,2000}") {
            let _ = WorkerMessage::decode(&s);
            let _ = ServerMessage::decode(&s);
        }

        #[test]
        fn decoding_mutated_messages_never_panics(seq in any::<u64>(), busy in any::<bool>(), cut in 0usize..60, byte in any::<u8>()) {
            let mut text = WorkerMessage::Heartbeat { seq, busy }.encode().into_bytes();
            if cut < text.len() {
                text[cut] = byte;
            }
            if let Ok(s) = String::from_utf8(text) {
                let _ = WorkerMessage::decode(&s);
            }
        }
    }
}
