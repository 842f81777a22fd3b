//! Collision checking of the gripper's bodies with parry: against the scene cloud (KD-tree
//! range query, then point containment) and against the declared bin (walls and floor as
//! boxes), for the whole motion of a pick.
//!
//! The motion is checked as two swept volumes per body, both convex because every body is:
//! the approach (the body at the open width, swept along the tool's approach axis from the
//! pre-grasp pose to the grasp pose) and the closing (the body swept along its jaw motion from
//! the open width to the contact width). A body is the convex hull of its corner points, so
//! each sweep is the hull of the corners at the two ends.
//!
//! The approach keeps each body a clearance from the cloud
//! ([`Obstacles::approach_clearance_m`]; not the fingertips' hull, which stands for their
//! reach rather than for material) and, when the robot's execution error is given
//! ([`ExecutionError`]), that error's worst displacement of each body as well: a point of a
//! body at distance `r` from the TCP moves at most `position_m + angle_rad · r` under a pose
//! error within it, so a body that clears the cloud by that much clears it under every such
//! error. The closing sweep ends at the contacts and keeps none.

use nalgebra::{Isometry3, Point3 as P3};
use parry3d::query::intersection_test;
use parry3d::shape::{ConvexPolyhedron, Cuboid};

use crate::gripper::{Body, Gripper};
use crate::kdtree::PointIndex;
use crate::math::{Point3, Pose, Real, Vector3};

/// A bin declared by the user: an axis-aligned box in the scene frame, open at the top. In a
/// file (a cell description's `[bin]`) its fields are spelled as here.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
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
        self.validate().is_ok()
    }

    /// The first condition of [`BinSpec::is_valid`] that fails, said with its field names.
    pub fn validate(&self) -> Result<(), String> {
        const AXES: [&str; 3] = ["x", "y", "z"];
        for (k, axis) in AXES.iter().enumerate() {
            let (lo, hi) = (self.inner_min_m[k], self.inner_max_m[k]);
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(format!(
                    "inner_min_m and inner_max_m must be finite ({axis}: {lo}, {hi})"
                ));
            }
            if lo >= hi {
                return Err(format!(
                    "inner_min_m.{axis} = {lo} must be below inner_max_m.{axis} = {hi}"
                ));
            }
        }
        let t = self.wall_thickness_m;
        if !(t.is_finite() && t > 0.0) {
            return Err(format!(
                "wall_thickness_m = {t} must be a positive number of metres"
            ));
        }
        Ok(())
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

/// How far the executed grasp may be from the planned one: a position error and an angle
/// error about any axis through the TCP. Zero (the default) checks the planned pose alone.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ExecutionError {
    /// Largest position error, metres.
    pub position_m: Real,
    /// Largest angle error, radians.
    pub angle_rad: Real,
}

impl ExecutionError {
    /// How far a point at `distance_m` from the TCP moves at most under this error (small
    /// angles: the chord of the arc is below its length).
    #[must_use]
    pub fn displacement_m(&self, distance_m: Real) -> Real {
        self.position_m + self.angle_rad * distance_m
    }
}

/// One pick's motion: approach at the open width, then close to the contact width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pick {
    /// The grasp pose.
    pub scene_from_tool: Pose,
    /// Jaw width during the approach, metres.
    pub open_width_m: Real,
    /// Jaw width at contact, metres.
    pub contact_width_m: Real,
    /// Length of the approach, back along the tool's approach axis, metres.
    pub pregrasp_offset_m: Real,
}

/// What a pick must not hit: the scene cloud and, if declared, the bin.
#[derive(Debug, Clone, Copy)]
pub struct Obstacles<'a> {
    /// The cloud's points.
    pub cloud: &'a [nalgebra::Point3<f32>],
    /// Their KD-tree.
    pub index: &'a PointIndex,
    /// The bin.
    pub bin: Option<&'a BinSpec>,
    /// Clearance the gripper must keep from the bin's walls and floor, metres (the bin is
    /// known exactly, but the cell's calibration and the fingertips' edges are not).
    pub bin_margin_m: Real,
    /// Cloud points tolerated inside the gripper (sensor noise at the contacts).
    pub max_points: usize,
    /// Clearance every body keeps from the cloud during the approach, metres: a point
    /// nearer than this counts as inside.
    pub approach_clearance_m: Real,
    /// The robot's execution error the approach must clear besides.
    pub execution_error: ExecutionError,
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
///
/// For the approach, each finger's contact surface counts as a solid too (its convex hull):
/// a curved fingertip's flanks reach inward of its body, so an opening that clears the bodies
/// may still land the tips on a part wider than the groove. At the grasp the part sits in the
/// groove, so the closing sweep uses the bodies alone.
#[derive(Debug, Clone)]
pub struct GripperGeometry {
    /// `(corners at the reference width, motion per metre of width, approach only)`.
    bodies: Vec<(Vec<Point3>, Vector3, bool)>,
    d0: Real,
    approach: Vector3,
}

impl GripperGeometry {
    /// The collision geometry of a validated gripper.
    #[must_use]
    pub fn new(gripper: &Gripper) -> Self {
        let mut bodies: Vec<(Vec<Point3>, Vector3, bool)> = gripper
            .palm()
            .iter()
            .map(|b| (corners(b), Vector3::zeros(), false))
            .collect();
        for (j, f) in gripper.fingers().iter().enumerate() {
            bodies.extend(f.bodies.iter().map(|b| (corners(b), f.motion, false)));
            let tip: Vec<Point3> = gripper
                .surface()
                .iter()
                .filter(|s| s.finger == j)
                .map(|s| s.p)
                .collect();
            bodies.push((support_points(&tip), f.motion, true));
        }
        Self {
            bodies,
            d0: gripper.d0_m(),
            approach: gripper.approach_axis(),
        }
    }

    /// Checks a pick: the approach at `open_width_m` from `pregrasp_offset_m` back along the
    /// approach axis to `scene_from_tool`, then the closing to `contact_width_m`.
    pub fn check_pick(&self, pick: &Pick, obstacles: &Obstacles) -> Result<(), Hit> {
        let pose32: Isometry3<f32> = nalgebra::convert(pick.scene_from_tool);
        let back = -self.approach * pick.pregrasp_offset_m;
        let bin_boxes = obstacles.bin.map(BinSpec::boxes).unwrap_or_default();
        let mut inside = 0usize;
        for (corners, motion, approach_only) in &self.bodies {
            let reach = corners
                .iter()
                .map(|c| (c + motion * (pick.open_width_m - self.d0)).coords.norm())
                .fold(0.0, Real::max);
            // The tips' hull stands for the fingertips' reach, not for material: it takes
            // the execution error but not the clearance.
            let clearance = if *approach_only {
                0.0
            } else {
                obstacles.approach_clearance_m
            };
            let error_margin = obstacles.execution_error.displacement_m(reach);
            let approach_margin = clearance + error_margin;
            let at = |w: Real, shift: Vector3| {
                corners
                    .iter()
                    .map(move |c| c + motion * (w - self.d0) + shift)
            };
            let approach: Vec<Point3> = at(pick.open_width_m, back)
                .chain(at(pick.open_width_m, Vector3::zeros()))
                .collect();
            let closing: Vec<Point3> = if *approach_only {
                Vec::new()
            } else {
                at(pick.open_width_m, Vector3::zeros())
                    .chain(at(pick.contact_width_m, Vector3::zeros()))
                    .collect()
            };
            for (sweep, margin) in [(approach, approach_margin), (closing, 0.0)] {
                let Some(hull) = hull(&sweep) else { continue };
                for (centre, half) in &bin_boxes {
                    let bin_pose =
                        Isometry3::translation(centre.x as f32, centre.y as f32, centre.z as f32);
                    let cuboid = Cuboid::new(
                        (half + Vector3::repeat(obstacles.bin_margin_m + error_margin))
                            .cast::<f32>(),
                    );
                    if intersection_test(&pose32, &hull.shape, &bin_pose, &cuboid).unwrap_or(true) {
                        return Err(Hit::Bin);
                    }
                }
                inside += points_inside(&hull, &sweep, &pose32, obstacles, margin);
                if inside > obstacles.max_points {
                    return Err(Hit::Cloud { points: inside });
                }
            }
        }
        Ok(())
    }

    /// Distance from the bodies at `width_m` to the nearest cloud point not flagged in
    /// `ignore`, capped at `max_m` (a lower bound near the bodies' edges).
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
        for (corners, motion, _) in &self.bodies {
            let pts: Vec<Point3> = corners
                .iter()
                .map(|c| c + motion * (width_m - self.d0))
                .collect();
            let Some(hull) = hull(&pts) else { continue };
            let (centre, radius) = bounding_sphere(&pts);
            let centre = pose32 * centre.cast::<f32>();
            index.for_each_within(&centre, (radius + max_m) as f32, |i| {
                if !ignore.get(i).copied().unwrap_or(false) {
                    let d = Real::from(hull.signed_distance(&pose32, &cloud[i]).max(0.0));
                    best = best.min(d);
                }
            });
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

/// The points of `points` extreme along the 26 directions of a cube's faces, edges and
/// corners: a small set spanning nearly the same hull (parry's hull of a densely sampled
/// curved surface can come out with faces that break its point queries).
fn support_points(points: &[Point3]) -> Vec<Point3> {
    let mut out: Vec<Point3> = Vec::new();
    for dx in -1..=1 {
        for dy in -1..=1 {
            for dz in -1..=1 {
                if (dx, dy, dz) == (0, 0, 0) {
                    continue;
                }
                let d = Vector3::new(Real::from(dx), Real::from(dy), Real::from(dz));
                if let Some(p) = points
                    .iter()
                    .max_by(|a, b| a.coords.dot(&d).total_cmp(&b.coords.dot(&d)))
                    && !out.contains(p)
                {
                    out.push(*p);
                }
            }
        }
    }
    out
}

/// A convex solid: parry's polyhedron for shape–shape tests (GJK on its vertices) and its
/// face planes for point queries (parry's own point projection misreports points inside
/// some hulls).
struct Solid {
    shape: ConvexPolyhedron,
    /// Outward unit normals and offsets: inside is `n·p ≤ d` for every plane.
    planes: Vec<(nalgebra::Vector3<f32>, f32)>,
}

impl Solid {
    /// Whether `p` (scene frame) lies inside the solid placed at `pose`.
    #[cfg(test)]
    fn contains(&self, pose: &Isometry3<f32>, p: &P3<f32>) -> bool {
        self.within(pose, p, 0.0)
    }

    /// Whether [`Solid::signed_distance`] of `p` is at most `margin_m`: whether no plane
    /// has `p` farther out than that, stopping at the first that has (most points asked
    /// about lie well outside).
    fn within(&self, pose: &Isometry3<f32>, p: &P3<f32>, margin_m: f32) -> bool {
        let local = pose.inverse_transform_point(p);
        self.planes
            .iter()
            .all(|(n, d)| n.dot(&local.coords) - d <= margin_m)
    }

    /// The largest plane distance of `p`: negative inside; outside, a lower bound on the
    /// distance to the solid (exact off a face, short of it off an edge or corner).
    fn signed_distance(&self, pose: &Isometry3<f32>, p: &P3<f32>) -> f32 {
        let local = pose.inverse_transform_point(p);
        self.planes
            .iter()
            .map(|(n, d)| n.dot(&local.coords) - d)
            .fold(f32::NEG_INFINITY, f32::max)
    }
}

fn hull(points: &[Point3]) -> Option<Solid> {
    let pts: Vec<P3<f32>> = points.iter().map(|p| p.cast::<f32>()).collect();
    let (vertices, triangles) = parry3d::transformation::try_convex_hull(&pts).ok()?;
    if vertices.len() < 4 {
        return None;
    }
    let centroid = vertices
        .iter()
        .map(|v| v.coords)
        .sum::<nalgebra::Vector3<f32>>()
        / vertices.len() as f32;
    let mut planes = Vec::with_capacity(triangles.len());
    for t in &triangles {
        let (a, b, c) = (
            vertices[t[0] as usize],
            vertices[t[1] as usize],
            vertices[t[2] as usize],
        );
        let Some(mut n) = (b - a).cross(&(c - a)).try_normalize(1e-12) else {
            continue;
        };
        if n.dot(&(a.coords - centroid)) < 0.0 {
            n = -n;
        }
        planes.push((n, n.dot(&a.coords)));
    }
    let shape = ConvexPolyhedron::from_convex_mesh(vertices, &triangles)?;
    Some(Solid { shape, planes })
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

/// Cloud points inside `hull` with its faces pushed out by `margin_m` (a
/// little more than the margin off its edges and corners).
fn points_inside(
    hull: &Solid,
    local: &[Point3],
    pose: &Isometry3<f32>,
    obstacles: &Obstacles,
    margin_m: Real,
) -> usize {
    let (centre, radius) = bounding_sphere(local);
    let centre = pose * centre.cast::<f32>();
    let margin = margin_m as f32;
    let mut inside = 0;
    obstacles
        .index
        .for_each_within(&centre, radius as f32 + margin, |i| {
            if hull.within(pose, &obstacles.cloud[i], margin) {
                inside += 1;
            }
        });
    inside
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalogue;

    #[test]
    fn every_body_has_a_hull() {
        for name in catalogue::BUILTIN_NAMES {
            let g = catalogue::builtin(name).unwrap();
            let geometry = GripperGeometry::new(&g);
            for (corners, _, approach_only) in &geometry.bodies {
                assert!(
                    hull(corners).is_some(),
                    "{name}: no hull for a body (approach only: {approach_only})"
                );
            }
        }
    }

    /// The early-out test says what the signed distance says, inside, on and past the margin.
    #[test]
    fn within_a_margin_is_the_signed_distance_at_most_the_margin() {
        let g = catalogue::builtin("default").unwrap();
        let geometry = GripperGeometry::new(&g);
        let pose = Isometry3::new(
            nalgebra::Vector3::new(0.01, -0.02, 0.3),
            nalgebra::Vector3::new(0.2, -0.1, 0.4),
        );
        let (mut inside, mut outside) = (0, 0);
        for (corners, _, _) in &geometry.bodies {
            let solid = hull(corners).unwrap();
            let c = corners.iter().map(|p| p.coords).sum::<Vector3>() / corners.len() as Real;
            // Points in a 6 cm cube about the body's centroid.
            for i in 0..2000u32 {
                let t = i as f32 * 0.618_034;
                let offset =
                    nalgebra::Vector3::new(t.fract(), (t * 0.37).fract(), (t * 0.73).fract())
                        .add_scalar(-0.5)
                        * 0.06;
                let p = pose * (P3::from(c.cast::<f32>()) + offset);
                for margin in [0.0, 0.002, 0.01] {
                    let want = solid.signed_distance(&pose, &p) <= margin;
                    assert_eq!(solid.within(&pose, &p, margin), want, "{p:?}, {margin} m");
                    if want {
                        inside += 1;
                    } else {
                        outside += 1;
                    }
                }
            }
        }
        assert!(
            inside > 100 && outside > 100,
            "{inside} within, {outside} not"
        );
    }

    #[test]
    fn solid_contains_its_centroid_and_not_far_points() {
        let g = catalogue::builtin("default").unwrap();
        let geometry = GripperGeometry::new(&g);
        for (corners, _, _) in &geometry.bodies {
            let solid = hull(corners).unwrap();
            let c = corners.iter().map(|p| p.coords).sum::<Vector3>() / corners.len() as Real;
            assert!(solid.contains(&Isometry3::identity(), &P3::from(c.cast::<f32>())));
            assert!(!solid.contains(&Isometry3::identity(), &P3::new(1.0, 1.0, 1.0)));
            assert!(
                (solid.signed_distance(
                    &Isometry3::identity(),
                    &P3::from((c + Vector3::new(0.0, 1.0, 0.0)).cast::<f32>())
                ) - 0.99)
                    .abs()
                    < 0.02
            );
        }
    }

    /// Brute-force oracle: whether `p` (tool frame) lies in the box `centre ± half` swept by
    /// `t · shift`, `t ∈ [0, 1]` (the Minkowski sum of the box and the segment), by
    /// intersecting the per-axis intervals of `t`. `None` when `p` lies within `margin` of
    /// the boundary (where f32 rounding may go either way).
    fn in_swept_box(
        p: &Vector3,
        centre: &Vector3,
        half: &Vector3,
        shift: &Vector3,
        margin: Real,
    ) -> Option<bool> {
        let interval = |grow: Real| {
            let (mut lo, mut hi) = (0.0f64, 1.0f64);
            for k in 0..3 {
                let (a, b) = (centre[k] - half[k] - grow, centre[k] + half[k] + grow);
                if shift[k].abs() < 1e-15 {
                    if p[k] < a || p[k] > b {
                        return false;
                    }
                } else {
                    let (t0, t1) = ((p[k] - a) / shift[k], (p[k] - b) / shift[k]);
                    lo = lo.max(t0.min(t1));
                    hi = hi.min(t0.max(t1));
                }
            }
            lo <= hi
        };
        match (interval(margin), interval(-margin)) {
            (false, _) => Some(false),
            (true, true) => Some(true),
            (true, false) => None,
        }
    }

    #[test]
    fn swept_box_containment_matches_a_brute_force_oracle() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut checked = [0usize; 2];
        for _ in 0..200 {
            let centre = Vector3::from_fn(|_, _| rng.random_range(-0.05..0.05));
            let half = Vector3::from_fn(|_, _| rng.random_range(0.002..0.03));
            let shift = Vector3::from_fn(|_, _| rng.random_range(-0.05..0.05));
            let body = Body::Box {
                center: Point3::from(centre),
                half_extents: half,
            };
            let box_corners = corners(&body);
            let sweep: Vec<Point3> = box_corners
                .iter()
                .copied()
                .chain(box_corners.iter().map(|c| c + shift))
                .collect();
            let solid = hull(&sweep).unwrap();
            let pose: Isometry3<f32> = nalgebra::convert(crate::math::perturbed(
                &Pose::identity(),
                Vector3::from_fn(|_, _| rng.random_range(-0.5..0.5)),
                Vector3::from_fn(|_, _| rng.random_range(-3.0..3.0)),
            ));
            for _ in 0..50 {
                // Near the swept box, half the points inside it.
                let along = rng.random_range(-0.2..1.2);
                let local = centre
                    + shift * along
                    + half.component_mul(&Vector3::from_fn(|_, _| rng.random_range(-1.5..1.5)));
                let Some(inside) = in_swept_box(&local, &centre, &half, &shift, 1e-5) else {
                    continue;
                };
                let scene = pose * P3::from(local.cast::<f32>());
                assert_eq!(
                    solid.contains(&pose, &scene),
                    inside,
                    "box {centre:?} ± {half:?} swept by {shift:?}, point {local:?}"
                );
                checked[usize::from(inside)] += 1;
            }
        }
        // Both answers were exercised, many times.
        assert!(checked[0] > 1000 && checked[1] > 1000, "{checked:?}");
    }
}
