//! A scripted-expert episode recorded to MCAP and read back.

use portal_protocol::Task;
use portal_protocol::worker::{Controller, EpisodeConditions};
use portal_recording::reader::Contents;
use portal_recording::{CompressedImage, JointCommand, JointState, Reward, Topic};
use portal_worker::{Provenance, SimRobot, episode};

#[test]
fn an_expert_episode_is_recorded_to_a_valid_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("episode.mcap");
    let conditions = EpisodeConditions {
        task: "pouring".into(),
        target: "blue-round-bowl".into(),
        material: "rice".into(),
        location: "front-right".into(),
        seed: 5,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    };
    let provenance = Provenance { robot: "sim-pouring".into(), actor: "scripted-expert".into(), extra: Vec::new() };
    let mut robot = SimRobot::new(Task::Pouring);
    let outcome = episode::run(&mut robot, Controller::Expert, &conditions, &provenance, &path).unwrap();
    assert!(outcome.steps > 200 && outcome.frames > 60, "{outcome:?}");

    let file = std::fs::File::open(&path).unwrap();
    let contents = Contents::read(std::io::BufReader::new(file)).unwrap();
    let topics = contents.schemas();
    assert_eq!(topics["/camera/front/rgb"], "foxglove.CompressedImage");
    assert_eq!(topics["/camera/front/depth"], "foxglove.CompressedImage");
    assert_eq!(topics["/robot/joint_states"], "portal.JointState");
    assert_eq!(topics["/robot/command"], "portal.JointCommand");
    assert_eq!(topics["/task/reward"], "portal.Reward");

    let mut last = 0u64;
    for (_, t, _) in &contents.messages {
        assert!(*t >= last, "timestamps are monotonic");
        last = *t;
    }
    let front = || "front".to_owned();
    for (_, image) in contents.decoded::<CompressedImage>(&Topic::CameraRgb(front())).unwrap() {
        let jpeg = image.bytes().unwrap();
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "a JPEG");
        assert_eq!(&jpeg[jpeg.len() - 2..], &[0xFF, 0xD9]);
        assert_eq!(image.format, "jpeg");
    }
    for (_, image) in contents.decoded::<CompressedImage>(&Topic::CameraDepth(front())).unwrap() {
        assert_eq!(&image.bytes().unwrap()[..8], b"\x89PNG\r\n\x1a\n", "a PNG");
    }
    assert!(contents.decoded::<JointState>(&Topic::JointStates).unwrap().iter().all(|(_, s)| s.joints().is_some()));
    let rewards = contents.decoded::<Reward>(&Topic::Reward).unwrap();
    let counts = contents.counts();
    // The state after the last command is recorded too.
    assert_eq!(counts["/robot/joint_states"], outcome.steps + 1);
    assert_eq!(counts["/robot/command"], outcome.steps);
    assert_eq!(counts["/camera/front/rgb"], outcome.frames);
    assert_eq!(counts["/camera/front/depth"], outcome.frames);
    // The reward so far after every step, then the final one.
    assert_eq!(rewards.len() as u64, outcome.steps + 1);
    assert!(rewards.windows(2).all(|w| w[0].0 <= w[1].0));
    assert!((rewards.last().unwrap().1.grams - outcome.reward_g.unwrap() as f64).abs() < 1e-3);
    assert_eq!(contents.statistics, Some(counts.values().sum::<u64>()));

    let meta = contents.metadata.expect("episode metadata");
    assert_eq!(meta.get("task"), Some("pouring"));
    assert_eq!(meta.get("seed"), Some("5"));
    assert_eq!(meta.get("location"), Some("front-right"));
    assert_eq!(meta.get("source"), Some("expert"));
    assert_eq!(meta.get("actor"), Some("scripted-expert"));
    assert_eq!(meta.get("robot"), Some("sim-pouring"));
    assert_eq!(meta.get("success"), Some(outcome.success.unwrap().to_string().as_str()));
}

/// The random baseline moves (unlike zero-action), stays inside the joint limits, is the same
/// for the same seed, and runs for the task's horizon.
#[test]
fn the_random_baseline_is_a_repeatable_random_walk_within_the_limits() {
    use portal_sim::kinematics::{LOWER, UPPER};
    let dir = tempfile::tempdir().unwrap();
    let conditions = EpisodeConditions {
        task: "pouring".into(),
        target: "yellow-small-bowl".into(),
        material: "pasta".into(),
        location: "back-left".into(),
        seed: 1202,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    };
    let provenance = Provenance { robot: "sim-pouring".into(), actor: "random-action".into(), extra: Vec::new() };
    let run = |name: &str| {
        let path = dir.path().join(name);
        let mut robot = SimRobot::new(Task::Pouring);
        let outcome = episode::run(&mut robot, Controller::Random, &conditions, &provenance, &path).unwrap_or_else(|e| panic!("{e}"));
        let contents = Contents::read(std::fs::File::open(&path).unwrap()).unwrap();
        let commands: Vec<[f32; 7]> =
            contents.decoded::<JointCommand>(&Topic::Command).unwrap().iter().map(|(_, c)| c.joints().unwrap()).collect();
        (outcome, commands)
    };
    let (a, ca) = run("a.mcap");
    let (_, cb) = run("b.mcap");
    assert_eq!(ca, cb, "same seed, same actions");
    assert!((a.duration_s - Task::Pouring.horizon_s()).abs() < 0.1, "{a:?}");
    let moved = ca.windows(2).filter(|w| w[0] != w[1]).count();
    assert!(moved > 20, "the targets change: {moved}");
    for c in &ca {
        for (i, q) in c.iter().enumerate() {
            assert!((LOWER[i]..=UPPER[i]).contains(q), "joint {i} at {q}");
        }
    }
}

#[test]
fn the_same_trial_on_two_cells_gives_the_same_reward_bits_and_a_drifted_cell_does_not() {
    use portal_worker::Robot;
    use portal_worker::SimFault;
    let dir = tempfile::tempdir().unwrap();
    // Pouring: how the grains slide out of the cup is all friction (a scoop's catch of 11 mm
    // beans can come out the same, grain for grain, on a drifted cell).
    let conditions = EpisodeConditions {
        task: "pouring".into(),
        target: "white-square-bowl".into(),
        material: "beans".into(),
        location: "front-left".into(),
        seed: 101,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    };
    let provenance = Provenance { robot: "sim".into(), actor: "scripted-expert".into(), extra: Vec::new() };
    let run = |name: &str, mut robot: SimRobot| {
        let outcome = episode::run(&mut robot, Controller::Expert, &conditions, &provenance, &dir.path().join(name)).unwrap();
        (outcome.reward_g.expect("a simulated cell weighs").to_bits(), robot.software())
    };
    let (a, software) = run("a.mcap", SimRobot::new(Task::Pouring));
    let (b, same) = run("b.mcap", SimRobot::new(Task::Pouring));
    assert_eq!((a, &software), (b, &same), "deterministic: bit for bit");
    // A cell whose friction drifted declares the same physics, and measures something else.
    let (drifted, declared) = run("c.mcap", SimRobot::with_fault(Task::Pouring, SimFault::Friction(0.5)));
    assert_eq!(declared, software, "drift does not show in the fingerprint");
    assert_ne!(drifted, a, "but in the result: {} g vs {} g", f32::from_bits(drifted), f32::from_bits(a));
}
