//! The allocator's tuning for the models' memory pattern. The binaries
//! allocate through mimalloc (the `v2x` crate's global allocator); a
//! training step or a frame frees and reallocates the same hundreds of
//! megabytes of tensors, and mimalloc by default hands freed memory back to
//! the OS a second later (mimalloc 3's purge delay; 10 ms in mimalloc 2),
//! so later steps touch pages the kernel must zero again (~10% of a
//! training step, docs/benchmarks.md).

/// mimalloc's `mi_option_purge_delay` (its position in `mi_option_e` of
/// mimalloc.h, the same in mimalloc 2 and 3).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Environment variable through which mimalloc reads the purge delay itself;
/// when it is set, its value stands (so the old behaviour can be measured).
pub const PURGE_DELAY_VAR: &str = "MIMALLOC_PURGE_DELAY";

/// Makes mimalloc keep the memory a process frees instead of returning it
/// to the OS (purge delay -1, "never"), unless [`PURGE_DELAY_VAR`] is set.
/// The price is a resident size that stays at the process's peak. Only has
/// an effect where mimalloc is the allocator.
pub fn keep_freed_memory() {
    if std::env::var_os(PURGE_DELAY_VAR).is_none() {
        // SAFETY: mi_option_set only stores an option value; -1 is the
        // documented "never purge".
        #[allow(unsafe_code)]
        unsafe {
            libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1)
        };
    }
}

/// mimalloc's current purge delay, milliseconds (-1: never).
pub fn purge_delay_ms() -> i64 {
    // SAFETY: reads an option value.
    #[allow(unsafe_code)]
    let v = unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) };
    v as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn freed_memory_is_kept_unless_the_environment_says_otherwise() {
        if std::env::var_os(PURGE_DELAY_VAR).is_some() {
            return;
        }
        // 1000 ms is mimalloc 3's default purge delay (10 ms mimalloc 2's),
        // which no neighbouring option has: the index is the purge delay's.
        let before = purge_delay_ms();
        assert!(
            [1000, 10, -1].contains(&before),
            "option {MI_OPTION_PURGE_DELAY} reads {before}"
        );
        keep_freed_memory();
        assert_eq!(purge_delay_ms(), -1);
    }
}
