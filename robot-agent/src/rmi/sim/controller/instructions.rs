//! Instructions: the checks a controller makes before it queues one (state, buffer,
//! sequence ID), and where each ends and how long it takes.

use std::time::Duration;

use grasp_planner::reach::Joints;
use serde_json::{Value, json};
use tokio::time::Instant;

use super::super::motion::{Arm, MotionError};
use super::{Controller, Queued};
use crate::rmi::ProgramStatus;
use crate::rmi::wire::{MAX_OUTSTANDING_INSTRUCTIONS, Packet, error_id};
use crate::rmi::xyzwpr::{JointAngle, Position};
use crate::simulator::MAX_DURATION_S;

impl Controller {
    /// Checks and queues an instruction; the refusal when it is not accepted.
    pub(super) fn instruction(&mut self, packet: &Packet, now: Instant) -> Option<Value> {
        let refuse = |id: u32| {
            Some(
                json!({"Instruction": packet.name, "ErrorID": id, "SequenceID": packet.sequence_id().unwrap_or(0)}),
            )
        };
        if self.pendant_enabled {
            return refuse(error_id::PENDANT_ENABLED);
        }
        if !self.servo_ready {
            return refuse(error_id::SERVO_OFF);
        }
        if self.program == ProgramStatus::Aborted {
            return refuse(error_id::NOT_RUNNING);
        }
        if self.hold {
            return refuse(error_id::HOLD);
        }
        if self.queue.len() + usize::from(self.executing.is_some()) >= MAX_OUTSTANDING_INSTRUCTIONS
        {
            return refuse(error_id::BUFFER_FULL);
        }
        if packet.sequence_id() != Some(self.next_sequence_id) {
            // A gap holds RMI until FRC_Reset.
            self.hold_motion(now);
            self.hold = true;
            self.program = ProgramStatus::Paused;
            return refuse(error_id::BAD_SEQUENCE_ID);
        }
        let from = self.queue.back().map_or_else(
            || self.executing.as_ref().map_or(self.joints, |e| e.queued.to),
            |q| q.to,
        );
        let (to, duration) = match self.plan(packet, &from) {
            Ok(plan) => plan,
            Err(id) => return refuse(id),
        };
        let blends = match term_type(packet) {
            Ok(blends) => blends,
            Err(id) => return refuse(id),
        };
        let scale = self.config.time_scale * 100.0 / f64::from(self.override_percent);
        self.queue.push_back(Queued {
            name: packet.name.clone(),
            sequence_id: self.next_sequence_id,
            to,
            duration: duration.mul_f64(scale),
            blends,
            linear: packet.name.to_ascii_lowercase().starts_with("frc_linear"),
        });
        self.next_sequence_id += 1;
        None
    }

    /// Where an instruction ends and how long it takes at 100 % override, simulated time.
    fn plan(&self, packet: &Packet, from: &Joints) -> Result<(Joints, Duration), u32> {
        let arm = self.arm();
        let name = packet.name.to_ascii_lowercase();
        let unreachable = |e: MotionError| {
            tracing::debug!(error = %e, "instruction refused");
            error_id::INVALID_POSITION
        };
        match name.as_str() {
            "frc_linearmotion" | "frc_jointmotion" => {
                let position: Position = field(packet, "Position")?;
                if position.non_finite().is_some() {
                    return Err(error_id::INVALID_VALUE);
                }
                let uframe = self.config.user_frame(self.uframe).unwrap_or_default();
                let target = uframe * position.to_pose();
                let speed = speed(packet)?;
                if name == "frc_linearmotion" {
                    let to = arm.linear_target(from, &target).map_err(unreachable)?;
                    let duration = match speed_type(packet).as_str() {
                        "mmsec" => arm.linear_duration(from, &to, speed),
                        "inchmin" => arm.linear_duration(from, &to, speed * 25.4 / 60.0),
                        "msec" => Duration::from_secs_f64(speed / 1000.0),
                        "time" => Duration::from_secs_f64(speed),
                        _ => return Err(error_id::INVALID_VALUE),
                    };
                    Ok((to, duration))
                } else {
                    let to = arm.joint_target(from, &target).map_err(unreachable)?;
                    Ok((to, joint_duration(&arm, packet, from, &to, speed)?))
                }
            }
            "frc_jointmotionjrep" => {
                let angles: JointAngle = field(packet, "JointAngle")?;
                if angles.non_finite().is_some() {
                    return Err(error_id::INVALID_VALUE);
                }
                let to = Arm::check_limits(&angles.to_joints()).map_err(unreachable)?;
                let speed = speed(packet)?;
                Ok((to, joint_duration(&arm, packet, from, &to, speed)?))
            }
            "frc_waittime" => {
                let seconds = packet
                    .field("Time")
                    .and_then(Value::as_f64)
                    .filter(|t| (0.0..=MAX_DURATION_S).contains(t));
                let seconds = seconds.ok_or(error_id::INVALID_VALUE)?;
                Ok((*from, Duration::from_secs_f64(seconds)))
            }
            _ => Err(error_id::INVALID_INSTRUCTION),
        }
    }
}

fn field<T: serde::de::DeserializeOwned>(packet: &Packet, key: &str) -> Result<T, u32> {
    let value = packet.field(key).ok_or(error_id::INVALID_VALUE)?;
    serde_json::from_value(value.clone()).map_err(|_| error_id::INVALID_VALUE)
}

/// Whether `TermType` blends into the next motion (CNT, CR) or stops (FINE, or absent).
fn term_type(packet: &Packet) -> Result<bool, u32> {
    let Some(term) = packet.field("TermType") else {
        return Ok(false);
    };
    match term.as_str().map(str::to_ascii_uppercase).as_deref() {
        Some("FINE") => Ok(false),
        Some("CNT" | "CR") => Ok(true),
        _ => Err(error_id::INVALID_VALUE),
    }
}

fn speed_type(packet: &Packet) -> String {
    packet
        .field("SpeedType")
        .and_then(Value::as_str)
        .unwrap_or_default()
        .to_ascii_lowercase()
}

/// `Speed`: an unsigned 16-bit integer above 0.
fn speed(packet: &Packet) -> Result<f64, u32> {
    match packet.uint("Speed") {
        Some(v @ 1..=65535) => Ok(v as f64),
        _ => Err(error_id::INVALID_VALUE),
    }
}

fn joint_duration(
    arm: &Arm,
    packet: &Packet,
    from: &Joints,
    to: &Joints,
    speed: f64,
) -> Result<Duration, u32> {
    match speed_type(packet).as_str() {
        "percent" if speed <= 100.0 => Ok(arm.joint_duration(from, to, speed)),
        "msec" => Ok(Duration::from_secs_f64(speed / 1000.0)),
        "time" => Ok(Duration::from_secs_f64(speed)),
        _ => Err(error_id::INVALID_VALUE),
    }
}
