//! The background snapshot writer ([`Periodic`]).

use crate::snapshot::SnapshotError;
use crate::state::ReplayState;
use crate::store::SnapshotStore;
use common::config::Config;
use std::path::PathBuf;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::SnapshotOptions;

/// The background snapshot writer: periodic snapshots, and those asked for by `POST /snapshot`.
/// The serving thread only copies the table (in memory); the write runs on a thread of its own, so
/// inserts and batches go on meanwhile.
pub(super) struct Periodic {
    store: Option<SnapshotStore>,
    interval: Option<Duration>,
    next: Instant,
    pub(super) writer: Option<Writer>,
}

/// A write in flight, and who waits for its path.
pub(super) struct Writer {
    started: Instant,
    handle: JoinHandle<Result<PathBuf, SnapshotError>>,
    requesters: Vec<Responder>,
}

impl Periodic {
    pub(super) fn new(opts: Option<&SnapshotOptions>) -> Self {
        let interval = opts.and_then(|o| o.interval);
        Periodic {
            store: opts.map(SnapshotOptions::store),
            interval,
            next: Instant::now() + interval.unwrap_or_default(),
            writer: None,
        }
    }

    pub(super) fn tick(&mut self, state: &ReplayState, cfg: &Config, last: &mut Option<String>) {
        if self.writer.as_ref().is_some_and(|w| w.handle.is_finished()) {
            self.wait(last);
        }
        if self.interval.is_none() || self.writer.is_some() || Instant::now() < self.next {
            return;
        }
        self.start(state, cfg, None);
    }

    /// Starts a background write of `state` (answering `requester` when it ends); false when no
    /// store is configured, a write is in flight, or the thread cannot start.
    pub(super) fn start(&mut self, state: &ReplayState, cfg: &Config, requester: Option<Responder>) -> bool {
        let Some(store) = &self.store else { return false };
        if self.writer.is_some() {
            return false;
        }
        let t = Instant::now();
        let copy = state.clone();
        let copy_ms = t.elapsed().as_secs_f64() * 1e3;
        let (store, cfg) = (store.clone(), cfg.clone());
        let w = std::thread::Builder::new().name("replay-snapshot".into()).spawn(move || {
            let r = store.save(&copy, &cfg);
            drop(copy);
            r
        });
        self.next = t + self.interval.unwrap_or_default();
        match w {
            Ok(handle) => {
                tracing::debug!(copy_ms = format!("{copy_ms:.1}"), requested = requester.is_some(), "snapshot started");
                self.writer = Some(Writer { started: t, handle, requesters: requester.into_iter().collect() });
                true
            }
            Err(e) => {
                tracing::error!("cannot start the snapshot thread: {e}");
                if let Some(r) = requester {
                    let _ = r.send(Err(format!("cannot start the snapshot thread: {e}")));
                }
                false
            }
        }
    }

    /// Waits for the background write in flight, if any, reports it and answers its requesters.
    pub(super) fn wait(&mut self, last: &mut Option<String>) {
        let Some(Writer { started, handle, requesters }) = self.writer.take() else { return };
        let answer = match handle.join() {
            Ok(Ok(p)) => {
                tracing::info!(path = %p.display(), seconds = format!("{:.2}", started.elapsed().as_secs_f64()), "wrote replay snapshot");
                *last = Some(p.display().to_string());
                Ok(p)
            }
            Ok(Err(e)) => {
                tracing::error!("replay snapshot failed, the previous one is kept: {e}");
                Err(e.to_string())
            }
            Err(_) => {
                tracing::error!("the snapshot thread panicked; the previous snapshot is kept");
                Err("the snapshot thread panicked; the previous snapshot is kept".to_string())
            }
        };
        for r in requesters {
            let _ = r.send(answer.clone());
        }
    }
}

/// A snapshot requester's answer channel.
pub(super) type Responder = std::sync::mpsc::Sender<Result<PathBuf, String>>;
