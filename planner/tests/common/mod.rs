//! Shared fixtures of the ISF tests.

use grasp_planner::math::{Point3, Pose, Real, Vector3, pose_from_axes};

/// Top-down grasp pose at `tcp`: approach along world −z, jaw at `jaw_angle_rad` about z.
pub fn top_down(tcp: [Real; 3], jaw_angle_rad: Real) -> Pose {
    let jaw = Vector3::new(jaw_angle_rad.cos(), jaw_angle_rad.sin(), 0.0);
    pose_from_axes(Point3::from(tcp), -Vector3::z(), jaw).expect("axes are perpendicular")
}
