use axum::extract::State;
use axum::response::Response;
use portal_protocol::Role;
use portal_store::{AuditActor, StoreError};
use portal_web::FlashKind;
use portal_web::pages::{AdminAuditPage, AdminHomePage, AdminUsersPage};
use serde::Deserialize;

use super::CurrentUser;
use crate::app::AppState;
use crate::context::{RequestContext, redirect_with_flash};
use crate::error::{AppError, AppResult};
use crate::extract::{PageForm, PathParams};
use crate::views;

/// What needs attention: the queue, robots by status with their last self-check, failures
/// and quarantines in the last 24 hours, recent uploads and admin actions.
pub async fn index(State(app): State<AppState>, ctx: RequestContext) -> AppResult<AdminHomePage> {
    let store = app.store.as_ref();
    let users = store.list_users().await?;
    let recent = store.audit_log(10).await?;
    let now = portal_store::now_millis();
    let day_ago = now - 24 * 3600 * 1000;
    let robots = store.robots().await?;
    let alerts = robots
        .iter()
        .filter(|r| r.hold() == Some(portal_store::Hold::Quarantined))
        .map(|r| views::robot_row(r, now, app.config.robot_stale_after_ms()))
        .collect();
    let queue = store.queue_overview(day_ago).await?;
    let checks: std::collections::HashMap<i64, portal_store::RobotEvent> =
        store.last_self_checks().await?.into_iter().map(|e| (e.robot_id, e)).collect();
    let names: std::collections::HashMap<i64, &str> = robots.iter().map(|r| (r.id, r.name.as_str())).collect();
    let emails: std::collections::HashMap<i64, &str> = users.iter().map(|u| (u.id, u.email.as_str())).collect();
    let rows: Vec<portal_web::pages::RobotRow> =
        robots.iter().map(|r| views::robot_row(r, now, app.config.robot_stale_after_ms())).collect();
    let mut by_status: Vec<(String, usize)> = Vec::new();
    for r in &rows {
        match by_status.iter_mut().find(|(s, _)| *s == r.status) {
            Some((_, n)) => *n += 1,
            None => by_status.push((r.status.to_owned(), 1)),
        }
    }
    by_status.sort();
    let uploads = store
        .submissions(None, 30)
        .await?
        .into_iter()
        .filter(|s| s.baseline.is_none() && s.canary_robot_id.is_none())
        .take(8)
        .map(|s| portal_web::pages::UploadRow {
            id: s.id,
            owner: emails.get(&s.user_id).map(|e| e.to_string()).unwrap_or_else(|| format!("user #{}", s.user_id)),
            name: s.name,
            task: s.task,
            state: s.state.to_string(),
            created: portal_web::fmt_time(s.created_at),
        })
        .collect();
    let standings = crate::evaluation::canaries::standings(store, &app.config.canaries(), &robots, now).await?;
    let canaries = views::canary_standings(&standings, &names);
    Ok(AdminHomePage {
        canaries,
        layout: ctx.layout("Admin"),
        users_total: users.len(),
        admins: users.iter().filter(|u| u.role == Role::Admin).count(),
        operators: users.iter().filter(|u| u.role == Role::Operator).count(),
        disabled: users.iter().filter(|u| u.disabled).count(),
        recent: recent.iter().map(views::audit_row).collect(),
        alerts,
        queued: queue.queued,
        running: queue.running,
        oldest_waiting: queue
            .oldest_queued_since
            .map(|t| format!("since {} ({})", portal_web::fmt_time(t), views::age(now - t)))
            .unwrap_or_default(),
        robots_by_status: by_status,
        robots: robots
            .iter()
            .zip(rows)
            .map(|(r, row)| match checks.get(&r.id) {
                Some(e) => {
                    let passed = e.kind == "self_check_passed";
                    let what = if passed { "passed" } else { "failed" };
                    let detail = if e.detail.is_empty() { String::new() } else { format!(": {}", e.detail) };
                    (row, format!("{what} {}{detail}", portal_web::fmt_time(e.created_at)), passed)
                }
                None => (row, "never".into(), true),
            })
            .collect(),
        policy_failures: queue.policy_failures,
        robot_faults: queue.robot_faults,
        quarantines: store
            .recent_robot_events(&["quarantined"], day_ago, 20)
            .await?
            .into_iter()
            .map(|e| (e.robot_id, names.get(&e.robot_id).unwrap_or(&"?").to_string(), portal_web::fmt_time(e.created_at), e.detail))
            .collect(),
        uploads,
    })
}

pub async fn users(State(app): State<AppState>, ctx: RequestContext, CurrentUser(me): CurrentUser) -> AppResult<AdminUsersPage> {
    let users = app.store.list_users().await?;
    let reviewers = app.store.take_reviewers().await?;
    Ok(AdminUsersPage {
        layout: ctx.layout("Users"),
        users: users.iter().map(|u| views::user_row(u, me.id, &users, &reviewers)).collect(),
        roles: Role::ALL.iter().map(|r| r.as_str()).collect(),
    })
}

pub async fn audit(State(app): State<AppState>, ctx: RequestContext) -> AppResult<AdminAuditPage> {
    let entries = app.store.audit_log(500).await?;
    Ok(AdminAuditPage { layout: ctx.layout("Audit log"), entries: entries.iter().map(views::audit_row).collect() })
}

#[derive(Deserialize)]
pub struct RoleForm {
    #[serde(default)]
    role: String,
}

/// Domain refusals (last admin, unknown user) come back to the users page as a message.
fn outcome(result: Result<portal_store::User, StoreError>, ok: impl FnOnce(&portal_store::User) -> String) -> AppResult<Response> {
    match result {
        Ok(user) => Ok(redirect_with_flash("/admin/users", FlashKind::Success, &ok(&user))),
        Err(e @ StoreError::LastAdmin) => Ok(redirect_with_flash("/admin/users", FlashKind::Error, &format!("Not changed: {e}."))),
        Err(StoreError::NotFound(_)) => Err(AppError::not_found("user")),
        Err(e) => Err(e.into()),
    }
}

pub async fn set_role(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    PageForm(form): PageForm<RoleForm>,
) -> AppResult<Response> {
    let role: Role = form.role.parse().map_err(|e: portal_protocol::role::UnknownRole| AppError::Invalid(e.to_string()))?;
    let result = app.store.set_user_role(AuditActor::user(me.id), id, role).await;
    outcome(result, |u| format!("{} is now {}.", u.email, u.role))
}

pub async fn disable(State(app): State<AppState>, CurrentUser(me): CurrentUser, PathParams(id): PathParams<i64>) -> AppResult<Response> {
    let result = app.store.set_user_disabled(AuditActor::user(me.id), id, true).await;
    outcome(result, |u| format!("{} is disabled and signed out everywhere.", u.email))
}

pub async fn enable(State(app): State<AppState>, CurrentUser(me): CurrentUser, PathParams(id): PathParams<i64>) -> AppResult<Response> {
    let result = app.store.set_user_disabled(AuditActor::user(me.id), id, false).await;
    outcome(result, |u| format!("{} is enabled again.", u.email))
}

pub async fn boards(State(app): State<AppState>, ctx: RequestContext) -> AppResult<portal_web::pages::AdminBoardsPage> {
    let robots = app.store.robots().await?;
    let boards = app
        .store
        .boards()
        .await?
        .into_iter()
        .map(|b| {
            let cells = robots.iter().filter(|r| r.cell_class == b.cell_class && b.task.parse().is_ok_and(|t| r.runs(t))).count();
            portal_web::pages::BoardRow {
                href: views::leaderboard_href(&b.task, &b.cell_class),
                task: b.task,
                cell_class: b.cell_class.to_string(),
                cells,
                opened: match b.opened_by {
                    Some(_) => portal_web::fmt_time(b.opened_at),
                    None => "by the portal".into(),
                },
            }
        })
        .collect();
    let mut classes: Vec<String> = robots.iter().map(|r| r.cell_class.to_string()).collect();
    classes.sort();
    classes.dedup();
    Ok(portal_web::pages::AdminBoardsPage {
        layout: ctx.layout("Boards"),
        boards,
        tasks: portal_protocol::Task::ALL.iter().map(|t| t.as_str()).collect(),
        classes,
    })
}

#[derive(Deserialize)]
pub struct OpenBoardForm {
    task: String,
    cell_class: String,
    #[serde(default)]
    baselines: Option<String>,
}

pub async fn open_board(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PageForm(form): PageForm<OpenBoardForm>,
) -> AppResult<Response> {
    let (board, baselines) = crate::evaluation::boards::open(
        app.store.as_ref(),
        &app.leaderboards,
        &app.signals,
        AuditActor::user(me.id),
        &form.task,
        &form.cell_class,
        form.baselines.is_some(),
    )
    .await?;
    let extra = if baselines > 0 { format!(" {baselines} baselines submitted.") } else { String::new() };
    Ok(redirect_with_flash(
        "/admin/boards",
        FlashKind::Success,
        &format!("The {} board of {} is open.{extra}", board.cell_class, board.task),
    ))
}

#[derive(Deserialize)]
pub struct ReviewerForm {
    #[serde(default)]
    reviewer: String,
    /// `add` or `remove`.
    #[serde(default)]
    action: String,
}

/// Gives an operator a reviewer of their takes, by e-mail, or takes one away.
pub async fn set_reviewer(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    crate::extract::PageForm(form): crate::extract::PageForm<ReviewerForm>,
) -> AppResult<Response> {
    let assigned = match form.action.as_str() {
        "add" => true,
        "remove" => false,
        other => return Err(AppError::Invalid(format!("unknown action {:.20}: add or remove", other))),
    };
    let email = form.reviewer.trim().to_lowercase();
    let Some(reviewer) = app.store.credentials_by_email(&email).await?.map(|c| c.user) else {
        return Ok(redirect_with_flash("/admin/users", FlashKind::Error, &format!("Not changed: no account {:.80}.", email)));
    };
    match crate::episodes::review::set_reviewer(app.store.as_ref(), &me, id, reviewer.id, assigned).await {
        Ok(_) => {
            let done = if assigned { "now reviews" } else { "no longer reviews" };
            Ok(redirect_with_flash("/admin/users", FlashKind::Success, &format!("{} {done} the takes of user #{id}.", reviewer.email)))
        }
        Err(e @ AppError::ReviewRefused(_)) => Ok(redirect_with_flash("/admin/users", FlashKind::Error, &format!("Not changed: {e}."))),
        Err(e) => Err(e),
    }
}
