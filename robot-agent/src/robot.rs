//! The robot arm as the pick loop sees it: the [`Robot`] trait and its motion vocabulary,
//! [`Motion`]. [`RmiDriver`] implements it for a FANUC controller,
//! real or simulated ([`crate::rmi::sim`]).
//!
//! Poses are `uframe_from_tool` (the tool frame in the robot's current user frame), metres;
//! joints are the planner's [`Joints`], radians.

use std::future::Future;
use std::time::Duration;

use grasp_planner::math::Pose;
use grasp_planner::reach::Joints;

use crate::rmi::{RmiDriver, RmiError, Termination};

/// A motion of the arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// The tool along a straight line to `uframe_from_tool` at `speed_m_s` (RMI:
    /// `FRC_LinearMotion`, sent in whole mm/s, 1–65535).
    Linear {
        /// The target, metres, in the current user frame.
        uframe_from_tool: Pose,
        /// The tool's speed, m/s.
        speed_m_s: f64,
    },
    /// Joint-interpolated to `uframe_from_tool` at `speed_percent` (1–100) of the joints'
    /// maximum speeds (RMI: `FRC_JointMotion`).
    Joint {
        /// The target, metres, in the current user frame.
        uframe_from_tool: Pose,
        /// Percent of the joints' maximum speeds.
        speed_percent: u8,
    },
    /// Joint-interpolated to the planner's `joints` (RMI: `FRC_JointMotionJRep`).
    Joints {
        /// The target joints, radians, planner convention.
        joints: Joints,
        /// Percent of the joints' maximum speeds.
        speed_percent: u8,
    },
}

/// A robot arm with digital I/O. Every call takes a timeout.
pub trait Robot: Send {
    /// Why a call failed.
    type Error: std::error::Error + Send + Sync + 'static;

    /// Moves, stopping exactly at the target, and waits until the motion has been executed.
    fn move_to(
        &mut self,
        motion: &Motion,
        timeout: Duration,
    ) -> impl Future<Output = Result<(), Self::Error>> + Send;

    /// The tool pose in the current user frame.
    fn tool_pose(
        &mut self,
        timeout: Duration,
    ) -> impl Future<Output = Result<Pose, Self::Error>> + Send;

    /// The joint angles.
    fn joints(
        &mut self,
        timeout: Duration,
    ) -> impl Future<Output = Result<Joints, Self::Error>> + Send;

    /// Whether digital input `port` is on.
    fn digital_input(
        &mut self,
        port: u16,
        timeout: Duration,
    ) -> impl Future<Output = Result<bool, Self::Error>> + Send;

    /// Sets digital output `port`.
    fn set_digital_output(
        &mut self,
        port: u16,
        on: bool,
        timeout: Duration,
    ) -> impl Future<Output = Result<(), Self::Error>> + Send;
}

impl Robot for RmiDriver {
    type Error = RmiError;

    async fn move_to(&mut self, motion: &Motion, timeout: Duration) -> Result<(), RmiError> {
        let deadline = crate::deadline_after(timeout);
        let sequence_id = self.queue(motion, Termination::Fine, timeout).await?;
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        self.wait(sequence_id, left).await
    }

    async fn tool_pose(&mut self, timeout: Duration) -> Result<Pose, RmiError> {
        Ok(self.read_cartesian(timeout).await?.uframe_from_tool)
    }

    async fn joints(&mut self, timeout: Duration) -> Result<Joints, RmiError> {
        self.read_joints(timeout).await
    }

    async fn digital_input(&mut self, port: u16, timeout: Duration) -> Result<bool, RmiError> {
        self.read_din(port, timeout).await
    }

    async fn set_digital_output(
        &mut self,
        port: u16,
        on: bool,
        timeout: Duration,
    ) -> Result<(), RmiError> {
        self.write_dout(port, on, timeout).await
    }
}
