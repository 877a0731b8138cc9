//! Runs an ONNX policy package (or `expert`, the scripted expert) on a task's whole trial grid
//! in the simulator, in this process and on all cores, and prints each trial's reward and
//! stop: what the board would show, trial for trial, in seconds and without a portal; the
//! quick loop for checking what a change to the physics does to a trained learner.
//! `cargo run --release -p portal --example policy_grid -- policy.tar scooping`; with
//! `KEEP=dir`, each trial's MCAP recording is kept there as `<position>.mcap` (three digits).
//! `-- expert scooping --starter 50` runs the starter release's first 50 demonstrations
//! instead (its seeds and training conditions, `datasets::starter`): with `KEEP=demos/`, what
//! `clients/python/tools/train_on_mcaps.py` trains a learner on.
use portal_protocol::Task;
use portal_protocol::worker::EpisodeConditions;
use portal_worker::SimRobot;
use portal_worker::episode::{self, Driver, PolicyDriver, Provenance};

/// The episodes to run: how each is labelled in the output, and its conditions.
fn episodes(task: Task, starter: Option<u32>) -> Vec<(String, EpisodeConditions)> {
    let labelled = |first: String, c: EpisodeConditions| (format!("{first:>13} {:>13} {:>18} {:>8}", c.location, c.target, c.material), c);
    match starter {
        Some(n) => portal::datasets::starter::seeds(task, n)
            .into_iter()
            .map(|seed| labelled(seed.to_string(), portal::episodes::demo::training_conditions(task, seed as u64)))
            .collect(),
        None => portal::evaluation::grid::conditions(task)
            .into_iter()
            .map(|c| {
                let conditions = EpisodeConditions {
                    task: task.as_str().into(),
                    target: c.target.clone(),
                    material: c.material.clone(),
                    location: c.location.clone(),
                    seed: c.seed as u64,
                    lighting_intensity: 1.0,
                    lighting_azimuth_deg: 30.0,
                };
                labelled(c.split.to_string(), conditions)
            })
            .collect(),
    }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let package = args.next().expect("a policy package (.tar)");
    let task: Task = args.next().unwrap_or("scooping".into()).parse().expect("a task");
    let starter = match args.next().as_deref() {
        Some("--starter") => Some(args.next().and_then(|n| n.parse().ok()).expect("--starter N: how many demonstrations")),
        Some(other) => panic!("unknown argument {other}"),
        None => None,
    };
    let bytes = if package == "expert" { Vec::new() } else { std::fs::read(&package).expect("the package") };
    let keep = std::env::var("KEEP").ok();
    if let Some(k) = &keep {
        std::fs::create_dir_all(k).unwrap();
    }
    let runs = episodes(task, starter);
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let dir = tempfile::tempdir().unwrap();
    let mut rows: Vec<(usize, String)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let (runs, bytes, dir, keep) = (&runs, &bytes, dir.path(), &keep);
                s.spawn(move || {
                    let mut out = Vec::new();
                    for (i, (label, conditions)) in runs.iter().enumerate().skip(k).step_by(threads) {
                        let mut driver = if bytes.is_empty() {
                            Driver::Expert
                        } else {
                            let p = portal_policy::package::read(std::io::Cursor::new(&bytes[..]), 1 << 30).expect("an ONNX package");
                            let policy = portal_policy::Policy::load(&p.manifest, &p.model).expect("a model");
                            Driver::Policy(Box::new(PolicyDriver::new(Box::new(policy))))
                        };
                        let mut robot = SimRobot::new(task);
                        let provenance = Provenance { robot: "sim".into(), actor: "policy_grid".into(), extra: vec![] };
                        let path = dir.join(format!("{i:03}.mcap"));
                        let o = episode::run_with(&mut robot, &mut driver, conditions, &provenance, &path, None).expect("an episode");
                        match &keep {
                            Some(k) => std::fs::rename(&path, format!("{k}/{i:03}.mcap")).unwrap(),
                            None => std::fs::remove_file(&path).unwrap(),
                        }
                        out.push((
                            i,
                            format!(
                                "{i:>3} {label} {:6.1} g {:4} steps {}",
                                o.reward_g.unwrap_or(f32::NAN),
                                o.steps,
                                o.stop.map(|s| s.detail).unwrap_or_default()
                            ),
                        ));
                    }
                    out
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    rows.sort();
    for (_, r) in &rows {
        println!("{r}");
    }
}
