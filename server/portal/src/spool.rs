//! Large files in and out. Uploads land in the server's scratch directory under `DATA_DIR/tmp`
//! first: streamed to a temporary file while hashed and size-limited, checked there, and only
//! then moved into the blob store (renamed, for a local one on the same disk).
//! Downloads stream from the blob store without buffering.

use std::path::{Path, PathBuf};

use axum::body::Body;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};

use bytes::Bytes;
use futures::{Stream, StreamExt};
use sha2::{Digest, Sha256};

use portal_store::BlobStore;

use crate::error::{AppError, AppResult};

/// A temporary file, deleted however the request ends.
pub struct TempFile(pub PathBuf);

/// This server's own directory for temporary files, `DATA_DIR/tmp/<id>/`, with an exclusive
/// lock on its `.lock` file held for as long as the server runs. Servers sharing a data
/// directory each have their own, so one that starts can tell a dead server's leftovers (the
/// lock is free, however the server died) from a live one's files.
pub struct ScratchDir {
    path: PathBuf,
    _lock: std::fs::File,
}

/// Loose files directly under `DATA_DIR/tmp` (from versions before per-server directories)
/// and half-made directories are removed once untouched this long.
pub const STALE_TEMP_AFTER: std::time::Duration = std::time::Duration::from_secs(3600);

impl ScratchDir {
    pub fn create(data_dir: &Path) -> std::io::Result<ScratchDir> {
        let root = data_dir.join("tmp");
        let id = uuid::Uuid::new_v4().simple().to_string();
        // Made under a dot name and renamed once locked, so a sweep never sees it unlocked.
        let making = root.join(format!(".new-{id}"));
        std::fs::create_dir_all(&making)?;
        let lock = std::fs::File::create(making.join(".lock"))?;
        lock.lock()?;
        let path = root.join(&id);
        std::fs::rename(&making, &path)?;
        Ok(ScratchDir { path, _lock: lock })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Removes what servers that are gone left under `DATA_DIR/tmp`: every server directory whose
/// lock is free, and loose files or half-made directories untouched for `older_than`.
/// Blocking; how many entries were removed.
pub fn sweep(data_dir: &Path, older_than: std::time::Duration) -> usize {
    let Ok(entries) = std::fs::read_dir(data_dir.join("tmp")) else { return 0 };
    let mut removed = 0;
    for entry in entries.flatten() {
        let (path, Ok(meta)) = (entry.path(), entry.metadata()) else { continue };
        let stale = || meta.modified().ok().and_then(|m| m.elapsed().ok()).is_some_and(|age| age > older_than);
        let gone = if !meta.is_dir() {
            stale() && std::fs::remove_file(&path).is_ok()
        } else if entry.file_name().to_string_lossy().starts_with('.') {
            stale() && std::fs::remove_dir_all(&path).is_ok()
        } else {
            // Taking the lock proves its server is gone; a directory without one never had a server.
            let free = match std::fs::File::open(path.join(".lock")) {
                Ok(lock) => lock.try_lock().is_ok(),
                Err(e) => e.kind() == std::io::ErrorKind::NotFound && stale(),
            };
            free && std::fs::remove_dir_all(&path).is_ok()
        };
        removed += usize::from(gone);
    }
    removed
}

impl TempFile {
    /// A new name in this server's scratch directory.
    pub fn new(scratch: &ScratchDir, prefix: &str) -> TempFile {
        TempFile(scratch.path().join(format!("{prefix}-{}", uuid::Uuid::new_v4())))
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Writes `chunks` to `path`; its SHA-256 (hex) and size. More than `limit` bytes is
/// `too_large`; a broken stream is a bad request.
pub async fn write_hashed<S, E>(path: &Path, mut chunks: S, limit: u64, too_large: impl Fn() -> AppError) -> AppResult<(String, u64)>
where
    S: Stream<Item = Result<Bytes, E>> + Unpin,
    E: std::fmt::Display,
{
    // Network chunks are a few KiB: they are gathered into pieces of about a megabyte. One
    // blocking thread writes each piece (one vectored write, straight from the chunks: no copy
    // in user space) while another hashes it, so the hash, the largest cost of an upload,
    // overlaps the kernel's copy instead of adding to it. The chunks are shared, not copied,
    // and at most two pieces wait for each thread, so memory stays flat whatever the size.
    const PIECE_BYTES: usize = 1 << 20;
    let internal = |e: std::io::Error| AppError::Internal(e.into());
    let file = tokio::fs::File::create(path).await.map_err(internal)?.into_std().await;
    let (to_writer, mut writing) = tokio::sync::mpsc::channel::<Vec<Bytes>>(2);
    let (to_hasher, mut hashing) = tokio::sync::mpsc::channel::<Vec<Bytes>>(2);
    let writer = tokio::task::spawn_blocking(move || -> std::io::Result<()> {
        let mut file = file;
        while let Some(piece) = writing.blocking_recv() {
            write_all_chunks(&mut file, &piece)?;
        }
        Ok(())
    });
    let hasher = tokio::task::spawn_blocking(move || {
        let mut hasher = Sha256::new();
        while let Some(piece) = hashing.blocking_recv() {
            piece.iter().for_each(|chunk| hasher.update(chunk));
        }
        hex::encode(hasher.finalize())
    });
    let send = async |piece: Vec<Bytes>| to_hasher.send(piece.clone()).await.is_ok() && to_writer.send(piece).await.is_ok();
    let mut size = 0u64;
    let (mut pending, mut pending_bytes) = (Vec::new(), 0);
    while let Some(chunk) = chunks.next().await {
        // Returning early drops the senders: the threads stop, and the caller deletes the file.
        let chunk = chunk.map_err(|e| AppError::BadRequest(format!("the upload broke off: {e}")))?;
        size += chunk.len() as u64;
        if size > limit {
            return Err(too_large());
        }
        pending_bytes += chunk.len();
        pending.push(chunk);
        if pending_bytes >= PIECE_BYTES {
            pending_bytes = 0;
            if !send(std::mem::take(&mut pending)).await {
                break; // the writer failed: its error is below
            }
        }
    }
    send(pending).await;
    drop((to_writer, to_hasher));
    writer.await.map_err(|e| AppError::Internal(e.into()))?.map_err(internal)?;
    let sha256 = hasher.await.map_err(|e| AppError::Internal(e.into()))?;
    Ok((sha256, size))
}

/// Writes every chunk, in order, with as few `writev` calls as the kernel allows.
fn write_all_chunks(file: &mut std::fs::File, chunks: &[Bytes]) -> std::io::Result<()> {
    use std::io::{IoSlice, Write};
    let mut slices: Vec<IoSlice> = chunks.iter().filter(|c| !c.is_empty()).map(|c| IoSlice::new(c)).collect();
    let mut rest = &mut slices[..];
    while !rest.is_empty() {
        match file.write_vectored(rest) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => IoSlice::advance_slices(&mut rest, n),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Moves a checked temporary file into the blob store under `key` (a local store renames
/// it: its bytes cross the disk once, when they arrive).
pub async fn store(blobs: &BlobStore, temp: TempFile, key: &str) -> AppResult<()> {
    blobs.put_file(key, temp.path()).await.map_err(|e| AppError::Internal(e.into()))?;
    Ok(())
}

/// Submission `id`'s stored package, for the cell that is to run it (`package.tar`).
pub async fn cell_package(store: &dyn portal_store::Store, blobs: &BlobStore, id: i64) -> AppResult<Response> {
    let sub = store.submission(id).await?.ok_or_else(|| AppError::not_found("submission"))?;
    let key = sub.package_key.ok_or_else(|| AppError::not_found("package"))?;
    attachment(blobs, &key, "application/x-tar", "package.tar").await
}

/// A private attachment streamed from the blob store; `filename` must be plain ASCII.
pub async fn attachment(blobs: &BlobStore, key: &str, content_type: &'static str, filename: &str) -> AppResult<Response> {
    let (size, stream) = blobs.get_stream(key).await.map_err(|e| AppError::Internal(e.into()))?;
    let mut res = Body::from_stream(stream).into_response();
    let h = res.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(size));
    let disposition = HeaderValue::from_str(&format!("attachment; filename=\"{filename}\"")).map_err(|e| AppError::Internal(e.into()))?;
    h.insert(header::CONTENT_DISPOSITION, disposition);
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("private, no-store"));
    Ok(res)
}

/// Streams a stored blob inline, honouring a single HTTP byte `Range` (video players seek
/// with them, download tools resume with them); other range forms get the whole file. Neither
/// is buffered, whatever its size.
pub async fn ranged(
    blobs: &BlobStore,
    key: &str,
    range: Option<&str>,
    content_type: &'static str,
    cache: &'static str,
    filename: &str,
) -> AppResult<Response> {
    use axum::http::StatusCode;
    let size = blobs.size(key).await.map_err(|e| AppError::Internal(e.into()))?;
    let disposition = HeaderValue::from_str(&format!("inline; filename=\"{filename}\"")).map_err(|e| AppError::Internal(e.into()))?;
    let common = |res: &mut Response| {
        let h = res.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
        h.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
        h.insert(header::CONTENT_DISPOSITION, disposition.clone());
    };
    match range.map(|r| parse_range(r, size)) {
        None | Some(RangeAnswer::Ignore) => {
            let (_, stream) = blobs.get_stream(key).await.map_err(|e| AppError::Internal(e.into()))?;
            let mut res = Body::from_stream(stream).into_response();
            common(&mut res);
            res.headers_mut().insert(header::CONTENT_LENGTH, HeaderValue::from(size));
            Ok(res)
        }
        Some(RangeAnswer::Unsatisfiable) => {
            let mut res = (StatusCode::RANGE_NOT_SATISFIABLE, "").into_response();
            common(&mut res);
            res.headers_mut().insert(header::CONTENT_RANGE, HeaderValue::from_str(&format!("bytes */{size}")).expect("ascii"));
            Ok(res)
        }
        Some(RangeAnswer::Range(start, end)) => {
            let stream = blobs.get_range_stream(key, start..end + 1).await.map_err(|e| AppError::Internal(e.into()))?;
            let mut res = (StatusCode::PARTIAL_CONTENT, Body::from_stream(stream)).into_response();
            common(&mut res);
            res.headers_mut().insert(header::CONTENT_LENGTH, HeaderValue::from(end + 1 - start));
            res.headers_mut().insert(header::CONTENT_RANGE, HeaderValue::from_str(&format!("bytes {start}-{end}/{size}")).expect("ascii"));
            Ok(res)
        }
    }
}

#[derive(Debug, PartialEq)]
enum RangeAnswer {
    /// Inclusive byte range.
    Range(u64, u64),
    Unsatisfiable,
    /// Not a single byte range we serve (multiple ranges, other units, garbage): send it all.
    Ignore,
}

fn parse_range(value: &str, size: u64) -> RangeAnswer {
    let Some(spec) = value.trim().strip_prefix("bytes=") else { return RangeAnswer::Ignore };
    if spec.contains(',') {
        return RangeAnswer::Ignore;
    }
    let Some((a, b)) = spec.trim().split_once('-') else { return RangeAnswer::Ignore };
    let (a, b) = (a.trim(), b.trim());
    let parse = |s: &str| s.parse::<u64>().ok();
    let (start, end) = match (a.is_empty(), b.is_empty()) {
        (false, true) => match parse(a) {
            Some(s) => (s, size.saturating_sub(1)),
            None => return RangeAnswer::Ignore,
        },
        (false, false) => match (parse(a), parse(b)) {
            (Some(s), Some(e)) if s <= e => (s, e.min(size.saturating_sub(1))),
            _ => return RangeAnswer::Ignore,
        },
        (true, false) => match parse(b) {
            Some(0) => return RangeAnswer::Unsatisfiable,
            Some(n) => (size.saturating_sub(n), size.saturating_sub(1)),
            None => return RangeAnswer::Ignore,
        },
        (true, true) => return RangeAnswer::Ignore,
    };
    if size == 0 || start >= size { RangeAnswer::Unsatisfiable } else { RangeAnswer::Range(start, end) }
}

#[cfg(test)]
mod tests {
    use super::{RangeAnswer::*, parse_range, write_hashed};
    use crate::error::AppError;
    use bytes::Bytes;
    use sha2::{Digest, Sha256};

    /// Uneven chunks (empty ones among them) over about 3 MB: several pieces and a partial one.
    fn chunks() -> Vec<Bytes> {
        (0..3000usize).map(|i| Bytes::from(vec![(i % 251) as u8; (i * 37) % 2000])).collect()
    }

    #[tokio::test]
    async fn write_hashed_writes_and_hashes_every_chunk_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("upload");
        let all: Vec<u8> = chunks().iter().flat_map(|c| c.iter().copied()).collect();
        let stream = futures::stream::iter(chunks().into_iter().map(Ok::<_, std::io::Error>));
        let (sha256, size) = write_hashed(&path, stream, u64::MAX, || AppError::BadRequest("too large".into())).await.unwrap();
        assert_eq!(size, all.len() as u64);
        assert!(std::fs::read(&path).unwrap() == all, "the file holds every byte, in order");
        assert_eq!(sha256, hex::encode(Sha256::digest(&all)));
    }

    #[tokio::test]
    async fn write_hashed_refuses_past_the_limit_and_a_broken_stream() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("upload");
        let stream = futures::stream::iter(chunks().into_iter().map(Ok::<_, std::io::Error>));
        let too_large = write_hashed(&path, stream, 1_000_000, || AppError::BadRequest("too large".into())).await;
        assert!(matches!(too_large, Err(AppError::BadRequest(m)) if m == "too large"));
        let broken = futures::stream::iter(vec![Ok(Bytes::from_static(b"abc")), Err(std::io::Error::other("reset"))]);
        let broken = write_hashed(&path, broken, u64::MAX, || AppError::BadRequest("too large".into())).await;
        assert!(matches!(broken, Err(AppError::BadRequest(m)) if m.contains("broke off")));
    }

    #[test]
    fn ranges() {
        assert_eq!(parse_range("bytes=0-99", 1000), Range(0, 99));
        assert_eq!(parse_range("bytes=900-", 1000), Range(900, 999));
        assert_eq!(parse_range("bytes=-100", 1000), Range(900, 999));
        assert_eq!(parse_range("bytes=0-5000", 1000), Range(0, 999));
        assert_eq!(parse_range("bytes=1000-", 1000), Unsatisfiable);
        assert_eq!(parse_range("bytes=-0", 1000), Unsatisfiable);
        assert_eq!(parse_range("bytes=5-2", 1000), Ignore);
        assert_eq!(parse_range("bytes=0-1,5-6", 1000), Ignore);
        assert_eq!(parse_range("items=0-1", 1000), Ignore);
        assert_eq!(parse_range("bytes=x-", 1000), Ignore);
    }
}
