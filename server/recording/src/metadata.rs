//! The `episode` metadata record: what an episode was (task, conditions, seed), who acted, and
//! how it went (timing, reward, stop). An MCAP metadata record is a map of strings, so the values
//! are text; the keys are named here once, and [`EpisodeMetadata`] reads them typed. Readers
//! treat every value as hostile: the recording comes from a robot's host.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

// The conditions, the same for every kind of episode.
pub const TASK: &str = "task";
pub const TARGET: &str = "target";
pub const MATERIAL: &str = "material";
pub const LOCATION: &str = "location";
pub const LIGHTING_INTENSITY: &str = "lighting_intensity";
pub const LIGHTING_AZIMUTH_DEG: &str = "lighting_azimuth_deg";
pub const SEED: &str = "seed";

// Who and what recorded it.
/// Collection method: `expert`, `policy`, `teleop` or `replay`.
pub const SOURCE: &str = "source";
/// The policy or operator that acted.
pub const ACTOR: &str = "actor";
pub const ROBOT: &str = "robot";
/// The cameras, comma-separated.
pub const CAMERAS: &str = "cameras";
pub const CONTROL_HZ: &str = "control_hz";
pub const VIDEO_HZ: &str = "video_hz";
/// The evaluation trial and submission an episode is the recording of.
pub const TRIAL_ID: &str = "trial_id";
pub const SUBMISSION_ID: &str = "submission_id";

// What produced it (`portal_protocol::provenance`): the cell's class and software, the
// worker's build, and the policy's bytes.
pub const CELL_CLASS: &str = "cell_class";
pub const SIMULATOR: &str = "simulator";
pub const SIMULATOR_VERSION: &str = "simulator_version";
pub const PHYSICS_FINGERPRINT: &str = "physics_fingerprint";
pub const DRIVER: &str = "driver";
pub const DRIVER_VERSION: &str = "driver_version";
pub const CALIBRATION: &str = "calibration";
pub const WORKER_VERSION: &str = "worker_version";
pub const WORKER_COMMIT: &str = "worker_commit";
/// The SHA-256 of a trial's policy package, or `builtin:<controller>` for a built-in one.
pub const POLICY: &str = "policy";
/// The version of the task's grid of trial conditions a trial is part of.
pub const GRID_VERSION: &str = "grid_version";

/// The longest provenance value a reader believes: names, versions, commits and hashes are
/// all far shorter.
const MAX_PROVENANCE_CHARS: usize = 128;

/// The `episode` metadata naming a cell's software.
pub fn software(s: &portal_protocol::provenance::CellSoftware) -> [(&'static str, String); 3] {
    use portal_protocol::provenance::CellSoftware as S;
    match s {
        S::Simulator { name, version, fingerprint } => {
            [(SIMULATOR, name.clone()), (SIMULATOR_VERSION, version.clone()), (PHYSICS_FINGERPRINT, fingerprint.clone())]
        }
        S::Driver { name, version, calibration } => {
            [(DRIVER, name.clone()), (DRIVER_VERSION, version.clone()), (CALIBRATION, calibration.clone())]
        }
    }
}

/// The `episode` metadata naming the build of the worker that recorded it.
pub fn worker_build(b: &portal_protocol::build::Build) -> [(&'static str, String); 2] {
    [(WORKER_VERSION, b.version.clone()), (WORKER_COMMIT, b.commit.clone())]
}

// How it went.
pub const STEPS: &str = "steps";
pub const FRAMES: &str = "frames";
pub const DURATION_S: &str = "duration_s";
pub const REWARD_G: &str = "reward_g";
pub const SUCCESS_THRESHOLD_G: &str = "success_threshold_g";
pub const SUCCESS: &str = "success";
pub const STEP_LATENCY_MAX_MS: &str = "step_latency_max_ms";
pub const WALL_TIME_MS: &str = "wall_time_ms";
pub const INFERENCE_MS_MEAN: &str = "inference_ms_mean";
pub const POLICY_QUERIES: &str = "policy_queries";
/// A remote policy's trial (`docs/remote-policies.md`): the SHA-256 of the metadata frame its
/// server sent (which server, and which build of it, answered), and its queries' round trips
/// and bytes (each query's are on `/policy/query`).
pub const REMOTE_METADATA_SHA256: &str = "remote_metadata_sha256";
pub const REMOTE_ROUND_TRIP_MS_P50: &str = "remote_round_trip_ms_p50";
pub const REMOTE_ROUND_TRIP_MS_P99: &str = "remote_round_trip_ms_p99";
pub const REMOTE_SENT_BYTES: &str = "remote_sent_bytes";
pub const REMOTE_RECEIVED_BYTES: &str = "remote_received_bytes";
/// The deepest the arm went into anything, as the cell measured it.
pub const DEEPEST_CONTACT: &str = "deepest_contact";
/// The strongest force the table or a container put on the arm, as the cell measured it.
pub const STRONGEST_CONTACT: &str = "strongest_contact";
/// Why the cell stopped the episode early, and the details.
pub const STOP_CAUSE: &str = "stop_cause";
pub const STOP_DETAIL: &str = "stop_detail";

// Teleoperated takes.
/// The console session the take was recorded in (the portal takes the operator from it).
pub const TELEOP_SESSION: &str = "teleop_session";
pub const TAKE: &str = "take";
pub const OUTCOME: &str = "outcome";
pub const END_REASON: &str = "end_reason";
pub const NOTES: &str = "notes";
/// Whether the reward was measured by the cell (else the operator entered it).
pub const REWARD_MEASURED: &str = "reward_measured";
pub const COMMANDS_APPLIED: &str = "commands_applied";
pub const STEPS_CLAMPED: &str = "steps_clamped";
pub const RTT_P50_MS: &str = "rtt_p50_ms";
pub const RTT_P95_MS: &str = "rtt_p95_ms";
pub const RTT_P99_MS: &str = "rtt_p99_ms";
pub const RTT_SAMPLES: &str = "rtt_samples";
pub const FRAMES_DROPPED: &str = "frames_dropped";
pub const FRAMES_DELIVERED: &str = "frames_delivered";
pub const COMMANDS_DROPPED: &str = "commands_dropped";
// Policy-assisted takes (`source = assisted`; `policy` names the package or controller).
/// The policy as the console chose it, e.g. `submission #12`.
pub const ASSIST_POLICY: &str = "assist_policy";
/// Steps the operator drove (held the deadman), and steps the policy drove.
pub const INTERVENTION_STEPS: &str = "intervention_steps";
pub const POLICY_STEPS: &str = "policy_steps";
/// Why the policy stopped driving for good, if it did (it finished, or failed).
pub const ASSIST_ENDED: &str = "assist_ended";

/// Steps the safety filter held still for `reason` (`steps_held_<reason>`).
pub fn steps_held(reason: &str) -> String {
    format!("steps_held_{reason}")
}

/// The highest nominal video rate a reader believes; anything above is a hostile value.
const MAX_VIDEO_HZ: f64 = 120.0;

/// An `episode` metadata record. Serialises as the plain string map it is (the catalogue keeps
/// it as JSON).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EpisodeMetadata(BTreeMap<String, String>);

impl EpisodeMetadata {
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets `key`; a later value replaces an earlier one.
    pub fn set(&mut self, key: impl Into<String>, value: impl Into<String>) -> &mut Self {
        self.0.insert(key.into(), value.into());
        self
    }

    /// Sets every pair, in order.
    pub fn extend<K: Into<String>, V: Into<String>>(&mut self, pairs: impl IntoIterator<Item = (K, V)>) -> &mut Self {
        for (k, v) in pairs {
            self.set(k, v);
        }
        self
    }

    /// The value as written.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).map(String::as_str)
    }

    /// The value trimmed, when it is not empty.
    pub fn text(&self, key: &str) -> Option<&str> {
        self.get(key).map(str::trim).filter(|v| !v.is_empty())
    }

    /// A whole number.
    pub fn int(&self, key: &str) -> Option<i64> {
        self.text(key)?.parse().ok()
    }

    /// A finite number.
    pub fn number(&self, key: &str) -> Option<f64> {
        self.text(key)?.parse::<f64>().ok().filter(|v| v.is_finite())
    }

    pub fn trial_id(&self) -> Option<i64> {
        self.int(TRIAL_ID)
    }

    pub fn submission_id(&self) -> Option<i64> {
        self.int(SUBMISSION_ID)
    }

    /// The nominal control rate, when it is a positive number.
    pub fn control_hz(&self) -> Option<f64> {
        self.number(CONTROL_HZ).filter(|h| *h > 0.0)
    }

    /// The nominal rate of the camera or video frames, when it is believable.
    pub fn video_hz(&self) -> Option<f64> {
        self.number(VIDEO_HZ).filter(|h| *h > 0.0 && *h <= MAX_VIDEO_HZ)
    }

    /// A provenance value: present, at most [`MAX_PROVENANCE_CHARS`] and printable.
    fn provenance(&self, key: &str) -> Option<String> {
        let v = self.text(key)?;
        (v.chars().count() <= MAX_PROVENANCE_CHARS && !v.chars().any(char::is_control)).then(|| v.to_owned())
    }

    /// The cell software the recording names, when it names all of a simulator's or a
    /// driver's values (and not a mix of both).
    pub fn cell_software(&self) -> Option<portal_protocol::provenance::CellSoftware> {
        use portal_protocol::provenance::CellSoftware as S;
        let sim = (self.provenance(SIMULATOR), self.provenance(SIMULATOR_VERSION), self.provenance(PHYSICS_FINGERPRINT));
        let driver = (self.provenance(DRIVER), self.provenance(DRIVER_VERSION), self.provenance(CALIBRATION));
        match (sim, driver) {
            ((Some(name), Some(version), Some(fingerprint)), (None, None, None)) => Some(S::Simulator { name, version, fingerprint }),
            ((None, None, None), (Some(name), Some(version), Some(calibration))) => Some(S::Driver { name, version, calibration }),
            _ => None,
        }
    }

    /// The build of the worker that recorded it.
    pub fn worker_build(&self) -> Option<portal_protocol::build::Build> {
        Some(portal_protocol::build::Build { version: self.provenance(WORKER_VERSION)?, commit: self.provenance(WORKER_COMMIT)? })
    }

    pub fn grid_version(&self) -> Option<u32> {
        self.text(GRID_VERSION)?.parse().ok()
    }

    /// The collection method the file says it was recorded by.
    pub fn source(&self) -> Option<portal_protocol::EpisodeSource> {
        self.get(SOURCE)?.parse().ok()
    }

    /// An operator's take from the console: teleoperated, or policy-assisted.
    pub fn is_take(&self) -> bool {
        self.source().is_some_and(portal_protocol::EpisodeSource::is_take)
    }

    pub fn entries(&self) -> &BTreeMap<String, String> {
        &self.0
    }

    pub fn into_entries(self) -> BTreeMap<String, String> {
        self.0
    }
}

impl From<BTreeMap<String, String>> for EpisodeMetadata {
    fn from(map: BTreeMap<String, String>) -> Self {
        EpisodeMetadata(map)
    }
}

impl<K: Into<String>, V: Into<String>> FromIterator<(K, V)> for EpisodeMetadata {
    fn from_iter<I: IntoIterator<Item = (K, V)>>(pairs: I) -> Self {
        let mut m = EpisodeMetadata::new();
        m.extend(pairs);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_read_typed_and_hostile_ones_are_nothing() {
        let m: EpisodeMetadata =
            [(TRIAL_ID, " 42 "), (SUBMISSION_ID, "4x"), (CONTROL_HZ, "30"), (VIDEO_HZ, "1e9"), (SOURCE, "teleop"), (NOTES, "  ")]
                .into_iter()
                .collect();
        assert_eq!((m.trial_id(), m.submission_id()), (Some(42), None));
        assert_eq!((m.control_hz(), m.video_hz()), (Some(30.0), None));
        assert!(m.is_take());
        assert_eq!((m.get(NOTES), m.text(NOTES)), (Some("  "), None));
        assert_eq!(serde_json::to_string(&m).unwrap(), serde_json::to_string(m.entries()).unwrap());
        assert_eq!(steps_held("deadman"), "steps_held_deadman");
    }

    #[test]
    fn provenance_reads_back_what_was_written_and_nothing_half_or_hostile() {
        use portal_protocol::provenance::CellSoftware;
        let sim = CellSoftware::Simulator { name: "portal-sim".into(), version: "0.1.0".into(), fingerprint: "sha256:ab".into() };
        let build = portal_protocol::build::Build::this();
        let mut m = EpisodeMetadata::new();
        m.extend(software(&sim)).extend(worker_build(&build)).extend([(GRID_VERSION, "1"), (CELL_CLASS, "panda-sim")]);
        assert_eq!((m.cell_software(), m.worker_build(), m.grid_version()), (Some(sim), Some(build), Some(1)));
        // A driver's values beside a simulator's name neither.
        let driver = CellSoftware::Driver {
            name: "franka".into(),
            version: "2".into(),
            calibration: portal_protocol::provenance::UNDECLARED.into(),
        };
        let mut both = m.clone();
        both.extend(software(&driver));
        assert_eq!(both.cell_software(), None);
        let mut real = EpisodeMetadata::new();
        real.extend(software(&driver));
        assert_eq!(real.cell_software(), Some(driver));
        // Half a simulator, an overlong or a control-character value, a negative grid: nothing.
        for (key, value) in [(SIMULATOR_VERSION, ""), (PHYSICS_FINGERPRINT, &"f".repeat(129)), (SIMULATOR, "sim\u{7}")] {
            let mut bad = m.clone();
            bad.set(key, value);
            assert_eq!(bad.cell_software(), None, "{key}={value:?}");
        }
        m.set(WORKER_COMMIT, "abc\ndef").set(GRID_VERSION, "-1");
        assert_eq!((m.worker_build(), m.grid_version()), (None, None));
    }
}
