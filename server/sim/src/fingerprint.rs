//! The simulator's physics fingerprint: one hash that changes whenever anything that changes
//! the cell's dynamics or rendering changes. Results carry it, so a board never mixes physics.
//!
//! Listing parameters by hand would miss the one literal nobody remembered, so the fingerprint
//! is also of behaviour: each task's fixed probe scene (every material's grains settled, then
//! the scripted expert driving it for a second) hashed bit for bit after every control step,
//! with a rendered camera frame at the end. The declared parameters (control rate, the
//! materials, the targets, the video camera) are hashed too, so a change to one of them shows
//! even where the probe would not touch it. The simulator is deterministic, so computing it
//! again gives the same fingerprint.

use std::sync::OnceLock;

use portal_protocol::Task;
use sha2::{Digest, Sha256};

use crate::camera::{CameraConfig, render};
use crate::expert::Expert;
use crate::{CONTROL_HZ, Conditions, Location, MATERIALS, Sim, TARGETS};

/// The simulator's name, as results record it.
pub const SIMULATOR: &str = "portal-sim";
/// The simulator's version: the workspace's crate version.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// Control steps each probe runs: one second.
const PROBE_STEPS: usize = 30;

/// This build's fingerprint, `sha256:` and 64 hex digits; computed once per process (about a
/// second: a settled scene per task and material).
pub fn physics() -> &'static str {
    static FINGERPRINT: OnceLock<String> = OnceLock::new();
    FINGERPRINT.get_or_init(compute)
}

fn compute() -> String {
    let mut h = Sha256::new();
    let declared = format!(
        "control_hz={CONTROL_HZ:?};materials={MATERIALS:?};targets={TARGETS:?};video_camera={:?};arch={}",
        CameraConfig::video(),
        std::env::consts::ARCH
    );
    h.update(declared.as_bytes());
    for task in Task::ALL {
        for material in MATERIALS {
            let conditions = Conditions::new(task, TARGETS[0].id, material.id, Location::FrontCentre, 0);
            match Sim::new(&conditions) {
                Ok(sim) => probe(&mut h, sim),
                Err(e) => h.update(format!("{task}/{}: {e}", material.id).as_bytes()),
            }
        }
    }
    format!("sha256:{}", hex::encode(h.finalize()))
}

fn probe(h: &mut Sha256, mut sim: Sim) {
    h.update(sim.state_digest().to_le_bytes());
    let expert = Expert::new(&sim);
    for _ in 0..PROBE_STEPS {
        sim.step(&expert.act(&sim));
        h.update(sim.state_digest().to_le_bytes());
    }
    h.update(sim.reward_g().to_bits().to_le_bytes());
    let frame = render(&sim, &CameraConfig::video());
    h.update(&frame.rgb);
    for d in &frame.depth_mm {
        h.update(d.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fingerprint_is_stable_and_sees_the_physics() {
        let a = compute();
        assert!(a.starts_with("sha256:") && a.len() == 7 + 64, "{a}");
        assert_eq!(a, compute(), "the same build, the same fingerprint");
        assert_eq!(physics(), a);
        // Another probe (one step more) is another fingerprint: the probe's states enter it.
        let mut h = Sha256::new();
        let sim = Sim::new(&Conditions::new(Task::Pouring, TARGETS[0].id, MATERIALS[0].id, Location::FrontCentre, 0)).unwrap();
        probe(&mut h, sim);
        let mut h2 = Sha256::new();
        let mut sim = Sim::new(&Conditions::new(Task::Pouring, TARGETS[0].id, MATERIALS[0].id, Location::FrontCentre, 0)).unwrap();
        sim.step(&Expert::new(&sim).act(&sim));
        probe(&mut h2, sim);
        assert_ne!(h.finalize(), h2.finalize());
    }
}
