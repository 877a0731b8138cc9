//! Episode recordings: uploads from workers, the catalogue (API and pages) and downloads.

use axum::Json;
use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::api::{EpisodeInfo, EpisodeReceipt};
use portal_protocol::dataset::{EpisodePage, EpisodeQuery};
use portal_protocol::worker::{Controller, SHA256_HEADER, ServerMessage};
use portal_store::AuditActor;
use portal_web::FlashKind;
use portal_web::datasets::{CataloguePage, EpisodePage as EpisodePageView};

use super::CurrentUser;
use crate::app::AppState;
use crate::context::{RequestContext, redirect_with_flash};
use crate::datasets::catalogue;
use crate::error::{AppError, AppResult};
use crate::extract::{PathParams, QueryParams};
use crate::workers::WorkerCommand;
use crate::{episodes, views};

/// Upload of one episode recording by the robot that made it.
#[utoipa::path(put, path = "/api/v1/worker/episodes/{id}", tag = "robots",
    params(("id" = String, Path, description = "episode UUID chosen by the worker"),
           ("x-content-sha256" = String, Header, description = "SHA-256 of the body, hex")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "the MCAP file"),
    responses(
        (status = 201, body = EpisodeReceipt, description = "stored and catalogued"),
        (status = 200, body = EpisodeReceipt, description = "already stored (a repeated upload)"),
        (status = 400, body = portal_protocol::api::ErrorBody, description = "bad id or digest header"),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "the id is taken by a different file"),
        (status = 413, body = portal_protocol::api::ErrorBody, description = "larger than max_episode_bytes"),
        (status = 422, body = portal_protocol::api::ErrorBody, description = "checksum mismatch or not an acceptable recording")))]
pub async fn upload(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<String>,
    headers: HeaderMap,
    body: Body,
) -> AppResult<Response> {
    let robot = ctx.robot().cloned().ok_or_else(|| AppError::Unauthorized("this needs a robot token".into()))?;
    let announced = headers.get(SHA256_HEADER).and_then(|v| v.to_str().ok());
    let (id, sha) = episodes::parse_upload_names(&id, announced)?;
    let length = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse().ok());
    match episodes::ingest(app.ingest(), &robot, &id, &sha, length, body).await {
        Ok((receipt, created)) => {
            tracing::info!(robot_id = robot.id, episode = %receipt.id, bytes = receipt.bytes, created, "episode uploaded");
            let status = if created { StatusCode::CREATED } else { StatusCode::OK };
            Ok((status, Json(receipt)).into_response())
        }
        Err(e) => {
            tracing::warn!(robot_id = robot.id, episode = %id, error = %e, "episode upload refused");
            Err(e)
        }
    }
}

/// The episode catalogue, newest first, in the caller's view: admins see every episode,
/// everyone else the episodes of published releases (and an operator their own takes).
#[utoipa::path(get, path = "/api/v1/episodes", tag = "episodes", params(EpisodeQuery),
    responses((status = 200, body = EpisodePage), (status = 400, body = portal_protocol::api::ErrorBody, description = "an unknown filter name or a malformed value")))]
pub async fn list(
    State(app): State<AppState>,
    ctx: RequestContext,
    QueryParams(q): QueryParams<EpisodeQuery>,
) -> AppResult<Json<EpisodePage>> {
    Ok(Json(catalogue::api_page(app.store.as_ref(), ctx.user(), &q).await?))
}

#[utoipa::path(get, path = "/api/v1/episodes/{id}", tag = "episodes",
    responses((status = 200, body = EpisodeInfo), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn show(State(app): State<AppState>, ctx: RequestContext, PathParams(id): PathParams<String>) -> AppResult<Json<EpisodeInfo>> {
    let e = crate::visibility::episode(app.store.as_ref(), ctx.user(), &id).await?;
    Ok(Json(catalogue::episode_info(&e)))
}

/// The MCAP master copy, streamed from the blob store.
#[utoipa::path(get, path = "/api/v1/episodes/{id}/recording", tag = "episodes",
    responses((status = 200, content_type = "application/octet-stream", description = "the MCAP file"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn recording(State(app): State<AppState>, ctx: RequestContext, PathParams(id): PathParams<String>) -> AppResult<Response> {
    let e = crate::visibility::episode(app.store.as_ref(), ctx.user(), &id).await?;
    let mut res = crate::spool::attachment(&app.blobs, &e.blob_key, "application/octet-stream", &format!("episode-{}.mcap", e.id)).await?;
    res.headers_mut().insert(SHA256_HEADER, HeaderValue::from_str(&e.sha256).expect("hex is header-safe"));
    Ok(res)
}

/// The episode's video (MP4, byte ranges honoured).
#[utoipa::path(get, path = "/api/v1/episodes/{id}/video", tag = "episodes",
    responses((status = 200, content_type = "video/mp4"), (status = 206, description = "the requested byte range"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn video(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<String>,
    headers: HeaderMap,
) -> AppResult<Response> {
    let e = crate::visibility::episode(app.store.as_ref(), ctx.user(), &id).await?;
    let key = e.recording.video_key.ok_or_else(|| AppError::not_found("video"))?;
    let range = headers.get(header::RANGE).and_then(|v| v.to_str().ok());
    crate::spool::ranged(&app.blobs, &key, range, "video/mp4", "private, max-age=3600", &format!("episode-{id}.mp4")).await
}

/// Admin: take an episode out of the catalogue (published releases keep their copies).
#[utoipa::path(delete, path = "/api/v1/episodes/{id}", tag = "episodes",
    responses((status = 204), (status = 404, body = portal_protocol::api::ErrorBody), (status = 409, body = portal_protocol::api::ErrorBody, description = "an evaluation trial or a validation set uses it")))]
pub async fn delete(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<String>,
) -> AppResult<StatusCode> {
    episodes::delete(app.store.as_ref(), &app.blobs, &id, &me).await?;
    Ok(StatusCode::NO_CONTENT)
}

pub async fn delete_form(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<String>,
) -> AppResult<Response> {
    Ok(match episodes::delete(app.store.as_ref(), &app.blobs, &id, &me).await {
        Ok(()) => redirect_with_flash("/episodes", FlashKind::Info, &format!("Episode {id} was removed from the catalogue.")),
        Err(e @ AppError::Conflict(_)) => redirect_with_flash(&format!("/episodes/{id}"), FlashKind::Error, &e.to_string()),
        Err(e) => return Err(e),
    })
}

async fn robot_names(app: &AppState) -> AppResult<std::collections::HashMap<i64, String>> {
    Ok(app.store.robots().await?.into_iter().map(|r| (r.id, r.name)).collect())
}

/// The catalogue page: the API's filters as a form, a video preview per episode.
pub async fn catalogue_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    QueryParams(q): QueryParams<EpisodeQuery>,
) -> AppResult<CataloguePage> {
    let (episodes, next) = catalogue::page(app.store.as_ref(), ctx.user(), &q).await?;
    let names = robot_names(&app).await?;
    let next_href = match next {
        Some(cursor) => {
            let query = serde_urlencoded::to_string(EpisodeQuery { cursor: Some(cursor), ..q.clone() })
                .map_err(|e| AppError::Internal(e.into()))?;
            Some(format!("/episodes?{query}"))
        }
        None => None,
    };
    let admin = ctx.user().is_some_and(|u| u.role == portal_protocol::Role::Admin);
    let scope = match ctx.user().map(|u| u.role) {
        Some(portal_protocol::Role::Admin) => "Every episode on this portal",
        Some(portal_protocol::Role::Operator) => "Episodes of published releases and your own takes",
        _ => "Episodes of published releases (evaluation rollouts and unreleased recordings stay with administrators)",
    };
    Ok(CataloguePage {
        layout: ctx.layout("Episodes"),
        filters: views::filter_values(&q),
        tasks: portal_protocol::Task::ALL.iter().map(|t| t.as_str()).collect(),
        sources: portal_protocol::EpisodeSource::ALL.iter().map(|s| s.as_str()).collect(),
        episodes: episodes.iter().map(|e| views::catalogue_row(e, names.get(&e.robot_id).cloned().unwrap_or_default())).collect(),
        next_href,
        admin,
        scope,
    })
}

pub async fn episode_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<String>,
) -> AppResult<EpisodePageView> {
    let e = crate::visibility::episode(app.store.as_ref(), ctx.user(), &id).await?;
    let robot = app.store.robot(e.robot_id).await?.map(|r| r.name).unwrap_or_default();
    let metadata: std::collections::BTreeMap<String, String> = serde_json::from_str(&e.metadata).unwrap_or_default();
    Ok(EpisodePageView {
        layout: ctx.layout(format!("Episode {}", &e.id[..8.min(e.id.len())])),
        row: views::catalogue_row(&e, robot),
        metadata: metadata.into_iter().collect(),
        sha256: e.sha256.clone(),
        admin: ctx.user().is_some_and(|u| u.role == portal_protocol::Role::Admin),
    })
}

/// Admin: ask a simulated cell to record a scripted-expert demonstration.
pub async fn request_demo(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<i64>,
) -> AppResult<Response> {
    let robot = app.store.robot(id).await?.ok_or_else(|| AppError::not_found("robot"))?;
    let to = format!("/admin/robots/{id}");
    let Some(task) = robot.task_list().first().copied() else {
        return Ok(redirect_with_flash(&to, FlashKind::Error, "This robot is registered for no task."));
    };
    if !robot.sim {
        return Ok(redirect_with_flash(&to, FlashKind::Error, "Scripted demonstrations run on simulated cells only."));
    }
    let seed = rand::random::<u32>() as u64;
    let conditions = episodes::demo::training_conditions(task, seed);
    let said = format!("{} · {} · {} · seed {seed}", conditions.target, conditions.material, conditions.location);
    let msg = ServerMessage::RecordEpisode { request_id: portal_store::now_millis() as u64, controller: Controller::Expert, conditions };
    if app.workers.send(id, WorkerCommand::Send(msg)) {
        app.store.record_audit(AuditActor::user(me.id), "robot.demonstration", &robot.audit_target(), &said).await?;
        Ok(redirect_with_flash(
            &to,
            FlashKind::Info,
            &format!("{} is recording an expert demonstration ({said}); it appears under Episodes when uploaded.", robot.name),
        ))
    } else {
        Ok(redirect_with_flash(
            &to,
            FlashKind::Error,
            &format!("{} is not connected to this server; start its worker and try again.", robot.name),
        ))
    }
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReviewQuery {
    #[serde(default)]
    state: Option<String>,
    #[serde(default)]
    task: Option<String>,
    #[serde(default)]
    id: Option<String>,
}

/// Admin: the review queue of one state, and one episode of it with its video, command trace
/// and quality metrics.
pub async fn review_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    QueryParams(q): QueryParams<ReviewQuery>,
) -> AppResult<portal_web::datasets::ReviewPage> {
    review_at(app, ctx, me, q, views::ReviewPlace::Admin).await
}

/// An operator's reviewer's review page: the takes of the operators they review.
pub async fn reviewer_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    QueryParams(q): QueryParams<ReviewQuery>,
) -> AppResult<portal_web::datasets::ReviewPage> {
    review_at(app, ctx, me, q, views::ReviewPlace::Reviewer).await
}

async fn review_at(
    app: AppState,
    ctx: RequestContext,
    me: portal_store::User,
    q: ReviewQuery,
    place: views::ReviewPlace,
) -> AppResult<portal_web::datasets::ReviewPage> {
    use portal_protocol::{ReviewState, Task};
    let state: ReviewState = match q.state.as_deref().filter(|s| !s.is_empty()) {
        Some(s) => s.parse().map_err(|e: portal_protocol::UnknownValue| AppError::BadRequest(e.to_string()))?,
        None => ReviewState::NeedsReview,
    };
    let task: Option<Task> = match q.task.as_deref().filter(|s| !s.is_empty()) {
        Some(t) => Some(t.parse().map_err(AppError::BadRequest)?),
        None => None,
    };
    let task_name = task.map(|t| t.to_string());
    let reviewing = episodes::review::open(app.store.as_ref(), &app.blobs, &me, state, task_name.as_deref(), q.id.as_deref()).await?;
    Ok(views::review_page(ctx.layout("Review"), place, state, task, reviewing))
}

#[derive(Debug, serde::Deserialize)]
pub struct ReviewForm {
    #[serde(default)]
    state: String,
    #[serde(default)]
    note: String,
    /// The queue the decision was made from, and the episode to show next.
    #[serde(default)]
    queue: String,
    #[serde(default)]
    task: String,
    #[serde(default)]
    next: String,
}

/// Admin: a decision from the review page; back to the queue at the next episode.
pub async fn review_form(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<String>,
    crate::extract::PageForm(form): crate::extract::PageForm<ReviewForm>,
) -> AppResult<Response> {
    decide_from(app, me, id, form, views::ReviewPlace::Admin).await
}

/// A decision on an operator's reviewer's page.
pub async fn reviewer_form(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<String>,
    crate::extract::PageForm(form): crate::extract::PageForm<ReviewForm>,
) -> AppResult<Response> {
    decide_from(app, me, id, form, views::ReviewPlace::Reviewer).await
}

async fn decide_from(
    app: AppState,
    me: portal_store::User,
    id: String,
    form: ReviewForm,
    place: views::ReviewPlace,
) -> AppResult<Response> {
    let state: portal_protocol::ReviewState =
        form.state.parse().map_err(|e: portal_protocol::UnknownValue| AppError::Invalid(e.to_string()))?;
    let queue: portal_protocol::ReviewState = form.queue.parse().unwrap_or(portal_protocol::ReviewState::NeedsReview);
    let mut back = vec![("state", queue.as_str().to_owned())];
    if form.task.parse::<portal_protocol::Task>().is_ok() {
        back.push(("task", form.task.clone()));
    }
    let stay = serde_urlencoded::to_string([back.clone(), vec![("id", id.clone())]].concat()).expect("text pairs encode");
    if uuid::Uuid::parse_str(&form.next).is_ok() {
        back.push(("id", form.next.clone()));
    }
    let to = format!("{}?{}", place.base(), serde_urlencoded::to_string(back).expect("text pairs encode"));
    match episodes::review::decide(app.store.as_ref(), &id, state, &form.note, &me, portal_store::now_millis()).await {
        Ok(e) => {
            Ok(redirect_with_flash(&to, FlashKind::Success, &format!("Episode {}: {}.", &e.id[..8.min(e.id.len())], e.review.label())))
        }
        Err(err @ (AppError::ReviewRefused(_) | AppError::Invalid(_))) => {
            Ok(redirect_with_flash(&format!("{}?{stay}", place.base()), FlashKind::Error, &err.to_string()))
        }
        Err(err) => Err(err),
    }
}

/// Set an episode's review state (admins; an operator's reviewer for that operator's takes).
/// Releases take accepted episodes only.
#[utoipa::path(post, path = "/api/v1/episodes/{id}/review", tag = "episodes", request_body = portal_protocol::dataset::ReviewDecision,
    responses((status = 200, body = EpisodeInfo),
        (status = 403, body = portal_protocol::api::ErrorBody, description = "one's own take"),
        (status = 404, body = portal_protocol::api::ErrorBody),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "accepting an episode that failed QA"),
        (status = 422, body = portal_protocol::api::ErrorBody, description = "an unknown state or a note over 500 characters")))]
pub async fn api_review(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    PathParams(id): PathParams<String>,
    crate::extract::ApiJson(d): crate::extract::ApiJson<portal_protocol::dataset::ReviewDecision>,
) -> AppResult<Json<EpisodeInfo>> {
    let e = episodes::review::decide(app.store.as_ref(), &id, d.state, &d.note, &me, portal_store::now_millis()).await?;
    Ok(Json(catalogue::episode_info(&e)))
}
