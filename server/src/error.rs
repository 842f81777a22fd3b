//! Every way a call can fail, and the one place each becomes a `tonic::Status`.

use grasp_proto::ConversionError;
use tonic::{Code, Status};

/// Why a call failed.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A request field is malformed (the message names it).
    #[error(transparent)]
    Conversion(#[from] ConversionError),
    /// The request names a gripper the catalogue lacks.
    #[error("gripper.name: no gripper named {name:?} in this server's catalogue (known: {known})")]
    UnknownGripper {
        /// The name asked for.
        name: String,
        /// The names there are, comma-separated.
        known: String,
    },
    /// `MODE_LEARNED` for a gripper the server holds no model for.
    #[error(
        "mode: MODE_LEARNED needs a learned model for gripper {gripper:?}, and this server has none ({where_})"
    )]
    NoModel {
        /// The gripper.
        gripper: String,
        /// Where models come from, for the message.
        where_: String,
    },
    /// The client's deadline had passed (or left no time to plan) when the call arrived.
    #[error("the deadline had already passed when the request arrived")]
    DeadlinePassed,
    /// Every plan slot and queue place is taken.
    #[error(
        "server busy: {slots} plans running and {queued} waiting; retry in {} ms (grpc-retry-pushback-ms) or use another replica",
        retry_after.as_millis()
    )]
    Overloaded {
        /// Plan slots.
        slots: usize,
        /// Queue places.
        queued: usize,
        /// The call's turn in the virtual queue ([`crate::admission::Turns`]).
        retry_after: std::time::Duration,
    },
    /// The bodies of the calls being received would take more than `--max-inflight-bytes`.
    #[error(
        "server busy: request bodies in flight would exceed this server's limit of {limit} bytes (--max-inflight-bytes); retry with backoff or use another replica"
    )]
    RequestBytes {
        /// The limit.
        limit: usize,
    },
    /// The call was stopped while its cloud was prepared: the client went away, or its
    /// deadline passed.
    #[error("{}", match .0 {
        grasp_planner::Stopped::Cancelled => "the call was cancelled while its cloud was prepared",
        grasp_planner::Stopped::DeadlineExceeded => "the deadline passed while the cloud was prepared (decode, normal estimation)",
    })]
    Stopped(grasp_planner::Stopped),
    /// The server is shutting down.
    #[error("server is shutting down; retry on another replica")]
    Draining,
    /// The planner refused the request.
    #[error(transparent)]
    Plan(#[from] grasp_planner::PlanError),
    /// A bug or a lost worker thread.
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<ServiceError> for Status {
    fn from(err: ServiceError) -> Self {
        let code = match &err {
            ServiceError::Plan(grasp_planner::PlanError::LearnedUnavailable)
            | ServiceError::NoModel { .. } => Code::FailedPrecondition,
            ServiceError::Conversion(_) | ServiceError::Plan(_) => Code::InvalidArgument,
            ServiceError::UnknownGripper { .. } => Code::NotFound,
            ServiceError::DeadlinePassed
            | ServiceError::Stopped(grasp_planner::Stopped::DeadlineExceeded) => {
                Code::DeadlineExceeded
            }
            ServiceError::Stopped(grasp_planner::Stopped::Cancelled) => Code::Cancelled,
            ServiceError::Overloaded { .. } | ServiceError::RequestBytes { .. } => {
                Code::ResourceExhausted
            }
            ServiceError::Draining => Code::Unavailable,
            ServiceError::Internal(_) => Code::Internal,
        };
        let mut status = Status::new(code, err.to_string());
        if let ServiceError::Overloaded { retry_after, .. } = &err
            && let Ok(ms) = retry_after.as_millis().to_string().parse()
        {
            status
                .metadata_mut()
                .insert(grasp_proto::RETRY_PUSHBACK_KEY, ms);
        }
        status
    }
}
