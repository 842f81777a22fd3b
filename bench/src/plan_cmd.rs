//! The `plan` benchmark: the planning pipeline on simulated `single`, `light` and `heavy`
//! scenes over several seeds, with physics lift tests of the rank-1 and a random grasp.

use grasp_bench::planning::{
    Lifts, ScenarioReport, default_parts, load_gripper, preset_name, run_scenario,
};
use grasp_sim::Preset;
use serde::Serialize;

/// Arguments of `grasp-bench plan`.
#[derive(clap::Args)]
#[expect(
    clippy::struct_excessive_bools,
    reason = "command-line switches, each independent of the others"
)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Scenes per preset (seeds 1..=N).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Grasps wanted per plan (N).
    #[arg(long, default_value_t = 10)]
    n: usize,
    /// Skip the physics lift tests.
    #[arg(long, conflicts_with = "lift_all")]
    no_lift: bool,
    /// Lift-test every returned grasp, not only the rank-1 and a random one (about ten times
    /// the lift time): adds the mean lift success over all returned grasps.
    #[arg(long)]
    lift_all: bool,
    /// Print each scenario as well as the summaries.
    #[arg(long)]
    scenarios: bool,
    /// Library parts the bins are filled from, comma-separated (`everyday` stands for the
    /// library's everyday objects), or `all` for the whole library. The default is the part
    /// the default gripper is shaped for.
    #[arg(long, value_delimiter = ',', default_values_t = default_parts())]
    parts: Vec<String>,
    /// The gripper: a built-in name or a gripper TOML file.
    #[arg(long, default_value = "default")]
    gripper: String,
    /// The explorer: `baseline` (the bandit) or `learned` (needs `--model`).
    #[arg(long, default_value = "baseline", value_parser = ["baseline", "learned"])]
    mode: String,
    /// The learned explorer's model (from `grasp-train train`), for `--mode learned`;
    /// the default is the shipped model of the gripper, `models/GRIPPER.onnx`.
    #[arg(long)]
    model: Option<std::path::PathBuf>,
    /// The first scene seed (seeds `--first-seed` to `--first-seed` + `--seeds` − 1).
    #[arg(long, default_value_t = 1)]
    first_seed: u64,
    /// Presets to run, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = ["single".to_owned(), "light".to_owned(), "heavy".to_owned()])]
    presets: Vec<String>,
}

#[derive(Serialize)]
struct Summary {
    preset: String,
    scenes: usize,
    median_points: f64,
    median_time_to_first_ms: Option<f64>,
    median_time_to_n_ms: Option<f64>,
    scenes_with_n: usize,
    mean_grasps_found: f64,
    median_isf_runs: f64,
    /// ISF runs over all scenes per grasp returned over all scenes.
    isf_runs_per_grasp: Option<f64>,
    /// Mean grasps per scene whose start the learned explorer proposed.
    mean_learned_grasps: f64,
    mean_collision_rejections: f64,
    mean_reach_rejections: f64,
    lift_success_top1: Option<f64>,
    lift_success_random: Option<f64>,
    /// Mean over scenes of the fraction of returned grasps that lift (with `--lift-all`).
    #[serde(skip_serializing_if = "Option::is_none")]
    lift_success_all: Option<f64>,
    median_scene_ms: f64,
}

#[derive(Serialize)]
struct Report {
    n: usize,
    seeds: u64,
    gripper: String,
    mode: String,
    parts: Vec<String>,
    threads: usize,
    presets: Vec<Summary>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    scenarios: Vec<ScenarioReport>,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.seeds > 0, "--seeds must be at least 1");
    anyhow::ensure!(args.n > 0, "--n must be at least 1");
    let gripper = load_gripper(&args.gripper)?;
    let parts: Vec<String> = if args.parts.iter().any(|p| p == "all") {
        Vec::new()
    } else {
        let mut parts = Vec::new();
        for set in &args.parts {
            parts.extend(grasp_bench::planning::part_set(set)?);
        }
        parts
    };
    let lifts = if args.no_lift {
        Lifts::None
    } else if args.lift_all {
        Lifts::Every
    } else {
        Lifts::TopAndRandom
    };
    let model = load_model(args, &gripper)?;
    let mut presets = Vec::new();
    let mut all = Vec::new();
    for name in &args.presets {
        let preset = grasp_bench::planning::preset_from_name(name)?;
        let mut rows = Vec::new();
        for seed in args.first_seed..args.first_seed + args.seeds {
            eprintln!(
                "plan: {} seed {seed} ({} of {})",
                preset_name(preset),
                seed - args.first_seed + 1,
                args.seeds
            );
            rows.push(run_scenario(
                preset,
                seed,
                &parts,
                &gripper,
                args.n,
                lifts,
                model.as_ref(),
            )?);
        }
        presets.push(summarise(preset, &rows));
        all.extend(rows);
    }
    let report = Report {
        n: args.n,
        seeds: args.seeds,
        gripper: gripper.name().to_owned(),
        mode: args.mode.clone(),
        parts: if parts.is_empty() {
            vec!["all".to_owned()]
        } else {
            parts
        },
        threads: std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
        presets,
        scenarios: if args.scenarios { all } else { Vec::new() },
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

fn print_table(report: &Report) {
    println!(
        "{:<7} {:>6} {:>9} {:>9} {:>7} {:>7} {:>8} {:>9} {:>6} {:>6} {:>7} {:>7} {:>7}",
        "preset",
        "scenes",
        "first_ms",
        "n_ms",
        "with_n",
        "grasps",
        "isf_runs",
        "runs/gr",
        "coll",
        "reach",
        "lift_1",
        "lift_rn",
        "lift_al"
    );
    let opt = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
    for s in &report.presets {
        println!(
            "{:<7} {:>6} {:>9} {:>9} {:>7} {:>7.1} {:>8.0} {:>9} {:>6.1} {:>6.1} {:>7} {:>7} {:>7}",
            s.preset,
            s.scenes,
            opt(s.median_time_to_first_ms),
            opt(s.median_time_to_n_ms),
            s.scenes_with_n,
            s.mean_grasps_found,
            s.median_isf_runs,
            opt(s.isf_runs_per_grasp),
            s.mean_collision_rejections,
            s.mean_reach_rejections,
            opt(s.lift_success_top1.map(|v| v * 100.0)),
            opt(s.lift_success_random.map(|v| v * 100.0)),
            opt(s.lift_success_all.map(|v| v * 100.0)),
        );
    }
}

/// The learned explorer's model for `--mode learned` (`--model`, or the gripper's shipped
/// model), checked to be the gripper's; `None` for the baseline.
fn load_model(
    args: &Args,
    gripper: &grasp_planner::Gripper,
) -> anyhow::Result<Option<grasp_learned::Model>> {
    if args.mode != "learned" {
        return Ok(None);
    }
    let path = args.model.clone().unwrap_or_else(|| {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(format!("{}.onnx", gripper.name()))
    });
    let model = grasp_learned::Model::load(&path)
        .map_err(|e| anyhow::anyhow!("--model {}: {e}", path.display()))?;
    anyhow::ensure!(
        model.info().gripper == gripper.name(),
        "--model {} was trained for gripper {:?}, not {:?}",
        path.display(),
        model.info().gripper,
        gripper.name()
    );
    Ok(Some(model))
}

fn summarise(preset: Preset, rows: &[ScenarioReport]) -> Summary {
    let n = rows.len() as f64;
    let fraction = |f: fn(&ScenarioReport) -> Option<bool>| {
        let v: Vec<bool> = rows.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| v.iter().filter(|&&b| b).count() as f64 / v.len() as f64)
    };
    Summary {
        preset: preset_name(preset).to_owned(),
        scenes: rows.len(),
        median_points: median(rows.iter().map(|r| r.points as f64).collect()).unwrap_or(0.0),
        median_time_to_first_ms: median(rows.iter().filter_map(|r| r.time_to_first_ms).collect()),
        median_time_to_n_ms: median(rows.iter().filter_map(|r| r.time_to_n_ms).collect()),
        scenes_with_n: rows.iter().filter(|r| r.time_to_n_ms.is_some()).count(),
        mean_grasps_found: rows.iter().map(|r| r.grasps_found as f64).sum::<f64>() / n,
        median_isf_runs: median(rows.iter().map(|r| r.isf_runs as f64).collect()).unwrap_or(0.0),
        isf_runs_per_grasp: {
            let grasps: usize = rows.iter().map(|r| r.grasps_found).sum();
            let runs: usize = rows.iter().map(|r| r.isf_runs).sum();
            (grasps > 0).then(|| runs as f64 / grasps as f64)
        },
        mean_learned_grasps: rows.iter().map(|r| r.learned_grasps as f64).sum::<f64>() / n,
        mean_collision_rejections: rows
            .iter()
            .map(|r| r.collision_rejections as f64)
            .sum::<f64>()
            / n,
        mean_reach_rejections: rows.iter().map(|r| r.reach_rejections as f64).sum::<f64>() / n,
        lift_success_top1: fraction(|r| r.lift_top1),
        lift_success_random: fraction(|r| r.lift_random),
        lift_success_all: {
            let per_scene: Vec<f64> = rows
                .iter()
                .filter(|r| !r.lift_by_rank.is_empty())
                .map(|r| {
                    r.lift_by_rank.iter().filter(|&&b| b).count() as f64
                        / r.lift_by_rank.len() as f64
                })
                .collect();
            (!per_scene.is_empty()).then(|| per_scene.iter().sum::<f64>() / per_scene.len() as f64)
        },
        median_scene_ms: median(rows.iter().map(|r| r.scene_ms).collect()).unwrap_or(0.0),
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[(v.len() - 1) / 2])
}
