//! Episode recordings: a simulated cell records an expert demonstration and uploads it; the
//! upload endpoint's checks; the worker's retries across a server restart.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use portal_protocol::Role;
use portal_protocol::api::{EpisodeReceipt, RobotInfo, RobotStatus};
use portal_protocol::worker::SHA256_HEADER;
use portal_recording::reader::Contents;
use portal_recording::{EpisodeRecorder, Topic};
use portal_sim::camera::RgbdFrame;
use portal_worker::upload::Uploader;
use reqwest::StatusCode;
use serde_json::json;
use sha2::{Digest, Sha256};

use crate::harness::*;

pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// A small but complete recording written with the worker's recorder (no physics needed).
pub(crate) fn synthetic_recording(path: &Path, task: &str, steps: u64) {
    synthetic_recording_with(path, task, steps, &[]);
}

/// [`synthetic_recording`] with some metadata replaced.
pub(crate) fn synthetic_recording_with(path: &Path, task: &str, steps: u64, overrides: &[(&str, &str)]) {
    synthetic_recording_sized(path, task, steps, overrides, (16, 12));
}

/// [`synthetic_recording_with`] with a `width × height` camera.
pub(crate) fn synthetic_recording_sized(path: &Path, task: &str, steps: u64, overrides: &[(&str, &str)], (width, height): (u32, u32)) {
    let mut rec = EpisodeRecorder::create(path).unwrap();
    let frame = RgbdFrame {
        width,
        height,
        rgb: (0..width * height * 3).map(|i| (i * 7 % 251) as u8).collect(),
        depth_mm: (0..width * height).map(|i| 500 + i as u16).collect(),
    };
    for i in 0..steps {
        let t = i * 33_333_333;
        let q = [0.1 * i as f32, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8];
        rec.joint_state(t, &q, 0.0).unwrap();
        if i % 3 == 0 {
            rec.camera(t, "front", &portal_worker::episode::rgbd(&frame)).unwrap();
        }
        rec.action(t, &q, 0.0).unwrap();
    }
    rec.reward(steps * 33_333_333, 12.5).unwrap();
    let meta: BTreeMap<String, String> = [
        ("task", task),
        ("target", "white-square-bowl"),
        ("material", "beans"),
        ("location", "front-left"),
        ("seed", "7"),
        ("source", "expert"),
        ("actor", "scripted-expert"),
        ("steps", &steps.to_string()),
        ("frames", &steps.div_ceil(3).to_string()),
        ("duration_s", "1.0"),
        ("reward_g", "12.5"),
        ("success", "false"),
    ]
    .into_iter()
    .chain(overrides.iter().copied())
    .map(|(k, v)| (k.to_owned(), v.to_owned()))
    .collect();
    rec.finish(meta.into()).unwrap();
}

/// Submits the pouring example package; the submission's id.
pub(crate) async fn submit_example(t: &TestServer, token: &str, name: &str) -> i64 {
    let example = reqwest::get(t.url("/api/v1/tasks/pouring/example-policy")).await.unwrap().bytes().await.unwrap();
    let form = reqwest::multipart::Form::new()
        .text("task", "pouring")
        .text("name", name.to_owned())
        .text("allow_duplicate", "true")
        .part("package", reqwest::multipart::Part::bytes(example.to_vec()).file_name("p.tar"));
    let created: portal_protocol::api::SubmissionCreated =
        t.api(token).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap().json().await.unwrap();
    created.id
}

/// Waits for a submission's offline metric.
pub(crate) async fn offline_metric(t: &TestServer, token: &str, id: i64, within: Duration) -> portal_protocol::api::OfflineMetric {
    let deadline = Instant::now() + within;
    loop {
        let s: portal_protocol::api::SubmissionStatus =
            t.api(token).get(t.url(&format!("/api/v1/submissions/{id}"))).send().await.unwrap().json().await.unwrap();
        if let Some(o) = s.offline {
            return o;
        }
        assert!(Instant::now() < deadline, "submission {id} got no offline metric in time");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

pub(crate) async fn put(t: &TestServer, token: &str, id: &str, sha: Option<&str>, body: Vec<u8>) -> reqwest::Response {
    let mut req = t.api(token).put(t.url(&format!("/api/v1/worker/episodes/{id}"))).body(body);
    if let Some(sha) = sha {
        req = req.header(SHA256_HEADER, sha);
    }
    req.send().await.unwrap()
}

fn blob_files(t: &TestServer) -> usize {
    fn count(dir: &Path) -> usize {
        std::fs::read_dir(dir).map(|d| d.flatten().map(|e| if e.path().is_dir() { count(&e.path()) } else { 1 }).sum()).unwrap_or(0)
    }
    count(&t.config.storage.data_dir.join("blobs").join("episodes"))
}

#[tokio::test]
async fn an_expert_demonstration_is_recorded_uploaded_and_read_back() {
    let t = TestServer::start_with(|c| c.sim_cells = 2).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let browser = t.session_for(&admin).await;
    let token = t.token_for(&admin).await;
    let deadline = Instant::now() + Duration::from_secs(60);
    let robot = loop {
        let list: Vec<RobotInfo> = reqwest::get(t.url("/api/v1/robots")).await.unwrap().json().await.unwrap();
        if let Some(r) = list.into_iter().find(|r| r.name == t.cell("pouring") && r.status == RobotStatus::Idle) {
            break r;
        }
        assert!(Instant::now() < deadline, "{} never became idle", t.cell("pouring"));
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let page = format!("/admin/robots/{}", robot.id);
    let res = browser.submit(&page, &format!("/admin/robots/{}/demonstration", robot.id), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);

    let api = t.api(&token);
    let deadline = Instant::now() + Duration::from_secs(120);
    let episode = loop {
        let page: portal_protocol::dataset::EpisodePage =
            api.get(t.url(&format!("/api/v1/episodes?robot={}", robot.id))).send().await.unwrap().json().await.unwrap();
        if let Some(e) = page.episodes.into_iter().next() {
            break e;
        }
        assert!(Instant::now() < deadline, "no episode was uploaded");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!((episode.task.as_str(), episode.source.as_str(), episode.actor.as_str()), ("pouring", "expert", "scripted-expert"));
    assert_eq!(episode.qa_status.as_str(), "passed", "{}", episode.qa_detail);
    assert!(episode.steps > 100 && episode.frames > 30, "{episode:?}");
    assert!(episode.reward_g.is_some() && episode.success.is_some());

    // The master copy comes back byte for byte, and reads as a complete recording.
    let res = api.get(t.url(&episode.recording_url)).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let bytes = res.bytes().await.unwrap();
    assert_eq!(bytes.len() as i64, episode.bytes);
    assert_eq!(sha256_hex(&bytes), episode.sha256);
    let contents = Contents::read(&bytes[..]).unwrap();
    let schemas = contents.schemas();
    assert_eq!(schemas["/camera/front/rgb"], "foxglove.CompressedImage");
    assert_eq!(schemas["/camera/front/depth"], "foxglove.CompressedImage");
    assert_eq!(schemas["/robot/joint_states"], "portal.JointState");
    let mut last: BTreeMap<&Topic, u64> = BTreeMap::new();
    for (topic, time, _) in &contents.messages {
        let prev = last.insert(topic, *time).unwrap_or(0);
        assert!(*time >= prev, "monotonic on {topic}");
    }
    let counts = contents.counts();
    assert_eq!(counts["/robot/command"] as i64, episode.steps);
    assert_eq!(counts["/camera/front/rgb"] as i64, episode.frames);
    let meta = contents.metadata.expect("episode metadata").into_entries();
    assert_eq!(meta["robot"], t.cell("pouring"));
    assert!(meta.contains_key("deepest_contact"), "the cell reports how deep the arm went into anything");
    assert_eq!(meta["seed"], episode.seed.unwrap().to_string());

    // The robot's page lists it, its history has it, and it checked itself afterwards.
    let (_, html) = browser.get_text(&page).await;
    assert!(html.contains(&episode.recording_url), "episode listed on the robot page");
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let events = t.store().robot_events(robot.id, 50).await.unwrap();
        let recorded = events.iter().position(|e| e.kind == "episode_recorded").expect("episode_recorded event");
        // Newest first: a self-check newer than the recording.
        if events[..recorded].iter().any(|e| e.kind == "self_check_passed") {
            break;
        }
        assert!(Instant::now() < deadline, "no self-check after the episode: {events:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Researchers cannot see unreleased recordings: not listed, not found.
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let rt = t.token_for(&researcher).await;
    assert_eq!(t.api(&rt).get(t.url(&episode.recording_url)).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let page: portal_protocol::dataset::EpisodePage = t.api(&rt).get(t.url("/api/v1/episodes")).send().await.unwrap().json().await.unwrap();
    assert!(page.episodes.is_empty(), "{page:?}");

    // A catalogue of 10,000 more expert recordings, all newer, changes nothing: the metric is
    // measured on the frozen validation set only.
    t.execute_sql(&format!(
        "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < 10000) \
         INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, seed, duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at) \
         SELECT 'bulk-' || CAST(i AS TEXT), {}, 'pouring', 'expert', 'scripted-expert', 'white-square-bowl', 'beans', 'front-left', i, 1000, 30, 10, 100, 'x', 'nowhere/' || CAST(i AS TEXT), 'passed', '', '{{}}', {} + i FROM n",
        robot.id,
        portal_store::now_millis()
    ))
    .await;
    // The robot's page pages its recordings: 25 at a time, newest first, no row twice.
    let admin_browser = t.session_for(&admin).await;
    let rows = |html: &str| -> Vec<String> {
        let table = html.split("id=\"robot-episodes\"").nth(1).unwrap().split("</table>").next().unwrap();
        table.split("/api/v1/episodes/").skip(1).map(|s| s.split('/').next().unwrap().to_owned()).collect()
    };
    let (_, first) = admin_browser.get_text(&format!("/admin/robots/{}", robot.id)).await;
    let older =
        first.split("id=\"episodes-older\"").next().unwrap().rsplit("href=\"").next().unwrap().split('"').next().unwrap().to_owned();
    let (_, second) = admin_browser.get_text(&older).await;
    let (a, b) = (rows(&first), rows(&second));
    assert_eq!((a.len(), b.len()), (25, 25), "{older}");
    assert_eq!(a[0], "bulk-10000", "newest first");
    assert!(a.iter().all(|id| !b.contains(id)), "pages do not overlap");
    assert_eq!(b[0], "bulk-9975");
    assert!(second.contains("← Newest"));
    assert_eq!(admin_browser.get(&format!("/admin/robots/{}?episodes_after=nonsense", robot.id)).await.status(), StatusCode::BAD_REQUEST);

    // Freeze a validation set of the one real demonstration (releases freeze theirs; see
    // `datasets::the_starter_release_is_recorded_published_and_becomes_the_offline_set`).
    let set = t.store().freeze_validation_set("pouring", &[(episode.id.clone(), episode.sha256.clone())]).await.unwrap();
    assert_eq!(set.label(), "pouring-v1");

    // A submitted policy gets the offline metric (TOTO §6.4), named by its set. The example policy holds its joints (joint 7 nudged by 0.01 × the
    // image's mean), so its error is recomputed here from the recording: at a query every 0.8 s
    // (chunk 8 at 10 Hz), the held joints against the expert's commands at the 8 action times.
    let created = submit_example(&t, &rt, "offline check").await;
    let offline = offline_metric(&t, &rt, created, Duration::from_secs(60)).await;
    let (mut joints, mut commands, mut frames) = (Vec::new(), Vec::new(), Vec::new());
    for (topic, time, data) in &contents.messages {
        let q = || -> Vec<f64> {
            let v: serde_json::Value = serde_json::from_slice(data).unwrap();
            v["position"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32 as f64).collect()
        };
        match topic {
            Topic::JointStates => joints.push((*time, q())),
            Topic::Command => commands.push((*time, q())),
            Topic::CameraRgb(c) if c == "front" => frames.push((*time, data.clone())),
            _ => {}
        }
    }
    let latest = |s: &[(u64, Vec<f64>)], t: u64| s.iter().rev().find(|(ts, _)| *ts <= t).map(|(_, q)| q.clone());
    let end = commands.last().unwrap().0;
    let manifest = portal_policy::Manifest::example(portal_protocol::Task::Pouring);
    let model = std::fs::read(format!("{}/../../tests/fixtures/policies/valid.onnx", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let policy = portal_policy::Policy::load(&manifest, &model).unwrap();
    let (mut sse, mut n, mut queries, mut next) = (0.0, 0u64, 0, frames[0].0);
    for (t, image) in &frames {
        let t = *t;
        if t < next || queries == 20 {
            continue;
        }
        let Some(mut held) = latest(&joints, t) else { continue };
        let frame = portal_media::decode_image_message(image).unwrap();
        let input = policy.image_input(&frame.rgb, frame.width, frame.height);
        held[6] += 0.01 * (input.iter().map(|v| f64::from(*v)).sum::<f64>() / input.len() as f64);
        queries += 1;
        for i in 0..8u64 {
            let ti = t + i * 100_000_000;
            if ti > end {
                break;
            }
            let expert = latest(&commands, ti).unwrap();
            sse += held.iter().zip(&expert).map(|(a, b)| (*a as f32 - *b as f32) as f64 * (*a as f32 - *b as f32) as f64).sum::<f64>();
            n += 7;
        }
        next = t + 800_000_000;
    }
    assert_eq!((offline.episodes, offline.queries), (1, queries));
    assert_eq!(offline.offline_metric_set, "pouring-v1");
    let want = sse / n as f64;
    // The model computes in f32, so agree to 1e-5 relative.
    assert!((offline.mse - want).abs() <= 1e-9 + want * 1e-5, "offline MSE {} vs recomputed {want}", offline.mse);
    assert!(offline.mse > 0.0, "the expert moves, the example holds still");
    let (_, page) = t.session_for(&researcher).await.get_text(&format!("/submissions/{created}")).await;
    assert!(page.contains("held-out expert demonstrations"), "the page shows the metric");
    t.stop().await;
}

/// Reads every camera frame of a recording with the Python `mcap` reader and PyAV (FFmpeg's
/// decoders): per topic, each frame's format, size and pixels (RGB as bytes, depth as 16-bit).
const FRAME_READER: &str = r#"
import base64, json, sys
import av
from mcap.reader import make_reader
decoders = {"jpeg": ("mjpeg", "rgb24"), "png": ("png", "gray16le")}
out = {}
with open(sys.argv[1], "rb") as f:
    for _, channel, message in make_reader(f).iter_messages(topics=["/camera/front/rgb", "/camera/front/depth"]):
        body = json.loads(message.data)
        codec, fmt = decoders[body["format"]]
        frame = av.CodecContext.create(codec, "r").decode(av.Packet(base64.b64decode(body["data"])))[0]
        pixels = frame.to_ndarray(format=fmt)
        out.setdefault(channel.topic, []).append({"format": body["format"], "size": [frame.width, frame.height], "pixels": pixels.flatten().tolist()})
print(json.dumps(out))
"#;

#[test]
fn recorded_camera_frames_decode_in_outside_readers_with_depth_exact() {
    let Some(python) = python_with("mcap, av", "PORTAL_TEST_PYARROW", "pip install mcap av") else { return };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frames.mcap");
    // Depth over the whole 16-bit range, so a wrong byte order or a lossy step shows.
    let (w, h) = (40u32, 30u32);
    let depth_mm: Vec<u16> = (0..w * h).map(|i| (i * 2731 % 65536) as u16).collect();
    let rgb: Vec<u8> = (0..w * h).flat_map(|i| [(i % w * 6) as u8, (i / w * 8) as u8, 128]).collect();
    let frame = RgbdFrame { width: w, height: h, rgb: rgb.clone(), depth_mm: depth_mm.clone() };
    let mut rec = EpisodeRecorder::create(&path).unwrap();
    for i in 0..3u64 {
        rec.camera(i * 100_000_000, "front", &portal_worker::episode::rgbd(&frame)).unwrap();
    }
    rec.finish(Default::default()).unwrap();

    let out = std::process::Command::new(&python).arg("-c").arg(FRAME_READER).arg(&path).output().unwrap();
    assert!(out.status.success(), "the outside reader failed: {}", String::from_utf8_lossy(&out.stderr));
    let read: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let (rgb_frames, depth_frames) = (read["/camera/front/rgb"].as_array().unwrap(), read["/camera/front/depth"].as_array().unwrap());
    assert_eq!((rgb_frames.len(), depth_frames.len()), (3, 3));
    for d in depth_frames {
        assert_eq!((d["format"].as_str(), &d["size"]), (Some("png"), &serde_json::json!([w, h])));
        let pixels: Vec<u16> = d["pixels"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u16).collect();
        assert!(pixels == depth_mm, "depth is lossless, in millimetres");
    }
    for c in rgb_frames {
        assert_eq!((c["format"].as_str(), &c["size"]), (Some("jpeg"), &serde_json::json!([w, h])));
        let pixels: Vec<u8> = c["pixels"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u8).collect();
        // JPEG at quality 90 is lossy: close on average, not equal.
        let error = pixels.iter().zip(&rgb).map(|(a, b)| f64::from(a.abs_diff(*b))).sum::<f64>() / rgb.len() as f64;
        assert!(pixels.len() == rgb.len() && error < 4.0, "mean RGB error {error:.2}");
    }
}

#[tokio::test]
async fn uploads_are_checked_and_bad_ones_leave_nothing_behind() {
    let t = TestServer::start_with(|c| c.max_episode_bytes = 256 * 1024).await;
    let (_, token) = t.register_robot("cell-a", &["scooping"]).await;
    let (_, other_token) = t.register_robot("cell-b", &["scooping"]).await;
    let dir = tempfile::tempdir().unwrap();
    let good_path = dir.path().join("good.mcap");
    synthetic_recording(&good_path, "scooping", 30);
    let good = std::fs::read(&good_path).unwrap();
    let good_sha = sha256_hex(&good);
    let id = uuid::Uuid::new_v4().to_string();

    // (what, id, digest header, body, status, the error says)
    type Case = (&'static str, String, Option<String>, Vec<u8>, StatusCode, &'static str);
    let cases: Vec<Case> = vec![
        ("no digest", id.clone(), None, good.clone(), StatusCode::BAD_REQUEST, "SHA-256"),
        ("bad digest", id.clone(), Some("xyz".into()), good.clone(), StatusCode::BAD_REQUEST, "64 hexadecimal"),
        ("bad id", "not-a-uuid".into(), Some(good_sha.clone()), good.clone(), StatusCode::BAD_REQUEST, "UUID"),
        ("path in id", "..%2F..%2Fetc%2Fpasswd".into(), Some(good_sha.clone()), good.clone(), StatusCode::BAD_REQUEST, "UUID"),
        (
            "corrupted",
            id.clone(),
            Some(good_sha.clone()),
            {
                let mut b = good.clone();
                b[100] ^= 1;
                b
            },
            StatusCode::UNPROCESSABLE_ENTITY,
            "checksum mismatch",
        ),
        (
            "not mcap",
            id.clone(),
            Some(sha256_hex(b"hello world")),
            b"hello world".to_vec(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "not a valid MCAP",
        ),
        (
            "truncated",
            id.clone(),
            Some(sha256_hex(&good[..good.len() / 2])),
            good[..good.len() / 2].to_vec(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "not an acceptable recording",
        ),
        (
            "too large",
            id.clone(),
            Some(sha256_hex(&vec![0u8; 300 * 1024])),
            vec![0u8; 300 * 1024],
            StatusCode::PAYLOAD_TOO_LARGE,
            "at most",
        ),
    ];
    for (what, id, sha, body, status, says) in cases {
        let (got, _, error) = json_error(put(&t, &token, &id, sha.as_deref(), body).await).await;
        assert_eq!(got, status, "{what}: {error}");
        assert!(error.contains(says), "{what}: {error}");
    }
    // A recording for a task the robot does not run.
    let pouring = dir.path().join("pouring.mcap");
    synthetic_recording(&pouring, "pouring", 10);
    let bytes = std::fs::read(&pouring).unwrap();
    let (got, _, error) = json_error(put(&t, &token, &id, Some(&sha256_hex(&bytes)), bytes).await).await;
    assert_eq!(got, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(error.contains("not registered for task pouring"), "{error}");
    // Nothing of the refused uploads remains.
    assert_eq!(blob_files(&t), 0);
    assert!(t.store().episode(&id).await.unwrap().is_none());
    assert_eq!(upload_temp_files(&t.config.storage.data_dir), Vec::<std::path::PathBuf>::new(), "temporary files are removed");

    // Without a robot token: refused.
    let user = t.create_user("u@example.org", Role::Admin).await;
    let user_token = t.token_for(&user).await;
    assert_eq!(put(&t, &user_token, &id, Some(&good_sha), good.clone()).await.status(), StatusCode::UNAUTHORIZED);

    // The good one is stored; repeating it confirms it again; other contents under its id
    // (or another robot claiming it) conflict.
    let res = put(&t, &token, &id, Some(&good_sha), good.clone()).await;
    assert_eq!(res.status(), StatusCode::CREATED);
    let receipt: EpisodeReceipt = res.json().await.unwrap();
    assert_eq!((receipt.sha256.as_str(), receipt.bytes, receipt.duplicate), (good_sha.as_str(), good.len() as u64, false));
    let res = put(&t, &token, &id, Some(&good_sha), good.clone()).await;
    assert_eq!(res.status(), StatusCode::OK);
    assert!(res.json::<EpisodeReceipt>().await.unwrap().duplicate);
    let other = std::fs::read(&pouring).unwrap();
    assert_eq!(put(&t, &token, &id, Some(&sha256_hex(&other)), other).await.status(), StatusCode::CONFLICT);
    assert_eq!(put(&t, &other_token, &id, Some(&good_sha), good.clone()).await.status(), StatusCode::CONFLICT);
    assert_eq!(blob_files(&t), 1);
    let e = t.store().episode(&id).await.unwrap().unwrap();
    assert_eq!((e.task.as_str(), e.seed, e.reward_g, e.success, e.steps, e.frames), ("scooping", Some(7), Some(12.5), Some(false), 30, 10));
    assert_eq!(e.qa_status.as_str(), "passed", "{}", e.qa_detail);
    t.stop().await;
}

#[tokio::test]
async fn a_recording_with_quality_problems_is_kept_and_flagged() {
    let t = TestServer::start().await;
    let (_, token) = t.register_robot("cell-q", &["scooping"]).await;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("q.mcap");
    // Joint states with a NaN and no camera at all.
    let mut rec = EpisodeRecorder::create(&path).unwrap();
    for i in 0..5u64 {
        let q = [if i == 3 { f32::NAN } else { 0.0 }, 0.0, 0.0, -2.0, 0.0, 1.6, 0.8];
        rec.joint_state(i * 1000, &q, 0.0).unwrap();
        rec.action(i * 1000, &q, 0.0).unwrap();
    }
    let meta: BTreeMap<String, String> = [
        ("task", "scooping"),
        ("target", "white-square-bowl"),
        ("material", "beans"),
        ("location", "front-left"),
        ("source", "replay"),
        ("actor", "op@example.org"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v.to_owned()))
    .collect();
    rec.finish(meta.into()).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let id = uuid::Uuid::new_v4().to_string();
    assert_eq!(put(&t, &token, &id, Some(&sha256_hex(&bytes)), bytes).await.status(), StatusCode::CREATED);
    let e = t.store().episode(&id).await.unwrap().unwrap();
    assert_eq!(e.qa_status.as_str(), "failed");
    assert!(e.qa_detail.contains("finite joint positions") && e.qa_detail.contains("no camera images"), "{}", e.qa_detail);
    // Review rejects it on ingest, and no one can accept it into a release.
    assert_eq!((e.review, e.review_detail.as_str()), (portal_protocol::ReviewState::Rejected, "failed QA"));
    let admin = t.create_user("curator@example.org", portal_protocol::Role::Admin).await;
    let admin = t.api(&t.token_for(&admin).await);
    let review = t.url(&format!("/api/v1/episodes/{id}/review"));
    let (status, code, message) = json_error(admin.post(&review).json(&json!({"state": "accepted"})).send().await.unwrap()).await;
    assert_eq!((status, code.as_str()), (StatusCode::CONFLICT, "review_refused"), "{message}");
    assert!(message.contains("failed QA"), "{message}");
    // Malformed, hostile and oversized decisions are refused and change nothing.
    for (body, want) in [
        (json!({"state": "maybe"}), StatusCode::UNPROCESSABLE_ENTITY),
        (json!({"state": "rejected", "by": "someone else"}), StatusCode::UNPROCESSABLE_ENTITY),
        (json!({"state": "rejected", "note": "x".repeat(501)}), StatusCode::UNPROCESSABLE_ENTITY),
    ] {
        let res = admin.post(&review).json(&body).send().await.unwrap();
        assert_eq!(res.status(), want, "{body}: {}", res.text().await.unwrap());
    }
    let res = admin.post(&review).header("content-type", "application/json").body("{not json").send().await.unwrap();
    assert!(res.status().is_client_error(), "{}", res.status());
    let gone = t.url(&format!("/api/v1/episodes/{}/review", uuid::Uuid::new_v4()));
    assert_eq!(admin.post(&gone).json(&json!({"state": "rejected"})).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    // An operator who reviews nobody's takes does not see this one at all.
    let op = t.create_user("op@example.org", portal_protocol::Role::Operator).await;
    let res = t.api(&t.token_for(&op).await).post(&review).json(&json!({"state": "needs_review"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    let researcher = t.create_user("res@example.org", portal_protocol::Role::Researcher).await;
    let res = t.api(&t.token_for(&researcher).await).post(&review).json(&json!({"state": "needs_review"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    assert_eq!(t.store().episode(&id).await.unwrap().unwrap().reviewed_by, None, "a refusal changed the episode");
    // An admin may hold it for review, with a reason that is escaped where it is shown.
    let res = admin.post(&review).json(&json!({"state": "needs_review", "note": "<script>x</script> look again"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let info: serde_json::Value = res.json().await.unwrap();
    assert_eq!((info["review"].as_str(), info["review_detail"].as_str()), (Some("needs_review"), Some("<script>x</script> look again")));
    let boss = t.create_user("boss@example.org", portal_protocol::Role::Admin).await;
    let (status, page) = t.session_for(&boss).await.get_text("/admin/review").await;
    assert_eq!(status, StatusCode::OK);
    assert!(page.contains("&#60;script&#62;x") && !page.contains("<script>x"), "not escaped: {page}");
    t.stop().await;
}

#[tokio::test]
async fn an_operators_reviewer_decides_their_takes_and_nothing_else() {
    let t = TestServer::start().await;
    let (_, robot) = t.register_robot("cell-review", &["pouring"]).await;
    let user = |email: &'static str, role| t.create_user(email, role);
    let (ada, bea, cy) = (
        user("ada@example.org", portal_protocol::Role::Operator).await,
        user("bea@example.org", portal_protocol::Role::Operator).await,
        user("cy@example.org", portal_protocol::Role::Operator).await,
    );
    let admin = user("chief@example.org", portal_protocol::Role::Admin).await;
    let researcher = user("res@example.org", portal_protocol::Role::Researcher).await;
    // Ada's take, held for review, and an expert demonstration beside it.
    let take = crate::datasets::upload(&t, &robot, "pouring", 40, &[]).await;
    let demo = crate::datasets::upload(&t, &robot, "pouring", 40, &[]).await;
    t.execute_sql(&format!("UPDATE episodes SET source = 'teleop', operator_id = {}, review = 'needs_review' WHERE id = '{take}'", ada.id))
        .await;
    let (api, admin_api) = (t.api(&t.token_for(&bea).await), t.api(&t.token_for(&admin).await));
    let decide = |id: &str| t.url(&format!("/api/v1/episodes/{id}/review"));
    let assign = |operator: i64, reviewer: i64| t.url(&format!("/api/v1/admin/users/{operator}/reviewers/{reviewer}"));

    // Before an admin makes her a reviewer, Bea sees neither the take nor a queue.
    assert_eq!(api.post(decide(&take)).json(&json!({"state": "rejected"})).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let (status, page) = t.session_for(&bea).await.get_text("/review").await;
    assert_eq!(status, StatusCode::OK);
    assert!(!page.contains(&take) && page.contains("an admin made you a reviewer of"), "{page}");
    // Who may be whose reviewer: not oneself, not a researcher; only admins assign.
    let (status, code, _) = json_error(admin_api.put(assign(ada.id, ada.id)).send().await.unwrap()).await;
    assert_eq!((status, code.as_str()), (StatusCode::CONFLICT, "review_refused"));
    let (status, _, why) = json_error(admin_api.put(assign(ada.id, researcher.id)).send().await.unwrap()).await;
    assert!(status == StatusCode::CONFLICT && why.contains("reviewers are operators or admins"), "{status} {why}");
    assert_eq!(admin_api.put(assign(ada.id, 987_654)).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let res = t.api(&t.token_for(&cy).await).put(assign(ada.id, cy.id)).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    for _ in 0..2 {
        assert_eq!(admin_api.put(assign(ada.id, bea.id)).send().await.unwrap().status(), StatusCode::NO_CONTENT);
    }
    assert_eq!(t.store().take_reviewers().await.unwrap(), [(ada.id, bea.id)]);

    // Now Bea reviews Ada's take from her own page, and the API, and sees its recording.
    let (_, page) = t.session_for(&bea).await.get_text("/review").await;
    assert!(page.contains(&format!("/review/episodes/{take}/review")) && !page.contains(&demo), "{page}");
    assert_eq!(api.get(t.url(&format!("/api/v1/episodes/{take}/recording"))).send().await.unwrap().status(), StatusCode::OK);
    let res = api.post(decide(&take)).json(&json!({"state": "rejected", "note": "the cup tipped"})).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK, "{}", res.text().await.unwrap());
    let e = t.store().episode(&take).await.unwrap().unwrap();
    assert_eq!((e.review, e.reviewed_by), (portal_protocol::ReviewState::Rejected, Some(bea.id)));
    // Nothing else: not the expert's demonstration, not Ada's take for Cy, not Ada's own take for Ada.
    assert_eq!(api.post(decide(&demo)).json(&json!({"state": "rejected"})).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let cy_api = t.api(&t.token_for(&cy).await);
    assert_eq!(cy_api.post(decide(&take)).json(&json!({"state": "accepted"})).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let ada_api = t.api(&t.token_for(&ada).await);
    let (status, code, _) = json_error(ada_api.post(decide(&take)).json(&json!({"state": "accepted"})).send().await.unwrap()).await;
    assert_eq!((status, code.as_str()), (StatusCode::FORBIDDEN, "forbidden"));
    // The admins' page shows who reviews whom; every change is audited; taking the role away ends it.
    let (_, users) = t.session_for(&admin).await.get_text("/admin/users").await;
    assert!(users.contains("bea@example.org</span>") || users.contains(">bea@example.org<"), "{users}");
    assert_eq!(admin_api.delete(assign(ada.id, bea.id)).send().await.unwrap().status(), StatusCode::NO_CONTENT);
    assert_eq!(api.post(decide(&take)).json(&json!({"state": "accepted"})).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let audit = t.store().audit_log(20).await.unwrap();
    let actions: Vec<&str> = audit.iter().map(|a| a.action.as_str()).collect();
    assert_eq!(actions.iter().filter(|a| **a == "take_reviewer.add").count(), 1, "the repeated assignment changed nothing: {actions:?}");
    assert!(actions.contains(&"take_reviewer.remove") && actions.contains(&"episode.review"), "{actions:?}");
    // The next release leaves the take its reviewer rejected out, and says so.
    let res = admin_api
        .post(t.url("/api/v1/datasets"))
        .json(&crate::datasets::release_request("reviewed", "1.0.0", json!({})))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED, "{}", res.text().await.unwrap());
    let m = crate::datasets::wait_published(&t, "reviewed", "1.0.0", std::time::Duration::from_secs(60)).await;
    assert_eq!(m.split_episodes.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(), [demo.as_str()]);
    assert_eq!(m.release.stats[0].left_out_by_review, [("rejected".to_owned(), 1)].into_iter().collect());
    t.stop().await;
}

#[tokio::test]
async fn held_out_conditions_never_enter_the_catalogue_outside_evaluation() {
    let t = TestServer::start().await;
    let (robot_id, token) = t.register_robot("cell-split", &["scooping"]).await;
    let dir = tempfile::tempdir().unwrap();
    let upload = |name: &str, overrides: Vec<(&'static str, String)>| {
        let path = dir.path().join(format!("{name}.mcap"));
        let o: Vec<(&str, &str)> = overrides.iter().map(|(k, v)| (*k, v.as_str())).collect();
        synthetic_recording_with(&path, "scooping", 6, &o);
        std::fs::read(&path).unwrap()
    };
    let split = portal_sim::split::of(portal_protocol::Task::Scooping);
    let test_location = split.test_locations[0].as_str().to_owned();
    let held_target = split.held_out_targets()[0].id.to_owned();
    let held_material = split.held_out_materials()[0].id.to_owned();
    for (what, overrides) in [
        ("an expert demonstration at a test location", vec![("location", test_location.clone())]),
        ("a teleoperated episode with a held-out object", vec![("source", "teleop".into()), ("target", held_target.clone())]),
        ("a replay with a held-out material", vec![("source", "replay".into()), ("material", held_material.clone())]),
        (
            "a policy episode that claims a trial nobody runs",
            vec![("source", "policy".into()), ("location", test_location.clone()), ("trial_id", "424242".into())],
        ),
        ("a made-up location", vec![("location", "on-the-moon".into())]),
    ] {
        let bytes = upload(what, overrides);
        let id = uuid::Uuid::new_v4().to_string();
        let res = put(&t, &token, &id, Some(&sha256_hex(&bytes)), bytes).await;
        assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY, "{what}");
        let body = res.text().await.unwrap();
        assert!(body.contains("held out for evaluation"), "{what}: {body}");
        assert!(t.store().episode(&id).await.unwrap().is_none(), "{what} left a row");
    }
    // A teleoperated take at training conditions must name a console session of this robot:
    // the operator comes from the session, never from the file.
    for session in [None, Some("no-such-session")] {
        let mut o = vec![("source", "teleop".to_owned())];
        o.extend(session.map(|s| ("teleop_session", s.to_owned())));
        let bytes = upload(&format!("teleop-{session:?}"), o);
        let id = uuid::Uuid::new_v4().to_string();
        let res = put(&t, &token, &id, Some(&sha256_hex(&bytes)), bytes).await;
        assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY, "{session:?}");
        assert!(res.text().await.unwrap().contains("console session"));
        assert!(t.store().episode(&id).await.unwrap().is_none());
    }
    // One session, one collection: its first take fixes the task, cell class, cameras and
    // rate; a take of the same session recorded otherwise is refused with both, never mixed.
    let collector = t.create_user("collector@example.org", Role::Operator).await;
    let cli = portal_store::AuditActor::CLI;
    t.store().set_robot_mode(cli, robot_id, portal_protocol::RobotMode::Teleop, "t").await.unwrap();
    t.store().open_teleop_session("collect-1", robot_id, collector.id, false, portal_store::now_millis(), 60_000).await.unwrap();
    let take = |hz: &str, cameras: &str| {
        vec![
            ("source", "teleop".to_owned()),
            ("teleop_session", "collect-1".into()),
            ("control_hz", hz.into()),
            ("cameras", cameras.into()),
        ]
    };
    for (n, (hz, cameras, status)) in [
        ("30", "front", StatusCode::CREATED),
        ("15", "front", StatusCode::UNPROCESSABLE_ENTITY),
        ("30", "front,wrist", StatusCode::UNPROCESSABLE_ENTITY),
        ("30", "front", StatusCode::CREATED),
    ]
    .into_iter()
    .enumerate()
    {
        let bytes = upload(&format!("collect-{n}"), take(hz, cameras));
        let id = uuid::Uuid::new_v4().to_string();
        let res = put(&t, &token, &id, Some(&sha256_hex(&bytes)), bytes).await;
        if status == StatusCode::CREATED {
            assert_eq!(res.status(), status, "take {n}: {}", res.text().await.unwrap());
            assert_eq!(t.store().episode(&id).await.unwrap().unwrap().operator_id, Some(collector.id));
        } else {
            let (got, code, message) = json_error(res).await;
            assert_eq!((got, code.as_str()), (status, "session_mixed"), "take {n}: {message}");
            assert!(message.contains("cameras front, 30 Hz") && message.contains(&format!("cameras {cameras}, {hz} Hz")), "{message}");
            assert!(t.store().episode(&id).await.unwrap().is_none(), "a refused take was catalogued");
        }
    }
    t.store().close_teleop_session("collect-1", "done", portal_store::now_millis()).await.unwrap();
    t.store().set_robot_mode(cli, robot_id, portal_protocol::RobotMode::Evaluation, "t").await.unwrap();

    // The catalogue holds no non-evaluation episode at a held-out condition.
    let all =
        t.store().episodes(portal_store::EpisodeFilter { robot_id: Some(robot_id), limit: 1000, ..Default::default() }).await.unwrap();
    assert!(all.iter().all(|e| split.held_out_reason(&e.target, &e.material, &e.location).is_none() || e.source.as_str() == "policy"));

    // The recording of a trial this robot runs under a held-out condition is accepted.
    let researcher = t.create_user("split@example.org", portal_protocol::Role::Researcher).await;
    let pat = t.token_for(&researcher).await;
    crate::scheduling::submit(&t, &pat, "held-out trial").await;
    let robot = t.store().robot(robot_id).await.unwrap().unwrap();
    let trial = loop {
        let now = portal_store::now_millis();
        let leased = t
            .store()
            .lease_trial(
                robot_id,
                &robot.cell_class,
                &[portal_protocol::Task::Scooping],
                "l",
                portal_store::LeaseTerms { now, lease_ms: 60_000, usage_window_ms: 1 },
            )
            .await
            .unwrap()
            .expect("a trial");
        if split.held_out_reason(&leased.target, &leased.material, &leased.location).is_some() {
            break leased;
        }
        let done = crate::scheduling::direct_finish();
        t.store().finish_trial(leased.robot_id.unwrap(), leased.id, "l", done, None, 3, now).await.unwrap();
    };
    let bytes = upload(
        "trial",
        vec![
            ("source", "policy".into()),
            ("trial_id", trial.id.to_string()),
            ("target", trial.target.clone()),
            ("material", trial.material.clone()),
            ("location", trial.location.clone()),
        ],
    );
    let id = uuid::Uuid::new_v4().to_string();
    assert_eq!(put(&t, &token, &id, Some(&sha256_hex(&bytes)), bytes).await.status(), StatusCode::CREATED);
    t.stop().await;
}

#[tokio::test]
async fn the_worker_retries_an_upload_until_the_server_is_back() {
    let mut t = TestServer::start().await;
    let (_, token) = t.register_robot("cell-r", &["scooping"]).await;
    let spool = tempfile::tempdir().unwrap();
    let uploader = Uploader::new(&t.base, &token, spool.path().to_owned(), Duration::from_millis(400)).unwrap();
    let id = uuid::Uuid::new_v4().to_string();
    synthetic_recording(&uploader.draft_path(&id), "scooping", 20);
    let sealed = uploader.seal(&id).unwrap();
    let (sha, _) = portal_worker::upload::digest(&sealed).await.unwrap();
    assert_eq!(uploader.pending(), vec![id.clone()]);

    t.stop_server().await;
    let (_stop, mut stopped) = tokio::sync::watch::channel(false);
    let up = uploader.clone();
    let job_id = id.clone();
    let job = tokio::spawn(async move { up.upload(&job_id, &mut stopped).await });
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(!job.is_finished(), "the upload waits for the server");
    t.start_again().await;
    let receipt = tokio::time::timeout(Duration::from_secs(30), job).await.expect("confirmed in time").unwrap().unwrap();
    assert_eq!(receipt.sha256, sha);
    assert!(!sealed.exists() && uploader.pending().is_empty(), "confirmed uploads leave the spool");
    assert_eq!(t.store().episode(&id).await.unwrap().unwrap().sha256, sha);
    t.stop().await;
}
