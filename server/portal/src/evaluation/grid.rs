//! Each task's fixed grid of trial conditions (TOTO §3.4), the same for every submission so
//! results can be compared pair by pair: 3 locations seen in the training data and 3 unseen,
//! 3 seeds each, and for every (location, seed) one trial with a training object and material
//! and one with the held-out object and material. 18 trials on train locations, 18 on test.

use portal_protocol::Task;
use portal_sim::{Location, MATERIALS, TARGETS};
use portal_store::NewCondition;

pub const TRAIN_LOCATIONS: [Location; 3] = [Location::FrontLeft, Location::FrontCentre, Location::BackRight];
pub const TEST_LOCATIONS: [Location; 3] = [Location::FrontRight, Location::BackLeft, Location::BackCentre];
pub const SEEDS: [i64; 3] = [101, 202, 303];

pub fn conditions(task: Task) -> Vec<NewCondition> {
    let seen_targets: Vec<_> = TARGETS.iter().filter(|t| !t.held_out).collect();
    let held_targets: Vec<_> = TARGETS.iter().filter(|t| t.held_out).collect();
    let seen_materials: Vec<_> = MATERIALS.iter().filter(|m| !m.held_out).collect();
    let held_material = MATERIALS.iter().find(|m| m.held_out).expect("a held-out material");
    let task_offset = match task {
        Task::Scooping => 0,
        Task::Pouring => 1,
    };
    let mut out = Vec::new();
    for (split, locations) in [("train", TRAIN_LOCATIONS), ("test", TEST_LOCATIONS)] {
        for (li, location) in locations.iter().enumerate() {
            for (si, seed) in SEEDS.iter().enumerate() {
                let k = li * SEEDS.len() + si + task_offset;
                let variants = [
                    (seen_targets[k % seen_targets.len()].id, seen_materials[k % seen_materials.len()].id),
                    (held_targets[k % held_targets.len()].id, held_material.id),
                ];
                for (target, material) in variants {
                    out.push(NewCondition {
                        position: out.len() as i64,
                        split: split.into(),
                        target: target.into(),
                        material: material.into(),
                        location: location.as_str().into(),
                        seed: seed + task_offset as i64 * 1000,
                    });
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirty_six_trials_half_on_unseen_locations() {
        for task in Task::ALL {
            let grid = conditions(task);
            assert_eq!(grid.len(), 36);
            assert_eq!(grid.iter().filter(|c| c.split == "train").count(), 18);
            let test_locations: std::collections::BTreeSet<_> = grid.iter().filter(|c| c.split == "test").map(|c| c.location.clone()).collect();
            assert_eq!(test_locations.len(), 3);
            assert!(grid.iter().filter(|c| c.split == "train").all(|c| !test_locations.contains(&c.location)));
            assert!(grid.iter().any(|c| c.material == "pasta"), "held-out material is evaluated");
            assert_eq!(grid, conditions(task), "deterministic");
        }
    }
}
