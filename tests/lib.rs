//! Helpers shared by the integration tests live in `tests.rs`; this library is empty.
