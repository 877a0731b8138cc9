//! Dataset releases: their rows while they are built, and the frozen episode list and file
//! manifest written when they are published.

use async_trait::async_trait;
use portal_protocol::ReleaseState;

use crate::db::sql;
use crate::{NewReleaseRow, Publication, Release, ReleaseEpisode, ReleaseFile, SqlStore, StoreError, StoreResult, now_millis};

/// Dataset releases (SPEC §6).
#[async_trait]
pub trait DatasetStore: Send + Sync {
    /// Starts a release in state `building`. Refuses `ReleaseExists` when a release of this
    /// name and version is published or building (failed ones do not count).
    async fn create_release(&self, new: NewReleaseRow) -> StoreResult<Release>;
    /// Records a building release's progress and renews its heartbeat. `false` when it is no
    /// longer building (another server declared it dead): the builder must stop.
    async fn release_progress(&self, id: i64, stage: &str, done: i64, total: i64) -> StoreResult<bool>;
    /// Publishes a building release in one transaction: its frozen episodes, its manifest,
    /// statistics and changelog, and for each task with validation episodes the next version
    /// of its offline-metric validation set. Refuses `WrongState` unless it is building.
    async fn publish_release(&self, id: i64, publication: Publication) -> StoreResult<Release>;
    /// Marks a building release failed with the reason; `false` (and nothing changes) for any
    /// other state. Only the caller that made it fail owns its files from then on.
    async fn fail_release(&self, id: i64, error: &str) -> StoreResult<bool>;
    /// Building releases whose heartbeat is older than `before` (Unix ms): dead builders.
    async fn stale_builds(&self, before: i64) -> StoreResult<Vec<Release>>;
    /// Newest first; with `all`, also building and failed ones.
    async fn releases(&self, all: bool) -> StoreResult<Vec<Release>>;
    /// The published or building release of this name and version.
    async fn release(&self, name: &str, version: &str) -> StoreResult<Option<Release>>;
    async fn release_by_id(&self, id: i64) -> StoreResult<Option<Release>>;
    /// A release's episodes by position.
    async fn release_episodes(&self, id: i64) -> StoreResult<Vec<ReleaseEpisode>>;
    /// A release's manifest, by path.
    async fn release_files(&self, id: i64) -> StoreResult<Vec<ReleaseFile>>;
    async fn release_file(&self, id: i64, path: &str) -> StoreResult<Option<ReleaseFile>>;
}

/// Frozen episodes written per `INSERT` when a release is published: 12 parameters a row
/// (and the release's), far below either backend's limit on bound parameters.
const RELEASE_ROWS_PER_INSERT: usize = 400;

/// The statement that freezes `rows` episodes of one release: `$1` is the release, then twelve
/// columns per row.
fn insert_release_episodes_sql(rows: usize) -> String {
    let values: Vec<String> = (0..rows).map(|i| format!("($1, {})", crate::db::placeholders(2 + 12 * i, 12))).collect();
    format!(
        "INSERT INTO release_episodes (release_id, position, episode_id, split, task, source, target, material, location, \
         success, reward_g, steps, sha256) VALUES {}",
        values.join(", ")
    )
}

macro_rules! release_columns {
    () => {
        "id, name, version, state, license, card, selection, blob_prefix, created_by, created_at, heartbeat_at, published_at, \
         stage, progress_done, progress_total, error, stats, changelog, episodes, bytes"
    };
}
pub(crate) use release_columns;

#[async_trait]
impl DatasetStore for SqlStore {
    async fn create_release(&self, new: NewReleaseRow) -> StoreResult<Release> {
        let now = now_millis();
        let mut tx = self.db.begin_write().await?;
        let taken: i64 = sql("SELECT COUNT(*) FROM releases WHERE name = $1 AND version = $2 AND state <> 'failed'")
            .bind(&new.name)
            .bind(&new.version)
            .scalar(&mut tx)
            .await?;
        let exists = || StoreError::ReleaseExists { name: new.name.clone(), version: new.version.clone() };
        if taken > 0 {
            return Err(exists());
        }
        let row: Release = sql(concat!(
            "INSERT INTO releases (name, version, state, license, card, selection, blob_prefix, created_by, created_at, heartbeat_at) \
             VALUES ($1, $2, 'building', $3, $4, $5, $6, $7, $8, $8) RETURNING ",
            release_columns!()
        ))
        .bind(&new.name)
        .bind(&new.version)
        .bind(&new.license)
        .bind(&new.card)
        .bind(&new.selection)
        .bind(&new.blob_prefix)
        .bind(new.created_by)
        .bind(now)
        .fetch_one(&mut tx)
        .await
        .map_err(|e| if crate::error::is_unique_violation(&e) { exists() } else { e.into() })?;
        // An admin's build is audited; the portal's own starter release has no actor.
        if let Some(by) = new.created_by {
            let target = format!("release {} {}", row.name, row.version);
            let detail: String = format!("license {}; selection {}", row.license, row.selection).chars().take(500).collect();
            crate::accounts::audit_insert(&mut tx, crate::AuditActor(Some(by)), "release.build", &target, &detail, now).await?;
        }
        tx.commit().await?;
        Ok(row)
    }

    async fn release_progress(&self, id: i64, stage: &str, done: i64, total: i64) -> StoreResult<bool> {
        let n = sql("UPDATE releases SET stage = $2, progress_done = $3, progress_total = $4, heartbeat_at = $5 \
                     WHERE id = $1 AND state = 'building'")
        .bind(id)
        .bind(stage)
        .bind(done)
        .bind(total)
        .bind(now_millis())
        .execute(&self.db)
        .await?;
        Ok(n == 1)
    }

    async fn publish_release(&self, id: i64, p: Publication) -> StoreResult<Release> {
        let now = now_millis();
        let mut tx = self.db.begin_write().await?;
        let state: Option<String> = sql("SELECT state FROM releases WHERE id = $1").bind(id).scalar_optional(&mut tx).await?;
        let state = state.ok_or(StoreError::NotFound("release"))?;
        if state != ReleaseState::Building.as_str() {
            return Err(StoreError::WrongState { what: "release", state, allowed: "building", action: "published" });
        }
        // A few hundred frozen rows per statement, not one round trip each: 86,000 took 13.4 s
        // on PostgreSQL one at a time (docs/benchmarks.md, the catalogue at scale).
        for rows in p.episodes.chunks(RELEASE_ROWS_PER_INSERT) {
            let mut insert = sql(sqlx::AssertSqlSafe(insert_release_episodes_sql(rows.len()))).bind(id);
            for e in rows {
                insert = insert
                    .bind(e.position)
                    .bind(&e.episode_id)
                    .bind(e.split.as_str())
                    .bind(&e.task)
                    .bind(e.source.as_str())
                    .bind(&e.target)
                    .bind(&e.material)
                    .bind(&e.location)
                    .bind(e.success)
                    .bind(e.reward_g)
                    .bind(e.steps)
                    .bind(&e.sha256);
            }
            insert.execute(&mut tx).await?;
        }
        let mut bytes = 0;
        for f in &p.files {
            bytes += f.bytes;
            sql("INSERT INTO release_files (release_id, path, bytes, sha256, blob_key) VALUES ($1, $2, $3, $4, $5)")
                .bind(id)
                .bind(&f.path)
                .bind(f.bytes)
                .bind(&f.sha256)
                .bind(&f.blob_key)
                .execute(&mut tx)
                .await?;
        }
        let row: Release = sql(concat!(
            "UPDATE releases SET state = 'published', published_at = $2, heartbeat_at = $2, stats = $3, changelog = $4, \
             episodes = $5, bytes = $6, stage = 'published', progress_done = progress_total WHERE id = $1 RETURNING ",
            release_columns!()
        ))
        .bind(id)
        .bind(now)
        .bind(&p.stats)
        .bind(&p.changelog)
        .bind(p.episodes.len() as i64)
        .bind(bytes)
        .fetch_one(&mut tx)
        .await?;
        tx.commit().await?;
        Ok(row)
    }

    async fn fail_release(&self, id: i64, error: &str) -> StoreResult<bool> {
        let n = sql("UPDATE releases SET state = 'failed', error = $2, heartbeat_at = $3 WHERE id = $1 AND state = 'building'")
            .bind(id)
            .bind(error.chars().take(2000).collect::<String>())
            .bind(now_millis())
            .execute(&self.db)
            .await?;
        Ok(n == 1)
    }

    async fn stale_builds(&self, before: i64) -> StoreResult<Vec<Release>> {
        Ok(sql(concat!("SELECT ", release_columns!(), " FROM releases WHERE state = 'building' AND heartbeat_at < $1 ORDER BY id"))
            .bind(before)
            .fetch_all(&self.db)
            .await?)
    }

    async fn releases(&self, all: bool) -> StoreResult<Vec<Release>> {
        Ok(sql(concat!(
            "SELECT ",
            release_columns!(),
            " FROM releases WHERE ($1 OR state = 'published') ORDER BY created_at DESC, id DESC"
        ))
        .bind(all)
        .fetch_all(&self.db)
        .await?)
    }

    async fn release(&self, name: &str, version: &str) -> StoreResult<Option<Release>> {
        Ok(sql(concat!("SELECT ", release_columns!(), " FROM releases WHERE name = $1 AND version = $2 AND state <> 'failed'"))
            .bind(name)
            .bind(version)
            .fetch_optional(&self.db)
            .await?)
    }

    async fn release_by_id(&self, id: i64) -> StoreResult<Option<Release>> {
        Ok(sql(concat!("SELECT ", release_columns!(), " FROM releases WHERE id = $1")).bind(id).fetch_optional(&self.db).await?)
    }

    async fn release_episodes(&self, id: i64) -> StoreResult<Vec<ReleaseEpisode>> {
        Ok(sql("SELECT position, episode_id, split, task, source, target, material, location, success, reward_g, steps, sha256 \
                FROM release_episodes WHERE release_id = $1 ORDER BY position")
        .bind(id)
        .fetch_all(&self.db)
        .await?)
    }

    async fn release_files(&self, id: i64) -> StoreResult<Vec<ReleaseFile>> {
        Ok(sql("SELECT path, bytes, sha256, blob_key FROM release_files WHERE release_id = $1 ORDER BY path")
            .bind(id)
            .fetch_all(&self.db)
            .await?)
    }

    async fn release_file(&self, id: i64, path: &str) -> StoreResult<Option<ReleaseFile>> {
        Ok(sql("SELECT path, bytes, sha256, blob_key FROM release_files WHERE release_id = $1 AND path = $2")
            .bind(id)
            .bind(path)
            .fetch_optional(&self.db)
            .await?)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn frozen_episodes_are_written_a_few_hundred_rows_a_statement() {
        let two = super::insert_release_episodes_sql(2);
        assert!(two.ends_with("VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13), ($1, $14, $15, $16, $17, $18, $19, $20, $21, $22, $23, $24, $25)"), "{two}");
        const { assert!(super::RELEASE_ROWS_PER_INSERT * 12 + 1 < 32_766, "within SQLite's limit on parameters") };
    }
}
