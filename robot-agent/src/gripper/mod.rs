//! Grippers: the [`Gripper`] trait the pick loop drives, and Robotiq 2F-85 / 2F-140 over
//! Modbus TCP: the register map and unit conversions ([`robotiq`]), the driver
//! ([`Robotiq2f`]) and a simulator ([`sim`]) that serves the same registers.

pub mod driver;
pub mod robotiq;
pub mod sim;
pub mod smc;

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

pub use driver::Robotiq2f;
pub use robotiq::{ObjectStatus, RobotiqModel};

/// A move of the jaws: to `width_m` (the distance between the fingers) at `speed_m_s`,
/// squeezing an object with at most `force_n`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JawMove {
    /// Target opening, metres (0 = closed).
    pub width_m: f64,
    /// Finger speed, metres per second (clamped to the model's range).
    pub speed_m_s: f64,
    /// Grip force limit, newtons (clamped to the model's range).
    pub force_n: f64,
}

/// What the gripper reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperState {
    /// Activated and ready to move.
    pub active: bool,
    /// Current opening, metres.
    pub width_m: f64,
    /// Moving, stopped on an object, or at the requested position.
    pub object: ObjectStatus,
    /// The device's fault code, 0 when none.
    pub fault: u8,
}

impl GripperState {
    /// Stopped on an object while closing: something is held.
    #[must_use]
    pub fn holds_object(&self) -> bool {
        self.object == ObjectStatus::HeldClosing
    }
}

/// A parallel-jaw gripper. Every call takes a timeout.
///
/// The pick loop uses this trait only, so a simulated gripper, the Robotiq driver, or a
/// future gripper wired to the robot's digital I/O are interchangeable.
pub trait Gripper: Send {
    /// The widest opening, metres.
    fn max_width_m(&self) -> f64;

    /// Activates (or re-activates) the gripper and waits until it is ready.
    fn activate(
        &mut self,
        timeout: Duration,
    ) -> impl Future<Output = Result<(), GripperError>> + Send;

    /// Moves the jaws and waits until they stop: at the target, or on an object.
    fn move_jaws(
        &mut self,
        jaw_move: JawMove,
        timeout: Duration,
    ) -> impl Future<Output = Result<GripperState, GripperError>> + Send;

    /// The current state.
    fn state(
        &mut self,
        timeout: Duration,
    ) -> impl Future<Output = Result<GripperState, GripperError>> + Send;

    /// Opens fully.
    fn open(
        &mut self,
        speed_m_s: f64,
        force_n: f64,
        timeout: Duration,
    ) -> impl Future<Output = Result<GripperState, GripperError>> + Send {
        let width_m = self.max_width_m();
        self.move_jaws(
            JawMove {
                width_m,
                speed_m_s,
                force_n,
            },
            timeout,
        )
    }

    /// Closes fully, stopping on an object if there is one.
    fn close(
        &mut self,
        speed_m_s: f64,
        force_n: f64,
        timeout: Duration,
    ) -> impl Future<Output = Result<GripperState, GripperError>> + Send {
        self.move_jaws(
            JawMove {
                width_m: 0.0,
                speed_m_s,
                force_n,
            },
            timeout,
        )
    }
}

/// Why a gripper call failed. Each variant names the operation.
#[derive(Debug, thiserror::Error)]
pub enum GripperError {
    /// The TCP connection could not be opened.
    #[error("connecting to the gripper at {addr}: {source}")]
    Connect {
        /// The address tried.
        addr: SocketAddr,
        /// The socket error.
        source: std::io::Error,
    },
    /// The Modbus transport or protocol failed.
    #[error("{operation}: {source}")]
    Modbus {
        /// What was being done.
        operation: &'static str,
        /// The error.
        source: tokio_modbus::Error,
    },
    /// The device answered with a Modbus exception.
    #[error("{operation}: the gripper answered with the Modbus exception {code}")]
    Exception {
        /// What was being done.
        operation: &'static str,
        /// The exception.
        code: tokio_modbus::ExceptionCode,
    },
    /// The device answered something other than what was asked.
    #[error("{operation}: unexpected response {response}")]
    Unexpected {
        /// What was being done.
        operation: &'static str,
        /// The response received.
        response: String,
    },
    /// The call's timeout passed.
    #[error("{operation}: not done within {timeout:?}")]
    Timeout {
        /// What was being waited for.
        operation: &'static str,
        /// The timeout.
        timeout: Duration,
    },
    /// The gripper reports a fault.
    #[error("{operation}: gripper fault 0x{code:02X} ({})", robotiq::describe_fault(*code))]
    Fault {
        /// What was being done.
        operation: &'static str,
        /// gFLT.
        code: u8,
    },
    /// The robot I/O the gripper is wired to failed (the SMC jaw over RMI).
    #[error("{operation}: robot I/O: {source}")]
    RobotIo {
        /// What was being done.
        operation: &'static str,
        /// The RMI error.
        source: crate::rmi::RmiError,
    },
    /// A move before activation.
    #[error("{operation}: the gripper is not activated")]
    NotActive {
        /// What was being done.
        operation: &'static str,
    },
    /// An argument outside what the gripper accepts.
    #[error("{field} = {value} is out of range: expected {expected}")]
    InvalidArgument {
        /// The argument.
        field: &'static str,
        /// Its value.
        value: f64,
        /// The range accepted.
        expected: String,
    },
}
