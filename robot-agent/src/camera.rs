//! Cameras: each capture is one cloud in the robot base frame, the hand–eye transform
//! (`base_from_camera`) applied, every camera's cloud merged.
//!
//! - [`Cameras::Replay`]: directories of PLY/PCD clouds in the camera frame, as vendor tools
//!   write them; each capture takes every camera's next file in name order.
//! - [`Cameras::Sim`]: the physics cell's cameras, which scan the bin as it is now.

use std::path::PathBuf;
use std::sync::Arc;

use grasp_planner::PointCloud;
use grasp_planner::math::Pose;

use crate::cell::CellConfig;
use crate::sim_cell::PhysicsCell;

/// Why a capture failed.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// A camera has no file left to replay.
    #[error("camera {camera}: no cloud left in {dir}")]
    Exhausted {
        /// The camera.
        camera: String,
        /// Its directory.
        dir: String,
    },
    /// A file or directory could not be read.
    #[error("camera {camera}: {detail}")]
    Read {
        /// The camera.
        camera: String,
        /// Why.
        detail: String,
    },
    /// The cloud is not one the planner's types accept.
    #[error("capture: {0}")]
    Cloud(#[from] grasp_planner::CloudError),
}

/// One replayed camera.
pub struct ReplayCamera {
    name: String,
    base_from_camera: Pose,
    files: Vec<PathBuf>,
    next: usize,
}

/// The cell's cameras.
pub enum Cameras {
    /// Clouds replayed from directories.
    Replay(Vec<ReplayCamera>),
    /// The physics cell's cameras.
    Sim(Arc<PhysicsCell>),
}

impl Cameras {
    /// The replay cameras of a cell description (each needs its `replay_dir`).
    pub fn replay(cell: &CellConfig) -> Result<Self, CaptureError> {
        let mut cameras = Vec::new();
        for c in &cell.cameras {
            let read_error = |detail: String| CaptureError::Read {
                camera: c.name.clone(),
                detail,
            };
            let dir = c
                .replay_dir
                .as_ref()
                .ok_or_else(|| read_error("no replay_dir".into()))?;
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| read_error(format!("{}: {e}", dir.display())))?
                .filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| {
                    p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        e.eq_ignore_ascii_case("ply") || e.eq_ignore_ascii_case("pcd")
                    })
                })
                .collect();
            files.sort();
            cameras.push(ReplayCamera {
                name: c.name.clone(),
                base_from_camera: c.base_from_camera.pose(),
                files,
                next: 0,
            });
        }
        Ok(Self::Replay(cameras))
    }

    /// One capture: every camera's cloud in the base frame, merged.
    pub fn capture(&mut self) -> Result<PointCloud, CaptureError> {
        match self {
            Self::Sim(cell) => Ok(cell.scan()?),
            Self::Replay(cameras) => {
                let mut merged: Option<PointCloud> = None;
                for camera in cameras {
                    let Some(path) = camera.files.get(camera.next) else {
                        return Err(CaptureError::Exhausted {
                            camera: camera.name.clone(),
                            dir: camera
                                .files
                                .first()
                                .and_then(|p| p.parent())
                                .map_or_else(String::new, |d| d.display().to_string()),
                        });
                    };
                    camera.next += 1;
                    let cloud = grasp_client::cloud_file::read_cloud(path).map_err(|e| {
                        CaptureError::Read {
                            camera: camera.name.clone(),
                            detail: format!("{}: {e}", path.display()),
                        }
                    })?;
                    let cloud = to_base(&cloud, &camera.base_from_camera)?;
                    match &mut merged {
                        Some(m) => m.extend(&cloud),
                        None => merged = Some(cloud),
                    }
                }
                Ok(merged.unwrap_or_default())
            }
        }
    }
}

/// `cloud` (camera frame) in the base frame.
fn to_base(cloud: &PointCloud, base_from_camera: &Pose) -> Result<PointCloud, CaptureError> {
    let t: nalgebra::Isometry3<f32> = base_from_camera.cast();
    let points = cloud.points().iter().map(|p| t * p).collect();
    Ok(match cloud.normals() {
        Some(normals) => {
            PointCloud::with_normals(points, normals.iter().map(|n| t.rotation * n).collect())?
        }
        None => PointCloud::new(points)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn replayed_clouds_come_in_name_order_in_the_base_frame_then_run_out() {
        let dir = std::env::temp_dir().join(format!("grasp-agent-replay-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // Two captures, written out of order; a file of another kind is skipped.
        for (name, z) in [("b.ply", 0.8_f32), ("a.ply", 0.5)] {
            let cloud = PointCloud::new(vec![Point3::new(0.0, 0.0, z)]).unwrap();
            grasp_client::cloud_file::write_ply(&dir.join(name), &cloud).unwrap();
        }
        std::fs::write(dir.join("notes.txt"), "not a cloud").unwrap();

        let mut cell: CellConfig =
            toml::from_str(include_str!("../examples/sim-cell.toml")).unwrap();
        cell.cameras.truncate(1);
        cell.cameras[0].replay_dir = Some(dir.clone());
        // The camera 1 m above the base origin, looking straight down.
        let base_from_camera = Pose::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 1.0),
            nalgebra::UnitQuaternion::from_axis_angle(
                &nalgebra::Vector3::x_axis(),
                std::f64::consts::PI,
            ),
        );
        cell.cameras[0].base_from_camera = crate::cell::PoseConfig::from_pose(&base_from_camera);
        let mut cameras = Cameras::replay(&cell).unwrap();

        let heights: Vec<f32> = (0..2)
            .map(|_| {
                let cloud = cameras.capture().unwrap();
                assert_eq!(cloud.len(), 1);
                cloud.points()[0].z
            })
            .collect();
        // a.ply first: 0.5 m in front of the camera is 0.5 m above the base.
        assert!((heights[0] - 0.5).abs() < 1e-6, "{heights:?}");
        assert!((heights[1] - 0.2).abs() < 1e-6, "{heights:?}");
        let error = cameras.capture().unwrap_err();
        assert!(matches!(error, CaptureError::Exhausted { .. }), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
