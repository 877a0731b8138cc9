//! The episode catalogue: recordings as they are uploaded.

use async_trait::async_trait;

use portal_protocol::{EpisodeSource, ReleaseState, ReviewState};

use crate::accounts::audit_insert;
use crate::db::sql;
use crate::robots::event_insert;
use crate::{AuditActor, Episode, EpisodeFilter, EpisodeVisibility, NewEpisode, SqlStore, StoreError, StoreResult};

/// The episode catalogue: recordings as they are uploaded.
#[async_trait]
pub trait EpisodeStore: Send + Sync {
    /// Catalogues a recording with a `recorded` history entry for its robot. Returns the row
    /// and whether it was already there: the same id with the same SHA-256 is a repeated
    /// upload and changes nothing; the same id with another SHA-256 is a conflict.
    async fn insert_episode(&self, new: NewEpisode) -> StoreResult<(Episode, bool)>;
    async fn episode(&self, id: &str) -> StoreResult<Option<Episode>>;
    /// The catalogue: episodes matching every field of `filter`, newest first, at most
    /// `filter.limit` (1 to 1000).
    async fn episodes(&self, filter: EpisodeFilter) -> StoreResult<Vec<Episode>>;
    /// Whether the episode is in a published release (anyone may then see it).
    async fn episode_released(&self, id: &str) -> StoreResult<bool>;
    /// Takes an episode out of the catalogue and returns it (the caller deletes its blobs).
    /// Published releases keep their own copies and frozen attributes, so they do not change.
    /// Refuses `EpisodeInUse` while an evaluation trial or a validation set names it.
    async fn delete_episode(&self, id: &str, actor: AuditActor) -> StoreResult<Episode>;
    /// An operator deletes their own newest take, recorded at or after `not_before`: in one
    /// transaction it leaves the catalogue for `discarded_takes` (the row as JSON; its blobs
    /// stay, the caller does not delete them), with an `episode.discard` audit entry and a
    /// robot event. `NotFound` unless it is a teleoperated take of `operator_id` (another
    /// operator's takes are not theirs to know of); `TakeKept` when a newer take of theirs
    /// exists, it is older than `not_before`, or a release holds it; `EpisodeInUse` as
    /// [`Self::delete_episode`].
    async fn discard_take(&self, id: &str, operator_id: i64, not_before: i64, now: i64) -> StoreResult<Episode>;
    /// A reviewer sets an episode's review state with the reason shown beside it, in one
    /// transaction with an `episode.review` audit entry (old and new state). `NotFound` when
    /// there is no such episode. Setting the state it already has changes nothing and writes
    /// no audit entry.
    async fn review_episode(&self, id: &str, state: ReviewState, detail: &str, by: i64, now: i64) -> StoreResult<Episode>;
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
             qa_status, qa_detail, metadata, created_at, video_key, video, operator_id, notes, motion_ms, gripper_cycles, \
             review, review_detail, quality) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21, $22, $23, $24, $25, \
             $26, $27, $28, $29, $30) \
             RETURNING ",
            crate::columns::episode_columns!()
        ))
        .bind(&new.id)
        .bind(new.robot_id)
        .bind(&new.task)
        .bind(new.source.as_str())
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
        .bind(new.qa_status.as_str())
        .bind(&new.qa_detail)
        .bind(&new.metadata)
        .bind(now)
        .bind(&new.video_key)
        .bind(&new.video)
        .bind(new.operator_id)
        .bind(&new.notes)
        .bind(new.motion_ms)
        .bind(new.gripper_cycles)
        .bind(new.review.as_str())
        .bind(&new.review_detail)
        .bind(&new.quality)
        .fetch_one(&mut tx)
        .await?;
        let detail = format!(
            "episode {} ({} by {}, {} bytes, QA {}, {})",
            episode.id,
            episode.source,
            episode.actor,
            episode.bytes,
            episode.qa_status,
            episode.review.label()
        );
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

    async fn episodes(&self, f: EpisodeFilter) -> StoreResult<Vec<Episode>> {
        let (after_at, after_id) = f.after.unzip();
        let (released_only, operator) = match f.visibility {
            EpisodeVisibility::All => (false, None),
            EpisodeVisibility::Released { operator } => (true, operator),
        };
        Ok(sql(concat!(
            "SELECT ",
            crate::columns::episode_columns!(),
            " FROM episodes \
             WHERE ($1 IS NULL OR task = $1) \
             AND ($2 IS NULL OR robot_id IN (SELECT id FROM robots WHERE cell_class = $2)) \
             AND ($3 IS NULL OR robot_id = $3) \
             AND ($4 IS NULL OR robot_id IN (SELECT id FROM robots WHERE name = $4)) \
             AND ($5 IS NULL OR target = $5) AND ($6 IS NULL OR material = $6) AND ($7 IS NULL OR location = $7) \
             AND ($8 IS NULL OR source = $8) AND ($9 IS NULL OR success = $9) \
             AND ($10 IS NULL OR reward_g >= $10) AND ($11 IS NULL OR reward_g <= $11) \
             AND ($12 IS NULL OR steps >= $12) AND ($13 IS NULL OR steps <= $13) \
             AND ($14 IS NULL OR actor = $14) AND ($15 IS NULL OR qa_status = $15) \
             AND ($16 IS NULL OR created_at >= $16) AND ($17 IS NULL OR created_at < $17) \
             AND ($18 IS NULL OR operator_id = $18) \
             AND ($19 IS NULL OR id IN (SELECT episode_id FROM release_episodes WHERE release_id = $19)) \
             AND (NOT $20 OR operator_id = $21 OR id IN (SELECT re.episode_id FROM release_episodes re \
                  JOIN releases r ON r.id = re.release_id WHERE r.state = $22)) \
             AND ($23 IS NULL OR created_at < $23 OR (created_at = $23 AND id < $24)) \
             AND ($26 IS NULL OR review = $26) \
             ORDER BY created_at DESC, id DESC LIMIT $25"
        ))
        .bind(f.task)
        .bind(f.cell_class)
        .bind(f.robot_id)
        .bind(f.robot_name)
        .bind(f.target)
        .bind(f.material)
        .bind(f.location)
        .bind(f.source.map(|s| s.as_str()))
        .bind(f.success)
        .bind(f.reward_min)
        .bind(f.reward_max)
        .bind(f.steps_min)
        .bind(f.steps_max)
        .bind(f.actor)
        .bind(f.qa_status.map(|s| s.as_str()))
        .bind(f.created_from)
        .bind(f.created_before)
        .bind(f.operator_id)
        .bind(f.release_id)
        .bind(released_only)
        .bind(operator)
        .bind(ReleaseState::Published.as_str())
        .bind(after_at)
        .bind(after_id)
        .bind(f.limit.clamp(1, 1000))
        .bind(f.review.map(|r| r.as_str()))
        .fetch_all(&self.db)
        .await?)
    }

    async fn episode_released(&self, id: &str) -> StoreResult<bool> {
        let n: i64 = sql("SELECT COUNT(*) FROM release_episodes re JOIN releases r ON r.id = re.release_id \
                          WHERE re.episode_id = $1 AND r.state = $2")
        .bind(id)
        .bind(ReleaseState::Published.as_str())
        .scalar(&self.db)
        .await?;
        Ok(n > 0)
    }

    async fn delete_episode(&self, id: &str, actor: AuditActor) -> StoreResult<Episode> {
        let mut tx = self.db.begin_write().await?;
        let episode: Episode = sql(concat!("SELECT ", crate::columns::episode_columns!(), " FROM episodes WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut tx)
            .await?
            .ok_or(StoreError::NotFound("episode"))?;
        let trials: i64 = sql("SELECT COUNT(*) FROM trials WHERE episode_id = $1").bind(id).scalar(&mut tx).await?;
        let sets: i64 = sql("SELECT COUNT(*) FROM validation_episodes WHERE episode_id = $1").bind(id).scalar(&mut tx).await?;
        if trials > 0 || sets > 0 {
            let by = if trials > 0 { "an evaluation trial's result" } else { "an offline-metric validation set" };
            return Err(StoreError::EpisodeInUse { by });
        }
        sql("DELETE FROM episodes WHERE id = $1").bind(id).execute(&mut tx).await?;
        let detail = format!("episode {} deleted from the catalogue", episode.id);
        let now = crate::now_millis();
        event_insert(&mut tx, episode.robot_id, "episode_deleted", &detail, now).await?;
        let what = format!("{} {} by robot #{}", episode.task, episode.source, episode.robot_id);
        audit_insert(&mut tx, actor, "episode.delete", &format!("episode {}", episode.id), &what, now).await?;
        tx.commit().await?;
        Ok(episode)
    }

    async fn discard_take(&self, id: &str, operator_id: i64, not_before: i64, now: i64) -> StoreResult<Episode> {
        let mut tx = self.db.begin_write().await?;
        let episode: Episode = sql(concat!(
            "SELECT ",
            crate::columns::episode_columns!(),
            " FROM episodes WHERE id = $1 AND source = $2 AND operator_id = $3"
        ))
        .bind(id)
        .bind(EpisodeSource::Teleop.as_str())
        .bind(operator_id)
        .fetch_optional(&mut tx)
        .await?
        .ok_or(StoreError::NotFound("episode"))?;
        let newer: i64 = sql("SELECT COUNT(*) FROM episodes WHERE source = $1 AND operator_id = $2 \
             AND (created_at > $3 OR (created_at = $3 AND id > $4))")
        .bind(EpisodeSource::Teleop.as_str())
        .bind(operator_id)
        .bind(episode.created_at)
        .bind(id)
        .scalar(&mut tx)
        .await?;
        if newer > 0 {
            return Err(StoreError::TakeKept { why: "only your newest take can be deleted; this one has newer takes after it".into() });
        }
        if episode.created_at < not_before {
            return Err(StoreError::TakeKept { why: "the take was saved too long ago to delete it yourself; ask an admin".into() });
        }
        let released: i64 = sql("SELECT COUNT(*) FROM release_episodes WHERE episode_id = $1").bind(id).scalar(&mut tx).await?;
        if released > 0 {
            return Err(StoreError::TakeKept { why: "a dataset release holds the take; it stays".into() });
        }
        let trials: i64 = sql("SELECT COUNT(*) FROM trials WHERE episode_id = $1").bind(id).scalar(&mut tx).await?;
        let sets: i64 = sql("SELECT COUNT(*) FROM validation_episodes WHERE episode_id = $1").bind(id).scalar(&mut tx).await?;
        if trials > 0 || sets > 0 {
            let by = if trials > 0 { "an evaluation trial's result" } else { "an offline-metric validation set" };
            return Err(StoreError::EpisodeInUse { by });
        }
        let row = serde_json::to_string(&episode).map_err(|e| StoreError::Conflict(format!("the take cannot be kept: {e}")))?;
        sql("INSERT INTO discarded_takes (id, robot_id, operator_id, blob_key, episode, discarded_at) VALUES ($1, $2, $3, $4, $5, $6)")
            .bind(id)
            .bind(episode.robot_id)
            .bind(operator_id)
            .bind(&episode.blob_key)
            .bind(row)
            .bind(now)
            .execute(&mut tx)
            .await?;
        sql("DELETE FROM episodes WHERE id = $1").bind(id).execute(&mut tx).await?;
        let detail = format!("take {} deleted by its operator", episode.id);
        event_insert(&mut tx, episode.robot_id, "episode_discarded", &detail, now).await?;
        let what = format!("{} take on robot #{}, kept in discarded_takes", episode.task, episode.robot_id);
        audit_insert(&mut tx, AuditActor::user(operator_id), "episode.discard", &format!("episode {}", episode.id), &what, now).await?;
        tx.commit().await?;
        Ok(episode)
    }

    async fn review_episode(&self, id: &str, state: ReviewState, detail: &str, by: i64, now: i64) -> StoreResult<Episode> {
        let mut tx = self.db.begin_write().await?;
        let before: Episode = sql(concat!("SELECT ", crate::columns::episode_columns!(), " FROM episodes WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut tx)
            .await?
            .ok_or(StoreError::NotFound("episode"))?;
        if before.review == state && before.review_detail == detail {
            return Ok(before);
        }
        let after: Episode = sql(concat!(
            "UPDATE episodes SET review = $2, review_detail = $3, reviewed_by = $4, reviewed_at = $5 WHERE id = $1 RETURNING ",
            crate::columns::episode_columns!()
        ))
        .bind(id)
        .bind(state.as_str())
        .bind(detail)
        .bind(by)
        .bind(now)
        .fetch_one(&mut tx)
        .await?;
        let what = format!(
            "{} → {}{}",
            before.review.label(),
            state.label(),
            if detail.is_empty() { String::new() } else { format!(": {detail}") }
        );
        audit_insert(&mut tx, AuditActor::user(by), "episode.review", &format!("episode {id}"), &what, now).await?;
        tx.commit().await?;
        Ok(after)
    }
}
