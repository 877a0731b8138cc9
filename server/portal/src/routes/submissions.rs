//! Policy submissions: upload, status, cancellation, packages; example packages; the
//! robots' package download.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::api::{SubmissionCreated, SubmissionStatus};
use portal_protocol::{Role, Task, TrialState};
use portal_store::AuditActor;

use super::CurrentUser;
use crate::app::AppState;
use crate::context::RequestContext;
use crate::error::{AppError, AppResult};
use crate::evaluation::status;
use crate::extract::{PackageUpload, PathParams};
use crate::workers::WorkerCommand;
use portal_web::missing;

/// Upload a policy package: a multipart form (`package`, `task`, `name`, `method`,
/// `representation`, `description`, `paper_url`, `code_url`, `anonymous`, `visibility`,
/// `cell_class`, `allow_duplicate`, `api_key`), or the package as the body
/// (`application/octet-stream`, `application/x-tar`, `application/gzip`) with the same fields
/// in the query string and `api_key` in the `X-Policy-Api-Key` header.
#[utoipa::path(post, path = "/api/v1/submissions", tag = "submissions",
    request_body(content((Vec<u8> = "application/octet-stream"), (Vec<u8> = "multipart/form-data")),
        description = "the package itself with the fields in the query string, or a form of the package file and the fields"),
    responses(
        (status = 201, body = SubmissionCreated),
        (status = 413, body = portal_protocol::api::ErrorBody, description = "larger than max_package_bytes"),
        (status = 422, body = portal_protocol::api::ErrorBody, description = "the package or a field is invalid; the error says what"),
        (status = 429, body = portal_protocol::api::ErrorBody, description = "daily or concurrent submission limit reached")))]
pub async fn create(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PackageUpload(upload): PackageUpload,
) -> AppResult<Response> {
    let sub = app.submissions().submit(&user, upload).await?;
    tracing::info!(submission = sub.id, user_id = user.id, task = %sub.task, "submission queued");
    app.signals.wake_scheduler();
    app.offline().spawn(&sub);
    Ok((StatusCode::CREATED, Json(crate::views::submission_created(&sub))).into_response())
}

/// A dry run of an upload: the same fields and checks as `POST /api/v1/submissions`, the same
/// errors, but nothing is stored and no quota is used (the starter kit's `validate`).
#[utoipa::path(post, path = "/api/v1/submissions/validate", tag = "submissions",
    request_body(content((Vec<u8> = "application/octet-stream"), (Vec<u8> = "multipart/form-data")),
        description = "as for an upload: the package with `task` (other fields optional) in the query string, or a form"),
    responses(
        (status = 200, body = portal_protocol::api::PackageCheck),
        (status = 413, body = portal_protocol::api::ErrorBody, description = "larger than max_package_bytes"),
        (status = 422, body = portal_protocol::api::ErrorBody, description = "the package or a field is invalid; the error says what")))]
pub async fn validate(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PackageUpload(upload): PackageUpload,
) -> AppResult<Json<portal_protocol::api::PackageCheck>> {
    let report = app.submissions().check(&user, upload, false).await?.report();
    tracing::info!(user_id = user.id, task = %report.task, "package validated (dry run)");
    Ok(Json(report))
}

#[utoipa::path(get, path = "/api/v1/submissions/{id}", tag = "submissions",
    responses((status = 200, body = SubmissionStatus), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn show(State(app): State<AppState>, ctx: RequestContext, PathParams(id): PathParams<i64>) -> AppResult<Json<SubmissionStatus>> {
    let sub = crate::visibility::submission(app.store.as_ref(), ctx.user(), id).await?;
    Ok(Json(status::status(app.status_sources(), &sub, ctx.user()).await?))
}

/// The caller's submissions (admins: everyone's), newest first, without trials.
#[utoipa::path(get, path = "/api/v1/submissions", tag = "submissions", responses((status = 200, body = [SubmissionCreated])))]
pub async fn list(State(app): State<AppState>, CurrentUser(user): CurrentUser) -> AppResult<Json<Vec<SubmissionCreated>>> {
    let owner = (user.role != Role::Admin).then_some(user.id);
    let subs = app.store.submissions(owner, 500).await?;
    Ok(Json(subs.iter().map(crate::views::submission_created).collect()))
}

#[utoipa::path(post, path = "/api/v1/submissions/{id}/cancel", tag = "submissions",
    responses((status = 200, body = SubmissionCreated), (status = 404, body = portal_protocol::api::ErrorBody), (status = 409, body = portal_protocol::api::ErrorBody)))]
pub async fn cancel(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Json<SubmissionCreated>> {
    let sub = crate::visibility::own_submission(app.store.as_ref(), &user, id).await?;
    let running = app.store.trials(sub.id).await?.into_iter().filter(|t| t.state == TrialState::Running).collect::<Vec<_>>();
    let (sub, robots) = app.store.cancel_submission(sub.id, AuditActor::user(user.id)).await?;
    for t in running {
        if let Some(robot) = t.robot_id.filter(|r| robots.contains(r)) {
            app.workers.send(robot, WorkerCommand::Send(portal_protocol::worker::ServerMessage::CancelTrial { trial_id: t.id }));
        }
    }
    Ok(Json(crate::views::submission_created(&sub)))
}

/// Lets a paused submission's trials start again (its owner or an admin), e.g. once its policy
/// server is back (`docs/remote-policies.md`).
#[utoipa::path(post, path = "/api/v1/submissions/{id}/resume", tag = "submissions",
    responses((status = 200, body = SubmissionCreated), (status = 404, body = portal_protocol::api::ErrorBody),
               (status = 409, body = portal_protocol::api::ErrorBody, description = "not paused")))]
pub async fn resume(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Json<SubmissionCreated>> {
    let sub = crate::visibility::own_submission(app.store.as_ref(), &user, id).await?;
    let sub = app.store.resume_submission(sub.id, AuditActor::user(user.id), portal_store::now_millis()).await?;
    app.signals.wake_scheduler();
    Ok(Json(crate::views::submission_created(&sub)))
}

pub async fn resume_form(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let Json(done) = resume(State(app), CurrentUser(user), PathParams(id)).await?;
    Ok(crate::context::redirect_with_flash(&done.url, portal_web::FlashKind::Success, "The submission was resumed."))
}

/// Admins: queues an exact re-run of a finished simulated submission (`docs/leaderboard.md`,
/// Exact re-runs): a private copy at admin priority, on no board, compared with the original
/// once it finishes.
#[utoipa::path(post, path = "/api/v1/submissions/{id}/rerun", tag = "submissions",
    responses((status = 201, body = SubmissionCreated), (status = 404, body = portal_protocol::api::ErrorBody),
               (status = 409, body = portal_protocol::api::ErrorBody, description = "not finished, evaluated on real cells, or a re-run itself")))]
pub async fn rerun(
    State(app): State<AppState>,
    CurrentUser(admin): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<(axum::http::StatusCode, Json<SubmissionCreated>)> {
    let copy = crate::evaluation::reruns::request(app.store.as_ref(), &admin, id).await?;
    app.signals.wake_scheduler();
    Ok((axum::http::StatusCode::CREATED, Json(crate::views::submission_created(&copy))))
}

pub async fn rerun_form(
    State(app): State<AppState>,
    CurrentUser(admin): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let (_, Json(copy)) = rerun(State(app), CurrentUser(admin), PathParams(id)).await?;
    let msg = "The re-run is queued; once it finishes it is compared with the original trial by trial.";
    Ok(crate::context::redirect_with_flash(&copy.url, portal_web::FlashKind::Success, msg))
}

/// Admins: runs a finished entry of a simulated board's archived physics again as a new entry
/// of its owner (`docs/leaderboard.md`, Boards and physics): every grid trial, at priority 1 and
/// under no quota; it lands on the board of the physics it runs under, and the original stays
/// on its archived board.
#[utoipa::path(post, path = "/api/v1/submissions/{id}/reevaluate", tag = "submissions",
    responses((status = 201, body = SubmissionCreated), (status = 404, body = portal_protocol::api::ErrorBody),
               (status = 409, body = portal_protocol::api::ErrorBody, description = "not finished, of a real class, on the current physics already, a re-run or canary block, or re-evaluated already")))]
pub async fn reevaluate(
    State(app): State<AppState>,
    CurrentUser(admin): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<(axum::http::StatusCode, Json<SubmissionCreated>)> {
    let copy = crate::evaluation::reevaluations::request(app.store.as_ref(), portal_store::AuditActor::user(admin.id), id).await?;
    app.signals.wake_scheduler();
    Ok((axum::http::StatusCode::CREATED, Json(crate::views::submission_created(&copy))))
}

pub async fn reevaluate_form(
    State(app): State<AppState>,
    CurrentUser(admin): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let (_, Json(copy)) = reevaluate(State(app), CurrentUser(admin), PathParams(id)).await?;
    let msg = "The re-evaluation is queued as a new entry; it lands on the board of the physics it runs under.";
    Ok(crate::context::redirect_with_flash(&copy.url, portal_web::FlashKind::Success, msg))
}

/// Takes a finished public entry off the leaderboard; it stays visible to its owner and admins.
#[utoipa::path(post, path = "/api/v1/submissions/{id}/withdraw", tag = "submissions",
    responses((status = 200, body = SubmissionStatus), (status = 404, body = portal_protocol::api::ErrorBody),
               (status = 409, body = portal_protocol::api::ErrorBody, description = "not a finished public entry, or already withdrawn")))]
pub async fn withdraw(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Json<SubmissionStatus>> {
    let sub = status::withdraw(app.store.as_ref(), &user, id).await?;
    tracing::info!(user_id = user.id, submission = sub.id, "entry withdrawn from its board");
    Ok(Json(status::status(app.status_sources(), &sub, Some(&user)).await?))
}

/// The uploaded package (owner and admins only).
#[utoipa::path(get, path = "/api/v1/submissions/{id}/package", tag = "submissions",
    responses((status = 200, content_type = "application/x-tar"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn package(State(app): State<AppState>, CurrentUser(user): CurrentUser, PathParams(id): PathParams<i64>) -> AppResult<Response> {
    let sub = crate::visibility::own_submission(app.store.as_ref(), &user, id).await?;
    let key = sub.package_key.ok_or_else(|| AppError::not_found("package"))?;
    crate::spool::attachment(&app.blobs, &key, "application/x-tar", &format!("submission-{id}.tar")).await
}

/// The package a robot needs for the trial it holds the lease of (robot token).
#[utoipa::path(get, path = "/api/v1/worker/trials/{id}/package", tag = "robots",
    responses((status = 200, content_type = "application/x-tar"), (status = 403, body = portal_protocol::api::ErrorBody, description = "the robot holds no lease on this trial")))]
pub async fn worker_package(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(trial_id): PathParams<i64>,
) -> AppResult<Response> {
    let robot = ctx.robot().cloned().ok_or_else(|| AppError::Unauthorized("this needs a robot token".into()))?;
    let trial = app.store.trial(trial_id).await?.filter(|t| t.state == TrialState::Running && t.robot_id == Some(robot.id));
    let trial = trial.ok_or_else(|| AppError::Forbidden("this robot holds no lease on that trial".into()))?;
    crate::spool::cell_package(app.store.as_ref(), &app.blobs, trial.submission_id).await
}

/// A small valid policy package for the task, in the format uploads take.
#[utoipa::path(get, path = "/api/v1/tasks/{task}/example-policy", tag = "submissions",
    responses((status = 200, content_type = "application/x-tar"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn example(PathParams(task): PathParams<String>) -> AppResult<Response> {
    let task: Task = task.parse().map_err(AppError::NotFound)?;
    let archive = crate::evaluation::reference::package(task);
    let mut res = archive.into_response();
    let h = res.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/x-tar"));
    h.insert(header::CONTENT_DISPOSITION, HeaderValue::from_str(&format!("attachment; filename=\"example-{task}.tar\"")).expect("ascii"));
    Ok(res)
}

// --- pages ---

pub async fn submit_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(user): CurrentUser,
) -> AppResult<portal_web::pages::SubmitPage> {
    let subs = app.store.submissions(Some(user.id), 100).await?;
    let status = app.submissions().quota_status(&user).await?;
    let quota = status.as_ref().map(crate::views::quota_line);
    let blocked = status.as_ref().and_then(crate::views::quota_block);
    let mut cell_classes: Vec<(String, String)> = Vec::new();
    for b in app.store.boards().await? {
        match cell_classes.iter_mut().find(|(c, _)| *c == b.cell_class.as_str()) {
            Some((_, tasks)) => *tasks = format!("{tasks}, {}", b.task),
            None => cell_classes.push((b.cell_class.to_string(), b.task)),
        }
    }
    cell_classes.sort_by_key(|(c, _)| c.as_str() != portal_protocol::CellClass::SIM_DEFAULT);
    Ok(portal_web::pages::SubmitPage {
        layout: ctx.layout("Submit a policy"),
        tasks: Task::ALL.iter().map(|t| t.as_str()).collect(),
        cell_classes,
        max_package_mib: app.config.max_package_bytes >> 20,
        quota,
        blocked,
        submissions: subs
            .into_iter()
            .map(|s| portal_web::pages::SubmissionRow {
                id: s.id,
                name: s.name,
                task: s.task,
                state: s.state.to_string(),
                created: portal_web::fmt_time(s.created_at),
            })
            .collect(),
    })
}

pub async fn page(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<i64>,
) -> AppResult<portal_web::pages::SubmissionPage> {
    let sub = crate::visibility::submission(app.store.as_ref(), ctx.user(), id).await?;
    let status = status::status(app.status_sources(), &sub, ctx.user()).await?;
    // Finished entries compare with the others of their board the viewer may open.
    let compare_with = if sub.state == portal_protocol::SubmissionState::Finished {
        let board = app.leaderboards.get(app.store.as_ref(), &sub.task, &sub.cell_class).await?;
        let mut others = board.for_viewer(ctx.user()).comparable(crate::results::View::All, ctx.user(), Some(sub.id));
        others.truncate(100);
        others
    } else {
        Vec::new()
    };
    let submitter = if sub.baseline.is_none() && !sub.anonymous && ctx.user().is_none_or(|u| u.id != sub.user_id) {
        app.store.user(sub.user_id).await?.map(|u| u.display_name)
    } else {
        None
    };
    let may_reevaluate = ctx.user().is_some_and(|u| u.role == portal_protocol::Role::Admin)
        && status.reevaluated_as.is_none()
        && crate::evaluation::reevaluations::check(app.store.as_ref(), &sub).await.is_ok();
    let layout = ctx.layout(format!("Submission {}", sub.name));
    let mut page = crate::views::submission_page(layout, sub, status, ctx.user(), compare_with, submitter);
    page.may_reevaluate = may_reevaluate;
    Ok(page)
}

pub async fn cancel_form(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let Json(done) = cancel(State(app), CurrentUser(user), PathParams(id)).await?;
    Ok(crate::context::redirect_with_flash(&done.url, portal_web::FlashKind::Success, "The submission was cancelled."))
}

pub async fn withdraw_form(
    State(app): State<AppState>,
    CurrentUser(user): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let sub = status::withdraw(app.store.as_ref(), &user, id).await?;
    let msg = "The entry was withdrawn from the leaderboard. Its page and trials stay visible to you and to admins.";
    Ok(crate::context::redirect_with_flash(&format!("/submissions/{}", sub.id), portal_web::FlashKind::Success, msg))
}

// --- admin ---

/// Submissions per page of the admin queue.
const QUEUE_PAGE: i64 = 25;

#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QueueQuery {
    /// `active` (the default: queued, running, validating) or `all`.
    show: Option<QueueShow>,
    task: Option<String>,
    /// The owner's e-mail address.
    owner: Option<String>,
    /// The last id of the previous page.
    before: Option<i64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
enum QueueShow {
    #[default]
    Active,
    All,
}

pub async fn admin_queue(
    State(app): State<AppState>,
    ctx: RequestContext,
    crate::extract::QueryParams(q): crate::extract::QueryParams<QueueQuery>,
) -> AppResult<portal_web::pages::AdminQueuePage> {
    let users = app.store.list_users().await?;
    let emails: std::collections::HashMap<i64, String> = users.iter().map(|u| (u.id, u.email.clone())).collect();
    let robots: std::collections::HashMap<i64, String> = app.store.robots().await?.into_iter().map(|r| (r.id, r.name)).collect();
    let show = q.show.unwrap_or_default();
    let task = match q.task.as_deref().map(str::trim).filter(|t| !t.is_empty()) {
        Some(t) => Some(t.parse::<portal_protocol::Task>().map_err(|e| AppError::Invalid(format!("task: {e}")))?.to_string()),
        None => None,
    };
    let owner = q.owner.as_deref().map(str::trim).filter(|o| !o.is_empty()).map(str::to_lowercase);
    // An address nobody has matches nothing (not everything).
    let user_id = owner.as_ref().map(|o| users.iter().find(|u| &u.email == o).map_or(-1, |u| u.id));
    let filter = portal_store::SubmissionFilter {
        active: show == QueueShow::Active,
        task: task.clone(),
        user_id,
        before: q.before,
        limit: QUEUE_PAGE + 1,
    };
    let mut page = app.store.submissions_page(&filter).await?;
    let more = page.len() as i64 > QUEUE_PAGE;
    page.truncate(QUEUE_PAGE as usize);
    let mut rows = Vec::new();
    for s in &page {
        let trials = app.store.trials(s.id).await?;
        let done = trials.iter().filter(|t| !t.state.is_open()).count();
        rows.push(portal_web::pages::QueueRow {
            id: s.id,
            owner: emails.get(&s.user_id).cloned().unwrap_or_else(|| format!("user #{}", s.user_id)),
            progress: format!("{done} of {} trials done", trials.len()),
            created: portal_web::fmt_time(s.created_at),
            active: s.is_active(),
            trials: trials
                .into_iter()
                .map(|t| portal_web::pages::QueueTrialRow {
                    id: t.id,
                    position: t.position,
                    robot: t.robot_id.map(|r| robots.get(&r).cloned().unwrap_or_else(|| format!("robot #{r}"))).unwrap_or_else(missing),
                    attempts: t.attempts,
                    result: t.reward_g.map(|r| format!("{r:.1} g")).unwrap_or_default(),
                    error: t.error,
                    requeueable: t.state.can_requeue(),
                    state: t.state.to_string(),
                })
                .collect(),
            name: s.name.clone(),
            task: s.task.clone(),
            state: s.state.to_string(),
            priority: s.priority,
        });
    }
    let link = |before: Option<i64>| {
        let mut parts = Vec::new();
        if show == QueueShow::All {
            parts.push("show=all".to_owned());
        }
        if let Some(t) = &task {
            parts.push(format!("task={t}"));
        }
        if let Some(o) = &owner {
            parts.push(serde_urlencoded::to_string([("owner", o)]).unwrap_or_default());
        }
        if let Some(b) = before {
            parts.push(format!("before={b}"));
        }
        if parts.is_empty() { "/admin/queue".to_owned() } else { format!("/admin/queue?{}", parts.join("&")) }
    };
    Ok(portal_web::pages::AdminQueuePage {
        layout: ctx.layout("Evaluation queue"),
        all: show == QueueShow::All,
        task: task.clone().unwrap_or_default(),
        tasks: portal_protocol::Task::ALL.iter().map(|t| t.as_str()).collect(),
        owner: owner.clone().unwrap_or_default(),
        first_page: q.before.is_none(),
        first_href: link(None),
        next_href: more.then(|| link(page.last().map(|s| s.id))),
        submissions: rows,
    })
}

pub async fn admin_grid(State(app): State<AppState>, ctx: RequestContext) -> AppResult<portal_web::pages::AdminGridPage> {
    let mut grids = Vec::new();
    for task in Task::ALL {
        let rows = app.store.trial_grid(task.as_str()).await?;
        grids.push((
            task.to_string(),
            rows.into_iter()
                .map(|c| portal_web::pages::GridRow {
                    position: c.position,
                    split: c.split,
                    target: c.target,
                    material: c.material,
                    location: c.location,
                    seed: c.seed,
                })
                .collect(),
        ));
    }
    Ok(portal_web::pages::AdminGridPage { layout: ctx.layout("Trial grid"), grids })
}

#[derive(serde::Deserialize)]
pub struct PriorityForm {
    priority: i64,
}

pub async fn admin_priority(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    crate::extract::PageForm(form): crate::extract::PageForm<PriorityForm>,
) -> AppResult<Response> {
    if !(-100..=100).contains(&form.priority) {
        return Err(AppError::Invalid("priority must be between -100 and 100".into()));
    }
    app.store.set_submission_priority(id, form.priority, AuditActor::user(me.id)).await?;
    app.signals.wake_scheduler();
    Ok(crate::context::redirect_with_flash(
        "/admin/queue",
        portal_web::FlashKind::Success,
        &format!("Submission #{id} now has priority {}.", form.priority),
    ))
}

#[derive(Debug, Default, serde::Deserialize)]
pub struct RequeueForm {
    /// `yes` once the admin saw what the re-run overwrites.
    #[serde(default)]
    confirm: String,
}

/// Re-queues an ended trial. One with a result is re-run only once the admin confirmed on a
/// page that names the result, video and board standing it overwrites.
pub async fn admin_requeue(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
    crate::extract::PageForm(form): crate::extract::PageForm<RequeueForm>,
) -> AppResult<Response> {
    let trial = app.store.trial(id).await?.ok_or_else(|| AppError::not_found("trial"))?;
    let has_result = trial.reward_g.is_some() || trial.episode_id.is_some();
    if has_result && form.confirm != "yes" {
        use axum::response::IntoResponse;
        let sub = app.store.submission(trial.submission_id).await?.ok_or_else(|| AppError::not_found("submission"))?;
        let mut lost = Vec::new();
        if let Some(r) = trial.reward_g {
            let outcome = match trial.success {
                Some(true) => ", a success",
                Some(false) => ", not a success",
                None => "",
            };
            lost.push(format!("its result: {r:.1} g{outcome} ({})", trial.state));
        } else {
            lost.push(format!("its outcome ({}: {})", trial.state, trial.error));
        }
        if trial.video.is_some() {
            lost.push("its evaluation video (the recording stays in the catalogue)".into());
        }
        if sub.state == portal_protocol::SubmissionState::Finished {
            lost.push(format!("the entry's place on the {} leaderboard until the trial has run again", sub.task));
        }
        let page = portal_web::pages::RequeueConfirmPage {
            layout: ctx.layout("Re-queue a trial?"),
            trial_id: trial.id,
            position: trial.position + 1,
            submission_id: sub.id,
            submission: sub.name,
            conditions: format!("{} · {} · {} · seed {}", trial.target, trial.material, trial.location, trial.seed),
            lost,
        };
        return Ok(page.into_response());
    }
    let trial = app.store.requeue_trial(id, AuditActor::user(me.id)).await?;
    app.signals.wake_scheduler();
    Ok(crate::context::redirect_with_flash(
        "/admin/queue",
        portal_web::FlashKind::Success,
        &format!("Trial {} of submission #{} is queued again.", trial.position + 1, trial.submission_id),
    ))
}
