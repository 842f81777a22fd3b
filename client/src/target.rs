//! Where the endpoints come from: the `--endpoint` forms, DNS resolution, the tonic channel of
//! each endpoint, and the background task that probes ejected endpoints and re-resolves names.
//!
//! An endpoint is `http://host:port` (`https://host:port` with TLS), `host:port` (taken as
//! `http://`, or `https://` when TLS is configured), or `dns://name:port` (also `dns:///name:port`, the gRPC spelling):
//! every address `name` resolves to is an endpoint, resolved again every
//! [`Maintenance::resolve_interval`] — a Kubernetes headless Service lists one address per
//! ready pod. Without a port, a `dns://` name means port [`DEFAULT_PORT`].

use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use tokio::task::JoinHandle;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};
use tonic_health::pb::{
    HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
};

use crate::ClientError;
use crate::balance::{Pool, lock};

/// The port a `dns://` name without one means: the server's default `--listen` port.
pub const DEFAULT_PORT: u16 = 50051;

/// One `--endpoint` entry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// A URL, one endpoint.
    Url(String),
    /// A DNS name: one endpoint per address it resolves to, at `port`.
    Dns {
        /// The name (or an IP literal).
        host: String,
        /// The gRPC port.
        port: u16,
    },
}

impl Target {
    /// Parses an endpoint as given on the command line or in [`crate::ClientConfig`]; `tls`
    /// says whether the client speaks TLS (then the scheme is `https`).
    pub fn parse(text: &str, tls: bool) -> Result<Self, ClientError> {
        let text = text.trim();
        let bad = |why: &str| ClientError::BadEndpoint {
            endpoint: text.to_owned(),
            why: why.to_owned(),
        };
        if text.is_empty() {
            return Err(bad("empty"));
        }
        if let Some(rest) = text.strip_prefix("dns:") {
            let name = rest
                .strip_prefix("///")
                .or_else(|| rest.strip_prefix("//"))
                .unwrap_or(rest);
            return Self::dns(name).ok_or_else(|| bad("expected dns://name:port"));
        }
        let url = if text.contains("://") {
            text.to_owned()
        } else {
            format!("{}://{text}", scheme(tls))
        };
        match (url.starts_with("https://"), tls) {
            (true, false) => {
                return Err(bad(
                    "https:// needs TLS settings: the CA that signed the server's certificate (--tls-ca)",
                ));
            }
            (false, true) => {
                return Err(bad(
                    "TLS is configured: write https:// or leave the scheme out",
                ));
            }
            _ => {}
        }
        let endpoint = Endpoint::from_shared(url.clone()).map_err(|e| bad(&e.to_string()))?;
        if endpoint.uri().host().is_none_or(str::is_empty) {
            return Err(bad("no host"));
        }
        Ok(Self::Url(url))
    }

    /// `name[:port]`, `[v6]:port`.
    fn dns(name: &str) -> Option<Self> {
        let (host, port) = match name.rsplit_once(':') {
            Some((host, port)) if !host.ends_with(':') => (host, port.parse().ok()?),
            _ => (name, DEFAULT_PORT),
        };
        let host = host
            .strip_prefix('[')
            .and_then(|h| h.strip_suffix(']'))
            .unwrap_or(host);
        if host.is_empty() || host.contains('/') {
            return None;
        }
        Some(Self::Dns {
            host: host.to_owned(),
            port,
        })
    }
}

/// The URL scheme of a client with or without TLS.
fn scheme(tls: bool) -> &'static str {
    if tls { "https" } else { "http" }
}

/// The endpoint URLs of `targets` now, in the order given (a name's addresses sorted), without
/// repeats; a name that does not resolve adds nothing and its error is returned beside.
pub async fn resolve(targets: &[Target], tls: bool) -> (Vec<String>, Vec<String>) {
    let (mut urls, mut errors) = (Vec::new(), Vec::new());
    for target in targets {
        match target {
            Target::Url(url) => urls.push(url.clone()),
            Target::Dns { host, port } => {
                match tokio::net::lookup_host((host.as_str(), *port)).await {
                    Ok(addrs) => {
                        let mut found: Vec<String> =
                            addrs.map(|a| format!("{}://{a}", scheme(tls))).collect();
                        found.sort();
                        if found.is_empty() {
                            errors.push(format!("dns://{host}:{port}: no addresses"));
                        }
                        urls.extend(found);
                    }
                    Err(e) => errors.push(format!("dns://{host}:{port}: {e}")),
                }
            }
        }
    }
    let mut seen = std::collections::HashSet::new();
    urls.retain(|u| seen.insert(u.clone()));
    (urls, errors)
}

/// How every channel of a client is made.
#[derive(Debug, Clone)]
pub struct ChannelSettings {
    /// Limit on one connection attempt (TLS handshake included).
    pub connect_timeout: Duration,
    /// TLS to every endpoint, or none.
    pub tls: Option<ClientTlsConfig>,
}

/// A tonic endpoint for `url` with the client's settings: connect timeout, no Nagle, TLS when
/// configured, and HTTP/2 windows sized for multi-megabyte clouds (the protocol's default is
/// 64 KiB).
pub fn endpoint(url: &str, settings: &ChannelSettings) -> Result<Endpoint, ClientError> {
    let bad = |err: tonic::transport::Error| ClientError::BadEndpoint {
        endpoint: url.to_owned(),
        why: crate::error_chain(&err),
    };
    let mut ep = Endpoint::from_shared(url.to_owned())
        .map_err(bad)?
        .connect_timeout(settings.connect_timeout)
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(grasp_proto::H2_STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(grasp_proto::H2_CONNECTION_WINDOW_BYTES));
    if let Some(tls) = &settings.tls {
        ep = ep.tls_config(tls.clone()).map_err(bad)?;
    }
    Ok(ep)
}

/// Settings of the background task.
#[derive(Debug, Clone)]
pub struct Maintenance {
    /// The endpoints as given (re-resolved when one is a DNS name).
    pub targets: Vec<Target>,
    /// How often DNS names are resolved again.
    pub resolve_interval: Duration,
    /// How often ejected endpoints are checked for a due probe.
    pub probe_tick: Duration,
    /// How channels to new endpoints are made; its connect timeout also limits one probe.
    pub channel: ChannelSettings,
}

/// Starts the task that probes ejected endpoints whose period is over (a health check of the
/// planner service: `SERVING` readmits) and re-resolves DNS names. It ends when the last
/// client holding `pool` is dropped.
pub fn spawn_maintenance(pool: &Arc<Mutex<Pool<Channel>>>, settings: Maintenance) {
    let pool = Arc::downgrade(pool);
    tokio::spawn(async move {
        let has_names = settings
            .targets
            .iter()
            .any(|t| matches!(t, Target::Dns { .. }));
        let mut tick = tokio::time::interval(settings.probe_tick);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut next_resolve = Instant::now() + settings.resolve_interval;
        let mut resolving: Option<JoinHandle<()>> = None;
        loop {
            tick.tick().await;
            let Some(strong) = pool.upgrade() else {
                return;
            };
            let now = Instant::now();
            let due = lock(&strong).due_probes(now);
            for (id, channel) in due {
                tokio::spawn(probe(
                    pool.clone(),
                    id,
                    channel,
                    settings.channel.connect_timeout,
                ));
            }
            if has_names
                && now >= next_resolve
                && resolving.as_ref().is_none_or(JoinHandle::is_finished)
            {
                next_resolve = now + settings.resolve_interval;
                resolving = Some(tokio::spawn(refresh(pool.clone(), settings.clone())));
            }
        }
    });
}

/// One health probe of member `id`.
async fn probe(pool: Weak<Mutex<Pool<Channel>>>, id: u64, channel: Channel, timeout: Duration) {
    let mut request = tonic::Request::new(HealthCheckRequest {
        service: grasp_proto::SERVICE_NAME.to_owned(),
    });
    request.set_timeout(timeout);
    let reply = tokio::time::timeout(timeout, HealthClient::new(channel).check(request)).await;
    let serving =
        matches!(&reply, Ok(Ok(r)) if r.get_ref().status == ServingStatus::Serving as i32);
    tracing::debug!(id, serving, "probed an ejected endpoint");
    if let Some(pool) = pool.upgrade() {
        lock(&pool).probed(id, serving, Instant::now());
    }
}

/// Resolves the names again and updates the pool: addresses gone from DNS leave it, new ones
/// join. When a name fails to resolve, nothing leaves (a DNS hiccup must not empty a working
/// pool); the names that did resolve still add their new addresses.
async fn refresh(pool: Weak<Mutex<Pool<Channel>>>, settings: Maintenance) {
    let (mut urls, errors) = resolve(&settings.targets, settings.channel.tls.is_some()).await;
    let Some(pool) = pool.upgrade() else {
        return;
    };
    let mut pool = lock(&pool);
    if !errors.is_empty() {
        for e in &errors {
            tracing::warn!(error = %e, "re-resolving an endpoint failed; keeping its addresses");
        }
        for s in pool.stats() {
            if !urls.contains(&s.endpoint) {
                urls.push(s.endpoint);
            }
        }
    }
    pool.update(&urls, |url| {
        tracing::info!(endpoint = url, "new endpoint");
        endpoint(url, &settings.channel)
            .ok()
            .map(|ep| ep.connect_lazy())
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(text: &str, want: Option<Target>) {
        match (Target::parse(text, false), want) {
            (Ok(got), Some(want)) => assert_eq!(got, want, "{text}"),
            (Err(_), None) => {}
            (got, want) => panic!("{text:?}: got {got:?}, wanted {want:?}"),
        }
    }

    fn url(u: &str) -> Target {
        Target::Url(u.to_owned())
    }

    fn dns(host: &str, port: u16) -> Target {
        Target::Dns {
            host: host.to_owned(),
            port,
        }
    }

    #[test]
    fn endpoint_forms() {
        for (text, want) in [
            ("http://10.0.0.7:50051", url("http://10.0.0.7:50051")),
            (" 127.0.0.1:50051 ", url("http://127.0.0.1:50051")),
            ("grasp:7000", url("http://grasp:7000")),
            ("[::1]:50051", url("http://[::1]:50051")),
            (
                "dns://grasp-headless.robots.svc:50051",
                dns("grasp-headless.robots.svc", 50051),
            ),
            ("dns:///grasp:7000", dns("grasp", 7000)),
            ("dns:grasp", dns("grasp", DEFAULT_PORT)),
            ("dns://[::1]:7000", dns("::1", 7000)),
        ] {
            check(text, Some(want));
        }
        for bad in [
            "",
            "dns://",
            "dns://grasp:port",
            "dns://grasp:99999",
            "http://",
            "https://10.0.0.7:50051",
        ] {
            check(bad, None);
        }
    }

    #[tokio::test]
    async fn with_tls_the_scheme_is_https() {
        assert_eq!(
            Target::parse("127.0.0.1:7000", true).expect("valid"),
            url("https://127.0.0.1:7000")
        );
        assert!(Target::parse("http://127.0.0.1:7000", true).is_err());
        let dns = [Target::parse("dns://127.0.0.1:7000", true).expect("valid")];
        assert_eq!(resolve(&dns, true).await.0, ["https://127.0.0.1:7000"]);
    }

    #[tokio::test]
    async fn ip_literals_resolve_without_dns_and_repeats_go() {
        let targets = [
            Target::parse("dns://127.0.0.1:7000", false).expect("valid"),
            Target::parse("http://127.0.0.1:7000", false).expect("valid"),
            Target::parse("127.0.0.1:7001", false).expect("valid"),
        ];
        let (urls, errors) = resolve(&targets, false).await;
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(urls, ["http://127.0.0.1:7000", "http://127.0.0.1:7001"]);
    }
}
