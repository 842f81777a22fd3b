//! Wire ⇄ planner conversions. Every error names the field at fault, as a path from the
//! request root (`cloud.xyz`, `gripper.spec.fingers[1].coupling`), so a person can fix it.

use grasp_planner::cloud::{Aabb, CloudError, PointCloud};
use grasp_planner::gripper::{
    BodySpec, FingerSpec, GripperError, GripperSpec, MeshSpec, SurfaceSpec,
};
use grasp_planner::math::{Pose, Rotation, Vector3, unit_rotation};
use nalgebra::{Point3, Translation3};

use crate::v1;

/// Bytes per packed point or normal: three little-endian `f32`.
pub const BYTES_PER_POINT: usize = 12;
/// Neighbours for normal estimation when a request does not say: enough that a
/// structured-light cloud (0.5 mm spacing, noise σ up to 0.3 mm) gives normals ISF can fit
/// within 2° (`grasp-bench isf --realistic`; 16 left a third of the fits off at σ = 0.3 mm).
/// A sparse or clean cloud may ask for fewer and save time.
pub const DEFAULT_NORMAL_NEIGHBOURS: usize = 32;

/// A request field that cannot be turned into a planner value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConversionError {
    /// A required field is unset or empty.
    #[error("{field} is required")]
    Missing {
        /// Path of the field.
        field: String,
    },
    /// A field holds a value the planner cannot take.
    #[error("{field}: {why}")]
    Invalid {
        /// Path of the field.
        field: String,
        /// What is wrong, and what would be right.
        why: String,
    },
    /// The cloud holds more points than the server accepts.
    #[error("cloud.count: {count} points exceed this server's limit of {max}")]
    TooManyPoints {
        /// Points sent.
        count: usize,
        /// The limit.
        max: usize,
    },
    /// The gripper model is invalid (the message names its field, relative to the spec).
    #[error("{field}: {source}")]
    Gripper {
        /// Path of the spec.
        field: String,
        /// The planner's reason.
        source: GripperError,
    },
}

fn invalid(field: impl Into<String>, why: impl Into<String>) -> ConversionError {
    ConversionError::Invalid {
        field: field.into(),
        why: why.into(),
    }
}

fn missing(field: impl Into<String>) -> ConversionError {
    ConversionError::Missing {
        field: field.into(),
    }
}

/// A decoded cloud with what the request says about it.
#[derive(Debug, Clone)]
pub struct DecodedCloud {
    /// Points (and normals if sent), metres.
    pub cloud: PointCloud,
    /// The frame id, echoed in replies.
    pub frame_id: String,
    /// Camera position for orienting estimated normals, metres.
    pub viewpoint_m: Point3<f32>,
    /// Neighbours for normal estimation.
    pub normal_neighbours: usize,
}

/// Decodes a packed cloud, checking its length, count, limit and values.
pub fn decode_cloud(
    msg: Option<&v1::PointCloud>,
    max_points: usize,
) -> Result<DecodedCloud, ConversionError> {
    let msg = msg.ok_or_else(|| missing("cloud"))?;
    let count = msg.count as usize;
    if msg.xyz.len() % BYTES_PER_POINT != 0 {
        return Err(invalid(
            "cloud.xyz",
            format!(
                "{} bytes is not a whole number of points (12 bytes each: x y z as little-endian float32)",
                msg.xyz.len()
            ),
        ));
    }
    if count > max_points || msg.xyz.len() / BYTES_PER_POINT > max_points {
        return Err(ConversionError::TooManyPoints {
            count: count.max(msg.xyz.len() / BYTES_PER_POINT),
            max: max_points,
        });
    }
    if msg.xyz.len() != count * BYTES_PER_POINT {
        return Err(invalid(
            "cloud.count",
            format!(
                "says {count} points but cloud.xyz holds {} ({} bytes)",
                msg.xyz.len() / BYTES_PER_POINT,
                msg.xyz.len()
            ),
        ));
    }
    if count == 0 {
        return Err(invalid("cloud", "the point cloud is empty"));
    }
    let scale = match v1::LengthUnit::try_from(msg.unit) {
        Ok(v1::LengthUnit::Unspecified | v1::LengthUnit::Metres) => 1.0,
        Ok(v1::LengthUnit::Millimetres) => 1e-3,
        Err(_) => return Err(invalid("cloud.unit", format!("unknown unit {}", msg.unit))),
    };
    let points = unpack(&msg.xyz, scale);
    let cloud = if msg.normals.is_empty() {
        PointCloud::new(points)
    } else {
        if msg.normals.len() != msg.xyz.len() {
            return Err(invalid(
                "cloud.normals",
                format!(
                    "{} bytes, but must be empty or as long as cloud.xyz ({} bytes)",
                    msg.normals.len(),
                    msg.xyz.len()
                ),
            ));
        }
        PointCloud::with_normals(
            points,
            unpack(&msg.normals, 1.0)
                .into_iter()
                .map(|p| p.coords)
                .collect(),
        )
    }
    .map_err(|e| match e {
        CloudError::BadNormal { .. } | CloudError::NormalCountMismatch { .. } => {
            invalid("cloud.normals", e.to_string())
        }
        other => invalid("cloud.xyz", other.to_string()),
    })?;
    let viewpoint = msg
        .viewpoint
        .as_ref()
        .map_or(Ok(Vector3::zeros()), |v| vec3("cloud.viewpoint", v))?
        * f64::from(scale);
    // The cloud's frame is float32: a finite double beyond its range would become infinite.
    let viewpoint_m = viewpoint.cast::<f32>();
    if !viewpoint_m.iter().all(|c| c.is_finite()) {
        return Err(invalid(
            "cloud.viewpoint",
            format!(
                "{:?} m is beyond float32's range (about 3.4e38)",
                viewpoint.as_slice()
            ),
        ));
    }
    let normal_neighbours = match msg.normal_neighbours {
        0 => DEFAULT_NORMAL_NEIGHBOURS,
        k => k as usize,
    };
    grasp_planner::cloud::check_normal_neighbours(normal_neighbours).map_err(|_| {
        invalid(
            "cloud.normal_neighbours",
            format!(
                "{normal_neighbours} is not in [3, {}]",
                grasp_planner::cloud::MAX_NORMAL_NEIGHBOURS
            ),
        )
    })?;
    Ok(DecodedCloud {
        cloud,
        frame_id: msg.frame_id.clone(),
        viewpoint_m: Point3::from(viewpoint_m),
        normal_neighbours,
    })
}

fn unpack(bytes: &[u8], scale: f32) -> Vec<Point3<f32>> {
    bytes
        .chunks_exact(BYTES_PER_POINT)
        .map(|c| {
            let f = |k: usize| {
                f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]]) * scale
            };
            Point3::new(f(0), f(1), f(2))
        })
        .collect()
}

fn pack<'a>(values: impl Iterator<Item = [f32; 3]> + 'a, len: usize) -> prost::bytes::Bytes {
    let mut out = Vec::with_capacity(len * BYTES_PER_POINT);
    for v in values {
        for c in v {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out.into()
}

/// Packs a cloud (metres) for the wire, normals included when it has them.
#[must_use]
pub fn encode_cloud(cloud: &PointCloud, frame_id: &str) -> v1::PointCloud {
    let n = cloud.len();
    v1::PointCloud {
        count: u32::try_from(n).unwrap_or(u32::MAX),
        xyz: pack(cloud.points().iter().map(|p| [p.x, p.y, p.z]), n),
        normals: cloud.normals().map_or_else(prost::bytes::Bytes::new, |ns| {
            pack(ns.iter().map(|v| [v.x, v.y, v.z]), n)
        }),
        frame_id: frame_id.to_owned(),
        unit: v1::LengthUnit::Metres.into(),
        viewpoint: None,
        normal_neighbours: 0,
    }
}

/// A wire vector, checked finite.
pub fn vec3(field: &str, v: &v1::Vec3) -> Result<Vector3, ConversionError> {
    let out = Vector3::new(v.x, v.y, v.z);
    if out.iter().all(|c| c.is_finite()) {
        Ok(out)
    } else {
        Err(invalid(field, "every component must be a finite number"))
    }
}

/// A required wire vector.
pub fn required_vec3(field: &str, v: Option<&v1::Vec3>) -> Result<Vector3, ConversionError> {
    vec3(field, v.ok_or_else(|| missing(field))?)
}

/// The wire form of a vector.
#[must_use]
pub fn to_vec3(v: &Vector3) -> v1::Vec3 {
    v1::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn arr(v: &v1::Vec3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

fn opt_arr(v: Option<&v1::Vec3>) -> [f64; 3] {
    v.map_or([0.0; 3], arr)
}

fn from_arr(v: [f64; 3]) -> v1::Vec3 {
    v1::Vec3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

/// A wire pose. An unset orientation is the identity; a set one must be a unit quaternion.
pub fn pose(field: &str, p: &v1::Pose) -> Result<Pose, ConversionError> {
    let t = p.position_m.as_ref().map_or(Ok(Vector3::zeros()), |v| {
        vec3(&format!("{field}.position_m"), v)
    })?;
    let rotation = match &p.orientation {
        None => Rotation::identity(),
        Some(q) => unit_rotation([q.x, q.y, q.z, q.w]).map_err(|length| {
            invalid(
                format!("{field}.orientation"),
                format!("must be a unit quaternion (its length is {length})"),
            )
        })?,
    };
    Ok(Pose::from_parts(Translation3::from(t), rotation))
}

/// The wire form of a pose.
#[must_use]
pub fn to_pose(p: &Pose) -> v1::Pose {
    let q = p.rotation.quaternion();
    v1::Pose {
        position_m: Some(to_vec3(&p.translation.vector)),
        orientation: Some(v1::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

/// A wire box: both corners required and finite (their order is a value rule the planner
/// checks, see `PlanRequest::validate`).
pub fn aabb(field: &str, b: &v1::Box3) -> Result<Aabb, ConversionError> {
    let min = required_vec3(&format!("{field}.min_m"), b.min_m.as_ref())?;
    let max = required_vec3(&format!("{field}.max_m"), b.max_m.as_ref())?;
    Ok(Aabb {
        min: min.into(),
        max: max.into(),
    })
}

/// The wire form of a box.
#[must_use]
pub fn to_box3(b: &Aabb) -> v1::Box3 {
    v1::Box3 {
        min_m: Some(from_arr(b.min)),
        max_m: Some(from_arr(b.max)),
    }
}

/// The wire form of a declared bin.
#[must_use]
pub fn to_bin_spec(b: &grasp_planner::BinSpec) -> v1::BinSpec {
    v1::BinSpec {
        inner_min_m: Some(from_arr(b.inner_min_m)),
        inner_max_m: Some(from_arr(b.inner_max_m)),
        wall_thickness_m: b.wall_thickness_m,
    }
}

/// Structural conversion of a wire gripper spec (under `field`); `Gripper::new` validates the
/// values. Unset vectors become zero so that validation names them ("`jaw_axis` must be a unit
/// vector").
pub fn gripper_spec(field: &str, s: &v1::GripperSpec) -> Result<GripperSpec, ConversionError> {
    let body = |path: String, b: &v1::Body| -> Result<BodySpec, ConversionError> {
        match &b.shape {
            Some(v1::body::Shape::Box(bx)) => Ok(BodySpec::Box {
                center_m: opt_arr(bx.center_m.as_ref()),
                half_extents_m: opt_arr(bx.half_extents_m.as_ref()),
            }),
            Some(v1::body::Shape::Hull(h)) => Ok(BodySpec::Hull {
                points_m: h.points_m.iter().map(arr).collect(),
            }),
            None => Err(missing(format!("{path}.shape"))),
        }
    };
    let palm = s
        .palm
        .iter()
        .enumerate()
        .map(|(i, b)| body(format!("{field}.palm[{i}]"), b))
        .collect::<Result<Vec<_>, _>>()?;
    let mut fingers = Vec::with_capacity(s.fingers.len());
    for (j, f) in s.fingers.iter().enumerate() {
        let path = format!("{field}.fingers[{j}]");
        let surface = f
            .surface
            .as_ref()
            .ok_or_else(|| missing(format!("{path}.surface")))?;
        let mesh = match &surface.mesh {
            None => None,
            Some(m) => {
                if m.triangle_indices.len() % 3 != 0 {
                    return Err(invalid(
                        format!("{path}.surface.mesh.triangle_indices"),
                        format!(
                            "{} indices is not a whole number of triangles",
                            m.triangle_indices.len()
                        ),
                    ));
                }
                Some(MeshSpec {
                    vertices_m: m.vertices_m.iter().map(arr).collect(),
                    triangles: m
                        .triangle_indices
                        .chunks_exact(3)
                        .map(|t| [t[0] as usize, t[1] as usize, t[2] as usize])
                        .collect(),
                    spacing_m: m.spacing_m,
                })
            }
        };
        fingers.push(FingerSpec {
            name: f.name.clone(),
            coupling: f.coupling,
            axis: f.axis.as_ref().map(arr),
            surface: SurfaceSpec {
                points_m: surface.points_m.iter().map(arr).collect(),
                normals: surface.normals.iter().map(arr).collect(),
                mesh,
            },
            collision: f
                .collision
                .iter()
                .enumerate()
                .map(|(i, b)| body(format!("{path}.collision[{i}]"), b))
                .collect::<Result<Vec<_>, _>>()?,
        });
    }
    Ok(GripperSpec {
        name: s.name.clone(),
        description: s.description.clone(),
        d_min_m: s.d_min_m,
        d_max_m: s.d_max_m,
        d0_m: s.d0_m,
        jaw_axis: opt_arr(s.jaw_axis.as_ref()),
        approach_axis: opt_arr(s.approach_axis.as_ref()),
        palm,
        fingers,
    })
}

/// Converts and validates a wire gripper spec.
pub fn gripper(
    field: &str,
    s: &v1::GripperSpec,
) -> Result<grasp_planner::Gripper, ConversionError> {
    grasp_planner::Gripper::new(gripper_spec(field, s)?).map_err(|source| {
        ConversionError::Gripper {
            field: field.to_owned(),
            source,
        }
    })
}

fn to_body(b: &BodySpec) -> v1::Body {
    let shape = match b {
        BodySpec::Box {
            center_m,
            half_extents_m,
        } => v1::body::Shape::Box(v1::BoxBody {
            center_m: Some(from_arr(*center_m)),
            half_extents_m: Some(from_arr(*half_extents_m)),
        }),
        BodySpec::Hull { points_m } => v1::body::Shape::Hull(v1::HullBody {
            points_m: points_m.iter().copied().map(from_arr).collect(),
        }),
    };
    v1::Body { shape: Some(shape) }
}

/// The wire form of a gripper spec (e.g. one read from a TOML file).
#[must_use]
pub fn to_gripper_spec(s: &GripperSpec) -> v1::GripperSpec {
    v1::GripperSpec {
        name: s.name.clone(),
        description: s.description.clone(),
        d_min_m: s.d_min_m,
        d_max_m: s.d_max_m,
        d0_m: s.d0_m,
        jaw_axis: Some(from_arr(s.jaw_axis)),
        approach_axis: Some(from_arr(s.approach_axis)),
        palm: s.palm.iter().map(to_body).collect(),
        fingers: s
            .fingers
            .iter()
            .map(|f| v1::Finger {
                name: f.name.clone(),
                coupling: f.coupling,
                axis: f.axis.map(from_arr),
                surface: Some(v1::Surface {
                    points_m: f.surface.points_m.iter().copied().map(from_arr).collect(),
                    normals: f.surface.normals.iter().copied().map(from_arr).collect(),
                    mesh: f.surface.mesh.as_ref().map(|m| v1::Mesh {
                        vertices_m: m.vertices_m.iter().copied().map(from_arr).collect(),
                        triangle_indices: m
                            .triangles
                            .iter()
                            .flatten()
                            .map(|&i| u32::try_from(i).unwrap_or(u32::MAX))
                            .collect(),
                        spacing_m: m.spacing_m,
                    }),
                }),
                collision: f.collision.iter().map(to_body).collect(),
            })
            .collect(),
    }
}

/// The wire summary of a validated gripper.
#[must_use]
pub fn gripper_info(g: &grasp_planner::Gripper, include_spec: bool) -> v1::GripperInfo {
    v1::GripperInfo {
        name: g.name().to_owned(),
        description: g.spec().description.clone(),
        d_min_m: g.d_min_m(),
        d_max_m: g.d_max_m(),
        d0_m: g.d0_m(),
        fingers: u32::try_from(g.fingers().len()).unwrap_or(u32::MAX),
        surface_points: u32::try_from(g.surface().len()).unwrap_or(u32::MAX),
        spec: include_spec.then(|| to_gripper_spec(g.spec())),
        // The server fills these from its models.
        has_model: false,
        model_trained_on: String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud_msg(points: &[[f32; 3]]) -> v1::PointCloud {
        v1::PointCloud {
            count: points.len() as u32,
            xyz: pack(points.iter().copied(), points.len()),
            ..Default::default()
        }
    }

    fn check_cloud_error(msg: &v1::PointCloud, max_points: usize, field: &str) {
        let err = decode_cloud(Some(msg), max_points).unwrap_err();
        assert!(
            err.to_string().starts_with(field),
            "expected an error naming {field}, got: {err}"
        );
    }

    #[test]
    fn cloud_round_trips_with_normals_and_millimetres() {
        let cloud = grasp_planner::synthetic::sphere(0.02, 0.004);
        let decoded = decode_cloud(Some(&encode_cloud(&cloud, "bin")), 1_000_000).unwrap();
        assert_eq!(decoded.cloud, cloud);
        assert_eq!(decoded.frame_id, "bin");
        let mut mm = cloud_msg(&[[1000.0, 2000.0, -500.0]]);
        mm.unit = v1::LengthUnit::Millimetres.into();
        let p = decode_cloud(Some(&mm), 10).unwrap().cloud.points()[0];
        assert!((p - Point3::new(1.0, 2.0, -0.5)).norm() < 1e-6);
    }

    #[test]
    fn bad_clouds_name_the_field() {
        let good = cloud_msg(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
        check_cloud_error(&cloud_msg(&[]), 10, "cloud");
        check_cloud_error(&cloud_msg(&[[0.0, f32::NAN, 0.0]]), 10, "cloud.xyz");
        let mut ragged = good.clone();
        ragged.xyz.truncate(ragged.xyz.len() - 1);
        check_cloud_error(&ragged, 10, "cloud.xyz");
        let mut miscounted = good.clone();
        miscounted.count = 3;
        check_cloud_error(&miscounted, 10, "cloud.count");
        check_cloud_error(&good, 1, "cloud.count");
        let mut short_normals = good.clone();
        short_normals.normals = vec![0; 12].into();
        check_cloud_error(&short_normals, 10, "cloud.normals");
        let mut bad_normals = good;
        bad_normals.normals = pack([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]].into_iter(), 2);
        check_cloud_error(&bad_normals, 10, "cloud.normals");
        assert_eq!(decode_cloud(None, 10).unwrap_err(), missing("cloud"));
    }

    #[test]
    fn gripper_specs_round_trip_and_validation_names_the_field() {
        for name in grasp_planner::catalogue::BUILTIN_NAMES {
            let g = grasp_planner::catalogue::builtin(name).unwrap();
            let wire = to_gripper_spec(g.spec());
            assert_eq!(&gripper_spec("gripper.spec", &wire).unwrap(), g.spec());
        }
        let mut wire =
            to_gripper_spec(grasp_planner::catalogue::builtin("default").unwrap().spec());
        wire.d_min_m = 0.05;
        let err = gripper("gripper.spec", &wire).unwrap_err();
        assert!(
            err.to_string()
                .contains("gripper.spec: width limits contradict"),
            "{err}"
        );
        wire.fingers[0].surface = None;
        assert_eq!(
            gripper_spec("gripper.spec", &wire).unwrap_err(),
            missing("gripper.spec.fingers[0].surface")
        );
    }

    #[test]
    fn poses_and_boxes_are_checked() {
        let p = Pose::from_parts(
            Translation3::new(0.1, 0.2, 0.3),
            Rotation::from_euler_angles(0.1, 0.2, 0.3),
        );
        assert!(
            (pose("x", &to_pose(&p)).unwrap().to_homogeneous() - p.to_homogeneous()).norm() < 1e-12
        );
        let bad = v1::Pose {
            position_m: None,
            orientation: Some(v1::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 2.0,
            }),
        };
        assert!(
            pose("robot.scene_from_base", &bad)
                .unwrap_err()
                .to_string()
                .starts_with("robot.scene_from_base.orientation")
        );
        assert_eq!(
            aabb("region", &v1::Box3::default()).unwrap_err(),
            missing("region.min_m")
        );
    }
}
