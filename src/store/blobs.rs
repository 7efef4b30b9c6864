//! The blobs of jobs (inputs and results) in object storage, through the `object_store` crate:
//! a local folder (the embedded default, or a folder shared by many nodes), `s3://bucket/prefix`
//! (AWS or any S3-compatible service; endpoint and credentials from the usual `AWS_*`
//! environment variables) or `memory://` (one process, for tests).

use std::path::Path as FsPath;
use std::sync::Arc;

use bytes::Bytes;
use futures_util::stream::{BoxStream, StreamExt, TryStreamExt};
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, WriteMultipart};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use uuid::Uuid;

use super::StoreError;

/// Where blobs go, and the key prefix under which this service keeps them.
#[derive(Debug, Clone)]
pub struct Blobs {
    store: Arc<dyn ObjectStore>,
    prefix: Path,
    /// What the store is, for logs and `/readyz` (no credentials).
    pub describe: String,
}

impl Blobs {
    /// Opens `location`: `s3://bucket/prefix`, `memory://`, `file:///dir` or a folder path
    /// (created when missing).
    pub fn open(location: &str) -> Result<Blobs, StoreError> {
        Blobs::open_with(location, std::iter::empty())
    }

    /// [`Blobs::open`], with S3 settings (`AWS_ENDPOINT`, `AWS_ACCESS_KEY_ID`, ...) given here
    /// over the environment's.
    pub fn open_with(
        location: &str,
        s3_settings: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Blobs, StoreError> {
        if let Some(rest) = location.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(StoreError::Config(format!(
                    "{location}: an S3 location is s3://bucket/prefix"
                )));
            }
            let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket);
            for (key, value) in s3_settings {
                let key: AmazonS3ConfigKey = key
                    .to_ascii_lowercase()
                    .parse()
                    .map_err(|e| StoreError::Config(format!("{key}: {e}")))?;
                builder = builder.with_config(key, value);
            }
            let store = builder
                .build()
                .map_err(|e| StoreError::Config(format!("{location}: {e}")))?;
            return Ok(Blobs {
                store: Arc::new(store),
                prefix: Path::from(prefix),
                describe: format!("s3://{bucket}/{prefix}"),
            });
        }
        if location == "memory://" {
            return Ok(Blobs {
                store: Arc::new(InMemory::new()),
                prefix: Path::default(),
                describe: "memory://".into(),
            });
        }
        let dir = location.strip_prefix("file://").unwrap_or(location);
        Blobs::folder(FsPath::new(dir))
    }

    /// A local (or shared, network-mounted) folder.
    pub fn folder(dir: &FsPath) -> Result<Blobs, StoreError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| StoreError::Config(format!("{}: {e}", dir.display())))?;
        let store = LocalFileSystem::new_with_prefix(dir)
            .map_err(|e| StoreError::Config(format!("{}: {e}", dir.display())))?;
        Ok(Blobs {
            store: Arc::new(store),
            prefix: Path::default(),
            describe: dir.display().to_string(),
        })
    }

    fn path(&self, key: &str) -> Path {
        let mut p = self.prefix.clone();
        for part in key.split('/') {
            p = p.clone().join(part);
        }
        p
    }

    /// The key of a job's input.
    pub fn input_key(id: Uuid) -> String {
        format!("inputs/{id}")
    }

    /// The key of one attempt's result: a late result of a lost attempt never overwrites the
    /// one the job row points at.
    pub fn result_key(id: Uuid, attempt: i64) -> String {
        format!("results/{id}/{attempt}")
    }

    pub async fn put(&self, key: &str, bytes: Bytes) -> Result<(), StoreError> {
        self.store
            .put(&self.path(key), PutPayload::from_bytes(bytes))
            .await?;
        Ok(())
    }

    /// A writer that uploads in parts as bytes arrive (a multipart upload on S3, a temporary
    /// file renamed at the end in a folder): an upload is never held whole in memory.
    pub async fn writer(&self, key: &str) -> Result<BlobWriter, StoreError> {
        let upload = self.store.put_multipart(&self.path(key)).await?;
        Ok(BlobWriter {
            inner: WriteMultipart::new_with_chunk_size(upload, 5 << 20),
        })
    }

    pub async fn get(&self, key: &str) -> Result<Bytes, StoreError> {
        Ok(self.store.get(&self.path(key)).await?.bytes().await?)
    }

    /// A blob's size in bytes.
    pub async fn len(&self, key: &str) -> Result<u64, StoreError> {
        Ok(self.store.head(&self.path(key)).await?.size)
    }

    /// A blob as it arrives from the store, with its size: a large result is sent to its
    /// client without being held whole in memory.
    pub async fn stream(
        &self,
        key: &str,
    ) -> Result<(u64, BoxStream<'static, Result<Bytes, StoreError>>), StoreError> {
        let got = self.store.get(&self.path(key)).await?;
        let size = got.meta.size;
        Ok((size, got.into_stream().map_err(StoreError::from).boxed()))
    }

    /// Writes a blob into the file `to` as it arrives (a big job's input, for the streamed
    /// readers).
    pub async fn download(&self, key: &str, to: &FsPath) -> Result<u64, StoreError> {
        let mut chunks = self.store.get(&self.path(key)).await?.into_stream();
        let mut file = tokio::fs::File::create(to)
            .await
            .map_err(StoreError::Spool)?;
        let mut written = 0;
        while let Some(chunk) = chunks.try_next().await? {
            file.write_all(&chunk).await.map_err(StoreError::Spool)?;
            written += chunk.len() as u64;
        }
        file.flush().await.map_err(StoreError::Spool)?;
        Ok(written)
    }

    /// Uploads the file `from` in parts (a big job's result): it is never whole in memory.
    pub async fn upload(&self, key: &str, from: &FsPath) -> Result<u64, StoreError> {
        let mut file = tokio::fs::File::open(from)
            .await
            .map_err(StoreError::Spool)?;
        let mut writer = self.writer(key).await?;
        let mut buffer = vec![0u8; 4 << 20];
        let mut sent = 0;
        loop {
            let n = match file.read(&mut buffer).await {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) => {
                    writer.abort().await;
                    return Err(StoreError::Spool(e));
                }
            };
            if let Err(e) = writer.write(&buffer[..n]).await {
                writer.abort().await;
                return Err(e);
            }
            sent += n as u64;
        }
        writer.finish().await?;
        Ok(sent)
    }

    pub async fn copy(&self, from: &str, to: &str) -> Result<(), StoreError> {
        self.store.copy(&self.path(from), &self.path(to)).await?;
        Ok(())
    }

    /// Deletes a blob; one already gone is not an error.
    pub async fn delete(&self, key: &str) -> Result<(), StoreError> {
        match self.store.delete(&self.path(key)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }

    /// Whether the store answers (for `/readyz`): a missing probe key is an answer.
    pub async fn ping(&self) -> Result<(), StoreError> {
        match self.store.head(&self.path("ready-probe")).await {
            Ok(_) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }
}

/// An upload in progress ([`Blobs::writer`]).
pub struct BlobWriter {
    inner: WriteMultipart,
}

impl BlobWriter {
    /// Adds bytes, waiting while too many parts are in flight.
    pub async fn write(&mut self, bytes: &[u8]) -> Result<(), StoreError> {
        self.inner.wait_for_capacity(4).await?;
        self.inner.write(bytes);
        Ok(())
    }

    pub async fn finish(self) -> Result<(), StoreError> {
        self.inner.finish().await?;
        Ok(())
    }

    /// Gives the upload up (the body was refused): nothing stays behind.
    pub async fn abort(self) {
        let _ = self.inner.abort().await;
    }
}
