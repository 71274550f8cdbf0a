//! [`on_workers`]: run a small, latency-bound computation (one action from
//! one observation) on a rayon worker thread instead of the caller's.
//!
//! Why: the batch-1 kernels split one sample across the rayon threads, so one
//! forward pass is a dozen short parallel regions. Called from a thread
//! outside the pool, each region is injected into the pool while the caller
//! sleeps on a latch: every region pays for waking the workers and then the
//! caller (futex wake-ups, tens of µs each on this 2-core VM). Run on a
//! worker, the regions fork from a thread that never sleeps, and the other
//! workers are kept awake between one region and the next.

use std::sync::atomic::{AtomicBool, Ordering};

/// `f()`, run on a rayon worker of the current pool (directly when this
/// thread already is one). The result is the same as calling `f()` here:
/// only the thread that runs it changes.
///
/// While `f` runs, the pool's other workers stay awake: each runs a helper
/// that takes pending work from the pool (`rayon::yield_now`) until `f`
/// returns, as OpenMP's threads spin between parallel regions, so a
/// parallel region after a sequential stretch does not wait for a worker to
/// be woken.
pub fn on_workers<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let done = AtomicBool::new(false);
    rayon::scope(|s| {
        let (owner, done) = (rayon::current_thread_index(), &done);
        for _ in 1..rayon::current_num_threads() {
            s.spawn(move |_| {
                // the thread running `f` must not wait for `f` here (that
                // would never end): a helper it picks up itself returns
                if rayon::current_thread_index() == owner {
                    return;
                }
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        // the helpers stop when `f` returns or unwinds (a panic in `f` must
        // not leave them spinning, or the scope would never end)
        let _stop = Stop(done);
        f()
    })
}

/// Sets the flag when dropped.
struct Stop<'a>(&'a AtomicBool);

impl Drop for Stop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_on_a_worker_and_returns_the_value() {
        let (inside, value) = on_workers(|| (rayon::current_thread_index().is_some(), 41 + 1));
        assert!(inside);
        assert_eq!(value, 42);
        // nested: already on a worker, runs in place
        let nested = on_workers(|| on_workers(rayon::current_thread_index));
        assert!(nested.is_some());
    }

    #[test]
    fn parallel_work_inside_gives_the_sequential_result() {
        use rayon::prelude::*;
        let v: Vec<u64> = (0..100_000).collect();
        let want: u64 = v.iter().map(|x| x * x % 7).sum();
        for _ in 0..20 {
            let got = on_workers(|| v.par_iter().map(|x| x * x % 7).sum::<u64>());
            assert_eq!(got, want);
        }
    }

    #[test]
    fn a_panic_inside_reaches_the_caller_and_the_pool_still_works() {
        let r = std::panic::catch_unwind(|| on_workers(|| panic!("inside")));
        assert!(r.is_err());
        assert_eq!(on_workers(|| 7), 7);
    }
}
