//! Renders the cell's camera at the start and middle of an expert episode to PPM files.
use portal_protocol::Task;
use portal_sim::camera::{CameraConfig, render};
use portal_sim::{Conditions, Location, Sim};

fn main() {
    let task: Task = std::env::args().nth(1).unwrap_or("scooping".into()).parse().unwrap();
    let out = std::env::args().nth(2).unwrap_or("/tmp".into());
    let c = Conditions::new(task, "blue-round-bowl", "lentils", Location::FrontLeft, 1);
    let mut sim = Sim::new(&c).unwrap();
    let expert = portal_sim::expert::Expert::new(&sim);
    let cam = CameraConfig { width: 320, height: 240, ..CameraConfig::default() };
    for (i, at) in [0usize, 150, 220].iter().enumerate() {
        while (sim.steps() as usize) < *at {
            let a = expert.act(&sim);
            sim.step(&a);
        }
        let t = std::time::Instant::now();
        let f = render(&sim, &cam);
        eprintln!("frame {i}: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        let mut ppm = format!("P6 {} {} 255\n", f.width, f.height).into_bytes();
        ppm.extend_from_slice(&f.rgb);
        std::fs::write(format!("{out}/{task}-{i}.ppm"), ppm).unwrap();
    }
}
