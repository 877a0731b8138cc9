//! Simulator real-time factor and scripted-expert success, per task.
//!
//! `cargo bench -p portal-sim --bench realtime [-- TRIALS]` runs the expert on TRIALS (default
//! 36) training conditions per task — every location × training target × two training
//! materials — rendering the default camera at the 10 Hz video rate, on one thread. The
//! baseline is real time: RTF = simulated seconds / wall seconds (median over trials), also
//! reported for the physics alone in the same run.

use std::time::Instant;

use portal_protocol::Task;
use portal_sim::camera::{CameraConfig, render};
use portal_sim::cell::success_threshold_g;
use portal_sim::expert::Expert;
use portal_sim::{Conditions, Location, MATERIALS, Sim, TARGETS};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let trials: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(36);
    let cam = CameraConfig::default();
    let targets: Vec<_> = TARGETS.iter().filter(|t| !t.held_out).collect();
    let materials: Vec<_> = MATERIALS.iter().filter(|m| !m.held_out).take(2).collect();
    println!("camera {}x{}, video frames at 10 Hz, {trials} trials per task", cam.width, cam.height);
    for task in Task::ALL {
        let (mut rtf_render, mut rtf_physics, mut successes, mut rewards) = (Vec::new(), Vec::new(), 0, Vec::new());
        for i in 0..trials {
            let loc = Location::ALL[i % 6];
            let target = targets[(i / 6) % targets.len()];
            let material = materials[(i / 18) % materials.len()];
            let c = Conditions::new(task, target.id, material.id, loc, i as u64);
            for with_camera in [false, true] {
                let mut sim = Sim::new(&c).unwrap();
                let expert = Expert::new(&sim);
                let t0 = Instant::now();
                while !expert.done(&sim) {
                    let a = expert.act(&sim);
                    sim.step(&a);
                    if with_camera && sim.steps() % 3 == 0 {
                        std::hint::black_box(render(&sim, &cam));
                    }
                }
                let rtf = sim.time() as f64 / t0.elapsed().as_secs_f64();
                if with_camera {
                    rtf_render.push(rtf);
                    let r = sim.reward_g();
                    rewards.push(r as f64);
                    if r > success_threshold_g(task) {
                        successes += 1;
                    }
                } else {
                    rtf_physics.push(rtf);
                }
            }
        }
        println!(
            "{task:>9}: RTF median {:.1}x with camera ({:.1}x physics only); expert success {successes}/{trials} = {:.0}% (threshold {} g), median reward {:.1} g",
            median(rtf_render),
            median(rtf_physics),
            100.0 * successes as f64 / trials as f64,
            success_threshold_g(task),
            median(rewards),
        );
    }
}
