//! Test support (compiled for tests only): mutation tests of the readers of
//! files a user hands `rlatte`. [`mutate`] gives a reader every truncation of
//! a good file and a fixed number of random 1-3 byte corruptions of it
//! ([`rlatte_testkit::corrupted_copies`]: the same inputs every run) and
//! checks that each is either read or refused with an error naming the
//! file; a panic fails the test.

use rlatte_testkit::TestCaseError;
use std::cell::Cell;
use std::path::Path;

/// Replace the file at `path` by `bytes`: a new file, not the old one
/// truncated (ext4 flushes a truncated-and-rewritten file on close, which
/// makes thousands of rewrites take seconds).
pub fn rewrite(path: &Path, bytes: &[u8]) {
    let _ = std::fs::remove_file(path);
    std::fs::write(path, bytes).unwrap();
}

/// How many mutated inputs one [`mutate`] call tried.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tried {
    /// Truncated copies (one per byte offset, `0..len`).
    pub truncations: usize,
    /// Randomly corrupted copies.
    pub corrupted: usize,
    /// Of all of them, how many the reader accepted.
    pub accepted: usize,
}

impl Tried {
    /// Every mutated input tried.
    pub fn total(&self) -> usize {
        self.truncations + self.corrupted
    }
}

/// Write each mutation of `good` to `path` and run `read` on it: an `Ok`, or
/// an error whose full chain (`{:#}`) names `path`. With `truncations_fail`,
/// every truncated copy must be an error. Prints and returns the counts.
pub fn mutate(
    path: &Path,
    good: &[u8],
    cases: u32,
    truncations_fail: bool,
    read: impl Fn(&Path) -> anyhow::Result<()>,
) -> Tried {
    let accepted = Cell::new(0usize);
    let name = path.display().to_string();
    let check = |bytes: &[u8]| -> Result<bool, String> {
        rewrite(path, bytes);
        match read(path) {
            Ok(()) => {
                accepted.set(accepted.get() + 1);
                Ok(true)
            }
            Err(e) => {
                let m = format!("{e:#}");
                if m.contains(&name) {
                    Ok(false)
                } else {
                    Err(format!("the error does not name {name}: {m}"))
                }
            }
        }
    };
    for cut in 0..good.len() {
        let read = check(&good[..cut]).unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        assert!(!(read && truncations_fail), "{name} cut at {cut} was read");
    }
    let corrupted = rlatte_testkit::corrupted_copies(good, cases, |b| {
        check(b).map(|_| ()).map_err(TestCaseError::fail)
    });
    let tried = Tried {
        truncations: good.len(),
        corrupted,
        accepted: accepted.get(),
    };
    println!(
        "{}: {} truncations, {} corrupted copies ({} read)",
        path.file_name().unwrap_or_default().to_string_lossy(),
        tried.truncations,
        tried.corrupted,
        tried.accepted
    );
    assert_eq!(tried.corrupted, cases as usize);
    tried
}
