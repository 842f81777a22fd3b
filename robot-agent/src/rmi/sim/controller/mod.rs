//! The simulated controller's state and its answer to each packet, with no I/O: the session
//! task in [`super`] feeds it packets and the clock, and writes what it returns.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use grasp_planner::math::Pose;
use grasp_planner::reach::{Joints, RobotModel};
use serde_json::{Value, json};
use tokio::time::Instant;

mod instructions;

use super::motion::{self, Arm};
use super::{ArmFollower, Faults, IoDevice, RmiSimConfig};
use crate::rmi::ProgramStatus;
use crate::rmi::wire::{Configuration, Kind, Packet, error_id};
use crate::rmi::xyzwpr::{JointAngle, Position};

/// An accepted instruction: where it ends and how long it takes (wall time, already scaled
/// by the time scale and the override).
#[derive(Debug, Clone)]
struct Queued {
    name: String,
    sequence_id: u32,
    to: Joints,
    duration: Duration,
    /// `TermType` CNT or CR: the motion blends into the next, so it is not finished while
    /// it is last in the queue.
    blends: bool,
    /// A linear motion: the tool moves on the straight line (joint motions interpolate the
    /// joints).
    linear: bool,
}

/// The instruction being executed.
#[derive(Debug, Clone)]
struct Executing {
    queued: Queued,
    from: Joints,
    /// Wall time still to run.
    remaining: Duration,
    /// When it last started running; `None` while held.
    running_since: Option<Instant>,
    /// When an injected alarm fires, as wall time left at the start of this segment.
    alarm_after: Option<Duration>,
    /// A blending motion that reached its end with nothing queued to blend into.
    parked: bool,
}

/// What the session must do after a step.
#[derive(Debug, Default)]
pub struct Output {
    /// Packets to send, in order.
    pub packets: Vec<Value>,
    /// Close the connection after sending them.
    pub close: bool,
}

/// The controller.
#[derive(Debug)]
pub struct Controller {
    config: RmiSimConfig,
    faults: Faults,
    /// The teach pendant is enabled.
    pub pendant_enabled: bool,
    /// Servo power is on.
    pub servo_ready: bool,
    alarm: Option<String>,
    program: ProgramStatus,
    hold: bool,
    next_sequence_id: u32,
    queue: VecDeque<Queued>,
    executing: Option<Executing>,
    joints: Joints,
    uframe: u8,
    utool: u8,
    override_percent: u8,
    din: BTreeMap<u16, bool>,
    dout: BTreeMap<u16, bool>,
    instructions_in_session: u32,
    follower: Option<Follower>,
    io: Option<Wired>,
}

/// An [`IoDevice`] for `Debug` output.
struct Wired(Arc<dyn IoDevice>);

impl std::fmt::Debug for Wired {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("IoDevice")
    }
}

/// An [`ArmFollower`] for `Debug` output.
struct Follower(Arc<dyn ArmFollower>);

impl std::fmt::Debug for Follower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ArmFollower")
    }
}

/// Joint travel between the poses handed to an [`ArmFollower`], radians.
const FOLLOW_STEP_RAD: f64 = 0.02;

impl Controller {
    /// A controller at `config.home`, not initialized.
    #[must_use]
    pub fn new(config: RmiSimConfig) -> Self {
        let faults = config.faults.clone();
        Self {
            pendant_enabled: config.pendant_enabled,
            servo_ready: config.servo_ready,
            joints: config.home.to_joints(),
            config,
            faults,
            alarm: None,
            program: ProgramStatus::Aborted,
            hold: false,
            next_sequence_id: 1,
            queue: VecDeque::new(),
            executing: None,
            uframe: 0,
            utool: 1,
            override_percent: 100,
            din: BTreeMap::new(),
            dout: BTreeMap::new(),
            instructions_in_session: 0,
            follower: None,
            io: None,
        }
    }

    /// A controller whose arm moves `follower` along every motion it executes (the
    /// physics cell), with `io` wired to its digital I/O.
    #[must_use]
    pub fn in_cell(
        config: RmiSimConfig,
        follower: Option<Arc<dyn ArmFollower>>,
        io: Option<Arc<dyn IoDevice>>,
    ) -> Self {
        Self {
            follower: follower.map(Follower),
            io: io.map(Wired),
            ..Self::new(config)
        }
    }

    /// The arm is now at `to`: the follower is taken along the way there, the straight line
    /// for a `linear` motion, else the joint-interpolated way.
    fn arrive(&mut self, to: Joints, linear: bool) {
        if let Some(follower) = &self.follower
            && linear
        {
            // The follower moves in small steps between the poses it is given.
            follower.0.follow(&[self.arm().base_from_tool(&to)]);
        } else if let Some(follower) = &self.follower {
            let travel = (0..6)
                .map(|k| (to[k] - self.joints[k]).abs())
                .fold(0.0, f64::max);
            let steps = ((travel / FOLLOW_STEP_RAD).ceil() as usize).clamp(1, 256);
            let arm = self.arm();
            let path: Vec<Pose> = (1..=steps)
                .map(|k| {
                    let t = k as f64 / steps as f64;
                    arm.base_from_tool(&motion::interpolate(&self.joints, &to, t))
                })
                .collect();
            follower.0.follow(&path);
        }
        self.joints = to;
    }

    /// The arm's joints now (between the ends of the executing motion, by its progress).
    #[must_use]
    pub fn joints(&self, now: Instant) -> Joints {
        match &self.executing {
            Some(e) => {
                let total = e.queued.duration.as_secs_f64();
                let left = remaining(e, now).as_secs_f64();
                let t = if total > 0.0 { 1.0 - left / total } else { 1.0 };
                let by_joints = motion::interpolate(&e.from, &e.queued.to, t);
                if e.queued.linear {
                    let arm = self.arm();
                    let on_line = arm
                        .base_from_tool(&e.from)
                        .lerp_slerp(&arm.base_from_tool(&e.queued.to), t);
                    arm.solve_near(&on_line, &by_joints).unwrap_or(by_joints)
                } else {
                    by_joints
                }
            }
            None => self.joints,
        }
    }

    /// Whether the motion executing now is linear.
    fn moving_linearly(&self) -> bool {
        self.executing.as_ref().is_some_and(|e| e.queued.linear)
    }

    /// The tool pose in the base frame now, with the current tool.
    #[must_use]
    pub fn base_from_tool(&self, now: Instant) -> Pose {
        self.arm().base_from_tool(&self.joints(now))
    }

    /// Sets digital input `port` (the cell's wiring, for tests and the physics cell).
    pub fn set_din(&mut self, port: u16, on: bool) {
        self.din.insert(port, on);
    }

    /// Digital output `port` as last written.
    #[must_use]
    pub fn dout(&self, port: u16) -> bool {
        self.dout.get(&port).copied().unwrap_or(false)
    }

    /// Raises an alarm now: motion stops where it is, the queue is dropped without replies,
    /// the program aborts and `FRC_SystemFault` goes to the client.
    pub fn raise_alarm(&mut self, code: &str, now: Instant) -> Output {
        let sequence_id = self.executing.as_ref().map(|e| e.queued.sequence_id);
        self.arrive(self.joints(now), self.moving_linearly());
        self.executing = None;
        self.queue.clear();
        self.alarm = Some(code.to_owned());
        self.program = ProgramStatus::Aborted;
        self.servo_ready = false;
        tracing::warn!(code, ?sequence_id, "simulated alarm");
        let mut packet = json!({"Communication": "FRC_SystemFault"});
        if let Some(id) = sequence_id {
            packet["SequenceID"] = json!(id);
        }
        Output {
            packets: vec![packet],
            close: false,
        }
    }

    /// A new session: sequence IDs restart, RMI does not run until `FRC_Initialize`.
    pub fn start_session(&mut self) {
        self.instructions_in_session = 0;
    }

    /// The client went away: RMI stops, like a controller that loses its RMI client.
    pub fn end_session(&mut self, now: Instant) {
        self.arrive(self.joints(now), self.moving_linearly());
        self.abort();
    }

    /// When [`Controller::advance`] has something to do next.
    #[must_use]
    pub fn next_event(&self) -> Option<Instant> {
        let e = self.executing.as_ref().filter(|e| !e.parked)?;
        let since = e.running_since?;
        let end = e.remaining.min(e.alarm_after.unwrap_or(Duration::MAX));
        Some(since + end)
    }

    /// Runs the clock to `now`: finishes motions (their replies), starts the next, fires an
    /// injected alarm.
    pub fn advance(&mut self, now: Instant) -> Output {
        let mut out = Output::default();
        loop {
            self.start_next(now);
            let Some(e) = &self.executing else {
                return out;
            };
            if e.parked {
                if self.queue.is_empty() {
                    return out;
                }
            } else {
                let Some(since) = e.running_since else {
                    return out;
                };
                let elapsed = now.saturating_duration_since(since);
                if e.alarm_after
                    .is_some_and(|a| elapsed >= a && a < e.remaining)
                {
                    let code = self.faults.alarm_code.clone();
                    out.packets.extend(self.raise_alarm(&code, now).packets);
                    return out;
                }
                if elapsed < e.remaining {
                    return out;
                }
                if e.queued.blends && self.queue.is_empty() {
                    // A CNT motion last in the queue never completes: it waits at its end
                    // for a motion to blend into.
                    self.park();
                    return out;
                }
            }
            let done = self.executing.take().map(|e| e.queued);
            if let Some(done) = done {
                self.arrive(done.to, done.linear);
                out.packets.push(json!({
                    "Instruction": done.name, "ErrorID": 0, "SequenceID": done.sequence_id,
                }));
            }
        }
    }

    /// Answers one packet (without its `\r\n`).
    pub fn handle(&mut self, bytes: &[u8], now: Instant) -> Output {
        let mut out = self.advance(now);
        let packet = match Packet::parse(bytes) {
            Ok(packet) => packet,
            Err(e) => {
                tracing::debug!(error = %e, "unparseable packet");
                out.packets
                    .push(json!({"Command": "Unknown", "ErrorID": error_id::INVALID_COMMAND}));
                return out;
            }
        };
        match packet.kind {
            Kind::Command => out.packets.push(self.command(&packet, now)),
            Kind::Instruction => {
                self.instructions_in_session += 1;
                if self.faults.drop_after_instructions == Some(self.instructions_in_session) {
                    self.faults.drop_after_instructions = None;
                    tracing::warn!(
                        after = self.instructions_in_session,
                        "dropping the connection"
                    );
                    out.close = true;
                    return out;
                }
                if let Some(reply) = self.instruction(&packet, now) {
                    out.packets.push(reply);
                }
                out.packets.extend(self.advance(now).packets);
            }
            Kind::Communication if packet.is("FRC_Disconnect") => {
                out.packets
                    .push(json!({"Communication": "FRC_Disconnect", "ErrorID": 0}));
                out.close = true;
            }
            Kind::Communication => out.packets.push(json!({
                "Communication": packet.name, "ErrorID": error_id::INVALID_COMMAND,
            })),
        }
        out
    }

    /// Commands that change the program's state; the rest are [`Controller::query`].
    fn command(&mut self, packet: &Packet, now: Instant) -> Value {
        let reply = |fields: Value| reply_to(packet, fields);
        let refuse = |id: u32| refusal(packet, id);
        let command = packet.name.to_ascii_lowercase();
        match command.as_str() {
            "frc_initialize" => match self.initialize() {
                Ok(()) => reply(json!({"GroupMask": 1})),
                Err(id) => refuse(id),
            },
            "frc_abort" => {
                if self.program == ProgramStatus::Aborted {
                    return refuse(error_id::NOT_RUNNING);
                }
                self.arrive(self.joints(now), self.moving_linearly());
                self.abort();
                reply(json!({}))
            }
            "frc_pause" => {
                if self.program != ProgramStatus::Running {
                    return refuse(error_id::NOT_RUNNING);
                }
                self.hold_motion(now);
                self.program = ProgramStatus::Paused;
                reply(json!({}))
            }
            "frc_continue" => {
                if self.program != ProgramStatus::Paused || self.hold {
                    return refuse(if self.hold {
                        error_id::HOLD
                    } else {
                        error_id::CANNOT_RESUME
                    });
                }
                self.program = ProgramStatus::Running;
                self.resume_motion(now);
                reply(json!({}))
            }
            "frc_reset" => {
                self.alarm = None;
                self.hold = false;
                self.servo_ready = true;
                reply(json!({}))
            }
            _ => self.query(packet, now),
        }
    }

    /// Commands that read or write the controller's data.
    fn query(&mut self, packet: &Packet, now: Instant) -> Value {
        let reply = |fields: Value| reply_to(packet, fields);
        let refuse = |id: u32| refusal(packet, id);
        match packet.name.to_ascii_lowercase().as_str() {
            "frc_getstatus" => reply(json!({
                "ServoReady": u8::from(self.servo_ready),
                "TPMode": u8::from(self.pendant_enabled),
                "RMIMotionStatus": u8::from(self.executing.is_some()),
                "ProgramStatus": self.program.code(),
                "SingleStepMode": 0,
                "NumberUTool": self.utool,
                "NumberUFrame": self.uframe,
                "NextSequenceID": self.next_sequence_id,
                "Override": self.override_percent,
            })),
            "frc_readerror" => reply(json!({"ErrorData": self.alarm.clone().unwrap_or_default()})),
            "frc_setuframeutool" => {
                match (
                    frame_number(packet, "UFrameNumber"),
                    frame_number(packet, "UToolNumber"),
                ) {
                    (Some(f), _) if self.config.user_frame(f).is_none() => {
                        refuse(error_id::INVALID_UFRAME)
                    }
                    (_, Some(t)) if self.config.tool(t).is_none() => {
                        refuse(error_id::INVALID_UTOOL)
                    }
                    (Some(f), Some(t)) if self.queue.is_empty() && self.executing.is_none() => {
                        self.uframe = f;
                        self.utool = t;
                        reply(json!({}))
                    }
                    (Some(_), Some(_)) => refuse(error_id::INVALID_STATE),
                    _ => refuse(error_id::INVALID_VALUE),
                }
            }
            "frc_getuframeutool" => {
                reply(json!({"UFrameNumber": self.uframe, "UToolNumber": self.utool, "Group": 1}))
            }
            "frc_readcartesianposition" => {
                let uframe = self.config.user_frame(self.uframe).unwrap_or_default();
                let pose = uframe.inverse() * self.base_from_tool(now);
                reply(json!({
                    "TimeTag": 0,
                    "Configuration": Configuration::nut(self.uframe, self.utool),
                    "Position": Position::from_pose(&pose),
                    "Group": 1,
                }))
            }
            "frc_readjointangles" => reply(json!({
                "TimeTag": 0, "JointAngle": JointAngle::from_joints(&self.joints(now)), "Group": 1,
            })),
            "frc_readdin" => match packet
                .uint("PortNumber")
                .and_then(|p| u16::try_from(p).ok())
            {
                Some(port) => {
                    let wired = self.io.as_ref().and_then(|io| io.0.input(port, now));
                    let on = wired.unwrap_or_else(|| self.din.get(&port).copied().unwrap_or(false));
                    reply(json!({"PortNumber": port, "PortValue": u8::from(on)}))
                }
                None => refuse(error_id::INVALID_VALUE),
            },
            "frc_writedout" => {
                let port = packet
                    .uint("PortNumber")
                    .and_then(|p| u16::try_from(p).ok());
                let value = match packet.field("PortValue") {
                    Some(Value::String(s)) if s.eq_ignore_ascii_case("ON") => Some(true),
                    Some(Value::String(s)) if s.eq_ignore_ascii_case("OFF") => Some(false),
                    _ => None,
                };
                match (port, value) {
                    (Some(port), Some(on)) => {
                        self.dout.insert(port, on);
                        if let Some(io) = &self.io {
                            io.0.output(port, on, now);
                        }
                        reply(json!({}))
                    }
                    _ => refuse(error_id::INVALID_VALUE),
                }
            }
            "frc_setoverride" => match packet.uint("Value").and_then(|v| u8::try_from(v).ok()) {
                Some(v @ 1..=100) => {
                    self.override_percent = v;
                    reply(json!({}))
                }
                _ => refuse(error_id::INVALID_OVERRIDE),
            },
            _ => refuse(error_id::INVALID_COMMAND),
        }
    }

    fn initialize(&mut self) -> Result<(), u32> {
        if self.pendant_enabled {
            return Err(error_id::PENDANT_ENABLED);
        }
        if self.alarm.is_some() {
            return Err(error_id::INVALID_STATE);
        }
        if !self.servo_ready {
            return Err(error_id::SERVO_OFF);
        }
        if self.program != ProgramStatus::Aborted {
            return Err(error_id::INVALID_STATE);
        }
        self.program = ProgramStatus::Running;
        self.next_sequence_id = 1;
        self.hold = false;
        Ok(())
    }

    fn abort(&mut self) {
        self.executing = None;
        self.queue.clear();
        self.program = ProgramStatus::Aborted;
        self.hold = false;
    }

    fn arm(&self) -> Arm {
        Arm {
            model: RobotModel {
                scene_from_base: Pose::identity(),
                flange_from_tool: self.config.tool(self.utool).unwrap_or_default(),
            },
            limits: self.config.limits,
        }
    }

    fn start_next(&mut self, now: Instant) {
        if self.executing.is_some() || self.program != ProgramStatus::Running || self.hold {
            return;
        }
        let Some(queued) = self.queue.pop_front() else {
            return;
        };
        let alarm_after =
            (self.faults.alarm_during_sequence_id == Some(queued.sequence_id)).then(|| {
                self.faults.alarm_during_sequence_id = None;
                queued.duration / 2
            });
        self.executing = Some(Executing {
            from: self.joints,
            remaining: queued.duration,
            queued,
            running_since: Some(now),
            alarm_after,
            parked: false,
        });
    }

    fn park(&mut self) {
        if let Some(e) = &mut self.executing {
            e.parked = true;
            e.remaining = Duration::ZERO;
            e.running_since = None;
        }
    }

    fn hold_motion(&mut self, now: Instant) {
        if let Some(e) = &mut self.executing {
            let left = remaining(e, now);
            let ran = e.remaining.saturating_sub(left);
            e.alarm_after = e.alarm_after.map(|a| a.saturating_sub(ran));
            e.remaining = left;
            e.running_since = None;
        }
    }

    fn resume_motion(&mut self, now: Instant) {
        if let Some(e) = &mut self.executing {
            e.running_since.get_or_insert(now);
        }
    }
}

fn reply_to(packet: &Packet, fields: Value) -> Value {
    let mut reply = json!({"Command": packet.name, "ErrorID": 0});
    if let (Some(reply), Value::Object(fields)) = (reply.as_object_mut(), fields) {
        reply.extend(fields);
    }
    reply
}

fn refusal(packet: &Packet, error_id: u32) -> Value {
    json!({"Command": packet.name, "ErrorID": error_id})
}

fn frame_number(packet: &Packet, key: &str) -> Option<u8> {
    packet.uint(key).and_then(|v| u8::try_from(v).ok())
}

fn remaining(e: &Executing, now: Instant) -> Duration {
    match e.running_since {
        Some(since) => e
            .remaining
            .saturating_sub(now.saturating_duration_since(since)),
        None => e.remaining,
    }
}
