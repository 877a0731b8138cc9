//! The benchmark's tasks (TOTO: scooping and pouring).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// Scoop granular material from a source bowl into a target bowl.
    Scooping,
    /// Pour granular material from a held cup into a target cup.
    Pouring,
}

impl Task {
    pub const ALL: [Task; 2] = [Task::Scooping, Task::Pouring];

    pub fn as_str(self) -> &'static str {
        match self {
            Task::Scooping => "scooping",
            Task::Pouring => "pouring",
        }
    }

    /// How long an episode of the task lasts for a controller without its own end (policies,
    /// the zero-action baseline), seconds; the scripted experts finish within it.
    pub fn horizon_s(self) -> f32 {
        match self {
            Task::Scooping => 15.0,
            Task::Pouring => 12.0,
        }
    }

    /// Grams in the target above which an episode counts as a success.
    pub fn success_threshold_g(self) -> f32 {
        match self {
            Task::Scooping => 20.0,
            Task::Pouring => 40.0,
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Task {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL.into_iter().find(|t| t.as_str() == s).ok_or_else(|| format!("unknown task {s:?} (expected scooping or pouring)"))
    }
}
