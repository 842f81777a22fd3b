//! The score of a grasp: how likely it is to lift, from five parts in `[0, 1]` weighted by
//! [`ScoreWeights::LIFT`], and the local part segment two of them are measured on.

use crate::collision::GripperGeometry;
use crate::isf::IsfResult;
use crate::math::{Point3, Real, Vector3};

use super::explore::Scene;
use super::step_grid::StepGrid;

/// The parts of a grasp's score, each in `[0, 1]`, higher is better.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScoreParts {
    /// Surface fit, `exp(−rms / ScoreWeights::FIT_SCALE_M)` with `rms` the point-to-plane RMS
    /// of the contact pairs.
    pub fit: Real,
    /// The smaller finger's contact coverage.
    pub coverage: Real,
    /// How directly the two contact patches oppose, `(1 − n₁·n₂)/2` of their mean normals.
    pub antipodality: Real,
    /// How close the TCP is to the local part's centroid across the approach,
    /// `exp(−(d / ScoreWeights::CENTRING_SCALE_M)²)`.
    pub centring: Real,
    /// Free space around the open gripper outside the local part,
    /// `min(1, c / ScoreWeights::CLEARANCE_SCALE_M)`.
    pub clearance: Real,
}

/// Weights of the score's parts (summing to 1) and the scales that map each measure into
/// `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreWeights {
    /// Weight of [`ScoreParts::fit`].
    pub fit: Real,
    /// Weight of [`ScoreParts::coverage`].
    pub coverage: Real,
    /// Weight of [`ScoreParts::antipodality`].
    pub antipodality: Real,
    /// Weight of [`ScoreParts::centring`].
    pub centring: Real,
    /// Weight of [`ScoreParts::clearance`].
    pub clearance: Real,
}

impl ScoreWeights {
    /// The planner's weights. They follow how well each part predicted the sim's lift
    /// outcomes: centring and coverage most, antipodality least.
    pub const LIFT: Self = Self {
        fit: 0.20,
        coverage: 0.20,
        antipodality: 0.10,
        centring: 0.35,
        clearance: 0.15,
    };
    /// RMS at which the fit part falls to `1/e`, metres.
    pub const FIT_SCALE_M: Real = 0.001;
    /// Off-centre distance at which the centring part falls to `1/e`, metres.
    pub const CENTRING_SCALE_M: Real = 0.012;
    /// Clearance at which the clearance part saturates, metres.
    pub const CLEARANCE_SCALE_M: Real = 0.010;
    /// The local segment: points connected by steps of at most this, metres…
    pub const SEGMENT_STEP_M: f32 = 0.003;
    /// …within this distance of the TCP, metres…
    pub const SEGMENT_RADIUS_M: f32 = 0.05;
    /// …whose normals turn by at most this from one point to the next (which parts two
    /// touching parts at the crease between them), degrees.
    pub const SEGMENT_MAX_TURN_DEG: f32 = 35.0;
}

impl ScoreParts {
    /// The score with the planner's weights, [`ScoreWeights::LIFT`].
    #[must_use]
    pub fn total(&self) -> Real {
        self.weighted(&ScoreWeights::LIFT)
    }

    /// The score with weights `w`.
    #[must_use]
    pub fn weighted(&self, w: &ScoreWeights) -> Real {
        w.fit * self.fit
            + w.coverage * self.coverage
            + w.antipodality * self.antipodality
            + w.centring * self.centring
            + w.clearance * self.clearance
    }
}

/// The score parts of a collision-free fit whose jaw opens to `open_width_m`.
pub(super) fn score(
    scene: &Scene<'_>,
    geometry: &GripperGeometry,
    fit: &IsfResult,
    open_width_m: Real,
) -> ScoreParts {
    let pose = fit.scene_from_tool;
    let approach = pose.rotation * scene.gripper.approach_axis();
    let segment = local_segment(scene, fit);
    let tcp = Point3::from(pose.translation.vector);
    let centring = segment.centroid.map_or(0.0, |c| {
        let d = c - tcp;
        let across = d - approach * d.dot(&approach);
        (-(across.norm() / ScoreWeights::CENTRING_SCALE_M).powi(2)).exp()
    });
    let clearance = geometry.clearance_m(
        &pose,
        open_width_m,
        scene.surface.cloud().points(),
        scene.surface.index(),
        &segment.members,
        ScoreWeights::CLEARANCE_SCALE_M,
    ) / ScoreWeights::CLEARANCE_SCALE_M;
    let antipodality = match fit.patch_normals.as_slice() {
        [a, b] => (1.0 - a.dot(b)) / 2.0,
        _ => Real::from(u8::from(fit.antipodal)),
    };
    ScoreParts {
        fit: (-fit.rms_distance_m / ScoreWeights::FIT_SCALE_M).exp(),
        coverage: fit.coverage.iter().copied().fold(1.0, Real::min),
        antipodality: antipodality.clamp(0.0, 1.0),
        centring,
        clearance: clearance.clamp(0.0, 1.0),
    }
}

struct Segment {
    /// Per cloud point, whether it belongs to the segment: what the clearance does not count.
    members: Vec<bool>,
    centroid: Option<Point3>,
}

/// The local part: cloud points connected to the points between the fingers over a smooth
/// surface (see the `SEGMENT_*` constants of [`ScoreWeights`]); the scene's surface holds no
/// point of the declared bin. Its centroid is summed in index order, so that it does not
/// depend on the order the segment grew in.
fn local_segment(scene: &Scene<'_>, fit: &IsfResult) -> Segment {
    /// Seed points lie within half the contact width plus this of the TCP, metres.
    const SEED_MARGIN_M: f32 = 0.001;
    let min_cos = ScoreWeights::SEGMENT_MAX_TURN_DEG.to_radians().cos();
    let surface = scene.surface;
    let points = surface.cloud().points();
    let normals = surface.cloud().normals();
    let smooth = |i: usize, j: usize| normals.is_none_or(|n| n[i].dot(&n[j]) >= min_cos);
    let index = surface.index();
    let tcp = nalgebra::Point3::from(fit.scene_from_tool.translation.vector.cast::<f32>());
    let seed_radius = 0.5 * fit.contact_width_m as f32 + SEED_MARGIN_M;
    let grid = StepGrid::around(
        points,
        index,
        &tcp,
        ScoreWeights::SEGMENT_RADIUS_M.max(seed_radius),
        ScoreWeights::SEGMENT_STEP_M,
    );
    let mut members = vec![false; points.len()];
    let mut queue: Vec<usize> = index.within(&tcp, seed_radius);
    for &i in &queue {
        members[i] = true;
    }
    let mut joined = queue.clone();
    while let Some(i) = queue.pop() {
        grid.for_each_near(&points[i], |j| {
            if !members[j]
                && (points[j] - tcp).norm() <= ScoreWeights::SEGMENT_RADIUS_M
                && smooth(i, j)
            {
                members[j] = true;
                queue.push(j);
                joined.push(j);
            }
        });
    }
    joined.sort_unstable();
    let sum: Vector3 = joined.iter().map(|&i| points[i].coords.cast::<f64>()).sum();
    Segment {
        members,
        centroid: (!joined.is_empty()).then(|| Point3::from(sum / joined.len() as Real)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one() {
        let w = ScoreWeights::LIFT;
        let sum = w.fit + w.coverage + w.antipodality + w.centring + w.clearance;
        assert!((sum - 1.0).abs() < 1e-12, "{sum}");
        let perfect = ScoreParts {
            fit: 1.0,
            coverage: 1.0,
            antipodality: 1.0,
            centring: 1.0,
            clearance: 1.0,
        };
        assert!((perfect.total() - 1.0).abs() < 1e-12);
    }
}
