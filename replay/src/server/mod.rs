//! The serving loop: one thread owns the table and polls the transport's queues.
//!
//! Order of work in each round: priority updates, batch requests (a request the rate limiter
//! cannot serve yet is held until it can or its deadline passes, then answered `TimedOut`),
//! transitions (read only while the rate limiter allows inserts: the transport's bounded queue
//! then pushes back on the actors, whose sends time out at their deadline). Time spent blocked
//! is accumulated for both sides.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

mod periodic;
mod serving;

pub use serving::serve;

use common::config::Config;
use transport::wire::BatchRequest;

use crate::snapshot::SnapshotError;
use crate::state::{ReplayState, now_ms};
use crate::stats::Stats;
use crate::store::SnapshotStore;
use transport::{Transport, TransportError};

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
    /// Restoring or writing a snapshot failed.
    #[error("snapshot: {0}")]
    Snapshot(#[from] SnapshotError),
    /// The server thread panicked.
    #[error("server thread panicked")]
    Panicked,
}

/// Where snapshots go, how often, and whether to restore from one at start.
#[derive(Debug, Clone, Default)]
pub struct SnapshotOptions {
    /// Directory of the snapshots (`<run dir>/replay`, see [`SnapshotStore`]).
    pub dir: PathBuf,
    /// Restore from the newest good snapshot at start: a corrupt one is refused by name and the
    /// previous one used; with none, the table starts empty (with a warning); one written by an
    /// incompatible config is an error.
    pub restore: bool,
    /// Write a snapshot when the server stops.
    pub on_shutdown: bool,
    /// Time between snapshots while serving (None: only on shutdown and on request).
    pub interval: Option<Duration>,
    /// Snapshots kept (the newest).
    pub keep: usize,
}

impl SnapshotOptions {
    /// The options `cfg.replay` asks for, with snapshots in `dir`.
    pub fn from_config(cfg: &Config, dir: PathBuf, restore: bool) -> Self {
        let r = &cfg.replay;
        SnapshotOptions {
            dir,
            restore,
            on_shutdown: r.snapshot_on_shutdown,
            interval: (r.snapshot_interval_s > 0.0).then(|| Duration::from_secs_f64(r.snapshot_interval_s)),
            keep: r.keep_snapshots,
        }
    }
    fn store(&self) -> SnapshotStore {
        SnapshotStore::new(&self.dir, self.keep)
    }
}

/// State shared between the serving thread and its handle (stats, snapshot requests).
#[derive(Debug, Default)]
pub struct Shared {
    stop: AtomicBool,
    stats: Mutex<Stats>,
    snapshot_request: Mutex<Option<std::sync::mpsc::Sender<Result<PathBuf, String>>>>,
    /// This host's name and the bridge's hosts file, for [`Stats::hosts`].
    hosts: std::sync::OnceLock<(String, PathBuf)>,
    /// The bearer token `POST /snapshot` must present (none set: every such request is refused).
    snapshot_token: std::sync::OnceLock<String>,
    /// `replay.snapshot_request_interval_s`, and when the last request was admitted.
    snapshot_gate: Mutex<(Duration, Option<Instant>)>,
}

impl Shared {
    /// The latest stats (refreshed every 100 ms by the serving thread), with one entry per host.
    pub fn stats(&self) -> Stats {
        let mut s = self.stats.lock().expect("stats lock").clone();
        let (host, file) = self.hosts.get().map(|(h, f)| (h.as_str(), Some(f))).unwrap_or(("local", None));
        let bridge = file.and_then(|f| transport::hosts::BridgeHosts::read(f));
        s.merge_hosts(host, bridge.as_ref(), now_ms());
        s
    }
    /// Names this host and where the learner host's bridge writes its hosts file (once).
    pub fn set_hosts(&self, host: String, bridge_file: PathBuf) {
        let _ = self.hosts.set((host, bridge_file));
    }
    /// Sets the token `POST /snapshot` must present (once; see [`crate::metrics`]).
    pub fn set_snapshot_token(&self, token: String) {
        let _ = self.snapshot_token.set(token);
    }
    /// Whether `presented` is the snapshot token (compared in constant time; false when none is set).
    pub fn snapshot_token_ok(&self, presented: &str) -> bool {
        let Some(t) = self.snapshot_token.get() else { return false };
        t.len() == presented.len() && t.bytes().zip(presented.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    }
    /// Admits one snapshot request per `replay.snapshot_request_interval_s`; else how long until
    /// the next one is admitted.
    pub fn admit_snapshot_request(&self) -> Result<(), Duration> {
        let mut g = self.snapshot_gate.lock().expect("lock");
        let (interval, last) = *g;
        if let Some(t) = last
            && t.elapsed() < interval
        {
            return Err(interval - t.elapsed());
        }
        g.1 = Some(Instant::now());
        Ok(())
    }
    /// Asks the serving thread for a snapshot and waits up to `deadline` for it.
    pub fn request_snapshot(&self, deadline: Duration) -> Result<PathBuf, String> {
        let (tx, rx) = std::sync::mpsc::channel();
        *self.snapshot_request.lock().expect("lock") = Some(tx);
        rx.recv_timeout(deadline).map_err(|_| format!("no snapshot within {deadline:?}"))?
    }
    /// Asks the serving thread to stop.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

/// A running server (its own thread).
#[derive(Debug)]
pub struct Server {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Result<ReplayState, ServerError>>>,
}

struct WaitingRequest {
    req: BatchRequest,
    since: Instant,
}

impl Server {
    /// Starts serving `transport` on a new thread. With `snapshot.restore`, the contents come from
    /// the snapshot (refused if incompatible with `cfg`). Returns once the transport's server end
    /// exists (so clients made afterwards find it).
    pub fn spawn<T: Transport>(
        cfg: &Config,
        transport: T,
        snapshot: Option<SnapshotOptions>,
    ) -> Result<Server, ServerError> {
        Self::spawn_with_state(cfg, transport, ReplayState::new(cfg), snapshot)
    }

    /// [`Server::spawn`] starting from a given state (benchmarks fill one directly).
    pub fn spawn_with_state<T: Transport>(
        cfg: &Config,
        transport: T,
        mut state: ReplayState,
        snapshot: Option<SnapshotOptions>,
    ) -> Result<Server, ServerError> {
        if let Some(s) = snapshot.as_ref().filter(|s| s.restore) {
            let loaded = s.store().load_latest(cfg)?;
            match (loaded.state, loaded.from) {
                (Some(c), Some(from)) => {
                    state = c;
                    if cfg.replay.reset_rate_limiter_on_restore {
                        let size = state.table.len();
                        state.limiter.reset(size);
                    }
                    let c = state.table.counters();
                    tracing::info!(path = %from.display(), size = state.table.len(), inserts = c.inserts, refused = loaded.refused.len(), "restored replay snapshot");
                }
                _ if loaded.refused.is_empty() => tracing::warn!(
                    "no replay snapshot in {}: starting with an EMPTY table (the server was stopped before its first snapshot)",
                    s.dir.display()
                ),
                _ => tracing::warn!(
                    "no usable replay snapshot in {} ({} refused, see above): starting with an EMPTY table",
                    s.dir.display(),
                    loaded.refused.len()
                ),
            }
        }
        let shared = Arc::new(Shared::default());
        shared.snapshot_gate.lock().expect("lock").0 = Duration::from_secs_f64(cfg.replay.snapshot_request_interval_s);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let sh = shared.clone();
        let cfg = cfg.clone();
        let thread = std::thread::Builder::new()
            .name("replay-server".into())
            .spawn(move || {
                let end = match transport.server_end() {
                    Ok(e) => {
                        let _ = ready_tx.send(Ok(()));
                        e
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.clone()));
                        return Err(ServerError::Transport(e));
                    }
                };
                serve(state, end, &cfg, &transport.describe(), &sh, snapshot)
            })
            .expect("spawn server thread");
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Server { shared, thread: Some(thread) }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(ServerError::Transport(e))
            }
            Err(_) => Err(ServerError::Panicked),
        }
    }

    /// The shared state (stats, snapshot requests).
    pub fn shared(&self) -> Arc<Shared> {
        self.shared.clone()
    }

    /// The latest stats.
    pub fn stats(&self) -> Stats {
        self.shared.stats()
    }

    /// Stops the server (writing the shutdown snapshot if configured) and returns its state.
    pub fn stop(mut self) -> Result<ReplayState, ServerError> {
        self.shared.request_stop();
        self.thread.take().expect("thread").join().map_err(|_| ServerError::Panicked)?
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.shared.request_stop();
            let _ = t.join();
        }
    }
}
