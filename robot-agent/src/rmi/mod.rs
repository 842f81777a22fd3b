//! FANUC Remote Motion Interface (RMI): the driver ([`RmiDriver`]) and a simulated controller
//! ([`sim`]) that speaks the same protocol over TCP.
//!
//! - [`wire`]: `\r\n` framing, packets classified by their first key, error IDs.
//! - [`xyzwpr`]: the only place FANUC units (mm, degrees, XYZWPR, controller joint angles)
//!   meet the planner's metres and radians.
//! - [`driver`]: the session (connect dance, commands, pipelined instructions, recovery).
//! - [`sim`]: the controller simulator, with the planner's kinematics of the LR Mate 200iD/7L.

pub mod driver;
pub mod sim;
pub mod wire;
pub mod xyzwpr;

use std::net::SocketAddr;
use std::time::Duration;

use grasp_planner::math::Pose;
use serde_json::{Map, Value, json};

pub use crate::robot::Motion;
pub use driver::{Recovery, RmiDriver};
pub use wire::Configuration;

use wire::describe_error_id;

/// Why an RMI call failed. Each variant names the command it was for.
#[derive(Debug, thiserror::Error)]
pub enum RmiError {
    /// The TCP connection could not be opened.
    #[error("connecting to the RMI controller at {addr}: {source}")]
    Connect {
        /// The address tried.
        addr: SocketAddr,
        /// The socket error.
        source: std::io::Error,
    },
    /// Sending failed.
    #[error("sending {command}: {source}")]
    Io {
        /// The command being sent.
        command: &'static str,
        /// The socket error.
        source: std::io::Error,
    },
    /// No reply within the call's timeout.
    #[error("{command}: no reply within {timeout:?}")]
    Timeout {
        /// The command waited for.
        command: &'static str,
        /// The timeout that passed.
        timeout: Duration,
    },
    /// The controller refused a command.
    #[error("{command} refused: {}", describe_error_id(*error_id))]
    Rejected {
        /// The command.
        command: &'static str,
        /// The controller's `ErrorID`.
        error_id: u32,
    },
    /// A reply lacked a field the command needs.
    #[error("{command}: the reply has no {field}")]
    MissingField {
        /// The command.
        command: &'static str,
        /// The missing field.
        field: &'static str,
    },
    /// A reply field could not be read.
    #[error("{command}: bad {field} in the reply: {value}")]
    BadValue {
        /// The command.
        command: &'static str,
        /// The field.
        field: &'static str,
        /// The value found, or why it could not be read.
        value: String,
    },
    /// An argument cannot be sent to a controller.
    #[error("{field} = {value} is out of range: expected {expected}")]
    InvalidArgument {
        /// The argument (or position field) at fault.
        field: &'static str,
        /// Its value.
        value: String,
        /// The range accepted.
        expected: &'static str,
    },
    /// The connection is gone (closed, terminated by the controller, or broken).
    #[error("{command}: the RMI session is closed: {detail}")]
    Closed {
        /// The command that found it closed.
        command: &'static str,
        /// Why.
        detail: String,
    },
    /// Motion has stopped and needs [`RmiDriver::recover`].
    #[error("motion stopped: {0}")]
    Stopped(Stop),
    /// [`RmiDriver::wait`] on a sequence ID that was never sent or already claimed.
    #[error("no instruction with SequenceID {sequence_id} is outstanding")]
    UnknownSequenceId {
        /// The sequence ID asked for.
        sequence_id: u32,
    },
}

impl RmiError {
    /// A reply's value that is not finite, as [`RmiError::BadValue`].
    fn check_reply_finite(
        command: &'static str,
        non_finite: Option<(&'static str, f64)>,
    ) -> Result<(), Self> {
        non_finite.map_or(Ok(()), |(field, value)| {
            Err(Self::BadValue {
                command,
                field,
                value: value.to_string(),
            })
        })
    }

    /// An argument's value that is not finite, as [`RmiError::InvalidArgument`].
    fn check_argument_finite(non_finite: Option<(&'static str, f64)>) -> Result<(), Self> {
        non_finite.map_or(Ok(()), |(field, value)| {
            Err(Self::InvalidArgument {
                field,
                value: value.to_string(),
                expected: "a finite number",
            })
        })
    }
}

/// Why motion stopped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Stop {
    /// The controller refused an instruction.
    #[error("{instruction} refused: {}", describe_error_id(*error_id))]
    Refused {
        /// The instruction's name as the refusal gives it (only `ErrorID` of a refusal is
        /// reliable, so it names no sequence ID).
        instruction: String,
        /// The controller's `ErrorID`.
        error_id: u32,
    },
    /// The controller pushed `FRC_SystemFault`.
    #[error("system fault (SequenceID {sequence_id:?})")]
    SystemFault {
        /// The instruction executing when it happened, where the controller said.
        sequence_id: Option<u32>,
    },
    /// The queue was dropped by `FRC_Abort` / `FRC_Initialize`.
    #[error("the instruction queue was aborted")]
    Aborted,
    /// The session ended before the instruction was answered.
    #[error("the session ended")]
    Disconnected,
}

/// How a motion ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// `FINE`: stop exactly at the target. The last motion of a queue must be `FINE`, or it
    /// never completes.
    Fine,
    /// `CNT` with a rounding value 1–100 (100 = smoothest).
    Cnt(u8),
}

impl Termination {
    fn insert(self, body: &mut Map<String, Value>) -> Result<(), RmiError> {
        let (term_type, value) = match self {
            Self::Fine => ("FINE", 0),
            Self::Cnt(v @ 1..=100) => ("CNT", v),
            Self::Cnt(v) => {
                return Err(RmiError::InvalidArgument {
                    field: "termination",
                    value: format!("CNT{v}"),
                    expected: "CNT1 to CNT100",
                });
            }
        };
        body.insert("TermType".into(), json!(term_type));
        body.insert("TermValue".into(), json!(value));
        Ok(())
    }
}

/// `ProgramStatus` of `FRC_GetStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgramStatus {
    /// 0: running.
    Running,
    /// 1: paused (also in HOLD).
    Paused,
    /// 2: aborted.
    Aborted,
    /// Any other code.
    Other(u64),
}

impl ProgramStatus {
    /// The status of a wire code.
    #[must_use]
    pub fn from_code(code: u64) -> Self {
        match code {
            0 => Self::Running,
            1 => Self::Paused,
            2 => Self::Aborted,
            other => Self::Other(other),
        }
    }

    /// The wire code.
    #[must_use]
    pub fn code(self) -> u64 {
        match self {
            Self::Running => 0,
            Self::Paused => 1,
            Self::Aborted => 2,
            Self::Other(code) => code,
        }
    }
}

/// The reply to `FRC_GetStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RmiStatus {
    /// Servo power is on.
    pub servo_ready: bool,
    /// The teach pendant is enabled (RMI cannot move the robot).
    pub pendant_enabled: bool,
    /// `RMIMotionStatus` as the controller reports it.
    pub motion_status: u64,
    /// Running, paused or aborted.
    pub program_status: ProgramStatus,
    /// Single-step mode is on.
    pub single_step: bool,
    /// The current tool frame number.
    pub utool_number: u64,
    /// The current user frame number.
    pub uframe_number: u64,
    /// The sequence ID the controller expects next.
    pub next_sequence_id: u32,
    /// The speed override, percent.
    pub override_percent: u64,
}

/// The reply to `FRC_ReadCartesianPosition`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianPosition {
    /// The tool pose in the user frame, metres.
    pub uframe_from_tool: Pose,
    /// The arm configuration and the frame numbers the pose is in.
    pub configuration: Configuration,
}
