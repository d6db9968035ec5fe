//! The central inference service (`learner infer --run-dir DIR`, `actors.inference = "central"`),
//! in the manner of SEED RL: actors send observations, the service runs one batched forward of
//! the newest weights for all waiting actors and answers each with its Q-values and the weights
//! version used; ε-greedy and collision-free exploration stay in the actor
//! (`transport::inference::InferenceClient` is the actor's side).
//!
//! One round: take the newest weights if the learner published newer ones; wait for a request;
//! from the first, gather for at most `actors.inference_gather_us` or until
//! `actors.inference_batch()` requests wait; pad each cloud to `cloud.max_points`; one forward
//! (`nets::Network::q_values_batch`, no gradient) on the learner's device (`learner.device`: CUDA
//! when there is one), `actors.inference_threads` libtorch threads on the CPU; one response per
//! request. A request before the first weights gets `NoWeights` (the actor then explores as it
//! would locally without weights); one that does not fit the network gets `BadRequest`.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::Serialize;
use tch::{Device, nn::VarStore};

use common::config::Config;
use transport::wire::{self, InferenceResponse, InferenceStatus};
use transport::{InferenceServerEnd, Transport, TransportError};

/// Why the service stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum InferenceServiceError {
    /// The transport failed.
    #[error("inference service transport")]
    Transport(#[from] TransportError),
    /// The network could not be built, loaded or run.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// The device is not usable.
    #[error(transparent)]
    Device(#[from] crate::train::TrainError),
}

/// What the service did (logged every 10 s and returned at the end).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ServiceStats {
    /// Requests answered with Q-values.
    pub answered: u64,
    /// Requests answered `NoWeights`.
    pub no_weights: u64,
    /// Requests answered `BadRequest`.
    pub bad: u64,
    /// Forwards run.
    pub batches: u64,
    /// Seconds spent in forwards.
    pub forward_s: f64,
    /// The weights version in use (0: none yet).
    pub policy_version: u64,
}

impl ServiceStats {
    /// Mean observations per forward.
    pub fn mean_batch(&self) -> f64 {
        if self.batches == 0 { 0.0 } else { self.answered as f64 / self.batches as f64 }
    }
}

/// One waiting request.
struct Request {
    actor_id: u32,
    request_id: u64,
}

/// The inference service of one run.
pub struct InferenceService<E: InferenceServerEnd> {
    end: E,
    vs: VarStore,
    net: nets::Network,
    device: Device,
    n: usize,
    max_batch: usize,
    gather: Duration,
    /// `cfg.network_fingerprint()`: weights of another fingerprint are refused.
    fingerprint: u64,
    /// The newest version refused for its fingerprint (warned about once).
    refused_version: u64,
    /// What it did so far.
    pub stats: ServiceStats,
    have_weights: bool,
    /// Padded clouds of the batch being gathered, `[max_batch, n, 3]` flattened.
    flat: Vec<f32>,
    counts: Vec<u32>,
    waiting: Vec<Request>,
}

impl<E: InferenceServerEnd> InferenceService<E> {
    /// The service for `cfg` on `transport` (its end is made here, on the calling thread).
    pub fn new<T: Transport<InferenceServer = E>>(cfg: &Config, transport: &T) -> Result<Self, InferenceServiceError> {
        let device = crate::train::device(cfg)?;
        if device == Device::Cpu {
            tch::set_num_threads(cfg.actors.inference_threads as i32);
        }
        let vs = VarStore::new(device);
        let net = nets::Network::new(&(vs.root() / "net"), &cfg.network, cfg.run.seed)?;
        let max_batch = cfg.actors.inference_batch().max(1);
        let n = cfg.cloud.max_points;
        Ok(InferenceService {
            end: transport.inference_server_end()?,
            vs,
            net,
            device,
            n,
            max_batch,
            gather: Duration::from_micros(cfg.actors.inference_gather_us),
            fingerprint: cfg.network_fingerprint(),
            refused_version: 0,
            stats: ServiceStats::default(),
            have_weights: false,
            flat: vec![0.0; max_batch * n * 3],
            counts: Vec::with_capacity(max_batch),
            waiting: Vec::with_capacity(max_batch),
        })
    }

    /// The device the forwards run on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Takes the newest weights if newer ones were published; weights of another network config
    /// (their fingerprint) or a blob that does not fit the network are logged and skipped (the
    /// previous weights stay).
    fn follow_weights(&mut self) -> Result<(), InferenceServiceError> {
        let mut newest = None;
        self.end.newest_weights(&mut |m| newest = Some(wire::decode_weights(m)))?;
        match newest {
            Some(Ok(w)) if w.network != self.fingerprint && w.version > self.refused_version => {
                self.refused_version = w.version;
                tracing::warn!(
                    "weights version {}: network fingerprint {:016x}, this service's {:016x} (another network config); keeping version {}",
                    w.version,
                    w.network,
                    self.fingerprint,
                    self.stats.policy_version
                );
            }
            Some(Ok(w)) if w.network != self.fingerprint => {}
            Some(Ok(w)) if !self.have_weights || w.version > self.stats.policy_version => {
                match nets::import_blob(&self.vs, &w.blob) {
                    Ok(()) => {
                        self.have_weights = true;
                        self.stats.policy_version = w.version;
                    }
                    Err(e) => tracing::warn!(
                        "weights version {}: {e}; keeping version {}",
                        w.version,
                        self.stats.policy_version
                    ),
                }
            }
            Some(Err(e)) => tracing::warn!("weights message: {e}"),
            _ => {}
        }
        Ok(())
    }

    /// Takes one request into the batch (or answers it `BadRequest`); false when none waits.
    fn take_request(&mut self) -> Result<bool, InferenceServiceError> {
        let (n, slot) = (self.n, self.waiting.len());
        let (flat, counts, waiting) = (&mut self.flat, &mut self.counts, &mut self.waiting);
        let mut bad = None;
        let got = self.end.recv_request(&mut |m| match wire::decode_inference_request(m) {
            Ok((h, pts)) if h.max_points as usize == n => {
                let dst = &mut flat[slot * n * 3..(slot + 1) * n * 3];
                let k = pts.num_points as usize * 3;
                for (d, v) in dst[..k].iter_mut().zip(pts.coords()) {
                    *d = v;
                }
                dst[k..].fill(0.0);
                counts.push(pts.num_points);
                waiting.push(Request { actor_id: h.actor_id, request_id: h.request_id });
            }
            Ok((h, _)) => bad = Some((h.actor_id, h.request_id)),
            Err(e) => tracing::warn!("malformed inference request ignored: {e}"),
        })?;
        if let Some((actor_id, request_id)) = bad {
            self.stats.bad += 1;
            let r = InferenceResponse::new(actor_id, request_id, InferenceStatus::BadRequest, 0, &[]);
            self.end.send_response(r.as_bytes())?;
        }
        Ok(got)
    }

    /// One round (see the module docs); returns whether any request was answered.
    pub fn round(&mut self) -> Result<bool, InferenceServiceError> {
        self.follow_weights()?;
        if !self.take_request()? {
            return Ok(false);
        }
        let first = Instant::now();
        while self.waiting.len() < self.max_batch && first.elapsed() < self.gather {
            if !self.take_request()? {
                std::hint::spin_loop();
            }
        }
        if self.waiting.is_empty() {
            return Ok(true); // only bad requests
        }
        let b = self.waiting.len();
        let rows = if self.have_weights {
            let t0 = Instant::now();
            let input = nets::Input::from_flat(&self.flat[..b * self.n * 3], &self.counts, self.n, self.device)?;
            let q = self.net.q_values_batch(&input)?;
            self.stats.forward_s += t0.elapsed().as_secs_f64();
            self.stats.batches += 1;
            Some(q)
        } else {
            None
        };
        for (i, r) in self.waiting.drain(..).enumerate() {
            let msg = match &rows {
                Some(q) => {
                    self.stats.answered += 1;
                    InferenceResponse::new(
                        r.actor_id,
                        r.request_id,
                        InferenceStatus::Ok,
                        self.stats.policy_version,
                        &q[i],
                    )
                }
                None => {
                    self.stats.no_weights += 1;
                    InferenceResponse::new(r.actor_id, r.request_id, InferenceStatus::NoWeights, 0, &[])
                }
            };
            self.end.send_response(msg.as_bytes())?;
        }
        self.counts.clear();
        Ok(true)
    }

    /// Serves until `stop`; logs its rates every 10 s and writes its stats to `stats_file` (JSON,
    /// atomically; what `bench-system` reads) every second and at the end.
    pub fn run(&mut self, stop: &AtomicBool, stats_file: Option<&Path>) -> Result<ServiceStats, InferenceServiceError> {
        let started = Instant::now();
        let mut last_write = Instant::now();
        let write = |s: &ServiceStats| {
            if let Some(p) = stats_file {
                let mut v = serde_json::to_value(s).unwrap_or_default();
                v["wall_s"] = serde_json::json!(started.elapsed().as_secs_f64());
                if let Err(e) = common::run::write_atomic(p, v.to_string().as_bytes()) {
                    tracing::warn!("{}: {e}", p.display());
                }
            }
        };
        let mut idle = common::retry::Poller::new(256, 1024, Duration::from_micros(20));
        let mut last_log = (Instant::now(), 0u64);
        while !stop.load(Ordering::Relaxed) {
            if self.round()? {
                idle.reset();
            } else {
                idle.wait();
            }
            if last_write.elapsed() >= Duration::from_secs(1) {
                write(&self.stats);
                last_write = Instant::now();
            }
            if last_log.0.elapsed() >= Duration::from_secs(10) {
                let dt = last_log.0.elapsed().as_secs_f64();
                tracing::info!(
                    answers_per_s = format!("{:.0}", (self.stats.answered - last_log.1) as f64 / dt),
                    mean_batch = format!("{:.2}", self.stats.mean_batch()),
                    policy_version = self.stats.policy_version,
                    no_weights = self.stats.no_weights,
                    bad = self.stats.bad,
                    "inference"
                );
                last_log = (Instant::now(), self.stats.answered);
            }
        }
        write(&self.stats);
        Ok(self.stats.clone())
    }
}
