//! The naive top-down baseline of `grasp-bench clear`: what a cell would do with no fitting and
//! no collision check. It takes the highest cluster of points in the bin, closes the jaw
//! straight down across the cluster's narrower horizontal principal axis (the wider one when
//! the narrower is too wide for the stroke), at its middle, half the cluster's height below its
//! top (no lower than the fingertips can go without touching the floor), opening as the lift
//! test's margin says.

use grasp_planner::kdtree::PointIndex;
use grasp_planner::math::{Point3, Pose, Real, Rotation, Vector3};
use grasp_planner::{Gripper, PointCloud};
use grasp_sim::Bin;

/// Points within this of the bin's floor or walls are the bin, metres.
const BIN_MARGIN_M: Real = 0.003;
/// The cluster: points linked by gaps up to this, metres…
const LINK_M: f32 = 0.0025;
/// …at most this far below the highest point, metres.
const CLUSTER_DEPTH_M: Real = 0.02;
/// The fingertips stop this far above the floor, metres.
const FLOOR_CLEARANCE_M: Real = 0.001;
/// The jaw must have this much stroke beyond the cluster's extent to close on it, metres.
const STROKE_MARGIN_M: Real = 0.002;

/// A naive grasp: the tool pose (base frame) and the width the jaw closes to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NaiveGrasp {
    /// The tool pose.
    pub base_from_tool: Pose,
    /// The cluster's extent across the jaw (within the gripper's limits), metres.
    pub width_m: Real,
}

/// The naive grasp on `cloud` (base frame, `z` up) in `bin`, if the highest cluster fits the
/// jaw some way.
#[must_use]
pub fn top_down_grasp(cloud: &PointCloud, bin: &Bin, gripper: &Gripper) -> Option<NaiveGrasp> {
    let (lo, hi) = (bin.inner_min_m, bin.inner_max_m);
    let floor = lo[2];
    let inside: Vec<nalgebra::Point3<f32>> = cloud
        .points()
        .iter()
        .copied()
        .filter(|p| {
            let p = p.cast::<Real>();
            (0..2).all(|i| p[i] > lo[i] + BIN_MARGIN_M && p[i] < hi[i] - BIN_MARGIN_M)
                && p.z > floor + BIN_MARGIN_M
        })
        .collect();
    let cluster = highest_cluster(&inside)?;
    let top = cluster
        .iter()
        .map(|p| p.z)
        .fold(Real::NEG_INFINITY, Real::max);
    let bottom = cluster.iter().map(|p| p.z).fold(Real::INFINITY, Real::min);
    let (centre, axes) = horizontal_axes(&cluster);
    // The narrower principal axis first, then the wider.
    let (axis, extent, middle) = axes.iter().find_map(|&axis| {
        let along: Vec<Real> = cluster.iter().map(|p| (p - centre).dot(&axis)).collect();
        let (a, b) = along
            .iter()
            .fold((Real::INFINITY, Real::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        (b - a + STROKE_MARGIN_M <= gripper.d_max_m()).then_some((
            axis,
            b - a,
            Real::midpoint(a, b),
        ))
    })?;
    let tip = fingertip_reach_m(gripper);
    let depth = ((top - bottom) / 2.0).min(top - floor - FLOOR_CLEARANCE_M - tip);
    let tcp = Point3::new(centre.x, centre.y, top - depth.max(0.0)) + axis * middle;
    let rotation = tool_rotation(gripper, &-Vector3::z(), &axis)?;
    Some(NaiveGrasp {
        base_from_tool: Pose::from_parts(nalgebra::Translation3::from(tcp.coords), rotation),
        width_m: extent.clamp(gripper.d_min_m(), gripper.d_max_m()),
    })
}

/// The points linked to the highest one through gaps of at most [`LINK_M`], within
/// [`CLUSTER_DEPTH_M`] below it.
fn highest_cluster(points: &[nalgebra::Point3<f32>]) -> Option<Vec<Point3>> {
    let highest = (0..points.len()).max_by(|&a, &b| points[a].z.total_cmp(&points[b].z))?;
    let floor = points[highest].z - CLUSTER_DEPTH_M as f32;
    let index = PointIndex::build(points);
    let mut seen = vec![false; points.len()];
    seen[highest] = true;
    let mut queue = vec![highest];
    let mut cluster = Vec::new();
    while let Some(i) = queue.pop() {
        cluster.push(points[i].cast::<Real>());
        for j in index.within(&points[i], LINK_M) {
            if !seen[j] && points[j].z >= floor {
                seen[j] = true;
                queue.push(j);
            }
        }
    }
    Some(cluster)
}

/// The centroid of the points and their horizontal principal axes, the narrower first.
fn horizontal_axes(points: &[Point3]) -> (Point3, [Vector3; 2]) {
    let n = points.len() as Real;
    let centre = Point3::from(points.iter().map(|p| p.coords).sum::<Vector3>() / n);
    let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
    for p in points {
        let d = p - centre;
        xx += d.x * d.x;
        xy += d.x * d.y;
        yy += d.y * d.y;
    }
    // The major axis of the 2 × 2 covariance at angle θ, tan 2θ = 2xy / (xx − yy).
    let theta = 0.5 * (2.0 * xy).atan2(xx - yy);
    let major = Vector3::new(theta.cos(), theta.sin(), 0.0);
    let minor = Vector3::new(-theta.sin(), theta.cos(), 0.0);
    (centre, [minor, major])
}

/// How far the fingers reach past the TCP along the approach, metres.
fn fingertip_reach_m(gripper: &Gripper) -> Real {
    let a = gripper.approach_axis();
    gripper
        .fingers()
        .iter()
        .flat_map(|f| &f.bodies)
        .map(|body| match body {
            grasp_planner::gripper::Body::Box {
                center,
                half_extents,
            } => center.coords.dot(&a) + half_extents.abs().dot(&a.abs()),
            grasp_planner::gripper::Body::Hull { points } => points
                .iter()
                .map(|p| p.coords.dot(&a))
                .fold(Real::NEG_INFINITY, Real::max),
        })
        .fold(0.0, Real::max)
}

/// The rotation that turns the gripper's approach axis onto `approach` and its jaw axis onto
/// `jaw` (both unit, perpendicular).
fn tool_rotation(gripper: &Gripper, approach: &Vector3, jaw: &Vector3) -> Option<Rotation> {
    let frame = |z: &Vector3, x: &Vector3| {
        let x = (x - z * z.dot(x)).try_normalize(1e-9)?;
        Some(nalgebra::Matrix3::from_columns(&[x, z.cross(&x), *z]))
    };
    let tool = frame(&gripper.approach_axis(), &gripper.jaw_axis())?;
    let base = frame(approach, jaw)?;
    Some(Rotation::from_matrix(&(base * tool.transpose())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_naive_grasp_closes_across_a_lying_pin_at_its_middle() {
        // A 20 mm pin along y lying on the bin floor, seen from above.
        let bin = Bin::default();
        let centre = [0.5, 0.0];
        let pin = grasp_planner::synthetic::pin_on_floor_scan(0.01, 0.0005, 0.0, 1);
        let points: Vec<nalgebra::Point3<f32>> = pin
            .points()
            .iter()
            .map(|p| {
                nalgebra::Point3::new(p.x + centre[0] as f32, p.y, p.z + bin.inner_min_m[2] as f32)
            })
            .collect();
        let cloud = PointCloud::new(points).unwrap();
        let gripper = grasp_planner::catalogue::builtin("wide85").unwrap();
        let g = top_down_grasp(&cloud, &bin, &gripper).unwrap();
        let jaw = g.base_from_tool.rotation * gripper.jaw_axis();
        let approach = g.base_from_tool.rotation * gripper.approach_axis();
        assert!(jaw.x.abs() > 0.99, "jaw across the pin: {jaw:?}");
        assert!(approach.z < -0.999, "straight down: {approach:?}");
        let tcp = g.base_from_tool.translation.vector;
        assert!(
            (tcp.x - centre[0]).abs() < 0.002,
            "at the pin's middle: {tcp:?}"
        );
        assert!((g.width_m - 0.02).abs() < 0.003, "width {}", g.width_m);
    }
}
