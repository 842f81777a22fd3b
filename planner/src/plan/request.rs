//! What to plan: [`PlanRequest`], its defaults, and the one validation of its values.
//!
//! The wire layer (`grasp-proto`) checks structure only (presence, enums, units, field paths)
//! and maps the wire's "0 means the default" onto these fields; every rule on a value lives
//! in [`PlanRequest::validate`], and each error names the field as the wire spells it.

use crate::cloud::Aabb;
use crate::collision::{BinSpec, ExecutionError};
use crate::isf::IsfParams;
use crate::math::{Real, Vector3, unit_vector};
use crate::reach::RobotModel;

use super::PlanError;

/// Which explorer chooses where ISF starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// The learned explorer when the caller holds a model for the gripper, the baseline
    /// otherwise (the planner alone holds no model, so [`super::plan`] runs the baseline).
    #[default]
    Auto,
    /// k-means clusters and the bandit (the paper's baseline-ISF), [`super::Bandit`].
    Baseline,
    /// The learned region proposer (RCNN-ISF). The planner has none of its own: a caller
    /// that holds a model passes its explorer to [`super::plan_with_explorer`].
    Learned,
}

/// Allowed approach directions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApproachConstraint {
    /// Preferred approach direction, scene frame (unit): `(0, 0, −1)` is straight down.
    pub direction: Vector3,
    /// Largest angle between the tool's approach axis and `direction`, radians, in `(0, π]`.
    pub max_tilt_rad: Real,
}

impl Default for ApproachConstraint {
    fn default() -> Self {
        Self {
            direction: -Vector3::z(),
            max_tilt_rad: 45f64.to_radians(),
        }
    }
}

/// The planner's default ISF iteration cap `I0` (see [`PlanRequest::isf`]).
pub const PLAN_MAX_ISF_ITERATIONS: usize = 20;

/// The default [`PlanRequest::batch_size`]: the batch two threads ran before the batch was a
/// request field, so that figures measured then still hold.
pub const DEFAULT_BATCH_SIZE: usize = 4;

/// The largest [`PlanRequest::batch_size`]: starts proposed at once are proposed blind to each
/// other's outcomes, and a batch beyond this many wastes more runs than parallelism repays.
pub const MAX_BATCH_SIZE: usize = 256;

/// The default [`PlanRequest::clearance_m`], metres.
pub const DEFAULT_CLEARANCE_M: Real = 0.002;
/// The largest [`PlanRequest::clearance_m`], metres.
pub const MAX_CLEARANCE_M: Real = 0.05;
/// The largest position error of [`PlanRequest::execution_error`], metres.
pub const MAX_EXECUTION_POSITION_ERROR_M: Real = 0.05;
/// The largest angle error of [`PlanRequest::execution_error`], radians (20°).
pub const MAX_EXECUTION_ANGLE_ERROR_RAD: Real = 0.35;

/// What to plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRequest {
    /// Region of interest, scene frame; `None` = the whole cloud.
    pub region: Option<Aabb>,
    /// Grasps wanted (N ≥ 1); planning stops once this many distinct grasps are found.
    pub max_grasps: usize,
    /// Time budget, seconds; `None` = none. A batch is not started when, at the last batch's
    /// pace, it would end past the budget.
    pub time_budget_s: Option<Real>,
    /// Run budget: at most this many ISF runs.
    pub max_isf_runs: usize,
    /// ISF runs proposed and evaluated together (in parallel); the explorer learns from a
    /// batch's outcomes before it proposes the next. A request field, not the thread count,
    /// so that the same request gives the same grasps on any machine.
    pub batch_size: usize,
    /// Seed of every random choice. The same request with the same seed gives the same
    /// grasps, so a caller re-planning an unchanged scene after a failed pick changes it, or
    /// the failed grasp comes first again.
    pub seed: u64,
    /// Allowed approach directions.
    pub approach: ApproachConstraint,
    /// The bin, if declared: its walls and floor are obstacles.
    pub bin: Option<BinSpec>,
    /// The TCP must lie inside this box, if given.
    pub workspace: Option<Aabb>,
    /// The robot that must reach the grasp and pre-grasp, if given.
    pub robot: Option<RobotModel>,
    /// Which explorer proposes the ISF starts.
    pub mode: Mode,
    /// `K`, the number of k-means clusters of the baseline explorer.
    pub clusters: usize,
    /// Distance of the pre-grasp pose back along the approach axis, metres.
    pub pregrasp_offset_m: Real,
    /// Clearance every collision body keeps from the cloud during the approach and from the
    /// declared bin throughout, metres, at most [`MAX_CLEARANCE_M`]: calibration, the fingertips'
    /// edges and the part's unseen underside are not known to the millimetre.
    pub clearance_m: Real,
    /// The robot's expected execution error: the approach is checked to stay clear under any
    /// pose error within it, each at most [`MAX_EXECUTION_POSITION_ERROR_M`] and
    /// [`MAX_EXECUTION_ANGLE_ERROR_RAD`].
    pub execution_error: ExecutionError,
    /// ISF settings. The default is the paper's but for the iteration cap `I0`, 20 instead of
    /// 200 (so 20, 10, 5 and 2 iterations on the four levels): in a bin most runs start off any
    /// graspable surface, and those that have not converged by then rarely become grasps, while
    /// the cap bounds what each run costs. On the sim's pin bins, `I0` = 60, 30 and 20 gave the
    /// same grasp counts and lift success, with ISF time falling by 28 % and 42 % (BENCHMARK.md).
    pub isf: IsfParams,
}

impl Default for PlanRequest {
    fn default() -> Self {
        Self {
            region: None,
            max_grasps: 10,
            time_budget_s: None,
            max_isf_runs: 300,
            batch_size: DEFAULT_BATCH_SIZE,
            seed: 0,
            approach: ApproachConstraint::default(),
            bin: None,
            workspace: None,
            robot: None,
            mode: Mode::Auto,
            clusters: 6,
            pregrasp_offset_m: 0.05,
            clearance_m: DEFAULT_CLEARANCE_M,
            execution_error: ExecutionError::default(),
            isf: IsfParams {
                max_iterations: PLAN_MAX_ISF_ITERATIONS,
                ..IsfParams::default()
            },
        }
    }
}

impl PlanRequest {
    /// Checks every value rule of a request. The ISF settings are checked by ISF itself.
    pub fn validate(&self) -> Result<(), PlanError> {
        let bad =
            |field: &'static str, why: String| Err(PlanError::InvalidParameter { field, why });
        if self.max_grasps == 0 {
            return bad("max_grasps", "must be at least 1".into());
        }
        if self.max_isf_runs == 0 {
            return bad("max_isf_runs", "must be at least 1".into());
        }
        if !(1..=MAX_BATCH_SIZE).contains(&self.batch_size) {
            return bad(
                "batch_size",
                format!("{} is not in [1, {MAX_BATCH_SIZE}]", self.batch_size),
            );
        }
        if self.clusters == 0 {
            return bad("clusters", "must be at least 1".into());
        }
        if let Some(b) = self.time_budget_s
            && !(b.is_finite() && b > 0.0)
        {
            return bad(
                "time_budget_s",
                format!("{b} is not a positive number of seconds"),
            );
        }
        if !(self.pregrasp_offset_m.is_finite() && self.pregrasp_offset_m >= 0.0) {
            return bad(
                "pregrasp_offset_m",
                format!(
                    "{} is not a non-negative number of metres",
                    self.pregrasp_offset_m
                ),
            );
        }
        for (field, v, max, unit) in [
            ("clearance_m", self.clearance_m, MAX_CLEARANCE_M, "metres"),
            (
                "execution_error.position_m",
                self.execution_error.position_m,
                MAX_EXECUTION_POSITION_ERROR_M,
                "metres",
            ),
            (
                "execution_error.angle_rad",
                self.execution_error.angle_rad,
                MAX_EXECUTION_ANGLE_ERROR_RAD,
                "radians",
            ),
        ] {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return bad(field, format!("{v} is not in [0, {max}] {unit}"));
            }
        }
        if let Err(length) = unit_vector(&self.approach.direction) {
            return bad(
                "approach.direction",
                format!("must be a unit vector (its length is {length})"),
            );
        }
        let tilt = self.approach.max_tilt_rad;
        if !(tilt.is_finite() && tilt > 0.0 && tilt <= std::f64::consts::PI) {
            return bad(
                "approach.max_tilt_rad",
                format!("{tilt} is not in (0, pi] (0 would allow no fitted grasp at all)"),
            );
        }
        if let Some(region) = &self.region
            && !region.is_valid()
        {
            return bad("region", "min_m must be below max_m on every axis".into());
        }
        if let Some(ws) = &self.workspace {
            if !ws.is_valid() {
                return bad(
                    "workspace",
                    "min_m must be below max_m on every axis".into(),
                );
            }
            if let Some(region) = &self.region
                && (0..3).any(|k| region.max[k] < ws.min[k] || region.min[k] > ws.max[k])
            {
                return bad(
                    "workspace",
                    "lies entirely outside the region of interest (region)".into(),
                );
            }
        }
        if let Some(bin) = &self.bin {
            bin.validate()
                .map_err(|why| PlanError::InvalidParameter { field: "bin", why })?;
            // Approaching from below the floor can never be collision-free.
            if self.approach.direction.z > tilt.cos() {
                return bad(
                    "approach",
                    "every allowed approach direction points up, through the bin floor".into(),
                );
            }
        }
        Ok(())
    }
}
