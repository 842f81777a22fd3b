//! The simulated arm: where a motion instruction ends, whether the arm can get there, and how
//! long it takes.
//!
//! Kinematics are the planner's [`RobotModel`] of the LR Mate 200iD/7L with the robot base as
//! the controller's world frame (UFrame 0). A Cartesian target is refused when no joint
//! solution within the limits reaches it; a linear motion is also refused when any of
//! [`LINEAR_PATH_SAMPLES`] points along its straight line is out of reach. Among the
//! solutions the one nearest the arm's joints is taken (the simulator does not read the
//! instruction's `Configuration`).
//!
//! Timing: a linear motion takes its distance over its speed, or its turn over
//! [`Limits::max_rotation_speed_deg_s`], whichever is longer; a joint motion takes the
//! slowest joint's travel at `Speed` percent of [`Limits::max_joint_speed_deg_s`]. Both are
//! stretched by the speed override.

use std::time::Duration;

use grasp_planner::math::Pose;
use grasp_planner::reach::{
    Joints, LR_MATE_200ID_7L_MAX_DEG, LR_MATE_200ID_7L_MIN_DEG, RobotModel,
};
use serde::{Deserialize, Serialize};

/// Points checked for reach along a linear motion, ends excluded.
pub const LINEAR_PATH_SAMPLES: usize = 16;

/// Speed limits of the simulated arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// The joints' maximum speeds, degrees per second (LR Mate 200iD/7L datasheet: J1 370,
    /// J2 310, J3 410, J4 550, J5 545, J6 1000).
    pub max_joint_speed_deg_s: [f64; 6],
    /// The tool's maximum turning speed in linear motion, degrees per second.
    pub max_rotation_speed_deg_s: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_joint_speed_deg_s: [370.0, 310.0, 410.0, 550.0, 545.0, 1000.0],
            max_rotation_speed_deg_s: 360.0,
        }
    }
}

/// Why a motion cannot be executed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    /// The target (or a point on the way) has no joint solution within the limits.
    #[error("no joint solution within the limits reaches {0}")]
    Unreachable(&'static str),
    /// A joint target lies outside its limits.
    #[error("J{joint} = {angle_deg}° is outside its limits")]
    JointLimit {
        /// 1-based joint number.
        joint: usize,
        /// The angle asked for, degrees (planner convention).
        angle_deg: f64,
    },
}

/// The arm: kinematics for one tool, and speed limits.
#[derive(Debug, Clone, Copy)]
pub struct Arm {
    /// Kinematics with the current tool.
    pub model: RobotModel,
    /// Speed limits.
    pub limits: Limits,
}

impl Arm {
    /// The tool pose in the base frame for `joints`.
    #[must_use]
    pub fn base_from_tool(&self, joints: &Joints) -> Pose {
        self.model.forward_flange(joints) * self.model.flange_from_tool
    }

    #[must_use]
    /// The joint solution nearest `from` that puts the tool at `base_from_tool`.
    pub fn solve_near(&self, base_from_tool: &Pose, from: &Joints) -> Option<Joints> {
        self.model
            .inverse(base_from_tool)
            .into_iter()
            .min_by(|a, b| joint_distance(a, from).total_cmp(&joint_distance(b, from)))
    }

    /// The joints at the end of a linear motion from `from` to `base_from_target`, checking
    /// the straight line on the way.
    pub fn linear_target(
        &self,
        from: &Joints,
        base_from_target: &Pose,
    ) -> Result<Joints, MotionError> {
        let start = self.base_from_tool(from);
        let mut joints = *from;
        for k in 1..=LINEAR_PATH_SAMPLES + 1 {
            let t = k as f64 / (LINEAR_PATH_SAMPLES + 1) as f64;
            let pose = start.lerp_slerp(base_from_target, t);
            joints = self
                .solve_near(&pose, &joints)
                .ok_or(MotionError::Unreachable(if k > LINEAR_PATH_SAMPLES {
                    "the target"
                } else {
                    "a point on the straight line to the target"
                }))?;
        }
        Ok(joints)
    }

    /// The joints at the end of a joint motion to `base_from_target`.
    pub fn joint_target(
        &self,
        from: &Joints,
        base_from_target: &Pose,
    ) -> Result<Joints, MotionError> {
        self.solve_near(base_from_target, from)
            .ok_or(MotionError::Unreachable("the target"))
    }

    /// `joints` if they lie within the limits.
    pub fn check_limits(joints: &Joints) -> Result<Joints, MotionError> {
        for (k, q) in joints.iter().enumerate() {
            let deg = q.to_degrees();
            let inside = deg >= LR_MATE_200ID_7L_MIN_DEG[k] - 1e-9
                && deg <= LR_MATE_200ID_7L_MAX_DEG[k] + 1e-9;
            if !inside {
                return Err(MotionError::JointLimit {
                    joint: k + 1,
                    angle_deg: deg,
                });
            }
        }
        Ok(*joints)
    }

    /// Duration of a linear motion at `speed_mm_s`, at 100 % override.
    #[must_use]
    pub fn linear_duration(&self, from: &Joints, to: &Joints, speed_mm_s: f64) -> Duration {
        let a = self.base_from_tool(from);
        let b = self.base_from_tool(to);
        let distance_mm = (b.translation.vector - a.translation.vector).norm() * 1000.0;
        let turn_deg = a.rotation.angle_to(&b.rotation).to_degrees();
        let seconds =
            (distance_mm / speed_mm_s).max(turn_deg / self.limits.max_rotation_speed_deg_s);
        Duration::from_secs_f64(seconds)
    }

    /// Duration of a joint motion at `percent` of the joints' maximum speeds, at 100 %
    /// override.
    #[must_use]
    pub fn joint_duration(&self, from: &Joints, to: &Joints, percent: f64) -> Duration {
        let seconds = (0..6)
            .map(|k| {
                (to[k] - from[k]).abs().to_degrees()
                    / (self.limits.max_joint_speed_deg_s[k] * percent / 100.0)
            })
            .fold(0.0, f64::max);
        Duration::from_secs_f64(seconds)
    }
}

fn joint_distance(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Joints a fraction `t` (0–1) of the way from `a` to `b`.
#[must_use]
pub fn interpolate(a: &Joints, b: &Joints, t: f64) -> Joints {
    std::array::from_fn(|k| a[k] + (b[k] - a[k]) * t.clamp(0.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm() -> Arm {
        Arm {
            model: RobotModel::lr_mate_200id_7l(Pose::identity(), 0.1),
            limits: Limits::default(),
        }
    }

    #[test]
    fn a_reachable_pose_is_solved_and_far_ones_are_not() {
        let arm = arm();
        let home = [0.0, 0.0, 0.0, 0.0, -std::f64::consts::FRAC_PI_2, 0.0];
        let start = arm.base_from_tool(&home);
        let near = Pose::translation(0.0, 0.05, -0.05) * start;
        let joints = arm.linear_target(&home, &near).unwrap();
        assert!(
            (arm.base_from_tool(&joints).translation.vector - near.translation.vector).norm()
                < 1e-6
        );
        let far = Pose::translation(3.0, 0.0, 0.0) * start;
        assert_eq!(
            arm.linear_target(&home, &far),
            Err(MotionError::Unreachable(
                "a point on the straight line to the target"
            ))
        );
    }

    #[test]
    fn joint_time_follows_the_slowest_joint() {
        let arm = arm();
        let to = [0.0, 0.0, 0.0, 0.0, 0.0, 100f64.to_radians()];
        // J6 at 50 % of 1000 °/s: 100° in 0.2 s.
        let t = arm.joint_duration(&[0.0; 6], &to, 50.0);
        assert!((t.as_secs_f64() - 0.2).abs() < 1e-9);
    }
}
