//! The `isf` benchmark: accuracy and latency of single ISF runs.
//!
//! Workload: the default (curved-groove) gripper on a 20 mm pin sampled to ~50k points, started
//! from the known grasp perturbed by a uniform offset of at most 10 mm and a rotation of at most
//! 15° (uniform axis), at a uniform start width. Errors respect the pin's symmetries: pose
//! error is the TCP's distance from the pin axis, angle error the angle between the tool `y`
//! axis and the pin axis.

use std::time::Instant;

use anyhow::Context;
use grasp_planner::kdtree::PointIndex;
use grasp_planner::math::{Point3, Real, Vector3, perturbed, pose_from_axes};
use grasp_planner::{IsfParams, IsfStart, ObjectSurface, catalogue, isf, synthetic};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Arguments of `grasp-bench isf`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Number of ISF runs.
    #[arg(long, default_value_t = 1000)]
    runs: usize,
    /// Seed of the perturbations.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Serialize)]
struct Report {
    runs: usize,
    object_points: usize,
    finger_points: usize,
    converged_fraction: f64,
    usable_fraction: f64,
    median_run_ms: f64,
    p95_run_ms: f64,
    median_iterations: f64,
    median_pose_error_mm: f64,
    p95_pose_error_mm: f64,
    median_angle_error_deg: f64,
    median_width_error_mm: f64,
    kdtree_points: usize,
    kdtree_build_ms: f64,
    threads: usize,
}

const PIN_RADIUS_M: Real = catalogue::DEFAULT_GROOVE_RADIUS_M;

pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.runs > 0, "--runs must be at least 1");
    let gripper = catalogue::builtin("default").context("the default gripper is missing")?;
    let cloud = synthetic::cylinder(PIN_RADIUS_M, 0.07, 0.0003, true);
    let object_points = cloud.len();
    let surface = ObjectSurface::new(cloud)?;
    let truth = pose_from_axes(Point3::origin(), -Vector3::z(), Vector3::x()).context("axes")?;
    let params = IsfParams::default();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);

    let (mut times, mut pose_err, mut angle_err, mut width_err, mut iterations) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut converged, mut usable) = (0usize, 0usize);
    for _ in 0..args.runs {
        let offset = random_in_ball(&mut rng) * 0.010;
        let rotation = random_in_ball(&mut rng) * 15f64.to_radians();
        let width = rng.random_range(gripper.d_min_m()..=gripper.d_max_m());
        let start = IsfStart {
            scene_from_tool: perturbed(&truth, offset, rotation),
            width_m: width,
        };
        let t = Instant::now();
        let r = isf(&surface, &gripper, &start, &params)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        iterations.push(r.iterations_per_level.iter().sum::<usize>() as f64);
        converged += usize::from(r.stop == grasp_planner::StopReason::Converged);
        if r.stop.is_usable() {
            usable += 1;
            let tcp = r.scene_from_tool.translation.vector;
            pose_err.push(tcp.x.hypot(tcp.z) * 1e3);
            let tool_y = r.scene_from_tool.rotation * Vector3::y();
            angle_err.push(tool_y.dot(&Vector3::y()).abs().min(1.0).acos().to_degrees());
            width_err.push((r.contact_width_m - 2.0 * PIN_RADIUS_M).abs() * 1e3);
        }
    }

    // KD-tree build on a 200k-point cloud: a bin-sized plane of jittered points.
    let big: Vec<nalgebra::Point3<f32>> = (0..200_000)
        .map(|_| {
            nalgebra::Point3::new(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.2..0.2),
                rng.random_range(0.0..0.01),
            )
        })
        .collect();
    let mut builds = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        let index = PointIndex::build(&big);
        builds.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(index.len());
    }

    let report = Report {
        runs: args.runs,
        object_points,
        finger_points: gripper.surface().len(),
        converged_fraction: converged as f64 / args.runs as f64,
        usable_fraction: usable as f64 / args.runs as f64,
        median_run_ms: quantile(&mut times, 0.5),
        p95_run_ms: quantile(&mut times, 0.95),
        median_iterations: quantile(&mut iterations, 0.5),
        median_pose_error_mm: quantile(&mut pose_err, 0.5),
        p95_pose_error_mm: quantile(&mut pose_err, 0.95),
        median_angle_error_deg: quantile(&mut angle_err, 0.5),
        median_width_error_mm: quantile(&mut width_err, 0.5),
        kdtree_points: big.len(),
        kdtree_build_ms: quantile(&mut builds, 0.5),
        threads: rayon_threads(),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let value = serde_json::to_value(&report)?;
        if let Some(map) = value.as_object() {
            for (k, v) in map {
                println!("{k:<24} {v}");
            }
        }
    }
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}

/// A uniform sample of the unit ball.
fn random_in_ball(rng: &mut impl Rng) -> Vector3 {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if v.norm_squared() <= 1.0 {
            return v;
        }
    }
}

/// The `q` quantile (nearest rank) of the values; NaN when there are none.
fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    values[((values.len() - 1) as f64 * q).round() as usize]
}
