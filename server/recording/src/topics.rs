//! Topic and schema names: the only place they are spelled. Readers match on [`Topic`], never on
//! text.

use std::fmt;

pub const JOINT_STATES: &str = "/robot/joint_states";
pub const COMMAND: &str = "/robot/command";
pub const REWARD: &str = "/task/reward";
pub const POLICY_QUERY: &str = "/policy/query";
pub const TELEOP_COMMAND: &str = "/teleop/command";

pub const COMPRESSED_IMAGE_SCHEMA: &str = "foxglove.CompressedImage";
pub const JOINT_STATE_SCHEMA: &str = "portal.JointState";
pub const JOINT_COMMAND_SCHEMA: &str = "portal.JointCommand";
pub const REWARD_SCHEMA: &str = "portal.Reward";
pub const POLICY_QUERY_SCHEMA: &str = "portal.PolicyQuery";
pub const TELEOP_COMMAND_SCHEMA: &str = "portal.TeleopCommand";

/// The name of the one metadata record every recording carries.
pub const EPISODE_METADATA: &str = "episode";

/// A recording's channel, by what it carries. Cameras are named by the cell (`front`, …);
/// `/video/<name>/rgb` is the evaluation video rendered for people, not an observation, so
/// catalogues, QA and exports (which read [`Topic::CameraRgb`]) leave it alone.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    JointStates,
    Command,
    Reward,
    PolicyQuery,
    TeleopCommand,
    CameraRgb(String),
    CameraDepth(String),
    VideoRgb(String),
    /// A topic this version does not know: counted and kept, never interpreted.
    Other(String),
}

impl Topic {
    pub fn parse(topic: &str) -> Topic {
        let named = |prefix: &str, suffix: &str| {
            topic.strip_prefix(prefix).and_then(|t| t.strip_suffix(suffix)).filter(|n| !n.is_empty() && !n.contains('/')).map(str::to_owned)
        };
        match topic {
            JOINT_STATES => Topic::JointStates,
            COMMAND => Topic::Command,
            REWARD => Topic::Reward,
            POLICY_QUERY => Topic::PolicyQuery,
            TELEOP_COMMAND => Topic::TeleopCommand,
            _ => {
                if let Some(n) = named("/camera/", "/rgb") {
                    Topic::CameraRgb(n)
                } else if let Some(n) = named("/camera/", "/depth") {
                    Topic::CameraDepth(n)
                } else if let Some(n) = named("/video/", "/rgb") {
                    Topic::VideoRgb(n)
                } else {
                    Topic::Other(topic.to_owned())
                }
            }
        }
    }

    /// The schema a channel of this topic is written with (none for unknown topics).
    pub fn schema(&self) -> Option<&'static str> {
        Some(match self {
            Topic::JointStates => JOINT_STATE_SCHEMA,
            Topic::Command => JOINT_COMMAND_SCHEMA,
            Topic::Reward => REWARD_SCHEMA,
            Topic::PolicyQuery => POLICY_QUERY_SCHEMA,
            Topic::TeleopCommand => TELEOP_COMMAND_SCHEMA,
            Topic::CameraRgb(_) | Topic::CameraDepth(_) | Topic::VideoRgb(_) => COMPRESSED_IMAGE_SCHEMA,
            Topic::Other(_) => return None,
        })
    }

    /// A camera's colour or depth images (not the evaluation video).
    pub fn is_camera(&self) -> bool {
        matches!(self, Topic::CameraRgb(_) | Topic::CameraDepth(_))
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Topic::JointStates => f.write_str(JOINT_STATES),
            Topic::Command => f.write_str(COMMAND),
            Topic::Reward => f.write_str(REWARD),
            Topic::PolicyQuery => f.write_str(POLICY_QUERY),
            Topic::TeleopCommand => f.write_str(TELEOP_COMMAND),
            Topic::CameraRgb(n) => write!(f, "/camera/{n}/rgb"),
            Topic::CameraDepth(n) => write!(f, "/camera/{n}/depth"),
            Topic::VideoRgb(n) => write!(f, "/video/{n}/rgb"),
            Topic::Other(t) => f.write_str(t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_reads_back_as_itself() {
        for t in [
            Topic::JointStates,
            Topic::Command,
            Topic::Reward,
            Topic::PolicyQuery,
            Topic::TeleopCommand,
            Topic::CameraRgb("front".into()),
            Topic::CameraDepth("wrist".into()),
            Topic::VideoRgb("front".into()),
            Topic::Other("/diagnostics".into()),
        ] {
            assert_eq!(Topic::parse(&t.to_string()), t);
        }
        assert_eq!(Topic::parse("/camera//rgb"), Topic::Other("/camera//rgb".into()));
        assert_eq!(Topic::parse("/camera/a/b/rgb"), Topic::Other("/camera/a/b/rgb".into()));
        assert_eq!(Topic::CameraRgb("front".into()).schema(), Some(COMPRESSED_IMAGE_SCHEMA));
    }
}
