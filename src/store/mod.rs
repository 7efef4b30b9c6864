//! The durable job store (SPEC section 10): jobs, their leases and results, shared by every
//! API and worker node.
//!
//! Rows hold metadata only; inputs and results are blobs ([`blobs`]). One SQL text serves both
//! engines through sqlx's Any driver: SQLite, the embedded default (a file under
//! `--data-dir`), and PostgreSQL for a fleet. They differ in one clause: a claim in PostgreSQL
//! skips rows other claimers hold (`FOR UPDATE SKIP LOCKED`); in SQLite the single `UPDATE`
//! statement holds the database's write lock, so two claims never take one job.
//!
//! Delivery is at least once, effectively once: a claim leases a job to a worker and bumps its
//! `attempt`, the fencing token; the worker renews the lease by heartbeats; a lease that
//! expires (the worker died) sends the job back to the queue, or fails it after
//! `max_attempts` claims; a result is committed only while the attempt still holds the job, so
//! a late result of a lost attempt is discarded.

pub mod blobs;

use std::path::Path as FsPath;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, AssertSqlSafe, Row};
use utoipa::ToSchema;
use uuid::Uuid;

pub use self::blobs::{BlobWriter, Blobs};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("job store: {0}")]
    Db(#[from] sqlx::Error),
    #[error("job store migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("blob store: {0}")]
    Blob(#[from] object_store::Error),
    #[error("{0}")]
    Config(String),
    /// A blob's local copy (a big job's input or result file) could not be read or written.
    #[error("a blob's local file: {0}")]
    Spool(std::io::Error),
    #[error("job store: a row that cannot be read: {0}")]
    Corrupt(String),
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl Status {
    pub fn is_finished(self) -> bool {
        matches!(self, Status::Succeeded | Status::Failed | Status::Cancelled)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Status::Queued => "queued",
            Status::Running => "running",
            Status::Succeeded => "succeeded",
            Status::Failed => "failed",
            Status::Cancelled => "cancelled",
        }
    }
}

impl FromStr for Status {
    type Err = StoreError;
    fn from_str(s: &str) -> Result<Status, StoreError> {
        Ok(match s {
            "queued" => Status::Queued,
            "running" => Status::Running,
            "succeeded" => Status::Succeeded,
            "failed" => Status::Failed,
            "cancelled" => Status::Cancelled,
            other => return Err(StoreError::Corrupt(format!("status {other:?}"))),
        })
    }
}

/// Which engine holds the rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    Sqlite,
    Postgres,
}

/// How a store is opened.
#[derive(Debug, Clone)]
pub struct StoreConfig {
    /// `sqlite://FILE` or `postgres://...`.
    pub queue: String,
    /// Where blobs go ([`Blobs::open`]).
    pub blobs: String,
    /// Claims of one job before it fails (a job that kills its worker every time).
    pub max_attempts: u32,
    /// How long a claim holds a job without a heartbeat.
    pub lease: Duration,
}

impl StoreConfig {
    /// The embedded default: `DIR/jobs.sqlite` and the blob folder `DIR/blobs`.
    pub fn data_dir(dir: &FsPath) -> StoreConfig {
        StoreConfig {
            queue: format!("sqlite://{}?mode=rwc", dir.join("jobs.sqlite").display()),
            blobs: dir.join("blobs").display().to_string(),
            max_attempts: 3,
            lease: Duration::from_secs(10),
        }
    }
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: Uuid,
    /// What to bake, as JSON (the service's `JobSpec`).
    pub spec: String,
    /// The `device` option: which workers may claim it.
    pub device: &'static str,
    pub input_key: String,
    pub input_len: u64,
    pub request_hash: String,
    pub idempotency_key: Option<String>,
}

/// What [`JobStore::create`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Created {
    /// A new job, queued.
    New(Uuid),
    /// The Idempotency-Key names a job with the same request: that job.
    Existing(Uuid),
    /// The Idempotency-Key names a job with another request.
    KeyReused(Uuid),
}

/// A job as the API shows it.
#[derive(Debug, Clone)]
pub struct JobRow {
    pub id: Uuid,
    pub status: Status,
    pub spec: String,
    pub attempt: i64,
    pub progress: f32,
    pub cancel_requested: bool,
    /// Problem JSON.
    pub error: Option<String>,
    /// Report JSON.
    pub report: Option<String>,
    pub result_key: Option<String>,
    pub result_len: u64,
}

/// A job a worker holds.
#[derive(Debug, Clone)]
pub struct Claim {
    pub id: Uuid,
    /// The fencing token: every write of this claim names it.
    pub attempt: i64,
    pub spec: String,
    pub input_key: String,
}

/// How an attempt ended.
#[derive(Debug, Clone)]
pub enum Finish {
    Succeeded {
        result_key: String,
        result_len: u64,
        report: String,
    },
    Failed {
        error: String,
    },
    Cancelled {
        error: Option<String>,
    },
}

/// What a heartbeat learned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lease {
    /// Still ours; `cancel` when a client asked to cancel.
    Held { cancel: bool },
    /// Another attempt holds the job, or it ended: stop, and discard what was made.
    Lost,
}

/// What [`JobStore::cancel`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cancelled {
    /// It was queued: cancelled now.
    Now,
    /// It is running: its worker sees the request at its next heartbeat.
    Requested,
    /// Already finished (in this state).
    Finished(Status),
    Unknown,
}

/// Jobs and bytes waiting or running.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Depth {
    pub queued: u64,
    pub running: u64,
    /// Input bytes of queued and running jobs.
    pub bytes: u64,
}

/// What a reaper pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Reaped {
    /// Expired leases sent back to the queue.
    pub requeued: u64,
    /// Expired leases of jobs out of attempts: failed.
    pub failed: u64,
    /// Expired leases of jobs a client had asked to cancel: cancelled.
    pub cancelled: u64,
}

/// A node's entry in the `nodes` table.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeRow {
    pub id: String,
    pub role: String,
    pub devices: String,
    pub workers: i64,
    pub seen_ms: i64,
}

/// Milliseconds since the Unix epoch on this node's clock (the lease times; nodes of a fleet
/// keep their clocks in step, as with NTP).
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

fn ms(d: Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128) as i64
}

/// The jobs of every node, in one database and one blob store.
#[derive(Debug, Clone)]
pub struct JobStore {
    pool: AnyPool,
    pub engine: Engine,
    pub blobs: Blobs,
    pub max_attempts: u32,
    pub lease: Duration,
    /// The queue's URL without its password, for logs.
    pub describe: String,
    /// The queue's URL, for the PostgreSQL listener's own connection.
    url: String,
}

const JOB_COLUMNS: &str =
    "id, status, spec, attempt, progress, cancel_requested, error, report, result_key, result_len";

impl JobStore {
    /// Connects, creates what is missing and runs the migrations this build has not yet run
    /// on the database.
    pub async fn open(config: &StoreConfig) -> Result<JobStore, StoreError> {
        sqlx::any::install_default_drivers();
        let engine = if config.queue.starts_with("sqlite:") {
            Engine::Sqlite
        } else if config.queue.starts_with("postgres://")
            || config.queue.starts_with("postgresql://")
        {
            Engine::Postgres
        } else {
            return Err(StoreError::Config(format!(
                "--queue {}: a queue is sqlite://FILE or postgres://...",
                redact(&config.queue)
            )));
        };
        if engine == Engine::Sqlite {
            create_parent(&config.queue)?;
        }
        let is_sqlite = engine == Engine::Sqlite;
        let options = AnyPoolOptions::new()
            .after_connect(move |conn, _meta| {
                Box::pin(async move {
                    if is_sqlite {
                        // With the WAL, NORMAL keeps every commit through a crash or kill -9 of
                        // the process (only a power loss may take the last ones) at a fraction
                        // of FULL's fsyncs per commit.
                        sqlx::Executor::execute(&mut *conn, "PRAGMA synchronous = NORMAL").await?;
                    }
                    Ok(())
                })
            })
            .max_connections(match engine {
                // One writer at a time in SQLite anyway; a few readers beside it.
                Engine::Sqlite => 4,
                Engine::Postgres => 16,
            })
            .acquire_timeout(Duration::from_secs(10));
        let pool = options.connect(&config.queue).await?;
        if engine == Engine::Sqlite {
            // Readers beside the writer, and a commit survives kill -9 (the WAL is on disk).
            sqlx::query("PRAGMA journal_mode=WAL")
                .execute(&pool)
                .await?;
        }
        match engine {
            Engine::Sqlite => sqlx::migrate!("migrations/sqlite").run(&pool).await?,
            Engine::Postgres => sqlx::migrate!("migrations/postgres").run(&pool).await?,
        }
        let blobs = Blobs::open(&config.blobs)?;
        Ok(JobStore {
            pool,
            engine,
            blobs,
            max_attempts: config.max_attempts.max(1),
            lease: config.lease,
            describe: redact(&config.queue),
            url: config.queue.clone(),
        })
    }

    /// Inserts a queued job; with an Idempotency-Key, the job that key already names, if any.
    pub async fn create(&self, job: &NewJob) -> Result<Created, StoreError> {
        if let Some(key) = &job.idempotency_key {
            if let Some(found) = self.by_idempotency_key(key, &job.request_hash).await? {
                return Ok(found);
            }
        }
        let inserted = sqlx::query(
            "INSERT INTO jobs (id, status, spec, device, input_key, input_len, request_hash, \
             idempotency_key, max_attempts, created_ms) \
             VALUES ($1, 'queued', $2, $3, $4, $5, $6, $7, $8, $9) \
             ON CONFLICT DO NOTHING",
        )
        .bind(job.id.to_string())
        .bind(&job.spec)
        .bind(job.device)
        .bind(&job.input_key)
        .bind(job.input_len as i64)
        .bind(&job.request_hash)
        .bind(job.idempotency_key.clone())
        .bind(i64::from(self.max_attempts))
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        if inserted.rows_affected() == 1 {
            return Ok(Created::New(job.id));
        }
        // Another node inserted the same key between the look-up and the insert.
        match &job.idempotency_key {
            Some(key) => self
                .by_idempotency_key(key, &job.request_hash)
                .await?
                .ok_or_else(|| StoreError::Corrupt("an insert conflict without a row".into())),
            None => Err(StoreError::Corrupt(format!("job id {} taken", job.id))),
        }
    }

    /// The job an Idempotency-Key names: [`Created::Existing`] for the same request,
    /// [`Created::KeyReused`] for another.
    pub async fn by_idempotency_key(
        &self,
        key: &str,
        request_hash: &str,
    ) -> Result<Option<Created>, StoreError> {
        let row = sqlx::query("SELECT id, request_hash FROM jobs WHERE idempotency_key = $1")
            .bind(key)
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let id = parse_uuid(&row.try_get::<String, _>("id")?)?;
        let hash: String = row.try_get("request_hash")?;
        Ok(Some(if hash == request_hash {
            Created::Existing(id)
        } else {
            Created::KeyReused(id)
        }))
    }

    /// A finished job with the same request and a result, to reuse.
    pub async fn reusable(&self, request_hash: &str) -> Result<Option<JobRow>, StoreError> {
        // The columns are a constant; the hash is bound.
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE request_hash = $1 AND status = 'succeeded' \
             AND result_key IS NOT NULL ORDER BY finished_ms DESC LIMIT 1"
        )))
        .bind(request_hash)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| job_row(&r)).transpose()
    }

    /// Inserts a job that is done already: its result copied from an earlier job's.
    pub async fn create_finished(
        &self,
        job: &NewJob,
        result_key: &str,
        result_len: u64,
        report: &str,
    ) -> Result<Created, StoreError> {
        let now = now_ms();
        sqlx::query(
            "INSERT INTO jobs (id, status, spec, device, input_key, input_len, request_hash, \
             idempotency_key, max_attempts, created_ms, finished_ms, progress, report, \
             result_key, result_len) \
             VALUES ($1, 'succeeded', $2, $3, NULL, $4, $5, $6, $7, $8, $8, 1.0, $9, $10, $11)",
        )
        .bind(job.id.to_string())
        .bind(&job.spec)
        .bind(job.device)
        .bind(job.input_len as i64)
        .bind(&job.request_hash)
        .bind(job.idempotency_key.clone())
        .bind(i64::from(self.max_attempts))
        .bind(now)
        .bind(report)
        .bind(result_key)
        .bind(result_len as i64)
        .execute(&self.pool)
        .await?;
        Ok(Created::New(job.id))
    }

    pub async fn get(&self, id: Uuid) -> Result<Option<JobRow>, StoreError> {
        let row = sqlx::query(AssertSqlSafe(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"
        )))
        .bind(id.to_string())
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| job_row(&r)).transpose()
    }

    /// Claims the oldest queued job whose `device` is one of `accepts`, for `worker`.
    pub async fn claim(
        &self,
        worker: &str,
        accepts: &[&'static str],
    ) -> Result<Option<Claim>, StoreError> {
        if accepts.is_empty() {
            return Ok(None);
        }
        // The names are the `device` option's own (never a request's bytes).
        let devices: Vec<String> = accepts.iter().map(|d| format!("'{d}'")).collect();
        let lock = match self.engine {
            Engine::Postgres => " FOR UPDATE SKIP LOCKED",
            Engine::Sqlite => "",
        };
        let sql = format!(
            "UPDATE jobs SET status = 'running', attempt = attempt + 1, worker = $1, \
             lease_until = $2, progress = 0 \
             WHERE status = 'queued' AND id = (SELECT id FROM jobs WHERE status = 'queued' \
             AND device IN ({}) ORDER BY created_ms, id LIMIT 1{lock}) \
             RETURNING id, attempt, spec, input_key",
            devices.join(", ")
        );
        // The device names are the `device` option's constants, the lock clause ours.
        let row = sqlx::query(AssertSqlSafe(sql))
            .bind(worker)
            .bind(now_ms() + ms(self.lease))
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        Ok(Some(Claim {
            id: parse_uuid(&row.try_get::<String, _>("id")?)?,
            attempt: row.try_get("attempt")?,
            spec: row.try_get("spec")?,
            input_key: row
                .try_get::<Option<String>, _>("input_key")?
                .unwrap_or_default(),
        }))
    }

    /// Renews the lease of `attempt` and records its progress.
    pub async fn heartbeat(
        &self,
        id: Uuid,
        attempt: i64,
        progress: f32,
    ) -> Result<Lease, StoreError> {
        let row = sqlx::query(
            "UPDATE jobs SET lease_until = $1, progress = $2 \
             WHERE id = $3 AND attempt = $4 AND status = 'running' RETURNING cancel_requested",
        )
        .bind(now_ms() + ms(self.lease))
        .bind(f64::from(progress))
        .bind(id.to_string())
        .bind(attempt)
        .fetch_optional(&self.pool)
        .await?;
        Ok(match row {
            Some(r) => Lease::Held {
                cancel: r.try_get::<i64, _>("cancel_requested")? != 0,
            },
            None => Lease::Lost,
        })
    }

    /// Ends `attempt` with `finish`, only while that attempt holds the job: true when
    /// committed, false when the result is stale (and must be discarded).
    pub async fn finish(
        &self,
        id: Uuid,
        attempt: i64,
        finish: &Finish,
    ) -> Result<bool, StoreError> {
        let (status, result_key, result_len, report, error) = match finish {
            Finish::Succeeded {
                result_key,
                result_len,
                report,
            } => (
                "succeeded",
                Some(result_key.clone()),
                *result_len as i64,
                Some(report.clone()),
                None,
            ),
            Finish::Failed { error } => ("failed", None, 0, None, Some(error.clone())),
            Finish::Cancelled { error } => ("cancelled", None, 0, None, error.clone()),
        };
        let done = sqlx::query(
            "UPDATE jobs SET status = $1, result_key = $2, result_len = $3, report = $4, \
             error = $5, finished_ms = $6, lease_until = NULL, \
             progress = CASE WHEN $1 = 'succeeded' THEN 1.0 ELSE progress END \
             WHERE id = $7 AND attempt = $8 AND status = 'running'",
        )
        .bind(status)
        .bind(result_key)
        .bind(result_len)
        .bind(report)
        .bind(error)
        .bind(now_ms())
        .bind(id.to_string())
        .bind(attempt)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Gives a running job back to the queue without counting the attempt against its limit
    /// (this worker is shutting down, not lost). The attempt number stays spent, so a late
    /// write of this claim is still fenced off.
    pub async fn release(&self, id: Uuid, attempt: i64) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "UPDATE jobs SET worker = NULL, lease_until = NULL, \
             status = CASE WHEN cancel_requested <> 0 THEN 'cancelled' ELSE 'queued' END, \
             finished_ms = CASE WHEN cancel_requested <> 0 THEN $3 ELSE NULL END, \
             progress = CASE WHEN cancel_requested <> 0 THEN progress ELSE 0 END, \
             max_attempts = max_attempts + 1 \
             WHERE id = $1 AND attempt = $2 AND status = 'running'",
        )
        .bind(id.to_string())
        .bind(attempt)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Cancels a queued job now, or asks a running job's worker to stop. A job that moves
    /// between the two (claimed, or re-queued by a reaper) is tried again.
    pub async fn cancel(&self, id: Uuid, error: Option<&str>) -> Result<Cancelled, StoreError> {
        for _ in 0..8 {
            match self.cancel_once(id, error).await? {
                Cancelled::Finished(Status::Queued | Status::Running) => continue,
                other => return Ok(other),
            }
        }
        // Still moving after eight tries: ask, and let the worker or reaper end it.
        sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = $1")
            .bind(id.to_string())
            .execute(&self.pool)
            .await?;
        Ok(Cancelled::Requested)
    }

    async fn cancel_once(&self, id: Uuid, error: Option<&str>) -> Result<Cancelled, StoreError> {
        let now = sqlx::query(
            "UPDATE jobs SET status = 'cancelled', finished_ms = $1, error = $2 \
             WHERE id = $3 AND status = 'queued'",
        )
        .bind(now_ms())
        .bind(error.map(str::to_string))
        .bind(id.to_string())
        .execute(&self.pool)
        .await?;
        if now.rows_affected() == 1 {
            return Ok(Cancelled::Now);
        }
        let asked = sqlx::query(
            "UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND status = 'running'",
        )
        .bind(id.to_string())
        .execute(&self.pool)
        .await?;
        if asked.rows_affected() == 1 {
            return Ok(Cancelled::Requested);
        }
        Ok(match self.get(id).await? {
            Some(row) => Cancelled::Finished(row.status),
            None => Cancelled::Unknown,
        })
    }

    /// Deletes a finished job and its blobs; false when it is not finished (or unknown).
    pub async fn delete(&self, id: Uuid) -> Result<bool, StoreError> {
        let row = sqlx::query(
            "DELETE FROM jobs WHERE id = $1 AND status IN ('succeeded', 'failed', 'cancelled') \
             RETURNING input_key, result_key",
        )
        .bind(id.to_string())
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else { return Ok(false) };
        self.delete_blobs(&row).await;
        Ok(true)
    }

    async fn delete_blobs(&self, row: &AnyRow) {
        for column in ["input_key", "result_key"] {
            if let Ok(Some(key)) = row.try_get::<Option<String>, _>(column) {
                if let Err(e) = self.blobs.delete(&key).await {
                    tracing::warn!(key, error = %e, "cannot delete a blob; it stays orphaned");
                }
            }
        }
    }

    /// Deletes a finished job's input blob: no attempt needs it any more.
    pub async fn drop_input(&self, id: Uuid) -> Result<(), StoreError> {
        let done = sqlx::query(
            "UPDATE jobs SET input_key = NULL WHERE id = $1 AND input_key IS NOT NULL \
             AND status IN ('succeeded', 'failed', 'cancelled')",
        )
        .bind(id.to_string())
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 1 {
            self.blobs.delete(&Blobs::input_key(id)).await?;
        }
        Ok(())
    }

    /// Queued and running jobs, and their input bytes.
    pub async fn depth(&self) -> Result<Depth, StoreError> {
        let row = sqlx::query(
            "SELECT \
             CAST(COALESCE(SUM(CASE WHEN status = 'queued' THEN 1 ELSE 0 END), 0) AS BIGINT) \
             AS queued, \
             CAST(COALESCE(SUM(CASE WHEN status = 'running' THEN 1 ELSE 0 END), 0) AS BIGINT) \
             AS running, \
             CAST(COALESCE(SUM(input_len), 0) AS BIGINT) AS bytes \
             FROM jobs WHERE status IN ('queued', 'running')",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok(Depth {
            queued: int(&row, "queued")? as u64,
            running: int(&row, "running")? as u64,
            bytes: int(&row, "bytes")? as u64,
        })
    }

    /// Sends expired leases back to the queue, or ends them (out of attempts: failed with
    /// `lost_error`; asked to cancel: cancelled).
    pub async fn reap(&self, lost_error: impl Fn(i64) -> String) -> Result<Reaped, StoreError> {
        let now = now_ms();
        let cancelled = sqlx::query(
            "UPDATE jobs SET status = 'cancelled', finished_ms = $1, lease_until = NULL \
             WHERE status = 'running' AND lease_until < $1 AND cancel_requested <> 0",
        )
        .bind(now)
        .execute(&self.pool)
        .await?
        .rows_affected();
        let requeued = sqlx::query(
            "UPDATE jobs SET status = 'queued', worker = NULL, lease_until = NULL, progress = 0 \
             WHERE status = 'running' AND lease_until < $1 AND attempt < max_attempts \
             AND cancel_requested = 0",
        )
        .bind(now)
        .execute(&self.pool)
        .await?
        .rows_affected();
        let out_of_attempts = sqlx::query(
            "SELECT id, attempt FROM jobs \
             WHERE status = 'running' AND lease_until < $1 AND attempt >= max_attempts \
             AND cancel_requested = 0",
        )
        .bind(now)
        .fetch_all(&self.pool)
        .await?;
        let mut failed = 0;
        for row in out_of_attempts {
            let id: String = row.try_get("id")?;
            let attempt: i64 = row.try_get("attempt")?;
            failed += sqlx::query(
                "UPDATE jobs SET status = 'failed', error = $1, finished_ms = $2, \
                 lease_until = NULL WHERE id = $3 AND attempt = $4 AND status = 'running' \
                 AND lease_until < $2 AND cancel_requested = 0",
            )
            .bind(lost_error(attempt))
            .bind(now)
            .bind(&id)
            .bind(attempt)
            .execute(&self.pool)
            .await?
            .rows_affected();
        }
        Ok(Reaped {
            requeued,
            failed,
            cancelled,
        })
    }

    /// Deletes finished jobs older than `ttl`, then the oldest finished ones while their
    /// results together pass `max_result_bytes`, with their blobs. Returns how many went.
    pub async fn expire(&self, ttl: Duration, max_result_bytes: u64) -> Result<u64, StoreError> {
        let old = sqlx::query(
            "DELETE FROM jobs WHERE finished_ms IS NOT NULL AND finished_ms < $1 \
             RETURNING input_key, result_key",
        )
        .bind(now_ms() - ms(ttl))
        .fetch_all(&self.pool)
        .await?;
        for row in &old {
            self.delete_blobs(row).await;
        }
        let mut gone = old.len() as u64;
        let kept = sqlx::query(
            "SELECT id, result_len FROM jobs WHERE finished_ms IS NOT NULL AND result_len > 0 \
             ORDER BY finished_ms DESC",
        )
        .fetch_all(&self.pool)
        .await?;
        let mut total = 0u64;
        for row in kept {
            total += int(&row, "result_len")? as u64;
            if total > max_result_bytes {
                let id: String = row.try_get("id")?;
                if self.delete(parse_uuid(&id)?).await? {
                    gone += 1;
                }
            }
        }
        Ok(gone)
    }

    /// Says that node `id` is up, with what its workers can run.
    pub async fn register_node(
        &self,
        id: &str,
        role: &str,
        devices: &str,
        workers: usize,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO nodes (id, role, devices, workers, seen_ms) VALUES ($1, $2, $3, $4, $5) \
             ON CONFLICT (id) DO UPDATE SET role = $2, devices = $3, workers = $4, seen_ms = $5",
        )
        .bind(id)
        .bind(role)
        .bind(devices)
        .bind(workers as i64)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// A node that stopped cleanly leaves the table at once.
    pub async fn unregister_node(&self, id: &str) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM nodes WHERE id = $1")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Nodes seen within `within`; older entries are deleted.
    pub async fn live_nodes(&self, within: Duration) -> Result<Vec<NodeRow>, StoreError> {
        let since = now_ms() - ms(within);
        sqlx::query("DELETE FROM nodes WHERE seen_ms < $1")
            .bind(since - ms(within) * 10)
            .execute(&self.pool)
            .await?;
        let rows = sqlx::query(
            "SELECT id, role, devices, workers, seen_ms FROM nodes WHERE seen_ms >= $1 \
             ORDER BY id",
        )
        .bind(since)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(NodeRow {
                    id: r.try_get("id")?,
                    role: r.try_get("role")?,
                    devices: r.try_get("devices")?,
                    workers: r.try_get("workers")?,
                    seen_ms: r.try_get("seen_ms")?,
                })
            })
            .collect()
    }

    /// Whether the database answers (for `/readyz`).
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// A PostgreSQL listener on the channels the workers wake on; `None` on SQLite.
    pub async fn listener(&self) -> Result<Option<sqlx::postgres::PgListener>, StoreError> {
        if self.engine != Engine::Postgres {
            return Ok(None);
        }
        let mut listener = sqlx::postgres::PgListener::connect(&self.url).await?;
        listener
            .listen_all(["aobake_jobs", "aobake_cancel", "aobake_done"])
            .await?;
        Ok(Some(listener))
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }
}

/// An integer column (sums are cast to BIGINT: PostgreSQL's SUM of BIGINT is NUMERIC, which
/// the Any driver does not read).
fn int(row: &AnyRow, column: &str) -> Result<i64, StoreError> {
    Ok(row.try_get::<i64, _>(column)?)
}

fn job_row(row: &AnyRow) -> Result<JobRow, StoreError> {
    let status: String = row.try_get("status")?;
    Ok(JobRow {
        id: parse_uuid(&row.try_get::<String, _>("id")?)?,
        status: status.parse()?,
        spec: row.try_get("spec")?,
        attempt: row.try_get("attempt")?,
        progress: row.try_get::<f64, _>("progress")? as f32,
        cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
        error: row.try_get("error")?,
        report: row.try_get("report")?,
        result_key: row.try_get("result_key")?,
        result_len: row.try_get::<i64, _>("result_len")?.max(0) as u64,
    })
}

fn parse_uuid(s: &str) -> Result<Uuid, StoreError> {
    Uuid::parse_str(s).map_err(|_| StoreError::Corrupt(format!("job id {s:?}")))
}

/// Creates the folder of a SQLite database file (`--data-dir` on a first start).
fn create_parent(url: &str) -> Result<(), StoreError> {
    let path = url
        .trim_start_matches("sqlite:")
        .trim_start_matches("//")
        .split('?')
        .next()
        .unwrap_or("");
    match FsPath::new(path).parent() {
        Some(dir) if !dir.as_os_str().is_empty() && !path.starts_with(':') => {
            std::fs::create_dir_all(dir)
                .map_err(|e| StoreError::Config(format!("{}: {e}", dir.display())))
        }
        _ => Ok(()),
    }
}

/// A database URL without its password.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let userinfo = &url[scheme + 3..at];
            let user = userinfo.split(':').next().unwrap_or("");
            format!("{}{user}:***{}", &url[..scheme + 3], &url[at..])
        }
        _ => url.to_string(),
    }
}
