//! Whether a fit's fingers touch one part, not two.
//!
//! A jaw wider than the parts can close with each finger on a different part: two pins lying
//! side by side are as wide as one 40 mm part, and the fit finds both flanks. Such a grasp
//! holds neither. The cloud tells the two cases apart by how the surface between the
//! contacts bends: over one part the path from one finger's contact to the other's goes
//! across smooth faces and convex edges (the top of a pin, a box's top face and its rims);
//! between two touching parts it must cross the concave crease where they meet. This is the
//! locally-convex connectivity of point-cloud segmentation (LCCP, Stein et al., CVPR 2014),
//! grown from one finger's contacts until it reaches every other finger's.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use crate::isf::IsfResult;
use crate::math::Real;

use super::explore::Scene;
use super::score::ScoreWeights;
use super::step_grid::StepGrid;

/// How far from the TCP the path between the contacts may go, beyond half the contact width,
/// metres: over the top of a part, not round its neighbours.
const REACH_BEYOND_CONTACTS_M: Real = 0.010;

/// A step is convex when the normal turns away from the surface in the step's direction: the
/// cosine between the step and the change of normal is at least this (the step within 60° of
/// the way the normal turns). A step along a crease, where the normals differ across it,
/// has a change of normal nearly at right angles to it, whose sign says nothing (LCCP's
/// sanity criterion).
const MIN_CONVEX_ALIGNMENT: f32 = 0.5;

/// Largest turn of the normal over a step that is not convex, degrees: about what sensor
/// noise gives a flat face. Estimated normals blend across the crease between two touching
/// parts, so each step there turns by only part of the crease's angle, and the limit must be
/// well below it.
const MAX_CONCAVE_TURN_DEG: f32 = 15.0;

/// Whether every finger's contacts are connected to the first finger's over the cloud by
/// steps of [`ScoreWeights::SEGMENT_STEP_M`] (the score's segment step), each either convex
/// (the normal turns away from the surface along the step, as over an edge:
/// [`MIN_CONVEX_ALIGNMENT`]) or nearly flat (the normal turns by at most
/// [`MAX_CONCAVE_TURN_DEG`]), within [`REACH_BEYOND_CONTACTS_M`] beyond half the contact width
/// of the TCP. A cloud without normals, or a fit with a finger without contacts, is not judged
/// here (true): the quality gates judge those.
///
/// The search goes nearest-first toward the contacts not yet reached, so that over one part
/// it walks across rather than flooding it; what it can reach does not depend on the order
/// (each step's rule reads the same both ways).
pub(super) fn fingers_on_one_part(scene: &Scene<'_>, fit: &IsfResult) -> bool {
    let cloud = scene.surface.cloud();
    let (points, Some(normals)) = (cloud.points(), cloud.normals()) else {
        return true;
    };
    let [first, others @ ..] = fit.contacts.as_slice() else {
        return true;
    };
    if first.is_empty() || others.iter().any(Vec::is_empty) {
        return true;
    }
    let reach = (0.5 * fit.contact_width_m + REACH_BEYOND_CONTACTS_M) as f32;
    let reach2 = reach * reach;
    let tcp = nalgebra::Point3::from(fit.scene_from_tool.translation.vector.cast::<f32>());
    let min_cos = MAX_CONCAVE_TURN_DEG.to_radians().cos();
    let grid = StepGrid::around(
        points,
        scene.surface.index(),
        &tcp,
        reach,
        ScoreWeights::SEGMENT_STEP_M,
    );
    // Where the search heads: the other fingers' contacts, all of them (two fingers: the one).
    let target = {
        let all = others.iter().flatten();
        let sum = all.clone().fold(nalgebra::Vector3::zeros(), |acc, &i| {
            acc + points[i as usize].coords
        });
        nalgebra::Point3::from(sum / all.count() as f32)
    };
    // A non-negative `f32`'s bits order as the value does.
    let key = |j: usize| Reverse((points[j] - target).norm_squared().to_bits());
    let mut reached = vec![false; others.len()];
    let mut left = others.len();
    let mut seen = vec![false; points.len()];
    let mut queue: BinaryHeap<(Reverse<u32>, usize)> = BinaryHeap::new();
    for &i in first {
        seen[i as usize] = true;
        queue.push((key(i as usize), i as usize));
    }
    while let Some((_, i)) = queue.pop() {
        // The contacts are sorted: one binary search per finger.
        for (finger, contacts) in others.iter().enumerate() {
            if !reached[finger] && contacts.binary_search(&(i as u32)).is_ok() {
                reached[finger] = true;
                left -= 1;
            }
        }
        if left == 0 {
            return true;
        }
        grid.for_each_near(&points[i], |j| {
            if seen[j] || (points[j] - tcp).norm_squared() > reach2 {
                return;
            }
            let flat = normals[i].dot(&normals[j]) >= min_cos;
            // Convex: going from i to j, the normal turns the way the surface falls away.
            let (turn, step) = (normals[j] - normals[i], points[j] - points[i]);
            let convex = turn.dot(&step) >= MIN_CONVEX_ALIGNMENT * turn.norm() * step.norm();
            if flat || convex {
                seen[j] = true;
                queue.push((key(j), j));
            }
        });
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isf::{IsfParams, ObjectSurface, evaluate_grasp};
    use crate::math::{Point3, Pose, Vector3};
    use crate::plan::{PlanRequest, start_at};
    use crate::{Cancel, Gripper, PointCloud, catalogue, synthetic};

    /// What cameras above see of `parts` (each a cloud and where it lies): the faces whose
    /// normals do not point down, sides included. With `estimated`, the normals are estimated
    /// from the points alone (32 neighbours, as the server does by default, toward a viewpoint
    /// 0.5 m above), so that they blend across a crease as a sensor's do; otherwise they are
    /// the surfaces' own.
    fn seen(parts: &[(PointCloud, Pose)], estimated: bool) -> ObjectSurface {
        let mut visible = parts.iter().map(|(part, at)| {
            let placed = synthetic::transformed(part, at);
            let normals = placed.normals().expect("synthetic clouds have normals");
            let keep: Vec<usize> = (0..placed.len()).filter(|&i| normals[i].z > -0.2).collect();
            placed.select(&keep)
        });
        let mut cloud = visible.next().expect("a part");
        visible.for_each(|more| cloud.extend(&more));
        if !estimated {
            return ObjectSurface::new(cloud).expect("a surface");
        }
        let points = PointCloud::new(cloud.points().to_vec()).expect("finite points");
        ObjectSurface::with_normals_estimated(
            points,
            32,
            nalgebra::Point3::new(0.0, 0.0, 0.5),
            &Cancel::new(),
        )
        .expect("normals")
    }

    fn at(x: f64, z: f64) -> Pose {
        Pose::translation(x, 0.0, z)
    }

    /// Whether the jaw closed across x with its TCP at `(x, 0, z)` and open `width_m` has its
    /// fingers on one part; each finger must touch the cloud.
    fn on_one_part(
        surface: &ObjectSurface,
        gripper: &Gripper,
        tcp: [f64; 3],
        width_m: f64,
    ) -> bool {
        let start = start_at(
            gripper,
            Point3::from(tcp),
            -Vector3::z(),
            Vector3::x(),
            width_m,
        );
        let fit = evaluate_grasp(
            surface,
            gripper,
            &start.scene_from_tool,
            width_m,
            &IsfParams::default(),
        )
        .expect("valid start");
        assert_eq!(fit.contacts.len(), 2);
        assert!(
            fit.contacts.iter().all(|c| c.len() >= 4),
            "each finger touches the cloud: {:?}",
            fit.contacts.iter().map(Vec::len).collect::<Vec<_>>()
        );
        let request = PlanRequest::default();
        let scene = Scene::prepare(surface, gripper, &request, None).expect("a scene");
        fingers_on_one_part(&scene, &fit)
    }

    #[test]
    fn a_jaw_across_two_touching_pins_is_on_two_parts_and_across_one_on_one() {
        // Two 20 mm pins lying side by side along y, 0.4 mm apart.
        let pin = synthetic::cylinder(0.010, 0.060, 0.001, false);
        let surface = seen(
            &[(pin.clone(), at(-0.0102, 0.010)), (pin, at(0.0102, 0.010))],
            true,
        );
        let g = catalogue::builtin("wide85").expect("built-in");
        assert!(
            !on_one_part(&surface, &g, [0.0, 0.0, 0.010], 0.0404),
            "the pads on the two pins' outer flanks"
        );
        assert!(on_one_part(&surface, &g, [-0.0102, 0.0, 0.010], 0.020));
        assert!(on_one_part(&surface, &g, [0.0102, 0.0, 0.010], 0.020));
    }

    #[test]
    fn a_jaw_across_a_box_is_on_one_part_over_its_edges() {
        // 40 × 60 × 20 mm, lying flat: the path between the pads crosses two convex edges.
        // (Normals estimated toward one viewpoint point into one of the two sides.)
        let carton = synthetic::cuboid([0.020, 0.030, 0.010], 0.001);
        let surface = seen(&[(carton, at(0.0, 0.010))], false);
        let g = catalogue::builtin("wide85").expect("built-in");
        assert!(on_one_part(&surface, &g, [0.0, 0.0, 0.008], 0.040));
    }
}
