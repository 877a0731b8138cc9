//! Getting recordings to the portal: each episode is written into a spool directory, uploaded
//! with its SHA-256 (`PUT /api/v1/worker/episodes/{id}`), and deleted only once the server has
//! confirmed it. Network failures and server errors are retried with backoff for as long as it
//! takes; a recording the server refuses outright is moved aside to `rejected/` with the reason.
//! A worker that restarts uploads whatever is still in its spool.

use std::path::{Path, PathBuf};
use std::time::Duration;

use portal_protocol::api::EpisodeReceipt;
use portal_protocol::worker::SHA256_HEADER;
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
        // Drafts left by a worker that stopped mid-episode are incomplete.
        for entry in std::fs::read_dir(&spool)?.flatten() {
            if entry.file_name().to_string_lossy().ends_with(".mcap.partial") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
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
