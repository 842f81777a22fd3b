//! One ISF run and the checks of its result: quality gates, the fingers on one part, back-off
//! from collisions, the pick's collision check, approach cone, workspace and robot reach,
//! then the score.

use std::borrow::Cow;
use std::time::Instant;

use crate::collision::{GripperGeometry, Hit, Obstacles, Pick};
use crate::isf::{ApproachPrior, IsfParams, IsfResult, StopReason, evaluate_grasp, isf};
use crate::math::Real;
use crate::reach::approach_within;
use nalgebra::Translation3 as Translation;

use super::explore::{Outcome, Proposal, Scene};
use super::one_part::fingers_on_one_part;
use super::score::score;
use super::{Grasp, PlanError};

/// Quality gates and back-off of a fit, in one block.
struct Gates;

impl Gates {
    /// Largest point-to-plane RMS of the contact pairs, metres.
    const MAX_RMS_M: Real = 0.0015;
    /// Smallest contact coverage of any finger.
    const MIN_COVERAGE: Real = 0.05;
    /// How far each finger opens beyond contact for the approach, at least, metres.
    const OPEN_MARGIN_M: Real = 0.005;
    /// Openings tried for the approach, evenly from contact plus the margin to the jaw's
    /// limit: a fingertip whose lips reach inward (a V or a deep groove) or a crowded
    /// neighbourhood may need more than the margin, and the jaw opens wider where the
    /// neighbourhood allows.
    const OPENINGS: usize = 4;
    /// Openings closer together than this are not tried separately, metres.
    const MIN_OPENING_STEP_M: Real = 0.002;
    /// Cloud points tolerated inside a body (sensor noise at the contacts).
    const MAX_POINTS_IN_COLLISION: usize = 3;
    /// Back-off along the approach for a colliding fit: step, metres.
    const BACKOFF_STEP_M: Real = 0.001;
    /// Back-off steps at most.
    const MAX_BACKOFF_STEPS: usize = 4;
    /// Backing off loosens the fit by design: the RMS gate is this many times wider.
    const BACKOFF_RMS_FACTOR: Real = 2.0;
    /// Weight of the default approach prior, metres per unit of axis error.
    const APPROACH_PRIOR_WEIGHT_M: Real = 0.02;
    /// A contact width this close to the jaw's limit means the part is wider than the jaw
    /// opens, or, at the closed limit, thinner than it closes (the jaw would stop on its end
    /// stop and squeeze nothing), metres.
    const WIDTH_LIMIT_TOLERANCE_M: Real = 1e-6;
}

/// One run's outcome, its ISF iterations and where its time went.
pub(super) struct Evaluated {
    pub outcome: Outcome,
    pub iterations: usize,
    pub isf_s: Real,
    pub checks_s: Real,
}

/// Runs ISF from a proposal and checks the result; shared by the parallel workers.
pub(super) struct Evaluator<'s, 'a> {
    scene: &'s Scene<'a>,
    geometry: GripperGeometry,
    /// The ISF settings, with the approach prior filled in.
    isf: IsfParams,
}

impl<'s, 'a> Evaluator<'s, 'a> {
    pub(super) fn new(scene: &'s Scene<'a>) -> Result<Self, PlanError> {
        // A part symmetric about an axis (a pin) leaves the roll about it to the fit's whim:
        // pull the approach toward the preferred direction unless the caller set a prior of
        // their own.
        let mut isf = scene.request.isf.clone();
        if isf.approach_prior.is_none() {
            isf.approach_prior = Some(ApproachPrior {
                direction: scene.request.approach.direction,
                weight_m: Gates::APPROACH_PRIOR_WEIGHT_M,
            });
        }
        // A run stops at the plan's deadline (or at the caller's own, if earlier).
        isf.stop_at = [isf.stop_at, scene.stop_at].into_iter().flatten().min();
        isf.validate()?;
        Ok(Self {
            scene,
            geometry: GripperGeometry::new(scene.gripper),
            isf,
        })
    }

    /// One ISF run and the checks of its result; `None` when the plan's time ran out before
    /// the run or during it (nothing was learnt).
    pub(super) fn evaluate(&self, proposal: &Proposal) -> Option<Evaluated> {
        if self.scene.out_of_time() {
            return None;
        }
        let t = Instant::now();
        let Ok(fit) = isf(
            self.scene.surface,
            self.scene.gripper,
            &proposal.start,
            &self.isf,
        ) else {
            return Some(Evaluated {
                outcome: Outcome::FitFailed,
                iterations: 0,
                isf_s: t.elapsed().as_secs_f64(),
                checks_s: 0.0,
            });
        };
        // The checks below cost milliseconds too (collision along the pick, at each opening).
        if fit.stop == StopReason::OutOfTime || self.scene.out_of_time() {
            return None;
        }
        let isf_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let outcome = match self.check(&fit) {
            Ok(mut grasp) => {
                grasp.arm = proposal.arm;
                grasp.explorer = proposal.source;
                Outcome::Accepted(grasp)
            }
            Err(rejected) => rejected,
        };
        Some(Evaluated {
            outcome,
            iterations: fit.iterations_per_level.iter().sum(),
            isf_s,
            checks_s: t.elapsed().as_secs_f64(),
        })
    }

    /// Whether a fit fails the quality gates.
    fn poor_fit(&self, fit: &IsfResult, max_rms_m: Real) -> bool {
        let min_cov = fit.coverage.iter().copied().fold(Real::INFINITY, Real::min);
        !fit.stop.is_usable()
            || fit.rms_distance_m > max_rms_m
            || min_cov < Gates::MIN_COVERAGE
            || fit.contact_width_m >= self.scene.gripper.d_max_m() - Gates::WIDTH_LIMIT_TOLERANCE_M
            || fit.contact_width_m <= self.scene.gripper.d_min_m() + Gates::WIDTH_LIMIT_TOLERANCE_M
    }

    /// The grasp a fit makes, or why it makes none.
    fn check(&self, fit: &IsfResult) -> Result<Box<Grasp>, Outcome> {
        if self.poor_fit(fit, Gates::MAX_RMS_M) || !fingers_on_one_part(self.scene, fit) {
            return Err(Outcome::FitFailed);
        }
        let (fit, open) = self.collision_free(fit)?;
        let (g, r) = (self.scene.gripper, self.scene.request);
        let pose = fit.scene_from_tool;
        let approach = pose.rotation * g.approach_axis();
        let pregrasp = Translation::from(-approach * r.pregrasp_offset_m) * pose;
        // Reachability: approach cone, workspace, robot.
        if !approach_within(
            &pose,
            &g.approach_axis(),
            &r.approach.direction,
            r.approach.max_tilt_rad,
        ) {
            return Err(Outcome::Unreachable);
        }
        if let Some(ws) = &r.workspace {
            let t = pose.translation.vector.cast::<f32>();
            if !ws.contains(&nalgebra::Point3::from(t)) {
                return Err(Outcome::Unreachable);
            }
        }
        if let Some(robot) = &r.robot
            && (robot.inverse(&pose).is_empty() || robot.inverse(&pregrasp).is_empty())
        {
            return Err(Outcome::Unreachable);
        }
        let parts = score(self.scene, &self.geometry, &fit, open);
        Ok(Box::new(Grasp {
            scene_from_tool: pose,
            pregrasp,
            approach,
            jaw_axis: pose.rotation * g.jaw_axis(),
            width_m: fit.contact_width_m,
            open_width_m: open,
            fitting_error: fit.fitting_error,
            score: parts.total(),
            score_parts: parts,
            coverage: fit.coverage.clone(),
            arm: 0,
            explorer: "",
        }))
    }

    /// The narrowest of the [`Gates::OPENINGS`] openings whose whole pick is
    /// collision-free, or the narrowest's hit.
    fn clear_opening(&self, fit: &IsfResult, obstacles: &Obstacles<'_>) -> Result<Real, Hit> {
        let (g, r) = (self.scene.gripper, self.scene.request);
        let narrowest = (fit.contact_width_m + 2.0 * Gates::OPEN_MARGIN_M).min(g.d_max_m());
        let step = (g.d_max_m() - narrowest) / (Gates::OPENINGS - 1) as Real;
        let tries = if step < Gates::MIN_OPENING_STEP_M {
            1
        } else {
            Gates::OPENINGS
        };
        let check = |open: Real| {
            let pick = Pick {
                scene_from_tool: fit.scene_from_tool,
                open_width_m: open,
                contact_width_m: fit.contact_width_m,
                pregrasp_offset_m: r.pregrasp_offset_m,
            };
            self.geometry.check_pick(&pick, obstacles)
        };
        let first_hit = match check(narrowest) {
            Ok(()) => return Ok(narrowest),
            Err(hit) => hit,
        };
        (1..tries)
            .map(|k| narrowest + step * k as Real)
            .find(|&open| check(open).is_ok())
            .ok_or(first_hit)
    }

    /// The fit, backed off if need be, whose whole pick is collision-free, and its open
    /// width. A part seen only from above lets the fit slide down its flanks into the floor
    /// or a neighbour: back off along the approach, [`Gates::BACKOFF_STEP_M`] at a time, and
    /// keep the first collision-free pose that still fits.
    fn collision_free<'f>(
        &self,
        fit: &'f IsfResult,
    ) -> Result<(Cow<'f, IsfResult>, Real), Outcome> {
        let (g, r) = (self.scene.gripper, self.scene.request);
        let obstacles = Obstacles {
            cloud: self.scene.surface.cloud().points(),
            index: self.scene.surface.index(),
            bin: r.bin.as_ref(),
            bin_margin_m: r.clearance_m,
            max_points: Gates::MAX_POINTS_IN_COLLISION,
            approach_clearance_m: r.clearance_m,
            execution_error: r.execution_error,
        };
        let approach = fit.scene_from_tool.rotation * g.approach_axis();
        let base = fit.scene_from_tool;
        let mut fit = Cow::Borrowed(fit);
        let mut step = 0;
        loop {
            let hit = match self.clear_opening(&fit, &obstacles) {
                Ok(open) => return Ok((fit, open)),
                Err(hit) => hit,
            };
            let rejected = Outcome::Collision {
                bin: matches!(hit, Hit::Bin),
            };
            step += 1;
            if step > Gates::MAX_BACKOFF_STEPS {
                return Err(rejected);
            }
            let back = Translation::from(-approach * (Gates::BACKOFF_STEP_M * step as Real));
            let loose_rms_m = Gates::BACKOFF_RMS_FACTOR * Gates::MAX_RMS_M;
            match evaluate_grasp(
                self.scene.surface,
                g,
                &(back * base),
                fit.width_m,
                &self.isf,
            ) {
                Ok(moved) if !self.poor_fit(&moved, loose_rms_m) => fit = Cow::Owned(moved),
                _ => return Err(rejected),
            }
        }
    }
}
