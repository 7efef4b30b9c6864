//! `aobake bench store`: what the durable job store costs. Two measurements on the store a URL
//! names (SQLite file or PostgreSQL):
//!
//! - per job, serially: everything a job's life asks of the store besides the bake (the input
//!   blob written, the row inserted, claimed, one heartbeat, the result blob written, the
//!   commit, the input deleted, the row read back as `GET /v1/jobs/{id}` does), the mean and
//!   p99 over `jobs`;
//! - claims per second with `claimers` concurrent claimers draining `jobs` queued jobs (each
//!   claim followed by its commit, as a worker does), which bounds how many workers one
//!   database can feed.

use std::time::{Duration, Instant};

use bytes::Bytes;
use uuid::Uuid;

use super::{BenchError, Writers};
use crate::store::{Blobs, Finish, JobStore, NewJob, StoreConfig, StoreError};

/// What to measure.
#[derive(Debug, Clone)]
pub struct StoreParams {
    pub queue: String,
    pub blobs: String,
    /// Jobs of each measurement.
    pub jobs: usize,
    /// Concurrent claimers of the claim measurement.
    pub claimers: usize,
    /// Bytes of each job's input and result blob.
    pub blob_bytes: usize,
}

impl From<StoreError> for BenchError {
    fn from(e: StoreError) -> BenchError {
        BenchError::BadParam(e.to_string())
    }
}

fn new_job(i: usize, len: usize) -> NewJob {
    let id = Uuid::new_v4();
    NewJob {
        id,
        spec: r#"{"input":"xyz","output":"glb","options":[]}"#.into(),
        device: "auto",
        input_key: Blobs::input_key(id),
        input_len: len as u64,
        request_hash: format!("bench-{i}-{id}"),
        idempotency_key: None,
    }
}

/// One job's life in the store, without the bake.
async fn one_job(store: &JobStore, i: usize, blob: &Bytes) -> Result<(), BenchError> {
    let job = new_job(i, blob.len());
    store.blobs.put(&job.input_key, blob.clone()).await?;
    store.create(&job).await?;
    let claim = store
        .claim("bench", &["auto"])
        .await?
        .ok_or_else(|| BenchError::BadParam("a queued job was not claimed".into()))?;
    store.heartbeat(claim.id, claim.attempt, 0.5).await?;
    let key = Blobs::result_key(claim.id, claim.attempt);
    store.blobs.put(&key, blob.clone()).await?;
    let finish = Finish::Succeeded {
        result_key: key,
        result_len: blob.len() as u64,
        report: "{}".into(),
    };
    store.finish(claim.id, claim.attempt, &finish).await?;
    store.drop_input(claim.id).await?;
    store.get(claim.id).await?;
    Ok(())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Writes one JSON line per measurement to `out.table`.
pub fn run(params: &StoreParams, out: Writers<'_>) -> Result<(), BenchError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(measure(params, out))
}

async fn measure(params: &StoreParams, out: Writers<'_>) -> Result<(), BenchError> {
    let store = JobStore::open(&StoreConfig {
        queue: params.queue.clone(),
        blobs: params.blobs.clone(),
        max_attempts: 3,
        lease: Duration::from_secs(30),
    })
    .await?;
    let blob = Bytes::from(vec![7u8; params.blob_bytes]);
    let jobs = params.jobs.max(1);
    // Warm the connections and the caches.
    for i in 0..jobs.min(20) {
        one_job(&store, i, &blob).await?;
    }
    let mut ms = Vec::with_capacity(jobs);
    for i in 0..jobs {
        let t = Instant::now();
        one_job(&store, i, &blob).await?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    writeln!(
        out.table,
        "{}",
        serde_json::json!({
            "bench": "per_job",
            "queue": store.describe,
            "blobs": store.blobs.describe,
            "jobs": jobs,
            "blob_bytes": params.blob_bytes,
            "mean_ms": mean,
            "p50_ms": percentile(&ms, 0.5),
            "p99_ms": percentile(&ms, 0.99),
        })
    )?;

    for i in 0..jobs {
        store.create(&new_job(i, 0)).await?;
    }
    let claimers = params.claimers.max(1);
    let start = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..claimers {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let name = format!("claimer-{c}");
            let mut n = 0usize;
            while let Some(claim) = store.claim(&name, &["auto"]).await? {
                let done = Finish::Failed { error: "{}".into() };
                store.finish(claim.id, claim.attempt, &done).await?;
                n += 1;
            }
            Ok::<usize, StoreError>(n)
        }));
    }
    let mut claimed = 0;
    for t in tasks {
        claimed += t.await.map_err(|e| BenchError::BadParam(e.to_string()))??;
    }
    let seconds = start.elapsed().as_secs_f64();
    writeln!(
        out.table,
        "{}",
        serde_json::json!({
            "bench": "claims",
            "queue": store.describe,
            "claimers": claimers,
            "claimed": claimed,
            "seconds": seconds,
            "claims_per_second": claimed as f64 / seconds,
        })
    )?;
    if claimed != jobs {
        writeln!(out.notes, "claimed {claimed} of {jobs} queued jobs")?;
    }
    store.close().await;
    Ok(())
}
