//! Files: binary PLY clouds, 16-bit depth and 8-bit jet PNGs, `scene.json`, and the grasp
//! JSON the lift test reads.

use std::io::Write;
use std::path::{Path, PathBuf};

use grasp_planner::math::Pose;
use grasp_planner::render::{self, DepthImage};
use serde::{Deserialize, Serialize};

use crate::scene::pose_from_parts;
use crate::{Scene, SimScene};

/// Why a file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    File {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A PNG could not be encoded.
    #[error("{path}: cannot encode PNG: {why}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        why: String,
    },
    /// A JSON file does not parse or does not match its schema.
    #[error("{path}: {why}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message (with line and column).
        why: String,
    },
    /// The scene directory has no `scene.json`.
    #[error(
        "{dir} is not a scene directory: it has no scene.json (make one with `grasp-sim scene --out {dir}`)"
    )]
    NotASceneDir {
        /// The directory.
        dir: PathBuf,
    },
    /// A grasp field is out of range.
    #[error("{path}: {field}: {why}")]
    BadGrasp {
        /// The file.
        path: PathBuf,
        /// The field.
        field: &'static str,
        /// What is wrong.
        why: String,
    },
}

fn file_err(path: &Path) -> impl FnOnce(std::io::Error) -> IoError + '_ {
    move |source| IoError::File {
        path: path.to_owned(),
        source,
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    std::fs::write(path, bytes).map_err(file_err(path))
}

fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), IoError> {
    let png_err = |e: png::EncodingError| IoError::Png {
        path: path.to_owned(),
        why: e.to_string(),
    };
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(color);
        encoder.set_depth(depth);
        let mut writer = encoder.write_header().map_err(png_err)?;
        writer.write_image_data(data).map_err(png_err)?;
    }
    write_file(path, &bytes)
}

/// Writes `depth.png` (16-bit grey, closer = whiter, big-endian samples as PNG requires) and
/// `depth_jet.png` (8-bit RGB) of `image`, over `[near_m, far_m]`.
pub fn write_depth_pngs(
    dir: &Path,
    image: &DepthImage,
    near_m: f32,
    far_m: f32,
) -> Result<(), IoError> {
    let gray: Vec<u8> = render::to_gray16(image, near_m, far_m)
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    write_png(
        &dir.join("depth.png"),
        image.width_px,
        image.height_px,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &gray,
    )?;
    let jet = render::to_jet_rgb(image, near_m, far_m);
    write_png(
        &dir.join("depth_jet.png"),
        image.width_px,
        image.height_px,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &jet,
    )
}

/// Writes a generated scene to `dir`: `cloud.ply`, `cloud_cam0.ply`, `cloud_cam1.ply`,
/// `depth.png`, `depth_jet.png` (the merged cloud seen from the first camera) and `scene.json`.
pub fn write_scene_dir(dir: &Path, sim: &SimScene) -> Result<(), IoError> {
    std::fs::create_dir_all(dir).map_err(file_err(dir))?;
    write_file(&dir.join("cloud.ply"), &sim.cloud.ply_bytes())?;
    for (k, s) in sim.scans.iter().enumerate() {
        write_file(&dir.join(format!("cloud_cam{k}.ply")), &s.cloud.ply_bytes())?;
    }
    if let Some(camera) = sim.scene.cameras.first() {
        let image = render::render_depth(sim.cloud.points(), &camera.intrinsics, &camera.pose(), 1);
        let (near, far) = render::depth_range_m(&image).unwrap_or((0.0, 1.0));
        write_depth_pngs(dir, &image, near, far)?;
    }
    let json = serde_json::to_string_pretty(&sim.scene).map_err(|e| IoError::Json {
        path: dir.join("scene.json"),
        why: e.to_string(),
    })?;
    write_file(&dir.join("scene.json"), json.as_bytes())
}

/// Reads `scene.json` from a scene directory.
pub fn read_scene_dir(dir: &Path) -> Result<Scene, IoError> {
    let path = dir.join("scene.json");
    if !path.is_file() {
        return Err(IoError::NotASceneDir {
            dir: dir.to_owned(),
        });
    }
    let text = std::fs::read_to_string(&path).map_err(file_err(&path))?;
    serde_json::from_str(&text).map_err(|e| IoError::Json {
        path,
        why: e.to_string(),
    })
}

/// A grasp as the lift test, the planner and the server exchange it: the tool pose in the
/// scene (robot base) frame and the jaw width.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspFile {
    /// `"default"` (a built-in gripper name) or a path to a TOML gripper file.
    pub gripper: String,
    /// `base_from_tool` translation, metres.
    pub position_m: [f64; 3],
    /// `base_from_tool` rotation `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
    /// Jaw width, metres.
    pub width_m: f64,
}

impl GraspFile {
    /// Parses and checks a grasp JSON text (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, IoError> {
        let grasp: Self = serde_json::from_str(text).map_err(|e| IoError::Json {
            path: path.to_owned(),
            why: e.to_string(),
        })?;
        let bad = |field, why: &str| {
            Err(IoError::BadGrasp {
                path: path.to_owned(),
                field,
                why: why.to_owned(),
            })
        };
        if grasp.position_m.iter().any(|c| !c.is_finite()) {
            return bad("position_m", "must be three finite numbers");
        }
        let norm = grasp
            .rotation_xyzw
            .iter()
            .map(|c| c * c)
            .sum::<f64>()
            .sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
            return bad(
                "rotation_xyzw",
                &format!("must be a unit quaternion [x, y, z, w] (its norm is {norm})"),
            );
        }
        if !(grasp.width_m.is_finite() && grasp.width_m >= 0.0) {
            return bad("width_m", "must be a non-negative number of metres");
        }
        Ok(grasp)
    }

    /// Reads a grasp JSON file.
    pub fn read(path: &Path) -> Result<Self, IoError> {
        let text = std::fs::read_to_string(path).map_err(file_err(path))?;
        Self::parse(&text, path)
    }

    /// `base_from_tool`.
    #[must_use]
    pub fn pose(&self) -> Pose {
        pose_from_parts(self.position_m, self.rotation_xyzw)
    }
}

/// Writes progress lines to stderr (the CLI's progress sink).
pub fn stderr_progress(msg: &str) {
    let mut err = std::io::stderr().lock();
    // Progress is best effort: a closed stderr must not stop the work.
    let _ = writeln!(err, "{msg}");
}

#[cfg(test)]
mod tests {
    use super::*;
    use grasp_planner::PointCloud;

    #[test]
    fn ply_has_a_header_and_24_bytes_per_point() {
        let cloud = PointCloud::with_normals(
            vec![nalgebra::Point3::new(1.0, 2.0, 3.0)],
            vec![nalgebra::Vector3::new(0.0, 0.0, 1.0)],
        )
        .unwrap();
        let bytes = cloud.ply_bytes();
        let text = String::from_utf8_lossy(&bytes);
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(
            text.contains("format binary_little_endian 1.0") && text.contains("element vertex 1")
        );
        assert_eq!(bytes.len() - end, 24);
        assert_eq!(&bytes[end..end + 4], &1.0f32.to_le_bytes());
        assert_eq!(&bytes[end + 20..end + 24], &1.0f32.to_le_bytes());
    }

    #[test]
    fn bad_grasp_json_names_the_problem() {
        let path = Path::new("grasp.json");
        let check = |text: &str, expected: &str| {
            let err = GraspFile::parse(text, path).unwrap_err().to_string();
            assert!(
                err.contains(expected),
                "{text}: {err:?} should contain {expected:?}"
            );
        };
        check("{", "EOF while parsing");
        check(
            r#"{"gripper":"default","position_m":[0,0],"rotation_xyzw":[0,0,0,1],"width_m":0.02}"#,
            "invalid length 2",
        );
        check(
            r#"{"gripper":"default","position_m":[0,0,0],"rotation_xyzw":[0,0,0,2],"width_m":0.02}"#,
            "rotation_xyzw: must be a unit quaternion",
        );
        check(
            r#"{"gripper":"default","position_m":[0,0,0],"rotation_xyzw":[0,0,0,1],"width_m":-1}"#,
            "width_m: must be a non-negative",
        );
        check(
            r#"{"gripper":"default","position_m":[0,0,0],"rotation_xyzw":[0,0,0,1]}"#,
            "missing field `width_m`",
        );
        check(
            r#"{"gripper":"default","position_m":[0,0,0],"rotation_xyzw":[0,0,0,1],"width_m":0.02,"force":3}"#,
            "unknown field `force`",
        );
        let ok = GraspFile::parse(r#"{"gripper":"default","position_m":[0.5,0,0.1],"rotation_xyzw":[1,0,0,0],"width_m":0.02}"#, path).unwrap();
        assert!((ok.pose().translation.vector.x - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_missing_scene_dir_says_how_to_make_one() {
        let err = read_scene_dir(Path::new("/nonexistent/scene"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("has no scene.json") && err.contains("grasp-sim scene --out"),
            "{err}"
        );
    }
}
