use portal_protocol::Task;
use portal_sim::expert::Expert;
use portal_sim::{Conditions, Location, Sim};

fn main() {
    let c = Conditions::new(Task::Scooping, "blue-round-bowl", "rice", Location::FrontCentre, 11);
    let mut sim = Sim::new(&c).unwrap();
    let expert = Expert::new(&sim);
    let mut line = String::new();
    while !expert.done(&sim) {
        let a = expert.act(&sim);
        sim.step(&a);
        if sim.steps() % 6 == 0 {
            line += &format!("{:.1}:{:.1} ", sim.time(), sim.material_in_tool_g());
        }
    }
    println!("{line}\nreward {:.1}", sim.reward_g());
}
