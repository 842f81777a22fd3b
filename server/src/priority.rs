//! Planning runs below the server's own threads in the CPU scheduler: a plan may keep every
//! core busy for seconds, and meanwhile the async workers must still answer health checks,
//! shed calls on their headers and read uploads at once. The threads that plan (rayon's
//! pool, and the blocking thread a plan runs on) take a higher nice value; the async workers
//! keep the process's own. Only lowering a priority is asked for, which needs no privilege.

/// The nice value of planning threads (the process's async workers keep theirs, normally 0).
pub const PLAN_THREAD_NICE: i32 = 10;

/// Lowers the calling thread's CPU priority to [`PLAN_THREAD_NICE`] (on Linux the nice value
/// is per thread); elsewhere nothing. A refusal leaves the thread as it was.
pub fn lower_this_thread() {
    #[cfg(target_os = "linux")]
    #[expect(
        unsafe_code,
        reason = "setpriority is the system's call for a thread's nice value"
    )]
    // SAFETY: `setpriority` takes no pointers; `who` = 0 names the calling thread.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, PLAN_THREAD_NICE);
    }
}

/// Builds rayon's global pool (the planner's ISF batches) with its threads at the planning
/// priority; one thread per core as rayon's default. Where the pool already exists (the
/// server started in a process that planned before), it is left as it is, and says so.
pub fn init_plan_threads() {
    let built = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("plan-{i}"))
        .start_handler(|_| lower_this_thread())
        .build_global();
    if let Err(e) = built {
        tracing::debug!(error = %e, "rayon's pool already exists; its threads keep their priority");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nice_of_this_thread() -> i32 {
        // /proc/thread-self/stat: field 19 is the nice value (after the parenthesised name).
        let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
        let after_name = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
        after_name
            .split_whitespace()
            .nth(16)
            .and_then(|v| v.parse().ok())
            .unwrap_or(i32::MIN)
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_planning_thread_runs_below_the_others() {
        let before = nice_of_this_thread();
        let lowered = std::thread::spawn(|| {
            lower_this_thread();
            nice_of_this_thread()
        })
        .join()
        .unwrap_or(i32::MIN);
        assert_eq!(lowered, PLAN_THREAD_NICE.max(before));
        // Only the calling thread moved.
        assert_eq!(nice_of_this_thread(), before);
    }
}
