//! Point-cloud operations shared by the simulator and the learner (voxel filter, agent frame, padding).
//!
//! Everything here works on plain arrays (`[f32; 3]` points, `u8` labels) so that the simulator, the
//! replay server and the learner agree on the same operations without sharing a geometry library.
//! Lengths are in cells (paper §3).
//!
//! - [`VoxelCloud`]: an incrementally voxel-filtered, labelled cloud (paper §3.1: each new scan is
//!   concatenated with the cloud so far and a voxel filter removes duplicates). One point per voxel
//!   and label; the leaf size may differ per label (the authors' code used 0.86 cells for background
//!   and 0.24 for targets). [`voxel_filter`] is the same filter applied to a batch.
//! - [`AgentFrame`]: the rigid transform into the agent's frame (paper §4: the network sees the
//!   cloud translated and rotated so that the agent is at the origin facing +x).
//! - [`fill_observation`]: caps the cloud at `n` points and zero-pads it to exactly `n`.
//!
//! ```
//! use common::cloud::{VoxelCloud, LABEL_TARGET, LABEL_BACKGROUND, AgentFrame};
//! let mut cloud = VoxelCloud::new(0.5, 0.25);
//! cloud.insert([0.1, 0.1, 0.1], LABEL_BACKGROUND);
//! cloud.insert([0.2, 0.2, 0.2], LABEL_BACKGROUND); // same 0.5-voxel: filtered out
//! cloud.insert([0.2, 0.2, 0.2], LABEL_TARGET);     // other label: its own grid
//! assert_eq!(cloud.len(), 2);
//! let f = AgentFrame::from_quarter_turns([1.0, 2.0, 1.0], 1); // at (1,2,1) facing +y
//! assert_eq!(f.to_agent([1.0, 3.0, 1.0]), [1.0, 0.0, 0.0]);   // one cell ahead
//! ```

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use crate::config::PointOrder;

/// Ground-truth label of a background point (walls, floor).
pub const LABEL_BACKGROUND: u8 = 0;
/// Ground-truth label of a target point.
pub const LABEL_TARGET: u8 = 1;
/// Number of labels (background, target).
pub const NUM_LABELS: usize = 2;

/// A hasher for the packed `u64` voxel keys: one multiply-xorshift round (SplitMix64 finaliser).
/// std's SipHash is several times slower and its DoS resistance is useless here.
#[derive(Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
    fn write_u64(&mut self, k: u64) {
        let mut z = k.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        self.0 = z ^ (z >> 31);
    }
}

/// A `HashMap` keyed by packed voxel keys.
pub type KeyMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;

const AXIS_BITS: u32 = 21;
const AXIS_OFFSET: i64 = 1 << (AXIS_BITS - 1);
const AXIS_MASK: u64 = (1 << AXIS_BITS) - 1;

/// The voxel index of `p` for leaf size `leaf` (`floor(p / leaf)` per axis).
#[inline]
pub fn voxel_index(p: [f32; 3], leaf: f32) -> [i32; 3] {
    let inv = 1.0 / leaf;
    [(p[0] * inv).floor() as i32, (p[1] * inv).floor() as i32, (p[2] * inv).floor() as i32]
}

/// Packs a label and a voxel index into one key (21 bits per axis, so ±2^20 voxels per axis).
#[inline]
pub fn pack_key(label: u8, idx: [i32; 3]) -> u64 {
    let a = |i: i32| ((i as i64 + AXIS_OFFSET) as u64) & AXIS_MASK;
    ((label as u64) << (3 * AXIS_BITS)) | (a(idx[0]) << (2 * AXIS_BITS)) | (a(idx[1]) << AXIS_BITS) | a(idx[2])
}

/// The key of the voxel holding `p` in the grid of `label`, whose leaf size is `leaf`.
#[inline]
pub fn voxel_key(p: [f32; 3], label: u8, leaf: f32) -> u64 {
    pack_key(label, voxel_index(p, leaf))
}

/// Squared distance of `p` to the centre of its voxel.
#[inline]
fn centre_dist2(p: [f32; 3], leaf: f32) -> f32 {
    let mut d = 0.0;
    for v in p {
        let c = ((v / leaf).floor() + 0.5) * leaf;
        d += (v - c) * (v - c);
    }
    d
}

/// Whether candidate `a` should represent its voxel rather than the current `b`: nearer the voxel
/// centre wins; exact ties go to the lexicographically smaller coordinate bits, so the result does
/// not depend on insertion order at all.
#[inline]
fn better(a: [f32; 3], b: [f32; 3], leaf: f32) -> bool {
    let (da, db) = (centre_dist2(a, leaf), centre_dist2(b, leaf));
    if da != db {
        return da < db;
    }
    let bits = |p: [f32; 3]| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()];
    bits(a) < bits(b)
}

/// A labelled point cloud under a voxel filter: at most one point per voxel of its label's grid.
///
/// Each voxel is represented by the point nearest its centre seen so far (ties broken by the
/// coordinates' bits). Unlike PCL's centroid filter, this keeps measured points, makes the filter
/// idempotent and independent of the order points arrive in, and lets the cloud grow incrementally
/// in O(new points). Points keep the order in which their voxel was first filled, so two runs that
/// insert the same points in the same order produce the same arrays bit for bit.
#[derive(Debug, Clone)]
pub struct VoxelCloud {
    leaf: [f32; NUM_LABELS],
    index: KeyMap<u32>,
    points: Vec<[f32; 3]>,
    labels: Vec<u8>,
    counts: [usize; NUM_LABELS],
}

impl VoxelCloud {
    /// An empty cloud with leaf sizes (in cells) for background and target points.
    pub fn new(leaf_background: f32, leaf_target: f32) -> Self {
        assert!(leaf_background > 0.0 && leaf_target > 0.0, "voxel leaf sizes must be > 0");
        VoxelCloud {
            leaf: [leaf_background, leaf_target],
            index: KeyMap::default(),
            points: Vec::new(),
            labels: Vec::new(),
            counts: [0; NUM_LABELS],
        }
    }

    /// The leaf size used for `label`.
    #[inline]
    pub fn leaf(&self, label: u8) -> f32 {
        self.leaf[label as usize]
    }

    /// Inserts one point; returns true when it filled a new voxel.
    #[inline]
    pub fn insert(&mut self, p: [f32; 3], label: u8) -> bool {
        let leaf = self.leaf[label as usize];
        let key = voxel_key(p, label, leaf);
        self.insert_keyed(key, p, label, leaf)
    }

    #[inline]
    fn insert_keyed(&mut self, key: u64, p: [f32; 3], label: u8, leaf: f32) -> bool {
        match self.index.entry(key) {
            std::collections::hash_map::Entry::Occupied(e) => {
                let i = *e.get() as usize;
                if better(p, self.points[i], leaf) {
                    self.points[i] = p;
                }
                false
            }
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(self.points.len() as u32);
                self.points.push(p);
                self.labels.push(label);
                self.counts[label as usize] += 1;
                true
            }
        }
    }

    /// Inserts a batch (a new scan); returns how many new voxels it filled. Consecutive points in
    /// the same voxel (neighbouring rays) skip the hash look-up.
    pub fn extend(&mut self, points: &[[f32; 3]], labels: &[u8]) -> usize {
        assert_eq!(points.len(), labels.len(), "one label per point");
        let mut added = 0;
        let mut last_key = u64::MAX;
        let mut last_slot = 0usize;
        for (&p, &label) in points.iter().zip(labels) {
            let leaf = self.leaf[label as usize];
            let key = voxel_key(p, label, leaf);
            if key == last_key {
                if better(p, self.points[last_slot], leaf) {
                    self.points[last_slot] = p;
                }
                continue;
            }
            if self.insert_keyed(key, p, label, leaf) {
                added += 1;
            }
            last_key = key;
            last_slot = self.index[&key] as usize;
        }
        added
    }

    /// Number of points (filled voxels).
    #[inline]
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the cloud has no points.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points, in the order their voxels were first filled.
    #[inline]
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The ground-truth label of each point.
    #[inline]
    pub fn labels(&self) -> &[u8] {
        &self.labels
    }

    /// Number of points with `label`.
    #[inline]
    pub fn count(&self, label: u8) -> usize {
        self.counts[label as usize]
    }

    /// The voxel key of point `i`.
    #[inline]
    pub fn key_of(&self, i: usize) -> u64 {
        let l = self.labels[i];
        voxel_key(self.points[i], l, self.leaf[l as usize])
    }

    /// Removes every point, keeping the allocations.
    pub fn clear(&mut self) {
        self.index.clear();
        self.points.clear();
        self.labels.clear();
        self.counts = [0; NUM_LABELS];
    }
}

/// The voxel filter on a batch: at most one point per voxel of each label's grid (`leaves[label]`),
/// the representative being the point nearest the voxel centre. Output order is the order in which
/// voxels were first filled; as a set the output does not depend on the input order.
pub fn voxel_filter(points: &[[f32; 3]], labels: &[u8], leaves: [f32; NUM_LABELS]) -> (Vec<[f32; 3]>, Vec<u8>) {
    let mut c = VoxelCloud::new(leaves[0], leaves[1]);
    c.extend(points, labels);
    (c.points, c.labels)
}

/// The rigid transform between the world and the agent's frame: origin at the sensor, +x the
/// viewing direction, +z up (the sensor stays horizontal, paper §3.1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentFrame {
    /// The sensor's position in the world.
    pub origin: [f32; 3],
    /// cos(yaw).
    pub cos: f32,
    /// sin(yaw).
    pub sin: f32,
}

impl AgentFrame {
    /// A frame at `origin` with yaw `quarter_turns · 90°` counter-clockwise from +x; exact (cos and
    /// sin are exactly 0 or ±1), so transforms of grid-aligned poses introduce no rounding in x/y
    /// beyond the subtraction.
    pub fn from_quarter_turns(origin: [f32; 3], quarter_turns: i32) -> Self {
        let (cos, sin) = match quarter_turns.rem_euclid(4) {
            0 => (1.0, 0.0),
            1 => (0.0, 1.0),
            2 => (-1.0, 0.0),
            _ => (0.0, -1.0),
        };
        AgentFrame { origin, cos, sin }
    }

    /// A frame with an arbitrary yaw in radians.
    pub fn from_yaw(origin: [f32; 3], yaw: f32) -> Self {
        AgentFrame { origin, cos: yaw.cos(), sin: yaw.sin() }
    }

    /// World point → agent frame: `Rᵀ(p − origin)`.
    #[inline]
    pub fn to_agent(&self, p: [f32; 3]) -> [f32; 3] {
        let (dx, dy, dz) = (p[0] - self.origin[0], p[1] - self.origin[1], p[2] - self.origin[2]);
        [self.cos * dx + self.sin * dy, -self.sin * dx + self.cos * dy, dz]
    }

    /// Agent-frame point → world: `R q + origin`.
    #[inline]
    pub fn to_world(&self, q: [f32; 3]) -> [f32; 3] {
        [
            self.cos * q[0] - self.sin * q[1] + self.origin[0],
            self.sin * q[0] + self.cos * q[1] + self.origin[1],
            q[2] + self.origin[2],
        ]
    }
}

/// Writes the cloud in the agent's frame into `out_points` (`n × 3`, row-major) and the labels into
/// `out_labels` (`n` = its length), zero-padding past the real points; returns the number of real points
/// (`min(len, n)`). When the cloud holds more than `n` points, `select` chooses which: `None` keeps
/// the `n` nearest the agent, `Some(indices)` takes those indices. `order` decides the order of
/// the real points (nearest-first sorts by distance from the frame's origin, ties by index).
pub fn fill_observation(
    frame: &AgentFrame,
    points: &[[f32; 3]],
    labels: &[u8],
    select: Option<&[u32]>,
    order: PointOrder,
    out_points: &mut [f32],
    out_labels: &mut [u8],
) -> usize {
    assert_eq!(points.len(), labels.len(), "one label per point");
    let n = out_labels.len();
    assert_eq!(out_points.len(), n * 3, "out_points must hold 3 values per label slot");
    let idx: Vec<u32> = if points.len() <= n {
        (0..points.len() as u32).collect()
    } else if let Some(idx) = select {
        idx[..idx.len().min(n)].to_vec()
    } else {
        nearest_indices(frame.origin, points, n)
    };
    let agent: Vec<[f32; 3]> = idx.iter().map(|&i| frame.to_agent(points[i as usize])).collect();
    let mut slots: Vec<usize> = (0..idx.len()).collect();
    if order == PointOrder::NearestFirst {
        let d2 = |q: &[f32; 3]| q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
        slots.sort_by(|&a, &b| d2(&agent[a]).total_cmp(&d2(&agent[b])).then(idx[a].cmp(&idx[b])));
    }
    for (slot, &k) in slots.iter().enumerate() {
        out_points[slot * 3..slot * 3 + 3].copy_from_slice(&agent[k]);
        out_labels[slot] = labels[idx[k] as usize];
    }
    let real = slots.len();
    out_points[real * 3..].fill(0.0);
    out_labels[real..].fill(0);
    real
}

/// The indices of the `n` points nearest `origin` (ties by index), in increasing index order.
pub fn nearest_indices(origin: [f32; 3], points: &[[f32; 3]], n: usize) -> Vec<u32> {
    let d2 = |p: &[f32; 3]| {
        let (a, b, c) = (p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]);
        a * a + b * b + c * c
    };
    let mut idx: Vec<u32> = (0..points.len() as u32).collect();
    if n < idx.len() {
        idx.select_nth_unstable_by(n, |&a, &b| {
            d2(&points[a as usize]).total_cmp(&d2(&points[b as usize])).then(a.cmp(&b))
        });
        idx.truncate(n);
    }
    idx.sort_unstable();
    idx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_packs_negative_indices_distinctly() {
        let a = pack_key(0, [-1, 0, 0]);
        let b = pack_key(0, [1, 0, 0]);
        let c = pack_key(1, [-1, 0, 0]);
        assert!(a != b && a != c && b != c);
    }

    #[test]
    fn observation_order_is_nearest_first_or_insertion() {
        let frame = AgentFrame::from_quarter_turns([0.0, 0.0, 0.0], 0);
        let pts = [[3.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let labels = [0, 1, 0, 1];
        let (mut out, mut lab) = (vec![9.0; 5 * 3], vec![9u8; 5]);
        let k = fill_observation(&frame, &pts, &labels, None, PointOrder::NearestFirst, &mut out, &mut lab);
        assert_eq!(k, 4);
        // Distances 3, 1, 2, 1: the two at 1 by insertion, then 2, then 3; padding zeroed.
        assert_eq!(&out[..12], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 3.0, 0.0, 0.0]);
        assert_eq!(lab, vec![1, 1, 0, 0, 0]);
        assert_eq!(&out[12..], &[0.0; 3]);
        let k = fill_observation(&frame, &pts, &labels, None, PointOrder::Insertion, &mut out, &mut lab);
        assert_eq!(k, 4);
        assert_eq!(&out[..3], &[3.0, 0.0, 0.0]);
        assert_eq!(lab, vec![0, 1, 0, 1, 0]);
        // Over the cap: the nearest 2, still nearest first.
        let (mut out2, mut lab2) = (vec![0.0; 6], vec![0u8; 2]);
        fill_observation(&frame, &pts, &labels, None, PointOrder::NearestFirst, &mut out2, &mut lab2);
        assert_eq!(out2, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn nearest_keeps_closest() {
        let pts = [[5.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        assert_eq!(nearest_indices([0.0; 3], &pts, 2), vec![1, 3]);
    }
}
