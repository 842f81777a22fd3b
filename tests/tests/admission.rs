//! Admission at the transport, over raw HTTP/2 against the real server: a planning call is
//! shed on its headers, before its body is read, and the bodies in flight are bounded by
//! `--max-inflight-bytes` whatever the number of uploads.

mod common;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use common::{Server, endless_plan, pin_cloud, plan_request};
use tonic::Code;

const PLAN_PATH: &str = "/grasp.v1.GraspPlanner/PlanGrasps";

/// An open raw HTTP/2 planning call whose body is sent piece by piece.
struct RawCall {
    reply: h2::client::ResponseFuture,
    send: h2::SendStream<bytes::Bytes>,
}

async fn open_call(addr: SocketAddr) -> RawCall {
    let tcp = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let (mut h2, connection) = h2::client::Builder::new()
        .initial_window_size(8 << 20)
        .handshake(tcp)
        .await
        .expect("HTTP/2 handshake");
    tokio::spawn(connection);
    let request = http::Request::post(format!("http://{addr}{PLAN_PATH}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", "30S")
        .body(())
        .expect("request");
    let (reply, send) = h2.send_request(request, false).expect("send headers");
    RawCall { reply, send }
}

impl RawCall {
    /// Sends `n` bytes of a message that announces `announced` bytes (a gRPC frame header
    /// then filler), without ending the stream. A server that answers (sheds the call)
    /// before the last byte is sent closes the stream: the sending stops there, and
    /// [`Self::status`] reads the answer.
    async fn send_partial(&mut self, announced: u32, n: usize) {
        let mut data = vec![0u8; 5 + n];
        data[1..5].copy_from_slice(&announced.to_be_bytes());
        self.send.reserve_capacity(data.len());
        let mut data = bytes::Bytes::from(data);
        while !data.is_empty() {
            let Some(Ok(granted)) = std::future::poll_fn(|cx| self.send.poll_capacity(cx)).await
            else {
                return;
            };
            let chunk = data.split_to(granted.min(data.len()));
            if self.send.send_data(chunk, false).is_err() {
                return;
            }
        }
    }

    /// The status the call ends with, within `limit`.
    async fn status(self, limit: Duration) -> (Code, String) {
        let reply = tokio::time::timeout(limit, self.reply)
            .await
            .expect("an answer within the limit")
            .expect("a reply");
        let h = reply.headers();
        let code = h
            .get("grpc-status")
            .map(|c| Code::from_bytes(c.as_bytes()))
            .expect("a trailers-only reply");
        let message = h
            .get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .unwrap_or("")
            .replace("%20", " ");
        (code, message)
    }
}

fn metrics(admin: SocketAddr) -> String {
    common::http_get_accept(admin, "/metrics", "*/*").2
}

async fn wait_gauge(admin: SocketAddr, name: &str, want: f64, limit: Duration) -> Option<f64> {
    let start = Instant::now();
    loop {
        let got = common::sample(&metrics(admin), name);
        if got == Some(want) || start.elapsed() > limit {
            return got;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A one-slot server without a queue, its slot held by an endless plan (the task).
async fn one_slot_taken() -> (
    Server,
    tokio::task::JoinHandle<Result<grasp_proto::v1::PlanGraspsResponse, grasp_client::ClientError>>,
) {
    let server = Server::one_slot();
    let client = server.client().await.with_deadline(Duration::from_secs(30));
    let busy = tokio::spawn(async move { client.plan(endless_plan()).await });
    assert_eq!(
        wait_gauge(
            server.admin,
            "grasp_plans_in_flight",
            1.0,
            Duration::from_secs(10)
        )
        .await,
        Some(1.0),
        "the slot is taken"
    );
    (server, busy)
}

/// Regression: shedding happened after the whole body was buffered and decoded (0.1–1.2 s a
/// request at 32–64 clients, memory growing with the uploads). A call is now shed on its
/// headers: one whose body never comes still gets its answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_call_is_shed_on_its_headers_before_any_body_arrives() {
    let (server, busy) = one_slot_taken().await;
    let start = Instant::now();
    let call = open_call(server.grpc).await;
    let (code, message) = call.status(Duration::from_secs(5)).await;
    let shed_after = start.elapsed();
    assert_eq!(code, Code::ResourceExhausted, "{message}");
    assert!(message.contains("busy"), "{message}");
    // Generous for a debug build on a loaded machine; the point is that no body was awaited.
    assert!(
        shed_after < Duration::from_secs(1),
        "shed after {shed_after:?}"
    );
    let text = metrics(server.admin);
    assert!(
        text.contains("grasp_plans_shed_total{reason=\"overloaded\"} 1"),
        "{text}"
    );
    busy.abort();
}

/// The bodies of admitted calls share `--max-inflight-bytes`: a call whose body would go over
/// is shed with `RESOURCE_EXHAUSTED` naming the flag, and the bytes come back when a call ends.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_bodies_in_flight_are_bounded_by_configuration() {
    const MIB: usize = 1 << 20;
    let server = Server::start(&[
        "--max-concurrent-plans",
        "1",
        "--max-queued-plans",
        "4",
        "--max-message-bytes",
        &(2 * MIB).to_string(),
        "--max-inflight-bytes",
        &(2 * MIB).to_string(),
    ]);
    // Two uploads of 1.5 MiB messages that never finish: the first fits, the second does not.
    let mut first = open_call(server.grpc).await;
    first.send_partial(3 * MIB as u32 / 2, 1_400_000).await;
    let held = wait_gauge(
        server.admin,
        "grasp_request_bytes_in_flight",
        1_400_005.0,
        Duration::from_secs(10),
    )
    .await;
    assert_eq!(
        held,
        Some(1_400_005.0),
        "the first body's bytes are counted"
    );
    let mut second = open_call(server.grpc).await;
    second.send_partial(3 * MIB as u32 / 2, 1_000_000).await;
    let (code, message) = second.status(Duration::from_secs(10)).await;
    assert_eq!(code, Code::ResourceExhausted, "{message}");
    assert!(message.contains("--max-inflight-bytes"), "{message}");

    // The first call goes away: its bytes are returned, and a whole plan fits again.
    drop(first);
    assert_eq!(
        wait_gauge(
            server.admin,
            "grasp_request_bytes_in_flight",
            0.0,
            Duration::from_secs(10)
        )
        .await,
        Some(0.0),
        "the abandoned call's bytes were returned"
    );
    let reply = server
        .client()
        .await
        .plan(plan_request(&pin_cloud(), 1, 50, 0))
        .await
        .expect("a plan once the bytes are back");
    assert!(reply.stats.is_some());
    let text = metrics(server.admin);
    assert!(
        text.contains("grasp_plans_shed_total{reason=\"request_bytes\"} 1"),
        "{text}"
    );
}

/// A shed call is told when to come back (`grpc-retry-pushback-ms`), and calls shed one after
/// another get successive turns, so that clients that honour it come back spread out rather
/// than all at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shed_calls_are_told_successive_turns_to_come_back() {
    let (server, busy) = one_slot_taken().await;
    let once = grasp_client::GraspClient::connect(&grasp_client::ClientConfig {
        endpoints: vec![server.endpoint()],
        max_tries: 1,
        ..grasp_client::ClientConfig::default()
    })
    .await
    .expect("connecting");
    let mut waits = Vec::new();
    for _ in 0..3 {
        let err = once
            .plan(plan_request(&pin_cloud(), 1, 5, 0))
            .await
            .expect_err("the only slot is taken and there is no queue");
        let wait = err.retry_after();
        assert!(
            err.to_string().contains("grpc-retry-pushback-ms"),
            "the message names the hint: {err}"
        );
        waits.push(wait.unwrap_or_else(|| panic!("no retry pushback on {err}")));
    }
    assert!(
        waits.windows(2).all(|w| w[1] > w[0]) && waits[0] > Duration::ZERO,
        "successive turns: {waits:?}"
    );
    busy.abort();
}
