//! How this process hands freed memory back to the system.
//!
//! glibc's malloc serves a request of at least its mmap threshold (128 KiB
//! at start) with a mapping of its own, returned to the system on free;
//! but each such free raises the threshold to the freed size (up to
//! 32 MiB) and the arenas' trim threshold to twice that, so after the
//! first snapshot round every later multi-megabyte buffer (encoded
//! snapshots, recorder chunks, decoded frames) comes from the per-thread
//! arenas, which then keep up to 64 MiB of freed pages each. On the default
//! job that held 70 to 100 MB beyond the live heap. Setting the threshold
//! turns that sliding off: large buffers keep their own mappings and the
//! arenas trim at 128 KiB. Default job, five runs each side by side:
//! resident 405-435 MB without, 335-348 MB with, the same wall time (issue
//! 19's note). Other allocators are left as they are.

/// Fixes glibc's mmap threshold at 1 MiB; nothing elsewhere.
pub fn return_large_buffers_to_the_system() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const THRESHOLD: libc::c_int = 1 << 20;
        // SAFETY: mallopt only sets a parameter of the allocator; it is
        // called before any other thread exists.
        let ok = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, THRESHOLD) };
        if ok != 1 {
            log::debug!("mallopt(M_MMAP_THRESHOLD) refused; freed buffers may stay resident");
        }
    }
}
