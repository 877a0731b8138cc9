//! Traces one scripted-expert episode every 0.2 s: where the plan wants the tool and where it
//! is, how far the mouth is from upright, clearance above the table, material carried and
//! delivered, and each new deepest contact.
//! `cargo run -p portal-sim --example expert_trace -- scooping back-right rice`
use portal_protocol::Task;
use portal_sim::expert::Expert;
use portal_sim::{Conditions, Location, Sim};
use rapier3d::glamx::glam::Vec3;

fn main() {
    let mut args = std::env::args().skip(1);
    let task: Task = args.next().unwrap_or("scooping".into()).parse().expect("a task");
    let name = args.next().unwrap_or("front-left".into());
    let loc = *Location::ALL.iter().find(|l| l.as_str() == name).expect("a location");
    let material = args.next().unwrap_or("beans".into());
    let mut sim = Sim::new(&Conditions::new(task, "white-square-bowl", &material, loc, 11)).unwrap();
    let expert = Expert::new(&sim);
    let mut deepest = 0.0;
    while !expert.done(&sim) {
        let a = expert.act(&sim);
        sim.step(&a);
        if let Some(d) = sim.deepest_contact()
            && d.depth_m > deepest
        {
            deepest = d.depth_m;
            println!("   deepest contact: {d}");
        }
        if sim.steps().is_multiple_of(6) {
            let (want, want_rot) = expert.target_at(sim.time());
            let (_, rot, at) = sim.tool_pose().to_scale_rotation_translation();
            println!(
                "{:5.2}s want ({:.3},{:.3},{:.3}) at ({:.3},{:.3},{:.3}) off {:5.1}° tilt {:5.1}° clear {:6.3} m carried {:5.1} g delivered {:5.1} g",
                sim.time(),
                want.x,
                want.y,
                want.z,
                at.x,
                at.y,
                at.z,
                want_rot.angle_between(rot).to_degrees(),
                (rot * Vec3::Z).angle_between(Vec3::Z).to_degrees(),
                sim.table_clearance(&sim.joints()),
                sim.material_in_tool_g(),
                sim.reward_g(),
            );
        }
    }
}
