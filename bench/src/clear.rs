//! The clutter-removal protocol of the grasp-planning literature, in the sim: fill a bin,
//! scan, plan, execute the rank-1 grasp in physics ([`grasp_sim::SimCell::pick`]: contact on
//! the way to the grasp fails it, then close, lift 10 cm, hold), take out what was lifted,
//! re-scan, and repeat until the bin is empty, no grasp is found, or two picks in a row fail.
//! The parts the world holds persist from round to round: what a pick disturbed stays
//! disturbed.
//!
//! Each round plans with a fresh seed ([`round_seed`]) on a fresh scan, so that a grasp that
//! failed is not simply proposed again in the next round (a caller facing an unchanged bin
//! does the same: a new `seed` in the request gives other starts).

use std::time::Instant;

use grasp_planner::math::{Pose, Real, perturbed, random_in_ball};
use grasp_planner::{Gripper, ObjectSurface, PlanError, plan};
use grasp_sim::{LiftFailure, LiftParams, Preset, SimCell, generate_scene};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::naive::top_down_grasp;
use crate::planning::{request_for, scene_config};

/// Who chooses the grasps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Picker {
    /// The planner (the baseline explorer), rank-1 grasp.
    Planner,
    /// [`crate::naive::top_down_grasp`].
    Naive,
}

/// How a bin's clearing went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ClearEnd {
    /// No part left in the bin.
    Empty,
    /// The picker found no grasp.
    NoGrasp,
    /// Two picks in a row failed.
    TwoFailures,
    /// The round limit was reached.
    RoundLimit,
}

/// One bin cleared by one picker.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClearReport {
    /// The picker.
    pub picker: Picker,
    /// Preset of the bin.
    pub preset: String,
    /// Scene seed.
    pub seed: u64,
    /// Parts the bin started with.
    pub parts: usize,
    /// Of those, the ones no opening of the jaw fits in any direction (narrowest wider than
    /// the stroke, or widest narrower than the closed jaw): not counted in `cleared`.
    pub excluded: usize,
    /// Of the fitting parts, those that some jaw direction the request's approach cone allows
    /// fits, as the part lay when the bin was filled (see
    /// [`grasp_sim::Part::width_range_within_tilt_m`]; the cone's axis is straight down): the
    /// parts a pick from above could take if nothing were in the way.
    pub fit_within_cone: usize,
    /// Picks tried.
    pub attempts: usize,
    /// Picks that lifted a part.
    pub successes: usize,
    /// Parts that fit the jaw and were lifted out.
    pub cleared_fitting: usize,
    /// Of those, the parts counted in `fit_within_cone`.
    pub cleared_within_cone: usize,
    /// Failed picks by cause: the hand touched something on the way in.
    pub approach_collisions: usize,
    /// …the jaw closed on no part.
    pub nothing_grasped: usize,
    /// …the part slipped or turned in the grip during the lift.
    pub slipped: usize,
    /// Planning time of each round, ms (the naive picker's, too).
    pub plan_ms: Vec<f64>,
    /// How it ended.
    pub end: ClearEnd,
}

impl ClearReport {
    /// Parts that fit the jaw.
    #[must_use]
    pub fn fitting(&self) -> usize {
        self.parts - self.excluded
    }
}

/// What a clearing run does.
#[derive(Debug, Clone, PartialEq)]
pub struct ClearSettings {
    /// Grasps the planner is asked for each round (the rank-1 is executed).
    pub n: usize,
    /// Execution error: every executed grasp is moved by a uniform offset of at most this,
    /// metres…
    pub execution_noise_m: Real,
    /// …and turned by at most this, radians (uniform axis).
    pub execution_noise_rad: Real,
    /// Rounds at most, as a multiple of the parts in the bin.
    pub rounds_per_part: usize,
}

impl Default for ClearSettings {
    fn default() -> Self {
        Self {
            n: 10,
            execution_noise_m: 0.0,
            execution_noise_rad: 0.0,
            rounds_per_part: 2,
        }
    }
}

/// The planning seed of a round: the scene seed and the round number, mixed.
#[must_use]
pub fn round_seed(scene_seed: u64, round: usize) -> u64 {
    scene_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (round as u64).wrapping_add(1)
}

/// Per part of `scene`, whether `gripper`'s stroke fits it some way, and whether it fits it
/// with the jaw within `max_tilt_rad` of the horizontal as the part lies (a tool within that
/// of straight down).
fn fitting_parts(
    scene: &grasp_sim::Scene,
    gripper: &Gripper,
    max_tilt_rad: Real,
) -> (Vec<bool>, Vec<bool>) {
    let fits = |(narrowest, widest): (f64, f64)| {
        narrowest <= gripper.d_max_m() && widest >= gripper.d_min_m()
    };
    scene
        .parts
        .iter()
        .map(|p| {
            let some_way = fits(p.part.width_range_m());
            let within_cone = some_way
                && fits(
                    p.part
                        .width_range_within_tilt_m(&p.pose().rotation, max_tilt_rad),
                );
            (some_way, within_cone)
        })
        .unzip()
}

/// The tool's parking pose: 30 cm above the bin's rim at its centre, pointing down.
fn home(bin: &grasp_sim::Bin) -> Pose {
    let c = [
        f64::midpoint(bin.inner_min_m[0], bin.inner_max_m[0]),
        f64::midpoint(bin.inner_min_m[1], bin.inner_max_m[1]),
        bin.inner_max_m[2] + 0.3,
    ];
    Pose::from_parts(
        nalgebra::Translation3::new(c[0], c[1], c[2]),
        nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::x_axis(),
            std::f64::consts::PI,
        ),
    )
}

/// Clears the bin `preset`/`seed` filled from `parts` (see [`scene_config`]) with `gripper`,
/// the grasps chosen by `picker`; `progress` hears of each round.
pub fn clear_bin(
    picker: Picker,
    preset: Preset,
    seed: u64,
    parts: &[String],
    gripper: &Gripper,
    settings: &ClearSettings,
    progress: &mut dyn FnMut(&str),
) -> anyhow::Result<ClearReport> {
    let sim = generate_scene(&scene_config(preset, seed, parts))?;
    let cone = request_for(&sim.scene.bin, settings.n, seed).approach;
    // The cone's jaw directions are counted from the horizontal.
    anyhow::ensure!(
        cone.direction.z < 0.0 && cone.direction.xy().norm() < 1e-9,
        "the fitting count assumes a straight-down approach, not {:?}",
        cone.direction
    );
    let (fitting, within_cone) = fitting_parts(&sim.scene, gripper, cone.max_tilt_rad);
    let mut cell = SimCell::new(&sim.scene, gripper.clone(), &home(&sim.scene.bin));
    let mut report = ClearReport {
        picker,
        preset: crate::planning::preset_name(preset).to_owned(),
        seed,
        parts: sim.scene.parts.len(),
        excluded: fitting.iter().filter(|f| !**f).count(),
        fit_within_cone: within_cone.iter().filter(|f| **f).count(),
        attempts: 0,
        successes: 0,
        cleared_fitting: 0,
        cleared_within_cone: 0,
        approach_collisions: 0,
        nothing_grasped: 0,
        slipped: 0,
        plan_ms: Vec::new(),
        end: ClearEnd::RoundLimit,
    };
    let mut noise = ChaCha8Rng::seed_from_u64(seed ^ 0x0E22_0125);
    let lift = LiftParams::default();
    let mut failures_in_a_row = 0;
    for round in 0..settings.rounds_per_part * report.parts.max(1) {
        if cell.parts_left() == 0 {
            report.end = ClearEnd::Empty;
            break;
        }
        let (_, cloud) = cell.scan()?;
        let t = Instant::now();
        let grasp = match picker {
            Picker::Planner => {
                planner_grasp(cloud, gripper, &sim.scene.bin, settings, seed, round)?
            }
            Picker::Naive => top_down_grasp(&cloud, &sim.scene.bin, gripper)
                .map(|g| (g.base_from_tool, g.width_m, None)),
        };
        report.plan_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let Some((pose, width_m, open_width_m)) = grasp else {
            report.end = ClearEnd::NoGrasp;
            break;
        };
        let executed = perturbed(
            &pose,
            random_in_ball(&mut noise) * settings.execution_noise_m,
            random_in_ball(&mut noise) * settings.execution_noise_rad,
        );
        let params = LiftParams {
            open_width_m,
            ..lift
        };
        let outcome = cell.pick(&executed, width_m, &params)?;
        report.attempts += 1;
        progress(&format!(
            "{} seed {seed} round {}: {}",
            report.preset,
            round + 1,
            outcome
                .failure
                .as_ref()
                .map_or_else(|| "lifted".to_owned(), ToString::to_string)
        ));
        match (&outcome.failure, outcome.part) {
            (None, Some(part)) => {
                report.successes += 1;
                report.cleared_fitting += usize::from(fitting[part]);
                report.cleared_within_cone += usize::from(within_cone[part]);
                failures_in_a_row = 0;
                continue;
            }
            (Some(LiftFailure::ApproachCollision { .. }), _) => report.approach_collisions += 1,
            (Some(LiftFailure::NothingGrasped { .. }), _) => report.nothing_grasped += 1,
            _ => report.slipped += 1,
        }
        failures_in_a_row += 1;
        if failures_in_a_row >= 2 {
            report.end = ClearEnd::TwoFailures;
            break;
        }
    }
    if cell.parts_left() == 0 {
        report.end = ClearEnd::Empty;
    }
    Ok(report)
}

/// The planner's rank-1 grasp on `cloud`: pose, width and the opening it plans. The request
/// declares the execution error the picks will have, as a cell would.
fn planner_grasp(
    cloud: grasp_planner::PointCloud,
    gripper: &Gripper,
    bin: &grasp_sim::Bin,
    settings: &ClearSettings,
    seed: u64,
    round: usize,
) -> anyhow::Result<Option<(Pose, Real, Option<Real>)>> {
    if cloud.is_empty() {
        return Ok(None);
    }
    let surface = ObjectSurface::new(cloud)?;
    let request = grasp_planner::PlanRequest {
        execution_error: grasp_planner::collision::ExecutionError {
            position_m: settings.execution_noise_m,
            angle_rad: settings.execution_noise_rad,
        },
        ..request_for(bin, settings.n, round_seed(seed, round))
    };
    match plan(&surface, gripper, &request) {
        Ok(result) => Ok(result
            .grasps
            .first()
            .map(|g| (g.scene_from_tool, g.width_m, Some(g.open_width_m)))),
        Err(PlanError::EmptyRegion) => Ok(None),
        Err(e) => Err(e.into()),
    }
}
