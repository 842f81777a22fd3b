//! The `clear` benchmark: the clutter-removal protocol ([`grasp_bench::clear`]) for every
//! gripper, part set and preset asked for, the planner beside the naive top-down baseline.

use grasp_bench::clear::{ClearReport, ClearSettings, Picker, clear_bin};
use grasp_bench::planning::{load_gripper, part_set, preset_from_name};
use serde::Serialize;

/// Arguments of `grasp-bench clear`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Grippers: built-in names or gripper TOML files, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = grasp_planner::catalogue::BUILTIN_NAMES.map(String::from))]
    grippers: Vec<String>,
    /// Part sets the bins are filled from, comma-separated. A set is `all` (the whole
    /// library), `everyday` (its everyday objects: a mug, a bottle, a carton and a toy car),
    /// or library part names joined by `+`, e.g. `pin_d20+tube_d20`.
    #[arg(long, value_delimiter = ',', default_values_t = ["pin_d20".to_owned(), "all".to_owned()])]
    part_sets: Vec<String>,
    /// Presets, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = ["light".to_owned(), "heavy".to_owned()])]
    presets: Vec<String>,
    /// Bins per gripper, part set and preset (seeds `--first-seed` onward).
    #[arg(long, default_value_t = 2)]
    seeds: u64,
    /// The first scene seed.
    #[arg(long, default_value_t = 1)]
    first_seed: u64,
    /// Grasps the planner is asked for each round (the rank-1 is executed).
    #[arg(long, default_value_t = 10)]
    n: usize,
    /// Execution error: each executed grasp is off by a uniform offset of at most this, mm.
    #[arg(long, default_value_t = 0.0)]
    execution_noise_mm: f64,
    /// Execution error: each executed grasp is turned by at most this, degrees.
    #[arg(long, default_value_t = 0.0)]
    execution_noise_deg: f64,
    /// Skip the naive top-down baseline.
    #[arg(long)]
    no_naive: bool,
}

/// One gripper × part set × preset, over its seeds.
#[derive(Serialize)]
struct Summary {
    gripper: String,
    part_set: String,
    preset: String,
    bins: usize,
    parts: usize,
    excluded: usize,
    /// Parts that fit the jaw within the approach cone (see `ClearReport::fit_within_cone`).
    fit_within_cone: usize,
    attempts: usize,
    success_rate: Option<f64>,
    cleared_fraction: Option<f64>,
    /// Of the parts in `fit_within_cone`, the share lifted out.
    cleared_within_cone_fraction: Option<f64>,
    approach_collisions: usize,
    nothing_grasped: usize,
    slipped: usize,
    median_plan_ms: Option<f64>,
    naive_success_rate: Option<f64>,
    naive_cleared_fraction: Option<f64>,
    /// `cleared_fraction / naive_cleared_fraction`.
    cleared_vs_naive: Option<f64>,
}

#[derive(Serialize)]
struct Report {
    execution_noise_mm: f64,
    execution_noise_deg: f64,
    summaries: Vec<Summary>,
    bins: Vec<ClearReport>,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.seeds > 0, "--seeds must be at least 1");
    anyhow::ensure!(args.n > 0, "--n must be at least 1");
    for (flag, v, max) in [
        ("--execution-noise-mm", args.execution_noise_mm, 50.0),
        ("--execution-noise-deg", args.execution_noise_deg, 45.0),
    ] {
        anyhow::ensure!(
            v.is_finite() && (0.0..=max).contains(&v),
            "{flag} {v} is not in [0, {max}]"
        );
    }
    let settings = ClearSettings {
        n: args.n,
        execution_noise_m: args.execution_noise_mm * 1e-3,
        execution_noise_rad: args.execution_noise_deg.to_radians(),
        ..ClearSettings::default()
    };
    let presets = args
        .presets
        .iter()
        .map(|p| preset_from_name(p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let part_sets = args
        .part_sets
        .iter()
        .map(|set| Ok((set, part_set(set)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let pickers: &[Picker] = if args.no_naive {
        &[Picker::Planner]
    } else {
        &[Picker::Planner, Picker::Naive]
    };
    let (mut summaries, mut bins) = (Vec::new(), Vec::new());
    for name in &args.grippers {
        let gripper = load_gripper(name)?;
        for (set, parts) in &part_sets {
            for &preset in &presets {
                let mut rows = Vec::new();
                for seed in args.first_seed..args.first_seed + args.seeds {
                    for &picker in pickers {
                        let row = clear_bin(
                            picker,
                            preset,
                            seed,
                            parts,
                            &gripper,
                            &settings,
                            &mut |line| {
                                eprintln!("clear: {} {set} {picker:?} {line}", gripper.name());
                            },
                        )?;
                        rows.push(row);
                    }
                }
                summaries.push(summarise(gripper.name(), set, &rows));
                bins.extend(rows);
            }
        }
    }
    let report = Report {
        execution_noise_mm: args.execution_noise_mm,
        execution_noise_deg: args.execution_noise_deg,
        summaries,
        bins,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report.summaries);
    }
    Ok(())
}

fn summarise(gripper: &str, part_set: &str, rows: &[ClearReport]) -> Summary {
    let of = |picker| rows.iter().filter(move |r| r.picker == picker);
    let rate = |picker, f: fn(&ClearReport) -> (usize, usize)| {
        let (num, den) = of(picker)
            .map(f)
            .fold((0, 0), |(a, b), (x, y)| (a + x, b + y));
        (den > 0).then(|| num as f64 / den as f64)
    };
    let planner: Vec<&ClearReport> = of(Picker::Planner).collect();
    let sum = |f: fn(&ClearReport) -> usize| planner.iter().map(|r| f(r)).sum::<usize>();
    let mut plan_ms: Vec<f64> = planner
        .iter()
        .flat_map(|r| r.plan_ms.iter().copied())
        .collect();
    plan_ms.sort_by(f64::total_cmp);
    let cleared = rate(Picker::Planner, |r| (r.cleared_fitting, r.fitting()));
    let naive_cleared = rate(Picker::Naive, |r| (r.cleared_fitting, r.fitting()));
    Summary {
        gripper: gripper.to_owned(),
        part_set: part_set.to_owned(),
        preset: rows.first().map(|r| r.preset.clone()).unwrap_or_default(),
        bins: planner.len(),
        parts: sum(|r| r.parts),
        excluded: sum(|r| r.excluded),
        fit_within_cone: sum(|r| r.fit_within_cone),
        attempts: sum(|r| r.attempts),
        success_rate: rate(Picker::Planner, |r| (r.successes, r.attempts)),
        cleared_fraction: cleared,
        cleared_within_cone_fraction: rate(Picker::Planner, |r| {
            (r.cleared_within_cone, r.fit_within_cone)
        }),
        approach_collisions: sum(|r| r.approach_collisions),
        nothing_grasped: sum(|r| r.nothing_grasped),
        slipped: sum(|r| r.slipped),
        median_plan_ms: (!plan_ms.is_empty()).then(|| plan_ms[(plan_ms.len() - 1) / 2]),
        naive_success_rate: rate(Picker::Naive, |r| (r.successes, r.attempts)),
        naive_cleared_fraction: naive_cleared,
        cleared_vs_naive: match (cleared, naive_cleared) {
            (Some(a), Some(b)) if b > 0.0 => Some(a / b),
            _ => None,
        },
    }
}

fn print_table(summaries: &[Summary]) {
    println!(
        "{:<8} {:<8} {:<6} {:>5} {:>6} {:>5} {:>5} {:>6} {:>8} {:>8} {:>8} {:>6} {:>6} {:>6} {:>8} {:>8} {:>8} {:>7}",
        "gripper",
        "parts",
        "preset",
        "bins",
        "parts",
        "excl",
        "cone",
        "tries",
        "success",
        "cleared",
        "clr_cone",
        "appr",
        "empty",
        "slip",
        "plan_ms",
        "nv_succ",
        "nv_clear",
        "vs_nv"
    );
    let pct = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{:.0}%", v * 100.0));
    let num = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1}"));
    for s in summaries {
        println!(
            "{:<8} {:<8} {:<6} {:>5} {:>6} {:>5} {:>5} {:>6} {:>8} {:>8} {:>8} {:>6} {:>6} {:>6} {:>8} {:>8} {:>8} {:>7}",
            s.gripper,
            s.part_set,
            s.preset,
            s.bins,
            s.parts,
            s.excluded,
            s.fit_within_cone,
            s.attempts,
            pct(s.success_rate),
            pct(s.cleared_fraction),
            pct(s.cleared_within_cone_fraction),
            s.approach_collisions,
            s.nothing_grasped,
            s.slipped,
            num(s.median_plan_ms),
            pct(s.naive_success_rate),
            pct(s.naive_cleared_fraction),
            num(s.cleared_vs_naive),
        );
    }
}
