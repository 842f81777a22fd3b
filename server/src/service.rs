//! The `grasp.v1.GraspPlanner` handlers: convert, call the planner, convert back.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use grasp_planner::{Cancel, CloudError, Gripper, Mode, ObjectSurface, PlanRequest};
use grasp_proto::v1::{self, grasp_planner_server::GraspPlanner, gripper_ref::Source};
use grasp_proto::{convert, plan};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::{Request, Response, Status};

use crate::admission::{Admitted, Turns};
use crate::catalogue::{Catalogue, DEFAULT_GRIPPER};
use crate::config::Config;
use crate::error::ServiceError;
use crate::metrics::{Arrival, Metrics, request_timeout};

/// Grasps a stream may buffer ahead of a slow client before planning waits for it.
const STREAM_BUFFER: usize = 16;
/// The shortest time budget handed to the planner (it then returns what it has).
const MIN_BUDGET_S: f64 = 1e-3;

/// Time kept back from the client's deadline to encode and send the reply, and for the
/// planner's last uninterruptible step (reading one part, one collision check): a tenth of
/// the time, plus 3 ms, at most 100 ms.
fn reply_margin(remaining: Duration) -> Duration {
    (remaining / 10 + Duration::from_millis(3)).min(Duration::from_millis(100))
}

/// A checked planning request holding its plan slot.
#[derive(Debug)]
pub struct Job {
    request: v1::PlanGraspsRequest,
    gripper: Arc<Gripper>,
    /// The learned explorer's model, when the call plans with it.
    model: Option<Arc<grasp_learned::Model>>,
    plan: PlanRequest,
    /// When the planner must stop: the client's deadline less the reply margin.
    stop_at: Option<Instant>,
    /// Raised when the call goes away; carries `stop_at` for the prepare phase.
    cancel: Arc<Cancel>,
    _slot: PlanSlot,
}

/// The permits of a running plan; keeps the in-flight gauge and tells [`Turns`] how long it
/// held its slot.
#[derive(Debug)]
struct PlanSlot {
    _admitted: Admitted,
    _slot: OwnedSemaphorePermit,
    metrics: Arc<Metrics>,
    idle: Arc<tokio::sync::Notify>,
    turns: Arc<Turns>,
    since: Instant,
}

impl Drop for PlanSlot {
    fn drop(&mut self) {
        self.turns.plan_ended(self.since.elapsed());
        if self.metrics.plans_in_flight.dec() == 1 {
            self.idle.notify_one();
        }
    }
}

/// Counts a plan in the queue gauge while it waits for a slot (dropped with the future too).
struct Queued<'a>(&'a Metrics);

impl<'a> Queued<'a> {
    fn new(metrics: &'a Metrics) -> Self {
        metrics.plans_queued.inc();
        Self(metrics)
    }
}

impl Drop for Queued<'_> {
    fn drop(&mut self) {
        self.0.plans_queued.dec();
    }
}

/// Tells a plan to stop when the call's future is dropped (the client went away or its
/// deadline fired).
struct CancelOnDrop(Arc<Cancel>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

/// State shared by the handlers and the admin port.
#[derive(Debug)]
pub struct Shared {
    /// Built-in grippers and those loaded from `--grippers-dir`, by name.
    pub catalogue: Catalogue,
    /// Learned-explorer models from `--models-dir`, by gripper name.
    pub models: Option<grasp_learned::ModelRegistry>,
    /// Prometheus registry and the instruments the handlers update.
    pub metrics: Arc<Metrics>,
    /// Set on shutdown: new plans are refused with `UNAVAILABLE`, `/ready` answers 503.
    pub draining: AtomicBool,
    /// Most points per cloud.
    pub max_points: usize,
    /// Cap on one plan's time budget (`--max-plan-time-s`), whatever the client's deadline.
    pub max_plan_time: std::time::Duration,
    /// One permit per plan that may run.
    pub plan_slots: Arc<Semaphore>,
    /// One permit per plan that may run or wait; none left means shed.
    pub admission: Arc<Semaphore>,
    /// One permit per byte of planning-request body that admitted calls may hold.
    pub request_bytes: Arc<Semaphore>,
    /// `--max-inflight-bytes`.
    pub max_inflight_bytes: usize,
    /// Notified when the last running plan ends (the memory trimmer waits on it).
    pub idle: Arc<tokio::sync::Notify>,
    /// The turns shed calls are told to come back at.
    pub turns: Arc<Turns>,
    pub(crate) slots: usize,
    pub(crate) queued: usize,
}

impl Shared {
    /// State for `config`.
    #[must_use]
    pub fn new(
        config: &Config,
        catalogue: Catalogue,
        models: Option<grasp_learned::ModelRegistry>,
    ) -> Self {
        let slots = config.plan_slots();
        Self {
            catalogue,
            models,
            metrics: Arc::new(Metrics::new()),
            draining: AtomicBool::new(false),
            max_points: config.max_points,
            max_plan_time: config.max_plan_time(),
            plan_slots: Arc::new(Semaphore::new(slots)),
            admission: Arc::new(Semaphore::new(slots + config.max_queued_plans)),
            request_bytes: Arc::new(Semaphore::new(config.max_inflight_bytes)),
            max_inflight_bytes: config.max_inflight_bytes,
            idle: Arc::new(tokio::sync::Notify::new()),
            turns: Arc::new(Turns::new(slots)),
            slots,
            queued: config.max_queued_plans,
        }
    }

    /// The gripper a request names or carries, under `field`.
    pub fn resolve_gripper(
        &self,
        field: &str,
        r: Option<&v1::GripperRef>,
    ) -> Result<Arc<Gripper>, ServiceError> {
        match r.and_then(|r| r.source.as_ref()) {
            None => Err(convert::ConversionError::Missing {
                field: field.to_owned(),
            }
            .into()),
            Some(Source::Name(name)) => {
                let name = if name.is_empty() {
                    DEFAULT_GRIPPER
                } else {
                    name.as_str()
                };
                self.catalogue
                    .get(name)
                    .ok_or_else(|| ServiceError::UnknownGripper {
                        name: name.to_owned(),
                        known: self.catalogue.names(),
                    })
            }
            Some(Source::Spec(spec)) => {
                Ok(Arc::new(convert::gripper(&format!("{field}.spec"), spec)?))
            }
        }
    }

    /// The model a call plans with: the named catalogue gripper's for `MODE_LEARNED` (an error
    /// without one) and `MODE_UNSPECIFIED` (none without one); never for `MODE_BASELINE` or
    /// an inline spec (a model belongs to the catalogue gripper it was trained for).
    pub fn model_for(
        &self,
        r: Option<&v1::GripperRef>,
        gripper: &Gripper,
        mode: Mode,
    ) -> Result<Option<Arc<grasp_learned::Model>>, ServiceError> {
        let named = matches!(r.and_then(|r| r.source.as_ref()), Some(Source::Name(_)));
        let model = match (&self.models, named) {
            (Some(models), true) => models.get(gripper.name()),
            _ => None,
        };
        match mode {
            Mode::Baseline => Ok(None),
            Mode::Auto => Ok(model),
            Mode::Learned => model.map(Some).ok_or_else(|| ServiceError::NoModel {
                gripper: gripper.name().to_owned(),
                where_: match (&self.models, named) {
                    (_, false) => "a gripper sent inline has no model".to_owned(),
                    (None, true) => "start it with --models-dir".to_owned(),
                    (Some(m), true) => format!(
                        "no {}.onnx in --models-dir {}",
                        gripper.name(),
                        m.dir().display()
                    ),
                },
            }),
        }
    }

    /// Checks a planning request's cheap fields, then waits for a plan slot, holding the
    /// place [`crate::admission`] gave the call on its headers.
    pub async fn admit(
        &self,
        request: Request<v1::PlanGraspsRequest>,
    ) -> Result<Job, ServiceError> {
        // The deadline counts from the headers' arrival, before the body was read.
        let received = request
            .extensions()
            .get::<Arrival>()
            .map_or_else(Instant::now, |a| a.0);
        let timeout = request_timeout(request.metadata().as_ref());
        let admitted = request
            .extensions()
            .get::<Admitted>()
            .cloned()
            .ok_or_else(|| {
                ServiceError::Internal(
                    "a planning call reached its handler without admission".into(),
                )
            })?;
        let request = request.into_inner();
        let gripper = self.resolve_gripper("gripper", request.gripper.as_ref())?;
        let plan = plan::plan_request(&request)?;
        // Every value rule, before a slot is taken or the cloud decoded (the budget is
        // tightened to the deadline later, after the request's own was checked).
        plan.validate()?;
        let model = self.model_for(request.gripper.as_ref(), &gripper, plan.mode)?;
        // Waiting is bounded by the queue length above and by the client's deadline (tonic
        // drops this future when it fires).
        let waiting = Queued::new(&self.metrics);
        let slot = self
            .plan_slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        drop(waiting);
        self.metrics.plans_in_flight.inc();
        let stop_at = timeout.map(|t| received + t.saturating_sub(reply_margin(t)));
        Ok(Job {
            request,
            gripper,
            model,
            plan,
            stop_at,
            cancel: Arc::new(Cancel::with_deadline(stop_at)),
            _slot: PlanSlot {
                _admitted: admitted,
                _slot: slot,
                metrics: self.metrics.clone(),
                idle: self.idle.clone(),
                turns: self.turns.clone(),
                since: Instant::now(),
            },
        })
    }

    /// Decodes the cloud, indexes it and plans; blocking (run on a blocking thread). Every
    /// phase stops when the job's cancel flag is raised or its deadline passes.
    pub fn run(
        &self,
        job: Job,
        on_grasp: &mut dyn FnMut(&grasp_planner::Grasp) -> bool,
    ) -> Result<v1::PlanGraspsResponse, ServiceError> {
        let Job {
            request,
            gripper,
            model,
            mut plan,
            stop_at,
            cancel,
            _slot,
        } = job;
        crate::priority::lower_this_thread();
        let started = Instant::now();
        let decoded = convert::decode_cloud(request.cloud.as_ref(), self.max_points)?;
        drop(request);
        let points = decoded.cloud.len();
        let surface = ObjectSurface::with_normals_estimated(
            decoded.cloud,
            decoded.normal_neighbours,
            decoded.viewpoint_m,
            &cancel,
        )
        .map_err(|e| match e {
            CloudError::Stopped(why) => ServiceError::Stopped(why),
            e => convert::ConversionError::Invalid {
                field: "cloud".into(),
                why: e.to_string(),
            }
            .into(),
        })?;
        let prepare_s = started.elapsed().as_secs_f64();
        self.metrics.request_points.observe(points as f64);
        self.metrics.prepare_seconds.observe(prepare_s);

        // The budget is the tightest of the request's own, the server's cap and what is left
        // of the client's deadline.
        let mut budget = plan
            .time_budget_s
            .unwrap_or(f64::INFINITY)
            .min(self.max_plan_time.as_secs_f64());
        if let Some(stop_at) = stop_at {
            budget = budget.min(
                stop_at
                    .saturating_duration_since(Instant::now())
                    .as_secs_f64(),
            );
        }
        plan.time_budget_s = Some(budget.max(MIN_BUDGET_S));
        let (result, mode) = match &model {
            Some(model) => {
                let learned = grasp_learned::plan_learned(
                    &surface, &gripper, &plan, model, &cancel, on_grasp,
                )?;
                if let Some(e) = &learned.model_error {
                    self.metrics.model_failures.inc();
                    tracing::warn!(gripper = gripper.name(), error = %e, "the model gave no starts; the bandit planned alone");
                }
                (learned.result, Mode::Learned)
            }
            None => (
                grasp_planner::plan_streaming(&surface, &gripper, &plan, &cancel, on_grasp)?,
                Mode::Baseline,
            ),
        };
        self.metrics.isf_runs.inc_by(result.stats.isf_runs as u64);
        self.metrics
            .grasps_returned
            .inc_by(result.grasps.len() as u64);
        tracing::info!(
            points,
            gripper = gripper.name(),
            grasps = result.grasps.len(),
            isf_runs = result.stats.isf_runs,
            prepare_ms = prepare_s * 1e3,
            plan_ms = result.stats.elapsed_s * 1e3,
            stop = ?result.stats.stop,
            mode = ?mode,
            "planned"
        );
        Ok(plan::to_response(
            &result,
            &decoded.frame_id,
            points,
            prepare_s,
            mode,
        ))
    }
}

/// The `grasp.v1.GraspPlanner` handlers: thin wrappers that convert, admit and call the
/// planner on a blocking thread.
#[derive(Debug, Clone)]
pub struct GraspService {
    shared: Arc<Shared>,
}

impl GraspService {
    /// A service over `shared`.
    #[must_use]
    pub fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }
}

/// The reply stream of `StreamGrasps`; dropping it (the call ended or the client went away)
/// stops the plan.
pub struct GraspStream {
    inner: tokio_stream::wrappers::ReceiverStream<Result<v1::StreamGraspsResponse, Status>>,
    _cancel: CancelOnDrop,
}

impl tokio_stream::Stream for GraspStream {
    type Item = Result<v1::StreamGraspsResponse, Status>;

    fn poll_next(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Self::Item>> {
        std::pin::Pin::new(&mut self.inner).poll_next(cx)
    }
}

#[tonic::async_trait]
impl GraspPlanner for GraspService {
    async fn plan_grasps(
        &self,
        request: Request<v1::PlanGraspsRequest>,
    ) -> Result<Response<v1::PlanGraspsResponse>, Status> {
        let job = self.shared.admit(request).await?;
        // Dropped with this future when the client goes away: the plan stops at its next
        // batch and frees its slot.
        let cancel = CancelOnDrop(job.cancel.clone());
        let shared = self.shared.clone();
        let reply = tokio::task::spawn_blocking(move || shared.run(job, &mut |_| true))
            .await
            .map_err(|e| ServiceError::Internal(format!("planning thread lost: {e}")))??;
        drop(cancel);
        Ok(Response::new(reply))
    }

    type StreamGraspsStream = GraspStream;

    async fn stream_grasps(
        &self,
        request: Request<v1::PlanGraspsRequest>,
    ) -> Result<Response<Self::StreamGraspsStream>, Status> {
        let job = self.shared.admit(request).await?;
        let (tx, rx) = tokio::sync::mpsc::channel(STREAM_BUFFER);
        // The client going away drops the reply stream: stop planning then, not only when
        // the next grasp fails to send.
        let cancel = CancelOnDrop(job.cancel.clone());
        let shared = self.shared.clone();
        tokio::task::spawn_blocking(move || {
            let mut found = 0usize;
            // A failed send means the client went away: stop planning.
            let result = shared.run(job, &mut |g| {
                found += 1;
                let event = v1::stream_grasps_response::Event::Grasp(plan::to_grasp(found, g));
                tx.blocking_send(Ok(v1::StreamGraspsResponse { event: Some(event) }))
                    .is_ok()
            });
            let last = result
                .map(|r| v1::StreamGraspsResponse {
                    event: Some(v1::stream_grasps_response::Event::Result(r)),
                })
                .map_err(Status::from);
            let _ = tx.blocking_send(last);
        });
        Ok(Response::new(GraspStream {
            inner: tokio_stream::wrappers::ReceiverStream::new(rx),
            _cancel: cancel,
        }))
    }

    async fn validate_gripper(
        &self,
        request: Request<v1::ValidateGripperRequest>,
    ) -> Result<Response<v1::ValidateGripperResponse>, Status> {
        let reply = match self
            .shared
            .resolve_gripper("gripper", request.get_ref().gripper.as_ref())
        {
            Ok(g) => v1::ValidateGripperResponse {
                valid: true,
                error: String::new(),
                info: Some(convert::gripper_info(&g, false)),
            },
            // An invalid model is the answer to the question, not a failed call.
            Err(ServiceError::Conversion(e @ convert::ConversionError::Gripper { .. })) => {
                v1::ValidateGripperResponse {
                    valid: false,
                    error: e.to_string(),
                    info: None,
                }
            }
            Err(e) => return Err(e.into()),
        };
        Ok(Response::new(reply))
    }

    async fn list_grippers(
        &self,
        request: Request<v1::ListGrippersRequest>,
    ) -> Result<Response<v1::ListGrippersResponse>, Status> {
        let include_spec = request.get_ref().include_spec;
        Ok(Response::new(v1::ListGrippersResponse {
            grippers: self
                .shared
                .catalogue
                .iter()
                .map(|g| {
                    let mut info = convert::gripper_info(g, include_spec);
                    if let Some(model) = self.shared.models.as_ref().and_then(|m| m.get(g.name())) {
                        info.has_model = true;
                        info.model_trained_on.clone_from(&model.info().trained_on);
                    }
                    info
                })
                .collect(),
            default_gripper: DEFAULT_GRIPPER.to_owned(),
        }))
    }
}
