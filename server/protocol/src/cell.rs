//! Cell classes (SPEC §4): a robot type and whether the cell is simulated, e.g. `panda-sim` or
//! `panda-real`. A submission is evaluated on one class and ranked on that class's board only:
//! results of different classes are never pooled, averaged or paired.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// `<family>-sim` or `<family>-real`, the family being lower-case letters, digits and `-`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema)]
#[serde(try_from = "String", into = "String")]
pub struct CellClass(String);

impl CellClass {
    /// The built-in simulator's class: every task's default board.
    pub const SIM_DEFAULT: &'static str = "panda-sim";
    const MAX_LEN: usize = 64;

    pub fn sim_default() -> Self {
        CellClass(Self::SIM_DEFAULT.to_owned())
    }

    /// The class of a robot of `robot_type` (e.g. `panda`, `Panda-Sim`), simulated or real.
    /// A `-sim`/`-real` suffix on the type is the family's, not a second marker.
    pub fn of(robot_type: &str, sim: bool) -> Result<Self, UnknownCellClass> {
        let t = robot_type.trim().to_ascii_lowercase();
        let family = t.strip_suffix("-sim").or_else(|| t.strip_suffix("-real")).unwrap_or(&t);
        format!("{family}-{}", if sim { "sim" } else { "real" }).parse()
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn is_sim(&self) -> bool {
        self.0.ends_with("-sim")
    }

    /// The robot family, e.g. `panda`.
    pub fn family(&self) -> &str {
        self.0.strip_suffix("-sim").or_else(|| self.0.strip_suffix("-real")).unwrap_or(&self.0)
    }

    /// What the class says in a sentence, e.g. "simulated panda".
    pub fn describe(&self) -> String {
        match self.0.strip_suffix("-sim") {
            Some(f) => format!("simulated {f}"),
            None => format!("real {}", self.0.strip_suffix("-real").unwrap_or(&self.0)),
        }
    }
}

impl fmt::Display for CellClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownCellClass(pub String);

impl fmt::Display for UnknownCellClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{:?} is not a cell class (expected a robot type and -sim or -real, e.g. panda-sim)",
            self.0.chars().take(70).collect::<String>()
        )
    }
}

impl std::error::Error for UnknownCellClass {}

impl FromStr for CellClass {
    type Err = UnknownCellClass;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || UnknownCellClass(s.to_owned());
        let family = s.strip_suffix("-sim").or_else(|| s.strip_suffix("-real")).ok_or_else(bad)?;
        let family_ok = !family.is_empty()
            && !family.starts_with('-')
            && !family.ends_with('-')
            && family.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-');
        if !family_ok || s.len() > Self::MAX_LEN {
            return Err(bad());
        }
        Ok(CellClass(s.to_owned()))
    }
}

impl TryFrom<String> for CellClass {
    type Error = UnknownCellClass;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<CellClass> for String {
    fn from(c: CellClass) -> String {
        c.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_from_robot_types() {
        assert_eq!(CellClass::of("panda-sim", true).unwrap().as_str(), "panda-sim");
        assert_eq!(CellClass::of("Panda", false).unwrap().as_str(), "panda-real");
        assert_eq!(CellClass::of("panda", true).unwrap(), CellClass::sim_default());
        // A sim worker cannot claim a real class by its type name, nor the other way round.
        assert_eq!(CellClass::of("panda-real", true).unwrap().as_str(), "panda-sim");
        assert_eq!(CellClass::of("panda-sim", false).unwrap().as_str(), "panda-real");
        assert_eq!(CellClass::of("ur5e", false).unwrap().describe(), "real ur5e");
        assert!(CellClass::sim_default().is_sim());
        for bad in ["", "panda", "-sim", "a b-sim", "Panda-sim", "<x>-real", "x--sim", &format!("{}-sim", "a".repeat(64))] {
            assert!(bad.parse::<CellClass>().is_err(), "{bad}");
        }
        assert!(CellClass::of("my robot", true).is_err());
        assert_eq!(serde_json::to_string(&CellClass::sim_default()).unwrap(), "\"panda-sim\"");
        assert!(serde_json::from_str::<CellClass>("\"panda\"").is_err());
    }
}
