//! Integration tests: nets.
