//! The observation store: the point clouds transitions refer to, each stored once as f16 in a
//! reference-counted slot (a transition holds its observation and its next one; a stream's window
//! holds the observations it may still reference), and the coordinate check a new one passes.

use half::f16;

use super::RejectReason;

/// Point-cloud storage shared by transitions: f16 points, reference counted.
#[derive(Debug, Clone)]
pub(crate) struct ObsStore {
    pub(crate) n: usize,
    pub(crate) points: Vec<f16>,
    pub(crate) num_points: Vec<u32>,
    pub(crate) refs: Vec<u32>,
    pub(crate) free: Vec<u32>,
}

impl ObsStore {
    pub(crate) fn new(n: usize) -> Self {
        ObsStore { n, points: Vec::new(), num_points: Vec::new(), refs: Vec::new(), free: Vec::new() }
    }
    /// Stores a cloud of `num_points` real points whose coordinates are `coords` (x, y, z per
    /// point; `num_points * 3` values) in a free slot, with one reference.
    pub(crate) fn alloc(&mut self, num_points: u32, coords: &[f32]) -> u32 {
        let slot = match self.free.pop() {
            Some(s) => s,
            None => {
                self.points.resize(self.points.len() + self.n * 3, f16::ZERO);
                self.num_points.push(0);
                self.refs.push(0);
                (self.refs.len() - 1) as u32
            }
        };
        let s = slot as usize;
        let dst = &mut self.points[s * self.n * 3..(s + 1) * self.n * 3];
        let k = num_points as usize * 3;
        common::f16::from_f32(&coords[..k], &mut dst[..k]);
        dst[k..].fill(f16::ZERO);
        self.num_points[s] = num_points;
        self.refs[s] = 1;
        slot
    }
    pub(crate) fn incref(&mut self, s: u32) {
        self.refs[s as usize] += 1;
    }
    pub(crate) fn decref(&mut self, s: u32) {
        let r = &mut self.refs[s as usize];
        *r -= 1;
        if *r == 0 {
            self.free.push(s);
        }
    }
    /// Observations currently held.
    pub(crate) fn live(&self) -> usize {
        self.refs.len() - self.free.len()
    }
    /// Slot `s`'s cloud (all `n` point slots) as little-endian f16 bytes.
    pub(crate) fn f16_bytes(&self, s: u32) -> &[u8] {
        let s = s as usize;
        // Native order is little-endian here, as for every Pod header of the wire format.
        bytemuck::cast_slice(&self.points[s * self.n * 3..(s + 1) * self.n * 3])
    }
    pub(crate) fn write_f32(&self, s: u32, out: &mut [f32]) {
        let s = s as usize;
        common::f16::to_f32(&self.points[s * self.n * 3..(s + 1) * self.n * 3], out);
    }
}

/// The first problem of `coords`: not finite, or beyond `max_abs` (`replay.max_abs_coord`).
/// One branch-free pass (it vectorises); a non-finite value is reported before a range problem.
pub(crate) fn check_coords(coords: &[f32], max_abs: f32) -> Option<RejectReason> {
    let (mut non_finite, mut range) = (false, false);
    for &v in coords {
        non_finite |= !v.is_finite();
        range |= v.abs() > max_abs;
    }
    if non_finite { Some(RejectReason::NonFinite) } else { range.then_some(RejectReason::CoordinateRange) }
}
