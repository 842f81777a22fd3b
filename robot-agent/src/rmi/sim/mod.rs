//! A simulated FANUC controller's RMI server: the same protocol as a controller on a real
//! socket, one client at a time.
//!
//! - The connect port answers `FRC_Connect` with the session port and closes; a second
//!   client while a session is open gets [`error_id::ALREADY_CONNECTED`].
//! - The session port serves one client: commands are answered at once, instructions are
//!   checked ([`controller`]), queued and answered when their execution time has passed
//!   ([`motion`]), scaled by [`RmiSimConfig::time_scale`].
//! - Unparseable packets are answered `{"Command":"Unknown","ErrorID":…}` and the session
//!   goes on. After [`RmiSimConfig::idle_timeout_s`] without a packet the controller pushes
//!   `FRC_Terminate` and closes.
//! - [`Faults`] injects a dropped connection or an alarm mid-motion.
//!
//! The arm, its I/O and its frames persist across sessions. With an [`ArmFollower`] (the
//! physics cell), every motion the arm executes, whole or cut short, moves the follower's
//! tool along the same way.

pub mod controller;
pub mod motion;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use grasp_planner::math::Pose;
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::io::BufReader;
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, mpsc};
use tokio::task::JoinHandle;
use tokio::time::Instant;

pub use controller::Controller;
pub use motion::Limits;

use super::wire::{self, FrameError, Kind, Packet, error_id};
use super::xyzwpr::{JointAngle, Position};
use crate::simulator::{MAX_DURATION_S, MAX_TIME_SCALE, MIN_SPEED_LIMIT, SimError};

/// What moves with the simulated arm: the physics cell's tool.
pub trait ArmFollower: Send + Sync {
    /// The tool went through `base_from_tool` (robot base frame, the current UTool), in
    /// order, from where it was.
    fn follow(&self, base_from_tool: &[Pose]);
}

/// What is wired to the simulated controller's digital I/O (a gripper driven by step data,
/// [`crate::gripper::smc::SmcIoSim`]).
pub trait IoDevice: Send + Sync {
    /// Digital output `port` was set to `on` at `now`.
    fn output(&self, port: u16, on: bool, now: tokio::time::Instant);
    /// Digital input `port` at `now`, when the device drives it (`None`: the controller's own
    /// value).
    fn input(&self, port: u16, now: tokio::time::Instant) -> Option<bool>;
}

/// A numbered frame (a tool in the flange frame, or a user frame in the world frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NumberedFrame {
    /// The UTool (1–10) or UFrame (1–9) number.
    pub number: u8,
    /// The frame, XYZWPR.
    pub frame: Position,
}

/// Faults to inject, each once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Faults {
    /// Close the connection, without a reply, on receiving the session's Nth instruction.
    pub drop_after_instructions: Option<u32>,
    /// Raise an alarm halfway through the instruction with this sequence ID.
    pub alarm_during_sequence_id: Option<u32>,
    /// The alarm raised (`FRC_ReadError` reports it).
    pub alarm_code: String,
}

impl Default for Faults {
    fn default() -> Self {
        Self {
            drop_after_instructions: None,
            alarm_during_sequence_id: None,
            alarm_code: "SRVO-050 Collision Detect Alarm".into(),
        }
    }
}

/// The simulator's configuration: defaults, then a TOML file, then flags.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RmiSimConfig {
    /// Where `FRC_Connect` is answered (a controller's port 16001).
    pub connect_addr: SocketAddr,
    /// The session port named in the `FRC_Connect` reply, on the same address; 0 = any free.
    pub session_port: u16,
    /// Wall seconds per simulated second (0.01 runs motions 100 times faster).
    pub time_scale: f64,
    /// The joints at start, controller convention (degrees).
    pub home: JointAngle,
    /// Tool frames (UTool 0 is the flange).
    pub tools: Vec<NumberedFrame>,
    /// User frames (UFrame 0 is the robot's world frame, its base).
    pub user_frames: Vec<NumberedFrame>,
    /// Speed limits.
    pub limits: Limits,
    /// The teach pendant starts enabled (RMI refuses to move).
    pub pendant_enabled: bool,
    /// Servo power starts on.
    pub servo_ready: bool,
    /// Seconds without a packet before the controller pushes `FRC_Terminate`.
    pub idle_timeout_s: f64,
    /// Faults to inject.
    pub faults: Faults,
}

impl Default for RmiSimConfig {
    fn default() -> Self {
        Self {
            connect_addr: SocketAddr::from(([127, 0, 0, 1], wire::CONNECT_PORT)),
            session_port: 16002,
            time_scale: 1.0,
            home: JointAngle {
                j5_deg: -90.0,
                ..JointAngle::default()
            },
            tools: vec![NumberedFrame {
                number: 1,
                frame: Position::from_pose(&Pose::translation(0.0, 0.0, 0.15)),
            }],
            user_frames: Vec::new(),
            limits: Limits::default(),
            pendant_enabled: false,
            servo_ready: true,
            idle_timeout_s: 3600.0,
            faults: Faults::default(),
        }
    }
}

impl RmiSimConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field, value: String, expected| {
            Err(SimError::Config {
                field,
                value,
                expected,
            })
        };
        if !(0.0..=MAX_TIME_SCALE).contains(&self.time_scale) {
            return bad("time_scale", self.time_scale.to_string(), "0 to 1000");
        }
        if !(self.idle_timeout_s > 0.0 && self.idle_timeout_s <= MAX_DURATION_S) {
            return bad(
                "idle_timeout_s",
                self.idle_timeout_s.to_string(),
                "seconds, above 0 and at most 1e6",
            );
        }
        let speeds = self.limits.max_joint_speed_deg_s;
        if let Some(s) = speeds
            .iter()
            .find(|s| !(s.is_finite() && **s >= MIN_SPEED_LIMIT))
        {
            return bad(
                "limits.max_joint_speed_deg_s",
                s.to_string(),
                "at least 0.001 °/s",
            );
        }
        let turn = self.limits.max_rotation_speed_deg_s;
        if !(turn.is_finite() && turn >= MIN_SPEED_LIMIT) {
            return bad(
                "limits.max_rotation_speed_deg_s",
                turn.to_string(),
                "at least 0.001 °/s",
            );
        }
        if let Some((field, v)) = self.home.non_finite() {
            return bad("home", format!("{field} = {v}"), "finite joint angles");
        }
        motion::Arm::check_limits(&self.home.to_joints()).map_err(|e| SimError::Config {
            field: "home",
            value: e.to_string(),
            expected: "joints within the limits",
        })?;
        for (field, frames, range) in [
            ("tools", &self.tools, 1..=10),
            ("user_frames", &self.user_frames, 1..=9),
        ] {
            for f in frames {
                if !range.contains(&f.number) || f.frame.non_finite().is_some() {
                    return bad(
                        field,
                        format!("{f:?}"),
                        "numbers 1–10 (tools) or 1–9 (user frames), finite XYZWPR",
                    );
                }
            }
        }
        Ok(())
    }

    /// Tool `number` in the flange frame.
    #[must_use]
    pub fn tool(&self, number: u8) -> Option<Pose> {
        find_frame(&self.tools, number)
    }

    /// User frame `number` in the world frame.
    #[must_use]
    pub fn user_frame(&self, number: u8) -> Option<Pose> {
        find_frame(&self.user_frames, number)
    }
}

fn find_frame(frames: &[NumberedFrame], number: u8) -> Option<Pose> {
    if number == 0 {
        return Some(Pose::identity());
    }
    frames
        .iter()
        .find(|f| f.number == number)
        .map(|f| f.frame.to_pose())
}

struct Shared {
    controller: Mutex<Controller>,
    /// Packets pushed from outside a session's own loop (an alarm raised by a test).
    outbox: Mutex<Vec<serde_json::Value>>,
    wake: Notify,
    busy: AtomicBool,
    /// The session task, stopped with the simulator.
    session: Mutex<Option<tokio::task::AbortHandle>>,
    session_port: u16,
    idle_timeout: Duration,
}

impl Shared {
    fn controller(&self) -> MutexGuard<'_, Controller> {
        self.controller
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }
}

/// A running simulator; dropping it stops it.
pub struct RmiSim {
    connect_addr: SocketAddr,
    session_addr: SocketAddr,
    shared: Arc<Shared>,
    tasks: Vec<JoinHandle<()>>,
}

impl RmiSim {
    /// Validates `config`, binds both ports and starts serving.
    pub async fn start(config: RmiSimConfig) -> Result<Self, SimError> {
        Self::start_in_cell(config, None, None).await
    }

    /// [`RmiSim::start`] with `follower` moved along every motion the arm executes, and `io`
    /// wired to the digital I/O.
    pub async fn start_in_cell(
        config: RmiSimConfig,
        follower: Option<Arc<dyn ArmFollower>>,
        io: Option<Arc<dyn IoDevice>>,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let bind = |addr: SocketAddr| async move {
            TcpListener::bind(addr)
                .await
                .map_err(|source| SimError::Bind { addr, source })
        };
        let connect = bind(config.connect_addr).await?;
        let connect_addr = connect.local_addr().map_err(|source| SimError::Bind {
            addr: config.connect_addr,
            source,
        })?;
        let wanted = SocketAddr::new(connect_addr.ip(), config.session_port);
        let session = bind(wanted).await?;
        let session_addr = session.local_addr().map_err(|source| SimError::Bind {
            addr: wanted,
            source,
        })?;
        let shared = Arc::new(Shared {
            idle_timeout: Duration::from_secs_f64(config.idle_timeout_s),
            controller: Mutex::new(Controller::in_cell(config, follower, io)),
            outbox: Mutex::new(Vec::new()),
            wake: Notify::new(),
            busy: AtomicBool::new(false),
            session: Mutex::new(None),
            session_port: session_addr.port(),
        });
        tracing::info!(%connect_addr, %session_addr, "RMI simulator listening");
        let tasks = vec![
            tokio::spawn(serve_connect(connect, shared.clone())),
            tokio::spawn(serve_sessions(session, shared.clone())),
        ];
        Ok(Self {
            connect_addr,
            session_addr,
            shared,
            tasks,
        })
    }

    /// Where `FRC_Connect` is answered.
    #[must_use]
    pub fn connect_addr(&self) -> SocketAddr {
        self.connect_addr
    }

    /// The session port's address.
    #[must_use]
    pub fn session_addr(&self) -> SocketAddr {
        self.session_addr
    }

    /// Runs `f` on the controller at the current time (to read its state, or to set the
    /// pendant, servo power or inputs as the cell would).
    pub fn with_controller<R>(&self, f: impl FnOnce(&mut Controller, Instant) -> R) -> R {
        let result = f(&mut self.shared.controller(), Instant::now());
        self.shared.wake.notify_one();
        result
    }

    /// Raises an alarm now, as the cell would (a collision, an emergency stop).
    pub fn raise_alarm(&self, code: &str) {
        let out = self.shared.controller().raise_alarm(code, Instant::now());
        self.shared
            .outbox
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .extend(out.packets);
        self.shared.wake.notify_one();
    }
}

impl Drop for RmiSim {
    fn drop(&mut self) {
        let session = self.shared.session.lock();
        if let Some(session) = session.unwrap_or_else(PoisonError::into_inner).take() {
            session.abort();
        }
        for task in &self.tasks {
            task.abort();
        }
    }
}

async fn serve_connect(listener: TcpListener, shared: Arc<Shared>) {
    loop {
        let Ok((stream, peer)) = listener.accept().await else {
            continue;
        };
        let shared = shared.clone();
        tokio::spawn(async move {
            let answer =
                tokio::time::timeout(Duration::from_secs(5), answer_connect(stream, &shared)).await;
            if let Ok(Err(e)) = answer {
                tracing::debug!(%peer, error = %e, "connect port");
            }
        });
    }
}

async fn answer_connect(stream: TcpStream, shared: &Shared) -> std::io::Result<()> {
    let (read_half, mut write_half) = stream.into_split();
    let Ok(Some(bytes)) = wire::read_packet(&mut BufReader::new(read_half)).await else {
        return Ok(());
    };
    let reply = match Packet::parse(&bytes) {
        Ok(p) if p.kind == Kind::Communication && p.is("FRC_Connect") => {
            if shared.busy.load(Ordering::SeqCst) {
                json!({"Communication": "FRC_Connect", "ErrorID": error_id::ALREADY_CONNECTED})
            } else {
                json!({
                    "Communication": "FRC_Connect", "ErrorID": 0, "PortNumber": shared.session_port,
                    "MajorVersion": 1, "MinorVersion": 0,
                })
            }
        }
        _ => json!({"Command": "Unknown", "ErrorID": error_id::INVALID_COMMAND}),
    };
    wire::write_packet(&mut write_half, &reply).await
}

async fn serve_sessions(listener: TcpListener, shared: Arc<Shared>) {
    loop {
        let Ok((stream, peer)) = listener.accept().await else {
            continue;
        };
        if shared.busy.swap(true, Ordering::SeqCst) {
            tracing::info!(%peer, "second RMI client refused");
            drop(stream);
            continue;
        }
        // Pushes raised while no client was connected are not the new client's.
        shared
            .outbox
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clear();
        let task_shared = shared.clone();
        let task = tokio::spawn(async move {
            let shared = task_shared;
            tracing::info!(%peer, "RMI session start");
            stream.set_nodelay(true).ok();
            let (read_half, mut writer) = stream.into_split();
            if let Err(e) = serve_session(read_half, &mut writer, &shared).await {
                tracing::info!(%peer, error = %e, "RMI session ended");
            }
            // The controller is free before the client sees the connection close.
            shared.controller().end_session(Instant::now());
            shared.busy.store(false, Ordering::SeqCst);
            drop(writer);
        });
        *shared
            .session
            .lock()
            .unwrap_or_else(PoisonError::into_inner) = Some(task.abort_handle());
    }
}

async fn serve_session(
    read_half: OwnedReadHalf,
    writer: &mut OwnedWriteHalf,
    shared: &Shared,
) -> std::io::Result<()> {
    let (tx, mut rx) = mpsc::channel(16);
    let reader = tokio::spawn(async move {
        let mut reader = BufReader::new(read_half);
        loop {
            let packet = wire::read_packet(&mut reader).await;
            let last = !matches!(packet, Ok(Some(_)));
            if tx.send(packet).await.is_err() || last {
                return;
            }
        }
    });
    let _reader = AbortOnDrop(reader);
    shared.controller().start_session();
    let mut last_packet = Instant::now();
    loop {
        let next_event = shared.controller().next_event();
        let out = tokio::select! {
            packet = rx.recv() => match packet {
                Some(Ok(Some(bytes))) => {
                    last_packet = Instant::now();
                    shared.controller().handle(&bytes, last_packet)
                }
                Some(Err(FrameError::TooLong)) => controller::Output {
                    packets: vec![json!({"Command": "Unknown", "ErrorID": error_id::INVALID_COMMAND})],
                    close: true,
                },
                _ => return Ok(()),
            },
            () = sleep_until(next_event) => shared.controller().advance(Instant::now()),
            () = shared.wake.notified() => {
                let mut out = shared.controller().advance(Instant::now());
                out.packets.splice(0..0, std::mem::take(&mut *shared.outbox.lock().unwrap_or_else(PoisonError::into_inner)));
                out
            }
            () = tokio::time::sleep_until(last_packet + shared.idle_timeout) => controller::Output {
                packets: vec![json!({"Communication": "FRC_Terminate"})],
                close: true,
            },
        };
        for packet in &out.packets {
            wire::write_packet(writer, packet).await?;
        }
        if out.close {
            return Ok(());
        }
    }
}

async fn sleep_until(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at).await,
        None => std::future::pending().await,
    }
}

struct AbortOnDrop(JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}
