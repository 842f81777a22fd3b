//! The admin HTTP port ([`grasp_ops`]): `/metrics` (Prometheus text), `/live` (the process
//! answers) and `/ready` (503 once draining, so load balancers stop sending work).

use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::Router;

use crate::service::Shared;

/// The admin port's routes: `/metrics` (Prometheus text), `/live` and `/ready` (503 while
/// draining).
pub fn router(shared: Arc<Shared>) -> Router {
    grasp_ops::router(shared)
}

impl grasp_ops::Admin for Shared {
    fn exposition(&self) -> String {
        self.metrics.encode()
    }

    fn ready(&self) -> Result<(), String> {
        if self.draining.load(Ordering::Acquire) {
            Err("draining".into())
        } else {
            Ok(())
        }
    }
}
