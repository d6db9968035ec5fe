//! Point-cloud ops on batched tensors: masks, row gathers, K-NN, farthest point sampling (FPS) and
//! cosine similarity sampling (CSS), paper §4.1.
//!
//! Conventions: points `[B, v, 3]`, features `[B, v, u]`, masks `[B, v]` as f32 (1 = real point,
//! 0 = zero padding), indices i64. Padding never becomes a representative: when a cloud has fewer
//! real points than requested, the spare slots repeat a real point and are marked invalid in the
//! returned mask, so later layers ignore them.

use rand::Rng;
use tch::{Device, Kind, Tensor};

use crate::{NetError, choices, flops};

/// A selection of representative points: indices into the input rows and the validity of each slot.
#[derive(Debug)]
pub struct Selection {
    /// `[B, m]` i64 indices into the `v` input rows; always point at real rows when the cloud has one.
    pub idx: Tensor,
    /// `[B, m]` f32, 1 where the slot holds a distinct real point, 0 for spare slots.
    pub mask: Tensor,
}

/// `[B, n]` f32 mask with the first `counts[b]` points of cloud `b` marked real.
pub fn mask_from_num_points(counts: &[i64], n: i64, device: Device) -> Tensor {
    let c = Tensor::from_slice(counts).to_device(device).unsqueeze(1);
    Tensor::arange(n, (Kind::Int64, device)).unsqueeze(0).lt_tensor(&c).to_kind(Kind::Float)
}

/// Gathers rows: `x [B, v, c]`, `idx [B, m]` → `[B, m, c]`.
pub fn gather_rows(x: &Tensor, idx: &Tensor) -> Tensor {
    let (b, m) = idx.size2().expect("idx must be [B, m]");
    let c = *x.size().last().expect("x must be [B, v, c]");
    x.gather(1, &idx.unsqueeze(-1).expand([b, m, c], false), false)
}

/// Gathers neighbour rows: `x [B, v, c]`, `idx [B, m, k]` → `[B, m, k, c]`.
pub fn gather_neighbours(x: &Tensor, idx: &Tensor) -> Tensor {
    let (b, m, k) = idx.size3().expect("idx must be [B, m, k]");
    let c = *x.size().last().expect("x must be [B, v, c]");
    gather_rows(x, &idx.reshape([b, m * k])).reshape([b, m, k, c])
}

/// Gathers entries of a `[B, v]` tensor: `idx [B, m]` → `[B, m]`.
pub fn gather_mask(mask: &Tensor, idx: &Tensor) -> Tensor {
    mask.gather(1, idx, false)
}

/// Squared Euclidean distances `[B, m, v]` between `q [B, m, 3]` and `p [B, v, 3]`.
pub fn sq_dists(q: &Tensor, p: &Tensor) -> Tensor {
    let qq = q.square().sum_dim_intlist(-1, true, q.kind());
    let pp = p.square().sum_dim_intlist(-1, false, p.kind()).unsqueeze(1);
    (qq + pp - flops::matmul(q, &p.transpose(1, 2)) * 2.0).clamp_min(0.0)
}

/// K nearest real neighbours (in `p`, by position) of each query point.
///
/// `q [B, m, 3]`, `p [B, v, 3]`, `mask [B, v]`, `self_idx [B, m]` (the row of each query in `p`, used
/// to fill neighbour slots when the cloud has fewer than `k` real points; a filler neighbour centred on
/// itself contributes zero features). `k` is clamped to `v`. Returns `[B, m, min(k, v)]` i64, nearest first.
pub fn knn(q: &Tensor, p: &Tensor, mask: &Tensor, self_idx: &Tensor, k: i64) -> Tensor {
    let v = p.size()[1];
    let k = k.min(v);
    // |q|² is constant per query row and does not change the ranking: rank by |p|² − 2 q·p, with a
    // huge penalty on padded columns, in one batched matmul.
    let pen = (mask.ones_like() - mask) * PAD_PENALTY;
    let pp = (p.square().sum_dim_intlist(-1, false, p.kind()) + pen).unsqueeze(1);
    let d = flops::baddbmm(&pp, q, &p.transpose(1, 2), 1.0, -2.0);
    let (vals, idx) = smallest_k(&d, k);
    choices::choose("knn", idx.where_self(&vals.lt(PAD_PENALTY / 2.0), &self_idx.unsqueeze(-1)))
}

const PAD_PENALTY: f64 = 1e30;

/// The `k` smallest entries of each row (last axis) of `d`, ascending, with their indices: exactly
/// `d.topk(k, -1, largest = false, sorted = true)`, ties and NaN included.
///
/// libtorch's CPU top-k copies every row into (value, index) pairs and, when `64·k ≤ v`, runs
/// libstdc++'s `std::partial_sort` on them (a max-heap of the first `k` pairs, each later pair
/// that ranks before the top replacing it, then a heap sort). That copy and sort made it the
/// largest single cost of a K-NN (`docs/performance.md`). Here, on the CPU for a float tensor with
/// `64·k ≤ v`, the same heap algorithm (libstdc++'s `__heap_select` and `__sort_heap`, step for
/// step, so that equal values come out in the same order) runs over the row in place with a
/// heap of `k`, on libtorch's intra-op threads. Every other case calls `topk`.
pub fn smallest_k(d: &Tensor, k: i64) -> (Tensor, Tensor) {
    let size = d.size();
    let v = *size.last().unwrap_or(&0);
    if d.device() != Device::Cpu || d.kind() != Kind::Float || k < 1 || k * 64 > v || d.requires_grad() {
        return d.topk(k, -1, false, true);
    }
    let d = d.contiguous();
    let rows = (d.numel() as i64 / v) as usize;
    let (v, k) = (v as usize, k as usize);
    let mut vals = vec![0f32; rows * k];
    let mut idx = vec![0i64; rows * k];
    {
        // SAFETY: `d` is a contiguous CPU float tensor of `rows · v` elements that outlives the
        // borrow, and nothing writes to it meanwhile.
        let data: &[f32] = unsafe { std::slice::from_raw_parts(d.data_ptr() as *const f32, rows * v) };
        let threads = (tch::get_num_threads().max(1) as usize).min(rows.max(1));
        let per = if rows * v < (1 << 16) { rows.max(1) } else { rows.div_ceil(threads) };
        let work = |dc: &[f32], vc: &mut [f32], ic: &mut [i64]| {
            let mut heap = vec![(0f32, 0i64); k];
            for ((row, rv), ri) in dc.chunks(v).zip(vc.chunks_mut(k)).zip(ic.chunks_mut(k)) {
                partial_sort_row(row, &mut heap);
                for (j, &(x, i)) in heap.iter().enumerate() {
                    rv[j] = x;
                    ri[j] = i;
                }
            }
        };
        let mut chunks = data.chunks(per * v).zip(vals.chunks_mut(per * k)).zip(idx.chunks_mut(per * k));
        let first = chunks.next();
        std::thread::scope(|s| {
            // The other chunks on their own threads, the first on this one.
            let handles: Vec<_> = chunks.map(|((dc, vc), ic)| s.spawn(move || work(dc, vc, ic))).collect();
            if let Some(((dc, vc), ic)) = first {
                work(dc, vc, ic);
            }
            for h in handles {
                h.join().expect("top-k worker");
            }
        });
    }
    let mut shape = size;
    if let Some(last) = shape.last_mut() {
        *last = k as i64;
    }
    (Tensor::from_slice(&vals).view(shape.as_slice()), Tensor::from_slice(&idx).view(shape.as_slice()))
}

type Pair = (f32, i64);

/// libtorch's order for `largest = false`: smaller first, NaN last.
fn before(a: &Pair, b: &Pair) -> bool {
    (!a.0.is_nan() && b.0.is_nan()) || a.0 < b.0
}

/// libstdc++'s `std::partial_sort(row, row + k, row_end, before)` on the pairs `(row[j], j)`,
/// leaving the first `k` pairs in `out` (`k = out.len()`). The pairs a heap pop moves behind the
/// heap are never read again, so only the heap is kept.
fn partial_sort_row(row: &[f32], out: &mut [Pair]) {
    let k = out.len();
    for (j, o) in out.iter_mut().enumerate() {
        *o = (row[j], j as i64);
    }
    make_heap(out);
    for (j, &x) in row.iter().enumerate().skip(k) {
        let p = (x, j as i64);
        if before(&p, &out[0]) {
            // __pop_heap(first, middle, i): the top goes to i, the value at i sifts in from the top.
            adjust_heap(out, 0, k, p);
        }
    }
    // __sort_heap.
    let mut last = k;
    while last > 1 {
        last -= 1;
        let value = out[last];
        out[last] = out[0];
        adjust_heap(out, 0, last, value);
    }
}

/// libstdc++'s `__make_heap`.
fn make_heap(h: &mut [Pair]) {
    let len = h.len();
    if len < 2 {
        return;
    }
    let mut parent = (len - 2) / 2;
    loop {
        let value = h[parent];
        adjust_heap(h, parent, len, value);
        if parent == 0 {
            return;
        }
        parent -= 1;
    }
}

/// libstdc++'s `__adjust_heap(first, hole, len, value)` followed by its `__push_heap`.
fn adjust_heap(h: &mut [Pair], mut hole: usize, len: usize, value: Pair) {
    let top = hole;
    let mut second = hole;
    while second < len.saturating_sub(1) / 2 {
        second = 2 * (second + 1);
        if before(&h[second], &h[second - 1]) {
            second -= 1;
        }
        h[hole] = h[second];
        hole = second;
    }
    if len.is_multiple_of(2) && len >= 2 && second == (len - 2) / 2 {
        second = 2 * (second + 1);
        h[hole] = h[second - 1];
        hole = second - 1;
    }
    // __push_heap(first, hole, top, value).
    while hole > top {
        let parent = (hole - 1) / 2;
        if !before(&h[parent], &value) {
            break;
        }
        h[hole] = h[parent];
        hole = parent;
    }
    h[hole] = value;
}

/// Picks a uniformly random real row of each cloud (row 0 for a cloud without real points): the FPS start.
pub fn random_real_start<R: Rng + ?Sized>(mask: &Tensor, rng: &mut R) -> Tensor {
    let (b, v) = mask.size2().expect("mask must be [B, v]");
    let host: Vec<f32> =
        Vec::<f32>::try_from(mask.to_device(Device::Cpu).to_kind(Kind::Float).reshape([-1])).expect("mask to host");
    let starts: Vec<i64> = (0..b as usize)
        .map(|bi| {
            let row = &host[bi * v as usize..(bi + 1) * v as usize];
            let real: Vec<i64> = row.iter().enumerate().filter(|(_, x)| **x > 0.5).map(|(i, _)| i as i64).collect();
            if real.is_empty() { 0 } else { real[rng.random_range(0..real.len())] }
        })
        .collect();
    Tensor::from_slice(&starts).to_device(mask.device())
}

/// Farthest point sampling of `m` rows of `points [B, v, 3]` among the real rows of `mask`, starting
/// at `start [B]` (see [`random_real_start`]). Ties in the argmax go to the lowest index, on every
/// device. Selected slots past the number of real points repeat the start point and are masked out.
pub fn fps_from(points: &Tensor, mask: &Tensor, m: i64, start: &Tensor) -> Result<Selection, NetError> {
    let (b, v, c) = points.size3()?;
    check_dim("points", c, 3)?;
    check_shape("mask", &mask.size(), &[b, v])?;
    check_shape("start", &start.size(), &[b])?;
    if m < 1 || m > v {
        return Err(NetError::Shape(format!("FPS asked for {m} of {v} points")));
    }
    let dev = points.device();
    tch::no_grad(|| {
        let real = mask.gt(0.5);
        // Working distance: +inf for unselected real points, −1 for padding (never a maximum while a
        // real point is left), −0.5 once selected (below any unselected real point, even a duplicate).
        let mut dist = Tensor::full([b, v], f64::INFINITY, (points.kind(), dev)).masked_fill(&real.logical_not(), -1.0);
        let mut cur = start.to_kind(Kind::Int64);
        let mut picks = Vec::with_capacity(m as usize);
        for _ in 0..m {
            picks.push(cur.shallow_clone());
            let pc = gather_rows(points, &cur.unsqueeze(1)); // [B, 1, 3]
            let d = (points - pc).square().sum_dim_intlist(-1, false, points.kind()); // [B, v]
            // Padding stays at −1 and selected points at −0.5 under the running minimum.
            dist = dist.minimum(&d).scatter_value(1, &cur.unsqueeze(1), -0.5);
            // argmax returns the first maximal index (documented by PyTorch): ties → lowest index.
            cur = dist.argmax(-1, false);
        }
        let idx = choices::choose("fps", Tensor::stack(&picks, 1));
        let count = real.sum_dim_intlist(-1, true, Kind::Int64);
        let slot = Tensor::arange(m, (Kind::Int64, dev)).unsqueeze(0);
        let valid = slot.lt_tensor(&count);
        let first = idx.narrow(1, 0, 1).expand([b, m], false);
        let idx = idx.where_self(&valid, &first);
        Ok(Selection { idx, mask: valid.to_kind(points.kind()) })
    })
}

/// FPS with a random real start drawn from `rng`.
pub fn fps<R: Rng + ?Sized>(points: &Tensor, mask: &Tensor, m: i64, rng: &mut R) -> Result<Selection, NetError> {
    let start = random_real_start(mask, rng);
    fps_from(points, mask, m, &start)
}

/// Cumulative cosine similarity `C_i = Σ_j c_ij` over real `j`, `+inf` for padded `i`: `[B, v]`.
///
/// Computed as `C_i = f̂_i · Σ_j f̂_j` with `f̂` the unit-length features: the same sum as the pairwise
/// form ([`css_scores_pairwise`]) by linearity of the dot product, in O(v·u) instead of O(v²·u).
pub fn css_scores(features: &Tensor, mask: &Tensor) -> Tensor {
    let f = unit_rows(features, mask);
    let kind = f.kind();
    let total = f.sum_dim_intlist(1, true, kind); // [B, 1, u]
    (f * total).sum_dim_intlist(-1, false, kind).masked_fill(&mask.eq(0.0), f64::INFINITY)
}

/// The pairwise form of [`css_scores`] as the paper writes it: the full `[B, v, v]` cosine-similarity
/// matrix, summed over rows. Quadratic in `v`; kept for the benchmark.
pub fn css_scores_pairwise(features: &Tensor, mask: &Tensor) -> Tensor {
    let f = unit_rows(features, mask);
    let s = flops::matmul(&f, &f.transpose(1, 2));
    s.sum_dim_intlist(-1, false, s.kind()).masked_fill(&mask.eq(0.0), f64::INFINITY)
}

fn unit_rows(features: &Tensor, mask: &Tensor) -> Tensor {
    let norm = features.square().sum_dim_intlist(-1, true, features.kind()).sqrt().clamp_min(1e-12);
    features / norm * mask.unsqueeze(-1)
}

/// Cosine similarity sampling: the `m` real rows of `features [B, v, u]` with the smallest cumulative
/// cosine similarity to all real rows, in ascending order of that sum. Spare slots (fewer real points
/// than `m`) repeat the first pick and are masked out. No gradient flows through the selection.
pub fn css(features: &Tensor, mask: &Tensor, m: i64) -> Result<Selection, NetError> {
    css_with(features, mask, m, css_scores)
}

/// CSS ranking by the pairwise scores (see [`css_scores_pairwise`]).
pub fn css_pairwise(features: &Tensor, mask: &Tensor, m: i64) -> Result<Selection, NetError> {
    css_with(features, mask, m, css_scores_pairwise)
}

fn css_with(
    features: &Tensor,
    mask: &Tensor,
    m: i64,
    scores: fn(&Tensor, &Tensor) -> Tensor,
) -> Result<Selection, NetError> {
    let (b, v, _) = features.size3()?;
    check_shape("mask", &mask.size(), &[b, v])?;
    if m < 1 || m > v {
        return Err(NetError::Shape(format!("CSS asked for {m} of {v} points")));
    }
    tch::no_grad(|| {
        let c = scores(features, mask);
        let (vals, idx) = c.f_topk(m, -1, false, true)?;
        // Which rows are real does not depend on the rounding: only the indices are a choice.
        let idx = choices::choose("css", idx);
        let valid = vals.isinf().logical_not();
        let first = idx.narrow(1, 0, 1).expand([b, m], false);
        Ok(Selection { idx: idx.where_self(&valid, &first), mask: valid.to_kind(features.kind()) })
    })
}

pub(crate) fn check_dim(what: &str, got: i64, want: i64) -> Result<(), NetError> {
    if got == want { Ok(()) } else { Err(NetError::Shape(format!("{what}: last dimension is {got}, expected {want}"))) }
}

pub(crate) fn check_shape(what: &str, got: &[i64], want: &[i64]) -> Result<(), NetError> {
    if got == want { Ok(()) } else { Err(NetError::Shape(format!("{what}: shape {got:?}, expected {want:?}"))) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The heap selection gives exactly libtorch's top-k, ties and NaN included: on rows with many
    /// exactly equal values, at the shapes the networks use (and the shapes left to `topk`).
    #[test]
    fn smallest_k_matches_libtorch_topk() {
        tch::manual_seed(17);
        for (shape, k) in [
            (vec![3i64, 5, 512], 4i64),
            (vec![16, 128, 512], 4),
            (vec![2, 7, 128], 4),
            (vec![4, 640], 10),
            (vec![4, 64], 1),
            (vec![4, 65], 1),
            (vec![2, 3, 9], 9),
        ] {
            for spread in [1e6, 20.0, 3.0] {
                // Integers from a small range: many exact ties (spread 3: almost all equal).
                let d = (Tensor::rand(shape.as_slice(), (Kind::Float, Device::Cpu)) * spread).floor();
                let _ = d.view([-1]).narrow(0, 3, 1).fill_(f64::NAN);
                let (tv, ti) = d.topk(k, -1, false, true);
                let (ov, oi) = smallest_k(&d, k);
                assert_eq!(ov.size(), tv.size());
                assert!(oi.equal(&ti), "{shape:?} k {k} spread {spread}: indices differ");
                assert!(
                    ov.isnan().equal(&tv.isnan())
                        && ov.nan_to_num(0.0, None, None).equal(&tv.nan_to_num(0.0, None, None))
                );
            }
        }
    }
}
