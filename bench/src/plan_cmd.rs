//! The `plan` benchmark: the planning pipeline on simulated `single`, `light` and `heavy`
//! scenes over several seeds, with physics lift tests of the rank-1 and a random grasp.

use grasp_bench::planning::{Lifts, ScenarioReport, default_parts, preset_name, run_scenario};
use grasp_planner::{Gripper, catalogue};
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
    /// Library parts the bins are filled from, comma-separated, or `all` for the whole
    /// library. The default is the part the default gripper is shaped for.
    #[arg(long, value_delimiter = ',', default_values_t = default_parts())]
    parts: Vec<String>,
    /// The gripper: a built-in name or a gripper TOML file.
    #[arg(long, default_value = "default")]
    gripper: String,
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
        args.parts.clone()
    };
    for name in &parts {
        anyhow::ensure!(
            grasp_sim::parts::template_names().contains(&name.as_str()),
            "unknown part {name:?} in --parts; known parts: {}",
            grasp_sim::parts::template_names().join(", ")
        );
    }
    let lifts = if args.no_lift {
        Lifts::None
    } else if args.lift_all {
        Lifts::Every
    } else {
        Lifts::TopAndRandom
    };
    let mut presets = Vec::new();
    let mut all = Vec::new();
    for preset in [Preset::Single, Preset::Light, Preset::Heavy] {
        let mut rows = Vec::new();
        for seed in 1..=args.seeds {
            eprintln!("plan: {} seed {seed}/{}", preset_name(preset), args.seeds);
            rows.push(run_scenario(preset, seed, &parts, &gripper, args.n, lifts)?);
        }
        presets.push(summarise(preset, &rows));
        all.extend(rows);
    }
    let report = Report {
        n: args.n,
        seeds: args.seeds,
        gripper: gripper.name().to_owned(),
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
        println!(
            "{:<7} {:>6} {:>9} {:>9} {:>7} {:>7} {:>8} {:>6} {:>6} {:>7} {:>7} {:>7}",
            "preset",
            "scenes",
            "first_ms",
            "n_ms",
            "with_n",
            "grasps",
            "isf_runs",
            "coll",
            "reach",
            "lift_1",
            "lift_rn",
            "lift_al"
        );
        let opt = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
        for s in &report.presets {
            println!(
                "{:<7} {:>6} {:>9} {:>9} {:>7} {:>7.1} {:>8.0} {:>6.1} {:>6.1} {:>7} {:>7} {:>7}",
                s.preset,
                s.scenes,
                opt(s.median_time_to_first_ms),
                opt(s.median_time_to_n_ms),
                s.scenes_with_n,
                s.mean_grasps_found,
                s.median_isf_runs,
                s.mean_collision_rejections,
                s.mean_reach_rejections,
                opt(s.lift_success_top1.map(|v| v * 100.0)),
                opt(s.lift_success_random.map(|v| v * 100.0)),
                opt(s.lift_success_all.map(|v| v * 100.0)),
            );
        }
    }
    Ok(())
}

/// A built-in gripper by name, or a gripper TOML file.
pub fn load_gripper(name_or_path: &str) -> anyhow::Result<Gripper> {
    if let Some(g) = catalogue::builtin(name_or_path) {
        return Ok(g);
    }
    let path = std::path::Path::new(name_or_path);
    anyhow::ensure!(
        path.extension().is_some_and(|e| e == "toml"),
        "--gripper {name_or_path:?} is neither a built-in ({}) nor a .toml file",
        catalogue::BUILTIN_NAMES.join(", ")
    );
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("reading --gripper {}: {e}", path.display()))?;
    Gripper::from_toml(&text).map_err(|e| anyhow::anyhow!("--gripper {}: {e}", path.display()))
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
