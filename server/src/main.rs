//! `grasp-server`: serves `grasp.v1.GraspPlanner` with zero configuration (gRPC on
//! 0.0.0.0:50051, metrics on :9090, the built-in gripper catalogue). `--help` lists the
//! flags; each has a `GRASP_*` environment variable.

use clap::Parser;
use grasp_server::config::Config;
use std::io::Write;

fn main() -> anyhow::Result<()> {
    let config = Config::parse();
    config.validate()?;
    grasp_ops::init_logging(&config.log, config.log_format).map_err(anyhow::Error::msg)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(grasp_server::run(
        config,
        |bound| {
            // One machine-readable line on stdout, for scripts and tests that bind port 0.
            let mut out = std::io::stdout();
            let _ = writeln!(out, "listening grpc={} admin={}", bound.grpc, bound.admin);
            let _ = out.flush();
        },
        grasp_server::shutdown_signal(),
    ))
}
