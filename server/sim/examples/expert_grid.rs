//! Runs the scripted expert on every training condition of a task (on all cores) and prints
//! each episode's reward, success and deepest contact: the quick loop for tuning an expert.
//! `cargo run -p portal-sim --example expert_grid -- scooping [all]` (`all`: every location,
//! target and material, held-out ones included, as the expert baseline meets them on a board).
use portal_protocol::Task;
use portal_sim::cell::success_threshold_g;
use portal_sim::{Conditions, Sim};

fn main() {
    let task: Task = std::env::args().nth(1).unwrap_or("scooping".into()).parse().expect("a task");
    let split = portal_sim::split::of(task);
    let all = std::env::args().nth(2).as_deref() == Some("all");
    let mut conditions = Vec::new();
    let locations = if all { portal_sim::Location::ALL.to_vec() } else { split.train_locations.to_vec() };
    let targets: Vec<_> = if all { portal_sim::TARGETS.iter().collect() } else { split.seen_targets() };
    let materials: Vec<_> = if all { portal_sim::MATERIALS.iter().collect() } else { split.seen_materials() };
    for loc in locations {
        for t in &targets {
            for m in &materials {
                conditions.push(Conditions::new(task, t.id, m.id, loc, 11 + conditions.len() as u64));
            }
        }
    }
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let chunks: Vec<Vec<Conditions>> = (0..threads).map(|i| conditions.iter().skip(i).step_by(threads).cloned().collect()).collect();
    let results: Vec<(Conditions, f32, f32, String)> = std::thread::scope(|s| {
        let handles: Vec<_> = chunks
            .into_iter()
            .map(|chunk| {
                s.spawn(move || {
                    chunk
                        .into_iter()
                        .map(|c| {
                            let mut sim = Sim::new(&c).unwrap();
                            let r = portal_sim::expert::run_episode(&mut sim);
                            let (depth, what) = sim.deepest_contact().map_or((0.0, String::new()), |d| (d.depth_m, d.to_string()));
                            (c, r, depth, what)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let mut ok = 0;
    for (c, r, depth, what) in &results {
        let success = *r > success_threshold_g(task);
        ok += usize::from(success);
        println!(
            "{:>13} {:>18} {:>8} reward {:6.1} g {} deepest {:5.1} mm {}",
            c.location.as_str(),
            c.target,
            c.material,
            r,
            if success { "ok  " } else { "FAIL" },
            depth * 1000.0,
            what
        );
    }
    println!("{task}: {ok}/{} succeeded", results.len());
}
