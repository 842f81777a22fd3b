//! The `isf` benchmark: accuracy and latency of single ISF runs.
//!
//! Workload: the default (curved-groove) gripper on a 20 mm pin sampled to ~50k points, started
//! from the known grasp perturbed by a uniform offset of at most 10 mm and a rotation of at most
//! 15° (uniform axis), at a uniform start width. Errors respect the pin's symmetries: pose
//! error is the TCP's distance from the pin axis, angle error the angle between the tool `y`
//! axis and the pin axis.
//!
//! With `--realistic`, the pin lies on a floor and the cloud is what a structured-light sensor
//! gives: jittered (not gridded) sampling every ~0.5 mm of the pin's upper side and the floor
//! around it (a partial view from above), Gaussian noise of σ = each `--noise-mm` value on
//! every coordinate, and normals estimated from the cloud as the server estimates them (its
//! default neighbour count, oriented to a viewpoint 0.5 m above). A run succeeds when it is
//! usable and within 1 mm (TCP from the pin axis) and 2° (tool `y` from the pin axis) of the
//! true grasp. `--floor-declared` fits ISF to what planning keeps when the request declares
//! the floor as its bin's: the points on the bin's surfaces dropped.

use std::time::Instant;

use anyhow::Context;
use grasp_planner::kdtree::PointIndex;
use grasp_planner::math::{Point3, Real, Vector3, perturbed, pose_from_axes, random_in_ball};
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
    /// The pin on a floor, sensor-like sampling and noise, estimated normals, seen from above.
    #[arg(long)]
    realistic: bool,
    /// Noise levels of `--realistic`, σ in mm, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = vec![0.0, 0.1, 0.3], requires = "realistic")]
    noise_mm: Vec<f64>,
    /// With `--realistic`: the floor is declared, as the floor of a bin whose walls lie
    /// outside the scan, and ISF fits what planning keeps of such a cloud: its normals
    /// estimated over the whole scan, then the points on the bin's surfaces dropped.
    #[arg(long, requires = "realistic")]
    floor_declared: bool,
}

/// The bin `--floor-declared` declares: its floor the scan's (z = 0), its walls 50 mm beyond
/// the scanned floor on every side.
fn declared_bin() -> grasp_planner::BinSpec {
    grasp_planner::BinSpec {
        inner_min_m: [-0.1, -0.1, 0.0],
        inner_max_m: [0.1, 0.1, 0.1],
        wall_thickness_m: 0.01,
    }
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
    if args.realistic {
        return run_realistic(args);
    }
    let gripper = catalogue::builtin("default").context("the default gripper is missing")?;
    let cloud = synthetic::cylinder(PIN_RADIUS_M, 0.07, 0.0003, true);
    let object_points = cloud.len();
    let surface = ObjectSurface::new(cloud)?;
    // Indexed before the runs are timed: the first would build the tree.
    let _ = surface.index();
    let truth = pose_from_axes(Point3::origin(), -Vector3::z(), Vector3::x()).context("axes")?;
    let params = IsfParams::default();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);

    let (mut times, mut pose_err, mut angle_err, mut width_err, mut iterations) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut converged, mut usable) = (0usize, 0usize);
    for _ in 0..args.runs {
        let start = perturbed_start(&mut rng, &truth, &gripper);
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

/// One noise level of `--realistic`.
#[derive(Serialize)]
struct RealisticReport {
    noise_mm: f64,
    /// Whether the floor was declared (`--floor-declared`): `object_points` is then what is
    /// left without it.
    floor_declared: bool,
    runs: usize,
    object_points: usize,
    /// Normal estimation and KD-tree build of the cloud, once.
    normals_ms: f64,
    success_fraction: f64,
    usable_fraction: f64,
    median_run_ms: f64,
    p95_run_ms: f64,
    median_iterations: f64,
    median_pose_error_mm: f64,
    median_angle_error_deg: f64,
    /// Runs that ended without a grasp, by why.
    failed_too_few_pairs: usize,
    failed_not_antipodal: usize,
    failed_other: usize,
    /// Usable runs off the true grasp: by more than the pose tolerance (the TCP elsewhere:
    /// on the floor, on the pin's flank), and within it but tilted by more than the angle.
    off_position: usize,
    off_angle: usize,
}

/// Within these of the true grasp a realistic run succeeds.
const SUCCESS_POSE_MM: f64 = 1.0;
const SUCCESS_ANGLE_DEG: f64 = 2.0;
/// Sampling spacing of the realistic cloud, metres (one point per spacing² on average).
const REALISTIC_SPACING_M: Real = 0.0005;

fn run_realistic(args: &Args) -> anyhow::Result<()> {
    let gripper = catalogue::builtin("default").context("the default gripper is missing")?;
    // The pin lies along y on the floor (z = 0); the grasp is from above, across it.
    let truth = pose_from_axes(
        Point3::new(0.0, 0.0, PIN_RADIUS_M),
        -Vector3::z(),
        Vector3::x(),
    )
    .context("axes")?;
    let params = IsfParams::default();
    let mut reports = Vec::new();
    for &sigma_mm in &args.noise_mm {
        anyhow::ensure!(
            sigma_mm.is_finite() && (0.0..=5.0).contains(&sigma_mm),
            "--noise-mm {sigma_mm} is not in [0, 5]"
        );
        let cloud = synthetic::pin_on_floor_scan(
            PIN_RADIUS_M,
            REALISTIC_SPACING_M,
            sigma_mm * 1e-3,
            args.seed,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
        let tn = Instant::now();
        let mut surface = ObjectSurface::with_normals_estimated(
            cloud,
            grasp_proto::convert::DEFAULT_NORMAL_NEIGHBOURS,
            nalgebra::Point3::new(0.0, 0.0, 0.5),
            &grasp_planner::Cancel::new(),
        )?;
        let normals_ms = tn.elapsed().as_secs_f64() * 1e3;
        if args.floor_declared
            && let Some(kept) = grasp_planner::plan::without_bin_surfaces(&surface, &declared_bin())
        {
            surface = kept;
        }
        // Indexed before the runs are timed: the first would build the tree.
        let _ = surface.index();
        let object_points = surface.cloud().len();
        let (mut times, mut pose_err, mut angle_err, mut iterations) =
            (vec![], vec![], vec![], vec![]);
        let (mut usable, mut success) = (0usize, 0usize);
        let (mut too_few, mut not_antipodal, mut other) = (0usize, 0usize, 0usize);
        let (mut off_position, mut off_angle) = (0usize, 0usize);
        for _ in 0..args.runs {
            let start = perturbed_start(&mut rng, &truth, &gripper);
            let t = Instant::now();
            let r = isf(&surface, &gripper, &start, &params)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            iterations.push(r.iterations_per_level.iter().sum::<usize>() as f64);
            if r.stop.is_usable() {
                usable += 1;
                let tcp = r.scene_from_tool.translation.vector;
                let pose = tcp.x.hypot(tcp.z - PIN_RADIUS_M) * 1e3;
                let tool_y = r.scene_from_tool.rotation * Vector3::y();
                let angle = tool_y.dot(&Vector3::y()).abs().min(1.0).acos().to_degrees();
                if pose > SUCCESS_POSE_MM {
                    off_position += 1;
                } else if angle > SUCCESS_ANGLE_DEG {
                    off_angle += 1;
                } else {
                    success += 1;
                }
                pose_err.push(pose);
                angle_err.push(angle);
            } else {
                match r.stop {
                    grasp_planner::StopReason::TooFewCorrespondences { .. } => too_few += 1,
                    grasp_planner::StopReason::NotAntipodal => not_antipodal += 1,
                    _ => other += 1,
                }
            }
        }
        reports.push(RealisticReport {
            noise_mm: sigma_mm,
            floor_declared: args.floor_declared,
            runs: args.runs,
            object_points,
            normals_ms,
            success_fraction: success as f64 / args.runs as f64,
            usable_fraction: usable as f64 / args.runs as f64,
            median_run_ms: quantile(&mut times, 0.5),
            p95_run_ms: quantile(&mut times, 0.95),
            median_iterations: quantile(&mut iterations, 0.5),
            median_pose_error_mm: quantile(&mut pose_err, 0.5),
            median_angle_error_deg: quantile(&mut angle_err, 0.5),
            failed_too_few_pairs: too_few,
            failed_not_antipodal: not_antipodal,
            failed_other: other,
            off_position,
            off_angle,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string(&reports)?);
    } else {
        print_realistic(&reports);
    }
    Ok(())
}

/// The realistic mode's table, one row per noise level.
fn print_realistic(reports: &[RealisticReport]) {
    if reports.iter().any(|r| r.floor_declared) {
        println!("the floor declared: ISF fits the cloud without the bin's surfaces");
    }
    println!(
        "{:>8} {:>6} {:>7} {:>8} {:>7} {:>7} {:>7} {:>8} {:>9} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "noise_mm",
        "runs",
        "points",
        "success",
        "usable",
        "med_ms",
        "p95_ms",
        "pose_mm",
        "angle_deg",
        "iters",
        "few",
        "antip",
        "other",
        "off_pos",
        "off_ang"
    );
    for r in reports {
        println!(
            "{:>8.2} {:>6} {:>7} {:>7.1}% {:>6.1}% {:>7.2} {:>7.2} {:>8.2} {:>9.2} {:>6} {:>7} {:>7} {:>7} {:>7} {:>7}",
            r.noise_mm,
            r.runs,
            r.object_points,
            r.success_fraction * 100.0,
            r.usable_fraction * 100.0,
            r.median_run_ms,
            r.p95_run_ms,
            r.median_pose_error_mm,
            r.median_angle_error_deg,
            r.median_iterations,
            r.failed_too_few_pairs,
            r.failed_not_antipodal,
            r.failed_other,
            r.off_position,
            r.off_angle
        );
    }
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}

/// A start off `truth` by a uniform offset of at most 10 mm and a turn of at most 15°, at a
/// uniform width within the gripper's limits.
fn perturbed_start(
    rng: &mut impl Rng,
    truth: &grasp_planner::math::Pose,
    gripper: &grasp_planner::Gripper,
) -> IsfStart {
    let offset = random_in_ball(rng) * 0.010;
    let rotation = random_in_ball(rng) * 15f64.to_radians();
    IsfStart {
        scene_from_tool: perturbed(truth, offset, rotation),
        width_m: rng.random_range(gripper.d_min_m()..=gripper.d_max_m()),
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
