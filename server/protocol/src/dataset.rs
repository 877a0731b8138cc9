//! The episode catalogue's query and dataset releases (SPEC §6): what `GET /api/v1/episodes`
//! takes and what `GET /api/v1/datasets…` answers.

use serde::{Deserialize, Deserializer, Serialize};
use utoipa::{IntoParams, ToSchema};

text_enum! {
    /// How an episode was collected (`episodes.source`, RoboNet's "collection method").
    pub enum EpisodeSource ("collection method") {
        /// A scripted expert demonstration.
        Expert => "expert",
        /// A policy's rollout (evaluation trials and baselines).
        Policy => "policy",
        /// Driven by an operator from the browser console.
        Teleop => "teleop",
        /// A recorded action sequence played back.
        Replay => "replay",
        /// A policy drove and an operator corrected it from the console (each step records
        /// who drove, `intervention`).
        Assisted => "assisted",
    }
}

impl EpisodeSource {
    /// An operator's take from the console (their own, reviewed on its quality metrics).
    pub fn is_take(self) -> bool {
        matches!(self, EpisodeSource::Teleop | EpisodeSource::Assisted)
    }
}

text_enum! {
    /// The result of the checks run when a recording is uploaded (`episodes.qa_status`).
    pub enum QaStatus ("QA status") {
        Passed => "passed",
        Failed => "failed",
    }
}

text_enum! {
    /// Whether a catalogued episode may enter a release (`episodes.review`): set on ingest from
    /// QA and the episode's quality metrics ([`EpisodeQuality`]), changed by admins on the
    /// review page. Releases take accepted episodes only.
    pub enum ReviewState ("review state") {
        Accepted => "accepted",
        Rejected => "rejected",
        NeedsReview => "needs_review",
    }
}

impl ReviewState {
    /// How people read it.
    pub fn label(self) -> &'static str {
        match self {
            ReviewState::Accepted => "accepted",
            ReviewState::Rejected => "rejected",
            ReviewState::NeedsReview => "needs review",
        }
    }
}

/// Per-episode quality metrics, measured on ingest from the recording and its link
/// statistics (`episodes.quality`, `meta/episodes` of an export). A metric that does not
/// apply to the episode (no camera link, no earlier takes to compare with) is absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EpisodeQuality {
    /// Length against the median length of the same task's accepted takes (1.0 = typical).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_ratio: Option<f64>,
    /// Root-mean-square jerk of the joint positions, rad/s³.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jerk_rms: Option<f64>,
    /// Share of control steps in which no joint moved.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub idle_share: Option<f64>,
    /// Share of camera frames the console link dropped on the way to the operator.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dropped_frame_share: Option<f64>,
    /// Share of control steps that came more than twice the nominal period after the one
    /// before (the loop or the link stalled).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_spike_share: Option<f64>,
    /// The operator link's 99th-percentile round trip, ms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rtt_p99_ms: Option<f64>,
    /// Share of control steps in which the operator, not a policy, drove (policy-assisted
    /// takes only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intervention_share: Option<f64>,
    /// The steps the operator drove, counted (policy-assisted takes only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intervention_steps: Option<u64>,
    /// How far the recorded command times were from the export's fixed-rate grid, ms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resampling_error_max_ms: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resampling_error_mean_ms: Option<f64>,
}

/// A reviewer's decision (`POST /api/v1/episodes/{id}/review`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReviewDecision {
    pub state: ReviewState,
    /// Why, shown beside the state (at most 500 characters).
    #[serde(default)]
    pub note: String,
}

text_enum! {
    /// A release's life (`releases.state`): built in the background, then published in one
    /// transaction; a failed or interrupted build keeps its row for the record, its files are
    /// deleted and its name and version are free again.
    pub enum ReleaseState ("release state") {
        Building => "building",
        Published => "published",
        Failed => "failed",
    }
}

text_enum! {
    /// Which frozen list of a release an episode is on (`release_episodes.split`).
    pub enum DataSplit ("split") {
        Train => "train",
        /// Also the task's offline-metric set (TOTO §6.4) once the release is published.
        Validation => "validation",
    }
}

/// Form fields arrive as empty strings when left blank: those mean "no filter".
fn blank_none<'de, D: Deserializer<'de>, T: std::str::FromStr>(d: D) -> Result<Option<T>, D::Error>
where
    T::Err: std::fmt::Display,
{
    // Query strings give text; JSON (a release's stored filter) gives numbers and booleans.
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Text(String),
        Flag(bool),
        Int(i64),
        Float(f64),
    }
    let s = Option::<Raw>::deserialize(d)?.map(|r| match r {
        Raw::Text(s) => s,
        Raw::Flag(b) => b.to_string(),
        Raw::Int(i) => i.to_string(),
        Raw::Float(f) => f.to_string(),
    });
    match s.as_deref().map(str::trim) {
        None | Some("") => Ok(None),
        Some(v) => v.parse().map(Some).map_err(serde::de::Error::custom),
    }
}

/// The catalogue's filters (`GET /api/v1/episodes`, the `/episodes` page and a release's
/// selection). Every field is optional; an unknown name is refused, so a misspelt filter
/// never silently matches everything.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct EpisodeQuery {
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub task: Option<crate::Task>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    #[param(value_type = Option<String>)]
    pub cell_class: Option<crate::CellClass>,
    /// Robot name.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub robot: Option<String>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub target: Option<String>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub material: Option<String>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub location: Option<String>,
    /// Collection method.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub source: Option<EpisodeSource>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub success: Option<bool>,
    /// Reward at least this many grams.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub reward_min: Option<f64>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub reward_max: Option<f64>,
    /// Length in control steps, at least.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub steps_min: Option<i64>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub steps_max: Option<i64>,
    /// The policy or operator that acted, as recorded.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub actor: Option<String>,
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub qa: Option<QaStatus>,
    /// Review state (`accepted`, `rejected`, `needs_review`).
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub review: Option<ReviewState>,
    /// Recorded on or after this UTC date (`YYYY-MM-DD`).
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub from: Option<String>,
    /// Recorded on or before this UTC date (`YYYY-MM-DD`).
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub to: Option<String>,
    /// Only episodes of this published release, `name@version`.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub release: Option<String>,
    /// The `next_cursor` of the previous page.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub cursor: Option<String>,
    /// At most 500; default 50.
    #[serde(default, deserialize_with = "blank_none", skip_serializing_if = "Option::is_none")]
    pub limit: Option<i64>,
}

/// One page of the catalogue, newest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EpisodePage {
    pub episodes: Vec<crate::api::EpisodeInfo>,
    /// Pass as `cursor` for the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// The seven datasheet sections of a dataset card (Gebru et al., "Datasheets for Datasets").
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DatasetCard {
    pub motivation: String,
    pub composition: String,
    pub collection_process: String,
    pub preprocessing: String,
    pub uses: String,
    pub distribution: String,
    pub maintenance: String,
}

impl DatasetCard {
    /// Each section's title and text, in datasheet order.
    pub fn sections(&self) -> [(&'static str, &str); 7] {
        [
            ("Motivation", &self.motivation),
            ("Composition", &self.composition),
            ("Collection process", &self.collection_process),
            ("Preprocessing", &self.preprocessing),
            ("Uses", &self.uses),
            ("Distribution", &self.distribution),
            ("Maintenance", &self.maintenance),
        ]
    }
}

/// What an admin asks for (`POST /api/v1/datasets`): the filter's matches at training
/// conditions, plus `include`, minus `exclude`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewRelease {
    pub name: String,
    /// Semantic version, `MAJOR.MINOR.PATCH`.
    pub version: String,
    /// SPDX licence identifier, e.g. `CC-BY-4.0`.
    pub license: String,
    pub card: DatasetCard,
    /// Which catalogue episodes to take (`{}` takes all); omitted, only `include` is taken.
    #[serde(default)]
    pub filter: Option<EpisodeQuery>,
    /// Episode ids added to the filter's matches.
    #[serde(default)]
    pub include: Vec<String>,
    /// Episode ids taken out.
    #[serde(default)]
    pub exclude: Vec<String>,
    /// Share of each task's new episodes put on the validation split, in percent (default 20).
    #[serde(default)]
    pub validation_percent: Option<u8>,
}

/// Which episodes a release holds and how it splits them, as it was asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Selection {
    pub filter: Option<EpisodeQuery>,
    pub include: Vec<String>,
    pub exclude: Vec<String>,
    pub validation_percent: u8,
}

/// One file of a release, as listed in its manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ManifestFile {
    /// Path inside the release, e.g. `lerobot/meta/info.json`.
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
    /// Where it downloads from (byte ranges honoured).
    pub url: String,
}

/// TOTO Table 1 for one task of a release.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TaskStats {
    pub task: String,
    pub episodes: u64,
    pub train: u64,
    pub validation: u64,
    /// Control steps in all episodes (rows of the LeRobot export).
    pub frames: u64,
    pub mean_length_steps: f64,
    pub mean_length_s: f64,
    /// Among episodes whose success is known.
    pub success_rate: Option<f64>,
    pub mean_reward_g: Option<f64>,
    /// Collection method → episodes.
    pub by_source: std::collections::BTreeMap<String, u64>,
    pub by_material: std::collections::BTreeMap<String, u64>,
    pub by_location: std::collections::BTreeMap<String, u64>,
    pub by_target: std::collections::BTreeMap<String, u64>,
    /// People who drove the release's human-collected takes, and how many takes those are.
    #[serde(default)]
    pub operators: u64,
    #[serde(default)]
    pub takes: u64,
    /// Of those, the policy-assisted takes, and the control steps their operators drove
    /// (interventions).
    #[serde(default)]
    pub assisted_takes: u64,
    #[serde(default)]
    pub interventions: u64,
    /// Episodes the selection matched that review kept out, by review state
    /// (`rejected`, `needs_review`).
    #[serde(default)]
    pub left_out_by_review: std::collections::BTreeMap<String, u64>,
}

/// Episodes added and removed against the previous published version of the same dataset.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Changelog {
    pub previous: Option<String>,
    pub added: Vec<String>,
    pub removed: Vec<String>,
}

/// One episode of a release, frozen as it was when the release was built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReleaseEpisodeInfo {
    /// `episode_index` in the LeRobot export.
    pub index: i64,
    pub id: String,
    pub split: DataSplit,
    pub task: String,
    pub source: EpisodeSource,
    pub target: String,
    pub material: String,
    pub location: String,
    pub success: Option<bool>,
    pub reward_g: Option<f64>,
    pub steps: i64,
    pub sha256: String,
}

/// A dataset release (`GET /api/v1/datasets`, `/api/v1/datasets/{name}/{version}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReleaseInfo {
    pub name: String,
    pub version: String,
    pub state: ReleaseState,
    pub license: String,
    pub card: DatasetCard,
    pub selection: Selection,
    pub episodes: u64,
    pub bytes: u64,
    /// What the build is doing, and how far it is, while it is building; why it failed.
    pub progress: Option<BuildProgress>,
    pub error: Option<String>,
    pub stats: Vec<TaskStats>,
    pub changelog: Option<Changelog>,
    /// UTC, ISO 8601.
    pub created_at: String,
    pub published_at: Option<String>,
    /// This release's page.
    pub url: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BuildProgress {
    pub stage: String,
    pub done: u64,
    pub total: u64,
}

/// A published release with its manifest and episode list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ReleaseManifest {
    #[serde(flatten)]
    pub release: ReleaseInfo,
    pub files: Vec<ManifestFile>,
    pub split_episodes: Vec<ReleaseEpisodeInfo>,
}

/// Dataset names: lower-case letters, digits and dashes, starting with a letter or digit.
pub fn valid_dataset_name(name: &str) -> bool {
    let b = name.as_bytes();
    !b.is_empty()
        && b.len() <= 64
        && b[0].is_ascii_alphanumeric()
        && b.iter().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == b'-')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_take_blank_fields_as_absent_and_refuse_unknown_names() {
        let q: EpisodeQuery = serde_json::from_value(serde_json::json!({"task": "scooping", "material": "", "success": "true"})).unwrap();
        assert_eq!(q.task, Some(crate::Task::Scooping));
        assert_eq!((q.material.as_deref(), q.success), (None, Some(true)));
        assert!(serde_json::from_value::<EpisodeQuery>(serde_json::json!({"tsak": "scooping"})).is_err());
        assert!(serde_json::from_value::<EpisodeQuery>(serde_json::json!({"source": "dream"})).is_err());
        assert!(serde_json::from_value::<EpisodeQuery>(serde_json::json!({"limit": "many"})).is_err());
        let round: EpisodeQuery = serde_json::from_str(&serde_json::to_string(&q).unwrap()).unwrap();
        assert_eq!(round, q);
    }

    #[test]
    fn review_decisions_take_known_states_only() {
        let d: ReviewDecision = serde_json::from_str(r#"{"state":"needs_review"}"#).unwrap();
        assert_eq!((d.state, d.note.as_str()), (ReviewState::NeedsReview, ""));
        for bad in [r#"{"state":"maybe"}"#, r#"{"state":"accepted","by":"me"}"#, r#"{"note":"x"}"#, "[]"] {
            assert!(serde_json::from_str::<ReviewDecision>(bad).is_err(), "{bad}");
        }
        assert_eq!(serde_json::to_string(&ReviewState::NeedsReview).unwrap(), r#""needs_review""#);
    }

    #[test]
    fn dataset_names() {
        assert!(valid_dataset_name("toto-sim") && valid_dataset_name("a1"));
        for bad in ["", "-x", "Toto", "a b", "a/b", "../x", &"x".repeat(65)] {
            assert!(!valid_dataset_name(bad), "{bad}");
        }
    }
}
