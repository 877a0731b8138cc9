//! Simulator real-time factor and scripted-expert success, per task.
//!
//! `cargo bench -p portal-sim --bench realtime [-- TRIALS]` runs the expert on every training
//! condition of the task's split (3 seen locations × 3 seen targets × 3 seen materials = 27,
//! or the first TRIALS of them), rendering the default camera at the 10 Hz video rate, on one
//! thread. The baseline is real time: RTF = simulated seconds / wall seconds (median over
//! trials), also reported for the physics alone and for an evaluation trial's rendering (the
//! front camera and the 320 × 240 video camera, both at 10 Hz) in the same run. It also reports how deep the
//! arm and tool went into the table or a container and the strongest contact force on them
//! (over all trials).
//! Then, per material, the same three RTFs and the grain count: how the cost grows with the
//! number of grains the physics moves.

use std::time::Instant;

use portal_protocol::Task;
use portal_sim::camera::{CameraConfig, Renderer};
use portal_sim::cell::success_threshold_g;
use portal_sim::expert::Expert;
use portal_sim::{Conditions, Sim};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let limit: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(usize::MAX);
    let cam = CameraConfig::default();
    let video = CameraConfig::video();
    println!("camera {}x{} (+ video {}x{} in trials), frames at 10 Hz", cam.width, cam.height, video.width, video.height);
    for task in Task::ALL {
        let split = portal_sim::split::of(task);
        let mut conditions = Vec::new();
        for loc in split.train_locations {
            for target in split.seen_targets() {
                for material in split.seen_materials() {
                    conditions.push(Conditions::new(task, target.id, material.id, loc, conditions.len() as u64));
                }
            }
        }
        conditions.truncate(limit);
        let trials = conditions.len();
        let (mut rtf_render, mut rtf_physics, mut rtf_trial, mut successes, mut rewards, mut deepest, mut strongest) =
            (Vec::new(), Vec::new(), Vec::new(), 0, Vec::new(), 0f32, 0f32);
        // Per material, in first-seen order: (material, grains, [physics, camera, camera + video]).
        let mut by_material: Vec<(String, usize, [Vec<f64>; 3])> = Vec::new();
        for c in &conditions {
            // 0: physics only, 1: the front camera (a demonstration), 2: camera and video (a trial).
            for cameras in 0..3 {
                let with_camera = cameras > 0;
                let mut sim = Sim::new(c).unwrap();
                let expert = Expert::new(&sim);
                // As a cell renders an episode: each camera keeps its fixed scene between frames.
                let (mut front, mut hd) = (Renderer::new(cam), Renderer::new(video));
                let t0 = Instant::now();
                while !expert.done(&sim) {
                    let a = expert.act(&sim);
                    sim.step(&a);
                    if with_camera && sim.steps().is_multiple_of(3) {
                        std::hint::black_box(front.render(&sim));
                        if cameras == 2 {
                            std::hint::black_box(hd.render(&sim));
                        }
                    }
                }
                let rtf = sim.time() as f64 / t0.elapsed().as_secs_f64();
                let row = match by_material.iter().position(|(m, ..)| *m == c.material) {
                    Some(i) => i,
                    None => {
                        by_material.push((c.material.clone(), sim.particle_count(), Default::default()));
                        by_material.len() - 1
                    }
                };
                by_material[row].2[cameras].push(rtf);
                if cameras == 2 {
                    rtf_trial.push(rtf);
                } else if with_camera {
                    rtf_render.push(rtf);
                    let r = sim.reward_g();
                    rewards.push(r as f64);
                    if r > success_threshold_g(task) {
                        successes += 1;
                    }
                    deepest = deepest.max(sim.deepest_contact().map_or(0.0, |c| c.depth_m));
                    strongest = strongest.max(sim.strongest_contact().map_or(0.0, |c| c.force_n));
                } else {
                    rtf_physics.push(rtf);
                }
            }
        }
        println!(
            "{task:>9}: RTF median {:.1}x with camera, {:.1}x with camera and video ({:.1}x physics only); expert success {successes}/{trials} = {:.0}% (threshold {} g), median reward {:.1} g, deepest contact {:.0} mm, strongest {:.1} N",
            median(rtf_render),
            median(rtf_trial),
            median(rtf_physics),
            100.0 * successes as f64 / trials as f64,
            success_threshold_g(task),
            median(rewards),
            deepest * 1000.0,
            strongest,
        );
        for (material, grains, [physics, camera, trial]) in by_material {
            let n = physics.len();
            println!(
                "{:>11} {material} ({grains} grains, {n} trials): RTF median {:.1}x with camera, {:.1}x with camera and video, {:.1}x physics only",
                "",
                median(camera),
                median(trial),
                median(physics),
            );
        }
    }
}
