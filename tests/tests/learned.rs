//! The learned explorer served: models from `--models-dir`, `MODE_LEARNED` and
//! `MODE_UNSPECIFIED` planning with them, `ListGrippers` saying which grippers have one, a
//! model replaced under load without a failed call, and a corrupt replacement refused while
//! the previous model keeps serving.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{Server, pin_cloud, plan_request};
use grasp_client::{ClientError, Code};
use grasp_proto::v1;

/// The shipped model of the default gripper.
fn shipped_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx")
}

/// Writes beside `path` and renames over it, as deploy tools replace a model.
fn replace(path: &Path, bytes: &[u8]) {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).expect("writing the model");
    std::fs::rename(&tmp, path).expect("renaming the model into place");
}

/// The shipped model with its `trained_on` metadata changed to `tag`: the same weights, a
/// file the server can tell apart.
fn retagged(tag: &str) -> Vec<u8> {
    let bytes = std::fs::read(shipped_model()).expect("the shipped model");
    let mut info = grasp_learned::ModelInfo::from_onnx(&bytes).expect("explorer model");
    tag.clone_into(&mut info.trained_on);
    let mut model: grasp_learned::onnx::ModelProto =
        prost::Message::decode(bytes.as_slice()).expect("onnx");
    model.metadata_props = info.to_metadata();
    prost::Message::encode_to_vec(&model)
}

fn with_mode(mode: v1::Mode, gripper: &str) -> v1::PlanGraspsRequest {
    let mut r = plan_request(&pin_cloud(), 4, 40, 3);
    r.mode = mode.into();
    r.gripper = Some(v1::GripperRef {
        source: Some(v1::gripper_ref::Source::Name(gripper.into())),
    });
    r
}

async fn trained_on(client: &grasp_client::GraspClient, gripper: &str) -> Option<String> {
    let list = client.list_grippers(false).await.expect("list");
    let g = list.grippers.iter().find(|g| g.name == gripper)?;
    g.has_model.then(|| g.model_trained_on.clone())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[expect(clippy::too_many_lines, reason = "one server's story, step by step")]
async fn models_are_served_replaced_and_refused() {
    let dir = std::env::temp_dir().join(format!("grasp-e2e-models-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("default.onnx");
    replace(&file, &retagged("first"));
    let server = Server::start(&[
        "--models-dir",
        dir.to_str().unwrap(),
        "--models-poll-s",
        "0.1",
    ]);
    let client = server.client().await;

    assert_eq!(
        trained_on(&client, "default").await.as_deref(),
        Some("first")
    );
    assert_eq!(trained_on(&client, "flat").await, None, "flat has no model");

    // MODE_LEARNED and MODE_UNSPECIFIED plan with the model; MODE_BASELINE without.
    for (mode, used) in [
        (v1::Mode::Learned, v1::Mode::Learned),
        (v1::Mode::Unspecified, v1::Mode::Learned),
        (v1::Mode::Baseline, v1::Mode::Baseline),
    ] {
        let reply = client
            .plan(with_mode(mode, "default"))
            .await
            .expect("plans");
        let stats = reply.stats.expect("stats");
        assert_eq!(stats.mode(), used, "{mode:?}");
        assert!(!reply.grasps.is_empty(), "{mode:?} finds grasps on the pin");
        for g in &reply.grasps {
            assert!(
                g.explorer == "learned" || g.explorer == "bandit",
                "{}",
                g.explorer
            );
        }
        let learned = reply
            .grasps
            .iter()
            .filter(|g| g.explorer == "learned")
            .count();
        assert_eq!(stats.learned_grasps as usize, learned);
        if used == v1::Mode::Baseline {
            assert_eq!(learned, 0);
        }
    }
    // A gripper without a model: MODE_LEARNED is refused, naming the file it would need.
    match client.plan(with_mode(v1::Mode::Learned, "flat")).await {
        Err(ClientError::Status(s)) => {
            assert_eq!(s.code(), Code::FailedPrecondition);
            assert!(s.message().contains("flat.onnx"), "{}", s.message());
        }
        other => panic!("expected FAILED_PRECONDITION, got {other:?}"),
    }
    // ... and MODE_UNSPECIFIED plans it with the baseline.
    let reply = client
        .plan(with_mode(v1::Mode::Unspecified, "flat"))
        .await
        .expect("plans");
    assert_eq!(reply.stats.expect("stats").mode(), v1::Mode::Baseline);

    // Replaced while calls run: every call succeeds, and the new model takes over.
    let calls = {
        let client = client.clone();
        tokio::spawn(async move {
            let mut done = 0;
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(3) {
                let reply = client.plan(with_mode(v1::Mode::Learned, "default")).await;
                assert!(
                    reply.is_ok(),
                    "a call failed during the replacement: {reply:?}"
                );
                done += 1;
            }
            done
        })
    };
    for k in 0..5 {
        tokio::time::sleep(Duration::from_millis(300)).await;
        replace(&file, &retagged(&format!("replacement {k}")));
    }
    assert!(
        calls.await.expect("calls") >= 3,
        "calls ran during the replacements"
    );
    let deadline = Instant::now() + Duration::from_secs(5);
    while trained_on(&client, "default").await.as_deref() != Some("replacement 4") {
        assert!(
            Instant::now() < deadline,
            "the last replacement was not picked up"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // A corrupt replacement is refused; the previous model keeps serving.
    replace(&file, b"\x0a\x05not an onnx model at all\xff");
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(
        trained_on(&client, "default").await.as_deref(),
        Some("replacement 4")
    );
    let reply = client
        .plan(with_mode(v1::Mode::Learned, "default"))
        .await
        .expect("plans");
    assert_eq!(reply.stats.expect("stats").mode(), v1::Mode::Learned);
    drop(server);
    std::fs::remove_dir_all(&dir).unwrap();
}
