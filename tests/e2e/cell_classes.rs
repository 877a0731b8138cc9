//! Cell classes: a submission's trials run only on cells of its class, boards never mix
//! classes, real boards take submissions only once an admin opens them, and real cells run
//! baselines only when asked.

use std::collections::HashSet;
use std::time::Duration;

use portal_protocol::Role;
use portal_protocol::api::{BoardInfo, Leaderboard, RobotInfo};
use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};

use crate::harness::*;
use crate::scheduling::{FakeCell, status, valid_package};

async fn submit_on(t: &TestServer, token: &str, name: &str, cell_class: &str) -> reqwest::Response {
    let form = Form::new()
        .text("task", "scooping")
        .text("cell_class", cell_class.to_owned())
        .text("name", name.to_owned())
        // One package, several entries on purpose.
        .text("allow_duplicate", "true")
        .part("package", Part::bytes(valid_package(portal_protocol::Task::Scooping)).file_name("p.tar"));
    t.api(token).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap()
}

/// Runs every trial the cell is offered until none comes for a while; the submissions they
/// belonged to.
async fn drain(cell: &mut FakeCell, reward: f32) -> Vec<i64> {
    let mut ran = Vec::new();
    while let Some(leased) = cell.next_trial(Duration::from_secs(3)).await {
        ran.push(leased.submission_id);
        cell.finish(&leased, reward).await;
    }
    ran
}

async fn board(t: &TestServer, query: &str) -> (StatusCode, Option<Leaderboard>) {
    let res = reqwest::get(t.url(&format!("/api/v1/leaderboard/scooping{query}"))).await.unwrap();
    let status = res.status();
    (status, if status == StatusCode::OK { Some(res.json().await.unwrap()) } else { None })
}

#[tokio::test]
async fn trials_run_and_rank_only_on_their_cell_class() {
    let t = TestServer::start_with(crate::scheduling::quick).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let researcher = t.create_user("r@example.org", Role::Researcher).await;
    let token = t.token_for(&researcher).await;
    let (_, sim_token) = t.register_robot_as("sim-1", &["scooping"], "panda-sim", true).await;
    let (_, real_token) = t.register_robot_as("real-1", &["scooping"], "panda", false).await;

    let robots: Vec<RobotInfo> = reqwest::get(t.url("/api/v1/robots")).await.unwrap().json().await.unwrap();
    let classes: HashSet<String> = robots.iter().map(|r| r.cell_class.to_string()).collect();
    assert_eq!(classes, HashSet::from(["panda-sim".to_owned(), "panda-real".to_owned()]));

    // The real board is closed until an admin opens it; unknown classes are refused.
    let res = submit_on(&t, &token, "too early", "panda-real").await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(res.text().await.unwrap().contains("panda-real board of scooping is not open"));
    let res = submit_on(&t, &token, "nonsense", "toaster").await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(res.text().await.unwrap().contains("not a cell class"));
    assert_eq!(board(&t, "?cell_class=panda-real").await.0, StatusCode::NOT_FOUND);
    assert!(t.store().submissions(None, 10).await.unwrap().is_empty(), "refusals store nothing");

    let sim_sub = submit_on(&t, &token, "on sim", "").await;
    assert_eq!(sim_sub.status(), StatusCode::CREATED);
    let sim_sub = sim_sub.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    assert_eq!(status(&t, &token, sim_sub).await.cell_class.as_str(), "panda-sim");

    // An admin opens the real board, with the baselines a real cell can run.
    let a = t.session_for(&admin).await;
    let res = a.submit("/admin/boards", "/admin/boards", &[("task", "scooping"), ("cell_class", "toaster-real")]).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY, "no robot of that class");
    let res = a.submit("/admin/boards", "/admin/boards", &[("task", "scooping"), ("cell_class", "panda-real"), ("baselines", "on")]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let (_, page) = a.get_text("/admin/boards").await;
    assert!(page.contains("2 baselines submitted"), "{page}");
    let real_baselines = t.store().baselines("scooping", &"panda-real".parse().unwrap()).await.unwrap();
    let mut kinds: Vec<_> = real_baselines.iter().filter_map(|b| b.baseline.clone()).collect();
    kinds.sort();
    assert_eq!(kinds, ["random", "zero"], "no scripted expert on a real cell");
    let boards: Vec<BoardInfo> = reqwest::get(t.url("/api/v1/boards")).await.unwrap().json().await.unwrap();
    assert_eq!(boards.len(), 3, "two simulated boards and one real: {boards:?}");

    let real_sub = submit_on(&t, &token, "on real", "panda-real").await;
    assert_eq!(real_sub.status(), StatusCode::CREATED);
    let real_sub = real_sub.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    let real_subs: HashSet<i64> = real_baselines.iter().map(|b| b.id).chain([real_sub]).collect();

    // Each cell gets only its class's trials, all of them.
    let mut sim = FakeCell::connect_as(&t.base, &sim_token, "scooping", "panda-sim", true).await;
    let mut real = FakeCell::connect_as(&t.base, &real_token, "scooping", "panda", false).await;
    let (on_sim, on_real) = tokio::join!(drain(&mut sim, 30.0), drain(&mut real, 10.0));
    assert_eq!(on_sim.len(), 36);
    assert!(on_sim.iter().all(|s| *s == sim_sub), "the sim cell ran only the sim submission");
    assert_eq!(on_real.len(), 36 * 3);
    assert!(on_real.iter().all(|s| real_subs.contains(s)), "the real cell ran only real-class submissions");

    // Boards never pool: each shows its own class's entries with its own numbers.
    let (_, sim_board) = board(&t, "").await;
    let sim_board = sim_board.unwrap();
    assert_eq!(sim_board.cell_class.as_str(), "panda-sim");
    assert_eq!(sim_board.rows.iter().map(|r| r.submission_id).collect::<Vec<_>>(), [sim_sub]);
    assert_eq!(sim_board.rows[0].reward_mean, Some(30.0));
    let (_, real_board) = board(&t, "?cell_class=panda-real").await;
    let real_board = real_board.unwrap();
    assert_eq!(real_board.rows.len(), 3);
    assert!(real_board.rows.iter().all(|r| r.cell_class.as_str() == "panda-real" && r.reward_mean == Some(10.0)));
    assert_eq!(board(&t, "?cell_class=ur5-real").await.0, StatusCode::NOT_FOUND);
    let csv = reqwest::get(t.url("/api/v1/leaderboard/scooping?cell_class=panda-real&format=csv")).await.unwrap();
    assert!(csv.headers()["content-disposition"].to_str().unwrap().contains("panda-real"));

    // The page offers both boards as tabs and says which one it is.
    let (code, html) = t.browser().get_text("/leaderboard/scooping?cell_class=panda-real").await;
    assert_eq!(code, StatusCode::OK);
    assert!(html.contains("on real panda cells"));
    assert!(html.contains("data-cell-class=\"panda-sim\"") && html.contains("data-cell-class=\"panda-real\""));
    t.stop().await;
}
