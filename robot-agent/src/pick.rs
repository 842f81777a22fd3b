//! The pick loop: capture → plan → pick the best grasp the arm can execute → next.
//!
//! One pick: pre-grasp (joint motion), open to the planned opening, approach (linear), close,
//! check the gripper's object detection, lift (linear, straight up), verify the part is still
//! held, drop pose (joint motion), release, home. A grasp that closes on nothing is retreated
//! from and the next grasp of the same plan is tried; a part lost on the lift disturbed the
//! bin, so the cell is scanned and planned again. The loop stops when the bin is empty, after
//! `picking.max_failures_in_a_row` failed attempts in a row, after `picking.max_picks`, or
//! when asked to ([`Agent::stop_flag`]) once the pick under way is done.
//!
//! A plan the service did not answer (every endpoint tried by the client) is a failed
//! attempt too, followed by a pause that doubles with each failure in a row.
//!
//! Faults: an RMI error (the connection dropped, an alarm) or a gripper error mid-pick ends
//! the attempt as a fault; the agent recovers (reset and continue, or abort and initialize, or
//! a new session), re-homes, opens the jaw, and scans and plans again. When recovery fails
//! the loop ends at once: nothing moves after an unrecovered fault.
//!
//! Every attempt is in the experience store before the arm moves for it and completed after.
//! Poses are base frame here; they meet the user frame in `Agent::uframe_from` and
//! XYZWPR only in the driver.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use grasp_client::{ClientConfig, GraspClient};
use grasp_planner::PointCloud;
use grasp_planner::math::Pose;
use grasp_proto::v1;
use serde_json::{Value, json};

use crate::camera::Cameras;
use crate::cell::CellConfig;
use crate::gripper::driver::Robotiq2fConfig;
use crate::gripper::robotiq::RegisterMap;
use crate::gripper::smc::SmcJaw;
use crate::gripper::{Gripper, GripperError, GripperState, JawMove, Robotiq2f};
use crate::ops::{AgentStatus, Phase};
use crate::rmi::{RmiDriver, RmiError};
use crate::robot::{Motion, Robot};
use crate::store::{CloudArchive, NewAttempt, Outcome, Store, StoredGrasp, cloud_hash};

/// Reconnection tries after a fault before the agent gives up.
const RECOVERY_TRIES: u32 = 5;
/// First pause between reconnection tries; doubles each time.
const RECOVERY_BACKOFF: Duration = Duration::from_millis(100);
/// The pause after the planning service failed to answer, doubling with each failure in a
/// row (up to 16 times).
const PLAN_BACKOFF: Duration = Duration::from_millis(250);
/// The pause before planning again after the service failed to answer for the
/// `in_a_row`-th time in a row: as long as a shedding server said (its retry pushback), or
/// else [`PLAN_BACKOFF`], doubling with each failure in a row up to 16 times.
fn pause_after_service_failure(retry_after: Option<Duration>, in_a_row: u32) -> Duration {
    retry_after.unwrap_or(PLAN_BACKOFF * 2u32.pow(in_a_row.clamp(1, 5) - 1))
}

/// Points this close to a wall are the wall when deciding whether the bin is empty, metres.
const WALL_MARGIN_M: f32 = 0.005;

/// Why the loop could not go on.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The robot could not be reached or set up.
    #[error("robot: {0}")]
    Robot(#[from] RmiError),
    /// The gripper could not be reached or set up.
    #[error("gripper: {0}")]
    Gripper(#[from] GripperError),
    /// The planning service could not be reached.
    #[error("planning service: {0}")]
    Client(#[from] grasp_client::ClientError),
    /// The experience store failed.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The folder for kept clouds could not be made.
    #[error(transparent)]
    Clouds(#[from] crate::store::CloudArchiveError),
    /// The cameras failed.
    #[error(transparent)]
    Capture(#[from] crate::camera::CaptureError),
    /// Recovery after a fault failed; the arm was left where the fault stopped it.
    #[error("not recovered after a fault ({fault}): {detail}")]
    Unrecovered {
        /// The fault.
        fault: String,
        /// Why recovery failed.
        detail: String,
    },
}

/// Why the loop stopped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopReason {
    /// No part left in the bin.
    BinEmpty,
    /// Too many failed attempts in a row.
    Failures(u32),
    /// `picking.max_picks` reached.
    PickLimit,
    /// The cameras had nothing more to give (a replay ran out) or failed.
    Capture(String),
    /// Asked to stop ([`Agent::stop_flag`], SIGTERM in the binary): the pick under way was
    /// finished and the arm parked.
    Requested,
}

/// What the loop did.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Parts delivered.
    pub picks: u32,
    /// Attempts recorded (each executed grasp, and each plan with nothing executable).
    pub attempts: u32,
    /// Attempts that failed without a fault.
    pub failures: u32,
    /// Attempts ended by a device fault (each recovered). Faults count toward
    /// `picking.max_failures_in_a_row` too.
    pub faults: u32,
    /// Plans asked for.
    pub plans: u32,
    /// Wall time of the whole loop, seconds.
    pub elapsed_s: f64,
    /// Why it stopped.
    pub stop: StopReason,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let per_hour = if self.elapsed_s > 0.0 {
            f64::from(self.picks) * 3600.0 / self.elapsed_s
        } else {
            0.0
        };
        write!(
            f,
            "{} picks in {} attempts ({} failed, {} faults), {} plans, {:.1} s ({per_hour:.0} picks/h); stopped: {:?}",
            self.picks,
            self.attempts,
            self.failures,
            self.faults,
            self.plans,
            self.elapsed_s,
            self.stop
        )
    }
}

/// How one attempt ended, before it is stored.
enum Ending {
    Delivered,
    /// Failed; `disturbed`: the bin may have changed (plan again rather than take the next
    /// grasp).
    Failed {
        cause: String,
        disturbed: bool,
    },
    Fault {
        device: &'static str,
        message: String,
    },
}

/// What the loop has counted so far.
#[derive(Debug, Default)]
struct Tally {
    picks: u32,
    attempts: u32,
    failures: u32,
    faults: u32,
    plans: u32,
    in_a_row: u32,
}

impl Tally {
    /// Counts an attempt that failed (`fault`: by a device fault); `Some` when that makes too
    /// many in a row.
    fn failed(&mut self, fault: bool, max_in_a_row: u32) -> Option<StopReason> {
        self.attempts += 1;
        if fault {
            self.faults += 1;
        } else {
            self.failures += 1;
        }
        self.in_a_row += 1;
        (self.in_a_row >= max_in_a_row).then_some(StopReason::Failures(self.in_a_row))
    }
}

/// One plan: what every attempt on it records, and its executable grasps by index.
struct Plan {
    /// The request and the grasps known so far (a streamed plan's grow once its stream ends).
    record: NewAttempt,
    /// Executable grasps not yet tried, best first, by index into `record.grasps`.
    queue: VecDeque<(usize, Pick)>,
    /// A streamed plan's first reachable grasp: the arm heads for its pre-grasp while the
    /// rest of the plan arrives.
    lead: Option<(usize, Pick)>,
    /// The grasps tried from this plan.
    tried: Vec<Pose>,
    /// The failure to record when nothing is executable.
    failure: String,
    /// The service did not answer (unreachable, shedding, past the deadline).
    service_failed: bool,
    /// When a shedding server said to come back (its retry pushback).
    retry_after: Option<Duration>,
    /// A streamed plan with a lead: the rest of the stream, read in the background while the
    /// arm moves (aborted, which cancels the call, when the plan is dropped).
    /// Its result: the ranked grasps, or, when the stream ended early (a deadline, a replica
    /// lost mid-stream), the grasps it had sent, best score first.
    rest: Option<tokio::task::JoinHandle<Vec<v1::Grasp>>>,
}

impl Plan {
    /// A plan of `grasps` (best first), none tried yet.
    fn of(cell: &CellConfig, record: NewAttempt, grasps: &[v1::Grasp]) -> Self {
        Self::with(record, grasps, executable(cell, grasps, &[]))
    }

    /// A streamed plan whose last grasp sent, `lead`, the arm reaches (the caller sets `rest`
    /// to the task that reads the stream on).
    fn leading(record: NewAttempt, sent: &[v1::Grasp], lead: Pick) -> Self {
        let mut plan = Self::with(record, sent, VecDeque::new());
        plan.lead = Some((sent.len() - 1, lead));
        plan
    }

    fn with(mut record: NewAttempt, grasps: &[v1::Grasp], queue: VecDeque<(usize, Pick)>) -> Self {
        record.grasps = grasps_json(grasps);
        Self {
            record,
            failure: format!("no executable grasp among {} planned", grasps.len()),
            queue,
            lead: None,
            tried: Vec::new(),
            service_failed: false,
            retry_after: None,
            rest: None,
        }
    }

    /// A plan the service did not give; `retry_after` when it said when to come back.
    fn failed(
        record: NewAttempt,
        why: &dyn std::fmt::Display,
        retry_after: Option<Duration>,
    ) -> Self {
        Self {
            record,
            queue: VecDeque::new(),
            lead: None,
            tried: Vec::new(),
            failure: format!("planning failed: {why}"),
            service_failed: true,
            retry_after,
            rest: None,
        }
    }

    /// Whether no grasp of it can be tried.
    fn is_empty(&self) -> bool {
        self.queue.is_empty() && self.lead.is_none() && self.rest.is_none()
    }

    /// Waits for a streamed plan's end: its final ranking (or the grasps sent, when it ended
    /// early) becomes the plan, less the grasps already tried.
    async fn finish(&mut self, cell: &CellConfig) {
        if let Some(rest) = self.rest.take() {
            // A task that panicked or was aborted leaves the grasps already known.
            if let Ok(grasps) = rest.await {
                self.record.grasps = grasps_json(&grasps);
                self.queue = executable(cell, &grasps, &self.tried);
            }
        }
        if let Some(lead) = self.lead.take()
            && self.queue.is_empty()
            && !self.tried.iter().any(|t| same_pose(t, &lead.1.grasp))
        {
            self.queue.push_back(lead);
        }
    }

    /// The next grasp to try, best first (a streamed plan's once its ranking is in).
    async fn next(&mut self, cell: &CellConfig) -> Option<(usize, Pick)> {
        self.finish(cell).await;
        let next = self.queue.pop_front()?;
        self.tried.push(next.1.grasp);
        Some(next)
    }
}

impl Drop for Plan {
    fn drop(&mut self) {
        if let Some(rest) = &self.rest {
            rest.abort();
        }
    }
}

/// A grasp as the loop uses it: base-frame poses.
#[derive(Debug, Clone, Copy)]
struct Pick {
    grasp: Pose,
    pregrasp: Pose,
    lift: Pose,
    width_m: f64,
    open_width_m: f64,
}

/// The cell's gripper: a Robotiq on its own Modbus TCP connection, or the SMC jaw driven
/// through the robot's I/O.
enum Jaw {
    Robotiq(Robotiq2f),
    Smc(SmcJaw),
}

impl Jaw {
    fn max_width_m(&self) -> f64 {
        match self {
            Self::Robotiq(g) => g.max_width_m(),
            Self::Smc(j) => j.max_width_m(),
        }
    }
}

/// An attempt recorded and about to run: its store ID, the grasp's index in the plan's
/// grasps, the pick, when it started, and how the motion before it went (a streamed plan's
/// heading).
struct Begun {
    id: i64,
    k: usize,
    pick: Pick,
    start: Instant,
    heading: Result<(), Ending>,
}

/// What [`Agent::gripper_call`] asks the gripper.
#[derive(Debug, Clone, Copy)]
enum GripperCall {
    Move(JawMove),
    State,
    Activate,
}

/// The agent: the cell's devices, the planning client and the store.
pub struct Agent {
    cell: CellConfig,
    rmi_addr: SocketAddr,
    robot: Option<RmiDriver>,
    gripper: Jaw,
    cameras: Cameras,
    client: GraspClient,
    store: Store,
    /// Where each planned cloud is kept, when the cell description asks for it.
    clouds: Option<Arc<CloudArchive>>,
    stop: Arc<AtomicBool>,
    status: Arc<AgentStatus>,
    /// The capture the pick under way started from (reset by each delivery).
    cycle_from: Option<Instant>,
}

impl Agent {
    /// Connects to everything: the planning service, the controller at `rmi_addr`
    /// (initialized, frames set), the gripper (a Robotiq at `gripper_addr`, or the SMC jaw on
    /// the robot's I/O; activated), and the store.
    pub async fn connect(
        cell: CellConfig,
        rmi_addr: SocketAddr,
        gripper_addr: Option<SocketAddr>,
        cameras: Cameras,
    ) -> Result<Self, AgentError> {
        let store = Store::open(&cell.store.path)?;
        let clouds = match &cell.store.clouds_dir {
            Some(dir) => Some(Arc::new(CloudArchive::open(dir, cell.store.keep_clouds)?)),
            None => None,
        };
        let timeout = Duration::from_secs_f64(cell.robot.command_timeout_s);
        let client = connect_client(&cell).await?;
        let mut robot = open_session(&cell, rmi_addr).await?;
        let jaw_timeout = Duration::from_secs_f64(cell.gripper.timeout_s);
        let gripper = match (
            cell.gripper.driver.robotiq(),
            gripper_addr,
            &cell.gripper.smc,
        ) {
            (Some(model), Some(addr), _) => {
                let mut gripper = Robotiq2f::connect(
                    Robotiq2fConfig {
                        addr,
                        unit_id: cell.gripper.unit_id,
                        registers: RegisterMap::TCP,
                        model,
                    },
                    timeout,
                )
                .await?;
                gripper.activate(jaw_timeout).await?;
                Jaw::Robotiq(gripper)
            }
            (None, _, Some(smc)) => {
                let mut jaw = SmcJaw::new(smc.clone());
                jaw.activate(&mut robot, jaw_timeout).await?;
                Jaw::Smc(jaw)
            }
            _ => {
                return Err(AgentError::Gripper(GripperError::NotActive {
                    operation: "connecting: no gripper address (a Robotiq) or [gripper.smc] table",
                }));
            }
        };
        Ok(Self {
            cell,
            rmi_addr,
            robot: Some(robot),
            gripper,
            cameras,
            client,
            store,
            clouds,
            stop: Arc::new(AtomicBool::new(false)),
            status: Arc::new(AgentStatus::new()),
            cycle_from: None,
        })
    }

    /// The metrics and phase its admin port serves ([`grasp_ops::router`]).
    #[must_use]
    pub fn status(&self) -> Arc<AgentStatus> {
        self.status.clone()
    }

    /// Set it to stop the loop after the pick under way (the arm is parked first).
    #[must_use]
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// The experience store.
    #[must_use]
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Picks until the bin is empty or the loop has to stop; prints a line per attempt.
    pub async fn run(&mut self) -> Result<Summary, AgentError> {
        let started = Instant::now();
        let mut tally = Tally::default();
        if let Err(fault) = self.park().await {
            self.recover(&fault).await?;
        }
        self.status.set_phase(Phase::Picking);
        let stop = loop {
            if self.stop.load(Ordering::Relaxed) {
                break StopReason::Requested;
            }
            // Capture.
            self.cycle_from.get_or_insert_with(Instant::now);
            // Shared with the task that keeps it: a scan is megabytes.
            let cloud = match self.cameras.capture() {
                Ok(cloud) => Arc::new(cloud),
                Err(e) => {
                    self.status.fault("cameras");
                    break StopReason::Capture(e.to_string());
                }
            };
            if bin_is_empty(&self.cell, &cloud) {
                break StopReason::BinEmpty;
            }
            // Kept for training, off the runtime's threads (a file write and a folder
            // listing); a cloud that cannot be kept costs a sample, not the pick.
            if let Some(archive) = &self.clouds {
                let (archive, kept) = (archive.clone(), Arc::clone(&cloud));
                match tokio::task::spawn_blocking(move || archive.keep(&kept)).await {
                    Ok(Ok(_)) => {}
                    Ok(Err(e)) => tracing::warn!(error = %e, "the cloud was not kept"),
                    Err(e) => tracing::warn!(error = %e, "keeping the cloud failed"),
                }
            }
            // Plan.
            tally.plans += 1;
            let seed = u64::from(tally.plans);
            let mut plan = if self.cell.server.stream_plans {
                plan_streamed(&self.cell, &self.client, &cloud, seed).await
            } else {
                plan(&self.cell, &self.client, &cloud, seed).await
            };
            if !plan.service_failed {
                self.status.plan(plan.record.plan_s);
            }
            // Pick, best executable grasp first; then capture again.
            if let Some(stop) = self.pick_from(&mut plan, &mut tally).await? {
                break stop;
            }
        };
        // Park; a fault here is recovered like any other (which parks again).
        if let Err(fault) = self.park().await {
            self.recover(&fault).await?;
        }
        self.status.set_phase(Phase::Stopped(format!("{stop:?}")));
        let summary = Summary {
            picks: tally.picks,
            attempts: tally.attempts,
            failures: tally.failures,
            faults: tally.faults,
            plans: tally.plans,
            elapsed_s: started.elapsed().as_secs_f64(),
            stop,
        };
        println!("summary: {summary}");
        tracing::info!(picks = summary.picks, attempts = summary.attempts, failures = summary.failures, faults = summary.faults, plans = summary.plans, elapsed_s = summary.elapsed_s, stop = ?summary.stop, "stopped");
        Ok(summary)
    }

    /// Tries the plan's executable grasps in order until one delivers, one disturbs the bin,
    /// or a fault; `Some` when the loop must stop.
    async fn pick_from(
        &mut self,
        plan: &mut Plan,
        tally: &mut Tally,
    ) -> Result<Option<StopReason>, AgentError> {
        let limits = self.cell.picking;
        if plan.is_empty() {
            let id = self.store.begin(&plan.record)?;
            self.store
                .finish(id, Outcome::Failed, Some(&plan.failure), 0.0, &json!([]))?;
            println!("attempt {id}: failed: {}", plan.failure);
            tracing::warn!(attempt = id, outcome = "failed", cause = %plan.failure, plan_s = plan.record.plan_s, "attempt");
            self.status.attempt("failed");
            let stop = tally.failed(false, limits.max_failures_in_a_row);
            if plan.service_failed && stop.is_none() {
                // The client has tried every endpoint: give the service time to come back.
                tokio::time::sleep(pause_after_service_failure(
                    plan.retry_after,
                    tally.in_a_row,
                ))
                .await;
            }
            return Ok(stop);
        }
        while let Some(Begun {
            id,
            k,
            pick,
            start,
            heading,
        }) = self.begin_attempt(plan).await?
        {
            let ending = match heading {
                Ok(()) => self.execute(&pick).await,
                Err(fault) => fault,
            };
            let execute_s = start.elapsed().as_secs_f64();
            match ending {
                Ending::Delivered => {
                    self.store
                        .finish(id, Outcome::Success, None, execute_s, &json!([]))?;
                    tally.attempts += 1;
                    tally.picks += 1;
                    tally.in_a_row = 0;
                    self.status.attempt("success");
                    if let Some(from) = self.cycle_from.take() {
                        self.status.cycle(from.elapsed().as_secs_f64());
                    }
                    println!(
                        "attempt {id}: pick {} delivered (grasp {} of the plan, plan {:.2} s, pick {execute_s:.2} s)",
                        tally.picks,
                        k + 1,
                        plan.record.plan_s
                    );
                    tracing::info!(
                        attempt = id,
                        outcome = "success",
                        grasp = k,
                        picks = tally.picks,
                        plan_s = plan.record.plan_s,
                        execute_s,
                        "attempt"
                    );
                    let limit = limits.max_picks > 0 && tally.picks >= limits.max_picks;
                    return Ok(limit.then_some(StopReason::PickLimit));
                }
                Ending::Failed { cause, disturbed } => {
                    self.store
                        .finish(id, Outcome::Failed, Some(&cause), execute_s, &json!([]))?;
                    println!("attempt {id}: failed (grasp {}): {cause}", k + 1);
                    tracing::warn!(attempt = id, outcome = "failed", grasp = k, cause = %cause, plan_s = plan.record.plan_s, execute_s, "attempt");
                    self.status.attempt("failed");
                    if let Some(stop) = tally.failed(false, limits.max_failures_in_a_row) {
                        return Ok(Some(stop));
                    }
                    if disturbed {
                        return Ok(None);
                    }
                }
                Ending::Fault { device, message } => {
                    let cause = format!("{device} fault: {message}");
                    let faults = json!([{ "device": device, "message": message }]);
                    self.store
                        .finish(id, Outcome::Fault, Some(&cause), execute_s, &faults)?;
                    let stop = tally.failed(true, limits.max_failures_in_a_row);
                    println!("attempt {id}: {cause}; recovering");
                    tracing::error!(attempt = id, outcome = "fault", grasp = k, device, cause = %cause, execute_s, "attempt");
                    self.status.attempt("fault");
                    self.status.fault(device);
                    self.recover(&cause).await?;
                    return Ok(stop);
                }
            }
        }
        Ok(None)
    }

    /// Records the plan's next attempt before the arm moves for it; `None` when the plan has
    /// no grasp left. A streamed plan's first attempt starts at once, recorded with the grasps
    /// sent so far: the arm heads for the lead's pre-grasp while the ranking comes in, and the
    /// attempt goes on with the best grasp of it (`heading`: how that motion went).
    async fn begin_attempt(&mut self, plan: &mut Plan) -> Result<Option<Begun>, AgentError> {
        let Some((lead_k, lead)) = plan.lead else {
            let Some((k, pick)) = plan.next(&self.cell).await else {
                return Ok(None);
            };
            let id = self.store.begin(&NewAttempt {
                executed: Some(k),
                ..plan.record.clone()
            })?;
            return Ok(Some(Begun {
                id,
                k,
                pick,
                start: Instant::now(),
                heading: Ok(()),
            }));
        };
        let id = self.store.begin(&NewAttempt {
            executed: Some(lead_k),
            ..plan.record.clone()
        })?;
        let start = Instant::now();
        let cell = self.cell.clone();
        let toward = Motion::Joint {
            uframe_from_tool: self.uframe_from(&lead.pregrasp),
            speed_percent: cell.robot.transit_speed_percent,
        };
        let (heading, ()) = tokio::join!(self.move_to(toward), plan.finish(&cell));
        // The lead stays in the plan when the ranking has nothing better.
        let (k, pick) = plan.next(&cell).await.unwrap_or((lead_k, lead));
        self.store.replan(id, &plan.record.grasps, Some(k))?;
        Ok(Some(Begun {
            id,
            k,
            pick,
            start,
            heading,
        }))
    }

    /// Ends the sessions: the controller's (`FRC_Abort`, `FRC_Disconnect`).
    pub async fn close(mut self) -> Result<(), AgentError> {
        if let Some(robot) = self.robot.take() {
            robot.close(self.command_timeout()).await?;
        }
        Ok(())
    }

    fn command_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.cell.robot.command_timeout_s)
    }

    fn motion_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.cell.robot.motion_timeout_s)
    }

    fn jaw_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.cell.gripper.timeout_s)
    }

    /// `base_from_tool` in the controller's user frame.
    fn uframe_from(&self, base_from_tool: &Pose) -> Pose {
        self.cell.robot.base_from_uframe.pose().inverse() * base_from_tool
    }

    /// One pick, from wherever the arm is to home again.
    async fn execute(&mut self, pick: &Pick) -> Ending {
        match self.pick_steps(pick).await {
            Ok(ending) => ending,
            Err(fault) => fault,
        }
    }

    async fn pick_steps(&mut self, pick: &Pick) -> Result<Ending, Ending> {
        let r = self.cell.robot.clone();
        let (speed_m_s, force_n) = (self.cell.gripper.speed_m_s, self.cell.gripper.force_n);
        let jaw = move |width_m: f64| JawMove {
            width_m,
            speed_m_s,
            force_n,
        };
        // Pre-grasp, open, approach, close.
        self.move_to(Motion::Joint {
            uframe_from_tool: self.uframe_from(&pick.pregrasp),
            speed_percent: r.transit_speed_percent,
        })
        .await?;
        self.jaws(jaw(pick.open_width_m)).await?;
        let approach = |to: &Pose, agent: &Self| Motion::Linear {
            uframe_from_tool: agent.uframe_from(to),
            speed_m_s: r.approach_speed_m_s,
        };
        self.move_to(approach(&pick.grasp, self)).await?;
        let closed = self.jaws(jaw(0.0)).await?;
        // Check object detection: nothing held → retreat and try the next grasp.
        if !closed.holds_object() {
            self.jaws(jaw(pick.open_width_m)).await?;
            self.move_to(approach(&pick.pregrasp, self)).await?;
            return Ok(Ending::Failed {
                cause: format!(
                    "the gripper detected no object (closed to {:.1} mm, planned {:.1} mm)",
                    closed.width_m * 1e3,
                    pick.width_m * 1e3
                ),
                disturbed: false,
            });
        }
        // Lift, verify.
        self.move_to(Motion::Linear {
            uframe_from_tool: self.uframe_from(&pick.lift),
            speed_m_s: r.lift_speed_m_s,
        })
        .await?;
        let held = self.jaw_state().await?;
        if !held.holds_object() {
            self.jaws(jaw(pick.open_width_m)).await?;
            self.park().await.map_err(|m| fault("robot", m))?;
            return Ok(Ending::Failed {
                cause: "the part was lost on the lift".into(),
                disturbed: true,
            });
        }
        // Drop pose, release, home.
        self.move_to(Motion::Joint {
            uframe_from_tool: self.uframe_from(&r.drop_pose.pose()),
            speed_percent: r.transit_speed_percent,
        })
        .await?;
        let at_drop = self.jaw_state().await?;
        self.jaws(jaw(self.gripper.max_width_m())).await?;
        self.park().await.map_err(|m| fault("robot", m))?;
        if !at_drop.holds_object() {
            return Ok(Ending::Failed {
                cause: "the part was lost on the way to the drop pose".into(),
                disturbed: true,
            });
        }
        Ok(Ending::Delivered)
    }

    async fn move_to(&mut self, motion: Motion) -> Result<(), Ending> {
        let timeout = self.motion_timeout();
        let robot = self
            .robot
            .as_mut()
            .ok_or_else(|| fault("robot", "no RMI session".into()))?;
        robot
            .move_to(&motion, timeout)
            .await
            .map_err(|e| fault("robot", e.to_string()))
    }

    async fn jaws(&mut self, jaw_move: JawMove) -> Result<GripperState, Ending> {
        let timeout = self.jaw_timeout();
        self.gripper_call(GripperCall::Move(jaw_move), timeout)
            .await
            .map_err(|e| fault("gripper", e.to_string()))
    }

    async fn jaw_state(&mut self) -> Result<GripperState, Ending> {
        let timeout = self.jaw_timeout();
        self.gripper_call(GripperCall::State, timeout)
            .await
            .map_err(|e| fault("gripper", e.to_string()))
    }

    /// One gripper call, on the Robotiq's own connection or, for the SMC jaw, over the
    /// robot's RMI session.
    async fn gripper_call(
        &mut self,
        call: GripperCall,
        timeout: Duration,
    ) -> Result<GripperState, GripperError> {
        match &mut self.gripper {
            Jaw::Robotiq(g) => match call {
                GripperCall::Move(m) => g.move_jaws(m, timeout).await,
                GripperCall::State => g.state(timeout).await,
                GripperCall::Activate => {
                    g.activate(timeout).await?;
                    g.state(timeout).await
                }
            },
            Jaw::Smc(jaw) => {
                let robot = self.robot.as_mut().ok_or(GripperError::NotActive {
                    operation: "the SMC jaw (no RMI session)",
                })?;
                match call {
                    GripperCall::Move(m) => jaw.move_jaws(robot, m, timeout).await,
                    GripperCall::State => jaw.state(robot, timeout).await,
                    GripperCall::Activate => {
                        jaw.activate(robot, timeout).await?;
                        jaw.state(robot, timeout).await
                    }
                }
            }
        }
    }

    /// Home, by joints.
    async fn park(&mut self) -> Result<(), String> {
        let motion = Motion::Joints {
            joints: self.cell.home_joints(),
            speed_percent: self.cell.robot.transit_speed_percent,
        };
        let timeout = self.motion_timeout();
        let robot = self.robot.as_mut().ok_or("no RMI session")?;
        robot
            .move_to(&motion, timeout)
            .await
            .map_err(|e| e.to_string())
    }

    /// After a fault: the controller recovered (or a new session), the gripper re-activated
    /// if it faulted, the arm home and the jaw open. Fails, leaving everything still, when
    /// any step does.
    async fn recover(&mut self, fault: &str) -> Result<(), AgentError> {
        self.status.set_phase(Phase::Recovering);
        let status = self.status.clone();
        let unrecovered = |detail: String| {
            status.set_phase(Phase::Stopped(format!("not recovered: {detail}")));
            AgentError::Unrecovered {
                fault: fault.to_owned(),
                detail,
            }
        };
        let timeout = self.command_timeout();
        let recovered = match self.robot.as_mut() {
            Some(robot) => robot.recover(timeout).await.is_ok(),
            None => false,
        };
        if !recovered {
            self.robot = None;
            let mut backoff = RECOVERY_BACKOFF;
            let mut last = String::new();
            for _ in 0..RECOVERY_TRIES {
                match open_session(&self.cell, self.rmi_addr).await {
                    Ok(robot) => {
                        self.robot = Some(robot);
                        break;
                    }
                    Err(e) => last = e.to_string(),
                }
                tokio::time::sleep(backoff).await;
                backoff *= 2;
            }
            if self.robot.is_none() {
                return Err(unrecovered(format!(
                    "reconnecting to the controller: {last}"
                )));
            }
        }
        let jaw_timeout = self.jaw_timeout();
        let state = self.gripper_call(GripperCall::State, jaw_timeout).await;
        if state.is_err() || state.as_ref().is_ok_and(|s| !s.active || s.fault != 0) {
            self.gripper_call(GripperCall::Activate, jaw_timeout)
                .await
                .map_err(|e| unrecovered(format!("re-activating the gripper: {e}")))?;
        }
        self.park()
            .await
            .map_err(|e| unrecovered(format!("re-homing: {e}")))?;
        let open = JawMove {
            width_m: self.gripper.max_width_m(),
            speed_m_s: self.cell.gripper.speed_m_s,
            force_n: self.cell.gripper.force_n,
        };
        self.gripper_call(GripperCall::Move(open), jaw_timeout)
            .await
            .map_err(|e| unrecovered(format!("opening the gripper: {e}")))?;
        println!("recovered: robot re-homed, jaw open");
        self.status.set_phase(Phase::Picking);
        Ok(())
    }
}

/// What a dry run found on one capture.
#[derive(Debug, Clone, PartialEq)]
pub struct DryRun {
    /// Points captured.
    pub points: usize,
    /// Whether the bin looked empty (then nothing was planned).
    pub bin_empty: bool,
    /// Grasps the server returned.
    pub planned: usize,
    /// Their indices (best first) that the arm reaches: pre-grasp, grasp and lift.
    pub executable: Vec<usize>,
    /// Planning time, seconds.
    pub plan_s: f64,
    /// Why nothing is executable, when so.
    pub failure: Option<String>,
}

/// Captures once, plans, and checks which grasps the arm reaches, without connecting to the
/// robot or the gripper: nothing moves.
pub async fn dry_run(cell: &CellConfig, cameras: &mut Cameras) -> Result<DryRun, AgentError> {
    let client = connect_client(cell).await?;
    let cloud = cameras.capture()?;
    if bin_is_empty(cell, &cloud) {
        return Ok(DryRun {
            points: cloud.len(),
            bin_empty: true,
            planned: 0,
            executable: Vec::new(),
            plan_s: 0.0,
            failure: None,
        });
    }
    let plan = plan(cell, &client, &cloud, 1).await;
    let executable: Vec<usize> = plan.queue.iter().map(|(k, _)| *k).collect();
    Ok(DryRun {
        points: cloud.len(),
        bin_empty: false,
        planned: plan.record.grasps.as_array().map_or(0, Vec::len),
        failure: executable.is_empty().then(|| plan.failure.clone()),
        executable,
        plan_s: plan.record.plan_s,
    })
}

async fn connect_client(cell: &CellConfig) -> Result<GraspClient, AgentError> {
    Ok(GraspClient::connect(&ClientConfig {
        endpoints: cell.server.endpoints.clone(),
        connect_timeout: Duration::from_secs_f64(cell.server.connect_timeout_s),
        deadline: Duration::from_secs_f64(cell.server.plan_deadline_s),
        ..ClientConfig::default()
    })
    .await?)
}

/// Whether fewer than `picking.empty_below_points` points lie inside the bin above its
/// floor (away from its walls).
fn bin_is_empty(cell: &CellConfig, cloud: &PointCloud) -> bool {
    let b = &cell.bin;
    let lo = [
        b.inner_min_m[0] as f32 + WALL_MARGIN_M,
        b.inner_min_m[1] as f32 + WALL_MARGIN_M,
        (b.inner_min_m[2] + cell.picking.floor_margin_m) as f32,
    ];
    let hi = [
        b.inner_max_m[0] as f32 - WALL_MARGIN_M,
        b.inner_max_m[1] as f32 - WALL_MARGIN_M,
        b.inner_max_m[2] as f32 + 0.1,
    ];
    let inside = cloud
        .points()
        .iter()
        .filter(|p| (0..3).all(|i| p[i] > lo[i] && p[i] < hi[i]))
        .count();
    inside < cell.picking.empty_below_points
}

/// What every attempt on a plan of `cloud` records, before any grasp is known.
fn record_of(cell: &CellConfig, cloud: &PointCloud, request: &v1::PlanGraspsRequest) -> NewAttempt {
    NewAttempt {
        cloud_hash: cloud_hash(cloud),
        cloud_points: cloud.len(),
        request: request_json(cell, request),
        grasps: json!([]),
        executed: None,
        plan_s: 0.0,
    }
}

/// Plans on `cloud` (base frame) with `seed` in one call (`PlanGrasps`), and checks which
/// grasps the arm reaches.
async fn plan(cell: &CellConfig, client: &GraspClient, cloud: &PointCloud, seed: u64) -> Plan {
    let request = request(cell, cloud, seed);
    let record = record_of(cell, cloud, &request);
    let start = Instant::now();
    let planned = client.plan(request).await;
    let mut plan = match planned {
        Ok(reply) => Plan::of(cell, record, &reply.grasps),
        Err(e) => Plan::failed(record, &e, e.retry_after()),
    };
    plan.record.plan_s = start.elapsed().as_secs_f64();
    plan
}

/// Plans on `cloud` with `seed` over `StreamGrasps`, returning as soon as a grasp the arm
/// reaches arrives: the arm starts on it while the rest of the stream is read in the
/// background, and the grasps tried after it come from the final ranking. When the stream ends
/// early (a deadline, a replica lost after its first message) the grasps it sent are the plan,
/// best score first. `plan_s` is the time until the arm could move.
async fn plan_streamed(
    cell: &CellConfig,
    client: &GraspClient,
    cloud: &PointCloud,
    seed: u64,
) -> Plan {
    use v1::stream_grasps_response::Event;
    let request = request(cell, cloud, seed);
    let record = record_of(cell, cloud, &request);
    let start = Instant::now();
    let mut stream = match client.stream(request).await {
        Ok(stream) => stream,
        Err(e) => {
            let mut plan = Plan::failed(record, &e, e.retry_after());
            plan.record.plan_s = start.elapsed().as_secs_f64();
            return plan;
        }
    };
    let mut sent: Vec<v1::Grasp> = Vec::new();
    let mut plan = loop {
        match stream.message().await {
            Ok(Some(v1::StreamGraspsResponse {
                event: Some(Event::Grasp(grasp)),
            })) => {
                let pick = pick_of(cell, &grasp).filter(|p| reachable(cell, p));
                sent.push(grasp);
                if let Some(pick) = pick {
                    let mut plan = Plan::leading(record, &sent, pick);
                    plan.rest = Some(tokio::spawn(read_rest(stream, sent)));
                    break plan;
                }
            }
            Ok(Some(v1::StreamGraspsResponse {
                event: Some(Event::Result(reply)),
            })) => break Plan::of(cell, record, &reply.grasps),
            Ok(Some(v1::StreamGraspsResponse { event: None })) => {}
            Ok(None) => break Plan::of(cell, record, &best_first(sent)),
            Err(status) if sent.is_empty() => {
                break Plan::failed(record, &status.message(), None);
            }
            Err(status) => {
                tracing::warn!(code = ?status.code(), grasps = sent.len(), "the plan's stream ended early; going on with the grasps it sent");
                break Plan::of(cell, record, &best_first(sent));
            }
        }
    };
    plan.record.plan_s = start.elapsed().as_secs_f64();
    plan
}

/// The rest of a plan's stream: the ranked result, or the grasps sent when it ends early.
async fn read_rest(
    mut stream: grasp_client::GraspStream,
    mut sent: Vec<v1::Grasp>,
) -> Vec<v1::Grasp> {
    use v1::stream_grasps_response::Event;
    loop {
        match stream.message().await {
            Ok(Some(v1::StreamGraspsResponse {
                event: Some(Event::Grasp(grasp)),
            })) => sent.push(grasp),
            Ok(Some(v1::StreamGraspsResponse {
                event: Some(Event::Result(reply)),
            })) => return reply.grasps,
            Ok(Some(v1::StreamGraspsResponse { event: None })) => {}
            Ok(None) | Err(_) => return best_first(sent),
        }
    }
}

/// Streamed grasps (in the order found) best score first.
fn best_first(mut grasps: Vec<v1::Grasp>) -> Vec<v1::Grasp> {
    grasps.sort_by(|a, b| b.score.total_cmp(&a.score));
    grasps
}

/// The grasps of `grasps` the arm reaches, in order, by index, leaving out those `tried`.
fn executable(cell: &CellConfig, grasps: &[v1::Grasp], tried: &[Pose]) -> VecDeque<(usize, Pick)> {
    grasps
        .iter()
        .enumerate()
        .filter_map(|(k, g)| pick_of(cell, g).map(|p| (k, p)))
        .filter(|(_, p)| reachable(cell, p) && !tried.iter().any(|t| same_pose(t, &p.grasp)))
        .collect()
}

/// Whether two poses are one (a grasp streamed, then ranked, is sent with the same pose).
fn same_pose(a: &Pose, b: &Pose) -> bool {
    const EPS: f64 = 1e-9;
    (a.translation.vector - b.translation.vector).norm() < EPS
        && a.rotation.angle_to(&b.rotation) < EPS
}

/// The plan request for `cloud` (base frame), with `seed`.
fn request(cell: &CellConfig, cloud: &PointCloud, seed: u64) -> v1::PlanGraspsRequest {
    let g = &cell.gripper;
    let gripper = match (&g.catalogue, &g.file) {
        (Some(name), _) => v1::GripperRef {
            source: Some(v1::gripper_ref::Source::Name(name.clone())),
        },
        (None, file) => {
            // Validated at load: the file parses.
            let spec = file
                .as_deref()
                .and_then(|p| std::fs::read_to_string(p).ok())
                .and_then(|t| toml::from_str::<grasp_planner::GripperSpec>(&t).ok());
            v1::GripperRef {
                source: spec.map(|s| {
                    v1::gripper_ref::Source::Spec(grasp_proto::convert::to_gripper_spec(&s))
                }),
            }
        }
    };
    let b = &cell.bin;
    v1::PlanGraspsRequest {
        cloud: Some(grasp_proto::convert::encode_cloud(cloud, "base")),
        gripper: Some(gripper),
        max_grasps: cell.server.max_grasps,
        max_isf_runs: cell.server.max_isf_runs,
        seed,
        bin: Some(grasp_proto::convert::to_bin_spec(&b.spec())),
        robot: Some(v1::RobotModel {
            kind: v1::RobotKind::FanucLrMate200id7l.into(),
            scene_from_base: Some(grasp_proto::convert::to_pose(&Pose::identity())),
            flange_from_tool: Some(grasp_proto::convert::to_pose(
                &cell.robot.flange_from_tool.pose(),
            )),
        }),
        clearance_m: cell.server.clearance_m,
        ..Default::default()
    }
}

/// The request as stored: everything but the cloud.
fn request_json(cell: &CellConfig, request: &v1::PlanGraspsRequest) -> Value {
    json!({
        "gripper": cell.gripper.catalogue.clone().map_or_else(
            || json!({ "file": cell.gripper.file }),
            |name| json!({ "name": name }),
        ),
        "frame_id": "base",
        "max_grasps": request.max_grasps,
        "max_isf_runs": request.max_isf_runs,
        "seed": request.seed,
        "clearance_m": request.clearance_m,
        "deadline_s": cell.server.plan_deadline_s,
        "stream": cell.server.stream_plans,
        "bin": cell.bin,
        "robot": {
            "kind": cell.robot.kind,
            "flange_from_tool": cell.robot.flange_from_tool,
        },
    })
}

/// A wire grasp as base-frame poses; `None` when a pose does not decode.
fn pick_of(cell: &CellConfig, g: &v1::Grasp) -> Option<Pick> {
    let grasp = grasp_proto::convert::pose("scene_from_tool", g.scene_from_tool.as_ref()?).ok()?;
    let pregrasp = grasp_proto::convert::pose("pregrasp", g.pregrasp.as_ref()?).ok()?;
    let lift = nalgebra::Translation3::new(0.0, 0.0, cell.robot.lift_m) * grasp;
    let open_width_m = if g.open_width_m > g.width_m {
        g.open_width_m
    } else {
        g.width_m + 0.01
    };
    Some(Pick {
        grasp,
        pregrasp,
        lift,
        width_m: g.width_m,
        open_width_m: open_width_m.min(cell.gripper.stroke_m()),
    })
}

/// Whether the arm reaches the pick's pre-grasp, grasp and lift poses.
fn reachable(cell: &CellConfig, pick: &Pick) -> bool {
    let model = cell.robot_model();
    [pick.pregrasp, pick.grasp, pick.lift]
        .iter()
        .all(|p| !model.inverse(p).is_empty())
}

fn fault(device: &'static str, message: String) -> Ending {
    Ending::Fault { device, message }
}

/// A new RMI session: connect, initialize (recovering an alarm left from before), frames.
async fn open_session(cell: &CellConfig, rmi_addr: SocketAddr) -> Result<RmiDriver, RmiError> {
    let timeout = Duration::from_secs_f64(cell.robot.command_timeout_s);
    let mut robot = RmiDriver::connect(rmi_addr, timeout).await?;
    if let Err(e) = robot.initialize(timeout).await {
        match e {
            RmiError::Rejected { .. } => {
                robot.recover(timeout).await?;
            }
            other => return Err(other),
        }
    }
    robot
        .set_uframe_utool(cell.robot.uframe_number, cell.robot.utool_number, timeout)
        .await?;
    Ok(robot)
}

/// The grasps as stored ([`StoredGrasp`]): ranks, base-frame poses, widths and scores.
fn grasps_json(grasps: &[v1::Grasp]) -> Value {
    let pose = |p: Option<&v1::Pose>| {
        p.and_then(|p| grasp_proto::convert::pose("pose", p).ok())
            .map(|p| crate::cell::PoseConfig::from_pose(&p))
    };
    let stored: Vec<StoredGrasp> = grasps
        .iter()
        .map(|g| StoredGrasp {
            rank: g.rank,
            base_from_tool: pose(g.scene_from_tool.as_ref()),
            pregrasp: pose(g.pregrasp.as_ref()),
            width_m: g.width_m,
            open_width_m: g.open_width_m,
            score: g.score,
            fitting_error: g.fitting_error,
        })
        .collect();
    serde_json::to_value(stored).unwrap_or(Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shedding_servers_turn_is_waited_for_else_the_backoff_doubles() {
        let turn = Duration::from_millis(1234);
        assert_eq!(pause_after_service_failure(Some(turn), 3), turn);
        let waits: Vec<Duration> = (1..=7)
            .map(|n| pause_after_service_failure(None, n))
            .collect();
        assert_eq!(waits[0], PLAN_BACKOFF);
        assert_eq!(waits[1], 2 * PLAN_BACKOFF);
        assert_eq!(waits[4], 16 * PLAN_BACKOFF);
        assert_eq!(waits[6], 16 * PLAN_BACKOFF, "capped at 16 times");
    }
}
