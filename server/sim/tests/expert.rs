//! Whole episodes: determinism and the scripted experts' success.

use portal_protocol::Task;
use portal_sim::cell::{Reflex, success_threshold_g};
use portal_sim::expert::{Expert, run_episode};
use portal_sim::{Conditions, Location, Sim};

#[test]
fn same_seed_and_actions_give_bit_identical_trials_and_seeds_differ() {
    for task in Task::ALL {
        let c = Conditions::new(task, "blue-round-bowl", "lentils", Location::FrontLeft, 7);
        let run = |c: &Conditions| {
            let mut sim = Sim::new(c).unwrap();
            let expert = Expert::new(&sim);
            // The whole episode: the arm's joints and velocities and every grain, each step.
            let mut digests = Vec::new();
            while !expert.done(&sim) {
                let a = expert.act(&sim);
                sim.step(&a);
                digests.push(sim.state_digest());
            }
            assert!(digests.len() > 300, "{task}: a whole episode");
            (digests, sim.reward_g().to_bits())
        };
        let a = run(&c);
        let b = run(&c);
        assert_eq!(a, b, "{task}: same seed, same trial");
        let other = run(&Conditions { seed: 8, ..c.clone() });
        assert_ne!(a.0, other.0, "{task}: another seed, another trial");
    }
}

/// Runs the expert on every training condition of the task's split (seen locations, objects
/// and materials); (successes, episodes, the strongest contact force on the arm from the table
/// or a container, N).
fn expert_on_training_conditions(task: Task) -> (usize, usize, f32) {
    let split = portal_sim::split::of(task);
    let (mut n, mut ok, mut strongest) = (0, 0, 0f32);
    for loc in split.train_locations {
        for t in split.seen_targets() {
            for m in split.seen_materials() {
                let c = Conditions::new(task, t.id, m.id, loc, 11 + n as u64);
                let mut sim = Sim::new(&c).unwrap();
                let reward = run_episode(&mut sim);
                assert!(sim.physics_sane(), "{task} {c:?}");
                assert_eq!(sim.collision(), None, "{task} {c:?}");
                n += 1;
                ok += usize::from(reward > success_threshold_g(task));
                let force = sim.strongest_contact().map_or(0.0, |c| c.force_n);
                eprintln!("{task} {} {} {:?}: {reward:.1} g, strongest contact {force:.1} N", t.id, m.id, loc);
                strongest = strongest.max(force);
            }
        }
    }
    (ok, n, strongest)
}

#[test]
fn the_pouring_expert_succeeds_on_training_conditions_without_touching_anything() {
    let (ok, n, strongest) = expert_on_training_conditions(Task::Pouring);
    assert!(ok * 10 >= n * 9, "pouring expert succeeded {ok}/{n}");
    assert_eq!(strongest, 0.0, "the pouring expert's arm and cup never touch the table or a container");
}

#[test]
fn the_scooping_expert_succeeds_on_training_conditions_and_presses_on_the_bowl_under_the_reflex() {
    let (ok, n, strongest) = expert_on_training_conditions(Task::Scooping);
    assert!(ok * 10 >= n * 9, "scooping expert succeeded {ok}/{n}");
    // Scooping presses the scoop on the source bowl's floor and slides along it, well under
    // the force that trips the reflex.
    assert!(strongest > 0.0 && strongest < Reflex::default().force_n * 0.7, "the scooping expert pressed with {strongest:.1} N");
}
