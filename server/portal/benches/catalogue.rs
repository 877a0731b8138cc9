//! The episode catalogue at scale: filtered keyset pages, a 90 000-episode release selection
//! and the per-release statistics over a catalogue of a million rows (PostgreSQL) or 100 000
//! (SQLite), against the same run's primary-key lookup and unfiltered first page.
//!
//! `cargo bench -p portal --bench catalogue [rows]` (SQLite by default, 100 000 rows;
//! `PORTAL_TEST_DATABASE_URL` for PostgreSQL, 1 000 000). Rows are seeded with one
//! `INSERT … SELECT` with these distributions: 60 % scooping; 70 % policy rollouts, 15 %
//! expert, 14 % teleop, 1 % replay; 2 000 policies, 20 operators, 20 robots (4 real); 8
//! targets, 6 materials, 6 locations; 40 % successes; 3 % failed QA (rejected), 6 % held for
//! review; one year of timestamps. Every query goes through the store's own `episodes()`, and
//! the plan of each is printed (`EXPLAIN (ANALYZE, BUFFERS)` on PostgreSQL, `EXPLAIN QUERY
//! PLAN` on SQLite).

mod common;

use std::time::Instant;

use portal_protocol::{EpisodeSource, QaStatus, ReviewState};
use portal_store::{EpisodeFilter, Store};
use sqlx::Connection;

const DAY_MS: i64 = 86_400_000;
const BASE_MS: i64 = 1_767_225_600_000; // 2026-01-01

/// The seeding statement for `n` rows: the same expressions on both databases but for the
/// row source and the id.
fn seed_sql(postgres: bool, n: usize) -> String {
    let step = 365 * DAY_MS / n as i64;
    let (rows, id) = if postgres {
        (format!("generate_series(1::bigint, {n}) AS s(g)"), "lpad(to_hex(g), 8, '0') || '-0000-4000-8000-' || lpad(to_hex(g), 12, '0')")
    } else {
        (
            format!("(WITH RECURSIVE s(g) AS (SELECT 1 UNION ALL SELECT g + 1 FROM s WHERE g < {n}) SELECT g FROM s)"),
            "printf('%08x-0000-4000-8000-%012x', g, g)",
        )
    };
    let source = "CASE WHEN h % 100 < 70 THEN 'policy' WHEN h % 100 < 85 THEN 'expert' WHEN h % 100 < 99 THEN 'teleop' ELSE 'replay' END";
    format!(
        "INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, seed, reward_g, success, \
         duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at, operator_id, notes, \
         motion_ms, gripper_cycles, review, review_detail, quality) \
         SELECT {id}, 1 + h % 20, CASE WHEN h % 5 < 3 THEN 'scooping' ELSE 'pouring' END, {source}, \
         CASE WHEN h % 100 < 70 THEN 'submission-' || (h % 2000) WHEN h % 100 < 85 THEN 'scripted-expert' \
              WHEN h % 100 < 99 THEN 'op' || (h % 20) || '@example.org' ELSE 'replay' END, \
         'target-' || ((h / 7) % 8), 'material-' || ((h / 11) % 6), 'location-' || ((h / 13) % 6), h, (h % 500) / 10.0, \
         (h / 3) % 10 < 4, 10000 + h % 20000, 300 + h % 600, 100 + h % 200, 1000000, '0', 'episodes/bench', \
         CASE WHEN (h / 19) % 100 < 3 THEN 'failed' ELSE 'passed' END, '', '{{}}', {BASE_MS} + g * {step}, \
         CASE WHEN h % 100 >= 85 AND h % 100 < 99 THEN 1 + h % 20 END, '', 0, 0, \
         CASE WHEN (h / 19) % 100 < 3 THEN 'rejected' WHEN (h / 23) % 100 < 6 THEN 'needs_review' ELSE 'accepted' END, '', '{{}}' \
         FROM (SELECT g, (g * 2654435761) % 1000003 AS h FROM {rows}) AS t"
    )
}

/// Median and 99th percentile of `samples`, ms.
fn p50_p99(samples: &mut [f64]) -> (f64, f64) {
    samples.sort_by(f64::total_cmp);
    let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

async fn time<F, Fut>(runs: usize, mut f: F) -> (f64, f64)
where
    F: FnMut(usize) -> Fut,
    Fut: std::future::Future<Output = usize>,
{
    let mut samples = Vec::with_capacity(runs);
    for i in 0..runs {
        let t = Instant::now();
        std::hint::black_box(f(i).await);
        samples.push(t.elapsed().as_secs_f64() * 1e3);
    }
    p50_p99(&mut samples)
}

#[tokio::main]
async fn main() {
    let postgres = std::env::var("PORTAL_TEST_DATABASE_URL").is_ok_and(|u| !u.is_empty());
    let n: usize = common::arg(1, if postgres { 1_000_000 } else { 100_000 });
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::quiet_config(dir.path());
    config.storage.database = common::database(dir.path(), "catalogue").await;
    let server = portal::start(config.clone()).await.unwrap();
    let store: &dyn Store = server.state.store.as_ref();
    for i in 0..20 {
        let name = format!("cell-{i:02}");
        portal::robots::register(store, portal_store::AuditActor::CLI, &name, "panda", i >= 4, &["scooping".into(), "pouring".into()])
            .await
            .ok()
            .unwrap();
    }
    for i in 0..20 {
        common::user_with_token(store, &format!("op{i}"), portal_protocol::Role::Operator).await;
    }

    let seeded = Instant::now();
    let sql = seed_sql(postgres, n);
    match &config.storage.database {
        portal_store::DatabaseConfig::Postgres { url } => {
            let mut c = sqlx::PgConnection::connect(url).await.unwrap();
            sqlx::query(sqlx::AssertSqlSafe(sql)).execute(&mut c).await.unwrap();
            sqlx::query("ANALYZE episodes").execute(&mut c).await.unwrap();
        }
        portal_store::DatabaseConfig::Sqlite { path } => {
            let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", path.display())).await.unwrap();
            sqlx::query(sqlx::AssertSqlSafe(sql)).execute(&mut c).await.unwrap();
            sqlx::query("ANALYZE").execute(&mut c).await.unwrap();
        }
    }
    println!("{} rows seeded in {:.1} s on {}", n, seeded.elapsed().as_secs_f64(), if postgres { "PostgreSQL" } else { "SQLite" });

    let page = |f: EpisodeFilter| EpisodeFilter { limit: 50, ..f };
    let robot = store.robots().await.unwrap().into_iter().find(|r| r.name == "cell-07").unwrap();
    let month = (BASE_MS + 150 * DAY_MS, BASE_MS + 180 * DAY_MS);
    let filters: Vec<(&str, EpisodeFilter)> = vec![
        ("none (newest first)", EpisodeFilter::default()),
        ("task", EpisodeFilter { task: Some("pouring".into()), ..Default::default() }),
        ("cell class (real)", EpisodeFilter { cell_class: Some("panda-real".into()), ..Default::default() }),
        ("robot", EpisodeFilter { robot_name: Some(robot.name.clone()), ..Default::default() }),
        ("target", EpisodeFilter { target: Some("target-3".into()), ..Default::default() }),
        ("material", EpisodeFilter { material: Some("material-2".into()), ..Default::default() }),
        ("location", EpisodeFilter { location: Some("location-5".into()), ..Default::default() }),
        ("source (replay, 1 %)", EpisodeFilter { source: Some(EpisodeSource::Replay), ..Default::default() }),
        ("success", EpisodeFilter { success: Some(true), ..Default::default() }),
        ("reward range", EpisodeFilter { reward_min: Some(20.0), reward_max: Some(25.0), ..Default::default() }),
        ("steps range", EpisodeFilter { steps_min: Some(400), steps_max: Some(450), ..Default::default() }),
        ("actor (one policy)", EpisodeFilter { actor: Some("submission-17".into()), ..Default::default() }),
        ("QA failed", EpisodeFilter { qa_status: Some(QaStatus::Failed), ..Default::default() }),
        ("review: needs review", EpisodeFilter { review: Some(ReviewState::NeedsReview), ..Default::default() }),
        ("a month", EpisodeFilter { created_from: Some(month.0), created_before: Some(month.1), ..Default::default() }),
        ("operator", EpisodeFilter { operator_id: Some(3), ..Default::default() }),
        (
            "task + source + success",
            EpisodeFilter { task: Some("scooping".into()), source: Some(EpisodeSource::Teleop), success: Some(true), ..Default::default() },
        ),
        (
            "task + material + location",
            EpisodeFilter {
                task: Some("pouring".into()),
                material: Some("material-1".into()),
                location: Some("location-4".into()),
                ..Default::default()
            },
        ),
        (
            "actor + QA passed + review accepted",
            EpisodeFilter {
                actor: Some("submission-123".into()),
                qa_status: Some(QaStatus::Passed),
                review: Some(ReviewState::Accepted),
                ..Default::default()
            },
        ),
    ];

    // Baselines: one row by primary key, and the first page of everything.
    let ids: Vec<String> = store.episodes(page(EpisodeFilter::default())).await.unwrap().into_iter().map(|e| e.id.clone()).collect();
    let (pk50, pk99) = time(200, |i| {
        let id = ids[i % ids.len()].clone();
        async move { store.episode(&id).await.unwrap().map_or(0, |_| 1) }
    })
    .await;
    println!("\nbaseline: one episode by id  p50 {pk50:.2} ms  p99 {pk99:.2} ms\n");
    println!("| filter | first page p50 | p99 | 20th page p50 | p99 | p99 ÷ id lookup p50 |");
    println!("|---|---|---|---|---|---|");
    let mut plans = Vec::new();
    for (name, f) in &filters {
        let (a50, a99) = time(60, |_| {
            let f = page(f.clone());
            async move { store.episodes(f).await.unwrap().len() }
        })
        .await;
        // The cursor of the 20th page, by paging there once.
        let mut deep = page(f.clone());
        for _ in 0..19 {
            let rows = store.episodes(deep.clone()).await.unwrap();
            match rows.last() {
                Some(e) => deep.after = Some((e.created_at, e.id.clone())),
                None => break,
            }
        }
        let (d50, d99) = time(60, |_| {
            let f = deep.clone();
            async move { store.episodes(f).await.unwrap().len() }
        })
        .await;
        println!("| {name} | {a50:.2} ms | {a99:.2} ms | {d50:.2} ms | {d99:.2} ms | {:.1}× |", a99.max(d99) / pk50);
        plans.push((name.to_string(), store.explain_episodes(page(f.clone())).await.unwrap()));
    }

    // A release's selection: every accepted, QA-passed scooping expert demonstration, in
    // pages of 1000 as a release build asks for them.
    let selection = EpisodeFilter {
        task: Some("scooping".into()),
        source: Some(EpisodeSource::Expert),
        qa_status: Some(QaStatus::Passed),
        review: Some(ReviewState::Accepted),
        ..Default::default()
    };
    let t = Instant::now();
    let selected = portal::datasets::catalogue::all(store, selection.clone(), 200_000).await.ok().unwrap();
    let select_s = t.elapsed().as_secs_f64();
    println!(
        "\nrelease selection: {} episodes in {select_s:.2} s ({:.1} µs per episode)",
        selected.len(),
        select_s * 1e6 / selected.len() as f64
    );
    plans.push((
        "release selection (a page of 1000)".into(),
        store.explain_episodes(EpisodeFilter { limit: 1000, ..selection }).await.unwrap(),
    ));

    // Its statistics, from the frozen rows of a published release.
    let row = portal_store::NewReleaseRow {
        name: "bench".into(),
        version: "1.0.0".into(),
        license: "CC-BY-4.0".into(),
        card: "{}".into(),
        selection: "{}".into(),
        blob_prefix: "datasets/bench/".into(),
        created_by: None,
    };
    let release = store.create_release(row).await.unwrap();
    let frozen: Vec<portal_store::ReleaseEpisode> = selected
        .iter()
        .enumerate()
        .map(|(i, e)| portal_store::ReleaseEpisode::frozen(i as i64, e, portal_protocol::DataSplit::Train))
        .collect();
    let t = Instant::now();
    let publication = portal_store::Publication { episodes: frozen, files: vec![], stats: "[]".into(), changelog: "{}".into() };
    store.publish_release(release.id, publication).await.unwrap();
    println!("publishing its frozen list: {:.2} s", t.elapsed().as_secs_f64());
    // As autovacuum (PostgreSQL) or `PRAGMA optimize` (SQLite) would soon: the planner's
    // statistics then know the release's size.
    match &config.storage.database {
        portal_store::DatabaseConfig::Postgres { url } => {
            let mut c = sqlx::PgConnection::connect(url).await.unwrap();
            sqlx::query("ANALYZE release_episodes").execute(&mut c).await.unwrap();
        }
        portal_store::DatabaseConfig::Sqlite { path } => {
            let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", path.display())).await.unwrap();
            sqlx::query("ANALYZE").execute(&mut c).await.unwrap();
        }
    }
    let (s50, s99) = time(5, |_| async {
        let eps = store.release_episodes(release.id).await.unwrap();
        let frames: Vec<u64> = eps.iter().map(|e| e.steps as u64).collect();
        portal::datasets::stats(&eps, &frames, 30).len()
    })
    .await;
    println!("per-release statistics over {} episodes: p50 {s50:.1} ms, p99 {s99:.1} ms", selected.len());
    let in_release = EpisodeFilter { release_id: Some(release.id), ..Default::default() };
    let (r50, r99) = time(60, |_| {
        let f = page(in_release.clone());
        async move { store.episodes(f).await.unwrap().len() }
    })
    .await;
    println!("a page of the release's episodes: p50 {r50:.2} ms, p99 {r99:.2} ms");
    plans.push(("a page of one release".into(), store.explain_episodes(page(in_release)).await.unwrap()));

    println!("\n## Plans");
    for (name, plan) in plans {
        println!("\n### {name}\n");
        for line in plan {
            println!("    {line}");
        }
    }
    server.shutdown().await.unwrap();
}
