//! The hidden load generators of the `replay` binary, for its benchmark and the tests:
//! `replay publish` (an actor's transitions, through the client or raw into the transport) and
//! `replay sample` (a learner's batch requests and priority updates).

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use common::cloud::PaddedCloud;
use rand::{Rng, SeedableRng};
use transport::Ipc;
use transport::client::{ActorClient, LearnerClient};
use transport::wire::{NStepTransition, ObsKeys};

use crate::{RunArgs, transport};

/// What `replay publish` sends and how.
#[derive(clap::Args)]
pub(crate) struct PublishArgs {
    #[command(flatten)]
    run: RunArgs,
    /// The actor id to send as.
    #[arg(long)]
    actor_id: u32,
    /// Transitions to send.
    #[arg(long)]
    count: u64,
    /// Every k-th transition carries a NaN return (must be rejected); 0: none.
    #[arg(long, default_value_t = 0)]
    bad_every: u64,
    /// Print `sent N` every this many transitions.
    #[arg(long, default_value_t = 1000)]
    progress_every: u64,
    /// Wait until this Unix time (ms) before sending (benchmarks start publishers together).
    #[arg(long, default_value_t = 0)]
    start_at_ms: u64,
    /// Sleep this many microseconds between sends.
    #[arg(long, default_value_t = 0)]
    pace_us: u64,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 120)]
    deadline_s: u64,
    /// Recognise observations already sent by their content (checksum and points), as a
    /// producer without keys does; default: by key, as the actors' adder names them.
    #[arg(long)]
    by_content: bool,
    /// Full clouds (every point slot real), as the benchmark sends.
    #[arg(long)]
    full: bool,
    /// Bypass the actor client: write each message (header and one new cloud, the bytes an
    /// actor's transition carries) straight into the transport, with no window, no
    /// acknowledgements and no observation references; the `replay bench` row of the transport
    /// alone, received by a bare loop instead of the server.
    #[arg(long, conflicts_with = "by_content")]
    raw: bool,
}

/// A deterministic synthetic cloud of actor `a` at step `s`.
fn synthetic_cloud(a: u32, s: u64, n: usize, full: bool) -> PaddedCloud {
    let k = if full { n } else { 1 + ((s * 7 + a as u64) % n as u64) as usize };
    let pts: Vec<[f32; 3]> = (0..k)
        .map(|i| [((i % 23) as f32 - 11.0) * 0.5, ((s % 29) as f32 - 14.0) * 0.5, (a % 3) as f32 * 0.24])
        .collect();
    PaddedCloud::from_points(&pts, n)
}

pub(crate) fn publish(args: &PublishArgs) -> Result<()> {
    let &PublishArgs {
        ref run,
        actor_id,
        count,
        bad_every,
        progress_every,
        start_at_ms,
        pace_us,
        deadline_s,
        by_content,
        full,
        raw,
    } = args;
    let (dir, cfg) = run.open()?;
    let t = transport(&dir, &cfg);
    let n = cfg.cloud.max_points;
    if raw {
        return publish_raw(
            &t,
            actor_id,
            count,
            start_at_ms,
            Duration::from_secs(deadline_s),
            synthetic_cloud(actor_id, 0, n, full),
        );
    }
    let mut actor = ActorClient::new(&t, &cfg, actor_id)?;
    let give_up = Instant::now() + Duration::from_secs(deadline_s);
    while replay::state::now_ms() < start_at_ms {
        std::thread::sleep(Duration::from_micros(200));
    }
    let t0 = Instant::now();
    let clouds: Vec<PaddedCloud> = (0..64).map(|s| synthetic_cloud(actor_id, s, n, full)).collect();
    let mut sent = 0u64;
    let mut rejected_planned = 0u64;
    while sent < count {
        let s = sent;
        let bad = bad_every > 0 && s % bad_every == bad_every - 1;
        let tr = NStepTransition {
            obs: &clouds[(s % 61) as usize],
            next_obs: &clouds[((s + 3) % 61) as usize],
            action: (s % 6) as u32,
            n_step_return: if bad { f32::NAN } else { (s % 10) as f32 * 0.1 },
            discount: 0.97,
            done: s % 100 == 99,
            policy_version: 0,
            priority: Some(1.0 + (s % 5) as f32),
            // Key k names clouds[k % 61], as the adder names its observations by step.
            keys: (!by_content).then_some(ObsKeys { obs: s, next_obs: s + 3 }),
        };
        match actor.send(&tr) {
            Ok(()) => {
                sent += 1;
                rejected_planned += bad as u64;
                if progress_every > 0 && sent.is_multiple_of(progress_every) {
                    println!("sent {sent}");
                }
            }
            Err(e) => {
                if Instant::now() > give_up {
                    bail!("actor {actor_id}: gave up after {sent} transitions: {e}");
                }
            }
        }
        if pace_us > 0 {
            std::thread::sleep(Duration::from_micros(pace_us));
        }
    }
    let left = give_up.saturating_duration_since(Instant::now()).max(Duration::from_secs(1));
    actor.flush(left).context("flushing")?;
    let el = t0.elapsed().as_secs_f64();
    println!("done sent={sent} bad={rejected_planned} elapsed_s={el:.6} incarnation={}", actor.incarnation());
    Ok(())
}

/// `replay publish --raw`: `count` transition messages, each with one new cloud, written
/// straight into the transport (the sequence numbers and observation numbers advance as an
/// actor's would).
fn publish_raw(
    t: &Ipc,
    actor_id: u32,
    count: u64,
    start_at_ms: u64,
    deadline: Duration,
    cloud: PaddedCloud,
) -> Result<()> {
    use transport::{ActorEnd, Transport};
    let mut end = t.actor_end()?;
    let incarnation = rand::random::<u64>() | 1;
    let len = transport::wire::transition_len(&[cloud.num_points as u32]);
    while replay::state::now_ms() < start_at_ms {
        std::thread::sleep(Duration::from_micros(200));
    }
    let t0 = Instant::now();
    for s in 0..count {
        let h = transport::wire::TransitionHeader::new(
            actor_id,
            incarnation,
            s,
            s,
            s + 1,
            (s % 6) as u32,
            (s % 10) as f32 * 0.1,
            0.97,
            s % 100 == 99,
            0,
            None,
            cloud.max_points() as u32,
        );
        end.send_transition(len, &mut |b| transport::wire::write_transition(b, &h, &[(s + 1, &cloud)]), deadline)
            .with_context(|| format!("actor {actor_id}: message {s}"))?;
    }
    let el = t0.elapsed().as_secs_f64();
    println!("done sent={count} bad=0 elapsed_s={el:.6} incarnation={incarnation}");
    Ok(())
}

pub(crate) fn sample(run: &RunArgs, batch: usize, batches: u64, deadline_s: u64) -> Result<()> {
    let (dir, cfg) = run.open()?;
    let t = transport(&dir, &cfg);
    let n = cfg.cloud.max_points;
    let mut learner = LearnerClient::new(&t, &cfg)?;
    let give_up = Instant::now() + Duration::from_secs(deadline_s);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut got, mut items, mut limited) = (0u64, 0u64, 0u64);
    while got < batches {
        if Instant::now() > give_up {
            bail!("sampler: gave up after {got} batches");
        }
        match learner.sample(batch, Duration::from_millis(500)) {
            Ok(b) => {
                for i in 0..b.len() {
                    let ok = (b.actions[i] as usize) < common::action::Action::COUNT
                        && b.obs_num_points[i] as usize <= n
                        && b.next_num_points[i] as usize <= n
                        && b.is_weights[i] > 0.0
                        && b.is_weights[i] <= 1.0 + 1e-5
                        && b.returns[i].is_finite();
                    if !ok {
                        bail!("sampler: invalid item {i} in batch {got}: {:?}", b.keys[i]);
                    }
                    // Padding must be zeros.
                    let k = b.obs_num_points[i] as usize;
                    if b.obs[i * n * 3 + k * 3..(i + 1) * n * 3].iter().any(|&x| x != 0.0) {
                        bail!("sampler: non-zero padding in batch {got}");
                    }
                }
                let pr: Vec<f64> = (0..b.len()).map(|_| rng.random::<f64>() * 3.0).collect();
                learner.update_priorities(&b.keys, &pr)?;
                got += 1;
                items += b.len() as u64;
            }
            Err(transport::client::LearnerSampleError::RateLimited) => limited += 1,
            Err(e) => bail!("sampler: {e}"),
        }
    }
    println!("done batches={got} items={items} rate_limited={limited}");
    Ok(())
}
