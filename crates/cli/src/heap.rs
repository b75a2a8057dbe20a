//! The process's heap policy: large blocks stay in the heap.
//!
//! glibc serves a block above its mmap threshold (128 KiB, raised dynamically up to 32 MiB) with
//! a fresh `mmap` and returns it to the kernel on `free`; it also trims the top of the heap
//! once more than a threshold is free there. The networks allocate activations of 10–80 MB on
//! every image (conv1a's output at 640x480 is 19.7 MB in uint8, 78.6 MB in f32), so each
//! forward pass page-faults them back in and the kernel zeroes every page: `clear_page_erms`
//! was 12 % of the samples of `perf record ssp bench extract --precisions int8`. With mmap off
//! (`M_MMAP_MAX = 0`) and the trim threshold at 2 GiB, a freed activation is reused by the next
//! image: int8 at 640x480 went from 46–54 ms to 37 ms a pass (docs/RESULTS.md, "Session 6:
//! int8"). The cost is that the heap keeps its peak size until the process ends.
//!
//! Set before anything allocates much; a user who sets glibc's own `MALLOC_MMAP_MAX_` or
//! `MALLOC_TRIM_THRESHOLD_` keeps his values, and `SSP_GLIBC_HEAP=default` keeps glibc's.

use std::sync::atomic::{AtomicBool, Ordering};

/// Environment variable that turns the policy off (`default`).
pub const POLICY_VAR: &str = "SSP_GLIBC_HEAP";

/// The glibc environment variables of the same settings; the benchmark hands them to the
/// Python reference so that both sides run under the same heap policy.
pub const GLIBC_VARS: [(&str, &str); 2] = [
    ("MALLOC_MMAP_MAX_", "0"),
    ("MALLOC_TRIM_THRESHOLD_", "2147483647"),
];

static APPLIED: AtomicBool = AtomicBool::new(false);

/// Applies the policy; returns whether it did.
pub fn keep_large_blocks() -> bool {
    let user_set = GLIBC_VARS
        .iter()
        .any(|(k, _)| std::env::var_os(k).is_some());
    if user_set || std::env::var(POLICY_VAR).is_ok_and(|v| v == "default") {
        return false;
    }
    let done = apply();
    APPLIED.store(done, Ordering::Relaxed);
    done
}

/// Whether [`keep_large_blocks`] set the policy in this process (a child process started
/// with [`GLIBC_VARS`] in its environment gets the same one).
pub fn applied() -> bool {
    APPLIED.load(Ordering::Relaxed)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only sets allocator parameters; called before other threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}
