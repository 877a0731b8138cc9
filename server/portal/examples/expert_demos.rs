//! Records the starter release's scripted-expert demonstrations of a task (the same seeds and
//! training conditions as `datasets::starter`) as MCAP files, in this process and on all
//! cores: with `policy_grid`, the quick loop for trying a change to a task on a learner without
//! a portal. `cargo run --release -p portal --example expert_demos -- scooping 50 out/`
use portal_protocol::Task;
use portal_worker::SimRobot;
use portal_worker::episode::{self, Driver, Provenance};

fn main() {
    let mut args = std::env::args().skip(1);
    let task: Task = args.next().unwrap_or("scooping".into()).parse().expect("a task");
    let n: u32 = args.next().unwrap_or("50".into()).parse().expect("a count");
    let out = std::path::PathBuf::from(args.next().unwrap_or("demos".into()));
    std::fs::create_dir_all(&out).unwrap();
    let seeds = portal::datasets::starter::seeds(task, n);
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let mut rows: Vec<String> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let (seeds, out) = (&seeds, &out);
                s.spawn(move || {
                    let mut rows = Vec::new();
                    for (i, seed) in seeds.iter().enumerate().skip(k).step_by(threads) {
                        let conditions = portal::episodes::demo::training_conditions(task, *seed as u64);
                        let mut robot = SimRobot::new(task);
                        let provenance = Provenance { robot: "sim".into(), actor: "expert_demos".into(), extra: vec![] };
                        let path = out.join(format!("{i:03}.mcap"));
                        let o =
                            episode::run_with(&mut robot, &mut Driver::Expert, &conditions, &provenance, &path, None).expect("an episode");
                        rows.push(format!(
                            "{i:03} {seed} {:>13} {:>18} {:>8} {:6.1} g {:4} steps {}",
                            conditions.location,
                            conditions.target,
                            conditions.material,
                            o.reward_g.unwrap_or(f32::NAN),
                            o.steps,
                            o.stop.map(|s| s.detail).unwrap_or_default()
                        ));
                    }
                    rows
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    rows.sort();
    for r in &rows {
        println!("{r}");
    }
}
