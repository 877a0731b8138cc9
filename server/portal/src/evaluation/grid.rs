//! Each task's fixed grid of trial conditions (TOTO §3.4), the same for every submission so
//! results can be compared pair by pair: 3 locations seen in the training data and 3 unseen,
//! 3 seeds each, and for every (location, seed) one trial with a training object and material
//! and one with the held-out object and material. 18 trials on train locations, 18 on test.

use portal_protocol::Task;
use portal_store::NewCondition;

pub const SEEDS: [i64; 3] = [101, 202, 303];

/// The grid's version, recorded with every trial's result: raised with any change to
/// [`conditions`], so results on two grids are never compared (a unit test pins the grid's
/// contents to this number).
pub const VERSION: u32 = 1;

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

/// Whether every target of the grid comes with one material only: then a breakdown's material
/// rows only regroup its target rows (a material's row holds the trials of its targets' rows).
pub fn targets_pair_materials(task: Task) -> bool {
    let mut by_target = std::collections::HashMap::<String, std::collections::BTreeSet<String>>::new();
    for c in conditions(task) {
        by_target.entry(c.target).or_default().insert(c.material);
    }
    by_target.values().all(|s| s.len() == 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_pairs_each_target_with_one_material() {
        for task in Task::ALL {
            assert!(targets_pair_materials(task), "{task}: the pages say the two factors group the same trials");
        }
    }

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
            // Changing the grid without raising VERSION would put results of two grids on one
            // board: raise VERSION, then pin the new contents here.
            use sha2::Digest;
            let mut h = sha2::Sha256::new();
            for c in &grid {
                h.update(format!("{}|{}|{}|{}|{}|{}\n", c.position, c.split, c.target, c.material, c.location, c.seed));
            }
            let pinned = match (VERSION, task) {
                (1, Task::Scooping) => "1b7ae6017c7a71e0dead22b90083628a6042104f48cd7f20caca807f1edb1163",
                (1, Task::Pouring) => "0b57207527d5f01878579bd341a6d9c70c9adfd3176be4fdf3c85d7e99c87db2",
                (v, _) => panic!("pin grid version {v}'s contents"),
            };
            assert_eq!(hex::encode(h.finalize()), pinned, "{task}'s grid changed: raise grid::VERSION");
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
