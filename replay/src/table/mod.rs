//! The table: fixed-capacity FIFO storage of transitions, validation, prioritized (sum-tree) or
//! uniform sampling, and priority updates by key+generation. The deduplicated f16 observation
//! store is `obs.rs` (`ObsStore`), the actors' streams (numbering, restarts, the window of
//! referencable observations) `streams.rs` (`Streams`); a snapshot reads and rebuilds a table
//! through [`Table::to_parts`] and [`Table::from_parts`].

mod counters;
mod obs;
mod streams;

use common::config::Config;
use half::f16;
use rand::Rng;
use serde::{Deserialize, Serialize};
use transport::wire::{self, Batch, ItemKey, ObsView, PriorityUpdate, TransitionHeader, WireError};

use crate::sumtree::SumTree;
pub(crate) use obs::ObsStore;
use streams::Streams;

pub use counters::{ActorCounters, Counts, RejectReason, TableCounters};

/// What the table needs from the run's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableConfig {
    /// Items held before FIFO eviction.
    pub capacity: u64,
    /// Point slots per cloud.
    pub max_points: usize,
    /// Proportional sampling (false: uniform).
    pub prioritized: bool,
    /// Priority exponent α.
    pub priority_exponent: f64,
    /// β at the start of training.
    pub is_beta_start: f64,
    /// β at the end of training.
    pub is_beta_end: f64,
    /// Inserts over which β is annealed.
    pub beta_anneal_inserts: u64,
    /// Initial value of the running maximum priority: a transition sent without a priority
    /// enters at `max(default_priority, largest priority ever set)`.
    pub default_priority: f64,
    /// Ceiling of every raw priority (`replay.max_priority`).
    pub max_priority: f64,
    /// Largest |coordinate| accepted.
    pub max_abs_coord: f32,
    /// Largest batch.
    pub max_batch_size: u32,
    /// Actor streams held at most (`replay.max_streams`; the table also caps them at
    /// `capacity / OBS_WINDOW`, see `streams.rs`).
    pub max_streams: u32,
    /// Silence before a stream may give its place to a new id, in milliseconds.
    pub stream_idle_ms: u64,
}

impl TableConfig {
    /// Derived from the full config (β annealing uses `rainbow.episodes × env.episode_steps`
    /// unless `replay.beta_anneal_inserts` is set).
    pub fn from_config(cfg: &Config) -> Self {
        let r = &cfg.replay;
        TableConfig {
            capacity: r.capacity,
            max_points: cfg.cloud.max_points,
            prioritized: r.prioritized,
            priority_exponent: r.priority_exponent,
            is_beta_start: r.is_beta_start,
            is_beta_end: r.is_beta_end,
            beta_anneal_inserts: if r.beta_anneal_inserts > 0 {
                r.beta_anneal_inserts
            } else {
                (cfg.rainbow.episodes * cfg.env.episode_steps as u64).max(1)
            },
            default_priority: r.default_priority,
            max_priority: r.max_priority,
            max_abs_coord: r.max_abs_coord,
            max_batch_size: r.max_batch_size,
            max_streams: r.max_streams,
            stream_idle_ms: (r.stream_idle_s * 1000.0) as u64,
        }
    }
}

/// Why a sample could not be drawn.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SampleError {
    /// The table is empty.
    #[error("table is empty")]
    Empty,
    /// Batch size 0 or above `replay.max_batch_size`.
    #[error("batch size {0} not in 1..={1}")]
    BatchSize(usize, u32),
}

/// A stored transition (observations by slot in the `ObsStore`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Item {
    /// Insert number (the slot is `generation % capacity`).
    pub generation: u64,
    /// Observation slot of s_t.
    pub obs: u32,
    /// Observation slot of s_{t+n}.
    pub next_obs: u32,
    /// Action index.
    pub action: u32,
    /// The episode ended within the n steps.
    pub done: bool,
    /// n-step discounted return.
    pub n_step_return: f32,
    /// Bootstrap discount.
    pub discount: f32,
    /// Policy version that chose the action.
    pub policy_version: u64,
    /// The actor.
    pub actor_id: u32,
    /// Raw priority (before α).
    pub priority: f64,
}

/// What a snapshot keeps of a [`Table`] ([`Table::to_parts`]): the observation store's points and
/// real-point counts by slot, the items by slot, the counters, the newest known policy version,
/// the item count and each stream's (actor, incarnation, next seq).
#[derive(Debug)]
pub struct TableParts<'a> {
    /// f16 points, `slots × max_points × 3`.
    pub points: &'a [f16],
    /// Real points of each observation slot.
    pub obs_num_points: &'a [u32],
    /// Items by table slot.
    pub items: &'a [Option<Item>],
    /// Counters.
    pub counters: TableCounters,
    /// Newest known policy version.
    pub known_version: u64,
    /// Items held.
    pub size: u64,
    /// (actor, incarnation, next seq) of every stream.
    pub streams: Vec<(u32, u64, u64)>,
}

/// [`TableParts`] owned, as a snapshot is read back ([`Table::from_parts`]).
#[derive(Debug)]
pub struct OwnedTableParts {
    /// f16 points, `slots × max_points × 3`.
    pub points: Vec<f16>,
    /// Real points of each observation slot.
    pub obs_num_points: Vec<u32>,
    /// Items by table slot.
    pub items: Vec<Option<Item>>,
    /// Counters.
    pub counters: TableCounters,
    /// Newest known policy version.
    pub known_version: u64,
    /// Items held.
    pub size: u64,
    /// (actor, incarnation, next seq) of every stream.
    pub streams: Vec<(u32, u64, u64)>,
}

/// The replay table. Not thread-safe by itself: the server owns it on one thread.
#[derive(Debug, Clone)]
pub struct Table {
    pub(crate) cfg: TableConfig,
    pub(crate) items: Vec<Option<Item>>,
    pub(crate) tree: SumTree,
    pub(crate) obs: ObsStore,
    pub(crate) streams: Streams,
    pub(crate) size: u64,
    pub(crate) counters: TableCounters,
    pub(crate) known_version: u64,
    pub(crate) sum_generation: u128,
    pub(crate) sum_version: u128,
}

impl Table {
    /// An empty table.
    pub fn new(cfg: TableConfig) -> Self {
        let cap = cfg.capacity as usize;
        Table {
            items: vec![None; cap],
            tree: SumTree::new(cap),
            obs: ObsStore::new(cfg.max_points),
            streams: Streams::new(Self::stream_limit(&cfg), cfg.stream_idle_ms),
            size: 0,
            counters: TableCounters { rejected: vec![0; RejectReason::ALL.len()], ..Default::default() },
            known_version: 0,
            sum_generation: 0,
            sum_version: 0,
            cfg,
        }
    }

    /// Actor streams held at most: `replay.max_streams`, and no more than `capacity /
    /// OBS_WINDOW` (at least 1), so that the observations the streams' windows pin never
    /// outnumber the items the capacity allows.
    pub fn stream_limit(cfg: &TableConfig) -> usize {
        (cfg.max_streams as u64).min((cfg.capacity / wire::OBS_WINDOW).max(1)) as usize
    }
    /// Actor streams held now.
    pub fn streams(&self) -> usize {
        self.streams.len()
    }

    /// The config.
    pub fn config(&self) -> &TableConfig {
        &self.cfg
    }
    /// Items held.
    pub fn len(&self) -> u64 {
        self.size
    }
    /// Whether the table is empty.
    pub fn is_empty(&self) -> bool {
        self.size == 0
    }
    /// Counters.
    pub fn counters(&self) -> &TableCounters {
        &self.counters
    }
    /// Observations held (deduplicated).
    pub fn observations(&self) -> usize {
        self.obs.live()
    }
    /// Bytes held by point storage (allocated slots, f16).
    pub fn point_bytes(&self) -> usize {
        self.obs.points.len() * 2
    }
    /// Newest policy version known to exist.
    pub fn known_version(&self) -> u64 {
        self.known_version
    }
    /// Raises the newest known policy version (from the learner's weights or requests).
    pub fn set_known_version(&mut self, v: u64) {
        self.known_version = self.known_version.max(v);
    }
    /// How far each actor stream has been received.
    pub fn acks(&self) -> Vec<wire::Ack> {
        self.streams.acks()
    }

    /// Total rejected.
    pub fn rejected_total(&self) -> u64 {
        self.counters.rejected.iter().sum()
    }

    /// β after `inserts` inserts.
    pub fn beta(&self) -> f64 {
        let c = &self.cfg;
        let f = (self.counters.inserts as f64 / c.beta_anneal_inserts as f64).min(1.0);
        c.is_beta_start + (c.is_beta_end - c.is_beta_start) * f
    }

    fn leaf(&self, priority: f64) -> f64 {
        priority.max(1e-8).powf(self.cfg.priority_exponent)
    }

    fn reject(&mut self, actor: Option<u32>, r: RejectReason) -> RejectReason {
        self.counters.rejected[r.index()] += 1;
        if let Some(a) = actor {
            self.counters.actors.entry(a).or_default().rejected += 1;
        }
        r
    }

    /// Validates and stores one transition message; `now_ms` stamps the actor's last-seen time.
    pub fn insert_message(&mut self, msg: &[u8], now_ms: u64) -> Result<ItemKey, RejectReason> {
        self.insert_decoded(wire::decode_transition(msg), now_ms)
    }

    /// [`Table::insert_message`] of a message the caller has decoded (once).
    pub fn insert_decoded(
        &mut self,
        decoded: Result<(TransitionHeader, Vec<ObsView<'_>>), WireError>,
        now_ms: u64,
    ) -> Result<ItemKey, RejectReason> {
        let (h, obs) = match decoded {
            Ok(x) => x,
            Err(WireError::Version { .. }) => return Err(self.reject(None, RejectReason::WireVersion)),
            Err(_) => return Err(self.reject(None, RejectReason::Malformed)),
        };
        let actor = h.actor_id;
        // A new id needs room among the bounded streams (refused before it gets any counters).
        let expire = match self.streams.room_for(actor, now_ms) {
            Ok(e) => e,
            Err(r) => return Err(self.reject(None, r)),
        };
        if let Some(old) = expire {
            self.counters.actors.remove(&old);
            self.counters.counts.streams_expired += 1;
        }
        // Stream bookkeeping first: every decodable message consumes its number.
        let counters = self.counters.actors.entry(actor).or_default();
        counters.last_seen_ms = now_ms;
        if let Err(r) = self.streams.admit(&h, counters, &mut self.obs, expire, now_ms) {
            return Err(self.reject(Some(actor), r));
        }
        if h.max_points as usize != self.cfg.max_points {
            return Err(self.reject(Some(actor), RejectReason::Shape));
        }
        // Observations: stored when valid, even if the transition itself is rejected below.
        if let Some(r) = self.streams.store(actor, &obs, &mut self.obs, self.cfg.max_abs_coord) {
            return Err(self.reject(Some(actor), r));
        }
        let finite = h.n_step_return.is_finite() && h.discount.is_finite() && h.priority.is_finite();
        let reason = if !finite {
            Some(RejectReason::NonFinite)
        } else if h.action as usize >= common::action::Action::COUNT {
            Some(RejectReason::ActionRange)
        } else if !(0.0..=1.0).contains(&h.discount) {
            Some(RejectReason::DiscountRange)
        } else if h.done > 1 {
            Some(RejectReason::BadFlag)
        } else if h.policy_version > self.known_version {
            Some(RejectReason::UnknownPolicyVersion)
        } else {
            None
        };
        if let Some(r) = reason {
            return Err(self.reject(Some(actor), r));
        }
        let (Some(o), Some(no)) = (self.streams.slot(actor, h.obs_seq), self.streams.slot(actor, h.next_obs_seq))
        else {
            return Err(self.reject(Some(actor), RejectReason::UnknownObservation));
        };
        // The server assigns the entry priority: the running maximum (PER). A sender may ask for
        // less, never for more (a sent priority would otherwise raise the maximum for everyone).
        let ceiling = self.insert_priority();
        let priority = if h.priority < 0.0 {
            ceiling
        } else if h.priority as f64 > ceiling {
            self.counters.counts.priorities_clamped += 1;
            ceiling
        } else {
            h.priority as f64
        };
        self.obs.incref(o);
        self.obs.incref(no);
        let item = Item {
            generation: self.counters.inserts,
            obs: o,
            next_obs: no,
            action: h.action,
            done: h.done == 1,
            n_step_return: h.n_step_return,
            discount: h.discount,
            policy_version: h.policy_version,
            actor_id: actor,
            priority,
        };
        let a = self.counters.actors.get_mut(&actor).expect("actor");
        a.inserts += 1;
        a.policy_version = h.policy_version;
        Ok(self.put(item))
    }

    /// What a snapshot stores of the table, borrowed.
    pub fn to_parts(&self) -> TableParts<'_> {
        TableParts {
            points: &self.obs.points,
            obs_num_points: &self.obs.num_points,
            items: &self.items,
            counters: self.counters.clone(),
            known_version: self.known_version,
            size: self.size,
            streams: self.streams.positions(),
        }
    }

    /// A table rebuilt from a snapshot's parts: items re-inserted in generation order (so the
    /// sum-tree, the sums and the observations' reference counts are rebuilt exactly), then the
    /// counters, the known version and the streams' positions restored. An item that refers to a
    /// missing observation, sits in the wrong slot or has an invalid priority is an error naming
    /// the slot.
    pub fn from_parts(cfg: TableConfig, parts: OwnedTableParts) -> Result<Table, String> {
        let n = cfg.max_points;
        let slots = parts.obs_num_points.len();
        if parts.points.len() != slots * n * 3 || parts.items.len() != cfg.capacity as usize {
            return Err(format!(
                "{} points for {slots} observations of {n}, {} item slots for capacity {}",
                parts.points.len(),
                parts.items.len(),
                cfg.capacity
            ));
        }
        let cap = cfg.capacity;
        let mut t = Table::new(cfg);
        t.obs.points = parts.points;
        t.obs.num_points = parts.obs_num_points;
        t.obs.refs = vec![0; slots];
        let mut items: Vec<(usize, Item)> =
            parts.items.into_iter().enumerate().filter_map(|(i, it)| Some((i, it?))).collect();
        items.sort_by_key(|(_, it)| it.generation);
        for (i, it) in items {
            if it.obs as usize >= slots || it.next_obs as usize >= slots || (it.generation % cap) as usize != i {
                return Err(format!("item in slot {i} references missing data"));
            }
            if !it.priority.is_finite() || it.priority < 0.0 {
                return Err(format!("item in slot {i} has priority {}", it.priority));
            }
            // A snapshot of an older build may hold priorities above today's ceiling.
            let it = Item { priority: it.priority.min(t.cfg.max_priority), ..it };
            t.obs.refs[it.obs as usize] += 1;
            t.obs.refs[it.next_obs as usize] += 1;
            t.put(it);
        }
        // `put` counted evictions of nothing and inserts as generations: restore the true counters.
        t.obs.free = (0..slots as u32).rev().filter(|&s| t.obs.refs[s as usize] == 0).collect();
        if t.size != parts.size {
            return Err(format!("{} items present, the state says {}", t.size, parts.size));
        }
        t.counters = parts.counters;
        t.counters.max_priority = t.counters.max_priority.min(t.cfg.max_priority);
        // Reasons added since the snapshot was written start at 0.
        t.counters.rejected.resize(RejectReason::ALL.len(), 0);
        t.known_version = parts.known_version;
        t.streams = Streams::from_positions(
            &parts.streams,
            Self::stream_limit(&t.cfg),
            t.cfg.stream_idle_ms,
            crate::state::now_ms(),
        );
        Ok(t)
    }

    /// Fills the table with `count` synthetic items cycling over `distinct` observations (for
    /// benchmarks of sampling at large sizes without gigabytes of distinct clouds).
    #[doc(hidden)]
    pub fn fill_synthetic(&mut self, count: u64, distinct: usize, rng: &mut impl Rng) {
        let n = self.cfg.max_points;
        let mut slots = Vec::new();
        for d in 0..distinct {
            let coords: Vec<f32> = (0..n * 3).map(|i| (i % 31) as f32 * 0.25 + d as f32 * 0.001).collect();
            slots.push(self.obs.alloc(n as u32, &coords));
        }
        for _ in 0..count {
            let g = self.counters.inserts;
            let (o, no) = (slots[g as usize % distinct], slots[(g as usize + 3) % distinct]);
            self.obs.incref(o);
            self.obs.incref(no);
            let priority = rng.random::<f64>() * 2.0 + 0.01;
            self.put(Item {
                generation: g,
                obs: o,
                next_obs: no,
                action: (g % 6) as u32,
                done: false,
                n_step_return: 1.0,
                discount: 0.97,
                policy_version: 0,
                actor_id: 0,
                priority,
            });
        }
        for s in slots {
            self.obs.decref(s);
        }
    }

    /// Stores an item in the next FIFO slot, evicting the oldest.
    pub(crate) fn put(&mut self, item: Item) -> ItemKey {
        let slot = (item.generation % self.cfg.capacity) as usize;
        if let Some(old) = self.items[slot].take() {
            self.obs.decref(old.obs);
            self.obs.decref(old.next_obs);
            self.size -= 1;
            self.counters.evicted += 1;
            self.sum_generation -= old.generation as u128;
            self.sum_version -= old.policy_version as u128;
        }
        let leaf = self.leaf(item.priority);
        self.tree.set(slot, Some(leaf));
        self.sum_generation += item.generation as u128;
        self.sum_version += item.policy_version as u128;
        self.items[slot] = Some(item);
        self.size += 1;
        self.counters.inserts = item.generation + 1;
        ItemKey { generation: item.generation, slot: slot as u32, _pad: 0 }
    }

    /// Draws `batch_size` items (with replacement): proportional to priority^α, or uniform.
    pub fn sample(&mut self, batch_size: usize, rng: &mut impl Rng) -> Result<Batch, SampleError> {
        let mut b = Batch::default();
        self.sample_into(&mut b, batch_size, rng)?;
        Ok(b)
    }

    /// [`Table::sample`] into `b`, reusing its buffers: the server draws every batch into the same
    /// one, so its observation arrays (megabytes at batch 512) are allocated and faulted in once,
    /// and every slot of them is overwritten (padding included), never cleared.
    pub fn sample_into(&mut self, b: &mut Batch, batch_size: usize, rng: &mut impl Rng) -> Result<(), SampleError> {
        let mut slots = Vec::new();
        self.sample_slots_into(b, &mut slots, batch_size, rng)?;
        let n3 = self.cfg.max_points * 3;
        b.obs.resize(batch_size * n3, 0.0);
        b.next_obs.resize(batch_size * n3, 0.0);
        for (i, &(o, no)) in slots.iter().enumerate() {
            self.obs.write_f32(o, &mut b.obs[i * n3..(i + 1) * n3]);
            self.obs.write_f32(no, &mut b.next_obs[i * n3..(i + 1) * n3]);
        }
        Ok(())
    }

    /// [`Table::sample_into`] without the clouds: `b`'s `obs` and `next_obs` are left empty and
    /// `slots` gets each item's (observation, next observation) store slots instead, whose f16
    /// bytes [`Table::cloud_f16`] gives — what the server copies straight into a response.
    pub fn sample_slots_into(
        &mut self,
        b: &mut Batch,
        slots: &mut Vec<(u32, u32)>,
        batch_size: usize,
        rng: &mut impl Rng,
    ) -> Result<(), SampleError> {
        if batch_size == 0 || batch_size > self.cfg.max_batch_size as usize {
            return Err(SampleError::BatchSize(batch_size, self.cfg.max_batch_size));
        }
        if self.size == 0 {
            return Err(SampleError::Empty);
        }
        let n = self.cfg.max_points;
        let beta = self.beta();
        let size = self.size as f64;
        let total = self.tree.total();
        b.max_points = n;
        b.beta = beta as f32;
        b.table_size = self.size;
        b.obs.clear();
        b.next_obs.clear();
        slots.clear();
        for v in [&mut b.is_weights, &mut b.probabilities, &mut b.returns, &mut b.discounts] {
            v.clear();
        }
        for v in [&mut b.actions, &mut b.actor_ids, &mut b.obs_num_points, &mut b.next_num_points] {
            v.clear();
        }
        b.keys.clear();
        b.dones.clear();
        b.policy_versions.clear();
        let max_w = if self.cfg.prioritized { (size * self.tree.min() / total).powf(-beta) } else { 1.0 };
        // The slots first (the draws in the same order as one at a time), the descents side by side.
        let mut drawn = Vec::with_capacity(batch_size);
        if self.cfg.prioritized {
            let mut masses: Vec<f64> = (0..batch_size).map(|_| rng.random::<f64>() * total).collect();
            self.tree.find_many(&mut masses, &mut drawn);
        } else {
            drawn.extend((0..batch_size).map(|_| rng.random_range(0..self.size as usize)));
        }
        for slot in drawn {
            let p = if self.cfg.prioritized { self.tree.get(slot) / total } else { 1.0 / size };
            let it = self.items[slot].expect("sampled slot is occupied");
            let w = if self.cfg.prioritized { (size * p).powf(-beta) / max_w } else { 1.0 };
            b.keys.push(ItemKey { generation: it.generation, slot: slot as u32, _pad: 0 });
            b.is_weights.push(w as f32);
            b.probabilities.push(p as f32);
            b.actions.push(it.action);
            b.returns.push(it.n_step_return);
            b.discounts.push(it.discount);
            b.dones.push(it.done);
            b.policy_versions.push(it.policy_version);
            b.actor_ids.push(it.actor_id);
            b.obs_num_points.push(self.obs.num_points[it.obs as usize]);
            b.next_num_points.push(self.obs.num_points[it.next_obs as usize]);
            slots.push((it.obs, it.next_obs));
        }
        self.counters.sampled += batch_size as u64;
        self.counters.batches += 1;
        Ok(())
    }

    /// Store slot `slot`'s cloud (every point slot) as little-endian f16 bytes, as
    /// [`Table::sample_slots_into`] names them.
    pub fn cloud_f16(&self, slot: u32) -> &[u8] {
        self.obs.f16_bytes(slot)
    }

    /// Applies priority updates; returns (applied, dropped as stale, invalid). A priority above
    /// `replay.max_priority` is applied at that ceiling (counted in `updates_clamped`).
    pub fn update_priorities(&mut self, updates: &[PriorityUpdate]) -> (u64, u64, u64) {
        let (mut applied, mut dropped, mut invalid) = (0, 0, 0);
        let ceiling = self.cfg.max_priority;
        for u in updates {
            let slot = u.key.slot as usize;
            if slot >= self.items.len() || !u.priority.is_finite() || u.priority < 0.0 {
                invalid += 1;
                continue;
            }
            match &mut self.items[slot] {
                Some(it) if it.generation == u.key.generation => {
                    if u.priority > ceiling {
                        self.counters.counts.updates_clamped += 1;
                    }
                    let p = u.priority.min(ceiling);
                    it.priority = p;
                    self.counters.max_priority = self.counters.max_priority.max(p);
                    let leaf = self.leaf(p);
                    self.tree.set(slot, Some(leaf));
                    applied += 1;
                }
                _ => dropped += 1,
            }
        }
        self.counters.counts.updates_applied += applied;
        self.counters.counts.updates_dropped += dropped;
        self.counters.counts.updates_invalid += invalid;
        (applied, dropped, invalid)
    }

    /// The raw priority a transition sent without one enters at: the running maximum of every
    /// priority set so far, starting from `replay.default_priority` (PER, Schaul et al. 2016,
    /// Alg. 1: p_t = max_{i<t} p_i; Rainbow and the paper's authors insert the same way).
    pub fn insert_priority(&self) -> f64 {
        self.cfg.default_priority.max(self.counters.max_priority)
    }

    /// Raw priority of a key's item, if it is still stored.
    pub fn priority(&self, key: ItemKey) -> Option<f64> {
        self.items.get(key.slot as usize)?.filter(|it| it.generation == key.generation).map(|it| it.priority)
    }

    /// Sum, min and max of the priorities after α (0s when empty).
    pub fn priority_stats(&self) -> (f64, f64, f64) {
        if self.size == 0 {
            return (0.0, 0.0, 0.0);
        }
        (self.tree.total(), self.tree.min(), self.tree.max())
    }

    /// Mean item age in inserts (newest item: 0).
    pub fn mean_age(&self) -> f64 {
        if self.size == 0 {
            return 0.0;
        }
        (self.counters.inserts - 1) as f64 - (self.sum_generation as f64 / self.size as f64)
    }

    /// Known policy version minus the mean policy version of stored items.
    pub fn mean_version_lag(&self) -> f64 {
        if self.size == 0 {
            return 0.0;
        }
        self.known_version as f64 - self.sum_version as f64 / self.size as f64
    }
}
