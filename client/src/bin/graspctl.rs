//! `graspctl`: talk to a grasp-server from the shell.
//!
//! `graspctl plan --cloud scene.ply --gripper default --n 10 [--json] [--png out.png]`,
//! `graspctl grippers`, `graspctl validate FILE.toml`, `graspctl health`; `--endpoint` takes
//! one or more servers (URLs, `host:port`, or `dns://name:port`) and balances over them.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use grasp_client::{ClientConfig, ClientTls, GraspClient, cloud_file, gripper_arg};
use grasp_planner::BinSpec;
use grasp_proto::v1;
use serde_json::json;

#[derive(Parser)]
#[command(
    name = "graspctl",
    about = "Client for the grasp planning service",
    version
)]
struct Cli {
    /// Server endpoint(s), comma-separated; calls are balanced over all of them (fewest in
    /// flight first; a failed one is skipped for a while; plans are retried on another within
    /// the deadline). Each is a URL (`http://host:port`, `https://` with `--tls-ca`;
    /// `host:port` takes the scheme from `--tls-ca`) or
    /// `dns://name:port`: every address the name resolves to (a Kubernetes headless
    /// Service), resolved again every few seconds.
    #[arg(
        long = "endpoint",
        env = "GRASP_ENDPOINT",
        value_delimiter = ',',
        default_value = "127.0.0.1:50051",
        global = true
    )]
    endpoints: Vec<String>,
    /// Deadline of each call, seconds.
    #[arg(long, default_value_t = 10.0, global = true)]
    deadline_s: f64,
    /// Print JSON instead of a table.
    #[arg(long, global = true)]
    json: bool,
    /// Speak TLS, trusting the server certificates these PEM CA certificates signed
    /// (endpoints are then `https://`).
    #[arg(long, env = "GRASP_TLS_CA", global = true)]
    tls_ca: Option<PathBuf>,
    /// This client's PEM certificate, for a server that requires one (mutual TLS); with
    /// `--tls-key` and `--tls-ca`.
    #[arg(long, env = "GRASP_TLS_CERT", global = true, requires_all = ["tls_key", "tls_ca"])]
    tls_cert: Option<PathBuf>,
    /// The private key of `--tls-cert`.
    #[arg(long, env = "GRASP_TLS_KEY", global = true, requires_all = ["tls_cert", "tls_ca"])]
    tls_key: Option<PathBuf>,
    /// The name the server's certificate must carry, when it is not the endpoint's host.
    #[arg(long, env = "GRASP_TLS_DOMAIN", global = true, requires = "tls_ca")]
    tls_domain: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
#[expect(
    clippy::large_enum_variant,
    reason = "the command line, parsed once per process"
)]
enum Command {
    /// Plan grasps on a cloud file (.ply or .pcd, metres) and print them ranked.
    Plan {
        /// The cloud.
        #[arg(long)]
        cloud: PathBuf,
        /// A catalogue name or a gripper TOML file.
        #[arg(long, default_value = "default")]
        gripper: String,
        /// Number of grasps.
        #[arg(long, default_value_t = 10)]
        n: u32,
        /// Seed of the start sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Most ISF runs (0: the server's default).
        #[arg(long, default_value_t = 0)]
        max_isf_runs: u32,
        /// The bin, so that grasps hitting it are rejected: inner min x,y,z, inner max x,y,z
        /// and wall thickness, metres (7 comma-separated numbers).
        #[arg(long, value_parser = parse_bin, allow_hyphen_values = true, conflicts_with = "cell")]
        bin: Option<[f64; 7]>,
        /// The bin from a robot agent's cell description (its `[bin]`), instead of `--bin`.
        #[arg(long)]
        cell: Option<PathBuf>,
        /// Draw the grasps over a top view of the cloud into this PNG.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Name of the frame the cloud's points are in; the reply's poses are in it too.
        #[arg(long, default_value = "base")]
        frame: String,
        /// Clearance every gripper body keeps from the cloud on the approach and from the
        /// bin, millimetres (the server's default, 2 mm, when unset).
        #[arg(long)]
        clearance_mm: Option<f64>,
        /// The robot's position error, millimetres: grasps stay clear under it.
        #[arg(long, default_value_t = 0.0)]
        execution_error_mm: f64,
        /// The robot's angle error, degrees: grasps stay clear under it.
        #[arg(long, default_value_t = 0.0)]
        execution_error_deg: f64,
    },
    /// List the server's grippers.
    Grippers,
    /// Validate a gripper: a TOML file here, with the validator the server runs (no server
    /// needed), or a catalogue name on the server.
    Validate {
        /// The file or name.
        gripper: String,
    },
    /// Ask the server's health service.
    Health {
        /// Service to ask about ("" = the whole server).
        #[arg(long, default_value = "")]
        service: String,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("graspctl: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli)) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("graspctl: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[expect(
    clippy::too_many_lines,
    reason = "one match arm per subcommand, each a few lines of calls"
)]
async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        cli.deadline_s.is_finite() && cli.deadline_s > 0.0,
        "--deadline-s must be a positive number of seconds"
    );
    if let Command::Validate { gripper } = &cli.command
        && is_gripper_file(gripper)
    {
        return validate_file(gripper, cli.json);
    }
    let tls = match &cli.tls_ca {
        Some(ca) => {
            let mut tls =
                ClientTls::from_files(ca, cli.tls_cert.as_deref(), cli.tls_key.as_deref())?;
            tls.domain.clone_from(&cli.tls_domain);
            Some(tls)
        }
        None => None,
    };
    let config = ClientConfig {
        endpoints: cli.endpoints.clone(),
        deadline: Duration::from_secs_f64(cli.deadline_s),
        tls,
        ..ClientConfig::default()
    };
    let client = GraspClient::connect(&config).await?;
    match cli.command {
        Command::Plan {
            cloud,
            gripper,
            n,
            seed,
            max_isf_runs,
            bin,
            cell,
            png,
            frame,
            clearance_mm,
            execution_error_mm,
            execution_error_deg,
        } => {
            let points = cloud_file::read_cloud(&cloud)
                .with_context(|| format!("reading {}", cloud.display()))?;
            anyhow::ensure!(!points.is_empty(), "{}: no finite points", cloud.display());
            let request = v1::PlanGraspsRequest {
                cloud: Some(grasp_proto::convert::encode_cloud(&points, &frame)),
                gripper: Some(gripper_arg(&gripper)?),
                max_grasps: n,
                seed,
                max_isf_runs,
                bin: match (bin, cell) {
                    (Some(b), _) => Some(BinSpec {
                        inner_min_m: [b[0], b[1], b[2]],
                        inner_max_m: [b[3], b[4], b[5]],
                        wall_thickness_m: b[6],
                    }),
                    (None, Some(path)) => Some(cell_bin(&path)?),
                    (None, None) => None,
                }
                .map(|b| grasp_proto::convert::to_bin_spec(&b)),
                clearance_m: clearance_mm.map(|mm| mm * 1e-3),
                execution_error: (execution_error_mm != 0.0 || execution_error_deg != 0.0).then(
                    || v1::ExecutionError {
                        position_m: execution_error_mm * 1e-3,
                        angle_rad: execution_error_deg.to_radians(),
                    },
                ),
                ..Default::default()
            };
            let reply = client.plan(request).await?;
            if let Some(path) = &png {
                grasp_client::render::write_png(path, &points, &reply.grasps)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            if cli.json {
                println!("{}", serde_json::to_string_pretty(&plan_json(&reply))?);
            } else {
                print_table(&reply);
            }
        }
        Command::Grippers => {
            let reply = client.list_grippers(false).await?;
            if cli.json {
                let list: Vec<_> = reply.grippers.iter().map(info_json).collect();
                println!(
                    "{}",
                    serde_json::to_string_pretty(
                        &json!({ "default": reply.default_gripper, "grippers": list })
                    )?
                );
            } else {
                println!(
                    "{:<12} {:>8} {:>8} {:>8} {:>7} {:>7} {:>5}  description",
                    "name", "min mm", "max mm", "d0 mm", "fingers", "points", "model"
                );
                for g in &reply.grippers {
                    println!(
                        "{:<12} {:>8.1} {:>8.1} {:>8.1} {:>7} {:>7} {:>5}  {}",
                        g.name,
                        g.d_min_m * 1e3,
                        g.d_max_m * 1e3,
                        g.d0_m * 1e3,
                        g.fingers,
                        g.surface_points,
                        if g.has_model { "yes" } else { "no" },
                        g.description
                    );
                }
            }
        }
        Command::Validate { gripper } => {
            let reply = client.validate_gripper(gripper_arg(&gripper)?).await?;
            if cli.json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(
                        &json!({ "valid": reply.valid, "error": reply.error, "info": reply.info.as_ref().map(info_json) })
                    )?
                );
            } else if reply.valid {
                let g = reply.info.unwrap_or_default();
                println!(
                    "valid: {} ({} fingers, {} surface points, width {:.1}-{:.1} mm)",
                    g.name,
                    g.fingers,
                    g.surface_points,
                    g.d_min_m * 1e3,
                    g.d_max_m * 1e3
                );
            } else {
                println!("invalid: {}", reply.error);
            }
            return Ok(if reply.valid {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(2)
            });
        }
        Command::Health { service } => {
            let status = client.health(&service).await?;
            let name = status.as_str_name();
            if cli.json {
                println!("{}", json!({ "service": service, "status": name }));
            } else {
                println!("{name}");
            }
            return Ok(if name == "SERVING" {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(3)
            });
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Whether a `validate` argument names a file rather than a catalogue gripper (the rule
/// `gripper_arg` follows).
fn is_gripper_file(arg: &str) -> bool {
    let path = std::path::Path::new(arg);
    path.extension().is_some_and(|e| e == "toml") || path.is_file()
}

/// `graspctl validate FILE.toml`: the server's own validator, run here. Exit code 0 when
/// valid, 2 when not (as for a server's answer).
fn validate_file(path: &str, json_out: bool) -> anyhow::Result<ExitCode> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?;
    let result = grasp_planner::Gripper::from_toml(&text);
    if json_out {
        let (valid, error, info) = match &result {
            Ok(g) => (
                true,
                String::new(),
                Some(info_json(&grasp_proto::convert::gripper_info(g, false))),
            ),
            Err(e) => (false, e.to_string(), None),
        };
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({ "valid": valid, "error": error, "info": info }))?
        );
    } else {
        match &result {
            Ok(g) => println!(
                "valid: {} ({} fingers, {} surface points, width {:.1}-{:.1} mm)",
                g.name(),
                g.fingers().len(),
                g.surface().len(),
                g.d_min_m() * 1e3,
                g.d_max_m() * 1e3
            ),
            Err(e) => println!("invalid: {e}"),
        }
    }
    Ok(if result.is_ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}

/// The `[bin]` of a cell description file (the rest of the file is the agent's).
fn cell_bin(path: &std::path::Path) -> anyhow::Result<BinSpec> {
    #[derive(serde::Deserialize)]
    struct Cell {
        bin: BinSpec,
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let cell: Cell = toml::from_str(&text)
        .with_context(|| format!("{}: the cell description's [bin]", path.display()))?;
    Ok(cell.bin)
}

fn parse_bin(text: &str) -> Result<[f64; 7], String> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>().map_err(|e| format!("{v:?}: {e}")))
        .collect::<Result<_, _>>()?;
    values
        .try_into()
        .map_err(|v: Vec<f64>| format!("expected 7 numbers, got {}", v.len()))
}

fn info_json(g: &v1::GripperInfo) -> serde_json::Value {
    json!({
        "name": g.name, "description": g.description, "d_min_m": g.d_min_m, "d_max_m": g.d_max_m,
        "d0_m": g.d0_m, "fingers": g.fingers, "surface_points": g.surface_points,
        "has_model": g.has_model, "model_trained_on": g.model_trained_on,
    })
}

fn pose_json(p: Option<&v1::Pose>) -> serde_json::Value {
    let p = p.copied().unwrap_or_default();
    let t = p.position_m.unwrap_or_default();
    let q = p.orientation.unwrap_or_default();
    json!({ "position_m": [t.x, t.y, t.z], "orientation_xyzw": [q.x, q.y, q.z, q.w] })
}

/// A scene-frame direction the server reports on a grasp (the gripper's own axes turned by
/// the grasp pose); zero when the server sent none.
fn direction(v: Option<&v1::Vec3>) -> [f64; 3] {
    v.map_or([0.0; 3], |v| [v.x, v.y, v.z])
}

fn plan_json(r: &v1::PlanGraspsResponse) -> serde_json::Value {
    let grasps: Vec<_> = r
        .grasps
        .iter()
        .map(|g| {
            let parts = g.score_parts.unwrap_or_default();
            json!({
                "rank": g.rank, "score": g.score, "fitting_error": g.fitting_error, "width_m": g.width_m,
                "open_width_m": g.open_width_m, "scene_from_tool": pose_json(g.scene_from_tool.as_ref()),
                "pregrasp": pose_json(g.pregrasp.as_ref()), "approach": direction(g.approach.as_ref()),
                "jaw_axis": direction(g.jaw_axis.as_ref()),
                "coverage": g.coverage,
                "score_parts": { "fit": parts.fit, "coverage": parts.coverage, "antipodality": parts.antipodality, "centring": parts.centring, "clearance": parts.clearance },
            })
        })
        .collect();
    let s = r.stats.unwrap_or_default();
    json!({
        "frame_id": r.frame_id,
        "grasps": grasps,
        "stats": {
            "points": s.points, "isf_runs": s.isf_runs, "isf_iterations": s.isf_iterations, "fit_failures": s.fit_failures,
            "collision_rejections": s.collision_rejections, "reach_rejections": s.reach_rejections, "duplicates": s.duplicates,
            "time_to_first_s": s.time_to_first_s, "elapsed_s": s.elapsed_s, "prepare_s": s.prepare_s,
            "stop": v1::PlanStop::try_from(s.stop).map_or("UNKNOWN", |x| x.as_str_name()),
        },
    })
}

fn print_table(r: &v1::PlanGraspsResponse) {
    println!(
        "{:>4} {:>6} {:>10} {:>8}  {:>26}  {:>22}",
        "rank", "score", "fit error", "width mm", "position mm (x, y, z)", "approach (x, y, z)"
    );
    for g in &r.grasps {
        let t = g
            .scene_from_tool
            .as_ref()
            .and_then(|p| p.position_m)
            .unwrap_or_default();
        let a = direction(g.approach.as_ref());
        println!(
            "{:>4} {:>6.3} {:>10.2e} {:>8.2}  {:>8.1} {:>8.1} {:>8.1}  {:>6.3} {:>6.3} {:>6.3}",
            g.rank,
            g.score,
            g.fitting_error,
            g.width_m * 1e3,
            t.x * 1e3,
            t.y * 1e3,
            t.z * 1e3,
            a[0],
            a[1],
            a[2]
        );
    }
    let s = r.stats.unwrap_or_default();
    println!(
        "{} grasps from {} points; {} ISF runs in {:.1} ms (prepare {:.1} ms), stopped: {}",
        r.grasps.len(),
        s.points,
        s.isf_runs,
        s.elapsed_s * 1e3,
        s.prepare_s * 1e3,
        v1::PlanStop::try_from(s.stop).map_or("UNKNOWN", |x| x.as_str_name())
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cell_descriptions_bin_is_read_and_a_missing_one_named() {
        let example = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../robot-agent/examples/sim-cell.toml"
        );
        let bin = cell_bin(std::path::Path::new(example)).unwrap();
        let want = [0.3, -0.15, 0.0];
        assert!((0..3).all(|i| (bin.inner_min_m[i] - want[i]).abs() < 1e-12));
        assert!(bin.validate().is_ok());
        let dir = std::env::temp_dir().join(format!("graspctl-cell-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("no-bin.toml");
        std::fs::write(&file, "[robot]\nkind = \"lr_mate_200id_7l\"\n").unwrap();
        let err = format!("{:#}", cell_bin(&file).unwrap_err());
        assert!(
            err.contains("[bin]") && err.contains("missing field `bin`"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
