//! `grasp-bench load`: the server under load, as a separate process (`grasp-bench replica`)
//! so that its memory is its own.
//!
//! 0. **Hostile specs**: the gripper specs that once crashed or bloated the server (a mesh
//!    spacing of 1e-300 m in a 296-byte request, 2000 fingers in 106 KB), each sent
//!    `--hostile-calls` times: the status and how fast it comes.
//! 1. **Short deadline**: heavy-scene plans one after another with a `--deadline-ms` deadline;
//!    the share answered OK in time with grasps.
//! 2. **Clients against few slots**: for each `--clients` count, a fresh server with
//!    `--slots` slots and `--queued` queue places, and that many clients planning heavy scenes
//!    for `--seconds`, each client on its own connection as each cell is: goodput (plans answered OK per second), how fast a shed call is told
//!    (`RESOURCE_EXHAUSTED` latency), and the server's peak and after-load resident memory.

use std::sync::Arc;
use std::time::{Duration, Instant};

use grasp_client::{ClientConfig, ClientError, GraspClient};
use grasp_proto::{convert, v1};
use serde::Serialize;

use crate::replicas::{Fleet, ReplicaArgs};
use crate::serve::{Heavy, heavy_requests, ms, percentile};

/// Arguments of `grasp-bench load`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    heavy: Heavy,
    /// The short deadline of phase 1, milliseconds.
    #[arg(long, default_value_t = 50)]
    deadline_ms: u64,
    /// Calls of each hostile spec in phase 0.
    #[arg(long, default_value_t = 20)]
    hostile_calls: usize,
    /// Calls of phase 1.
    #[arg(long, default_value_t = 60)]
    deadline_calls: usize,
    /// Client counts of phase 2, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "8,64")]
    clients: Vec<usize>,
    /// Plan slots of the server in phase 2.
    #[arg(long, default_value_t = 2)]
    slots: usize,
    /// Queue places of the server in phase 2.
    #[arg(long, default_value_t = 4)]
    queued: usize,
    /// `--max-inflight-bytes` of the server in phase 2.
    #[arg(long, default_value_t = 128 << 20)]
    max_inflight_bytes: usize,
    /// Length of each phase-2 run, seconds.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// How long a shed client first waits before it tries again, milliseconds, when the
    /// server gives no turn (`grpc-retry-pushback-ms`, which a client honours when given);
    /// the wait doubles with each shed in a row, up to `--max-retry-ms` (as a well-behaved
    /// cell controller backs off), and starts over after a plan.
    #[arg(long, default_value_t = 20)]
    retry_ms: u64,
    /// Longest wait after a shed, milliseconds.
    #[arg(long, default_value_t = 640)]
    max_retry_ms: u64,
}

#[derive(Debug, Serialize)]
struct HostileRow {
    what: &'static str,
    request_bytes: usize,
    calls: usize,
    codes: Vec<String>,
    latency_p50_ms: f64,
    latency_max_ms: f64,
    rss_after_mb: f64,
}

#[derive(Debug, Serialize)]
struct DeadlineRow {
    deadline_ms: u64,
    calls: usize,
    /// Answered OK (in time: the client enforces the deadline), with or without grasps.
    ok: usize,
    ok_share: f64,
    /// Of those, the answers holding at least one grasp.
    ok_with_grasps: usize,
    latency_p50_ms: f64,
    latency_max_ms: f64,
    /// Of the calls answered: the server's decode + KD-tree time, and the planner's.
    server_prepare_p50_ms: f64,
    server_plan_p50_ms: f64,
}

#[derive(Debug, Serialize)]
struct LoadRow {
    clients: usize,
    slots: usize,
    queued: usize,
    seconds: f64,
    plans_ok: usize,
    goodput_per_s: f64,
    shed: usize,
    shed_p50_ms: f64,
    shed_p95_ms: f64,
    other_errors: usize,
    max_inflight_mb: f64,
    idle_rss_mb: f64,
    peak_rss_mb: f64,
    after_rss_mb: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    hostile: Vec<HostileRow>,
    request_mb: f64,
    deadline: DeadlineRow,
    load: Vec<LoadRow>,
    threads: usize,
}

/// A process's resident memory now and at its peak (`VmRSS`, `VmHWM`), bytes.
fn memory(pid: u32) -> (f64, f64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
            .map_or(f64::NAN, |kib| kib * 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

const MB: f64 = 1e6;

pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.heavy.scenes > 0 && args.deadline_calls > 0 && args.seconds > 0.0,
        "--scenes, --deadline-calls and --seconds must be positive"
    );
    anyhow::ensure!(
        !args.clients.is_empty() && args.clients.iter().all(|&c| c > 0),
        "--clients must list positive counts"
    );
    let (requests, _) = heavy_requests(&args.heavy)?;
    let request_mb = requests
        .iter()
        .map(|r| prost::Message::encoded_len(r) as f64 / MB)
        .fold(0.0, f64::max);
    let requests = Arc::new(requests);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;

    let fleet = Fleet::start(1, &ReplicaArgs::default())?;
    let hostile = runtime.block_on(hostile_specs(&fleet.urls, fleet.children[0].id(), args))?;
    let deadline = runtime.block_on(short_deadline(&fleet.urls, &requests, args))?;
    drop(fleet);

    let mut load = Vec::new();
    for &clients in &args.clients {
        let replica = ReplicaArgs {
            slots: args.slots,
            queued: args.queued,
            max_inflight_bytes: args.max_inflight_bytes,
        };
        let fleet = Fleet::start(1, &replica)?;
        let pid = fleet.children[0].id();
        load.push(runtime.block_on(many_clients(&fleet.urls, pid, &requests, clients, args))?);
    }
    let report = Report {
        hostile,
        request_mb,
        deadline,
        load,
        threads: std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    Ok(())
}

fn print_report(report: &Report) {
    for h in &report.hostile {
        println!(
            "hostile {} ({} B request): {} calls, {:?}, p50 {:.2} ms, max {:.2} ms, server RSS after {:.0} MB",
            h.what,
            h.request_bytes,
            h.calls,
            h.codes,
            h.latency_p50_ms,
            h.latency_max_ms,
            h.rss_after_mb
        );
    }
    let d = &report.deadline;
    println!(
        "heavy scenes, {:.1} MB requests, {} threads",
        report.request_mb, report.threads
    );
    println!(
        "deadline {} ms: {}/{} OK in time ({:.1} %), {} of them with grasps; latency p50 {:.1} ms, max {:.1} ms; answered: server prepare p50 {:.1} ms, plan p50 {:.1} ms",
        d.deadline_ms,
        d.ok,
        d.calls,
        100.0 * d.ok_share,
        d.ok_with_grasps,
        d.latency_p50_ms,
        d.latency_max_ms,
        d.server_prepare_p50_ms,
        d.server_plan_p50_ms
    );
    println!(
        "{:>7} {:>5} {:>6} {:>6} {:>9} {:>6} {:>8} {:>8} {:>6} {:>9} {:>8} {:>8} {:>8}",
        "clients",
        "slots",
        "queued",
        "ok",
        "plans/s",
        "shed",
        "shed p50",
        "shed p95",
        "errors",
        "inflight",
        "idle MB",
        "peak MB",
        "after MB"
    );
    for r in &report.load {
        println!(
            "{:>7} {:>5} {:>6} {:>6} {:>9.2} {:>6} {:>8.2} {:>8.2} {:>6} {:>9.0} {:>8.0} {:>8.0} {:>8.0}",
            r.clients,
            r.slots,
            r.queued,
            r.plans_ok,
            r.goodput_per_s,
            r.shed,
            r.shed_p50_ms,
            r.shed_p95_ms,
            r.other_errors,
            r.max_inflight_mb,
            r.idle_rss_mb,
            r.peak_rss_mb,
            r.after_rss_mb
        );
    }
}

async fn connect(urls: &[String], deadline: Duration) -> anyhow::Result<GraspClient> {
    Ok(GraspClient::connect(&ClientConfig {
        endpoints: urls.to_vec(),
        deadline,
        // One try: a shed is measured, not hidden by the client's retries.
        max_tries: 1,
        ..ClientConfig::default()
    })
    .await?)
}

/// The hostile gripper specs of phase 0, on a small pin.
fn hostile_requests() -> Vec<(&'static str, v1::PlanGraspsRequest)> {
    let pin = grasp_planner::synthetic::cylinder(0.01, 0.08, 0.002, false);
    grasp_planner::synthetic::hostile_gripper_specs()
        .into_iter()
        .map(|(what, spec)| {
            let request = v1::PlanGraspsRequest {
                cloud: Some(convert::encode_cloud(&pin, "base")),
                gripper: Some(v1::GripperRef {
                    source: Some(v1::gripper_ref::Source::Spec(convert::to_gripper_spec(
                        &spec,
                    ))),
                }),
                max_grasps: 1,
                max_isf_runs: 5,
                ..Default::default()
            };
            (what, request)
        })
        .collect()
}

async fn hostile_specs(urls: &[String], pid: u32, args: &Args) -> anyhow::Result<Vec<HostileRow>> {
    let client = connect(urls, Duration::from_secs(10)).await?;
    let mut rows = Vec::new();
    for (what, request) in hostile_requests() {
        let (mut latencies, mut codes) = (Vec::new(), Vec::new());
        for _ in 0..args.hostile_calls.max(1) {
            let t = Instant::now();
            let reply = client.plan(request.clone()).await;
            latencies.push(ms(t.elapsed()));
            let code = match reply {
                Ok(_) => "OK".to_owned(),
                Err(ClientError::Status(s)) => format!("{:?}", s.code()),
                Err(e) => e.to_string(),
            };
            if !codes.contains(&code) {
                codes.push(code);
            }
        }
        let max = latencies.iter().copied().fold(0.0, f64::max);
        rows.push(HostileRow {
            what,
            request_bytes: prost::Message::encoded_len(&request),
            calls: latencies.len(),
            codes,
            latency_p50_ms: percentile(&mut latencies, 0.5),
            latency_max_ms: max,
            rss_after_mb: memory(pid).0 / MB,
        });
    }
    Ok(rows)
}

async fn short_deadline(
    urls: &[String],
    requests: &Arc<Vec<v1::PlanGraspsRequest>>,
    args: &Args,
) -> anyhow::Result<DeadlineRow> {
    let deadline = Duration::from_millis(args.deadline_ms);
    let warm = connect(urls, Duration::from_mins(1)).await?;
    for r in requests.iter() {
        warm.plan(r.clone()).await?;
    }
    let client = connect(urls, deadline).await?;
    let (mut ok, mut with_grasps, mut latencies) = (0, 0, Vec::new());
    let (mut prepare, mut plan) = (vec![f64::NAN], vec![f64::NAN]);
    for i in 0..args.deadline_calls {
        let request = requests[i % requests.len()].clone();
        let t = Instant::now();
        let reply = client.plan(request).await;
        latencies.push(ms(t.elapsed()));
        if let Ok(r) = reply {
            let stats = r.stats.unwrap_or_default();
            prepare.push(stats.prepare_s * 1e3);
            plan.push(stats.elapsed_s * 1e3);
            ok += 1;
            with_grasps += usize::from(!r.grasps.is_empty());
        }
    }
    // Without an answer the medians are NaN.
    for v in [&mut prepare, &mut plan] {
        if v.len() > 1 {
            v.remove(0);
        }
    }
    let max = latencies.iter().copied().fold(0.0, f64::max);
    Ok(DeadlineRow {
        deadline_ms: args.deadline_ms,
        calls: args.deadline_calls,
        ok,
        ok_share: ok as f64 / args.deadline_calls as f64,
        ok_with_grasps: with_grasps,
        latency_p50_ms: percentile(&mut latencies, 0.5),
        latency_max_ms: max,
        server_prepare_p50_ms: percentile(&mut prepare, 0.5),
        server_plan_p50_ms: percentile(&mut plan, 0.5),
    })
}

/// What one client saw.
#[derive(Default)]
struct Seen {
    ok: usize,
    shed_ms: Vec<f64>,
    errors: usize,
}

async fn many_clients(
    urls: &[String],
    pid: u32,
    requests: &Arc<Vec<v1::PlanGraspsRequest>>,
    clients: usize,
    args: &Args,
) -> anyhow::Result<LoadRow> {
    // One connection per client, as each cell has its own: clients sharing one HTTP/2
    // connection would queue every shed answer behind the others' uploads on its socket.
    let mut connected = Vec::with_capacity(clients);
    for _ in 0..clients {
        connected.push(connect(urls, Duration::from_mins(1)).await?);
    }
    connected[0].plan(requests[0].clone()).await?;
    let (idle_rss, _) = memory(pid);
    let end = Instant::now() + Duration::from_secs_f64(args.seconds);
    let (first_retry, max_retry) = (
        Duration::from_millis(args.retry_ms),
        Duration::from_millis(args.max_retry_ms.max(args.retry_ms)),
    );
    let tasks: Vec<_> = connected
        .into_iter()
        .enumerate()
        .map(|(c, client)| {
            let requests = requests.clone();
            tokio::spawn(async move {
                let mut seen = Seen::default();
                let mut i = c;
                let mut retry = first_retry;
                while Instant::now() < end {
                    let request = requests[i % requests.len()].clone();
                    i += 1;
                    let t = Instant::now();
                    match client.plan(request).await {
                        Ok(_) => {
                            seen.ok += 1;
                            retry = first_retry;
                        }
                        Err(e)
                            if matches!(&e, ClientError::Status(s)
                                if s.code() == grasp_client::Code::ResourceExhausted) =>
                        {
                            seen.shed_ms.push(ms(t.elapsed()));
                            // The server's turn when it gives one, else backing off.
                            let wait = e.retry_after().unwrap_or(retry);
                            tokio::time::sleep(wait).await;
                            retry = (retry * 2).min(max_retry);
                        }
                        Err(_) => seen.errors += 1,
                    }
                }
                seen
            })
        })
        .collect();
    let mut all = Seen::default();
    for t in tasks {
        let seen = t.await?;
        all.ok += seen.ok;
        all.errors += seen.errors;
        all.shed_ms.extend(seen.shed_ms);
    }
    let wall_s = args.seconds;
    tokio::time::sleep(Duration::from_secs(1)).await;
    let (after_rss, peak_rss) = memory(pid);
    let shed = all.shed_ms.len();
    let (shed_p50, shed_p95) = if shed == 0 {
        (f64::NAN, f64::NAN)
    } else {
        (
            percentile(&mut all.shed_ms, 0.5),
            percentile(&mut all.shed_ms, 0.95),
        )
    };
    Ok(LoadRow {
        clients,
        slots: args.slots,
        queued: args.queued,
        seconds: wall_s,
        plans_ok: all.ok,
        goodput_per_s: all.ok as f64 / wall_s,
        shed,
        shed_p50_ms: shed_p50,
        shed_p95_ms: shed_p95,
        other_errors: all.errors,
        max_inflight_mb: args.max_inflight_bytes as f64 / MB,
        idle_rss_mb: idle_rss / MB,
        peak_rss_mb: peak_rss / MB,
        after_rss_mb: after_rss / MB,
    })
}
