//! Where ISF starts: the [`Explorer`] seam and the paper's baseline explorer, [`Bandit`].
//!
//! An explorer proposes a batch of ISF starts, each tagged with an *arm* (a cluster, an image
//! region: whatever the explorer learns over), and is told each start's outcome, in proposal
//! order, before it proposes the next batch. The planner owns everything else: running ISF,
//! the checks, the grasp set, the ranking.
//!
//! **Adding an explorer** (e.g. the learned region proposer, in a crate of its own that
//! depends on `grasp-planner`): implement [`Explorer`] on a type built from the prepared
//! [`Scene`] (the cloud and its KD-tree, the gripper, the request, the region of interest,
//! the declared bin's points), make starts with [`start_at`] (it turns a scene-frame approach
//! and jaw direction into a start in the gripper's own tool axes), and call
//! [`super::plan_with_explorer`] with its constructor. A network that scores image regions
//! renders the scene with `crate::render`, proposes its top peaks as starts (one arm per
//! peak), and can wrap a [`Bandit`] to fall back on when its proposals stop paying, tagging
//! each start's [`Proposal::source`] so the grasps say which explorer found them.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::collision::BinSpec;
use crate::gripper::Gripper;
use crate::isf::{IsfStart, ObjectSurface};
use crate::kmeans::kmeans;
use crate::math::{Point3, Pose, Real, Rotation, Vector3, pose_from_axes};

use super::local::LocalPart;
use super::neighbours::Neighbours;
use super::select::SameGrasp;
use super::{Grasp, PlanError, PlanRequest};

/// The prepared scene every explorer and the evaluation share.
pub struct Scene<'a> {
    /// The cloud and its KD-tree, without the declared bin's own surfaces (see
    /// [`without_bin_surfaces`]).
    pub surface: &'a ObjectSurface,
    /// The gripper.
    pub gripper: &'a Gripper,
    /// The request (validated).
    pub request: &'a PlanRequest,
    /// Indices into `surface`'s cloud of the points inside the region of interest,
    /// ascending; never empty.
    pub region: Vec<usize>,
    /// When planning must end: the earlier of the time budget's end and the caller's
    /// deadline. An explorer stops proposing once it has passed (see [`Scene::out_of_time`]).
    pub stop_at: Option<Instant>,
    /// Each cloud point's neighbours, asked of the KD-tree once for the whole plan.
    pub(crate) neighbours: Neighbours<'a>,
}

impl<'a> Scene<'a> {
    /// Cuts the region of interest from `surface` (the bin's surfaces already dropped: see
    /// [`without_bin_surfaces`]) and builds its KD-tree.
    pub(super) fn prepare(
        surface: &'a ObjectSurface,
        gripper: &'a Gripper,
        request: &'a PlanRequest,
        stop_at: Option<Instant>,
    ) -> Result<Self, PlanError> {
        let points = surface.cloud().points();
        let region: Vec<usize> = (0..points.len())
            .filter(|&i| {
                request
                    .region
                    .as_ref()
                    .is_none_or(|r| r.contains(&points[i]))
            })
            .collect();
        if region.is_empty() {
            return Err(PlanError::EmptyRegion);
        }
        // Built here, once, rather than by whichever parallel run needs it first.
        let neighbours = Neighbours::new(surface.index(), points);
        Ok(Self {
            surface,
            gripper,
            request,
            region,
            stop_at,
            neighbours,
        })
    }

    /// Whether planning's time is up (the budget or the caller's deadline).
    #[must_use]
    pub fn out_of_time(&self) -> bool {
        self.stop_at.is_some_and(|t| Instant::now() >= t)
    }
}

/// `surface` without its points within 4 mm of `bin`'s floor or walls (inside the bin): what
/// planning fits to and checks as cloud points when the request declares that bin. `None`
/// when no point lies there. There is nothing to grasp on the bin, the bin is checked exactly
/// as boxes rather than as noisy points, and ISF must not fit a finger to its floor; in a bin
/// scan these points are most of the cloud, so the scene's KD-tree is built over the rest.
#[must_use]
pub fn without_bin_surfaces(surface: &ObjectSurface, bin: &BinSpec) -> Option<ObjectSurface> {
    let points = surface.cloud().points();
    let keep: Vec<usize> = (0..points.len())
        .filter(|&i| !near_bin_surface(bin, &points[i]))
        .collect();
    (keep.len() < points.len()).then(|| surface.select(&keep))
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

/// The [`Proposal::source`] of the learned explorer's starts (crate `grasp-learned`), named
/// here so the wire can count the grasps it found.
pub const LEARNED_EXPLORER: &str = "learned";

/// One ISF start an explorer proposes.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposal {
    /// Where ISF starts.
    pub start: IsfStart,
    /// The arm or region it came from; reported back with its outcome and on its grasp.
    pub arm: usize,
    /// The explorer that proposed it, e.g. `"bandit"`; reported on its grasp.
    pub source: &'static str,
}

/// What became of one ISF run.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// ISF found no usable fit (no surface, poor fit, a part wider than the jaw opens or
    /// thinner than it closes, the fingers on two parts).
    FitFailed,
    /// The fit collides along the pick, even backed off.
    Collision {
        /// Whether it hit the declared bin (otherwise cloud points).
        bin: bool,
    },
    /// Outside the approach cone, the workspace or the robot's reach.
    Unreachable,
    /// A grasp.
    Accepted(Box<Grasp>),
}

/// What an explorer is told of one of its proposals.
#[derive(Debug, Clone, Copy)]
pub struct Feedback<'a> {
    /// What became of the run.
    pub outcome: &'a Outcome,
    /// For an accepted grasp: whether it is the same grasp as one already found.
    pub duplicate: bool,
    /// The run's regret ([`Regret::of`]).
    pub regret: Real,
}

/// Regret of a run's outcome, in `[0, 1]`, lower is better (the bandit's loss).
#[derive(Debug, Clone, Copy)]
pub struct Regret;

// The order the bandit relies on: a failure costs more than a collision, a collision more than
// a duplicate, a duplicate more than a reach failure, and that more than any new grasp.
const _: () = assert!(
    Regret::FIT_FAILED > Regret::COLLISION
        && Regret::COLLISION > Regret::DUPLICATE
        && Regret::DUPLICATE > Regret::UNREACHABLE
        && Regret::UNREACHABLE > Regret::NEW_GRASP_PER_SCORE
);

impl Regret {
    /// ISF found no usable fit.
    pub const FIT_FAILED: Real = 1.0;
    /// The fit collides.
    pub const COLLISION: Real = 0.8;
    /// A grasp already found: it adds nothing, so an arm that keeps finding the same grasp
    /// yields to the others.
    pub const DUPLICATE: Real = 0.7;
    /// Out of reach.
    pub const UNREACHABLE: Real = 0.6;
    /// A new grasp's regret is this times `1 − score`.
    pub const NEW_GRASP_PER_SCORE: Real = 0.5;

    /// The regret of `outcome`; `duplicate` says whether an accepted grasp was one already
    /// found.
    #[must_use]
    pub fn of(outcome: &Outcome, duplicate: bool) -> Real {
        match outcome {
            Outcome::FitFailed => Self::FIT_FAILED,
            Outcome::Collision { .. } => Self::COLLISION,
            Outcome::Unreachable => Self::UNREACHABLE,
            Outcome::Accepted(_) if duplicate => Self::DUPLICATE,
            Outcome::Accepted(g) => Self::NEW_GRASP_PER_SCORE * (1.0 - g.score),
        }
    }
}

/// Where ISF starts: proposes starts, learns from their outcomes.
pub trait Explorer {
    /// Appends up to `count` starts to `out`. `accepted` holds the distinct grasps found so
    /// far (to steer away from them). Appending none ends planning
    /// ([`super::PlanStop::Exhausted`]).
    fn propose(
        &mut self,
        scene: &Scene<'_>,
        accepted: &[Grasp],
        count: usize,
        out: &mut Vec<Proposal>,
    );

    /// Told once per proposal, in proposal order, after the whole batch was evaluated.
    fn record(&mut self, proposal: &Proposal, feedback: &Feedback<'_>);
}

/// The baseline explorer (Fan et al., Sec. III-A): the region of interest split into `K`
/// clusters by k-means, each cluster an arm of a bandit.
///
/// A pull of arm `k` starts ISF at the cluster's medoid (first pull) or at a random member
/// point (later pulls; up to [`Bandit::ANCHOR_TRIES`] draws for one not over a grasp already
/// found). The start reads the part around the anchor (its smooth segment, `local.rs`): the
/// approach tilted at random within half the cone; the jaw across the part's main axis on
/// [`Bandit::ACROSS_FRACTION`] of the starts, along it on [`Bandit::ALONG_FRACTION`] (both
/// jittered by up to [`Bandit::ALIGNED_JITTER_RAD`]), at a random roll otherwise, and the
/// part's other axis when the drawn direction is wider than the stroke; the TCP at the middle
/// of the part's extent across the jaw, at the height of its flanks; the jaw
/// [`Bandit::START_MARGIN_M`] wider than that extent on each side. A part wider than the
/// stroke every way, and an anchor on a face seen edge-on, count as a failed pull without
/// running ISF; with too few points
/// around to read a part, the start is the paper's (the TCP half the reference width below
/// the anchor, the jaw fully open, at a random roll). The next arm minimises the lower
/// confidence bound `mean_regret_k − c·√(2·ln(n + 1) / n_k)` (`c` =
/// [`Bandit::EXPLORATION`], unvisited arms first): arms with low [`Regret`] are pulled more,
/// a high-regret arm's weight falls, and the bound keeps exploring. Within a batch, arms
/// already chosen count as pulls of average outcome, which keeps a batch spread.
#[derive(Debug, Clone)]
pub struct Bandit {
    rng: ChaCha8Rng,
    arms: Vec<Arm>,
    /// Scratch space of the local part's segment growing, one flag per cloud point.
    seen: Vec<bool>,
}

#[derive(Debug, Clone, Default)]
struct Arm {
    /// Cloud indices of the cluster's (thinned) members.
    members: Vec<usize>,
    /// The member nearest the cluster's centre.
    medoid: usize,
    pulls: usize,
    regret_sum: Real,
}

impl Bandit {
    /// The exploration weight `c` of the lower confidence bound.
    pub const EXPLORATION: Real = 0.3;
    /// Draws of a later pull's anchor before it settles for a point over a known grasp.
    pub const ANCHOR_TRIES: usize = 4;
    /// k-means runs on at most about this many points of the region (every `n`-th point).
    pub const CLUSTERING_POINTS: usize = 4000;
    /// Lloyd iterations of k-means.
    pub const CLUSTERING_ITERATIONS: usize = 30;
    /// Fraction of starts with the jaw across the local part's main axis.
    pub const ACROSS_FRACTION: f64 = 0.55;
    /// Fraction of starts with the jaw along the main axis (the rest at random roll).
    pub const ALONG_FRACTION: f64 = 0.2;
    /// How much wider than the part's extent a start opens the jaw, each side, metres.
    pub const START_MARGIN_M: Real = 0.004;
    /// Anchors a pull may find nothing to start at (a part wider than the stroke, a face seen
    /// edge-on), per start proposed, before the batch ends short.
    pub const MAX_TOO_WIDE_PER_START: usize = 4;
    /// Jitter of an aligned jaw about the approach, radians either way.
    pub const ALIGNED_JITTER_RAD: Real = 10.0 * std::f64::consts::PI / 180.0;

    /// Clusters the scene's region of interest; randomness from the request's seed.
    #[must_use]
    pub fn new(scene: &Scene<'_>) -> Self {
        let points = scene.surface.cloud().points();
        let mut rng = ChaCha8Rng::seed_from_u64(scene.request.seed);
        let stride = scene.region.len().div_ceil(Self::CLUSTERING_POINTS).max(1);
        let thinned: Vec<usize> = scene.region.iter().copied().step_by(stride).collect();
        let thinned_points: Vec<nalgebra::Point3<f32>> =
            thinned.iter().map(|&i| points[i]).collect();
        let clusters = kmeans(
            &thinned_points,
            scene.request.clusters,
            Self::CLUSTERING_ITERATIONS,
            &mut rng,
        );
        let mut arms: Vec<Arm> = vec![Arm::default(); clusters.centres.len()];
        for (k, &label) in clusters.labels.iter().enumerate() {
            arms[label].members.push(thinned[k]);
        }
        for (arm, c) in arms.iter_mut().zip(&clusters.centres) {
            let dist2 = |i: usize| (points[i].cast::<f64>() - c).norm_squared();
            arm.medoid = arm
                .members
                .iter()
                .copied()
                .min_by(|&a, &b| dist2(a).total_cmp(&dist2(b)))
                .unwrap_or(thinned[0]);
        }
        Self {
            rng,
            arms,
            seen: Vec::new(),
        }
    }

    /// The start of a pull at `anchor`, as the type's docs say, or `None` when the part
    /// there is wider than the stroke in every direction tried or the anchor is on a face
    /// seen edge-on. (The paper samples the
    /// orientation at random and opens the jaw fully; putting the jaw across the local part,
    /// a little wider than it, at its flanks, saves most of the runs that would close along an
    /// elongated part or be captured by a neighbour or the floor.)
    fn start_pose(&mut self, scene: &Scene<'_>, anchor: usize) -> Option<IsfStart> {
        let (request, rng) = (scene.request, &mut self.rng);
        let dir = request.approach.direction;
        let tilt = rng.random_range(0.0..=0.5 * request.approach.max_tilt_rad);
        let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
        let ortho = any_perpendicular(&dir);
        let tilt_axis =
            Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(dir), azimuth) * ortho;
        let approach =
            Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(tilt_axis), tilt) * dir;
        let about_approach = |angle: Real| {
            Rotation::from_axis_angle(&nalgebra::Unit::new_normalize(approach), angle)
        };
        let choice = rng.random_range(0.0..1.0);
        let jitter = rng.random_range(-Self::ALIGNED_JITTER_RAD..=Self::ALIGNED_JITTER_RAD);
        let roll = rng.random_range(0.0..std::f64::consts::PI);
        let random_jaw = about_approach(roll) * any_perpendicular(&approach);
        start_near(scene, anchor, approach, &mut self.seen, |axes| match axes {
            Some([_, across]) if choice < Self::ACROSS_FRACTION => about_approach(jitter) * across,
            Some([along, _]) if choice < Self::ACROSS_FRACTION + Self::ALONG_FRACTION => {
                about_approach(jitter) * along
            }
            _ => random_jaw,
        })
    }

    /// A random member of `arm`, preferring one that is not over a grasp already found: up
    /// to [`Bandit::ANCHOR_TRIES`] draws, keeping the first more than the same-grasp distance
    /// from every accepted TCP across that grasp's approach (a start there would most likely
    /// converge onto the same grasp again).
    fn fresh_anchor(&mut self, scene: &Scene<'_>, arm: usize, accepted: &[Grasp]) -> usize {
        let points = scene.surface.cloud().points();
        let members = &self.arms[arm].members;
        let mut pick = members[self.rng.random_range(0..members.len())];
        for _ in 1..Self::ANCHOR_TRIES {
            if !over_known_grasp(&points[pick].cast::<Real>(), accepted) {
                break;
            }
            pick = members[self.rng.random_range(0..members.len())];
        }
        pick
    }
}

impl Explorer for Bandit {
    fn propose(
        &mut self,
        scene: &Scene<'_>,
        accepted: &[Grasp],
        count: usize,
        out: &mut Vec<Proposal>,
    ) {
        let mut virtual_pulls = vec![0usize; self.arms.len()];
        let (start_len, mut too_wide) = (out.len(), 0);
        // Reading the part around each anchor costs milliseconds on a dense cloud: a batch
        // ends short when the time is up.
        while out.len() - start_len < count
            && too_wide < count * Self::MAX_TOO_WIDE_PER_START
            && !scene.out_of_time()
        {
            let k = choose_arm(&self.arms, &virtual_pulls);
            let anchor = if self.arms[k].pulls + virtual_pulls[k] == 0 {
                self.arms[k].medoid
            } else {
                self.fresh_anchor(scene, k, accepted)
            };
            let Some(start) = self.start_pose(scene, anchor) else {
                // Nothing to start here: a failed pull, without running ISF.
                too_wide += 1;
                let arm = &mut self.arms[k];
                arm.pulls += 1;
                arm.regret_sum += Regret::FIT_FAILED;
                continue;
            };
            virtual_pulls[k] += 1;
            out.push(Proposal {
                start,
                arm: k,
                source: "bandit",
            });
        }
    }

    fn record(&mut self, proposal: &Proposal, feedback: &Feedback<'_>) {
        let arm = &mut self.arms[proposal.arm];
        arm.pulls += 1;
        arm.regret_sum += feedback.regret;
    }
}

/// The arm with the lowest lower confidence bound on its mean regret; unvisited arms first.
/// `virtual_pulls[k]` counts arm `k`'s pulls in the batch being proposed: outcomes not yet
/// known, counted at the arm's mean (or a neutral 0.5 if it has none).
fn choose_arm(arms: &[Arm], virtual_pulls: &[usize]) -> usize {
    let total: usize =
        arms.iter().map(|a| a.pulls).sum::<usize>() + virtual_pulls.iter().sum::<usize>();
    let mut best = (0, Real::INFINITY);
    for (k, a) in arms.iter().enumerate() {
        let n = a.pulls + virtual_pulls[k];
        let bound = if n == 0 {
            Real::NEG_INFINITY
        } else {
            let mean = if a.pulls == 0 {
                0.5
            } else {
                a.regret_sum / a.pulls as Real
            };
            mean - Bandit::EXPLORATION * (2.0 * ((total + 1) as Real).ln() / n as Real).sqrt()
        };
        if bound < best.1 {
            best = (k, bound);
        }
    }
    best.0
}

/// The start policy at cloud point `anchor` for a tool moving along `approach` (unit), shared
/// by the explorers that choose only where to start (the bandit, the training survey, and the
/// learned explorer where its model is unsure; where it is sure, [`start_below`]): it reads
/// the part around the anchor (its smooth segment, `local.rs`) and puts the jaw along the
/// first of `jaw` (given the part's main and second axes, or `None` when too few points are
/// around to read a part), the part's second axis and its main axis that the stroke spans; the
/// TCP at the middle of the part's extent that way, at the height of its flanks; the jaw
/// [`Bandit::START_MARGIN_M`] wider than that extent on each side. With no part to read, the
/// start is the paper's: the TCP half the reference width below the anchor, the jaw fully
/// open, along `jaw(None)`. `None`: the part is wider than the stroke every way tried, or the
/// anchor is on a face seen edge-on. `seen` is scratch space, all false between calls.
pub fn start_near(
    scene: &Scene<'_>,
    anchor: usize,
    approach: Vector3,
    seen: &mut Vec<bool>,
    jaw: impl FnOnce(Option<[Vector3; 2]>) -> Vector3,
) -> Option<IsfStart> {
    let g = scene.gripper;
    let Some(part) = LocalPart::around(scene, anchor, approach, seen) else {
        let anchor_point = scene.surface.cloud().points()[anchor].cast::<f64>();
        let tcp = anchor_point + approach * (0.5 * g.d0_m());
        return Some(start_at(g, tcp, approach, jaw(None), g.d_max_m()));
    };
    if part.edge_on() {
        return None;
    }
    let (along, across) = (part.axis(0), part.axis(1));
    let first = jaw(Some([along, across]));
    // The chosen direction, then the part's two axes: the first the jaw spans.
    [first, across, along].iter().find_map(|dir| {
        let span = part.across(dir, g.d_max_m())?;
        (span.extent_m < g.d_max_m()).then(|| {
            let width =
                (span.extent_m + 2.0 * Bandit::START_MARGIN_M).clamp(g.d_min_m(), g.d_max_m());
            start_at(g, span.centre, approach, *dir, width)
        })
    })
}

/// The start for a jaw whose direction and opening are already known (the learned explorer's
/// model predicts both), read from no part: the opening `width_m` within the stroke; the
/// part's extent taken as that opening less [`Bandit::START_MARGIN_M`] each side, as
/// [`start_near`] opens the jaw; the TCP half that extent below `top` (the part's highest
/// point there) along `approach` (unit), and at least the least flank depth `start_near`
/// uses: the middle of a round part's section, and ISF fits the rest. Reading the part around
/// a start ([`start_near`]) costs milliseconds on a dense cloud; this costs nothing.
#[must_use]
pub fn start_below(
    gripper: &Gripper,
    top: Point3,
    approach: Vector3,
    jaw: Vector3,
    width_m: Real,
) -> IsfStart {
    let width = width_m.clamp(gripper.d_min_m(), gripper.d_max_m());
    let extent = (width - 2.0 * Bandit::START_MARGIN_M).max(0.0);
    let depth = (0.5 * extent).max(LocalPart::MIN_FLANK_DEPTH_M);
    start_at(gripper, top + approach * depth, approach, jaw, width)
}

/// Whether scene point `p` lies within the same-grasp distance of an accepted grasp's TCP,
/// measured across that grasp's approach: a start there would most likely converge onto the
/// same grasp again.
#[must_use]
pub fn over_known_grasp(p: &Point3, accepted: &[Grasp]) -> bool {
    accepted.iter().any(|g| {
        let d = p - Point3::from(g.scene_from_tool.translation.vector);
        (d - g.approach * d.dot(&g.approach)).norm() < SameGrasp::DISTANCE_M
    })
}

/// An ISF start with the TCP at `tcp`, the gripper's approach axis along `approach` and its
/// jaw axis along the part of `jaw` perpendicular to it (both scene frame), the jaw at
/// `width_m`. The tool's own axes come from the gripper, so a spec that names other axes
/// gets the same start, turned.
#[must_use]
pub fn start_at(
    gripper: &Gripper,
    tcp: Point3,
    approach: Vector3,
    jaw: Vector3,
    width_m: Real,
) -> IsfStart {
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
        width_m,
    }
}

fn any_perpendicular(v: &Vector3) -> Vector3 {
    let other = if v.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    v.cross(&other).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm(pulls: usize, regret_sum: Real) -> Arm {
        Arm {
            pulls,
            regret_sum,
            ..Arm::default()
        }
    }

    #[test]
    fn a_start_below_a_top_puts_the_tcp_half_the_part_down_with_the_jaw_open_as_given() {
        let g = crate::catalogue::builtin("default").expect("built-in");
        let (d_min, d_max) = (g.d_min_m(), g.d_max_m());
        let top = Point3::new(0.1, 0.2, 0.05);
        let (approach, jaw) = (-Vector3::z(), Vector3::x());
        let margin = Bandit::START_MARGIN_M;
        // (asked width, width expected, depth of the TCP below the top expected)
        let cases = [
            // A 20 mm part: the TCP 10 mm down, at the middle of a 20 mm pin's section.
            (0.020 + 2.0 * margin, 0.020 + 2.0 * margin, 0.010),
            // A thin part: no shallower than the least flank depth.
            (d_min, d_min, LocalPart::MIN_FLANK_DEPTH_M),
            // Beyond the stroke either way: the width is clamped, the depth follows it.
            (1.0, d_max, 0.5 * (d_max - 2.0 * margin)),
            (0.0, d_min, LocalPart::MIN_FLANK_DEPTH_M),
        ];
        for (asked, width, depth) in cases {
            let start = start_below(&g, top, approach, jaw, asked);
            assert!(
                (start.width_m - width).abs() < 1e-12,
                "{asked}: {}",
                start.width_m
            );
            let tcp = Point3::from(start.scene_from_tool.translation.vector);
            assert!(
                (tcp - (top + approach * depth)).norm() < 1e-12,
                "{asked}: {tcp}"
            );
            let r = start.scene_from_tool.rotation;
            assert!((r * g.approach_axis() - approach).norm() < 1e-9);
            assert!((r * g.jaw_axis()).cross(&jaw).norm() < 1e-9);
        }
    }

    #[test]
    fn unvisited_arms_come_first() {
        let arms = [arm(3, 0.3), arm(0, 0.0), arm(1, 0.9)];
        assert_eq!(choose_arm(&arms, &[0, 0, 0]), 1);
        // Once pulled in this batch, an arm is no longer unvisited.
        assert_ne!(choose_arm(&arms, &[0, 1, 0]), 1);
    }

    #[test]
    fn low_regret_arms_are_preferred_at_equal_pulls() {
        let arms = [arm(10, 9.0), arm(10, 1.0), arm(10, 5.0)];
        assert_eq!(choose_arm(&arms, &[0, 0, 0]), 1);
    }

    #[test]
    fn the_bound_keeps_exploring_a_rarely_pulled_arm() {
        // Arm 0: mean 0.3 over 100 pulls; arm 1: mean 0.5 over 2 pulls. The bonus of the
        // rarely pulled arm outweighs its worse mean.
        let arms = [arm(100, 30.0), arm(2, 1.0)];
        assert_eq!(choose_arm(&arms, &[0, 0]), 1);
        // With as many pulls, the better mean wins.
        let arms = [arm(100, 30.0), arm(100, 50.0)];
        assert_eq!(choose_arm(&arms, &[0, 0]), 0);
    }

    #[test]
    fn virtual_pulls_spread_a_batch() {
        // Equal arms: each virtual pull lowers that arm's exploration bonus, so a batch of
        // three pulls visits all three.
        let arms = [arm(5, 2.5), arm(5, 2.5), arm(5, 2.5)];
        let mut virtual_pulls = [0usize; 3];
        for _ in 0..3 {
            let k = choose_arm(&arms, &virtual_pulls);
            virtual_pulls[k] += 1;
        }
        assert_eq!(virtual_pulls, [1, 1, 1]);
    }
}
