//! Stereo cameras with a pattern projector (Ensenso N35 class): ray-cast the scene through
//! every pixel, keep what both stereo sensors and the projector see, and add depth noise and
//! dropout that grow with range and incidence angle, and at depth edges.

use grasp_planner::PointCloud;
use grasp_planner::math::{Point3, Pose, Vector3, pose_from_axes};
use grasp_planner::render::PinholeIntrinsics;
use nalgebra::Point3 as P3;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{FeatureId, TriMesh};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::scene::{Bin, PlacedPart, parts_from_pose, pose_from_parts};

/// Label of a point seen on the bin rather than a part.
pub const BIN_LABEL: u32 = u32::MAX;

/// The sensor's error model. Depth noise is a Gaussian along the viewing ray, truncated at
/// ±3σ, with `σ = sigma_at_1m_m · range² / max(cos θ, 0.25)` (θ the incidence angle), tripled
/// at depth edges and capped at `sigma_max_m`: so no point is ever further than
/// `3 · sigma_max_m` from the surface it came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseModel {
    /// Depth noise at 1 m, head-on, metres.
    pub sigma_at_1m_m: f64,
    /// Cap on the depth noise, metres.
    pub sigma_max_m: f64,
    /// Probability of a missing pixel, head-on.
    pub dropout_base: f64,
    /// Extra dropout probability at `max_incidence_rad` (grows with the fourth power).
    pub dropout_grazing: f64,
    /// Extra dropout probability per metre of range beyond 1 m.
    pub dropout_per_m: f64,
    /// Extra dropout probability at a depth edge (mixed pixels).
    pub dropout_edge: f64,
    /// Depth jump between neighbouring pixels that makes an edge, metres.
    pub edge_jump_m: f64,
    /// Surfaces seen at a steeper incidence return nothing.
    pub max_incidence_rad: f64,
}

impl Default for NoiseModel {
    fn default() -> Self {
        Self {
            sigma_at_1m_m: 0.0003,
            sigma_max_m: 0.0015,
            dropout_base: 0.01,
            dropout_grazing: 0.5,
            dropout_per_m: 0.05,
            dropout_edge: 0.3,
            edge_jump_m: 0.01,
            max_incidence_rad: 75f64.to_radians(),
        }
    }
}

impl NoiseModel {
    /// No noise and no random dropout (visibility and the incidence cut still apply).
    #[must_use]
    pub fn exact() -> Self {
        Self {
            sigma_at_1m_m: 0.0,
            sigma_max_m: 0.0,
            dropout_base: 0.0,
            dropout_grazing: 0.0,
            dropout_per_m: 0.0,
            dropout_edge: 0.0,
            ..Self::default()
        }
    }
}

/// A stereo camera: the left sensor is the depth camera (its optical frame is the camera
/// frame), the right sensor sits `baseline_m` along its `+x`, the projector halfway between.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StereoCamera {
    /// Name, e.g. `cam0`.
    pub name: String,
    /// Left-sensor intrinsics.
    pub intrinsics: PinholeIntrinsics,
    /// `base_from_camera` translation, metres.
    pub position_m: [f64; 3],
    /// `base_from_camera` rotation `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
    /// Distance from the left to the right sensor, metres.
    pub baseline_m: f64,
    /// Projector position in the camera frame, metres.
    pub projector_m: [f64; 3],
    /// Working range `[near, far]`, metres.
    pub range_m: [f64; 2],
    /// Error model.
    pub noise: NoiseModel,
}

impl StereoCamera {
    /// An N35-like camera (640 × 512 binned, 100 mm baseline) at `position` looking at `target`.
    #[must_use]
    pub fn looking_at(name: &str, position: Point3, target: Point3) -> Self {
        let forward = target - position;
        // Image x along base x where possible, so image rows run along y.
        let pose = pose_from_axes(position, forward, Vector3::x())
            .or_else(|| pose_from_axes(position, forward, Vector3::y()))
            .unwrap_or_else(Pose::identity);
        let (position_m, rotation_xyzw) = parts_from_pose(&pose);
        Self {
            name: name.to_owned(),
            intrinsics: PinholeIntrinsics {
                width_px: 640,
                height_px: 512,
                fx_px: 900.0,
                fy_px: 900.0,
                cx_px: 320.0,
                cy_px: 256.0,
            },
            position_m,
            rotation_xyzw,
            baseline_m: 0.1,
            projector_m: [0.05, 0.0, 0.0],
            range_m: [0.3, 2.0],
            noise: NoiseModel::default(),
        }
    }

    /// The paper's two cameras: about 1 m above the bin, looking down at it from opposite sides.
    #[must_use]
    pub fn default_pair(bin: &Bin) -> [Self; 2] {
        let c = Point3::new(
            f64::midpoint(bin.inner_min_m[0], bin.inner_max_m[0]),
            f64::midpoint(bin.inner_min_m[1], bin.inner_max_m[1]),
            bin.inner_min_m[2],
        );
        [
            Self::looking_at("cam0", c + Vector3::new(-0.35, -0.30, 0.9), c),
            Self::looking_at("cam1", c + Vector3::new(0.35, 0.30, 0.9), c),
        ]
    }

    /// `base_from_camera`.
    #[must_use]
    pub fn pose(&self) -> Pose {
        pose_from_parts(self.position_m, self.rotation_xyzw)
    }
}

/// What a camera saw: points in the base frame with normals estimated toward the camera, and
/// per point the scene object it came from (a part id, or [`BIN_LABEL`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// The cloud, base frame.
    pub cloud: PointCloud,
    /// Per point: part id, or [`BIN_LABEL`].
    pub labels: Vec<u32>,
}

/// Everything the cameras can see, as one triangle mesh in the base frame, and which object
/// each triangle belongs to.
pub struct SceneMesh {
    mesh: TriMesh,
    triangle_labels: Vec<u32>,
}

impl SceneMesh {
    /// The bin's boxes and every part's mesh at its pose.
    #[must_use]
    pub fn new(bin: &Bin, parts: &[PlacedPart]) -> Option<Self> {
        let (mut vertices, mut triangles, mut labels) = (Vec::new(), Vec::new(), Vec::new());
        let mut push = |pts: Vec<P3<f32>>, tris: &[[u32; 3]], label: u32| {
            let base = vertices.len() as u32;
            vertices.extend(pts);
            triangles.extend(tris.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
            labels.extend(std::iter::repeat_n(label, tris.len()));
        };
        for (center, half) in bin.boxes() {
            let shape = parry3d::shape::Cuboid::new(
                nalgebra::Vector3::new(half[0], half[1], half[2]).cast(),
            );
            let (pts, tris) = shape.to_trimesh();
            push(
                pts.into_iter()
                    .map(|p| p + nalgebra::Vector3::new(center[0], center[1], center[2]).cast())
                    .collect(),
                &tris,
                BIN_LABEL,
            );
        }
        for placed in parts {
            let pose: nalgebra::Isometry3<f32> = placed.pose().cast();
            push(
                placed.part.mesh.points().iter().map(|p| pose * p).collect(),
                &placed.part.mesh.triangles,
                placed.id as u32,
            );
        }
        let mesh = TriMesh::new(vertices, triangles).ok()?;
        Some(Self {
            mesh,
            triangle_labels: labels,
        })
    }

    /// The first hit along a ray: distance, unit normal, label.
    fn cast(
        &self,
        origin: &P3<f32>,
        dir: &nalgebra::Vector3<f32>,
        max_m: f32,
    ) -> Option<(f32, nalgebra::Vector3<f32>, u32)> {
        let hit =
            self.mesh
                .cast_local_ray_and_get_normal(&Ray::new(*origin, *dir), max_m, false)?;
        let label = match hit.feature {
            FeatureId::Face(f) => self
                .triangle_labels
                .get((f as usize) % self.triangle_labels.len().max(1))
                .copied()
                .unwrap_or(BIN_LABEL),
            _ => BIN_LABEL,
        };
        Some((hit.time_of_impact, hit.normal, label))
    }

    /// Distance from a point to the nearest surface, metres.
    #[must_use]
    pub fn distance_to_surface(&self, p: &P3<f32>) -> f32 {
        use parry3d::query::PointQuery;
        let proj = self.mesh.project_local_point(p, false);
        (proj.point - p).norm()
    }
}

/// One pixel's ray-cast result before noise.
#[derive(Clone, Copy)]
struct Hit {
    range_m: f32,
    depth_m: f32,
    cos_incidence: f32,
    label: u32,
}

/// Scans the scene with one camera; `seed` drives the noise and dropout. A ray that yields a
/// non-finite point is dropped, as a sensor drops a pixel it cannot measure; an error is a
/// cloud the planner's types refuse.
pub fn scan(
    camera: &StereoCamera,
    scene: &SceneMesh,
    seed: u64,
) -> Result<Scan, grasp_planner::CloudError> {
    let base_from_camera: nalgebra::Isometry3<f32> = camera.pose().cast();
    let origin = P3::from(base_from_camera.translation.vector);
    let partner = base_from_camera * P3::new(camera.baseline_m as f32, 0.0, 0.0);
    let projector =
        base_from_camera * P3::from(nalgebra::Vector3::from(camera.projector_m).cast::<f32>());
    let (w, h) = (
        camera.intrinsics.width_px as usize,
        camera.intrinsics.height_px as usize,
    );
    let [near, far] = [camera.range_m[0] as f32, camera.range_m[1] as f32];
    let noise = camera.noise;
    let max_incidence_cos = noise.max_incidence_rad.cos() as f32;

    // Pass 1: the ideal depth image, with stereo and projector visibility.
    let sees = |from: &P3<f32>, p: &P3<f32>| {
        let to = p - from;
        let d = to.norm();
        scene
            .cast(from, &(to / d), d - 1e-4)
            .is_none_or(|(t, _, _)| t > d - 5e-4)
    };
    let hits: Vec<Option<Hit>> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (u, v) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            let dir_cam = camera.intrinsics.ray_direction(u, v).cast::<f32>();
            let dir = (base_from_camera.rotation * dir_cam).normalize();
            let (t, n, label) = scene.cast(&origin, &dir, far)?;
            let cos_incidence = -n.dot(&dir);
            if t < near || cos_incidence < max_incidence_cos {
                return None;
            }
            let p = origin + dir * t;
            (sees(&partner, &p) && sees(&projector, &p)).then_some(Hit {
                range_m: t,
                depth_m: t * dir_cam.z / dir_cam.norm(),
                cos_incidence,
                label,
            })
        })
        .collect();

    // Pass 2: noise and dropout, row by row with a seeded generator per row (so the result does
    // not depend on the thread count).
    let rows: Vec<Vec<(P3<f32>, u32)>> = (0..h)
        .into_par_iter()
        .map(|row| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (row as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut out = Vec::new();
            for col in 0..w {
                let i = row * w + col;
                // Draw the same number of numbers for every pixel, hit or not.
                let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
                let Some(hit) = hits[i] else { continue };
                let edge = neighbours(col, row, w, h).any(|j| {
                    hits[j].is_none_or(|o| {
                        f64::from((o.depth_m - hit.depth_m).abs()) > noise.edge_jump_m
                    })
                });
                let range = f64::from(hit.range_m);
                let cos = f64::from(hit.cos_incidence);
                let grazing = ((1.0 - cos) / (1.0 - noise.max_incidence_rad.cos())).clamp(0.0, 1.0);
                let p_drop = noise.dropout_base
                    + noise.dropout_grazing * grazing.powi(4)
                    + noise.dropout_per_m * (range - 1.0).max(0.0)
                    + if edge { noise.dropout_edge } else { 0.0 };
                if u1 < p_drop {
                    continue;
                }
                let sigma = (noise.sigma_at_1m_m * range * range / cos.max(0.25)
                    * if edge { 3.0 } else { 1.0 })
                .min(noise.sigma_max_m);
                // Box–Muller, truncated at ±3σ.
                let gauss = ((-2.0 * u2.max(1e-300).ln()).sqrt()
                    * (std::f64::consts::TAU * u3).cos())
                .clamp(-3.0, 3.0);
                let (u, v) = (col as f64 + 0.5, row as f64 + 0.5);
                let dir = (base_from_camera.rotation
                    * camera.intrinsics.ray_direction(u, v).cast::<f32>())
                .normalize();
                out.push((
                    origin + dir * (hit.range_m + (gauss * sigma) as f32),
                    hit.label,
                ));
            }
            out
        })
        .collect();
    let (points, labels): (Vec<P3<f32>>, Vec<u32>) = rows
        .into_iter()
        .flatten()
        .filter(|(p, _)| p.iter().all(|c| c.is_finite()))
        .unzip();
    let mut cloud = PointCloud::new(points)?;
    if !cloud.is_empty() {
        // Ten neighbours: enough for a stable plane on 1 mm pixel spacing, small enough for edges.
        cloud.estimate_normals(10, origin)?;
    }
    Ok(Scan { cloud, labels })
}

fn neighbours(col: usize, row: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let mut out = Vec::with_capacity(4);
    if col > 0 {
        out.push(row * w + col - 1);
    }
    if col + 1 < w {
        out.push(row * w + col + 1);
    }
    if row > 0 {
        out.push((row - 1) * w + col);
    }
    if row + 1 < h {
        out.push((row + 1) * w + col);
    }
    out.into_iter()
}
