//! The observation store: the point clouds transitions refer to, each stored once as f16 in a
//! reference-counted slot (a transition holds its observation and its next one; a stream's window
//! holds the observations it may still reference), and the coordinate check a new one passes.

use common::wire::ObsView;
use half::f16;
use half::slice::HalfFloatSliceExt;

use super::RejectReason;

thread_local! {
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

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
    pub(crate) fn alloc(&mut self, obs: &ObsView<'_>) -> u32 {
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
        let k = obs.num_points as usize * 3;
        // Through an aligned f32 scratch buffer: `half`'s slice conversion uses F16C when present.
        SCRATCH.with(|sc| {
            let mut sc = sc.borrow_mut();
            sc.clear();
            sc.extend(obs.coords());
            dst[..k].convert_from_f32_slice(&sc[..k]);
        });
        dst[k..].fill(f16::ZERO);
        self.num_points[s] = obs.num_points;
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
    pub(crate) fn write_f32(&self, s: u32, out: &mut [f32]) {
        let s = s as usize;
        self.points[s * self.n * 3..(s + 1) * self.n * 3].convert_to_f32_slice(out);
    }
}

/// The first problem of `o`'s coordinates: not finite, or beyond `max_abs` (`replay.max_abs_coord`).
pub(crate) fn check_coords(o: &ObsView<'_>, max_abs: f32) -> Option<RejectReason> {
    let mut range = false;
    for v in o.coords() {
        if !v.is_finite() {
            return Some(RejectReason::NonFinite);
        }
        range |= v.abs() > max_abs;
    }
    range.then_some(RejectReason::CoordinateRange)
}
