//! Getting recordings to the portal: each episode is written into a spool directory, uploaded
//! with its SHA-256 (`PUT /api/v1/worker/episodes/{id}`), and deleted only once the server has
//! confirmed it. Network failures and server errors are retried with backoff for as long as it
//! takes; a recording the server refuses outright is moved aside to `rejected/` with the reason.
//! A worker that restarts uploads whatever is still in its spool, and salvages the take it was
//! recording when it stopped (its sidecar says what the take was) as an interrupted take.

use std::path::{Path, PathBuf};
use std::time::Duration;

use portal_protocol::api::EpisodeReceipt;
use portal_protocol::worker::SHA256_HEADER;
use portal_recording::Topic;
use portal_recording::metadata::{self as meta, EpisodeMetadata};
use rand::Rng;
use sha2::{Digest, Sha256};
use tokio::sync::watch;

#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    /// The server refused the file itself; retrying cannot help.
    #[error("the portal refused the recording ({status}): {reason}")]
    Rejected { status: u16, reason: String },
    /// The server refused this worker (token revoked); the file stays in the spool.
    #[error("the portal refused this worker's token ({0})")]
    Unauthorized(u16),
    #[error("reading the recording: {0}")]
    Io(#[from] std::io::Error),
    #[error("stopped before the upload was confirmed")]
    Shutdown,
}

/// The sidecar of the take being recorded into `draft`: the metadata known at its start.
fn take_sidecar(draft: &Path) -> PathBuf {
    let name = draft.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    draft.with_file_name(format!("{}.take.json", name.strip_suffix(".mcap.partial").unwrap_or(name)))
}

/// Writes the sidecar of the take recorded into `draft` (replaced atomically).
pub fn write_take_sidecar(draft: &Path, metadata: &EpisodeMetadata) -> std::io::Result<()> {
    let path = take_sidecar(draft);
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec(metadata).map_err(std::io::Error::other)?)?;
    std::fs::rename(tmp, path)
}

/// The take recorded into `draft` ended normally: nothing to salvage.
pub fn remove_take_sidecar(draft: &Path) {
    let _ = std::fs::remove_file(take_sidecar(draft));
}

/// What a worker that stopped mid-recording left: a teleoperated take (a draft with its
/// sidecar) is salvaged into a pending recording marked interrupted; any other draft (an
/// evaluation trial's, which the portal runs again) is deleted.
fn recover_drafts(spool: &Path) {
    let Ok(dir) = std::fs::read_dir(spool) else { return };
    for entry in dir.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(id) = name.strip_suffix(".mcap.partial") {
            let draft = entry.path();
            let sidecar = take_sidecar(&draft);
            if uuid::Uuid::parse_str(id).is_ok() && sidecar.exists() {
                match salvage_take(&draft, &sidecar, &spool.join(format!("{id}.mcap"))) {
                    Ok(kept) => tracing::info!(episode = id, seconds = kept.span_s(), "salvaged the take a stopped worker was recording"),
                    Err(e) => tracing::warn!(episode = id, error = %e, "the take a stopped worker was recording could not be salvaged"),
                }
            }
            let _ = std::fs::remove_file(&draft);
            let _ = std::fs::remove_file(&sidecar);
        } else if (name.ends_with(".take.json") && !spool.join(name.replace(".take.json", ".mcap.partial")).exists())
            || name.ends_with(".take.json.tmp")
        {
            // A sidecar without its draft, or one a crash left half-written.
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// Copies what reached the disk of an unfinished take into `done`, with its sidecar's metadata
/// and what the salvage measured; written under a temporary name first, so a crash during the
/// salvage leaves no half-written pending recording.
fn salvage_take(draft: &Path, sidecar: &Path, done: &Path) -> Result<portal_recording::Salvaged, String> {
    // Finished but not yet sealed when the worker stopped: the recording is whole, as its
    // take ended.
    if whole(draft) {
        std::fs::rename(draft, done).map_err(|e| e.to_string())?;
        return Ok(portal_recording::Salvaged { stopped: "the recording was complete".into(), ..Default::default() });
    }
    let base: EpisodeMetadata = serde_json::from_slice(&std::fs::read(sidecar).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
    let tmp = done.with_extension("mcap.salvage");
    let kept = portal_recording::salvage(draft, &tmp, |k| {
        let mut m = base.clone();
        let camera = base.get(meta::CAMERAS).unwrap_or_default().split(',').next().unwrap_or_default().trim().to_owned();
        let reward = k.last_reward_g.map(|g| format!("{g:.3}")).unwrap_or_default();
        m.extend([
            (meta::STEPS, k.count(&Topic::JointStates).to_string()),
            (meta::FRAMES, k.count(&Topic::CameraRgb(camera)).to_string()),
            (meta::DURATION_S, format!("{:.3}", k.span_s())),
            (meta::REWARD_G, reward),
            (meta::REWARD_MEASURED, k.last_reward_g.is_some().to_string()),
            (meta::OUTCOME, portal_protocol::teleop::TakeOutcome::Interrupted.as_str().to_owned()),
            (meta::END_REASON, format!("the worker stopped during the take; {:.1} s were salvaged from its recording", k.span_s())),
        ]);
        m
    })
    .map_err(|e| e.to_string())?;
    std::fs::rename(&tmp, done).map_err(|e| e.to_string())?;
    Ok(kept)
}

/// Whether the recording at `path` reads to its footer.
fn whole(path: &Path) -> bool {
    let Ok(file) = std::fs::File::open(path) else { return false };
    let mut reader = portal_recording::Reader::new(std::io::BufReader::new(file));
    loop {
        match reader.next() {
            Ok(Some(_)) => {}
            Ok(None) => return true,
            Err(_) => return false,
        }
    }
}

#[derive(Clone)]
pub struct Uploader {
    client: reqwest::Client,
    /// The portal the worker is (or was last) connected to: uploads follow the link when it
    /// fails over to another server.
    base: std::sync::Arc<std::sync::RwLock<String>>,
    token: String,
    spool: PathBuf,
    max_backoff: Duration,
}

impl Uploader {
    pub fn new(server: &str, token: &str, spool: PathBuf, max_backoff: Duration) -> std::io::Result<Self> {
        std::fs::create_dir_all(&spool)?;
        recover_drafts(&spool);
        let client = reqwest::Client::builder().connect_timeout(Duration::from_secs(10)).build().map_err(std::io::Error::other)?;
        let base = std::sync::Arc::new(std::sync::RwLock::new(server.trim_end_matches('/').to_owned()));
        Ok(Uploader { client, base, token: token.to_owned(), spool, max_backoff })
    }

    /// Sends uploads and downloads to `server` from now on.
    pub fn use_server(&self, server: &str) {
        *self.base.write().unwrap_or_else(|p| p.into_inner()) = server.trim_end_matches('/').to_owned();
    }

    /// A WebSocket URL for `path` on the portal this worker is connected to, and the robot
    /// token to open it with (a relayed remote policy's session).
    pub fn socket_url(&self, path: &str) -> (String, String) {
        let base = self.base();
        let ws = base
            .strip_prefix("https://")
            .map(|b| format!("wss://{b}"))
            .or_else(|| base.strip_prefix("http://").map(|b| format!("ws://{b}")));
        (format!("{}{path}", ws.unwrap_or(base)), self.token.clone())
    }

    fn base(&self) -> String {
        self.base.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Where a new episode is recorded; it becomes pending once renamed by [`Self::seal`].
    pub fn draft_path(&self, id: &str) -> PathBuf {
        self.spool.join(format!("{id}.mcap.partial"))
    }

    /// Marks a finished recording as ready to upload.
    pub fn seal(&self, id: &str) -> std::io::Result<PathBuf> {
        let done = self.spool.join(format!("{id}.mcap"));
        std::fs::rename(self.draft_path(id), &done)?;
        // A take's sidecar stays until its finished recording is pending: a crash before
        // this point still salvages the take.
        remove_take_sidecar(&self.draft_path(id));
        Ok(done)
    }

    /// Seals the finished recording `id` and uploads it until confirmed; the error says which
    /// step failed.
    pub async fn publish(&self, id: &str, shutdown: &mut watch::Receiver<bool>) -> Result<EpisodeReceipt, String> {
        self.seal(id).map_err(|e| format!("sealing the recording: {e}"))?;
        self.upload(id, shutdown).await.map_err(|e| format!("uploading the recording: {e}"))
    }

    /// Drops an unfinished recording.
    pub fn discard(&self, id: &str) {
        let _ = std::fs::remove_file(self.draft_path(id));
        remove_take_sidecar(&self.draft_path(id));
    }

    /// Recordings waiting for upload (left over from an earlier run, say), oldest first.
    pub fn pending(&self) -> Vec<String> {
        let Ok(dir) = std::fs::read_dir(&self.spool) else { return Vec::new() };
        let mut found: Vec<(std::time::SystemTime, String)> = dir
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let id = name.strip_suffix(".mcap")?.to_owned();
                uuid::Uuid::parse_str(&id).ok()?;
                Some((e.metadata().ok()?.modified().ok()?, id))
            })
            .collect();
        found.sort();
        found.into_iter().map(|(_, id)| id).collect()
    }

    /// Uploads the sealed recording `id` until the server confirms it, then deletes it.
    pub async fn upload(&self, id: &str, shutdown: &mut watch::Receiver<bool>) -> Result<EpisodeReceipt, UploadError> {
        let path = self.spool.join(format!("{id}.mcap"));
        let (sha256, size) = digest(&path).await?;
        let mut backoff = Duration::from_millis(500);
        loop {
            if *shutdown.borrow() {
                return Err(UploadError::Shutdown);
            }
            let url = format!("{}/api/v1/worker/episodes/{id}", self.base());
            let why = match self.attempt(&url, &path, &sha256, size).await {
                Ok(receipt) if receipt.sha256 == sha256 => {
                    tracing::info!(episode = id, bytes = size, duplicate = receipt.duplicate, "recording uploaded");
                    let _ = tokio::fs::remove_file(&path).await;
                    return Ok(receipt);
                }
                Ok(receipt) => format!("the server confirmed digest {}, expected {sha256}", receipt.sha256),
                Err(Attempt::Retry(why)) => why,
                Err(Attempt::Unauthorized(status)) => return Err(UploadError::Unauthorized(status)),
                Err(Attempt::Rejected(status, reason)) => {
                    tracing::error!(episode = id, status, %reason, "the portal refused a recording; moved to rejected/");
                    self.reject(id, &reason).await;
                    return Err(UploadError::Rejected { status, reason });
                }
            };
            let wait = backoff.mul_f64(rand::rng().random_range(0.8..1.2));
            tracing::warn!(episode = id, %why, retry_in_ms = wait.as_millis() as u64, "upload failed; retrying");
            tokio::select! {
                _ = tokio::time::sleep(wait) => {}
                _ = shutdown.changed() => return Err(UploadError::Shutdown),
            }
            backoff = (backoff * 2).min(self.max_backoff);
        }
    }

    async fn attempt(&self, url: &str, path: &Path, sha256: &str, size: u64) -> Result<EpisodeReceipt, Attempt> {
        let file = tokio::fs::File::open(path).await.map_err(|e| Attempt::Retry(format!("opening: {e}")))?;
        let body = reqwest::Body::wrap_stream(tokio_util::io::ReaderStream::new(file));
        let res = self
            .client
            .put(url)
            .bearer_auth(&self.token)
            .header(SHA256_HEADER, sha256)
            .header(reqwest::header::CONTENT_LENGTH, size)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(body)
            .send()
            .await
            .map_err(|e| Attempt::Retry(format!("sending: {e}")))?;
        let status = res.status().as_u16();
        let text = res.text().await.unwrap_or_default();
        match status {
            200 | 201 => serde_json::from_str(&text).map_err(|e| Attempt::Retry(format!("unreadable confirmation: {e}"))),
            401 | 403 => Err(Attempt::Unauthorized(status)),
            // Timeouts, rate limits and server trouble pass; a corrupted transfer (the server
            // saw another digest) is worth sending again too.
            408 | 429 | 500..=599 => Err(Attempt::Retry(format!("status {status}: {}", error_message(&text)))),
            422 if text.contains("checksum mismatch") => Err(Attempt::Retry(format!("status {status}: {}", error_message(&text)))),
            _ => Err(Attempt::Rejected(status, error_message(&text))),
        }
    }

    /// Downloads `path` (on the portal, with the robot token) to `dest`, checking its SHA-256;
    /// a few retries on network trouble.
    pub async fn download(&self, path: &str, dest: &Path, sha256: &str) -> Result<u64, String> {
        use futures::StreamExt;
        use tokio::io::AsyncWriteExt;
        let url = format!("{}{path}", self.base());
        let mut last = String::new();
        for attempt in 0..4u32 {
            if attempt > 0 {
                tokio::time::sleep(Duration::from_millis(300 * 2u64.pow(attempt))).await;
            }
            let res = match self.client.get(&url).bearer_auth(&self.token).send().await {
                Ok(r) if r.status().is_success() => r,
                Ok(r) if r.status().is_server_error() => {
                    last = format!("status {}", r.status());
                    continue;
                }
                Ok(r) => {
                    return Err(format!(
                        "the portal refused the download ({}): {}",
                        r.status(),
                        error_message(&r.text().await.unwrap_or_default())
                    ));
                }
                Err(e) => {
                    last = e.to_string();
                    continue;
                }
            };
            let mut file = tokio::fs::File::create(dest).await.map_err(|e| e.to_string())?;
            let mut hasher = Sha256::new();
            let mut size = 0u64;
            let mut body = res.bytes_stream();
            let mut broke = None;
            while let Some(chunk) = body.next().await {
                match chunk {
                    Ok(c) => {
                        size += c.len() as u64;
                        hasher.update(&c);
                        file.write_all(&c).await.map_err(|e| e.to_string())?;
                    }
                    Err(e) => {
                        broke = Some(e.to_string());
                        break;
                    }
                }
            }
            if let Some(e) = broke {
                last = e;
                continue;
            }
            file.flush().await.map_err(|e| e.to_string())?;
            let got = hex::encode(hasher.finalize());
            if got != sha256 {
                last = format!("checksum mismatch: got {got}, expected {sha256}");
                continue;
            }
            return Ok(size);
        }
        Err(format!("downloading {path} failed: {last}"))
    }

    async fn reject(&self, id: &str, reason: &str) {
        let dir = self.spool.join("rejected");
        let _ = tokio::fs::create_dir_all(&dir).await;
        let _ = tokio::fs::rename(self.spool.join(format!("{id}.mcap")), dir.join(format!("{id}.mcap"))).await;
        let _ = tokio::fs::write(dir.join(format!("{id}.reason.txt")), reason).await;
    }
}

enum Attempt {
    Retry(String),
    Unauthorized(u16),
    Rejected(u16, String),
}

fn error_message(body: &str) -> String {
    serde_json::from_str::<serde_json::Value>(body)
        .ok()
        .and_then(|v| v["error"].as_str().map(str::to_owned))
        .unwrap_or_else(|| body.chars().take(200).collect())
}

/// SHA-256 (hex) and size of a file, read in a blocking thread.
pub async fn digest(path: &Path) -> std::io::Result<(String, u64)> {
    let path = path.to_owned();
    tokio::task::spawn_blocking(move || {
        use std::io::Read;
        let mut file = std::fs::File::open(path)?;
        let mut hasher = Sha256::new();
        let mut buf = vec![0u8; 256 * 1024];
        let mut size = 0u64;
        loop {
            let n = file.read(&mut buf)?;
            if n == 0 {
                break;
            }
            size += n as u64;
            hasher.update(&buf[..n]);
        }
        Ok((hex::encode(hasher.finalize()), size))
    })
    .await
    .map_err(std::io::Error::other)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use portal_recording::EpisodeRecorder;

    fn take(path: &Path, steps: u64, metadata: Option<EpisodeMetadata>) {
        let mut rec = EpisodeRecorder::create(path).unwrap();
        let rgb = vec![60u8; 64 * 48 * 3];
        let depth = vec![800u16; 64 * 48];
        for i in 0..steps {
            let q = [0.01 * i as f32, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8];
            rec.joint_state(i * 33_333_333, &q, 0.0).unwrap();
            rec.action(i * 33_333_333, &q, 0.0).unwrap();
            let image = portal_recording::RgbdImage { width: 64, height: 48, rgb: &rgb, depth_mm: &depth };
            rec.camera(i * 33_333_333, "front", &image).unwrap();
        }
        match metadata {
            Some(m) => rec.finish(m).unwrap(),
            // Killed: the file stops mid-chunk, without its summary and footer.
            None => {
                drop(rec);
                let bytes = std::fs::read(path).unwrap();
                std::fs::write(path, &bytes[..bytes.len() * 3 / 4]).unwrap();
            }
        }
    }

    fn read(path: &Path) -> portal_recording::reader::Contents {
        portal_recording::reader::Contents::read(&std::fs::read(path).unwrap()[..]).unwrap()
    }

    #[test]
    fn a_stopped_workers_take_is_salvaged_as_interrupted_and_other_drafts_are_dropped() {
        let spool = tempfile::tempdir().unwrap();
        let at = |name: &str| spool.path().join(name);
        let base: EpisodeMetadata = [(meta::TASK, "scooping"), (meta::CAMERAS, "front"), (meta::TAKE, "3")].into_iter().collect();
        // A take cut short, a take finished but not sealed, and an evaluation trial's draft.
        let (cut, whole, trial) = (uuid::Uuid::new_v4().to_string(), uuid::Uuid::new_v4().to_string(), uuid::Uuid::new_v4().to_string());
        take(&at(&format!("{cut}.mcap.partial")), 2000, None);
        write_take_sidecar(&at(&format!("{cut}.mcap.partial")), &base).unwrap();
        let finished: EpisodeMetadata = [(meta::TASK, "scooping"), (meta::OUTCOME, "saved")].into_iter().collect();
        take(&at(&format!("{whole}.mcap.partial")), 50, Some(finished));
        write_take_sidecar(&at(&format!("{whole}.mcap.partial")), &base).unwrap();
        take(&at(&format!("{trial}.mcap.partial")), 2000, None);

        let uploader = Uploader::new("http://127.0.0.1:9", "t", spool.path().to_owned(), Duration::from_secs(1)).unwrap();
        let mut pending = uploader.pending();
        pending.sort();
        let mut want = vec![cut.clone(), whole.clone()];
        want.sort();
        assert_eq!(pending, want, "the trial's draft is dropped, both takes are pending");
        let left: Vec<String> =
            std::fs::read_dir(spool.path()).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
        assert_eq!(left.len(), 2, "no drafts, sidecars or temporary files are left: {left:?}");

        let salvaged = read(&at(&format!("{cut}.mcap")));
        let m = salvaged.metadata.clone().unwrap();
        let states = salvaged.counts().get("/robot/joint_states").copied().unwrap();
        assert!(states > 500 && states < 2000, "{states}");
        assert_eq!(
            (m.get(meta::OUTCOME), m.get(meta::TAKE), m.get(meta::STEPS)),
            (Some("interrupted"), Some("3"), Some(states.to_string().as_str()))
        );
        let frames: u64 = m.get(meta::FRAMES).unwrap().parse().unwrap();
        assert!(frames == states || frames + 1 == states, "one camera frame a step: {frames} for {states}");
        assert!(m.get(meta::END_REASON).unwrap().contains("the worker stopped during the take"), "{m:?}");
        // The finished take keeps its own metadata.
        assert_eq!(read(&at(&format!("{whole}.mcap"))).metadata.unwrap().get(meta::OUTCOME), Some("saved"));
    }
}
