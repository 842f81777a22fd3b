//! The simulated bin-picking cell: a parts library, a bin filled from a seed and settled with
//! rigid-body physics (rapier), two stereo cameras that see what real sensors see (occlusion,
//! shadows, noise, dropout), depth images, a physics lift test of a grasp, and the cell as a
//! stateful world ([`SimCell`]) that device simulators drive.
//!
//! Everything is deterministic for a given seed. This crate is a test fixture and data
//! source for the planner; the planner must never depend on it.

pub mod camera;
pub mod cell;
pub mod io;
pub mod lift;
pub mod mesh;
pub mod parts;
pub mod scene;
mod world;

use grasp_planner::PointCloud;
use serde::{Deserialize, Serialize};

pub use camera::{BIN_LABEL, NoiseModel, Scan, SceneMesh, StereoCamera, scan};
pub use cell::{JawReport, SimCell};
pub use lift::{LiftError, LiftFailure, LiftOutcome, LiftParams, lift_test};
pub use mesh::{Mesh, MeshError};
pub use parts::{Part, PartError};
pub use scene::{Bin, PlacedPart, Preset, SceneError, UnknownPreset};
pub use world::FRICTION;

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    /// How full the bin is.
    pub preset: Preset,
    /// Seed of everything random: part choice, dimensions, drop poses, sensor noise.
    pub seed: u64,
    /// The bin.
    pub bin: Bin,
    /// The two cameras.
    pub cameras: [StereoCamera; 2],
    /// Library templates to draw from (all of them by default).
    pub templates: Vec<String>,
    /// Users' parts to draw from as well.
    pub imported: Vec<Part>,
}

impl SceneConfig {
    /// The default bin, cameras and the whole library.
    #[must_use]
    pub fn new(preset: Preset, seed: u64) -> Self {
        let bin = Bin::default();
        Self {
            preset,
            seed,
            bin,
            cameras: StereoCamera::default_pair(&bin),
            templates: parts::template_names()
                .into_iter()
                .map(String::from)
                .collect(),
            imported: Vec::new(),
        }
    }
}

/// A settled scene: the ground truth the planner never sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// The preset it was made from.
    pub preset: Preset,
    /// Its seed.
    pub seed: u64,
    /// The bin.
    pub bin: Bin,
    /// The parts at rest.
    pub parts: Vec<PlacedPart>,
    /// The cameras.
    pub cameras: Vec<StereoCamera>,
}

/// A scene and what the cameras saw of it.
#[derive(Debug, Clone, PartialEq)]
pub struct SimScene {
    /// The ground truth.
    pub scene: Scene,
    /// One scan per camera, base frame.
    pub scans: Vec<Scan>,
    /// The scans merged, base frame, with normals (each estimated toward its own camera).
    pub cloud: PointCloud,
}

/// Generates a scene: draws and settles the parts, then scans with both cameras.
pub fn generate_scene(config: &SceneConfig) -> Result<SimScene, SceneError> {
    generate_scene_with_progress(config, &mut |_| {})
}

/// [`generate_scene`], reporting progress of the long steps to `progress`.
pub fn generate_scene_with_progress(
    config: &SceneConfig,
    progress: &mut dyn FnMut(&str),
) -> Result<SimScene, SceneError> {
    let scene = settle_scene(config, progress)?;
    let (scans, cloud) = scan_scene(&scene, progress)?;
    Ok(SimScene {
        scene,
        scans,
        cloud,
    })
}

/// Draws and settles the parts of a scene, without scanning it (a [`SimCell`] scans as it
/// goes).
pub fn settle_scene(
    config: &SceneConfig,
    progress: &mut dyn FnMut(&str),
) -> Result<Scene, SceneError> {
    let parts = scene::settle(
        &config.bin,
        &config.templates,
        &config.imported,
        config.preset.part_count(),
        config.seed,
        progress,
    )?;
    Ok(Scene {
        preset: config.preset,
        seed: config.seed,
        bin: config.bin,
        parts,
        cameras: config.cameras.to_vec(),
    })
}

/// Scans a scene with its cameras and merges the clouds.
pub fn scan_scene(
    scene: &Scene,
    progress: &mut dyn FnMut(&str),
) -> Result<(Vec<Scan>, PointCloud), grasp_planner::CloudError> {
    let Some(mesh) = SceneMesh::new(&scene.bin, &scene.parts) else {
        return Ok((Vec::new(), PointCloud::default()));
    };
    let mut scans = Vec::with_capacity(scene.cameras.len());
    let mut cloud = PointCloud::default();
    for (k, camera) in scene.cameras.iter().enumerate() {
        progress(&format!("scanning with {}", camera.name));
        let s = scan(
            camera,
            &mesh,
            scene.seed.wrapping_add(0x5EED_0000 + k as u64),
        )?;
        if k == 0 {
            cloud = s.cloud.clone();
        } else {
            cloud.extend(&s.cloud);
        }
        scans.push(s);
    }
    Ok((scans, cloud))
}
