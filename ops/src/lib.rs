//! The admin HTTP port that the planning server and the robot agent both serve:
//! `/metrics` in the `OpenMetrics` text format, or the classic Prometheus text format (0.0.4)
//! to a client that asks for `text/plain` (`promtool`, older scrapers); `/live` (the process
//! answers) and `/ready` (503 with the reason while it should get no work). The standard
//! `process_*` metrics come from [`ProcessCollector`]. Both log the same way too:
//! [`init_logging`].

use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus_client::registry::Registry;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line, for log collectors.
    Json,
}

/// Whether `filter` is a log filter (`info`, `warn,grasp_server=debug`).
#[must_use]
pub fn is_log_filter(filter: &str) -> bool {
    filter
        .parse::<tracing_subscriber::filter::Targets>()
        .is_ok()
}

/// Logs to standard error through `filter` (see [`is_log_filter`]) in `format`; colour only
/// for a person at a terminal, so a log file or collector gets plain text.
pub fn init_logging(filter: &str, format: LogFormat) -> Result<(), String> {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter: tracing_subscriber::filter::Targets = filter
        .parse()
        .map_err(|e| format!("log filter {filter:?}: {e}"))?;
    let registry = tracing_subscriber::registry().with(filter);
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let layer = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    match format {
        LogFormat::Json => registry.with(layer.json()).try_init(),
        LogFormat::Text => registry.with(layer).try_init(),
    }
    .map_err(|e| e.to_string())
}

/// What a process shows on its admin port.
pub trait Admin: Send + Sync + 'static {
    /// The `OpenMetrics` exposition of its metrics.
    fn exposition(&self) -> String;
    /// `Ok` when it is ready for work; else why not (served with 503).
    fn ready(&self) -> Result<(), String>;
}

/// The admin routes: `/metrics`, `/live` and `/ready`.
pub fn router<A: Admin>(admin: Arc<A>) -> Router {
    Router::new()
        .route("/metrics", get(metrics::<A>))
        .route("/live", get(|| async { "ok\n" }))
        .route("/ready", get(ready::<A>))
        .with_state(admin)
}

/// The `OpenMetrics` text of `registry`.
#[must_use]
pub fn encode(registry: &Registry) -> String {
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ = prometheus_client::encoding::text::encode(&mut out, registry);
    out
}

/// `OpenMetrics` by default and to scrapers that ask for it; the classic text format (0.0.4)
/// to a client whose `Accept` names `text/plain` and not `application/openmetrics-text`
/// (`promtool`, older scrapers, `curl -H 'Accept: text/plain'`).
async fn metrics<A: Admin>(State(admin): State<Arc<A>>, headers: HeaderMap) -> impl IntoResponse {
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if accept.contains("text/plain") && !accept.contains("application/openmetrics-text") {
        (
            [(
                header::CONTENT_TYPE,
                "text/plain; version=0.0.4; charset=utf-8",
            )],
            openmetrics_to_classic(&admin.exposition()),
        )
    } else {
        (
            [(
                header::CONTENT_TYPE,
                "application/openmetrics-text; version=1.0.0; charset=utf-8",
            )],
            admin.exposition(),
        )
    }
}

async fn ready<A: Admin>(State(admin): State<Arc<A>>) -> impl IntoResponse {
    match admin.ready() {
        Ok(()) => (StatusCode::OK, "ready\n".to_owned()),
        Err(why) => (StatusCode::SERVICE_UNAVAILABLE, format!("{why}\n")),
    }
}

/// Rewrites an `OpenMetrics` exposition as classic Prometheus text: a counter family `x`
/// (whose samples are `x_total`) is announced as `x_total`; `# UNIT` and `# EOF` lines go.
#[must_use]
pub fn openmetrics_to_classic(text: &str) -> String {
    let counters: std::collections::HashSet<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|l| l.strip_suffix(" counter"))
        .collect();
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        if line.starts_with("# UNIT ") || line == "# EOF" {
            continue;
        }
        let renamed = ["# HELP ", "# TYPE "].iter().find_map(|prefix| {
            let rest = line.strip_prefix(prefix)?;
            let (name, tail) = rest.split_once(' ')?;
            counters
                .contains(name)
                .then(|| format!("{prefix}{name}_total {tail}"))
        });
        out.push_str(renamed.as_deref().unwrap_or(line));
        out.push('\n');
    }
    out
}

/// The standard process metrics (`process_*`), read from `/proc/self` at each scrape;
/// nothing where `/proc` is absent.
#[derive(Debug)]
pub struct ProcessCollector;

impl prometheus_client::collector::Collector for ProcessCollector {
    fn encode(
        &self,
        mut encoder: prometheus_client::encoding::DescriptorEncoder,
    ) -> Result<(), std::fmt::Error> {
        use prometheus_client::encoding::EncodeMetric;
        use prometheus_client::metrics::counter::ConstCounter;
        use prometheus_client::metrics::gauge::ConstGauge;
        let Some(p) = process_stats() else {
            return Ok(());
        };
        let cpu = ConstCounter::new(p.cpu_seconds);
        cpu.encode(encoder.encode_descriptor(
            "process_cpu_seconds",
            "User and system CPU time spent, seconds",
            None,
            cpu.metric_type(),
        )?)?;
        for (name, help, value) in [
            (
                "process_resident_memory_bytes",
                "Resident memory size, bytes",
                p.resident_bytes,
            ),
            (
                "process_virtual_memory_bytes",
                "Virtual memory size, bytes",
                p.virtual_bytes,
            ),
            ("process_open_fds", "Open file descriptors", p.open_fds),
            (
                "process_start_time_seconds",
                "Start time of the process since the Unix epoch, seconds",
                p.start_time_s,
            ),
        ] {
            let g = ConstGauge::new(value);
            g.encode(encoder.encode_descriptor(name, help, None, g.metric_type())?)?;
        }
        Ok(())
    }
}

struct ProcessStats {
    cpu_seconds: f64,
    resident_bytes: f64,
    virtual_bytes: f64,
    open_fds: f64,
    start_time_s: f64,
}

/// `/proc/self/stat` fields 14–15 (CPU ticks), 22 (start, ticks after boot), 23 (virtual
/// bytes), 24 (resident pages); ticks at the usual 100 Hz, pages of 4 KiB (what Linux uses
/// on the machines these processes run on).
fn process_stats() -> Option<ProcessStats> {
    const TICKS_PER_S: f64 = 100.0;
    const PAGE_BYTES: f64 = 4096.0;
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name may hold spaces: fields are counted after its closing parenthesis.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let field = |n: usize| fields.get(n - 3)?.parse::<f64>().ok();
    let boot_s = std::fs::read_to_string("/proc/stat")
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix("btime ")?.trim().parse::<f64>().ok())?;
    Some(ProcessStats {
        cpu_seconds: (field(14)? + field(15)?) / TICKS_PER_S,
        resident_bytes: field(24)? * PAGE_BYTES,
        virtual_bytes: field(23)?,
        open_fds: std::fs::read_dir("/proc/self/fd").ok()?.count() as f64,
        start_time_s: boot_s + field(22)? / TICKS_PER_S,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use axum::http::Request;
    use prometheus_client::metrics::counter::Counter;
    use std::sync::atomic::{AtomicBool, Ordering};
    use tower::ServiceExt;

    struct Fixture {
        registry: Registry,
        ready: AtomicBool,
    }

    impl Admin for Fixture {
        fn exposition(&self) -> String {
            encode(&self.registry)
        }
        fn ready(&self) -> Result<(), String> {
            if self.ready.load(Ordering::Relaxed) {
                Ok(())
            } else {
                Err("not yet".into())
            }
        }
    }

    fn fixture() -> Arc<Fixture> {
        let mut registry = Registry::default();
        let c = Counter::<u64>::default();
        c.inc();
        registry.register("things", "Things done", c);
        registry.register_collector(Box::new(ProcessCollector));
        Arc::new(Fixture {
            registry,
            ready: AtomicBool::new(false),
        })
    }

    async fn get(admin: &Arc<Fixture>, path: &str, accept: &str) -> (StatusCode, String, String) {
        let res = router(admin.clone())
            .oneshot(
                Request::get(path)
                    .header(header::ACCEPT, accept)
                    .body(Body::empty())
                    .unwrap_or_default(),
            )
            .await
            .unwrap_or_else(|e| match e {});
        let status = res.status();
        let kind = res
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_owned();
        let bytes = axum::body::to_bytes(res.into_body(), 1 << 20)
            .await
            .unwrap_or_default();
        (status, kind, String::from_utf8_lossy(&bytes).into_owned())
    }

    #[tokio::test]
    async fn metrics_are_negotiated_and_ready_says_why_not() {
        let admin = fixture();
        let (status, kind, body) = get(&admin, "/metrics", "*/*").await;
        assert_eq!(status, StatusCode::OK);
        assert!(kind.starts_with("application/openmetrics-text"), "{kind}");
        assert!(
            body.contains("# TYPE things counter") && body.ends_with("# EOF\n"),
            "{body}"
        );
        let (_, kind, body) = get(&admin, "/metrics", "text/plain;version=0.0.4").await;
        assert!(kind.starts_with("text/plain; version=0.0.4"), "{kind}");
        assert!(
            body.contains("# TYPE things_total counter\nthings_total 1\n"),
            "{body}"
        );
        assert!(!body.contains("# EOF"));
        if std::path::Path::new("/proc/self/stat").exists() {
            assert!(body.contains("process_resident_memory_bytes "), "{body}");
        }
        assert_eq!(get(&admin, "/live", "*/*").await.0, StatusCode::OK);
        let (status, _, body) = get(&admin, "/ready", "*/*").await;
        assert_eq!(
            (status, body.as_str()),
            (StatusCode::SERVICE_UNAVAILABLE, "not yet\n")
        );
        admin.ready.store(true, Ordering::Relaxed);
        assert_eq!(get(&admin, "/ready", "*/*").await.0, StatusCode::OK);
    }
}
