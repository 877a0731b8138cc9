//! The episode catalogue's query language (`GET /api/v1/episodes`, `/episodes`, a release's
//! filter): an [`EpisodeQuery`] becomes a store [`EpisodeFilter`] with the viewer's visibility
//! (`visibility::episodes_seen_by`).

use chrono::NaiveDate;
use portal_protocol::ReleaseState;
use portal_protocol::dataset::{EpisodePage, EpisodeQuery};
use portal_store::{Episode, EpisodeFilter, EpisodeVisibility, Store, User};

use crate::error::{AppError, AppResult};

pub const DEFAULT_PAGE: i64 = 50;
pub const MAX_PAGE: i64 = 500;

/// `YYYY-MM-DD` as Unix milliseconds at 00:00 UTC.
fn day_start(field: &str, value: &str) -> AppResult<i64> {
    let day = NaiveDate::parse_from_str(value, "%Y-%m-%d")
        .map_err(|_| AppError::BadRequest(format!("`{field}` must be a date as YYYY-MM-DD, not {value:?}")))?;
    Ok(day.and_hms_opt(0, 0, 0).expect("midnight exists").and_utc().timestamp_millis())
}

/// A page cursor is the `(created_at, id)` of the last episode of the previous page.
pub fn cursor_of(e: &Episode) -> String {
    format!("{}.{}", e.created_at, e.id)
}

pub fn parse_cursor(c: &str) -> AppResult<(i64, String)> {
    let bad = || AppError::BadRequest("`cursor` is not one this server gave out; start again without it".into());
    let (at, id) = c.split_once('.').ok_or_else(bad)?;
    let at = at.parse::<i64>().map_err(|_| bad())?;
    if id.is_empty() || id.len() > 64 || !id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-') {
        return Err(bad());
    }
    Ok((at, id.to_owned()))
}

/// The store filter for `q` in `viewer`'s view; a release named `name@version` must be
/// published.
pub async fn filter(store: &dyn Store, viewer: Option<&User>, q: &EpisodeQuery) -> AppResult<EpisodeFilter> {
    filter_seen_by(store, crate::visibility::episodes_seen_by(viewer), q).await
}

/// [`filter`] in the view given directly (a release takes from every episode, as admins see them).
pub async fn filter_seen_by(store: &dyn Store, visibility: EpisodeVisibility, q: &EpisodeQuery) -> AppResult<EpisodeFilter> {
    let limit = q.limit.unwrap_or(DEFAULT_PAGE);
    if !(1..=MAX_PAGE).contains(&limit) {
        return Err(AppError::BadRequest(format!("`limit` must be between 1 and {MAX_PAGE}")));
    }
    let range = |name: &str, lo: Option<f64>, hi: Option<f64>| match (lo, hi) {
        (Some(a), Some(b)) if a > b => Err(AppError::BadRequest(format!("`{name}_min` is above `{name}_max`"))),
        (Some(x), _) | (_, Some(x)) if !x.is_finite() => Err(AppError::BadRequest(format!("`{name}` bounds must be finite numbers"))),
        _ => Ok(()),
    };
    range("reward", q.reward_min, q.reward_max)?;
    range("steps", q.steps_min.map(|s| s as f64), q.steps_max.map(|s| s as f64))?;
    let created_from = q.from.as_deref().map(|d| day_start("from", d)).transpose()?;
    // `to` is inclusive: the whole day.
    let created_before = q.to.as_deref().map(|d| day_start("to", d).map(|ms| ms + 86_400_000)).transpose()?;
    let release_id = match q.release.as_deref() {
        None => None,
        Some(r) => {
            let (name, version) =
                r.split_once('@').ok_or_else(|| AppError::BadRequest("`release` is name@version, e.g. toto-sim@1.0.0".into()))?;
            let found = store.release(name, version).await?.filter(|r| r.state == ReleaseState::Published);
            Some(found.ok_or_else(|| AppError::NotFound(format!("no published release {name} {version}")))?.id)
        }
    };
    let (robot_id, robot_name) = match q.robot.as_deref() {
        Some(r) => match r.parse::<i64>() {
            Ok(id) => (Some(id), None),
            Err(_) => (None, Some(r.to_owned())),
        },
        None => (None, None),
    };
    Ok(EpisodeFilter {
        task: q.task.map(|t| t.to_string()),
        cell_class: q.cell_class.as_ref().map(|c| c.as_str().to_owned()),
        robot_id,
        robot_name,
        target: q.target.clone(),
        material: q.material.clone(),
        location: q.location.clone(),
        source: q.source,
        takes_only: false,
        success: q.success,
        reward_min: q.reward_min,
        reward_max: q.reward_max,
        steps_min: q.steps_min,
        steps_max: q.steps_max,
        actor: q.actor.clone(),
        qa_status: q.qa,
        review: q.review,
        created_from,
        created_before,
        operator_id: None,
        reviewer_id: None,
        release_id,
        visibility,
        after: q.cursor.as_deref().map(parse_cursor).transpose()?,
        limit,
    })
}

/// One page of the catalogue and the cursor of the next (when there may be one).
pub async fn page(store: &dyn Store, viewer: Option<&User>, q: &EpisodeQuery) -> AppResult<(Vec<Episode>, Option<String>)> {
    let filter = filter(store, viewer, q).await?;
    let limit = filter.limit as usize;
    let episodes = store.episodes(filter).await?;
    let next = if episodes.len() == limit { episodes.last().map(cursor_of) } else { None };
    Ok((episodes, next))
}

pub async fn api_page(store: &dyn Store, viewer: Option<&User>, q: &EpisodeQuery) -> AppResult<EpisodePage> {
    let (episodes, next_cursor) = page(store, viewer, q).await?;
    Ok(EpisodePage { episodes: episodes.iter().map(episode_info).collect(), next_cursor })
}

/// Every episode matching `filter` (all pages), up to `cap`; `Err` when there are more.
pub async fn all(store: &dyn Store, filter: EpisodeFilter, cap: usize) -> AppResult<Vec<Episode>> {
    let mut out: Vec<Episode> = Vec::new();
    let mut over = false;
    each_page(store, filter, |page| {
        out.extend(page);
        over = out.len() > cap;
        !over
    })
    .await?;
    if over {
        return Err(AppError::Invalid(format!("the selection holds more than {cap} episodes; narrow the filter")));
    }
    Ok(out)
}

/// Hands every match of `filter` to `f` in pages of 1000, newest first, until `f` says stop
/// (`false`) or the matches end.
pub async fn each_page(store: &dyn Store, mut filter: EpisodeFilter, mut f: impl FnMut(Vec<Episode>) -> bool) -> AppResult<()> {
    filter.limit = 1000;
    loop {
        let page = store.episodes(filter.clone()).await?;
        let full = page.len() as i64 == filter.limit;
        filter.after = page.last().map(|e| (e.created_at, e.id.clone()));
        if !f(page) || !full {
            return Ok(());
        }
    }
}

/// An episode as the catalogue API lists it.
pub fn episode_info(e: &portal_store::Episode) -> portal_protocol::api::EpisodeInfo {
    portal_protocol::api::EpisodeInfo {
        id: e.id.clone(),
        robot_id: e.robot_id,
        task: e.task.clone(),
        source: e.source,
        actor: e.actor.clone(),
        target: e.target.clone(),
        material: e.material.clone(),
        location: e.location.clone(),
        seed: e.seed,
        reward_g: e.reward_g,
        success: e.success,
        duration_ms: e.duration_ms,
        steps: e.steps,
        frames: e.frames,
        bytes: e.bytes,
        sha256: e.sha256.clone(),
        qa_status: e.qa_status,
        qa_detail: e.qa_detail.clone(),
        review: e.review,
        review_detail: e.review_detail.clone(),
        quality: crate::episodes::review::quality(e),
        recording_url: format!("/api/v1/episodes/{}/recording", e.id),
        created_at: e.created_at,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cursors_round_trip_and_garbage_is_refused() {
        assert_eq!(parse_cursor("1700000000000.0b6f-aa").unwrap(), (1_700_000_000_000, "0b6f-aa".into()));
        for bad in ["", "12", "x.abc", "12.", "12.a'b", "12.a b"] {
            assert!(parse_cursor(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn days_are_utc_midnights() {
        assert_eq!(day_start("from", "1970-01-02").unwrap(), 86_400_000);
        assert!(day_start("from", "2026-13-01").is_err());
        assert!(day_start("from", "yesterday").is_err());
    }
}
