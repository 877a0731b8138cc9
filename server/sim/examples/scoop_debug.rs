use portal_protocol::Task;
use portal_sim::expert::run_episode;
use portal_sim::{Conditions, Location, Sim};

fn main() {
    let mut out = Vec::new();
    for (t, m, l) in [("white-square-bowl", "beans", Location::FrontLeft), ("blue-round-bowl", "rice", Location::FrontCentre), ("green-deep-bowl", "lentils", Location::BackRight)] {
        let c = Conditions::new(Task::Scooping, t, m, l, 11);
        let mut sim = Sim::new(&c).unwrap();
        let r = run_episode(&mut sim);
        out.push(format!("{r:.1}g/{:.0}N{}", sim.strongest_contact().map_or(0.0, |c| c.force_n), if sim.collision().is_some() { "!" } else { "" }));
    }
    println!("{}", out.join(" "));
}
