//! Connections (SPEC section 10: "Connections have header, body and idle timeouts and a cap;
//! `--shutdown-grace` bounds the exit"): the accept loop that serves the axum router over
//! hyper's HTTP/1.1, in place of `axum::serve`, which has none of these.
//!
//! - Header timeout: a new connection must deliver a complete request head within it (from
//!   accept); on a kept-alive connection, from the first byte of the next head.
//! - Idle timeout: a kept-alive connection with no new request (no byte of one, and no byte of
//!   the last response still being written) for this long is closed.
//! - Cap: at most `max_connections` at once. At the cap, the connection that has waited longest
//!   for a request head (a slow-header client, or an idle kept-alive one) is closed to make room
//!   for the new one; only when every connection is inside a request does accepting pause until
//!   one ends. A slow-header attack then cannot keep normal clients out: they connect, send
//!   their head at once and are no longer candidates, while the attacker's connections, always
//!   the ones waiting longest, push each other out. Refusing new connections at the cap (or
//!   pausing `accept` alone) would instead hand the attacker every slot until its headers timed
//!   out.
//! - Shutdown: no new connections; idle ones close at once, requests in progress may finish
//!   until the grace has passed (and the running jobs have ended or been cancelled); whatever
//!   is left then is dropped, so a client holding a partial request cannot hold the exit.
//!
//! The header and idle timeouts are enforced on the socket ([`TimedIo`]) because hyper has one
//! timer for both (its `header_read_timeout` also runs while a kept-alive connection waits for
//! its next request); hyper's own timer is still set, to their sum, as a backstop.
//! Body timeouts are the handlers' (routes.rs), which answer them with a 408.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::extract::Request;
use axum::response::Response;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Notify, Semaphore};
use tokio::time::{Instant, Sleep};

use super::metrics::{ConnOutcome, Metrics};

/// Descriptors kept back from `RLIMIT_NOFILE` for everything that is not a connection: the
/// listener, logs, job stores, the GPU driver, files a bake opens.
const FD_RESERVE: u64 = 64;

/// After the grace, how long the handlers of jobs cancelled by the shutdown get to write their
/// answer (a 503) before their connections are dropped too.
const CANCEL_LINGER: Duration = Duration::from_secs(1);

/// The limits of [`serve`], from the service configuration.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_timeout: Duration,
    pub idle_timeout: Duration,
    pub max_connections: usize,
    pub shutdown_grace: Duration,
}

/// `max_connections` clamped under the process's descriptor limit (soft `RLIMIT_NOFILE` less
/// [`FD_RESERVE`]), with a log line when it is lowered: past the limit `accept` fails with
/// EMFILE, and so does every file the service opens.
pub fn clamp_to_fd_limit(max_connections: usize) -> usize {
    match fd_limit() {
        Some(limit) => {
            let room =
                usize::try_from(limit.saturating_sub(FD_RESERVE).max(1)).unwrap_or(usize::MAX);
            if max_connections > room {
                tracing::warn!(
                    max_connections,
                    fd_limit = limit,
                    clamped = room,
                    "--max-connections is over the open-file limit (ulimit -n) less {FD_RESERVE} \
                     descriptors for the rest of the service: using {room}"
                );
                room
            } else {
                max_connections
            }
        }
        None => max_connections,
    }
}

/// The soft limit on open descriptors, where the platform has one.
#[cfg(unix)]
fn fd_limit() -> Option<u64> {
    let mut rl = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes the struct we pass and reads nothing else.
    let rc = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut rl) };
    // rlim_t is u64 on Linux and macOS, signed on some BSDs.
    #[allow(clippy::unnecessary_cast)]
    let soft = rl.rlim_cur as u64;
    (rc == 0 && rl.rlim_cur != libc::RLIM_INFINITY).then_some(soft)
}

#[cfg(not(unix))]
fn fd_limit() -> Option<u64> {
    None
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The state is plain data, consistent after any panic: use it anyway.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Where a connection is, for its timeouts and for choosing one to shed at the cap.
#[derive(Debug, Clone, Copy)]
enum Phase {
    /// Waiting for a request head since `since` (accept, or the last byte of the previous
    /// response written); `first_byte` once a byte of the head has come; `fresh` before the
    /// first request.
    Waiting {
        since: Instant,
        first_byte: Option<Instant>,
        fresh: bool,
    },
    /// A request is in a handler: its body and its answer have their own bounds.
    Busy,
    /// Told to close (shed); no longer a candidate.
    Closing,
}

/// One connection's phase, shared by its socket ([`TimedIo`]) and its service ([`Tracked`]).
#[derive(Debug)]
struct Clock {
    phase: Mutex<Phase>,
    /// Wakes the connection's task to drop it (shed at the cap).
    shed: Notify,
}

impl Clock {
    fn new() -> Clock {
        Clock {
            phase: Mutex::new(Phase::Waiting {
                since: Instant::now(),
                first_byte: None,
                fresh: true,
            }),
            shed: Notify::new(),
        }
    }

    /// When the connection times out if nothing more arrives, and as what.
    fn deadline(&self, limits: &ConnLimits) -> Option<(Instant, ConnOutcome)> {
        match *lock(&self.phase) {
            Phase::Waiting { since, fresh, .. } if fresh => {
                Some((since + limits.header_timeout, ConnOutcome::HeaderTimeout))
            }
            Phase::Waiting {
                first_byte: Some(t),
                ..
            } => Some((t + limits.header_timeout, ConnOutcome::HeaderTimeout)),
            Phase::Waiting { since, .. } => {
                Some((since + limits.idle_timeout, ConnOutcome::IdleTimeout))
            }
            Phase::Busy | Phase::Closing => None,
        }
    }

    fn on_read(&self) {
        if let Phase::Waiting { first_byte, .. } = &mut *lock(&self.phase) {
            first_byte.get_or_insert_with(Instant::now);
        }
    }

    /// Bytes of the last response still going out keep a kept-alive connection from idling.
    fn on_write(&self) {
        if let Phase::Waiting {
            since,
            first_byte: None,
            fresh: false,
        } = &mut *lock(&self.phase)
        {
            *since = Instant::now();
        }
    }

    fn request_started(&self) {
        let mut phase = lock(&self.phase);
        if !matches!(*phase, Phase::Closing) {
            *phase = Phase::Busy;
        }
    }

    fn request_ended(&self) {
        let mut phase = lock(&self.phase);
        if !matches!(*phase, Phase::Closing) {
            *phase = Phase::Waiting {
                since: Instant::now(),
                first_byte: None,
                fresh: false,
            };
        }
    }

    /// Since when it has waited for a request head, if it is waiting.
    fn waiting_since(&self) -> Option<Instant> {
        match *lock(&self.phase) {
            Phase::Waiting { since, .. } => Some(since),
            _ => None,
        }
    }
}

/// The socket of a connection, failing its reads with `TimedOut` once the connection's
/// header or idle deadline has passed with nothing to read.
struct TimedIo {
    io: TcpStream,
    clock: Arc<Clock>,
    limits: ConnLimits,
    metrics: Arc<Metrics>,
    sleep: Pin<Box<Sleep>>,
    armed: Option<Instant>,
}

impl AsyncRead for TimedIo {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.io).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    this.clock.on_read();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                let Some((deadline, outcome)) = this.clock.deadline(&this.limits) else {
                    return Poll::Pending;
                };
                if this.armed != Some(deadline) {
                    this.sleep.as_mut().reset(deadline);
                    this.armed = Some(deadline);
                }
                if this.sleep.as_mut().poll(cx).is_ready() {
                    this.metrics.connection(outcome, 1);
                    tracing::debug!(outcome = outcome.label(), "closing a connection");
                    return Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        outcome.label(),
                    )));
                }
                Poll::Pending
            }
        }
    }
}

impl AsyncWrite for TimedIo {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        let r = Pin::new(&mut this.io).poll_write(cx, buf);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            this.clock.on_write();
        }
        r
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        let r = Pin::new(&mut this.io).poll_write_vectored(cx, bufs);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            this.clock.on_write();
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

/// The router as hyper's service, marking the connection busy while a request is in a handler.
#[derive(Clone)]
struct Tracked {
    inner: TowerToHyperService<Router>,
    clock: Arc<Clock>,
}

/// Marks the request ended when its handler's future ends or is dropped.
struct RequestGuard(Arc<Clock>);

impl Drop for RequestGuard {
    fn drop(&mut self) {
        self.0.request_ended();
    }
}

impl hyper::service::Service<Request<Incoming>> for Tracked {
    type Response = Response;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Response, Infallible>> + Send>>;

    fn call(&self, req: Request<Incoming>) -> Self::Future {
        self.clock.request_started();
        let guard = RequestGuard(self.clock.clone());
        let fut = self.inner.call(req);
        Box::pin(async move {
            let resp = fut.await;
            drop(guard);
            resp
        })
    }
}

/// The open connections, to pick one to shed.
#[derive(Debug, Default)]
struct Registry {
    next: AtomicU64,
    live: Mutex<HashMap<u64, Arc<Clock>>>,
}

impl Registry {
    fn add(&self, clock: Arc<Clock>) -> u64 {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        lock(&self.live).insert(id, clock);
        id
    }

    fn remove(&self, id: u64) {
        lock(&self.live).remove(&id);
    }

    /// Tells the connection that has waited longest for a request head to close; false when
    /// every connection is inside a request.
    fn shed_one(&self) -> bool {
        let live = lock(&self.live);
        let victim = live
            .values()
            .filter_map(|c| c.waiting_since().map(|s| (s, c)))
            .min_by_key(|(s, _)| *s);
        match victim {
            Some((_, clock)) => {
                *lock(&clock.phase) = Phase::Closing;
                clock.shed.notify_one();
                true
            }
            None => false,
        }
    }
}

/// An `accept` error that is the peer's (it gave up during the handshake), not the server's.
fn is_peer_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionRefused
            | io::ErrorKind::Interrupted
    )
}

/// Serves `app` on `listener` until `stop` turns true, then shuts down as the module says:
/// returns once every connection has ended, or, at the latest, once the grace has passed, the
/// jobs are over (`jobs_over` carries the linger for the answers of cancelled jobs) and that
/// linger has passed.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnLimits,
    metrics: Arc<Metrics>,
    mut stop: watch::Receiver<bool>,
    mut jobs_over: watch::Receiver<Option<bool>>,
) {
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        // The backstop: TimedIo enforces both bounds first.
        .header_read_timeout(limits.header_timeout + limits.idle_timeout);
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let registry = Arc::new(Registry::default());
    let graceful = GracefulShutdown::new();
    // Drops every connection still open; also when this function returns (the sender goes).
    let (force_tx, force_rx) = watch::channel(false);
    let mut backoff = Duration::from_millis(10);
    let mut last_warned: Option<Instant> = None;

    loop {
        let accepted = tokio::select! {
            r = listener.accept() => r,
            _ = stop.wait_for(|s| *s) => break,
        };
        let stream = match accepted {
            Ok((stream, _peer)) => {
                backoff = Duration::from_millis(10);
                stream
            }
            Err(e) if is_peer_error(&e) => continue,
            Err(e) => {
                // Out of descriptors (EMFILE, ENFILE) or memory: the error stays until a
                // connection ends, so free one by shedding the longest-waiting and back off
                // rather than spin on accept.
                metrics.connection(ConnOutcome::AcceptError, 1);
                if registry.shed_one() {
                    metrics.connection(ConnOutcome::Shed, 1);
                }
                if last_warned.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                    tracing::warn!(error = %e, backoff_ms = backoff.as_millis() as u64, "accept failed");
                    last_warned = Some(Instant::now());
                }
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = stop.wait_for(|s| *s) => break,
                }
                backoff = (backoff * 2).min(Duration::from_secs(1));
                continue;
            }
        };
        metrics.connection(ConnOutcome::Accepted, 1);
        let permit = match slots.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                // At the cap: make room, or wait for a request to end when none is waiting.
                if registry.shed_one() {
                    metrics.connection(ConnOutcome::Shed, 1);
                }
                tokio::select! {
                    p = slots.clone().acquire_owned() => match p {
                        Ok(p) => p,
                        Err(_) => break,
                    },
                    _ = stop.wait_for(|s| *s) => break,
                }
            }
        };
        let _ = stream.set_nodelay(true);
        let clock = Arc::new(Clock::new());
        let id = registry.add(clock.clone());
        let io = TimedIo {
            io: stream,
            clock: clock.clone(),
            limits,
            metrics: metrics.clone(),
            sleep: Box::pin(tokio::time::sleep_until(
                Instant::now() + limits.header_timeout,
            )),
            armed: None,
        };
        let service = Tracked {
            inner: TowerToHyperService::new(app.clone()),
            clock: clock.clone(),
        };
        let conn = graceful.watch(http.serve_connection(TokioIo::new(io), service));
        let registry = registry.clone();
        let metrics = metrics.clone();
        let mut force = force_rx.clone();
        tokio::spawn(async move {
            let _permit = permit;
            tokio::select! {
                r = conn => {
                    if let Err(e) = r {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                }
                _ = clock.shed.notified() => {
                    tracing::debug!("shed a connection waiting for a request head");
                }
                _ = force.wait_for(|f| *f) => {
                    metrics.connection(ConnOutcome::Shutdown, 1);
                }
            }
            registry.remove(id);
        });
    }
    // No new connections: the kernel refuses them once the listener is gone.
    drop(listener);
    let open = graceful.count();
    tracing::info!(open, "closing the connections");
    let grace_end = Instant::now() + limits.shutdown_grace;
    let mut drained = std::pin::pin!(graceful.shutdown());
    tokio::select! {
        _ = &mut drained => return,
        cancelled = async {
            tokio::time::sleep_until(grace_end).await;
            match jobs_over.wait_for(|j| j.is_some()).await {
                Ok(j) => j.unwrap_or(false),
                Err(_) => false,
            }
        } => {
            if cancelled && tokio::time::timeout(CANCEL_LINGER, &mut drained).await.is_ok() {
                return;
            }
        }
    }
    let left = lock(&registry.live).len();
    tracing::warn!(
        connections = left,
        "grace period over: dropping the connections still open"
    );
    let _ = force_tx.send(true);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> ConnLimits {
        ConnLimits {
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 4,
            shutdown_grace: Duration::from_secs(1),
        }
    }

    #[tokio::test]
    async fn a_connection_times_out_on_its_head_then_on_idling_then_on_the_next_head() {
        let l = limits();
        let clock = Clock::new();
        let Phase::Waiting {
            since: accepted, ..
        } = *lock(&clock.phase)
        else {
            panic!("a new connection waits for a head");
        };
        // Fresh: the head timer runs from accept, whatever arrives.
        clock.on_read();
        assert_eq!(
            clock.deadline(&l),
            Some((accepted + l.header_timeout, ConnOutcome::HeaderTimeout))
        );
        clock.request_started();
        assert_eq!(clock.deadline(&l), None);
        assert_eq!(clock.waiting_since(), None);
        clock.request_ended();
        let Some((idle_until, ConnOutcome::IdleTimeout)) = clock.deadline(&l) else {
            panic!("a kept-alive connection idles");
        };
        let ended = idle_until - l.idle_timeout;
        assert!(ended >= accepted);
        clock.on_read();
        let Some((head_until, ConnOutcome::HeaderTimeout)) = clock.deadline(&l) else {
            panic!("a byte of the next head starts the head timer");
        };
        assert!(head_until - l.header_timeout >= ended);
    }

    #[test]
    fn shedding_picks_the_longest_waiting_and_never_a_busy_connection() {
        let registry = Registry::default();
        let busy = Arc::new(Clock::new());
        busy.request_started();
        let old = Arc::new(Clock::new());
        std::thread::sleep(Duration::from_millis(5));
        let new = Arc::new(Clock::new());
        registry.add(busy.clone());
        registry.add(new.clone());
        registry.add(old.clone());
        assert!(registry.shed_one());
        assert!(matches!(*lock(&old.phase), Phase::Closing));
        assert!(registry.shed_one());
        assert!(matches!(*lock(&new.phase), Phase::Closing));
        assert!(!registry.shed_one(), "only a busy connection is left");
        assert!(matches!(*lock(&busy.phase), Phase::Busy));
    }

    #[cfg(unix)]
    #[test]
    fn the_cap_is_clamped_under_the_open_file_limit() {
        let limit = fd_limit();
        let clamped = clamp_to_fd_limit(usize::MAX);
        if let Some(limit) = limit {
            assert!((clamped as u64) < limit.max(FD_RESERVE + 1));
        }
        assert_eq!(clamp_to_fd_limit(1), 1);
    }
}
