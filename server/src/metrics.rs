//! Prometheus metrics, and the one tower layer that records per-RPC latency and status
//! codes. It also answers calls whose deadline has already passed with `DEADLINE_EXCEEDED`
//! before any work (or body decoding) is done.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::error::ServiceError;

/// Labels of a finished RPC.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RpcLabels {
    /// Fully qualified service, e.g. `grasp.v1.GraspPlanner`.
    pub grpc_service: String,
    /// Method, e.g. `PlanGrasps`.
    pub grpc_method: String,
}

/// Labels of a finished RPC with its status code.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CodeLabels {
    /// Fully qualified service.
    pub grpc_service: String,
    /// Method.
    pub grpc_method: String,
    /// Status code name, e.g. `OK`, `INVALID_ARGUMENT`.
    pub grpc_code: String,
}

/// Labels of a shed plan.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ShedLabels {
    /// `overloaded` or `draining`.
    pub reason: String,
}

/// Every metric the server exports.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    handled: Family<CodeLabels, Counter>,
    handling_seconds: Family<RpcLabels, Histogram>,
    /// Points per planning request.
    pub request_points: Histogram,
    /// Decode (+ normal estimation) time per planning request, seconds.
    pub prepare_seconds: Histogram,
    /// ISF runs over all plans.
    pub isf_runs: Counter,
    /// Grasps returned over all plans.
    pub grasps_returned: Counter,
    /// Plans running now.
    pub plans_in_flight: Gauge,
    /// Plans admitted and waiting for a slot.
    pub plans_queued: Gauge,
    /// Bytes of planning-request bodies held by admitted calls.
    pub request_bytes_in_flight: Gauge,
    /// Plans refused by load shedding.
    pub plans_shed: Family<ShedLabels, Counter>,
    /// Learned plans whose model gave no starts (the bandit planned alone).
    pub model_failures: Counter,
}

/// When a call's headers arrived, stamped by [`MetricsLayer`] into the request's extensions
/// before the body is read: deadlines count from here, so upload and decode are deducted.
#[derive(Debug, Clone, Copy)]
pub struct Arrival(pub Instant);

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// A fresh registry with every metric registered.
    #[must_use]
    pub fn new() -> Self {
        let mut registry = Registry::default();
        let handled = Family::<CodeLabels, Counter>::default();
        registry.register(
            "grpc_server_handled",
            "RPCs completed, by method and status code",
            handled.clone(),
        );
        let handling_seconds = Family::<RpcLabels, Histogram>::new_with_constructor(
            (|| Histogram::new(exponential_buckets(0.000_5, 2.0, 16))) as fn() -> Histogram,
        );
        registry.register(
            "grpc_server_handling_seconds",
            "RPC latency until the last byte of the reply",
            handling_seconds.clone(),
        );
        let request_points = Histogram::new(exponential_buckets(1000.0, 2.0, 12));
        registry.register(
            "grasp_request_points",
            "Points per planning request",
            request_points.clone(),
        );
        let prepare_seconds = Histogram::new(exponential_buckets(0.000_5, 2.0, 14));
        registry.register(
            "grasp_prepare_seconds",
            "Time to decode a request's cloud (and estimate its normals if missing); the planner indexes the points off the declared bin within planning",
            prepare_seconds.clone(),
        );
        let isf_runs = Counter::default();
        registry.register(
            "grasp_isf_runs",
            "ISF runs over all plans",
            isf_runs.clone(),
        );
        let grasps_returned = Counter::default();
        registry.register(
            "grasp_grasps_returned",
            "Grasps returned over all plans",
            grasps_returned.clone(),
        );
        let plans_in_flight = Gauge::default();
        registry.register(
            "grasp_plans_in_flight",
            "Plans running now",
            plans_in_flight.clone(),
        );
        let plans_queued = Gauge::default();
        registry.register(
            "grasp_plans_queued",
            "Plans admitted and waiting for a plan slot",
            plans_queued.clone(),
        );
        let request_bytes_in_flight = Gauge::default();
        registry.register(
            "grasp_request_bytes_in_flight",
            "Bytes of planning-request bodies held by admitted calls (bounded by --max-inflight-bytes)",
            request_bytes_in_flight.clone(),
        );
        let plans_shed = Family::<ShedLabels, Counter>::default();
        registry.register(
            "grasp_plans_shed",
            "Plans refused by load shedding",
            plans_shed.clone(),
        );
        // Every reason from the start, so that a rate over the series exists before the first
        // shed.
        for reason in SHED_REASONS {
            drop(plans_shed.get_or_create(&ShedLabels {
                reason: (*reason).to_owned(),
            }));
        }
        let model_failures = Counter::default();
        registry.register(
            "grasp_model_failures",
            "Learned plans whose model gave no starts (the region too large for it, an inference error); the bandit planned them alone",
            model_failures.clone(),
        );
        registry.register_collector(Box::new(grasp_ops::ProcessCollector));
        Self {
            registry,
            handled,
            handling_seconds,
            request_points,
            prepare_seconds,
            isf_runs,
            grasps_returned,
            plans_in_flight,
            plans_queued,
            request_bytes_in_flight,
            plans_shed,
            model_failures,
        }
    }

    /// The text exposition (`OpenMetrics`).
    #[must_use]
    pub fn encode(&self) -> String {
        grasp_ops::encode(&self.registry)
    }

    /// The classic Prometheus text format (0.0.4), for scrapers and tools that ask for it
    /// (`Accept: text/plain`): see [`grasp_ops::openmetrics_to_classic`].
    #[must_use]
    pub fn encode_classic(&self) -> String {
        grasp_ops::openmetrics_to_classic(&self.encode())
    }

    /// Counts a shed plan; `reason` is one of [`SHED_REASONS`].
    pub fn shed(&self, reason: &str) {
        self.plans_shed
            .get_or_create(&ShedLabels {
                reason: reason.to_owned(),
            })
            .inc();
    }

    fn record(&self, rpc: &RpcLabels, code: tonic::Code, elapsed: Duration) {
        self.handling_seconds
            .get_or_create(rpc)
            .observe(elapsed.as_secs_f64());
        let labels = CodeLabels {
            grpc_service: rpc.grpc_service.clone(),
            grpc_method: rpc.grpc_method.clone(),
            grpc_code: code_name(code).to_owned(),
        };
        self.handled.get_or_create(&labels).inc();
        tracing::debug!(service = %rpc.grpc_service, method = %rpc.grpc_method, code = code_name(code), elapsed_ms = elapsed.as_secs_f64() * 1e3, "rpc finished");
    }
}

/// Why a plan may be shed: every slot and queue place taken, the server draining, or the
/// bodies in flight over `--max-inflight-bytes`.
pub const SHED_REASONS: &[&str] = &["overloaded", "draining", "request_bytes"];

/// The canonical upper-case name of a status code.
#[must_use]
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code as C;
    match code {
        C::Ok => "OK",
        C::Cancelled => "CANCELLED",
        C::Unknown => "UNKNOWN",
        C::InvalidArgument => "INVALID_ARGUMENT",
        C::DeadlineExceeded => "DEADLINE_EXCEEDED",
        C::NotFound => "NOT_FOUND",
        C::AlreadyExists => "ALREADY_EXISTS",
        C::PermissionDenied => "PERMISSION_DENIED",
        C::ResourceExhausted => "RESOURCE_EXHAUSTED",
        C::FailedPrecondition => "FAILED_PRECONDITION",
        C::Aborted => "ABORTED",
        C::OutOfRange => "OUT_OF_RANGE",
        C::Unimplemented => "UNIMPLEMENTED",
        C::Internal => "INTERNAL",
        C::Unavailable => "UNAVAILABLE",
        C::DataLoss => "DATA_LOSS",
        C::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Parses a `grpc-timeout` header value (`<digits><H|M|S|m|u|n>`).
#[must_use]
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The client's remaining time, from the request headers.
#[must_use]
pub fn request_timeout(headers: &http::HeaderMap) -> Option<Duration> {
    headers
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

/// A deadline shorter than this cannot be met by any plan: answered `DEADLINE_EXCEEDED` at once.
pub const MIN_DEADLINE: Duration = Duration::from_millis(1);

/// The tower layer: latency histogram and status-code counter per RPC (abandoned calls
/// included), the [`Arrival`] stamp, `RESOURCE_EXHAUSTED` for an oversize message, and the
/// end of health `Watch` streams once the server closes.
#[derive(Debug, Clone)]
pub struct MetricsLayer {
    metrics: Arc<Metrics>,
    closing: tokio::sync::watch::Receiver<bool>,
    max_message_bytes: usize,
}

impl MetricsLayer {
    /// A layer recording into `metrics`; open health `Watch` streams end when `closing`
    /// turns true; `max_message_bytes` is named in the oversize error.
    #[must_use]
    pub fn new(
        metrics: Arc<Metrics>,
        closing: tokio::sync::watch::Receiver<bool>,
        max_message_bytes: usize,
    ) -> Self {
        Self {
            metrics,
            closing,
            max_message_bytes,
        }
    }
}

impl<S> tower::Layer<S> for MetricsLayer {
    type Service = MetricsService<S>;
    fn layer(&self, inner: S) -> Self::Service {
        MetricsService {
            inner,
            metrics: self.metrics.clone(),
            closing: self.closing.clone(),
            max_message_bytes: self.max_message_bytes,
        }
    }
}

/// The service [`MetricsLayer`] wraps around the router.
#[derive(Debug, Clone)]
pub struct MetricsService<S> {
    inner: S,
    metrics: Arc<Metrics>,
    closing: tokio::sync::watch::Receiver<bool>,
    max_message_bytes: usize,
}

/// The health service's long-lived stream, ended at shutdown.
const HEALTH_WATCH_PATH: &str = "/grpc.health.v1.Health/Watch";

/// Records a call whose handler future is dropped before it answered: the client went away
/// (`CANCELLED`) or its deadline fired (`DEADLINE_EXCEEDED`).
struct Unanswered {
    armed: Option<(Arc<Metrics>, RpcLabels)>,
    start: Instant,
    timeout: Option<Duration>,
}

impl Drop for Unanswered {
    fn drop(&mut self) {
        if let Some((metrics, rpc)) = self.armed.take() {
            let elapsed = self.start.elapsed();
            let code = if self.timeout.is_some_and(|t| elapsed >= t) {
                tonic::Code::DeadlineExceeded
            } else {
                tonic::Code::Cancelled
            };
            metrics.record(&rpc, code, elapsed);
        }
    }
}

type BoxFuture<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

impl<S, B> tower::Service<http::Request<B>> for MetricsService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Send
        + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let start = Instant::now();
        req.extensions_mut().insert(Arrival(start));
        let timeout = request_timeout(req.headers());
        let closing = (req.uri().path() == HEALTH_WATCH_PATH).then(|| {
            let mut closing = self.closing.clone();
            Box::pin(async move {
                // A dropped sender also ends the stream: the server is gone.
                let _ = closing.wait_for(|c| *c).await;
            }) as Pin<Box<dyn Future<Output = ()> + Send>>
        });
        let max_message_bytes = self.max_message_bytes;
        let (grpc_service, grpc_method) =
            match req.uri().path().trim_start_matches('/').split_once('/') {
                Some((s, m)) => (s.to_owned(), m.to_owned()),
                None => (req.uri().path().to_owned(), String::new()),
            };
        let rpc = RpcLabels {
            grpc_service,
            grpc_method,
        };
        let metrics = self.metrics.clone();
        if request_timeout(req.headers()).is_some_and(|t| t < MIN_DEADLINE) {
            let status: tonic::Status = ServiceError::DeadlinePassed.into();
            metrics.record(&rpc, status.code(), start.elapsed());
            return Box::pin(std::future::ready(Ok(status.into_http())));
        }
        let fut = self.inner.call(req);
        Box::pin(async move {
            let mut unanswered = Unanswered {
                armed: Some((metrics.clone(), rpc.clone())),
                start,
                timeout,
            };
            let mut res = fut.await?;
            unanswered.armed = None;
            oversize_is_resource_exhausted(&mut res, max_message_bytes);
            // A trailers-only reply (every error, and some empty streams) carries the status
            // in its headers; otherwise it comes in the trailers at the end of the body.
            let header_code = res
                .headers()
                .get("grpc-status")
                .map(|v| tonic::Code::from_bytes(v.as_bytes()));
            let (parts, body) = res.into_parts();
            let recorder = Recorder {
                metrics,
                rpc,
                start,
                code: header_code,
            };
            Ok(http::Response::from_parts(
                parts,
                tonic::body::Body::new(RecordingBody {
                    inner: body,
                    recorder,
                    closing,
                    closed: false,
                    max_message_bytes,
                }),
            ))
        })
    }
}

/// Records the RPC once, when the reply body is dropped: after the trailers, or earlier
/// when the client goes away (counted as `CANCELLED`).
struct Recorder {
    metrics: Arc<Metrics>,
    rpc: RpcLabels,
    start: Instant,
    code: Option<tonic::Code>,
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.metrics.record(
            &self.rpc,
            self.code.unwrap_or(tonic::Code::Cancelled),
            self.start.elapsed(),
        );
    }
}

/// tonic answers a message over `max_decoding_message_size` with `OUT_OF_RANGE` ("decoded
/// message length too large"); gRPC servers use `RESOURCE_EXHAUSTED` for it, and the client
/// needs to know which limit: rewrite that status, in the headers of a trailers-only reply or
/// in the trailers.
fn oversize_is_resource_exhausted<B>(res: &mut http::Response<B>, max_message_bytes: usize) {
    rewrite_oversize(res.headers_mut(), max_message_bytes);
}

fn rewrite_oversize(headers: &mut http::HeaderMap, max_message_bytes: usize) {
    let is_oversize = headers.get("grpc-status").map(http::HeaderValue::as_bytes) == Some(b"11")
        && headers
            .get("grpc-message")
            .and_then(|m| m.to_str().ok())
            // `grpc-message` is percent-encoded.
            .is_some_and(|m| m.replace("%20", " ").contains("message length too large"));
    if !is_oversize {
        return;
    }
    let status = tonic::Status::resource_exhausted(format!(
        "request message larger than this server's limit of {max_message_bytes} bytes (--max-message-bytes); send a smaller or downsampled cloud"
    ));
    // Encodes the status and message as the protocol wants them.
    let _ = status.add_header(headers);
}

pin_project_lite::pin_project! {
    struct RecordingBody {
        #[pin]
        inner: tonic::body::Body,
        recorder: Recorder,
        // Resolves when the server closes; only for health `Watch` streams.
        closing: Option<Pin<Box<dyn Future<Output = ()> + Send>>>,
        closed: bool,
        max_message_bytes: usize,
    }
}

impl http_body::Body for RecordingBody {
    type Data = <tonic::body::Body as http_body::Body>::Data;
    type Error = <tonic::body::Body as http_body::Body>::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        if *this.closed {
            return Poll::Ready(None);
        }
        if let Some(closing) = this.closing.as_mut()
            && closing.as_mut().poll(cx).is_ready()
        {
            // End the stream as a closing server does, so that graceful shutdown need not
            // wait out its grace period for a client's health watch.
            *this.closed = true;
            this.recorder.code = Some(tonic::Code::Unavailable);
            let mut trailers = http::HeaderMap::new();
            trailers.insert("grpc-status", http::HeaderValue::from_static("14"));
            trailers.insert(
                "grpc-message",
                http::HeaderValue::from_static("server shutting down"),
            );
            return Poll::Ready(Some(Ok(http_body::Frame::trailers(trailers))));
        }
        let mut frame = this.inner.poll_frame(cx);
        if let Poll::Ready(Some(Ok(f))) = &mut frame
            && let Some(trailers) = f.trailers_mut()
        {
            rewrite_oversize(trailers, *this.max_message_bytes);
            if let Some(code) = trailers.get("grpc-status") {
                this.recorder.code = Some(tonic::Code::from_bytes(code.as_bytes()));
            }
        }
        frame
    }

    fn is_end_stream(&self) -> bool {
        self.closed || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse() {
        for (text, want) in [
            ("5S", Some(Duration::from_secs(5))),
            ("250m", Some(Duration::from_millis(250))),
            ("1n", Some(Duration::from_nanos(1))),
            ("2H", Some(Duration::from_hours(2))),
            ("123456789S", None),
            ("S", None),
            ("", None),
            ("5x", None),
        ] {
            assert_eq!(parse_grpc_timeout(text), want, "{text}");
        }
    }

    #[test]
    fn exposition_names_follow_prometheus_conventions() {
        let m = Metrics::new();
        m.record(
            &RpcLabels {
                grpc_service: "s".into(),
                grpc_method: "m".into(),
            },
            tonic::Code::NotFound,
            Duration::from_millis(3),
        );
        m.isf_runs.inc_by(3);
        let text = m.encode();
        assert!(text.contains(r#"grpc_server_handled_total{grpc_service="s",grpc_method="m",grpc_code="NOT_FOUND"} 1"#), "{text}");
        assert!(
            text.contains("grpc_server_handling_seconds_bucket"),
            "{text}"
        );
        assert!(text.contains("grasp_isf_runs_total 3"), "{text}");
    }

    #[test]
    fn shed_reasons_and_process_metrics_are_there_from_the_start() {
        let text = Metrics::new().encode();
        for reason in SHED_REASONS {
            assert!(
                text.contains(&format!("grasp_plans_shed_total{{reason=\"{reason}\"}} 0")),
                "{text}"
            );
        }
        assert!(text.contains("grasp_plans_queued 0"), "{text}");
        for name in [
            "process_cpu_seconds_total",
            "process_resident_memory_bytes",
            "process_open_fds",
            "process_start_time_seconds",
        ] {
            assert!(text.contains(name), "{name} missing: {text}");
        }
    }

    #[test]
    fn the_classic_format_names_counters_by_their_samples() {
        let m = Metrics::new();
        m.isf_runs.inc_by(3);
        let text = m.encode_classic();
        assert!(
            text.contains("# TYPE grasp_isf_runs_total counter\n"),
            "{text}"
        );
        assert!(
            text.contains("# HELP grasp_isf_runs_total ISF runs"),
            "{text}"
        );
        assert!(text.contains("grasp_isf_runs_total 3\n"), "{text}");
        assert!(
            text.contains("# TYPE grasp_plans_in_flight gauge\n"),
            "{text}"
        );
        assert!(
            !text.contains("# EOF") && !text.contains("# UNIT"),
            "{text}"
        );
        // Every sample's family is announced under its own name.
        let families: std::collections::HashSet<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("# TYPE "))
            .filter_map(|l| l.split(' ').next())
            .collect();
        for sample in text.lines().filter(|l| !l.starts_with('#')) {
            let name = sample.split(['{', ' ']).next().unwrap_or("");
            let family_of =
                |suffix: &str| name.strip_suffix(suffix).filter(|f| families.contains(f));
            assert!(
                families.contains(name)
                    || family_of("_bucket").is_some()
                    || family_of("_sum").is_some()
                    || family_of("_count").is_some(),
                "{name} has no TYPE line"
            );
        }
    }
}
