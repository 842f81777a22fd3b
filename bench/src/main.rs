//! `grasp-bench`: measures the planner and prints the figures (a table, or one JSON object
//! with `--json`). Every workload is generated from a seed, so runs are comparable.

mod agent;
mod clear_cmd;
mod isf;
mod load;
mod plan_cmd;
mod replicas;
mod serve;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "grasp-bench",
    about = "Measure the grasp planner and print the figures"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Single ISF runs from perturbed starts on seeded synthetic objects, and KD-tree build time.
    Isf(isf::Args),
    /// The planning pipeline on simulated single/light/heavy scenes, with physics lift tests.
    Plan(plan_cmd::Args),
    /// The clutter-removal protocol in the sim's physics: plan, pick the rank-1 grasp, take
    /// out what was lifted, re-scan, until the bin is empty, no grasp is found or two picks
    /// fail in a row; every gripper, part set and preset, beside a naive top-down baseline.
    Clear(clear_cmd::Args),
    /// End-to-end `PlanGrasps` latency over gRPC on loopback for heavy scenes, and the
    /// decode + KD-tree floor measured in the same run; with `--replicas N`, throughput with
    /// 1 and N replica processes through the balancing client.
    Serve(serve::Args),
    /// The server under load, as a separate process: a short deadline on heavy clouds, then
    /// goodput, shed latency and peak memory with few and with many clients against few
    /// plan slots.
    Load(load::Args),
    /// The robot agent picking simulated bins at the simulators' real motion speeds through
    /// a planning server over loopback: picks per hour, success rate, cycle and plan times.
    Agent(agent::Args),
    /// One replica process of `serve --replicas` and `load` (serves until stdin closes).
    #[command(hide = true)]
    Replica(replicas::ReplicaArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Isf(args) => isf::run(&args),
        Command::Plan(args) => plan_cmd::run(&args),
        Command::Clear(args) => clear_cmd::run(&args),
        Command::Serve(args) => serve::run(&args),
        Command::Load(args) => load::run(&args),
        Command::Agent(args) => agent::run(&args),
        Command::Replica(args) => replicas::serve_replica(&args),
    }
}
