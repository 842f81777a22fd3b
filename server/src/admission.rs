//! Admission at the transport: a planning call is admitted or shed on its headers, before
//! tonic reads or decodes its body, so shedding costs microseconds and the memory held by
//! request bodies is bounded by configuration (plan places × message size, and
//! `--max-inflight-bytes` in all), not by how many clients upload at once.
//!
//! A shed call is told when to come back (`grpc-retry-pushback-ms`, gRPC's retry pushback):
//! [`Turns`] hands each shed call the next free turn of a virtual queue, one a place frees
//! (the mean plan time over the slots) after the last one handed out, so that clients that
//! honour it come back spread out instead of all at once, and the server is not kept busy
//! refusing (and reading) uploads that cannot be served yet.
//!
//! An admitted call carries its [`Admitted`] ticket in the request's extensions; the handler
//! keeps it until the plan ends, so the call's place and the bytes its body brought in are
//! held for as long as the decoded request lives.

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::service::Shared;

/// The planning methods, the only calls that take a plan place.
const PLANNING_PATHS: [&str; 2] = [
    "/grasp.v1.GraspPlanner/PlanGrasps",
    "/grasp.v1.GraspPlanner/StreamGrasps",
];

/// What an admitted planning call holds: its plan place (running or queued) and the
/// in-flight bytes its body has brought in so far. Released when the last clone drops.
#[derive(Debug, Clone)]
pub struct Admitted(Arc<Ticket>);

#[derive(Debug)]
struct Ticket {
    _place: OwnedSemaphorePermit,
    bytes: Mutex<Option<OwnedSemaphorePermit>>,
    metrics: Arc<Metrics>,
}

impl Ticket {
    fn hold(&self, permit: OwnedSemaphorePermit) {
        let n = permit.num_permits();
        let mut held = self.bytes.lock().unwrap_or_else(PoisonError::into_inner);
        match held.as_mut() {
            Some(h) => h.merge(permit),
            None => *held = Some(permit),
        }
        self.metrics.request_bytes_in_flight.inc_by(n as i64);
    }
}

impl Drop for Ticket {
    fn drop(&mut self) {
        // What the gauge was given is what the merged permit holds.
        let held = self
            .bytes
            .get_mut()
            .unwrap_or_else(PoisonError::into_inner)
            .as_ref()
            .map_or(0, OwnedSemaphorePermit::num_permits);
        self.metrics.request_bytes_in_flight.dec_by(held as i64);
    }
}

/// The virtual queue behind a full server: each shed call's turn, a place's worth of time
/// after the turn handed out before it.
#[derive(Debug)]
pub struct Turns {
    slots: u32,
    state: Mutex<TurnState>,
}

#[derive(Debug)]
struct TurnState {
    /// The last turn handed out.
    last: Instant,
    /// Running mean of how long a plan holds its slot, seconds.
    mean_plan_s: f64,
}

impl Turns {
    /// The mean plan time assumed before any plan has ended, seconds.
    pub const FIRST_MEAN_PLAN_S: f64 = 0.2;
    /// Weight of each ended plan in the running mean.
    pub const MEAN_WEIGHT: f64 = 0.2;
    /// The farthest turn handed out: a client is never told to wait longer than this.
    pub const MAX_WAIT: Duration = Duration::from_secs(10);

    /// Turns for a server of `slots` plan slots.
    #[must_use]
    pub fn new(slots: usize) -> Self {
        Self {
            slots: u32::try_from(slots.max(1)).unwrap_or(u32::MAX),
            state: Mutex::new(TurnState {
                last: Instant::now(),
                mean_plan_s: Self::FIRST_MEAN_PLAN_S,
            }),
        }
    }

    /// A plan held its slot for `took`.
    pub fn plan_ended(&self, took: Duration) {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        s.mean_plan_s += Self::MEAN_WEIGHT * (took.as_secs_f64() - s.mean_plan_s);
    }

    /// Hands out the next turn after `now`: how long the shed call should wait.
    pub fn next(&self, now: Instant) -> Duration {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let every = Duration::from_secs_f64(s.mean_plan_s.max(0.0)) / self.slots;
        let turn = (s.last.max(now) + every).min(now + Self::MAX_WAIT);
        s.last = turn;
        turn - now
    }
}

/// The tower layer that admits or sheds planning calls on their headers.
#[derive(Debug, Clone)]
pub struct AdmissionLayer {
    shared: Arc<Shared>,
}

impl AdmissionLayer {
    /// Admission against `shared`'s places, byte budget and draining flag.
    #[must_use]
    pub fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }
}

impl<S> tower::Layer<S> for AdmissionLayer {
    type Service = AdmissionService<S>;
    fn layer(&self, inner: S) -> Self::Service {
        AdmissionService {
            inner,
            shared: self.shared.clone(),
        }
    }
}

/// The service [`AdmissionLayer`] wraps around the router.
#[derive(Debug, Clone)]
pub struct AdmissionService<S> {
    inner: S,
    shared: Arc<Shared>,
}

type BoxFuture<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

impl<S> tower::Service<http::Request<tonic::body::Body>> for AdmissionService<S>
where
    S: tower::Service<
            http::Request<tonic::body::Body>,
            Response = http::Response<tonic::body::Body>,
        > + Send
        + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<tonic::body::Body>) -> Self::Future {
        if !PLANNING_PATHS.contains(&req.uri().path()) {
            return Box::pin(self.inner.call(req));
        }
        match self.shared.admit_on_headers() {
            Ok(admitted) => {
                let (mut parts, body) = req.into_parts();
                let body = tonic::body::Body::new(MeteredBody {
                    inner: body,
                    ticket: admitted.clone(),
                    bytes: self.shared.request_bytes.clone(),
                    limit: self.shared.max_inflight_bytes,
                });
                parts.extensions.insert(admitted);
                Box::pin(self.inner.call(http::Request::from_parts(parts, body)))
            }
            // Answered on the headers alone: the body is never read.
            Err(e) => {
                let status: tonic::Status = e.into();
                Box::pin(std::future::ready(Ok(status.into_http())))
            }
        }
    }
}

impl Shared {
    /// Takes a plan place for a call whose headers just arrived: refused at once while
    /// draining or when every slot and queue place is taken (no unbounded queue).
    fn admit_on_headers(&self) -> Result<Admitted, ServiceError> {
        if self.draining.load(Ordering::Acquire) {
            self.metrics.shed("draining");
            return Err(ServiceError::Draining);
        }
        let Ok(place) = self.admission.clone().try_acquire_owned() else {
            self.metrics.shed("overloaded");
            return Err(ServiceError::Overloaded {
                slots: self.slots,
                queued: self.queued,
                retry_after: self.turns.next(Instant::now()),
            });
        };
        Ok(Admitted(Arc::new(Ticket {
            _place: place,
            bytes: Mutex::new(None),
            metrics: self.metrics.clone(),
        })))
    }
}

pin_project_lite::pin_project! {
    /// A request body that takes in-flight bytes from the server's budget as its frames
    /// arrive, and fails the call with `RESOURCE_EXHAUSTED` when the budget is spent.
    struct MeteredBody {
        #[pin]
        inner: tonic::body::Body,
        ticket: Admitted,
        bytes: Arc<Semaphore>,
        limit: usize,
    }
}

impl http_body::Body for MeteredBody {
    type Data = <tonic::body::Body as http_body::Body>::Data;
    type Error = tonic::Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let frame = std::task::ready!(this.inner.poll_frame(cx));
        if let Some(Ok(f)) = &frame
            && let Some(data) = f.data_ref()
            && !data.is_empty()
        {
            let taken = u32::try_from(data.len())
                .ok()
                .and_then(|n| this.bytes.clone().try_acquire_many_owned(n).ok());
            let Some(permit) = taken else {
                this.ticket.0.metrics.shed("request_bytes");
                return Poll::Ready(Some(Err(
                    ServiceError::RequestBytes { limit: *this.limit }.into()
                )));
            };
            this.ticket.0.hold(permit);
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turns_are_a_place_apart_capped_and_follow_the_plan_time() {
        let turns = Turns::new(2);
        let now = Instant::now();
        let every = Duration::from_secs_f64(Turns::FIRST_MEAN_PLAN_S) / 2;
        assert_eq!(turns.next(now), every);
        assert_eq!(turns.next(now), 2 * every);
        // Far ahead of the queue, a turn starts from now again.
        let later = now + Duration::from_mins(1);
        assert_eq!(turns.next(later), every);
        // Long plans move the turns apart, up to the cap.
        for _ in 0..100 {
            turns.plan_ended(Duration::from_secs(30));
        }
        let wait = turns.next(later);
        assert!(wait > 10 * every, "{wait:?}");
        assert!(turns.next(later) <= Turns::MAX_WAIT);
        assert_eq!(turns.next(later), Turns::MAX_WAIT);
    }
}
