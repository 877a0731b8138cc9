//! Per-user notifications: what each user asked to be told of, and the sweep's claim on work
//! that has ended (`notified_at`), so that of several servers exactly one tells its owner.

use async_trait::async_trait;
use portal_protocol::{ReleaseState, SubmissionState};

use crate::columns::{episode_columns, submission_columns};
use crate::db::sql;
use crate::{Episode, Release, SqlStore, StoreResult, Submission};

/// How a user is told that their work is done (`docs/notifications.md`). Off by default.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, sqlx::FromRow)]
pub struct NotificationSettings {
    pub email: bool,
    /// `https://…` (or `http://`); empty for none.
    pub webhook_url: String,
}

/// Something that ended and has not been told yet, claimed by one sweep.
#[derive(Debug, Clone, PartialEq)]
pub enum Ended {
    /// A submission that finished or failed (a cancelled one is claimed and never returned:
    /// its owner cancelled it).
    Submission(Box<Submission>),
    /// A catalogued episode (the sweep's caller tells operators of teleoperated takes that
    /// failed QA).
    Episode(Box<Episode>),
    /// A release that was published or failed.
    Release(Box<Release>),
}

#[async_trait]
pub trait NotificationStore: Send + Sync {
    /// The user's settings; the default (nothing) for one who never set any.
    async fn notification_settings(&self, user_id: i64) -> StoreResult<NotificationSettings>;
    async fn set_notification_settings(&self, user_id: i64, settings: &NotificationSettings, now: i64) -> StoreResult<()>;
    /// Claims up to `limit` ended things of each kind not claimed yet, marking them notified
    /// at `now`; each is returned to one caller only, however many servers sweep at once.
    async fn claim_ended(&self, now: i64, limit: i64) -> StoreResult<Vec<Ended>>;
}

/// Marks a row claimed; `false` when another sweep claimed it first. `table` is a constant.
async fn claim_row(store: &SqlStore, table: &str, id: Id<'_>, now: i64) -> StoreResult<bool> {
    let q = format!("UPDATE {table} SET notified_at = $1 WHERE id = $2 AND notified_at IS NULL");
    let n = match id {
        Id::Int(i) => sql(sqlx::AssertSqlSafe(q)).bind(now).bind(i).execute(&store.db).await?,
        Id::Text(s) => sql(sqlx::AssertSqlSafe(q)).bind(now).bind(s).execute(&store.db).await?,
    };
    Ok(n == 1)
}

/// Episodes are named by UUID text, the rest by number.
enum Id<'a> {
    Int(i64),
    Text(&'a str),
}

#[async_trait]
impl NotificationStore for SqlStore {
    async fn notification_settings(&self, user_id: i64) -> StoreResult<NotificationSettings> {
        Ok(sql("SELECT email, webhook_url FROM notification_settings WHERE user_id = $1")
            .bind(user_id)
            .fetch_optional::<NotificationSettings>(&self.db)
            .await?
            .unwrap_or_default())
    }

    async fn set_notification_settings(&self, user_id: i64, settings: &NotificationSettings, now: i64) -> StoreResult<()> {
        sql("INSERT INTO notification_settings (user_id, email, webhook_url, updated_at) VALUES ($1, $2, $3, $4) \
             ON CONFLICT (user_id) DO UPDATE SET email = excluded.email, webhook_url = excluded.webhook_url, \
             updated_at = excluded.updated_at")
        .bind(user_id)
        .bind(settings.email)
        .bind(&settings.webhook_url)
        .bind(now)
        .execute(&self.db)
        .await?;
        Ok(())
    }

    async fn claim_ended(&self, now: i64, limit: i64) -> StoreResult<Vec<Ended>> {
        let mut ended = Vec::new();
        let subs: Vec<Submission> = sql(concat!(
            "SELECT ",
            submission_columns!(),
            " FROM submissions WHERE notified_at IS NULL AND state IN ($2, $3, $4) ORDER BY id LIMIT $1"
        ))
        .bind(limit)
        .bind(SubmissionState::Finished.as_str())
        .bind(SubmissionState::Failed.as_str())
        .bind(SubmissionState::Cancelled.as_str())
        .fetch_all(&self.db)
        .await?;
        for s in subs {
            if claim_row(self, "submissions", Id::Int(s.id), now).await? && s.state != SubmissionState::Cancelled {
                ended.push(Ended::Submission(Box::new(s)));
            }
        }
        let episodes: Vec<Episode> =
            sql(concat!("SELECT ", episode_columns!(), " FROM episodes WHERE notified_at IS NULL ORDER BY created_at, id LIMIT $1"))
                .bind(limit)
                .fetch_all(&self.db)
                .await?;
        for e in episodes {
            if claim_row(self, "episodes", Id::Text(&e.id), now).await? {
                ended.push(Ended::Episode(Box::new(e)));
            }
        }
        let releases: Vec<Release> = sql(concat!(
            "SELECT ",
            crate::datasets::release_columns!(),
            " FROM releases WHERE notified_at IS NULL AND state IN ($2, $3) ORDER BY id LIMIT $1"
        ))
        .bind(limit)
        .bind(ReleaseState::Published.as_str())
        .bind(ReleaseState::Failed.as_str())
        .fetch_all(&self.db)
        .await?;
        for r in releases {
            if claim_row(self, "releases", Id::Int(r.id), now).await? {
                ended.push(Ended::Release(Box::new(r)));
            }
        }
        Ok(ended)
    }
}
