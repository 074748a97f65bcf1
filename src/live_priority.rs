//! Live mode: the stream first.
//!
//! In a live run the camera's path (ingest, tracker, allocator, recorder)
//! must keep up with the stream; training and rendering take what is left
//! (the trainer trains, and the renderer renders its rounds, in the gaps
//! between frames). Both compute on rayon's global pool, which has a
//! thread per core, so they would otherwise take the cores the tracker
//! needs. In live mode the pool's threads run at nice +10 (on Linux a
//! thread's own priority), which leaves the stream's threads the CPU
//! whenever they have work and the fields all of it otherwise. Lockstep
//! runs are paced by their slowest stage anyway and are left as they are.

/// How much lower than the stream's threads the field's threads run.
const NICE: i32 = 10;

/// Builds rayon's global pool with its threads below the stream's
/// priority. Call before any rayon work; a pool already built is kept.
pub fn field_threads_below_the_stream() {
    let built = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("field-{i}"))
        .start_handler(|_| lower_this_thread())
        .build_global();
    if let Err(e) = built {
        log::debug!("rayon's pool was built before live mode could lower its priority: {e}");
    }
}

fn lower_this_thread() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: setpriority only sets the scheduling priority of the
        // calling thread (`who` = 0 is the caller on Linux).
        let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, NICE) };
        if r != 0 {
            log::debug!("setpriority(+{NICE}) refused: the field's threads keep the stream's priority");
        }
    }
}
