//! Whole episodes: determinism and the scripted experts' success.

use portal_protocol::Task;
use portal_sim::cell::success_threshold_g;
use portal_sim::expert::{Expert, run_episode};
use portal_sim::{Conditions, Location, Sim};

#[test]
fn same_seed_and_actions_give_bit_identical_trials_and_seeds_differ() {
    for task in Task::ALL {
        let c = Conditions::new(task, "blue-round-bowl", "lentils", Location::FrontLeft, 7);
        let run = |c: &Conditions| {
            let mut sim = Sim::new(c).unwrap();
            let expert = Expert::new(&sim);
            let mut digests = Vec::new();
            for _ in 0..90 {
                let a = expert.act(&sim);
                sim.step(&a);
                digests.push(sim.state_digest());
            }
            (digests, sim.reward_g().to_bits())
        };
        let a = run(&c);
        let b = run(&c);
        assert_eq!(a, b, "{task}: same seed, same trial");
        let other = run(&Conditions { seed: 8, ..c.clone() });
        assert_ne!(a.0, other.0, "{task}: another seed, another trial");
    }
}

#[test]
fn experts_succeed_on_training_conditions() {
    for task in Task::ALL {
        let mut successes = 0;
        let locations = [Location::FrontLeft, Location::FrontRight, Location::BackCentre];
        for (i, loc) in locations.into_iter().enumerate() {
            let c = Conditions::new(task, "white-square-bowl", "beans", loc, i as u64);
            let mut sim = Sim::new(&c).unwrap();
            let reward = run_episode(&mut sim);
            assert!(sim.physics_sane());
            if reward > success_threshold_g(task) {
                successes += 1;
            }
        }
        assert!(successes >= 2, "{task}: expert succeeded {successes}/3");
    }
}
