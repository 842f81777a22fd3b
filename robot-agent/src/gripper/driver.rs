//! The Robotiq 2F driver over Modbus TCP (`tokio-modbus`).
//!
//! Moves follow Robotiq's handshake: write the target with rGTO clear, then with rGTO set,
//! and poll the status until gPR echoes the target and gOBJ says the fingers stopped.

use std::net::SocketAddr;
use std::time::Duration;

use std::borrow::Cow;

use tokio::time::Instant;
use tokio_modbus::client::{Client, Context, tcp};
use tokio_modbus::{Request, Response, Slave};

use super::robotiq::{
    self, Activation, BLOCK_REGISTERS, Command, ObjectStatus, RegisterMap, RobotiqModel, Status,
};
use super::{Gripper, GripperError, GripperState, JawMove};

/// How often the status is polled while waiting.
const POLL_INTERVAL: Duration = Duration::from_millis(10);

/// Where and what the gripper is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Robotiq2fConfig {
    /// The Modbus TCP address (port 502 on a Robotiq controller).
    pub addr: SocketAddr,
    /// The Modbus unit ID (9 for a Robotiq gripper).
    pub unit_id: u8,
    /// Where the register blocks are.
    pub registers: RegisterMap,
    /// Stroke and ranges.
    pub model: RobotiqModel,
}

/// A Robotiq 2F-85 or 2F-140 on Modbus TCP.
///
/// A call that times out or breaks the transport drops the connection (a late reply would
/// otherwise answer the next request); the next call reconnects.
pub struct Robotiq2f {
    config: Robotiq2fConfig,
    context: Option<Context>,
}

async fn open(
    config: &Robotiq2fConfig,
    deadline: Instant,
    timeout: Duration,
) -> Result<Context, GripperError> {
    tokio::time::timeout_at(
        deadline,
        tcp::connect_slave(config.addr, Slave(config.unit_id)),
    )
    .await
    .map_err(|_| GripperError::Timeout {
        operation: "connecting",
        timeout,
    })?
    .map_err(|source| GripperError::Connect {
        addr: config.addr,
        source,
    })
}

impl Robotiq2f {
    /// Connects.
    pub async fn connect(config: Robotiq2fConfig, timeout: Duration) -> Result<Self, GripperError> {
        let context = open(&config, crate::deadline_after(timeout), timeout).await?;
        Ok(Self {
            config,
            context: Some(context),
        })
    }

    /// The model driven.
    #[must_use]
    pub fn model(&self) -> RobotiqModel {
        self.config.model
    }

    /// One Modbus request and its response.
    async fn call(
        &mut self,
        operation: &'static str,
        request: Request<'_>,
        deadline: Instant,
        timeout: Duration,
    ) -> Result<Response, GripperError> {
        let mut context = match self.context.take() {
            Some(context) => context,
            None => open(&self.config, deadline, timeout).await?,
        };
        let reply = tokio::time::timeout_at(deadline, context.call(request))
            .await
            .map_err(|_| GripperError::Timeout { operation, timeout })?;
        match reply {
            Ok(Ok(response)) => {
                self.context = Some(context);
                Ok(response)
            }
            Ok(Err(code)) => {
                self.context = Some(context);
                Err(GripperError::Exception { operation, code })
            }
            Err(source) => Err(GripperError::Modbus { operation, source }),
        }
    }

    async fn write(
        &mut self,
        operation: &'static str,
        command: Command,
        deadline: Instant,
        timeout: Duration,
    ) -> Result<(), GripperError> {
        let registers = robotiq::to_registers(command.to_bytes());
        let addr = self.config.registers.command;
        let request = Request::WriteMultipleRegisters(addr, Cow::Borrowed(&registers));
        match self.call(operation, request, deadline, timeout).await? {
            Response::WriteMultipleRegisters(a, n) if a == addr && n == BLOCK_REGISTERS => Ok(()),
            other => Err(GripperError::Unexpected {
                operation,
                response: format!("{other:?}"),
            }),
        }
    }

    async fn read(
        &mut self,
        operation: &'static str,
        deadline: Instant,
        timeout: Duration,
    ) -> Result<Status, GripperError> {
        let request = Request::ReadInputRegisters(self.config.registers.status, BLOCK_REGISTERS);
        let words = match self.call(operation, request, deadline, timeout).await? {
            Response::ReadInputRegisters(words) => words,
            other => {
                return Err(GripperError::Unexpected {
                    operation,
                    response: format!("{other:?}"),
                });
            }
        };
        let words: [u16; 3] =
            words
                .as_slice()
                .try_into()
                .map_err(|_| GripperError::Unexpected {
                    operation,
                    response: format!("{} registers, not {BLOCK_REGISTERS}", words.len()),
                })?;
        Ok(Status::from_bytes(robotiq::from_registers(words)))
    }

    /// Polls until `done` holds for the status, failing on a fault.
    async fn poll_until(
        &mut self,
        operation: &'static str,
        deadline: Instant,
        timeout: Duration,
        done: impl Fn(&Status) -> bool,
    ) -> Result<Status, GripperError> {
        loop {
            let status = self.read(operation, deadline, timeout).await?;
            // Minor faults (below 0x08) clear themselves once the cause is gone.
            if status.fault >= 0x08 {
                return Err(GripperError::Fault {
                    operation,
                    code: status.fault,
                });
            }
            if done(&status) {
                return Ok(status);
            }
            if Instant::now() + POLL_INTERVAL > deadline {
                return Err(GripperError::Timeout { operation, timeout });
            }
            tokio::time::sleep(POLL_INTERVAL).await;
        }
    }

    fn state_of(&self, status: Status) -> GripperState {
        GripperState {
            active: status.activation == Activation::Active,
            width_m: self.config.model.width_of_position(status.position),
            object: status.object,
            fault: status.fault,
        }
    }
}

impl Gripper for Robotiq2f {
    fn max_width_m(&self) -> f64 {
        self.config.model.stroke_m
    }

    /// Clears rACT, then sets it and waits for gSTA = 3. Activation runs the fingers through
    /// their stroke: never activate with an object between them.
    async fn activate(&mut self, timeout: Duration) -> Result<(), GripperError> {
        const OPERATION: &str = "activating";
        let deadline = crate::deadline_after(timeout);
        // Clearing rACT first resets a gripper that was active or faulted.
        self.write(OPERATION, Command::default(), deadline, timeout)
            .await?;
        self.poll_until(OPERATION, deadline, timeout, |s| {
            s.activation == Activation::Reset
        })
        .await?;
        let activate = Command {
            activate: true,
            ..Command::default()
        };
        self.write(OPERATION, activate, deadline, timeout).await?;
        self.poll_until(OPERATION, deadline, timeout, |s| {
            s.activation == Activation::Active
        })
        .await?;
        Ok(())
    }

    async fn move_jaws(
        &mut self,
        jaw_move: JawMove,
        timeout: Duration,
    ) -> Result<GripperState, GripperError> {
        const OPERATION: &str = "moving the jaws";
        let model = self.config.model;
        let position = model.position_of_width(jaw_move.width_m).ok_or_else(|| {
            GripperError::InvalidArgument {
                field: "width_m",
                value: jaw_move.width_m,
                expected: format!("0 to {} m", model.stroke_m),
            }
        })?;
        for (field, value) in [
            ("speed_m_s", jaw_move.speed_m_s),
            ("force_n", jaw_move.force_n),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(GripperError::InvalidArgument {
                    field,
                    value,
                    expected: "a finite value ≥ 0".into(),
                });
            }
        }
        let deadline = crate::deadline_after(timeout);
        if self.read(OPERATION, deadline, timeout).await?.activation != Activation::Active {
            return Err(GripperError::NotActive {
                operation: OPERATION,
            });
        }
        let mut command = Command {
            activate: true,
            go: false,
            position,
            speed: model.speed_byte(jaw_move.speed_m_s),
            force: model.force_byte(jaw_move.force_n),
            ..Command::default()
        };
        self.write(OPERATION, command, deadline, timeout).await?;
        command.go = true;
        self.write(OPERATION, command, deadline, timeout).await?;
        let status = self
            .poll_until(OPERATION, deadline, timeout, |s| {
                s.go && s.requested == position && s.object != ObjectStatus::Moving
            })
            .await?;
        Ok(self.state_of(status))
    }

    async fn state(&mut self, timeout: Duration) -> Result<GripperState, GripperError> {
        let deadline = crate::deadline_after(timeout);
        let status = self.read("reading the status", deadline, timeout).await?;
        Ok(self.state_of(status))
    }
}
