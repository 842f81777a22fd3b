//! Scenes: a bin, parts dropped into it from a seed and settled with rigid-body physics.

use std::str::FromStr;

use grasp_planner::BinSpec;
use grasp_planner::math::Pose;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::parts::{self, Part, PartError};
use crate::world::World;

/// The bin: an open box whose inner floor is at `inner_min_m[2]`, robot base frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bin {
    /// Inner box, lower corner (the floor's top surface is at `z`).
    pub inner_min_m: [f64; 3],
    /// Inner box, upper corner (`z` is the rim).
    pub inner_max_m: [f64; 3],
    /// Thickness of the walls and the floor.
    pub wall_thickness_m: f64,
}

impl Default for Bin {
    /// A 400 × 300 × 150 mm bin, 0.5 m in front of the robot base, floor at `z = 0`.
    fn default() -> Self {
        Self {
            inner_min_m: [0.3, -0.15, 0.0],
            inner_max_m: [0.7, 0.15, 0.15],
            wall_thickness_m: 0.01,
        }
    }
}

impl Bin {
    /// The bin as the planner declares it.
    #[must_use]
    pub fn spec(&self) -> BinSpec {
        BinSpec {
            inner_min_m: self.inner_min_m,
            inner_max_m: self.inner_max_m,
            wall_thickness_m: self.wall_thickness_m,
        }
    }

    /// The floor and four walls as `(centre, half extents)` boxes (the planner's geometry).
    #[must_use]
    pub fn boxes(&self) -> Vec<([f64; 3], [f64; 3])> {
        self.spec()
            .boxes()
            .into_iter()
            .map(|(c, h)| (c.coords.into(), h.into()))
            .collect()
    }

    /// Whether a point lies inside the inner box (horizontally, and between floor and rim + `above_m`).
    #[must_use]
    pub fn contains(&self, p: &[f64; 3], above_m: f64) -> bool {
        (0..2).all(|i| p[i] > self.inner_min_m[i] && p[i] < self.inner_max_m[i])
            && p[2] > self.inner_min_m[2] - 0.005
            && p[2] < self.inner_max_m[2] + above_m
    }
}

/// How full the bin is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// One part.
    Single,
    /// About five parts, mostly apart.
    Light,
    /// Twenty-two parts, touching and stacked.
    Heavy,
}

impl Preset {
    /// How many parts are dropped.
    #[must_use]
    pub fn part_count(self) -> usize {
        match self {
            Preset::Single => 1,
            Preset::Light => 5,
            Preset::Heavy => 22,
        }
    }
}

/// An unknown preset name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown preset {0:?}: expected single, light or heavy")]
pub struct UnknownPreset(pub String);

impl FromStr for Preset {
    type Err = UnknownPreset;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "single" => Ok(Preset::Single),
            "light" => Ok(Preset::Light),
            "heavy" => Ok(Preset::Heavy),
            _ => Err(UnknownPreset(s.to_owned())),
        }
    }
}

/// A part at rest in the scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacedPart {
    /// Index in the scene.
    pub id: usize,
    /// The part.
    pub part: Part,
    /// `base_from_part` translation, metres.
    pub position_m: [f64; 3],
    /// `base_from_part` rotation as a unit quaternion `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
}

impl PlacedPart {
    /// `base_from_part`.
    #[must_use]
    pub fn pose(&self) -> Pose {
        pose_from_parts(self.position_m, self.rotation_xyzw)
    }
}

/// A pose from a translation and an `[x, y, z, w]` quaternion (renormalised).
#[must_use]
pub fn pose_from_parts(position_m: [f64; 3], rotation_xyzw: [f64; 4]) -> Pose {
    let [x, y, z, w] = rotation_xyzw;
    Pose::from_parts(
        Translation3::from(position_m),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// The translation and `[x, y, z, w]` rotation of a pose.
#[must_use]
pub fn parts_from_pose(pose: &Pose) -> ([f64; 3], [f64; 4]) {
    let q = pose.rotation.quaternion();
    (pose.translation.vector.into(), [q.i, q.j, q.k, q.w])
}

/// Why a scene could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// A part could not be made.
    #[error(transparent)]
    Part(#[from] PartError),
    /// A camera's scan made a cloud the planner's types refuse.
    #[error("scan: {0}")]
    Cloud(#[from] grasp_planner::CloudError),
    /// The pool of parts to draw from is empty.
    #[error("no parts to draw from: the part list is empty")]
    NoParts,
}

/// Settling limits.
const MAX_SETTLE_S: f32 = 4.0;
/// Spawn grid over the bin: columns along x, rows along y, per layer.
const SPAWN_GRID: (usize, usize) = (3, 2);

/// Draws `count` parts from the pool (template names, then imported parts), drops them into
/// the bin in layers and settles them. Parts that come to rest outside the bin are dropped.
pub(crate) fn settle(
    bin: &Bin,
    pool: &[String],
    imported: &[Part],
    count: usize,
    seed: u64,
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<PlacedPart>, SceneError> {
    let pool_len = pool.len() + imported.len();
    if pool_len == 0 {
        return Err(SceneError::NoParts);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut drawn = Vec::with_capacity(count);
    for id in 0..count {
        let k = rng.random_range(0..pool_len);
        let part = if k < pool.len() {
            parts::generate(&pool[k], &mut rng)?
        } else {
            imported[k - pool.len()].clone()
        };
        drawn.push(PlacedPart {
            id,
            part,
            position_m: [0.0; 3],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        });
    }

    // Spawn in layers over a grid of cells (in a random order, so a few parts land anywhere in
    // the bin), each part at a random orientation, its cell's centre jittered; layers are
    // stacked by the largest part radius so nothing starts interpenetrating.
    let mut world = World::new(bin);
    let (cols, rows) = SPAWN_GRID;
    let (lo, hi) = (bin.inner_min_m, bin.inner_max_m);
    let (cell_x, cell_y) = ((hi[0] - lo[0]) / cols as f64, (hi[1] - lo[1]) / rows as f64);
    let mut layer_z = lo[2];
    for layer in drawn.chunks_mut(cols * rows) {
        let radius = layer
            .iter()
            .map(|p| bounding_radius(&p.part))
            .fold(0.0, f64::max);
        layer_z += radius + 0.005;
        let mut cells: Vec<usize> = (0..cols * rows).collect();
        cells.shuffle(&mut rng);
        for (&k, placed) in cells.iter().zip(layer.iter_mut()) {
            let (cx, cy) = (
                lo[0] + cell_x * ((k % cols) as f64 + 0.5),
                lo[1] + cell_y * ((k / cols) as f64 + 0.5),
            );
            let jitter = |rng: &mut ChaCha8Rng, cell: f64| rng.random_range(-0.2..=0.2) * cell;
            let position = [
                cx + jitter(&mut rng, cell_x),
                cy + jitter(&mut rng, cell_y),
                layer_z,
            ];
            let rotation = UnitQuaternion::from_quaternion(Quaternion::new(
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
            ));
            let pose = Pose::from_parts(Translation3::from(position), rotation);
            let handle_pose: Isometry3<f32> = pose.cast();
            world.add_part(placed, handle_pose);
        }
        layer_z += radius;
    }

    // Step until every part sleeps, or the time limit.
    let max_steps = (MAX_SETTLE_S / crate::world::DT_S) as usize;
    for step in 1..=max_steps {
        world.step();
        let asleep = world.parts_asleep();
        if step % 120 == 0 {
            progress(&format!(
                "settling: {:.1} s simulated, {asleep}/{count} parts at rest",
                step as f32 * crate::world::DT_S
            ));
        }
        if asleep == count {
            break;
        }
    }

    let mut settled = Vec::with_capacity(count);
    for (placed, handle) in drawn.into_iter().zip(world.part_bodies.iter()) {
        let pose: Pose = world.bodies[*handle].position().cast();
        let (position_m, rotation_xyzw) = parts_from_pose(&pose);
        if !bin.contains(&position_m, 0.2) {
            progress(&format!(
                "part {} ({}) came to rest outside the bin; dropped",
                placed.id, placed.part.name
            ));
            continue;
        }
        settled.push(PlacedPart {
            id: settled.len(),
            position_m,
            rotation_xyzw,
            ..placed
        });
    }
    Ok(settled)
}

/// Largest distance of a part's vertex from its frame origin.
fn bounding_radius(part: &Part) -> f64 {
    part.mesh
        .vertices_m
        .iter()
        .map(|v| f64::from(nalgebra::Vector3::from(*v).norm()))
        .fold(0.0, f64::max)
}
