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
    /// The database's plan for [`Self::episodes`] with `filter`, one line per row of its
    /// `EXPLAIN` (PostgreSQL: `EXPLAIN (ANALYZE, BUFFERS)`, so the query runs; SQLite:
    /// `EXPLAIN QUERY PLAN`): what `cargo bench --bench catalogue` records.
    async fn explain_episodes(&self, filter: EpisodeFilter) -> StoreResult<Vec<String>>;
    /// Whether `reviewer_id` reviews `operator_id`'s takes (admins review every take besides).
    async fn is_take_reviewer(&self, operator_id: i64, reviewer_id: i64) -> StoreResult<bool>;
    /// Every operator's reviewers: (operator, reviewer) pairs, by operator.
    async fn take_reviewers(&self) -> StoreResult<Vec<(i64, i64)>>;
    /// Lets `reviewer_id` review `operator_id`'s takes, or no longer (`assigned`), audited as
    /// `take_reviewer.add` / `.remove`; `false` when that changed nothing (and nothing is
    /// written). The users must exist (`NotFound`).
    async fn set_take_reviewer(&self, actor: AuditActor, operator_id: i64, reviewer_id: i64, assigned: bool, now: i64)
    -> StoreResult<bool>;
}

/// The catalogue's query for `f`, after `prefix` (an `EXPLAIN`, or nothing). Only the filters
/// `f` sets become predicates, so the database plans the query that was asked: a generic
/// `($n IS NULL OR task = $n)` predicate is one plan for every combination, and PostgreSQL's
/// generic plans then cannot use the index the set filter has. Every predicate is a constant
/// text; values are bound.
fn catalogue_query(f: &EpisodeFilter, prefix: &str) -> crate::db::Query {
    let mut w = Predicates::default();
    w.add("task = ?", [f.task.clone().into()]);
    w.add("robot_id IN (SELECT id FROM robots WHERE cell_class = ?)", [f.cell_class.clone().into()]);
    w.add("robot_id = ?", [f.robot_id.into()]);
    w.add("robot_id IN (SELECT id FROM robots WHERE name = ?)", [f.robot_name.clone().into()]);
    w.add("target = ?", [f.target.clone().into()]);
    w.add("material = ?", [f.material.clone().into()]);
    w.add("location = ?", [f.location.clone().into()]);
    w.add("source = ?", [f.source.map(|s| s.as_str()).into()]);
    let takes = f.takes_only.then_some([EpisodeSource::Teleop, EpisodeSource::Assisted]);
    w.add("source IN (?, ?)", takes.map_or([None, None], |t| t.map(|s| Some(s.as_str()))).map(Into::into));
    w.add("success = ?", [f.success.into()]);
    w.add("reward_g >= ?", [f.reward_min.into()]);
    w.add("reward_g <= ?", [f.reward_max.into()]);
    w.add("steps >= ?", [f.steps_min.into()]);
    w.add("steps <= ?", [f.steps_max.into()]);
    w.add("actor = ?", [f.actor.clone().into()]);
    w.add("qa_status = ?", [f.qa_status.map(|s| s.as_str()).into()]);
    w.add("review = ?", [f.review.map(|r| r.as_str()).into()]);
    w.add("created_at >= ?", [f.created_from.into()]);
    w.add("created_at < ?", [f.created_before.into()]);
    w.add("operator_id = ?", [f.operator_id.into()]);
    w.add("operator_id IN (SELECT tr.operator_id FROM take_reviewers tr WHERE tr.reviewer_id = ?)", [f.reviewer_id.into()]);
    // EXISTS rather than IN: the database may walk the newest-first index and probe each row's
    // releases (`release_episodes_episode`) instead of sorting every member of a large release.
    w.add("EXISTS (SELECT 1 FROM release_episodes re WHERE re.episode_id = episodes.id AND re.release_id = ?)", [f.release_id.into()]);
    let published = ReleaseState::Published.as_str();
    match f.visibility {
        EpisodeVisibility::All => {}
        EpisodeVisibility::Released { operator: None } => w.add(
            "id IN (SELECT re.episode_id FROM release_episodes re JOIN releases r ON r.id = re.release_id WHERE r.state = ?)",
            [published.into()],
        ),
        EpisodeVisibility::Released { operator: Some(op) } => w.add(
            "(operator_id = ? OR id IN (SELECT re.episode_id FROM release_episodes re JOIN releases r ON r.id = re.release_id WHERE r.state = ?))",
            [op.into(), published.into()],
        ),
    }
    if let Some((at, id)) = &f.after {
        // A row value, which both databases compare in index order.
        w.add("(created_at, id) < (?, ?)", [(*at).into(), id.clone().into()]);
    }
    let limit = w.args.len() + 1;
    let text = format!(
        "{prefix}SELECT {} FROM episodes{} ORDER BY created_at DESC, id DESC LIMIT ${limit}",
        crate::columns::episode_columns!(),
        w.text()
    );
    let mut q = sql(sqlx::AssertSqlSafe(text)).bind_all(w.args);
    q = q.bind(f.limit.clamp(1, 1000));
    q
}

/// The `WHERE` of a query built from constant predicates, each `?` numbered in turn; a
/// predicate whose first value is absent is left out.
#[derive(Default)]
struct Predicates {
    clauses: Vec<String>,
    args: Vec<crate::db::Arg>,
}

impl Predicates {
    fn add<const N: usize>(&mut self, template: &'static str, values: [crate::db::Arg; N]) {
        debug_assert_eq!(template.matches('?').count(), N, "{template}");
        if values.first().is_none_or(crate::db::Arg::is_null) {
            return;
        }
        let mut parts = template.split('?');
        let mut clause = parts.next().unwrap_or_default().to_owned();
        for (part, value) in parts.zip(values) {
            self.args.push(value);
            clause.push_str(&format!("${}", self.args.len()));
            clause.push_str(part);
        }
        self.clauses.push(clause);
    }

    fn text(&self) -> String {
        if self.clauses.is_empty() { String::new() } else { format!(" WHERE {}", self.clauses.join(" AND ")) }
    }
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
        Ok(catalogue_query(&f, "").fetch_all(&self.db).await?)
    }

    async fn explain_episodes(&self, f: EpisodeFilter) -> StoreResult<Vec<String>> {
        let q = catalogue_query(&f, self.db.dialect().explain);
        Ok(match &self.db {
            // SQLite's plan rows are (id, parent, notused, detail).
            crate::db::Db::Sqlite(_) => q.fetch_all::<(i64, i64, i64, String)>(&self.db).await?.into_iter().map(|r| r.3).collect(),
            crate::db::Db::Postgres(_) => q.fetch_all::<(String,)>(&self.db).await?.into_iter().map(|(line,)| line).collect(),
        })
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
            " FROM episodes WHERE id = $1 AND source IN ($2, $3) AND operator_id = $4"
        ))
        .bind(id)
        .bind(EpisodeSource::Teleop.as_str())
        .bind(EpisodeSource::Assisted.as_str())
        .bind(operator_id)
        .fetch_optional(&mut tx)
        .await?
        .ok_or(StoreError::NotFound("episode"))?;
        let newer: i64 = sql("SELECT COUNT(*) FROM episodes WHERE source IN ($1, $2) AND operator_id = $3 \
             AND (created_at > $4 OR (created_at = $4 AND id > $5))")
        .bind(EpisodeSource::Teleop.as_str())
        .bind(EpisodeSource::Assisted.as_str())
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

    async fn is_take_reviewer(&self, operator_id: i64, reviewer_id: i64) -> StoreResult<bool> {
        let n: i64 = sql("SELECT COUNT(*) FROM take_reviewers WHERE operator_id = $1 AND reviewer_id = $2")
            .bind(operator_id)
            .bind(reviewer_id)
            .scalar(&self.db)
            .await?;
        Ok(n > 0)
    }

    async fn take_reviewers(&self) -> StoreResult<Vec<(i64, i64)>> {
        Ok(sql("SELECT operator_id, reviewer_id FROM take_reviewers ORDER BY operator_id, reviewer_id").fetch_all(&self.db).await?)
    }

    async fn set_take_reviewer(
        &self,
        actor: AuditActor,
        operator_id: i64,
        reviewer_id: i64,
        assigned: bool,
        now: i64,
    ) -> StoreResult<bool> {
        let mut tx = self.db.begin_write().await?;
        let users: i64 = sql("SELECT COUNT(*) FROM users WHERE id IN ($1, $2)").bind(operator_id).bind(reviewer_id).scalar(&mut tx).await?;
        if users < 2 {
            return Err(StoreError::NotFound("user"));
        }
        let changed = if assigned {
            sql("INSERT INTO take_reviewers (operator_id, reviewer_id, created_at) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING")
                .bind(operator_id)
                .bind(reviewer_id)
                .bind(now)
                .execute(&mut tx)
                .await?
        } else {
            sql("DELETE FROM take_reviewers WHERE operator_id = $1 AND reviewer_id = $2")
                .bind(operator_id)
                .bind(reviewer_id)
                .execute(&mut tx)
                .await?
        } > 0;
        if changed {
            let action = if assigned { "take_reviewer.add" } else { "take_reviewer.remove" };
            audit_insert(&mut tx, actor, action, &format!("user #{operator_id}"), &format!("reviewer user #{reviewer_id}"), now).await?;
        }
        tx.commit().await?;
        Ok(changed)
    }
}
