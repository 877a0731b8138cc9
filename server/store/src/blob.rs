//! Large artifacts (policies, recordings, videos) live in an object store: a directory on local
//! disk by default, any S3-compatible service at scale. Keys are opaque `/`-separated paths.

use std::path::PathBuf;
use std::sync::Arc;

use bytes::Bytes;
use futures::{Stream, StreamExt, TryStreamExt};
use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, WriteMultipart};
use serde::Deserialize;

use crate::{StoreError, StoreResult};

/// `[blob]` in `portal.toml`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum BlobConfig {
    /// A directory on local disk (default: `<data-dir>/blobs`).
    Local { root: PathBuf },
    /// An S3-compatible bucket (AWS S3, MinIO, Ceph RGW, ...). Unset credentials fall back to
    /// the usual `AWS_*` environment variables.
    S3 {
        bucket: String,
        #[serde(default)]
        region: Option<String>,
        /// For non-AWS services, e.g. `http://127.0.0.1:9000`.
        #[serde(default)]
        endpoint: Option<String>,
        #[serde(default)]
        access_key_id: Option<String>,
        #[serde(default)]
        secret_access_key: Option<String>,
        /// Permit plain-http endpoints (local MinIO).
        #[serde(default)]
        allow_http: bool,
    },
}

#[derive(Clone)]
pub struct BlobStore {
    inner: Arc<dyn ObjectStore>,
    description: String,
    /// The directory of a local store, and the store itself (to place whole files in it).
    local: Option<(PathBuf, Arc<LocalFileSystem>)>,
}

impl std::fmt::Debug for BlobStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.description)
    }
}

impl BlobStore {
    pub fn open(config: &BlobConfig) -> StoreResult<Self> {
        match config {
            BlobConfig::Local { root } => {
                std::fs::create_dir_all(root)?;
                let fs = Arc::new(LocalFileSystem::new_with_prefix(root)?.with_automatic_cleanup(true));
                Ok(Self { inner: fs.clone(), description: format!("local:{}", root.display()), local: Some((root.clone(), fs)) })
            }
            BlobConfig::S3 { bucket, region, endpoint, access_key_id, secret_access_key, allow_http } => {
                let mut b = AmazonS3Builder::from_env().with_bucket_name(bucket).with_allow_http(*allow_http);
                if let Some(r) = region {
                    b = b.with_region(r);
                }
                if let Some(e) = endpoint {
                    b = b.with_endpoint(e);
                }
                if let Some(k) = access_key_id {
                    b = b.with_access_key_id(k);
                }
                if let Some(s) = secret_access_key {
                    b = b.with_secret_access_key(s);
                }
                let s3 = b.build().map_err(|e| StoreError::BlobConfig(e.to_string()))?;
                Ok(Self { inner: Arc::new(s3), description: format!("s3://{bucket}"), local: None })
            }
        }
    }

    /// Deletes the staging files of a local store (`KEY#N`, where a write goes before its
    /// rename) untouched for `older_than`: a server killed mid-write leaves one, invisible
    /// under its key but using disk. Blocking; how many were removed. (An S3 bucket drops
    /// incomplete multipart uploads by its own lifecycle rule.)
    pub fn sweep_staging(&self, older_than: std::time::Duration) -> usize {
        fn walk(dir: &std::path::Path, older_than: std::time::Duration, removed: &mut usize) {
            let Ok(entries) = std::fs::read_dir(dir) else { return };
            for entry in entries.flatten() {
                let (path, Ok(meta)) = (entry.path(), entry.metadata()) else { continue };
                if meta.is_dir() {
                    walk(&path, older_than, removed);
                    continue;
                }
                let name = entry.file_name();
                let staging =
                    name.to_string_lossy().rsplit_once('#').is_some_and(|(_, n)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
                let stale = meta.modified().ok().and_then(|m| m.elapsed().ok()).is_some_and(|age| age > older_than);
                if staging && stale && std::fs::remove_file(&path).is_ok() {
                    *removed += 1;
                }
            }
        }
        let mut removed = 0;
        if let Some((root, _)) = &self.local {
            walk(root, older_than, &mut removed);
        }
        removed
    }

    pub fn describe(&self) -> &str {
        &self.description
    }

    fn key(key: &str) -> StoreResult<ObjectPath> {
        ObjectPath::parse(key).map_err(|e| StoreError::BlobConfig(format!("bad blob key: {e}")))
    }

    pub async fn put(&self, key: &str, bytes: Bytes) -> StoreResult<()> {
        self.inner.put(&Self::key(key)?, PutPayload::from(bytes)).await?;
        Ok(())
    }

    /// Streams chunks into the store without holding the whole object in memory. On error the
    /// partial upload is aborted, so nothing half-written becomes visible under `key`.
    pub async fn put_stream<S, E>(&self, key: &str, mut chunks: S) -> StoreResult<u64>
    where
        S: Stream<Item = Result<Bytes, E>> + Unpin,
        StoreError: From<E>,
    {
        let upload = self.inner.put_multipart(&Self::key(key)?).await?;
        let mut writer = WriteMultipart::new(upload);
        let mut written = 0u64;
        while let Some(chunk) = chunks.next().await {
            match chunk {
                Ok(bytes) => {
                    written += bytes.len() as u64;
                    // Backpressure: at most a few parts in flight.
                    if let Err(e) = writer.wait_for_capacity(4).await {
                        writer.abort().await.ok();
                        return Err(e.into());
                    }
                    writer.put(bytes);
                }
                Err(e) => {
                    writer.abort().await.ok();
                    return Err(e.into());
                }
            }
        }
        writer.finish().await?;
        Ok(written)
    }

    /// Moves the finished file at `path` into the store under `key`; the file is gone
    /// afterwards. A local store on the same file system renames it, so its bytes are not
    /// copied at all; otherwise it is streamed in (and then removed).
    pub async fn put_file(&self, key: &str, path: &std::path::Path) -> StoreResult<u64> {
        let location = Self::key(key)?;
        if let Some((_, fs)) = &self.local {
            let (from, to) = (path.to_owned(), fs.path_to_filesystem(&location)?);
            let renamed = tokio::task::spawn_blocking(move || -> std::io::Result<u64> {
                let size = std::fs::metadata(&from)?.len();
                if let Some(dir) = to.parent() {
                    std::fs::create_dir_all(dir)?;
                }
                std::fs::rename(&from, &to)?;
                Ok(size)
            })
            .await
            .map_err(std::io::Error::other)?;
            match renamed {
                Ok(size) => return Ok(size),
                // Another file system (a blob root mounted elsewhere): copy instead.
                Err(e) if e.kind() == std::io::ErrorKind::CrossesDevices => {}
                Err(e) => return Err(e.into()),
            }
        }
        let file = tokio::fs::File::open(path).await?;
        // Megabyte reads: each read of a tokio file is a hop to a blocking thread.
        let written = self.put_stream(key, tokio_util::io::ReaderStream::with_capacity(file, 1 << 20)).await?;
        tokio::fs::remove_file(path).await?;
        Ok(written)
    }

    pub async fn get(&self, key: &str) -> StoreResult<Bytes> {
        Ok(self.inner.get(&Self::key(key)?).await?.bytes().await?)
    }

    /// The object's size and its bytes as a stream, for responses that must not buffer it.
    pub async fn get_stream(&self, key: &str) -> StoreResult<(u64, futures::stream::BoxStream<'static, StoreResult<Bytes>>)> {
        let result = self.inner.get(&Self::key(key)?).await?;
        let size = result.meta.size;
        Ok((size, result.into_stream().map(|c| c.map_err(StoreError::from)).boxed()))
    }

    /// The object's size in bytes.
    pub async fn size(&self, key: &str) -> StoreResult<u64> {
        Ok(self.inner.head(&Self::key(key)?).await?.size)
    }

    /// Bytes `range` of the object as a stream, so a large range is never held in memory.
    pub async fn get_range_stream(
        &self,
        key: &str,
        range: std::ops::Range<u64>,
    ) -> StoreResult<futures::stream::BoxStream<'static, StoreResult<Bytes>>> {
        let options = object_store::GetOptions { range: Some(object_store::GetRange::Bounded(range)), ..Default::default() };
        let result = self.inner.get_opts(&Self::key(key)?, options).await?;
        Ok(result.into_stream().map(|c| c.map_err(StoreError::from)).boxed())
    }

    pub async fn exists(&self, key: &str) -> StoreResult<bool> {
        match self.inner.head(&Self::key(key)?).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(e.into()),
        }
    }

    /// Deletes every object under `prefix` (a build's leftovers); how many there were.
    pub async fn delete_prefix(&self, prefix: &str) -> StoreResult<u64> {
        let prefix = Self::key(prefix.trim_end_matches('/'))?;
        let keys: Vec<ObjectPath> = self.inner.list(Some(&prefix)).map(|m| m.map(|m| m.location)).try_collect().await?;
        for key in &keys {
            match self.inner.delete(key).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(keys.len() as u64)
    }

    /// Deleting a missing object is not an error.
    pub async fn delete(&self, key: &str) -> StoreResult<()> {
        match self.inner.delete(&Self::key(key)?).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_file_put_into_a_local_store_is_moved_whole() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = BlobStore::open(&BlobConfig::Local { root: dir.path().join("blobs") }).unwrap();
        let file = dir.path().join("upload");
        let bytes: Vec<u8> = (0..3_000_000u32).map(|i| (i % 251) as u8).collect();
        std::fs::write(&file, &bytes).unwrap();
        assert_eq!(blobs.put_file("policies/1/a.tar", &file).await.unwrap(), bytes.len() as u64);
        assert!(!file.exists(), "the file was moved, not copied");
        assert_eq!(blobs.get("policies/1/a.tar").await.unwrap(), bytes);
        // A missing file is an error and leaves nothing under the key.
        assert!(blobs.put_file("policies/1/b.tar", &file).await.is_err());
        assert!(!blobs.exists("policies/1/b.tar").await.unwrap());
    }

    #[test]
    fn only_old_staging_files_are_swept() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(&BlobConfig::Local { root: dir.path().to_owned() }).unwrap();
        let sub = dir.path().join("packages");
        std::fs::create_dir_all(&sub).unwrap();
        let names = ["old.tar#1", "fresh.tar#2", "old-blob#v2", "old-blob"];
        for n in names {
            std::fs::write(sub.join(n), b"x").unwrap();
        }
        let long_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(7200);
        for n in ["old.tar#1", "old-blob#v2", "old-blob"] {
            std::fs::File::options().write(true).open(sub.join(n)).unwrap().set_modified(long_ago).unwrap();
        }
        assert_eq!(store.sweep_staging(std::time::Duration::from_secs(3600)), 1);
        let left: Vec<bool> = names.iter().map(|n| sub.join(n).exists()).collect();
        assert_eq!(left, [false, true, true, true], "a fresh write and real blobs are kept");
    }

    #[tokio::test]
    async fn local_round_trip_stream_and_delete() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = BlobStore::open(&BlobConfig::Local { root: dir.path().join("b") }).unwrap();
        blobs.put("a/one.bin", Bytes::from_static(b"hello")).await.unwrap();
        assert_eq!(&blobs.get("a/one.bin").await.unwrap()[..], b"hello");

        let chunks: Vec<Result<Bytes, std::io::Error>> = (0..64).map(|i| Ok(Bytes::from(vec![i as u8; 100_000]))).collect();
        let n = blobs.put_stream("a/big.bin", futures::stream::iter(chunks)).await.unwrap();
        assert_eq!(n, 6_400_000);
        let got = blobs.get("a/big.bin").await.unwrap();
        assert_eq!(got.len(), 6_400_000);
        assert_eq!(got[100_000], 1);

        assert!(blobs.exists("a/one.bin").await.unwrap());
        blobs.delete("a/one.bin").await.unwrap();
        blobs.delete("a/one.bin").await.unwrap();
        assert!(!blobs.exists("a/one.bin").await.unwrap());
    }

    #[tokio::test]
    async fn failed_stream_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = BlobStore::open(&BlobConfig::Local { root: dir.path().to_path_buf() }).unwrap();
        let chunks: Vec<Result<Bytes, std::io::Error>> =
            vec![Ok(Bytes::from(vec![1u8; 10_000_000])), Err(std::io::Error::other("client went away"))];
        assert!(blobs.put_stream("x/partial.bin", futures::stream::iter(chunks)).await.is_err());
        assert!(!blobs.exists("x/partial.bin").await.unwrap());
    }

    #[test]
    fn s3_config_parses_and_builds() {
        let cfg: BlobConfig = toml::from_str(
            "kind = 's3'\nbucket = 'portal'\nendpoint = 'http://127.0.0.1:9000'\nallow_http = true\nregion = 'us-east-1'\naccess_key_id = 'k'\nsecret_access_key = 's'",
        )
        .unwrap();
        let blobs = BlobStore::open(&cfg).unwrap();
        assert_eq!(blobs.describe(), "s3://portal");
    }
}
