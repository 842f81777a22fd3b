//! Soak: many clients send a mix of valid, invalid, oversize and cancelled planning calls to
//! the real server for a while; health stays fast, memory stays under the bound the
//! configuration sets, every valid plan is answered (a plan, or a clean shed), and memory
//! returns to near idle once the load has ended.
//!
//! Runs for `GRASP_SOAK_S` seconds (default 8, the bounded form the test suite runs); e.g.
//! `GRASP_SOAK_S=600 cargo test --release -p grasp-e2e --test soak` for ten minutes.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::{Server, endless_plan, pin_cloud, plan_request};
use grasp_client::{ClientConfig, ClientError, GraspClient};
use grasp_proto::v1;
use tonic::Code;

const MIB: usize = 1 << 20;
const MAX_MESSAGE_BYTES: usize = 4 * MIB;
const MAX_INFLIGHT_BYTES: usize = 16 * MIB;
const CLIENTS: usize = 16;
/// Health p99 the server must keep under load.
const HEALTH_P99: Duration = Duration::from_millis(50);
/// Resident memory must come back within this of the idle figure once the load has ended.
/// Measured after the large-plan load: 35–58 MiB against 24–25 MiB idle (5 runs); without
/// the server's trim it stays about 130 MiB over idle.
const RETURNED_WITHIN: usize = 48 * MIB;

/// What one client does on its `i`-th call.
#[derive(Debug, Clone, Copy)]
enum Kind {
    Valid,
    Invalid,
    Oversize,
    Cancelled,
}

const KINDS: [Kind; 6] = [
    Kind::Valid,
    Kind::Invalid,
    Kind::Valid,
    Kind::Oversize,
    Kind::Cancelled,
    Kind::Valid,
];

#[derive(Default)]
struct Tally {
    valid_ok: AtomicUsize,
    valid_shed: AtomicUsize,
    refused: AtomicUsize,
    cancelled: AtomicUsize,
}

/// Resident memory comes back once the load has ended: the server hands its free pages back
/// after it has stayed idle a while (glibc kept them, at the load's peak, before it did).
async fn memory_returns_after_the_load(pid: u32, idle_rss: usize, peak_rss: usize) {
    let returned = idle_rss + RETURNED_WITHIN;
    let mut after_rss = rss_bytes(pid);
    let give_up = Instant::now() + Duration::from_secs(5);
    while after_rss > returned && Instant::now() < give_up {
        tokio::time::sleep(Duration::from_millis(100)).await;
        after_rss = rss_bytes(pid);
    }
    eprintln!(
        "RSS after the load {} MiB (idle {} MiB, peak {} MiB)",
        after_rss / MIB,
        idle_rss / MIB,
        peak_rss / MIB
    );
    assert!(
        after_rss <= returned,
        "RSS {} MiB after the load, more than {} MiB over idle ({} MiB; peak {} MiB)",
        after_rss / MIB,
        RETURNED_WITHIN / MIB,
        idle_rss / MIB,
        peak_rss / MIB
    );
}

fn rss_bytes(pid: u32) -> usize {
    status_bytes(pid, "VmRSS:")
}

/// A process's `/proc` status figure `key` (`VmRSS:` resident now, `VmHWM:` its peak), bytes.
fn status_bytes(pid: u32, key: &str) -> usize {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next()?.parse::<usize>().ok())
        .map_or(0, |kib| kib * 1024)
}

/// The requests the clients send, made once.
struct Requests {
    valid: v1::PlanGraspsRequest,
    invalid: v1::PlanGraspsRequest,
    oversize: v1::PlanGraspsRequest,
    endless: v1::PlanGraspsRequest,
}

impl Requests {
    fn new() -> Self {
        let cloud = pin_cloud();
        let mut valid = plan_request(&cloud, 3, 60, 0);
        valid.time_budget_s = 0.5;
        let mut invalid = valid.clone();
        if let Some(c) = invalid.cloud.as_mut() {
            common::poison_second_point(c);
        }
        let mut oversize = valid.clone();
        if let Some(c) = oversize.cloud.as_mut() {
            let n = MAX_MESSAGE_BYTES / 12 + 1000;
            c.xyz = c.xyz.iter().copied().cycle().take(12 * n).collect();
            c.normals.clear();
            c.count = n as u32;
        }
        Self {
            valid,
            invalid,
            oversize,
            endless: endless_plan(),
        }
    }
}

async fn one_call(client: &GraspClient, kind: Kind, requests: &Requests, tally: &Tally) {
    match kind {
        Kind::Valid => match client.plan(requests.valid.clone()).await {
            Ok(reply) => {
                assert!(reply.stats.is_some());
                tally.valid_ok.fetch_add(1, Ordering::Relaxed);
            }
            Err(ClientError::Status(s)) if s.code() == Code::ResourceExhausted => {
                tally.valid_shed.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => panic!("a valid plan failed: {e}"),
        },
        Kind::Invalid => match client.plan(requests.invalid.clone()).await {
            // Shedding comes first (on the headers), so a busy server may shed it.
            Err(ClientError::Status(s))
                if matches!(s.code(), Code::InvalidArgument | Code::ResourceExhausted) =>
            {
                tally.refused.fetch_add(1, Ordering::Relaxed);
            }
            other => panic!("a NaN point was not refused: {other:?}"),
        },
        Kind::Oversize => match client.plan(requests.oversize.clone()).await {
            Err(ClientError::Status(s)) if s.code() == Code::ResourceExhausted => {
                tally.refused.fetch_add(1, Ordering::Relaxed);
            }
            other => panic!("an oversize message was not refused: {other:?}"),
        },
        Kind::Cancelled => {
            let (client, request) = (client.clone(), requests.endless.clone());
            let call = tokio::spawn(async move { client.plan(request).await });
            tokio::time::sleep(Duration::from_millis(30)).await;
            call.abort();
            tally.cancelled.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Health checks every 25 ms until `end`, from a thread and runtime of their own (as a load
/// balancer probes from outside): each check's latency.
fn probe_health(endpoint: String, end: Instant) -> Vec<Duration> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("probe runtime");
    runtime.block_on(async move {
        let client = GraspClient::connect(&ClientConfig {
            endpoints: vec![endpoint],
            deadline: Duration::from_secs(5),
            ..ClientConfig::default()
        })
        .await
        .expect("probe connect");
        let mut latencies = Vec::new();
        while Instant::now() < end {
            let start = Instant::now();
            let status = client.health("").await.expect("health under load");
            latencies.push(start.elapsed());
            assert_eq!(status.as_str_name(), "SERVING");
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        latencies
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mixed_load_keeps_the_server_responsive_and_bounded() {
    let soak = Duration::from_secs_f64(
        std::env::var("GRASP_SOAK_S")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(8.0),
    );
    let server = Server::start(&[
        "--max-concurrent-plans",
        "2",
        "--max-queued-plans",
        "4",
        "--max-message-bytes",
        &MAX_MESSAGE_BYTES.to_string(),
        "--max-inflight-bytes",
        &MAX_INFLIGHT_BYTES.to_string(),
        "--max-plan-time-s",
        "2",
    ]);
    let idle_rss = rss_bytes(server.pid());
    assert!(idle_rss > 0, "no VmRSS for the server");
    // What the configuration lets requests hold: every in-flight body, and its decoded
    // request, cloud and index beside it, on top of the idle process.
    let bound = idle_rss + 4 * MAX_INFLIGHT_BYTES + 64 * MIB;

    let config = ClientConfig {
        endpoints: vec![server.endpoint()],
        deadline: Duration::from_secs(10),
        max_tries: 1,
        ..ClientConfig::default()
    };
    let (tally, requests) = (Arc::new(Tally::default()), Arc::new(Requests::new()));
    let end = Instant::now() + soak;
    let mut clients = Vec::new();
    for c in 0..CLIENTS {
        let (config, tally, requests) = (config.clone(), tally.clone(), requests.clone());
        clients.push(tokio::spawn(async move {
            let client = GraspClient::connect(&config).await.expect("connect");
            let mut i = c;
            while Instant::now() < end {
                one_call(&client, KINDS[i % KINDS.len()], &requests, &tally).await;
                i += 1;
            }
        }));
    }
    let probe = {
        let endpoint = server.endpoint();
        std::thread::spawn(move || probe_health(endpoint, end))
    };
    let mut peak_rss = idle_rss;
    while Instant::now() < end {
        peak_rss = peak_rss.max(rss_bytes(server.pid()));
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    let mut health_ms = probe.join().expect("the health probe failed its checks");
    for c in clients {
        tokio::time::timeout(Duration::from_secs(30), c)
            .await
            .expect("clients finish after the soak")
            .expect("no client failed its checks");
    }
    assert!(!health_ms.is_empty());
    health_ms.sort();
    let p99 = health_ms[(health_ms.len() * 99 / 100).min(health_ms.len() - 1)];
    let t = &*tally;
    let (ok, shed) = (
        t.valid_ok.load(Ordering::Relaxed),
        t.valid_shed.load(Ordering::Relaxed),
    );
    eprintln!(
        "soak {soak:?}: {ok} plans, {shed} shed, {} refused, {} cancelled; health p99 {p99:?} over {} probes; RSS idle {} MiB, peak {} MiB, bound {} MiB",
        t.refused.load(Ordering::Relaxed),
        t.cancelled.load(Ordering::Relaxed),
        health_ms.len(),
        idle_rss / MIB,
        peak_rss / MIB,
        bound / MIB
    );
    assert!(ok > 0, "no valid plan succeeded");
    assert!(t.refused.load(Ordering::Relaxed) > 0 && t.cancelled.load(Ordering::Relaxed) > 0);
    assert!(p99 < HEALTH_P99, "health p99 {p99:?} under load");
    assert!(
        peak_rss < bound,
        "peak RSS {} MiB over the configured bound {} MiB",
        peak_rss / MIB,
        bound / MIB
    );
    memory_returns_after_the_load(server.pid(), idle_rss, peak_rss).await;
    // Every slot is free again, and the server still plans.
    let reply = server
        .client()
        .await
        .plan(plan_request(&pin_cloud(), 1, 50, 0))
        .await
        .expect("a plan after the soak");
    assert!(reply.stats.is_some());
}

/// Large clouds planned by many clients at once grow the server's resident memory by the
/// requests it holds; once they are answered and the server has stayed idle a moment, that
/// memory is back within [`RETURNED_WITHIN`] of where it started (before the server returned
/// it: 112–124 MB against 39 MB idle after `grasp-bench load`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_returns_to_idle_after_large_plans() {
    const CALLS: usize = 12;
    let server = Server::start(&["--max-concurrent-plans", "2", "--max-queued-plans", "16"]);
    let mut cloud = grasp_planner::synthetic::plane(0.3, 0.0, 0.001);
    cloud.extend(&pin_cloud());
    let request = Arc::new(plan_request(&cloud, 1, 4, 0));
    let client = server.client().await;
    client.plan((*request).clone()).await.expect("a first plan");
    // Idle with the threads and caches of a plan already made: what the load adds is the
    // requests it holds.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let idle_rss = rss_bytes(server.pid());
    let calls: Vec<_> = (0..CALLS)
        .map(|_| {
            let (client, request) = (client.clone(), request.clone());
            tokio::spawn(async move { client.plan((*request).clone()).await })
        })
        .collect();
    let mut planned = 0;
    for call in calls {
        planned += usize::from(call.await.expect("call task").is_ok());
    }
    let peak_rss = status_bytes(server.pid(), "VmHWM:");
    assert_eq!(
        planned, CALLS,
        "every call is planned (the queue holds them)"
    );
    assert!(
        peak_rss > idle_rss + 2 * RETURNED_WITHIN,
        "the load grew memory by only {} MiB: too little to tell whether it is returned",
        (peak_rss - idle_rss) / MIB
    );
    memory_returns_after_the_load(server.pid(), idle_rss, peak_rss).await;
}
