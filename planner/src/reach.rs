//! Reachability: the approach cone, the workspace box, and inverse kinematics of the cell's
//! robot, a FANUC LR Mate 200iD/7L, through its ortho-parallel-wrist (OPW) parameters.
//!
//! OPW parameters from FANUC's published dimensions of the LR Mate 200iD/7L (metres): J1–J2
//! offset `a1` = 0.050, J3–J4 offset `a2` = −0.035, J1 base to J2 height `c1` = 0.330, upper arm
//! `c2` = 0.440, forearm `c3` = 0.420, J5 to flange `c4` = 0.080. Joint conventions as
//! ROS-Industrial's FANUC models (the crate's FANUC presets): offsets `[0, 0, −90°, 0, 0, 180°]`,
//! sign corrections `[1, 1, −1, −1, −1, −1]`, and joint 3 as the controller's J3 + J2 (FANUC's
//! J2/J3 interaction). Joint limits from the robot's published motion range: J1 ±170°,
//! J2 −100°…145°, J3 −70°…205° (in that J2+J3 convention), J4 ±190°, J5 ±125°, J6 ±360°.

use std::f64::consts::PI;

use rs_opw_kinematics::glam::{DQuat, DVec3};
use rs_opw_kinematics::kinematic_traits::Kinematics;
use rs_opw_kinematics::kinematics_impl::OPWKinematics;
use rs_opw_kinematics::parameters::opw_kinematics::Parameters;

use crate::math::{Pose, Real, Vector3};

/// Joint angles, radians, in the convention of the module docs.
pub type Joints = [Real; 6];

/// A robot that the grasp must be reachable by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotModel {
    /// The robot base in the scene frame.
    pub scene_from_base: Pose,
    /// The tool (TCP) in the flange frame: the gripper's mounting.
    pub flange_from_tool: Pose,
}

/// Lower joint limits of the LR Mate 200iD/7L, degrees.
pub const LR_MATE_200ID_7L_MIN_DEG: [Real; 6] = [-170.0, -100.0, -70.0, -190.0, -125.0, -360.0];
/// Upper joint limits of the LR Mate 200iD/7L, degrees.
pub const LR_MATE_200ID_7L_MAX_DEG: [Real; 6] = [170.0, 145.0, 205.0, 190.0, 125.0, 360.0];

fn lr_mate_200id_7l() -> Parameters {
    Parameters {
        a1: 0.050,
        a2: -0.035,
        b: 0.0,
        c1: 0.330,
        c2: 0.440,
        c3: 0.420,
        c4: 0.080,
        offsets: [0.0, 0.0, -PI / 2.0, 0.0, 0.0, PI],
        sign_corrections: [1, 1, -1, -1, -1, -1],
        dof: 6,
    }
}

impl RobotModel {
    /// The LR Mate 200iD/7L at `scene_from_base`, with the TCP `tool_length_m` out along the
    /// flange's z axis (tool frame axes parallel to the flange's).
    #[must_use]
    pub fn lr_mate_200id_7l(scene_from_base: Pose, tool_length_m: Real) -> Self {
        Self {
            scene_from_base,
            flange_from_tool: Pose::translation(0.0, 0.0, tool_length_m),
        }
    }

    /// The flange pose in the base frame for the given joints.
    #[must_use]
    pub fn forward_flange(&self, joints: &Joints) -> Pose {
        let pose = OPWKinematics::new(lr_mate_200id_7l()).forward(joints);
        let t = pose.translation;
        let q = pose.rotation;
        Pose::from_parts(
            nalgebra::Translation3::new(t.x, t.y, t.z),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q.w, q.x, q.y, q.z,
            )),
        )
    }

    /// Joint solutions within the limits that put the TCP at `scene_from_tool`.
    #[must_use]
    pub fn inverse(&self, scene_from_tool: &Pose) -> Vec<Joints> {
        let base_from_flange =
            self.scene_from_base.inverse() * scene_from_tool * self.flange_from_tool.inverse();
        let t = base_from_flange.translation.vector;
        let q = base_from_flange.rotation;
        let target = rs_opw_kinematics::pose::Pose::from_parts(
            DVec3::new(t.x, t.y, t.z),
            DQuat::from_xyzw(q.i, q.j, q.k, q.w),
        );
        let (lo, hi) = (
            LR_MATE_200ID_7L_MIN_DEG.map(f64::to_radians),
            LR_MATE_200ID_7L_MAX_DEG.map(f64::to_radians),
        );
        OPWKinematics::new(lr_mate_200id_7l())
            .inverse(&target)
            .into_iter()
            .filter(|j| j.iter().all(|v| v.is_finite()))
            .filter(|j| (0..6).all(|k| j[k] >= lo[k] - 1e-9 && j[k] <= hi[k] + 1e-9))
            .collect()
    }
}

/// Whether the tool's approach axis lies within `max_tilt_rad` of `direction` (scene frame).
#[must_use]
pub fn approach_within(
    scene_from_tool: &Pose,
    approach_axis_tool: &Vector3,
    direction: &Vector3,
    max_tilt_rad: Real,
) -> bool {
    let axis = scene_from_tool.rotation * approach_axis_tool;
    axis.dot(direction).clamp(-1.0, 1.0).acos() <= max_tilt_rad + 1e-12
}
