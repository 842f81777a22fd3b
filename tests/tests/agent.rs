//! The robot agent against real `grasp-server` processes: a light bin in the simulated cell
//! (RMI and Modbus simulators on loopback, physics behind them), planned over two replicas
//! with streaming plans. After the first part is delivered, the replica that has been
//! planning is killed (SIGKILL): the agent goes on through the other and clears the bin.
//! Its admin port is scraped meanwhile: ready while picking, attempts, cycle times and plan
//! times counted, not ready once stopped.

#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

mod common;

use std::time::{Duration, Instant};

use common::{Server, http_get_accept, sample};
use grasp_agent::camera::Cameras;
use grasp_agent::cell::CellConfig;
use grasp_agent::pick::{Agent, StopReason};
use grasp_agent::sim_cell::SimulatedCell;
use grasp_agent::store::Outcome;
use grasp_sim::Preset;

/// Plans a replica has streamed, from its `/metrics`.
fn streamed_plans(server: &Server) -> f64 {
    let (_, _, text) = http_get_accept(server.admin, "/metrics", "text/plain");
    sample(
        &text,
        "grpc_server_handled_total{grpc_service=\"grasp.v1.GraspPlanner\",grpc_method=\"StreamGrasps\",grpc_code=\"OK\"}",
    )
    .unwrap_or(0.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_replica_leaves_the_agent_picking_through_the_other() {
    let mut replicas = [Server::start(&[]), Server::start(&[])];
    let mut cell: CellConfig =
        toml::from_str(include_str!("../../robot-agent/examples/sim-cell.toml")).unwrap();
    assert!(cell.server.stream_plans, "the example streams its plans");
    cell.server.endpoints = replicas.iter().map(Server::endpoint).collect();
    cell.server.plan_deadline_s = 30.0;
    cell.store.path =
        std::env::temp_dir().join(format!("grasp-e2e-agent-{}.sqlite", std::process::id()));
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", cell.store.path.display()));
    }
    let sim_config = cell.sim.as_mut().unwrap();
    sim_config.preset = Preset::Light;
    sim_config.seed = 3;
    sim_config.time_scale = 0.0;
    cell.validate().unwrap();
    let sim = SimulatedCell::start(&cell, cell.sim.as_ref().unwrap())
        .await
        .unwrap();
    let parts = sim.physics.lock().parts_left();
    assert!(parts >= 2, "the bin holds {parts} parts");
    let cameras = Cameras::Sim(sim.physics.clone());
    let mut agent = Agent::connect(cell, sim.rmi_addr(), sim.gripper_addr(), cameras)
        .await
        .unwrap();
    // The agent's admin port, as the binary serves it.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let admin = listener.local_addr().unwrap();
    tokio::spawn(axum::serve(listener, grasp_ops::router(agent.status())).into_future());
    let picking = tokio::spawn(async move {
        let summary = agent.run().await;
        (summary, agent)
    });

    // Wait for the first delivery, reading the agent's own metrics.
    let started = Instant::now();
    let delivered = "grasp_agent_attempts_total{outcome=\"success\"}";
    let (ready, text) = loop {
        let (code, _, text) = http_get_accept(admin, "/metrics", "text/plain");
        assert_eq!(code, 200);
        if sample(&text, delivered).unwrap_or(0.0) >= 1.0 {
            break (http_get_accept(admin, "/ready", "*/*").0, text);
        }
        assert!(
            started.elapsed() < Duration::from_mins(2),
            "no part delivered in 120 s:\n{text}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(
        sample(&text, "grasp_agent_plan_seconds_count").unwrap_or(0.0) >= 1.0,
        "{text}"
    );
    assert!(
        sample(&text, "grasp_agent_cycle_seconds_count").unwrap_or(0.0) >= 1.0,
        "{text}"
    );
    // Ready while picking (unless the loop already ended on the last part).
    if !picking.is_finished() {
        assert_eq!(ready, 200, "the agent's /ready while picking");
    }

    // Kill the replica that has been planning; the other one was idle or planned too.
    let busy = usize::from(streamed_plans(&replicas[0]) < streamed_plans(&replicas[1]));
    let before = streamed_plans(&replicas[1 - busy]);
    assert!(streamed_plans(&replicas[busy]) >= 1.0, "no replica planned");
    replicas[busy].kill();
    let killed_at = Instant::now();

    let (summary, agent) = tokio::time::timeout(Duration::from_mins(3), picking)
        .await
        .expect("the agent finished within 180 s")
        .unwrap();
    let summary = summary.unwrap();
    assert_eq!(summary.stop, StopReason::BinEmpty, "{summary}");
    assert_eq!(sim.physics.lock().parts_left(), 0, "{summary}");
    let attempts = agent.store().attempts().unwrap();
    assert_eq!(attempts.len(), summary.attempts as usize);
    let picks = summary.picks as usize;
    assert_eq!(
        attempts
            .iter()
            .filter(|a| a.outcome == Outcome::Success)
            .count(),
        picks
    );
    // Every part left through a pick: delivered, or dropped on the way out of the bin.
    let dropped = attempts
        .iter()
        .filter(|a| {
            a.cause
                .as_deref()
                .is_some_and(|c| c.contains("lost on the way"))
        })
        .count();
    assert!(picks >= 2 && picks + dropped >= parts, "{summary}");
    // The survivor planned everything after the kill (when parts were left to plan for).
    let survivor = streamed_plans(&replicas[1 - busy]);
    assert!(
        survivor > before || summary.plans <= 1,
        "the surviving replica planned nothing after the kill ({before} → {survivor}), {:.1} s after it",
        killed_at.elapsed().as_secs_f64()
    );
    // Every delivery counted once; not ready once stopped.
    let (_, _, text) = http_get_accept(admin, "/metrics", "text/plain");
    assert_eq!(sample(&text, delivered), Some(picks as f64), "{text}");
    assert_eq!(
        sample(&text, "grasp_agent_cycle_seconds_count"),
        Some(picks as f64)
    );
    let (code, _, body) = http_get_accept(admin, "/ready", "*/*");
    assert_eq!((code, body.as_str()), (503, "stopped: BinEmpty\n"));
    agent.close().await.unwrap();
}
