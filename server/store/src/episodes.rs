//! The episode catalogue: recordings as they are uploaded.

use async_trait::async_trait;

use crate::db::sql;
use crate::robots::event_insert;
use crate::*;

/// The episode catalogue: recordings as they are uploaded.
#[async_trait]
pub trait EpisodeStore: Send + Sync {
    /// Catalogues a recording with a `recorded` history entry for its robot. Returns the row
    /// and whether it was already there: the same id with the same SHA-256 is a repeated
    /// upload and changes nothing; the same id with another SHA-256 is a conflict.
    async fn insert_episode(&self, new: NewEpisode) -> StoreResult<(Episode, bool)>;
    async fn episode(&self, id: &str) -> StoreResult<Option<Episode>>;
    /// Newest first.
    async fn episodes(&self, filter: EpisodeFilter) -> StoreResult<Vec<Episode>>;
}

#[async_trait]
impl EpisodeStore for SqlStore {
    async fn insert_episode(&self, new: NewEpisode) -> StoreResult<(Episode, bool)> {
        let now = crate::now_millis();
        let mut tx = self.db.begin_write().await?;
        let existing: Option<Episode> = sql(concat!("SELECT ", crate::columns::episode_columns!(), " FROM episodes WHERE id = $1"))
            .bind(&new.id)
            .fetch_optional(&mut tx)
            .await?;
        if let Some(e) = existing {
            return if e.sha256 == new.sha256 && e.robot_id == new.robot_id {
                Ok((e, true))
            } else {
                Err(StoreError::Conflict("an episode with this id and different contents exists".into()))
            };
        }
        let episode: Episode = sql(concat!(
            "INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, \
             seed, reward_g, success, duration_ms, steps, frames, bytes, sha256, blob_key, \
             qa_status, qa_detail, metadata, created_at, video_key, video, operator_id, notes) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21, $22, $23, $24, $25) \
             RETURNING ",
            crate::columns::episode_columns!()
        ))
        .bind(&new.id)
        .bind(new.robot_id)
        .bind(&new.task)
        .bind(&new.source)
        .bind(&new.actor)
        .bind(&new.target)
        .bind(&new.material)
        .bind(&new.location)
        .bind(new.seed)
        .bind(new.reward_g)
        .bind(new.success)
        .bind(new.duration_ms)
        .bind(new.steps)
        .bind(new.frames)
        .bind(new.bytes)
        .bind(&new.sha256)
        .bind(&new.blob_key)
        .bind(&new.qa_status)
        .bind(&new.qa_detail)
        .bind(&new.metadata)
        .bind(now)
        .bind(&new.video_key)
        .bind(&new.video)
        .bind(new.operator_id)
        .bind(&new.notes)
        .fetch_one(&mut tx)
        .await?;
        let detail =
            format!("episode {} ({} by {}, {} bytes, QA {})", episode.id, episode.source, episode.actor, episode.bytes, episode.qa_status);
        event_insert(&mut tx, new.robot_id, "episode_recorded", &detail, now).await?;
        tx.commit().await?;
        Ok((episode, false))
    }

    async fn episode(&self, id: &str) -> StoreResult<Option<Episode>> {
        Ok(sql(concat!("SELECT ", crate::columns::episode_columns!(), " FROM episodes WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn episodes(&self, filter: EpisodeFilter) -> StoreResult<Vec<Episode>> {
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::episode_columns!(),
            " FROM episodes \
             WHERE ($1 IS NULL OR robot_id = $1) AND ($2 IS NULL OR task = $2) \
             AND ($4 IS NULL OR operator_id = $4) AND ($5 IS NULL OR source = $5) \
             ORDER BY created_at DESC, id LIMIT $3"
        ))
        .bind(filter.robot_id)
        .bind(filter.task)
        .bind(filter.limit.clamp(1, 1000))
        .bind(filter.operator_id)
        .bind(filter.source)
        .fetch_all(&self.db)
        .await?)
    }
}
