//! `gripper-sim`: a simulated Robotiq 2F gripper serving its registers on Modbus TCP.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;
use grasp_agent::gripper::RobotiqModel;
use grasp_agent::gripper::robotiq::RegisterMap;
use grasp_agent::gripper::sim::{GripperSim, GripperSimConfig};

/// A simulated Robotiq 2F-85 / 2F-140 on Modbus TCP.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// TOML file with any fields of the configuration (flags override it).
    #[arg(long, env = "GRIPPER_SIM_CONFIG")]
    config: Option<PathBuf>,
    /// Where to serve Modbus TCP.
    #[arg(long)]
    addr: Option<SocketAddr>,
    /// The model's stroke in millimetres: 85 or 140.
    #[arg(long)]
    stroke_mm: Option<u32>,
    /// Serve the blocks at the Modbus RTU addresses (1000 and 2000) instead of 0.
    #[arg(long)]
    rtu_addresses: bool,
    /// Wall seconds per simulated second.
    #[arg(long)]
    time_scale: Option<f64>,
    /// An object of this width between the fingers at start, metres.
    #[arg(long)]
    object_width_m: Option<f64>,
}

fn config(args: &Args) -> anyhow::Result<GripperSimConfig> {
    let mut config: GripperSimConfig = grasp_agent::simulator::load_config(args.config.as_deref())?;
    if let Some(addr) = args.addr {
        config.addr = addr;
    }
    if let Some(stroke_mm) = args.stroke_mm {
        config.model = RobotiqModel::from_stroke_mm(stroke_mm)
            .with_context(|| format!("--stroke-mm {stroke_mm}: expected 85 or 140"))?;
    }
    if args.rtu_addresses {
        config.registers = RegisterMap::RTU;
    }
    if let Some(scale) = args.time_scale {
        config.time_scale = scale;
    }
    config.validate()?;
    Ok(config)
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().init();
    let args = Args::parse();
    let config = config(&args)?;
    tracing::info!(?config, "effective configuration");
    let sim = GripperSim::start(config).await?;
    if let Some(width_m) = args.object_width_m {
        sim.set_object_width_m(Some(width_m));
    }
    println!("gripper-sim modbus={}", sim.addr());
    grasp_agent::simulator::shutdown_signal().await;
    Ok(())
}
