//! Building a release in the background: copy every MCAP master into the release (checked
//! against the SHA-256 the catalogue froze), derive the LeRobot v3 export from the same bytes,
//! write the card as `README.md`, hash every file, then publish everything in one store
//! transaction.
//!
//! Nothing is visible until that transaction commits. A build that fails deletes what it
//! wrote and records why; a build whose server died is found by its stale heartbeat
//! ([`reap`]) and cleaned up the same way, so no release and no stray blobs remain.
//! Memory is bounded by one episode per core and the export's current files, whatever the
//! release size.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, bail};
use bytes::Bytes;
use futures::StreamExt;
use portal_export::{Attributes, EpisodeEncoder, LeRobotWriter, PreparedEpisode};
use portal_protocol::DataSplit;
use portal_store::{BlobStore, Episode, Publication, Release, ReleaseEpisode, ReleaseFile, Store};
use sha2::{Digest, Sha256};
use tokio_util::task::AbortOnDropHandle;

use super::Plan;
use crate::spool::ScratchDir;

/// What building releases uses: the store, the blob store the files go to, this server's
/// scratch directory, the builds running here, and when a build counts as dead.
#[derive(Clone)]
pub struct Builder {
    pub store: Arc<dyn Store>,
    pub blobs: BlobStore,
    pub scratch: Arc<ScratchDir>,
    pub builds: Arc<Builds>,
    pub stale_ms: u64,
}

/// The builds running on this server, so shutdown can stop them.
#[derive(Default)]
pub struct Builds(Mutex<Vec<tokio::task::AbortHandle>>);

impl Builds {
    fn add(&self, h: tokio::task::AbortHandle) {
        let mut all = self.0.lock().unwrap_or_else(|p| p.into_inner());
        all.retain(|h| !h.is_finished());
        all.push(h);
    }

    /// Stops every build where it stands, as a crash would; [`reap`] cleans up after them.
    pub fn abort_all(&self) {
        for h in self.0.lock().unwrap_or_else(|p| p.into_inner()).drain(..) {
            h.abort();
        }
    }
}

#[derive(Clone)]
struct Progress(Arc<Mutex<(&'static str, i64, i64)>>);

impl Progress {
    fn set(&self, stage: &'static str, done: i64, total: i64) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = (stage, done, total);
    }
    fn get(&self) -> (&'static str, i64, i64) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Builds `release` from `plan` in the background.
pub fn spawn(b: Builder, release: Release, plan: Plan) {
    let builds = b.builds.clone();
    let handle = tokio::spawn(async move {
        let progress = Progress(Arc::new(Mutex::new(("starting", 0, plan.episodes.len() as i64))));
        let cancelled = Arc::new(AtomicBool::new(false));
        // Dropped with the build, however it ends (an abort at shutdown too): a heartbeat
        // must never outlive its build, or the reaper would never clean up after it.
        let _ticker = AbortOnDropHandle::new(tokio::spawn(heartbeat(b.clone(), release.id, progress.clone(), cancelled.clone())));
        let result = run(&b, &release, plan, &progress, &cancelled).await;
        drop(_ticker);
        match result {
            Ok(published) => {
                tracing::info!(release = %published.name, version = %published.version, episodes = published.episodes, bytes = published.bytes, "release published");
            }
            Err(e) => {
                tracing::warn!(release = %release.name, version = %release.version, error = format!("{e:#}"), "release build failed");
                discard(&b, &release, &format!("{e:#}")).await;
            }
        }
    });
    builds.add(handle.abort_handle());
}

/// Renews the heartbeat with the current progress; a release that is no longer building
/// (declared dead by another server) cancels the build.
async fn heartbeat(b: Builder, id: i64, progress: Progress, cancelled: Arc<AtomicBool>) {
    loop {
        let (stage, done, total) = progress.get();
        match b.store.release_progress(id, stage, done, total).await {
            Ok(true) => {}
            Ok(false) => cancelled.store(true, Ordering::SeqCst),
            Err(e) => tracing::warn!(release = id, error = %e, "recording build progress failed"),
        }
        // Well inside the staleness limit, so a live build is never taken for dead.
        tokio::time::sleep(Duration::from_millis((b.stale_ms / 4).clamp(50, 2_000))).await;
    }
}

/// Marks the release failed and deletes every blob it wrote, if it is still building: a
/// release published meanwhile (a reaper that saw a late heartbeat racing the builder's
/// publication) or already failed by someone else is left as it is. Published is permanent.
pub async fn discard(b: &Builder, release: &Release, why: &str) {
    match b.store.fail_release(release.id, why).await {
        Ok(true) => {}
        Ok(false) => {
            tracing::info!(release = release.id, "the build is no longer building (published or failed elsewhere); its files stay");
            return;
        }
        Err(e) => {
            // Without knowing its state, nothing of it is deleted; the reaper tries again.
            tracing::warn!(release = release.id, error = %e, "marking the build failed");
            return;
        }
    }
    match b.blobs.delete_prefix(&release.blob_prefix).await {
        Ok(n) => tracing::info!(release = release.id, blobs = n, "a failed build's files deleted"),
        Err(e) => tracing::warn!(release = release.id, error = %e, "deleting a failed build's files"),
    }
}

/// A directory under `DATA_DIR/tmp` removed however the build ends.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// SHA-256 and size of a file, read in a blocking thread.
async fn hash_file(path: PathBuf) -> anyhow::Result<(String, u64)> {
    tokio::task::spawn_blocking(move || -> anyhow::Result<(String, u64)> {
        let mut hasher = Sha256::new();
        let n = std::io::copy(&mut std::fs::File::open(&path)?, &mut hasher)?;
        Ok((hex::encode(hasher.finalize()), n))
    })
    .await?
}

async fn upload_file(b: &Builder, key: &str, path: &Path) -> anyhow::Result<()> {
    let file = tokio::fs::File::open(path).await?;
    b.blobs.put_stream(key, tokio_util::io::ReaderStream::new(file)).await?;
    Ok(())
}

/// One episode's recording, read and checked against its catalogued SHA-256, and its export
/// prepared from the same bytes.
async fn prepare(blobs: &BlobStore, encoder: &EpisodeEncoder, e: &Episode, split: DataSplit) -> anyhow::Result<(Bytes, PreparedEpisode)> {
    let bytes = blobs.get(&e.blob_key).await.with_context(|| format!("reading the recording of episode {}", e.id))?;
    let attributes = Attributes {
        id: e.id.clone(),
        task: e.task.clone(),
        split: split.to_string(),
        source: e.source.to_string(),
        target: e.target.clone(),
        material: e.material.clone(),
        location: e.location.clone(),
        success: e.success,
        reward_g: e.reward_g,
        review: e.review.to_string(),
        quality: {
            // By field name, so the export's columns and the metrics cannot drift apart.
            let q = serde_json::to_value(crate::episodes::review::quality(e)).unwrap_or_default();
            portal_export::QUALITY_METRICS.map(|name| q.get(name).and_then(serde_json::Value::as_f64))
        },
    };
    let (encoder, id, sha256) = (encoder.clone(), e.id.clone(), e.sha256.clone());
    tokio::task::spawn_blocking(move || {
        let actual = hex::encode(Sha256::digest(&bytes));
        if actual != sha256 {
            bail!("episode {id}'s recording no longer matches its catalogued SHA-256 ({actual} ≠ {sha256})");
        }
        let episode = encoder.prepare(&bytes, attributes)?;
        Ok((bytes, episode))
    })
    .await?
}

async fn run(b: &Builder, release: &Release, plan: Plan, progress: &Progress, cancelled: &AtomicBool) -> anyhow::Result<Release> {
    let stop = || -> anyhow::Result<()> {
        if cancelled.load(Ordering::SeqCst) {
            bail!("the build was declared dead by another server");
        }
        Ok(())
    };
    let tmp = TempDir(b.scratch.path().join(format!("release-{}", uuid::Uuid::new_v4().simple())));
    let root = tmp.0.join("lerobot");
    let total = plan.episodes.len() as i64;
    let mut files: Vec<ReleaseFile> = Vec::new();
    let mut frozen: Vec<ReleaseEpisode> = Vec::new();
    let mut frames: Vec<u64> = Vec::new();
    let mut writer = Some({
        let (root, fps, tasks, cameras, robot_type) =
            (root.clone(), plan.fps, plan.tasks.clone(), plan.cameras.clone(), plan.robot_type.clone());
        // Who drove each row is exported where someone could have: beside a policy.
        let assisted = plan.episodes.iter().any(|(e, _)| e.source == portal_protocol::EpisodeSource::Assisted);
        tokio::task::spawn_blocking(move || {
            LeRobotWriter::new(&root, fps, tasks, cameras, &robot_type).map(|w| w.with_interventions(assisted))
        })
        .await??
    });
    let mut splits: BTreeMap<String, (i64, i64)> = BTreeMap::new();

    // Episodes are read, checked and encoded in parallel, one per core at most (memory: one
    // episode each), and appended in order, so the export is the same however many cores
    // read it. What the tasks do has no side effect: a build that stops leaves nothing of
    // theirs behind.
    let encoder = writer.as_ref().expect("the writer").encoder();
    let parallel = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (blobs, episodes) = (b.blobs.clone(), plan.episodes.clone());
    let mut prepared = futures::stream::iter(0..plan.episodes.len())
        .map(move |i| {
            let (blobs, encoder, episodes) = (blobs.clone(), encoder.clone(), episodes.clone());
            AbortOnDropHandle::new(tokio::spawn(async move {
                let (e, split) = &episodes[i];
                prepare(&blobs, &encoder, e, *split).await
            }))
        })
        .buffered(parallel)
        .enumerate();
    while let Some((position, joined)) = prepared.next().await {
        stop()?;
        progress.set("copying recordings and writing the LeRobot export", position as i64, total);
        let (bytes, episode) = joined.context("an episode's export task")??;
        let (e, split) = &plan.episodes[position];
        let path = format!("mcap/{}.mcap", e.id);
        let key = format!("{}/{path}", release.blob_prefix);
        files.push(ReleaseFile { path, bytes: bytes.len() as i64, sha256: e.sha256.clone(), blob_key: key.clone() });
        b.blobs.put(&key, bytes).await?;
        let mut w = writer.take().expect("the writer is back after each episode");
        let (w, summary) = tokio::task::spawn_blocking(move || {
            let r = w.append(episode);
            (w, r)
        })
        .await?;
        writer = Some(w);
        let summary = summary?;
        let range = splits.entry(split.to_string()).or_insert((summary.index, summary.index));
        range.1 = summary.index + 1;
        frames.push(summary.rows as u64);
        frozen.push(ReleaseEpisode::frozen(position as i64, e, *split));
    }

    stop()?;
    progress.set("finishing the LeRobot export", total, total);
    let w = writer.take().expect("the writer");
    let written = tokio::task::spawn_blocking(move || w.finish(splits)).await??;
    for (i, relative) in written.iter().enumerate() {
        stop()?;
        progress.set("uploading the LeRobot export", i as i64, written.len() as i64);
        let local = root.join(relative);
        let (sha256, bytes) = hash_file(local.clone()).await?;
        let path = format!("lerobot/{}", relative.to_string_lossy().replace('\\', "/"));
        let key = format!("{}/{path}", release.blob_prefix);
        upload_file(b, &key, &local).await?;
        files.push(ReleaseFile { path, bytes: bytes as i64, sha256, blob_key: key });
    }

    let mut stats = super::stats(&frozen, &frames, plan.fps);
    super::collection_stats(&mut stats, &plan);
    let previous_episodes = match &plan.previous {
        Some(p) => Some(b.store.release_episodes(p.id).await?),
        None => None,
    };
    let changelog = super::changelog(plan.previous.as_ref().zip(previous_episodes.as_deref()), &frozen);
    let readme = super::card::readme(release, &stats, &changelog, &plan);
    let key = format!("{}/README.md", release.blob_prefix);
    b.blobs.put(&key, readme.clone().into_bytes().into()).await?;
    files.push(ReleaseFile {
        path: "README.md".into(),
        bytes: readme.len() as i64,
        sha256: hex::encode(Sha256::digest(readme.as_bytes())),
        blob_key: key,
    });
    files.sort_by(|a, b| a.path.cmp(&b.path));

    stop()?;
    progress.set("publishing", 0, 1);
    let publication =
        Publication { episodes: frozen, files, stats: serde_json::to_string(&stats)?, changelog: serde_json::to_string(&changelog)? };
    Ok(b.store.publish_release(release.id, publication).await?)
}

/// Builds whose heartbeat stopped (their server died) are failed and their files deleted.
pub async fn reap(b: Builder) {
    let stale = Duration::from_millis(b.stale_ms.max(1));
    loop {
        let before = portal_store::now_millis() - stale.as_millis() as i64;
        match b.store.stale_builds(before).await {
            Ok(dead) => {
                for r in dead {
                    tracing::warn!(release = %r.name, version = %r.version, "a release build was interrupted; cleaning up");
                    discard(&b, &r, "the build was interrupted (its server stopped); start it again").await;
                }
            }
            Err(e) => tracing::warn!(error = %e, "looking for interrupted release builds failed"),
        }
        tokio::time::sleep((stale / 3).clamp(Duration::from_millis(200), Duration::from_secs(10))).await;
    }
}
