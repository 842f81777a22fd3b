//! The grasp set: which grasps are the same ([`SameGrasp`]) and the accept/replace rule that
//! keeps the set pairwise distinct.

use crate::gripper::Gripper;
use crate::math::{Real, Rotation};

use super::Grasp;
use super::explore::Outcome;

/// When two grasps are the same: TCPs within [`SameGrasp::DISTANCE_M`] and orientations
/// within [`SameGrasp::ANGLE_RAD`], counting every turn about the approach axis under which
/// the gripper's contact surfaces map onto themselves ([`Gripper::approach_symmetries`]: a
/// parallel jaw's half-turn) as the same orientation.
#[derive(Debug, Clone)]
pub struct SameGrasp {
    /// The gripper's symmetries, tool frame, the identity first.
    symmetries: Vec<Rotation>,
}

impl SameGrasp {
    /// TCPs closer than this may be the same grasp, metres.
    pub const DISTANCE_M: Real = 0.005;
    /// Orientations closer than this may be the same grasp, radians.
    pub const ANGLE_RAD: Real = 20.0 * std::f64::consts::PI / 180.0;

    /// The predicate for grasps of `gripper`.
    #[must_use]
    pub fn new(gripper: &Gripper) -> Self {
        Self {
            symmetries: gripper.approach_symmetries().to_vec(),
        }
    }

    /// Whether `a` and `b` are the same grasp.
    #[must_use]
    pub fn test(&self, a: &Grasp, b: &Grasp) -> bool {
        if (a.scene_from_tool.translation.vector - b.scene_from_tool.translation.vector).norm()
            > Self::DISTANCE_M
        {
            return false;
        }
        let (ra, rb) = (a.scene_from_tool.rotation, b.scene_from_tool.rotation);
        self.symmetries
            .iter()
            .any(|s| ra.angle_to(&(rb * s)) < Self::ANGLE_RAD)
    }
}

/// What the set made of an offered outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Offered {
    /// Not a grasp.
    NotAGrasp,
    /// The same grasp as one in the set (kept or replaced, see [`GraspSet::offer`]).
    Duplicate,
    /// A new grasp, now the set's last.
    New,
}

/// The distinct grasps found so far, in the order found.
pub(super) struct GraspSet {
    grasps: Vec<Grasp>,
    same: SameGrasp,
}

impl GraspSet {
    pub(super) fn new(gripper: &Gripper) -> Self {
        Self {
            grasps: Vec::new(),
            same: SameGrasp::new(gripper),
        }
    }

    /// Offers a run's outcome. A grasp the same as one in the set replaces it if it scores
    /// higher, unless that would bring it to the same grasp as another kept one (the set stays
    /// pairwise distinct); a new grasp joins the set.
    pub(super) fn offer(&mut self, outcome: &Outcome) -> Offered {
        let Outcome::Accepted(grasp) = outcome else {
            return Offered::NotAGrasp;
        };
        let Some(i) = self.grasps.iter().position(|a| self.same.test(a, grasp)) else {
            self.grasps.push(grasp.as_ref().clone());
            return Offered::New;
        };
        let clashes = self
            .grasps
            .iter()
            .enumerate()
            .any(|(j, a)| j != i && self.same.test(a, grasp));
        if grasp.score > self.grasps[i].score && !clashes {
            self.grasps[i] = grasp.as_ref().clone();
        }
        Offered::Duplicate
    }

    pub(super) fn len(&self) -> usize {
        self.grasps.len()
    }

    pub(super) fn as_slice(&self) -> &[Grasp] {
        &self.grasps
    }

    pub(super) fn last(&self) -> Option<&Grasp> {
        self.grasps.last()
    }

    pub(super) fn into_vec(self) -> Vec<Grasp> {
        self.grasps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalogue;
    use crate::math::{Pose, Vector3};

    fn grasp(x: Real, yaw_rad: Real, score: Real) -> Grasp {
        let rotation = Rotation::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            * Rotation::from_axis_angle(&Vector3::z_axis(), yaw_rad);
        Grasp {
            scene_from_tool: Pose::from_parts(nalgebra::Translation3::new(x, 0.0, 0.01), rotation),
            pregrasp: Pose::identity(),
            approach: rotation * Vector3::z(),
            jaw_axis: rotation * Vector3::x(),
            width_m: 0.02,
            open_width_m: 0.03,
            fitting_error: 0.0,
            score,
            score_parts: super::super::ScoreParts::default(),
            coverage: vec![0.5, 0.5],
            arm: 0,
            explorer: "test",
        }
    }

    fn same() -> SameGrasp {
        SameGrasp::new(&catalogue::builtin("default").unwrap())
    }

    #[test]
    fn distance_and_angle_bound_the_same_grasp() {
        let s = same();
        let a = grasp(0.0, 0.0, 0.5);
        assert!(s.test(&a, &grasp(0.004, 0.0, 0.5)));
        assert!(!s.test(&a, &grasp(0.006, 0.0, 0.5)));
        assert!(s.test(&a, &grasp(0.0, 19f64.to_radians(), 0.5)));
        assert!(!s.test(&a, &grasp(0.0, 21f64.to_radians(), 0.5)));
    }

    #[test]
    fn a_symmetric_jaws_half_turn_is_the_same_grasp() {
        let s = same();
        let a = grasp(0.0, 0.0, 0.5);
        assert!(s.test(&a, &grasp(0.0, std::f64::consts::PI, 0.5)));
        assert!(s.test(&a, &grasp(0.0, 170f64.to_radians(), 0.5)));
        assert!(!s.test(&a, &grasp(0.0, 90f64.to_radians(), 0.5)));
        // Without the symmetry, the half-turn is another grasp.
        let asymmetric = SameGrasp {
            symmetries: vec![Rotation::identity()],
        };
        assert!(!asymmetric.test(&a, &grasp(0.0, std::f64::consts::PI, 0.5)));
    }

    #[test]
    fn a_better_duplicate_replaces_unless_it_clashes() {
        let g = catalogue::builtin("default").unwrap();
        let mut set = GraspSet::new(&g);
        let offer = |set: &mut GraspSet, x, score| {
            set.offer(&Outcome::Accepted(Box::new(grasp(x, 0.0, score))))
        };
        assert_eq!(set.offer(&Outcome::FitFailed), Offered::NotAGrasp);
        assert_eq!(offer(&mut set, 0.0, 0.5), Offered::New);
        assert_eq!(offer(&mut set, 0.007, 0.5), Offered::New);
        // Worse duplicate of the first: counted, not kept.
        assert_eq!(offer(&mut set, -0.002, 0.4), Offered::Duplicate);
        assert!((set.as_slice()[0].scene_from_tool.translation.x - 0.0).abs() < 1e-12);
        // Better duplicate of the first, clear of the second: replaces it.
        assert_eq!(offer(&mut set, -0.002, 0.6), Offered::Duplicate);
        assert!((set.as_slice()[0].scene_from_tool.translation.x + 0.002).abs() < 1e-12);
        // Better, but the same as both kept grasps: keeps the set distinct by not replacing.
        assert_eq!(offer(&mut set, 0.0025, 0.9), Offered::Duplicate);
        assert_eq!(set.len(), 2);
        assert!(set.as_slice().iter().all(|g| g.score < 0.9));
    }
}
