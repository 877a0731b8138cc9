//! Dataset release build throughput and peak memory, against a raw copy of the same MCAP
//! bytes on the same disk in the same run.
//!
//! `cargo bench -p portal --bench release -- 20 80 320` (episode counts; each episode is
//! 300 control steps at 30 Hz with a 128×96 camera at 10 Hz, as the simulated cells record).
//! Episodes are written with the worker's recorder and catalogued directly (blob + row), then
//! each release is built through `POST /api/v1/datasets` and timed until it is published.
//! Peak memory is the process's VmHWM after each build (sizes ascending, server in-process).

mod common;
use common::vm_hwm_mib;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use portal_protocol::{EpisodeSource, QaStatus, Role};
use portal_recording::EpisodeRecorder;
use portal_sim::camera::RgbdFrame;
use portal_store::NewEpisode;
use sha2::{Digest, Sha256};

/// One recording like a simulated cell's: the image changes every frame (a moving gradient
/// with noise), so JPEG and H.264 do real work.
fn record(path: &std::path::Path, seed: u64) -> Vec<u8> {
    let mut rec = EpisodeRecorder::create(path).unwrap();
    let (w, h) = (128u32, 96u32);
    let mut x = seed.wrapping_mul(6364136223846793005) | 1;
    for i in 0..300u64 {
        let t = i * 33_333_333;
        let q = [0.001 * i as f32, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8 + 0.0005 * i as f32];
        rec.joint_state(t, &q, 0.0).unwrap();
        if i % 3 == 0 {
            let rgb = (0..w * h * 3)
                .map(|p| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    ((p / 3 % w + i as u32) as u8).wrapping_add((x % 24) as u8)
                })
                .collect();
            let frame = RgbdFrame { width: w, height: h, rgb, depth_mm: vec![600; (w * h) as usize] };
            rec.camera(t, "front", &portal_worker::episode::rgbd(&frame)).unwrap();
        }
        rec.action(t, &q, 0.0).unwrap();
    }
    rec.reward(300 * 33_333_333, 30.0).unwrap();
    let meta: BTreeMap<String, String> = [
        ("task", "pouring"),
        ("target", "white-square-bowl"),
        ("material", "beans"),
        ("location", "front-left"),
        ("source", "expert"),
        ("actor", "scripted-expert"),
        ("control_hz", "30"),
        ("cameras", "front"),
        ("steps", "300"),
        ("frames", "100"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v.to_owned()))
    .collect();
    rec.finish(meta.into()).unwrap();
    std::fs::read(path).unwrap()
}

#[tokio::main]
async fn main() {
    let sizes: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let sizes = if sizes.is_empty() { vec![20, 80, 320] } else { sizes };
    let dir = tempfile::tempdir().unwrap();
    let mut config = portal::Config::embedded(dir.path().join("data"));
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    let server = portal::start(config).await.unwrap();
    let base = format!("http://{}", server.addr);
    let state = server.state.clone();
    let (robot, _) =
        portal::robots::register(state.store.as_ref(), portal_store::AuditActor::CLI, "bench", "panda-sim", true, &["pouring".into()])
            .await
            .unwrap();
    let admin = portal::accounts::sign_up(
        state.store.as_ref(),
        portal::accounts::SignUp {
            email: "a@example.org".into(),
            display_name: "a".into(),
            password: "correct horse battery staple".into(),
        },
        Role::Admin,
        None,
    )
    .await
    .unwrap_or_else(|_| panic!("creating the admin"));
    let token = portal::accounts::issue_api_token(state.store.as_ref(), admin.id, "bench", None).await.unwrap().1;
    let http = reqwest::Client::new();

    println!("| episodes | MCAP in | raw copy | release build | ratio (time) | LeRobot out | peak RSS | videos' SHA-256 |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut catalogued = 0usize;
    let mut keys: Vec<String> = Vec::new();
    for (round, &n) in sizes.iter().enumerate() {
        // Catalogue more episodes until there are n, each its own release below.
        while catalogued < n {
            let path = dir.path().join("one.mcap");
            let bytes = record(&path, catalogued as u64);
            let sha = hex::encode(Sha256::digest(&bytes));
            let id = uuid::Uuid::new_v4().to_string();
            let key = format!("episodes/{}/{id}.mcap", robot.id);
            state.blobs.put(&key, bytes.clone().into()).await.unwrap();
            let new = NewEpisode {
                id,
                robot_id: robot.id,
                task: "pouring".into(),
                source: EpisodeSource::Expert,
                actor: "scripted-expert".into(),
                target: "white-square-bowl".into(),
                material: "beans".into(),
                location: "front-left".into(),
                seed: Some(catalogued as i64),
                reward_g: Some(30.0),
                success: Some(true),
                duration_ms: 10_000,
                steps: 300,
                frames: 100,
                bytes: bytes.len() as i64,
                sha256: sha,
                blob_key: key.clone(),
                qa_status: QaStatus::Passed,
                qa_detail: String::new(),
                metadata: r#"{"control_hz":"30","cameras":"front"}"#.into(),
                video_key: None,
                video: None,
                operator_id: None,
                notes: String::new(),
                motion_ms: 0,
                gripper_cycles: 0,
                review: portal_protocol::ReviewState::Accepted,
                review_detail: String::new(),
                quality: "{}".into(),
            };
            state.store.insert_episode(new).await.unwrap();
            keys.push(key);
            catalogued += 1;
        }
        let blob_root = dir.path().join("data").join("blobs");
        let mcap_bytes: u64 = keys[..n].iter().map(|k| std::fs::metadata(blob_root.join(k)).unwrap().len()).sum();

        // Baseline: the same MCAP bytes copied file to file on the same disk.
        let copies = dir.path().join(format!("copy-{round}"));
        std::fs::create_dir_all(&copies).unwrap();
        let started = Instant::now();
        for (i, k) in keys[..n].iter().enumerate() {
            std::fs::copy(blob_root.join(k), copies.join(format!("{i}.mcap"))).unwrap();
        }
        let copy_s = started.elapsed().as_secs_f64();
        std::fs::remove_dir_all(&copies).unwrap();

        let version = format!("1.0.{round}");
        let card = serde_json::json!({"motivation": "b", "composition": "b", "collection_process": "b", "preprocessing": "b", "uses": "b", "distribution": "b", "maintenance": "b"});
        let body = serde_json::json!({"name": "bench", "version": version, "license": "CC0-1.0", "card": card, "include": keys[..n].iter().map(|k| k.rsplit('/').next().unwrap().trim_end_matches(".mcap")).collect::<Vec<_>>()});
        let started = Instant::now();
        let res = http.post(format!("{base}/api/v1/datasets")).bearer_auth(&token).json(&body).send().await.unwrap();
        assert_eq!(res.status(), 202, "{}", res.text().await.unwrap());
        let release = loop {
            let r = state.store.releases(true).await.unwrap().into_iter().find(|r| r.version == version).unwrap();
            if r.state != portal_protocol::ReleaseState::Building {
                break r;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        let build_s = started.elapsed().as_secs_f64();
        assert_eq!(release.state, portal_protocol::ReleaseState::Published, "{}", release.error);
        let files = state.store.release_files(release.id).await.unwrap();
        let lerobot: i64 = files.iter().filter(|f| f.path.starts_with("lerobot/")).map(|f| f.bytes).sum();
        // The videos hold nothing that differs between runs (episode ids are in the metadata),
        // so the same sizes give the same digest whenever the encoding is unchanged.
        let videos = files.iter().filter(|f| f.path.ends_with(".mp4")).map(|f| f.sha256.as_str()).collect::<Vec<_>>().join(",");
        let videos = hex::encode(Sha256::digest(videos.as_bytes()));
        let mib = |b: f64| b / (1 << 20) as f64;
        println!(
            "| {n} | {:.1} MiB | {:.3} s ({:.0} MiB/s) | {:.2} s ({:.1} MiB/s) | {:.0}× | {:.1} MiB | {:.0} MiB | {} |",
            mib(mcap_bytes as f64),
            copy_s,
            mib(mcap_bytes as f64) / copy_s,
            build_s,
            mib(mcap_bytes as f64) / build_s,
            build_s / copy_s,
            mib(lerobot as f64),
            vm_hwm_mib(),
            &videos[..12]
        );
    }
    server.shutdown().await.unwrap();
}
