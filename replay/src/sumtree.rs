//! Sum-tree (with min and max) over a fixed number of leaves, for proportional sampling.
//!
//! Every internal node is recomputed from its two children after a leaf changes, so the tree's
//! contents are a pure function of the leaves: a restored table samples exactly like the original.

/// Sum, min and max over `capacity` non-negative leaves. Empty leaves hold 0 and are ignored by
/// min/max (they hold +inf / -inf there).
#[derive(Debug, Clone)]
pub struct SumTree {
    size: usize,
    /// Heap order (root at 1, children of n at 2n and 2n + 1, leaves from `size`); a node's three
    /// values side by side, so that a leaf's update touches one cache line per level.
    nodes: Vec<Node>,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    sum: f64,
    min: f64,
    max: f64,
}

const EMPTY: Node = Node { sum: 0.0, min: f64::INFINITY, max: f64::NEG_INFINITY };

impl SumTree {
    /// A tree of `capacity` empty leaves.
    pub fn new(capacity: usize) -> Self {
        let size = capacity.max(1).next_power_of_two();
        SumTree { size, nodes: vec![EMPTY; 2 * size] }
    }

    /// Sets leaf `i` (`None`: empty).
    pub fn set(&mut self, i: usize, value: Option<f64>) {
        let mut n = self.size + i;
        self.nodes[n] = match value {
            Some(v) => {
                debug_assert!(v.is_finite() && v >= 0.0);
                Node { sum: v, min: v, max: v }
            }
            None => EMPTY,
        };
        while n > 1 {
            n /= 2;
            let (l, r) = (self.nodes[2 * n], self.nodes[2 * n + 1]);
            self.nodes[n] = Node { sum: l.sum + r.sum, min: l.min.min(r.min), max: l.max.max(r.max) };
        }
    }

    /// Leaf `i`'s value (0 when empty).
    pub fn get(&self, i: usize) -> f64 {
        self.nodes[self.size + i].sum
    }

    /// Sum of all leaves.
    pub fn total(&self) -> f64 {
        self.nodes[1].sum
    }

    /// Smallest non-empty leaf (+inf when empty).
    pub fn min(&self) -> f64 {
        self.nodes[1].min
    }

    /// Largest non-empty leaf (-inf when empty).
    pub fn max(&self) -> f64 {
        self.nodes[1].max
    }

    /// The leaf where the prefix sum crosses `mass` (`0 <= mass < total`); never an empty leaf
    /// when the total is positive.
    pub fn find(&self, mut mass: f64) -> usize {
        let mut n = 1;
        while n < self.size {
            n = self.step(n, &mut mass);
        }
        n - self.size
    }

    /// [`SumTree::find`] of each of `masses` (which it uses up), into `leaves` (cleared first):
    /// the descents go down the tree side by side, one level for all of them at a time, so the
    /// cache misses of a big tree's lower levels overlap instead of following one another (a
    /// batch of 512 from 10⁶ items misses the cache ~10 times per descent).
    pub fn find_many(&self, masses: &mut [f64], leaves: &mut Vec<usize>) {
        leaves.clear();
        leaves.resize(masses.len(), 1);
        let mut width = 1;
        while width < self.size {
            for (n, mass) in leaves.iter_mut().zip(masses.iter_mut()) {
                *n = self.step(*n, mass);
            }
            width *= 2;
        }
        for n in leaves.iter_mut() {
            *n -= self.size;
        }
    }

    /// One level of a descent from internal node `n` towards `mass`: the child to go on with.
    #[inline(always)]
    fn step(&self, n: usize, mass: &mut f64) -> usize {
        let left = self.nodes[2 * n].sum;
        if *mass < left || self.nodes[2 * n + 1].sum <= 0.0 {
            if *mass >= left {
                // Rounding put us past the left subtree while the right one is empty.
                *mass = left * (1.0 - f64::EPSILON);
            }
            2 * n
        } else {
            *mass -= left;
            2 * n + 1
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_and_finds() {
        let mut t = SumTree::new(5);
        for (i, v) in [1.0, 2.0, 0.0, 3.0].iter().enumerate() {
            t.set(i, Some(*v));
        }
        assert_eq!(t.total(), 6.0);
        assert_eq!(t.min(), 0.0);
        assert_eq!(t.max(), 3.0);
        assert_eq!(t.find(0.5), 0);
        assert_eq!(t.find(1.5), 1);
        assert_eq!(t.find(3.5), 3);
        assert_eq!(t.find(5.999), 3);
        t.set(3, None);
        assert_eq!(t.total(), 3.0);
        assert_eq!(t.max(), 2.0);
        assert_eq!(t.find(2.9999999), 1);
    }

    /// `find_many` finds what `find` finds, mass by mass: over a tree with empty leaves (the
    /// rounding case included: a mass at the total with the right part empty) and one leaf.
    #[test]
    fn find_many_agrees_with_find() {
        let mut t = SumTree::new(1000);
        for i in 0..700 {
            t.set(i, (i % 7 != 3).then(|| ((i * 37) % 101) as f64 * 0.01 + 0.001));
        }
        let total = t.total();
        let mut masses: Vec<f64> = (0..4096).map(|k| total * k as f64 / 4096.0).collect();
        masses.extend([total * (1.0 - f64::EPSILON), 0.0, total - 1e-9]);
        let want: Vec<usize> = masses.iter().map(|&m| t.find(m)).collect();
        let mut leaves = vec![99; 3];
        t.find_many(&mut masses.clone(), &mut leaves);
        assert_eq!(leaves, want);
        assert!(leaves.iter().all(|&l| l < 700 && t.get(l) > 0.0));
        let mut one = SumTree::new(1);
        one.set(0, Some(2.0));
        one.find_many(&mut [0.5, 1.9], &mut leaves);
        assert_eq!(leaves, vec![0, 0]);
    }
}
