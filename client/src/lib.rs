//! A small async client for the `grasp.v1.GraspPlanner` service that balances over replicas:
//! every call goes to the endpoint with the fewest calls in flight, endpoints that fail are
//! ejected for a while, and idempotent calls are retried on another replica within the
//! caller's deadline (`balance.rs`; the endpoint forms, `dns://` included, in `target.rs`).
//! Also helpers to read clouds (`.ply`, `.pcd`) and gripper files for a request.
//!
//! It depends on the planner only for its data types (clouds, gripper specs), never the
//! other way round.

mod balance;
pub mod cloud_file;
pub mod render;
mod target;

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, ready};
use std::time::{Duration, Instant};

use grasp_proto::v1::{self, grasp_planner_client::GraspPlannerClient};
use tokio_stream::Stream;
use tonic::transport::Channel;
use tonic_health::pb::{
    HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
};

pub use balance::EndpointStats;
use balance::{Ejection, Lease, Pool, lock};
use target::Target;
/// The status codes a [`ClientError::Status`] carries.
pub use tonic::Code;

/// Largest message either way: a multi-million-point cloud with normals.
const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

/// Why the client could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// An endpoint is not a valid URI or `dns://` name.
    #[error("invalid endpoint {endpoint:?}: {why}")]
    BadEndpoint {
        /// The endpoint given.
        endpoint: String,
        /// The parser's reason.
        why: String,
    },
    /// No endpoint accepted a connection within the retries.
    #[error("could not connect to any of {endpoints:?} after {attempts} attempts: {last}")]
    Unreachable {
        /// The endpoints tried.
        endpoints: Vec<String>,
        /// Connection rounds made.
        attempts: usize,
        /// The last error.
        last: String,
    },
    /// The server answered with an error status (after the retries, when it may be retried),
    /// or the call's deadline passed first (`DEADLINE_EXCEEDED`, whichever side noticed).
    /// Not a `source`: the message says it all, once.
    #[error("{}: {}", grasp_code_name(.0.code()), .0.message())]
    Status(tonic::Status),
    /// A TLS file cannot be read.
    #[error("--{flag} {path}: {why}")]
    TlsFile {
        /// The flag naming the file.
        flag: String,
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
    /// A gripper file does not parse.
    #[error("gripper file {path}: {why}")]
    GripperFile {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
}

impl ClientError {
    /// When a shed call's server would have a place for it (its `grpc-retry-pushback-ms`):
    /// a controller that waits this long before calling again comes back on its turn.
    #[must_use]
    pub fn retry_after(&self) -> Option<std::time::Duration> {
        let Self::Status(status) = self else {
            return None;
        };
        status
            .metadata()
            .get(grasp_proto::RETRY_PUSHBACK_KEY)?
            .to_str()
            .ok()?
            .parse()
            .ok()
            .map(std::time::Duration::from_millis)
    }
}

impl From<tonic::Status> for ClientError {
    /// tonic reports its own deadline enforcement as `CANCELLED: Timeout expired`; a caller
    /// (and a person reading `graspctl`'s error) needs to see that the deadline passed.
    fn from(status: tonic::Status) -> Self {
        if balance::is_local_timeout(&status) {
            Self::Status(tonic::Status::deadline_exceeded(
                "the call's deadline passed before the server answered",
            ))
        } else {
            Self::Status(status)
        }
    }
}

fn grasp_code_name(code: tonic::Code) -> String {
    format!("{code:?}")
}

/// How to reach the service.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Endpoints to balance over: `http://host:port`, `host:port` (taken as `http://`), or
    /// `dns://name:port`, every address of which is an endpoint, re-resolved every
    /// `resolve_interval` (a Kubernetes headless Service).
    pub endpoints: Vec<String>,
    /// Limit on one connection attempt, and on one health probe of an ejected endpoint.
    pub connect_timeout: Duration,
    /// Connection rounds (each tries every endpoint at once) before `connect` gives up; it
    /// succeeds as soon as a round reaches one endpoint.
    pub attempts: usize,
    /// First backoff between rounds; doubles each round up to `max_backoff`.
    pub initial_backoff: Duration,
    /// Longest backoff.
    pub max_backoff: Duration,
    /// Deadline of every call, all its tries together.
    pub deadline: Duration,
    /// Most tries of one call (the first included), each on another endpoint; 1 turns
    /// retries off. Calls are retried on `UNAVAILABLE`, `RESOURCE_EXHAUSTED` and transport
    /// errors; every call of the service is idempotent (the same request gets the same
    /// answer), and a stream is retried only before its first message.
    pub max_tries: usize,
    /// How long an endpoint that failed (transport error, `UNAVAILABLE`) is skipped before a
    /// health probe may readmit it; doubles with each failure in a row up to `max_ejection`.
    pub ejection: Duration,
    /// Longest ejection.
    pub max_ejection: Duration,
    /// How often `dns://` names are resolved again.
    pub resolve_interval: Duration,
    /// TLS to the servers (then endpoints are `https://`); `None` speaks plain HTTP/2.
    pub tls: Option<ClientTls>,
}

/// TLS settings: whom to trust, and the certificate to show a server that asks for one
/// (mutual TLS).
#[derive(Debug, Clone, Default)]
pub struct ClientTls {
    /// PEM CA certificates the server's certificate must chain to.
    pub ca_pem: Vec<u8>,
    /// PEM certificate chain and private key presented to the server (mutual TLS).
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// The name the server's certificate must carry, when it is not the endpoint's host.
    pub domain: Option<String>,
}

impl ClientTls {
    /// Reads the PEM files: the CA (`--tls-ca`), and for mutual TLS the client's certificate
    /// and key (`--tls-cert`, `--tls-key`, both or neither).
    pub fn from_files(
        ca: &std::path::Path,
        cert: Option<&std::path::Path>,
        key: Option<&std::path::Path>,
    ) -> Result<Self, ClientError> {
        let read = |flag: &str, path: &std::path::Path| {
            std::fs::read(path).map_err(|e| ClientError::TlsFile {
                flag: flag.to_owned(),
                path: path.display().to_string(),
                why: e.to_string(),
            })
        };
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some((read("tls-cert", c)?, read("tls-key", k)?)),
            (None, None) => None,
            (Some(c), None) | (None, Some(c)) => {
                return Err(ClientError::TlsFile {
                    flag: if key.is_none() { "tls-key" } else { "tls-cert" }.to_owned(),
                    path: c.display().to_string(),
                    why: "--tls-cert and --tls-key go together (mutual TLS)".to_owned(),
                });
            }
        };
        Ok(Self {
            ca_pem: read("tls-ca", ca)?,
            identity,
            domain: None,
        })
    }

    fn tonic(&self) -> tonic::transport::ClientTlsConfig {
        use tonic::transport::{Certificate, ClientTlsConfig, Identity};
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca_pem));
        if let Some((cert, key)) = &self.identity {
            tls = tls.identity(Identity::from_pem(cert, key));
        }
        if let Some(domain) = &self.domain {
            tls = tls.domain_name(domain.clone());
        }
        tls
    }
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            endpoints: vec!["http://127.0.0.1:50051".into()],
            connect_timeout: Duration::from_secs(2),
            attempts: 5,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
            deadline: Duration::from_secs(10),
            max_tries: 3,
            ejection: Duration::from_secs(1),
            max_ejection: Duration::from_secs(30),
            resolve_interval: Duration::from_secs(5),
            tls: None,
        }
    }
}

/// A connected client over one or more replicas. Cheap to clone: clones share the endpoints,
/// their HTTP/2 connections (one per endpoint, multiplexed) and their counters.
#[derive(Debug, Clone)]
pub struct GraspClient {
    pool: Arc<Mutex<Pool<Channel>>>,
    deadline: Duration,
    max_tries: usize,
    endpoint: String,
}

impl GraspClient {
    /// Resolves the endpoints and connects to all of them at once, retrying rounds with
    /// exponential backoff until one answers; those that did not are ejected (and probed in
    /// the background). A task started here probes ejected endpoints and re-resolves `dns://`
    /// names until the last clone is dropped; call it within a tokio runtime.
    pub async fn connect(config: &ClientConfig) -> Result<Self, ClientError> {
        let tls = config.tls.is_some();
        let channel = target::ChannelSettings {
            connect_timeout: config.connect_timeout,
            tls: config.tls.as_ref().map(ClientTls::tonic),
        };
        let targets = config
            .endpoints
            .iter()
            .map(|e| Target::parse(e, tls))
            .collect::<Result<Vec<_>, _>>()?;
        let rounds = config.attempts.max(1);
        let mut backoff = config.initial_backoff;
        let mut last = String::from("no endpoints given");
        for round in 1..=rounds {
            if targets.is_empty() {
                break;
            }
            let (urls, errors) = target::resolve(&targets, tls).await;
            if let Some(e) = errors.last() {
                last.clone_from(e);
            }
            let endpoints = urls
                .iter()
                .map(|u| target::endpoint(u, &channel))
                .collect::<Result<Vec<_>, _>>()?;
            let mut connecting = tokio::task::JoinSet::new();
            for (i, ep) in endpoints.iter().enumerate() {
                let ep = ep.clone();
                connecting.spawn(async move { (i, ep.connect().await) });
            }
            let mut channels: Vec<Option<Channel>> = vec![None; urls.len()];
            while let Some(joined) = connecting.join_next().await {
                match joined {
                    Ok((i, Ok(channel))) => channels[i] = Some(channel),
                    Ok((i, Err(e))) => {
                        last = format!("{}: {}", urls[i], error_chain(&e));
                        tracing::debug!(error = %last, "connect failed");
                    }
                    Err(e) => last = format!("connecting: {e}"),
                }
            }
            if let Some(first) = channels.iter().position(Option::is_some) {
                let now = Instant::now();
                let mut pool = Pool::new(Ejection {
                    base: config.ejection,
                    max: config.max_ejection.max(config.ejection),
                });
                for ((url, ep), channel) in urls.iter().zip(&endpoints).zip(channels) {
                    match channel {
                        Some(channel) => pool.insert(url.clone(), channel, None),
                        None => pool.insert(url.clone(), ep.connect_lazy(), Some(now)),
                    }
                }
                let pool = Arc::new(Mutex::new(pool));
                target::spawn_maintenance(
                    &pool,
                    target::Maintenance {
                        targets,
                        resolve_interval: config.resolve_interval,
                        probe_tick: (config.ejection / 4)
                            .clamp(Duration::from_millis(20), Duration::from_secs(1)),
                        channel: channel.clone(),
                    },
                );
                return Ok(Self {
                    pool,
                    deadline: config.deadline,
                    max_tries: config.max_tries,
                    endpoint: urls[first].clone(),
                });
            }
            if round < rounds {
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(config.max_backoff);
            }
        }
        Err(ClientError::Unreachable {
            endpoints: config.endpoints.clone(),
            attempts: rounds,
            last,
        })
    }

    /// The first endpoint that accepted a connection in `connect`; calls go to every endpoint
    /// (see [`GraspClient::endpoint_stats`]).
    #[must_use]
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// The counters of every endpoint now (calls, failures, in flight, ejected), sorted by
    /// endpoint; shared by all clones of this client.
    #[must_use]
    pub fn endpoint_stats(&self) -> Vec<EndpointStats> {
        lock(&self.pool).stats()
    }

    /// The same client with another call deadline.
    #[must_use]
    pub fn with_deadline(mut self, deadline: Duration) -> Self {
        self.deadline = deadline;
        self
    }

    /// When a call started now must end.
    fn deadline_from_now(&self) -> Instant {
        // A deadline too far to represent is no deadline: a year is as good.
        let now = Instant::now();
        now.checked_add(self.deadline)
            .unwrap_or_else(|| now + Duration::from_hours(365 * 24))
    }

    /// One balanced unary call: `send` on the picked endpoint's channel, retried per
    /// [`ClientConfig::max_tries`], each try's `grpc-timeout` what is left of the deadline.
    async fn unary<Req, Rep, F, Fut>(&self, message: Req, send: F) -> Result<Rep, ClientError>
    where
        Req: Clone,
        F: Fn(Channel, tonic::Request<Req>) -> Fut,
        Fut: Future<Output = Result<tonic::Response<Rep>, tonic::Status>>,
    {
        let (reply, _lease) = balance::call(
            &self.pool,
            self.deadline_from_now(),
            self.max_tries,
            |channel, left| {
                // The copy is made before the clock is read for the timeout sent, so that the
                // server's deadline is not later than this caller's.
                let started = Instant::now();
                let message = message.clone();
                send(
                    channel,
                    timed(message, left.saturating_sub(started.elapsed())),
                )
            },
        )
        .await?;
        Ok(reply.into_inner())
    }

    /// Plans grasps (unary).
    pub async fn plan(
        &self,
        request: v1::PlanGraspsRequest,
    ) -> Result<v1::PlanGraspsResponse, ClientError> {
        self.unary(request, |channel, r| async move {
            planner(channel).plan_grasps(r).await
        })
        .await
    }

    /// Plans grasps, receiving each as it is found; the last message is the ranked result.
    /// Returns once the first message has arrived: until then the call is retried like a
    /// unary one, after it the stream is bound to its replica (an error ends it).
    pub async fn stream(&self, request: v1::PlanGraspsRequest) -> Result<GraspStream, ClientError> {
        let ((first, inner), lease) = balance::call(
            &self.pool,
            self.deadline_from_now(),
            self.max_tries,
            |channel, left| {
                let request = timed(request.clone(), left);
                async move {
                    let mut inner = planner(channel).stream_grasps(request).await?.into_inner();
                    let first = inner.message().await?;
                    Ok((first, inner))
                }
            },
        )
        .await?;
        Ok(GraspStream {
            first,
            inner,
            lease: Some(lease),
        })
    }

    /// Validates a gripper.
    pub async fn validate_gripper(
        &self,
        gripper: v1::GripperRef,
    ) -> Result<v1::ValidateGripperResponse, ClientError> {
        let req = v1::ValidateGripperRequest {
            gripper: Some(gripper),
        };
        self.unary(req, |channel, r| async move {
            planner(channel).validate_gripper(r).await
        })
        .await
    }

    /// Lists the server's catalogue.
    pub async fn list_grippers(
        &self,
        include_spec: bool,
    ) -> Result<v1::ListGrippersResponse, ClientError> {
        let req = v1::ListGrippersRequest { include_spec };
        self.unary(req, |channel, r| async move {
            planner(channel).list_grippers(r).await
        })
        .await
    }

    /// The health of `service` (`""` for the server as a whole) on one replica, picked like
    /// any call.
    pub async fn health(&self, service: &str) -> Result<ServingStatus, ClientError> {
        let req = HealthCheckRequest {
            service: service.to_owned(),
        };
        let reply = self
            .unary(req, |channel, r| async move {
                HealthClient::new(channel).check(r).await
            })
            .await?;
        Ok(ServingStatus::try_from(reply.status).unwrap_or(ServingStatus::Unknown))
    }
}

/// An error and its sources, `: `-separated, repeats left out (tonic's own message is only
/// "transport error", and its sources say some things twice).
fn error_chain(err: &dyn std::error::Error) -> String {
    let mut text = err.to_string();
    let mut previous = text.clone();
    let mut source = err.source();
    while let Some(e) = source {
        let line = e.to_string();
        if line != previous {
            text.push_str(": ");
            text.push_str(&line);
        }
        previous = line;
        source = e.source();
    }
    text
}

fn planner(channel: Channel) -> GraspPlannerClient<Channel> {
    GraspPlannerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// `message` as a request whose `grpc-timeout` is `timeout`.
fn timed<T>(message: T, timeout: Duration) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    r.set_timeout(timeout);
    r
}

/// The messages of a `StreamGrasps` call: each grasp as found, then the ranked result. Read
/// it with [`GraspStream::message`] or as a [`Stream`]. While open it counts as a call in
/// flight on its replica.
#[derive(Debug)]
pub struct GraspStream {
    /// The first message, read before the stream was handed out (absent once read, or when
    /// the stream ended without one).
    first: Option<v1::StreamGraspsResponse>,
    inner: tonic::Streaming<v1::StreamGraspsResponse>,
    /// The replica's in-flight count; released when the stream ends or is dropped.
    lease: Option<Lease<Channel>>,
}

impl GraspStream {
    /// The next message; `None` once the stream has ended.
    pub async fn message(&mut self) -> Result<Option<v1::StreamGraspsResponse>, tonic::Status> {
        std::future::poll_fn(|cx| Pin::new(&mut *self).poll_next(cx))
            .await
            .transpose()
    }
}

impl Stream for GraspStream {
    type Item = Result<v1::StreamGraspsResponse, tonic::Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        if let Some(first) = this.first.take() {
            return Poll::Ready(Some(Ok(first)));
        }
        let item = ready!(Pin::new(&mut this.inner).poll_next(cx));
        match &item {
            Some(Ok(_)) => {}
            None => drop(this.lease.take()),
            Some(Err(status)) => {
                if let Some(mut lease) = this.lease.take() {
                    lease.record(balance::classify(status).0);
                }
            }
        }
        Poll::Ready(item)
    }
}

/// A gripper reference from a command-line argument: a path to a TOML file (sent in full) if
/// it ends in `.toml` or names an existing file, else a catalogue name.
pub fn gripper_arg(arg: &str) -> Result<v1::GripperRef, ClientError> {
    use v1::gripper_ref::Source;
    let path = std::path::Path::new(arg);
    if path.extension().is_some_and(|e| e == "toml") || path.is_file() {
        let bad = |why: String| ClientError::GripperFile {
            path: arg.to_owned(),
            why,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let spec: grasp_planner::GripperSpec =
            toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        Ok(v1::GripperRef {
            source: Some(Source::Spec(grasp_proto::convert::to_gripper_spec(&spec))),
        })
    } else {
        Ok(v1::GripperRef {
            source: Some(Source::Name(arg.to_owned())),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: graspctl reported a deadline as "Cancelled: Timeout expired".
    #[test]
    fn a_local_timeout_reads_as_deadline_exceeded_and_other_statuses_pass_through() {
        let mut timeout = tonic::Status::cancelled("Timeout expired");
        timeout.set_source(Arc::new(tonic::TimeoutExpired(())));
        let ClientError::Status(s) = ClientError::from(timeout) else {
            panic!("not a status")
        };
        assert_eq!(s.code(), tonic::Code::DeadlineExceeded);
        let sent = ClientError::from(tonic::Status::cancelled("the client went away"));
        assert!(matches!(sent, ClientError::Status(ref s) if s.code() == tonic::Code::Cancelled));
        // The status is the whole message: no source to print it a second time.
        assert!(std::error::Error::source(&sent).is_none());
        assert_eq!(sent.to_string(), "Cancelled: the client went away");
    }
}
