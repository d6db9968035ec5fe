//! The stats HTTP endpoint: `GET /metrics` (OpenMetrics text, encoded by `prometheus-client`),
//! `GET /stats.json`, `POST /snapshot` (write a snapshot now; answers with its path). Bound to
//! 127.0.0.1, served by `tiny_http` on one thread of its own (a scrape is rare and cheap: it
//! copies the server's stats under a lock); [`http`] is the blocking client `replay stats` and
//! `replay snapshot` use (`ureq`).
//!
//! `POST /snapshot` changes state, so it is guarded: it needs `Authorization: Bearer <token>`,
//! the token `replay serve` writes to `<run dir>/replay/snapshot.token` (0600, new at every
//! start: only the run's owner can read it), else 401; at most one request per
//! `replay.snapshot_request_interval_s` is admitted, else 429 with `Retry-After`. The snapshot is
//! written by the server's background writer, and the request waits for it on a thread of its
//! own, so neither inserts nor scrapes wait for the write.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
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

/// Why the endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// Binding the port failed.
    #[error("cannot listen on 127.0.0.1:{port}: {message}")]
    Bind {
        /// The port (0: any).
        port: u16,
        /// What the HTTP server said.
        message: String,
    },
}

/// A running endpoint; dropped: stopped (its thread joined).
pub struct MetricsServer {
    /// The bound address.
    pub addr: SocketAddr,
    server: Arc<tiny_http::Server>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        self.server.unblock();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts the endpoint on `port` (0: a free one) serving `shared`'s stats.
pub fn serve(port: u16, shared: Arc<Shared>) -> Result<MetricsServer, MetricsError> {
    let server = Arc::new(
        tiny_http::Server::http(("127.0.0.1", port))
            .map_err(|e| MetricsError::Bind { port, message: e.to_string() })?,
    );
    let addr = server
        .server_addr()
        .to_ip()
        .ok_or_else(|| MetricsError::Bind { port, message: "not bound to an IP address".into() })?;
    let stop = Arc::new(AtomicBool::new(false));
    let (srv, st) = (server.clone(), stop.clone());
    let thread = std::thread::Builder::new()
        .name("replay-metrics".into())
        .spawn(move || {
            while !st.load(Ordering::SeqCst) {
                match srv.recv() {
                    Ok(req) => answer(req, &shared),
                    Err(e) => tracing::debug!("metrics endpoint: {e}"),
                }
            }
        })
        .map_err(|e| MetricsError::Bind { port, message: e.to_string() })?;
    Ok(MetricsServer { addr, server, stop, thread: Some(thread) })
}

fn answer(req: tiny_http::Request, shared: &Arc<Shared>) {
    use tiny_http::Method;
    let (code, ctype, body) = match (req.method(), req.url()) {
        (Method::Get, "/metrics") => (200, OPENMETRICS, openmetrics(&shared.stats())),
        (Method::Get, "/stats.json") => {
            (200, "application/json", serde_json::to_string(&shared.stats()).unwrap_or_default())
        }
        (Method::Post, "/snapshot") => {
            let bearer = req
                .headers()
                .iter()
                .find(|h| h.field.equiv("Authorization"))
                .and_then(|h| h.value.as_str().strip_prefix("Bearer "))
                .map(str::trim)
                .unwrap_or("");
            if !shared.snapshot_token_ok(bearer) {
                tracing::warn!("refused a POST /snapshot without the run's token");
                (
                    401,
                    "text/plain",
                    "POST /snapshot needs the run's token (replay snapshot --run-dir DIR)\n".to_string(),
                )
            } else if let Err(wait) = shared.admit_snapshot_request() {
                let retry = format!("{}", wait.as_secs() + 1);
                let h = tiny_http::Header::from_bytes("Retry-After", retry.as_bytes()).expect("a valid header");
                let body = format!("one snapshot request per replay.snapshot_request_interval_s: retry in {retry} s\n");
                let resp = tiny_http::Response::from_string(body).with_status_code(429).with_header(h);
                let _ = req.respond(resp);
                return;
            } else {
                // Wait for the background write on a thread of our own: scrapes go on meanwhile.
                let shared = shared.clone();
                let spawned = std::thread::Builder::new().name("replay-snapshot-request".into()).spawn(move || {
                    let (code, body) = match shared.request_snapshot(Duration::from_secs(600)) {
                        Ok(p) => (200, format!("{}\n", p.display())),
                        Err(e) => (500, format!("{e}\n")),
                    };
                    let _ = req.respond(tiny_http::Response::from_string(body).with_status_code(code));
                });
                if let Err(e) = spawned {
                    tracing::error!("cannot start the snapshot request thread: {e}");
                }
                return;
            }
        }
        _ => (404, "text/plain", "try /metrics, /stats.json or POST /snapshot\n".to_string()),
    };
    let header = tiny_http::Header::from_bytes("Content-Type", ctype).expect("a valid header");
    let _ = req.respond(tiny_http::Response::from_string(body).with_status_code(code).with_header(header));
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
    r.register("priority_updates_dropped", "Priority updates for evicted items", counter(stats.updates_dropped));
    r.register("priority_updates_applied", "Priority updates applied", counter(stats.updates_applied));
    r.register("priority_updates_invalid", "Priority updates refused as invalid", counter(stats.updates_invalid));
    r.register(
        "priority_updates_clamped",
        "Priority updates applied at replay.max_priority",
        counter(stats.updates_clamped),
    );
    r.register(
        "priorities_clamped",
        "Transitions sent with a priority above the running maximum, stored at the maximum",
        counter(stats.priorities_clamped),
    );
    r.register(
        "malformed_messages",
        "Priority-update and batch-request messages that did not decode",
        counter(stats.malformed_messages),
    );
    r.register(
        "streams_expired",
        "Idle actor streams that gave their place to a new id",
        counter(stats.streams_expired),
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
