//! Models from a directory: loaded, replaced by an atomic rename, a corrupt replacement
//! refused while the previous model keeps serving, a misnamed file refused, a removed file
//! dropped.

use std::path::{Path, PathBuf};

use grasp_learned::net::Fcn;
use grasp_learned::{Model, ModelError, ModelInfo, ModelRegistry};

fn model_bytes(gripper: &str, trained_on: &str) -> Vec<u8> {
    Fcn::standard().to_onnx(&ModelInfo {
        gripper: gripper.into(),
        pixel_m: 0.0027,
        height_scale_m: 0.05,
        trained_on: trained_on.into(),
    })
}

/// Writes beside `path` and renames over it, as `grasp-train` and deploy tools do.
fn replace(path: &Path, bytes: &[u8]) {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).expect("writing the model");
    std::fs::rename(&tmp, path).expect("renaming the model into place");
}

fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("grasp-models-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch directory");
    dir
}

fn trained_on(registry: &ModelRegistry, gripper: &str) -> Option<String> {
    registry.get(gripper).map(|m| m.info().trained_on.clone())
}

#[test]
fn replaced_corrupt_misnamed_and_removed_model_files() {
    let dir = scratch_dir("lifecycle");
    let file = dir.join("default.onnx");
    replace(&file, &model_bytes("default", "first"));
    std::fs::write(dir.join("notes.txt"), "not a model").unwrap();
    let (registry, report) = ModelRegistry::open(&dir).unwrap();
    assert_eq!(report.loaded, ["default"]);
    assert!(report.failed.is_empty());
    assert_eq!(registry.grippers(), ["default"]);
    assert_eq!(trained_on(&registry, "default").as_deref(), Some("first"));

    // Nothing changed: nothing is reloaded.
    let report = registry.refresh().unwrap();
    assert!(report.loaded.is_empty() && report.failed.is_empty());

    // Replaced: the new model serves; a call holding the old one keeps it.
    let held = registry.get("default").unwrap();
    replace(&file, &model_bytes("default", "second"));
    assert_eq!(registry.refresh().unwrap().loaded, ["default"]);
    assert_eq!(trained_on(&registry, "default").as_deref(), Some("second"));
    assert_eq!(held.info().trained_on, "first");

    // A corrupt replacement is refused with the reason; the previous model keeps serving,
    // and the same broken file is not retried on every look.
    replace(&file, b"\x08\x07garbage that is not protobuf\xff\xff");
    let report = registry.refresh().unwrap();
    assert_eq!(report.failed.len(), 1, "{report:?}");
    assert!(matches!(
        report.failed[0].1,
        ModelError::NotOnnx(_) | ModelError::NotExplorer
    ));
    assert_eq!(trained_on(&registry, "default").as_deref(), Some("second"));
    assert!(registry.refresh().unwrap().failed.is_empty());

    // A model under another gripper's name is refused.
    replace(&dir.join("flat.onnx"), &model_bytes("default", "misnamed"));
    let report = registry.refresh().unwrap();
    assert!(
        matches!(&report.failed[..], [(_, ModelError::WrongGripper { file, trained_for })] if file == "flat" && trained_for == "default"),
        "{report:?}"
    );
    assert!(registry.get("flat").is_none());

    // Removed: dropped.
    std::fs::remove_file(&file).unwrap();
    assert_eq!(registry.refresh().unwrap().removed, ["default"]);
    assert!(registry.get("default").is_none());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn files_that_are_not_explorer_models_get_clear_errors() {
    assert!(matches!(
        Model::from_bytes(b"\xff\xff\xff"),
        Err(ModelError::NotOnnx(_))
    ));
    // A valid protobuf without the explorer's metadata.
    assert!(matches!(
        Model::from_bytes(&[]),
        Err(ModelError::NotExplorer)
    ));
    let dir = scratch_dir("errors");
    let missing = Model::load(&dir.join("absent.onnx")).unwrap_err();
    assert!(missing.to_string().contains("absent.onnx"), "{missing}");
    assert!(ModelRegistry::open(&dir.join("no-such-dir")).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}
