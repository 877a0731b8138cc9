//! Policy submissions: the example package evaluated end to end on the simulated cells, the
//! invalid fixtures refused with their own errors, quotas, and who may see what.

use std::time::{Duration, Instant};

use portal_protocol::Role;
use portal_protocol::api::{SubmissionCreated, SubmissionStatus};
use portal_recording::Topic;
use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};

use crate::harness::*;

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(format!("{}/../../tests/fixtures/policies/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn package_with(task: portal_protocol::Task, model: &[u8]) -> Vec<u8> {
    portal_policy::package::write(&portal_policy::Manifest::example(task), model)
}

fn form(task: &str, name: &str, package: Vec<u8>) -> Form {
    Form::new()
        .text("task", task.to_owned())
        .text("name", name.to_owned())
        .text("method", "BC")
        .text("representation", "pixels")
        .text("anonymous", "false")
        .part("package", Part::bytes(package).file_name("policy.tar"))
}

async fn submit(t: &TestServer, token: &str, form: Form) -> reqwest::Response {
    t.api(token).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap()
}

async fn validate(t: &TestServer, token: &str, form: Form) -> reqwest::Response {
    t.api(token).post(t.url("/api/v1/submissions/validate")).multipart(form).send().await.unwrap()
}

async fn status(t: &TestServer, token: &str, id: i64) -> SubmissionStatus {
    t.api(token).get(t.url(&format!("/api/v1/submissions/{id}"))).send().await.unwrap().json().await.unwrap()
}

fn package_blobs(t: &TestServer) -> usize {
    walk(&t.config.storage.data_dir.join("blobs").join("policies"))
}

fn walk(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir).map(|d| d.flatten().map(|e| if e.path().is_dir() { walk(&e.path()) } else { 1 }).sum()).unwrap_or(0)
}

/// A server with its two in-process simulated cells (one per task), leases long enough for
/// whole sim episodes.
async fn with_sim_cells() -> TestServer {
    TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.worker_heartbeat_ms = 1000;
        c.trial_lease_ms = 10_000;
    })
    .await
}

#[tokio::test]
async fn a_policy_that_dives_into_the_table_is_stopped_by_a_collision_and_counted_everywhere() {
    let t = with_sim_cells().await;
    let user = t.create_user("diver@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    // dive.onnx commands joint targets that put the scoop through the table.
    let package = package_with(portal_protocol::Task::Scooping, &fixture("dive.onnx"));
    let res = submit(&t, &token, form("scooping", "dives into the table", package)).await;
    assert_eq!(res.status(), StatusCode::CREATED, "the package itself is valid");
    let created: SubmissionCreated = res.json().await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(240);
    let done = loop {
        let s = status(&t, &token, created.id).await;
        if s.state == "finished" {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "not finished in time: {:?}",
            s.trials.iter().map(|t| (&t.state, t.attempts, &t.cause_detail)).collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    // Every trial ran on the simulated cell, was stopped by the collision, and is the policy's:
    // finished (not a robot fault, not re-queued), unsuccessful, with the cause shown.
    assert_eq!(done.trials.len(), 36);
    for trial in &done.trials {
        assert_eq!((trial.state.as_str(), trial.attempts, trial.success), ("finished", 1, Some(false)), "{trial:?}");
        assert_eq!(trial.cause, Some(portal_protocol::worker::TrialCause::Collision), "{trial:?}");
        let detail = trial.cause_detail.as_deref().unwrap_or_default();
        // The force reflex stopped it: what hit what, how hard, how deep, when.
        assert!(detail.starts_with("collision: the ") && detail.contains(" hit the ") && detail.contains(" N ("), "{detail}");
        assert!(trial.reward_g.is_some() && trial.video.is_some(), "the scale was read and the trial recorded: {trial:?}");
    }
    // Counted in every statistic: the results, both splits and the leaderboard row.
    assert_eq!((done.results.all.trials, done.results.all.successes, done.results.all.success_rate), (36, 0, Some(0.0)));
    assert_eq!((done.results.train.trials, done.results.test.trials), (18, 18));
    let board: portal_protocol::api::Leaderboard =
        t.api(&token).get(t.url("/api/v1/leaderboard/scooping")).send().await.unwrap().json().await.unwrap();
    let row = board.rows.iter().find(|r| r.submission_id == created.id).expect("on the board");
    assert_eq!((row.trials, row.success_rate, row.train.trials, row.test.trials), (36, Some(0.0), 18, 18));
    t.stop().await;
}

#[tokio::test]
async fn the_example_package_is_evaluated_on_all_36_trials() {
    // Private policy hosts allowed: its remote twin is served on loopback, on a second pouring
    // cell (cells alternate scooping, pouring).
    let t = TestServer::start_with(|c| {
        c.sim_cells = 4;
        c.worker_heartbeat_ms = 1000;
        c.trial_lease_ms = 10_000;
        c.allow_private_policy_hosts = true;
    })
    .await;
    let user = t.create_user("researcher@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    let example = reqwest::get(t.url("/api/v1/tasks/pouring/example-policy")).await.unwrap();
    assert_eq!(example.status(), StatusCode::OK);
    let package = example.bytes().await.unwrap().to_vec();
    let res = submit(&t, &token, form("pouring", "hold still", package.clone())).await;
    assert_eq!(res.status(), StatusCode::CREATED);
    let created: SubmissionCreated = res.json().await.unwrap();
    assert!(created.inference_ms.is_some_and(|ms| ms > 0.0));
    // The same policy served over openpi's protocol runs beside it (`remote.rs`).
    let twin = crate::remote::submit_the_remote_twin(&t, &token).await;

    let deadline = Instant::now() + Duration::from_secs(600);
    let done = loop {
        let s = status(&t, &token, created.id).await;
        if s.state == "finished" {
            break s;
        }
        assert!(matches!(s.state.as_str(), "queued" | "running"), "{}", s.state);
        assert!(Instant::now() < deadline, "not finished in time: {:?}", s.trials.iter().map(|t| &t.state).collect::<Vec<_>>());
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    assert_eq!(done.trials.len(), 36);
    assert_eq!(done.trials.iter().filter(|t| t.split == "train").count(), 18);
    for trial in &done.trials {
        assert_eq!(trial.state, "finished", "{trial:?}");
        assert!(trial.reward_g.is_some() && trial.success.is_some() && trial.inference_ms.is_some(), "{trial:?}");
        assert_eq!(trial.attempts, 1);
    }
    // Every trial was recorded and catalogued as a policy episode (admins only).
    let episodes =
        t.store().episodes(portal_store::EpisodeFilter { task: Some("pouring".into()), limit: 100, ..Default::default() }).await.unwrap();
    let ours = |e: &&portal_store::Episode| portal::episodes::metadata(e).submission_id() == Some(created.id);
    assert_eq!(episodes.iter().filter(ours).filter(|e| e.source.as_str() == "policy").count(), 36);
    // A trial's recording holds every policy query with its latency.
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    let me: serde_json::Value = t.api(&admin_token).get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    assert!(me["quota"].is_null(), "admins are exempt: {me}");
    let e = episodes.iter().filter(ours).find(|e| e.source.as_str() == "policy").unwrap();
    let mcap_bytes =
        t.api(&admin_token).get(t.url(&format!("/api/v1/episodes/{}/recording", e.id))).send().await.unwrap().bytes().await.unwrap();
    let recording = portal_recording::reader::Contents::read(&mcap_bytes[..]).unwrap();
    let queries = recording.decoded::<portal_recording::PolicyQuery>(&Topic::PolicyQuery).unwrap();
    // 12 s at 10 actions/s in chunks of 8: a query every 0.8 s.
    assert_eq!(queries.len(), 15, "{queries:?}");
    assert!(queries.iter().all(|(_, q)| q.latency_ms >= 0.0 && q.actions == 8));
    // The policy observed its 128 × 96 front camera; the trial's video camera (320 × 240, the
    // same view) is recorded beside it for people, one frame per camera frame.
    let size_of = |topic: Topic| -> Vec<(u32, u32)> {
        recording
            .decoded::<portal_recording::CompressedImage>(&topic)
            .unwrap()
            .iter()
            .map(|(_, image)| {
                let f = portal_media::decode_jpeg(image).unwrap();
                (f.width, f.height)
            })
            .collect()
    };
    let (camera, video) = (size_of(Topic::CameraRgb("front".into())), size_of(Topic::VideoRgb("front".into())));
    assert!(!camera.is_empty() && camera.iter().all(|s| *s == (128, 96)), "{:?}", camera.first());
    assert_eq!(video.len(), camera.len());
    assert!(video.iter().all(|s| *s == (320, 240)));
    assert_eq!(
        t.api(&token).get(t.url(&format!("/api/v1/episodes/{}/recording", e.id))).send().await.unwrap().status(),
        StatusCode::NOT_FOUND,
        "researchers never get trial data"
    );
    // The owner downloads the package again, byte for byte.
    let back = t.api(&token).get(t.url(&format!("/api/v1/submissions/{}/package", created.id))).send().await.unwrap();
    assert_eq!(back.bytes().await.unwrap().to_vec(), package);

    // Every trial has an evaluation video: an MP4 with one H.264 track that decodes, as long
    // as the trial, at the stated size and rate.
    for trial in &done.trials {
        let v = trial.video.as_ref().unwrap_or_else(|| panic!("trial {} has no video", trial.id));
        assert_eq!(trial.video_url.as_deref(), Some(format!("/api/v1/trials/{}/video", trial.id).as_str()));
        assert_eq!((v.codec.as_str(), v.width, v.height, v.camera.as_str()), ("h264", 320, 240, "front"));
        assert!((v.duration_s - 12.0).abs() < 0.5 && (v.fps - 10.0).abs() < 0.5, "{v:?}");
    }
    let trial = &done.trials[0];
    let url = t.url(trial.video_url.as_ref().unwrap());
    let res = t.api(&token).get(&url).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()["content-type"], "video/mp4");
    assert_eq!(res.headers()["accept-ranges"], "bytes");
    let mp4 = res.bytes().await.unwrap().to_vec();
    let decoded = crate::video::decode_mp4(&mp4);
    assert_eq!((decoded.width, decoded.height), (320, 240));
    assert_eq!(decoded.frames as u32, trial.video.as_ref().unwrap().frames);
    assert!(decoded.duration_ms > 11_000, "{}", decoded.duration_ms);
    assert!(decoded.mean_luma > 10.0 && decoded.mean_luma < 245.0, "a real picture, not a blank: {}", decoded.mean_luma);
    // FFmpeg reads every trial's video: H.264, the stated size, frames ≈ duration × rate, and
    // a decode without errors.
    for trial in &done.trials {
        let bytes = t.api(&token).get(t.url(trial.video_url.as_ref().unwrap())).send().await.unwrap().bytes().await.unwrap();
        let Some(p) = crate::video::ffprobe(&bytes) else { break };
        let info = trial.video.as_ref().unwrap();
        assert_eq!(
            (p.codec.as_str(), p.width, p.height, p.frames),
            ("h264", info.width, info.height, info.frames),
            "trial {}: {p:?}",
            trial.id
        );
        let expected = p.duration_s * p.fps;
        assert!(
            (f64::from(p.frames) - expected).abs() <= 2.0,
            "trial {}: {} frames in {:.2} s at {:.2} fps",
            trial.id,
            p.frames,
            p.duration_s,
            p.fps
        );
    }
    // Seeking players fetch byte ranges.
    let res = t.api(&token).get(&url).header("range", "bytes=100-199").send().await.unwrap();
    assert_eq!(res.status(), StatusCode::PARTIAL_CONTENT);
    assert_eq!(res.headers()["content-range"], format!("bytes 100-199/{}", mp4.len()).as_str());
    assert_eq!(res.bytes().await.unwrap().to_vec(), mp4[100..200].to_vec());
    let res = t.api(&token).get(&url).header("range", format!("bytes={}-", mp4.len() + 10)).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::RANGE_NOT_SATISFIABLE);
    // A finished public entry's evidence is everyone's: its page, status and videos.
    let other = t.create_user("other@example.org", Role::Researcher).await;
    let other_token = t.token_for(&other).await;
    let page = format!("/submissions/{}", created.id);
    assert_eq!(t.api(&other_token).get(&url).send().await.unwrap().status(), StatusCode::OK);
    assert_eq!(reqwest::get(&url).await.unwrap().status(), StatusCode::OK);
    assert_eq!(reqwest::get(t.url(&page)).await.unwrap().status(), StatusCode::OK);
    assert_eq!(t.api(&admin_token).get(&url).send().await.unwrap().status(), StatusCode::OK);
    // The finished submission is on the leaderboard with the same statistics as its page.
    let board: portal_protocol::api::Leaderboard = reqwest::get(t.url("/api/v1/leaderboard/pouring")).await.unwrap().json().await.unwrap();
    let row = board.rows.iter().find(|r| r.submission_id == created.id).expect("on the leaderboard");
    assert_eq!((row.trials, row.reward_mean, row.success_rate), (36, done.results.all.reward_mean, done.results.all.success_rate));
    assert_eq!(row.submitter.as_deref(), Some(user.display_name.as_str()));

    // Withdrawn by its owner: off every public board, its evidence back to owner and admins.
    let withdraw = t.url(&format!("/api/v1/submissions/{}/withdraw", created.id));
    assert_eq!(t.api(&other_token).post(&withdraw).send().await.unwrap().status(), StatusCode::NOT_FOUND, "not theirs");
    let res = t.api(&token).post(&withdraw).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let s: SubmissionStatus = res.json().await.unwrap();
    assert!(s.withdrawn_at.is_some() && s.state == "finished");
    let again = t.api(&token).post(&withdraw).send().await.unwrap();
    assert_eq!(again.status(), StatusCode::CONFLICT);
    assert!(again.text().await.unwrap().contains("already withdrawn"));
    assert_eq!(t.api(&other_token).get(&url).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(reqwest::get(&url).await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(reqwest::get(t.url(&page)).await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(t.api(&token).get(&url).send().await.unwrap().status(), StatusCode::OK, "the owner keeps it");
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    loop {
        let board: portal_protocol::api::Leaderboard =
            reqwest::get(t.url("/api/v1/leaderboard/pouring")).await.unwrap().json().await.unwrap();
        if board.rows.iter().all(|r| r.submission_id != created.id) {
            assert!(board.withdrawn.is_empty(), "withdrawn entries are for admins");
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the withdrawn entry stayed on the board");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let admin_board: portal_protocol::api::Leaderboard =
        t.api(&admin_token).get(t.url("/api/v1/leaderboard/pouring")).send().await.unwrap().json().await.unwrap();
    let w = admin_board.withdrawn.iter().find(|r| r.submission_id == created.id).expect("admins see the withdrawn entry");
    assert_eq!((w.rank, w.trials), (0, 36));
    assert!(admin_board.rows.iter().all(|r| r.submission_id != created.id));

    // The robot pages link each trial's recording to its submission.
    let trial_robot = t.store().trials(created.id).await.unwrap()[0].robot_id.unwrap();
    let (_, robot_page) = t.session_for(&admin).await.get_text(&format!("/admin/robots/{trial_robot}")).await;
    assert!(
        robot_page.contains(&format!("<a href=\"/submissions/{}\" class=\"trial-of\">", created.id)),
        "trial episodes link to their submission"
    );
    // ...and scores exactly the same.
    if let Some((_server, twin_id)) = twin {
        crate::remote::the_twin_scored_as(&t, &token, &done, twin_id).await;
    }
    t.stop().await;
}

#[tokio::test]
async fn invalid_packages_are_refused_with_clear_errors_and_cost_nothing() {
    let t = TestServer::start_with(|c| c.submissions_per_day = 2).await;
    let user = t.create_user("r@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    use portal_protocol::Task::Pouring;
    type MakeForm = Box<dyn Fn() -> Form>;
    let cases: Vec<(&str, MakeForm, StatusCode, &str)> = vec![
        (
            "wrong input",
            Box::new(|| form("pouring", "a", package_with(Pouring, &fixture("wrong_input_shape.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "input \"image\" has shape [1, 3, 32, 32]",
        ),
        (
            "wrong output",
            Box::new(|| form("pouring", "a", package_with(Pouring, &fixture("wrong_output_shape.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "output \"actions\" has shape [1, 32, 2]",
        ),
        (
            "nan",
            Box::new(|| form("pouring", "a", package_with(Pouring, &fixture("nan_output.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "produced NaN",
        ),
        (
            "not onnx",
            Box::new(|| form("pouring", "a", package_with(Pouring, &fixture("not_onnx.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "not a readable ONNX file",
        ),
        // The easy mistake: the model instead of its package, said plainly.
        (
            "a bare model",
            Box::new(|| form("pouring", "a", fixture("valid.onnx"))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "this is an ONNX model, not a policy package: put it in a tar archive beside its policy.toml",
        ),
        (
            "not a package",
            Box::new(|| form("pouring", "a", [0x89, b'P', b'N', b'G', 0, 1, 2, 0xff, 0xfe].repeat(200))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "not a tar archive",
        ),
        (
            "other task",
            Box::new(|| form("scooping", "a", package_with(Pouring, &fixture("valid.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "is for pouring",
        ),
        (
            "unknown task",
            Box::new(|| form("juggling", "a", package_with(Pouring, &fixture("valid.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "unknown task",
        ),
        (
            "no name",
            Box::new(|| form("pouring", " ", package_with(Pouring, &fixture("valid.onnx")))),
            StatusCode::UNPROCESSABLE_ENTITY,
            "name is required",
        ),
        (
            "bad link",
            Box::new(|| form("pouring", "a", package_with(Pouring, &fixture("valid.onnx"))).text("paper_url", "javascript:alert(1)")),
            StatusCode::UNPROCESSABLE_ENTITY,
            "paper_url must be an http",
        ),
        (
            "no file",
            Box::new(|| Form::new().text("task", "pouring").text("name", "a")),
            StatusCode::UNPROCESSABLE_ENTITY,
            "attach the policy package",
        ),
        (
            "no file chosen in the browser",
            Box::new(|| form("pouring", "a", Vec::new())),
            StatusCode::UNPROCESSABLE_ENTITY,
            "choose a package file",
        ),
    ];
    for (what, form, want, says) in &cases {
        let (got, _, error) = json_error(submit(&t, &token, form()).await).await;
        assert_eq!(got, *want, "{what}: {error}");
        assert!(error.contains(says), "{what}: {error}");
        assert!(error.chars().all(|c| !c.is_control() && c != '\u{fffd}'), "{what}: binary echoed back: {error:?}");
        // A dry run answers the same (it only lets the submission's name be left out).
        if *what != "no name" {
            let (got, _, dry) = json_error(validate(&t, &token, form()).await).await;
            assert_eq!((got, &dry), (*want, &error), "dry run of {what}");
        }
    }
    let res = t.api(&token).post(t.url("/api/v1/submissions")).body("plain").send().await.unwrap();
    assert_eq!(res.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    assert_eq!(package_blobs(&t), 0, "nothing of a rejected upload is stored");
    assert!(t.store().submissions(Some(user.id), 100).await.unwrap().is_empty());

    // The rejections cost no quota: two valid uploads go through, the third is over the limit.
    // (One package throughout, so every entry after the first says it is meant as another.)
    let again = |name: &str| form("pouring", name, package_with(Pouring, &fixture("valid.onnx"))).text("allow_duplicate", "true");
    for n in 0..2 {
        let res = submit(&t, &token, again(&format!("ok {n}"))).await;
        assert_eq!(res.status(), StatusCode::CREATED, "{n}");
    }
    // The caller sees what is left, in the API and on the submit page.
    let me: serde_json::Value = t.api(&token).get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    let q = &me["quota"];
    assert_eq!((q["per_day"].as_i64(), q["used_today"].as_i64(), q["remaining_today"].as_i64()), (Some(2), Some(2), Some(0)), "{me}");
    assert_eq!((q["concurrent"].as_i64(), q["active"].as_i64()), (Some(t.config.concurrent_submissions as i64), Some(2)), "{me}");
    let next = q["next_at"].as_str().expect("when the next one is possible");
    assert!(next.ends_with('Z') && chrono::DateTime::parse_from_rfc3339(next).is_ok(), "{next}");
    let page = t.session_for(&user).await.get_text("/submit").await.1;
    assert!(page.contains("0 of 2 submissions left today; 2 of"), "the submit page shows the quota");
    assert!(
        page.contains("id=\"submit-blocked\">Submitting is off: daily quota reached: 2 of 2 submissions in the last 24 hours; the next one is possible at ") && page.contains("id=\"submit-button\" disabled"),
        "the form says it cannot submit now, and its button is off"
    );
    let (got, code, error) = json_error(submit(&t, &token, again("third")).await).await;
    assert_eq!((got, code.as_str()), (StatusCode::TOO_MANY_REQUESTS, "quota_exceeded"), "{error}");
    assert_eq!(package_blobs(&t), 2);
    // A dry run uses no quota and stores nothing, so it still answers with the quota spent.
    let dry = validate(
        &t,
        &token,
        Form::new()
            .text("task", "pouring")
            .text("allow_duplicate", "true")
            .part("package", Part::bytes(package_with(Pouring, &fixture("valid.onnx"))).file_name("p.tar")),
    )
    .await;
    assert_eq!(dry.status(), StatusCode::OK);
    let check: serde_json::Value = dry.json().await.unwrap();
    assert_eq!(
        (check["valid"].as_bool(), check["task"].as_str(), check["cell_class"].as_str()),
        (Some(true), Some("pouring"), Some("panda-sim"))
    );
    assert_eq!(check["manifest"]["action"]["chunk"], 8, "{check}");
    assert!(check["inference_ms"].as_f64().unwrap() > 0.0 && check["package_sha256"].as_str().unwrap().len() == 64, "{check}");
    assert_eq!(package_blobs(&t), 2, "a dry run stores no package");
    assert_eq!(t.store().submissions(Some(user.id), 100).await.unwrap().len(), 2, "nor a submission");
    assert_eq!(upload_temp_files(&t.config.storage.data_dir), Vec::<std::path::PathBuf>::new(), "nor a temporary file");
    // Cancelled before any trial ran, a submission gives its place back (no cell runs here).
    let first = t.store().submissions(Some(user.id), 100).await.unwrap().into_iter().map(|s| s.id).min().unwrap();
    let res = t.api(&token).post(t.url(&format!("/api/v1/submissions/{first}/cancel"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let me: serde_json::Value = t.api(&token).get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    assert_eq!(me["quota"]["remaining_today"].as_i64(), Some(1), "{me}");
    let page = t.session_for(&user).await.get_text("/submit").await.1;
    assert!(!page.contains("id=\"submit-blocked\"") && !page.contains("id=\"submit-button\" disabled"), "open again");
    let res = submit(&t, &token, again("third")).await;
    assert_eq!(res.status(), StatusCode::CREATED, "the refunded place is used");
    // A trial that started keeps a cancelled submission on the count.
    let (robot_id, _) = t.register_robot("quota-cell", &["pouring"]).await;
    let robot = t.store().robot(robot_id).await.unwrap().unwrap();
    let terms = portal_store::LeaseTerms { now: portal_store::now_millis(), lease_ms: 60_000, usage_window_ms: 1 };
    let leased = t.store().lease_trial(robot_id, &robot.cell_class, &[Pouring], "l", terms).await.unwrap().expect("a trial");
    let res = t.api(&token).post(t.url(&format!("/api/v1/submissions/{}/cancel", leased.submission_id))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let me: serde_json::Value = t.api(&token).get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    assert_eq!(me["quota"]["remaining_today"].as_i64(), Some(0), "{me}");
    // Admins are exempt.
    let admin = t.create_user("a@example.org", Role::Admin).await;
    let admin_token = t.token_for(&admin).await;
    for n in 0..3 {
        let res = submit(&t, &admin_token, again(&format!("admin {n}"))).await;
        assert_eq!(res.status(), StatusCode::CREATED);
    }
    t.stop().await;
}

#[tokio::test]
async fn the_same_package_twice_is_refused_with_a_link_to_the_first_unless_it_is_meant() {
    let t = TestServer::start().await;
    let user = t.create_user("twice@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    use portal_protocol::Task::{Pouring, Scooping};
    let package = || package_with(Pouring, &fixture("valid.onnx"));
    let first: SubmissionCreated = submit(&t, &token, form("pouring", "first <b>", package())).await.json().await.unwrap();
    // Again, under another name: refused before anything is checked, stored or counted.
    let res = submit(&t, &token, form("pouring", "second", package())).await;
    assert_eq!(res.status(), StatusCode::CONFLICT);
    assert_eq!(res.headers()["location"], format!("/submissions/{}", first.id).as_str());
    let (_, code, error) = json_error(res).await;
    assert_eq!(code, "duplicate_package");
    assert!(error.contains(&format!("submission #{} \"first <b>\" (/submissions/{})", first.id, first.id)), "{error}");
    assert!(error.contains("allow_duplicate=true") && error.contains("--allow-duplicate"), "{error}");
    // The dry run says so as well, so the kit's validate step warns before a submit.
    let (got, code, _) = json_error(validate(&t, &token, form("pouring", "", package())).await).await;
    assert_eq!((got, code.as_str()), (StatusCode::CONFLICT, "duplicate_package"));
    assert_eq!(t.store().submissions(Some(user.id), 10).await.unwrap().len(), 1);
    assert_eq!(package_blobs(&t), 1);
    let me: serde_json::Value = t.api(&token).get(t.url("/api/v1/me")).send().await.unwrap().json().await.unwrap();
    assert_eq!(me["quota"]["used_today"].as_i64(), Some(1), "the refusal spent no quota: {me}");
    // Meant: a new entry.
    let res = submit(&t, &token, form("pouring", "second", package()).text("allow_duplicate", "true")).await;
    assert_eq!(res.status(), StatusCode::CREATED);
    // Another user's entry of the same bytes, or another board, is no duplicate.
    let other = t.create_user("other@example.org", Role::Researcher).await;
    assert_eq!(submit(&t, &t.token_for(&other).await, form("pouring", "mine", package())).await.status(), StatusCode::CREATED);
    let scooping = package_with(Scooping, &fixture("valid.onnx"));
    assert_eq!(submit(&t, &token, form("scooping", "scoop", scooping)).await.status(), StatusCode::CREATED);
    // Once the entries of it are cancelled, the package may be entered again plainly.
    for s in t.store().submissions(Some(user.id), 10).await.unwrap().iter().filter(|s| s.task == "pouring") {
        let res = t.api(&token).post(t.url(&format!("/api/v1/submissions/{}/cancel", s.id))).send().await.unwrap();
        assert_eq!(res.status(), StatusCode::OK);
    }
    assert_eq!(submit(&t, &token, form("pouring", "third", package())).await.status(), StatusCode::CREATED);
    // The submit page offers the choice.
    let page = t.session_for(&user).await.get_text("/submit").await.1;
    assert!(page.contains("id=\"allow_duplicate\" name=\"allow_duplicate\""), "the page has the box");
    t.stop().await;
}

#[tokio::test]
async fn only_owners_and_admins_see_a_submission_and_its_package() {
    let t = TestServer::start().await;
    let owner = t.create_user("owner@example.org", Role::Researcher).await;
    let other = t.create_user("other@example.org", Role::Researcher).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let (owner_t, other_t, admin_t) = (t.token_for(&owner).await, t.token_for(&other).await, t.token_for(&admin).await);
    let res = submit(&t, &owner_t, form("scooping", "mine", package_with(portal_protocol::Task::Scooping, &fixture("valid.onnx")))).await;
    let id = res.json::<SubmissionCreated>().await.unwrap().id;
    for path in [format!("/api/v1/submissions/{id}"), format!("/api/v1/submissions/{id}/package")] {
        assert_eq!(t.api(&owner_t).get(t.url(&path)).send().await.unwrap().status(), StatusCode::OK, "{path}");
        assert_eq!(t.api(&admin_t).get(t.url(&path)).send().await.unwrap().status(), StatusCode::OK, "{path}");
        assert_eq!(t.api(&other_t).get(t.url(&path)).send().await.unwrap().status(), StatusCode::NOT_FOUND, "{path}");
        // Signed out: the status is a public route that checks per submission (404), the
        // package download needs an account (401).
        let anonymous = if path.ends_with("/package") { StatusCode::UNAUTHORIZED } else { StatusCode::NOT_FOUND };
        assert_eq!(reqwest::get(t.url(&path)).await.unwrap().status(), anonymous, "{path}");
    }
    let trial = t.store().trials(id).await.unwrap()[0].id;
    let worker_path = format!("/api/v1/worker/trials/{trial}/package");
    assert_eq!(t.api(&admin_t).get(t.url(&worker_path)).send().await.unwrap().status(), StatusCode::UNAUTHORIZED, "users are not robots");
    let (_, robot_token) = t.register_robot("cell", &["scooping"]).await;
    assert_eq!(t.api(&robot_token).get(t.url(&worker_path)).send().await.unwrap().status(), StatusCode::FORBIDDEN, "no lease, no package");
    // Nobody but the owner and admins cancels it.
    let cancel = format!("/api/v1/submissions/{id}/cancel");
    assert_eq!(t.api(&other_t).post(t.url(&cancel)).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    let res = t.api(&owner_t).post(t.url(&cancel)).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let s = status(&t, &owner_t, id).await;
    assert_eq!(s.state, "cancelled");
    assert!(s.trials.iter().all(|t| t.state == "cancelled"));
    assert_eq!(t.api(&owner_t).post(t.url(&cancel)).send().await.unwrap().status(), StatusCode::CONFLICT);
    t.stop().await;
}

#[tokio::test]
async fn uploads_are_rate_limited_per_user_and_bounded_at_once() {
    let t = TestServer::start_with(|c| {
        c.uploads_per_hour = 3;
        c.concurrent_uploads = 1;
    })
    .await;
    use portal_protocol::Task::Pouring;
    let broken = || form("pouring", "a", package_with(Pouring, &fixture("not_onnx.onnx")));
    let valid = || form("pouring", "ok", package_with(Pouring, &fixture("valid.onnx")));

    // Rejected uploads and dry runs count: the fourth in the hour is refused before it is read.
    let eve = t.create_user("eve@example.org", Role::Researcher).await;
    let eve_token = t.token_for(&eve).await;
    for _ in 0..2 {
        assert_eq!(submit(&t, &eve_token, broken()).await.status(), StatusCode::UNPROCESSABLE_ENTITY);
    }
    assert_eq!(validate(&t, &eve_token, broken()).await.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let res = submit(&t, &eve_token, valid()).await;
    assert_eq!(res.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(res.headers()["retry-after"].to_str().unwrap().parse::<u64>().unwrap() >= 1);
    let (_, code, _) = json_error(res).await;
    assert_eq!(code, "rate_limited");
    assert!(t.store().submissions(Some(eve.id), 10).await.unwrap().is_empty());

    // One upload slot: while a slow upload holds it, another user is told to come back.
    let slow = t.create_user("slow@example.org", Role::Researcher).await;
    let slow_token = t.token_for(&slow).await;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
    let body = reqwest::Body::wrap_stream(futures::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|chunk| (chunk, rx)) }));
    let stalled = Form::new().text("task", "pouring").text("name", "slow").part("package", Part::stream(body).file_name("p.tar"));
    let api = t.api(&slow_token);
    let url = t.url("/api/v1/submissions");
    let uploading = tokio::spawn(async move { api.post(url).multipart(stalled).send().await.unwrap().status() });
    let package = package_with(Pouring, &fixture("valid.onnx"));
    tx.send(Ok(package[..512].to_vec())).await.unwrap();
    // Eve, out of her rate, learns when the slot is taken: the slot is checked first.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while json_error(validate(&t, &eve_token, valid()).await).await.1 != "uploads_busy" {
        assert!(std::time::Instant::now() < deadline, "the slow upload never took the slot");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let bob = t.create_user("bob@example.org", Role::Researcher).await;
    let bob_token = t.token_for(&bob).await;
    let busy = validate(&t, &bob_token, valid()).await;
    assert_eq!(busy.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(busy.headers().contains_key("retry-after"));
    assert_eq!(json_error(busy).await.1, "uploads_busy");
    tx.send(Ok(package[512..].to_vec())).await.unwrap();
    drop(tx);
    assert_eq!(uploading.await.unwrap(), StatusCode::CREATED);
    // The slot is free again, and a refusal for want of one did not use Bob's rate.
    for _ in 0..3 {
        assert_eq!(validate(&t, &bob_token, valid()).await.status(), StatusCode::OK);
    }
    t.stop().await;
}

#[tokio::test]
async fn hostile_models_are_checked_in_a_limited_child_and_refused() {
    let t = TestServer::start_with(|c| {
        c.validation_memory_mib = 1536;
        c.validation_cpu_secs = 2;
        c.validation_timeout_secs = 30;
        c.concurrent_validations = 1;
    })
    .await;
    let user = t.create_user("mallory@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    use portal_protocol::Task::Pouring;
    let rss = || portal_rss_kib();
    let before = rss();

    // A 3 KB model that asks for a 4 GiB tensor, and one that multiplies two 8192² matrices.
    let (got, _, error) =
        json_error(validate(&t, &token, form("pouring", "a", package_with(Pouring, &fixture("memory_bomb.onnx")))).await).await;
    assert_eq!(got, StatusCode::UNPROCESSABLE_ENTITY, "{error}");
    assert!(error.contains("1536 MiB of memory"), "{error}");
    let started = std::time::Instant::now();
    let (got, _, error) =
        json_error(submit(&t, &token, form("pouring", "b", package_with(Pouring, &fixture("cpu_bomb.onnx")))).await).await;
    assert_eq!(got, StatusCode::UNPROCESSABLE_ENTITY, "{error}");
    assert!(error.contains("2 s of CPU time"), "{error}");
    assert!(started.elapsed() < std::time::Duration::from_secs(20), "stopped by the CPU limit, not the deadline");
    // The server itself never held the model.
    assert!(rss() < before + 200 * 1024, "server RSS grew from {before} to {} KiB", rss());

    // One check at a time: while the CPU bomb holds the slot, another upload is told to wait.
    let api = t.api(&token);
    let url = t.url("/api/v1/submissions/validate");
    let bomb = tokio::spawn(async move {
        api.post(url).multipart(form("pouring", "c", package_with(Pouring, &fixture("cpu_bomb.onnx")))).send().await.unwrap().status()
    });
    // A second user asks, after the bomb has had time to take the slot, until it holds it (it
    // does for its 2 s of CPU).
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let prober = t.create_user("prober@example.org", Role::Researcher).await;
    let prober_token = t.token_for(&prober).await;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let busy = loop {
        let res = validate(&t, &prober_token, form("pouring", "d", package_with(Pouring, &fixture("valid.onnx")))).await;
        if res.status() != StatusCode::OK || std::time::Instant::now() > deadline {
            break res;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    assert_eq!(busy.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(busy.headers().contains_key("retry-after"));
    assert_eq!(json_error(busy).await.1, "validations_busy");
    assert_eq!(bomb.await.unwrap(), StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(validate(&t, &token, form("pouring", "e", package_with(Pouring, &fixture("valid.onnx")))).await.status(), StatusCode::OK);
    assert!(t.store().submissions(Some(user.id), 10).await.unwrap().is_empty(), "nothing of the bombs is stored");
    t.stop().await;
}

/// This process's resident set (the in-process server's), KiB.
fn portal_rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.split_whitespace().next()).and_then(|v| v.parse().ok()).unwrap()
}

#[tokio::test]
async fn temporary_files_of_servers_that_are_gone_are_swept_and_a_live_servers_are_kept() {
    let mut t = TestServer::start().await;
    t.stop_server().await;
    let tmp = t.config.storage.data_dir.join("tmp");
    // A server killed mid-upload: its scratch directory's lock is free, however recent its files.
    let dead = tmp.join("0123456789abcdef0123456789abcdef");
    std::fs::create_dir_all(&dead).unwrap();
    std::fs::write(dead.join(".lock"), b"").unwrap();
    std::fs::write(dead.join("package-half-written"), vec![0u8; 4096]).unwrap();
    // Another live server on the same data directory: it holds its lock.
    let live = tmp.join("fedcba9876543210fedcba9876543210");
    std::fs::create_dir_all(&live).unwrap();
    let held = std::fs::File::create(live.join(".lock")).unwrap();
    held.lock().unwrap();
    std::fs::write(live.join("package-being-written"), vec![0u8; 4096]).unwrap();
    // Loose files from before per-server directories: by age only.
    let (stale, fresh) = (tmp.join("package-left-long-ago"), tmp.join("package-of-unknown-age"));
    for f in [&stale, &fresh] {
        std::fs::write(f, vec![0u8; 4096]).unwrap();
    }
    let two_hours_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(7200);
    std::fs::File::options().write(true).open(&stale).unwrap().set_modified(two_hours_ago).unwrap();
    t.start_again().await;
    assert!(!dead.exists(), "a dead server's files are removed at once");
    assert!(!stale.exists());
    assert!(live.join("package-being-written").exists(), "a live server's upload is kept");
    assert!(fresh.exists());
    drop(held);
    t.stop().await;
}

/// The package as the whole body (what the starter kit sends), the fields in the query
/// string: the same checks, limits and answers as the form, nothing stored of a refusal.
#[tokio::test]
async fn a_raw_package_body_is_checked_stored_and_refused_like_the_form() {
    let t = TestServer::start_with(|c| c.max_package_bytes = 256 << 10).await;
    let user = t.create_user("raw@example.org", Role::Researcher).await;
    let token = t.token_for(&user).await;
    use portal_protocol::Task::Pouring;
    let package = package_with(Pouring, &fixture("valid.onnx"));
    let raw = |path: &str, query: &[(&str, &str)], body: Vec<u8>| {
        t.api(&token).post(t.url(path)).query(query).header("content-type", "application/x-tar").body(body)
    };

    // A dry run and an entry, with text that needs escaping and a parameter no field has.
    let res = raw("/api/v1/submissions/validate", &[("task", "pouring")], package.clone()).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let check: serde_json::Value = res.json().await.unwrap();
    let sha = check["package_sha256"].as_str().unwrap().to_owned();
    let fields = [
        ("task", "pouring"),
        ("name", "raw & <body>"),
        ("method", "BC"),
        ("description", "Ünïcode; a=b&c"),
        ("anonymous", "true"),
        ("from_a_newer_client", "1"),
    ];
    let res = raw("/api/v1/submissions", &fields, package.clone()).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CREATED, "{}", res.text().await.unwrap());
    let created: SubmissionCreated = res.json().await.unwrap();
    let sub = t.store().submission(created.id).await.unwrap().unwrap();
    assert_eq!((sub.name.as_str(), sub.description.as_str(), sub.anonymous), ("raw & <body>", "Ünïcode; a=b&c", true));
    assert_eq!((sub.package_sha256.as_str(), sub.package_bytes), (sha.as_str(), package.len() as i64));
    assert_eq!(package_blobs(&t), 1);
    // The same bytes as a form are the same package: refused as a duplicate of the raw one.
    let (got, code, _) = json_error(submit(&t, &token, form("pouring", "again", package.clone())).await).await;
    assert_eq!((got, code.as_str()), (StatusCode::CONFLICT, "duplicate_package"));

    let big = vec![7u8; 300 << 10];
    let chunked = || reqwest::Body::wrap_stream(futures::stream::iter((0..300).map(|_| Ok::<_, std::io::Error>(vec![7u8; 1 << 10]))));
    type Case<'a> = (&'a str, reqwest::RequestBuilder, StatusCode, &'a str);
    let cases: Vec<Case> = vec![
        (
            "no content type",
            t.api(&token).post(t.url("/api/v1/submissions")).body(package.clone()),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "application/octet-stream",
        ),
        (
            "text",
            t.api(&token).post(t.url("/api/v1/submissions?task=pouring&name=a")).header("content-type", "text/plain").body(package.clone()),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "send multipart/form-data, or the package as the body",
        ),
        (
            "over the limit, said up front",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", "a")], big),
            StatusCode::PAYLOAD_TOO_LARGE,
            "at most 262144 bytes",
        ),
        (
            "over the limit, streamed",
            t.api(&token)
                .post(t.url("/api/v1/submissions?task=pouring&name=a"))
                .header("content-type", "application/octet-stream")
                .body(chunked()),
            StatusCode::PAYLOAD_TOO_LARGE,
            "at most 262144 bytes",
        ),
        (
            "a field twice",
            raw("/api/v1/submissions", &[("task", "pouring"), ("task", "scooping"), ("name", "a")], package.clone()),
            StatusCode::BAD_REQUEST,
            "the field task is given twice",
        ),
        (
            "a field too long",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", &"n".repeat(17_000))], package.clone()),
            StatusCode::PAYLOAD_TOO_LARGE,
            "longer than 16384 bytes",
        ),
        ("no task", raw("/api/v1/submissions", &[("name", "a")], package.clone()), StatusCode::UNPROCESSABLE_ENTITY, "task:"),
        (
            "no name",
            raw("/api/v1/submissions", &[("task", "pouring")], package.clone()),
            StatusCode::UNPROCESSABLE_ENTITY,
            "name is required",
        ),
        (
            "empty",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", "a")], Vec::new()),
            StatusCode::UNPROCESSABLE_ENTITY,
            "choose a package file",
        ),
        (
            "not a package",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", "a")], [0x89, b'P', b'N', b'G', 0, 1, 2, 0xff].repeat(200)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "not a tar archive",
        ),
        (
            "a bare model",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", "a")], fixture("valid.onnx")),
            StatusCode::UNPROCESSABLE_ENTITY,
            "this is an ONNX model",
        ),
        (
            "an API key for an ONNX package",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", "a"), ("allow_duplicate", "true")], package.clone())
                .header("x-policy-api-key", "sk-1"),
            StatusCode::UNPROCESSABLE_ENTITY,
            "api_key is for remote policies",
        ),
        (
            "a key that is not text",
            raw("/api/v1/submissions", &[("task", "pouring"), ("name", "a")], package.clone())
                .header("x-policy-api-key", reqwest::header::HeaderValue::from_bytes(b"\xff\xfe").unwrap()),
            StatusCode::BAD_REQUEST,
            "x-policy-api-key header is not printable ASCII",
        ),
        (
            "a token that is no one's",
            t.api("pat_not_a_token")
                .post(t.url("/api/v1/submissions?task=pouring&name=a"))
                .header("content-type", "application/x-tar")
                .body(package.clone()),
            StatusCode::UNAUTHORIZED,
            "",
        ),
    ];
    for (what, req, want, says) in cases {
        let (got, _, error) = json_error(req.send().await.unwrap()).await;
        assert_eq!(got, want, "{what}: {error}");
        assert!(error.contains(says), "{what}: {error}");
    }
    assert_eq!(package_blobs(&t), 1, "nothing of a refused upload is stored");
    assert_eq!(t.store().submissions(Some(user.id), 100).await.unwrap().len(), 1);
    assert_eq!(upload_temp_files(&t.config.storage.data_dir), Vec::<std::path::PathBuf>::new(), "nor a temporary file");
    t.stop().await;
}
