//! Criterion benchmarks of rlatte live in `benches/benches/`; this crate has no library code.
