//! A small async client for the `grasp.v1.GraspPlanner` service: connect to one of several
//! endpoints with retry and exponential backoff, a deadline on every call, and helpers to
//! read clouds (`.ply`, `.pcd`) and gripper files for a request.
//!
//! It depends on the planner only for its data types (clouds, gripper specs), never the
//! other way round.

pub mod cloud_file;
pub mod render;

use std::time::Duration;

use grasp_proto::v1::{self, grasp_planner_client::GraspPlannerClient};
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::{
    HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
};

/// Why the client could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// An endpoint is not a valid URI.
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
        /// Connection attempts made.
        attempts: usize,
        /// The last error.
        last: String,
    },
    /// The server answered with an error status.
    #[error("{}: {}", grasp_code_name(.0.code()), .0.message())]
    Status(#[from] tonic::Status),
    /// A gripper file does not parse.
    #[error("gripper file {path}: {why}")]
    GripperFile {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
}

fn grasp_code_name(code: tonic::Code) -> String {
    format!("{code:?}")
}

/// How to reach the service.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Endpoints, tried in order (`http://host:port`).
    pub endpoints: Vec<String>,
    /// Limit on one connection attempt.
    pub connect_timeout: Duration,
    /// Connection attempts over all endpoints before giving up.
    pub attempts: usize,
    /// First backoff between rounds; doubles each round up to `max_backoff`.
    pub initial_backoff: Duration,
    /// Longest backoff.
    pub max_backoff: Duration,
    /// Deadline of every call.
    pub deadline: Duration,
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
        }
    }
}

/// A connected client. Cheap to clone (one HTTP/2 connection, multiplexed).
#[derive(Debug, Clone)]
pub struct GraspClient {
    planner: GraspPlannerClient<Channel>,
    health: HealthClient<Channel>,
    deadline: Duration,
    endpoint: String,
}

impl GraspClient {
    /// Connects to the first endpoint that answers, retrying with exponential backoff.
    pub async fn connect(config: &ClientConfig) -> Result<Self, ClientError> {
        let endpoints = config
            .endpoints
            .iter()
            .map(|e| {
                Endpoint::from_shared(e.clone())
                    .map(|ep| {
                        // Windows sized for multi-megabyte clouds (HTTP/2's default is 64 KiB).
                        ep.connect_timeout(config.connect_timeout)
                            .tcp_nodelay(true)
                            .initial_stream_window_size(Some(grasp_proto::H2_STREAM_WINDOW_BYTES))
                            .initial_connection_window_size(Some(
                                grasp_proto::H2_CONNECTION_WINDOW_BYTES,
                            ))
                    })
                    .map_err(|err| ClientError::BadEndpoint {
                        endpoint: e.clone(),
                        why: err.to_string(),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut backoff = config.initial_backoff;
        let mut last = String::from("no endpoints given");
        let mut attempts = 0;
        let max_message = 256 * 1024 * 1024;
        while attempts < config.attempts.max(1) {
            for (ep, name) in endpoints.iter().zip(&config.endpoints) {
                if attempts >= config.attempts.max(1) {
                    break;
                }
                attempts += 1;
                match ep.connect().await {
                    Ok(channel) => {
                        return Ok(Self {
                            planner: GraspPlannerClient::new(channel.clone())
                                .max_decoding_message_size(max_message)
                                .max_encoding_message_size(max_message),
                            health: HealthClient::new(channel),
                            deadline: config.deadline,
                            endpoint: name.clone(),
                        });
                    }
                    Err(e) => {
                        last = format!("{name}: {e}");
                        tracing::debug!(endpoint = %name, error = %e, "connect failed");
                    }
                }
            }
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(config.max_backoff);
        }
        Err(ClientError::Unreachable {
            endpoints: config.endpoints.clone(),
            attempts,
            last,
        })
    }

    /// The endpoint this client is connected to.
    #[must_use]
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// The same client with another call deadline.
    #[must_use]
    pub fn with_deadline(mut self, deadline: Duration) -> Self {
        self.deadline = deadline;
        self
    }

    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(message);
        r.set_timeout(self.deadline);
        r
    }

    /// Plans grasps (unary).
    pub async fn plan(
        &self,
        request: v1::PlanGraspsRequest,
    ) -> Result<v1::PlanGraspsResponse, ClientError> {
        Ok(self
            .planner
            .clone()
            .plan_grasps(self.request(request))
            .await?
            .into_inner())
    }

    /// Plans grasps, receiving each as it is found; the last message is the ranked result.
    pub async fn stream(
        &self,
        request: v1::PlanGraspsRequest,
    ) -> Result<tonic::Streaming<v1::StreamGraspsResponse>, ClientError> {
        Ok(self
            .planner
            .clone()
            .stream_grasps(self.request(request))
            .await?
            .into_inner())
    }

    /// Validates a gripper.
    pub async fn validate_gripper(
        &self,
        gripper: v1::GripperRef,
    ) -> Result<v1::ValidateGripperResponse, ClientError> {
        let req = v1::ValidateGripperRequest {
            gripper: Some(gripper),
        };
        Ok(self
            .planner
            .clone()
            .validate_gripper(self.request(req))
            .await?
            .into_inner())
    }

    /// Lists the server's catalogue.
    pub async fn list_grippers(
        &self,
        include_spec: bool,
    ) -> Result<v1::ListGrippersResponse, ClientError> {
        let req = v1::ListGrippersRequest { include_spec };
        Ok(self
            .planner
            .clone()
            .list_grippers(self.request(req))
            .await?
            .into_inner())
    }

    /// The health of `service` (`""` for the server as a whole).
    pub async fn health(&self, service: &str) -> Result<ServingStatus, ClientError> {
        let req = HealthCheckRequest {
            service: service.to_owned(),
        };
        let reply = self
            .health
            .clone()
            .check(self.request(req))
            .await?
            .into_inner();
        Ok(ServingStatus::try_from(reply.status).unwrap_or(ServingStatus::Unknown))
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
