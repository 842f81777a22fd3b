//! The part around an anchor point, from the cloud alone: where an ISF start puts the jaw.
//!
//! [`LocalPart::around`] grows the *smooth segment* that holds the anchor: cloud points
//! linked by steps of at most [`LocalPart::LINK_M`] whose normals turn less than
//! [`LocalPart::SMOOTH_ANGLE_RAD`] per step, off the declared bin, within a radius that
//! follows the jaw's stroke. A part's face or curved side is one segment; the edge of a box
//! and the gap to a neighbour end it. Seen along the approach, the segment's spread gives the
//! part's main axes and its extent across any jaw direction ([`LocalPart::across`]); its
//! heights give the flanks: how far below the top the points that bound that extent lie
//! (the widest section of a lying cylinder, the sides of a box), which is where the contact
//! patches belong.

use crate::math::{Point3, Real, Vector3, to_real_vec};

use super::explore::Scene;

/// The smooth segment around an anchor, seen along an approach direction.
#[derive(Debug, Clone)]
pub(super) struct LocalPart {
    /// The approach direction (unit, the way the tool moves).
    approach: Vector3,
    /// Two unit vectors spanning the plane across the approach: the segment's main axis
    /// (largest spread) and the one across it.
    axes: [Vector3; 2],
    /// Per segment point, the anchor first: its coordinates along `axes` and its height
    /// against the approach.
    points: Vec<[Real; 3]>,
    /// The highest point's height.
    top: Real,
    /// The fraction of the segment's points whose normal is within
    /// [`LocalPart::FACING_ANGLE_RAD`] of facing the approach.
    facing: Real,
}

/// The jaw across the part in one direction: what a start needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Span {
    /// The part's extent along the jaw direction, metres.
    pub extent_m: Real,
    /// The middle of that extent at the flanks' height: where the TCP goes.
    pub centre: Point3,
}

impl LocalPart {
    /// Longest step between linked segment points, metres.
    pub const LINK_M: f32 = 0.005;
    /// A joining point is expanded (queried for its own neighbours) when it is farther than
    /// this fraction of [`LocalPart::LINK_M`] from the point that found it.
    pub const EXPAND_BEYOND_LINK: f32 = 0.6;
    /// Largest turn of the normal between linked points, radians (about 35°).
    pub const SMOOTH_ANGLE_RAD: Real = 0.61;
    /// The segment holds at most this many points.
    pub const MAX_POINTS: usize = 3000;
    /// The least fraction of facing points [`LocalPart::edge_on`] accepts.
    pub const MIN_FACING: Real = 0.2;
    /// A point faces the approach when its normal is within this of the approach's reverse,
    /// radians (60°).
    pub const FACING_ANGLE_RAD: Real = std::f64::consts::FRAC_PI_3;
    /// Fewer segment points than this say nothing about the part.
    pub const MIN_POINTS: usize = 10;
    /// The segment reaches at most this much beyond the jaw's stroke from the anchor, metres:
    /// a part wider than the stroke is seen to be wider from any anchor on it, and no farther.
    pub const REACH_BEYOND_STROKE_M: Real = 0.010;
    /// The points that bound an extent: those within this fraction of it from either end.
    pub const FLANK_FRACTION: Real = 0.15;
    /// The contact patch's centre goes at least this far below the top, metres, so that a
    /// part seen only from above (a box's top face) is still gripped by its sides.
    pub const MIN_FLANK_DEPTH_M: Real = 0.004;

    /// The segment around cloud point `anchor`, seen along `approach` (unit); `None` when it
    /// holds fewer than [`LocalPart::MIN_POINTS`] points. `seen` is scratch space, all false
    /// between calls (any length: it is grown to the cloud's).
    pub fn around(
        scene: &Scene<'_>,
        anchor: usize,
        approach: Vector3,
        seen: &mut Vec<bool>,
    ) -> Option<Self> {
        let cloud = scene.surface.cloud();
        let (points, normals) = (cloud.points(), cloud.normals()?);
        let reach = scene.gripper.d_max_m() + Self::REACH_BEYOND_STROKE_M;
        let origin = points[anchor];
        let cos_smooth = Self::SMOOTH_ANGLE_RAD.cos() as f32;
        seen.resize(points.len(), false);
        seen[anchor] = true;
        let mut members = vec![anchor];
        // Breadth first, so that a segment cut at its size limit is the part nearest the
        // anchor.
        let mut frontier = std::collections::VecDeque::from([anchor]);
        // Only points in the outer ring of a popped point's neighbourhood are expanded; the
        // inner ones join without a query of their own (their neighbours are mostly the
        // popped point's), which keeps the KD-tree queries to under half the members.
        let expand_beyond = Self::EXPAND_BEYOND_LINK * Self::LINK_M;
        let mut full = false;
        while !full && let Some(i) = frontier.pop_front() {
            scene.neighbours.for_each(i, |j| {
                full = full || members.len() >= Self::MAX_POINTS;
                if full
                    || seen[j]
                    || normals[i].dot(&normals[j]) < cos_smooth
                    || Real::from((points[j] - origin).norm()) > reach
                {
                    return;
                }
                seen[j] = true;
                members.push(j);
                if (points[j] - points[i]).norm() > expand_beyond {
                    frontier.push_back(j);
                }
            });
        }
        // Leave the buffer all false for the next call, touching only what was set.
        for &i in &members {
            seen[i] = false;
        }
        if members.len() < Self::MIN_POINTS {
            return None;
        }
        let plane = |p: &Vector3| p - approach * approach.dot(p);
        let coords: Vec<Vector3> = members
            .iter()
            .map(|&i| to_real_vec(&points[i].coords))
            .collect();
        let mean = coords.iter().sum::<Vector3>() / coords.len() as Real;
        let cov = coords.iter().fold(nalgebra::Matrix3::zeros(), |acc, p| {
            let d = plane(&(p - mean));
            acc + d * d.transpose()
        });
        let eig = nalgebra::SymmetricEigen::new(cov);
        // The approach itself has zero spread in the plane: the largest eigenvalue is the
        // main axis, and the axis across it is the third of the frame.
        let major = plane(&eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned())
            .try_normalize(1e-9)?;
        let minor = approach.cross(&major);
        let points: Vec<[Real; 3]> = coords
            .iter()
            .map(|p| [major.dot(p), minor.dot(p), -approach.dot(p)])
            .collect();
        let top = points
            .iter()
            .map(|p| p[2])
            .fold(Real::NEG_INFINITY, Real::max);
        let cos_facing = Self::FACING_ANGLE_RAD.cos() as f32;
        let approach32 = approach.cast::<f32>();
        let facing = members
            .iter()
            .filter(|&&i| -normals[i].dot(&approach32) >= cos_facing)
            .count() as Real
            / members.len() as Real;
        Some(Self {
            approach,
            axes: [major, minor],
            points,
            top,
            facing,
        })
    }

    /// Whether the segment is a face seen edge-on from the approach (a box's side): fewer
    /// than [`LocalPart::MIN_FACING`] of its points face the approach. A jaw across it would
    /// put one finger inside the part. (A fraction, not the mean normal: the smooth side of a
    /// pin seen from all round has a mean normal of about zero, and its top faces the
    /// approach.)
    pub fn edge_on(&self) -> bool {
        self.facing < Self::MIN_FACING
    }

    /// The main axis (index 0) and the axis across it (index 1), scene frame.
    pub fn axis(&self, k: usize) -> Vector3 {
        self.axes[k]
    }

    /// The part across jaw direction `jaw` (scene frame, its part along the approach is
    /// ignored): its extent, and the centre of that extent — along the other axis, the
    /// part's middle if it spans at most `centre_within_m` that way, else level with the
    /// anchor — at the flanks' height — the mean height of the points within
    /// [`LocalPart::FLANK_FRACTION`] of either end, at least [`LocalPart::MIN_FLANK_DEPTH_M`]
    /// below the top.
    pub fn across(&self, jaw: &Vector3, centre_within_m: Real) -> Option<Span> {
        let (a, b) = (jaw.dot(&self.axes[0]), jaw.dot(&self.axes[1]));
        let norm = a.hypot(b);
        if norm < 1e-9 {
            return None;
        }
        let (a, b) = (a / norm, b / norm);
        let along = |p: &[Real; 3]| a * p[0] + b * p[1];
        let (lo, hi) = bounds(self.points.iter().map(along));
        let extent = hi - lo;
        let band = Self::FLANK_FRACTION * extent;
        let (mut height_sum, mut count) = (0.0, 0usize);
        for p in &self.points {
            let s = along(p);
            if s <= lo + band || s >= hi - band {
                height_sum += p[2];
                count += 1;
            }
        }
        let flank = (height_sum / count.max(1) as Real).min(self.top - Self::MIN_FLANK_DEPTH_M);
        let mid = 0.5 * (lo + hi);
        // Across the jaw: the middle of the part where it is no longer than `centre_within_m`
        // that way (the jaw along a pin), otherwise the anchor (the segment's first point),
        // so that starts spread along a long part as their anchors do.
        let side = |p: &[Real; 3]| -b * p[0] + a * p[1];
        let (side_lo, side_hi) = bounds(self.points.iter().map(side));
        let across = if side_hi - side_lo <= centre_within_m {
            0.5 * (side_lo + side_hi)
        } else {
            side(&self.points[0])
        };
        let [major, minor] = self.axes;
        let dir = major * a + minor * b;
        let side = major * -b + minor * a;
        let centre = dir * mid + side * across - self.approach * flank;
        Some(Span {
            extent_m: extent,
            centre: Point3::from(centre),
        })
    }
}

/// The least and the greatest of `values`.
fn bounds(values: impl Iterator<Item = Real>) -> (Real, Real) {
    values.fold((Real::INFINITY, Real::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalogue;
    use crate::isf::ObjectSurface;
    use crate::math::Pose;
    use crate::plan::PlanRequest;
    use crate::synthetic;

    /// A 60 × 40 × 20 mm box lying on the floor at the origin (its faces that do not point
    /// down), and the floor around it.
    fn box_on_floor() -> ObjectSurface {
        let part = synthetic::cuboid([0.030, 0.020, 0.010], 0.0015);
        let normals = part.normals().unwrap();
        let keep: Vec<usize> = (0..part.len()).filter(|&i| normals[i].z > -0.2).collect();
        let mut cloud = synthetic::plane(0.08, 0.0, 0.002);
        cloud.extend(&synthetic::transformed(
            &part.select(&keep),
            &Pose::translation(0.0, 0.0, 0.010),
        ));
        ObjectSurface::new(cloud).unwrap()
    }

    fn nearest(surface: &ObjectSurface, p: [f32; 3]) -> usize {
        surface
            .index()
            .nearest(&nalgebra::Point3::from(p))
            .unwrap()
            .0
    }

    #[test]
    fn a_box_top_reads_as_its_extents_at_its_flanks() {
        let surface = box_on_floor();
        let gripper = catalogue::builtin("wide85").unwrap();
        let request = PlanRequest {
            bin: Some(crate::BinSpec {
                inner_min_m: [-0.08, -0.08, 0.0],
                inner_max_m: [0.08, 0.08, 0.1],
                wall_thickness_m: 0.01,
            }),
            ..PlanRequest::default()
        };
        let scene = Scene::prepare(&surface, &gripper, &request, None).unwrap();
        let mut seen = Vec::new();
        let down = -Vector3::z();
        let anchor = nearest(&surface, [0.012, -0.005, 0.020]);
        let part = LocalPart::around(&scene, anchor, down, &mut seen).unwrap();
        assert!(!part.edge_on());
        // The top face alone: the box's edges end the segment.
        let x = part.across(&Vector3::x(), gripper.d_max_m()).unwrap();
        let y = part.across(&Vector3::y(), gripper.d_max_m()).unwrap();
        assert!((x.extent_m - 0.060).abs() < 0.002, "{x:?}");
        assert!((y.extent_m - 0.040).abs() < 0.002, "{y:?}");
        // Centred on the box (it is shorter than the stroke both ways), the minimum flank
        // depth below its top.
        for span in [x, y] {
            assert!(
                span.centre.x.abs() < 0.002 && span.centre.y.abs() < 0.002,
                "{span:?}"
            );
            let depth = 0.020 - span.centre.z;
            assert!(
                (depth - LocalPart::MIN_FLANK_DEPTH_M).abs() < 1e-3,
                "{span:?}"
            );
        }
        // The main axis is the box's long side.
        assert!(part.axis(0).x.abs() > 0.99, "{:?}", part.axis(0));
        // The scratch space is left clear for the next call.
        assert!(seen.iter().all(|&s| !s));
        // A side of the box is a face seen edge-on.
        let side = nearest(&surface, [0.030, 0.0, 0.010]);
        let part = LocalPart::around(&scene, side, down, &mut seen).unwrap();
        assert!(part.edge_on());
    }
}
