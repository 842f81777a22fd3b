//! `grasp-server`: serves `grasp.v1.GraspPlanner` with zero configuration (gRPC on
//! 0.0.0.0:50051, metrics on :9090, the built-in gripper catalogue). `--help` lists the
//! flags; each has a `GRASP_*` environment variable.

use clap::Parser;
use grasp_server::config::{Config, LogFormat};
use std::io::Write;

fn main() -> anyhow::Result<()> {
    let config = Config::parse();
    config.validate()?;
    let filter: tracing_subscriber::filter::Targets = config.log.parse()?;
    {
        use tracing_subscriber::layer::SubscriberExt;
        use tracing_subscriber::util::SubscriberInitExt;
        let registry = tracing_subscriber::registry().with(filter);
        // Colour only for a person at a terminal: a log file or collector gets plain text.
        let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
        let layer = tracing_subscriber::fmt::layer()
            .with_writer(std::io::stderr)
            .with_ansi(ansi);
        match config.log_format {
            LogFormat::Json => registry.with(layer.json()).init(),
            LogFormat::Text => registry.with(layer).init(),
        }
    }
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
