//! Each task's fixed grid of trial conditions (TOTO §3.4), the same for every submission so
//! results can be compared pair by pair: 3 locations seen in the training data and 3 unseen,
//! 3 seeds each, and for every (location, seed) one trial with a training object and material
//! and one with the held-out object and material. 18 trials on train locations, 18 on test.

use portal_protocol::Task;
use portal_store::NewCondition;

pub const SEEDS: [i64; 3] = [101, 202, 303];

/// The grid, from the task's one split definition (`portal_sim::split`). Lighting is nominal
/// in every trial.
pub fn conditions(task: Task) -> Vec<NewCondition> {
    let split = portal_sim::split::of(task);
    let seen_targets = split.seen_targets();
    let held_targets = split.held_out_targets();
    let seen_materials = split.seen_materials();
    let held_material = split.held_out_materials()[0];
    let task_offset = match task {
        Task::Scooping => 0,
        Task::Pouring => 1,
    };
    let mut out = Vec::new();
    for (side, locations) in [("train", split.train_locations), ("test", split.test_locations)] {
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
                        split: side.into(),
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
            let test_locations: std::collections::BTreeSet<_> =
                grid.iter().filter(|c| c.split == "test").map(|c| c.location.clone()).collect();
            assert_eq!(test_locations.len(), 3);
            assert!(grid.iter().filter(|c| c.split == "train").all(|c| !test_locations.contains(&c.location)));
            assert!(grid.iter().any(|c| c.material == "pasta"), "held-out material is evaluated");
            assert_eq!(grid, conditions(task), "deterministic");
            // The grid's sides are the split's: train rows are training conditions except for
            // the held-out object and material trials, and no test row is.
            let split = portal_sim::split::of(task);
            for c in &grid {
                let on_train_location = split.train_locations.iter().any(|l| l.as_str() == c.location);
                assert_eq!(on_train_location, c.split == "train");
            }
        }
    }
}
