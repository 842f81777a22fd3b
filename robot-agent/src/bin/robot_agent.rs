//! `robot-agent`: runs the cell described by a TOML file, picking until the bin is empty;
//! `robot-agent export` writes the experience store as JSON lines.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use grasp_agent::camera::Cameras;
use grasp_agent::cell::CellConfig;
use grasp_agent::pick::Agent;
use grasp_agent::sim_cell::SimulatedCell;
use grasp_agent::store::Store;

/// The robot agent: cameras, a FANUC controller over RMI and a Robotiq gripper, picking bin
/// after bin through the grasp planning service.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The cell description (see robot-agent/examples/).
    #[arg(long, env = "ROBOT_AGENT_CONFIG")]
    config: PathBuf,
    /// Capture once, plan and check which grasps the arm reaches, without moving (nor
    /// connecting to the robot or the gripper).
    #[arg(long)]
    dry_run: bool,
    /// Log line format (`json`: one object a line, for log collectors).
    #[arg(long, env = "ROBOT_AGENT_LOG_FORMAT", value_enum, default_value_t = grasp_ops::LogFormat::Text)]
    log_format: grasp_ops::LogFormat,
    /// Log filter, e.g. `info` or `warn,grasp_agent=debug`.
    #[arg(long, env = "ROBOT_AGENT_LOG", default_value = "info")]
    log: String,
    /// Where to serve `/metrics`, `/live` and `/ready` (HTTP) while picking.
    #[arg(
        long,
        env = "ROBOT_AGENT_METRICS_LISTEN",
        default_value = "0.0.0.0:9091"
    )]
    metrics_listen: std::net::SocketAddr,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Writes every attempt in the experience store as one JSON object a line.
    Export {
        /// Where to write (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    grasp_ops::init_logging(&args.log, args.log_format).map_err(anyhow::Error::msg)?;
    let cell = CellConfig::load(&args.config)?;
    if let Some(Command::Export { out }) = args.command {
        let store = Store::open(&cell.store.path)?;
        let count = match out {
            Some(path) => {
                let mut file = std::fs::File::create(&path)
                    .with_context(|| format!("creating {}", path.display()))?;
                store.export(&mut file)?
            }
            None => store.export(&mut std::io::stdout().lock())?,
        };
        eprintln!("exported {count} attempts");
        return Ok(());
    }
    tracing::info!(config = ?cell, "effective cell description");
    // The simulated cell, when described, runs here and is reached over loopback.
    let (sim, rmi_addr, gripper_addr, cameras) = if let Some(sim_config) = &cell.sim {
        let sim = SimulatedCell::start(&cell, sim_config).await?;
        let (rmi, gripper) = (sim.rmi_addr(), sim.gripper_addr());
        let cameras = Cameras::Sim(sim.physics.clone());
        match gripper {
            Some(gripper) => println!("simulated cell: RMI at {rmi}, gripper at {gripper}"),
            None => println!("simulated cell: RMI at {rmi}, the SMC jaw on its I/O"),
        }
        (Some(sim), rmi, gripper, cameras)
    } else {
        let rmi = tokio::net::lookup_host((cell.robot.host.as_str(), cell.robot.rmi_port))
            .await
            .with_context(|| format!("resolving robot.host {}", cell.robot.host))?
            .next()
            .with_context(|| format!("robot.host {} has no address", cell.robot.host))?;
        (None, rmi, cell.gripper.address, Cameras::replay(&cell)?)
    };
    if args.dry_run {
        let mut cameras = cameras;
        let found = grasp_agent::pick::dry_run(&cell, &mut cameras).await?;
        println!(
            "dry run: {} points{}, {} grasps planned in {:.2} s, executable: {:?}{}",
            found.points,
            if found.bin_empty {
                " (the bin is empty)"
            } else {
                ""
            },
            found.planned,
            found.plan_s,
            found.executable,
            found.failure.map(|f| format!(" ({f})")).unwrap_or_default()
        );
        return Ok(());
    }
    let mut agent = Agent::connect(cell, rmi_addr, gripper_addr, cameras).await?;
    let admin = tokio::net::TcpListener::bind(args.metrics_listen)
        .await
        .with_context(|| format!("binding --metrics-listen {}", args.metrics_listen))?;
    println!("admin: http://{}/metrics", admin.local_addr()?);
    tokio::spawn(axum::serve(admin, grasp_ops::router(agent.status())).into_future());
    // SIGTERM or Ctrl-C: finish the pick under way, park, and stop.
    let stop = agent.stop_flag();
    tokio::spawn(async move {
        grasp_agent::simulator::shutdown_signal().await;
        eprintln!("stopping after the pick under way");
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    let summary = agent.run().await?;
    agent.close().await?;
    if let Some(sim) = sim {
        println!(
            "simulated cell: {} parts left in the bin",
            sim.physics.lock().parts_left()
        );
    }
    anyhow::ensure!(
        !matches!(summary.stop, grasp_agent::pick::StopReason::Failures(_)),
        "stopped after {} failed attempts in a row",
        summary.failures
    );
    Ok(())
}
