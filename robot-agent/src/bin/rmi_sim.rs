//! `rmi-sim`: a simulated FANUC controller serving RMI on TCP, for tests and for running the
//! robot agent without a robot.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Parser;
use grasp_agent::rmi::sim::{RmiSim, RmiSimConfig};

/// A simulated FANUC controller (RMI over TCP) with the LR Mate 200iD/7L's kinematics.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// TOML file with any fields of the configuration (flags override it).
    #[arg(long, env = "RMI_SIM_CONFIG")]
    config: Option<PathBuf>,
    /// Where `FRC_Connect` is answered.
    #[arg(long)]
    connect_addr: Option<SocketAddr>,
    /// The session port (0 = any free one).
    #[arg(long)]
    session_port: Option<u16>,
    /// Wall seconds per simulated second (0.01 = 100 times faster).
    #[arg(long)]
    time_scale: Option<f64>,
    /// Drop the connection on receiving the session's Nth instruction.
    #[arg(long)]
    drop_after_instructions: Option<u32>,
    /// Raise an alarm halfway through the instruction with this sequence ID.
    #[arg(long)]
    alarm_during_sequence_id: Option<u32>,
    /// Start with the teach pendant enabled.
    #[arg(long)]
    pendant_enabled: bool,
    /// Start with servo power off.
    #[arg(long)]
    servo_off: bool,
}

fn config(args: &Args) -> anyhow::Result<RmiSimConfig> {
    let mut config: RmiSimConfig = grasp_agent::simulator::load_config(args.config.as_deref())?;
    if let Some(addr) = args.connect_addr {
        config.connect_addr = addr;
    }
    if let Some(port) = args.session_port {
        config.session_port = port;
    }
    if let Some(scale) = args.time_scale {
        config.time_scale = scale;
    }
    if args.drop_after_instructions.is_some() {
        config.faults.drop_after_instructions = args.drop_after_instructions;
    }
    if args.alarm_during_sequence_id.is_some() {
        config.faults.alarm_during_sequence_id = args.alarm_during_sequence_id;
    }
    config.pendant_enabled |= args.pendant_enabled;
    config.servo_ready &= !args.servo_off;
    config.validate()?;
    Ok(config)
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().init();
    let config = config(&Args::parse())?;
    tracing::info!(?config, "effective configuration");
    let sim = RmiSim::start(config).await?;
    println!(
        "rmi-sim connect={} session={}",
        sim.connect_addr(),
        sim.session_addr()
    );
    grasp_agent::simulator::shutdown_signal().await;
    Ok(())
}
