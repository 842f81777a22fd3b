//! Iterative surface fitting (ISF): Algorithm 1 of Fan et al., with the details of
//! `isf.md` (correspondence filters, IPFO).
//!
//! One run fits the gripper's fingertip surfaces `∂F` to the object surface `∂O` by moving
//! the gripper pose `(R, t)` and the jaw displacement `δd`, from a given start. The state is
//! `(scene_from_tool, width)`; transforming `∂F` and `S^f` (Alg. 1 lines 11–12) is implicit in
//! updating it, since every finger point is `p' = R·(p + δd·m) + t` (`m` its jaw motion).
//!
//! Fitting error (per pair, the paper's quality metric):
//! `E = mean_i [ ((p'_i − q_i)·n_q,i)² + α²·(n'_i·n_q,i + 1)² ]`.

use nalgebra::{Matrix6, Vector6};

use crate::cloud::{CloudError, PointCloud};
use crate::gripper::{Gripper, MAX_PYRAMID_LEVELS};
use crate::kdtree::PointIndex;
use crate::math::{Point3, Pose, Real, Rotation, Vector3, to_real, to_real_vec};

/// The object surface `∂O`: a cloud with normals and its KD-tree, built once per scene and
/// shared by every ISF run on it.
#[derive(Debug)]
pub struct ObjectSurface {
    cloud: PointCloud,
    /// Built on first use (see [`ObjectSurface::index`]), so that a surface cut down before
    /// planning ([`ObjectSurface::select`]) does not pay for a tree over the whole cloud.
    index: std::sync::OnceLock<PointIndex>,
}

impl ObjectSurface {
    /// A surface over a cloud, which must be non-empty and carry normals; its KD-tree is built
    /// on first use.
    pub fn new(cloud: PointCloud) -> Result<Self, CloudError> {
        if cloud.is_empty() {
            return Err(CloudError::Empty);
        }
        if cloud.normals().is_none() {
            return Err(CloudError::MissingNormals);
        }
        Ok(Self {
            cloud,
            index: std::sync::OnceLock::new(),
        })
    }

    /// A surface over a cloud, estimating its normals first if it has none (see
    /// [`PointCloud::estimate_normals`]). The estimation builds the KD-tree, which then
    /// serves planning too; `cancel` is checked after the tree is built and during the
    /// estimation. A cloud that has normals is not indexed here.
    pub fn with_normals_estimated(
        mut cloud: PointCloud,
        k: usize,
        viewpoint: nalgebra::Point3<f32>,
        cancel: &crate::cancel::Cancel,
    ) -> Result<Self, CloudError> {
        if cloud.is_empty() {
            return Err(CloudError::Empty);
        }
        let index = std::sync::OnceLock::new();
        if cloud.normals().is_none() {
            let built = index.get_or_init(|| PointIndex::build(cloud.points()));
            if let Some(why) = cancel.check() {
                return Err(CloudError::Stopped(why));
            }
            cloud.estimate_normals_with(built, k, viewpoint, cancel)?;
        }
        Ok(Self { cloud, index })
    }

    /// The surface over the points `indices` names (ascending, in range), in that order;
    /// its KD-tree is built on first use. Empty when `indices` is, which no planning accepts.
    #[must_use]
    pub fn select(&self, indices: &[usize]) -> Self {
        Self {
            cloud: self.cloud.select(indices),
            index: std::sync::OnceLock::new(),
        }
    }

    /// The cloud.
    #[must_use]
    pub fn cloud(&self) -> &PointCloud {
        &self.cloud
    }

    /// The KD-tree over the cloud's points, built by the first call.
    #[must_use]
    pub fn index(&self) -> &PointIndex {
        self.index
            .get_or_init(|| PointIndex::build(self.cloud.points()))
    }

    fn normal(&self, i: usize) -> Vector3 {
        // `new` guarantees normals are present.
        self.cloud
            .normals()
            .map_or_else(Vector3::z, |n| to_real_vec(&n[i]))
    }
}

/// ISF settings. The defaults are the paper's (`L` = 4, `I0` = 200, `ε0` = 0.008) and ours.
#[derive(Debug, Clone, PartialEq)]
pub struct IsfParams {
    /// Pyramid levels `L`.
    pub levels: usize,
    /// Iteration cap `I0` at the finest level; level `l` gets `I0 / 2^l`.
    pub max_iterations: usize,
    /// Convergence band `ε0`; level `l` uses `2^l·ε0` on the ratio `η`.
    pub epsilon: Real,
    /// Weight `α` of the normal terms, metres per unit of normal misalignment. 0.05 m: a
    /// degree of misalignment weighs like 0.9 mm of distance. At 0.1 m the normals a sensor's
    /// noise tilts held the fit tilted too (`grasp-bench isf --realistic`: 2° median at
    /// σ = 0.3 mm); at 0.03 m the rank-1 grasps on heavy pin bins lifted less often.
    pub normal_weight_m: Real,
    /// Normal filter: a pair survives when the angle between the finger normal and the object
    /// normal is at least this (they must face each other), radians.
    pub min_normal_angle_rad: Real,
    /// Antipodal check: the opposing fingers' matched patches must have mean object normals at
    /// least this far apart, radians.
    pub min_antipodal_angle_rad: Real,
    /// Distance gate at the finest level, metres; level `l` uses `2^l` times this.
    pub distance_gate_m: Real,
    /// A finger with fewer surviving pairs than this fails the run.
    pub min_pairs_per_finger: usize,
    /// Cap on palm–finger alternations inside one IPFO call.
    pub ipfo_iterations: usize,
    /// A level also ends when the RMS step of the finger points falls below this, metres.
    pub min_step_m: Real,
    /// Optional pull of the tool's approach axis toward a direction (scene frame).
    pub approach_prior: Option<ApproachPrior>,
    /// Weight of a pull holding the TCP at the start's depth along the approach,
    /// dimensionless (per pair, against the point-to-plane rows' unit weight), scaled by
    /// [`Gripper::depth_freedom`]; 0 turns it off. A part seen from above shows its upper
    /// flanks only, whose pairs pull flat pads down past the widest section toward whatever
    /// lies below: the start's depth is the explorer's reading of where the flanks are, and
    /// this keeps the fit near it. Fingertips that fix the depth by their shape need no pull.
    pub depth_prior_weight: Real,
    /// When set, a run still going at this instant (monotonic clock) stops with
    /// [`StopReason::OutOfTime`]: the planner passes its deadline, so that one run cannot
    /// carry a plan past it.
    pub stop_at: Option<std::time::Instant>,
}

/// A soft constraint that pulls the approach axis toward a preferred direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApproachPrior {
    /// Preferred approach direction, scene frame (unit), e.g. straight down into a bin.
    pub direction: Vector3,
    /// Weight of the three rows, metres per unit of axis error.
    pub weight_m: Real,
}

impl Default for IsfParams {
    fn default() -> Self {
        Self {
            levels: 4,
            max_iterations: 200,
            epsilon: 0.008,
            normal_weight_m: 0.05,
            min_normal_angle_rad: 135f64.to_radians(),
            min_antipodal_angle_rad: 135f64.to_radians(),
            distance_gate_m: 0.004,
            min_pairs_per_finger: 4,
            ipfo_iterations: 8,
            min_step_m: 5e-6,
            approach_prior: None,
            depth_prior_weight: 0.25,
            stop_at: None,
        }
    }
}

/// Where a run starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IsfStart {
    /// Initial pose `(R_c, t_c)`.
    pub scene_from_tool: Pose,
    /// Initial jaw width, metres (`d0` of Alg. 1).
    pub width_m: Real,
}

/// Why a run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The finest level converged (`η` inside its band, or the step became negligible).
    Converged,
    /// The finest level ran out of iterations; the pose is usable but may not be optimal.
    IterationCap,
    /// A finger kept fewer pairs than the minimum: the fingers are not on the surface.
    TooFewCorrespondences {
        /// Pyramid level where it happened.
        level: usize,
        /// The finger.
        finger: usize,
        /// Pairs it kept.
        pairs: usize,
    },
    /// The fitted contact patches do not face each other.
    NotAntipodal,
    /// The solve produced a non-finite value (degenerate geometry).
    NumericalFailure,
    /// [`IsfParams::stop_at`] passed before the run ended.
    OutOfTime,
}

impl StopReason {
    /// Whether the result is a grasp candidate.
    #[must_use]
    pub fn is_usable(self) -> bool {
        matches!(self, Self::Converged | Self::IterationCap)
    }
}

/// The outcome of one ISF run.
#[derive(Debug, Clone, PartialEq)]
pub struct IsfResult {
    /// Fitted pose `(R*, t*)`.
    pub scene_from_tool: Pose,
    /// Fitted jaw width, metres, always inside the gripper's limits.
    pub width_m: Real,
    /// Whether the width ended on a limit (the part may be too wide or too narrow).
    pub width_at_limit: bool,
    /// The width at which the fitted fingers just touch the part: the least-squares fit lets
    /// curved fingertips sink into a part that does not match them (a ball in a groove), so
    /// this moves the jaw until 90 % of the pairs no longer penetrate. Within the limits.
    pub contact_width_m: Real,
    /// Fitting error `E` at the result, per pair (m²-equivalent).
    pub fitting_error: Real,
    /// RMS point-to-plane distance of the pairs at the result, metres.
    pub rms_distance_m: Real,
    /// Per finger, the fraction of its finest-level points with a surviving pair.
    pub coverage: Vec<Real>,
    /// Mean object normal of each finger's patch at the result (zero where it has no pairs).
    pub patch_normals: Vec<Vector3>,
    /// Pairs that survived the filters at the result.
    pub inlier_pairs: usize,
    /// Per finger, the object points its surviving pairs matched at the result (indices into
    /// the surface's cloud, ascending).
    pub contacts: Vec<Vec<u32>>,
    /// Whether the opposing patches face each other at the result.
    pub antipodal: bool,
    /// Iterations per pyramid level, index = level (0 = finest).
    pub iterations_per_level: Vec<usize>,
    /// Why it stopped.
    pub stop: StopReason,
}

/// Invalid settings or start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IsfError {
    /// A setting is outside its range.
    #[error("ISF parameter {name} = {value} is invalid: {why}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Value given.
        value: Real,
        /// The valid range.
        why: &'static str,
    },
    /// The start pose or width is not finite.
    #[error("the ISF start pose or width is not finite")]
    NonFiniteStart,
}

/// A correspondence `(finger point, object point)` with its geometry in the scene frame.
#[derive(Debug, Clone, Copy)]
struct Pair {
    /// Index into the gripper's flattened surface.
    surface: u32,
    /// Index into the object cloud.
    object: u32,
    /// Squared distance, m².
    dist2: f32,
    q: Point3,
    nq: Vector3,
}

/// Reusable buffers of one run, so the iterations allocate nothing.
#[derive(Default)]
struct Work {
    pairs: Vec<Pair>,
    per_finger: Vec<usize>,
    /// The duplicate filter's table ([`keep_closest_per_object`]).
    slots: Vec<u32>,
    /// The pairs the duplicate filter keeps.
    kept: Vec<bool>,
}

/// Runs ISF from `start`. Never panics on valid types and never returns NaN: degenerate
/// cases end with a failing [`StopReason`].
#[expect(
    clippy::too_many_lines,
    reason = "Algorithm 1 as one loop whose steps carry the paper's names; split, its order would be lost"
)]
pub fn isf(
    surface: &ObjectSurface,
    gripper: &Gripper,
    start: &IsfStart,
    params: &IsfParams,
) -> Result<IsfResult, IsfError> {
    check_params(params)?;
    if !(start.width_m.is_finite()
        && start
            .scene_from_tool
            .translation
            .vector
            .iter()
            .all(|c| c.is_finite())
        && start
            .scene_from_tool
            .rotation
            .coords
            .iter()
            .all(|c| c.is_finite()))
    {
        return Err(IsfError::NonFiniteStart);
    }
    let fingers = gripper.fingers().len();
    let mut work = Work {
        per_finger: vec![0; fingers],
        ..Work::default()
    };

    // Init (Alg. 1 line 2): place ∂F at (R_c, t_c, d0), the width clipped into the limits.
    let mut pose = start.scene_from_tool;
    let start_tcp = Point3::from(pose.translation.vector);
    let start_approach = pose.rotation * gripper.approach_axis();
    let depth_weight = params.depth_prior_weight * gripper.depth_freedom();
    let mut width = start.width_m.clamp(gripper.d_min_m(), gripper.d_max_m());
    let mut iterations_per_level = vec![0; params.levels];
    let mut stop = StopReason::Converged;

    // Pyramid (line 3): coarse to fine.
    'levels: for level in (0..params.levels).rev() {
        // Line 4: downsample ∂F to S^f by 2^l; I_l = I0 / 2^l; ε_l = 2^l·ε0.
        let sample = gripper.pyramid_level(level);
        let scale = Real::from(1u32 << level);
        let max_iter = (params.max_iterations >> level).max(1);
        let eps = params.epsilon * scale;
        let gate = params.distance_gate_m * scale;
        // Line 5: S^f_0 ← S^f, e_s ← ∞, η ← 0.
        let s0: Vec<Point3> = sample
            .iter()
            .map(|&i| finger_point(gripper, i, &pose, width))
            .collect();
        let mut e_s = Real::INFINITY;
        let mut searching_for = 0usize;
        let mut best = Best {
            error: Real::INFINITY,
            pose,
            width,
            since: 0,
        };
        let mut it = 0;
        stop = StopReason::IterationCap;
        // Line 6: iterate until η ∈ [1 − ε_l, 1 + ε_l] or I_l iterations.
        while it < max_iter {
            if params
                .stop_at
                .is_some_and(|t| std::time::Instant::now() >= t)
            {
                stop = StopReason::OutOfTime;
                iterations_per_level[level] = it;
                break 'levels;
            }
            it += 1;
            // Line 7: e_{s,p} ← e_s.
            let e_sp = e_s;
            // Line 8: nearest neighbours on ∂O, re-queried every iteration.
            correspond(surface, gripper, sample, &pose, width, &mut work.pairs);
            // Line 9: drop duplicates, normal outliers, non-antipodal and distant pairs.
            if let Err(reason) = filter(gripper, &pose, params, gate, level, &mut work) {
                stop = reason;
                iterations_per_level[level] = it;
                break 'levels;
            }
            // Our addition: a finger without its pairs on a coarse level is inside the part or
            // beside it; open the jaw (as a pick approaches open) so it meets the surface from
            // outside instead of being dragged deeper by the other fingers, by the level's
            // gate at a time (a wide jaw opened fully would leave both fingers far from a
            // small part); hold it until every finger has found the surface.
            let searching = work
                .per_finger
                .iter()
                .any(|&c| c < params.min_pairs_per_finger);
            if searching {
                width = (width + gate).min(gripper.d_max_m());
                searching_for += 1;
                // A finger that has not found the surface in a few iterations with the jaw open
                // will not: most starts in a bin land beside any graspable surface, and ending
                // them here saves most of what they cost.
                if searching_for > MAX_SEARCH_ITERATIONS {
                    let (finger, &pairs) = work
                        .per_finger
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, c)| **c)
                        .unwrap_or((0, &0));
                    stop = StopReason::TooFewCorrespondences {
                        level,
                        finger,
                        pairs,
                    };
                    iterations_per_level[level] = it;
                    break 'levels;
                }
            } else {
                searching_for = 0;
            }
            // Line 10: IPFO solves (R*, t*, δd*) on the fixed pairs.
            let before = pose;
            let before_width = width;
            let Some(error) = ipfo(
                gripper,
                params,
                &work.pairs,
                Reach {
                    max_translation_m: gate,
                    start_tcp,
                    start_approach,
                    depth_weight,
                },
                !searching,
                &mut pose,
                &mut width,
            ) else {
                stop = StopReason::NumericalFailure;
                pose = before;
                width = before_width;
                iterations_per_level[level] = it;
                break 'levels;
            };
            // Our addition: on a noisy cloud the discrete correspondences can hold the fit in
            // a cycle of small steps about its optimum, which neither `η` nor the step size
            // ends. A level whose error has not improved on its best for a few iterations
            // ends there, at its best.
            if searching || error < best.error * (1.0 - STALL_IMPROVEMENT) {
                best = Best {
                    error: if searching { Real::INFINITY } else { error },
                    pose,
                    width,
                    since: 0,
                };
            } else {
                best.since += 1;
                if best.since >= STALL_ITERATIONS {
                    pose = best.pose;
                    width = best.width;
                    stop = StopReason::Converged;
                    break;
                }
            }
            // Lines 11–13: S^f, ∂F and d are updated through (pose, width).
            // Line 14: e_s ← ‖S^f − S^f_0‖ (RMS), η ← e_s / e_{s,p}.
            let (moved, step) =
                displacement(gripper, sample, &s0, &before, before_width, &pose, width);
            e_s = moved;
            let eta = if e_sp.is_infinite() {
                0.0
            } else if e_sp > 0.0 {
                e_s / e_sp
            } else {
                1.0
            };
            if (eta - 1.0).abs() <= eps || step < params.min_step_m {
                stop = StopReason::Converged;
                break;
            }
        }
        iterations_per_level[level] = it;
    }

    Ok(evaluate(
        surface,
        gripper,
        params,
        pose,
        width,
        iterations_per_level,
        stop,
        &mut work,
    ))
}

/// Measures a given grasp without fitting: the correspondences, filters and metrics of an
/// ISF result at `scene_from_tool` and `width_m` (the width clipped into the limits).
pub fn evaluate_grasp(
    surface: &ObjectSurface,
    gripper: &Gripper,
    scene_from_tool: &Pose,
    width_m: Real,
    params: &IsfParams,
) -> Result<IsfResult, IsfError> {
    check_params(params)?;
    let width = width_m.clamp(gripper.d_min_m(), gripper.d_max_m());
    if !(width.is_finite()
        && scene_from_tool
            .translation
            .vector
            .iter()
            .all(|c| c.is_finite()))
    {
        return Err(IsfError::NonFiniteStart);
    }
    let mut work = Work {
        per_finger: vec![0; gripper.fingers().len()],
        ..Work::default()
    };
    let levels = vec![0; params.levels];
    Ok(evaluate(
        surface,
        gripper,
        params,
        *scene_from_tool,
        width,
        levels,
        StopReason::Converged,
        &mut work,
    ))
}

impl IsfParams {
    /// Checks every setting; [`isf`] refuses what this refuses.
    pub fn validate(&self) -> Result<(), IsfError> {
        check_params(self)
    }
}

fn check_params(p: &IsfParams) -> Result<(), IsfError> {
    let bad = |name, value: Real, why| Err(IsfError::InvalidParameter { name, value, why });
    if p.levels == 0 || p.levels > MAX_PYRAMID_LEVELS {
        return bad("levels", p.levels as Real, "must be 1 to 8");
    }
    if p.max_iterations == 0 {
        return bad("max_iterations", 0.0, "must be at least 1");
    }
    if !(p.epsilon.is_finite() && p.epsilon > 0.0) {
        return bad("epsilon", p.epsilon, "must be positive");
    }
    if !(p.normal_weight_m.is_finite() && p.normal_weight_m >= 0.0) {
        return bad(
            "normal_weight_m",
            p.normal_weight_m,
            "must be zero or positive",
        );
    }
    if !(p.distance_gate_m.is_finite() && p.distance_gate_m > 0.0) {
        return bad("distance_gate_m", p.distance_gate_m, "must be positive");
    }
    for (name, v) in [
        ("min_normal_angle_rad", p.min_normal_angle_rad),
        ("min_antipodal_angle_rad", p.min_antipodal_angle_rad),
    ] {
        if !(v.is_finite() && (0.0..=std::f64::consts::PI).contains(&v)) {
            return bad(name, v, "must be between 0 and pi");
        }
    }
    if p.min_pairs_per_finger == 0 {
        return bad("min_pairs_per_finger", 0.0, "must be at least 1");
    }
    if p.ipfo_iterations == 0 {
        return bad("ipfo_iterations", 0.0, "must be at least 1");
    }
    if !(p.min_step_m.is_finite() && p.min_step_m >= 0.0) {
        return bad("min_step_m", p.min_step_m, "must be zero or positive");
    }
    if !(p.depth_prior_weight.is_finite() && p.depth_prior_weight >= 0.0) {
        return bad(
            "depth_prior_weight",
            p.depth_prior_weight,
            "must be zero or positive",
        );
    }
    if let Some(prior) = p.approach_prior {
        if !(prior.weight_m.is_finite() && prior.weight_m >= 0.0) {
            return bad(
                "approach_prior.weight_m",
                prior.weight_m,
                "must be zero or positive",
            );
        }
        if crate::math::unit_vector(&prior.direction).is_err() {
            return bad(
                "approach_prior.direction",
                prior.direction.norm(),
                "must be a unit vector",
            );
        }
    }
    Ok(())
}

/// `p' = R·(p + δd·m) + t` for surface point `i`.
fn finger_point(gripper: &Gripper, i: u32, pose: &Pose, width: Real) -> Point3 {
    let s = &gripper.surface()[i as usize];
    pose * (s.p + s.motion * (width - gripper.d0_m()))
}

fn correspond(
    surface: &ObjectSurface,
    gripper: &Gripper,
    sample: &[u32],
    pose: &Pose,
    width: Real,
    pairs: &mut Vec<Pair>,
) {
    let index = surface.index();
    pairs.clear();
    for &i in sample {
        let p = finger_point(gripper, i, pose, width);
        if let Some((object, dist2)) = index.nearest(&p.cast::<f32>()) {
            pairs.push(Pair {
                surface: i,
                object: object as u32,
                dist2,
                q: to_real(&surface.cloud.points()[object]),
                nq: surface.normal(object),
            });
        }
    }
}

/// Of the pairs that share an object point, keeps the closest (on equal distances the lowest
/// surface index), the order kept. `pairs` come from [`correspond`] in the order of the
/// sample, ascending surface index (every pyramid level is sorted), so the pair kept is the
/// first of its object point's in (distance, surface index) order. An open-addressing table
/// of object points keeps this linear in the pairs, with no memory sized by the cloud.
fn keep_closest_per_object(pairs: &mut Vec<Pair>, slots: &mut Vec<u32>, kept: &mut Vec<bool>) {
    const EMPTY: u32 = u32::MAX;
    let bits = (2 * pairs.len())
        .max(16)
        .next_power_of_two()
        .trailing_zeros();
    slots.clear();
    slots.resize(1 << bits, EMPTY);
    kept.clear();
    kept.resize(pairs.len(), true);
    let mask = (1usize << bits) - 1;
    let mut any = false;
    for k in 0..pairs.len() {
        let object = pairs[k].object;
        // Fibonacci hashing: the product's top bits.
        let mut h = (u64::from(object).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - bits)) as usize;
        loop {
            let slot = slots[h];
            if slot == EMPTY {
                slots[h] = k as u32;
                break;
            }
            let best = slot as usize;
            if pairs[best].object == object {
                any = true;
                if pairs[k].dist2.total_cmp(&pairs[best].dist2).is_lt() {
                    kept[best] = false;
                    slots[h] = k as u32;
                } else {
                    kept[k] = false;
                }
                break;
            }
            h = (h + 1) & mask;
        }
    }
    if any {
        let mut k = 0;
        pairs.retain(|_| {
            k += 1;
            kept[k - 1]
        });
    }
}

/// The correspondence filters, in order. `Err` ends the run.
fn filter(
    gripper: &Gripper,
    pose: &Pose,
    params: &IsfParams,
    gate: Real,
    level: usize,
    work: &mut Work,
) -> Result<(), StopReason> {
    // Duplicates: several finger points on one object point keep only the closest pair.
    keep_closest_per_object(&mut work.pairs, &mut work.slots, &mut work.kept);
    let pairs = &mut work.pairs;
    // Normal outliers: the finger normal and the object normal must face each other. (Per
    // point rather than the finger's mean normal: a curved fingertip's normals fan out.)
    let cos_normal = params.min_normal_angle_rad.cos();
    pairs.retain(|pr| {
        let n = pose.rotation * gripper.surface()[pr.surface as usize].n;
        n.dot(&pr.nq) <= cos_normal
    });
    // Distance outliers: a gate that shrinks with the pyramid level.
    let gate2 = (gate * gate) as f32;
    pairs.retain(|pr| pr.dist2 <= gate2);
    // The solve sums in this order, so it must not depend on anything but the sample.
    debug_assert!(pairs.is_sorted_by_key(|pr| pr.surface));
    // Too few pairs: the run fails. At the finest level every finger needs its minimum; on
    // coarser levels a finger that has not reached the surface yet may be carried along by
    // the others (a start with one finger inside the part recovers this way).
    work.per_finger.iter_mut().for_each(|c| *c = 0);
    for pr in pairs.iter() {
        work.per_finger[gripper.surface()[pr.surface as usize].finger] += 1;
    }
    let short = work
        .per_finger
        .iter()
        .enumerate()
        .find(|(_, c)| **c < params.min_pairs_per_finger);
    match short {
        Some((finger, &count)) if level == 0 || pairs.len() < params.min_pairs_per_finger => {
            Err(StopReason::TooFewCorrespondences {
                level,
                finger,
                pairs: count,
            })
        }
        _ => Ok(()),
    }
}

/// How far a palm step may go: its trust region, and the start's TCP whose depth the
/// depth prior holds it to with `depth_weight` ([`IsfParams::depth_prior_weight`] times
/// [`Gripper::depth_freedom`]).
#[derive(Debug, Clone, Copy)]
struct Reach {
    max_translation_m: Real,
    start_tcp: Point3,
    start_approach: Vector3,
    depth_weight: Real,
}

/// IPFO: block-coordinate descent over the jaw displacement and the palm pose, on fixed
/// pairs (the jaw held where `move_jaw` is false). Returns the pairs' error `E` at the result,
/// or `None` if the solve degenerated.
///
/// The finger step runs first in each round: the jaw takes up what it can before the palm
/// moves. With the palm first, a part seen only from above (its sides occluded, as a
/// top-down camera sees it) pulls the whole gripper down along its upper faces instead of
/// closing the jaw on them.
fn ipfo(
    gripper: &Gripper,
    params: &IsfParams,
    pairs: &[Pair],
    reach: Reach,
    move_jaw: bool,
    pose: &mut Pose,
    width: &mut Real,
) -> Option<Real> {
    let alpha = params.normal_weight_m;
    let (mut previous, mut last) = (Real::INFINITY, Real::INFINITY);
    for _ in 0..params.ipfo_iterations {
        if move_jaw {
            finger_step(gripper, pairs, pose, width);
        }
        if !palm_step(gripper, params, pairs, reach, pose, *width) {
            return None;
        }
        // Stop when the error no longer changes.
        last = pair_error(gripper, pairs, pose, *width, alpha);
        if !last.is_finite() {
            return None;
        }
        if (previous - last).abs() <= 1e-3 * last + 1e-12 {
            break;
        }
        previous = last;
    }
    // The error at the result was computed by the last round: no pass more over the pairs.
    Some(previous.min(last))
}

/// Finger step, (R, t) fixed: residual `H_i + K_i·Δ` with `H_i = (p̂_i − q_i)·n_q` and
/// `K_i = (R·m_i)·n_q`; closed form `Δ* = −ΣK·H / ΣK²`, clipped to `[d_min − d, d_max − d]`.
fn finger_step(gripper: &Gripper, pairs: &[Pair], pose: &Pose, width: &mut Real) {
    let (mut kh, mut kk) = (0.0, 0.0);
    for pr in pairs {
        let s = &gripper.surface()[pr.surface as usize];
        let p = finger_point(gripper, pr.surface, pose, *width);
        let k = (pose.rotation * s.motion).dot(&pr.nq);
        kh += k * (p - pr.q).dot(&pr.nq);
        kk += k * k;
    }
    if kk > 1e-12 {
        let delta = (-kh / kk).clamp(gripper.d_min_m() - *width, gripper.d_max_m() - *width);
        *width += delta;
    }
}

/// Palm step, δd fixed: linearise `R ≈ I + [ω]×` about the patch centroid `c` and solve the
/// 6×6 normal equations for `x = [ω; t]` over point-to-plane rows
/// `[(p̂ × n_q)ᵀ, n_qᵀ]·x = (q − p̂)·n_q` and normal rows `α[(n_p × n_q)ᵀ, 0]·x = −α(n_p·n_q + 1)`;
/// then `R ← exp([ω]×)·R` about `c`, and translate by `t`. False if the system is singular.
fn palm_step(
    gripper: &Gripper,
    params: &IsfParams,
    pairs: &[Pair],
    reach: Reach,
    pose: &mut Pose,
    width: Real,
) -> bool {
    let alpha = params.normal_weight_m;
    let n = pairs.len() as Real;
    let c = pairs
        .iter()
        .map(|pr| finger_point(gripper, pr.surface, pose, width).coords)
        .sum::<Vector3>()
        / n;
    let mut h = Matrix6::<Real>::zeros();
    let mut g = Vector6::<Real>::zeros();
    for pr in pairs {
        let p = finger_point(gripper, pr.surface, pose, width);
        let np = pose.rotation * gripper.surface()[pr.surface as usize].n;
        let mut row = Vector6::new(0.0, 0.0, 0.0, pr.nq.x, pr.nq.y, pr.nq.z);
        row.fixed_rows_mut::<3>(0)
            .copy_from(&(p.coords - c).cross(&pr.nq));
        h += row * row.transpose();
        g += row * (pr.q - p).dot(&pr.nq);
        if alpha > 0.0 {
            let mut nrow = Vector6::zeros();
            nrow.fixed_rows_mut::<3>(0)
                .copy_from(&(np.cross(&pr.nq) * alpha));
            h += nrow * nrow.transpose();
            g += nrow * (-alpha * (np.dot(&pr.nq) + 1.0));
        }
    }
    if let Some(prior) = params.approach_prior {
        // Rows w·(ω × a) = w·(target − a), i.e. −w[a]×·ω = w·(target − a).
        let a = pose.rotation * gripper.approach_axis();
        let skew = -a.cross_matrix();
        let w2 = prior.weight_m * prior.weight_m * n;
        let mut hb = h.fixed_view_mut::<3, 3>(0, 0);
        hb += skew.transpose() * skew * w2;
        let mut gb = g.fixed_rows_mut::<3>(0);
        gb += skew.transpose() * (prior.direction - a) * w2;
    }
    let depth_weight = reach.depth_weight;
    if depth_weight > 0.0 {
        // Row w·[0ᵀ, aᵀ]·x = −w·a·(tcp − start), `a` the start's approach: the translation
        // along it, held toward the start's depth. Along the start's approach, not the
        // current one: a tilted approach would let the pull be met by sliding along a
        // symmetric part (a cylinder's axis) instead. And not the rotation's share of the
        // TCP's move, which would tilt the gripper about the pairs' centroid instead.
        let a = reach.start_approach;
        let tcp = Point3::from(pose.translation.vector);
        let w2 = depth_weight * depth_weight * n;
        let row = Vector6::new(0.0, 0.0, 0.0, a.x, a.y, a.z);
        h += row * row.transpose() * w2;
        g += row * (-a.dot(&(tcp - reach.start_tcp))) * w2;
    }
    // Damping keeps symmetric directions (sliding along a pin) from drifting.
    for k in 0..3 {
        h[(k, k)] += ROTATION_DAMPING * n;
        h[(k + 3, k + 3)] += TRANSLATION_DAMPING * n;
    }
    let Some(x) = h.cholesky().map(|ch| ch.solve(&g)) else {
        return false;
    };
    if !x.iter().all(|v| v.is_finite()) {
        return false;
    }
    // A trust region: the linearisation holds for small steps only.
    let omega = clamp_norm(Vector3::new(x[0], x[1], x[2]), MAX_ROTATION_STEP_RAD);
    let tau = clamp_norm(Vector3::new(x[3], x[4], x[5]), reach.max_translation_m);
    let rot = Rotation::from_scaled_axis(omega);
    *pose = nalgebra::Translation3::from(c + tau) * rot * nalgebra::Translation3::from(-c) * *pose;
    true
}

/// Iterations a level may hold the jaw open for a finger without pairs before the run fails.
const MAX_SEARCH_ITERATIONS: usize = 3;

/// A level's best state so far: the pairs' error after IPFO, where, and how many iterations
/// ago.
struct Best {
    error: Real,
    pose: Pose,
    width: Real,
    since: usize,
}

/// Iterations without a new best that end a level ([`Best`]).
const STALL_ITERATIONS: usize = 2;

/// What counts as a new best: the error falls by at least this fraction of the best.
const STALL_IMPROVEMENT: Real = 0.01;

/// Damping of the palm step's translation, per pair (against the point-to-plane rows' unit
/// weight): a direction the pairs do not constrain (along a cylinder's axis) has no curvature
/// of its own, so without it the step along it is the ratio of two noise terms and the fit
/// slides along the part, off its end, onto what lies beside it.
const TRANSLATION_DAMPING: Real = 1e-2;

/// Damping of the palm step's rotation, per pair (m², against rows of the lever arm's
/// length squared, about 1e-4 m² on a fingertip).
const ROTATION_DAMPING: Real = 2e-6;

/// Largest rotation of one palm step, radians.
const MAX_ROTATION_STEP_RAD: Real = 0.1;

fn clamp_norm(v: Vector3, max: Real) -> Vector3 {
    let n = v.norm();
    if n > max { v * (max / n) } else { v }
}

fn pair_error(gripper: &Gripper, pairs: &[Pair], pose: &Pose, width: Real, alpha: Real) -> Real {
    if pairs.is_empty() {
        return 0.0;
    }
    let total: Real = pairs
        .iter()
        .map(|pr| {
            let s = &gripper.surface()[pr.surface as usize];
            let p = finger_point(gripper, pr.surface, pose, width);
            let d = (p - pr.q).dot(&pr.nq);
            let a = (pose.rotation * s.n).dot(&pr.nq) + 1.0;
            d * d + alpha * alpha * a * a
        })
        .sum();
    total / pairs.len() as Real
}

/// RMS distance of the sample from its level start (`e_s`), and RMS of this iteration's step.
fn displacement(
    gripper: &Gripper,
    sample: &[u32],
    s0: &[Point3],
    before: &Pose,
    before_width: Real,
    pose: &Pose,
    width: Real,
) -> (Real, Real) {
    let (mut moved, mut step) = (0.0, 0.0);
    for (&i, p0) in sample.iter().zip(s0) {
        let now = finger_point(gripper, i, pose, width);
        moved += (now - p0).norm_squared();
        step += (now - finger_point(gripper, i, before, before_width)).norm_squared();
    }
    let n = sample.len().max(1) as Real;
    ((moved / n).sqrt(), (step / n).sqrt())
}

/// Final correspondences at the result: fitting error, coverage, antipodality.
#[allow(clippy::too_many_arguments)]
fn evaluate(
    surface: &ObjectSurface,
    gripper: &Gripper,
    params: &IsfParams,
    pose: Pose,
    width: Real,
    iterations_per_level: Vec<usize>,
    mut stop: StopReason,
    work: &mut Work,
) -> IsfResult {
    let fingers = gripper.fingers().len();
    let sample = gripper.pyramid_level(0);
    correspond(surface, gripper, sample, &pose, width, &mut work.pairs);
    let final_check = filter(gripper, &pose, params, params.distance_gate_m, 0, work);
    if let (Err(reason), true) = (final_check, stop.is_usable()) {
        stop = reason;
    }
    let pairs = &work.pairs;
    let mut patch = vec![Vector3::zeros(); fingers];
    let mut contacts = vec![Vec::new(); fingers];
    let mut sq = 0.0;
    for pr in pairs {
        let f = gripper.surface()[pr.surface as usize].finger;
        patch[f] += pr.nq;
        contacts[f].push(pr.object);
        let p = finger_point(gripper, pr.surface, &pose, width);
        sq += (p - pr.q).dot(&pr.nq).powi(2);
    }
    let patch_normals: Vec<Vector3> = patch
        .iter()
        .map(|n| n.try_normalize(1e-12).unwrap_or_else(Vector3::zeros))
        .collect();
    let approach = pose.rotation * gripper.approach_axis();
    let antipodal = is_antipodal(
        gripper,
        &patch_normals,
        &approach,
        params.min_antipodal_angle_rad,
    );
    if !antipodal && stop.is_usable() {
        stop = StopReason::NotAntipodal;
    }
    let fitting_error = pair_error(gripper, pairs, &pose, width, params.normal_weight_m);
    let per_finger_points = |j: usize| {
        sample
            .iter()
            .filter(|&&i| gripper.surface()[i as usize].finger == j)
            .count()
            .max(1)
    };
    let coverage = (0..fingers)
        .map(|j| contacts[j].len() as Real / per_finger_points(j) as Real)
        .collect();
    let rms_distance_m = if pairs.is_empty() {
        0.0
    } else {
        (sq / pairs.len() as Real).sqrt()
    };
    let contact_width_m = contact_width(gripper, pairs, &pose, width);
    let limit_tol = 1e-6;
    IsfResult {
        scene_from_tool: pose,
        width_m: width,
        contact_width_m,
        width_at_limit: width <= gripper.d_min_m() + limit_tol
            || width >= gripper.d_max_m() - limit_tol,
        fitting_error: if fitting_error.is_finite() {
            fitting_error
        } else {
            Real::MAX
        },
        rms_distance_m,
        coverage,
        patch_normals,
        inlier_pairs: pairs.len(),
        contacts: contacts
            .into_iter()
            .map(|mut c| {
                c.sort_unstable();
                c
            })
            .collect(),
        antipodal,
        iterations_per_level,
        stop,
    }
}

/// The jaw width at which the 90th-percentile pair neither penetrates nor gaps: pair `i`
/// needs `Δ_i = −(p_i − q_i)·n_q / K_i` more width, `K_i = (R·m_i)·n_q`.
fn contact_width(gripper: &Gripper, pairs: &[Pair], pose: &Pose, width: Real) -> Real {
    let mut needed: Vec<Real> = pairs
        .iter()
        .filter_map(|pr| {
            let s = &gripper.surface()[pr.surface as usize];
            let k = (pose.rotation * s.motion).dot(&pr.nq);
            // Pairs whose normal is nearly across the jaw motion say little about the width.
            (k > 0.1)
                .then(|| -(finger_point(gripper, pr.surface, pose, width) - pr.q).dot(&pr.nq) / k)
        })
        .collect();
    if needed.is_empty() {
        return width;
    }
    needed.sort_by(Real::total_cmp);
    let p90 = needed[(needed.len() - 1) * 9 / 10];
    (width + p90).clamp(gripper.d_min_m(), gripper.d_max_m())
}

/// Every pair of opposing fingers (couplings of opposite sign) must have patch normals at least
/// `min_angle` apart, measured across the approach axis: a camera above sees the upper parts
/// of the contact patches, whose normals tilt toward it; what must oppose is their push
/// across the jaw.
fn is_antipodal(
    gripper: &Gripper,
    patch_normals: &[Vector3],
    approach: &Vector3,
    min_angle: Real,
) -> bool {
    let cos_max = min_angle.cos();
    let across: Vec<Vector3> = patch_normals
        .iter()
        .map(|n| {
            (n - approach * n.dot(approach))
                .try_normalize(1e-12)
                .unwrap_or_else(Vector3::zeros)
        })
        .collect();
    let patch_normals = across.as_slice();
    let jaw = gripper.jaw_axis();
    let fingers = gripper.fingers();
    for (a, fa) in fingers.iter().enumerate() {
        for (b, fb) in fingers.iter().enumerate().skip(a + 1) {
            if fa.motion.dot(&jaw) * fb.motion.dot(&jaw) < 0.0
                && patch_normals[a].dot(&patch_normals[b]) > cos_max
            {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The duplicate filter keeps what sorting by (object, distance, surface) and keeping the
    /// first of each object gives, in surface order: on many collisions, equal distances, and
    /// lists of every length up to a few table sizes.
    #[test]
    fn the_closest_pair_of_each_object_point_is_kept_in_surface_order() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (mut slots, mut kept) = (Vec::new(), Vec::new());
        let mut removed = 0;
        for len in 0..300u32 {
            let objects = rng.random_range(1..=len.max(1) * 2);
            let mut pairs: Vec<Pair> = (0..len)
                .map(|i| Pair {
                    surface: 3 * i + rng.random_range(0..3),
                    object: rng.random_range(0..objects) * 7919,
                    // A few distinct values, so that equal distances are common.
                    dist2: f32::from(rng.random_range(0u8..6)) * 1e-6,
                    q: Point3::origin(),
                    nq: Vector3::z(),
                })
                .collect();
            let mut expected = pairs.clone();
            expected.sort_unstable_by(|a, b| {
                a.object
                    .cmp(&b.object)
                    .then(a.dist2.total_cmp(&b.dist2))
                    .then(a.surface.cmp(&b.surface))
            });
            expected.dedup_by(|later, first| later.object == first.object);
            expected.sort_unstable_by_key(|p| p.surface);
            keep_closest_per_object(&mut pairs, &mut slots, &mut kept);
            let key = |p: &Pair| (p.surface, p.object, p.dist2.to_bits());
            let got: Vec<_> = pairs.iter().map(key).collect();
            assert_eq!(
                got,
                expected.iter().map(key).collect::<Vec<_>>(),
                "{len} pairs"
            );
            removed += len as usize - pairs.len();
        }
        assert!(removed > 10_000, "only {removed} duplicates met");
    }

    #[test]
    fn a_surface_is_indexed_on_first_use_and_once() {
        let plane = crate::synthetic::plane(0.01, 0.0, 0.002);
        let surface = ObjectSurface::new(plane.clone()).unwrap();
        assert!(surface.index.get().is_none(), "new indexed the cloud");
        assert_eq!(surface.index().len(), plane.len());
        assert!(std::ptr::eq(surface.index(), surface.index()));
        let kept = surface.select(&[0, 2, 5]);
        assert!(kept.index.get().is_none(), "select indexed the cloud");
        assert_eq!(
            kept.cloud().points(),
            &[plane.points()[0], plane.points()[2], plane.points()[5]]
        );
        assert_eq!(kept.index().nearest(&plane.points()[5]), Some((2, 0.0)));
        // Estimating normals needs the tree, which is kept; a cloud with normals is not indexed.
        let cancel = crate::cancel::Cancel::new();
        let viewpoint = nalgebra::Point3::new(0.0, 0.0, 1.0);
        let bare = PointCloud::new(plane.points().to_vec()).unwrap();
        let estimated = ObjectSurface::with_normals_estimated(bare, 8, viewpoint, &cancel).unwrap();
        assert!(estimated.index.get().is_some());
        let given = ObjectSurface::with_normals_estimated(plane, 8, viewpoint, &cancel).unwrap();
        assert!(given.index.get().is_none());
    }
}
