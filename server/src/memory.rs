//! Freed memory back to the system. glibc keeps the memory a burst of large requests freed
//! in its per-thread arenas (measured: resident memory stayed at the load's peak after the
//! load ended), so once the last running plan ends and the server has stayed idle for
//! [`IDLE_BEFORE_TRIM`], the free pages of every arena are handed back (`malloc_trim`).

use std::sync::Arc;
use std::time::Duration;

use crate::service::Shared;

/// How long the server must stay without a running plan before memory is trimmed.
pub const IDLE_BEFORE_TRIM: Duration = Duration::from_millis(500);

/// Waits for the server to go idle, then trims; for ever (the task is aborted at shutdown).
pub async fn trim_when_idle(shared: Arc<Shared>) {
    loop {
        shared.idle.notified().await;
        tokio::time::sleep(IDLE_BEFORE_TRIM).await;
        if shared.metrics.plans_in_flight.get() == 0 {
            // Trimming walks the heap: off the async workers.
            let _ = tokio::task::spawn_blocking(release_free_memory).await;
        }
    }
}

/// Hands the allocator's free pages back to the operating system, where the allocator can
/// (glibc); elsewhere nothing.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[expect(
        unsafe_code,
        reason = "malloc_trim is glibc's own call for returning free heap pages"
    )]
    // SAFETY: `malloc_trim` takes no pointers and only walks glibc's heap under its own
    // locks; it is safe to call from any thread at any time.
    unsafe {
        libc::malloc_trim(0);
    }
}
