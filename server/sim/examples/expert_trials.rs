//! Runs the scripted expert over conditions and prints reward, success and speed.
use std::time::Instant;

use portal_protocol::Task;
use portal_sim::{Conditions, Location, Sim};

fn main() {
    let task: Task = std::env::args().nth(1).unwrap_or("scooping".into()).parse().unwrap();
    let n: usize = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(6);
    for i in 0..n {
        let loc = Location::ALL[i % 6];
        let c = Conditions::new(task, "white-square-bowl", "beans", loc, i as u64);
        let t0 = Instant::now();
        let mut sim = Sim::new(&c).unwrap();
        let setup = t0.elapsed();
        let t1 = Instant::now();
        let r = portal_sim::expert::run_episode(&mut sim);
        let wall = t1.elapsed().as_secs_f32();
        println!(
            "{task} {:>13} lost {:3} reward {:6.1} g of {:5.1} g  sim {:.1}s wall {:.2}s (setup {:.2}s) RTF {:.1}",
            loc.as_str(),
            sim.lost_particles(),
            r,
            sim.total_material_g(),
            sim.time(),
            wall,
            setup.as_secs_f32(),
            sim.time() / wall
        );
    }
}
