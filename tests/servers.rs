//! The test servers of tests/common/servers.rs do what the job-store tests rely on: a fresh
//! PostgreSQL cluster whose databases a real client (psql) reaches by URL, and an S3 server
//! that a real client (boto3) can write to and read from with the test keys only, with
//! put-if-absent; each is gone when dropped.
//!
//! Skips (saying why) when PostgreSQL, s3s-fs, python3 or boto3 is missing, except under
//! `AOBAKE_REQUIRE_POSTGRES=1`, `AOBAKE_REQUIRE_S3=1` and `AOBAKE_REQUIRE_PY=1` (set by
//! .ci/run), where that is a failure.

mod common;

use std::net::{Ipv4Addr, SocketAddr, TcpStream};
use std::process::{Command, Output};
use std::time::Duration;

use common::python;
use common::servers::{Postgres, S3};
use serde_json::Value;

fn accepts(port: u16) -> bool {
    let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
    TcpStream::connect_timeout(&addr, Duration::from_millis(500)).is_ok()
}

fn psql(pg: &Postgres, url: &str, sql: &str) -> Output {
    Command::new(pg.bin("psql"))
        .args([
            "-X",
            "-q",
            "-t",
            "-A",
            "-v",
            "ON_ERROR_STOP=1",
            "-d",
            url,
            "-c",
            sql,
        ])
        .output()
        .expect("cannot run psql")
}

#[test]
fn postgres_serves_the_databases_it_creates_and_stops_when_dropped() {
    let Some(pg) = Postgres::start() else { return };
    let port = pg.port();
    let dir = pg.dir().to_path_buf();
    assert_eq!(
        pg.url(),
        format!("postgres://aobake@127.0.0.1:{port}/postgres")
    );

    let url = pg.create_database("harness_check");
    assert_eq!(
        url,
        format!("postgres://aobake@127.0.0.1:{port}/harness_check")
    );
    let out = psql(&pg, &url, "select 1, current_database(), current_user");
    assert!(
        out.status.success(),
        "psql failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        "1|harness_check|aobake"
    );

    // Not a server that answers anything: a database nobody created is an error.
    let uncreated = format!("postgres://aobake@127.0.0.1:{port}/never_created");
    let out = psql(&pg, &uncreated, "select 1");
    assert!(
        !out.status.success(),
        "psql reached a database never created"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("never_created"),
        "unexpected psql error: {err}"
    );

    assert!(accepts(port));
    drop(pg);
    assert!(
        !accepts(port),
        "the server still listens on {port} after drop"
    );
    assert!(!dir.exists(), "{} is left after drop", dir.display());
}

fn refusal(v: &Value, what: &str) -> (String, u64) {
    let r = &v[what];
    let code = r["code"]
        .as_str()
        .unwrap_or_else(|| panic!("{what} was accepted: {v}"));
    (code.to_string(), r["status"].as_u64().unwrap())
}

#[test]
fn s3_keeps_signed_objects_in_its_bucket_and_refuses_other_requests() {
    if !python::have("boto3", "boto3") {
        return;
    }
    let Some(s3) = S3::start() else { return };
    let port = s3.port();
    let root = s3.root();
    assert_eq!(s3.url("jobs"), format!("s3://{}/jobs", S3::BUCKET));
    let env = s3.env();
    let var = |k: &str| env.iter().find(|(n, _)| n == k).map(|(_, v)| v.as_str());
    assert_eq!(var("AWS_ENDPOINT"), Some(s3.endpoint().as_str()));
    assert_eq!(var("AWS_ALLOW_HTTP"), Some("true"));

    let v = python::fixture(
        "s3_check.py",
        &[&s3.endpoint(), S3::BUCKET, S3::ACCESS_KEY, S3::SECRET_KEY],
    );
    assert_eq!(v["buckets"], serde_json::json!([S3::BUCKET]), "{v}");
    assert_eq!(v["get"], v["body"], "the object came back changed");
    assert_eq!(
        v["listed"],
        serde_json::json!(["jobs/check/blob.bin"]),
        "{v}"
    );
    // The bucket is the folder under the served one; the key's slashes are folders in it.
    let stored = std::fs::read(root.join(S3::BUCKET).join("jobs/check/blob.bin")).unwrap();
    assert_eq!(
        stored,
        (0..=255u8).cycle().take(768).collect::<Vec<u8>>(),
        "the file on disk is not the object"
    );

    assert_eq!(refusal(&v, "put_if_absent_existing").1, 412, "{v}");
    assert_eq!(
        v["get_after"], v["body"],
        "the refused put changed the object"
    );
    assert_eq!(v["put_if_absent_new"], "accepted", "{v}");
    for what in [
        "wrong_secret_put",
        "wrong_key_get",
        "unsigned_get",
        "unsigned_put",
    ] {
        let (code, status) = refusal(&v, what);
        assert_eq!(status, 403, "{what}: {code} {v}");
    }
    assert!(!root.join(S3::BUCKET).join("w").exists());
    assert!(!root.join(S3::BUCKET).join("u").exists());
    assert_eq!(refusal(&v, "missing_bucket").1, 404, "{v}");

    drop(s3);
    assert!(!accepts(port), "s3s-fs still listens on {port} after drop");
    assert!(!root.exists(), "{} is left after drop", root.display());
}
