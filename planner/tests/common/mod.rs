//! Shared fixtures of the ISF and planning tests.
#![allow(dead_code, reason = "each test binary uses a part of the fixtures")]

use grasp_planner::math::{Point3, Pose, Real, Vector3, pose_from_axes};
use grasp_planner::{BinSpec, PointCloud};

/// A bin 30 × 20 cm inside, 10 cm deep, floor at z = 0.
pub fn bin() -> BinSpec {
    BinSpec {
        inner_min_m: [-0.15, -0.10, 0.0],
        inner_max_m: [0.15, 0.10, 0.10],
        wall_thickness_m: 0.01,
    }
}

/// Only the part of a cloud a camera above would see (normals with a +z component).
pub fn seen_from_above(cloud: &PointCloud) -> PointCloud {
    let normals = cloud.normals().expect("the fixtures' clouds have normals");
    let keep: Vec<usize> = (0..cloud.len()).filter(|&i| normals[i].z > -0.2).collect();
    cloud.select(&keep)
}

/// Top-down grasp pose at `tcp`: approach along world −z, jaw at `jaw_angle_rad` about z.
pub fn top_down(tcp: [Real; 3], jaw_angle_rad: Real) -> Pose {
    let jaw = Vector3::new(jaw_angle_rad.cos(), jaw_angle_rad.sin(), 0.0);
    pose_from_axes(Point3::from(tcp), -Vector3::z(), jaw).expect("axes are perpendicular")
}
