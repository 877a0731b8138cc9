//! Conversions from store rows to page view models and API wire types.

use portal_protocol::api::{AdminUser, Me, TokenInfo};
use portal_recording::metadata as keys;
use portal_store::{ApiToken, AuditEntry, User, now_millis};
use portal_web::fmt_time;
use portal_web::pages::{AuditRow, TokenRow, UserRow};
use portal_web::{MISSING, missing};

pub fn token_status(t: &ApiToken, now: i64) -> &'static str {
    if t.revoked_at.is_some() {
        "revoked"
    } else if !t.is_live(now) {
        "expired"
    } else {
        "active"
    }
}

pub fn token_row(t: &ApiToken) -> TokenRow {
    TokenRow {
        id: t.id,
        name: t.name.clone(),
        prefix: t.prefix.clone(),
        created: fmt_time(t.created_at),
        last_used: t.last_used_at.map(fmt_time).unwrap_or_else(|| "never".into()),
        expires: t.expires_at.map(fmt_time).unwrap_or_else(|| "never".into()),
        status: token_status(t, now_millis()),
        active: t.revoked_at.is_none() && t.is_live(now_millis()),
    }
}

pub fn token_info(t: &ApiToken) -> TokenInfo {
    TokenInfo {
        id: t.id,
        name: t.name.clone(),
        prefix: t.prefix.clone(),
        created_at: t.created_at,
        expires_at: t.expires_at,
        last_used_at: t.last_used_at,
        revoked_at: t.revoked_at,
        status: token_status(t, now_millis()).into(),
    }
}

pub fn me(u: &User, quota: Option<portal_protocol::api::QuotaStatus>) -> Me {
    Me { id: u.id, email: u.email.clone(), display_name: u.display_name.clone(), role: u.role, quota }
}

/// The submit page's line about the limits, e.g. "7 of 10 submissions left today; 1 of 3 queued or running".
pub fn quota_line(q: &portal_protocol::api::QuotaStatus) -> String {
    let mut line =
        format!("{} of {} submissions left today; {} of {} queued or running", q.remaining_today, q.per_day, q.active, q.concurrent);
    line.push_str(&next_possible(q));
    line
}

/// "; the next one is possible at 2026-12-24 14:00:00.000 UTC" when none is left today.
fn next_possible(q: &portal_protocol::api::QuotaStatus) -> String {
    q.next_at
        .as_deref()
        .map(|n| format!("; the next one is possible at {} UTC", n.replace('T', " ").trim_end_matches('Z')))
        .unwrap_or_default()
}

/// Why the limits refuse a submission now, if they do: the refusal the upload would get.
pub fn quota_block(q: &portal_protocol::api::QuotaStatus) -> Option<String> {
    use portal_store::StoreError;
    if q.remaining_today <= 0 {
        Some(format!("Submitting is off: {}{}.", StoreError::DailyQuota { used: q.used_today, limit: q.per_day }, next_possible(q)))
    } else if q.active >= q.concurrent {
        Some(format!("Submitting is off: {}.", StoreError::ConcurrentQuota { active: q.active, limit: q.concurrent }))
    } else {
        None
    }
}

pub fn admin_user(u: &User) -> AdminUser {
    AdminUser {
        id: u.id,
        email: u.email.clone(),
        display_name: u.display_name.clone(),
        role: u.role,
        disabled: u.disabled,
        created_at: u.created_at,
    }
}

/// A row of the admins' user list; `reviewers` is every (operator, reviewer) pair, `users`
/// everyone (to name them).
pub fn user_row(u: &User, viewer_id: i64, users: &[User], reviewers: &[(i64, i64)]) -> UserRow {
    let email = |id: i64| users.iter().find(|x| x.id == id).map(|x| x.email.as_str());
    let records_takes = u.role >= portal_protocol::Role::Operator;
    UserRow {
        id: u.id,
        email: u.email.clone(),
        display_name: u.display_name.clone(),
        role: u.role.to_string(),
        disabled: u.disabled,
        created: fmt_time(u.created_at),
        is_self: u.id == viewer_id,
        records_takes,
        reviewers: if records_takes {
            reviewers.iter().filter(|(o, _)| *o == u.id).filter_map(|(_, r)| email(*r)).collect::<Vec<_>>().join(", ")
        } else {
            String::new()
        },
    }
}

pub fn audit_row(e: &AuditEntry) -> AuditRow {
    AuditRow {
        when: fmt_time(e.created_at),
        actor: e.actor_email.clone().unwrap_or_else(|| "command line".into()),
        action: e.action.clone(),
        target: e.target.clone(),
        detail: e.detail.clone(),
    }
}

pub fn robot_row(r: &portal_store::Robot, now: i64, stale_after_ms: i64) -> portal_web::pages::RobotRow {
    portal_web::pages::RobotRow {
        id: r.id,
        name: r.name.clone(),
        robot_type: r.robot_type.clone(),
        kind: if r.sim { "sim" } else { "real" },
        sim: r.sim,
        tasks: r.task_list().iter().map(|t| t.as_str()).collect::<Vec<_>>().join(", "),
        status: r.status(now, stale_after_ms).as_str(),
        quarantined: r.status(now, stale_after_ms) == portal_protocol::api::RobotStatus::Quarantined,
        mode: r.mode.as_str(),
        teleop: r.mode == portal_store::RobotMode::Teleop,
        modes: portal_store::RobotMode::ALL.iter().map(|m| (m.as_str(), *m == r.mode)).collect(),
        last_seen: r.last_seen_at.map(fmt_time).unwrap_or_else(|| "never".into()),
        cameras: if r.cameras.is_empty() { missing() } else { r.camera_list().join(", ") },
        token_prefix: r.token_prefix.clone(),
        agent: if r.agent.is_empty() { missing() } else { r.agent.clone() },
    }
}

pub fn robot_info(r: &portal_store::Robot, now: i64, stale_after_ms: i64) -> portal_protocol::api::RobotInfo {
    portal_protocol::api::RobotInfo {
        id: r.id,
        name: r.name.clone(),
        robot_type: r.robot_type.clone(),
        tasks: r.task_list().iter().map(|t| t.to_string()).collect(),
        kind: if r.sim { "sim" } else { "real" }.into(),
        cell_class: r.cell_class.clone(),
        status: r.status(now, stale_after_ms),
        mode: r.mode,
        last_seen_at: r.last_seen_at,
    }
}

pub fn event_row(e: &portal_store::RobotEvent) -> portal_web::pages::EventRow {
    portal_web::pages::EventRow { when: fmt_time(e.created_at), kind: e.kind.clone(), detail: e.detail.clone() }
}

pub fn episode_row(e: &portal_store::Episode) -> portal_web::pages::EpisodeRow {
    portal_web::pages::EpisodeRow {
        id: e.id.clone(),
        when: fmt_time(e.created_at),
        source: e.source.to_string(),
        actor: e.actor.clone(),
        conditions: format!(
            "{} · {} · {} · seed {}",
            e.target,
            e.material,
            e.location,
            e.seed.map(|s| s.to_string()).unwrap_or_else(missing)
        ),
        reward: e.reward_g.map(|g| format!("{g:.1} g")).unwrap_or_else(missing),
        success: match e.success {
            Some(true) => "yes",
            Some(false) => "no",
            None => MISSING,
        },
        duration: format!("{:.1} s", e.duration_ms as f64 / 1000.0),
        size: format!("{:.1} KiB", e.bytes as f64 / 1024.0),
        qa: if e.qa_status == portal_protocol::QaStatus::Passed { "passed".into() } else { format!("failed: {}", e.qa_detail) },
        submission: None,
    }
}

/// A teleoperated take as `/teleop/episodes` lists it; latency and dropped frames come from
/// the recording's metadata, as written on the worker.
pub fn teleop_episode_row(e: &portal_store::Episode, robot: String, operator: String) -> portal_web::pages::TeleopEpisodeRow {
    let meta = crate::episodes::metadata(e);
    let m = |k: &str| meta.get(k).filter(|v| !v.is_empty()).map(str::to_owned);
    let ms = |k: &str| m(k).and_then(|v| v.parse::<f64>().ok()).map(|v| format!("{v:.1}"));
    let latency = match (ms(keys::RTT_P50_MS), ms(keys::RTT_P95_MS), ms(keys::RTT_P99_MS)) {
        (Some(a), Some(b), Some(c)) => format!("{a} / {b} / {c} ms"),
        _ => missing(),
    };
    let row = episode_row(e);
    portal_web::pages::TeleopEpisodeRow {
        id: e.id.clone(),
        when: row.when,
        robot,
        operator,
        conditions: format!("{} · {} · {} · {}", e.task, e.target, e.material, e.location),
        outcome: m(keys::OUTCOME).unwrap_or_else(|| "saved".into()),
        success: row.success.into(),
        reward: row.reward,
        duration: row.duration,
        latency,
        dropped_frames: match (m(keys::FRAMES_DROPPED), m(keys::FRAMES_DELIVERED)) {
            (Some(d), Some(t)) => format!("{d} of {}", t.parse::<u64>().unwrap_or(0) + d.parse::<u64>().unwrap_or(0)),
            _ => missing(),
        },
        qa_status: e.qa_status.to_string(),
        qa_detail: e.qa_detail.clone(),
        review: e.review.as_str(),
        review_label: e.review.label(),
        review_detail: e.review_detail.clone(),
        notes: e.notes.clone(),
        has_video: e.video_key.is_some(),
        size: row.size,
    }
}

/// Where a submission stands in its queue, as its page says it (and `static/js/submission.js`
/// the same way): the trials ahead, and the start estimate in UTC or why there is none.
pub fn queue_line(position: Option<i64>, estimated_start: Option<i64>, note: Option<&str>) -> String {
    match (position, estimated_start, note) {
        (Some(q), Some(at), _) => format!("{q} trials ahead; next start about {}", fmt_time(at)),
        (Some(q), None, Some(note)) => format!("{q} trials ahead; {note}"),
        (Some(q), None, None) => format!("{q} trials ahead"),
        (None, ..) => missing(),
    }
}

/// A submission's page: its status as the API gives it, what the viewer may do with it, the
/// entries it compares with, and the submitter's display name (when it is shown by name).
pub fn submission_page(
    layout: portal_web::Layout,
    sub: portal_store::Submission,
    status: portal_protocol::api::SubmissionStatus,
    viewer: Option<&User>,
    compare_with: Vec<(i64, String)>,
    submitter: Option<String>,
) -> portal_web::pages::SubmissionPage {
    let opt = |v: Option<f64>, unit: &str| v.map(|v| format!("{v:.1} {unit}")).unwrap_or_else(missing);
    let may_cancel = viewer.is_some_and(|u| u.id == sub.user_id || u.role == portal_protocol::Role::Admin);
    let visibility = match (sub.visibility, sub.withdrawn_at) {
        (_, Some(at)) => format!("withdrawn from the leaderboard {} (visible to its owner and admins only)", portal_web::fmt_time(at)),
        (portal_protocol::EntryVisibility::Private, None) => "private: ranked on a board only its owner and admins see".into(),
        (portal_protocol::EntryVisibility::Public, None) if sub.baseline.is_some() => "public (built-in baseline)".into(),
        (portal_protocol::EntryVisibility::Public, None) => "public: on the leaderboard with its trials and videos once finished".into(),
    };
    let may_withdraw = may_cancel && sub.baseline.is_none() && sub.is_public_entry();
    let shown_as = if let Some(b) = &sub.baseline {
        format!("{} (built-in {b} baseline)", crate::visibility::BASELINE_SUBMITTER)
    } else if sub.anonymous {
        "Anonymous".into()
    } else if viewer.is_some_and(|u| u.id == sub.user_id) {
        "you (by your display name)".into()
    } else {
        submitter.unwrap_or_default()
    };
    let r = &status.results;
    let offline = match (&status.offline, sub.baseline.is_some()) {
        (None, false) if crate::evaluation::remote::manifest_of(&sub).is_some() => {
            "not measured for a remote policy: it would send the private held-out demonstrations to the policy's owner".into()
        }
        (Some(o), _) => format!(
            "{:.4} rad² mean squared joint-action error on the private set {} ({} held-out expert demonstrations, {} policy queries)",
            o.mse, o.offline_metric_set, o.episodes, o.queries
        ),
        (None, true) => "not applicable to built-in policies".into(),
        (None, false) => "not measured yet: the task's validation set is still being recorded, or the measurement is under way".into(),
    };
    portal_web::pages::SubmissionPage {
        layout,
        success_threshold_g: sub.task.parse().map_or(f32::NAN, portal_protocol::Task::success_threshold_g),
        breakdown_paired: sub.task.parse().is_ok_and(crate::evaluation::grid::targets_pair_materials),
        id: sub.id,
        cell_class: sub.cell_class.to_string(),
        board_href: leaderboard_href(&sub.task, &sub.cell_class),
        queue: queue_line(status.queue_position, status.estimated_start, status.queue_note.as_deref()),
        inference: sub.inference_ms.map(portal_web::fmt_ms).unwrap_or_else(missing),
        created: portal_web::fmt_time(sub.created_at),
        active: sub.is_active(),
        may_cancel,
        may_resume: may_cancel && sub.paused() == Some(portal_protocol::PauseReason::PolicyUnreachable),
        paused: sub.paused().map(|reason| match reason {
            portal_protocol::PauseReason::PolicyUnreachable => {
                format!("its policy server could not be reached when trials started: {}", sub.paused_detail)
            }
            portal_protocol::PauseReason::AwaitingAgent if sub.paused_detail.is_empty() => {
                format!("waiting for its agent: run `portal-client serve-policy {}` where the policy is served", sub.id)
            }
            portal_protocol::PauseReason::AwaitingAgent => format!("waiting for its agent: {}", sub.paused_detail),
        }),
        remote: crate::evaluation::remote::manifest_of(&sub).map(|m| {
            let owner = viewer.is_some_and(|u| u.id == sub.user_id || u.role == portal_protocol::Role::Admin);
            let served = match (&m.remote.url, m.remote.agent, owner) {
                (_, true, _) => {
                    format!("served by its owner's agent (portal-client serve-policy), at most {} trials at once", m.remote.max_sessions)
                }
                (Some(url), _, true) => format!("served by its owner at {url}, at most {} trials at once", m.remote.max_sessions),
                _ => "served by its owner (an openpi-compatible policy server)".into(),
            };
            // The distribution of its trials' mean round trips (each trial's queries are in its recording).
            let mut trips: Vec<f64> = status.trials.iter().filter_map(|t| t.inference_ms).collect();
            trips.sort_by(f64::total_cmp);
            match trips.len() {
                0 => served,
                n => format!(
                    "{served}; round trip per trial (mean of its queries): median {}, 90th percentile {}, slowest {} over {n} trials",
                    portal_web::fmt_ms(trips[n / 2]),
                    portal_web::fmt_ms(trips[((n - 1) as f64 * 0.9).round() as usize]),
                    portal_web::fmt_ms(trips[n - 1])
                ),
            }
        }),
        visibility,
        may_withdraw,
        compare_with,
        breakdown: portal_web::pages::BreakdownRow::rows(&status.breakdown),
        shown_as,
        offline,
        results: [("All trials", &r.all), ("Train locations", &r.train), ("Test locations", &r.test)]
            .into_iter()
            .map(|(label, s)| {
                portal_web::pages::StatsRow::new(
                    label,
                    s.trials,
                    s.reward_mean,
                    s.reward_std,
                    s.successes,
                    s.success_rate,
                    s.success_ci_low,
                    s.success_ci_high,
                )
            })
            .collect(),
        produced_by: portal_web::pages::ProducedByRow::rows(&status.trials),
        rerun_of: sub.rerun_of,
        reruns: status.reruns.iter().map(|r| (r.id, r.verdict.map(|v| v.to_string()).unwrap_or_else(|| r.state.clone()))).collect(),
        rerun_verdict: status.rerun_verdict.map(|v| (v.to_string(), status.rerun_detail.clone().unwrap_or_default())),
        needs_reverify: status.trials.iter().filter(|t| t.reverify == Some(portal_protocol::api::Reverify::Needed)).count(),
        canary_robot: sub.canary_robot_id,
        may_reevaluate: false,
        reevaluation_of: status.reevaluation_of,
        reevaluated_as: status.reevaluated_as,
        may_rerun: viewer.is_some_and(|u| u.role == portal_protocol::Role::Admin)
            && sub.rerun_of.is_none()
            && sub.canary_robot_id.is_none()
            && sub.cell_class.is_sim()
            && sub.state == portal_protocol::SubmissionState::Finished,
        trials: status
            .trials
            .iter()
            .map(|t| portal_web::pages::TrialRow {
                id: t.id,
                position: t.position,
                split: t.split.clone(),
                conditions: format!("{} · {} · {} · seed {}", t.target, t.material, t.location, t.seed),
                state: t.state.clone(),
                cause: t.cause.as_ref().map(|c| c.as_str().replace('_', " ")).unwrap_or_else(missing),
                cause_detail: t.cause_detail.clone().unwrap_or_default(),
                reward: opt(t.reward_g, "g"),
                success: match t.success {
                    Some(true) => "yes",
                    Some(false) => "no",
                    None => MISSING,
                },
                duration: t.duration_ms.map(|d| format!("{:.1} s", d as f64 / 1000.0)).unwrap_or_else(missing),
                inference: t.inference_ms.map(portal_web::fmt_ms).unwrap_or_else(missing),
                attempts: t.attempts,
                video_url: t.video_url.clone(),
                video_caption: portal_web::pages::trial_caption(t),
                reverify: t.reverify == Some(portal_protocol::api::Reverify::Needed),
            })
            .collect(),
        name: sub.name,
        task: sub.task,
        method: sub.method,
        representation: sub.representation,
        description: sub.description,
        paper_url: sub.paper_url,
        code_url: sub.code_url,
        state: sub.state.to_string(),
    }
}

/// The leaderboard page of a board; the simulated default class needs no query.
pub fn leaderboard_href(task: &str, cell_class: &portal_protocol::CellClass) -> String {
    if cell_class.as_str() == portal_protocol::CellClass::SIM_DEFAULT {
        format!("/leaderboard/{task}")
    } else {
        format!("/leaderboard/{task}?cell_class={cell_class}")
    }
}

/// A submission as the API lists it (creation, lists, cancellation).
pub fn submission_created(s: &portal_store::Submission) -> portal_protocol::api::SubmissionCreated {
    portal_protocol::api::SubmissionCreated {
        id: s.id,
        url: format!("/submissions/{}", s.id),
        state: s.state.to_string(),
        inference_ms: s.inference_ms,
    }
}

fn public_link(url: &str) -> Option<String> {
    let u = url::Url::parse(url).ok()?;
    matches!(u.scheme(), "http" | "https").then(|| u.to_string())
}

fn pct(v: Option<f64>) -> String {
    v.map(|r| format!("{:.0} %", r * 100.0)).unwrap_or_else(missing)
}

fn split_cell(s: &portal_protocol::api::Stats) -> String {
    if s.trials == 0 {
        return missing();
    }
    let reward = s.reward_mean.map(|m| format!(" · {m:.0} g")).unwrap_or_default();
    format!("{}/{} ({}){reward}", s.successes, s.trials, pct(s.success_rate))
}

/// A leaderboard entry as a page row; the link only for those who may see the submission.
pub fn entry_view(e: &crate::results::Entry, viewer: Option<&portal_store::User>) -> portal_web::pages::LeaderboardEntry {
    let r = &e.row;
    portal_web::pages::LeaderboardEntry {
        rank: r.rank,
        tied: r.paired_p.is_some(),
        paired_p: r.paired_p.map(|p| format!("{p:.3}")).unwrap_or_default(),
        name: r.name.clone(),
        link: e.visible_to(viewer).then(|| format!("/submissions/{}", r.submission_id)),
        method: r.method.clone(),
        representation: r.representation.clone(),
        submitter: r.submitter.clone().unwrap_or_else(|| "Anonymous".into()),
        anonymous: r.submitter.is_none(),
        baseline: r.baseline,
        private: r.visibility == portal_protocol::EntryVisibility::Private,
        withdrawn: r.withdrawn_at.map(portal_web::fmt_time),
        reward: match (r.reward_mean, r.reward_std) {
            (Some(m), Some(s)) => format!("{m:.1} ± {s:.1} g"),
            _ => missing(),
        },
        reward_ci: match (r.reward_ci_low, r.reward_ci_high) {
            (Some(lo), Some(hi)) => format!("95 % CI {lo:.1}–{hi:.1} g"),
            _ => String::new(),
        },
        success: pct(r.success_rate),
        success_ci: match (r.success_ci_low, r.success_ci_high) {
            (Some(lo), Some(hi)) => format!("95 % CI {:.0}–{:.0} %", lo * 100.0, hi * 100.0),
            _ => String::new(),
        },
        train: split_cell(&r.train),
        test: split_cell(&r.test),
        trials: r.trials,
        offline: match (r.offline_mse, &r.offline_metric_set) {
            (Some(m), Some(set)) => format!("{m:.4} rad² ({set})"),
            _ => missing(),
        },
        date: portal_web::fmt_time(r.finished_at),
        paper_url: public_link(&r.paper_url),
        code_url: public_link(&r.code_url),
    }
}

pub use portal_protocol::time::format as iso_time;

/// A duration as people say it: "45 s", "12 min", "3 h 5 min", "2 d 4 h".
pub fn age(ms: i64) -> String {
    let s = ms.max(0) / 1000;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min", s / 60),
        3600..86_400 => format!("{} h {} min", s / 3600, s % 3600 / 60),
        _ => format!("{} d {} h", s / 86_400, s % 86_400 / 3600),
    }
}

/// `1.2 MiB`, for sizes on pages.
pub fn fmt_bytes(n: i64) -> String {
    let n = n.max(0) as f64;
    match n {
        n if n >= 1024.0 * 1024.0 * 1024.0 => format!("{:.1} GiB", n / 1024.0 / 1024.0 / 1024.0),
        n if n >= 1024.0 * 1024.0 => format!("{:.1} MiB", n / 1024.0 / 1024.0),
        n if n >= 1024.0 => format!("{:.1} KiB", n / 1024.0),
        n => format!("{n} B"),
    }
}

pub fn release_href(r: &portal_store::Release) -> String {
    format!("/datasets/{}/{}", r.name, r.version)
}

fn release_stats(r: &portal_store::Release) -> Vec<portal_protocol::dataset::TaskStats> {
    serde_json::from_str(&r.stats).unwrap_or_default()
}

/// The release to suggest to a newcomer among published ones (newest first): the one with
/// episodes of the most tasks, the newest of those; not simply the newest, which may hold one
/// task only.
pub fn suggested_release(published: &[portal_store::Release]) -> Option<&portal_store::Release> {
    let tasks = |r: &portal_store::Release| release_stats(r).iter().filter(|s| s.episodes > 0).count();
    let most = published.iter().map(tasks).max()?;
    published.iter().find(|r| tasks(r) == most)
}

pub fn release_row(r: &portal_store::Release) -> portal_web::datasets::ReleaseRow {
    use portal_protocol::ReleaseState;
    let stats = release_stats(r);
    portal_web::datasets::ReleaseRow {
        name: r.name.clone(),
        version: r.version.clone(),
        href: release_href(r),
        state: r.state.to_string(),
        license: r.license.clone(),
        episodes: r.episodes as u64,
        size: fmt_bytes(r.bytes),
        tasks: stats.iter().map(|s| s.task.clone()).collect::<Vec<_>>().join(", "),
        when: fmt_time(r.published_at.unwrap_or(r.created_at)),
        progress: match r.state {
            ReleaseState::Building if r.progress_total > 0 => format!("{}: {} of {}", r.stage, r.progress_done, r.progress_total),
            ReleaseState::Building => "starting".into(),
            _ => String::new(),
        },
        progress_done: r.progress_done.max(0),
        progress_total: r.progress_total.max(0),
        error: r.error.clone(),
    }
}

pub fn release_info(r: &portal_store::Release) -> portal_protocol::dataset::ReleaseInfo {
    use portal_protocol::ReleaseState;
    portal_protocol::dataset::ReleaseInfo {
        name: r.name.clone(),
        version: r.version.clone(),
        state: r.state,
        license: r.license.clone(),
        card: crate::datasets::card_of(r),
        selection: serde_json::from_str(&r.selection).unwrap_or(portal_protocol::dataset::Selection {
            filter: None,
            include: vec![],
            exclude: vec![],
            validation_percent: crate::datasets::DEFAULT_VALIDATION_PERCENT,
        }),
        episodes: r.episodes as u64,
        bytes: r.bytes as u64,
        progress: (r.state == ReleaseState::Building).then(|| portal_protocol::dataset::BuildProgress {
            stage: r.stage.clone(),
            done: r.progress_done as u64,
            total: r.progress_total as u64,
        }),
        error: (!r.error.is_empty()).then(|| r.error.clone()),
        stats: release_stats(r),
        changelog: r.changelog.as_deref().and_then(|c| serde_json::from_str(c).ok()),
        created_at: iso_time(r.created_at),
        published_at: r.published_at.map(iso_time),
        url: release_href(r),
    }
}

pub fn release_file_href(r: &portal_store::Release, path: &str) -> String {
    format!("{}/files/{path}", release_href(r))
}

pub fn catalogue_row(e: &portal_store::Episode, robot: String) -> portal_web::datasets::CatalogueRow {
    let row = episode_row(e);
    portal_web::datasets::CatalogueRow {
        id: e.id.clone(),
        href: format!("/episodes/{}", e.id),
        when: row.when,
        task: e.task.clone(),
        robot,
        source: e.source.to_string(),
        actor: e.actor.clone(),
        conditions: row.conditions,
        reward: row.reward,
        success: row.success,
        duration: row.duration,
        size: row.size,
        qa_status: e.qa_status.to_string(),
        qa_detail: e.qa_detail.clone(),
        review: e.review.as_str(),
        review_label: e.review.label(),
        review_detail: e.review_detail.clone(),
        has_video: e.video_key.is_some(),
    }
}

/// TOTO Table 1 rows of a release, for its page.
pub fn stat_rows(info: &portal_protocol::dataset::ReleaseInfo) -> Vec<portal_web::datasets::StatRow> {
    info.stats
        .iter()
        .map(|s| portal_web::datasets::StatRow {
            task: s.task.clone(),
            episodes: s.episodes,
            train: s.train,
            validation: s.validation,
            frames: s.frames,
            length: format!("{:.1} s ({:.0} steps)", s.mean_length_s, s.mean_length_steps),
            success: crate::datasets::card::pct(s.success_rate),
            reward: s.mean_reward_g.map(|g| format!("{g:.1} g")).unwrap_or_else(missing),
            sources: crate::datasets::card::breakdown(&s.by_source),
            materials: crate::datasets::card::breakdown(&s.by_material),
            locations: crate::datasets::card::breakdown(&s.by_location),
            targets: crate::datasets::card::breakdown(&s.by_target),
            takes: crate::datasets::card::takes(s),
            left_out: crate::datasets::card::left_out(s),
        })
        .collect()
}

/// The catalogue filter form's values as they came in.
pub fn filter_values(q: &portal_protocol::dataset::EpisodeQuery) -> portal_web::datasets::CatalogueFilters {
    let s = |v: &Option<String>| v.clone().unwrap_or_default();
    let n = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    let i = |v: Option<i64>| v.map(|x| x.to_string()).unwrap_or_default();
    portal_web::datasets::CatalogueFilters {
        task: q.task.map(|t| t.to_string()).unwrap_or_default(),
        cell_class: q.cell_class.as_ref().map(|c| c.as_str().to_owned()).unwrap_or_default(),
        robot: s(&q.robot),
        target: s(&q.target),
        material: s(&q.material),
        location: s(&q.location),
        source: q.source.map(|x| x.to_string()).unwrap_or_default(),
        success: q.success.map(|x| x.to_string()).unwrap_or_default(),
        reward_min: n(q.reward_min),
        reward_max: n(q.reward_max),
        steps_min: i(q.steps_min),
        steps_max: i(q.steps_max),
        actor: s(&q.actor),
        qa: q.qa.map(|x| x.to_string()).unwrap_or_default(),
        review: q.review.map(|x| x.to_string()).unwrap_or_default(),
        from: s(&q.from),
        to: s(&q.to),
        release: s(&q.release),
    }
}

/// A comparison as its page shows it.
pub fn compare_page(layout: portal_web::Layout, c: &portal_protocol::api::Comparison) -> portal_web::pages::ComparePage {
    let cell = |s: &portal_protocol::api::Stats| match (s.reward_mean, s.reward_ci_low, s.reward_ci_high) {
        (Some(m), Some(lo), Some(hi)) => format!("{m:.1} g (95 % CI {lo:.1}–{hi:.1}) · {}", split_cell_rate(s)),
        (Some(m), _, _) => format!("{m:.1} g · {}", split_cell_rate(s)),
        _ => missing(),
    };
    let trial = |reward: Option<f64>, success: Option<bool>| match reward {
        Some(r) => format!("{r:.1} g{}", if success == Some(true) { " ✓" } else { "" }),
        None => "not counted".into(),
    };
    let who = |s: &Option<String>| s.clone().unwrap_or_else(|| "Anonymous".into());
    let verdict = if c.significant {
        format!("{} is better beyond chance at the 5 % level, so they hold different ranks", if c.a_wins > c.b_wins { "A" } else { "B" })
    } else {
        "not a significant difference at the 5 % level, so they may share a rank".to_owned()
    };
    portal_web::pages::ComparePage {
        layout,
        task: c.task.clone(),
        cell_class: c.cell_class.to_string(),
        board_href: leaderboard_href(&c.task, &c.cell_class),
        a_name: c.a.name.clone(),
        b_name: c.b.name.clone(),
        a_href: format!("/submissions/{}", c.a.submission_id),
        b_href: format!("/submissions/{}", c.b.submission_id),
        a_submitter: who(&c.a.submitter),
        b_submitter: who(&c.b.submitter),
        summary: vec![
            ("All trials", cell(&c.a.results.all), cell(&c.b.results.all)),
            ("Train locations", cell(&c.a.results.train), cell(&c.b.results.train)),
            ("Test locations", cell(&c.a.results.test), cell(&c.b.results.test)),
        ],
        a_wins: c.a_wins,
        b_wins: c.b_wins,
        ties: c.ties,
        p_value: if c.p_value < 0.001 { "< 0.001".into() } else { format!("= {:.3}", c.p_value) },
        verdict,
        rows: c
            .pairs
            .iter()
            .map(|p| portal_web::pages::CompareRow {
                position: p.position,
                split: p.split.clone(),
                conditions: format!("{} · {} · {} · seed {}", p.target, p.material, p.location, p.seed),
                a: trial(p.a_reward_g, p.a_success),
                b: trial(p.b_reward_g, p.b_success),
                difference: p.difference_g.map(|d| format!("{d:+.1} g")).unwrap_or_else(missing),
                better: p.better.clone().unwrap_or_default(),
            })
            .collect(),
        json_href: format!("/api/v1/compare?a={}&b={}", c.a.submission_id, c.b.submission_id),
    }
}

fn split_cell_rate(s: &portal_protocol::api::Stats) -> String {
    match s.success_rate {
        Some(r) => format!("{:.0} % success ({}/{})", r * 100.0, s.successes, s.trials),
        None => missing(),
    }
}

/// A robot's wear and use as the robot page lists it.
pub fn wear_rows(w: &portal_store::RobotWear) -> Vec<(&'static str, String)> {
    let motion_s = w.motion_ms / 1000;
    vec![
        ("Trials", w.trials.to_string()),
        ("Episodes", w.episodes.to_string()),
        ("Control steps", w.control_steps.to_string()),
        ("In motion", format!("{} h {:02} min {:02} s", motion_s / 3600, motion_s / 60 % 60, motion_s % 60)),
        ("Gripper cycles", w.gripper_cycles.to_string()),
    ]
}

/// A robot's canary blocks, newest first, as its page lists them.
pub fn canary_rows(canaries: &[portal_store::Canary]) -> Vec<portal_web::pages::CanaryRow> {
    canaries
        .iter()
        .map(|c| {
            let outcome = match (c.trials, c.successes) {
                (Some(n), Some(k)) if c.state != portal_protocol::api::CanaryState::Running => {
                    format!("{k} of {n} succeeded{}", c.mean_reward_g.map(|m| format!(", mean {m:.2} g")).unwrap_or_default())
                }
                _ => String::new(),
            };
            portal_web::pages::CanaryRow {
                id: c.id,
                submission_id: c.submission_id,
                when: fmt_time(c.created_at),
                reason: c.reason.to_string(),
                state: c.state.to_string(),
                failed: c.state == portal_protocol::api::CanaryState::Failed,
                method: c.method().map(|m| m.to_string()).unwrap_or_default(),
                outcome,
                detail: c.detail.clone(),
                marked: c.marked,
            }
        })
        .collect()
}

/// Bars of the last 40 blocks, oldest left, each as tall as its mean reward against the
/// tallest (a block without reward a stub).
pub fn canary_chart(canaries: &[portal_store::Canary]) -> portal_web::pages::CanaryChart {
    const SHOWN: usize = 40;
    const HEIGHT: u32 = 60;
    let shown: Vec<&portal_store::Canary> = canaries.iter().take(SHOWN).collect();
    let top = shown.iter().filter_map(|c| c.mean_reward_g).fold(0.0f64, f64::max);
    let bars = shown
        .iter()
        .rev()
        .enumerate()
        .map(|(i, c)| {
            let share = match c.mean_reward_g {
                Some(m) if top > 0.0 => (m / top).clamp(0.0, 1.0),
                _ => 0.0,
            };
            let height = ((share * f64::from(HEIGHT - 4)).round() as u32).max(2);
            let mean = c.mean_reward_g.map(|m| format!(", mean {m:.2} g")).unwrap_or_default();
            portal_web::pages::CanaryBar {
                x: i as u32 * 14,
                y: HEIGHT - height,
                height,
                class: format!("canary-{}", c.state),
                title: format!("block #{} {}: {}{mean}", c.id, fmt_time(c.created_at), c.state),
            }
        })
        .collect::<Vec<_>>();
    portal_web::pages::CanaryChart { width: (bars.len() as u32 * 14).max(14), height: HEIGHT, bars }
}

/// Trials marked for re-verification, as the robot's page lists them.
pub fn marked_rows(trials: &[portal_store::Trial]) -> Vec<portal_web::pages::MarkedTrialRow> {
    trials
        .iter()
        .map(|t| portal_web::pages::MarkedTrialRow {
            trial_id: t.id,
            submission_id: t.submission_id,
            position: t.position,
            finished: t.finished_at.map(fmt_time).unwrap_or_default(),
            outcome: format!("{}{}", t.state, t.reward_g.map(|g| format!(", {g:.2} g")).unwrap_or_default()),
        })
        .collect()
}

pub fn canary_info(c: &portal_store::Canary) -> portal_protocol::api::CanaryInfo {
    portal_protocol::api::CanaryInfo {
        id: c.id,
        robot_id: c.robot_id,
        submission_id: c.submission_id,
        reason: c.reason,
        policy: c.policy.clone(),
        state: c.state,
        method: c.method(),
        trials: c.trials,
        successes: c.successes,
        mean_reward_g: c.mean_reward_g,
        detail: c.detail.clone(),
        marked: c.marked,
        created_at: c.created_at,
        judged_at: c.judged_at,
    }
}

/// The dashboard's list of cells whose canary runs are failing, running or due.
pub fn canary_standings(
    standings: &[(i64, crate::evaluation::canaries::Standing)],
    names: &std::collections::HashMap<i64, &str>,
) -> Vec<(i64, String, &'static str, String)> {
    use crate::evaluation::canaries::Standing;
    standings
        .iter()
        .map(|(id, s)| {
            let what = match s {
                Standing::Failing(c) => format!("block #{} failed {}: {}", c.id, c.judged_at.map(fmt_time).unwrap_or_default(), c.detail),
                Standing::Running(c) => format!("block #{} ({}) since {}", c.id, c.reason, fmt_time(c.created_at)),
                Standing::Due(reason) => format!("a block is due ({reason})"),
            };
            (*id, names.get(id).map(|n| n.to_string()).unwrap_or_default(), s.as_str(), what)
        })
        .collect()
}

/// `/admin/review` for the queue of `state` (and `task`) and the episode under review.
pub fn review_page(
    layout: portal_web::Layout,
    place: ReviewPlace,
    state: portal_protocol::ReviewState,
    task: Option<portal_protocol::Task>,
    reviewing: crate::episodes::review::Reviewing,
) -> portal_web::datasets::ReviewPage {
    use portal_protocol::{ReviewState, Task};
    let task_name = task.map(|t| t.to_string());
    let here = |id: &str| {
        let mut query = vec![("state", state.as_str().to_owned()), ("id", id.to_owned())];
        if let Some(t) = &task_name {
            query.push(("task", t.clone()));
        }
        format!("{}?{}", place.base(), serde_urlencoded::to_string(query).expect("text pairs encode"))
    };
    let current_id = reviewing.current.as_ref().map(|c| c.episode.id.clone());
    let queue = reviewing
        .queue
        .iter()
        .map(|e| portal_web::datasets::ReviewQueueRow {
            id: e.id.clone(),
            short: e.id[..8.min(e.id.len())].to_owned(),
            href: here(&e.id),
            task: e.task.clone(),
            source: e.source.to_string(),
            when: fmt_time(e.created_at),
            reason: e.review_detail.clone(),
            current: current_id.as_deref() == Some(e.id.as_str()),
        })
        .collect();
    let (mut prev_href, mut next_href, mut next_id) = (String::new(), String::new(), String::new());
    let item = reviewing.current.map(|c| {
        prev_href = c.prev.as_deref().map(here).unwrap_or_default();
        next_href = c.next.as_deref().map(here).unwrap_or_default();
        next_id = c.next.clone().unwrap_or_default();
        review_item(&c.episode, c.robot, c.operator, c.reviewer, c.trace)
    });
    portal_web::datasets::ReviewPage {
        layout,
        states: ReviewState::ALL.iter().map(|s| (s.as_str(), s.label(), *s == state)).collect(),
        tasks: Task::ALL.iter().map(|t| (t.as_str(), Some(*t) == task)).collect(),
        state: state.as_str(),
        state_label: state.label(),
        task: task_name.clone().unwrap_or_default(),
        queue,
        item,
        prev_href,
        next_href,
        next_id,
        base: place.base(),
        decide_base: place.decide_base(),
        admin: place == ReviewPlace::Admin,
    }
}

/// Where a review page is: the admins' (every episode) or an operator's reviewer's (the takes
/// of the operators they review).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReviewPlace {
    Admin,
    Reviewer,
}

impl ReviewPlace {
    pub fn base(self) -> &'static str {
        match self {
            ReviewPlace::Admin => "/admin/review",
            ReviewPlace::Reviewer => "/review",
        }
    }

    pub fn decide_base(self) -> &'static str {
        match self {
            ReviewPlace::Admin => "/admin/episodes",
            ReviewPlace::Reviewer => "/review/episodes",
        }
    }
}

/// The episode under review: its catalogue row, review state, quality metrics against the
/// bounds that hold takes for review, and its command trace (or why there is none).
pub fn review_item(
    e: &portal_store::Episode,
    robot: String,
    operator: String,
    reviewer: Option<String>,
    trace: Result<Option<crate::episodes::trace::Trace>, String>,
) -> portal_web::datasets::ReviewItem {
    use crate::episodes::review as r;
    let q = r::quality(e);
    let human = r::human_collected(e.source);
    let mut metrics: Vec<portal_web::datasets::ReviewMetric> = r::checks(&q)
        .into_iter()
        .map(|c| portal_web::datasets::ReviewMetric {
            label: c.label,
            value: c.value,
            bound: if human { c.bound } else { "not applied (machine-collected)".into() },
            flagged: human && c.out,
        })
        .collect();
    metrics.push(portal_web::datasets::ReviewMetric {
        label: "Commands' distance from the export's grid (max / mean)",
        value: match (q.resampling_error_max_ms, q.resampling_error_mean_ms) {
            (Some(a), Some(b)) => format!("{a:.1} / {b:.1} ms"),
            _ => missing(),
        },
        bound: format!("QA fails a take beyond {:.0} ms", crate::episodes::qa::MAX_RESAMPLING_ERROR_S * 1e3),
        flagged: false,
    });
    let (trace, trace_note) = match trace {
        Ok(Some(t)) => (
            Some(portal_web::datasets::ReviewTrace {
                joints: t.joints.into_iter().enumerate().map(|(i, p)| (i + 1, p)).collect(),
                width: crate::episodes::trace::WIDTH,
                height: crate::episodes::trace::HEIGHT,
                span: format!("{:.1} s ({} commands)", t.span_s, t.commands),
            }),
            String::new(),
        ),
        Ok(None) => (None, "No command trace: the recording holds fewer than two commands.".into()),
        Err(why) => (None, format!("No command trace: {why}.")),
    };
    portal_web::datasets::ReviewItem {
        review: e.review.as_str(),
        review_label: e.review.label(),
        review_detail: e.review_detail.clone(),
        reviewed: match (reviewer, e.reviewed_at) {
            (Some(who), Some(at)) => format!("decided by {who}, {}", fmt_time(at)),
            _ => "as ingest decided".into(),
        },
        operator,
        notes: e.notes.clone(),
        metrics,
        trace,
        trace_note,
        row: catalogue_row(e, robot),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn release(id: i64, name: &str, tasks: &[&str]) -> portal_store::Release {
        let stats: Vec<portal_protocol::dataset::TaskStats> =
            tasks.iter().map(|t| portal_protocol::dataset::TaskStats { task: (*t).into(), episodes: 5, ..Default::default() }).collect();
        portal_store::Release {
            id,
            name: name.into(),
            version: "1.0.0".into(),
            state: portal_protocol::ReleaseState::Published,
            license: "CC-BY-4.0".into(),
            card: "{}".into(),
            selection: "{}".into(),
            blob_prefix: String::new(),
            created_by: None,
            created_at: id,
            heartbeat_at: id,
            published_at: Some(id),
            stage: String::new(),
            progress_done: 0,
            progress_total: 0,
            error: String::new(),
            stats: serde_json::to_string(&stats).unwrap(),
            changelog: None,
            episodes: 5 * tasks.len() as i64,
            bytes: 0,
        }
    }

    #[test]
    fn a_newcomer_is_pointed_at_the_newest_release_of_the_most_tasks() {
        // Newest first, as the store lists them.
        let published = [
            release(3, "pouring-only", &["pouring"]),
            release(2, "both", &["pouring", "scooping"]),
            release(1, "old-both", &["pouring", "scooping"]),
        ];
        assert_eq!(suggested_release(&published).map(|r| r.name.as_str()), Some("both"));
        assert_eq!(suggested_release(&published[..1]).map(|r| r.name.as_str()), Some("pouring-only"));
        assert!(suggested_release(&[]).is_none());
    }
}
