//! What the portal and its workers know of a robot family, by the family of its cell class
//! (`panda` for `panda-sim` and `panda-real`): the control rate a console is told, and the
//! limits every operator command and, on a real cell, every policy action is kept within.
//! The family's joint limits and kinematics are `portal_sim::kinematics` (the Panda's). A
//! family without a profile cannot be teleoperated or driven: its limits are unknown.

use crate::CellClass;
use crate::teleop::Limits;

#[derive(Debug, Clone, PartialEq)]
pub struct RobotProfile {
    pub family: &'static str,
    pub control_hz: f32,
    pub limits: Limits,
}

/// Every family the portal can drive.
pub const PROFILES: &[RobotProfile] = &[RobotProfile { family: "panda", control_hz: 30.0, limits: Limits::PANDA }];

/// The profile of `class`'s family, if it has one.
pub fn profile(class: &CellClass) -> Option<&'static RobotProfile> {
    PROFILES.iter().find(|p| p.family == class.family())
}

/// The profile of a robot announced as `robot_type` (simulated or not).
pub fn profile_of(robot_type: &str) -> Option<&'static RobotProfile> {
    CellClass::of(robot_type, false).ok().as_ref().and_then(profile)
}

/// Why a family without a profile cannot be driven.
pub fn no_profile(class: &CellClass) -> String {
    let known: Vec<&str> = PROFILES.iter().map(|p| p.family).collect();
    format!(
        "the portal knows no limits or kinematics for {} robots (it knows: {}), so it cannot drive one",
        class.family(),
        known.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_family_is_found_whatever_the_class_says_of_it() {
        assert_eq!(profile(&CellClass::sim_default()).map(|p| p.control_hz), Some(30.0));
        assert_eq!(profile_of("Panda-Real").map(|p| p.family), Some("panda"));
        assert!(profile_of("ur5").is_none());
        assert!(no_profile(&"ur5-real".parse().unwrap()).contains("no limits or kinematics for ur5 robots (it knows: panda)"));
    }
}
