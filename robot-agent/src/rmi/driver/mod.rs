//! The RMI client: one session with a controller.
//!
//! A background task owns the socket's read half and hands each packet to the driver through
//! a bounded channel, so a timeout never cuts a packet in half. Commands are sent one at a
//! time and answered in order; instructions ([`RmiDriver::queue`]) are pipelined, at most
//! [`MAX_OUTSTANDING_INSTRUCTIONS`](super::wire::MAX_OUTSTANDING_INSTRUCTIONS) at once, with
//! consecutive sequence IDs. Their replies arrive when the motion has been executed and are
//! collected whenever the driver reads.
//!
//! A command reply that arrives after its command timed out is skipped when the next
//! command has another name; after a timeout on a command that is sent again at once, the
//! late reply may answer the repeat.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::Duration;

use grasp_planner::reach::Joints;
use serde_json::{Map, Value, json};
use tokio::io::BufReader;
use tokio::net::TcpStream;
use tokio::net::tcp::OwnedWriteHalf;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

mod queue;

pub use queue::Recovery;

use super::wire::{self, Configuration, Kind, Packet};
use super::xyzwpr::{JointAngle, Position};
use super::{CartesianPosition, ProgramStatus, RmiError, RmiStatus, Stop};

/// Packets the reader task may hold before it waits for the driver: more than a controller
/// ever has in flight (eight instruction replies, one command reply, pushes).
const INCOMING_CAPACITY: usize = 32;

/// Finished instructions whose results nobody has asked for yet that the driver keeps.
const MAX_UNCLAIMED_RESULTS: usize = 64;

enum Incoming {
    Packet(Packet),
    Malformed(String),
    Closed(String),
}

/// A session with a FANUC controller's Remote Motion Interface.
///
/// Poses are `uframe_from_tool` in metres (the current user frame and tool frame, set with
/// [`RmiDriver::set_uframe_utool`]); joint angles are the planner's [`Joints`] in radians.
/// Every call takes a timeout and fails with [`RmiError::Timeout`] when it passes.
pub struct RmiDriver {
    writer: OwnedWriteHalf,
    incoming: mpsc::Receiver<Incoming>,
    reader: JoinHandle<()>,
    next_sequence_id: u32,
    /// Sequence ID → instruction name of every instruction sent and not yet answered.
    outstanding: BTreeMap<u32, &'static str>,
    /// Results of answered instructions, until [`RmiDriver::wait`] claims them.
    finished: BTreeMap<u32, Result<(), RmiError>>,
    stopped: Option<Stop>,
    /// After a refusal, the controller's `NextSequenceID` while its program still runs (0
    /// when it is held): the instructions below it may still finish.
    accepted_below: Option<u32>,
    lost: Option<String>,
    configuration: Configuration,
}

impl RmiDriver {
    /// Connects: `FRC_Connect` to `connect_addr` (port 16001 on a controller), then opens the
    /// session on the port the reply names, at the same host.
    pub async fn connect(connect_addr: SocketAddr, timeout: Duration) -> Result<Self, RmiError> {
        let deadline = crate::deadline_after(timeout);
        let timed_out = || RmiError::Timeout {
            command: "FRC_Connect",
            timeout,
        };
        let port = tokio::time::timeout_at(deadline, request_session_port(connect_addr))
            .await
            .map_err(|_| timed_out())??;
        let session_addr = SocketAddr::new(connect_addr.ip(), port);
        let stream = tokio::time::timeout_at(deadline, TcpStream::connect(session_addr))
            .await
            .map_err(|_| timed_out())?
            .map_err(|source| RmiError::Connect {
                addr: session_addr,
                source,
            })?;
        stream.set_nodelay(true).ok();
        let (read_half, writer) = stream.into_split();
        let (tx, incoming) = mpsc::channel(INCOMING_CAPACITY);
        let reader = tokio::spawn(read_packets(BufReader::new(read_half), tx));
        tracing::info!(%session_addr, "RMI session open");
        Ok(Self {
            writer,
            incoming,
            reader,
            next_sequence_id: 1,
            outstanding: BTreeMap::new(),
            finished: BTreeMap::new(),
            stopped: None,
            accepted_below: None,
            lost: None,
            configuration: Configuration::nut(0, 1),
        })
    }

    /// `FRC_Initialize`: takes program control. Sequence IDs restart at 1.
    pub async fn initialize(&mut self, timeout: Duration) -> Result<(), RmiError> {
        self.command("FRC_Initialize", json!({"GroupMask": 1}), timeout)
            .await?;
        self.forget_outstanding(&Stop::Aborted);
        self.next_sequence_id = 1;
        self.stopped = None;
        self.accepted_below = None;
        Ok(())
    }

    /// `FRC_SetUFrameUTool`: the frames of every later pose, read or commanded.
    pub async fn set_uframe_utool(
        &mut self,
        uframe_number: u8,
        utool_number: u8,
        timeout: Duration,
    ) -> Result<(), RmiError> {
        let body = json!({"UFrameNumber": uframe_number, "UToolNumber": utool_number, "Group": 1});
        self.command("FRC_SetUFrameUTool", body, timeout).await?;
        self.configuration.uframe_number = uframe_number;
        self.configuration.utool_number = utool_number;
        Ok(())
    }

    /// The arm configuration sent with Cartesian motions ("N U T, 0, 0, 0" unless changed).
    pub fn set_configuration(&mut self, configuration: Configuration) {
        self.configuration = configuration;
    }

    /// `FRC_GetStatus`.
    pub async fn status(&mut self, timeout: Duration) -> Result<RmiStatus, RmiError> {
        const COMMAND: &str = "FRC_GetStatus";
        let reply = self.command(COMMAND, json!({}), timeout).await?;
        let field = |key: &'static str| {
            reply.uint(key).ok_or(RmiError::MissingField {
                command: COMMAND,
                field: key,
            })
        };
        Ok(RmiStatus {
            servo_ready: field("ServoReady")? != 0,
            pendant_enabled: field("TPMode")? != 0,
            motion_status: field("RMIMotionStatus")?,
            program_status: ProgramStatus::from_code(field("ProgramStatus")?),
            single_step: field("SingleStepMode")? != 0,
            utool_number: field("NumberUTool")?,
            uframe_number: field("NumberUFrame")?,
            next_sequence_id: u32::try_from(field("NextSequenceID")?).unwrap_or(u32::MAX),
            override_percent: field("Override")?,
        })
    }

    /// `FRC_ReadCartesianPosition`: the tool pose in the current user frame.
    pub async fn read_cartesian(
        &mut self,
        timeout: Duration,
    ) -> Result<CartesianPosition, RmiError> {
        const COMMAND: &str = "FRC_ReadCartesianPosition";
        let reply = self.command(COMMAND, json!({"Group": 1}), timeout).await?;
        let position: Position = typed_field(&reply, COMMAND, "Position")?;
        RmiError::check_reply_finite(COMMAND, position.non_finite())?;
        let configuration: Configuration = typed_field(&reply, COMMAND, "Configuration")?;
        Ok(CartesianPosition {
            uframe_from_tool: position.to_pose(),
            configuration,
        })
    }

    /// `FRC_ReadJointAngles`, converted to the planner's joints (radians).
    pub async fn read_joints(&mut self, timeout: Duration) -> Result<Joints, RmiError> {
        const COMMAND: &str = "FRC_ReadJointAngles";
        let reply = self.command(COMMAND, json!({"Group": 1}), timeout).await?;
        let angles: JointAngle = typed_field(&reply, COMMAND, "JointAngle")?;
        RmiError::check_reply_finite(COMMAND, angles.non_finite())?;
        Ok(angles.to_joints())
    }

    /// `FRC_ReadDIN`: whether digital input `port` is on.
    pub async fn read_din(&mut self, port: u16, timeout: Duration) -> Result<bool, RmiError> {
        const COMMAND: &str = "FRC_ReadDIN";
        let reply = self
            .command(COMMAND, json!({"PortNumber": port}), timeout)
            .await?;
        match reply.field("PortValue") {
            Some(Value::String(s)) if s.eq_ignore_ascii_case("ON") => Ok(true),
            Some(Value::String(s)) if s.eq_ignore_ascii_case("OFF") => Ok(false),
            Some(v) => match v.as_u64() {
                Some(0) => Ok(false),
                Some(1) => Ok(true),
                _ => Err(RmiError::BadValue {
                    command: COMMAND,
                    field: "PortValue",
                    value: v.to_string(),
                }),
            },
            None => Err(RmiError::MissingField {
                command: COMMAND,
                field: "PortValue",
            }),
        }
    }

    /// `FRC_WriteDOUT`: sets digital output `port`.
    pub async fn write_dout(
        &mut self,
        port: u16,
        on: bool,
        timeout: Duration,
    ) -> Result<(), RmiError> {
        let value = if on { "ON" } else { "OFF" };
        let body = json!({"PortNumber": port, "PortValue": value});
        self.command("FRC_WriteDOUT", body, timeout).await?;
        Ok(())
    }

    /// `FRC_SetOverRide`: the speed override, 1–100 %.
    pub async fn set_override(&mut self, percent: u8, timeout: Duration) -> Result<(), RmiError> {
        if !(1..=100).contains(&percent) {
            return Err(RmiError::InvalidArgument {
                field: "override_percent",
                value: percent.to_string(),
                expected: "1 to 100",
            });
        }
        self.command("FRC_SetOverRide", json!({"Value": percent}), timeout)
            .await?;
        Ok(())
    }

    /// `FRC_Pause`: holds motion; [`RmiDriver::resume`] continues it.
    pub async fn pause(&mut self, timeout: Duration) -> Result<(), RmiError> {
        self.command("FRC_Pause", json!({}), timeout).await?;
        Ok(())
    }

    /// `FRC_Continue`.
    pub async fn resume(&mut self, timeout: Duration) -> Result<(), RmiError> {
        self.command("FRC_Continue", json!({}), timeout).await?;
        Ok(())
    }

    /// Ends the session: `FRC_Abort` (so RMI gives up program control), then
    /// `FRC_Disconnect`. A session the controller already ended closes without error.
    pub async fn close(mut self, timeout: Duration) -> Result<(), RmiError> {
        const COMMAND: &str = "FRC_Disconnect";
        if self.lost.is_some() {
            return Ok(());
        }
        let deadline = crate::deadline_after(timeout);
        match self.command("FRC_Abort", json!({}), timeout).await {
            // Aborting a session that never initialized is refused; disconnecting still is
            // what the caller wants.
            Ok(_) | Err(RmiError::Rejected { .. }) => {}
            Err(other) => return Err(other),
        }
        self.send(Kind::Communication, COMMAND, Map::new()).await?;
        loop {
            match self.pump(COMMAND, deadline, timeout).await {
                Ok(Some(reply)) if reply.kind == Kind::Communication && reply.is(COMMAND) => {
                    return check(COMMAND, reply).map(drop);
                }
                Ok(_) => {}
                Err(RmiError::Closed { .. }) => return Ok(()),
                Err(other) => return Err(other),
            }
        }
    }

    async fn command(
        &mut self,
        name: &'static str,
        body: Value,
        timeout: Duration,
    ) -> Result<Packet, RmiError> {
        let deadline = crate::deadline_after(timeout);
        let body = match body {
            Value::Object(map) => map,
            _ => Map::new(),
        };
        self.send(Kind::Command, name, body).await?;
        loop {
            let Some(reply) = self.pump(name, deadline, timeout).await? else {
                continue;
            };
            // An unparseable packet is answered as "Unknown".
            if reply.kind == Kind::Command && (reply.is(name) || reply.is("Unknown")) {
                return check(name, reply);
            }
            tracing::warn!(expected = name, got = %reply.name, "unexpected RMI reply skipped");
        }
    }

    async fn send(
        &mut self,
        kind: Kind,
        name: &'static str,
        body: Map<String, Value>,
    ) -> Result<(), RmiError> {
        if let Some(detail) = &self.lost {
            return Err(RmiError::Closed {
                command: name,
                detail: detail.clone(),
            });
        }
        let mut packet = body;
        packet.insert(kind.key().into(), Value::String(name.into()));
        let bytes = wire::encode(&Value::Object(packet));
        tokio::io::AsyncWriteExt::write_all(&mut self.writer, &bytes)
            .await
            .map_err(|source| RmiError::Io {
                command: name,
                source,
            })
    }

    /// Takes one packet from the reader: instruction replies and pushes are recorded here,
    /// command and communication replies are returned.
    async fn pump(
        &mut self,
        what: &'static str,
        deadline: Instant,
        timeout: Duration,
    ) -> Result<Option<Packet>, RmiError> {
        let event = tokio::time::timeout_at(deadline, self.incoming.recv())
            .await
            .map_err(|_| RmiError::Timeout {
                command: what,
                timeout,
            })?;
        let packet = match event {
            Some(Incoming::Packet(packet)) => packet,
            Some(Incoming::Malformed(detail)) => {
                tracing::warn!(%detail, "malformed RMI packet from the controller skipped");
                return Ok(None);
            }
            Some(Incoming::Closed(detail)) => return Err(self.lose(what, detail)),
            None => return Err(self.lose(what, "the reader stopped".into())),
        };
        match packet.kind {
            Kind::Instruction => {
                self.on_instruction_reply(&packet);
                Ok(None)
            }
            Kind::Communication if packet.is("FRC_Terminate") => {
                Err(self.lose(what, "the controller sent FRC_Terminate".into()))
            }
            Kind::Communication if packet.is("FRC_SystemFault") => {
                let sequence_id = packet.sequence_id();
                tracing::debug!(?sequence_id, "RMI system fault pushed");
                self.stopped = Some(Stop::SystemFault { sequence_id });
                Ok(None)
            }
            _ => Ok(Some(packet)),
        }
    }

    fn lose(&mut self, command: &'static str, detail: String) -> RmiError {
        tracing::debug!(%detail, "RMI session lost");
        self.forget_outstanding(&Stop::Disconnected);
        self.lost.get_or_insert(detail.clone());
        RmiError::Closed { command, detail }
    }
}

impl Drop for RmiDriver {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

fn check(command: &'static str, reply: Packet) -> Result<Packet, RmiError> {
    match reply.error_id() {
        0 => Ok(reply),
        error_id => Err(RmiError::Rejected { command, error_id }),
    }
}

fn typed_field<T: serde::de::DeserializeOwned>(
    reply: &Packet,
    command: &'static str,
    field: &'static str,
) -> Result<T, RmiError> {
    let value = reply
        .field(field)
        .ok_or(RmiError::MissingField { command, field })?;
    serde_json::from_value(value.clone()).map_err(|e| RmiError::BadValue {
        command,
        field,
        value: e.to_string(),
    })
}

async fn request_session_port(connect_addr: SocketAddr) -> Result<u16, RmiError> {
    const COMMAND: &str = "FRC_Connect";
    let stream = TcpStream::connect(connect_addr)
        .await
        .map_err(|source| RmiError::Connect {
            addr: connect_addr,
            source,
        })?;
    let (read_half, mut write_half) = stream.into_split();
    wire::write_packet(&mut write_half, &json!({"Communication": COMMAND}))
        .await
        .map_err(|source| RmiError::Io {
            command: COMMAND,
            source,
        })?;
    let bytes = wire::read_packet(&mut BufReader::new(read_half))
        .await
        .map_err(|e| RmiError::Closed {
            command: COMMAND,
            detail: e.to_string(),
        })?
        .ok_or_else(|| RmiError::Closed {
            command: COMMAND,
            detail: "closed before replying".into(),
        })?;
    let reply = Packet::parse_reply(&bytes).map_err(|e| RmiError::BadValue {
        command: COMMAND,
        field: "reply",
        value: e.to_string(),
    })?;
    let reply = check(COMMAND, reply)?;
    let port = reply.uint("PortNumber").ok_or(RmiError::MissingField {
        command: COMMAND,
        field: "PortNumber",
    })?;
    u16::try_from(port).map_err(|_| RmiError::BadValue {
        command: COMMAND,
        field: "PortNumber",
        value: port.to_string(),
    })
}

async fn read_packets(
    mut reader: BufReader<tokio::net::tcp::OwnedReadHalf>,
    tx: mpsc::Sender<Incoming>,
) {
    loop {
        let event = match wire::read_packet(&mut reader).await {
            Ok(Some(bytes)) => match Packet::parse_reply(&bytes) {
                Ok(packet) => Incoming::Packet(packet),
                Err(e) => Incoming::Malformed(e.to_string()),
            },
            Ok(None) => Incoming::Closed("the controller closed the connection".into()),
            Err(e) => Incoming::Closed(e.to_string()),
        };
        let last = matches!(event, Incoming::Closed(_));
        if tx.send(event).await.is_err() || last {
            return;
        }
    }
}
