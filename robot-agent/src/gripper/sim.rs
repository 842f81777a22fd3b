//! A simulated Robotiq 2F on Modbus TCP: the register map of [`super::robotiq`] served by a
//! `tokio-modbus` server.
//!
//! - Activation: clearing rACT resets the gripper; setting it starts an activation that
//!   takes [`GripperSimConfig::activation_s`] and leaves the fingers open.
//! - Motion: rGTO (a rising edge, or a new target while it is set) starts the fingers toward
//!   rPR at rSP's speed; position follows the clock, scaled by
//!   [`GripperSimConfig::time_scale`].
//! - Objects: [`GripperSim::set_object_width_m`] puts an object of that width between the
//!   fingers. Closing stops on it (gOBJ = 2 at the object's width); with no object the
//!   fingers reach rPR (gOBJ = 3). Removing a held object lets the fingers close on.
//!   Opening is never blocked (grips from inside are not modelled).
//! - Physics: with a [`JawPhysics`] (the physics cell), every finger motion is first run
//!   there, and the width the fingers stop on a part at becomes the object's width; a held
//!   part the physics cell no longer has between the fingers lets them close on.
//! - Faults: rGTO before activation is gFLT 0x07, during activation 0x05; rATR releases at
//!   the slowest speed (0x0B) and ends in 0x0F until rACT is cleared.
//! - Addresses outside the two blocks are refused with exception 0x02 (illegal data
//!   address), quantities of 0 or above 125 with 0x03, other functions with 0x01.

use std::future::{Ready, ready};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_modbus::server::tcp::{Server, accept_tcp_connection};
use tokio_modbus::{ExceptionCode, Request, Response, SlaveRequest};

use super::robotiq::{
    self, Activation, BLOCK_REGISTERS, Command, ObjectStatus, RegisterMap, RobotiqModel, Status,
};
use crate::simulator::{MAX_DURATION_S, MAX_TIME_SCALE, MIN_SPEED_LIMIT, SimError};

/// The most registers one Modbus request may read or write.
const MAX_QUANTITY: u16 = 125;

/// The simulator's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GripperSimConfig {
    /// Where to serve Modbus TCP.
    pub addr: SocketAddr,
    /// The model: stroke and ranges.
    pub model: RobotiqModel,
    /// Where the register blocks are.
    pub registers: RegisterMap,
    /// Wall seconds per simulated second (0 = motions finish at once).
    pub time_scale: f64,
    /// How long activation takes, simulated seconds.
    pub activation_s: f64,
}

impl Default for GripperSimConfig {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 5020)),
            model: RobotiqModel::TWO_F_85,
            registers: RegisterMap::TCP,
            time_scale: 1.0,
            activation_s: 1.5,
        }
    }
}

impl GripperSimConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), SimError> {
        let m = &self.model;
        let checks = [
            (
                "time_scale",
                self.time_scale,
                (0.0..=MAX_TIME_SCALE).contains(&self.time_scale),
                "0 to 1000",
            ),
            (
                "activation_s",
                self.activation_s,
                (0.0..=MAX_DURATION_S).contains(&self.activation_s),
                "0 to 1e6 seconds",
            ),
            ("model.stroke_m", m.stroke_m, m.stroke_m > 0.0, "metres > 0"),
            (
                "model.min_speed_m_s",
                m.min_speed_m_s,
                m.min_speed_m_s >= MIN_SPEED_LIMIT,
                "at least 0.001 m/s",
            ),
            (
                "model.max_speed_m_s",
                m.max_speed_m_s,
                m.max_speed_m_s > m.min_speed_m_s,
                "above min_speed_m_s",
            ),
            (
                "model.max_force_n",
                m.max_force_n,
                m.max_force_n > m.min_force_n,
                "above min_force_n",
            ),
        ];
        for (field, value, ok, expected) in checks {
            if !(value.is_finite() && ok) {
                return Err(SimError::Config {
                    field,
                    value: value.to_string(),
                    expected,
                });
            }
        }
        Ok(())
    }
}

/// The physics behind the simulated fingers: the cell in which they really close on parts.
pub trait JawPhysics: Send + Sync {
    /// Drives the fingers toward `width_m` at `speed_m_s`, each pushing with at most
    /// `force_n`, until they stop; returns the width at which they stopped on a part held
    /// between them, `None` when they hold nothing.
    fn move_jaws(&self, width_m: f64, speed_m_s: f64, force_n: f64) -> Option<f64>;

    /// Whether a part is still held between the fingers.
    fn holds(&self) -> bool;
}

/// A [`JawPhysics`] for `Debug` output.
#[derive(Clone)]
struct Physics(Arc<dyn JawPhysics>);

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("JawPhysics")
    }
}

/// A moving finger pair, in position bytes (continuous).
#[derive(Debug, Clone, Copy)]
struct Motion {
    from: f64,
    to: f64,
    bytes_per_s: f64,
    started: Instant,
}

/// The gripper's state; everything time-dependent is brought up to date by `update`.
#[derive(Debug)]
struct Jaw {
    config: GripperSimConfig,
    command: Command,
    activation: Activation,
    activation_done: Option<Instant>,
    position: f64,
    motion: Option<Motion>,
    object: ObjectStatus,
    object_width_m: Option<f64>,
    fault: u8,
    physics: Option<Physics>,
}

impl Jaw {
    fn new(config: GripperSimConfig, physics: Option<Physics>) -> Self {
        Self {
            physics,
            config,
            command: Command::default(),
            activation: Activation::Reset,
            activation_done: None,
            position: 0.0,
            motion: None,
            object: ObjectStatus::Moving,
            object_width_m: None,
            fault: 0,
        }
    }

    fn wall(&self, simulated_s: f64) -> Duration {
        Duration::from_secs_f64(simulated_s * self.config.time_scale)
    }

    /// Position byte where closing meets the object, if one is set.
    fn object_position(&self) -> Option<f64> {
        let stroke = self.config.model.stroke_m;
        self.object_width_m
            .map(|w| 255.0 * (1.0 - w.clamp(0.0, stroke) / stroke))
    }

    fn update(&mut self, now: Instant) {
        if let Some(done) = self.activation_done.filter(|d| now >= *d) {
            self.activation_done = None;
            self.activation = Activation::Active;
            self.position = 0.0;
            self.object = ObjectStatus::AtPosition;
            if self.command.go {
                self.fault = 0;
                self.start_motion(done);
            }
        }
        let Some(m) = self.motion else { return };
        let elapsed_s = now.saturating_duration_since(m.started).as_secs_f64();
        let travelled = if self.config.time_scale > 0.0 {
            m.bytes_per_s * elapsed_s / self.config.time_scale
        } else {
            f64::INFINITY
        };
        let closing = m.to > m.from;
        // The object stops closing fingers that have not passed it yet: one wider than the
        // opening the motion started from is not between them.
        let contact = self
            .object_position()
            .filter(|p| closing && *p >= m.from - 1e-9 && *p <= m.to);
        let stop = contact.unwrap_or(m.to);
        let reached = if closing {
            m.from + travelled >= stop
        } else {
            m.from - travelled <= stop
        };
        if reached {
            self.position = stop;
            self.motion = None;
            self.object = if contact.is_some() {
                ObjectStatus::HeldClosing
            } else {
                ObjectStatus::AtPosition
            };
            if self.command.auto_release {
                self.fault = 0x0F;
            }
        } else {
            self.position = if closing {
                m.from + travelled
            } else {
                m.from - travelled
            };
            self.object = ObjectStatus::Moving;
        }
    }

    fn start_motion(&mut self, now: Instant) {
        let (to, speed) = if self.command.auto_release {
            (
                if self.command.release_opening {
                    0.0
                } else {
                    255.0
                },
                0,
            )
        } else {
            (f64::from(self.command.position), self.command.speed)
        };
        if let Some(physics) = &self.physics {
            let model = self.config.model;
            self.object_width_m = physics.0.move_jaws(
                model.width_of_position(to.round() as u8),
                model.speed_of_byte(speed),
                model.force_of_byte(self.command.force),
            );
        }
        self.motion = Some(Motion {
            from: self.position,
            to,
            bytes_per_s: self.config.model.position_rate_per_s(speed),
            started: now,
        });
        self.object = ObjectStatus::Moving;
        self.update(now);
    }

    fn write(&mut self, new: Command, now: Instant) {
        self.update(now);
        let old = self.command;
        self.command = new;
        if !new.activate {
            // Clearing rACT resets the gripper; asking it to move meanwhile is a fault.
            *self = Self {
                command: new,
                object_width_m: self.object_width_m,
                position: self.position,
                fault: if new.go { 0x07 } else { 0 },
                ..Self::new(self.config, self.physics.clone())
            };
            return;
        }
        if !old.activate {
            self.activation = Activation::Activating;
            self.activation_done = Some(now + self.wall(self.config.activation_s));
            self.motion = None;
        }
        if new.auto_release && !old.auto_release && self.activation == Activation::Active {
            self.fault = 0x0B;
            self.start_motion(now);
            return;
        }
        if new.auto_release {
            return;
        }
        if !new.go {
            // Clearing rGTO stops the fingers where they are.
            self.motion = None;
            return;
        }
        match self.activation {
            Activation::Reset => self.fault = 0x07,
            Activation::Activating => self.fault = 0x05,
            Activation::Active => {
                let retarget =
                    (new.position, new.speed, new.force) != (old.position, old.speed, old.force);
                if !old.go || retarget {
                    self.fault = 0;
                    self.start_motion(now);
                }
            }
        }
    }

    fn status(&mut self, now: Instant) -> Status {
        self.update(now);
        let lost = self.object == ObjectStatus::HeldClosing
            && self.physics.as_ref().is_some_and(|p| !p.0.holds());
        if lost {
            // The part slipped out in the physics cell: the fingers close on.
            self.object_width_m = None;
            self.start_motion(now);
        }
        let holding = self.object == ObjectStatus::HeldClosing;
        Status {
            activate: self.command.activate,
            go: self.command.go,
            activation: self.activation,
            object: if self.activation == Activation::Active {
                self.object
            } else {
                ObjectStatus::Moving
            },
            fault: self.fault,
            requested: self.command.position,
            position: self.position.round().clamp(0.0, 255.0) as u8,
            // About 10 mA a count; a held object draws current in proportion to the force.
            current: if holding {
                10 + self.command.force / 4
            } else {
                0
            },
        }
    }

    fn set_object_width_m(&mut self, width_m: Option<f64>, now: Instant) {
        self.update(now);
        self.object_width_m = width_m;
        // A held object that is gone or narrower lets the fingers close on.
        let slipped = self
            .object_position()
            .is_none_or(|p| p > self.position + 1e-9);
        if self.object == ObjectStatus::HeldClosing && slipped {
            self.start_motion(now);
        }
    }
}

#[derive(Clone)]
struct Registers {
    jaw: Arc<Mutex<Jaw>>,
    map: RegisterMap,
}

impl Registers {
    fn jaw(&self) -> MutexGuard<'_, Jaw> {
        self.jaw.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The offset of `[addr, addr + count)` inside the block at `base`.
    fn offset(base: u16, addr: u16, count: u16) -> Result<usize, ExceptionCode> {
        if count == 0 || count > MAX_QUANTITY {
            return Err(ExceptionCode::IllegalDataValue);
        }
        let start = addr
            .checked_sub(base)
            .ok_or(ExceptionCode::IllegalDataAddress)?;
        if u32::from(start) + u32::from(count) > u32::from(BLOCK_REGISTERS) {
            return Err(ExceptionCode::IllegalDataAddress);
        }
        Ok(usize::from(start))
    }

    fn read(base: u16, addr: u16, count: u16, bytes: [u8; 6]) -> Result<Vec<u16>, ExceptionCode> {
        let start = Self::offset(base, addr, count)?;
        let block = robotiq::to_registers(bytes);
        Ok(block[start..start + usize::from(count)].to_vec())
    }

    fn write(&self, addr: u16, words: &[u16]) -> Result<(), ExceptionCode> {
        let count = u16::try_from(words.len()).map_err(|_| ExceptionCode::IllegalDataValue)?;
        let start = Self::offset(self.map.command, addr, count)?;
        let mut jaw = self.jaw();
        let mut block = robotiq::to_registers(jaw.command.to_bytes());
        block[start..start + words.len()].copy_from_slice(words);
        jaw.write(
            Command::from_bytes(robotiq::from_registers(block)),
            Instant::now(),
        );
        Ok(())
    }

    fn answer(&self, request: Request<'_>) -> Result<Response, ExceptionCode> {
        match request {
            Request::ReadInputRegisters(addr, count) => {
                let status = self.jaw().status(Instant::now()).to_bytes();
                Self::read(self.map.status, addr, count, status).map(Response::ReadInputRegisters)
            }
            Request::ReadHoldingRegisters(addr, count) => {
                let command = self.jaw().command.to_bytes();
                Self::read(self.map.command, addr, count, command)
                    .map(Response::ReadHoldingRegisters)
            }
            Request::WriteMultipleRegisters(addr, words) => {
                self.write(addr, &words)?;
                Ok(Response::WriteMultipleRegisters(addr, words.len() as u16))
            }
            Request::WriteSingleRegister(addr, word) => {
                self.write(addr, &[word])?;
                Ok(Response::WriteSingleRegister(addr, word))
            }
            _ => Err(ExceptionCode::IllegalFunction),
        }
    }
}

impl tokio_modbus::server::Service for Registers {
    type Request = SlaveRequest<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = Ready<Result<Response, ExceptionCode>>;

    fn call(&self, request: Self::Request) -> Self::Future {
        ready(self.answer(request.request))
    }
}

/// What the simulated gripper is doing, for tests and the physics cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimState {
    /// The fingers' opening, metres.
    pub width_m: f64,
    /// gOBJ.
    pub object: ObjectStatus,
    /// gSTA.
    pub activation: Activation,
    /// gFLT.
    pub fault: u8,
}

/// A running simulator; dropping it stops it.
pub struct GripperSim {
    addr: SocketAddr,
    registers: Registers,
    task: JoinHandle<()>,
}

impl GripperSim {
    /// Validates `config`, binds and starts serving.
    pub async fn start(config: GripperSimConfig) -> Result<Self, SimError> {
        Self::start_with_physics(config, None).await
    }

    /// [`GripperSim::start`] with the fingers' motions run in `physics` first, which then
    /// says what they hold.
    pub async fn start_with_physics(
        config: GripperSimConfig,
        physics: Option<Arc<dyn JawPhysics>>,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let bind_error = |source| SimError::Bind {
            addr: config.addr,
            source,
        };
        let listener = TcpListener::bind(config.addr).await.map_err(bind_error)?;
        let addr = listener.local_addr().map_err(bind_error)?;
        let registers = Registers {
            jaw: Arc::new(Mutex::new(Jaw::new(config, physics.map(Physics)))),
            map: config.registers,
        };
        let service = registers.clone();
        let task = tokio::spawn(async move {
            let on_connected = |stream, peer| {
                let service = service.clone();
                async move { accept_tcp_connection(stream, peer, move |_| Ok(Some(service.clone()))) }
            };
            let on_error =
                |error: std::io::Error| tracing::debug!(%error, "Modbus connection ended");
            if let Err(error) = Server::new(listener).serve(&on_connected, on_error).await {
                tracing::error!(%error, "gripper simulator stopped");
            }
        });
        tracing::info!(%addr, "gripper simulator listening");
        Ok(Self {
            addr,
            registers,
            task,
        })
    }

    /// Where it serves.
    #[must_use]
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Puts an object of `width_m` between the fingers, or takes it away (`None`). A width
    /// that is not finite counts as no object; one wider than the stroke is never reached
    /// (the fingers are already on it when closing starts).
    pub fn set_object_width_m(&self, width_m: Option<f64>) {
        let width_m = width_m.filter(|w| w.is_finite());
        self.registers
            .jaw()
            .set_object_width_m(width_m, Instant::now());
    }

    /// The gripper now.
    #[must_use]
    pub fn state(&self) -> SimState {
        let mut jaw = self.registers.jaw();
        let status = jaw.status(Instant::now());
        SimState {
            width_m: jaw.config.model.width_of_position(status.position),
            object: status.object,
            activation: status.activation,
            fault: status.fault,
        }
    }
}

impl Drop for GripperSim {
    fn drop(&mut self) {
        self.task.abort();
    }
}
