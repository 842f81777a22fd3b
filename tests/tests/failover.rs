//! Failover end to end on loopback: three real `grasp-server` processes behind one balancing
//! client that plans without pause for the whole test. One replica is killed (SIGKILL)
//! mid-plan, one terminated (SIGTERM) mid-plan (it drains: `NOT_SERVING`, new plans
//! `UNAVAILABLE`, in-flight ones finished), and the killed one comes back on its port; no
//! plan may fail, the load must spread over the live replicas, and the returning one must get
//! calls again.

// A panic is how a test reports.
#![allow(clippy::unwrap_used, clippy::too_many_lines)]

mod common;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{Server, pin_cloud, plan_request};
use grasp_client::{ClientConfig, EndpointStats, GraspClient};
use grasp_proto::v1;

/// Calls planning at once: one per replica, so that least-in-flight has a choice to make.
const CALLERS: usize = 3;

/// The plans the callers have made, and what went wrong.
#[derive(Default)]
struct Tally {
    ok: AtomicUsize,
    failed: Mutex<Vec<String>>,
    stop: AtomicBool,
}

impl Tally {
    fn ok(&self) -> usize {
        self.ok.load(Ordering::SeqCst)
    }
}

/// Plans `request` in a loop until told to stop; every reply must be the first one's grasps
/// (the same request gets the same answer on any replica).
async fn caller(
    client: GraspClient,
    request: v1::PlanGraspsRequest,
    expected: Vec<v1::Grasp>,
    tally: Arc<Tally>,
) {
    while !tally.stop.load(Ordering::SeqCst) {
        match client.plan(request.clone()).await {
            Ok(reply) if reply.grasps == expected => {
                tally.ok.fetch_add(1, Ordering::SeqCst);
            }
            Ok(reply) => tally
                .failed
                .lock()
                .unwrap()
                .push(format!("another answer: {:?}", reply.grasps)),
            Err(e) => tally.failed.lock().unwrap().push(e.to_string()),
        }
    }
}

/// Polls `done` every 5 ms until it holds; panics after `limit`, naming `what`.
async fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

fn stats(client: &GraspClient, endpoint: &str) -> EndpointStats {
    client
        .endpoint_stats()
        .into_iter()
        .find(|s| s.endpoint == endpoint)
        .unwrap_or_else(|| panic!("{endpoint} not in {:?}", client.endpoint_stats()))
}

/// Tries that ended in an answer.
fn served(s: &EndpointStats) -> u64 {
    s.calls - s.failures - s.in_flight as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plans_survive_a_killed_and_a_drained_replica_and_the_returning_one_is_used() {
    let started = Instant::now();
    let flags = ["--drain-delay-s", "1", "--shutdown-grace-s", "10"];
    let mut replicas: Vec<Server> = (0..3).map(|_| Server::start(&flags)).collect();
    let urls: Vec<String> = replicas.iter().map(Server::endpoint).collect();
    let config = ClientConfig {
        // One given without a scheme, as people type it.
        endpoints: vec![
            urls[0].clone(),
            replicas[1].grpc.to_string(),
            urls[2].clone(),
        ],
        deadline: Duration::from_secs(20),
        ejection: Duration::from_millis(100),
        max_ejection: Duration::from_millis(400),
        ..ClientConfig::default()
    };
    let client = GraspClient::connect(&config).await.unwrap();
    let request = plan_request(&pin_cloud(), 1, 4, 1);
    let expected = client.plan(request.clone()).await.unwrap().grasps;
    assert!(!expected.is_empty(), "the pin has a grasp");
    let tally = Arc::new(Tally::default());
    let callers: Vec<_> = (0..CALLERS)
        .map(|_| {
            tokio::spawn(caller(
                client.clone(),
                request.clone(),
                expected.clone(),
                tally.clone(),
            ))
        })
        .collect();
    let limit = Duration::from_secs(15);

    // All up: the load spreads. Each replica serves at least half a fair share.
    wait_for("30 plans with all replicas up", limit, || tally.ok() >= 30).await;
    let all_up = client.endpoint_stats();
    let total: u64 = all_up.iter().map(served).sum();
    for s in &all_up {
        assert_eq!(s.failures, 0, "{all_up:?}");
        assert!(
            served(s) * 6 >= total,
            "{} served {} of {total}: {all_up:?}",
            s.endpoint,
            served(s)
        );
    }

    // SIGKILL replica 0 while it plans: its calls fail at the transport and go elsewhere.
    wait_for("a plan in flight on replica 0", limit, || {
        stats(&client, &urls[0]).in_flight > 0
    })
    .await;
    replicas[0].kill();
    let at_kill = tally.ok();
    wait_for("20 plans after the kill", limit, || {
        tally.ok() >= at_kill + 20
    })
    .await;
    let killed = stats(&client, &urls[0]);
    assert!(killed.failures >= 1 && killed.ejected, "{killed:?}");

    // SIGTERM replica 1 while it plans: it drains, finishes what it has, refuses the rest
    // (UNAVAILABLE, retried on replica 2) and exits.
    wait_for("a plan in flight on replica 1", limit, || {
        stats(&client, &urls[1]).in_flight > 0
    })
    .await;
    replicas[1].terminate();
    let at_term = tally.ok();
    let clean = tokio::task::block_in_place(|| replicas[1].wait_exit(limit));
    assert!(clean, "the drained replica exits cleanly");
    wait_for("20 plans after the drain", limit, || {
        tally.ok() >= at_term + 20
    })
    .await;
    let drained = stats(&client, &urls[1]);
    assert!(drained.ejected, "{drained:?}");
    let only = stats(&client, &urls[2]);
    assert_eq!(
        only.failures, 0,
        "the last live replica never failed: {only:?}"
    );

    // Replica 0 comes back on its port: a probe readmits it and it gets calls again.
    let before = served(&stats(&client, &urls[0]));
    replicas[0] = Server::start_on(&replicas[0].grpc.to_string(), &flags);
    wait_for("calls on the returned replica", limit, || {
        served(&stats(&client, &urls[0])) >= before + 5
    })
    .await;
    assert!(!stats(&client, &urls[0]).ejected);

    tally.stop.store(true, Ordering::SeqCst);
    for c in callers {
        c.await.unwrap();
    }
    let failed = tally.failed.lock().unwrap().clone();
    assert!(failed.is_empty(), "failed plans: {failed:?}");
    eprintln!(
        "{} plans, none failed, in {:.1} s; {:?}",
        tally.ok(),
        started.elapsed().as_secs_f64(),
        client.endpoint_stats()
    );
}
