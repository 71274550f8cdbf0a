//! The `rlatte` binary: the experiment runner behind `cargo xtask`.
mod config;
fn main() {
    eprintln!("rlatte: not implemented yet");
    std::process::exit(2);
}
