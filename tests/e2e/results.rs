//! Results and leaderboards: statistics recomputed here from per-trial results, ranks from an
//! independent exact sign test, JSON = CSV = page, anonymity, authorization, hostile text, and
//! the live event stream. Trials are answered by protocol-speaking fake cells with chosen
//! rewards (the real-cell path, with videos, is in `submissions` and `browser`).

use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

use futures::StreamExt;
use portal_protocol::Role;
use portal_protocol::api::{Leaderboard, Stats, SubmissionCreated, SubmissionStatus};
use portal_protocol::worker::TrialReport;
use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};

use crate::harness::*;
use crate::scheduling::{FakeCell, quick, valid_package};

async fn submit(t: &TestServer, token: &str, fields: &[(&str, &str)]) -> i64 {
    // One package, several entries on purpose.
    let mut form = Form::new().text("task", "scooping").text("allow_duplicate", "true");
    for (k, v) in fields {
        form = form.text(k.to_string(), v.to_string());
    }
    let form = form.part("package", Part::bytes(valid_package(portal_protocol::Task::Scooping)).file_name("p.tar"));
    let res = t.api(token).post(t.url("/api/v1/submissions")).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CREATED, "{}", res.text().await.unwrap());
    res.json::<SubmissionCreated>().await.unwrap().id
}

/// What a trial at `position` of submission number `k` reports.
fn outcome(k: usize, position: i64) -> TrialReport {
    let p = position as f32;
    let finished = |reward: f32| TrialReport::Finished {
        episode_id: uuid::Uuid::new_v4().to_string(),
        reward_g: Some(reward),
        success: Some(reward > 20.0),
        duration_ms: 12_000,
        inference_ms: Some(2.0),
        stop: None,
    };
    match (k, position) {
        (0, _) => finished(60.0 + (p * 7.0) % 13.0),
        (1, _) => finished(30.0 + (p * 5.0) % 11.0),
        (2, _) => finished(30.0 + (p * 3.0) % 11.0),
        (3, 3) => TrialReport::PolicyFailed {
            error: "NaN actions".into(),
            episode_id: Some(uuid::Uuid::new_v4().to_string()),
            cause: None,
            loading: false,
        },
        (3, 5) => TrialReport::RobotFault { error: "gripper jammed".into() },
        (3, 0 | 1) => finished(25.0),
        (3, _) => finished(10.0 + p % 5.0),
        _ => unreachable!(),
    }
}

/// Per trial: (position, split, counted reward, success) as this test expects them stored.
fn expected_trials(k: usize, grid: &[(i64, String)]) -> Vec<(i64, String, f64, bool)> {
    grid.iter()
        .filter_map(|(pos, split)| match outcome(k, *pos) {
            TrialReport::Finished { reward_g, success, .. } => Some((*pos, split.clone(), f64::from(reward_g.unwrap()), success.unwrap())),
            TrialReport::PolicyFailed { .. } => Some((*pos, split.clone(), 0.0, false)),
            TrialReport::RobotFault { .. } | TrialReport::PolicyUnreachable { .. } => None,
        })
        .collect()
}

fn independent_stats(trials: &[&(i64, String, f64, bool)]) -> Stats {
    let n = trials.len() as f64;
    let mean = trials.iter().map(|t| t.2).sum::<f64>() / n;
    let var = trials.iter().map(|t| (t.2 - mean) * (t.2 - mean)).sum::<f64>() / (n - 1.0);
    let k = trials.iter().filter(|t| t.3).count() as f64;
    let p = k / n;
    // Wilson score interval, written out from its textbook form.
    let z = 1.959_963_984_540_054_f64;
    let lo = (p + z * z / (2.0 * n) - z * ((p * (1.0 - p) + z * z / (4.0 * n)) / n).sqrt()) / (1.0 + z * z / n);
    let hi = (p + z * z / (2.0 * n) + z * ((p * (1.0 - p) + z * z / (4.0 * n)) / n).sqrt()) / (1.0 + z * z / n);
    // Student's t 97.5 % quantiles from published tables, for the trial counts this test has.
    const PUBLISHED: [f64; 35] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101,
        2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042, 2.0395, 2.0369, 2.0345, 2.0322, 2.0301,
    ];
    let t = PUBLISHED[trials.len() - 2];
    let half = t * var.sqrt() / n.sqrt();
    Stats {
        trials: trials.len() as u32,
        reward_mean: Some(mean),
        reward_std: Some(var.sqrt()),
        reward_ci_low: Some((mean - half).max(0.0)),
        reward_ci_high: Some(mean + half),
        successes: k as u32,
        success_rate: Some(p),
        success_ci_low: Some(lo.max(0.0)),
        success_ci_high: Some(hi.min(1.0)),
    }
}

fn close(a: Option<f64>, b: Option<f64>, what: &str) {
    let (a, b) = (a.unwrap_or_else(|| panic!("{what}: missing")), b.unwrap());
    assert!((a - b).abs() < 1e-6, "{what}: page/API says {a}, recomputed {b}");
}

fn same_stats(api: &Stats, mine: &Stats, what: &str) {
    assert_eq!((api.trials, api.successes), (mine.trials, mine.successes), "{what}");
    close(api.reward_mean, mine.reward_mean, &format!("{what} mean"));
    close(api.reward_std, mine.reward_std, &format!("{what} std"));
    // The tables give four digits: the interval agrees to what they carry.
    let near = |a: Option<f64>, b: Option<f64>, w: &str| {
        assert!((a.unwrap() - b.unwrap()).abs() < 2e-3 * b.unwrap().abs().max(1.0), "{what} {w}: {a:?} vs {b:?}")
    };
    near(api.reward_ci_low, mine.reward_ci_low, "reward ci low");
    near(api.reward_ci_high, mine.reward_ci_high, "reward ci high");
    close(api.success_rate, mine.success_rate, &format!("{what} rate"));
    close(api.success_ci_low, mine.success_ci_low, &format!("{what} ci low"));
    close(api.success_ci_high, mine.success_ci_high, &format!("{what} ci high"));
}

/// Exact two-sided sign test with integer binomial coefficients.
fn sign_p(a: &[(i64, String, f64, bool)], b: &[(i64, String, f64, bool)]) -> (f64, u32, u32) {
    let rb: HashMap<i64, f64> = b.iter().map(|t| (t.0, t.2)).collect();
    let (mut wins, mut losses) = (0u32, 0u32);
    for t in a {
        if let Some(y) = rb.get(&t.0) {
            let d = t.2 - y;
            if d > 1e-3 {
                wins += 1
            } else if d < -1e-3 {
                losses += 1
            }
        }
    }
    let n = wins + losses;
    let choose = |n: u32, k: u32| -> u128 { (0..k).fold(1u128, |acc, i| acc * u128::from(n - i) / u128::from(i + 1)) };
    let tail: u128 = (0..=wins.min(losses)).map(|i| choose(n, i)).sum();
    ((2.0 * tail as f64 / 2f64.powi(n as i32)).min(1.0), wins, losses)
}

fn parse_csv(text: &str) -> Vec<Vec<String>> {
    let (mut rows, mut row, mut cell, mut quoted) = (Vec::new(), Vec::new(), String::new(), false);
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cell.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => row.push(std::mem::take(&mut cell)),
            ('\r', false) => {}
            ('\n', false) => {
                row.push(std::mem::take(&mut cell));
                rows.push(std::mem::take(&mut row));
            }
            (c, _) => cell.push(c),
        }
    }
    rows
}

async fn leaderboard(c: &reqwest::Client, t: &TestServer, query: &str) -> Leaderboard {
    let res = c.get(t.url(&format!("/api/v1/leaderboard/scooping{query}"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    res.json().await.unwrap()
}

#[tokio::test]
async fn leaderboard_statistics_ranks_and_exports_match_an_independent_computation() {
    let t = TestServer::start_with(|c| {
        quick(c);
        c.trial_max_attempts = 1;
        c.trial_lease_ms = 20_000;
    })
    .await;
    let alice = t.create_user("alice@example.org", Role::Researcher).await;
    let bob = t.create_user("bob.hidden@example.org", Role::Researcher).await;
    let carol = t.create_user("carol@example.org", Role::Researcher).await;
    t.store().set_display_name(bob.id, "Bob Secretname").await.unwrap();
    t.store().set_display_name(alice.id, "Alice Visible").await.unwrap();
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let (at, bt, ct, adt) = (t.token_for(&alice).await, t.token_for(&bob).await, t.token_for(&carol).await, t.token_for(&admin).await);
    let hostile = "<script>alert(\"lb\")</script>";
    let subs = [
        submit(&t, &at, &[("name", "Strong policy"), ("method", "BC"), ("representation", "R3M")]).await,
        submit(
            &t,
            &at,
            &[
                ("name", hostile),
                ("method", "=HYPERLINK(\"http://evil.example\")"),
                ("representation", "<b>MoCo</b>"),
                ("description", "<img src=x onerror=alert(1)>"),
                ("paper_url", "https://example.org/paper?a=1&b=<2>"),
            ],
        )
        .await,
        submit(&t, &ct, &[("name", "Close call"), ("method", "IBC"), ("representation", "VIP")]).await,
        submit(&t, &bt, &[("name", "Mystery entry"), ("method", "DP"), ("representation", "CLIP"), ("anonymous", "true")]).await,
    ];
    // Not on the board: a cancelled submission and one still waiting.
    let cancelled = submit(&t, &ct, &[("name", "Cancelled one")]).await;
    assert_eq!(t.api(&ct).post(t.url(&format!("/api/v1/submissions/{cancelled}/cancel"))).send().await.unwrap().status(), StatusCode::OK);

    let mut index: HashMap<i64, (usize, i64)> = HashMap::new();
    let mut grid = Vec::new();
    for (k, id) in subs.iter().enumerate() {
        let owner = [&at, &at, &ct, &bt][k];
        let s: SubmissionStatus = t.api(owner).get(t.url(&format!("/api/v1/submissions/{id}"))).send().await.unwrap().json().await.unwrap();
        for tr in &s.trials {
            index.insert(tr.id, (k, tr.position));
        }
        grid = s.trials.iter().map(|tr| (tr.position, tr.split.clone())).collect();
    }

    // The live stream of Alice's first submission: the first event comes at once.
    let stream_res = t.api(&at).get(t.url(&format!("/api/v1/submissions/{}/events", subs[0]))).send().await.unwrap();
    assert_eq!(stream_res.status(), StatusCode::OK);
    assert!(stream_res.headers()["content-type"].to_str().unwrap().starts_with("text/event-stream"));
    let mut events = stream_res.bytes_stream();
    let first = read_event(&mut events).await;
    assert_eq!(first.state, "queued");

    let (_, token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &token, "scooping").await;
    let deadline = Instant::now() + Duration::from_secs(180);
    let mut done = 0;
    while done < 4 * 36 {
        assert!(Instant::now() < deadline, "{done} trials done");
        if let Some(leased) = cell.next_trial(Duration::from_secs(1)).await {
            let (k, pos) = index[&leased.trial_id];
            cell.report(&leased, outcome(k, pos)).await;
            done += 1;
        }
    }
    // The stream reports Alice's trials as they finish, and ends when her submission does.
    let mut last = first;
    while last.state != "finished" {
        last = read_event(&mut events).await;
    }
    assert_eq!(last.results.all.trials, 36);

    let anon = reqwest::Client::new();
    let b = t.browser();
    let wait = Instant::now() + Duration::from_secs(30);
    let board = loop {
        let b = leaderboard(&anon, &t, "").await;
        if b.rows.len() == 4 || Instant::now() > wait {
            break b;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(board.rows.len(), 4, "four finished submissions: {:?}", board.rows.iter().map(|r| &r.name).collect::<Vec<_>>());

    // Statistics, recomputed from what the cell reported.
    let expected: Vec<Vec<(i64, String, f64, bool)>> = (0..4).map(|k| expected_trials(k, &grid)).collect();
    for (k, id) in subs.iter().enumerate() {
        let row = board.rows.iter().find(|r| r.submission_id == *id).unwrap();
        let all: Vec<_> = expected[k].iter().collect();
        let mine = independent_stats(&all);
        same_stats(
            &Stats {
                trials: row.trials,
                reward_mean: row.reward_mean,
                reward_std: row.reward_std,
                reward_ci_low: row.reward_ci_low,
                reward_ci_high: row.reward_ci_high,
                successes: row.train.successes + row.test.successes,
                success_rate: row.success_rate,
                success_ci_low: row.success_ci_low,
                success_ci_high: row.success_ci_high,
            },
            &mine,
            &format!("submission {k} all"),
        );
        for (split, api) in [("train", &row.train), ("test", &row.test)] {
            let part: Vec<_> = expected[k].iter().filter(|t| t.1 == split).collect();
            same_stats(api, &independent_stats(&part), &format!("submission {k} {split}"));
        }
        // The submission's own page agrees with the leaderboard.
        let owner = [&at, &at, &ct, &bt][k];
        let s: SubmissionStatus = t.api(owner).get(t.url(&format!("/api/v1/submissions/{id}"))).send().await.unwrap().json().await.unwrap();
        same_stats(&s.results.all, &mine, &format!("submission {k} page"));
    }
    let anon_row = board.rows.iter().find(|r| r.submission_id == subs[3]).unwrap();
    assert_eq!(anon_row.trials, 35, "the robot fault does not count; the policy failure does");

    // Ranks: by mean reward; a new rank group only where the exact sign test against the
    // group's first entry gives p < 0.05.
    let mut order: Vec<usize> = (0..4).collect();
    let mean = |k: usize| expected[k].iter().map(|t| t.2).sum::<f64>() / expected[k].len() as f64;
    order.sort_by(|a, b| mean(*b).total_cmp(&mean(*a)));
    assert_eq!(board.rows.iter().map(|r| r.submission_id).collect::<Vec<_>>(), order.iter().map(|k| subs[*k]).collect::<Vec<_>>());
    let (mut leader, mut leader_rank) = (order[0], 1);
    for (i, &k) in order.iter().enumerate() {
        let row = &board.rows[i];
        if i == 0 {
            assert_eq!((row.rank, row.paired_p), (1, None));
            continue;
        }
        let (p, wins, losses) = sign_p(&expected[leader], &expected[k]);
        if p < 0.05 && wins > losses {
            leader = k;
            leader_rank = i as u32 + 1;
            assert_eq!((row.rank, row.paired_p), (leader_rank, None), "row {i}");
        } else {
            assert_eq!(row.rank, leader_rank, "row {i} ties with its group");
            close(row.paired_p, Some(p), "paired p");
        }
    }
    // The data were made so that both kinds of outcome occur: the two 30 g entries tie.
    let (r1, r2) =
        (board.rows.iter().find(|r| r.submission_id == subs[1]).unwrap(), board.rows.iter().find(|r| r.submission_id == subs[2]).unwrap());
    assert_eq!(r1.rank, r2.rank, "indistinguishable entries share a rank");
    assert_eq!(board.rows[0].submission_id, subs[0]);
    assert!(board.rows[1].rank == 2 && board.rows[3].rank == 4, "{:?}", board.rows.iter().map(|r| r.rank).collect::<Vec<_>>());

    // Breakdown by condition: each factor value's statistics, recomputed from the grid.
    let status: SubmissionStatus =
        t.api(&adt).get(t.url(&format!("/api/v1/submissions/{}", subs[0]))).send().await.unwrap().json().await.unwrap();
    let location_of: BTreeMap<i64, String> = status.trials.iter().map(|tr| (tr.position, tr.location.clone())).collect();
    let locations: std::collections::BTreeSet<&String> = location_of.values().collect();
    assert!(locations.len() >= 2);
    for loc in locations {
        let part: Vec<_> = expected[0].iter().filter(|t| &location_of[&t.0] == loc).collect();
        let api = status.breakdown.iter().find(|f| f.factor == "location" && &f.value == loc).expect("every location is broken down");
        same_stats(&api.stats, &independent_stats(&part), &format!("location {loc}"));
    }
    let split = status.breakdown.iter().find(|f| f.factor == "split" && f.value == "test").unwrap();
    assert_eq!(split.stats, status.results.test, "the split rows are the page's train/test rows");
    for factor in ["target", "material"] {
        let n: u32 = status.breakdown.iter().filter(|f| f.factor == factor).map(|f| f.stats.trials).sum();
        assert_eq!(n, 36, "{factor}: every counted trial in exactly one group");
    }
    let (_, page) = b.get_text(&format!("/submissions/{}", subs[0])).await;
    assert!(page.contains("id=\"breakdown\"") && page.contains("data-factor=\"location\""));
    // What a success is stands beside the successes: scooping's 20 g.
    assert!(page.contains("<span id=\"success-rule\">more than 20 g in the target</span>") && page.contains("(&gt; 20 g)"));
    assert_eq!(status.success_threshold_g, 20.0);
    let (_, board_page) = b.get_text("/leaderboard/scooping").await;
    assert!(board_page.contains("A trial is a success with more than 20 g in the target"));
    for p in [&page, &board_page] {
        assert!(p.contains("class=\"breakdown-paired\""), "the paired target and material rows are explained");
    }
    assert!(board_page.contains("id=\"board-breakdown\"") && board_page.contains("id=\"compare-form\""));

    // Two entries compared trial by trial: the same sign test that ranked them.
    let compare = |a: i64, b: i64| {
        let (t, anon) = (&t, &anon);
        async move { anon.get(t.url(&format!("/api/v1/compare?a={a}&b={b}"))).send().await.unwrap() }
    };
    for (ka, kb) in [(1, 2), (0, 3)] {
        let c: portal_protocol::api::Comparison = compare(subs[ka], subs[kb]).await.json().await.unwrap();
        let (p, wins, losses) = sign_p(&expected[ka], &expected[kb]);
        assert_eq!((c.a_wins, c.b_wins), (wins, losses), "{ka} vs {kb}");
        close(Some(c.p_value), Some(p), "comparison p");
        assert_eq!(c.significant, p < 0.05);
        assert_eq!(c.pairs.len(), 36);
        let counted = c.pairs.iter().filter(|p| p.better.as_deref() == Some("a")).count() as u32;
        assert_eq!(counted, wins, "the rows agree with the counts");
    }
    let tied: portal_protocol::api::Comparison = compare(subs[1], subs[2]).await.json().await.unwrap();
    assert!(!tied.significant, "the two 30 g entries share a rank and do not differ");
    assert_eq!(compare(subs[0], subs[0]).await.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(compare(subs[0], cancelled).await.status(), StatusCode::NOT_FOUND, "an entry the caller cannot see");
    let (status, cmp_page) = b.get_text(&format!("/compare?a={}&b={}", subs[0], subs[3])).await;
    assert_eq!(status, StatusCode::OK);
    assert!(
        cmp_page.contains("id=\"verdict\"") && cmp_page.contains("Anonymous") && !cmp_page.contains("Bob"),
        "no identity on the comparison"
    );
    let (status, _) = b.get_text(&format!("/compare?a={}&b={}", subs[0], subs[1])).await;
    assert_eq!(status, StatusCode::OK);
    // One entry named: its page, at the picker of what to compare it with; none: the boards.
    let plain = reqwest::Client::builder().redirect(reqwest::redirect::Policy::none()).build().unwrap();
    for (query, to) in [(format!("a={}", subs[0]), format!("/submissions/{}#compare-form", subs[0])), ("".into(), "/leaderboard".into())] {
        let res = plain.get(t.url(&format!("/compare?{query}"))).send().await.unwrap();
        assert!(res.status().is_redirection(), "{query}");
        assert_eq!(res.headers()["location"], to.as_str());
    }
    let res = anon.get(t.url(&format!("/api/v1/compare?a={}", subs[0]))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(res.text().await.unwrap().contains("name two entries of one board"));
    let (_, cmp_hostile) = b.get_text(&format!("/compare?a={}&b={}", subs[1], subs[0])).await;
    assert!(!cmp_hostile.contains(hostile) && escaped_script(&cmp_hostile));

    // CSV = JSON.
    let res = anon.get(t.url("/api/v1/leaderboard/scooping?format=csv")).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert!(res.headers()["content-type"].to_str().unwrap().starts_with("text/csv"));
    let csv_text = res.text().await.unwrap();
    let csv = parse_csv(&csv_text);
    let header = &csv[0];
    let col = |name: &str| header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    assert_eq!(csv.len(), 5);
    for (line, row) in csv[1..].iter().zip(&board.rows) {
        assert_eq!(line[col("submission_id")], row.submission_id.to_string());
        assert_eq!(line[col("rank")], row.rank.to_string());
        let num = |c: &str| line[col(c)].parse::<f64>().ok();
        close(num("reward_mean"), row.reward_mean, "csv mean");
        close(num("reward_std"), row.reward_std, "csv std");
        close(num("success_ci_low"), row.success_ci_low, "csv ci");
        close(num("reward_ci_low"), row.reward_ci_low, "csv reward ci");
        close(num("test_reward_ci_high"), row.test.reward_ci_high, "csv test reward ci");
        close(num("test_success_rate"), row.test.success_rate, "csv test rate");
        assert_eq!(line[col("trials")], row.trials.to_string());
        assert_eq!(line[col("submitter")], row.submitter.clone().unwrap_or_default());
        let finished = chrono::DateTime::parse_from_rfc3339(&line[col("finished_at")]).expect("ISO 8601 time");
        assert_eq!(finished.timestamp_millis(), row.finished_at, "UTC, to the millisecond");
        assert!(line[col("finished_at")].ends_with('Z'));
    }
    assert!(csv_text.contains("'=HYPERLINK"), "formula cells are defused: {csv_text}");
    assert!(!csv_text.contains(",=HYPERLINK") && !csv_text.contains("\"=HYPERLINK"));

    // The page shows the same numbers, ranks in the same order, and escapes what users wrote.
    let (status, html) = b.get_text("/leaderboard/scooping").await;
    assert_eq!(status, StatusCode::OK);
    let ranks: Vec<String> =
        html.split("class=\"lb-rank\">").skip(1).map(|s| s.chars().take_while(|c| c.is_ascii_digit()).collect()).collect();
    assert_eq!(ranks, board.rows.iter().map(|r| r.rank.to_string()).collect::<Vec<_>>());
    for row in &board.rows {
        let reward = format!("{:.1} ± {:.1} g", row.reward_mean.unwrap(), row.reward_std.unwrap());
        assert!(html.contains(&reward), "page shows {reward}");
        // And the interval it ranks by, under it.
        let ci = format!("95 % CI {:.1}–{:.1} g", row.reward_ci_low.unwrap(), row.reward_ci_high.unwrap());
        assert!(html.contains(&ci), "page shows {ci}");
    }
    assert!(!html.contains(hostile), "raw script");
    assert!(!html.contains("<b>MoCo"), "raw b");
    assert!(escaped_script(&html), "hostile text escaped");
    // The chart plots what ranks (mean reward with its interval) by default, success as a
    // second view; its labels write ranks and ties as the table does.
    // (Twice: laid out for wide screens, and for phones with each label above its line.)
    assert!(html.contains("<svg") && html.matches("class=\"mark-reward\"").count() == 8, "the reward chart is on the page");
    let labels: Vec<String> =
        html.split("text-anchor=\"end\" fill=\"currentColor\">").skip(1).map(|s| s.split(' ').next().unwrap().to_owned()).collect();
    let table: Vec<String> = board.rows.iter().map(|r| format!("{}{}", r.rank, if r.paired_p.is_some() { "=" } else { "" })).collect();
    assert_eq!(labels, table, "chart labels carry the table's ranks");
    assert!(html.contains(&format!("{}<span class=\"tied\"", board.rows.iter().find(|r| r.paired_p.is_some()).unwrap().rank)));
    let (_, success) = b.get_text("/leaderboard/scooping?chart=success").await;
    assert!(
        success.contains("class=\"mark-test\"") && success.contains("class=\"mark-train\"") && !success.contains("class=\"mark-reward\"")
    );
    let (_, svg) = b.get_text("/leaderboard/scooping/chart.svg").await;
    assert!(svg.starts_with("<svg") && !svg.contains(hostile) && escaped_script(&svg));
    let (_, svg) = b.get_text("/leaderboard/scooping/chart.svg?chart=success").await;
    assert!(svg.contains("class=\"mark-test\"") && escaped_script(&svg));

    // Anonymity: Bob's name and address appear nowhere public.
    for view in ["", "?view=best", "?sort=submitter&order=desc"] {
        let json = anon.get(t.url(&format!("/api/v1/leaderboard/scooping{view}"))).send().await.unwrap().text().await.unwrap();
        let csv = anon
            .get(t.url(&format!(
                "/api/v1/leaderboard/scooping{}format=csv",
                if view.is_empty() { "?".to_owned() } else { format!("{view}&") }
            )))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        let (_, page) = b.get_text(&format!("/leaderboard/scooping{view}")).await;
        for text in [&json, &csv, &page] {
            assert!(
                !text.contains("Bob") && !text.contains("bob.hidden") && !text.contains(&format!("\"user_id\":{}", bob.id)),
                "identity leak in {view}"
            );
        }
        assert!(json.contains("\"submitter\":null"));
    }
    let (_, home) = b.get_text("/").await;
    assert!(!home.contains("Bob") && home.contains("Strong policy"), "home shows the top entries");
    assert!(anon_row.submitter.is_none() && !anon_row.baseline);

    // Best per submitter: Alice keeps her best entry only; the anonymous one stands alone.
    let best = leaderboard(&anon, &t, "?view=best").await;
    let ids: Vec<i64> = best.rows.iter().map(|r| r.submission_id).collect();
    assert_eq!(ids, vec![subs[0], subs[2], subs[3]]);
    assert_eq!(best.rows.iter().map(|r| r.rank).collect::<Vec<_>>()[0], 1);

    // Sorting by each column keeps ranks and orders rows.
    let by_name = leaderboard(&anon, &t, "?sort=name&order=asc").await;
    let names: Vec<String> = by_name.rows.iter().map(|r| r.name.to_lowercase()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
    let by_test = leaderboard(&anon, &t, "?sort=test&order=asc").await;
    let rates: Vec<f64> = by_test.rows.iter().map(|r| r.test.success_rate.unwrap()).collect();
    assert!(rates.windows(2).all(|w| w[0] <= w[1]), "{rates:?}");
    for q in ["?sort=reward", "?sort=success", "?sort=train", "?sort=trials", "?sort=date", "?sort=submitter", "?sort=rank&order=desc"] {
        let sorted = leaderboard(&anon, &t, q).await;
        assert_eq!(sorted.rows.len(), 4, "{q}");
        assert_eq!(b.get(&format!("/leaderboard/scooping{q}")).await.status(), StatusCode::OK);
    }
    for bad in ["?sort=password", "?view=secret", "?order=sideways", "?format=xml", "?page=-1", "?limit=x"] {
        let res = anon.get(t.url(&format!("/api/v1/leaderboard/scooping{bad}"))).send().await.unwrap();
        assert_eq!(res.status(), StatusCode::BAD_REQUEST, "{bad}");
    }
    assert_eq!(anon.get(t.url("/api/v1/leaderboard/juggling")).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(b.get("/leaderboard/juggling").await.status(), StatusCode::NOT_FOUND);
    let page = leaderboard(&anon, &t, "?limit=2&offset=1").await;
    assert_eq!(
        page.rows.iter().map(|r| r.submission_id).collect::<Vec<_>>(),
        board.rows[1..3].iter().map(|r| r.submission_id).collect::<Vec<_>>()
    );

    // A finished public entry's page, status and trials are everyone's: the board links them.
    let alice_sub = format!("/api/v1/submissions/{}", subs[0]);
    assert_eq!(t.api(&ct).get(t.url(&alice_sub)).send().await.unwrap().status(), StatusCode::OK);
    let public: SubmissionStatus = anon.get(t.url(&alice_sub)).send().await.unwrap().json().await.unwrap();
    assert_eq!((public.trials.len(), public.visibility), (36, portal_protocol::EntryVisibility::Public));
    assert_eq!(b.get(&format!("/submissions/{}", subs[0])).await.status(), StatusCode::OK);
    assert!(html.contains(&format!("href=\"/submissions/{}\"", subs[0])), "the public board links public entries");
    // The anonymous entry's page names nobody either.
    let (status, mystery) = b.get_text(&format!("/submissions/{}", subs[3])).await;
    assert_eq!(status, StatusCode::OK);
    assert!(!mystery.contains("Bob") && !mystery.contains("bob.hidden") && mystery.contains("Anonymous"), "identity leak on the page");
    // The cancelled submission never reached the board: it stays its owner's.
    assert_eq!(anon.get(t.url(&format!("/api/v1/submissions/{cancelled}"))).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(t.api(&adt).get(t.url(&alice_sub)).send().await.unwrap().status(), StatusCode::OK);
    let alice_browser = t.session_for(&alice).await;
    // The owner's page escapes the description and shows the aggregates.
    let (_, page) = alice_browser.get_text(&format!("/submissions/{}", subs[1])).await;
    assert!(!page.contains("<img src=x") && (page.contains("&lt;img src=x") || page.contains("&#60;img src=x")), "description escaped");
    assert!(!page.contains(hostile));
    t.stop().await;
}

/// askama escapes `<` as `&#60;`; other escapers write `&lt;`.
fn escaped_script(text: &str) -> bool {
    text.contains("&lt;script&gt;") || text.contains("&#60;script&#62;")
}

async fn read_event(events: &mut (impl futures::Stream<Item = reqwest::Result<bytes::Bytes>> + Unpin)) -> SubmissionStatus {
    let mut buf = String::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            if let Some(data) = block.lines().find_map(|l| l.strip_prefix("data:")) {
                assert!(block.contains("event: status"), "{block}");
                return serde_json::from_str(data.trim()).unwrap();
            }
            continue;
        }
        let left = deadline.saturating_duration_since(Instant::now());
        let chunk =
            tokio::time::timeout(left, events.next()).await.expect("an event within a minute").expect("the stream stays open").unwrap();
        buf.push_str(std::str::from_utf8(&chunk).unwrap());
    }
}

#[tokio::test]
async fn baselines_are_submitted_once_and_run_on_the_simulated_cells() {
    let mut t = TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.baselines = true;
    })
    .await;
    let mut baselines = BTreeMap::new();
    for task in ["scooping", "pouring"] {
        let subs = t.store().baselines(task, &portal_protocol::CellClass::sim_default()).await.unwrap();
        assert_eq!(subs.iter().map(|s| s.baseline.clone().unwrap()).collect::<Vec<_>>(), ["expert", "zero", "random"], "{task}");
        baselines.insert(task, subs);
    }
    // Anyone may watch a baseline: its page, JSON and videos are public.
    let anon = reqwest::Client::new();
    let b = t.browser();
    let expert = &baselines["scooping"][0];
    let deadline = Instant::now() + Duration::from_secs(120);
    let video_url = loop {
        assert!(Instant::now() < deadline, "no baseline trial with a video within two minutes");
        let res = anon.get(t.url(&format!("/api/v1/submissions/{}", expert.id))).send().await.unwrap();
        assert_eq!(res.status(), StatusCode::OK);
        let s: SubmissionStatus = res.json().await.unwrap();
        if let Some(tr) = s.trials.iter().find(|tr| tr.video_url.is_some()) {
            assert_eq!(tr.state, "finished");
            assert!(tr.reward_g.is_some() && tr.inference_ms.is_none(), "built-in policies run no inference: {tr:?}");
            break tr.video_url.clone().unwrap();
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    let res = anon.get(t.url(&video_url)).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()["content-type"], "video/mp4");
    // The expert's trial with the held-out object (grid position 1) is recorded and counted
    // like any other: held-out conditions are refused only outside evaluation trials.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let s: SubmissionStatus =
            anon.get(t.url(&format!("/api/v1/submissions/{}", expert.id))).send().await.unwrap().json().await.unwrap();
        let held_out = &s.trials[1];
        assert_ne!(held_out.state, "robot_fault", "{held_out:?}");
        if held_out.state == "finished" {
            assert_eq!(held_out.attempts, 1, "its recording was accepted the first time: {held_out:?}");
            // Its reward counts, but its video would demonstrate the held-out object: admins only.
            assert!(held_out.reward_g.is_some() && held_out.video_url.is_none(), "{held_out:?}");
            let admin = t.create_user("video-admin@example.org", Role::Admin).await;
            let s: SubmissionStatus = t
                .api(&t.token_for(&admin).await)
                .get(t.url(&format!("/api/v1/submissions/{}", expert.id)))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            assert!(s.trials[1].video_url.is_some(), "an admin sees it: {:?}", s.trials[1]);
            break;
        }
        assert!(Instant::now() < deadline, "the held-out-object trial never finished: {held_out:?}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    let rollouts =
        t.store().episodes(portal_store::EpisodeFilter { task: Some("scooping".into()), limit: 100, ..Default::default() }).await.unwrap();
    assert!(
        rollouts.iter().all(|e| e.source.as_str() == "policy"),
        "evaluation rollouts, the expert's too, are catalogued as policy episodes"
    );
    let (status, page) = b.get_text(&format!("/submissions/{}", expert.id)).await;
    assert_eq!(status, StatusCode::OK);
    assert!(page.contains("Portal baseline") && !page.contains("Cancel submission"));
    // The system account cannot sign in.
    let user = t.store().user(expert.user_id).await.unwrap().unwrap();
    assert!(user.disabled);

    // A restart does not submit them again, nor does a second server on the same database,
    // and the database itself refuses a second copy of a baseline.
    t.stop_server().await;
    t.start_again().await;
    let db = t.config.storage.database.clone();
    let second = TestServer::start_with(|c| {
        c.sim_cells = 2;
        c.baselines = true;
        c.storage.database = db;
    })
    .await;
    for task in ["scooping", "pouring"] {
        assert_eq!(t.store().baselines(task, &portal_protocol::CellClass::sim_default()).await.unwrap().len(), 3);
    }
    let mut again = baselines["scooping"][0].clone();
    again.id = 0;
    let copy = portal_store::NewSubmission {
        cell_class: portal_protocol::CellClass::sim_default(),
        user_id: again.user_id,
        task: again.task,
        name: again.name,
        method: again.method,
        representation: again.representation,
        description: again.description,
        paper_url: again.paper_url,
        code_url: again.code_url,
        anonymous: false,
        visibility: portal_protocol::EntryVisibility::Public,
        baseline: again.baseline,
        package_key: None,
        package_sha256: String::new(),
        package_bytes: 0,
        manifest: "{}".into(),
        inference_ms: None,
        rerun_of: None,
        max_sessions: None,
        secret: None,
        paused: None,
    };
    assert!(t.store().create_submission(copy, None, 0).await.is_err(), "a second expert baseline for scooping");
    second.stop().await;
    t.stop().await;
}

#[tokio::test]
async fn private_entries_rank_on_their_owners_board_only_and_withdrawn_ones_leave_every_board() {
    let t = TestServer::start_with(|c| {
        quick(c);
        c.trial_lease_ms = 20_000;
    })
    .await;
    let alice = t.create_user("alice@example.org", Role::Researcher).await;
    let carol = t.create_user("carol@example.org", Role::Researcher).await;
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let (at, ct, adt) = (t.token_for(&alice).await, t.token_for(&carol).await, t.token_for(&admin).await);
    let public = submit(&t, &at, &[("name", "Public entry")]).await;
    let secret = submit(&t, &ct, &[("name", "Secret entry"), ("visibility", "private")]).await;
    let res = t
        .api(&ct)
        .post(t.url("/api/v1/submissions"))
        .multipart(
            Form::new()
                .text("task", "scooping")
                .text("name", "x")
                .text("visibility", "friends")
                .part("package", Part::bytes(valid_package(portal_protocol::Task::Scooping)).file_name("p.tar")),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(res.text().await.unwrap().contains("visibility"), "an unknown visibility is named");

    // The private entry scores far better than the public one.
    let mut which = HashMap::new();
    for (k, id) in [(0, secret), (1, public)] {
        for tr in t.store().trials(id).await.unwrap() {
            which.insert(tr.id, (k, tr.position));
        }
    }
    let (_, token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &token, "scooping").await;
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut done = 0;
    while done < 72 {
        assert!(Instant::now() < deadline, "{done} trials done");
        if let Some(leased) = cell.next_trial(Duration::from_secs(1)).await {
            let (k, pos) = which[&leased.trial_id];
            cell.report(&leased, outcome(k, pos)).await;
            done += 1;
        }
    }
    let board_of = |token: Option<String>| {
        let (t, c) = (&t, reqwest::Client::new());
        async move {
            let mut req = c.get(t.url("/api/v1/leaderboard/scooping"));
            if let Some(token) = token {
                req = req.bearer_auth(token);
            }
            let res = req.send().await.unwrap();
            let cache = res.headers()["cache-control"].to_str().unwrap().to_owned();
            (res.json::<Leaderboard>().await.unwrap(), cache)
        }
    };
    let ids = |b: &Leaderboard| b.rows.iter().map(|r| r.submission_id).collect::<Vec<_>>();
    let deadline = Instant::now() + Duration::from_secs(20);
    let (carols, cache) = loop {
        let (b, cache) = board_of(Some(ct.clone())).await;
        if b.rows.len() == 2 || Instant::now() > deadline {
            break (b, cache);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    // Carol's board ranks her private entry among the public ones, for her eyes only.
    assert_eq!(ids(&carols), vec![secret, public]);
    assert!(carols.personal && cache.contains("private") && cache.contains("no-store"), "{cache}");
    assert_eq!(carols.rows[0].visibility, portal_protocol::EntryVisibility::Private);
    // Everyone else sees the public board: the public entry first, its rank untouched by the
    // better private one.
    for (who, token) in [("anonymous", None), ("alice", Some(at.clone()))] {
        let (b, cache) = board_of(token).await;
        assert_eq!(ids(&b), vec![public], "{who}");
        assert!(!b.personal && cache.starts_with("public"), "{who}: {cache}");
        assert_eq!((b.rows[0].rank, b.rows[0].paired_p), (1, None), "{who}");
    }
    let (admins, _) = board_of(Some(adt.clone())).await;
    assert_eq!(ids(&admins), vec![secret, public], "admins see every entry");
    // Anonymous visitors share one rendering of the page (`page_cache.rs`), each with their own
    // CSRF token in it, which their forms can use; a browser revisiting gets 304.
    let (ann, bob) = (t.browser(), t.browser());
    let first = ann.get("/leaderboard/scooping").await;
    let etag = first.headers()["etag"].to_str().unwrap().to_owned();
    assert_eq!(first.headers()["cache-control"], "private, no-cache");
    let page = first.text().await.unwrap();
    assert!(!page.contains("Secret entry") && page.contains("Public entry"));
    let (_, bobs) = bob.get_text("/leaderboard/scooping").await;
    let (ann_csrf, bob_csrf) = (extract_meta_csrf(&page).unwrap(), extract_meta_csrf(&bobs).unwrap());
    assert_ne!(ann_csrf, bob_csrf);
    assert_eq!(page.replace(&ann_csrf, "T"), bobs.replace(&bob_csrf, "T"), "the same page but for the token");
    let res = bob.post_form("/login", &[("_csrf", &bob_csrf), ("email", "bob@example.org"), ("password", "not it at all")]).await;
    assert_ne!(res.status(), StatusCode::FORBIDDEN, "the cached page's token is bob's own");
    let revisit = ann.http.get(t.url("/leaderboard/scooping")).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(revisit.status(), StatusCode::NOT_MODIFIED);
    let other = bob.http.get(t.url("/leaderboard/scooping")).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(other.status(), StatusCode::OK, "an ETag is per visitor");
    let (_, page) = t.session_for(&carol).await.get_text("/leaderboard/scooping").await;
    assert!(page.contains("Secret entry") && page.contains("badge-private") && page.contains("id=\"personal-board\""));
    // The private entry's page and trials stay with Carol and admins.
    let secret_url = t.url(&format!("/api/v1/submissions/{secret}"));
    assert_eq!(reqwest::get(&secret_url).await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(t.api(&at).get(&secret_url).send().await.unwrap().status(), StatusCode::NOT_FOUND);
    assert_eq!(t.api(&ct).get(&secret_url).send().await.unwrap().status(), StatusCode::OK);
    assert_eq!(t.api(&adt).get(&secret_url).send().await.unwrap().status(), StatusCode::OK);
    let res = t.api(&ct).post(t.url(&format!("/api/v1/submissions/{secret}/withdraw"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::CONFLICT, "a private entry is on no public board to leave");

    // Alice withdraws hers from her browser: the public board empties, admins see it as withdrawn.
    let alice_browser = t.session_for(&alice).await;
    let (_, page) = alice_browser.get_text(&format!("/submissions/{public}")).await;
    assert!(page.contains("id=\"withdraw-form\""), "the owner is offered Withdraw");
    let from = format!("/submissions/{public}");
    let res = alice_browser.submit(&from, &format!("/submissions/{public}/withdraw"), &[]).await;
    assert!(res.status().is_redirection(), "{}", res.status());
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let (b, _) = board_of(None).await;
        if b.rows.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "the withdrawn entry stayed: {:?}", ids(&b));
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let after = ann.http.get(t.url("/leaderboard/scooping")).header("if-none-match", &etag).send().await.unwrap();
    assert_eq!(after.status(), StatusCode::OK, "a new board version is a new page");
    assert!(!after.text().await.unwrap().contains("Public entry"));
    let (carols, _) = board_of(Some(ct.clone())).await;
    assert_eq!(ids(&carols), vec![secret]);
    let (admins, _) = board_of(Some(adt.clone())).await;
    assert_eq!((ids(&admins), admins.withdrawn.iter().map(|r| r.submission_id).collect::<Vec<_>>()), (vec![secret], vec![public]));
    let (_, page) = t.session_for(&admin).await.get_text("/leaderboard/scooping").await;
    assert!(page.contains("id=\"withdrawn\"") && page.contains("Public entry"));
    let (_, page) = alice_browser.get_text(&format!("/submissions/{public}")).await;
    assert!(page.contains("withdrawn from the leaderboard") && !page.contains("id=\"withdraw-form\""));
    t.stop().await;
}

/// Inserts finished scooping submissions `from..to` of `user_id` (finished at `1000 + i`),
/// each with every grid position's trial; submission `i` scores about `i` grams.
async fn finished_entries(t: &TestServer, user_id: i64, from: i64, to: i64, extra: &str) {
    t.execute_sql(&format!(
        "INSERT INTO submissions (user_id, task, name, method, representation, description, paper_url, code_url, anonymous, \
           state, package_sha256, package_bytes, manifest, created_at, started_at, finished_at{}) \
         WITH RECURSIVE n(i) AS (SELECT {from} UNION ALL SELECT i + 1 FROM n WHERE i < {}) \
         SELECT {user_id}, 'scooping', 'Entry ' || i, 'BC', '', '', '', '', FALSE, 'finished', '', 0, '{{}}', i, i, 1000 + i{} FROM n",
        if extra.is_empty() { "" } else { ", visibility" },
        to - 1,
        if extra.is_empty() { String::new() } else { format!(", '{extra}'") },
    ))
    .await;
    t.execute_sql(&format!(
        "INSERT INTO trials (submission_id, condition_id, position, state, attempts, reward_g, success, duration_ms, started_at, finished_at) \
         SELECT s.id, c.id, c.position, 'finished', 1, CAST(SUBSTR(s.name, 7) AS INTEGER) + (c.position % 5) * 0.5, \
           CASE WHEN CAST(SUBSTR(s.name, 7) AS INTEGER) > 7 THEN TRUE ELSE FALSE END, 1000, 0, 0 \
         FROM submissions s JOIN trial_conditions c ON c.task = s.task \
         WHERE s.finished_at >= {} AND s.finished_at < {} AND NOT EXISTS (SELECT 1 FROM trials x WHERE x.submission_id = s.id)",
        1000 + from,
        1000 + to
    ))
    .await;
}

#[tokio::test]
async fn a_board_after_new_results_is_updated_from_the_previous_one_and_equals_a_full_rebuild() {
    use portal::results::{Board, Leaderboards};
    let t = TestServer::start().await;
    let (alice, bob) =
        (t.create_user("alice@example.org", Role::Researcher).await, t.create_user("bob@example.org", Role::Researcher).await);
    let sim = portal_protocol::CellClass::sim_default();
    let rows = |b: &Board| {
        let json = |v: &[portal::results::Entry]| serde_json::to_value(v.iter().map(|e| &e.row).collect::<Vec<_>>()).unwrap();
        (json(&b.all), json(&b.best), json(b.for_viewer(Some(&bob)).entries(portal::results::View::All)))
    };
    let full = || async { Leaderboards::default().get(t.store(), "scooping", &sim).await.unwrap() };
    let cache = Leaderboards::default();
    let next = || async {
        // The version is re-checked at most once a second.
        tokio::time::sleep(Duration::from_millis(1100)).await;
        cache.get(t.store(), "scooping", &sim).await.unwrap()
    };

    finished_entries(&t, alice.id, 1, 7, "").await;
    let first = cache.get(t.store(), "scooping", &sim).await.unwrap();
    assert!(!first.incremental);
    assert_eq!(first.all.len(), 6);

    // Three more finish, one better than all, one of them private: read in part.
    finished_entries(&t, bob.id, 7, 9, "").await;
    finished_entries(&t, bob.id, 9, 10, "private").await;
    let second = next().await;
    assert!(second.incremental, "only new results: the board is updated, not read whole");
    assert_eq!(second.all.len(), 8);
    assert_eq!(second.all[0].row.name, "Entry 8");
    assert_eq!(rows(&second), rows(&*full().await));

    // One goes back to the queue (a re-run trial): read whole, and it leaves the board.
    t.execute_sql("UPDATE submissions SET state = 'running' WHERE name = 'Entry 3'").await;
    let third = next().await;
    assert!(!third.incremental && third.all.iter().all(|e| e.row.name != "Entry 3"));
    // It finishes again, later: updated, back on the board.
    t.execute_sql("UPDATE submissions SET state = 'finished', finished_at = 5000 WHERE name = 'Entry 3'").await;
    let fourth = next().await;
    assert!(fourth.incremental);
    assert_eq!(rows(&fourth), rows(&*full().await));
    assert_eq!(fourth.all.len(), 8);

    // A withdrawal is read whole.
    t.execute_sql("UPDATE submissions SET withdrawn_at = 6000 WHERE name = 'Entry 8'").await;
    let fifth = next().await;
    assert!(!fifth.incremental && fifth.withdrawn.len() == 1);
    assert_eq!(rows(&fifth), rows(&*full().await));
    t.stop().await;
}
