//! Learning from experience: attempts recorded in the robot agent's store, on clouds the agent
//! kept, become labelled starts (each executed grasp, labelled by delivery), and the shipped
//! model is fine-tuned on them.
//!
//! The attempts are made here as the agent makes them: a sim bin is scanned and planned, each
//! of the top grasps is tried in physics (the lift test), and each try is stored with the
//! agent's own store and cloud archive.

#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

use grasp_agent::cell::PoseConfig;
use grasp_agent::store::{CloudArchive, NewAttempt, Outcome, Store, StoredGrasp, cloud_hash};
use grasp_bench::planning::{request_for, scene_config};
use grasp_learned::net::Fcn;
use grasp_learned::{Model, ModelInfo};
use grasp_planner::{ObjectSurface, catalogue};
use grasp_sim::{LiftParams, Preset, generate_scene, lift_test};
use grasp_train::dataset::Dataset;
use grasp_train::experience::{EXPERIENCE_PRESET, from_store};
use grasp_train::train::{TrainConfig, train};
use serde_json::json;
use std::path::Path;

const SHIPPED: &[u8] = include_bytes!("../../models/default.onnx");

/// Nine attempts in a store at `store_path` with their cloud kept in `clouds_dir`: four tries
/// of planned grasps in physics, then one each of a fault, an unfinished attempt, one with no
/// grasp, one with another gripper and one whose cloud was not kept. Returns the four tries'
/// deliveries.
fn record_attempts(store_path: &Path, clouds_dir: &Path) -> Vec<bool> {
    let store = Store::open(store_path).unwrap();
    let archive = CloudArchive::open(clouds_dir, 100).unwrap();

    // A bin scanned and planned, its top four grasps tried in physics.
    let gripper = catalogue::builtin("default").unwrap();
    let sim = generate_scene(&scene_config(Preset::Light, 3001, &["pin_d20".to_owned()])).unwrap();
    let hash = cloud_hash(&sim.cloud);
    archive.keep(&sim.cloud).unwrap();
    let surface = ObjectSurface::new(sim.cloud.clone()).unwrap();
    let planned = grasp_planner::plan(&surface, &gripper, &request_for(&sim.scene.bin, 6, 1))
        .unwrap()
        .grasps;
    assert!(planned.len() >= 4, "{} grasps planned", planned.len());
    let stored: Vec<StoredGrasp> = planned
        .iter()
        .enumerate()
        .map(|(k, g)| StoredGrasp {
            rank: k as u32 + 1,
            base_from_tool: Some(PoseConfig::from_pose(&g.scene_from_tool)),
            pregrasp: Some(PoseConfig::from_pose(&g.pregrasp)),
            width_m: g.width_m,
            open_width_m: g.open_width_m,
            score: g.score,
            fitting_error: g.fitting_error,
        })
        .collect();
    let record = |gripper: &str, hash: &str, executed: Option<usize>| NewAttempt {
        cloud_hash: hash.to_owned(),
        cloud_points: sim.cloud.len(),
        request: json!({ "gripper": { "name": gripper }, "bin": sim.scene.bin }),
        grasps: serde_json::to_value(&stored).unwrap(),
        executed,
        plan_s: 0.1,
    };
    let mut delivered = Vec::new();
    for (k, g) in planned.iter().take(4).enumerate() {
        let lift = lift_test(
            &sim.scene,
            &gripper,
            &g.scene_from_tool,
            g.width_m,
            &LiftParams {
                open_width_m: Some(g.open_width_m),
                ..LiftParams::default()
            },
        )
        .unwrap();
        let id = store.begin(&record("default", &hash, Some(k))).unwrap();
        let outcome = if lift.success {
            Outcome::Success
        } else {
            Outcome::Failed
        };
        store.finish(id, outcome, None, 1.0, &json!([])).unwrap();
        delivered.push(lift.success);
    }
    // Attempts that carry no label of a grasp, each left out for its own reason.
    let fault = store.begin(&record("default", &hash, Some(4))).unwrap();
    store
        .finish(fault, Outcome::Fault, Some("alarm"), 1.0, &json!([]))
        .unwrap();
    store.begin(&record("default", &hash, Some(5))).unwrap(); // never completed
    let nothing = store.begin(&record("default", &hash, None)).unwrap();
    store
        .finish(nothing, Outcome::Failed, Some("no grasp"), 0.0, &json!([]))
        .unwrap();
    let flat = store.begin(&record("flat", &hash, Some(0))).unwrap();
    store
        .finish(flat, Outcome::Success, None, 1.0, &json!([]))
        .unwrap();
    let lost = store
        .begin(&record("default", "0123456789abcdef", Some(0)))
        .unwrap();
    store
        .finish(lost, Outcome::Success, None, 1.0, &json!([]))
        .unwrap();
    delivered
}

/// Fine-tuning starts from the shipped model: without a step (a zero learning rate) its loss
/// on this experience is the shipped model's, below an untrained network's; a few steps
/// change it, and it still loads as a model.
fn check_fine_tuning(data: &Dataset) {
    let shipped = Fcn::from_onnx(SHIPPED).unwrap();
    let frozen = TrainConfig {
        epochs: 1,
        batch: 4,
        learning_rate: 0.0,
        validate_every: 0,
        ..TrainConfig::default()
    };
    let (_, from_shipped) = train(data, Some(shipped.clone()), &frozen, &mut |_| {}).unwrap();
    let (_, from_scratch) = train(data, None, &frozen, &mut |_| {}).unwrap();
    assert!(
        from_shipped[0].train_loss < from_scratch[0].train_loss,
        "shipped {} against untrained {}",
        from_shipped[0].train_loss,
        from_scratch[0].train_loss
    );
    let tune = TrainConfig {
        epochs: 3,
        learning_rate: 5e-4,
        ..frozen
    };
    let (tuned, _) = train(data, Some(shipped.clone()), &tune, &mut |_| {}).unwrap();
    assert_ne!(tuned, shipped);
    assert_eq!(tuned.parameters(), shipped.parameters());
    let info = ModelInfo::from_onnx(SHIPPED).unwrap();
    let model = Model::from_bytes(&tuned.to_onnx(&info)).unwrap();
    assert_eq!(model.info().gripper, "default");
}

#[test]
fn attempts_on_kept_clouds_become_labelled_starts_and_fine_tune_the_model() {
    let dir = std::env::temp_dir().join(format!("grasp-train-experience-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let store_path = dir.join("experience.sqlite");
    let clouds_dir = dir.join("clouds");
    let delivered = record_attempts(&store_path, &clouds_dir);
    let gripper = catalogue::builtin("default").unwrap();

    let (data, report) = from_store(&store_path, &clouds_dir, &gripper, "default").unwrap();
    assert_eq!(report.attempts, 9);
    assert_eq!(
        (report.used, report.delivered),
        (4, delivered.iter().filter(|d| **d).count()),
        "{report:?}"
    );
    assert_eq!(
        (report.faults, report.unfinished, report.no_grasp),
        (1, 1, 1),
        "{report:?}"
    );
    assert_eq!(
        (report.other_gripper, report.no_cloud),
        (1, 1),
        "{report:?}"
    );
    assert_eq!(data.scenes.len(), 1);
    let scene = &data.scenes[0];
    assert_eq!(scene.preset, EXPERIENCE_PRESET);
    assert_eq!(
        scene.channels.len(),
        grasp_learned::input::CHANNELS * (scene.width_px * scene.height_px) as usize
    );
    assert_eq!(scene.starts.len(), 4);
    for (start, lifted) in scene.starts.iter().zip(&delivered) {
        assert_eq!(start.lifted, Some(*lifted));
        assert!(start.u < scene.width_px && start.v < scene.height_px);
        assert!((0.0..=1.0).contains(&start.width_fraction), "{start:?}");
    }
    // The starts sit where the grasps are: distinct grasps, distinct pixels.
    let mut pixels: Vec<(u32, u32)> = scene.starts.iter().map(|s| (s.u, s.v)).collect();
    pixels.dedup();
    assert!(pixels.len() >= 2, "{pixels:?}");

    check_fine_tuning(&data);
    let _ = std::fs::remove_dir_all(&dir);
}
