//! Retrying while a peer is away: an exponential [`Backoff`] shared by the actors (sending
//! transitions) and the learner (sampling batches) while the replay server is being restarted;
//! and polling for what a peer will do within microseconds ([`Poller`]: spin, yield, sleep).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// An exponential backoff for retrying while a peer is away: the first wait is `floor`, each
/// next one doubles up to `cap`; [`Backoff::reset`] starts over once the peer answers. It also
/// remembers since when the failures last, so a caller can warn or give up after a while.
///
/// (Written here rather than taken from a crate: the waits must end early when a stop is
/// requested, and the callers need the outage's start for their messages.)
#[derive(Debug, Clone)]
pub struct Backoff {
    floor: Duration,
    cap: Duration,
    next: Duration,
    since: Option<Instant>,
}

impl Backoff {
    /// Waits of `floor`, doubling up to `cap`.
    pub fn new(floor: Duration, cap: Duration) -> Backoff {
        Backoff { floor, cap: cap.max(floor), next: floor, since: None }
    }

    /// When the current run of failures began (None: no failure since the last reset).
    pub fn failing_since(&self) -> Option<Instant> {
        self.since
    }

    /// The wait for this failure (and marks the failure); the next one will be twice as long.
    pub fn next_wait(&mut self) -> Duration {
        self.since.get_or_insert_with(Instant::now);
        let d = self.next;
        self.next = (self.next * 2).min(self.cap);
        d
    }

    /// Sleeps for [`Backoff::next_wait`], in short slices, returning early once `stop` is set.
    pub fn sleep(&mut self, stop: &AtomicBool) {
        let until = Instant::now() + self.next_wait();
        while Instant::now() < until && !stop.load(Ordering::Relaxed) {
            std::thread::sleep((until - Instant::now()).min(Duration::from_millis(20)));
        }
    }

    /// The peer answered: the next failure waits `floor` again. Returns how long the failures
    /// lasted, if there were any.
    pub fn reset(&mut self) -> Option<Duration> {
        self.next = self.floor;
        self.since.take().map(|s| s.elapsed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn doubles_to_the_cap_and_resets() {
        let ms = Duration::from_millis;
        let mut b = Backoff::new(ms(50), ms(300));
        assert!(b.failing_since().is_none());
        let waits: Vec<Duration> = (0..5).map(|_| b.next_wait()).collect();
        assert_eq!(waits, [ms(50), ms(100), ms(200), ms(300), ms(300)]);
        assert!(b.failing_since().is_some());
        assert!(b.reset().is_some());
        assert!(b.reset().is_none(), "no failure since the last reset");
        assert_eq!(b.next_wait(), ms(50));
    }

    #[test]
    fn sleep_ends_early_on_stop() {
        let mut b = Backoff::new(Duration::from_secs(30), Duration::from_secs(30));
        let t = Instant::now();
        b.sleep(&AtomicBool::new(true));
        assert!(t.elapsed() < Duration::from_secs(1));
    }
}

/// Waiting for something another process will do within microseconds to milliseconds (a message,
/// an acknowledgement, an answer): spin, then yield, then sleep, as the wait grows. Every polling
/// loop of the transports and clients uses one; they differ only in the three limits.
#[derive(Debug, Clone)]
pub struct Poller {
    n: u32,
    spins: u32,
    yields: u32,
    sleep: Duration,
}

impl Poller {
    /// Spins for the first `spins` waits, yields until `yields`, then sleeps `sleep` each time.
    pub const fn new(spins: u32, yields: u32, sleep: Duration) -> Poller {
        Poller { n: 0, spins, yields, sleep }
    }

    /// One wait.
    pub fn wait(&mut self) {
        self.n = self.n.saturating_add(1);
        if self.n < self.spins {
            std::hint::spin_loop();
        } else if self.n < self.yields {
            std::thread::yield_now();
        } else {
            std::thread::sleep(self.sleep);
        }
    }

    /// Starts over (something arrived).
    pub fn reset(&mut self) {
        self.n = 0;
    }
}
