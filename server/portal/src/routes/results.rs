//! Results for everyone: leaderboards (page, JSON, CSV, SVG chart), the home page's summary,
//! evaluation videos and the live event stream of a submission page.

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use portal_protocol::api::{Leaderboard, LeaderboardRow, PhysicsInfo};
use portal_protocol::{CellClass, Task};
use portal_web::pages::{LeaderboardPage, SortLink};
use serde::Deserialize;

use crate::app::AppState;
use crate::context::RequestContext;
use crate::error::{AppError, AppResult};
use crate::extract::{PathParams, QueryParams};
use crate::results::physics::Choice;
use crate::results::{Entry, Sort, View, chart, csv};
use crate::views::entry_view;

const PAGE_SIZE: usize = 50;
/// Entries side by side in the page's breakdown table (more would not fit a screen).
const BREAKDOWN_ENTRIES: usize = 4;

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardQuery {
    cell_class: Option<String>,
    /// An archived physics board: a fingerprint, `mixed` or `unrecorded`.
    physics: Option<String>,
    view: Option<View>,
    sort: Option<Sort>,
    order: Option<Order>,
    format: Option<Format>,
    chart: Option<chart::Kind>,
    page: Option<usize>,
    limit: Option<usize>,
    offset: Option<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Order {
    Asc,
    Desc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Format {
    Json,
    Csv,
}

impl BoardQuery {
    fn sort(&self) -> (Sort, bool) {
        let sort = self.sort.unwrap_or_default();
        let descending = match self.order {
            Some(o) => o == Order::Desc,
            None => sort.default_descending(),
        };
        (sort, descending)
    }
}

fn task_of(task: &str) -> AppResult<Task> {
    task.parse::<Task>().map_err(|_| AppError::not_found("task"))
}

/// The board a request names: its task and `?cell_class=` (the simulated class when absent),
/// which must be open for the task, every class open for the task (for tabs and links), and
/// the physics it shows: the current one, or the archived one `?physics=` names.
async fn board_of(app: &AppState, task: &str, q: &BoardQuery) -> AppResult<Chosen> {
    let task = task_of(task)?;
    let cell_class = match q.cell_class.as_deref().map(str::trim) {
        None | Some("") => CellClass::sim_default(),
        Some(c) => c.parse::<CellClass>().map_err(|_| AppError::not_found("board"))?,
    };
    let classes = app.leaderboards.cell_classes(app.store.as_ref(), task.as_str()).await?;
    if !classes.contains(&cell_class) {
        return Err(AppError::not_found("board"));
    }
    let boards = app.leaderboards.physics_boards(app.store.as_ref(), task.as_str(), &cell_class).await?;
    let choice = Choice::new(&cell_class, boards, q.physics.as_deref()).ok_or_else(|| AppError::not_found("board"))?;
    Ok(Chosen { task, cell_class, classes, choice })
}

/// What [`board_of`] chose.
struct Chosen {
    task: Task,
    cell_class: CellClass,
    classes: Vec<CellClass>,
    /// Which of its physics boards.
    choice: Choice,
}

/// What a leaderboard link shows: everything but the page number.
#[derive(Clone, Copy)]
struct Shown<'a> {
    cell_class: &'a CellClass,
    /// `?physics=`: an archived physics board.
    physics: Option<&'a str>,
    view: View,
    sort: Sort,
    descending: bool,
    chart: chart::Kind,
}

fn query_string(s: Shown<'_>, page: usize) -> String {
    let Shown { cell_class, physics, view, sort, descending, chart } = s;
    let mut q = vec![];
    if cell_class.as_str() != CellClass::SIM_DEFAULT {
        q.push(format!("cell_class={cell_class}"));
    }
    if let Some(p) = physics {
        q.push(format!("physics={p}"));
    }
    if view != View::All {
        q.push(format!("view={}", view.as_str()));
    }
    if sort != Sort::Rank || descending {
        q.push(format!("sort={}&order={}", sort.as_str(), if descending { "desc" } else { "asc" }));
    }
    if chart != chart::Kind::default() {
        q.push(format!("chart={}", chart.as_str()));
    }
    if page > 1 {
        q.push(format!("page={page}"));
    }
    if q.is_empty() { String::new() } else { format!("?{}", q.join("&")) }
}

/// `GET /leaderboard/{task}`. Anonymous visitors all see the same page but for their CSRF
/// token, so theirs is rendered once per board version and query (`page_cache.rs`).
pub async fn page(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(task): PathParams<String>,
    QueryParams(q): QueryParams<BoardQuery>,
    headers: HeaderMap,
) -> AppResult<Response> {
    use askama::Template;
    let chosen = board_of(&app, &task, &q).await?;
    let (task, cell_class, classes) = (chosen.task, &chosen.cell_class, &chosen.classes);
    let board = app.leaderboards.get_on(app.store.as_ref(), task.as_str(), cell_class, chosen.choice.physics.clone()).await?;
    let view = q.view.unwrap_or_default();
    let (sort, descending) = q.sort();
    let kind = q.chart.unwrap_or_default();
    let param = chosen.choice.param(&chosen.choice.physics);
    let shown_as = Shown { cell_class, physics: param.as_deref(), view, sort, descending, chart: kind };
    let shared = ctx.user().is_none() && ctx.flash.is_none();
    // The cache is the board's own; the open classes and the physics boards are in the key,
    // being the page's tabs and links.
    let key = shared.then(|| {
        let tabs: Vec<&str> = classes.iter().map(CellClass::as_str).collect();
        let listed = chosen.choice.listing(|_| String::new()).1;
        let physics: Vec<String> = listed.iter().map(|b| format!("{:?}:{}:{}", b.fingerprint, b.entries, b.current)).collect();
        format!("{}|{}|{}", query_string(shown_as, q.page.unwrap_or(1)), tabs.join(","), physics.join(","))
    });
    if let Some(page) = key.as_deref().and_then(|k| board.pages.get(k)) {
        return Ok(page.respond(&ctx.csrf, &headers));
    }
    let page = leaderboard_page(&ctx, &board, shown_as, q.page, &chosen, shared)?;
    let html = page.render().map_err(|e| AppError::Internal(e.into()))?;
    Ok(match key {
        Some(key) => board.pages.insert(key, &html).respond(&ctx.csrf, &headers),
        None => {
            let cache = if page.personal { "private, no-store" } else { crate::page_cache::CACHE_CONTROL };
            ([(header::CACHE_CONTROL, cache)], axum::response::Html(html)).into_response()
        }
    })
}

/// The leaderboard page as `ctx`'s viewer sees it; `shared`: rendered for every anonymous
/// visitor, with the CSRF marker for the token.
fn leaderboard_page(
    ctx: &RequestContext,
    board: &crate::results::Board,
    shown_as: Shown<'_>,
    page: Option<usize>,
    chosen: &Chosen,
    shared: bool,
) -> AppResult<LeaderboardPage> {
    let (task, classes) = (chosen.task, chosen.classes.as_slice());
    let base = format!("/leaderboard/{}", task.as_str());
    let (physics, physics_boards) = chosen.choice.listing(|p| {
        format!("{base}{}", query_string(Shown { physics: p, view: View::All, sort: Sort::Rank, descending: false, ..shown_as }, 1))
    });
    let viewer = ctx.user();
    let ranked = board.for_viewer(viewer);
    let Shown { cell_class, view, sort, descending, chart: kind, .. } = shown_as;
    let mut layout = ctx.layout(format!("Leaderboard: {} ({})", task.as_str(), cell_class.describe()));
    if shared {
        layout.csrf = crate::page_cache::csrf_marker().to_owned();
    }
    let sorted = ranked.sorted(view, sort, descending);
    let total = sorted.len();
    let pages = total.div_ceil(PAGE_SIZE).max(1);
    let page = page.unwrap_or(1).clamp(1, pages);
    let shown: Vec<&Entry> = sorted.iter().skip((page - 1) * PAGE_SIZE).take(PAGE_SIZE).copied().collect();
    let columns = Sort::ALL
        .iter()
        .map(|&s| {
            let label = match s {
                Sort::Rank => "Rank",
                Sort::Name => "Entry",
                Sort::Submitter => "Submitter",
                Sort::Reward => "Reward (mean ± std)",
                Sort::Success => "Success",
                Sort::Train => "Train locations",
                Sort::Test => "Test locations",
                Sort::Trials => "Trials",
                Sort::Date => "Finished",
            };
            // Clicking the current column flips its direction.
            let next_desc = if s == sort { !descending } else { s.default_descending() };
            let aria = if s != sort {
                "none"
            } else if descending {
                "descending"
            } else {
                "ascending"
            };
            SortLink { label, href: format!("{base}{}", query_string(Shown { sort: s, descending: next_desc, ..shown_as }, 1)), aria }
        })
        .collect();
    let api = format!("/api/v1/leaderboard/{}", task.as_str());
    let export_q = |fmt: &str| {
        let q = query_string(Shown { chart: chart::Kind::default(), ..shown_as }, 1);
        if q.is_empty() { format!("{api}?format={fmt}") } else { format!("{api}{q}&format={fmt}") }
    };
    Ok(LeaderboardPage {
        layout,
        success_threshold_g: task.success_threshold_g(),
        breakdown_paired: crate::evaluation::grid::targets_pair_materials(task),
        task: task.as_str().to_owned(),
        cell_class: cell_class.to_string(),
        cell_class_label: cell_class.describe(),
        cell_classes: classes
            .iter()
            .map(|c| {
                let href = format!(
                    "{base}{}",
                    query_string(
                        Shown { cell_class: c, physics: None, view: View::All, sort: Sort::Rank, descending: false, chart: kind },
                        1
                    )
                );
                (c.to_string(), c.describe(), href, c == cell_class)
            })
            .collect(),
        tasks: Task::ALL.iter().map(|t| (t.as_str(), *t == task)).collect(),
        best: view == View::Best,
        all_href: format!("{base}{}", query_string(Shown { view: View::All, ..shown_as }, 1)),
        best_href: format!("{base}{}", query_string(Shown { view: View::Best, ..shown_as }, 1)),
        columns,
        chart: chart::chart(task.as_str(), &shown, kind, chart::Layout::Wide),
        compact_chart: chart::chart(task.as_str(), &shown, kind, chart::Layout::Compact),
        reward_chart_href: format!("{base}{}#chart", query_string(Shown { chart: chart::Kind::Reward, ..shown_as }, page)),
        success_chart_href: format!("{base}{}#chart", query_string(Shown { chart: chart::Kind::Success, ..shown_as }, page)),
        standalone: false,
        rows: shown.iter().map(|e| entry_view(e, viewer)).collect(),
        personal: ranked.personal,
        withdrawn: board.withdrawn_for(viewer).iter().map(|e| entry_view(e, viewer)).collect(),
        breakdown: portal_web::pages::BoardBreakdown::new(
            shown.iter().take(BREAKDOWN_ENTRIES).map(|e| (e.label(), board.breakdown(e.row.submission_id))).collect(),
        ),
        comparable: crate::results::leaderboard::comparable(shown.iter().copied(), viewer, None),
        total,
        page,
        pages,
        prev_href: (page > 1).then(|| format!("{base}{}", query_string(shown_as, page - 1))),
        next_href: (page < pages).then(|| format!("{base}{}", query_string(shown_as, page + 1))),
        json_href: export_q("json"),
        csv_href: export_q("csv"),
        physics: physics.map(|p| physics_view(&p)),
        archived: chosen.choice.archived(),
        physics_boards: physics_boards.iter().map(physics_view).collect(),
    })
}

/// A physics board as the page names and links it.
fn physics_view(p: &PhysicsInfo) -> portal_web::pages::PhysicsView {
    let label = match (&p.fingerprint, &p.simulator) {
        (Some(f), _) if f == portal_store::MIXED_PHYSICS => "entries whose trials ran under several physics".to_owned(),
        (Some(f), Some(sim)) => format!("{sim} · physics {f}"),
        (Some(f), None) => format!("physics {f}"),
        (None, _) => "entries finished before physics was recorded".to_owned(),
    };
    portal_web::pages::PhysicsView { label, href: p.leaderboard_url.clone(), current: p.current, entries: p.entries }
}

/// `GET /leaderboard/{task}/chart.svg`: the chart of the first entries, for embedding.
pub async fn chart_svg(
    State(app): State<AppState>,
    PathParams(task): PathParams<String>,
    QueryParams(q): QueryParams<BoardQuery>,
) -> AppResult<Response> {
    use askama::Template;
    let chosen = board_of(&app, &task, &q).await?;
    let task = chosen.task;
    let board = app.leaderboards.get_on(app.store.as_ref(), task.as_str(), &chosen.cell_class, chosen.choice.physics.clone()).await?;
    let (sort, descending) = q.sort();
    // The embeddable chart is the public board's, whoever asks.
    let public = board.for_viewer(None);
    let sorted = public.sorted(q.view.unwrap_or_default(), sort, descending);
    let svg = portal_web::pages::ChartSvg {
        chart: chart::chart(task.as_str(), &sorted, q.chart.unwrap_or_default(), chart::Layout::Wide),
        standalone: true,
    }
    .render()
    .map_err(|e| AppError::Internal(e.into()))?;
    Ok(([(header::CONTENT_TYPE, "image/svg+xml; charset=utf-8"), (header::CACHE_CONTROL, "public, max-age=30")], svg).into_response())
}

/// The leaderboard (all rows unless `limit`/`offset` page it); `?format=csv` for CSV.
#[utoipa::path(get, path = "/api/v1/leaderboard/{task}", tag = "results",
    params(("task" = String, Path, description = "scooping or pouring"),
           ("cell_class" = Option<String>, Query, description = "the board's cell class, e.g. panda-real (default: panda-sim); 404 unless open"),
           ("physics" = Option<String>, Query, description = "a simulated board's archived physics: a fingerprint listed in physics_boards, mixed or unrecorded (default: the current physics); 404 for any other"),
           ("view" = Option<String>, Query, description = "all (default) or best (each submitter's best entry)"),
           ("sort" = Option<String>, Query, description = "rank, name, submitter, reward, success, train, test, trials or date"),
           ("order" = Option<String>, Query, description = "asc or desc"),
           ("format" = Option<String>, Query, description = "json (default) or csv"),
           ("limit" = Option<usize>, Query), ("offset" = Option<usize>, Query)),
    responses((status = 200, body = Leaderboard), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn api(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(task): PathParams<String>,
    QueryParams(q): QueryParams<BoardQuery>,
) -> AppResult<Response> {
    let chosen = board_of(&app, &task, &q).await?;
    let (task, cell_class) = (chosen.task, chosen.cell_class.clone());
    let board = app.leaderboards.get_on(app.store.as_ref(), task.as_str(), &cell_class, chosen.choice.physics.clone()).await?;
    let ranked = board.for_viewer(ctx.user());
    let view = q.view.unwrap_or_default();
    let (sort, descending) = q.sort();
    let rows: Vec<&LeaderboardRow> = ranked
        .sorted(view, sort, descending)
        .into_iter()
        .skip(q.offset.unwrap_or(0))
        .take(q.limit.unwrap_or(usize::MAX))
        .map(|e| &e.row)
        .collect();
    // A board with private entries is this caller's alone.
    let cache = (header::CACHE_CONTROL, if ranked.personal { "private, no-store" } else { "public, max-age=10" });
    if q.format == Some(Format::Csv) {
        let mut body = csv::header();
        for r in &rows {
            body.push_str(&csv::row(r));
        }
        let filename = format!("attachment; filename=\"leaderboard-{}-{}-{}.csv\"", task.as_str(), cell_class, view.as_str());
        let disposition = HeaderValue::from_str(&filename).map_err(|e| AppError::Internal(e.into()))?;
        return Ok((
            [
                (header::CONTENT_TYPE, HeaderValue::from_static("text/csv; charset=utf-8")),
                (header::CONTENT_DISPOSITION, disposition),
                (cache.0, HeaderValue::from_static(cache.1)),
            ],
            body,
        )
            .into_response());
    }
    let (physics, physics_boards) = chosen.choice.listing(|p| {
        let link =
            Shown { cell_class: &cell_class, physics: p, view: View::All, sort: Sort::Rank, descending: false, chart: Default::default() };
        format!("/api/v1/leaderboard/{}{}", task.as_str(), query_string(link, 1))
    });
    let board = Leaderboard {
        task: task.as_str().to_owned(),
        cell_class,
        cell_classes: chosen.classes.clone(),
        view: view.as_str().to_owned(),
        sort: format!("{} {}", sort.as_str(), if descending { "desc" } else { "asc" }),
        personal: ranked.personal,
        rows: rows.into_iter().cloned().collect(),
        // Never ranked: rank 0, as `Leaderboard::withdrawn` documents.
        withdrawn: board.withdrawn_for(ctx.user()).iter().map(|e| e.row.clone()).collect(),
        physics,
        physics_boards,
    };
    Ok(([cache], axum::Json(board)).into_response())
}

/// Every open board: the task and cell class a submission may choose.
#[utoipa::path(get, path = "/api/v1/boards", tag = "results", responses((status = 200, body = [portal_protocol::api::BoardInfo])))]
pub async fn boards(State(app): State<AppState>) -> AppResult<axum::Json<Vec<portal_protocol::api::BoardInfo>>> {
    let boards = app.store.boards().await?;
    Ok(axum::Json(
        boards
            .into_iter()
            .map(|b| portal_protocol::api::BoardInfo {
                leaderboard_url: format!("/api/v1/leaderboard/{}?cell_class={}", b.task, b.cell_class),
                task: b.task,
                cell_class: b.cell_class,
            })
            .collect(),
    ))
}

/// The trial's evaluation video (MP4, H.264), for the
/// submission's owner and admins, and for anyone when the submission is a baseline. The URL
/// carries only the trial id, so an anonymous entry's video names nobody. Range requests are
/// served so players can seek.
#[utoipa::path(get, path = "/api/v1/trials/{id}/video", tag = "results",
    params(("id" = i64, Path, description = "trial id"), ("Range" = Option<String>, Header, description = "one byte range, e.g. bytes=0-1023")),
    responses((status = 200, content_type = "video/mp4"), (status = 206, content_type = "video/mp4", description = "the requested range"),
               (status = 404, body = portal_protocol::api::ErrorBody, description = "no such trial or video, or not yours"), (status = 416, description = "the range is past the end")))]
pub async fn video(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams(id): PathParams<i64>,
    headers: HeaderMap,
) -> AppResult<Response> {
    let not_found = || AppError::not_found("video");
    let trial = app.store.trial(id).await?.ok_or_else(not_found)?;
    let sub = app.store.submission(trial.submission_id).await?.ok_or_else(not_found)?;
    if !crate::visibility::may_view_trial_video(ctx.user(), &sub, &trial) {
        return Err(not_found());
    }
    let episode = match &trial.episode_id {
        Some(e) => app.store.episode(e).await?.ok_or_else(not_found)?,
        None => return Err(not_found()),
    };
    let key = episode.recording.video_key.ok_or_else(not_found)?;
    let public = sub.baseline.is_some() && !crate::visibility::demonstrates_held_out(&sub, &trial);
    let cache = if public { "public, max-age=3600" } else { "private, max-age=3600" };
    let range = headers.get(header::RANGE).and_then(|v| v.to_str().ok());
    crate::spool::ranged(&app.blobs, &key, range, "video/mp4", cache, &format!("trial-{id}.mp4")).await
}

/// Server-sent events: one `status` event with the
/// submission's JSON (as `GET /api/v1/submissions/{id}`) at the start and after every change,
/// until the submission is done.
#[utoipa::path(get, path = "/api/v1/submissions/{id}/events", tag = "results",
    params(("id" = i64, Path, description = "submission id")),
    responses((status = 200, content_type = "text/event-stream", description = "`status` events carrying SubmissionStatus JSON"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn events(State(app): State<AppState>, ctx: RequestContext, PathParams(id): PathParams<i64>) -> AppResult<Response> {
    let sub = crate::visibility::submission(app.store.as_ref(), ctx.user(), id).await?;
    let first = crate::evaluation::status::status(app.status_sources(), &sub, ctx.user()).await?;
    let changes = app.signals.watch_results();
    struct S {
        app: AppState,
        viewer: Option<portal_store::User>,
        id: i64,
        last: String,
        pending: Option<String>,
        changes: tokio::sync::watch::Receiver<u64>,
        done: bool,
    }
    let json = serde_json::to_string(&first).expect("status serialises");
    let done = !sub.is_active() && sub.state != portal_protocol::SubmissionState::Validating;
    let state = S { app, viewer: ctx.user().cloned(), id, last: json.clone(), pending: Some(json), changes, done };
    let stream = futures::stream::unfold(state, |mut s| async move {
        loop {
            if let Some(p) = s.pending.take() {
                return Some((Ok::<Event, Infallible>(Event::default().event("status").data(p)), s));
            }
            if s.done {
                return None;
            }
            // Woken by this server's results; the timeout catches other servers' (and queue
            // positions moving).
            let _ = tokio::time::timeout(Duration::from_secs(3), s.changes.changed()).await;
            let Ok(Some(sub)) = s.app.store.submission(s.id).await else { return None };
            let Ok(status) = crate::evaluation::status::status(s.app.status_sources(), &sub, s.viewer.as_ref()).await else {
                continue;
            };
            let json = serde_json::to_string(&status).expect("status serialises");
            s.done = !sub.is_active();
            if json != s.last {
                s.last = json.clone();
                s.pending = Some(json);
            }
        }
    });
    let mut res = Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))).into_response();
    res.headers_mut().insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    Ok(res)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompareQuery {
    a: Option<i64>,
    b: Option<i64>,
}

impl CompareQuery {
    fn both(&self) -> AppResult<(i64, i64)> {
        self.a.zip(self.b).ok_or_else(|| AppError::Invalid("name two entries of one board: ?a=<submission id>&b=<submission id>".into()))
    }
}

/// Two entries of one board trial by trial, with the paired sign test the ranking uses.
#[utoipa::path(get, path = "/api/v1/compare", tag = "results",
    params(("a" = i64, Query, description = "a submission id"), ("b" = i64, Query, description = "another of the same board")),
    responses((status = 200, body = portal_protocol::api::Comparison), (status = 404, body = portal_protocol::api::ErrorBody),
               (status = 422, body = portal_protocol::api::ErrorBody, description = "the same entry twice, or entries of different boards")))]
pub async fn compare_api(
    State(app): State<AppState>,
    ctx: RequestContext,
    QueryParams(q): QueryParams<CompareQuery>,
) -> AppResult<axum::Json<portal_protocol::api::Comparison>> {
    let (a, b) = q.both()?;
    Ok(axum::Json(crate::results::breakdown::compare(app.store.as_ref(), ctx.user(), a, b).await?))
}

/// `GET /compare?a=&b=`. With one entry named, its page's picker of what to compare it with;
/// with none, the boards.
pub async fn compare_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    QueryParams(q): QueryParams<CompareQuery>,
) -> AppResult<Response> {
    use axum::response::Redirect;
    let (a, b) = match (q.a, q.b) {
        (Some(a), Some(b)) => (a, b),
        (Some(one), None) | (None, Some(one)) => return Ok(Redirect::to(&format!("/submissions/{one}#compare-form")).into_response()),
        (None, None) => return Ok(Redirect::to("/leaderboard").into_response()),
    };
    let c = crate::results::breakdown::compare(app.store.as_ref(), ctx.user(), a, b).await?;
    Ok(crate::views::compare_page(ctx.layout(format!("Compare {} and {}", c.a.name, c.b.name)), &c).into_response())
}
