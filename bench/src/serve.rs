//! The `serve` benchmark: end-to-end `PlanGrasps` latency over gRPC on loopback (client
//! encode → server decode, normals check, KD-tree, plan → reply decode) on simulated
//! `heavy` scenes of the default gripper's part, and, in the same run, the floor: decoding the request bytes into a cloud
//! and building its KD-tree, with no planning and no network. With `--replicas N`, throughput
//! through the balancing client instead (`replicas.rs`).

use std::time::{Duration, Instant};

use anyhow::Context;
use grasp_bench::planning::{default_parts, scene_config};
use grasp_client::{ClientConfig, GraspClient};
use grasp_planner::ObjectSurface;
use grasp_proto::{convert, v1};
use grasp_sim::{Preset, generate_scene};
use prost::Message;
use serde::Serialize;

/// Arguments of `grasp-bench serve`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    heavy: Heavy,
    /// Calls per scene (after one warm-up call).
    #[arg(long, default_value_t = 10)]
    calls: usize,
    /// Instead of latency: throughput through the balancing client with 1 and with this many
    /// replica processes on this machine (`--scenes` x `--calls` plans each).
    #[arg(long)]
    replicas: Option<usize>,
    /// With `--replicas`: plans in flight at once.
    #[arg(long, default_value_t = 4)]
    callers: usize,
    /// The planning mode: `baseline`, or `learned` (the server serves `--models-dir`).
    #[arg(long, default_value = "baseline", value_parser = ["baseline", "learned"])]
    mode: String,
    /// With `--mode learned`: the server's models directory.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../models"))]
    models_dir: std::path::PathBuf,
}

/// The workload of the service benchmarks: heavy sim scenes of the default gripper's part.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct Heavy {
    /// Heavy scenes (seeds 1..=N), planned in turn.
    #[arg(long, default_value_t = 3)]
    pub scenes: u64,
    /// Grasps wanted per plan.
    #[arg(long, default_value_t = 10)]
    pub n: u32,
}

#[derive(Serialize)]
struct Report {
    preset: &'static str,
    mode: String,
    scenes: u64,
    calls: usize,
    n: u32,
    median_points: f64,
    request_mb: f64,
    e2e_p50_ms: f64,
    e2e_p95_ms: f64,
    floor_decode_kdtree_p50_ms: f64,
    floor_decode_kdtree_p95_ms: f64,
    e2e_over_floor_p50: f64,
    e2e_minus_plan_p50_ms: f64,
    e2e_minus_plan_over_floor_p50: f64,
    server_prepare_p50_ms: f64,
    server_plan_p50_ms: f64,
    median_grasps: f64,
    threads: usize,
}

/// The `q` quantile (0–1) of `v`, nearest rank; sorts `v`.
pub(crate) fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Milliseconds.
pub(crate) fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The plan requests of the heavy scenes, and their point counts.
pub(crate) fn heavy_requests(
    heavy: &Heavy,
) -> anyhow::Result<(Vec<v1::PlanGraspsRequest>, Vec<f64>)> {
    let Heavy { scenes, n } = *heavy;
    let mut requests = Vec::new();
    let mut points = Vec::new();
    let parts = default_parts();
    for seed in 1..=scenes {
        let sim = generate_scene(&scene_config(Preset::Heavy, seed, &parts))?;
        let bin = sim.scene.bin;
        points.push(sim.cloud.len() as f64);
        requests.push(v1::PlanGraspsRequest {
            cloud: Some(convert::encode_cloud(&sim.cloud, "base")),
            gripper: Some(v1::GripperRef {
                source: Some(v1::gripper_ref::Source::Name("default".into())),
            }),
            max_grasps: n,
            seed,
            bin: Some(convert::to_bin_spec(&bin.spec())),
            ..Default::default()
        });
    }
    Ok((requests, points))
}

#[expect(
    clippy::too_many_lines,
    reason = "one measurement from server start to report, its steps in order"
)]
pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.heavy.scenes > 0 && args.calls > 0 && args.heavy.n > 0,
        "--scenes, --calls and --n must be at least 1"
    );
    let (mut requests, mut points) = heavy_requests(&args.heavy)?;
    let learned = args.mode == "learned";
    for r in &mut requests {
        r.mode = if learned {
            v1::Mode::Learned
        } else {
            v1::Mode::Baseline
        }
        .into();
    }
    if let Some(replicas) = args.replicas {
        anyhow::ensure!(
            replicas > 0 && args.callers > 0,
            "--replicas and --callers must be at least 1"
        );
        let plans = usize::try_from(args.heavy.scenes)? * args.calls;
        return crate::replicas::run(&requests, replicas, args.callers, plans, args.json);
    }

    // The floor: request bytes → message → cloud → KD-tree, what every call must pay.
    let mut floor = Vec::new();
    let mut request_bytes = 0usize;
    for r in &requests {
        let bytes = r.encode_to_vec();
        request_bytes = request_bytes.max(bytes.len());
        for _ in 0..args.calls {
            let t = Instant::now();
            let msg = v1::PlanGraspsRequest::decode(bytes.as_slice())?;
            let decoded = convert::decode_cloud(msg.cloud.as_ref(), usize::MAX)?;
            let surface = ObjectSurface::new(decoded.cloud)?;
            // The tree over the whole cloud, as the floor was first defined, although a
            // request that declares its bin is now indexed without the bin's points.
            std::hint::black_box(surface.index());
            floor.push(ms(t.elapsed()));
        }
    }

    // End to end: the real server in this process, a real client over loopback.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let (e2e, prepare, planning, grasps) = runtime.block_on(async {
        let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let config = grasp_server::Config {
            listen: "127.0.0.1:0".parse()?,
            metrics_listen: "127.0.0.1:0".parse()?,
            max_message_bytes: 256 * 1024 * 1024,
            max_plan_time_s: 60.0,
            models_dir: learned.then(|| args.models_dir.clone()),
            ..grasp_server::Config::default()
        };
        let server = tokio::spawn(grasp_server::run(
            config,
            move |b| {
                let _ = bound_tx.send(b);
            },
            async move {
                let _ = stop_rx.await;
            },
        ));
        let bound = bound_rx.await?;
        let client_config = ClientConfig {
            endpoints: vec![format!("http://{}", bound.grpc)],
            deadline: Duration::from_mins(1),
            ..ClientConfig::default()
        };
        let client = GraspClient::connect(&client_config).await?;
        let (mut e2e, mut prepare, mut planning, mut grasps) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in &requests {
            client.plan(r.clone()).await?; // warm-up
            for _ in 0..args.calls {
                let request = r.clone();
                let t = Instant::now();
                let reply = client.plan(request).await?;
                e2e.push(ms(t.elapsed()));
                let stats = reply.stats.unwrap_or_default();
                prepare.push(stats.prepare_s * 1e3);
                planning.push(stats.elapsed_s * 1e3);
                grasps.push(reply.grasps.len() as f64);
            }
        }
        let _ = stop_tx.send(());
        // The server must shut down cleanly too: a failure there spoils the figures.
        server.await.context("the server task panicked")??;
        anyhow::Ok((e2e, prepare, planning, grasps))
    })?;
    let (mut e2e, mut prepare, mut planning, mut grasps) = (e2e, prepare, planning, grasps);
    // What the service adds around the planner: transport, decode, KD-tree, reply.
    let mut overhead: Vec<f64> = e2e.iter().zip(&planning).map(|(e, p)| e - p).collect();
    let overhead_p50 = percentile(&mut overhead, 0.5);
    let e2e_p50 = percentile(&mut e2e, 0.5);
    let floor_p50 = percentile(&mut floor, 0.5);
    let report = Report {
        preset: "heavy",
        mode: args.mode.clone(),
        scenes: args.heavy.scenes,
        calls: args.calls,
        n: args.heavy.n,
        median_points: percentile(&mut points, 0.5),
        request_mb: request_bytes as f64 / 1e6,
        e2e_p50_ms: e2e_p50,
        e2e_p95_ms: percentile(&mut e2e, 0.95),
        floor_decode_kdtree_p50_ms: floor_p50,
        floor_decode_kdtree_p95_ms: percentile(&mut floor, 0.95),
        e2e_over_floor_p50: e2e_p50 / floor_p50,
        e2e_minus_plan_p50_ms: overhead_p50,
        e2e_minus_plan_over_floor_p50: overhead_p50 / floor_p50,
        server_prepare_p50_ms: percentile(&mut prepare, 0.5),
        server_plan_p50_ms: percentile(&mut planning, 0.5),
        median_grasps: percentile(&mut grasps, 0.5),
        threads: std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "heavy scenes: {} x {} calls, median {:.0} points ({:.1} MB request)",
            report.scenes, report.calls, report.median_points, report.request_mb
        );
        println!(
            "end to end (gRPC loopback): p50 {:.1} ms, p95 {:.1} ms",
            report.e2e_p50_ms, report.e2e_p95_ms
        );
        println!(
            "floor (decode + KD-tree):   p50 {:.1} ms, p95 {:.1} ms",
            report.floor_decode_kdtree_p50_ms, report.floor_decode_kdtree_p95_ms
        );
        println!(
            "ratio p50 {:.2}; server prepare p50 {:.1} ms, plan p50 {:.1} ms",
            report.e2e_over_floor_p50, report.server_prepare_p50_ms, report.server_plan_p50_ms
        );
        println!(
            "end to end less planning: p50 {:.1} ms ({:.2}x the floor)",
            report.e2e_minus_plan_p50_ms, report.e2e_minus_plan_over_floor_p50
        );
    }
    Ok(())
}
