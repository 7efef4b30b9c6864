//! The job store (src/store) on both engines: SQLite in a temporary folder, and a throwaway
//! PostgreSQL cluster (tests/common/servers.rs; a printed skip where PostgreSQL is not
//! installed, a failure in CI). Claims, leases, fencing, the attempt limit, idempotency and
//! cancellation, each checked on the rows a real database returns.

mod common;

use std::collections::HashSet;
use std::time::Duration;

use aobake::store::{
    Blobs, Cancelled, Created, Finish, JobStore, Lease, NewJob, Reaped, Status, StoreConfig,
};
use bytes::Bytes;
use uuid::Uuid;

use common::servers::{Postgres, S3};

/// A store on each engine that can run here, with `lease` and `max_attempts`; the guards
/// keep the folder and the cluster alive.
struct Engines {
    /// The runtime the pools were opened on: their connections live on it, so every test
    /// drives them with this one.
    rt: tokio::runtime::Runtime,
    stores: Vec<(&'static str, JobStore)>,
    _dirs: Vec<tempfile::TempDir>,
    _pg: Option<Postgres>,
}

fn engines(name: &str, lease: Duration, max_attempts: u32) -> Engines {
    let rt = runtime();
    let dir = tempfile::tempdir().unwrap();
    let mut sqlite = StoreConfig::data_dir(dir.path());
    sqlite.lease = lease;
    sqlite.max_attempts = max_attempts;
    let mut stores = vec![("sqlite", rt.block_on(JobStore::open(&sqlite)).unwrap())];
    let pg = Postgres::start();
    let pg_dir = tempfile::tempdir().unwrap();
    if let Some(pg) = &pg {
        let config = StoreConfig {
            queue: pg.create_database(name),
            blobs: pg_dir.path().display().to_string(),
            max_attempts,
            lease,
        };
        stores.push(("postgres", rt.block_on(JobStore::open(&config)).unwrap()));
    }
    Engines {
        rt,
        stores,
        _dirs: vec![dir, pg_dir],
        _pg: pg,
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

fn new_job(hash: &str, key: Option<&str>) -> NewJob {
    let id = Uuid::new_v4();
    NewJob {
        id,
        spec: r#"{"input":"xyz","output":"glb","options":[]}"#.into(),
        device: "auto",
        input_key: Blobs::input_key(id),
        input_len: 6,
        request_hash: hash.into(),
        idempotency_key: key.map(String::from),
    }
}

fn succeeded(key: &str) -> Finish {
    Finish::Succeeded {
        result_key: key.into(),
        result_len: 3,
        report: "{}".into(),
    }
}

#[test]
fn a_late_result_of_a_lost_attempt_is_discarded_and_the_next_attempt_commits() {
    let e = engines("fencing", Duration::from_millis(200), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let job = new_job("h-fence", None);
            assert_eq!(store.create(&job).await.unwrap(), Created::New(job.id));
            let first = store.claim("w1", &["auto", "cpu"]).await.unwrap().unwrap();
            assert_eq!((first.id, first.attempt), (job.id, 1), "{engine}");
            assert_eq!(
                store.claim("w2", &["auto"]).await.unwrap().map(|c| c.id),
                None,
                "{engine}: claimed twice"
            );
            // w1 stops heartbeating: the lease expires and the reaper re-queues the job.
            tokio::time::sleep(Duration::from_millis(300)).await;
            let reaped = store.reap(|_| "lost".into()).await.unwrap();
            assert_eq!(
                reaped,
                Reaped {
                    requeued: 1,
                    failed: 0,
                    cancelled: 0
                },
                "{engine}"
            );
            let second = store.claim("w2", &["auto"]).await.unwrap().unwrap();
            assert_eq!(second.attempt, 2, "{engine}");
            // The lost attempt wakes up: its heartbeat and its result are refused.
            assert_eq!(
                store.heartbeat(job.id, 1, 0.5).await.unwrap(),
                Lease::Lost,
                "{engine}"
            );
            assert!(
                !store.finish(job.id, 1, &succeeded("stale")).await.unwrap(),
                "{engine}"
            );
            assert_eq!(
                store.heartbeat(job.id, 2, 0.5).await.unwrap(),
                Lease::Held { cancel: false }
            );
            assert!(
                store.finish(job.id, 2, &succeeded("fresh")).await.unwrap(),
                "{engine}"
            );
            // Once ended, no attempt writes again.
            assert!(!store
                .finish(job.id, 2, &Finish::Failed { error: "x".into() })
                .await
                .unwrap());
            let row = store.get(job.id).await.unwrap().unwrap();
            assert_eq!(row.status, Status::Succeeded, "{engine}");
            assert_eq!(row.result_key.as_deref(), Some("fresh"), "{engine}");
            assert_eq!(row.attempt, 2, "{engine}");
            assert_eq!(row.progress, 1.0, "{engine}");
        });
    }
}

#[test]
fn a_job_whose_worker_is_lost_every_time_fails_after_the_attempt_limit() {
    let e = engines("poison", Duration::from_millis(100), 2);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let job = new_job("h-poison", None);
            store.create(&job).await.unwrap();
            for attempt in 1..=2 {
                let c = store.claim("w", &["auto"]).await.unwrap().unwrap();
                assert_eq!(c.attempt, attempt, "{engine}");
                tokio::time::sleep(Duration::from_millis(150)).await;
                store.reap(|n| format!("lost {n} times")).await.unwrap();
            }
            let row = store.get(job.id).await.unwrap().unwrap();
            assert_eq!(row.status, Status::Failed, "{engine}");
            assert_eq!(row.error.as_deref(), Some("lost 2 times"), "{engine}");
            assert!(
                store.claim("w", &["auto"]).await.unwrap().is_none(),
                "{engine}"
            );
        });
    }
}

#[test]
fn concurrent_claimers_take_each_job_exactly_once() {
    let e = engines("claims", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        let ids: HashSet<Uuid> = rt.block_on(async {
            let mut ids = HashSet::new();
            for i in 0..60 {
                let job = new_job(&format!("h{i}"), None);
                store.create(&job).await.unwrap();
                ids.insert(job.id);
            }
            ids
        });
        let claimed: Vec<Uuid> = rt.block_on(async {
            let mut tasks = Vec::new();
            for w in 0..8 {
                let store = store.clone();
                tasks.push(tokio::spawn(async move {
                    let mut mine = Vec::new();
                    while let Some(c) = store.claim(&format!("w{w}"), &["auto"]).await.unwrap() {
                        mine.push(c.id);
                    }
                    mine
                }));
            }
            let mut all = Vec::new();
            for t in tasks {
                all.extend(t.await.unwrap());
            }
            all
        });
        assert_eq!(
            claimed.len(),
            ids.len(),
            "{engine}: a job claimed twice or never"
        );
        assert_eq!(claimed.into_iter().collect::<HashSet<_>>(), ids, "{engine}");
    }
}

#[test]
fn workers_claim_only_the_devices_they_accept() {
    let e = engines("devices", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let mut gpu = new_job("h-gpu", None);
            gpu.device = "gpu";
            store.create(&gpu).await.unwrap();
            assert!(
                store
                    .claim("cpu", &["auto", "cpu"])
                    .await
                    .unwrap()
                    .is_none(),
                "{engine}"
            );
            let c = store.claim("gpu0", &["gpu"]).await.unwrap().unwrap();
            assert_eq!(c.id, gpu.id, "{engine}");
        });
    }
}

#[test]
fn an_idempotency_key_gives_one_job_per_request_and_refuses_another_request() {
    let e = engines("idempotency", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let first = new_job("same", Some("key-1"));
            assert_eq!(store.create(&first).await.unwrap(), Created::New(first.id));
            let again = new_job("same", Some("key-1"));
            assert_eq!(
                store.create(&again).await.unwrap(),
                Created::Existing(first.id),
                "{engine}"
            );
            let other = new_job("different", Some("key-1"));
            assert_eq!(
                store.create(&other).await.unwrap(),
                Created::KeyReused(first.id),
                "{engine}"
            );
            // Concurrent submissions with one key: one job.
            let mut tasks = Vec::new();
            for _ in 0..8 {
                let store = store.clone();
                tasks.push(tokio::spawn(async move {
                    store.create(&new_job("race", Some("key-2"))).await.unwrap()
                }));
            }
            let mut ids = HashSet::new();
            for t in tasks {
                match t.await.unwrap() {
                    Created::New(id) | Created::Existing(id) => ids.insert(id),
                    Created::KeyReused(_) => panic!("{engine}: same request refused"),
                };
            }
            assert_eq!(ids.len(), 1, "{engine}: {ids:?}");
        });
    }
}

#[test]
fn cancel_ends_a_queued_job_and_reaches_a_running_one_through_its_heartbeat() {
    let e = engines("cancel", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let queued = new_job("q", None);
            store.create(&queued).await.unwrap();
            assert_eq!(
                store.cancel(queued.id, None).await.unwrap(),
                Cancelled::Now,
                "{engine}"
            );
            assert!(
                store.claim("w", &["auto"]).await.unwrap().is_none(),
                "{engine}: a cancelled job was claimed"
            );

            let running = new_job("r", None);
            store.create(&running).await.unwrap();
            let c = store.claim("w", &["auto"]).await.unwrap().unwrap();
            assert_eq!(
                store.cancel(running.id, None).await.unwrap(),
                Cancelled::Requested
            );
            assert_eq!(
                store.heartbeat(c.id, c.attempt, 0.2).await.unwrap(),
                Lease::Held { cancel: true }
            );
            assert!(store
                .finish(c.id, c.attempt, &Finish::Cancelled { error: None })
                .await
                .unwrap());
            assert_eq!(
                store.cancel(running.id, None).await.unwrap(),
                Cancelled::Finished(Status::Cancelled),
                "{engine}"
            );
            assert_eq!(
                store.cancel(Uuid::new_v4(), None).await.unwrap(),
                Cancelled::Unknown
            );
        });
    }
}

#[test]
fn blobs_round_trip_and_deleting_a_finished_job_deletes_them() {
    let e = engines("blobs", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let job = new_job("b", None);
            let mut w = store.blobs.writer(&job.input_key).await.unwrap();
            for chunk in [b"0 0 0".as_slice(), b"\n"] {
                w.write(chunk).await.unwrap();
            }
            w.finish().await.unwrap();
            store.create(&job).await.unwrap();
            assert_eq!(
                store.blobs.get(&job.input_key).await.unwrap(),
                Bytes::from_static(b"0 0 0\n")
            );
            let c = store.claim("w", &["auto"]).await.unwrap().unwrap();
            let key = Blobs::result_key(job.id, c.attempt);
            store
                .blobs
                .put(&key, Bytes::from_static(b"glb"))
                .await
                .unwrap();
            assert!(
                !store.delete(job.id).await.unwrap(),
                "{engine}: deleted a running job"
            );
            assert!(store
                .finish(c.id, c.attempt, &succeeded(&key))
                .await
                .unwrap());
            store.drop_input(job.id).await.unwrap();
            assert!(
                store.blobs.get(&job.input_key).await.is_err(),
                "{engine}: input kept"
            );
            assert!(store.delete(job.id).await.unwrap());
            assert!(
                store.blobs.get(&key).await.is_err(),
                "{engine}: result kept"
            );
            assert!(store.get(job.id).await.unwrap().is_none());
        });
    }
}

#[test]
fn depth_counts_queued_and_running_jobs_and_their_bytes() {
    let e = engines("depth", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            for i in 0..3 {
                store
                    .create(&new_job(&format!("d{i}"), None))
                    .await
                    .unwrap();
            }
            store.claim("w", &["auto"]).await.unwrap().unwrap();
            let d = store.depth().await.unwrap();
            assert_eq!((d.queued, d.running, d.bytes), (2, 1, 18), "{engine}");
        });
    }
}

#[test]
fn blobs_round_trip_through_an_s3_compatible_server_whole_and_in_parts() {
    let Some(s3) = S3::start() else {
        return;
    };
    let rt = runtime();
    let blobs = Blobs::open_with(&s3.url("jobs"), s3.env()).unwrap();
    rt.block_on(async {
        blobs
            .put("results/a/1", Bytes::from_static(b"glTF..."))
            .await
            .unwrap();
        assert_eq!(
            blobs.get("results/a/1").await.unwrap(),
            Bytes::from_static(b"glTF...")
        );
        // Over one part (5 MiB): a multipart upload.
        let big: Vec<u8> = (0..(12 << 20)).map(|i| (i % 251) as u8).collect();
        let mut w = blobs.writer("inputs/b").await.unwrap();
        for chunk in big.chunks(1 << 16) {
            w.write(chunk).await.unwrap();
        }
        w.finish().await.unwrap();
        let back = blobs.get("inputs/b").await.unwrap();
        assert_eq!(back.len(), big.len());
        assert!(
            back == big[..],
            "the parts came back in another order or changed"
        );
        // A big job's input copied into a file, its result uploaded from one in parts, and
        // sent to a client as it arrives.
        let dir = tempfile::tempdir().unwrap();
        let (down, up) = (dir.path().join("input.ply"), dir.path().join("result.glb"));
        assert_eq!(blobs.len("inputs/b").await.unwrap(), big.len() as u64);
        assert_eq!(
            blobs.download("inputs/b", &down).await.unwrap(),
            big.len() as u64
        );
        assert!(std::fs::read(&down).unwrap() == big);
        let result: Vec<u8> = big.iter().rev().copied().collect();
        std::fs::write(&up, &result).unwrap();
        assert_eq!(
            blobs.upload("results/b/1", &up).await.unwrap(),
            result.len() as u64
        );
        let (len, mut chunks) = blobs.stream("results/b/1").await.unwrap();
        assert_eq!(len, result.len() as u64);
        let mut streamed = Vec::new();
        while let Some(chunk) = futures_util::StreamExt::next(&mut chunks).await {
            streamed.extend_from_slice(&chunk.unwrap());
        }
        assert!(streamed == result, "the result came back changed");
        blobs.copy("results/a/1", "results/c/0").await.unwrap();
        assert_eq!(
            blobs.get("results/c/0").await.unwrap(),
            Bytes::from_static(b"glTF...")
        );
        blobs.delete("inputs/b").await.unwrap();
        assert!(blobs.get("inputs/b").await.is_err());
        blobs.delete("inputs/b").await.unwrap();
        blobs.ping().await.unwrap();
    });
    assert!(s3
        .root()
        .join(S3::BUCKET)
        .join("jobs/results/a/1")
        .is_file());
}

#[test]
fn a_cancel_asked_of_a_lost_or_released_attempt_ends_the_job_cancelled_not_queued() {
    let e = engines("cancel-lost", Duration::from_millis(100), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            // Lost: the worker died after the cancel was asked.
            let lost = new_job("cl", None);
            store.create(&lost).await.unwrap();
            store.claim("w", &["auto"]).await.unwrap().unwrap();
            assert_eq!(
                store.cancel(lost.id, None).await.unwrap(),
                Cancelled::Requested
            );
            tokio::time::sleep(Duration::from_millis(150)).await;
            let reaped = store.reap(|_| "lost".into()).await.unwrap();
            assert_eq!(reaped.cancelled, 1, "{engine}: {reaped:?}");
            assert_eq!(reaped.requeued, 0, "{engine}");
            assert_eq!(
                store.get(lost.id).await.unwrap().unwrap().status,
                Status::Cancelled
            );
            // Released by a shutdown after the cancel was asked.
            let released = new_job("cr", None);
            store.create(&released).await.unwrap();
            let c = store.claim("w", &["auto"]).await.unwrap().unwrap();
            store.cancel(released.id, None).await.unwrap();
            assert!(store.release(c.id, c.attempt).await.unwrap());
            assert_eq!(
                store.get(released.id).await.unwrap().unwrap().status,
                Status::Cancelled,
                "{engine}"
            );
            // Released without one: queued again, and the attempt is still fenced.
            let plain = new_job("cp", None);
            store.create(&plain).await.unwrap();
            let c = store.claim("w", &["auto"]).await.unwrap().unwrap();
            assert!(store.release(c.id, c.attempt).await.unwrap());
            assert_eq!(
                store.get(plain.id).await.unwrap().unwrap().status,
                Status::Queued
            );
            let again = store.claim("w2", &["auto"]).await.unwrap().unwrap();
            assert_eq!(again.attempt, c.attempt + 1, "{engine}");
            assert!(!store
                .finish(c.id, c.attempt, &succeeded("stale"))
                .await
                .unwrap());
        });
    }
}

#[test]
fn expiry_deletes_old_finished_jobs_with_their_blobs_and_the_oldest_past_the_result_budget() {
    let e = engines("expire", Duration::from_secs(30), 3);
    let rt = &e.rt;
    for (engine, store) in &e.stores {
        rt.block_on(async {
            let mut keys = Vec::new();
            for i in 0..3 {
                let job = new_job(&format!("x{i}"), None);
                store
                    .blobs
                    .put(&job.input_key, Bytes::from_static(b"in"))
                    .await
                    .unwrap();
                store.create(&job).await.unwrap();
                let c = store.claim("w", &["auto"]).await.unwrap().unwrap();
                let key = Blobs::result_key(c.id, c.attempt);
                store
                    .blobs
                    .put(&key, Bytes::from_static(b"glb"))
                    .await
                    .unwrap();
                assert!(store
                    .finish(c.id, c.attempt, &succeeded(&key))
                    .await
                    .unwrap());
                keys.push((job.id, job.input_key.clone(), key));
                // Finish times in order.
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            let running = new_job("still-running", None);
            store.create(&running).await.unwrap();
            store.claim("w", &["auto"]).await.unwrap().unwrap();
            // Results of 3 bytes each, 7 allowed: the oldest goes, the two newest stay.
            assert_eq!(
                store.expire(Duration::from_secs(3600), 7).await.unwrap(),
                1,
                "{engine}"
            );
            let (old, old_input, old_result) = &keys[0];
            assert!(store.get(*old).await.unwrap().is_none(), "{engine}");
            assert!(
                store.blobs.get(old_result).await.is_err(),
                "{engine}: result kept"
            );
            assert!(
                store.blobs.get(old_input).await.is_err(),
                "{engine}: input kept"
            );
            assert!(store.get(keys[2].0).await.unwrap().is_some());
            // Past the TTL every finished job goes; the running one stays.
            tokio::time::sleep(Duration::from_millis(20)).await;
            assert_eq!(
                store
                    .expire(Duration::from_millis(10), u64::MAX)
                    .await
                    .unwrap(),
                2
            );
            for (id, _, result) in &keys[1..] {
                assert!(store.get(*id).await.unwrap().is_none(), "{engine}");
                assert!(store.blobs.get(result).await.is_err(), "{engine}");
            }
            assert!(
                store.get(running.id).await.unwrap().is_some(),
                "{engine}: running job expired"
            );
        });
    }
}
