//! Dataset releases and the episode catalogue, end to end: the starter release recorded by the
//! simulated cells, builds, immutable publication, downloads checked against the manifest,
//! the LeRobot export read by pyarrow, refusals, interrupted builds and the catalogue filters.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use portal_protocol::dataset::{EpisodePage, ReleaseInfo, ReleaseManifest};
use portal_protocol::{DataSplit, ReleaseState, Role};
use reqwest::StatusCode;
use serde_json::json;

use crate::episodes::{offline_metric, put, sha256_hex, submit_example};
use crate::harness::*;

fn card() -> serde_json::Value {
    json!({
        "motivation": "Tests.", "composition": "Synthetic pouring recordings.", "collection_process": "Written by the test.",
        "preprocessing": "None.", "uses": "Testing releases.", "distribution": "Nowhere.", "maintenance": "Nobody."
    })
}

pub(crate) fn release_request(name: &str, version: &str, filter: serde_json::Value) -> serde_json::Value {
    json!({"name": name, "version": version, "license": "CC-BY-4.0", "card": card(), "filter": filter})
}

/// Uploads a synthetic recording (30 Hz, one front camera) as robot `token`; its id.
pub(crate) async fn upload(t: &TestServer, token: &str, task: &str, steps: u64, overrides: &[(&str, &str)]) -> String {
    upload_sized(t, token, task, steps, overrides, (16, 12)).await
}

/// [`upload`] with a `width × height` camera (16 × 12 is too small for an episode video).
pub(crate) async fn upload_sized(
    t: &TestServer,
    token: &str,
    task: &str,
    steps: u64,
    overrides: &[(&str, &str)],
    size: (u32, u32),
) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.mcap");
    let mut all = vec![("control_hz", "30"), ("cameras", "front")];
    all.extend_from_slice(overrides);
    crate::episodes::synthetic_recording_sized(&path, task, steps, &all, size);
    let bytes = std::fs::read(&path).unwrap();
    let id = uuid::Uuid::new_v4().to_string();
    let res = put(t, token, &id, Some(&sha256_hex(&bytes)), bytes).await;
    assert_eq!(res.status(), StatusCode::CREATED, "{}", res.text().await.unwrap());
    let e = t.store().episode(&id).await.unwrap().unwrap();
    assert_eq!(e.qa_status.as_str(), "passed", "{}", e.qa_detail);
    id
}

/// The offline metric's frozen set for `task`, once the portal has recorded it.
async fn wait_set(t: &TestServer, task: portal_protocol::Task, within: Duration) -> portal_store::ValidationSet {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        if let Some(set) = t.store().validation_set(task.as_str()).await.unwrap() {
            return set;
        }
        assert!(tokio::time::Instant::now() < deadline, "no offline metric set for {task:?} within {within:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

pub(crate) async fn wait_published(t: &TestServer, name: &str, version: &str, within: Duration) -> ReleaseManifest {
    let deadline = Instant::now() + within;
    loop {
        let all = t.store().releases(true).await.unwrap();
        if let Some(r) = all.into_iter().find(|r| r.name == name && r.version == version) {
            match r.state {
                ReleaseState::Published => break,
                ReleaseState::Failed => panic!("the build of {name} {version} failed: {}", r.error),
                ReleaseState::Building => {}
            }
        }
        assert!(Instant::now() < deadline, "{name} {version} was not published in time");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let res = reqwest::get(t.url(&format!("/api/v1/datasets/{name}/{version}"))).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    res.json().await.unwrap()
}

/// Downloads every file of a release into `dir`, checking sizes and checksums against the
/// manifest and against `SHA256SUMS`; the bytes by path.
pub(crate) async fn download_all(t: &TestServer, m: &ReleaseManifest, dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let sums = reqwest::get(t.url(&format!("{}/SHA256SUMS", m.release.url))).await.unwrap().text().await.unwrap();
    let listed: BTreeMap<String, String> =
        sums.lines().map(|l| l.split_once("  ").map(|(h, p)| (p.to_owned(), h.to_owned())).expect("sha256sum format")).collect();
    assert_eq!(listed.len(), m.files.len());
    let mut out = BTreeMap::new();
    for f in &m.files {
        let res = reqwest::get(t.url(&f.url)).await.unwrap();
        assert_eq!(res.status(), StatusCode::OK, "{}", f.path);
        let bytes = res.bytes().await.unwrap().to_vec();
        assert_eq!(bytes.len() as u64, f.bytes, "{}", f.path);
        assert_eq!(sha256_hex(&bytes), f.sha256, "{} matches its manifest checksum", f.path);
        assert_eq!(listed[&f.path], f.sha256, "{} in SHA256SUMS", f.path);
        let local = dir.join(&f.path);
        std::fs::create_dir_all(local.parent().unwrap()).unwrap();
        std::fs::write(&local, &bytes).unwrap();
        out.insert(f.path.clone(), bytes);
    }
    out
}

/// A Python with pyarrow and the `mcap` reader.
pub(crate) fn python() -> Option<PathBuf> {
    python_with("pyarrow, mcap", "PORTAL_TEST_PYARROW", "pip install pyarrow mcap")
}

/// Reads a downloaded release with pyarrow and the Python MCAP reader: per exported episode,
/// its rows, timestamps, first action and done flags, and the command count of its MCAP file.
const READER: &str = r#"
import json, sys, os
import pyarrow.parquet as pq
from mcap.reader import make_reader
root = sys.argv[1]
lr = os.path.join(root, "lerobot")
info = json.load(open(os.path.join(lr, "meta", "info.json")))
data = pq.read_table(os.path.join(lr, "data", "chunk-000", "file-000.parquet")).to_pydict()
eps = pq.read_table(os.path.join(lr, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pydict()
tasks = pq.read_table(os.path.join(lr, "meta", "tasks.parquet")).to_pydict()
fps = info["fps"]
QUALITY = ["duration_ratio", "jerk_rms", "idle_share", "dropped_frame_share", "latency_spike_share", "rtt_p99_ms", "intervention_share"]
out = {"info": info, "tasks": tasks, "episodes": {}}
for i, idx in enumerate(eps["episode_index"]):
    eid = eps["portal/episode_id"][i]
    rows = [r for r, e in enumerate(data["episode_index"]) if e == idx]
    ts = [data["timestamp"][r] for r in rows]
    frames = [data["frame_index"][r] for r in rows]
    commands, command_times, rewards = [], [], []
    with open(os.path.join(root, "mcap", eid + ".mcap"), "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/robot/command", "/task/reward"], log_time_order=True):
            body = json.loads(message.data)
            if channel.topic == "/robot/command":
                commands.append(body["position"])
                command_times.append(message.log_time)
            else:
                rewards.append((message.log_time, body["grams"]))
    # The fixed-rate grid from the commands' recorded times, drawn here on its own: the
    # command nearest each grid time, and how far it was.
    period = 1e9 / fps
    grid_rows = round((command_times[-1] - command_times[0]) / period) + 1
    errors = [min(abs(ct - (command_times[0] + k * period)) for ct in command_times) / 1e6 for k in range(grid_rows)]
    # What each row's reward must be: the newest recorded reward at or before its command.
    expected = [([g for t, g in rewards if t <= ct] or [0.0])[-1] for ct in command_times]
    out["episodes"][eid] = {
        "index": idx, "split": eps["portal/split"][i], "length": eps["length"][i], "rows": len(rows),
        "timestamps_ok": all(abs(t - k / fps) < 1e-4 for t, k in zip(ts, frames)) and frames == list(range(len(rows))),
        "first_action": data["action"][rows[0]], "last_action": data["action"][rows[-1]],
        "done": [data["next.done"][r] for r in rows].count(True), "last_done": data["next.done"][rows[-1]],
        "mcap_commands": len(commands), "mcap_first": commands[0], "mcap_last": commands[-1],
        "rewards_ok": all(abs(data["next.reward"][r] - g) < 1e-3 for r, g in zip(rows, expected)),
        "reward_levels": len(set(data["next.reward"][r] for r in rows)),
        "successes": [data["next.success"][r] for r in rows].count(True), "last_success": data["next.success"][rows[-1]],
        "episode_success": eps["portal/success"][i],
        "grid_rows": grid_rows,
        "resampling_max_ms": [eps["portal/resampling_error_max_ms"][i], max(errors)],
        "resampling_mean_ms": [eps["portal/resampling_error_mean_ms"][i], sum(errors) / len(errors)],
        "review": eps["portal/review"][i], "source": eps["portal/source"][i],
        "quality": {name: eps["portal/quality_" + name][i] for name in QUALITY},
    }
out["stats"] = json.load(open(os.path.join(lr, "meta", "stats.json")))
print(json.dumps(out))
"#;

/// What `lerobot-doctor check` may say of a release and why it is the data's, not the
/// export's: the scripted expert holds still at the start and the end of its demonstrations
/// ("frozen" actions; the card says so), and the gripper never moves in these tasks ("zero
/// variance", "constant dimension"; its statistics are a constant's, `CONSTANT_STD`). "N/M
/// episode(s) flagged" sums up the per-episode warnings, each of which is checked on its own.
const DATAS_OWN: &[&str] = &["frozen", "zero variance", "constant dimension", "episode(s) flagged"];

/// `lerobot-doctor` (a tool this project did not write) checks an exported release: nothing it
/// fails, and no warning of its that the export could have caused.
fn doctor_finds_nothing_of_the_exports_doing(lerobot: &Path) {
    doctor_finds_nothing_of_the_exports_doing_but(lerobot, &[]);
}

/// [`doctor_finds_nothing_of_the_exports_doing`], with warnings the caller knows are its
/// release's data (each the start of the doctor's message).
pub(crate) fn doctor_finds_nothing_of_the_exports_doing_but(lerobot: &Path, data: &[&str]) {
    let Some(python) = python_with("lerobot_doctor", "PORTAL_TEST_PYARROW", "pip install lerobot-doctor") else { return };
    let run = "import sys; from lerobot_doctor.cli import main; sys.argv = ['lerobot-doctor', 'check', sys.argv[1], '--json']; main()";
    let out = std::process::Command::new(&python).arg("-c").arg(run).arg(lerobot).output().unwrap();
    let report: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("lerobot-doctor said no report ({e}): {}", String::from_utf8_lossy(&out.stderr)));
    let mut complaints = Vec::new();
    for check in report["checks"].as_array().unwrap() {
        for m in check["messages"].as_array().unwrap() {
            let (severity, text) = (m["severity"].as_str().unwrap(), m["message"].as_str().unwrap());
            // A reward, done or success column that never varies would be the export's.
            let data = (DATAS_OWN.iter().any(|d| text.to_lowercase().contains(d)) && !text.starts_with("next."))
                || data.iter().any(|d| text.starts_with(d));
            if severity == "FAIL" || (severity == "WARN" && !data) {
                complaints.push(format!("{} {severity}: {text}", check["name"]));
            }
        }
    }
    assert!(complaints.is_empty(), "lerobot-doctor:\n{}\n{report:#}", complaints.join("\n"));
}

/// Opens an exported release with the real LeRobot loader (`LeRobotDataset` of the `lerobot`
/// package): its length, episodes, a frame's decoded video and its task text.
const LEROBOT_LOADER: &str = r#"
import json, sys
try:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
except ImportError:
    from lerobot.common.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("portal/release", root=sys.argv[1])
first, last = ds[0], ds[len(ds) - 1]
image = first["observation.images.front"]
print(json.dumps({
    "len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
    "image_shape": list(image.shape), "image_dtype": str(image.dtype),
    "image_range": [float(image.min()), float(image.max())],
    "task": first["task"], "task_type": type(first["task"]).__name__,
    "keys": sorted(first.keys()),
    "last_reward": float(last["next.reward"]), "last_done": bool(last["next.done"]),
    "interventions": int(sum(bool(v) for v in ds.hf_dataset["intervention"])) if "intervention" in ds.features else None,
}))
"#;

/// The real LeRobot loader opens the release, when `PORTAL_TEST_LEROBOT` names a Python that
/// has the `lerobot` package (it pulls PyTorch, too heavy for every CI run), with
/// `rows` rows (pyarrow's count), `interventions` of them driven by their operator (`None`: the
/// release has no such column).
pub(crate) fn lerobot_loads(lerobot: &Path, m: &ReleaseManifest, rows: i64, interventions: Option<u64>) {
    let Ok(python) = std::env::var("PORTAL_TEST_LEROBOT") else {
        eprintln!("PORTAL_TEST_LEROBOT is not set: the LeRobot loader is not tried (pip install lerobot)");
        return;
    };
    let out = std::process::Command::new(&python).env("HF_HUB_OFFLINE", "1").arg("-c").arg(LEROBOT_LOADER).arg(lerobot).output().unwrap();
    assert!(out.status.success(), "LeRobotDataset could not open the release: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or_default();
    println!("LeRobotDataset: {line}");
    let got: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(got["len"].as_i64(), Some(rows), "{got}");
    assert_eq!(got["episodes"].as_u64(), Some(m.split_episodes.len() as u64), "{got}");
    let shape: Vec<u64> = got["image_shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert!(shape.len() == 3 && shape[0] == 3 && shape[1] >= 48 && shape[2] >= 64, "a decoded RGB frame: {got}");
    let range: Vec<f64> = got["image_range"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(range[1] > range[0] && range[1] <= 1.0 && range[0] >= 0.0, "a real picture, not a blank one: {got}");
    assert_eq!(got["task_type"], "str", "{got}");
    assert!(!got["task"].as_str().unwrap_or_default().is_empty(), "{got}");
    assert_eq!(got["last_done"], true, "{got}");
    assert_eq!(got["interventions"].as_u64(), interventions, "{got}");
}

fn read_with_python(python: &Path, root: &Path) -> serde_json::Value {
    let out = std::process::Command::new(python).arg("-c").arg(READER).arg(root).output().unwrap();
    assert!(out.status.success(), "the pyarrow reader failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
    a.iter().zip(b).all(|(x, y)| (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-5)
}

/// What the outside readers saw agrees with the manifest and the masters.
fn check_export(read: &serde_json::Value, m: &ReleaseManifest) {
    let info = &read["info"];
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_episodes"].as_u64().unwrap(), m.split_episodes.len() as u64);
    let eps = read["episodes"].as_object().unwrap();
    assert_eq!(eps.len(), m.split_episodes.len());
    for e in &m.split_episodes {
        let r = &eps[&e.id];
        assert_eq!(r["index"].as_i64().unwrap(), e.index, "{}", e.id);
        assert_eq!(r["split"], e.split.as_str());
        let rows = r["rows"].as_u64().unwrap();
        assert_eq!(rows, r["mcap_commands"].as_u64().unwrap(), "one row per recorded command");
        assert_eq!(rows, r["grid_rows"].as_u64().unwrap(), "a simulated cell keeps its rate: its grid is its commands");
        for key in ["resampling_max_ms", "resampling_mean_ms"] {
            let [written, measured] = [0, 1].map(|i| r[key][i].as_f64().unwrap());
            assert!((written - measured).abs() < 1e-3 && written < 1.0, "{key}: {written} written, {measured} measured: {}", e.id);
        }
        assert_eq!(rows, r["length"].as_u64().unwrap());
        assert_eq!(rows as i64, e.steps, "{}", e.id);
        // A release holds accepted episodes, with the metrics review judged them by.
        assert_eq!((&r["review"], &r["source"]), (&json!("accepted"), &json!(e.source.as_str())), "{}", e.id);
        let q = &r["quality"];
        assert!(
            q["jerk_rms"].as_f64().is_some_and(|j| j >= 0.0) && q["idle_share"].as_f64().is_some_and(|i| (0.0..=1.0).contains(&i)),
            "{q}"
        );
        assert_eq!(r["timestamps_ok"], true, "timestamps are frame_index / fps");
        assert!(close(&r["first_action"], &r["mcap_first"]) && close(&r["last_action"], &r["mcap_last"]), "actions are the commands: {r}");
        assert_eq!((r["done"].as_u64(), &r["last_done"]), (Some(1), &json!(true)));
        assert_eq!(r["rewards_ok"], true, "each row carries the reward so far at its step: {}", e.id);
        if e.reward_g.is_some_and(|g| g > 0.0) {
            assert!(r["reward_levels"].as_u64().unwrap() > 1, "the reward grows over the episode, row by row: {}", e.id);
        }
        // `next.success` only on the last row, and only for a success.
        let succeeded = r["episode_success"] == json!(true);
        assert_eq!((r["successes"].as_u64(), &r["last_success"]), (Some(u64::from(succeeded)), &json!(succeeded)), "{}", e.id);
    }
    // Every feature of the data has its statistics.
    let stats = read["stats"].as_object().unwrap();
    for feature in ["observation.state", "action", "next.reward", "next.done", "next.success"] {
        assert!(stats.contains_key(feature), "stats.json has {feature}");
    }
    // Splits are contiguous ranges, as info.json says.
    for (split, range) in info["splits"].as_object().unwrap() {
        let (a, b) = range.as_str().unwrap().split_once(':').unwrap();
        let (a, b): (i64, i64) = (a.parse().unwrap(), b.parse().unwrap());
        let members: BTreeSet<i64> = m.split_episodes.iter().filter(|e| e.split.as_str() == split).map(|e| e.index).collect();
        assert_eq!(members, (a..b).collect::<BTreeSet<_>>(), "{split}");
    }
}

#[tokio::test]
async fn the_starter_release_and_the_private_offline_set_are_recorded_and_the_set_is_never_released() {
    let t = TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.starter_demos = 3;
        c.offline_demos = 2;
    })
    .await;
    // Submitted before any set exists: measured once the portal freezes one.
    let researcher = t.create_user("early@example.org", Role::Researcher).await;
    let rt = t.token_for(&researcher).await;
    let created = submit_example(&t, &rt, "early bird").await;
    // Cancelled at once, so its 36 trials do not hold the pouring cell (evaluation comes before
    // commissioned recordings); the offline metric measures it all the same.
    let res = t.api(&rt).post(t.url(&format!("/api/v1/submissions/{created}/cancel"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK, "{}", res.text().await.unwrap());

    // Asked for before it exists, the starter release says how far along it is.
    let deadline = Instant::now() + Duration::from_secs(300);
    let said = loop {
        let res = reqwest::get(t.url("/api/v1/datasets/toto-sim/2.0.0")).await.unwrap();
        let (status, body) = (res.status(), res.text().await.unwrap());
        // Progress names the tasks of the cells connected so far: wait for both.
        let recording = body.contains("is being recorded by this portal's simulated cells");
        if status == StatusCode::NOT_FOUND && recording && body.contains("pouring ") && body.contains("scooping ") {
            break body;
        }
        assert!(status == StatusCode::NOT_FOUND && Instant::now() < deadline, "{status} {body}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(said.contains("pouring ") && said.contains(" of 3") && said.contains("demonstrations"), "{said}");
    let (_, page) = t.browser().get_text("/datasets").await;
    if page.contains("id=\"starter-progress\"") {
        assert!(page.contains("id=\"starter-note\">toto-sim 2.0.0 "), "the datasets page says it too");
    }
    let m = wait_published(&t, "toto-sim", "2.0.0", Duration::from_secs(300)).await;
    let mut held_out = BTreeSet::new();
    assert_eq!((m.release.license.as_str(), m.release.episodes), ("CC-BY-4.0", 6));
    assert_eq!(m.release.stats.len(), 2, "both tasks: {:?}", m.release.stats);
    for task in portal_protocol::Task::ALL {
        let s = m.release.stats.iter().find(|s| s.task == task.as_str()).unwrap();
        assert_eq!((s.episodes, s.train + s.validation, s.by_source.get("expert")), (3, 3, Some(&3)));
        assert!(s.validation >= 1 && s.train >= 1, "{s:?}");
        assert!(s.mean_length_steps > 50.0 && s.success_rate.is_some());
        let seeds = portal::datasets::starter::seeds(task, 3);
        let split = portal_sim::split::of(task);
        for e in m.split_episodes.iter().filter(|e| e.task == task.as_str()) {
            let c = t.store().episode(&e.id).await.unwrap().unwrap();
            assert!(seeds.contains(&c.seed.unwrap()), "recorded at a starter seed");
            assert_eq!(split.held_out_reason(&c.target, &c.material, &c.location), None, "at training conditions");
        }
        // The offline metric's set is the portal's own recordings at the same conditions, in no release.
        // The set and the release are recorded side by side; either may finish first.
        let set = wait_set(&t, task, Duration::from_secs(120)).await;
        assert_eq!((set.version, set.episodes.len()), (1, 2));
        for (id, _) in &set.episodes {
            let c = t.store().episode(id).await.unwrap().unwrap();
            assert!(portal::results::metric_set::seeds(task, 2).contains(&c.seed.unwrap()), "recorded at the set's own seed");
            assert_eq!(split.held_out_reason(&c.target, &c.material, &c.location), None, "at training conditions");
            assert!(!m.split_episodes.iter().any(|e| &e.id == id), "never released");
            held_out.insert(id.clone());
        }
    }
    let offline = offline_metric(&t, &rt, created, Duration::from_secs(120)).await;
    assert_eq!(offline.offline_metric_set, "pouring-v1");

    // Every file downloads and matches its checksum; ranges are honoured.
    let dir = tempfile::tempdir().unwrap();
    let files = download_all(&t, &m, dir.path()).await;
    for path in [
        "README.md",
        "lerobot/meta/info.json",
        "lerobot/meta/stats.json",
        "lerobot/meta/tasks.parquet",
        "lerobot/meta/episodes/chunk-000/file-000.parquet",
        "lerobot/data/chunk-000/file-000.parquet",
        "lerobot/videos/observation.images.front/chunk-000/file-000.mp4",
    ] {
        assert!(files.contains_key(path), "{path} in {:?}", files.keys().collect::<Vec<_>>());
    }
    assert_eq!(files.keys().filter(|p| p.starts_with("mcap/")).count(), 6);
    let readme = String::from_utf8(files["README.md"].clone()).unwrap();
    assert!(readme.contains("## Collection process") && readme.contains("| pouring | 3 |"), "{readme}");
    let video = m.files.iter().find(|f| f.path.ends_with(".mp4")).unwrap();
    let res = t.browser().http.get(t.url(&video.url)).header("range", "bytes=10-19").send().await.unwrap();
    assert_eq!(res.status(), StatusCode::PARTIAL_CONTENT);
    assert_eq!(res.bytes().await.unwrap().to_vec(), files[&video.path][10..20].to_vec());
    if let Some(p) = crate::video::ffprobe(&files[&video.path]) {
        let rows: i64 = m.split_episodes.iter().map(|e| e.steps).sum();
        assert_eq!((p.codec.as_str(), i64::from(p.frames)), ("h264", rows), "one video frame per exported row");
    }
    if let Some(python) = python() {
        check_export(&read_with_python(&python, dir.path()), &m);
    }
    doctor_finds_nothing_of_the_exports_doing(&dir.path().join("lerobot"));
    // The expert's demonstrations kept their rate: one row per recorded step.
    lerobot_loads(&dir.path().join("lerobot"), &m, m.split_episodes.iter().map(|e| e.steps).sum(), None);

    // Nobody but an admin reads the set: its episodes are not public, and not the researcher's.
    for id in &held_out {
        for token in [None, Some(&rt)] {
            let req = t.browser().http.get(t.url(&format!("/api/v1/episodes/{id}")));
            let res = match token {
                Some(token) => req.bearer_auth(token),
                None => req,
            }
            .send()
            .await
            .unwrap();
            assert_eq!(res.status(), StatusCode::NOT_FOUND, "{id}");
        }
    }

    // Released episodes are public in the catalogue now, with their recordings.
    let page: EpisodePage = t.api(&rt).get(t.url("/api/v1/episodes?release=toto-sim@2.0.0")).send().await.unwrap().json().await.unwrap();
    assert_eq!(page.episodes.len(), 6);
    let one = &page.episodes[0];
    let res = reqwest::get(t.url(&one.recording_url)).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(sha256_hex(&res.bytes().await.unwrap()), one.sha256);

    // An admin records one more demonstration and builds 2.1.0 from every expert episode.
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let at = t.token_for(&admin).await;
    let pouring = t.store().robots().await.unwrap().into_iter().find(|r| r.name == t.cell("pouring")).unwrap();
    let browser = t.session_for(&admin).await;
    let res = browser.submit(&format!("/admin/robots/{}", pouring.id), &format!("/admin/robots/{}/demonstration", pouring.id), &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let deadline = Instant::now() + Duration::from_secs(120);
    let extra = loop {
        let all: EpisodePage =
            t.api(&at).get(t.url("/api/v1/episodes?source=expert&task=pouring")).send().await.unwrap().json().await.unwrap();
        if let Some(e) = all.episodes.iter().find(|e| !m.split_episodes.iter().any(|r| r.id == e.id) && !held_out.contains(&e.id)) {
            break e.id.clone();
        }
        assert!(Instant::now() < deadline, "the extra demonstration never arrived");
        tokio::time::sleep(Duration::from_millis(300)).await;
    };
    let res = t
        .api(&at)
        .post(t.url("/api/v1/datasets"))
        .json(&release_request("toto-sim", "2.1.0", json!({"source": "expert"})))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED, "{}", res.text().await.unwrap());
    // Both admin actions are audited; the portal's own starter build is not an admin's.
    let actions: Vec<(String, String)> = t.store().audit_log(50).await.unwrap().into_iter().map(|e| (e.action, e.target)).collect();
    assert!(actions.contains(&("release.build".into(), "release toto-sim 2.1.0".into())), "{actions:?}");
    assert!(
        actions.iter().any(|(a, _)| a == "robot.demonstration") && !actions.iter().any(|(_, t)| t == "release toto-sim 2.0.0"),
        "{actions:?}"
    );
    let m2 = wait_published(&t, "toto-sim", "2.1.0", Duration::from_secs(120)).await;
    let log = m2.release.changelog.clone().unwrap();
    assert_eq!((log.previous.as_deref(), log.added.clone(), log.removed.len()), (Some("2.0.0"), vec![extra.clone()], 0));
    for e in &m.split_episodes {
        let again = m2.split_episodes.iter().find(|x| x.id == e.id).expect("kept");
        assert_eq!(again.split, e.split, "an episode keeps its split across versions");
    }
    assert!(m2.split_episodes.iter().all(|e| !held_out.contains(&e.id)), "a filter never takes the set's episodes");
    assert_eq!(t.store().validation_set("pouring").await.unwrap().unwrap().version, 1, "a release changes no offline-metric set");
    let mut with_held = release_request("toto-sim", "2.2.0", serde_json::Value::Null);
    with_held["include"] = json!([held_out.first().unwrap()]);
    let (status, _, message) = json_error(t.api(&at).post(t.url("/api/v1/datasets")).json(&with_held).send().await.unwrap()).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{message}");
    assert!(message.contains("offline metric's private set"), "{message}");
    let (_, html) = browser.get_text("/datasets/toto-sim/2.1.0").await;
    assert!(html.contains("Against 2.0.0: 1 episodes added, 0 removed") && html.contains("SHA256SUMS"), "{html}");

    // Deleting a released training episode from the catalogue changes no release; one that the
    // offline metric's set relies on stays.
    let train = m.split_episodes.iter().find(|e| e.split == DataSplit::Train && e.task == "scooping").unwrap();
    let res = t.api(&at).delete(t.url(&format!("/api/v1/episodes/{}", train.id))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::NO_CONTENT);
    assert!(t.store().episode(&train.id).await.unwrap().is_none());
    let still = wait_published(&t, "toto-sim", "2.0.0", Duration::from_secs(1)).await;
    assert_eq!(still.files, m.files, "the manifest is unchanged");
    let copy = m.files.iter().find(|f| f.path == format!("mcap/{}.mcap", train.id)).unwrap();
    let bytes = reqwest::get(t.url(&copy.url)).await.unwrap().bytes().await.unwrap();
    assert_eq!(sha256_hex(&bytes), copy.sha256, "the release keeps its copy");
    let held = t.store().validation_set("scooping").await.unwrap().unwrap().episodes[0].0.clone();
    let res = t.api(&at).delete(t.url(&format!("/api/v1/episodes/{held}"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CONFLICT);
    t.stop().await;
}

#[tokio::test]
async fn release_requests_are_checked_and_refusals_write_nothing() {
    let t = TestServer::start().await;
    let (robot_id, robot) = t.register_robot("cell", &["pouring", "scooping"]).await;
    let a = upload(&t, &robot, "pouring", 12, &[]).await;
    let b = upload(&t, &robot, "pouring", 15, &[]).await;
    let slow = upload(&t, &robot, "scooping", 9, &[("control_hz", "10")]).await;
    // An evaluation rollout at a held-out location (only a trial could have uploaded it).
    t.execute_sql(&format!(
        "INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, seed, duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at) \
         VALUES ('00000000-0000-4000-8000-00000000beef', {robot_id}, 'pouring', 'policy', 'someone', 'white-square-bowl', 'beans', 'back-left', 1, 1000, 30, 10, 100, 'x', 'nowhere', 'passed', '', '{{\"control_hz\":\"30\",\"cameras\":\"front\"}}', 1)"
    ))
    .await;
    // A demonstration of the offline metric's private set, at training conditions.
    let seed = portal::results::metric_set::seeds(portal_protocol::Task::Pouring, 1)[0];
    let c = portal::episodes::demo::training_conditions(portal_protocol::Task::Pouring, seed as u64);
    t.execute_sql(&format!(
        "INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, seed, duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at) \
         VALUES ('00000000-0000-4000-8000-0000000000fe', {robot_id}, 'pouring', 'expert', 'scripted-expert', '{}', '{}', '{}', {seed}, 1000, 30, 10, 100, 'y', 'nowhere', 'passed', '', '{{\"control_hz\":\"30\",\"cameras\":\"front\"}}', 1)",
        c.target, c.material, c.location
    ))
    .await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let at = t.token_for(&admin).await;
    let api = t.api(&at);
    let post = |body: serde_json::Value| {
        let api = api.clone();
        let url = t.url("/api/v1/datasets");
        async move {
            let res = api.post(url).json(&body).send().await.unwrap();
            json_error(res).await
        }
    };
    let base = || release_request("mine", "1.0.0", json!({"task": "pouring"}));
    let with = |k: &str, v: serde_json::Value| {
        let mut b = base();
        b[k] = v;
        b
    };
    let mut no_uses = base();
    no_uses["card"]["uses"] = json!("  ");
    let cases: Vec<(serde_json::Value, StatusCode, &str)> = vec![
        (with("version", json!("1.0")), StatusCode::UNPROCESSABLE_ENTITY, "not a semantic version"),
        (with("version", json!("v1.0.0")), StatusCode::UNPROCESSABLE_ENTITY, "not a semantic version"),
        (with("name", json!("Mine/../x")), StatusCode::UNPROCESSABLE_ENTITY, "lowercase letters"),
        (with("license", json!("free-ish")), StatusCode::UNPROCESSABLE_ENTITY, "SPDX"),
        (no_uses, StatusCode::UNPROCESSABLE_ENTITY, "Uses section"),
        (with("filter", json!({"task": "pouring", "material": "gold"})), StatusCode::UNPROCESSABLE_ENTITY, "selection is empty"),
        (with("filter", json!({"tsak": "pouring"})), StatusCode::UNPROCESSABLE_ENTITY, "unknown field"),
        (with("filter", json!({"from": "last week"})), StatusCode::BAD_REQUEST, "YYYY-MM-DD"),
        (with("include", json!(["00000000-0000-4000-8000-00000000beef"])), StatusCode::UNPROCESSABLE_ENTITY, "held out for evaluation"),
        (with("include", json!(["not-an-id"])), StatusCode::UNPROCESSABLE_ENTITY, "not an episode id"),
        (
            with("include", json!(["00000000-0000-4000-8000-0000000000fe"])),
            StatusCode::UNPROCESSABLE_ENTITY,
            "offline metric's private set",
        ),
        (with("filter", json!({})), StatusCode::UNPROCESSABLE_ENTITY, "different or unknown control rates"),
        (with("validation_percent", json!(90)), StatusCode::UNPROCESSABLE_ENTITY, "between 1 and 50"),
        (with("extra", json!(1)), StatusCode::UNPROCESSABLE_ENTITY, "unknown field"),
    ];
    for (body, status, says) in cases {
        let (got, _, message) = post(body.clone()).await;
        assert_eq!(got, status, "{body}: {message}");
        assert!(message.contains(says), "{body}: {message}");
    }
    let res = t
        .api(&t.token_for(&t.create_user("r@example.org", Role::Researcher).await).await)
        .post(t.url("/api/v1/datasets"))
        .json(&base())
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::FORBIDDEN);
    assert!(t.store().releases(true).await.unwrap().is_empty(), "no refusal wrote a release");
    assert!(!t.config.storage.data_dir.join("blobs").join("datasets").exists(), "no refusal wrote a file");

    // The held-out rollout and the private set's demonstration are never taken by a filter
    // either; a duplicate is refused.
    let res = api.post(t.url("/api/v1/datasets")).json(&with("filter", json!({"task": "pouring"}))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED);
    let (dup, _, message) = post(base()).await;
    assert_eq!(dup, StatusCode::CONFLICT, "{message}");
    let m = wait_published(&t, "mine", "1.0.0", Duration::from_secs(60)).await;
    let ids: BTreeSet<&str> = m.split_episodes.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids, BTreeSet::from([a.as_str(), b.as_str()]));
    let (dup, _, message) = post(base()).await;
    assert_eq!((dup, message.contains("already exists")), (StatusCode::CONFLICT, true), "{message}");
    // Include-only releases take exactly the listed ids.
    let mut only = release_request("single", "0.1.0", serde_json::Value::Null);
    only["include"] = json!([slow]);
    let res = api.post(t.url("/api/v1/datasets")).json(&only).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED, "{}", res.text().await.unwrap());
    let m = wait_published(&t, "single", "0.1.0", Duration::from_secs(60)).await;
    assert_eq!(m.split_episodes.iter().map(|e| e.id.clone()).collect::<Vec<_>>(), vec![slow.clone()]);

    // The catalogue API refuses unknown filters and bad paging.
    for (q, says) in [
        ("tsak=pouring", "unknown field"),
        ("limit=0", "limit"),
        ("cursor=zzz", "cursor"),
        ("success=maybe", "success"),
        ("release=nope", "name@version"),
    ] {
        let (status, _, message) = json_error(api.get(t.url(&format!("/api/v1/episodes?{q}"))).send().await.unwrap()).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{q}: {message}");
        assert!(message.contains(says), "{q}: {message}");
    }
    t.stop().await;
}

#[tokio::test]
async fn a_build_killed_half_way_leaves_nothing_published_and_no_files() {
    let mut t = TestServer::start_with(|c| c.release_stale_ms = 1_000).await;
    let (_, robot) = t.register_robot("cell", &["pouring"]).await;
    for _ in 0..40 {
        upload(&t, &robot, "pouring", 400, &[]).await;
    }
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let at = t.token_for(&admin).await;
    let res = t.api(&at).post(t.url("/api/v1/datasets")).json(&release_request("big", "1.0.0", json!({}))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED);
    let info: ReleaseInfo = res.json().await.unwrap();
    assert_eq!(info.state, ReleaseState::Building);
    // Wait until it has written something, then stop the server under it.
    let prefix = t.store().release("big", "1.0.0").await.unwrap().unwrap().blob_prefix;
    let dir = t.config.storage.data_dir.join("blobs").join(&prefix);
    let deadline = Instant::now() + Duration::from_secs(30);
    while !dir.join("mcap").exists() {
        assert!(Instant::now() < deadline, "the build wrote nothing");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    t.stop_server().await;
    t.start_again().await;
    let r = t.store().release("big", "1.0.0").await.unwrap();
    assert!(r.as_ref().is_none_or(|r| r.state != ReleaseState::Published), "the interrupted build was not published: {r:?}");
    // The reaper finds the dead build within a few heartbeats and removes what it wrote.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let all = t.store().releases(true).await.unwrap();
        if all.iter().all(|r| r.state == ReleaseState::Failed) && !dir.exists() {
            assert!(all[0].error.contains("interrupted"), "{}", all[0].error);
            break;
        }
        assert!(Instant::now() < deadline, "the dead build was not cleaned up: {all:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(reqwest::get(t.url("/datasets/big/1.0.0")).await.unwrap().status(), StatusCode::NOT_FOUND);
    let listed: Vec<ReleaseInfo> = reqwest::get(t.url("/api/v1/datasets")).await.unwrap().json().await.unwrap();
    assert!(listed.is_empty());
    // A failed build does not hold its name and version.
    let res = t.api(&at).post(t.url("/api/v1/datasets")).json(&release_request("big", "1.0.0", json!({}))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED);
    let m = wait_published(&t, "big", "1.0.0", Duration::from_secs(120)).await;
    assert_eq!(m.split_episodes.len(), 40);
    t.stop().await;
}

/// A deterministic attribute of bulk episode `i`.
fn pick<'a>(i: u64, salt: u64, options: &[&'a str]) -> &'a str {
    options[((i.wrapping_mul(2_654_435_761) ^ salt.wrapping_mul(40_503)) % options.len() as u64) as usize]
}

#[tokio::test]
async fn catalogue_filters_return_exactly_the_matching_episodes() {
    let t = TestServer::start().await;
    let (r1, _) = t.register_robot("alpha", &["pouring", "scooping"]).await;
    let (r2, _) = t.register_robot("beta", &["pouring", "scooping"]).await;
    const N: u64 = 600;
    const DAY: i64 = 86_400_000;
    let start = 1_767_225_600_000i64; // 2026-01-01T00:00:00Z
    struct Row {
        id: String,
        robot: i64,
        task: &'static str,
        source: &'static str,
        material: &'static str,
        location: &'static str,
        success: Option<bool>,
        reward: f64,
        steps: i64,
        qa: &'static str,
        created: i64,
    }
    let rows: Vec<Row> = (0..N)
        .map(|i| Row {
            id: format!("00000000-0000-4000-8000-{i:012}"),
            robot: if i % 3 == 0 { r2 } else { r1 },
            task: pick(i, 1, &["pouring", "scooping"]),
            source: pick(i, 2, &["expert", "policy", "teleop", "replay"]),
            material: pick(i, 3, &["beans", "rice", "water"]),
            location: pick(i, 4, &["front-left", "front-centre", "back-right"]),
            success: [Some(true), Some(false), None][(i % 3) as usize],
            reward: (i % 50) as f64,
            steps: 10 + (i % 200) as i64,
            qa: pick(i, 5, &["passed", "passed", "failed"]),
            // Several episodes share a timestamp: paging must not lose or repeat them.
            created: start + (i as i64 / 4) * (DAY / 10),
        })
        .collect();
    let values: Vec<String> = rows
        .iter()
        .map(|r| {
            format!(
                "('{}', {}, '{}', '{}', 'actor-{}', 'white-square-bowl', '{}', '{}', {}, {}, 1000, {}, 10, 100, 'x', 'nowhere', '{}', '', '{{}}', {})",
                r.id,
                r.robot,
                r.task,
                r.source,
                r.source,
                r.material,
                r.location,
                r.success.map(|s| if s { "TRUE" } else { "FALSE" }).unwrap_or("NULL"),
                r.reward,
                r.steps,
                r.qa,
                r.created
            )
        })
        .collect();
    for chunk in values.chunks(200) {
        t.execute_sql(&format!(
            "INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, success, reward_g, duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at) VALUES {}",
            chunk.join(", ")
        ))
        .await;
    }
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let api = t.api(&t.token_for(&admin).await);
    type Pred = Box<dyn Fn(&Row) -> bool>;
    let day = move |d: i64| start + d * DAY;
    let cases: Vec<(&str, Pred)> = vec![
        ("", Box::new(|_| true)),
        ("task=pouring", Box::new(|r| r.task == "pouring")),
        ("task=scooping&source=teleop", Box::new(|r| r.task == "scooping" && r.source == "teleop")),
        ("material=rice&location=back-right", Box::new(|r| r.material == "rice" && r.location == "back-right")),
        ("success=true", Box::new(|r| r.success == Some(true))),
        ("success=false&qa=failed", Box::new(|r| r.success == Some(false) && r.qa == "failed")),
        ("reward_min=10&reward_max=20", Box::new(|r| (10.0..=20.0).contains(&r.reward))),
        ("steps_min=150", Box::new(|r| r.steps >= 150)),
        ("steps_max=40&task=pouring", Box::new(|r| r.steps <= 40 && r.task == "pouring")),
        ("robot=beta", Box::new(move |r| r.robot == r2)),
        (Box::leak(format!("robot={r1}&source=expert").into_boxed_str()), Box::new(move |r| r.robot == r1 && r.source == "expert")),
        ("actor=actor-replay", Box::new(|r| r.source == "replay")),
        ("cell_class=panda-sim&qa=passed", Box::new(|r| r.qa == "passed")),
        ("from=2026-01-03&to=2026-01-05", Box::new(move |r| r.created >= day(2) && r.created < day(5))),
        ("to=2026-01-01", Box::new(move |r| r.created < day(1))),
    ];
    for (query, pred) in cases {
        let expected: BTreeSet<String> = rows.iter().filter(|r| pred(r)).map(|r| r.id.clone()).collect();
        // Page through with an odd page size; every episode once, newest first.
        let mut got: Vec<portal_protocol::api::EpisodeInfo> = Vec::new();
        let mut cursor: Option<String> = None;
        loop {
            let mut url = format!("/api/v1/episodes?limit=37&{query}");
            if let Some(c) = &cursor {
                url.push_str(&format!("&cursor={c}"));
            }
            let res = api.get(t.url(&url)).send().await.unwrap();
            assert_eq!(res.status(), StatusCode::OK, "{url}");
            let page: EpisodePage = res.json().await.unwrap();
            got.extend(page.episodes);
            match page.next_cursor {
                Some(c) => cursor = Some(c),
                None => break,
            }
        }
        let ids: Vec<String> = got.iter().map(|e| e.id.clone()).collect();
        let unique: BTreeSet<String> = ids.iter().cloned().collect();
        assert_eq!(unique.len(), ids.len(), "{query}: no episode twice");
        assert_eq!(unique, expected, "{query}");
        assert!(got.windows(2).all(|w| (w[0].created_at, &w[0].id) > (w[1].created_at, &w[1].id)), "{query}: newest first");
    }
    // The page's next link keeps the filters and moves on by the cursor.
    let browser = t.session_for(&admin).await;
    let (_, first) = browser.get_text("/episodes?task=pouring&success=true&limit=7").await;
    let next = first.split("id=\"next-page\"").next().and_then(|h| h.rsplit("href=\"").next()).and_then(|h| h.split('"').next()).unwrap();
    // As a browser reads the attribute.
    let next = next.replace("&#38;", "&").replace("&amp;", "&");
    assert!(
        next.contains("task=pouring") && next.contains("success=true") && next.contains("limit=7") && next.contains("cursor="),
        "{next}"
    );
    let (status, second) = browser.get_text(&next).await;
    assert_eq!(status, StatusCode::OK, "{next}");
    let ids = |html: &str| html.split("data-episode-id=\"").skip(1).map(|s| s[..36].to_owned()).collect::<Vec<_>>();
    let (a, b) = (ids(&first), ids(&second));
    assert_eq!((a.len(), b.len()), (7, 7));
    let expected: Vec<String> = {
        let mut m: Vec<&Row> = rows.iter().filter(|r| r.task == "pouring" && r.success == Some(true)).collect();
        m.sort_by(|x, y| (y.created, &y.id).cmp(&(x.created, &x.id)));
        m.iter().take(14).map(|r| r.id.clone()).collect()
    };
    assert_eq!([a, b].concat(), expected, "two pages, in order, nothing repeated or skipped");

    // Researchers see none of it (nothing is released); nor do visitors.
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let page: EpisodePage =
        t.api(&t.token_for(&researcher).await).get(t.url("/api/v1/episodes")).send().await.unwrap().json().await.unwrap();
    assert!(page.episodes.is_empty());
    let page: EpisodePage = reqwest::get(t.url("/api/v1/episodes")).await.unwrap().json().await.unwrap();
    assert!(page.episodes.is_empty());
    let (status, _) = t.browser().get_text(&format!("/episodes/{}", rows[0].id)).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    t.stop().await;
}

#[tokio::test]
async fn a_build_that_fails_records_why_and_leaves_no_files() {
    let t = TestServer::start().await;
    let (_, robot) = t.register_robot("cell", &["pouring"]).await;
    let mut good = Vec::new();
    for _ in 0..5 {
        good.push(upload(&t, &robot, "pouring", 30, &[]).await);
    }
    let bad = upload(&t, &robot, "pouring", 30, &[]).await;
    // The master of the newest episode (last in its split, so the build has written files by
    // then) changes behind the catalogue's back (disk corruption, a tampered bucket): the
    // build must notice, publish nothing and delete what it wrote.
    let key = t.store().episode(&bad).await.unwrap().unwrap().blob_key.clone();
    let blobs = t.config.storage.data_dir.join("blobs");
    std::fs::write(blobs.join(&key), b"not the recording that was catalogued").unwrap();
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let api = t.api(&t.token_for(&admin).await);
    let res = api.post(t.url("/api/v1/datasets")).json(&release_request("broken", "1.0.0", json!({}))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED);
    let deadline = Instant::now() + Duration::from_secs(60);
    let failed = loop {
        let r = t.store().releases(true).await.unwrap().into_iter().next().unwrap();
        if r.state != ReleaseState::Building {
            break r;
        }
        assert!(Instant::now() < deadline, "the build neither failed nor finished");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(failed.state, ReleaseState::Failed);
    assert!(failed.error.contains(&bad) && failed.error.contains("no longer matches"), "{}", failed.error);
    assert!(!blobs.join(&failed.blob_prefix).exists(), "the failed build's files are gone");
    // Admins see why; nobody else sees it at all.
    let listed: Vec<ReleaseInfo> = api.get(t.url("/api/v1/datasets")).send().await.unwrap().json().await.unwrap();
    assert_eq!((listed.len(), listed[0].state, listed[0].error.is_some()), (1, ReleaseState::Failed, true));
    let public: Vec<ReleaseInfo> = reqwest::get(t.url("/api/v1/datasets")).await.unwrap().json().await.unwrap();
    assert!(public.is_empty());
    assert_eq!(reqwest::get(t.url("/datasets/broken/1.0.0")).await.unwrap().status(), StatusCode::NOT_FOUND);
    // Without the damaged episode, the same name and version builds.
    let mut again = release_request("broken", "1.0.0", json!({}));
    again["exclude"] = json!([bad]);
    let res = api.post(t.url("/api/v1/datasets")).json(&again).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED);
    let m = wait_published(&t, "broken", "1.0.0", Duration::from_secs(60)).await;
    let ids: BTreeSet<String> = m.split_episodes.iter().map(|e| e.id.clone()).collect();
    assert_eq!(ids, good.into_iter().collect::<BTreeSet<_>>());
    t.stop().await;
}

/// Published is permanent: a reaper that listed a build as dead (its heartbeat came late) while
/// the builder was publishing it deletes nothing of the published release.
#[tokio::test]
async fn a_reaper_racing_a_publication_deletes_nothing_of_the_published_release() {
    let t = TestServer::start().await;
    let (_, robot) = t.register_robot("cell", &["pouring"]).await;
    for _ in 0..4 {
        upload(&t, &robot, "pouring", 90, &[]).await;
    }
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let at = t.token_for(&admin).await;
    let res = t.api(&at).post(t.url("/api/v1/datasets")).json(&release_request("raced", "1.0.0", json!({}))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED);
    let manifest = wait_published(&t, "raced", "1.0.0", Duration::from_secs(120)).await;
    let published = t.store().release("raced", "1.0.0").await.unwrap().unwrap();
    let files = |prefix: &str| -> usize {
        fn count(dir: &Path) -> usize {
            std::fs::read_dir(dir).map(|d| d.flatten().map(|e| if e.path().is_dir() { count(&e.path()) } else { 1 }).sum()).unwrap_or(0)
        }
        count(&t.config.storage.data_dir.join("blobs").join(prefix))
    };
    let before = files(&published.blob_prefix);
    assert!(before >= manifest.files.len(), "{before} files for a manifest of {}", manifest.files.len());
    // The reaper's view from just before the publication committed.
    let seen_building = portal_store::Release { state: ReleaseState::Building, ..published.clone() };
    let builder = t.server.as_ref().unwrap().state.builder();
    portal::datasets::build::discard(&builder, &seen_building, "the build was interrupted (its server stopped)").await;
    assert_eq!(files(&published.blob_prefix), before, "not one file of the published release was deleted");
    let after = t.store().release_by_id(published.id).await.unwrap().unwrap();
    assert_eq!((after.state, after.error.as_str()), (ReleaseState::Published, ""));
    let readme = manifest.files.iter().find(|f| f.path == "README.md").unwrap();
    let res = reqwest::get(t.url(&format!("/datasets/raced/1.0.0/files/{}", readme.path))).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(sha256_hex(&res.bytes().await.unwrap()), readme.sha256);
    t.stop().await;
}

/// Compares two MCAP files record by record with the Python reader: prints, as JSON, whether
/// their messages (topic, log time, data) are the same and the metadata keys whose values differ.
const MCAP_DIFF: &str = r#"
import json, sys
from mcap.reader import make_reader
def read(path):
    r = make_reader(open(path, "rb"))
    msgs = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in r.iter_messages(log_time_order=False)]
    meta = {}
    for rec in r.iter_metadata():
        meta.update({f"{rec.name}/{k}": v for k, v in rec.metadata.items()})
    return msgs, meta
(ma, da), (mb, db) = read(sys.argv[1]), read(sys.argv[2])
print(json.dumps({"messages": len(ma), "same_messages": ma == mb,
                  "metadata_differs": sorted(k for k in set(da) | set(db) if da.get(k) != db.get(k)),
                  "values": {k: [da.get(k), db.get(k)] for k in set(da) | set(db) if da.get(k) != db.get(k)}}))
"#;

#[tokio::test]
async fn two_fresh_portals_record_the_same_starter_release() {
    let start = || {
        TestServer::start_with(|c| {
            c.sim_cells = 2;
            c.starter_demos = 2;
            c.offline_demos = 0;
        })
    };
    let (a, b) = tokio::join!(start(), start());
    let within = Duration::from_secs(300);
    let (ma, mb) = tokio::join!(wait_published(&a, "toto-sim", "2.0.0", within), wait_published(&b, "toto-sim", "2.0.0", within));
    // The same episodes, under the same ids, in the same splits.
    let episodes = |m: &ReleaseManifest| {
        m.split_episodes.iter().map(|e| (e.index, e.id.clone(), e.split, e.task.clone(), e.steps)).collect::<Vec<_>>()
    };
    assert_eq!(episodes(&ma), episodes(&mb));
    assert_eq!(ma.split_episodes.len(), 4);
    // The same files, byte for byte, but the MCAP masters: the same messages, and metadata that
    // differs only where it names the cell and its timing (docs/datasets.md).
    let files = |m: &ReleaseManifest| m.files.iter().map(|f| f.path.clone()).collect::<Vec<_>>();
    assert_eq!(files(&ma), files(&mb));
    let (da, db) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (fa, fb) = tokio::join!(download_all(&a, &ma, da.path()), download_all(&b, &mb, db.path()));
    let python = python();
    for (x, y) in ma.files.iter().zip(&mb.files) {
        if !x.path.starts_with("mcap/") {
            assert_eq!(x.sha256, y.sha256, "{} differs between the two installs", x.path);
            continue;
        }
        let Some(python) = &python else { continue };
        let (pa, pb) = (da.path().join(&x.path), db.path().join(&y.path));
        std::fs::write(&pa, &fa[&x.path]).unwrap();
        std::fs::write(&pb, &fb[&y.path]).unwrap();
        let out = std::process::Command::new(python).args(["-c", MCAP_DIFF]).arg(&pa).arg(&pb).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let diff: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(diff["messages"].as_u64().unwrap() > 100 && diff["same_messages"] == true, "{}: {diff}", x.path);
        // Which cell recorded it (named for its host and port) and how long it took.
        let allowed = ["episode/robot", "episode/step_latency_max_ms", "episode/wall_time_ms"];
        let differs = diff["metadata_differs"].as_array().unwrap();
        assert!(differs.iter().all(|k| allowed.contains(&k.as_str().unwrap())), "{}: {diff}", x.path);
    }
    a.stop().await;
    b.stop().await;
}

#[tokio::test]
async fn a_starter_release_asked_for_before_any_cell_records_it_says_so() {
    let t = TestServer::start_with(|c| c.starter_demos = 5).await;
    let res = reqwest::get(t.url("/api/v1/datasets/toto-sim/2.0.0")).await.unwrap();
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    assert!(res.text().await.unwrap().contains("toto-sim 2.0.0 is not recorded yet"));
    let other = reqwest::get(t.url("/api/v1/datasets/toto-sim/9.9.9")).await.unwrap().text().await.unwrap();
    assert!(other.contains("release not found"), "{other}");
    t.stop().await;
    // A portal that makes none says only that there is none.
    let t = TestServer::start().await;
    let res = reqwest::get(t.url("/api/v1/datasets/toto-sim/2.0.0")).await.unwrap().text().await.unwrap();
    assert!(res.contains("release not found"), "{res}");
    t.stop().await;
}
