//! The actor's side of central inference (`actors.inference = "central"`): [`InferenceClient`]
//! sends one observation to the inference service (`learner infer`) and waits for its Q-values.
//!
//! Requests are numbered per client; the service answers each with the actor id, the request
//! number and the weights version it used, on one response service that every client reads. A
//! client keeps only the answer to its current request: answers to other actors, and a late
//! answer to a request it already gave up on, are skipped (counted as `stale`), so an actor never
//! acts on Q-values computed for another observation. No answer within `actors.inference_timeout_ms`
//! is an error ([`InferenceError::Timeout`]) that names the service; the actor then waits and
//! asks again with a backoff (`actor::rollout`).

use std::time::{Duration, Instant};

use crate::wire::{self, InferenceResponse, InferenceStatus, WireError};
use common::config::Config;

use crate::{InferenceClientEnd, Transport, TransportError};

/// Why [`InferenceClient::q_values`] returned no Q-values.
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    /// The request could not be sent (the service is not running or its queue stayed full).
    #[error("sending an inference request (is the inference service, `learner infer`, running?)")]
    Send(#[source] TransportError),
    /// Receiving failed.
    #[error("receiving an inference response")]
    Receive(#[source] TransportError),
    /// No answer within the timeout.
    #[error(
        "no answer from the inference service within {0:?} (actors.inference_timeout_ms): it is not running, overloaded or stalled; this actor does not act on older Q-values"
    )]
    Timeout(Duration),
    /// The service has no weights yet.
    #[error("the inference service has no weights yet")]
    NoWeights,
    /// The service refused the request (it does not fit the network).
    #[error("the inference service refused the request (cloud.max_points differs from the service's?)")]
    BadRequest,
    /// An answer addressed to this client does not decode.
    #[error("inference response")]
    Wire(#[source] WireError),
}

/// Q-values for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// One per action.
    pub q: Vec<f32>,
    /// The weights version they were computed with.
    pub policy_version: u64,
}

/// An actor's connection to the inference service.
pub struct InferenceClient<T: Transport> {
    end: T::InferenceClient,
    actor_id: u32,
    next_id: u64,
    timeout: Duration,
    /// Late answers to requests this client had given up on (skipped, never used).
    pub late: u64,
}

impl<T: Transport> InferenceClient<T> {
    /// Connects actor `actor_id`; answers wait at most `actors.inference_timeout_ms`.
    pub fn new(transport: &T, cfg: &Config, actor_id: u32) -> Result<Self, TransportError> {
        Ok(InferenceClient {
            end: transport.inference_client_end()?,
            actor_id,
            next_id: 1,
            timeout: Duration::from_millis(cfg.actors.inference_timeout_ms),
            late: 0,
        })
    }

    /// Changes how long an answer is waited for.
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// The Q-values of the observation whose first `len` points are real (`points`: the padded
    /// `cloud.max_points · 3` floats) and the weights version they come from.
    pub fn q_values(&mut self, points: &[f32], len: usize) -> Result<Answer, InferenceError> {
        let id = self.next_id;
        self.next_id += 1;
        let start = Instant::now();
        let bytes = wire::inference_request_len(len);
        self.end
            .send_request(
                bytes,
                &mut |b| wire::write_inference_request(b, self.actor_id, id, points, len),
                self.timeout,
            )
            .map_err(|e| match e {
                TransportError::Timeout(_) => InferenceError::Timeout(self.timeout),
                e => InferenceError::Send(e),
            })?;
        let mut poll = common::retry::Poller::new(256, 1024, Duration::from_micros(20));
        loop {
            let mut mine = None;
            let mut late = false;
            let got = self
                .end
                .recv_response(&mut |m| match InferenceResponse::decode(m) {
                    Ok((r, status)) if r.actor_id == self.actor_id && r.request_id == id => {
                        mine = Some(Ok((r, status)))
                    }
                    Ok((r, _)) => late = r.actor_id == self.actor_id,
                    // One that does not decode is ours only if it says so where the actor id goes.
                    Err(e) => {
                        if m.len() >= 12 && u32::from_le_bytes([m[8], m[9], m[10], m[11]]) == self.actor_id {
                            mine = Some(Err(e));
                        }
                    }
                })
                .map_err(InferenceError::Receive)?;
            self.late += late as u64;
            if got && mine.is_none() && start.elapsed() < self.timeout {
                continue; // another actor's answer (or a late one of ours): read on
            }
            match mine {
                Some(Ok((r, InferenceStatus::Ok))) => {
                    return Ok(Answer { q: r.q.to_vec(), policy_version: r.policy_version });
                }
                Some(Ok((_, InferenceStatus::NoWeights))) => return Err(InferenceError::NoWeights),
                Some(Ok((_, InferenceStatus::BadRequest))) => return Err(InferenceError::BadRequest),
                Some(Err(e)) => return Err(InferenceError::Wire(e)),
                None => {}
            }
            if start.elapsed() >= self.timeout {
                return Err(InferenceError::Timeout(self.timeout));
            }
            poll.wait();
        }
    }
}
