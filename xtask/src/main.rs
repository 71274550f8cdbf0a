//! `cargo xtask`: set-up, then the rlatte binary.
fn main() {}
