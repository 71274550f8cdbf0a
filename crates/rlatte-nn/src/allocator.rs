//! [`keep_freed_memory`]: make glibc's `malloc` reuse freed tensor buffers
//! instead of handing them back to the kernel.
//!
//! By default glibc serves every allocation above its mmap threshold (at most
//! 32 MiB) with a fresh `mmap` and unmaps it on free. A training step allocates
//! and frees dozens of 5–33 MB tensors (one `[128, 32, 35, 35]` f32 map is
//! 20 MB), so every one of them was re-faulted page by page, a sizeable share
//! of an R-LAtte update spent in kernel page-fault code (figures in
//! docs/benchmarks.md, "Why the kernels are built as they are"). With mmap off and trimming disabled, freed
//! buffers go back to the heap and the next tensor of that size reuses them.
//! The price is that the process keeps its peak heap, which a training run
//! reaches in its first updates anyway.
//!
//! This changes process-wide allocator settings, so the library never calls it
//! itself: binaries do (the `rlatte` CLI and the benches), once, at start-up.

/// Configure glibc's allocator to keep freed memory for reuse (no mmap for
/// large blocks, no trimming of the heap top). Returns whether the settings
/// were applied: `false` on targets without glibc, where it does nothing.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: `mallopt` only changes allocator parameters; glibc allows it
        // at any time, from any thread
        unsafe {
            let no_mmap = libc::mallopt(libc::M_MMAP_MAX, 0) == 1;
            let no_trim = libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1;
            let pad = libc::mallopt(libc::M_TOP_PAD, 64 << 20) == 1;
            no_mmap && no_trim && pad
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn applies_on_glibc_and_large_buffers_still_work() {
        let applied = super::keep_freed_memory();
        assert_eq!(applied, cfg!(all(target_os = "linux", target_env = "gnu")));
        // a large allocation, freed and made again, is intact
        for round in 0..3u8 {
            let v = vec![round; 40 << 20];
            assert!(v.iter().all(|&x| x == round));
        }
    }
}
