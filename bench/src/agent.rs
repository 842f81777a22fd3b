//! The `agent` benchmark: the robot agent picking simulated bins at the simulators' real
//! motion speeds (`time_scale = 1`), through a planning server in this process over loopback
//! gRPC, the RMI and Modbus simulators on loopback and the physics cell behind them. Reports
//! picks per hour, success rate (parts delivered per attempt), cycle and plan times, per bin
//! and over all bins.

use std::time::Duration;

use anyhow::Context;
use grasp_agent::camera::Cameras;
use grasp_agent::cell::CellConfig;
use grasp_agent::pick::Agent;
use grasp_agent::sim_cell::SimulatedCell;
use grasp_agent::store::Outcome;
use grasp_bench::planning::preset_from_name;
use serde::Serialize;

use crate::serve::percentile;

/// The cell the benchmark runs: the example simulated cell.
const SIM_CELL: &str = include_str!("../../robot-agent/examples/sim-cell.toml");

/// Arguments of `grasp-bench agent`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// How full each bin starts: `light` or `heavy`.
    #[arg(long, default_value = "heavy")]
    preset: String,
    /// Bins (seeds 1..=N), each picked until empty, `--max-picks`, or the agent stops.
    #[arg(long, default_value_t = 2)]
    bins: u64,
    /// Picks per bin (0: until the bin is empty).
    #[arg(long, default_value_t = 8)]
    max_picks: u32,
    /// Wall seconds per simulated second of motion (1: real speed; smaller runs faster and
    /// overstates picks per hour).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Wait for each plan's ranked result (`PlanGrasps`) instead of moving on the first
    /// streamed grasp.
    #[arg(long)]
    unary: bool,
    /// Library parts, comma-separated (empty: the example cell's).
    #[arg(long, value_delimiter = ',')]
    parts: Vec<String>,
}

/// One bin.
#[derive(Debug, Serialize)]
struct BinReport {
    seed: u64,
    parts_at_start: usize,
    picks: u32,
    attempts: u32,
    failures: u32,
    faults: u32,
    plans: u32,
    elapsed_s: f64,
    picks_per_hour: f64,
    stop: String,
    /// Why attempts failed, one entry each.
    failure_causes: Vec<String>,
}

#[derive(Debug, Serialize)]
struct Report {
    preset: String,
    streaming: bool,
    time_scale: f64,
    bins: Vec<BinReport>,
    picks: u32,
    attempts: u32,
    success_rate: f64,
    picks_per_hour: f64,
    cycle_p50_s: f64,
    plan_p50_s: f64,
    plan_p95_s: f64,
    execute_p50_s: f64,
}

/// Runs the benchmark and prints its report.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let report = runtime.block_on(measure(args))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

async fn measure(args: &Args) -> anyhow::Result<Report> {
    let preset = preset_from_name(&args.preset)?;
    anyhow::ensure!(
        args.time_scale.is_finite() && args.time_scale >= 0.0,
        "--time-scale {} must be 0 or more",
        args.time_scale
    );
    let server = start_server().await?;
    let store_dir = std::env::temp_dir().join(format!("grasp-bench-agent-{}", std::process::id()));
    std::fs::create_dir_all(&store_dir)
        .with_context(|| format!("creating {}", store_dir.display()))?;
    let (mut bins, mut cycles, mut plans, mut executes) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for seed in 1..=args.bins {
        let mut cell: CellConfig = toml::from_str(SIM_CELL)?;
        cell.server.endpoints = vec![format!("http://{}", server.0)];
        cell.server.stream_plans = !args.unary;
        cell.picking.max_picks = args.max_picks;
        cell.store.path = store_dir.join(format!("bin-{seed}.sqlite"));
        for suffix in ["", "-wal", "-shm"] {
            let _ = std::fs::remove_file(format!("{}{suffix}", cell.store.path.display()));
        }
        let sim = cell
            .sim
            .as_mut()
            .context("the example cell has no [sim] section")?;
        sim.preset = preset;
        sim.seed = seed;
        sim.time_scale = args.time_scale;
        if !args.parts.is_empty() {
            sim.parts.clone_from(&args.parts);
        }
        cell.validate()?;
        let sim_config = cell.sim.clone().context("no [sim]")?;
        let sim = SimulatedCell::start(&cell, &sim_config).await?;
        let parts_at_start = sim.physics.lock().parts_left();
        eprintln!("bin {seed}: {parts_at_start} parts");
        let cameras = Cameras::Sim(sim.physics.clone());
        let mut agent = Agent::connect(cell, sim.rmi_addr(), sim.gripper_addr(), cameras).await?;
        let summary = agent.run().await?;
        let attempts = agent.store().attempts()?;
        agent.close().await?;
        // A cycle: from the first attempt after a delivery to the next delivery.
        let mut cycle_start = None;
        for a in &attempts {
            plans.push(a.plan_s);
            if let Some(e) = a.execute_s {
                executes.push(e);
            }
            let start = *cycle_start.get_or_insert(a.started_unix_s - a.plan_s);
            if a.outcome == Outcome::Success {
                if let Some(end) = a.finished_unix_s {
                    cycles.push(end - start);
                }
                cycle_start = None;
            }
        }
        bins.push(BinReport {
            seed,
            parts_at_start,
            picks: summary.picks,
            attempts: summary.attempts,
            failures: summary.failures,
            faults: summary.faults,
            plans: summary.plans,
            elapsed_s: summary.elapsed_s,
            picks_per_hour: per_hour(summary.picks, summary.elapsed_s),
            stop: format!("{:?}", summary.stop),
            failure_causes: attempts
                .iter()
                .filter(|a| a.outcome != Outcome::Success)
                .filter_map(|a| a.cause.clone())
                .collect(),
        });
    }
    let _ = std::fs::remove_dir_all(&store_dir);
    let picks: u32 = bins.iter().map(|b| b.picks).sum();
    let attempts: u32 = bins.iter().map(|b| b.attempts).sum();
    let elapsed: f64 = bins.iter().map(|b| b.elapsed_s).sum();
    let median = |v: &mut Vec<f64>, q: f64| if v.is_empty() { 0.0 } else { percentile(v, q) };
    Ok(Report {
        preset: args.preset.clone(),
        streaming: !args.unary,
        time_scale: args.time_scale,
        picks,
        attempts,
        success_rate: if attempts == 0 {
            0.0
        } else {
            f64::from(picks) / f64::from(attempts)
        },
        picks_per_hour: per_hour(picks, elapsed),
        cycle_p50_s: median(&mut cycles, 0.5),
        plan_p50_s: median(&mut plans, 0.5),
        plan_p95_s: median(&mut plans, 0.95),
        execute_p50_s: median(&mut executes, 0.5),
        bins,
    })
}

fn per_hour(picks: u32, elapsed_s: f64) -> f64 {
    if elapsed_s > 0.0 {
        f64::from(picks) * 3600.0 / elapsed_s
    } else {
        0.0
    }
}

/// A planning server in this process on a free loopback port; stops when the returned
/// sender is dropped.
async fn start_server() -> anyhow::Result<(std::net::SocketAddr, tokio::sync::oneshot::Sender<()>)>
{
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let config = grasp_server::Config {
        listen: "127.0.0.1:0".parse()?,
        metrics_listen: "127.0.0.1:0".parse()?,
        ..grasp_server::Config::default()
    };
    tokio::spawn(grasp_server::run(
        config,
        move |b| {
            let _ = bound_tx.send(b);
        },
        async move {
            let _ = stop_rx.await;
        },
    ));
    let bound = tokio::time::timeout(Duration::from_secs(30), bound_rx)
        .await
        .context("the planning server did not start in 30 s")??;
    Ok((bound.grpc, stop))
}

fn print_table(r: &Report) {
    println!(
        "agent on {} bins ({}, time scale {}):",
        r.preset,
        if r.streaming {
            "streaming plans"
        } else {
            "unary plans"
        },
        r.time_scale
    );
    println!(
        "{:>5} {:>6} {:>6} {:>9} {:>7} {:>6} {:>9} {:>8}  stop",
        "seed", "parts", "picks", "attempts", "faults", "plans", "elapsed", "picks/h"
    );
    for b in &r.bins {
        println!(
            "{:>5} {:>6} {:>6} {:>9} {:>7} {:>6} {:>8.1}s {:>8.0}  {}",
            b.seed,
            b.parts_at_start,
            b.picks,
            b.attempts,
            b.faults,
            b.plans,
            b.elapsed_s,
            b.picks_per_hour,
            b.stop
        );
        for cause in &b.failure_causes {
            println!("        failed: {cause}");
        }
    }
    println!(
        "all: {} picks in {} attempts (success {:.0} %), {:.0} picks/h; cycle p50 {:.2} s, plan p50 {:.3} s (p95 {:.3} s), pick motion p50 {:.2} s",
        r.picks,
        r.attempts,
        r.success_rate * 100.0,
        r.picks_per_hour,
        r.cycle_p50_s,
        r.plan_p50_s,
        r.plan_p95_s,
        r.execute_p50_s
    );
}
