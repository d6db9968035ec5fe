//! The stats HTTP endpoint: `GET /metrics` (OpenMetrics text, encoded by `prometheus-client`),
//! `GET /stats.json`, `POST /snapshot` (write a snapshot now; answers with its path). Bound to
//! 127.0.0.1, served by hyper's HTTP/1 server on one thread of its own (a scrape is rare and
//! cheap: it copies the server's stats under a lock), with a connection cap, a head-size limit and
//! read timeouts, so a hostile local user can make it wait but not grow (issue 45 item 7);
//! [`http`] is the blocking client `replay stats` and `replay snapshot` use (`ureq`).
//!
//! `POST /snapshot` changes state, so it is guarded: it needs `Authorization: Bearer <token>`,
//! the token `replay serve` writes to `<run dir>/replay/snapshot.token` (0600, new at every
//! start: only the run's owner can read it), else 401; at most one request per
//! `replay.snapshot_request_interval_s` is admitted, else 429 with `Retry-After`. The snapshot is
//! written by the server's background writer, and the request waits for it on a blocking thread
//! of the endpoint's runtime, so neither inserts nor scrapes wait for the write.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::thread::JoinHandle;
use std::time::Duration;

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;

use crate::server::Shared;

/// A gauge of an f64 level.
type F64Gauge = Gauge<f64, std::sync::atomic::AtomicU64>;
use crate::stats::Stats;

/// The `Content-Type` of `/metrics` (what Prometheus negotiates for OpenMetrics).
pub const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// The most connections open at once; one more closes the oldest.
pub const MAX_CONNECTIONS: usize = 64;
/// A connection must deliver a request's whole head within this, first request or next one on a
/// kept-alive connection, else it is closed (a slow or silent peer holds a slot this long at most).
pub const HEADER_TIMEOUT: Duration = Duration::from_secs(5);
/// The largest request head (start line and headers) read; larger: 431 and closed.
pub const MAX_HEADER_BYTES: usize = 8 * 1024;
/// The largest request body declared; larger: 413 (no route reads a body).
pub const MAX_BODY_BYTES: u64 = 1024;
/// The longest a connection lives, whatever it does (a `POST /snapshot` waits up to 600 s).
pub const CONNECTION_LIFETIME: Duration = Duration::from_secs(660);

/// Why the endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// Binding the port failed.
    #[error("cannot listen on 127.0.0.1:{port}: {source}")]
    Bind {
        /// The port (0: any).
        port: u16,
        /// The socket error.
        #[source]
        source: std::io::Error,
    },
    /// The endpoint's thread or its runtime could not be started.
    #[error("cannot start the stats endpoint's thread: {0}")]
    Start(#[source] std::io::Error),
}

/// A running endpoint; dropped: stopped (its thread joined, open connections closed).
pub struct MetricsServer {
    /// The bound address.
    pub addr: SocketAddr,
    stop: Arc<tokio::sync::Notify>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.stop.notify_one();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts the endpoint on `port` (0: a free one) serving `shared`'s stats: hyper's HTTP/1 server
/// on one thread of its own, with the limits above (a hostile local user can make it wait, not
/// grow: at most [`MAX_CONNECTIONS`] connections of at most [`MAX_HEADER_BYTES`] each).
/// The runtime is single-threaded, so a connection task cannot run between its spawn and its
/// registration in the table of open connections.
pub fn serve(port: u16, shared: Arc<Shared>) -> Result<MetricsServer, MetricsError> {
    let listener =
        std::net::TcpListener::bind(("127.0.0.1", port)).map_err(|source| MetricsError::Bind { port, source })?;
    let addr = listener.local_addr().map_err(|source| MetricsError::Bind { port, source })?;
    listener.set_nonblocking(true).map_err(|source| MetricsError::Bind { port, source })?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .max_blocking_threads(2)
        .thread_name("replay-metrics-wait")
        .build()
        .map_err(MetricsError::Start)?;
    let stop = Arc::new(tokio::sync::Notify::new());
    let st = stop.clone();
    let thread = std::thread::Builder::new()
        .name("replay-metrics".into())
        .spawn(move || runtime.block_on(accept_loop(listener, shared, st)))
        .map_err(MetricsError::Start)?;
    Ok(MetricsServer { addr, stop, thread: Some(thread) })
}

/// The connections being served, oldest first, each with the handle that closes it and whether
/// it has sent a whole request head yet.
type Open =
    std::sync::Mutex<std::collections::BTreeMap<u64, (tokio::task::AbortHandle, Arc<std::sync::atomic::AtomicBool>)>>;

/// Removes its connection from [`Open`] when the connection's task ends (or is aborted).
struct Slot(Arc<Open>, u64);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.lock().expect("open connections").remove(&self.1);
    }
}

/// Accepts every connection at once, each served on a task of its own, until `stop`. At
/// [`MAX_CONNECTIONS`], one is closed to make room: the oldest that has not yet sent a whole
/// request head, else the oldest. A client that asks at once (a scrape: its head follows the
/// connect within microseconds, and the loop yields after each accept so its task reads it) is
/// never the one closed while silent connections are open, so a flood of them cycles through
/// the slots instead of keeping scrapes waiting behind it.
async fn accept_loop(listener: std::net::TcpListener, shared: Arc<Shared>, stop: Arc<tokio::sync::Notify>) {
    let listener = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => {
            tracing::error!("stats endpoint: cannot register the socket: {e}");
            return;
        }
    };
    let open: Arc<Open> = Arc::default();
    let mut next_id = 0u64;
    loop {
        let stream = tokio::select! {
            _ = stop.notified() => return,
            r = listener.accept() => match r {
                Ok((s, _)) => s,
                Err(e) => {
                    // Out of descriptors, a reset before accept: wait a little rather than spin.
                    tracing::debug!("stats endpoint: accept: {e}");
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                }
            },
        };
        let evicted: Vec<tokio::task::AbortHandle> = {
            let mut o = open.lock().expect("open connections");
            let over = (o.len() + 1).saturating_sub(MAX_CONNECTIONS);
            let mut victims: Vec<u64> = o
                .iter()
                .filter(|(_, (_, asked))| !asked.load(Ordering::Relaxed))
                .map(|(id, _)| *id)
                .take(over)
                .collect();
            victims.extend(
                o.keys().filter(|id| !victims.contains(id)).take(over - victims.len()).copied().collect::<Vec<_>>(),
            );
            victims.iter().filter_map(|id| o.remove(id).map(|(h, _)| h)).collect()
        };
        for h in evicted {
            h.abort();
        }
        let (id, shared, slots) = (next_id, shared.clone(), open.clone());
        let asked = Arc::new(std::sync::atomic::AtomicBool::new(false));
        next_id += 1;
        let seen = asked.clone();
        let task = tokio::spawn(async move {
            let _slot = Slot(slots, id);
            let service = hyper::service::service_fn(move |req| {
                seen.store(true, Ordering::Relaxed);
                let shared = shared.clone();
                async move { Ok::<_, std::convert::Infallible>(answer(req, shared).await) }
            });
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(HEADER_TIMEOUT)
                .max_buf_size(MAX_HEADER_BYTES.max(8192))
                .max_header_size(MAX_HEADER_BYTES)
                .serve_connection(hyper_util::rt::TokioIo::new(stream), service);
            match tokio::time::timeout(CONNECTION_LIFETIME, conn).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::debug!("stats endpoint: connection: {e}"),
                Err(_) => tracing::debug!("stats endpoint: a connection outlived {CONNECTION_LIFETIME:?}: closed"),
            }
        });
        // Single-threaded: the task has not run yet, so its slot's removal comes after this.
        open.lock().expect("open connections").insert(id, (task.abort_handle(), asked));
        // Let the new connection's task read what its client sent before the next accept.
        tokio::task::yield_now().await;
    }
}

type Body = http_body_util::Full<hyper::body::Bytes>;

fn reply(code: u16, ctype: &str, body: String) -> hyper::Response<Body> {
    let mut r = hyper::Response::new(Body::from(body));
    *r.status_mut() = hyper::StatusCode::from_u16(code).unwrap_or(hyper::StatusCode::INTERNAL_SERVER_ERROR);
    if let Ok(v) = hyper::header::HeaderValue::from_str(ctype) {
        r.headers_mut().insert(hyper::header::CONTENT_TYPE, v);
    }
    r
}

async fn answer(req: hyper::Request<hyper::body::Incoming>, shared: Arc<Shared>) -> hyper::Response<Body> {
    use hyper::Method;
    let declared = req
        .headers()
        .get(hyper::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .unwrap_or(0);
    if declared > MAX_BODY_BYTES || req.headers().contains_key(hyper::header::TRANSFER_ENCODING) {
        return reply(413, "text/plain", format!("no route takes a body of more than {MAX_BODY_BYTES} bytes\n"));
    }
    match (req.method(), req.uri().path()) {
        (&Method::GET, "/metrics") => reply(200, OPENMETRICS, openmetrics(&shared.stats())),
        (&Method::GET, "/stats.json") => {
            reply(200, "application/json", serde_json::to_string(&shared.stats()).unwrap_or_default())
        }
        (&Method::POST, "/snapshot") => {
            let bearer = req
                .headers()
                .get(hyper::header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "))
                .map(str::trim)
                .unwrap_or("");
            if !shared.snapshot_token_ok(bearer) {
                tracing::warn!("refused a POST /snapshot without the run's token");
                return reply(
                    401,
                    "text/plain",
                    "POST /snapshot needs the run's token (replay snapshot --run-dir DIR)\n".to_string(),
                );
            }
            if let Err(wait) = shared.admit_snapshot_request() {
                let retry = format!("{}", wait.as_secs() + 1);
                let body = format!("one snapshot request per replay.snapshot_request_interval_s: retry in {retry} s\n");
                let mut r = reply(429, "text/plain", body);
                if let Ok(v) = hyper::header::HeaderValue::from_str(&retry) {
                    r.headers_mut().insert(hyper::header::RETRY_AFTER, v);
                }
                return r;
            }
            // Wait for the background write off the connection tasks: scrapes go on meanwhile.
            let waited = tokio::task::spawn_blocking(move || shared.request_snapshot(Duration::from_secs(600))).await;
            match waited {
                Ok(Ok(p)) => reply(200, "text/plain", format!("{}\n", p.display())),
                Ok(Err(e)) => reply(500, "text/plain", format!("{e}\n")),
                Err(e) => reply(500, "text/plain", format!("the snapshot request failed: {e}\n")),
            }
        }
        _ => reply(404, "text/plain", "try /metrics, /stats.json or POST /snapshot\n".to_string()),
    }
}

/// A gauge holding `v`.
fn gauge(v: f64) -> F64Gauge {
    let g = F64Gauge::default();
    g.set(v);
    g
}

/// A counter holding `v` (exposed as `<name>_total`).
fn counter(v: u64) -> Counter {
    let c = Counter::default();
    c.inc_by(v);
    c
}

/// `stats` in the OpenMetrics text format: counters for what only grows (`*_total`), gauges for
/// levels and rates, one label per actor, reason or host.
pub fn openmetrics(stats: &Stats) -> String {
    let mut r = Registry::with_prefix("pointseek_replay");
    r.register("size", "Items held", gauge(stats.size as f64));
    r.register("capacity", "Capacity", gauge(stats.capacity as f64));
    r.register("observations", "Observations held", gauge(stats.observations as f64));
    r.register("inserts", "Inserts ever", counter(stats.inserts_total));
    r.register("sampled", "Sampled items ever", counter(stats.sampled_total));
    r.register("inserts_per_second", "Inserts per second", gauge(stats.inserts_per_s));
    r.register("samples_per_second", "Sampled items per second", gauge(stats.samples_per_s));
    r.register("samples_per_insert_target", "Target samples per insert", gauge(stats.target_samples_per_insert));
    r.register("samples_per_insert_achieved", "Achieved samples per insert", gauge(stats.achieved_samples_per_insert));
    r.register("insert_blocked_seconds", "Seconds inserts were held back", gauge(stats.insert_blocked_s));
    r.register("sample_blocked_seconds", "Seconds batch requests waited", gauge(stats.sample_blocked_s));
    r.register("priority_sum", "Sum of priorities after alpha", gauge(stats.priority_sum));
    r.register("priority_min", "Min priority after alpha", gauge(stats.priority_min));
    r.register("priority_max", "Max priority after alpha", gauge(stats.priority_max));
    r.register("mean_item_age", "Mean item age in inserts", gauge(stats.mean_item_age));
    r.register("policy_version_lag", "Known policy version minus mean stored version", gauge(stats.policy_version_lag));
    r.register("priority_updates_dropped", "Priority updates for evicted items", counter(stats.counts.updates_dropped));
    r.register("priority_updates_applied", "Priority updates applied", counter(stats.counts.updates_applied));
    r.register(
        "priority_updates_invalid",
        "Priority updates refused as invalid",
        counter(stats.counts.updates_invalid),
    );
    r.register(
        "priority_updates_clamped",
        "Priority updates applied at replay.max_priority",
        counter(stats.counts.updates_clamped),
    );
    r.register(
        "priorities_clamped",
        "Transitions sent with a priority above the running maximum, stored at the maximum",
        counter(stats.counts.priorities_clamped),
    );
    r.register(
        "malformed_messages",
        "Priority-update and batch-request messages that did not decode",
        counter(stats.malformed_messages),
    );
    r.register(
        "streams_expired",
        "Idle actor streams that gave their place to a new id",
        counter(stats.counts.streams_expired),
    );
    type Labels = Vec<(String, String)>;
    let rejected = Family::<Labels, Counter>::default();
    for (reason, v) in &stats.rejected {
        rejected.get_or_create(&vec![("reason".into(), reason.to_string())]).inc_by(*v);
    }
    r.register("rejected", "Rejected transitions by reason", rejected);
    let inserts = Family::<Labels, Counter>::default();
    let lag = Family::<Labels, F64Gauge>::default();
    let seen = Family::<Labels, F64Gauge>::default();
    for (id, a) in &stats.actors {
        let l = vec![("actor".to_string(), id.to_string())];
        inserts.get_or_create(&l).inc_by(a.inserts);
        lag.get_or_create(&l).set(a.policy_version_lag as f64);
        seen.get_or_create(&l).set(a.last_seen_s_ago);
    }
    r.register("actor_inserts", "Inserts per actor", inserts);
    r.register("actor_policy_version_lag", "Newest published policy version minus the actor's newest stored one", lag);
    r.register("actor_last_seen_seconds", "Seconds since the actor's last message", seen);
    let host_inserts = Family::<Labels, Counter>::default();
    let host_lost = Family::<Labels, Counter>::default();
    for h in &stats.hosts {
        let l = vec![("host".to_string(), h.host.clone())];
        host_inserts.get_or_create(&l).inc_by(h.inserts);
        host_lost.get_or_create(&l).inc_by(h.lost);
    }
    r.register("host_inserts", "Inserts per host", host_inserts);
    r.register("host_lost", "Transitions lost on the wire per remote host", host_lost);
    r.register(
        "bridge_identity_refused",
        "Messages refused by the bridge: not signed by the host their key names",
        counter(stats.identity_refused),
    );
    r.register(
        "bridge_expired_hosts",
        "Actor hosts forgotten after transport.host_expiry_s",
        counter(stats.expired_hosts),
    );
    let mut s = String::new();
    encode(&mut s, &r).expect("writing to a String cannot fail");
    s
}

/// A blocking HTTP request to the endpoint at `addr` (host:port), for `replay stats` and
/// `replay snapshot`, with `bearer` as its `Authorization: Bearer` token when given; returns the
/// body of a 200 answer, else an error with the status and body.
pub fn http(
    addr: &str,
    method: &str,
    path: &str,
    timeout: Duration,
    bearer: Option<&str>,
) -> Result<String, std::io::Error> {
    let agent: ureq::Agent =
        ureq::Agent::config_builder().timeout_global(Some(timeout)).http_status_as_error(false).build().into();
    let url = format!("http://{addr}{path}");
    let auth = bearer.map(|t| format!("Bearer {t}"));
    let resp = match (method, &auth) {
        ("POST", Some(a)) => agent.post(&url).header("Authorization", a).send_empty(),
        ("POST", None) => agent.post(&url).send_empty(),
        (_, Some(a)) => agent.get(&url).header("Authorization", a).call(),
        (_, None) => agent.get(&url).call(),
    };
    let mut resp = resp.map_err(|e| std::io::Error::other(format!("{method} {url}: {e}")))?;
    let status = resp.status();
    let body = resp.body_mut().read_to_string().map_err(|e| std::io::Error::other(format!("{method} {url}: {e}")))?;
    if status != 200 {
        return Err(std::io::Error::other(format!("{method} {url}: HTTP {status}: {}", body.trim())));
    }
    Ok(body)
}

/// Where `replay serve` keeps the token of `POST /snapshot`: `<run dir>/replay/snapshot.token`.
pub fn snapshot_token_path(run_dir: &std::path::Path) -> std::path::PathBuf {
    run_dir.join("replay").join("snapshot.token")
}
