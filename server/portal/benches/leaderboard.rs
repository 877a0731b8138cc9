//! Leaderboard page throughput with 10,000 finished submissions (360,000 trials) in the
//! database, against a static file of the same bytes served by tower-http's `ServeFile`, in
//! the same run and under the same load (and the same bytes from memory, the transport's floor).
//!
//! `cargo bench -p portal --bench leaderboard` (bench profile; submissions, requests and
//! concurrency as arguments; default 10000, 3000, 16). SQLite. Reports the cold build of the
//! board (every trial read and ranked), then median and p99 latency and requests/s for the
//! page and for the static file, then the board's rebuild after one new result.

use std::sync::Arc;
use std::time::{Duration, Instant};

use sqlx::Connection;

async fn seed(db: &std::path::Path, submissions: usize) {
    let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display())).await.unwrap();
    let run = |sql: String| sqlx::query(sqlx::AssertSqlSafe(sql));
    run("INSERT INTO users (email, display_name, password_hash, role, created_at) \
         WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < 100) \
         SELECT 'bench' || i || '@example.org', 'Bench user ' || i, 'x', 'researcher', 0 FROM n"
        .into())
    .execute(&mut c)
    .await
    .unwrap();
    run(format!(
        "INSERT INTO submissions (user_id, task, name, method, representation, description, paper_url, code_url, anonymous, \
           state, package_sha256, package_bytes, manifest, created_at, started_at, finished_at) \
         WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < {submissions}) \
         SELECT (SELECT MIN(id) FROM users) + (i % 100), 'scooping', 'Policy ' || i, 'BC', 'R3M', '', \
           'https://example.org/paper/' || i, '', CASE WHEN i % 10 = 0 THEN 1 ELSE 0 END, 'finished', '', 0, '{{}}', i, i, 1000000 + i FROM n"
    ))
    .execute(&mut c)
    .await
    .unwrap();
    // Each submission has a skill (its id mod 50 grams) plus per-trial noise.
    run("INSERT INTO trials (submission_id, condition_id, position, state, attempts, reward_g, success, duration_ms, started_at, finished_at) \
         SELECT s.id, c.id, c.position, 'finished', 1, r, CASE WHEN r > 20 THEN 1 ELSE 0 END, 12000, 0, 0 FROM \
           (SELECT s.id AS sid, c.id AS cid, (s.id % 50) + ((s.id * 7919 + c.position * 104729) % 500) / 10.0 AS r \
            FROM submissions s JOIN trial_conditions c ON c.task = s.task) x \
         JOIN submissions s ON s.id = x.sid JOIN trial_conditions c ON c.id = x.cid".into())
    .execute(&mut c)
    .await
    .unwrap();
}

/// One more finished submission (number `i`) with its 36 trials, finished after all others.
async fn add_one(db: &std::path::Path, i: usize) {
    let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display())).await.unwrap();
    let run = |sql: String| sqlx::query(sqlx::AssertSqlSafe(sql));
    run(format!(
        "INSERT INTO submissions (user_id, task, name, method, representation, description, paper_url, code_url, anonymous, \
           state, package_sha256, package_bytes, manifest, created_at, started_at, finished_at) \
         SELECT MIN(id), 'scooping', 'Policy {i}', 'BC', 'R3M', '', '', '', 0, 'finished', '', 0, '{{}}', {i}, {i}, 2000000 + {i} FROM users"
    ))
    .execute(&mut c)
    .await
    .unwrap();
    run("INSERT INTO trials (submission_id, condition_id, position, state, attempts, reward_g, success, duration_ms, started_at, finished_at) \
         SELECT s.id, c.id, c.position, 'finished', 1, (s.id % 50) + c.position, 1, 12000, 0, 0 \
         FROM submissions s JOIN trial_conditions c ON c.task = s.task WHERE s.id = (SELECT MAX(id) FROM submissions)"
        .into())
    .execute(&mut c)
    .await
    .unwrap();
}

struct Run {
    median_ms: f64,
    p99_ms: f64,
    per_s: f64,
}

async fn load(url: &str, requests: usize, concurrency: usize, expect_len: usize) -> Run {
    let client = reqwest::Client::new();
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let started = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..concurrency {
        let (client, next, url) = (client.clone(), next.clone(), url.to_owned());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            while next.fetch_add(1, std::sync::atomic::Ordering::Relaxed) < requests {
                let t = Instant::now();
                let res = client.get(&url).send().await.unwrap();
                assert!(res.status().is_success(), "{}", res.status());
                let body = res.bytes().await.unwrap();
                assert!(body.len().abs_diff(expect_len) < 64, "{} bytes, expected {expect_len}", body.len());
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            lat
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let elapsed = started.elapsed().as_secs_f64();
    all.sort_by(f64::total_cmp);
    let q = |p: f64| all[((all.len() as f64 * p) as usize).min(all.len() - 1)];
    Run { median_ms: q(0.5), p99_ms: q(0.99), per_s: all.len() as f64 / elapsed }
}

#[tokio::main]
async fn main() {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let (submissions, requests, concurrency) =
        (args.first().copied().unwrap_or(10_000), args.get(1).copied().unwrap_or(3000), args.get(2).copied().unwrap_or(16));
    let dir = tempfile::tempdir().unwrap();
    let mut config = portal::Config::embedded(dir.path());
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    config.baselines = false;
    config.canary_trials = 0;
    let server = portal::start(config).await.unwrap();
    let seeded = Instant::now();
    seed(&dir.path().join("portal.db"), submissions).await;
    println!("seeded {submissions} finished submissions ({} trials) in {:.1} s", submissions * 36, seeded.elapsed().as_secs_f64());

    let page_url = format!("http://{}/leaderboard/scooping", server.addr);
    let cold = Instant::now();
    let page = reqwest::get(&page_url).await.unwrap().bytes().await.unwrap();
    println!("cold build of the board and first page: {:.0} ms ({} bytes)", cold.elapsed().as_secs_f64() * 1e3, page.len());
    let file = dir.path().join("leaderboard.html");
    std::fs::write(&file, &page).unwrap();
    let bytes = bytes::Bytes::from(page.to_vec());
    let app = axum::Router::new().route_service("/leaderboard.html", tower_http::services::ServeFile::new(&file)).route(
        "/memory.html",
        axum::routing::get(move || std::future::ready(([("content-type", "text/html; charset=utf-8")], bytes.clone()))),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let listener = axum::serve::ListenerExt::tap_io(listener, |tcp: &mut tokio::net::TcpStream| {
        let _ = tcp.set_nodelay(true);
    });
    let static_url = format!("http://{addr}/leaderboard.html");
    let memory_url = format!("http://{addr}/memory.html");
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });

    // Alternate the two a few times so drift on a shared machine hits both alike.
    let (mut pages, mut statics, mut memory) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..3 {
        pages.push(load(&page_url, requests / 3, concurrency, page.len()).await);
        statics.push(load(&static_url, requests / 3, concurrency, page.len()).await);
        memory.push(load(&memory_url, requests / 3, concurrency, page.len()).await);
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let med = |runs: &[Run], f: fn(&Run) -> f64| {
        let mut v: Vec<f64> = runs.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (pm, pp, pr) = (med(&pages, |r| r.median_ms), med(&pages, |r| r.p99_ms), med(&pages, |r| r.per_s));
    let (sm, sp, sr) = (med(&statics, |r| r.median_ms), med(&statics, |r| r.p99_ms), med(&statics, |r| r.per_s));
    println!("leaderboard page: median {pm:.2} ms, p99 {pp:.2} ms, {pr:.0} requests/s");
    let (mm, mp, mr) = (med(&memory, |r| r.median_ms), med(&memory, |r| r.p99_ms), med(&memory, |r| r.per_s));
    println!("static file:      median {sm:.2} ms, p99 {sp:.2} ms, {sr:.0} requests/s (tower-http ServeFile)");
    println!("same bytes from memory: median {mm:.2} ms, p99 {mp:.2} ms, {mr:.0} requests/s");
    println!("ratio (page / static file): median latency {:.2}x, p99 {:.2}x, throughput {:.2}x", pm / sm, pp / sp, pr / sr);
    println!("ratio (page / memory):      median latency {:.2}x, p99 {:.2}x, throughput {:.2}x", pm / mm, pp / mp, pr / mr);

    // One more result: the next board is updated from this one, not read whole (median of 5).
    let sim = portal_protocol::CellClass::sim_default();
    let mut rebuilds = Vec::new();
    for k in 0..5 {
        add_one(&dir.path().join("portal.db"), submissions + 1 + k).await;
        // The version is re-checked at most once a second.
        tokio::time::sleep(Duration::from_millis(1100)).await;
        let started = Instant::now();
        let board = server.state.leaderboards.get(server.state.store.as_ref(), "scooping", &sim).await.unwrap();
        rebuilds.push(started.elapsed().as_secs_f64() * 1e3);
        assert!(board.incremental && board.all.len() == submissions + 1 + k, "{} entries", board.all.len());
    }
    rebuilds.sort_by(f64::total_cmp);
    println!(
        "board rebuild after one new result (incremental): median {:.1} ms (of 5: {:.1}–{:.1} ms)",
        rebuilds[2], rebuilds[0], rebuilds[4]
    );
    server.shutdown().await.unwrap();
}
