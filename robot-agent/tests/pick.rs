//! The pick loop end to end: the real planning server in this process, the simulated cell's
//! RMI and Modbus simulators on 127.0.0.1 driven through the real drivers, the physics cell
//! behind them, and the experience store on disk.
//!
//! - A light bin is cleared: every part leaves the cell through a pick.
//! - The RMI connection dropped mid-pick, or an alarm mid-motion: the agent recovers,
//!   re-homes, scans and plans again, and the store holds every attempt exactly once.
//! - A tool mounted 3 cm shorter than described: the gripper detects no object, the attempt
//!   is recorded as failed and the plan's next grasp is tried.
//! - The SMC jaw on the robot's digital I/O (step data over RMI) picks a part, and reports
//!   no object when its grip step closes on nothing.

#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::path::PathBuf;

use grasp_agent::camera::Cameras;
use grasp_agent::cell::{CellConfig, GripperDriver};
use grasp_agent::pick::{Agent, StopReason, Summary};
use grasp_agent::rmi::sim::Faults;
use grasp_agent::sim_cell::SimulatedCell;
use grasp_agent::store::{Attempt, CloudArchive, Outcome};
use grasp_sim::Preset;

/// The planning server in this process; stops when dropped.
struct Server {
    addr: SocketAddr,
    _stop: tokio::sync::oneshot::Sender<()>,
}

async fn start_server() -> Server {
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let config = grasp_server::Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        metrics_listen: "127.0.0.1:0".parse().unwrap(),
        max_plan_time_s: 30.0,
        ..grasp_server::Config::default()
    };
    tokio::spawn(grasp_server::run(
        config,
        move |b| {
            let _ = bound_tx.send(b);
        },
        async move {
            let _ = stop_rx.await;
        },
    ));
    Server {
        addr: bound_rx.await.unwrap().grpc,
        _stop: stop,
    }
}

/// A store file of this test's own.
fn store_path(name: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!(
        "grasp-agent-pick-{}-{name}.sqlite",
        std::process::id()
    ));
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", path.display()));
    }
    path
}

/// The example sim cell, planned by `server`, with its simulators' motions instantaneous.
fn sim_cell(server: &Server, name: &str, preset: Preset, seed: u64) -> CellConfig {
    let mut cell: CellConfig = toml::from_str(include_str!("../examples/sim-cell.toml")).unwrap();
    cell.server.endpoints = vec![format!("http://{}", server.addr)];
    cell.server.plan_deadline_s = 30.0;
    cell.store.path = store_path(name);
    let sim = cell.sim.as_mut().unwrap();
    sim.preset = preset;
    sim.seed = seed;
    sim.time_scale = 0.0;
    cell
}

/// Runs the agent on `cell`'s simulated cell: the summary, the stored attempts, how many
/// parts the cell started with and how many are left.
async fn run(cell: CellConfig) -> (Summary, Vec<Attempt>, usize, usize) {
    run_stopped(cell, false).await
}

/// [`run`], asked to stop before it starts when `stop`.
async fn run_stopped(cell: CellConfig, stop: bool) -> (Summary, Vec<Attempt>, usize, usize) {
    cell.validate().unwrap();
    let sim = SimulatedCell::start(&cell, cell.sim.as_ref().unwrap())
        .await
        .unwrap();
    let parts = sim.physics.lock().parts_left();
    assert!(parts > 0, "the bin starts empty");
    let cameras = Cameras::Sim(sim.physics.clone());
    let mut agent = Agent::connect(cell, sim.rmi_addr(), sim.gripper_addr(), cameras)
        .await
        .unwrap();
    agent
        .stop_flag()
        .store(stop, std::sync::atomic::Ordering::Relaxed);
    let summary = agent.run().await.unwrap();
    let attempts = agent.store().attempts().unwrap();
    agent.close().await.unwrap();
    let left = sim.physics.lock().parts_left();
    (summary, attempts, parts, left)
}

/// Every attempt is stored once, completed, in order.
fn check_stored_once(summary: &Summary, attempts: &[Attempt]) {
    assert!(!attempts.is_empty());
    assert_eq!(attempts.len(), summary.attempts as usize, "{summary}");
    let ids: BTreeSet<i64> = attempts.iter().map(|a| a.id).collect();
    assert_eq!(ids.len(), attempts.len(), "an attempt is stored twice");
    for a in attempts {
        assert_ne!(
            a.outcome,
            Outcome::Started,
            "attempt {} never completed",
            a.id
        );
        assert!(a.finished_unix_s.is_some_and(|f| f >= a.started_unix_s));
        assert_eq!(a.cloud_hash.len(), 16);
        assert!(a.cloud_points > 0);
    }
    let delivered = attempts
        .iter()
        .filter(|a| a.outcome == Outcome::Success)
        .count();
    assert_eq!(delivered, summary.picks as usize);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_light_bin_is_cleared_through_the_server_and_the_simulators() {
    let server = start_server().await;
    let mut cell = sim_cell(&server, "light", Preset::Light, 3);
    let clouds = std::env::temp_dir().join(format!("grasp-agent-clouds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&clouds);
    cell.store.clouds_dir = Some(clouds.clone());
    let (summary, attempts, parts, left) = run(cell).await;
    check_stored_once(&summary, &attempts);
    // Every attempt's cloud is kept under its hash, and reads back as that cloud.
    for a in &attempts {
        let cloud = CloudArchive::read(&clouds, &a.cloud_hash).unwrap();
        assert_eq!(cloud.len(), a.cloud_points);
        assert!(a.bin().is_some() && a.gripper_name() == Some("default"));
    }
    for a in attempts.iter().filter(|a| a.executed.is_some()) {
        let grasp = a.executed_grasp().unwrap();
        assert!(
            grasp.base_from_tool.is_some() && grasp.width_m > 0.0,
            "{grasp:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&clouds);
    assert_eq!(summary.stop, StopReason::BinEmpty, "{summary}");
    assert_eq!(left, 0, "{summary}");
    // Every part left the cell through a pick: delivered, or dropped by the fingers on the
    // way (the physics cell's part then falls outside the bin), each such drop recorded.
    let dropped = attempts
        .iter()
        .filter(|a| {
            a.cause
                .as_deref()
                .is_some_and(|c| c.contains("lost on the way"))
        })
        .count();
    assert!(summary.picks >= 1, "{summary}");
    assert!(summary.picks as usize + dropped >= parts, "{summary}");
    for a in attempts.iter().filter(|a| a.outcome == Outcome::Success) {
        assert!(a.executed.is_some());
        assert!(a.grasps.as_array().is_some_and(|g| !g.is_empty()));
    }
}

/// A single part picked through one injected RMI fault: the fault is recorded, recovered,
/// and the part delivered from a new plan.
async fn check_recovered(name: &str, faults: Faults) {
    let server = start_server().await;
    let mut cell = sim_cell(&server, name, Preset::Single, 4);
    let sim = cell.sim.as_mut().unwrap();
    sim.rmi_faults = faults;
    // Motions take time (50 times faster than real), so that one has a middle.
    sim.time_scale = 0.02;
    let (summary, attempts, _, left) = run(cell).await;
    check_stored_once(&summary, &attempts);
    assert_eq!(summary.faults, 1, "{summary}");
    assert_eq!(attempts[0].outcome, Outcome::Fault);
    assert!(
        attempts[0]
            .cause
            .as_deref()
            .is_some_and(|c| c.starts_with("robot fault")),
        "{:?}",
        attempts[0].cause
    );
    assert_eq!(attempts[0].faults.as_array().map(Vec::len), Some(1));
    // Re-planned: a later attempt comes from another plan, and the part was delivered.
    assert!(summary.plans >= 2, "{summary}");
    let seeds: BTreeSet<u64> = attempts
        .iter()
        .filter_map(|a| a.request["seed"].as_u64())
        .collect();
    assert!(seeds.len() >= 2, "{seeds:?}");
    assert_eq!(summary.picks, 1, "{summary}");
    assert_eq!(left, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_dropped_rmi_connection_mid_pick_is_recovered_and_replanned() {
    // The session's instructions: home, the pre-grasp, then the approach, which is cut off.
    let faults = Faults {
        drop_after_instructions: Some(3),
        ..Faults::default()
    };
    check_recovered("drop", faults).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_alarm_mid_motion_is_reset_and_replanned() {
    // Halfway down the approach (sequence ID 3), a collision alarm stops the arm.
    let faults = Faults {
        alarm_during_sequence_id: Some(3),
        ..Faults::default()
    };
    check_recovered("alarm", faults).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn no_object_detected_fails_the_attempt_and_the_next_grasp_is_tried() {
    let server = start_server().await;
    let mut cell = sim_cell(&server, "miss", Preset::Single, 4);
    cell.picking.max_failures_in_a_row = 2;
    // The fingers as mounted end 3 cm short of the described TCP: they close above the part.
    cell.sim.as_mut().unwrap().tool_error_m = [0.0, 0.0, -0.03];
    let (summary, attempts, parts, left) = run(cell).await;
    check_stored_once(&summary, &attempts);
    assert_eq!(summary.stop, StopReason::Failures(2), "{summary}");
    assert_eq!(summary.picks, 0);
    assert_eq!(left, parts, "a missed grasp took a part out");
    assert_eq!(attempts.len(), 2);
    for a in &attempts {
        assert_eq!(a.outcome, Outcome::Failed);
        assert!(
            a.cause.as_deref().is_some_and(|c| c.contains("no object")),
            "{:?}",
            a.cause
        );
    }
    // The second attempt is the same plan's next grasp.
    assert_eq!(attempts[0].cloud_hash, attempts[1].cloud_hash);
    assert_eq!(attempts[0].request["seed"], attempts[1].request["seed"]);
    assert_eq!(attempts[0].executed, Some(0));
    assert!(attempts[1].executed > attempts[0].executed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stop_request_parks_and_ends_before_the_next_pick() {
    let server = start_server().await;
    let cell = sim_cell(&server, "stop", Preset::Single, 4);
    let (summary, attempts, parts, left) = run_stopped(cell, true).await;
    assert_eq!(summary.stop, StopReason::Requested);
    assert_eq!((summary.attempts, summary.plans), (0, 0));
    assert!(attempts.is_empty());
    assert_eq!(left, parts);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_dry_run_plans_and_checks_reach_without_moving() {
    let server = start_server().await;
    let cell = sim_cell(&server, "dry", Preset::Single, 4);
    let sim = SimulatedCell::start(&cell, cell.sim.as_ref().unwrap())
        .await
        .unwrap();
    let tool = sim.physics.lock().tool_pose();
    let mut cameras = Cameras::Sim(sim.physics.clone());
    let found = grasp_agent::pick::dry_run(&cell, &mut cameras)
        .await
        .unwrap();
    assert!(!found.bin_empty && found.points > 0, "{found:?}");
    assert!(
        found.planned > 0 && !found.executable.is_empty(),
        "{found:?}"
    );
    assert!(found.executable.iter().all(|k| *k < found.planned));
    // Nothing moved: the hand is where it started and the part is still there.
    assert_eq!(sim.physics.lock().tool_pose(), tool);
    assert_eq!(sim.physics.lock().parts_left(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_planning_service_that_stops_answering_fails_attempts_without_moving() {
    let server = start_server().await;
    let mut cell = sim_cell(&server, "unavailable", Preset::Single, 4);
    cell.picking.max_failures_in_a_row = 2;
    let sim = SimulatedCell::start(&cell, cell.sim.as_ref().unwrap())
        .await
        .unwrap();
    let cameras = Cameras::Sim(sim.physics.clone());
    let mut agent = Agent::connect(cell, sim.rmi_addr(), sim.gripper_addr(), cameras)
        .await
        .unwrap();
    // The server drains: every plan from now on is refused.
    drop(server);
    let summary = agent.run().await.unwrap();
    let attempts = agent.store().attempts().unwrap();
    check_stored_once(&summary, &attempts);
    assert_eq!(summary.stop, StopReason::Failures(2), "{summary}");
    assert_eq!(summary.plans, 2);
    for a in &attempts {
        assert_eq!(a.outcome, Outcome::Failed);
        assert_eq!(a.executed, None);
        assert!(
            a.cause
                .as_deref()
                .is_some_and(|c| c.starts_with("planning failed")),
            "{:?}",
            a.cause
        );
    }
    assert_eq!(sim.physics.lock().parts_left(), 1);
    agent.close().await.unwrap();
}

/// The SMC jaw for the default fingertips (10–30 mm): open, nearly open, and the grip.
const SMC_TABLE: &str = r"
step_outputs = [101, 102, 103, 104, 105, 106]
drive_output = 107
servo_on_output = 108
setup_output = 109
busy_input = 101
inp_input = 102
steps = [
    { number = 0, width_m = 0.030, speed_m_s = 0.05 },
    { number = 1, width_m = 0.026, speed_m_s = 0.05 },
    { number = 2, width_m = 0.010, pushing = true, speed_m_s = 0.03, force_n = 28.0 },
]
";

/// The sim cell with the SMC jaw instead of the Robotiq.
fn smc_cell(server: &Server, name: &str) -> CellConfig {
    let mut cell = sim_cell(server, name, Preset::Single, 4);
    cell.gripper.driver = GripperDriver::SmcLehf;
    cell.gripper.address = None;
    cell.gripper.smc = Some(toml::from_str(SMC_TABLE).unwrap());
    cell.sim.as_mut().unwrap().time_scale = 0.02;
    cell
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_smc_jaw_on_the_robots_io_picks_a_part() {
    let server = start_server().await;
    let (summary, attempts, parts, left) = run(smc_cell(&server, "smc")).await;
    check_stored_once(&summary, &attempts);
    assert_eq!(summary.stop, StopReason::BinEmpty, "{summary}");
    assert_eq!((summary.picks as usize, left), (parts, 0), "{summary}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_smc_grip_on_nothing_is_no_object() {
    let server = start_server().await;
    let mut cell = smc_cell(&server, "smc-miss");
    cell.picking.max_failures_in_a_row = 1;
    cell.sim.as_mut().unwrap().tool_error_m = [0.0, 0.0, -0.03];
    let (summary, attempts, parts, left) = run(cell).await;
    check_stored_once(&summary, &attempts);
    assert_eq!(summary.stop, StopReason::Failures(1), "{summary}");
    assert_eq!(left, parts);
    assert!(
        attempts[0]
            .cause
            .as_deref()
            .is_some_and(|c| c.contains("no object")),
        "{:?}",
        attempts[0].cause
    );
}
