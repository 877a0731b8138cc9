//! Wire types shared by the portal server and its clients.
//!
//! Everything that crosses a process boundary as JSON is defined here once, so the server,
//! the robot worker and the tests agree on field names by construction.

/// An enum stored and sent as text: its variants, each with its text, and `ALL`, `as_str`,
/// `Display`, `FromStr` and `TryFrom<String>` (for `#[sqlx(try_from = "String")]`).
/// Unknown text is an [`UnknownValue`] naming what was expected.
macro_rules! text_enum {
    ($(#[$meta:meta])* pub enum $name:ident ($what:literal) { $($(#[$vmeta:meta])* $variant:ident => $text:literal,)+ }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
        #[serde(rename_all = "snake_case")]
        pub enum $name {
            $($(#[$vmeta])* $variant,)+
        }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$variant,)+];

            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = $crate::UnknownValue;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                $name::ALL.iter().copied().find(|v| v.as_str() == s).ok_or_else(|| $crate::UnknownValue { what: $what, value: s.to_owned() })
            }
        }

        impl TryFrom<String> for $name {
            type Error = $crate::UnknownValue;

            fn try_from(s: String) -> Result<Self, Self::Error> {
                s.parse()
            }
        }
    };
}

/// Text that names no variant of a [`text_enum!`] type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownValue {
    pub what: &'static str,
    pub value: String,
}

impl std::fmt::Display for UnknownValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "unknown {} {:?}", self.what, self.value.chars().take(40).collect::<String>())
    }
}

impl std::error::Error for UnknownValue {}

pub mod api;
pub mod build;
pub mod cell;
pub mod dataset;
pub mod provenance;
pub mod robot;
pub mod role;
pub mod state;
pub mod task;
pub mod teleop;
pub mod text;
pub mod time;
pub mod worker;

pub use cell::CellClass;
pub use dataset::{DataSplit, EpisodeQuality, EpisodeSource, QaStatus, ReleaseState, ReviewState};
pub use role::Role;
pub use state::{EntryVisibility, Hold, PauseReason, RobotMode, SubmissionState, TeleopSessionState, TrialState};
pub use task::Task;
