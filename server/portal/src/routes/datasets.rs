//! Dataset releases: the public list and release pages, file downloads, the JSON API and the
//! admin's release form.

use axum::Json;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use portal_protocol::dataset::{DatasetCard, EpisodeQuery, ManifestFile, NewRelease, ReleaseEpisodeInfo, ReleaseInfo, ReleaseManifest};
use portal_protocol::{EpisodeSource, ReleaseState, Role, Task};
use portal_store::Release;
use portal_web::FlashKind;
use portal_web::datasets::{AdminDatasetsPage, CardSection, DatasetsPage, FileRow, ReleaseFormValues, ReleasePage, StarterRow};
use portal_web::pages::FormErrors;

use super::CurrentUser;
use crate::app::AppState;
use crate::context::{RequestContext, redirect_with_flash};
use crate::error::{AppError, AppResult};
use crate::extract::{ApiJson, PathParams};
use crate::{datasets, views};

fn is_admin(ctx: &RequestContext) -> bool {
    ctx.user().is_some_and(|u| u.role == Role::Admin)
}

/// A release by name and version: published ones for everyone, the rest for admins only.
async fn find(app: &AppState, ctx: &RequestContext, name: &str, version: &str) -> AppResult<Release> {
    let missing = || {
        crate::datasets::starter::not_published_yet(&app.starter_progress, app.config.starter_demos, name, version)
            .map_or_else(|| AppError::not_found("release"), AppError::NotFound)
    };
    let r = match app.store.release(name, version).await? {
        Some(r) => r,
        // Admins also see the newest failed build of it, with its reason.
        None if is_admin(ctx) => {
            app.store.releases(true).await?.into_iter().find(|r| r.name == name && r.version == version).ok_or_else(missing)?
        }
        None => return Err(missing()),
    };
    if r.state == ReleaseState::Published || is_admin(ctx) { Ok(r) } else { Err(missing()) }
}

pub async fn page(State(app): State<AppState>, ctx: RequestContext) -> AppResult<DatasetsPage> {
    let admin = is_admin(&ctx);
    let all = app.store.releases(admin).await?;
    let (published, others): (Vec<&Release>, Vec<&Release>) = all.iter().partition(|r| r.state == ReleaseState::Published);
    let starter = app.starter_progress.get().unwrap_or_default();
    Ok(DatasetsPage {
        layout: ctx.layout("Datasets"),
        releases: published.into_iter().map(views::release_row).collect(),
        building: others.into_iter().map(views::release_row).collect(),
        starter: starter.into_iter().map(|(task, recorded, wanted)| StarterRow { task: task.to_string(), recorded, wanted }).collect(),
        starter_version: crate::datasets::starter::VERSION,
        starter_note: app.starter_progress.describe().unwrap_or_default(),
        admin,
    })
}

pub async fn release_page(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams((name, version)): PathParams<(String, String)>,
) -> AppResult<ReleasePage> {
    let r = find(&app, &ctx, &name, &version).await?;
    let info = views::release_info(&r);
    let files = app.store.release_files(r.id).await?;
    let changelog = info.changelog.clone().unwrap_or_default();
    let base = views::release_href(&r);
    let download_script = format!(
        "mkdir -p {name}-{version} && cd {name}-{version}\ncurl -fsSL {origin}{base}/SHA256SUMS -o SHA256SUMS\nawk '{{print $2}}' SHA256SUMS | while read f; do curl -fsSL --create-dirs -o \"$f\" \"{origin}{base}/files/$f\"; done\nsha256sum -c SHA256SUMS",
        origin = app.config.public_url.trim_end_matches('/'),
    );
    Ok(ReleasePage {
        layout: ctx.layout(format!("{} {}", r.name, r.version)),
        published: r.state == ReleaseState::Published,
        sections: info.card.sections().iter().map(|(t, x)| CardSection { title: (*t).into(), text: (*x).into() }).collect(),
        stats: views::stat_rows(&info),
        previous: changelog.previous,
        added: changelog.added,
        removed: changelog.removed,
        files: files
            .iter()
            .map(|f| FileRow {
                path: f.path.clone(),
                href: views::release_file_href(&r, &f.path),
                size: views::fmt_bytes(f.bytes),
                sha256: f.sha256.clone(),
            })
            .collect(),
        manifest_href: format!("/api/v1/datasets/{}/{}", r.name, r.version),
        sums_href: format!("{base}/SHA256SUMS"),
        catalogue_href: format!("/episodes?release={}%40{}", r.name, r.version),
        validation_percent: info.selection.validation_percent,
        download_script,
        row: views::release_row(&r),
    })
}

fn content_type(path: &str) -> &'static str {
    match path.rsplit_once('.').map(|(_, ext)| ext) {
        Some("parquet") => "application/vnd.apache.parquet",
        Some("json") => "application/json",
        Some("mp4") => "video/mp4",
        Some("md") => "text/markdown; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// One file of a published release, streamed from the blob store; byte ranges honoured.
#[utoipa::path(get, path = "/datasets/{name}/{version}/files/{path}", tag = "datasets",
    params(("name" = String, Path), ("version" = String, Path), ("path" = String, Path, description = "a path from the manifest")),
    responses((status = 200, description = "the file"), (status = 206, description = "the requested byte range"), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn file(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams((name, version, path)): PathParams<(String, String, String)>,
    headers: HeaderMap,
) -> AppResult<Response> {
    let r = find(&app, &ctx, &name, &version).await?;
    if r.state != ReleaseState::Published {
        return Err(AppError::not_found("file"));
    }
    let f = app.store.release_file(r.id, &path).await?.ok_or_else(|| AppError::not_found("file"))?;
    let range = headers.get(header::RANGE).and_then(|v| v.to_str().ok());
    let filename = f.path.rsplit('/').next().unwrap_or("file").to_owned();
    // Published files never change: they may be cached for good.
    let mut res =
        crate::spool::ranged(&app.blobs, &f.blob_key, range, content_type(&f.path), "public, max-age=31536000, immutable", &filename)
            .await?;
    res.headers_mut().insert("x-content-sha256", HeaderValue::from_str(&f.sha256).expect("hex is header-safe"));
    Ok(res)
}

/// `sha256sum -c` input for every file of a published release.
pub async fn sums(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams((name, version)): PathParams<(String, String)>,
) -> AppResult<Response> {
    let r = find(&app, &ctx, &name, &version).await?;
    if r.state != ReleaseState::Published {
        return Err(AppError::not_found("file"));
    }
    let text: String = app.store.release_files(r.id).await?.iter().map(|f| format!("{}  {}\n", f.sha256, f.path)).collect();
    Ok(([(header::CONTENT_TYPE, "text/plain; charset=utf-8")], text).into_response())
}

/// Published releases, newest first (admins also see builds in progress and failed ones).
#[utoipa::path(get, path = "/api/v1/datasets", tag = "datasets", responses((status = 200, body = [ReleaseInfo])))]
pub async fn api_list(State(app): State<AppState>, ctx: RequestContext) -> AppResult<Json<Vec<ReleaseInfo>>> {
    Ok(Json(app.store.releases(is_admin(&ctx)).await?.iter().map(views::release_info).collect()))
}

/// A release with its manifest: every file with size, SHA-256 and address, every episode with
/// its split.
#[utoipa::path(get, path = "/api/v1/datasets/{name}/{version}", tag = "datasets",
    responses((status = 200, body = ReleaseManifest), (status = 404, body = portal_protocol::api::ErrorBody)))]
pub async fn api_show(
    State(app): State<AppState>,
    ctx: RequestContext,
    PathParams((name, version)): PathParams<(String, String)>,
) -> AppResult<Json<ReleaseManifest>> {
    let r = find(&app, &ctx, &name, &version).await?;
    let files = app.store.release_files(r.id).await?;
    let episodes = app.store.release_episodes(r.id).await?;
    Ok(Json(ReleaseManifest {
        files: files
            .iter()
            .map(|f| ManifestFile {
                path: f.path.clone(),
                bytes: f.bytes as u64,
                sha256: f.sha256.clone(),
                url: views::release_file_href(&r, &f.path),
            })
            .collect(),
        split_episodes: episodes
            .into_iter()
            .map(|e| ReleaseEpisodeInfo {
                index: e.position,
                id: e.episode_id,
                split: e.split,
                task: e.task,
                source: e.source,
                target: e.target,
                material: e.material,
                location: e.location,
                success: e.success,
                reward_g: e.reward_g,
                steps: e.steps,
                sha256: e.sha256,
            })
            .collect(),
        release: views::release_info(&r),
    }))
}

/// Admin: build a release; answers at once with the building release (follow its progress
/// at its URL).
#[utoipa::path(post, path = "/api/v1/datasets", tag = "datasets", request_body = NewRelease,
    responses(
        (status = 202, body = ReleaseInfo, description = "building"),
        (status = 409, body = portal_protocol::api::ErrorBody, description = "this name and version exists or is being built"),
        (status = 422, body = portal_protocol::api::ErrorBody, description = "invalid name, version, licence or card; an empty selection; a held-out condition")))]
pub async fn api_create(
    State(app): State<AppState>,
    CurrentUser(me): CurrentUser,
    ApiJson(new): ApiJson<NewRelease>,
) -> AppResult<Response> {
    let r = datasets::start(&app.builder(), Some(&me), new).await?;
    let mut res = (StatusCode::ACCEPTED, Json(views::release_info(&r))).into_response();
    res.headers_mut()
        .insert(header::LOCATION, HeaderValue::from_str(&format!("/api/v1/datasets/{}/{}", r.name, r.version)).expect("ascii"));
    Ok(res)
}

const SECTIONS: [(&str, &str); 7] = [
    ("motivation", "Motivation"),
    ("composition", "Composition"),
    ("collection_process", "Collection process"),
    ("preprocessing", "Preprocessing"),
    ("uses", "Uses"),
    ("distribution", "Distribution"),
    ("maintenance", "Maintenance"),
];

fn blank_form() -> ReleaseFormValues {
    let card = datasets::starter::card();
    let texts =
        [card.motivation, card.composition, card.collection_process, card.preprocessing, card.uses, card.distribution, card.maintenance];
    ReleaseFormValues {
        license: "CC-BY-4.0".into(),
        sections: SECTIONS.iter().zip(texts).map(|((n, t), x)| (*n, *t, x)).collect(),
        validation_percent: datasets::DEFAULT_VALIDATION_PERCENT.to_string(),
        ..Default::default()
    }
}

async fn admin_view(app: &AppState, ctx: &RequestContext, form: ReleaseFormValues, errors: FormErrors) -> AppResult<AdminDatasetsPage> {
    Ok(AdminDatasetsPage {
        layout: ctx.layout("Datasets"),
        releases: app.store.releases(true).await?.iter().map(views::release_row).collect(),
        form,
        errors,
        tasks: Task::ALL.iter().map(|t| t.as_str()).collect(),
        sources: EpisodeSource::ALL.iter().map(|s| s.as_str()).collect(),
    })
}

pub async fn admin_page(State(app): State<AppState>, ctx: RequestContext) -> AppResult<AdminDatasetsPage> {
    admin_view(&app, &ctx, blank_form(), FormErrors::default()).await
}

/// The form, parsed by hand (a card is seven text areas, the filter a handful of fields).
fn parse_form(body: &[u8]) -> ReleaseFormValues {
    let mut f = blank_form();
    for s in &mut f.sections {
        s.2.clear();
    }
    f.license.clear();
    f.validation_percent.clear();
    let cap = |v: &str, n: usize| v.chars().take(n).collect::<String>();
    for (k, v) in url::form_urlencoded::parse(body) {
        match &*k {
            "name" => f.name = cap(&v, 100),
            "version" => f.version = cap(&v, 100),
            "license" => f.license = cap(&v, 200),
            "only_included" => f.only_included = v == "on",
            "include" => f.include = cap(&v, 400_000),
            "exclude" => f.exclude = cap(&v, 400_000),
            "validation_percent" => f.validation_percent = cap(&v, 10),
            "task" => f.filters.task = cap(&v, 40),
            "source" => f.filters.source = cap(&v, 40),
            "material" => f.filters.material = cap(&v, 200),
            "location" => f.filters.location = cap(&v, 200),
            "target" => f.filters.target = cap(&v, 200),
            "actor" => f.filters.actor = cap(&v, 200),
            "from" => f.filters.from = cap(&v, 20),
            "to" => f.filters.to = cap(&v, 20),
            other => {
                if let Some(s) = f.sections.iter_mut().find(|s| s.0 == other) {
                    s.2 = cap(&v, datasets::MAX_CARD_SECTION + 1);
                }
            }
        }
    }
    f
}

fn to_request(f: &ReleaseFormValues) -> Result<NewRelease, String> {
    let text = |name: &str| f.sections.iter().find(|s| s.0 == name).map(|s| s.2.clone()).unwrap_or_default();
    let filter = if f.only_included {
        None
    } else {
        let fields: serde_json::Map<String, serde_json::Value> = [
            ("task", &f.filters.task),
            ("source", &f.filters.source),
            ("material", &f.filters.material),
            ("location", &f.filters.location),
            ("target", &f.filters.target),
            ("actor", &f.filters.actor),
            ("from", &f.filters.from),
            ("to", &f.filters.to),
        ]
        .into_iter()
        .filter(|(_, v)| !v.trim().is_empty())
        .map(|(k, v)| (k.to_owned(), serde_json::Value::String(v.trim().to_owned())))
        .collect();
        Some(serde_json::from_value::<EpisodeQuery>(serde_json::Value::Object(fields)).map_err(|e| format!("the filter: {e}"))?)
    };
    let ids = |s: &str| s.split(|c: char| c.is_whitespace() || c == ',').filter(|x| !x.is_empty()).map(str::to_owned).collect::<Vec<_>>();
    let validation_percent = match f.validation_percent.trim() {
        "" => None,
        v => Some(v.parse::<u8>().map_err(|_| "the validation share is a whole number from 1 to 50".to_string())?),
    };
    Ok(NewRelease {
        name: f.name.trim().to_owned(),
        version: f.version.trim().to_owned(),
        license: f.license.trim().to_owned(),
        card: DatasetCard {
            motivation: text("motivation"),
            composition: text("composition"),
            collection_process: text("collection_process"),
            preprocessing: text("preprocessing"),
            uses: text("uses"),
            distribution: text("distribution"),
            maintenance: text("maintenance"),
        },
        filter,
        include: ids(&f.include),
        exclude: ids(&f.exclude),
        validation_percent,
    })
}

pub async fn admin_create(
    State(app): State<AppState>,
    ctx: RequestContext,
    CurrentUser(me): CurrentUser,
    body: Bytes,
) -> AppResult<Response> {
    let form = parse_form(&body);
    let outcome = match to_request(&form) {
        Ok(new) => datasets::start(&app.builder(), Some(&me), new).await.map_err(|e| (e.status(), e.to_string())),
        Err(why) => Err((StatusCode::UNPROCESSABLE_ENTITY, why)),
    };
    match outcome {
        Ok(r) => Ok(redirect_with_flash(
            &views::release_href(&r),
            FlashKind::Info,
            &format!(
                "Building {} {} from {} episodes; it is published when the build finishes.",
                r.name,
                r.version,
                r.progress_total.max(0)
            ),
        )),
        Err((status, why)) if status.is_client_error() => {
            let mut errors = FormErrors::default();
            errors.add("release", why);
            let mut res = admin_view(&app, &ctx, form, errors).await?.into_response();
            *res.status_mut() = status;
            Ok(res)
        }
        Err((_, why)) => Err(AppError::Internal(anyhow::anyhow!(why))),
    }
}
