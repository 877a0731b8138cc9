//! The states of submissions and their evaluation trials, stored as text under a `CHECK`
//! constraint (`migrations/*/0004_evaluation.sql`) and compared as variants, never as literals.

text_enum! {
    pub enum TrialState ("trial state") {
        Queued => "queued",
        /// Leased to a robot.
        Running => "running",
        /// The episode ran (to its end, or until the cell stopped the arm because of the policy).
        Finished => "finished",
        /// The policy broke it: counted, reward 0.
        Failed => "failed",
        /// The cell failed it `trial_max_attempts` times: never counted.
        RobotFault => "robot_fault",
        Cancelled => "cancelled",
        /// An admin's e-stop ended it while it ran: never counted; the admin re-queued it or
        /// dropped it (migration 0015).
        StoppedByAdmin => "stopped_by_admin",
    }
}

impl TrialState {
    /// Still to run or running.
    pub fn is_open(self) -> bool {
        matches!(self, TrialState::Queued | TrialState::Running)
    }

    /// An admin may put it back in the queue: it ended, and not because its submission was
    /// cancelled.
    pub fn can_requeue(self) -> bool {
        !self.is_open() && self != TrialState::Cancelled
    }

    /// Counts for the policy in its statistics (finished, or failed by the policy).
    pub fn counts(self) -> bool {
        matches!(self, TrialState::Finished | TrialState::Failed)
    }
}

text_enum! {
    /// Why a robot is out of service whatever its mode (`robots.hold`, under a `CHECK`
    /// constraint; no hold is NULL). Maintenance is a [`RobotMode`] since migration 0010.
    pub enum Hold ("robot hold") {
        /// A self-check failed; an admin clears it.
        Quarantined => "quarantined",
    }
}

text_enum! {
    /// What a robot is used for (`robots.mode`), set by admins (SPEC §4).
    pub enum RobotMode ("robot mode") {
        /// The scheduler may lease it trials.
        Evaluation => "evaluation",
        /// Operators drive it from the console; it is never leased a trial.
        Teleop => "teleop",
        /// Out of service.
        Maintenance => "maintenance",
    }
}

text_enum! {
    /// A console session and the control lock it holds (`teleop_sessions.state`).
    pub enum TeleopSessionState ("teleop session state") {
        /// Holds the robot's control lock until it expires or ends.
        Open => "open",
        Closed => "closed",
    }
}

text_enum! {
    pub enum SubmissionState ("submission state") {
        Validating => "validating",
        Rejected => "rejected",
        Queued => "queued",
        /// At least one trial has started.
        Running => "running",
        /// No trial left to run.
        Finished => "finished",
        Cancelled => "cancelled",
        /// Every trial was a robot fault.
        Failed => "failed",
    }
}

text_enum! {
    /// Why a queued submission's trials are not leased until its owner resumes it
    /// (migration 0023).
    pub enum PauseReason ("pause reason") {
        /// Its remote policy server could not be reached when trials started, several times in
        /// a row (`docs/remote-policies.md`).
        PolicyUnreachable => "policy_unreachable",
        /// Its policy is served by its owner's agent (`agent = true`), which has not connected
        /// and passed the submission's check yet.
        AwaitingAgent => "awaiting_agent",
    }
}

impl SubmissionState {
    /// Still being evaluated (or about to be): it may be cancelled, and it counts against the
    /// concurrent-submission quota.
    pub fn is_active(self) -> bool {
        matches!(self, SubmissionState::Queued | SubmissionState::Running)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_round_trip() {
        for &s in TrialState::ALL {
            assert_eq!(s.as_str().parse::<TrialState>().unwrap(), s);
            assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{s}\""));
        }
        for &s in SubmissionState::ALL {
            assert_eq!(s.as_str().parse::<SubmissionState>().unwrap(), s);
            assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{s}\""));
        }
        assert_eq!("done".parse::<TrialState>().unwrap_err().to_string(), "unknown trial state \"done\"");
        assert!("paused".parse::<SubmissionState>().is_err());
        for &m in RobotMode::ALL {
            assert_eq!(m.as_str().parse::<RobotMode>().unwrap(), m);
        }
        assert!("maintenance".parse::<Hold>().is_err(), "maintenance is a mode now");
        assert_eq!(TrialState::ALL.iter().filter(|s| s.counts()).count(), 2);
    }
}

text_enum! {
    /// Who sees a submission's leaderboard entry (`submissions.visibility`, migration 0013).
    pub enum EntryVisibility ("entry visibility") {
        /// Everyone, once finished: its board entry, page, trial results and videos.
        Public => "public",
        /// Its owner and admins only, ranked on a board only they see.
        Private => "private",
    }
}
