//! Embeds the commit the binary is built from as `RLATTE_BUILD_COMMIT`
//! (`git rev-parse HEAD`, with `-dirty` when tracked files differ from it, or
//! `unknown` outside a git checkout), so run folders record the code that ran
//! rather than whatever the source tree holds when a run starts.

use std::path::Path;
use std::process::Command;

fn git(repo: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(repo)
        .args(args)
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    String::from_utf8(out.stdout)
        .ok()
        .map(|s| s.trim().to_string())
}

fn main() {
    let manifest = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| ".".into());
    let repo = Path::new(&manifest).join("../..");
    let commit = match git(&repo, &["rev-parse", "HEAD"]).filter(|s| !s.is_empty()) {
        Some(head) => {
            let dirty = git(&repo, &["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{head}-dirty")
            } else {
                head
            }
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=RLATTE_BUILD_COMMIT={commit}");
    // again when the commit moves or any source the binary is built from changes
    for p in [
        ".git/HEAD",
        ".git/index",
        "crates",
        "configs",
        "Cargo.toml",
        "Cargo.lock",
    ] {
        println!("cargo:rerun-if-changed={}", repo.join(p).display());
    }
}
