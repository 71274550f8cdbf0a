//! [`on_workers`]: run a small, latency-bound computation (one action from
//! one observation) on a rayon worker thread instead of the caller's.
//!
//! Why: the batch-1 kernels split one sample across the rayon threads, so one
//! forward pass is a dozen short parallel regions. Called from a thread
//! outside the pool, each region is injected into the pool while the caller
//! sleeps on a latch: every region pays for waking the workers and then the
//! caller (futex wake-ups, tens of µs each on this 2-core VM). Run on a
//! worker, the regions fork from a thread that never sleeps, and the other
//! workers are still spinning between one region and the next.

/// `f()`, run on a rayon worker of the current pool (directly when this
/// thread already is one). The result is the same as calling `f()` here:
/// only the thread that runs it changes.
pub fn on_workers<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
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
}
