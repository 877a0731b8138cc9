//! Conditions for a demonstration an admin asks a simulated cell to record: training
//! objects and materials only (held-out ones stay unseen, TOTO §3.4), any location.

use portal_protocol::Task;
use portal_protocol::worker::EpisodeConditions;
use portal_sim::{Location, MATERIALS, TARGETS};

pub fn training_conditions(task: Task, seed: u64) -> EpisodeConditions {
    let targets: Vec<_> = TARGETS.iter().filter(|t| !t.held_out).collect();
    let materials: Vec<_> = MATERIALS.iter().filter(|m| !m.held_out).collect();
    // Seed bits pick the factors, so one seed always names one condition.
    let pick = |n: usize, shift: u32| ((seed >> shift) % n as u64) as usize;
    EpisodeConditions {
        task: task.to_string(),
        target: targets[pick(targets.len(), 0)].id.into(),
        material: materials[pick(materials.len(), 8)].id.into(),
        location: Location::ALL[pick(Location::ALL.len(), 16)].as_str().into(),
        seed,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    }
}
