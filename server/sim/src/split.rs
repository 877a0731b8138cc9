//! The train/test split of each task (TOTO §3.4), defined once: which target locations,
//! objects and materials appear in training data and which are held out for evaluation.
//! The evaluation grid, the demonstration sampler, the experts' tests and dataset releases
//! all read it from here.

use portal_protocol::Task;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::conditions::{Lighting, Location, MATERIALS, Material, TARGETS, TargetObject};

/// Which side of the split a condition is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Seen in training data.
    Train,
    /// Held out: only evaluation trials may use it.
    Test,
}

impl Side {
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Train => "train",
            Side::Test => "test",
        }
    }
}

/// One task's split.
#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    pub train_locations: [Location; 3],
    pub test_locations: [Location; 3],
}

/// The split of `task`. Both tasks hold out the same locations; objects and materials are
/// held out by their `held_out` flag in the catalogue.
pub fn of(_task: Task) -> Split {
    Split {
        train_locations: [Location::FrontLeft, Location::FrontCentre, Location::BackRight],
        test_locations: [Location::FrontRight, Location::BackLeft, Location::BackCentre],
    }
}

/// Lighting of demonstrations varies within this range (intensity) around the nominal
/// azimuth ± this many degrees; evaluation trials use the nominal lighting.
pub const DEMO_LIGHT_INTENSITY: (f32, f32) = (0.8, 1.2);
pub const DEMO_LIGHT_AZIMUTH_SPREAD_DEG: f32 = 30.0;

impl Split {
    pub fn seen_targets(&self) -> Vec<&'static TargetObject> {
        TARGETS.iter().filter(|t| !t.held_out).collect()
    }

    pub fn held_out_targets(&self) -> Vec<&'static TargetObject> {
        TARGETS.iter().filter(|t| t.held_out).collect()
    }

    pub fn seen_materials(&self) -> Vec<&'static Material> {
        MATERIALS.iter().filter(|m| !m.held_out).collect()
    }

    pub fn held_out_materials(&self) -> Vec<&'static Material> {
        MATERIALS.iter().filter(|m| m.held_out).collect()
    }

    /// Why a condition may not appear outside evaluation, or `None` when it is a training
    /// condition (seen location, object and material). Unknown names are held out too.
    pub fn held_out_reason(&self, target: &str, material: &str, location: &str) -> Option<String> {
        if !self.train_locations.iter().any(|l| l.as_str() == location) {
            return Some(format!("location {location:.40} is held out for evaluation"));
        }
        if !self.seen_targets().iter().any(|t| t.id == target) {
            return Some(format!("target {target:.40} is held out for evaluation"));
        }
        if !self.seen_materials().iter().any(|m| m.id == material) {
            return Some(format!("material {material:.40} is held out for evaluation"));
        }
        None
    }

    /// A training condition for a demonstration, chosen by `seed` (the same seed always
    /// names the same condition): seen target, material and location, varied lighting.
    pub fn training_sample(&self, seed: u64) -> (&'static TargetObject, &'static Material, Location, Lighting) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6465_6d6f);
        let targets = self.seen_targets();
        let materials = self.seen_materials();
        let target = targets[rng.random_range(0..targets.len())];
        let material = materials[rng.random_range(0..materials.len())];
        let location = self.train_locations[rng.random_range(0..self.train_locations.len())];
        let nominal = Lighting::default();
        let lighting = Lighting {
            intensity: rng.random_range(DEMO_LIGHT_INTENSITY.0..=DEMO_LIGHT_INTENSITY.1),
            azimuth_deg: nominal.azimuth_deg + rng.random_range(-DEMO_LIGHT_AZIMUTH_SPREAD_DEG..=DEMO_LIGHT_AZIMUTH_SPREAD_DEG),
        };
        (target, material, location, lighting)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_partition_and_samples_stay_on_the_training_side() {
        for task in Task::ALL {
            let s = of(task);
            let mut all: Vec<_> = s.train_locations.iter().chain(&s.test_locations).map(|l| l.as_str()).collect();
            all.sort();
            all.dedup();
            assert_eq!(all.len(), Location::ALL.len(), "every location on exactly one side");
            assert!(!s.held_out_targets().is_empty() && !s.held_out_materials().is_empty());
            let mut lights = std::collections::BTreeSet::new();
            for seed in 0..200 {
                let (t, m, l, light) = s.training_sample(seed);
                assert_eq!(s.held_out_reason(t.id, m.id, l.as_str()), None);
                assert_eq!(s.training_sample(seed).3, light, "seeded");
                assert!((DEMO_LIGHT_INTENSITY.0..=DEMO_LIGHT_INTENSITY.1).contains(&light.intensity));
                lights.insert((light.intensity * 100.0) as i32);
            }
            assert!(lights.len() > 10, "lighting varies across demonstrations");
            assert!(s.held_out_reason("white-square-bowl", "beans", "back-left").is_some());
            assert!(s.held_out_reason("red-wide-bowl", "beans", "front-left").is_some());
            assert!(s.held_out_reason("white-square-bowl", "pasta", "front-left").is_some());
            assert!(s.held_out_reason("unknown", "beans", "front-left").is_some());
        }
    }
}
