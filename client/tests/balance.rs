//! The balancing client against fake replicas on loopback: in-process tonic servers that
//! answer, refuse (`UNAVAILABLE`), shed (`RESOURCE_EXHAUSTED`), reject the request or break a
//! stream as each test tells them. What the real server does under SIGKILL and SIGTERM is
//! `tests/tests/failover.rs`.

// A panic is how a test reports.
#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use grasp_client::{ClientConfig, ClientError, GraspClient};
use grasp_proto::v1::{
    self,
    grasp_planner_server::{GraspPlanner, GraspPlannerServer},
    stream_grasps_response::Event,
};
use tokio_stream::Stream;
use tonic::{Code, Request, Response, Status};

/// What a fake replica does with a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
enum Does {
    /// Answers; its `frame_id` names the replica and the `grpc-timeout` it was given.
    Answer,
    /// `UNAVAILABLE`, as a draining server.
    Refuse,
    /// `RESOURCE_EXHAUSTED`, as a full server.
    Shed,
    /// `INVALID_ARGUMENT`: the request's fault, the same on every replica.
    Reject,
    /// Waits 150 ms, then `UNAVAILABLE`.
    SlowRefuse,
    /// Streams: one grasp, then `UNAVAILABLE` (a replica lost mid-stream).
    BreakAfterFirst,
}

#[derive(Clone)]
struct Fake {
    name: String,
    does: Arc<AtomicU8>,
    plans: Arc<AtomicUsize>,
}

impl Fake {
    fn does(&self) -> Does {
        [
            Does::Answer,
            Does::Refuse,
            Does::Shed,
            Does::Reject,
            Does::SlowRefuse,
            Does::BreakAfterFirst,
        ][usize::from(self.does.load(Ordering::SeqCst))]
    }

    /// The reply of a plan, or the refusal.
    async fn reply<T>(&self, request: &Request<T>) -> Result<v1::PlanGraspsResponse, Status> {
        self.plans.fetch_add(1, Ordering::SeqCst);
        let timeout = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("none")
            .to_owned();
        match self.does() {
            Does::Answer | Does::BreakAfterFirst => Ok(v1::PlanGraspsResponse {
                frame_id: format!("{} {timeout}", self.name),
                ..Default::default()
            }),
            Does::Refuse => Err(Status::unavailable("server is shutting down")),
            Does::Shed => Err(Status::resource_exhausted("server busy")),
            Does::Reject => Err(Status::invalid_argument("cloud is required")),
            Does::SlowRefuse => {
                tokio::time::sleep(Duration::from_millis(150)).await;
                Err(Status::unavailable("server is shutting down"))
            }
        }
    }
}

type Events = Pin<Box<dyn Stream<Item = Result<v1::StreamGraspsResponse, Status>> + Send>>;

#[tonic::async_trait]
impl GraspPlanner for Fake {
    async fn plan_grasps(
        &self,
        request: Request<v1::PlanGraspsRequest>,
    ) -> Result<Response<v1::PlanGraspsResponse>, Status> {
        self.reply(&request).await.map(Response::new)
    }

    type StreamGraspsStream = Events;

    async fn stream_grasps(
        &self,
        request: Request<v1::PlanGraspsRequest>,
    ) -> Result<Response<Events>, Status> {
        let result = self.reply(&request).await;
        let grasp = Ok(v1::StreamGraspsResponse {
            event: Some(Event::Grasp(v1::Grasp {
                rank: 1,
                ..Default::default()
            })),
        });
        let events = match (self.does(), result) {
            (Does::BreakAfterFirst, _) => vec![grasp, Err(Status::unavailable("lost"))],
            (_, Ok(r)) => vec![
                grasp,
                Ok(v1::StreamGraspsResponse {
                    event: Some(Event::Result(r)),
                }),
            ],
            // Refusals arrive as the first item of the stream, after the headers.
            (_, Err(status)) => vec![Err(status)],
        };
        Ok(Response::new(Box::pin(tokio_stream::iter(events))))
    }

    async fn validate_gripper(
        &self,
        _: Request<v1::ValidateGripperRequest>,
    ) -> Result<Response<v1::ValidateGripperResponse>, Status> {
        Err(Status::unimplemented("fake"))
    }

    async fn list_grippers(
        &self,
        _: Request<v1::ListGrippersRequest>,
    ) -> Result<Response<v1::ListGrippersResponse>, Status> {
        Err(Status::unimplemented("fake"))
    }
}

/// A fake replica serving on 127.0.0.1; stops when dropped.
struct Replica {
    addr: SocketAddr,
    fake: Fake,
    health: tonic_health::server::HealthReporter,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

impl Replica {
    async fn start(name: &str, does: Does) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let fake = Fake {
            name: name.to_owned(),
            does: Arc::new(AtomicU8::new(does as u8)),
            plans: Arc::new(AtomicUsize::new(0)),
        };
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_serving::<GraspPlannerServer<Fake>>().await;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let service = GraspPlannerServer::new(fake.clone());
        let task = tokio::spawn(async move {
            tonic::transport::Server::builder()
                .add_service(health_service)
                .add_service(service)
                .serve_with_incoming_shutdown(
                    tokio_stream::wrappers::TcpListenerStream::new(listener),
                    async {
                        let _ = stopped.await;
                    },
                )
                .await
                .unwrap();
        });
        Self {
            addr,
            fake,
            health,
            stop: Some(stop),
            task,
        }
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    fn set(&self, does: Does) {
        self.fake.does.store(does as u8, Ordering::SeqCst);
    }

    fn plans(&self) -> usize {
        self.fake.plans.load(Ordering::SeqCst)
    }

    /// Stops serving and closes the port: later connections are refused.
    async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        (&mut self.task).await.unwrap();
    }
}

fn config(endpoints: Vec<String>) -> ClientConfig {
    ClientConfig {
        endpoints,
        deadline: Duration::from_secs(5),
        max_tries: 4,
        ejection: Duration::from_millis(100),
        max_ejection: Duration::from_millis(200),
        ..ClientConfig::default()
    }
}

async fn client(replicas: &[&Replica]) -> GraspClient {
    GraspClient::connect(&config(replicas.iter().map(|r| r.url()).collect()))
        .await
        .unwrap()
}

fn stats_of(client: &GraspClient, replica: &Replica) -> grasp_client::EndpointStats {
    client
        .endpoint_stats()
        .into_iter()
        .find(|s| s.endpoint == replica.url())
        .unwrap()
}

/// Who answered a plan: the replica's name in `frame_id`.
async fn plan(client: &GraspClient) -> Result<String, ClientError> {
    let reply = client.plan(v1::PlanGraspsRequest::default()).await?;
    Ok(reply
        .frame_id
        .split_whitespace()
        .next()
        .unwrap_or("")
        .to_owned())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plans_spread_evenly_and_concurrent_ones_go_to_the_least_loaded() {
    let (a, b, c) = (
        Replica::start("a", Does::Answer).await,
        Replica::start("b", Does::Answer).await,
        Replica::start("c", Does::Answer).await,
    );
    let client = client(&[&a, &b, &c]).await;
    for _ in 0..30 {
        plan(&client).await.unwrap();
    }
    assert_eq!((a.plans(), b.plans(), c.plans()), (10, 10, 10));
    // Two streams held open occupy two replicas: a plan goes to the third, whatever the
    // round-robin says.
    let one = client
        .stream(v1::PlanGraspsRequest::default())
        .await
        .unwrap();
    let two = client
        .stream(v1::PlanGraspsRequest::default())
        .await
        .unwrap();
    let busy: Vec<_> = client
        .endpoint_stats()
        .iter()
        .map(|s| s.in_flight)
        .collect();
    assert_eq!(busy.iter().sum::<usize>(), 2, "{busy:?}");
    let free = client
        .endpoint_stats()
        .into_iter()
        .find(|s| s.in_flight == 0)
        .unwrap()
        .endpoint;
    let free = [&a, &b, &c].iter().position(|r| r.url() == free).unwrap();
    for _ in 0..3 {
        let name = plan(&client).await.unwrap();
        assert_eq!(name, ["a", "b", "c"][free]);
    }
    drop((one, two));
    assert!(client.endpoint_stats().iter().all(|s| s.in_flight == 0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_moves_on_from_refusal_shedding_and_a_closed_port() {
    let (refuse, shed, gone, answer) = (
        Replica::start("refuse", Does::Refuse).await,
        Replica::start("shed", Does::Shed).await,
        Replica::start("gone", Does::Answer).await,
        Replica::start("answer", Does::Answer).await,
    );
    // The refusing replica drains: its health says so, and probes keep it out.
    refuse
        .health
        .set_not_serving::<GraspPlannerServer<Fake>>()
        .await;
    let client = client(&[&refuse, &shed, &gone, &answer]).await;
    let gone_url = gone.url();
    gone.stop().await;
    // Round-robin starts at the first endpoint: refused, shed, connection refused, answered.
    assert_eq!(plan(&client).await.unwrap(), "answer");
    let stats = client.endpoint_stats();
    let of = |url: &str| stats.iter().find(|s| s.endpoint == url).unwrap().clone();
    let (r, s, g, a) = (
        of(&refuse.url()),
        of(&shed.url()),
        of(&gone_url),
        of(&answer.url()),
    );
    assert_eq!((r.calls, r.failures, r.ejected), (1, 1, true), "{r:?}");
    assert_eq!((s.calls, s.failures, s.ejected), (1, 1, false), "{s:?}");
    assert_eq!((g.calls, g.failures, g.ejected), (1, 1, true), "{g:?}");
    assert_eq!((a.calls, a.failures), (1, 0), "{a:?}");
    // While ejected, the refusing replicas get nothing.
    for _ in 0..4 {
        plan(&client).await.unwrap();
    }
    assert_eq!(stats_of(&client, &refuse).calls, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_error_about_the_request_is_not_retried() {
    let (reject, answer) = (
        Replica::start("reject", Does::Reject).await,
        Replica::start("answer", Does::Answer).await,
    );
    let client = client(&[&reject, &answer]).await;
    let err = plan(&client).await.unwrap_err();
    assert!(
        matches!(err, ClientError::Status(ref s) if s.code() == Code::InvalidArgument),
        "{err}"
    );
    assert_eq!((reject.plans(), answer.plans()), (1, 0));
    assert!(!stats_of(&client, &reject).ejected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retry_carries_what_is_left_of_the_deadline() {
    let (slow, answer) = (
        Replica::start("slow", Does::SlowRefuse).await,
        Replica::start("answer", Does::Answer).await,
    );
    let client = client(&[&slow, &answer])
        .await
        .with_deadline(Duration::from_secs(1));
    let start = Instant::now();
    let reply = client.plan(v1::PlanGraspsRequest::default()).await.unwrap();
    let (name, timeout) = reply.frame_id.split_once(' ').unwrap();
    assert_eq!(name, "answer");
    // `grpc-timeout` is an integer and a unit; the retry's must be under 1 s less the 150 ms
    // the first try took.
    let (digits, unit) = timeout.split_at(timeout.len() - 1);
    let value: f64 = digits.parse().unwrap();
    let seconds = value
        * match unit {
            "S" => 1.0,
            "m" => 1e-3,
            "u" => 1e-6,
            "n" => 1e-9,
            other => panic!("unit {other}"),
        };
    assert!(seconds > 0.0 && seconds <= 0.85, "{timeout}");
    assert!(start.elapsed() < Duration::from_secs(1));

    // All replicas slow to refuse and a deadline shorter than one try: the deadline ends the
    // call, on time, and no second try starts.
    answer.set(Does::SlowRefuse);
    let short = client.clone().with_deadline(Duration::from_millis(100));
    let start = Instant::now();
    let err = plan(&short).await.unwrap_err();
    let elapsed = start.elapsed();
    assert!(
        matches!(err, ClientError::Status(ref s) if matches!(s.code(), Code::DeadlineExceeded | Code::Cancelled)),
        "{err}"
    );
    assert!(elapsed < Duration::from_millis(140), "{elapsed:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_is_retried_before_its_first_message_only() {
    let (refuse, answer) = (
        Replica::start("refuse", Does::Refuse).await,
        Replica::start("answer", Does::Answer).await,
    );
    let first = client(&[&refuse, &answer]).await;
    // Refused before any message: retried on the other replica, and the whole stream arrives.
    let mut stream = first
        .stream(v1::PlanGraspsRequest::default())
        .await
        .unwrap();
    let mut events = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        events.push(m.event.unwrap());
    }
    assert!(
        matches!(events[..], [Event::Grasp(_), Event::Result(ref r)] if r.frame_id.starts_with("answer"))
    );
    assert_eq!((refuse.plans(), answer.plans()), (1, 1));

    // Broken after the first message: the caller sees the error; nothing is sent again.
    let (breaks, spare) = (
        Replica::start("breaks", Does::BreakAfterFirst).await,
        Replica::start("spare", Does::Answer).await,
    );
    let other = client(&[&breaks, &spare]).await;
    let mut stream = other
        .stream(v1::PlanGraspsRequest::default())
        .await
        .unwrap();
    assert!(matches!(
        stream.message().await.unwrap().unwrap().event,
        Some(Event::Grasp(_))
    ));
    let err = stream.message().await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable);
    assert_eq!((breaks.plans(), spare.plans()), (1, 0));
    drop(stream);
    let s = stats_of(&other, &breaks);
    assert_eq!((s.failures, s.ejected, s.in_flight), (1, true, 0), "{s:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ejected_replica_returns_once_its_probe_passes() {
    let (flaky, steady) = (
        Replica::start("flaky", Does::Refuse).await,
        Replica::start("steady", Does::Answer).await,
    );
    let client = client(&[&flaky, &steady]).await;
    flaky
        .health
        .set_not_serving::<GraspPlannerServer<Fake>>()
        .await;
    assert_eq!(plan(&client).await.unwrap(), "steady");
    assert!(stats_of(&client, &flaky).ejected);
    // Probes find it NOT_SERVING: it stays out, period after period.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(stats_of(&client, &flaky).ejected);
    for _ in 0..4 {
        assert_eq!(plan(&client).await.unwrap(), "steady");
    }
    // Serving again: readmitted within a period and a probe, and given calls.
    flaky.set(Does::Answer);
    flaky.health.set_serving::<GraspPlannerServer<Fake>>().await;
    let start = Instant::now();
    while stats_of(&client, &flaky).ejected {
        assert!(start.elapsed() < Duration::from_secs(3), "never readmitted");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut got = Vec::new();
    for _ in 0..4 {
        got.push(plan(&client).await.unwrap());
    }
    assert!(got.iter().any(|n| n == "flaky"), "{got:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scheme_less_and_dns_endpoints_connect() {
    let replica = Replica::start("r", Does::Answer).await;
    let port = replica.addr.port();
    for endpoint in [
        format!("127.0.0.1:{port}"),
        format!("dns://127.0.0.1:{port}"),
        // localhost may also resolve to ::1, where nothing listens: that address is ejected
        // and the calls go to 127.0.0.1.
        format!("dns://localhost:{port}"),
    ] {
        let client = GraspClient::connect(&config(vec![endpoint.clone()]))
            .await
            .unwrap();
        for _ in 0..3 {
            assert_eq!(plan(&client).await.unwrap(), "r", "{endpoint}");
        }
        assert!(
            client
                .endpoint_stats()
                .iter()
                .any(|s| s.endpoint == replica.url()),
            "{endpoint}: {:?}",
            client.endpoint_stats()
        );
    }
    replica.stop().await;
}
