//! Collision checking of the gripper's bodies with parry: against the scene cloud (KD-tree
//! range query, then point containment) and against the declared bin (walls and floor as
//! boxes), for the whole motion of a pick.
//!
//! The motion is checked as two swept volumes per body, both convex because every body is:
//! the approach (the body at the open width, swept along the tool's approach axis from the
//! pre-grasp pose to the grasp pose) and the closing (the body swept along its jaw motion from
//! the open width to the contact width). A body is the convex hull of its corner points, so
//! each sweep is the hull of the corners at the two ends.

use nalgebra::{Isometry3, Point3 as P3};
use parry3d::query::{PointQuery, intersection_test};
use parry3d::shape::{ConvexPolyhedron, Cuboid};

use crate::gripper::{Body, Gripper};
use crate::kdtree::PointIndex;
use crate::math::{Point3, Pose, Real, Vector3};

/// A bin declared by the user: an axis-aligned box in the scene frame, open at the top.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BinSpec {
    /// Lower corner of the inside; the floor is at `inner_min_m[2]`.
    pub inner_min_m: [Real; 3],
    /// Upper corner of the inside; the walls' top is at `inner_max_m[2]`.
    pub inner_max_m: [Real; 3],
    /// Thickness of the walls and the floor.
    pub wall_thickness_m: Real,
}

impl BinSpec {
    /// Whether the corners are ordered and finite and the walls have thickness.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        (0..3).all(|k| {
            self.inner_min_m[k].is_finite()
                && self.inner_max_m[k].is_finite()
                && self.inner_min_m[k] < self.inner_max_m[k]
        }) && self.wall_thickness_m.is_finite()
            && self.wall_thickness_m > 0.0
    }

    /// The floor and four walls as boxes: `(scene_from_box, half extents)`.
    #[must_use]
    pub fn boxes(&self) -> Vec<(Point3, Vector3)> {
        let (lo, hi, t) = (self.inner_min_m, self.inner_max_m, self.wall_thickness_m);
        let mid = |k: usize| 0.5 * (lo[k] + hi[k]);
        let half = |k: usize| 0.5 * (hi[k] - lo[k]);
        let hz = half(2);
        vec![
            (
                Point3::new(mid(0), mid(1), lo[2] - t / 2.0),
                Vector3::new(half(0) + t, half(1) + t, t / 2.0),
            ),
            (
                Point3::new(lo[0] - t / 2.0, mid(1), mid(2)),
                Vector3::new(t / 2.0, half(1) + t, hz),
            ),
            (
                Point3::new(hi[0] + t / 2.0, mid(1), mid(2)),
                Vector3::new(t / 2.0, half(1) + t, hz),
            ),
            (
                Point3::new(mid(0), lo[1] - t / 2.0, mid(2)),
                Vector3::new(half(0), t / 2.0, hz),
            ),
            (
                Point3::new(mid(0), hi[1] + t / 2.0, mid(2)),
                Vector3::new(half(0), t / 2.0, hz),
            ),
        ]
    }
}

/// What a checked motion hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hit {
    /// Cloud points inside a body (a neighbouring part, or the part itself from the wrong side).
    Cloud {
        /// Points found inside.
        points: usize,
    },
    /// A bin wall or the floor.
    Bin,
}

/// The gripper's bodies as corner sets in the tool frame, with each one's jaw motion.
#[derive(Debug, Clone)]
pub struct GripperGeometry {
    /// `(corners at the reference width, motion per metre of width)`.
    bodies: Vec<(Vec<Point3>, Vector3)>,
    d0: Real,
    approach: Vector3,
}

impl GripperGeometry {
    /// The collision geometry of a validated gripper.
    #[must_use]
    pub fn new(gripper: &Gripper) -> Self {
        let mut bodies: Vec<(Vec<Point3>, Vector3)> = gripper
            .palm()
            .iter()
            .map(|b| (corners(b), Vector3::zeros()))
            .collect();
        for f in gripper.fingers() {
            bodies.extend(f.bodies.iter().map(|b| (corners(b), f.motion)));
        }
        Self {
            bodies,
            d0: gripper.d0_m(),
            approach: gripper.approach_axis(),
        }
    }

    /// Checks a pick: approach at `open_width_m` from `pregrasp_offset_m` back along the
    /// approach axis to `scene_from_tool`, then closing to `contact_width_m`. At most
    /// `max_points` cloud points may lie inside (sensor noise at the contact).
    #[allow(clippy::too_many_arguments)]
    pub fn check_pick(
        &self,
        scene_from_tool: &Pose,
        open_width_m: Real,
        contact_width_m: Real,
        pregrasp_offset_m: Real,
        cloud: &[nalgebra::Point3<f32>],
        index: &PointIndex,
        bin: Option<&BinSpec>,
        max_points: usize,
    ) -> Result<(), Hit> {
        let pose32: Isometry3<f32> = nalgebra::convert(*scene_from_tool);
        let back = -self.approach * pregrasp_offset_m;
        let bin_boxes = bin.map(BinSpec::boxes).unwrap_or_default();
        let mut inside = 0usize;
        for (corners, motion) in &self.bodies {
            let at = |w: Real, shift: Vector3| {
                corners
                    .iter()
                    .map(move |c| c + motion * (w - self.d0) + shift)
            };
            let approach: Vec<Point3> = at(open_width_m, back)
                .chain(at(open_width_m, Vector3::zeros()))
                .collect();
            let closing: Vec<Point3> = at(open_width_m, Vector3::zeros())
                .chain(at(contact_width_m, Vector3::zeros()))
                .collect();
            for sweep in [approach, closing] {
                let Some(hull) = hull(&sweep) else { continue };
                for (centre, half) in &bin_boxes {
                    let bin_pose =
                        Isometry3::translation(centre.x as f32, centre.y as f32, centre.z as f32);
                    let cuboid = Cuboid::new(half.cast::<f32>());
                    if intersection_test(&pose32, &hull, &bin_pose, &cuboid).unwrap_or(true) {
                        return Err(Hit::Bin);
                    }
                }
                inside += points_inside(&hull, &sweep, &pose32, cloud, index);
                if inside > max_points {
                    return Err(Hit::Cloud { points: inside });
                }
            }
        }
        Ok(())
    }

    /// Distance from the bodies at `width_m` to the nearest cloud point not flagged in
    /// `ignore`, capped at `max_m`.
    #[must_use]
    pub fn clearance_m(
        &self,
        scene_from_tool: &Pose,
        width_m: Real,
        cloud: &[nalgebra::Point3<f32>],
        index: &PointIndex,
        ignore: &[bool],
        max_m: Real,
    ) -> Real {
        let pose32: Isometry3<f32> = nalgebra::convert(*scene_from_tool);
        let mut best = max_m;
        for (corners, motion) in &self.bodies {
            let pts: Vec<Point3> = corners
                .iter()
                .map(|c| c + motion * (width_m - self.d0))
                .collect();
            let Some(hull) = hull(&pts) else { continue };
            let (centre, radius) = bounding_sphere(&pts);
            let centre = pose32 * centre.cast::<f32>();
            for i in index.within(&centre, (radius + max_m) as f32) {
                if ignore.get(i).copied().unwrap_or(false) {
                    continue;
                }
                let d = Real::from(hull.distance_to_point(&pose32, &cloud[i], true));
                best = best.min(d);
            }
        }
        best
    }
}

fn corners(body: &Body) -> Vec<Point3> {
    match body {
        Body::Box {
            center,
            half_extents: h,
        } => {
            let mut out = Vec::with_capacity(8);
            for sx in [-1.0, 1.0] {
                for sy in [-1.0, 1.0] {
                    for sz in [-1.0, 1.0] {
                        out.push(center + Vector3::new(sx * h.x, sy * h.y, sz * h.z));
                    }
                }
            }
            out
        }
        Body::Hull { points } => points.clone(),
    }
}

fn hull(points: &[Point3]) -> Option<ConvexPolyhedron> {
    let pts: Vec<P3<f32>> = points.iter().map(|p| p.cast::<f32>()).collect();
    ConvexPolyhedron::from_convex_hull(&pts)
}

fn bounding_sphere(points: &[Point3]) -> (Point3, Real) {
    let centre = Point3::from(
        points.iter().map(|p| p.coords).sum::<Vector3>() / points.len().max(1) as Real,
    );
    let radius = points
        .iter()
        .map(|p| (p - centre).norm())
        .fold(0.0, Real::max);
    (centre, radius)
}

fn points_inside(
    hull: &ConvexPolyhedron,
    local: &[Point3],
    pose: &Isometry3<f32>,
    cloud: &[nalgebra::Point3<f32>],
    index: &PointIndex,
) -> usize {
    let (centre, radius) = bounding_sphere(local);
    let centre = pose * centre.cast::<f32>();
    index
        .within(&centre, radius as f32)
        .into_iter()
        .filter(|&i| hull.contains_point(pose, &cloud[i]))
        .count()
}
