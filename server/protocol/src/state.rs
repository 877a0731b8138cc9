//! The states of submissions and their evaluation trials, stored as text under a `CHECK`
//! constraint (`migrations/*/0004_evaluation.sql`) and compared as variants, never as literals.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrialState {
    Queued,
    /// Leased to a robot.
    Running,
    /// The episode ran (to its end, or until the cell stopped the arm because of the policy).
    Finished,
    /// The policy broke it: counted, reward 0.
    Failed,
    /// The cell failed it `trial_max_attempts` times: never counted.
    RobotFault,
    Cancelled,
}

impl TrialState {
    pub const ALL: [TrialState; 6] =
        [TrialState::Queued, TrialState::Running, TrialState::Finished, TrialState::Failed, TrialState::RobotFault, TrialState::Cancelled];

    pub fn as_str(self) -> &'static str {
        match self {
            TrialState::Queued => "queued",
            TrialState::Running => "running",
            TrialState::Finished => "finished",
            TrialState::Failed => "failed",
            TrialState::RobotFault => "robot_fault",
            TrialState::Cancelled => "cancelled",
        }
    }

    /// Still to run or running.
    pub fn is_open(self) -> bool {
        matches!(self, TrialState::Queued | TrialState::Running)
    }

    /// Counts for the policy in its statistics (finished, or failed by the policy).
    pub fn counts(self) -> bool {
        matches!(self, TrialState::Finished | TrialState::Failed)
    }
}

impl fmt::Display for TrialState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownTrialState(pub String);

impl fmt::Display for UnknownTrialState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "unknown state {:?}", self.0.chars().take(40).collect::<String>())
    }
}

impl std::error::Error for UnknownTrialState {}

impl FromStr for TrialState {
    type Err = UnknownTrialState;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TrialState::ALL.into_iter().find(|t| t.as_str() == s).ok_or_else(|| UnknownTrialState(s.to_owned()))
    }
}

impl TryFrom<String> for TrialState {
    type Error = UnknownTrialState;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SubmissionState {
    Validating,
    Rejected,
    Queued,
    /// At least one trial has started.
    Running,
    /// No trial left to run.
    Finished,
    Cancelled,
    /// Every trial was a robot fault.
    Failed,
}

impl SubmissionState {
    pub const ALL: [SubmissionState; 7] = [
        SubmissionState::Validating,
        SubmissionState::Rejected,
        SubmissionState::Queued,
        SubmissionState::Running,
        SubmissionState::Finished,
        SubmissionState::Cancelled,
        SubmissionState::Failed,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            SubmissionState::Validating => "validating",
            SubmissionState::Rejected => "rejected",
            SubmissionState::Queued => "queued",
            SubmissionState::Running => "running",
            SubmissionState::Finished => "finished",
            SubmissionState::Cancelled => "cancelled",
            SubmissionState::Failed => "failed",
        }
    }

    /// Still being evaluated (or about to be): it may be cancelled, and it counts against the
    /// concurrent-submission quota.
    pub fn is_active(self) -> bool {
        matches!(self, SubmissionState::Queued | SubmissionState::Running)
    }
}

impl fmt::Display for SubmissionState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for SubmissionState {
    type Err = UnknownTrialState;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        SubmissionState::ALL.into_iter().find(|t| t.as_str() == s).ok_or_else(|| UnknownTrialState(s.to_owned()))
    }
}

impl TryFrom<String> for SubmissionState {
    type Error = UnknownTrialState;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trial_states_round_trip() {
        for s in TrialState::ALL {
            assert_eq!(s.as_str().parse::<TrialState>().unwrap(), s);
            assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{s}\""));
        }
        assert!("done".parse::<TrialState>().is_err());
        assert_eq!(TrialState::ALL.iter().filter(|s| s.counts()).count(), 2);
        for s in SubmissionState::ALL {
            assert_eq!(s.as_str().parse::<SubmissionState>().unwrap(), s);
        }
        assert!("paused".parse::<SubmissionState>().is_err());
    }
}
