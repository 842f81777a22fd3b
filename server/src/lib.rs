//! The grasp planning gRPC service (`grasp.v1.GraspPlanner`), as a library so that the
//! `grasp-server` binary and the benchmark start the very same server.
//!
//! Handlers only convert and call `grasp_planner`; conversion errors become
//! `INVALID_ARGUMENT` in `error.rs`. Around them: health (`grpc.health.v1`), reflection (v1
//! and v1alpha), a tower layer for per-RPC metrics, `/metrics` `/live` `/ready` on an admin
//! port, bounded work (message size, points, concurrent and queued plans) and graceful
//! shutdown. The planner must never learn of any of this.

pub mod admin;
pub mod admission;
pub mod catalogue;
pub mod config;
pub mod error;
pub mod memory;
pub mod metrics;
pub mod priority;
pub mod service;

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;
use grasp_proto::v1::grasp_planner_server::GraspPlannerServer;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;

pub use config::Config;
use service::{GraspService, Shared};

/// The addresses a started server is bound to.
#[derive(Debug, Clone, Copy)]
pub struct Bound {
    /// gRPC.
    pub grpc: SocketAddr,
    /// Admin HTTP.
    pub admin: SocketAddr,
}

/// Binds `--listen` and `--metrics-listen`.
async fn bind(config: &Config) -> anyhow::Result<(TcpListener, TcpListener, Bound)> {
    let grpc_listener = TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("binding --listen {}", config.listen))?;
    let admin_listener = TcpListener::bind(config.metrics_listen)
        .await
        .with_context(|| format!("binding --metrics-listen {}", config.metrics_listen))?;
    let bound = Bound {
        grpc: grpc_listener.local_addr()?,
        admin: admin_listener.local_addr()?,
    };
    Ok((grpc_listener, admin_listener, bound))
}

/// The gRPC listener's connections, each with Nagle's algorithm off (`TCP_NODELAY`). A reply's
/// headers, message and trailers leave as small writes, and with Nagle on, the last of them
/// waits for the client's delayed acknowledgement: about 9 ms on every other call, measured
/// on loopback. tonic's own `tcp_nodelay` does not apply to a listener it is handed.
fn incoming(listener: TcpListener) -> TcpIncoming {
    TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// Validates `config`, binds both ports, reports them through `on_bound`, and serves until
/// `shutdown` resolves; then health turns `NOT_SERVING`, `/ready` 503, new plans `UNAVAILABLE`,
/// and after the drain delay in-flight calls get the grace period to finish.
pub async fn run(
    config: Config,
    on_bound: impl FnOnce(Bound),
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate()?;
    priority::init_plan_threads();
    let tls = config.tls()?;
    let catalogue = catalogue::Catalogue::load(config.grippers_dir.as_deref())?;
    let shared = Arc::new(Shared::new(&config, catalogue, open_models(&config)?));
    let (grpc_listener, admin_listener, bound) = bind(&config).await?;
    tracing::info!(grpc = %bound.grpc, admin = %bound.admin, grippers = %shared.catalogue.names(), plan_slots = config.plan_slots(), tls = config.tls_cert.is_some(), mutual_tls = config.tls_client_ca.is_some(), config = ?config, "grasp-server listening");

    spawn_model_watch(&shared, config.models_poll_s);
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<GraspPlannerServer<GraspService>>()
        .await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(grasp_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(grasp_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let planner = GraspPlannerServer::new(GraspService::new(shared.clone()))
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes);

    let admin =
        tokio::spawn(axum::serve(admin_listener, admin::router(shared.clone())).into_future());
    let trimmer = tokio::spawn(memory::trim_when_idle(shared.clone()));
    on_bound(bound);

    // Shutdown, step by step: announce `NOT_SERVING`, keep serving for the drain delay, then
    // stop accepting and let in-flight calls finish within the grace period.
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let (closing_tx, closing_rx) = tokio::sync::watch::channel(false);
    let drain = {
        let shared = shared.clone();
        let health = health.clone();
        let drain_delay = Duration::from_secs_f64(config.drain_delay_s);
        async move {
            shutdown.await;
            tracing::info!(
                drain_delay_s = drain_delay.as_secs_f64(),
                "shutting down: health NOT_SERVING"
            );
            shared.draining.store(true, Ordering::Release);
            health
                .set_not_serving::<GraspPlannerServer<GraspService>>()
                .await;
            health
                .set_service_status("", ServingStatus::NotServing)
                .await;
            tokio::time::sleep(drain_delay).await;
            // Health watches end now: they would otherwise hold the grace period open.
            let _ = closing_tx.send(true);
            let _ = stop_tx.send(());
        }
    };
    tokio::spawn(drain);
    // HTTP/2 flow-control windows sized for multi-megabyte clouds: with the protocol's 64 KiB
    // default, a 5 MB request waits on a window update every 64 KiB.
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder
            .tls_config(tls)
            .context("--tls-cert/--tls-key/--tls-client-ca: not a usable certificate and key")?;
    }
    let serve = builder
        .initial_stream_window_size(Some(grasp_proto::H2_STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(grasp_proto::H2_CONNECTION_WINDOW_BYTES))
        .layer(metrics::MetricsLayer::new(
            shared.metrics.clone(),
            closing_rx,
            config.max_message_bytes,
        ))
        .layer(admission::AdmissionLayer::new(shared.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(planner)
        .serve_with_incoming_shutdown(incoming(grpc_listener), async {
            let _ = stop_rx.await;
        });
    let mut serve = std::pin::pin!(serve);
    let grace = Duration::from_secs_f64(config.shutdown_grace_s);
    let result = tokio::select! {
        r = &mut serve => r.context("gRPC server failed"),
        () = async {
            while !shared.draining.load(Ordering::Acquire) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            tokio::time::sleep(Duration::from_secs_f64(config.drain_delay_s) + grace).await;
        } => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "calls still open after the grace period; closing them");
            Ok(())
        }
    };
    admin.abort();
    trimmer.abort();
    tracing::info!("grasp-server stopped");
    result
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM; only Ctrl-C stops the server");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
}

/// The models of `--models-dir`, if given: an unreadable directory stops the start, a file
/// that fails to load is logged.
fn open_models(config: &Config) -> anyhow::Result<Option<grasp_learned::ModelRegistry>> {
    let Some(dir) = &config.models_dir else {
        return Ok(None);
    };
    let (models, report) = grasp_learned::ModelRegistry::open(dir)
        .with_context(|| format!("--models-dir {}", dir.display()))?;
    log_models(&report);
    Ok(Some(models))
}

/// Logs what a look at `--models-dir` changed; a file that failed to load is an error, and the
/// gripper's previous model (if any) keeps serving.
fn log_models(report: &grasp_learned::registry::Refresh) {
    for name in &report.loaded {
        tracing::info!(gripper = %name, "learned model loaded");
    }
    for name in &report.removed {
        tracing::info!(gripper = %name, "learned model removed");
    }
    for (path, e) in &report.failed {
        tracing::error!(file = %path.display(), error = %e, "learned model refused; the previous model, if any, keeps serving");
    }
}

/// With `--models-dir`, watches it in the background.
fn spawn_model_watch(shared: &Arc<Shared>, period_s: f64) {
    if shared.models.is_some() {
        tokio::spawn(watch_models(shared.clone(), period_s));
    }
}

/// Looks at `--models-dir` every `period_s` (on a blocking thread: a load parses a graph).
async fn watch_models(shared: Arc<Shared>, period_s: f64) {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(period_s));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.tick().await;
    loop {
        tick.tick().await;
        let shared = shared.clone();
        let report = tokio::task::spawn_blocking(move || {
            shared
                .models
                .as_ref()
                .map(grasp_learned::ModelRegistry::refresh)
        })
        .await;
        match report {
            Ok(Some(Ok(report))) => log_models(&report),
            Ok(Some(Err(e))) => tracing::error!(error = %e, "cannot read --models-dir"),
            Ok(None) => return,
            Err(e) => tracing::error!(error = %e, "model refresh failed"),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, reason = "test set-up")]

    use tokio_stream::StreamExt;

    use super::*;

    /// Replies are not held back by Nagle's algorithm: every accepted connection has
    /// `TCP_NODELAY` set.
    #[tokio::test]
    async fn accepted_connections_send_without_delay() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let mut connections = incoming(listener);
        let _client = tokio::net::TcpStream::connect(addr).await.unwrap();
        let accepted = connections.next().await.unwrap().unwrap();
        assert!(accepted.nodelay().unwrap());
    }
}
