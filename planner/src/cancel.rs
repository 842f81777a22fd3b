//! Stopping long work early: a flag the caller raises (the client went away) and an optional
//! deadline, checked by every expensive phase (normal estimation, planning) between chunks of
//! work, so that a request never holds a worker past either.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Why work was stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// The caller asked ([`Cancel::cancel`]).
    Cancelled,
    /// The deadline passed.
    DeadlineExceeded,
}

/// A cancellation flag and an optional deadline; shared by reference between the caller and
/// the worker (`Sync`).
#[derive(Debug, Default)]
pub struct Cancel {
    requested: AtomicBool,
    deadline: Option<Instant>,
}

impl Cancel {
    /// Never stops unless [`Cancel::cancel`] is called.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Stops at `deadline` (monotonic clock), or earlier when cancelled.
    #[must_use]
    pub fn with_deadline(deadline: Option<Instant>) -> Self {
        Self {
            requested: AtomicBool::new(false),
            deadline,
        }
    }

    /// Asks the work to stop.
    pub fn cancel(&self) {
        self.requested.store(true, Ordering::Relaxed);
    }

    /// The deadline, if there is one.
    #[must_use]
    pub fn deadline(&self) -> Option<Instant> {
        self.deadline
    }

    /// Whether the work must stop, and why.
    #[must_use]
    pub fn check(&self) -> Option<Stopped> {
        if self.requested.load(Ordering::Relaxed) {
            Some(Stopped::Cancelled)
        } else if self.deadline.is_some_and(|d| Instant::now() >= d) {
            Some(Stopped::DeadlineExceeded)
        } else {
            None
        }
    }
}
