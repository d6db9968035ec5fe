//! Samples-per-insert rate limiter (Reverb's `SampleToInsertRatio`).
//!
//! `diff = inserts · spi − samples` must stay within `[spi · min_size − buffer, spi · min_size +
//! buffer]`: an insert is refused while it would push `diff` above the upper bound (the learner is
//! behind), a sample while it would push `diff` below the lower bound (the actors are behind).
//! Before `min_size` items exist, inserts are always allowed and samples never. With `spi = 0`
//! only the min-size rule applies. The limiter itself never blocks: the server holds the blocked
//! side (with a deadline) and records the time spent blocked.

use serde::{Deserialize, Serialize};

/// Rate limiter state (counters are persisted in snapshots).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RateLimiter {
    /// Samples per insert (0: min-size rule only).
    pub samples_per_insert: f64,
    /// Items needed before the first sample.
    pub min_size: u64,
    /// Slack of the ratio, in samples.
    pub error_buffer: f64,
    /// Inserts counted since the last reset.
    pub inserts: u64,
    /// Sampled items counted since the last reset.
    pub samples: u64,
}

impl RateLimiter {
    /// A fresh limiter.
    pub fn new(samples_per_insert: f64, min_size: u64, error_buffer: f64) -> Self {
        RateLimiter { samples_per_insert, min_size, error_buffer, inserts: 0, samples: 0 }
    }

    fn diff(&self, inserts: u64, samples: u64) -> f64 {
        inserts as f64 * self.samples_per_insert - samples as f64
    }
    fn center(&self) -> f64 {
        self.samples_per_insert * self.min_size as f64
    }

    /// Whether `n` more inserts are allowed now.
    pub fn can_insert(&self, n: u64) -> bool {
        if self.samples_per_insert == 0.0 || self.inserts + n <= self.min_size {
            return true;
        }
        self.diff(self.inserts + n, self.samples) <= self.center() + self.error_buffer
    }

    /// Whether `n` items may be sampled now from a table holding `size` items.
    pub fn can_sample(&self, n: u64, size: u64) -> bool {
        if size < self.min_size || size == 0 || self.inserts < self.min_size.min(size) {
            return false;
        }
        if self.samples_per_insert == 0.0 {
            return true;
        }
        self.diff(self.inserts, self.samples + n) >= self.center() - self.error_buffer
    }

    /// Records inserts.
    pub fn on_insert(&mut self, n: u64) {
        self.inserts += n;
    }

    /// Records sampled items.
    pub fn on_sample(&mut self, n: u64) {
        self.samples += n;
    }

    /// Achieved samples per insert since the last reset (beyond the min-size fill).
    pub fn achieved_ratio(&self) -> f64 {
        let past = self.inserts.saturating_sub(self.min_size);
        if past == 0 { 0.0 } else { self.samples as f64 / past as f64 }
    }

    /// Resets to the min-size rule for a table that already holds `size` items: as if they had
    /// just been inserted with the ratio at the centre of its band (sampling is allowed at once
    /// when `size >= min_size`, and the ratio is enforced from here on).
    pub fn reset(&mut self, size: u64) {
        self.inserts = size;
        self.samples = (size.saturating_sub(self.min_size) as f64 * self.samples_per_insert) as u64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_size_then_ratio() {
        let mut r = RateLimiter::new(2.0, 10, 4.0);
        for _ in 0..10 {
            assert!(r.can_insert(1));
            assert!(!r.can_sample(1, r.inserts));
            r.on_insert(1);
        }
        // diff = 20 - 0 = centre; upper bound 24: two more inserts allowed, not three.
        assert!(r.can_insert(2));
        assert!(!r.can_insert(3));
        // lower bound 16: four samples allowed, not five.
        assert!(r.can_sample(4, 10));
        assert!(!r.can_sample(5, 10));
    }

    #[test]
    fn reset_centres() {
        let mut r = RateLimiter::new(4.0, 10, 8.0);
        r.inserts = 1000;
        r.samples = 0;
        assert!(!r.can_insert(1));
        r.reset(50);
        assert!(r.can_sample(8, 50));
        assert!(!r.can_sample(9, 50));
        assert!(r.can_insert(2));
    }
}
