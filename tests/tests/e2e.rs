//! End-to-end: the real `grasp-server` binary on 127.0.0.1:0, driven through `graspctl` and
//! the client library. Every loop is bounded in count and time.

// A panic is how a test reports.
#![allow(
    clippy::unwrap_used,
    clippy::too_many_lines,
    clippy::items_after_statements,
    clippy::float_cmp
)]

mod common;

use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::{Server, bin_dir, endless_plan, http_get_accept, pin_cloud, plan_request};
use grasp_client::{ClientConfig, GraspClient, cloud_file};
use grasp_planner::{ObjectSurface, PlanRequest, PointCloud};
use grasp_proto::{convert, v1};
use tonic::Code;

/// One part in the simulated bin, scanned by both cameras: a real sim scene, merged cloud
/// with normals, base frame.
fn sim_cloud() -> &'static PointCloud {
    static CLOUD: OnceLock<PointCloud> = OnceLock::new();
    CLOUD.get_or_init(|| {
        // The part the default gripper is shaped for, so that the comparison has grasps.
        let mut config = grasp_sim::SceneConfig::new(grasp_sim::Preset::Single, 3);
        config.templates = vec!["pin_d20".to_owned()];
        let bin = config.bin.spec();
        // Without the bin's floor and walls (this request declares no bin): what the cameras
        // saw of the part.
        let inside = grasp_planner::Aabb {
            min: [
                bin.inner_min_m[0] + 0.005,
                bin.inner_min_m[1] + 0.005,
                bin.inner_min_m[2] + 0.004,
            ],
            max: [
                bin.inner_max_m[0] - 0.005,
                bin.inner_max_m[1] - 0.005,
                bin.inner_max_m[2] + 0.1,
            ],
        };
        grasp_sim::generate_scene(&config)
            .expect("sim scene")
            .cloud
            .crop(&inside)
    })
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("grasp-e2e-{}-{name}", std::process::id()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grasps_over_grpc_match_an_in_process_plan() {
    let server = Server::start(&["--max-plan-time-s", "300"]);
    let sim = check_matches_in_process(&server, sim_cloud(), "sim").await;
    let pin = check_matches_in_process(&server, &pin_cloud(), "pin").await;
    assert!(sim > 0, "the sim scene of a pin yields grasps");
    assert!(pin > 0, "the exact pin yields grasps");
}

/// Plans `cloud` in-process, through graspctl (from a PLY file) and through the library
/// (unary and streaming) with the same seed and run budget; all must agree. Returns the
/// number of grasps.
async fn check_matches_in_process(server: &Server, cloud: &PointCloud, name: &str) -> usize {
    let cloud = cloud.clone();
    let (n, runs, seed) = (5usize, 24usize, 7u64);
    let request = PlanRequest {
        max_grasps: n,
        max_isf_runs: runs,
        seed,
        ..PlanRequest::default()
    };
    let gripper = grasp_planner::catalogue::builtin("default").expect("default gripper");
    let expected = grasp_planner::plan(
        &ObjectSurface::new(cloud.clone()).expect("surface"),
        &gripper,
        &request,
    )
    .expect("plan");

    // Through graspctl, from a PLY file the way an integrator would.
    let ply = tmp(&format!("{name}.ply"));
    let png = tmp(&format!("{name}.png"));
    cloud_file::write_ply(&ply, &cloud).expect("writing ply");
    let out = Command::new(bin_dir().join("graspctl"))
        .args([
            "--endpoint",
            &server.endpoint(),
            "--deadline-s",
            "300",
            "--json",
            "plan",
            "--gripper",
            "default",
        ])
        .args([
            "--n",
            &n.to_string(),
            "--seed",
            &seed.to_string(),
            "--max-isf-runs",
            &runs.to_string(),
        ])
        .arg("--cloud")
        .arg(&ply)
        .arg("--png")
        .arg(&png)
        .output()
        .expect("running graspctl");
    assert!(
        out.status.success(),
        "graspctl failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("graspctl --json prints JSON");
    // Regression: the frame was the file's path; it is the frame the points are in.
    assert_eq!(json["frame_id"], "base");
    let grasps = json["grasps"].as_array().expect("grasps");
    assert_eq!(grasps.len(), expected.grasps.len());
    for (got, want) in grasps.iter().zip(&expected.grasps) {
        let p: Vec<f64> = got["scene_from_tool"]["position_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let t = want.scene_from_tool.translation.vector;
        assert!(
            (p[0] - t.x).abs() + (p[1] - t.y).abs() + (p[2] - t.z).abs() < 1e-9,
            "{p:?} vs {t:?}"
        );
        assert!((got["width_m"].as_f64().unwrap() - want.width_m).abs() < 1e-12);
        assert!((got["score"].as_f64().unwrap() - want.score).abs() < 1e-12);
    }
    assert!(
        std::fs::metadata(&png).is_ok_and(|m| m.len() > 100),
        "--png wrote an image"
    );
    let table = Command::new(bin_dir().join("graspctl"))
        .args([
            "--endpoint",
            &server.endpoint(),
            "plan",
            "--n",
            "2",
            "--max-isf-runs",
            "20",
            "--bin",
            "-5,-5,-5,5,5,5,0.01",
            "--cloud",
        ])
        .arg(&ply)
        .output()
        .expect("graspctl table");
    assert!(
        String::from_utf8_lossy(&table.stdout).contains("rank"),
        "table header"
    );

    // Through the library: unary, then streaming (each grasp as found, then the same ranking).
    let client = server.client().await.with_deadline(Duration::from_mins(5));
    let wire = plan_request(&cloud, n as u32, runs as u32, seed);
    let reply = client.plan(wire.clone()).await.expect("PlanGrasps");
    assert_eq!(reply.frame_id, "base");
    assert_eq!(reply.grasps.len(), expected.grasps.len());
    for (i, (got, want)) in reply.grasps.iter().zip(&expected.grasps).enumerate() {
        assert_eq!(got.rank as usize, i + 1);
        let pose = convert::pose("grasp", got.scene_from_tool.as_ref().unwrap()).unwrap();
        assert!((pose.to_homogeneous() - want.scene_from_tool.to_homogeneous()).norm() < 1e-9);
        assert!((got.fitting_error - want.fitting_error).abs() < 1e-12);
    }
    let stats = reply.stats.expect("stats");
    assert_eq!(stats.points as usize, cloud.len());
    assert_eq!(stats.isf_runs as usize, expected.stats.isf_runs);

    let mut stream = client.stream(wire).await.expect("StreamGrasps");
    let (mut progress, mut result) = (0, None);
    while let Some(msg) = stream.message().await.expect("stream message") {
        match msg.event.expect("event") {
            v1::stream_grasps_response::Event::Grasp(_) => progress += 1,
            v1::stream_grasps_response::Event::Result(r) => result = Some(r),
        }
    }
    let result = result.expect("the stream ends with the ranked result");
    assert!(
        progress >= result.grasps.len(),
        "every returned grasp was streamed as found"
    );
    assert_eq!(result.grasps, reply.grasps);
    let _ = std::fs::remove_file(ply);
    let _ = std::fs::remove_file(png);
    expected.grasps.len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1_and_v1alpha_list_the_service() {
    use tokio_stream::StreamExt;
    let server = Server::start(&[]);
    let channel = tonic::transport::Endpoint::from_shared(server.endpoint())
        .unwrap()
        .connect()
        .await
        .unwrap();

    use tonic_reflection::pb::v1 as r1;
    let req = r1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(r1::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut client = r1::server_reflection_client::ServerReflectionClient::new(channel.clone());
    let mut replies = client
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.next().await.expect("a reply").unwrap();
    let Some(r1::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        reply.message_response
    else {
        panic!("unexpected reply {reply:?}");
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    assert!(names.contains(&"grasp.v1.GraspPlanner"), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");

    use tonic_reflection::pb::v1alpha as ra;
    let req = ra::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            ra::server_reflection_request::MessageRequest::FileContainingSymbol(
                "grasp.v1.GraspPlanner".into(),
            ),
        ),
    };
    let mut client = ra::server_reflection_client::ServerReflectionClient::new(channel);
    let mut replies = client
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.next().await.expect("a reply").unwrap();
    assert!(
        matches!(reply.message_response, Some(ra::server_reflection_response::MessageResponse::FileDescriptorResponse(ref f)) if !f.file_descriptor_proto.is_empty()),
        "{reply:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_turns_not_serving_on_sigterm_and_the_server_exits() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let mut server = Server::start(&["--drain-delay-s", "0.5", "--shutdown-grace-s", "1"]);
    let client = server.client().await;
    assert_eq!(client.health("").await.unwrap(), ServingStatus::Serving);
    assert_eq!(
        client.health(grasp_proto::SERVICE_NAME).await.unwrap(),
        ServingStatus::Serving
    );
    let out = Command::new(bin_dir().join("graspctl"))
        .args(["--endpoint", &server.endpoint(), "health"])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "SERVING");
    assert_eq!(http_get(server.admin, "/ready").0, 200);

    let channel = tonic::transport::Endpoint::from_shared(server.endpoint())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let req = tonic_health::pb::HealthCheckRequest {
        service: grasp_proto::SERVICE_NAME.into(),
    };
    let mut watch = health.watch(req).await.unwrap().into_inner();
    assert_eq!(
        watch.message().await.unwrap().unwrap().status,
        ServingStatus::Serving as i32
    );
    server.terminate();
    let next = tokio::time::timeout(Duration::from_secs(5), watch.message())
        .await
        .expect("a status change")
        .unwrap()
        .unwrap();
    assert_eq!(next.status, ServingStatus::NotServing as i32);
    // During the drain delay: still answering, but not serving and not ready; plans refused.
    assert_eq!(client.health("").await.unwrap(), ServingStatus::NotServing);
    assert_eq!(http_get(server.admin, "/ready").0, 503);
    let err = client
        .plan(plan_request(&pin_cloud(), 1, 5, 0))
        .await
        .unwrap_err();
    assert!(
        matches!(err, grasp_client::ClientError::Status(ref s) if s.code() == Code::Unavailable),
        "{err}"
    );
    assert!(
        server.wait_exit(Duration::from_secs(10)),
        "clean exit after SIGTERM"
    );
}

/// A minimal HTTP/1.1 GET (the admin port speaks HTTP/1.1): status code and body.
fn http_get(addr: SocketAddr, path: &str) -> (u16, String) {
    let (code, _, body) = http_get_accept(addr, path, "*/*");
    (code, body)
}

/// Parses the text exposition: every sample line is `name{labels} value`; returns the value
/// of the sample whose name-and-labels start with `series` and contain every `labels` entry.
fn metric(text: &str, series: &str, labels: &[&str]) -> Option<f64> {
    assert!(
        text.trim_end().ends_with("# EOF"),
        "OpenMetrics text ends with # EOF"
    );
    let mut found = None;
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let (key, value) = line
            .rsplit_once(' ')
            .unwrap_or_else(|| panic!("bad sample line {line:?}"));
        let value: f64 = value
            .parse()
            .unwrap_or_else(|_| panic!("bad value in {line:?}"));
        let name = key.split('{').next().unwrap();
        assert!(
            name.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':'),
            "bad metric name in {line:?}"
        );
        if (key == series || key.starts_with(&format!("{series}{{")))
            && labels.iter().all(|l| key.contains(l))
        {
            found = Some(value);
        }
    }
    found
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_parse_and_move_after_calls() {
    let server = Server::start(&[]);
    assert_eq!(http_get(server.admin, "/live").0, 200);
    let (code, before) = http_get(server.admin, "/metrics");
    assert_eq!(code, 200);
    let ok_lists = ["grpc_method=\"ListGrippers\"", "grpc_code=\"OK\""];
    let before_lists = metric(&before, "grpc_server_handled_total", &ok_lists).unwrap_or(0.0);
    let client = server.client().await;
    let list = client.list_grippers(false).await.unwrap();
    assert_eq!(list.default_gripper, "default");
    assert_eq!(
        list.grippers
            .iter()
            .map(|g| g.name.as_str())
            .collect::<Vec<_>>(),
        grasp_planner::catalogue::BUILTIN_NAMES
    );
    let reply = client
        .plan(plan_request(&pin_cloud(), 2, 20, 1))
        .await
        .unwrap();
    let err = client
        .plan(v1::PlanGraspsRequest::default())
        .await
        .unwrap_err();
    assert!(
        matches!(err, grasp_client::ClientError::Status(ref s) if s.code() == Code::InvalidArgument)
    );
    // The reply is recorded once its body is done; give the server a moment (bounded).
    let start = Instant::now();
    let after = loop {
        let (_, text) = http_get(server.admin, "/metrics");
        if metric(
            &text,
            "grpc_server_handled_total",
            &["PlanGrasps", "INVALID_ARGUMENT"],
        )
        .is_some()
            || start.elapsed() > Duration::from_secs(3)
        {
            break text;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(
        metric(&after, "grpc_server_handled_total", &ok_lists),
        Some(before_lists + 1.0)
    );
    assert_eq!(
        metric(
            &after,
            "grpc_server_handled_total",
            &["PlanGrasps", "grpc_code=\"OK\""]
        ),
        Some(1.0)
    );
    assert_eq!(
        metric(
            &after,
            "grpc_server_handled_total",
            &["PlanGrasps", "INVALID_ARGUMENT"]
        ),
        Some(1.0)
    );
    assert!(
        metric(
            &after,
            "grpc_server_handling_seconds_count",
            &["PlanGrasps"]
        )
        .is_some_and(|c| c >= 2.0)
    );
    let runs = reply.stats.unwrap().isf_runs;
    assert_eq!(
        metric(&after, "grasp_isf_runs_total", &[]),
        Some(f64::from(runs))
    );
    assert_eq!(
        metric(&after, "grasp_grasps_returned_total", &[]),
        Some(reply.grasps.len() as f64)
    );
    assert_eq!(metric(&after, "grasp_request_points_count", &[]), Some(1.0));
    assert_eq!(metric(&after, "grasp_plans_in_flight", &[]), Some(0.0));
}

/// Runs graspctl against `server`.
fn graspctl(server: &Server, args: &[&str]) -> std::process::Output {
    Command::new(bin_dir().join("graspctl"))
        .args(["--endpoint", &server.endpoint()])
        .args(args)
        .output()
        .expect("running graspctl")
}

/// One unary gRPC call over raw HTTP/2: the status code and message it ends with.
async fn raw_call(
    addr: SocketAddr,
    path: &str,
    timeout: &str,
    message: &impl prost::Message,
) -> (Code, String) {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut h2, connection) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(connection);
    let request = http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", timeout)
        .body(())
        .unwrap();
    let (reply, mut send) = h2.send_request(request, false).unwrap();
    let body = message.encode_to_vec();
    let mut frame = Vec::with_capacity(5 + body.len());
    frame.push(0);
    frame.extend_from_slice(&u32::try_from(body.len()).unwrap().to_be_bytes());
    frame.extend_from_slice(&body);
    // A server may answer on the headers alone (an expired deadline) and close the stream
    // before the body goes out; sending then fails, and the answer is what is checked.
    let _ = send.send_data(bytes::Bytes::from(frame), true);
    let reply = tokio::time::timeout(Duration::from_secs(10), reply)
        .await
        .expect("a reply")
        .unwrap();
    let status = |h: &http::HeaderMap| {
        h.get("grpc-status").map(|c| {
            (
                Code::from_bytes(c.as_bytes()),
                h.get("grpc-message")
                    .map_or(String::new(), |m| m.to_str().unwrap_or("").to_owned()),
            )
        })
    };
    if let Some(s) = status(reply.headers()) {
        return s;
    }
    let mut body = reply.into_body();
    while let Some(chunk) = body.data().await {
        let chunk = chunk.unwrap();
        let _ = body.flow_control().release_capacity(chunk.len());
    }
    let trailers = body.trailers().await.unwrap().expect("trailers");
    status(&trailers).expect("grpc-status")
}

/// One bad input: what to send, with what deadline, and the status it must get.
struct Bad {
    what: &'static str,
    request: v1::PlanGraspsRequest,
    deadline: Duration,
    code: Code,
    message: &'static str,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_the_right_status_and_the_server_keeps_serving() {
    let max_points = 2000usize;
    let server = Server::start(&["--max-points", &max_points.to_string()]);
    let client = server.client().await;
    let good = || {
        plan_request(
            &grasp_planner::synthetic::cylinder(0.01, 0.02, 0.004, false),
            1,
            5,
            0,
        )
    };
    let edit = |f: &dyn Fn(&mut v1::PlanGraspsRequest)| {
        let mut r = good();
        f(&mut r);
        r
    };
    let cloud = |f: &dyn Fn(&mut v1::PointCloud)| edit(&|r| f(r.cloud.as_mut().unwrap()));
    let second = Duration::from_secs(10);
    let mut bad_gripper =
        convert::to_gripper_spec(grasp_planner::catalogue::builtin("default").unwrap().spec());
    bad_gripper.d_min_m = 0.04;
    let cases = [
        Bad {
            what: "no cloud",
            request: edit(&|r| r.cloud = None),
            deadline: second,
            code: Code::InvalidArgument,
            message: "cloud is required",
        },
        Bad {
            what: "empty cloud",
            request: cloud(&|c| {
                c.xyz.clear();
                c.normals.clear();
                c.count = 0;
            }),
            deadline: second,
            code: Code::InvalidArgument,
            message: "empty",
        },
        Bad {
            what: "NaN point",
            request: cloud(&common::poison_second_point),
            deadline: second,
            code: Code::InvalidArgument,
            message: "cloud.xyz",
        },
        Bad {
            what: "xyz not a multiple of 12",
            request: cloud(&|c| c.xyz.truncate(c.xyz.len() - 1)),
            deadline: second,
            code: Code::InvalidArgument,
            message: "cloud.xyz",
        },
        Bad {
            what: "10x the point limit",
            request: plan_request(
                &grasp_planner::synthetic::cuboid([0.05, 0.05, 0.05], 0.0015),
                1,
                5,
                0,
            ),
            deadline: second,
            code: Code::InvalidArgument,
            message: "limit of 2000",
        },
        Bad {
            what: "unknown gripper",
            request: edit(&|r| {
                r.gripper = Some(v1::GripperRef {
                    source: Some(v1::gripper_ref::Source::Name("octopus".into())),
                });
            }),
            deadline: second,
            code: Code::NotFound,
            message: "octopus",
        },
        Bad {
            what: "d_min > d_max",
            request: edit(&|r| {
                r.gripper = Some(v1::GripperRef {
                    source: Some(v1::gripper_ref::Source::Spec(bad_gripper.clone())),
                });
            }),
            deadline: second,
            code: Code::InvalidArgument,
            message: "gripper.spec: width limits contradict",
        },
        Bad {
            what: "learned mode",
            request: edit(&|r| r.mode = v1::Mode::Learned.into()),
            deadline: second,
            code: Code::FailedPrecondition,
            message: "learned",
        },
        Bad {
            what: "NaN time budget",
            request: edit(&|r| r.time_budget_s = f64::NAN),
            deadline: second,
            code: Code::InvalidArgument,
            message: "time_budget_s",
        },
    ];
    for case in cases {
        let points = case.request.cloud.as_ref().map_or(0, |c| c.xyz.len() / 12);
        if case.what == "10x the point limit" {
            assert!(points >= 10 * max_points, "{points} points");
        }
        let err = client
            .clone()
            .with_deadline(case.deadline)
            .plan(case.request)
            .await
            .expect_err(case.what);
        let grasp_client::ClientError::Status(status) = err else {
            panic!("{}: {err}", case.what)
        };
        assert_eq!(
            status.code(),
            case.code,
            "{}: {}",
            case.what,
            status.message()
        );
        assert!(
            status.message().contains(case.message),
            "{}: {:?} lacks {:?}",
            case.what,
            status.message(),
            case.message
        );
    }
    // A deadline that has already passed. A tonic client enforces its deadline locally
    // (failing with CANCELLED before sending), so send the call as raw HTTP/2 with the
    // `grpc-timeout` a late client would send.
    let (code, message) = raw_call(
        server.grpc,
        "/grasp.v1.GraspPlanner/PlanGrasps",
        "1n",
        &good(),
    )
    .await;
    assert_eq!(code, Code::DeadlineExceeded, "{message}");
    assert!(message.contains("deadline"), "{message}");
    let (code, _) = raw_call(
        server.grpc,
        "/grasp.v1.GraspPlanner/ListGrippers",
        "5S",
        &v1::ListGrippersRequest::default(),
    )
    .await;
    assert_eq!(
        code,
        Code::Ok,
        "the raw client works when the deadline has not passed"
    );

    // The invalid gripper is a normal answer from ValidateGripper, and graspctl says so.
    let reply = client
        .validate_gripper(v1::GripperRef {
            source: Some(v1::gripper_ref::Source::Spec(bad_gripper)),
        })
        .await
        .unwrap();
    assert!(!reply.valid && reply.error.contains("d_min_m"), "{reply:?}");
    // graspctl validate: exit code 2 and the reason for a bad file, success for a good one.
    let validate = |spec: &grasp_planner::GripperSpec| {
        let path = tmp(&format!("{}-{}.toml", spec.name, spec.d_max_m));
        std::fs::write(&path, toml::to_string(spec).unwrap()).unwrap();
        let out = graspctl(&server, &["validate", path.to_str().unwrap()]);
        let _ = std::fs::remove_file(path);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        )
    };
    let mut spec = grasp_planner::catalogue::builtin("flat")
        .unwrap()
        .spec()
        .clone();
    spec.d_max_m = 0.001;
    let (code, text) = validate(&spec);
    assert_eq!(code, Some(2), "{text}");
    assert!(
        text.starts_with("invalid: ") && text.contains("width limits"),
        "{text}"
    );
    spec.d_max_m = 0.05;
    assert_eq!(validate(&spec).0, Some(0));
    // Regression: an error's status was printed twice (once as the error, once as its
    // source).
    let unknown = graspctl(&server, &["validate", "no-such"]);
    let unknown_err = String::from_utf8_lossy(&unknown.stderr);
    assert!(!unknown.status.success());
    assert_eq!(unknown_err.matches("no-such").count(), 1, "{unknown_err}");
    // A file is validated locally: no server needed (a closed port here).
    let path = tmp("local-validate.toml");
    spec.d_max_m = 0.001;
    std::fs::write(&path, toml::to_string(&spec).unwrap()).unwrap();
    let out = Command::new(bin_dir().join("graspctl"))
        .args([
            "--endpoint",
            "http://127.0.0.1:9",
            "validate",
            path.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&path);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    spec.d_max_m = 0.05;
    let out = graspctl(&server, &["grippers"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("flat"));
    // Still serving.
    let reply = client
        .plan(good())
        .await
        .expect("a good request after the bad ones");
    assert!(reply.stats.is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thirty_two_clients_at_once_get_answers_or_clean_shedding() {
    let server = Server::start(&["--max-concurrent-plans", "2", "--max-queued-plans", "4"]);
    // Each plan runs its whole second (more grasps and runs than it can reach), so the 32
    // arrive while the first six hold the two slots and four queue places: the rest must be
    // shed.
    let mut request = plan_request(&pin_cloud(), 1000, 1_000_000, 3);
    request.time_budget_s = 1.0;
    let mut tasks = Vec::new();
    for _ in 0..32 {
        let (endpoint, request) = (server.endpoint(), request.clone());
        tasks.push(tokio::spawn(async move {
            let config = ClientConfig {
                endpoints: vec![endpoint],
                deadline: Duration::from_secs(30),
                ..ClientConfig::default()
            };
            let client = GraspClient::connect(&config).await.expect("connect");
            client.plan(request).await
        }));
    }
    let (mut ok, mut shed) = (0, 0);
    for t in tasks {
        match tokio::time::timeout(Duration::from_mins(1), t)
            .await
            .expect("bounded")
            .expect("task")
        {
            Ok(reply) => {
                assert!(reply.stats.is_some());
                ok += 1;
            }
            Err(grasp_client::ClientError::Status(s))
                if matches!(s.code(), Code::ResourceExhausted | Code::Unavailable) =>
            {
                assert!(
                    s.message().contains("busy") || s.message().contains("shutting down"),
                    "{}",
                    s.message()
                );
                shed += 1;
            }
            Err(e) => panic!("neither an answer nor clean shedding: {e}"),
        }
    }
    assert_eq!(ok + shed, 32);
    assert!(shed > 0, "32 clients against 6 places, none shed");
    assert!(
        ok >= 6,
        "slots plus queue places are served ({ok} ok, {shed} shed)"
    );
    let (_, text) = http_get(server.admin, "/metrics");
    assert_eq!(
        metric(&text, "grasp_plans_shed_total", &["overloaded"]).unwrap_or(0.0),
        f64::from(shed)
    );
    assert!(
        server.client().await.plan(request).await.is_ok(),
        "still serving after the burst"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_deadline_returns_the_grasps_found_by_then() {
    let server = Server::start(&[]);
    let deadline = Duration::from_millis(600);
    let client = server.client().await.with_deadline(deadline);
    let start = Instant::now();
    let reply = client
        .plan(plan_request(&pin_cloud(), 1000, 1_000_000, 5))
        .await
        .expect("an answer, not an error, when the deadline binds");
    // The client enforces the deadline itself (an answer after it would be an error), so an
    // answer is an answer in time; the clock here also counts encoding and connection use.
    assert!(
        start.elapsed() < deadline + Duration::from_millis(200),
        "{:?}",
        start.elapsed()
    );
    let stats = reply.stats.unwrap();
    assert_eq!(stats.stop, v1::PlanStop::TimeBudget as i32, "{stats:?}");
    assert!(stats.isf_runs > 0);
    assert!(
        !reply.grasps.is_empty(),
        "the grasps found by the deadline are returned: {stats:?}"
    );
}

/// Polls `/metrics` until `series` (with `labels`) reads `want`, or `limit` passes; the last
/// value read.
fn wait_for_metric(
    server: &Server,
    series: &str,
    labels: &[&str],
    want: f64,
    limit: Duration,
) -> Option<f64> {
    let start = Instant::now();
    loop {
        let value = metric(&http_get(server.admin, "/metrics").1, series, labels);
        if value == Some(want) || start.elapsed() > limit {
            return value;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Regression: a cancelled unary `PlanGrasps` kept planning to the 10 s cap, holding its slot
/// (cancellation was checked only when a grasp was accepted); the abandoned call was not
/// counted in the metrics either.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_unary_plan_frees_its_slot_and_is_counted() {
    let server = Server::one_slot();
    let client = server.client().await.with_deadline(Duration::from_secs(30));
    let call = tokio::spawn({
        let client = client.clone();
        async move { client.plan(endless_plan()).await }
    });
    assert_eq!(
        wait_for_metric(
            &server,
            "grasp_plans_in_flight",
            &[],
            1.0,
            Duration::from_secs(10)
        ),
        Some(1.0),
        "the plan started"
    );
    call.abort();
    let aborted = Instant::now();
    assert_eq!(
        wait_for_metric(
            &server,
            "grasp_plans_in_flight",
            &[],
            0.0,
            Duration::from_secs(5)
        ),
        Some(0.0),
        "the slot was freed"
    );
    let freed = aborted.elapsed();
    // Generous for a loaded debug build; the plan stops at its next batch (milliseconds).
    assert!(freed < Duration::from_secs(1), "slot freed after {freed:?}");
    let (_, text) = http_get(server.admin, "/metrics");
    assert_eq!(
        metric(
            &text,
            "grpc_server_handled_total",
            &["PlanGrasps", "grpc_code=\"CANCELLED\""]
        ),
        Some(1.0),
        "{text}"
    );
    // The one slot takes the next plan.
    let reply = client
        .plan(plan_request(&pin_cloud(), 1, 5, 0))
        .await
        .expect("the next plan gets the slot");
    assert!(reply.stats.is_some());
}

/// Regression: normal estimation ignored the deadline (k = 1024 held a slot 29 s, the defaults
/// on the largest clouds 4 s against a 2 s deadline), and `normal_neighbours = 4294967295`
/// made it O(N²).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn preparing_a_cloud_obeys_the_deadline_and_the_neighbour_cap() {
    let server = Server::start(&["--max-concurrent-plans", "1", "--max-queued-plans", "0"]);
    let client = server.client().await;
    let mut huge_k = plan_request(&pin_cloud(), 1, 5, 0);
    huge_k.cloud.as_mut().unwrap().normal_neighbours = u32::MAX;
    let err = client.plan(huge_k).await.unwrap_err();
    let grasp_client::ClientError::Status(status) = err else {
        panic!("{err}")
    };
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().starts_with("cloud.normal_neighbours"),
        "{}",
        status.message()
    );
    // 400k points without normals at the largest k: far more than 150 ms of estimation in a
    // debug build; the deadline must end it and free the slot.
    let points: Vec<nalgebra::Point3<f32>> = (0..400_000u32)
        .map(|i| {
            let (a, b) = (f64::from(i % 631) * 0.0007, f64::from(i / 631) * 0.0007);
            nalgebra::Point3::new(a as f32, b as f32, (a * 37.0).sin() as f32 * 0.002)
        })
        .collect();
    let mut request = plan_request(&PointCloud::new(points).unwrap(), 1, 5, 0);
    request.cloud.as_mut().unwrap().normal_neighbours = 64;
    let deadline = Duration::from_millis(150);
    let started = Instant::now();
    let result = client.clone().with_deadline(deadline).plan(request).await;
    let err = result.expect_err("planned 400k points with normals in 150 ms");
    // The server answers DEADLINE_EXCEEDED, or the client's own timer fires first (the
    // KD-tree build is not interruptible) and says the same.
    assert!(
        matches!(err, grasp_client::ClientError::Status(ref s) if s.code() == Code::DeadlineExceeded),
        "{err}"
    );
    assert_eq!(
        wait_for_metric(
            &server,
            "grasp_plans_in_flight",
            &[],
            0.0,
            Duration::from_secs(5)
        ),
        Some(0.0),
        "the slot is freed"
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "the estimation ran past the deadline: {:?}",
        started.elapsed()
    );
    assert!(
        client
            .plan(plan_request(&pin_cloud(), 1, 5, 0))
            .await
            .is_ok()
    );
}

/// Regression: a 296-byte gripper (a mesh with `spacing_m = 1e-300`) crashed the server, and
/// 2000 fingers grew it to 1.5 GB before the total was checked.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_gripper_specs_are_refused_at_once() {
    let server = Server::start(&[]);
    let client = server.client().await;
    let specs = grasp_planner::synthetic::hostile_gripper_specs();
    assert_eq!(specs.len(), 2);
    for ((what, spec), needle) in specs.into_iter().zip(["points", "fingers has 2000"]) {
        let mut request = plan_request(&pin_cloud(), 1, 5, 0);
        request.gripper = Some(v1::GripperRef {
            source: Some(v1::gripper_ref::Source::Spec(convert::to_gripper_spec(
                &spec,
            ))),
        });
        let started = Instant::now();
        let err = client.plan(request).await.expect_err(what);
        let grasp_client::ClientError::Status(status) = err else {
            panic!("{what}: {err}")
        };
        assert_eq!(status.code(), Code::InvalidArgument, "{what}");
        assert!(
            status.message().contains(needle),
            "{what}: {}",
            status.message()
        );
        assert!(
            started.elapsed() < Duration::from_secs(1),
            "{what}: {:?}",
            started.elapsed()
        );
    }
    let (_, text) = http_get(server.admin, "/metrics");
    let rss = metric(&text, "process_resident_memory_bytes", &[]).unwrap();
    assert!(
        rss < 512e6,
        "resident memory {rss} bytes after the hostile specs"
    );
}

/// Regression: an oversize message got `OUT_OF_RANGE` without naming the limit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversize_message_is_resource_exhausted_and_names_the_flag() {
    let server = Server::start(&["--max-message-bytes", "100000"]);
    let client = server.client().await;
    let points: Vec<nalgebra::Point3<f32>> = (0..20_000u16)
        .map(|i| nalgebra::Point3::new(f32::from(i) * 1e-5, 0.0, 0.0))
        .collect();
    let err = client
        .plan(plan_request(&PointCloud::new(points).unwrap(), 1, 5, 0))
        .await
        .expect_err("a 240 kB request under a 100 kB limit");
    let grasp_client::ClientError::Status(status) = err else {
        panic!("{err}")
    };
    assert_eq!(
        status.code(),
        Code::ResourceExhausted,
        "{}",
        status.message()
    );
    assert!(
        status.message().contains("--max-message-bytes"),
        "{}",
        status.message()
    );
}

/// Regression: shutdown waited the whole grace period (10 s) for an open health `Watch`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_with_an_open_health_watch_exits_after_the_drain_delay() {
    let mut server = Server::start(&["--drain-delay-s", "0.3", "--shutdown-grace-s", "10"]);
    let channel = tonic::transport::Endpoint::from_shared(server.endpoint())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut watch = health
        .watch(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(watch.message().await.unwrap().is_some());
    let started = Instant::now();
    server.terminate();
    let exited = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(15)))
        .await
        .unwrap();
    assert!(exited, "no clean exit");
    assert!(
        started.elapsed() < Duration::from_millis(1300),
        "exit took {:?} with a watch open",
        started.elapsed()
    );
    // The watch saw NOT_SERVING, then the end of its stream.
    let ended = tokio::time::timeout(Duration::from_secs(2), async {
        while let Ok(Some(_)) = watch.message().await {}
    })
    .await;
    assert!(ended.is_ok(), "the watch stream did not end");
}

/// Regression: `/metrics` served only `OpenMetrics`, so `promtool check metrics` failed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_speak_the_classic_format_when_asked() {
    let server = Server::start(&[]);
    let (code, content_type, text) = http_get_accept(server.admin, "/metrics", "text/plain");
    assert_eq!(code, 200);
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "{content_type}"
    );
    assert!(
        text.contains("# TYPE grasp_isf_runs_total counter"),
        "{text}"
    );
    assert!(
        text.contains("grasp_plans_shed_total{reason=\"overloaded\"} 0"),
        "{text}"
    );
    assert!(!text.contains("# EOF"));
    let (_, content_type, text) = http_get_accept(
        server.admin,
        "/metrics",
        "application/openmetrics-text;version=1.0.0,text/plain;q=0.5",
    );
    assert!(
        content_type.starts_with("application/openmetrics-text"),
        "{content_type}"
    );
    assert!(text.trim_end().ends_with("# EOF"));
    // promtool, where CI unpacked it (or on PATH), must accept the classic text.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let promtool = [
        root.join("target/promtool/usr/bin/promtool"),
        PathBuf::from("promtool"),
    ]
    .into_iter()
    .find(|p| {
        Command::new(p)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    });
    if let Some(promtool) = promtool {
        let (_, _, text) = http_get_accept(server.admin, "/metrics", "text/plain");
        let mut child = Command::new(promtool)
            .args(["check", "metrics"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child
            .stdin
            .take()
            .unwrap()
            .write_all(text.as_bytes())
            .unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "promtool: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// A streaming client that goes away stops its plan too (the reply stream's drop cancels it),
/// and a stream that runs to its end closes (the cancel hook holds no sender open).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_stream_frees_its_slot_and_a_finished_one_ends() {
    let server = Server::start(&["--max-concurrent-plans", "1", "--max-queued-plans", "0"]);
    let client = server.client().await.with_deadline(Duration::from_secs(30));
    let finished = tokio::time::timeout(Duration::from_secs(20), async {
        let mut stream = client
            .stream(plan_request(&pin_cloud(), 2, 50, 0))
            .await
            .unwrap();
        let mut messages = 0;
        while stream.message().await.unwrap().is_some() {
            messages += 1;
        }
        messages
    })
    .await
    .expect("a finished stream ends");
    assert!(finished >= 1);
    let mut stream = client.stream(endless_plan()).await.unwrap();
    // The first grasp arrives; then the client goes away.
    assert!(stream.message().await.unwrap().is_some());
    drop(stream);
    assert_eq!(
        wait_for_metric(
            &server,
            "grasp_plans_in_flight",
            &[],
            0.0,
            Duration::from_secs(5)
        ),
        Some(0.0),
        "the slot was freed"
    );
}
