//! A scripted-expert episode recorded to MCAP and read back.

use std::collections::BTreeMap;

use portal_protocol::Task;
use portal_protocol::worker::{Controller, EpisodeConditions};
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

    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary section");
    let topics: BTreeMap<String, String> =
        summary.channels.values().map(|c| (c.topic.clone(), c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default())).collect();
    assert_eq!(topics["/camera/front/rgb"], "foxglove.CompressedImage");
    assert_eq!(topics["/camera/front/depth"], "foxglove.CompressedImage");
    assert_eq!(topics["/robot/joint_states"], "portal.JointState");
    assert_eq!(topics["/robot/command"], "portal.JointCommand");
    assert_eq!(topics["/task/reward"], "portal.Reward");
    assert!(!summary.chunk_indexes.is_empty(), "chunked and indexed");
    assert!(summary.chunk_indexes.iter().all(|c| c.compression == "zstd"));

    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut last = 0u64;
    let mut reward = None;
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        assert!(msg.log_time >= last, "timestamps are monotonic");
        last = msg.log_time;
        *counts.entry(msg.channel.topic.clone()).or_default() += 1;
        let v: serde_json::Value = serde_json::from_slice(&msg.data).unwrap();
        match msg.channel.topic.as_str() {
            "/camera/front/rgb" => {
                let jpeg = base64_decode(v["data"].as_str().unwrap());
                assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "a JPEG");
                assert_eq!(&jpeg[jpeg.len() - 2..], &[0xFF, 0xD9]);
                assert_eq!(v["format"], "jpeg");
            }
            "/camera/front/depth" => {
                let png = base64_decode(v["data"].as_str().unwrap());
                assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "a PNG");
            }
            "/robot/joint_states" => assert_eq!(v["position"].as_array().unwrap().len(), 7),
            "/task/reward" => reward = v["grams"].as_f64(),
            _ => {}
        }
    }
    // The state after the last command is recorded too.
    assert_eq!(counts["/robot/joint_states"], outcome.steps + 1);
    assert_eq!(counts["/robot/command"], outcome.steps);
    assert_eq!(counts["/camera/front/rgb"], outcome.frames);
    assert_eq!(counts["/camera/front/depth"], outcome.frames);
    assert_eq!(counts["/task/reward"], 1);
    assert!((reward.unwrap() - outcome.reward_g.unwrap() as f64).abs() < 1e-3);
    let stats = summary.stats.unwrap();
    assert_eq!(stats.message_count, counts.values().sum::<u64>());

    let index = summary.metadata_indexes.iter().find(|m| m.name == "episode").expect("episode metadata");
    let meta = mcap::read::metadata(&bytes, index).unwrap().metadata;
    assert_eq!(meta["task"], "pouring");
    assert_eq!(meta["seed"], "5");
    assert_eq!(meta["location"], "front-right");
    assert_eq!(meta["source"], "expert");
    assert_eq!(meta["actor"], "scripted-expert");
    assert_eq!(meta["robot"], "sim-pouring");
    assert_eq!(meta["success"], outcome.success.unwrap().to_string());
}

fn base64_decode(s: &str) -> Vec<u8> {
    use base64::Engine;
    base64::engine::general_purpose::STANDARD.decode(s).unwrap()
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
        let mut commands = Vec::new();
        let bytes = std::fs::read(&path).unwrap();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == "/robot/command" {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                commands.push(v["position"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect::<Vec<f32>>());
            }
        }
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
