//! Grasp planning: baseline-ISF with guided sampling (Fan et al., Sec. III-A), collision and
//! reachability checks, and a ranking that predicts lift success, not only surface fit.
//!
//! [`plan`] is a pure function of its inputs: no I/O, no global state, randomness from the
//! request's seed. It reads the monotonic clock only to honour the time budget and to report
//! stage times; with the run budget binding, the same seed gives the same grasps.
//!
//! **Guided sampling.** The region of interest is split into `K` clusters by k-means; each
//! cluster is an arm of a bandit. A run at arm `k` starts ISF at the cluster's medoid (first
//! pull) or at a random member point (later pulls; up to four draws for one not over a grasp
//! already found), with the TCP half the reference width
//! below that surface point along the approach, the approach tilted at random within half the
//! allowed cone, and the jaw across the local part (see `start_pose`). ISF runs with a prior
//! pulling the approach toward the preferred direction (weight 0.02 m: a pin's roll about its
//! own axis is otherwise free, and with only its top in view a fit rolls toward it). A
//! colliding fit is backed off along its approach up to 4 mm. Each run's regret is
//!
//! `regret = 1.0` (fit failed) `| 0.8` (collision) `| 0.7` (a duplicate of a grasp already
//! found) `| 0.6` (unreachable) `| 0.5·(1 − score)` (a new grasp, `score` below),
//!
//! and the next arm minimises the lower confidence bound
//! `mean_regret_k − c·√(2·ln(n + 1) / n_k)` (`c` = 0.3, unvisited arms first): arms with low
//! regret are pulled more, a high-regret arm's weight falls, and the bound keeps exploring.
//!
//! **Score** (each part in `[0, 1]`, higher is better):
//! `0.20·fit + 0.20·coverage + 0.10·antipodality + 0.35·centring + 0.15·clearance`, where
//! `fit = exp(−rms / 1 mm)` (point-to-plane RMS of the contact pairs), `coverage` = the smaller
//! finger's contact coverage, `antipodality = (1 − n₁·n₂)/2` of the two patches' mean normals,
//! `centring = exp(−(d / 12 mm)²)` with `d` the distance, across the approach axis, from the
//! TCP to the centroid of the local part segment (points connected to the contacts over a
//! smooth surface, within 50 mm), and `clearance = min(1, c / 10 mm)` with `c` the distance
//! from the open gripper's bodies to the nearest point outside that segment. Near-identical
//! grasps (TCPs within 5 mm and orientations within 20°, a parallel jaw's 180° roll counting as
//! the same) are suppressed, keeping the better unless that would bring it within 5 mm / 20° of
//! another kept grasp. The weights follow how well each part predicted the sim's
//! lift outcomes (centring and coverage most, antipodality least).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::cloud::Aabb;
use crate::collision::{BinSpec, GripperGeometry, Hit, Obstacles, Pick};
use crate::gripper::Gripper;
use crate::isf::{
    ApproachPrior, IsfParams, IsfResult, IsfStart, ObjectSurface, evaluate_grasp, isf,
};
use crate::kmeans::kmeans;
use crate::math::{Point3, Pose, Real, Rotation, Vector3, pose_from_axes};
use crate::reach::{RobotModel, approach_within};

/// Which explorer chooses where ISF starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// k-means clusters and the bandit (the paper's baseline-ISF).
    #[default]
    Baseline,
    /// The learned region proposer (RCNN-ISF).
    Learned,
}

/// Allowed approach directions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApproachConstraint {
    /// Preferred approach direction, scene frame (unit): `(0, 0, −1)` is straight down.
    pub direction: Vector3,
    /// Largest angle between the tool's approach axis and `direction`, radians.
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

/// What to plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRequest {
    /// Region of interest, scene frame; `None` = the whole cloud.
    pub region: Option<Aabb>,
    /// Grasps wanted (N ≥ 1); planning stops once this many distinct grasps are found.
    pub max_grasps: usize,
    /// Time budget, seconds; `None` = none.
    pub time_budget_s: Option<Real>,
    /// Run budget: at most this many ISF runs.
    pub max_isf_runs: usize,
    /// Seed of every random choice.
    pub seed: u64,
    /// Allowed approach directions.
    pub approach: ApproachConstraint,
    /// The bin, if declared: its walls and floor are obstacles.
    pub bin: Option<BinSpec>,
    /// The TCP must lie inside this box, if given.
    pub workspace: Option<Aabb>,
    /// The robot that must reach the grasp and pre-grasp, if given.
    pub robot: Option<RobotModel>,
    /// The explorer.
    pub mode: Mode,
    /// `K`, the number of k-means clusters.
    pub clusters: usize,
    /// Distance of the pre-grasp pose back along the approach axis, metres.
    pub pregrasp_offset_m: Real,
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
            seed: 0,
            approach: ApproachConstraint::default(),
            bin: None,
            workspace: None,
            robot: None,
            mode: Mode::Baseline,
            clusters: 6,
            pregrasp_offset_m: 0.05,
            isf: IsfParams {
                max_iterations: PLAN_MAX_ISF_ITERATIONS,
                ..IsfParams::default()
            },
        }
    }
}

/// The parts of a grasp's score, each in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScoreParts {
    /// Surface fit, `exp(−rms / 1 mm)`.
    pub fit: Real,
    /// The smaller finger's contact coverage.
    pub coverage: Real,
    /// How directly the two contact patches oppose.
    pub antipodality: Real,
    /// How close the TCP is to the local part's centroid, across the approach.
    pub centring: Real,
    /// Free space around the open gripper.
    pub clearance: Real,
}

impl ScoreParts {
    /// The weighted score.
    #[must_use]
    pub fn total(&self) -> Real {
        0.20 * self.fit
            + 0.20 * self.coverage
            + 0.10 * self.antipodality
            + 0.35 * self.centring
            + 0.15 * self.clearance
    }
}

/// One planned grasp.
#[derive(Debug, Clone, PartialEq)]
pub struct Grasp {
    /// Tool pose at the grasp.
    pub scene_from_tool: Pose,
    /// Tool pose before the final approach (back along the approach axis).
    pub pregrasp: Pose,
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
    /// The cluster (bandit arm) the run started from.
    pub cluster: usize,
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
}

/// What planning did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanStats {
    /// ISF runs made.
    pub isf_runs: usize,
    /// ISF iterations over all runs and levels.
    pub isf_iterations: usize,
    /// Runs whose fit failed (no grasp, poor fit, part wider than the jaw).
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
    /// Seconds spent clustering.
    pub clustering_s: Real,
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
    #[error("the region of interest contains no points of the cloud")]
    EmptyRegion,
    /// `max_grasps` is zero.
    #[error("max_grasps must be at least 1")]
    NoGraspsRequested,
    /// A setting is out of range.
    #[error("{name} = {value} is invalid: {why}")]
    InvalidParameter {
        /// Field name.
        name: &'static str,
        /// The value given.
        value: Real,
        /// The valid range.
        why: &'static str,
    },
    /// Settings that cannot hold together.
    #[error("contradictory request: {0}")]
    Contradiction(String),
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
    plan_streaming(surface, gripper, request, &mut |_| true)
}

/// Plans grasps, calling `on_grasp` for each distinct grasp as it is accepted (anytime use);
/// `on_grasp` returning false stops planning (the caller went away).
pub fn plan_streaming(
    surface: &ObjectSurface,
    gripper: &Gripper,
    request: &PlanRequest,
    on_grasp: &mut dyn FnMut(&Grasp) -> bool,
) -> Result<PlanResult, PlanError> {
    let t0 = Instant::now();
    validate(request)?;
    let cloud = surface.cloud();
    let points = cloud.points();

    // The declared bin's own surfaces: nothing to grasp there, and checked exactly as boxes
    // rather than as noisy points.
    let on_bin: Vec<bool> = match &request.bin {
        Some(b) => points.iter().map(|p| near_bin_surface(b, p)).collect(),
        None => vec![false; points.len()],
    };
    // Region of interest.
    let region: Vec<usize> = (0..points.len())
        .filter(|&i| {
            !on_bin[i]
                && request
                    .region
                    .as_ref()
                    .is_none_or(|r| r.contains(&points[i]))
        })
        .collect();
    if region.is_empty() {
        return Err(PlanError::EmptyRegion);
    }

    // Baseline initialisation: k-means over (a thinned copy of) the region.
    let mut rng = ChaCha8Rng::seed_from_u64(request.seed);
    let stride = region.len().div_ceil(4000).max(1);
    let thinned: Vec<usize> = region.iter().copied().step_by(stride).collect();
    let thinned_points: Vec<nalgebra::Point3<f32>> = thinned.iter().map(|&i| points[i]).collect();
    let clusters = kmeans(&thinned_points, request.clusters, 30, &mut rng);
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); clusters.centres.len()];
    for (k, &label) in clusters.labels.iter().enumerate() {
        members[label].push(thinned[k]);
    }
    let medoids: Vec<usize> = clusters
        .centres
        .iter()
        .zip(&members)
        .map(|(c, m)| {
            *m.iter()
                .min_by(|&&a, &&b| dist2(&points[a], c).total_cmp(&dist2(&points[b], c)))
                .unwrap_or(&thinned[0])
        })
        .collect();
    let clustering_s = t0.elapsed().as_secs_f64();

    let geometry = GripperGeometry::new(gripper);
    // A part symmetric about an axis (a pin) leaves the roll about it to the fit's whim: pull
    // the approach toward the preferred direction unless the caller set a prior of their own.
    let mut isf_params = request.isf.clone();
    if isf_params.approach_prior.is_none() {
        isf_params.approach_prior = Some(ApproachPrior {
            direction: request.approach.direction,
            weight_m: APPROACH_PRIOR_WEIGHT_M,
        });
    }
    let context = Context {
        surface,
        gripper,
        request,
        geometry: &geometry,
        on_bin: &on_bin,
        isf: &isf_params,
    };
    let mut arms = vec![Arm::default(); medoids.len()];
    let mut accepted: Vec<Grasp> = Vec::new();
    let mut stats = PlanStats {
        clustering_s,
        ..PlanStats::default()
    };
    let batch = 2 * rayon::current_num_threads().max(1);
    let approach_axis = gripper.approach_axis();
    let search_start = Instant::now();

    'search: loop {
        if accepted.len() >= request.max_grasps {
            stats.stop = PlanStop::GraspsFound;
            break;
        }
        if stats.isf_runs >= request.max_isf_runs {
            stats.stop = PlanStop::RunBudget;
            break;
        }
        if request
            .time_budget_s
            .is_some_and(|b| t0.elapsed().as_secs_f64() >= b)
        {
            stats.stop = PlanStop::TimeBudget;
            break;
        }
        // Guided sampling: choose the arms of this batch (virtual pulls keep a batch spread).
        let count = batch.min(request.max_isf_runs - stats.isf_runs);
        let mut starts = Vec::with_capacity(count);
        let mut virtual_pulls = vec![0usize; arms.len()];
        for _ in 0..count {
            let k = choose_arm(&arms, &virtual_pulls);
            let anchor = if arms[k].pulls + virtual_pulls[k] == 0 {
                medoids[k]
            } else {
                fresh_anchor(&members[k], points, &accepted, &approach_axis, &mut rng)
            };
            virtual_pulls[k] += 1;
            let axis = local_major_axis(surface, &on_bin, &points[anchor]);
            starts.push((
                k,
                start_pose(gripper, request, &points[anchor], axis, &mut rng),
            ));
        }
        // ISF and the checks, in parallel; results are consumed in order (deterministic).
        let outcomes: Vec<(usize, Evaluated)> = starts
            .par_iter()
            .map(|(k, start)| (*k, context.evaluate(start, *k)))
            .collect();
        for (
            k,
            Evaluated {
                outcome,
                iterations,
                isf_s,
                checks_s,
            },
        ) in outcomes
        {
            stats.isf_runs += 1;
            stats.isf_iterations += iterations;
            stats.isf_s += isf_s;
            stats.checks_s += checks_s;
            let duplicate_of = match &outcome {
                Outcome::Accepted(g) => accepted.iter().position(|a| same_grasp(a, g)),
                _ => None,
            };
            let regret = match &outcome {
                Outcome::FitFailed => {
                    stats.fit_failures += 1;
                    1.0
                }
                Outcome::Collision(hit) => {
                    stats.collision_rejections += 1;
                    stats.bin_collisions += usize::from(matches!(hit, Hit::Bin));
                    0.8
                }
                Outcome::Unreachable => {
                    stats.reach_rejections += 1;
                    0.6
                }
                Outcome::Accepted(_) if duplicate_of.is_some() => DUPLICATE_REGRET,
                Outcome::Accepted(g) => 0.5 * (1.0 - g.score),
            };
            arms[k].pulls += 1;
            arms[k].regret_sum += regret;
            if let Outcome::Accepted(grasp) = outcome {
                if let Some(i) = duplicate_of {
                    stats.duplicates += 1;
                    // Keep the better of the two, unless the better one would come too close
                    // to another grasp kept (the set stays pairwise distinct).
                    let clashes = accepted
                        .iter()
                        .enumerate()
                        .any(|(j, a)| j != i && same_grasp(a, &grasp));
                    if grasp.score > accepted[i].score && !clashes {
                        accepted[i] = *grasp;
                    }
                } else {
                    stats
                        .time_to_first_s
                        .get_or_insert(t0.elapsed().as_secs_f64());
                    let keep_going = on_grasp(&grasp);
                    accepted.push(*grasp);
                    if !keep_going {
                        stats.stop = PlanStop::Cancelled;
                        break 'search;
                    }
                }
            }
        }
    }
    stats.search_s = search_start.elapsed().as_secs_f64();

    // Ranking: best score first (ties broken by the order found).
    accepted.sort_by(|a, b| b.score.total_cmp(&a.score));
    accepted.truncate(request.max_grasps);
    stats.elapsed_s = t0.elapsed().as_secs_f64();
    Ok(PlanResult {
        grasps: accepted,
        stats,
    })
}

fn validate(r: &PlanRequest) -> Result<(), PlanError> {
    let bad = |name, value: Real, why| Err(PlanError::InvalidParameter { name, value, why });
    if r.max_grasps == 0 {
        return Err(PlanError::NoGraspsRequested);
    }
    if r.mode == Mode::Learned {
        return Err(PlanError::LearnedUnavailable);
    }
    if r.max_isf_runs == 0 {
        return bad("max_isf_runs", 0.0, "must be at least 1");
    }
    if r.clusters == 0 {
        return bad("clusters", 0.0, "must be at least 1");
    }
    if let Some(b) = r.time_budget_s
        && !(b.is_finite() && b > 0.0)
    {
        return bad("time_budget_s", b, "must be a positive number of seconds");
    }
    if !(r.pregrasp_offset_m.is_finite() && r.pregrasp_offset_m >= 0.0) {
        return bad(
            "pregrasp_offset_m",
            r.pregrasp_offset_m,
            "must be zero or positive",
        );
    }
    let n = r.approach.direction.norm();
    if !(n.is_finite() && (n - 1.0).abs() < 1e-6) {
        return bad("approach.direction", n, "must be a unit vector");
    }
    if !(r.approach.max_tilt_rad.is_finite()
        && (0.0..=std::f64::consts::PI).contains(&r.approach.max_tilt_rad))
    {
        return bad(
            "approach.max_tilt_rad",
            r.approach.max_tilt_rad,
            "must be between 0 and pi",
        );
    }
    if let Some(region) = &r.region
        && !region.is_valid()
    {
        return Err(PlanError::Contradiction(
            "region: min must be below max on every axis".into(),
        ));
    }
    if let Some(ws) = &r.workspace {
        if !ws.is_valid() {
            return Err(PlanError::Contradiction(
                "workspace: min must be below max on every axis".into(),
            ));
        }
        if let Some(region) = &r.region
            && (0..3).any(|k| region.max[k] < ws.min[k] || region.min[k] > ws.max[k])
        {
            return Err(PlanError::Contradiction(
                "the region of interest lies entirely outside the workspace".into(),
            ));
        }
    }
    if let Some(bin) = &r.bin {
        if !bin.is_valid() {
            return Err(PlanError::Contradiction(
                "bin: inner_min_m must be below inner_max_m and the wall thickness positive".into(),
            ));
        }
        // Approaching from below the floor can never be collision-free.
        if r.approach.direction.z > (r.approach.max_tilt_rad).cos() {
            return Err(PlanError::Contradiction(
                "every allowed approach direction points up, through the bin floor".into(),
            ));
        }
    }
    Ok(())
}

/// Points within 4 mm of the declared bin's floor or walls (inside the bin).
fn near_bin_surface(bin: &BinSpec, p: &nalgebra::Point3<f32>) -> bool {
    const MARGIN_M: Real = 0.004;
    let (x, y, z) = (Real::from(p.x), Real::from(p.y), Real::from(p.z));
    z < bin.inner_min_m[2] + MARGIN_M
        || x < bin.inner_min_m[0] + MARGIN_M
        || x > bin.inner_max_m[0] - MARGIN_M
        || y < bin.inner_min_m[1] + MARGIN_M
        || y > bin.inner_max_m[1] - MARGIN_M
}

fn dist2(p: &nalgebra::Point3<f32>, c: &Point3) -> Real {
    (p.cast::<f64>() - c).norm_squared()
}

#[derive(Debug, Clone, Copy, Default)]
struct Arm {
    pulls: usize,
    regret_sum: Real,
}

/// The arm with the lowest lower confidence bound on its mean regret; unvisited arms first.
fn choose_arm(arms: &[Arm], virtual_pulls: &[usize]) -> usize {
    const EXPLORATION: Real = 0.3;
    let total: usize =
        arms.iter().map(|a| a.pulls).sum::<usize>() + virtual_pulls.iter().sum::<usize>();
    let mut best = (0, Real::INFINITY);
    for (k, a) in arms.iter().enumerate() {
        let n = a.pulls + virtual_pulls[k];
        let bound = if n == 0 {
            Real::NEG_INFINITY
        } else {
            // Virtual pulls count as average outcomes of the arm (or neutral 0.5 if unvisited).
            let mean = if a.pulls == 0 {
                0.5
            } else {
                a.regret_sum / a.pulls as Real
            };
            mean - EXPLORATION * (2.0 * ((total + 1) as Real).ln() / n as Real).sqrt()
        };
        if bound < best.1 {
            best = (k, bound);
        }
    }
    best.0
}

/// A random member point of a cluster, preferring one that is not over a grasp already found:
/// up to [`ANCHOR_TRIES`] draws, keeping the first more than the suppression distance from
/// every accepted TCP across that grasp's approach axis (a start there would most likely
/// converge onto the same grasp again).
fn fresh_anchor(
    members: &[usize],
    points: &[nalgebra::Point3<f32>],
    accepted: &[Grasp],
    approach_axis: &Vector3,
    rng: &mut ChaCha8Rng,
) -> usize {
    let mut pick = members[rng.random_range(0..members.len())];
    for _ in 1..ANCHOR_TRIES {
        let p = points[pick].cast::<Real>();
        let covered = accepted.iter().any(|g| {
            let a = g.scene_from_tool.rotation * approach_axis;
            let d = p - Point3::from(g.scene_from_tool.translation.vector);
            (d - a * d.dot(&a)).norm() < SAME_GRASP_DISTANCE_M
        });
        if !covered {
            break;
        }
        pick = members[rng.random_range(0..members.len())];
    }
    pick
}

/// Draws of [`fresh_anchor`] before it settles for a point over a known grasp.
const ANCHOR_TRIES: usize = 4;

/// An ISF start at `anchor`: the approach tilted at random within half the cone; the jaw
/// across the local part (perpendicular to the main axis of the points within 15 mm, with
/// ±10° of jitter) on three starts in four, at a random roll otherwise; the TCP half the
/// reference width below the surface point; the jaw open. (The paper samples the orientation
/// at random; aligning the jaw with the local geometry saves most of the runs that would
/// close the jaw along an elongated part.)
fn start_pose(
    gripper: &Gripper,
    request: &PlanRequest,
    anchor: &nalgebra::Point3<f32>,
    local_axis: Option<Vector3>,
    rng: &mut impl Rng,
) -> IsfStart {
    let dir = request.approach.direction;
    let tilt = rng.random_range(0.0..=0.5 * request.approach.max_tilt_rad);
    let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
    let ortho = any_perpendicular(&dir);
    let tilt_axis = Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(dir), azimuth) * ortho;
    let approach = Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(tilt_axis), tilt) * dir;
    let guided = rng.random_bool(0.75);
    let jitter = rng.random_range(-10f64.to_radians()..=10f64.to_radians());
    let roll = rng.random_range(0.0..std::f64::consts::PI);
    let across = local_axis
        .filter(|_| guided)
        .and_then(|axis| approach.cross(&axis).try_normalize(1e-6))
        .map(|jaw| {
            Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(approach), jitter) * jaw
        });
    let jaw = across.unwrap_or_else(|| {
        Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(approach), roll)
            * any_perpendicular(&approach)
    });
    let tcp = anchor.cast::<f64>() + approach * (0.5 * gripper.d0_m());
    // Aligning the tool's own approach and jaw axes with these directions.
    let frame = pose_from_axes(tcp, approach, jaw)
        .unwrap_or_else(|| Pose::translation(tcp.x, tcp.y, tcp.z));
    let tool_axes = pose_from_axes(
        Point3::origin(),
        gripper.approach_axis(),
        gripper.jaw_axis(),
    )
    .unwrap_or_else(Pose::identity);
    IsfStart {
        scene_from_tool: frame * tool_axes.inverse(),
        width_m: gripper.d_max_m(),
    }
}

/// The main axis (largest spread) of the non-bin points within 15 mm of `anchor`.
fn local_major_axis(
    surface: &ObjectSurface,
    on_bin: &[bool],
    anchor: &nalgebra::Point3<f32>,
) -> Option<Vector3> {
    let points = surface.cloud().points();
    let near: Vec<Vector3> = surface
        .index()
        .within(anchor, 0.015)
        .into_iter()
        .filter(|&i| !on_bin[i])
        .map(|i| points[i].coords.cast::<f64>())
        .collect();
    if near.len() < 10 {
        return None;
    }
    let mean = near.iter().sum::<Vector3>() / near.len() as Real;
    let cov = near
        .iter()
        .fold(nalgebra::Matrix3::<Real>::zeros(), |acc, p| {
            acc + (p - mean) * (p - mean).transpose()
        });
    let eig = nalgebra::SymmetricEigen::new(cov);
    let imax = eig.eigenvalues.imax();
    Some(eig.eigenvectors.column(imax).into_owned())
}

fn any_perpendicular(v: &Vector3) -> Vector3 {
    let other = if v.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    v.cross(&other).normalize()
}

/// TCPs closer than this (and orientations within [`SAME_GRASP_ANGLE_RAD`]) are one grasp.
const SAME_GRASP_DISTANCE_M: Real = 0.005;
/// See [`SAME_GRASP_DISTANCE_M`].
const SAME_GRASP_ANGLE_RAD: Real = 20.0 * std::f64::consts::PI / 180.0;

/// Two grasps are the same when their TCPs are within 5 mm and their orientations within
/// 20°, a parallel jaw's half-turn about the approach axis included.
fn same_grasp(a: &Grasp, b: &Grasp) -> bool {
    if (a.scene_from_tool.translation.vector - b.scene_from_tool.translation.vector).norm()
        > SAME_GRASP_DISTANCE_M
    {
        return false;
    }
    let (ra, rb) = (a.scene_from_tool.rotation, b.scene_from_tool.rotation);
    let flipped = rb * Rotation::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
    ra.angle_to(&rb) < SAME_GRASP_ANGLE_RAD || ra.angle_to(&flipped) < SAME_GRASP_ANGLE_RAD
}

enum Outcome {
    FitFailed,
    Collision(Hit),
    Unreachable,
    Accepted(Box<Grasp>),
}

/// One run's outcome, its ISF iterations and where its time went.
struct Evaluated {
    outcome: Outcome,
    iterations: usize,
    isf_s: Real,
    checks_s: Real,
}

struct Context<'a> {
    surface: &'a ObjectSurface,
    gripper: &'a Gripper,
    request: &'a PlanRequest,
    geometry: &'a GripperGeometry,
    /// Per cloud point, whether it lies on the declared bin's surfaces.
    on_bin: &'a [bool],
    /// The ISF settings, with the approach prior filled in.
    isf: &'a IsfParams,
}

/// The planner's default ISF iteration cap `I0` (see `PlanRequest::isf`).
pub const PLAN_MAX_ISF_ITERATIONS: usize = 20;

/// Quality gates of a fit before it is checked further.
const MAX_RMS_M: Real = 0.0015;
/// Regret of an accepted fit that duplicates a grasp already found: it adds nothing, so an arm
/// that keeps finding the same grasp yields to the others.
const DUPLICATE_REGRET: Real = 0.7;
const MIN_COVERAGE: Real = 0.05;
/// How far each finger opens beyond contact for the approach, metres.
const OPEN_MARGIN_M: Real = 0.005;
/// Cloud points tolerated inside a body (sensor noise at the contacts).
const MAX_POINTS_IN_COLLISION: usize = 3;
/// Weight of the default approach prior, metres per unit of axis error.
const APPROACH_PRIOR_WEIGHT_M: Real = 0.02;
/// Clearance kept from the declared bin, metres.
const BIN_MARGIN_M: Real = 0.001;
/// Back-off along the approach for a colliding fit: step and number of steps.
const BACKOFF_STEP_M: Real = 0.001;
const MAX_BACKOFF_STEPS: usize = 4;

impl Context<'_> {
    /// One ISF run and the checks of its result.
    fn evaluate(&self, start: &IsfStart, cluster: usize) -> Evaluated {
        let t = Instant::now();
        let Ok(fit) = isf(self.surface, self.gripper, start, self.isf) else {
            return Evaluated {
                outcome: Outcome::FitFailed,
                iterations: 0,
                isf_s: t.elapsed().as_secs_f64(),
                checks_s: 0.0,
            };
        };
        let isf_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let outcome = self.check(&fit, cluster);
        Evaluated {
            outcome,
            iterations: fit.iterations_per_level.iter().sum(),
            isf_s,
            checks_s: t.elapsed().as_secs_f64(),
        }
    }

    /// Whether a fit fails the quality gates.
    fn poor_fit(&self, fit: &IsfResult, max_rms_m: Real) -> bool {
        let min_cov = fit.coverage.iter().copied().fold(Real::INFINITY, Real::min);
        // A contact width at the jaw's limit: the part is wider than the jaw opens.
        !fit.stop.is_usable()
            || fit.rms_distance_m > max_rms_m
            || min_cov < MIN_COVERAGE
            || fit.contact_width_m >= self.gripper.d_max_m() - 1e-6
    }

    fn check(&self, fit: &IsfResult, cluster: usize) -> Outcome {
        let (g, r) = (self.gripper, self.request);
        if self.poor_fit(fit, MAX_RMS_M) {
            return Outcome::FitFailed;
        }
        // Collision along the whole pick. A part seen only from above lets the fit slide down
        // its flanks into the floor or a neighbour: back off along the approach, 1 mm at a
        // time, and keep the first collision-free pose that still fits.
        let cloud = self.surface.cloud().points();
        let index = self.surface.index();
        let obstacles = Obstacles {
            cloud,
            index,
            ignore: Some(self.on_bin),
            bin: r.bin.as_ref(),
            bin_margin_m: BIN_MARGIN_M,
            max_points: MAX_POINTS_IN_COLLISION,
        };
        let approach = fit.scene_from_tool.rotation * g.approach_axis();
        let mut backed_off = None;
        let mut fit = std::borrow::Cow::Borrowed(fit);
        let mut step = 0;
        let open = loop {
            let open = (fit.contact_width_m + 2.0 * OPEN_MARGIN_M).min(g.d_max_m());
            let pick = Pick {
                scene_from_tool: fit.scene_from_tool,
                open_width_m: open,
                contact_width_m: fit.contact_width_m,
                pregrasp_offset_m: r.pregrasp_offset_m,
            };
            let hit = match self.geometry.check_pick(&pick, &obstacles) {
                Ok(()) => break open,
                Err(hit) => hit,
            };
            step += 1;
            if step > MAX_BACKOFF_STEPS {
                return Outcome::Collision(hit);
            }
            let base = backed_off.get_or_insert(fit.scene_from_tool);
            let pose =
                nalgebra::Translation3::from(-approach * (BACKOFF_STEP_M * step as Real)) * *base;
            match evaluate_grasp(self.surface, g, &pose, fit.width_m, self.isf) {
                // Backing off loosens the fit by design: allow twice the RMS.
                Ok(moved) if !self.poor_fit(&moved, 2.0 * MAX_RMS_M) => {
                    fit = std::borrow::Cow::Owned(moved);
                }
                _ => return Outcome::Collision(hit),
            }
        };
        let fit = fit.as_ref();
        let pose = fit.scene_from_tool;
        let pregrasp = nalgebra::Translation3::from(-approach * r.pregrasp_offset_m) * pose;
        // Reachability: approach cone, workspace, robot.
        if !approach_within(
            &pose,
            &g.approach_axis(),
            &r.approach.direction,
            r.approach.max_tilt_rad,
        ) {
            return Outcome::Unreachable;
        }
        if let Some(ws) = &r.workspace {
            let t = pose.translation.vector.cast::<f32>();
            if !ws.contains(&nalgebra::Point3::from(t)) {
                return Outcome::Unreachable;
            }
        }
        if let Some(robot) = &r.robot
            && (robot.inverse(&pose).is_empty() || robot.inverse(&pregrasp).is_empty())
        {
            return Outcome::Unreachable;
        }
        // Stability terms.
        let segment = local_segment(self.surface, fit, self.on_bin);
        let tcp = Point3::from(pose.translation.vector);
        let centring = segment.centroid.map_or(0.0, |c| {
            let d = c - tcp;
            let across = d - approach * d.dot(&approach);
            (-(across.norm() / 0.012).powi(2)).exp()
        });
        let clearance =
            self.geometry
                .clearance_m(&pose, open, cloud, index, &segment.members, 0.010)
                / 0.010;
        let antipodality = match fit.patch_normals.as_slice() {
            [a, b] => (1.0 - a.dot(b)) / 2.0,
            _ => Real::from(u8::from(fit.antipodal)),
        };
        let parts = ScoreParts {
            fit: (-fit.rms_distance_m / 0.001).exp(),
            coverage: fit.coverage.iter().copied().fold(1.0, Real::min),
            antipodality: antipodality.clamp(0.0, 1.0),
            centring,
            clearance: clearance.clamp(0.0, 1.0),
        };
        Outcome::Accepted(Box::new(Grasp {
            scene_from_tool: pose,
            pregrasp,
            width_m: fit.contact_width_m,
            open_width_m: open,
            fitting_error: fit.fitting_error,
            score: parts.total(),
            score_parts: parts,
            coverage: fit.coverage.clone(),
            cluster,
        }))
    }
}

struct Segment {
    /// Per cloud point, whether it belongs to the segment or the declared bin: what the
    /// clearance does not count.
    members: Vec<bool>,
    centroid: Option<Point3>,
}

/// The local part: cloud points connected to the points between the fingers by 3 mm steps
/// over a smooth surface (normals within 35° from one point to the next, which parts two
/// touching parts at the crease between them), within 50 mm of the TCP, without the declared
/// bin's surfaces.
fn local_segment(surface: &ObjectSurface, fit: &IsfResult, on_bin: &[bool]) -> Segment {
    const STEP_M: f32 = 0.003;
    const RADIUS_M: f32 = 0.05;
    const SEED_MARGIN_M: f32 = 0.001;
    let min_cos = 35f32.to_radians().cos();
    let points = surface.cloud().points();
    let normals = surface.cloud().normals();
    let smooth = |i: usize, j: usize| normals.is_none_or(|n| n[i].dot(&n[j]) >= min_cos);
    let index = surface.index();
    let tcp = fit.scene_from_tool.translation.vector.cast::<f32>();
    // Bin points start out marked: never part of a segment, and never a neighbour either
    // (the bin is checked exactly).
    let mut members = on_bin.to_vec();
    let mut queue: Vec<usize> = index.within(
        &nalgebra::Point3::from(tcp),
        0.5 * fit.contact_width_m as f32 + SEED_MARGIN_M,
    );
    queue.retain(|&i| !on_bin[i]);
    for &i in &queue {
        members[i] = true;
    }
    let (mut sum, mut count) = (Vector3::zeros(), 0usize);
    while let Some(i) = queue.pop() {
        sum += points[i].coords.cast::<f64>();
        count += 1;
        for j in index.within(&points[i], STEP_M) {
            if !members[j] && (points[j].coords - tcp).norm() <= RADIUS_M && smooth(i, j) {
                members[j] = true;
                queue.push(j);
            }
        }
    }
    Segment {
        members,
        centroid: (count > 0).then(|| Point3::from(sum / count as Real)),
    }
}
