//! Motion instructions: queueing with consecutive sequence IDs and at most
//! [`MAX_OUTSTANDING_INSTRUCTIONS`] outstanding, waiting for their execution, and recovery
//! after a stop.

use std::time::Duration;

use grasp_planner::math::Pose;
use serde_json::{Map, Value, json};
use tokio::time::Instant;

use super::{MAX_UNCLAIMED_RESULTS, RmiDriver};
use crate::rmi::wire::{Kind, MAX_OUTSTANDING_INSTRUCTIONS, Packet, describe_error_id};
use crate::rmi::xyzwpr::{JointAngle, Position};
use crate::rmi::{ProgramStatus, RmiError, Stop, Termination};
use crate::robot::Motion;

impl Motion {
    /// The RMI instruction's name and its body without `SequenceID`.
    fn body(
        &self,
        configuration: &crate::rmi::Configuration,
        termination: Termination,
    ) -> Result<(&'static str, Map<String, Value>), RmiError> {
        let mut body = Map::new();
        let name = match self {
            Self::Linear {
                uframe_from_tool,
                speed_m_s,
            } => {
                let speed_mm_s = (speed_m_s * 1000.0).round();
                if !(speed_mm_s.is_finite() && (1.0..=f64::from(u16::MAX)).contains(&speed_mm_s)) {
                    return Err(RmiError::InvalidArgument {
                        field: "speed_m_s",
                        value: speed_m_s.to_string(),
                        expected: "0.001 to 65.535 m/s",
                    });
                }
                insert_position(&mut body, configuration, uframe_from_tool)?;
                body.insert("SpeedType".into(), json!("mmSec"));
                body.insert("Speed".into(), json!(speed_mm_s as u16));
                "FRC_LinearMotion"
            }
            Self::Joint {
                uframe_from_tool,
                speed_percent,
            } => {
                insert_position(&mut body, configuration, uframe_from_tool)?;
                insert_percent(&mut body, *speed_percent)?;
                "FRC_JointMotion"
            }
            Self::Joints {
                joints,
                speed_percent,
            } => {
                let angles = JointAngle::from_joints(joints);
                RmiError::check_argument_finite(angles.non_finite())?;
                body.insert("JointAngle".into(), json!(angles));
                insert_percent(&mut body, *speed_percent)?;
                "FRC_JointMotionJRep"
            }
        };
        termination.insert(&mut body)?;
        Ok((name, body))
    }
}

impl RmiDriver {
    /// Queues `motion` and returns its sequence ID at once; [`RmiDriver::wait`] waits for its
    /// execution. With eight instructions outstanding it first waits, within `timeout`, for
    /// one to finish: it never sends a ninth.
    pub async fn queue(
        &mut self,
        motion: &Motion,
        termination: Termination,
        timeout: Duration,
    ) -> Result<u32, RmiError> {
        let (name, body) = motion.body(&self.configuration, termination)?;
        self.instruction(name, body, timeout).await
    }

    /// Waits until the instruction `sequence_id` has been executed.
    pub async fn wait(&mut self, sequence_id: u32, timeout: Duration) -> Result<(), RmiError> {
        let deadline = crate::deadline_after(timeout);
        loop {
            if let Some(result) = self.finished.remove(&sequence_id) {
                return result;
            }
            if !self.outstanding.contains_key(&sequence_id) {
                return Err(RmiError::UnknownSequenceId { sequence_id });
            }
            if let Some(stop) = self.stopped.clone()
                && !self.may_still_run(sequence_id, &stop, deadline).await?
            {
                return Err(RmiError::Stopped(stop));
            }
            self.pump("instruction completion", deadline, timeout)
                .await?;
        }
    }

    /// Whether `sequence_id` may still be executed although motion stopped. Only after a
    /// refusal: the controller's `NextSequenceID` says which instructions it had accepted,
    /// and those run on unless the program is held.
    async fn may_still_run(
        &mut self,
        sequence_id: u32,
        stop: &Stop,
        deadline: Instant,
    ) -> Result<bool, RmiError> {
        if !matches!(stop, Stop::Refused { .. }) {
            return Ok(false);
        }
        if self.accepted_below.is_none() {
            let status = self
                .status(deadline.saturating_duration_since(Instant::now()))
                .await?;
            let running = status.program_status == ProgramStatus::Running;
            self.accepted_below = Some(if running { status.next_sequence_id } else { 0 });
        }
        let accepted_below = self.accepted_below.unwrap_or(0);
        Ok(sequence_id < accepted_below)
    }

    /// Waits until every instruction sent has been executed; the first failure, if any.
    pub async fn wait_idle(&mut self, timeout: Duration) -> Result<(), RmiError> {
        let deadline = crate::deadline_after(timeout);
        while let Some(oldest) = self.outstanding.keys().next().copied() {
            if let Some(stop) = self.stopped.clone()
                && !self.may_still_run(oldest, &stop, deadline).await?
            {
                return Err(RmiError::Stopped(stop));
            }
            self.pump("instruction completion", deadline, timeout)
                .await?;
        }
        let finished = std::mem::take(&mut self.finished);
        finished
            .into_values()
            .find(Result::is_err)
            .unwrap_or(Ok(()))
    }

    /// Instructions sent and not yet answered.
    #[must_use]
    pub fn outstanding(&self) -> usize {
        self.outstanding.len()
    }

    /// Why motion stopped (a refused instruction, a system fault), until recovered.
    #[must_use]
    pub fn stopped(&self) -> Option<&Stop> {
        self.stopped.as_ref()
    }

    /// Recovers from a stop: `FRC_Reset`, then `FRC_Continue` where the program is paused
    /// (a HOLD); where it was aborted (a system fault) or cannot continue, `FRC_Abort` and
    /// `FRC_Initialize`. Instructions the controller never accepted are failed; the next
    /// sequence ID follows the controller's `NextSequenceID`.
    pub async fn recover(&mut self, timeout: Duration) -> Result<Recovery, RmiError> {
        let deadline = crate::deadline_after(timeout);
        let left = || deadline.saturating_duration_since(Instant::now());
        self.command("FRC_Reset", json!({}), left()).await?;
        let status = self.status(left()).await?;
        let resumed = match status.program_status {
            ProgramStatus::Running => true,
            ProgramStatus::Paused => match self.command("FRC_Continue", json!({}), left()).await {
                Ok(_) => true,
                Err(RmiError::Rejected { .. }) => false,
                Err(other) => return Err(other),
            },
            ProgramStatus::Aborted | ProgramStatus::Other(_) => false,
        };
        if resumed {
            let next = self.status(left()).await?.next_sequence_id;
            let cause = self.stopped.take().unwrap_or(Stop::Aborted);
            let never_accepted: Vec<u32> =
                self.outstanding.range(next..).map(|(s, _)| *s).collect();
            for sequence_id in never_accepted {
                self.outstanding.remove(&sequence_id);
                self.record(sequence_id, Err(RmiError::Stopped(cause.clone())));
            }
            self.next_sequence_id = next;
            self.accepted_below = None;
            tracing::info!(
                next_sequence_id = next,
                "RMI recovered by reset and continue"
            );
            return Ok(Recovery::Continued);
        }
        match self.command("FRC_Abort", json!({}), left()).await {
            // A program the fault already aborted cannot be aborted again.
            Ok(_) | Err(RmiError::Rejected { .. }) => {}
            Err(other) => return Err(other),
        }
        self.initialize(left()).await?;
        tracing::info!("RMI recovered by abort and initialize");
        Ok(Recovery::Reinitialized)
    }

    async fn instruction(
        &mut self,
        name: &'static str,
        mut body: Map<String, Value>,
        timeout: Duration,
    ) -> Result<u32, RmiError> {
        let deadline = crate::deadline_after(timeout);
        loop {
            if let Some(stop) = &self.stopped {
                return Err(RmiError::Stopped(stop.clone()));
            }
            if self.outstanding.len() < MAX_OUTSTANDING_INSTRUCTIONS {
                break;
            }
            self.pump(name, deadline, timeout).await?;
        }
        let sequence_id = self.next_sequence_id;
        body.insert("SequenceID".into(), json!(sequence_id));
        self.send(Kind::Instruction, name, body).await?;
        self.outstanding.insert(sequence_id, name);
        // A result left from an earlier use of this ID (before a restart) is stale.
        self.finished.remove(&sequence_id);
        self.next_sequence_id += 1;
        Ok(sequence_id)
    }

    pub(super) fn on_instruction_reply(&mut self, packet: &Packet) {
        let error_id = packet.error_id();
        if error_id == 0 {
            if let Some(sequence_id) = packet.sequence_id()
                && self.outstanding.remove(&sequence_id).is_some()
            {
                self.record(sequence_id, Ok(()));
            }
            return;
        }
        // Other fields of an error reply may be garbage: only ErrorID is trusted, so the
        // refusal is not pinned on any one instruction. Motion stops: waits on the
        // instructions still outstanding fail until `recover`, except for those the
        // controller goes on to execute, whose replies still count.
        tracing::debug!(
            instruction = %packet.name,
            error = %describe_error_id(error_id),
            "RMI instruction refused"
        );
        // Each refusal may have changed what still runs (a gap holds the program).
        self.accepted_below = None;
        self.stopped.get_or_insert(Stop::Refused {
            instruction: packet.name.clone(),
            error_id,
        });
    }

    fn record(&mut self, sequence_id: u32, result: Result<(), RmiError>) {
        self.finished.insert(sequence_id, result);
        while self.finished.len() > MAX_UNCLAIMED_RESULTS {
            self.finished.pop_first();
        }
    }

    pub(super) fn forget_outstanding(&mut self, cause: &Stop) {
        for (sequence_id, _) in std::mem::take(&mut self.outstanding) {
            self.record(sequence_id, Err(RmiError::Stopped(cause.clone())));
        }
    }
}

fn insert_position(
    body: &mut Map<String, Value>,
    configuration: &crate::rmi::Configuration,
    uframe_from_tool: &Pose,
) -> Result<(), RmiError> {
    let position = Position::from_pose(uframe_from_tool);
    RmiError::check_argument_finite(position.non_finite())?;
    body.insert("Configuration".into(), json!(configuration));
    body.insert("Position".into(), json!(position));
    Ok(())
}

/// How [`RmiDriver::recover`] recovered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recovery {
    /// `FRC_Reset` and `FRC_Continue`: queued motion goes on.
    Continued,
    /// `FRC_Abort` and `FRC_Initialize`: the queue was dropped, sequence IDs restart at 1.
    Reinitialized,
}

fn insert_percent(body: &mut Map<String, Value>, speed_percent: u8) -> Result<(), RmiError> {
    if !(1..=100).contains(&speed_percent) {
        return Err(RmiError::InvalidArgument {
            field: "speed_percent",
            value: speed_percent.to_string(),
            expected: "1 to 100",
        });
    }
    body.insert("SpeedType".into(), json!("Percent"));
    body.insert("Speed".into(), json!(speed_percent));
    Ok(())
}
