//! The scheduler's lease round against the number of active submissions: one
//! `lease_trials` call (the round the scheduler runs when cells are idle) for 1 and for 10
//! idle robots, with 100, 1,000 and 10,000 active submissions of 36 queued trials each, from
//! one user per ten submissions. Baselines in the same run: the same round at the smallest
//! queue (how the cost grows), and one small write transaction of the same backend (an
//! admin's audited priority change: begin, update, insert, commit), the floor of anything
//! that writes.
//!
//! `cargo bench -p portal --bench lease_round` (the sizes as arguments, default
//! `100 1000 10000`); SQLite by default, `PORTAL_TEST_DATABASE_URL` for PostgreSQL;
//! `PORTAL_BENCH_PER_USER` submissions per user (default 10). Each
//! leased trial is finished (untimed) before the next round, so every round finds its robots
//! idle; the rounds start after a day's usage is on record (`USAGE` trials started in the
//! fair-share window), as a busy portal has it.

mod common;
use common::{database, queued_submission};

use std::time::Instant;

use portal_store::{LeaseRequest, LeaseTerms, NewUser, Store, TrialOutcome};

const ROUNDS: usize = 100;
/// Trials started in the usage window before the rounds: a day of a busy rack.
const USAGE: usize = 1_000;

fn terms() -> LeaseTerms {
    LeaseTerms { now: portal_store::now_millis(), lease_ms: 60_000, usage_window_ms: 86_400_000 }
}

fn finished() -> TrialOutcome {
    TrialOutcome::Finished { reward_g: Some(1.0), success: Some(false), duration_ms: 1, inference_ms: None, episode_id: None, stop: None }
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Times `ROUNDS` rounds of `robots` idle robots; per-round milliseconds (median, p99).
async fn rounds(store: &dyn Store, robots: &[portal_store::Robot]) -> (f64, f64) {
    let mut times = Vec::with_capacity(ROUNDS);
    for round in 0..ROUNDS {
        let requests: Vec<LeaseRequest> = robots.iter().map(|r| request(r, format!("l{round}-{}", r.id))).collect();
        let started = Instant::now();
        let leased = store.lease_trials(&requests, terms()).await.unwrap();
        times.push(started.elapsed().as_secs_f64() * 1e3);
        assert_eq!(leased.len(), robots.len(), "every idle robot gets a trial");
        for (robot, trial) in leased {
            let lease = trial.lease_id.clone().unwrap_or_default();
            store.finish_trial(robot, trial.id, &lease, finished(), None, 3, portal_store::now_millis()).await.unwrap();
        }
    }
    (quantile(&mut times, 0.5), quantile(&mut times, 0.99))
}

#[tokio::main]
async fn main() {
    let mut sizes: Vec<usize> = std::env::args().skip(1).filter(|a| a != "--bench").filter_map(|a| a.parse().ok()).collect();
    if sizes.is_empty() {
        sizes = vec![100, 1_000, 10_000];
    }
    sizes.sort_unstable();
    let dir = tempfile::tempdir().unwrap();
    let store = portal_store::open(&database(dir.path(), "lease_round").await).await.unwrap();
    let class = portal_protocol::CellClass::sim_default();
    store.ensure_board("scooping", &class).await.unwrap();
    let grid = portal::evaluation::grid::conditions(portal_protocol::Task::Scooping);
    store.ensure_trial_grid("scooping", &grid).await.unwrap();
    let robots: Vec<portal_store::Robot> =
        common::register_cells(store.as_ref(), "cell", 10, "panda", "scooping").await.into_iter().map(|(r, _)| r).collect();
    let per_user: usize = std::env::var("PORTAL_BENCH_PER_USER").ok().and_then(|v| v.parse().ok()).unwrap_or(10).max(1);
    let mut users = Vec::new();
    let mut queued = 0;
    let mut usage_done = false;
    println!("backend: {}", store.backend());
    println!("| active submissions | users | round, 1 robot: median | p99 | round, 10 robots: median | p99 | per leased trial (10) |");
    println!("|---|---|---|---|---|---|---|");
    let mut smallest: Option<(f64, f64)> = None;
    for &n in &sizes {
        let seeding = Instant::now();
        let mut creates = Vec::new();
        while queued < n {
            if users.len() * per_user <= queued {
                let k = users.len();
                let new = NewUser {
                    email: format!("user{k}@example.org"),
                    display_name: format!("user {k}"),
                    password_hash: "$argon2id$v=19$m=19456,t=2,p=1$bm90YXNhbHQ$bm90YWhhc2g".into(),
                    role: portal_protocol::Role::Researcher,
                };
                users.push(store.create_user(new, None).await.unwrap());
            }
            let user = &users[queued / per_user];
            let started = Instant::now();
            store.create_submission(queued_submission(user.id, "scooping", queued), None, portal_store::now_millis()).await.unwrap();
            creates.push(started.elapsed().as_secs_f64() * 1e3);
            queued += 1;
        }
        if !usage_done {
            // A day's usage on record, spread over the users by the order itself.
            let mut left = USAGE;
            while left > 0 {
                let (robot, trial) =
                    store.lease_trials(&[request(&robots[0], format!("usage-{left}"))], terms()).await.unwrap().pop().unwrap();
                let lease = trial.lease_id.clone().unwrap_or_default();
                store.finish_trial(robot, trial.id, &lease, finished(), None, 3, portal_store::now_millis()).await.unwrap();
                left -= 1;
            }
            usage_done = true;
        }
        let create_ms = if creates.is_empty() { f64::NAN } else { quantile(&mut creates, 0.5) };
        eprintln!(
            "{n} active submissions seeded in {:.1} s (a submission queued in {create_ms:.2} ms, median)",
            seeding.elapsed().as_secs_f64()
        );
        let one = rounds(store.as_ref(), &robots[..1]).await;
        let ten = rounds(store.as_ref(), &robots).await;
        println!(
            "| {n} | {} | {:.2} ms | {:.2} ms | {:.2} ms | {:.2} ms | {:.2} ms |",
            users.len(),
            one.0,
            one.1,
            ten.0,
            ten.1,
            ten.0 / 10.0
        );
        smallest.get_or_insert(one);
        let (base, _) = smallest.expect("set");
        eprintln!("  1-robot round against the smallest queue's: {:.2}×", one.0 / base);
    }
    // The floor: one small write transaction.
    let trial = store.trials(queued as i64).await.unwrap().into_iter().find(|t| t.state == portal_protocol::TrialState::Queued);
    if let Some(t) = trial {
        let mut times = Vec::new();
        for _ in 0..ROUNDS {
            let started = Instant::now();
            store.set_submission_priority(t.submission_id, 0, portal_store::AuditActor::CLI).await.unwrap();
            times.push(started.elapsed().as_secs_f64() * 1e3);
        }
        println!("baseline, one small write transaction (a submission's priority set): median {:.2} ms", quantile(&mut times, 0.5));
    }
}

/// An idle scooping robot's request, under `lease_id`.
fn request(r: &portal_store::Robot, lease_id: String) -> LeaseRequest {
    LeaseRequest { robot_id: r.id, cell_class: r.cell_class.clone(), tasks: vec![portal_protocol::Task::Scooping], lease_id }
}
