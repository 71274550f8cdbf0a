//! Test support shared by the rlatte crates, taken only as a
//! dev-dependency: the corrupted copies of a good file that every reader of
//! files users hand us (configs, checkpoints, replays, datasets, CSV and lock
//! files, the set-up manifest) is tested on. Each such test feeds its reader
//! every truncation of a good file (a plain loop, since what a truncation
//! must give differs from reader to reader) and the fixed set of
//! [`corrupted_copies`] below, and asserts that each is read or refused with
//! an error naming the file, never a panic or an allocation beyond what the
//! file holds. Also the CPU-time reading of the timing examples
//! ([`process_cpu_seconds`]).

pub use proptest::test_runner::TestCaseError;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use std::cell::Cell;

/// Call `check` on `cases` copies of `good`, each with one to three of its
/// bytes overwritten by random values. The copies come from proptest with a
/// ChaCha generator and a fixed seed, so every run of a test tries the same
/// ones. An `Err` from `check` (for instance from `prop_assert!`) fails the
/// test: this panics with proptest's report of the copy that caused it.
/// Returns how many copies were tried (`cases`, unless `good` is empty: then
/// there is nothing to corrupt and it returns 0).
pub fn corrupted_copies(
    good: &[u8],
    cases: u32,
    check: impl Fn(&[u8]) -> Result<(), TestCaseError>,
) -> usize {
    if good.is_empty() {
        return 0;
    }
    let tried = Cell::new(0usize);
    let config = Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    };
    let mut runner =
        TestRunner::new_with_rng(config, TestRng::deterministic_rng(RngAlgorithm::ChaCha));
    let flips = proptest::collection::vec((0..good.len(), any::<u8>()), 1..4);
    let result = runner.run(&flips, |flips| {
        tried.set(tried.get() + 1);
        let mut b = good.to_vec();
        for (at, v) in flips {
            b[at] = v;
        }
        check(&b)
    });
    if let Err(e) = result {
        panic!("a corrupted copy failed the check: {e}");
    }
    tried.get()
}

/// User + system CPU seconds this process has used so far, from
/// `/proc/self/stat` (Linux, in clock ticks of 1/100 s); 0 where that file
/// cannot be read. The timing examples (`time_update`, `time_train_step`)
/// report it beside the wall clock, so a sitting on a shared machine shows
/// how much of the wall time the process actually ran.
pub fn process_cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // fields after the parenthesised command name (which may hold spaces):
    // utime and stime are the 12th and 13th of them
    let rest = stat.rfind(')').map_or("", |i| &stat[i + 1..]);
    let f: Vec<f64> = rest
        .split_whitespace()
        .map(|v| v.parse().unwrap_or(0.0))
        .collect();
    f.get(11)
        .zip(f.get(12))
        .map_or(0.0, |(u, s)| (u + s) / 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::RefCell;

    #[test]
    fn every_copy_differs_from_the_good_one_in_one_to_three_bytes() {
        let good: Vec<u8> = (0..200u32).map(|i| (i * 7 % 251) as u8).collect();
        let seen = RefCell::new(Vec::new());
        let n = corrupted_copies(&good, 300, |b| {
            prop_assert_eq!(b.len(), good.len());
            let changed = b.iter().zip(&good).filter(|(x, y)| x != y).count();
            // a random value may equal the old one, so 0 changed bytes is possible
            prop_assert!(changed <= 3, "{} bytes changed", changed);
            seen.borrow_mut().push(b.to_vec());
            Ok(())
        });
        assert_eq!(n, 300);
        let seen = seen.into_inner();
        let distinct: std::collections::BTreeSet<_> = seen.iter().collect();
        assert!(
            distinct.len() > 250,
            "only {} distinct copies",
            distinct.len()
        );
        assert!(seen.iter().any(|b| b != &good));
    }

    #[test]
    fn the_same_copies_every_run() {
        let good = b"(format_version: 3, kind: Periodic)".to_vec();
        let collect = || {
            let v = RefCell::new(Vec::new());
            corrupted_copies(&good, 50, |b| {
                v.borrow_mut().push(b.to_vec());
                Ok(())
            });
            v.into_inner()
        };
        assert_eq!(collect(), collect());
    }

    #[test]
    #[should_panic(expected = "a corrupted copy failed the check")]
    fn a_failing_check_fails_the_test() {
        corrupted_copies(b"0123456789", 20, |b| {
            prop_assert_eq!(b, b"0123456789".as_slice());
            Ok(())
        });
    }

    #[test]
    fn cpu_seconds_grow_with_work_and_never_fall() {
        let start = process_cpu_seconds();
        assert!(start >= 0.0, "{start}");
        // spin until the tick counter moves (one tick is 10 ms of CPU); the
        // wall-clock cap only bounds a broken reading, it asserts no speed
        let wall = std::time::Instant::now();
        let mut x = 1u64;
        let mut last = start;
        while last <= start && wall.elapsed().as_secs() < 60 {
            for i in 0..1_000_000u64 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(i));
            }
            let now = process_cpu_seconds();
            assert!(now >= last, "{now} after {last}");
            last = now;
        }
        assert!(
            last > start,
            "no CPU time counted after {:?}",
            wall.elapsed()
        );
    }

    #[test]
    fn nothing_to_corrupt_in_an_empty_file() {
        assert_eq!(corrupted_copies(b"", 10, |_| Ok(())), 0);
    }
}
