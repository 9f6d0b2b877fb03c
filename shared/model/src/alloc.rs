//! glibc's allocator, tuned for training.
//!
//! A training sample allocates and frees hundreds of tensors of 1-12 MB (im2col columns,
//! shifted planes, their gradients). glibc serves blocks above its mmap threshold (128 KiB
//! at start, raised on the fly up to 32 MiB) with a fresh `mmap` each, and it returns the
//! top of its heap to the kernel once more than the trim threshold is free. Either way the
//! next tensor of the same size lands on pages the kernel must fault in and zero again: in
//! a `perf` profile of `occ bench train` that page-fault path (`clear_page_erms`,
//! `exc_page_fault`, the vma bookkeeping) was about a tenth of the samples.
//! [`keep_freed_memory`] serves every block below 32 MiB from the heap and keeps up to
//! 1 GiB of it free (BENCHMARKS.md, "The allocator"). The memory a run holds is then its
//! peak, which a trainer reaches in its first sample anyway.

/// The largest mmap threshold glibc accepts on 64-bit targets (`DEFAULT_MMAP_THRESHOLD_MAX`).
pub const MMAP_THRESHOLD_BYTES: i32 = 32 * 1024 * 1024;

/// Free heap top glibc keeps before it trims.
pub const TRIM_THRESHOLD_BYTES: i32 = 1024 * 1024 * 1024;

/// Sets glibc's mmap and trim thresholds for training ([`MMAP_THRESHOLD_BYTES`],
/// [`TRIM_THRESHOLD_BYTES`]); call it once, early, in a training process. Returns whether
/// both were taken (always false off glibc, where nothing is changed).
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets two of the allocator's parameters; it takes the
        // allocator's own lock and is sound to call at any time from any thread.
        let mmap = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) };
        // SAFETY: as above.
        let trim = unsafe { libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) };
        mmap == 1 && trim == 1
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_both_thresholds() {
        assert!(super::keep_freed_memory());
    }
}
