//! Grasp planning: baseline-ISF with guided sampling (Fan et al., Sec. III-A), collision and
//! reachability checks, and a ranking that predicts lift success, not only surface fit.
//!
//! [`plan`] is a pure function of its inputs: no I/O, no global state, randomness from the
//! request's seed. It reads the monotonic clock only to honour the time budget and to report
//! stage times; with the run budget binding, the same request gives the same grasps whatever
//! the thread count, because starts are proposed in batches of the request's
//! [`PlanRequest::batch_size`] and outcomes are consumed in proposal order.
//!
//! The loop, in [`plan_with_explorer`], reads as the method:
//! 1. **Prepare** ([`Scene`]): drop the declared bin's own surfaces, cut the region of
//!    interest, index what is left.
//! 2. **Propose** a batch of ISF starts: the [`Explorer`] seam. [`Bandit`] is the paper's
//!    baseline (k-means arms, lower confidence bound over the regret); a learned proposer
//!    implements the same trait in a sibling crate.
//! 3. **Evaluate** each start in parallel (`evaluate.rs`): ISF, quality gates, the fingers on
//!    one part (`one_part.rs`), back-off from collisions, the pick's collision check, approach
//!    cone, workspace and robot reach, then the score ([`ScoreParts`], weighted by [`ScoreWeights::LIFT`]).
//! 4. **Record**: each outcome's regret ([`Regret`]) goes back to the explorer; an accepted
//!    grasp joins the set unless it is the same grasp as one already there
//!    ([`SameGrasp`], the accept/replace rule in `select.rs`); a new one is streamed.
//! 5. **Rank**: best score first.

mod evaluate;
mod explore;
mod local;
mod neighbours;
mod one_part;
mod request;
mod score;
mod select;
mod step_grid;

use std::time::Instant;

use rayon::prelude::*;

use crate::cancel::{Cancel, Stopped};
use crate::gripper::Gripper;
use crate::isf::ObjectSurface;
use crate::math::{Pose, Real, Vector3};

pub use explore::{
    Bandit, Explorer, Feedback, LEARNED_EXPLORER, Outcome, Proposal, Regret, Scene,
    over_known_grasp, start_at, start_below, start_near, without_bin_surfaces,
};
pub use request::{
    ApproachConstraint, DEFAULT_BATCH_SIZE, DEFAULT_CLEARANCE_M, MAX_BATCH_SIZE, MAX_CLEARANCE_M,
    MAX_EXECUTION_ANGLE_ERROR_RAD, MAX_EXECUTION_POSITION_ERROR_M, Mode, PLAN_MAX_ISF_ITERATIONS,
    PlanRequest,
};
pub use score::{ScoreParts, ScoreWeights};
pub use select::SameGrasp;

use evaluate::{Evaluated, Evaluator};
use select::{GraspSet, Offered};

/// One planned grasp.
#[derive(Debug, Clone, PartialEq)]
pub struct Grasp {
    /// Tool pose at the grasp.
    pub scene_from_tool: Pose,
    /// Tool pose before the final approach (back along the approach axis).
    pub pregrasp: Pose,
    /// The direction the tool moves to reach the grasp, scene frame (the gripper's approach
    /// axis turned by the pose).
    pub approach: Vector3,
    /// The jaw's opening direction, scene frame (the gripper's jaw axis turned by the pose).
    pub jaw_axis: Vector3,
    /// Jaw width at which the fingers touch the part, metres.
    pub width_m: Real,
    /// Jaw width for the approach, metres.
    pub open_width_m: Real,
    /// ISF fitting error.
    pub fitting_error: Real,
    /// Score, higher is better.
    pub score: Real,
    /// Its parts.
    pub score_parts: ScoreParts,
    /// Per-finger contact coverage.
    pub coverage: Vec<Real>,
    /// The explorer's arm or region the run started from ([`Proposal::arm`]).
    pub arm: usize,
    /// Which explorer proposed the start ([`Proposal::source`]).
    pub explorer: &'static str,
}

/// Why planning stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlanStop {
    /// `max_grasps` distinct grasps were found.
    GraspsFound,
    /// The time budget ran out.
    TimeBudget,
    /// The run budget ran out.
    #[default]
    RunBudget,
    /// The caller asked to stop.
    Cancelled,
    /// The explorer had no start left to propose.
    Exhausted,
}

/// What planning did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanStats {
    /// ISF runs whose outcome was consumed (a batch's runs after the last grasp wanted are
    /// not).
    pub isf_runs: usize,
    /// ISF iterations over those runs and all levels.
    pub isf_iterations: usize,
    /// Runs whose fit failed (no grasp, poor fit, part wider than the jaw opens or thinner than
    /// it closes, the fingers on two parts).
    pub fit_failures: usize,
    /// Candidates rejected for collision with the cloud or the bin.
    pub collision_rejections: usize,
    /// Of those, the ones that hit the declared bin (the rest hit cloud points).
    pub bin_collisions: usize,
    /// Candidates rejected as outside the approach cone, the workspace or the robot's reach.
    pub reach_rejections: usize,
    /// Accepted candidates suppressed as near-duplicates.
    pub duplicates: usize,
    /// Seconds until the first accepted grasp.
    pub time_to_first_s: Option<Real>,
    /// Seconds in all.
    pub elapsed_s: Real,
    /// Seconds preparing the scene and inside the explorer (its own preparation, such as
    /// k-means, and its proposals).
    pub explore_s: Real,
    /// Seconds spent in ISF runs and checks (wall time; runs go in parallel).
    pub search_s: Real,
    /// Seconds inside ISF, summed over the runs (CPU time across threads).
    pub isf_s: Real,
    /// Seconds in collision, reach and scoring checks, summed over the runs.
    pub checks_s: Real,
    /// Why it stopped.
    pub stop: PlanStop,
}

/// Ranked grasps, best first, and statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanResult {
    /// The grasps, best first.
    pub grasps: Vec<Grasp>,
    /// What planning did.
    pub stats: PlanStats,
}

/// A request that cannot be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// No cloud point lies in the region of interest (after removing bin surfaces).
    #[error(
        "region: no cloud point lies in the region of interest (after removing the declared bin's surfaces)"
    )]
    EmptyRegion,
    /// A request field holds a value the planner cannot take.
    #[error("{field}: {why}")]
    InvalidParameter {
        /// The field's path, as the wire spells it (`approach.max_tilt_rad`).
        field: &'static str,
        /// What is wrong and what would be valid.
        why: String,
    },
    /// The learned explorer is not available.
    #[error(
        "mode 'learned' needs a trained explorer model, and none is available; use mode 'baseline'"
    )]
    LearnedUnavailable,
    /// ISF settings are invalid.
    #[error("invalid ISF settings: {0}")]
    Isf(#[from] crate::isf::IsfError),
}

/// Plans grasps. See the module docs.
pub fn plan(
    surface: &ObjectSurface,
    gripper: &Gripper,
    request: &PlanRequest,
) -> Result<PlanResult, PlanError> {
    plan_streaming(surface, gripper, request, &Cancel::new(), &mut |_| true)
}

/// Plans grasps with the request's explorer, calling `on_grasp` for each distinct grasp as it
/// is accepted (anytime use). Planning stops, keeping what it found, when `on_grasp` returns
/// false or `cancel` says so (checked before every batch: [`PlanStop::Cancelled`], or
/// [`PlanStop::TimeBudget`] for its deadline). [`Mode::Learned`] needs a model the planner
/// does not hold: callers with one use [`plan_with_explorer`].
pub fn plan_streaming(
    surface: &ObjectSurface,
    gripper: &Gripper,
    request: &PlanRequest,
    cancel: &Cancel,
    on_grasp: &mut dyn FnMut(&Grasp) -> bool,
) -> Result<PlanResult, PlanError> {
    if request.mode == Mode::Learned {
        request.validate()?;
        return Err(PlanError::LearnedUnavailable);
    }
    plan_with_explorer(surface, gripper, request, Bandit::new, cancel, on_grasp)
}

/// Plans grasps with the explorer that `explorer` builds for the prepared scene (see
/// [`Explorer`]); otherwise as [`plan_streaming`].
pub fn plan_with_explorer<E: Explorer>(
    surface: &ObjectSurface,
    gripper: &Gripper,
    request: &PlanRequest,
    explorer: impl FnOnce(&Scene<'_>) -> E,
    cancel: &Cancel,
    on_grasp: &mut dyn FnMut(&Grasp) -> bool,
) -> Result<PlanResult, PlanError> {
    let t0 = Instant::now();
    request.validate()?;
    // When the time is up: the budget's end or the caller's deadline, whichever is first.
    // Batches are not started past it, and a batch under way stops proposing and
    // evaluating at it, so a deadline is kept to within one ISF run.
    let stop_at = [
        request
            .time_budget_s
            .and_then(|b| t0.checked_add(std::time::Duration::try_from_secs_f64(b).ok()?)),
        cancel.deadline(),
    ]
    .into_iter()
    .flatten()
    .min();
    // Prepare.
    let off_bin = request
        .bin
        .as_ref()
        .and_then(|bin| without_bin_surfaces(surface, bin));
    let scene = Scene::prepare(
        off_bin.as_ref().unwrap_or(surface),
        gripper,
        request,
        stop_at,
    )?;
    let mut explorer = explorer(&scene);
    let evaluator = Evaluator::new(&scene)?;
    let mut stats = PlanStats {
        explore_s: t0.elapsed().as_secs_f64(),
        ..PlanStats::default()
    };
    let mut grasps = GraspSet::new(gripper);
    let mut proposals = Vec::with_capacity(request.batch_size);
    // The last batch's wall time: the next is not started when, at that pace, it would end
    // past the time budget.
    let mut last_batch_s = 0.0;
    let search_start = Instant::now();
    stats.stop = loop {
        if let Some(stop) = budget_spent(request, &stats, grasps.len(), t0, last_batch_s, cancel) {
            break stop;
        }
        let batch_start = Instant::now();
        // Propose a batch.
        let t = Instant::now();
        let count = request
            .batch_size
            .min(request.max_isf_runs - stats.isf_runs);
        proposals.clear();
        explorer.propose(&scene, grasps.as_slice(), count, &mut proposals);
        proposals.truncate(count);
        stats.explore_s += t.elapsed().as_secs_f64();
        if proposals.is_empty() {
            break if scene.out_of_time() {
                PlanStop::TimeBudget
            } else {
                PlanStop::Exhausted
            };
        }
        // Evaluate in parallel; consume in proposal order (deterministic). A proposal whose
        // turn comes after the time is up, or whose run the deadline cut, counts for nothing.
        let outcomes: Vec<Option<Evaluated>> = proposals
            .par_iter()
            .map(|p| evaluator.evaluate(p))
            .collect();
        last_batch_s = batch_start.elapsed().as_secs_f64();
        // Record.
        let mut stop = None;
        for (proposal, evaluated) in proposals.iter().zip(outcomes) {
            let Some(evaluated) = evaluated else {
                stop = Some(PlanStop::TimeBudget);
                break;
            };
            stats.record(&evaluated);
            let offered = grasps.offer(&evaluated.outcome);
            let duplicate = offered == Offered::Duplicate;
            explorer.record(
                proposal,
                &Feedback {
                    outcome: &evaluated.outcome,
                    duplicate,
                    regret: Regret::of(&evaluated.outcome, duplicate),
                },
            );
            stats.duplicates += usize::from(duplicate);
            if let (Offered::New, Some(new)) = (offered, grasps.last()) {
                stats
                    .time_to_first_s
                    .get_or_insert(t0.elapsed().as_secs_f64());
                if !on_grasp(new) {
                    stop = Some(PlanStop::Cancelled);
                    break;
                }
                if grasps.len() >= request.max_grasps {
                    stop = Some(PlanStop::GraspsFound);
                    break;
                }
            }
        }
        if let Some(stop) = stop {
            break stop;
        }
    };
    stats.search_s = search_start.elapsed().as_secs_f64();
    // Rank: best score first (ties broken by the order found).
    let mut grasps = grasps.into_vec();
    grasps.sort_by(|a, b| b.score.total_cmp(&a.score));
    stats.elapsed_s = t0.elapsed().as_secs_f64();
    Ok(PlanResult { grasps, stats })
}

/// Why planning must stop before the next batch, if it must.
fn budget_spent(
    request: &PlanRequest,
    stats: &PlanStats,
    grasps: usize,
    t0: Instant,
    last_batch_s: Real,
    cancel: &Cancel,
) -> Option<PlanStop> {
    if let Some(why) = cancel.check() {
        Some(match why {
            Stopped::Cancelled => PlanStop::Cancelled,
            Stopped::DeadlineExceeded => PlanStop::TimeBudget,
        })
    } else if grasps >= request.max_grasps {
        Some(PlanStop::GraspsFound)
    } else if stats.isf_runs >= request.max_isf_runs {
        Some(PlanStop::RunBudget)
    } else if request
        .time_budget_s
        .is_some_and(|b| t0.elapsed().as_secs_f64() + last_batch_s >= b)
    {
        Some(PlanStop::TimeBudget)
    } else {
        None
    }
}

impl PlanStats {
    /// Counts one consumed run and its outcome.
    fn record(&mut self, e: &Evaluated) {
        self.isf_runs += 1;
        self.isf_iterations += e.iterations;
        self.isf_s += e.isf_s;
        self.checks_s += e.checks_s;
        match &e.outcome {
            Outcome::FitFailed => self.fit_failures += 1,
            Outcome::Collision { bin } => {
                self.collision_rejections += 1;
                self.bin_collisions += usize::from(*bin);
            }
            Outcome::Unreachable => self.reach_rejections += 1,
            Outcome::Accepted(_) => {}
        }
    }
}
