//! Real servers for the job-store tests, each started fresh in a temporary folder and gone when
//! dropped: a throwaway PostgreSQL cluster (Debian's `postgresql`) and an S3-compatible server
//! (`s3s-fs` from crates.io) serving a folder.
//!
//! A missing server skips the test (`start` prints why and what to install, and returns
//! `None`), unless `AOBAKE_REQUIRE_POSTGRES=1` or `AOBAKE_REQUIRE_S3=1` (set by .ci/run) makes
//! it a failure.
#![allow(dead_code)] // each integration test uses a different subset

use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use tempfile::TempDir;

/// `None` after saying why, or a panic when `var` (`AOBAKE_REQUIRE_...`) is `1`.
fn missing<T>(var: &str, reason: &str) -> Option<T> {
    let required = std::env::var(var).is_ok_and(|v| v == "1");
    assert!(!required, "{var}=1 but {reason}");
    eprintln!("skipping: {reason}");
    None
}

/// A port on 127.0.0.1 that was free a moment ago (the caller retries if another process
/// takes it first).
fn free_port() -> u16 {
    TcpListener::bind((Ipv4Addr::LOCALHOST, 0))
        .and_then(|l| l.local_addr())
        .expect("cannot bind a port on 127.0.0.1")
        .port()
}

fn accepts(port: u16) -> bool {
    let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
    TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_ok()
}

fn is_root() -> bool {
    // /proc/self belongs to the process's effective user: no libc call needed.
    std::fs::metadata("/proc/self").is_ok_and(|m| m.uid() == 0)
}

fn run(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"))
}

fn check(cmd: &mut Command) -> Output {
    let out = run(cmd);
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}): {}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A PostgreSQL server of its own, on 127.0.0.1 at a free port, trusting the user `aobake`
/// without a password; its data, log and Unix socket live in a temporary folder.
pub struct Postgres {
    /// Server binaries (`/usr/lib/postgresql/VERSION/bin`).
    bin: PathBuf,
    dir: TempDir,
    port: u16,
    /// Root runs initdb and pg_ctl as the `postgres` user: initdb refuses root.
    as_postgres: bool,
}

impl Postgres {
    /// The newest `/usr/lib/postgresql/*/bin` that has initdb and pg_ctl.
    fn find_bin() -> Option<PathBuf> {
        let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
            .ok()?
            .filter_map(|e| {
                let e = e.ok()?;
                let version = e.file_name().to_str()?.parse::<u32>().ok()?;
                let bin = e.path().join("bin");
                (bin.join("initdb").is_file() && bin.join("pg_ctl").is_file())
                    .then_some((version, bin))
            })
            .collect();
        found.sort();
        found.pop().map(|(_, bin)| bin)
    }

    /// A server tool (initdb, pg_ctl) as the user that owns the cluster.
    fn server_tool(&self, tool: &str) -> Command {
        let mut cmd = if self.as_postgres {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(self.bin.join(tool));
            c
        } else {
            Command::new(self.bin.join(tool))
        };
        // The postgres user may not be allowed into the caller's working directory.
        cmd.current_dir(self.dir.path());
        cmd
    }

    fn data(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    /// A fresh cluster, started; `None` (after saying why) when PostgreSQL is not installed.
    pub fn start() -> Option<Postgres> {
        let Some(bin) = Self::find_bin() else {
            return missing(
                "AOBAKE_REQUIRE_POSTGRES",
                "no PostgreSQL server binaries in /usr/lib/postgresql/*/bin \
                 (apt-get install -y postgresql)",
            );
        };
        // Under the system temp folder, which the postgres user can enter.
        let dir = tempfile::Builder::new()
            .prefix("aobake-pg-")
            .tempdir_in(std::env::temp_dir())
            .expect("cannot create a temporary folder");
        let as_postgres = is_root();
        if as_postgres {
            check(Command::new("chown").arg("postgres:").arg(dir.path()));
        }
        let mut pg = Postgres {
            bin,
            dir,
            port: 0,
            as_postgres,
        };
        let data = pg.data();
        check(
            pg.server_tool("initdb")
                .arg("-D")
                .arg(&data)
                .args(["-A", "trust", "-U", "aobake", "-E", "UTF8", "--locale=C"])
                .args(["--no-sync", "--no-instructions"]),
        );
        // Appended settings win over initdb's. fsync (and the rest) off only for test speed:
        // a crash of this throwaway server loses nothing anyone wants.
        let settings = format!(
            "\nlisten_addresses = '127.0.0.1'\nunix_socket_directories = '{}'\n\
             max_connections = 200\nfsync = off\nsynchronous_commit = off\n\
             full_page_writes = off\n",
            pg.dir.path().display()
        );
        let conf = data.join("postgresql.conf");
        let mut text = std::fs::read_to_string(&conf).expect("initdb wrote no postgresql.conf");
        text.push_str(&settings);
        std::fs::write(&conf, text).expect("cannot write postgresql.conf");

        // The port is free when picked; if another process takes it first, try another.
        let log = pg.dir.path().join("log");
        for _ in 0..3 {
            pg.port = free_port();
            let started = run(pg
                .server_tool("pg_ctl")
                .arg("-D")
                .arg(&data)
                .arg("-l")
                .arg(&log)
                .args(["-w", "-t", "60", "-o", &format!("-p {}", pg.port), "start"]));
            if started.status.success() {
                return Some(pg);
            }
        }
        let log = std::fs::read_to_string(&log).unwrap_or_default();
        pg.port = 0; // nothing to stop
        panic!("PostgreSQL did not start; its log:\n{log}");
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// The cluster's folder: `data/`, the server's `log`, the Unix socket.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The `postgres` database's URL.
    pub fn url(&self) -> String {
        self.db_url("postgres")
    }

    fn db_url(&self, db: &str) -> String {
        format!("postgres://aobake@127.0.0.1:{}/{db}", self.port)
    }

    /// A client or server program of this PostgreSQL version (`psql`, `createdb`, ...).
    pub fn bin(&self, tool: &str) -> PathBuf {
        self.bin.join(tool)
    }

    /// Creates database `name` (owned by `aobake`) and returns its URL.
    pub fn create_database(&self, name: &str) -> String {
        check(
            Command::new(self.bin("createdb"))
                .args([
                    "-h",
                    "127.0.0.1",
                    "-p",
                    &self.port.to_string(),
                    "-U",
                    "aobake",
                ])
                .arg(name),
        );
        self.db_url(name)
    }
}

static SHARED: std::sync::OnceLock<Option<Postgres>> = std::sync::OnceLock::new();

extern "C" fn stop_shared() {
    if let Some(Some(pg)) = SHARED.get() {
        pg.stop();
        let _ = std::fs::remove_dir_all(pg.dir());
    }
}

impl Postgres {
    /// One cluster for the whole test process (each test takes a database of its own), stopped
    /// when the process exits; `None` as [`Postgres::start`].
    pub fn shared() -> Option<&'static Postgres> {
        SHARED
            .get_or_init(|| {
                let pg = Postgres::start()?;
                // SAFETY: registers a plain function, run once at exit; statics are not
                // dropped, so this is what stops the server.
                unsafe {
                    libc::atexit(stop_shared);
                }
                Some(pg)
            })
            .as_ref()
    }

    /// A fresh database of the cluster with a unique name.
    pub fn fresh_database(&self) -> String {
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.create_database(&format!("db{}_{n}", std::process::id()))
    }

    fn stop(&self) {
        if self.port != 0 {
            // Immediate: nothing to flush in a throwaway cluster.
            let _ = self
                .server_tool("pg_ctl")
                .arg("-D")
                .arg(self.data())
                .args(["-m", "immediate", "-w", "stop"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status();
        }
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        // The folder goes with `dir`.
        self.stop();
    }
}

/// An S3-compatible server (`s3s-fs`) on 127.0.0.1 at a free port, serving a temporary folder
/// with one bucket, [`S3::BUCKET`], and signed requests only (with [`S3::ACCESS_KEY`] and
/// [`S3::SECRET_KEY`]).
pub struct S3 {
    child: Child,
    /// `root/` is served (a bucket is a folder in it), `log` has the server's output.
    dir: TempDir,
    port: u16,
}

impl S3 {
    pub const BUCKET: &'static str = "aobake-test";
    pub const ACCESS_KEY: &'static str = "aobake-test-access-key";
    pub const SECRET_KEY: &'static str = "aobake-test-secret-key";
    pub const REGION: &'static str = "us-east-1";

    /// `s3s-fs` on PATH, else in cargo's bin folder (where `cargo install` puts it).
    fn find_bin() -> Option<PathBuf> {
        let path = std::env::var_os("PATH").unwrap_or_default();
        let cargo_bin = std::env::var_os("CARGO_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cargo")))
            .map(|c| c.join("bin"));
        std::env::split_paths(&path)
            .chain(cargo_bin)
            .map(|d| d.join("s3s-fs"))
            .find(|p| p.is_file())
    }

    /// A fresh server with an empty bucket, accepting connections; `None` (after saying why)
    /// when s3s-fs is not installed.
    pub fn start() -> Option<S3> {
        let Some(bin) = Self::find_bin() else {
            return missing(
                "AOBAKE_REQUIRE_S3",
                "s3s-fs is neither on PATH nor in ~/.cargo/bin \
                 (cargo install s3s-fs@0.14.1 --features binary --locked)",
            );
        };
        let dir = tempfile::Builder::new()
            .prefix("aobake-s3-")
            .tempdir()
            .expect("cannot create a temporary folder");
        let root = dir.path().join("root");
        // s3s-fs's bucket is a folder directly under the served one (its create_bucket is a
        // create_dir there), so creating the folder creates the bucket.
        std::fs::create_dir_all(root.join(Self::BUCKET)).expect("cannot create the bucket");
        let log_path = dir.path().join("log");

        // The port is free when picked; if another process takes it first, s3s-fs exits and
        // another is tried.
        for _ in 0..3 {
            let port = free_port();
            let log = std::fs::File::create(&log_path).expect("cannot create the log");
            let mut child = Command::new(&bin)
                .args(["--host", "127.0.0.1", "--port", &port.to_string()])
                .args(["--access-key", Self::ACCESS_KEY])
                .args(["--secret-key", Self::SECRET_KEY])
                .arg(&root)
                .stdin(Stdio::null())
                .stdout(log.try_clone().expect("cannot share the log"))
                .stderr(log)
                .spawn()
                .unwrap_or_else(|e| panic!("cannot run {}: {e}", bin.display()));
            let deadline = Instant::now() + Duration::from_secs(20);
            while Instant::now() < deadline {
                if child.try_wait().expect("cannot wait for s3s-fs").is_some() {
                    break;
                }
                if accepts(port) {
                    return Some(S3 { child, dir, port });
                }
                std::thread::sleep(Duration::from_millis(25));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
        let log = std::fs::read_to_string(&log_path).unwrap_or_default();
        panic!("s3s-fs did not start serving; its output:\n{log}");
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// `http://127.0.0.1:PORT`.
    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// `s3://BUCKET/prefix`, the form `--store` takes.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{}", Self::BUCKET, prefix.trim_start_matches('/'))
    }

    /// The served folder; the bucket's objects are files under `root().join(S3::BUCKET)`.
    pub fn root(&self) -> PathBuf {
        self.dir.path().join("root")
    }

    /// What object_store's `AmazonS3Builder::from_env` needs to reach this server: endpoint,
    /// keys, region and plain HTTP.
    pub fn env(&self) -> Vec<(String, String)> {
        [
            ("AWS_ENDPOINT", self.endpoint()),
            ("AWS_ACCESS_KEY_ID", Self::ACCESS_KEY.into()),
            ("AWS_SECRET_ACCESS_KEY", Self::SECRET_KEY.into()),
            ("AWS_REGION", Self::REGION.into()),
            ("AWS_ALLOW_HTTP", "true".into()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
