//! Conditions for a demonstration an admin asks a simulated cell to record: a training
//! condition of the task's split (seen object, material and location, TOTO §3.4) with varied
//! lighting, chosen by the seed.

use portal_protocol::Task;
use portal_protocol::worker::EpisodeConditions;

pub fn training_conditions(task: Task, seed: u64) -> EpisodeConditions {
    let (target, material, location, lighting) = portal_sim::split::of(task).training_sample(seed);
    EpisodeConditions {
        task: task.to_string(),
        target: target.id.into(),
        material: material.id.into(),
        location: location.as_str().into(),
        seed,
        lighting_intensity: lighting.intensity,
        lighting_azimuth_deg: lighting.azimuth_deg,
    }
}
