//! Wire types exchanged between processes (transitions, batches, priority updates, weights).
