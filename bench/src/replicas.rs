//! `grasp-bench serve --replicas N`: `PlanGrasps` throughput through the balancing client,
//! with one replica and with N, each a separate server process on this machine (this very
//! executable, run as `grasp-bench replica`). The same plans, the same number of callers:
//! what changes is only how many processes share the work.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use grasp_client::{ClientConfig, GraspClient};
use grasp_proto::v1;
use serde::Serialize;

use crate::serve::{ms, percentile};

/// How a replica process is configured.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplicaArgs {
    /// Plan slots (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub slots: usize,
    /// Queue places; the default queues every caller the throughput benchmark has (it
    /// measures throughput, not shedding).
    #[arg(long, default_value_t = 256)]
    pub queued: usize,
    /// `--max-inflight-bytes` of the server.
    #[arg(long, default_value_t = 1 << 30)]
    pub max_inflight_bytes: usize,
}

impl Default for ReplicaArgs {
    fn default() -> Self {
        Self {
            slots: 0,
            queued: 256,
            max_inflight_bytes: 1 << 30,
        }
    }
}

/// The largest message a replica takes.
const REPLICA_MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

/// Serves one replica for the benchmark: the real server on 127.0.0.1:0 (both ports), its
/// bound addresses as one line on stdout, until stdin closes (the benchmark exited or is
/// done with it).
pub fn serve_replica(args: &ReplicaArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let config = grasp_server::Config {
        listen: "127.0.0.1:0".parse()?,
        metrics_listen: "127.0.0.1:0".parse()?,
        max_message_bytes: REPLICA_MAX_MESSAGE_BYTES.min(args.max_inflight_bytes),
        max_inflight_bytes: args.max_inflight_bytes,
        max_plan_time_s: 60.0,
        max_concurrent_plans: args.slots,
        max_queued_plans: args.queued,
        ..grasp_server::Config::default()
    };
    runtime.block_on(grasp_server::run(
        config,
        |bound| println!("listening grpc={}", bound.grpc),
        async {
            let _ =
                tokio::task::spawn_blocking(|| std::io::stdin().read_to_end(&mut Vec::new())).await;
        },
    ))
}

/// Replica processes; they exit when dropped (their stdin closes).
pub(crate) struct Fleet {
    pub(crate) children: Vec<Child>,
    pub(crate) urls: Vec<String>,
}

impl Fleet {
    pub(crate) fn start(n: usize, args: &ReplicaArgs) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("finding this executable")?;
        let mut fleet = Self {
            children: Vec::new(),
            urls: Vec::new(),
        };
        for _ in 0..n {
            let mut child = Command::new(&exe)
                .arg("replica")
                .args(["--slots", &args.slots.to_string()])
                .args(["--queued", &args.queued.to_string()])
                .args(["--max-inflight-bytes", &args.max_inflight_bytes.to_string()])
                .stdin(Stdio::piped())
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .context("starting a replica")?;
            let mut line = String::new();
            if let Some(out) = child.stdout.take() {
                BufReader::new(out).read_line(&mut line)?;
            }
            fleet.children.push(child);
            let addr = line
                .trim()
                .strip_prefix("listening grpc=")
                .with_context(|| format!("a replica said {line:?}"))?;
            fleet.urls.push(format!("http://{addr}"));
        }
        Ok(fleet)
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for child in &mut self.children {
            drop(child.stdin.take());
        }
        let start = Instant::now();
        for child in &mut self.children {
            while matches!(child.try_wait(), Ok(None)) && start.elapsed() < Duration::from_secs(10)
            {
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// One configuration's figures.
#[derive(Debug, Serialize)]
struct Throughput {
    replicas: usize,
    callers: usize,
    plans: usize,
    wall_s: f64,
    plans_per_s: f64,
    latency_p50_ms: f64,
    latency_p95_ms: f64,
    /// Plans each replica served (after the warm-up), in the order the client lists them.
    plans_per_replica: Vec<u64>,
}

/// Measures `plans` plans of `requests` (in turn) with `callers` at once, on one replica and
/// on `replicas`, and prints both.
pub fn run(
    requests: &[v1::PlanGraspsRequest],
    replicas: usize,
    callers: usize,
    plans: usize,
    json: bool,
) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let requests = Arc::new(requests.to_vec());
    let mut rows = Vec::new();
    let mut counts = vec![1, replicas];
    counts.dedup();
    for n in counts {
        let fleet = Fleet::start(n, &ReplicaArgs::default())?;
        rows.push(runtime.block_on(measure(&fleet.urls, &requests, callers, plans))?);
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "{:>8} {:>7} {:>5} {:>7} {:>8} {:>8} {:>8}  plans per replica",
            "replicas", "callers", "plans", "wall s", "plans/s", "p50 ms", "p95 ms"
        );
        for r in &rows {
            println!(
                "{:>8} {:>7} {:>5} {:>7.2} {:>8.2} {:>8.0} {:>8.0}  {:?}",
                r.replicas,
                r.callers,
                r.plans,
                r.wall_s,
                r.plans_per_s,
                r.latency_p50_ms,
                r.latency_p95_ms,
                r.plans_per_replica
            );
        }
    }
    Ok(())
}

async fn measure(
    urls: &[String],
    requests: &Arc<Vec<v1::PlanGraspsRequest>>,
    callers: usize,
    plans: usize,
) -> anyhow::Result<Throughput> {
    let client = GraspClient::connect(&ClientConfig {
        endpoints: urls.to_vec(),
        deadline: Duration::from_mins(2),
        ..ClientConfig::default()
    })
    .await?;
    // Warm-up: one plan per replica, all at once (least-in-flight puts one on each).
    let warm: Vec<_> = (0..urls.len())
        .map(|i| {
            let (client, request) = (client.clone(), requests[i % requests.len()].clone());
            tokio::spawn(async move { client.plan(request).await })
        })
        .collect();
    for w in warm {
        w.await??;
    }
    let before = client.endpoint_stats();
    let next = Arc::new(AtomicUsize::new(0));
    let start = Instant::now();
    let tasks: Vec<_> = (0..callers)
        .map(|_| {
            let (client, requests, next) = (client.clone(), requests.clone(), next.clone());
            tokio::spawn(async move {
                let mut latencies = Vec::new();
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= plans {
                        return Ok::<_, grasp_client::ClientError>(latencies);
                    }
                    let request = requests[i % requests.len()].clone();
                    let t = Instant::now();
                    client.plan(request).await?;
                    latencies.push(ms(t.elapsed()));
                }
            })
        })
        .collect();
    let mut latencies = Vec::new();
    for t in tasks {
        latencies.extend(t.await??);
    }
    let wall_s = start.elapsed().as_secs_f64();
    let plans_per_replica = client
        .endpoint_stats()
        .iter()
        .map(|after| {
            let was = before
                .iter()
                .find(|b| b.endpoint == after.endpoint)
                .map_or(0, |b| b.calls - b.failures);
            after.calls - after.failures - was
        })
        .collect();
    Ok(Throughput {
        replicas: urls.len(),
        callers,
        plans,
        wall_s,
        plans_per_s: plans as f64 / wall_s,
        latency_p50_ms: percentile(&mut latencies, 0.5),
        latency_p95_ms: percentile(&mut latencies, 0.95),
        plans_per_replica,
    })
}
