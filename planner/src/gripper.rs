//! The gripper model: data, not code.
//!
//! A gripper is a palm and two or more fingers. Each finger carries a *contact surface*
//! (points with outward unit normals, in the tool frame, given directly or sampled from a
//! triangle mesh), collision bodies, and its coupling to the single jaw joint.
//!
//! **Tool frame.** The origin is the tool centre point (TCP): midway between the fingers'
//! contact surfaces with the jaw at the reference width `d0_m`. `+z` is the approach axis
//! (the direction the tool moves to reach the part, from the palm toward the fingertips);
//! `+x` is the jaw opening axis; `y = z × x`. Contact surfaces and collision bodies are given
//! with the jaw at `d0_m`.
//!
//! **Jaw.** The width is `d = d0 + δd`, limited to `[d_min_m, d_max_m]`. Finger `j` moves by
//! `coupling_j · δd` along its axis (the jaw axis unless it names its own): a parallel jaw has
//! couplings `−½` and `+½`, so the fingers move apart by `δd` in all.
//!
//! The serialised form is [`GripperSpec`] (TOML); [`Gripper`] is the validated form every
//! algorithm takes, so an invalid gripper never reaches one.

use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::kdtree::PointIndex;
use crate::math::{Point3, Real, Rotation, UNIT_LENGTH_TOLERANCE, Vector3, unit_vector};

/// Deepest pyramid a gripper precomputes (ISF's `L` may not exceed it).
pub const MAX_PYRAMID_LEVELS: usize = 8;
/// Most contact-surface points a gripper may carry in all (bounds every ISF run's cost). It
/// is checked on the spec, from the counts a mesh's spacing implies, before anything is
/// sampled.
pub const MAX_SURFACE_POINTS: usize = 20_000;
/// Most fingers a gripper may have.
pub const MAX_FINGERS: usize = 16;
/// Most collision bodies (palm and fingers together).
pub const MAX_BODIES: usize = 64;
/// Most points of one hull body (its convex hull is computed at validation).
pub const MAX_HULL_POINTS: usize = 1024;
/// Most triangles of one finger's surface mesh.
pub const MAX_MESH_TRIANGLES: usize = 20_000;

/// Why a gripper spec was rejected. Every variant names the field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GripperError {
    /// The TOML text does not parse or does not match the schema.
    #[error("gripper file does not parse: {0}")]
    Parse(String),
    /// A field is empty that must not be.
    #[error("{field} must not be empty")]
    Empty {
        /// Path of the field.
        field: String,
    },
    /// A number is NaN or infinite.
    #[error("{field} is not a finite number")]
    NonFinite {
        /// Path of the field.
        field: String,
    },
    /// The width limits contradict each other or the reference width.
    #[error(
        "width limits contradict: need 0 <= d_min_m ({d_min_m}) <= d0_m ({d0_m}) <= d_max_m ({d_max_m})"
    )]
    WidthLimits {
        /// Smallest width, metres.
        d_min_m: Real,
        /// Reference width, metres.
        d0_m: Real,
        /// Largest width, metres.
        d_max_m: Real,
    },
    /// An axis or normal is not of unit length.
    #[error("{field} must be a unit vector (its length is {length})")]
    NotUnit {
        /// Path of the field.
        field: String,
        /// Its length.
        length: Real,
    },
    /// The approach and jaw axes are not perpendicular.
    #[error("approach_axis and jaw_axis must be perpendicular (their dot product is {dot})")]
    AxesNotPerpendicular {
        /// `approach · jaw`.
        dot: Real,
    },
    /// A finger's coupling is zero: it would not move with the jaw.
    #[error("fingers[{finger}].coupling must be non-zero (got {value})")]
    ZeroCoupling {
        /// Finger index.
        finger: usize,
        /// The coupling given.
        value: Real,
    },
    /// No pair of fingers closes toward each other.
    #[error(
        "the fingers must include at least one with negative and one with positive coupling, so that the jaw closes on something"
    )]
    NoOpposingFingers,
    /// Points and normals disagree in count.
    #[error("fingers[{finger}].surface has {points} points but {normals} normals")]
    NormalCount {
        /// Finger index.
        finger: usize,
        /// Number of points.
        points: usize,
        /// Number of normals.
        normals: usize,
    },
    /// A contact normal points into its own finger (away from the jaw centre).
    #[error(
        "fingers[{finger}].surface normal {index} points into the finger: contact normals must face the closing direction"
    )]
    NormalIntoFinger {
        /// Finger index.
        finger: usize,
        /// Normal index.
        index: usize,
    },
    /// Both explicit points and a mesh were given, or neither.
    #[error(
        "fingers[{finger}].surface must give either points_m/normals or mesh, not both or neither"
    )]
    SurfaceSource {
        /// Finger index.
        finger: usize,
    },
    /// A mesh is malformed.
    #[error("fingers[{finger}].surface.mesh: {why}")]
    BadMesh {
        /// Finger index.
        finger: usize,
        /// What is wrong.
        why: String,
    },
    /// A collision body is degenerate.
    #[error("{field}: {why}")]
    BadBody {
        /// Path of the field.
        field: String,
        /// What is wrong.
        why: String,
    },
    /// A list in the spec is longer than its limit.
    #[error("{field} has {count} entries; at most {max} are allowed")]
    TooLarge {
        /// The list.
        field: String,
        /// Its length.
        count: usize,
        /// The limit.
        max: usize,
    },
    /// The surfaces hold more points than an ISF run may carry.
    #[error("the contact surfaces hold {points} points; at most {max} are allowed")]
    TooManyPoints {
        /// Points in all.
        points: usize,
        /// The limit.
        max: usize,
    },
}

/// A gripper as written in a TOML file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperSpec {
    /// Catalogue name.
    pub name: String,
    /// Free text for people.
    #[serde(default)]
    pub description: String,
    /// Smallest jaw width, metres.
    pub d_min_m: Real,
    /// Largest jaw width, metres.
    pub d_max_m: Real,
    /// Reference width at which the surfaces and bodies are given, metres.
    pub d0_m: Real,
    /// Jaw opening axis, tool frame (unit; conventionally `[1, 0, 0]`).
    pub jaw_axis: [Real; 3],
    /// Approach axis, tool frame (unit; conventionally `[0, 0, 1]`).
    pub approach_axis: [Real; 3],
    /// Collision bodies of the palm (they do not move with the jaw).
    #[serde(default)]
    pub palm: Vec<BodySpec>,
    /// The fingers.
    pub fingers: Vec<FingerSpec>,
}

/// One finger.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FingerSpec {
    /// Name for messages.
    pub name: String,
    /// Displacement of this finger per metre of jaw-width change, along `axis`.
    pub coupling: Real,
    /// The finger's own motion axis, tool frame; the jaw axis when absent.
    #[serde(default)]
    pub axis: Option<[Real; 3]>,
    /// The contact surface.
    pub surface: SurfaceSpec,
    /// Collision bodies that move with the finger.
    #[serde(default)]
    pub collision: Vec<BodySpec>,
}

/// A contact surface: explicit points and outward normals, or a mesh to sample.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfaceSpec {
    /// Points, tool frame, metres.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub points_m: Vec<[Real; 3]>,
    /// Outward unit normals, one per point.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub normals: Vec<[Real; 3]>,
    /// A triangle mesh whose faces are sampled instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<MeshSpec>,
}

/// A triangle mesh of a contact surface. Triangles wind counter-clockwise seen from outside
/// the finger, so `(b − a) × (c − a)` is the outward normal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshSpec {
    /// Vertices, tool frame, metres.
    pub vertices_m: Vec<[Real; 3]>,
    /// Vertex indices, three per triangle.
    pub triangles: Vec<[usize; 3]>,
    /// Target spacing of the sampled points, metres.
    pub spacing_m: Real,
}

/// A collision body, tool frame, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum BodySpec {
    /// An axis-aligned box (in the tool frame).
    Box {
        /// Centre.
        center_m: [Real; 3],
        /// Half the edge lengths.
        half_extents_m: [Real; 3],
    },
    /// The convex hull of points.
    Hull {
        /// The points (at least four, not coplanar).
        points_m: Vec<[Real; 3]>,
    },
}

/// A validated collision body, tool frame at the reference width.
#[derive(Debug, Clone, PartialEq)]
pub enum Body {
    /// Axis-aligned box.
    Box {
        /// Centre.
        center: Point3,
        /// Half extents.
        half_extents: Vector3,
    },
    /// Convex hull of points.
    Hull {
        /// The points.
        points: Vec<Point3>,
    },
}

/// One point of a contact surface, flattened over all fingers for the solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Position at the reference width, tool frame.
    pub p: Point3,
    /// Outward unit normal, tool frame.
    pub n: Vector3,
    /// Index of its finger.
    pub finger: usize,
    /// Motion per metre of jaw-width change (`coupling · axis`), tool frame.
    pub motion: Vector3,
}

/// A validated finger.
#[derive(Debug, Clone, PartialEq)]
pub struct Finger {
    /// Name.
    pub name: String,
    /// Motion per metre of jaw-width change (`coupling · axis`), tool frame.
    pub motion: Vector3,
    /// Collision bodies at the reference width.
    pub bodies: Vec<Body>,
    /// Number of contact-surface points.
    pub surface_points: usize,
}

/// A validated gripper: the only form the algorithms accept.
#[derive(Debug, Clone, PartialEq)]
pub struct Gripper {
    spec: GripperSpec,
    d_min: Real,
    d_max: Real,
    d0: Real,
    approach: Vector3,
    jaw: Vector3,
    fingers: Vec<Finger>,
    palm: Vec<Body>,
    surface: Vec<SurfacePoint>,
    /// `pyramid[l]`: indices into `surface` of the level-`l` sample (level 0 = all).
    pyramid: Vec<Vec<u32>>,
    /// See [`Gripper::approach_symmetries`].
    symmetries: Vec<Rotation>,
}

impl Gripper {
    /// Parses and validates a TOML gripper file.
    pub fn from_toml(text: &str) -> Result<Self, GripperError> {
        let spec: GripperSpec =
            toml::from_str(text).map_err(|e| GripperError::Parse(e.to_string()))?;
        Self::new(spec)
    }

    /// Validates a spec.
    #[expect(
        clippy::too_many_lines,
        reason = "one check per spec field, in the order of the fields"
    )]
    pub fn new(spec: GripperSpec) -> Result<Self, GripperError> {
        if spec.name.trim().is_empty() {
            return Err(GripperError::Empty {
                field: "name".into(),
            });
        }
        for (field, v) in [
            ("d_min_m", spec.d_min_m),
            ("d_max_m", spec.d_max_m),
            ("d0_m", spec.d0_m),
        ] {
            finite(field, v)?;
        }
        if !(0.0 <= spec.d_min_m && spec.d_min_m <= spec.d0_m && spec.d0_m <= spec.d_max_m) {
            return Err(GripperError::WidthLimits {
                d_min_m: spec.d_min_m,
                d0_m: spec.d0_m,
                d_max_m: spec.d_max_m,
            });
        }
        check_sizes(&spec)?;
        let jaw = unit("jaw_axis", spec.jaw_axis)?;
        let approach = unit("approach_axis", spec.approach_axis)?;
        let dot = jaw.dot(&approach);
        if dot.abs() > UNIT_LENGTH_TOLERANCE {
            return Err(GripperError::AxesNotPerpendicular { dot });
        }
        if spec.fingers.len() < 2 {
            return Err(GripperError::Empty {
                field: "fingers (at least two)".into(),
            });
        }
        let palm = spec
            .palm
            .iter()
            .enumerate()
            .map(|(i, b)| body(&format!("palm[{i}]"), b))
            .collect::<Result<Vec<_>, _>>()?;
        let mut fingers = Vec::new();
        let mut surface = Vec::new();
        for (j, f) in spec.fingers.iter().enumerate() {
            finite(&format!("fingers[{j}].coupling"), f.coupling)?;
            if f.coupling == 0.0 {
                return Err(GripperError::ZeroCoupling {
                    finger: j,
                    value: f.coupling,
                });
            }
            let axis = match f.axis {
                Some(a) => unit(&format!("fingers[{j}].axis"), a)?,
                None => jaw,
            };
            let motion = axis * f.coupling;
            let (points, normals) = without_repeats(finger_surface(j, &f.surface)?);
            // Opening moves the finger along sign(coupling)·axis, so its contact normals must
            // face the other way: toward the part between the fingers.
            let opening = axis * f.coupling.signum();
            if let Some(index) = normals.iter().position(|n| n.dot(&opening) >= 0.0) {
                return Err(GripperError::NormalIntoFinger { finger: j, index });
            }
            let bodies = f
                .collision
                .iter()
                .enumerate()
                .map(|(i, b)| body(&format!("fingers[{j}].collision[{i}]"), b))
                .collect::<Result<Vec<_>, _>>()?;
            fingers.push(Finger {
                name: f.name.clone(),
                motion,
                bodies,
                surface_points: points.len(),
            });
            surface.extend(points.into_iter().zip(normals).map(|(p, n)| SurfacePoint {
                p,
                n,
                finger: j,
                motion,
            }));
        }
        if !(fingers.iter().any(|f| f.motion.dot(&jaw) < 0.0)
            && fingers.iter().any(|f| f.motion.dot(&jaw) > 0.0))
        {
            return Err(GripperError::NoOpposingFingers);
        }
        if surface.len() > MAX_SURFACE_POINTS {
            return Err(GripperError::TooManyPoints {
                points: surface.len(),
                max: MAX_SURFACE_POINTS,
            });
        }
        let pyramid = build_pyramid(&surface, fingers.len());
        let symmetries = approach_symmetries(&approach, &surface, fingers.len());
        Ok(Self {
            d_min: spec.d_min_m,
            d_max: spec.d_max_m,
            d0: spec.d0_m,
            approach,
            jaw,
            fingers,
            palm,
            surface,
            pyramid,
            symmetries,
            spec,
        })
    }

    /// The spec it was validated from (for echoing and serialising).
    #[must_use]
    pub fn spec(&self) -> &GripperSpec {
        &self.spec
    }
    /// Catalogue name.
    #[must_use]
    pub fn name(&self) -> &str {
        &self.spec.name
    }
    /// Smallest jaw width, metres.
    #[must_use]
    pub fn d_min_m(&self) -> Real {
        self.d_min
    }
    /// Largest jaw width, metres.
    #[must_use]
    pub fn d_max_m(&self) -> Real {
        self.d_max
    }
    /// Reference width, metres.
    #[must_use]
    pub fn d0_m(&self) -> Real {
        self.d0
    }
    /// Approach axis, tool frame (unit).
    #[must_use]
    pub fn approach_axis(&self) -> Vector3 {
        self.approach
    }
    /// The turns about the approach axis (tool frame, through the TCP) that map the contact
    /// surfaces and their jaw motions onto themselves, the identity first: a parallel jaw's
    /// half-turn, a three-finger gripper's third of a turn. Two grasps that differ by one
    /// of these touch the part alike. (Collision bodies are not compared: an asymmetric palm
    /// changes what a grasp may hit, not where it holds the part.)
    #[must_use]
    pub fn approach_symmetries(&self) -> &[Rotation] {
        &self.symmetries
    }
    /// How little the fingertips' own shape fixes the TCP's depth along the approach, from
    /// 1 (flat pads: every contact normal across the approach, so a fit may slide along it)
    /// to 0 (grooves, V-grooves: the mean squared approach component of the contact normals
    /// reaches [`Gripper::DEPTH_HOLDING_NORMALS`]).
    #[must_use]
    pub fn depth_freedom(&self) -> Real {
        let n = self.surface.len().max(1) as Real;
        let along: Real = self
            .surface
            .iter()
            .map(|s| s.n.dot(&self.approach).powi(2))
            .sum::<Real>()
            / n;
        1.0 - (along / Self::DEPTH_HOLDING_NORMALS).min(1.0)
    }

    /// The mean squared approach component of the contact normals at which the fingertips
    /// hold the depth by themselves (the default groove's is 0.22, a 90° V's 0.5).
    pub const DEPTH_HOLDING_NORMALS: Real = 0.2;

    /// Jaw opening axis, tool frame (unit).
    #[must_use]
    pub fn jaw_axis(&self) -> Vector3 {
        self.jaw
    }
    /// The fingers.
    #[must_use]
    pub fn fingers(&self) -> &[Finger] {
        &self.fingers
    }
    /// Palm collision bodies, tool frame.
    #[must_use]
    pub fn palm(&self) -> &[Body] {
        &self.palm
    }
    /// All contact-surface points, flattened.
    #[must_use]
    pub fn surface(&self) -> &[SurfacePoint] {
        &self.surface
    }
    /// Indices into [`Self::surface`] of the pyramid level `level` (0 = every point; level `l`
    /// keeps about `1 / 2^l` of each finger's points).
    #[must_use]
    pub fn pyramid_level(&self, level: usize) -> &[u32] {
        &self.pyramid[level.min(MAX_PYRAMID_LEVELS - 1)]
    }

    /// The contact surface at width `width_m` as a cloud in the tool frame (for display).
    #[must_use]
    pub fn surface_cloud(&self, width_m: Real) -> PointCloud {
        let delta = width_m - self.d0;
        let points = self
            .surface
            .iter()
            .map(|s| (s.p + s.motion * delta).cast::<f32>())
            .collect();
        let normals = self.surface.iter().map(|s| s.n.cast::<f32>()).collect();
        PointCloud::with_normals(points, normals).unwrap_or_default()
    }

    /// Serialises the spec back to TOML.
    pub fn to_toml(&self) -> Result<String, GripperError> {
        toml::to_string(&self.spec).map_err(|e| GripperError::Parse(e.to_string()))
    }
}

fn finite(field: &str, v: Real) -> Result<(), GripperError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(GripperError::NonFinite {
            field: field.to_owned(),
        })
    }
}

fn vec3(field: &str, v: [Real; 3]) -> Result<Vector3, GripperError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(Vector3::from(v))
    } else {
        Err(GripperError::NonFinite {
            field: field.to_owned(),
        })
    }
}

fn unit(field: &str, v: [Real; 3]) -> Result<Vector3, GripperError> {
    let v = vec3(field, v)?;
    unit_vector(&v)
        .map(nalgebra::Unit::into_inner)
        .map_err(|length| GripperError::NotUnit {
            field: field.to_owned(),
            length,
        })
}

fn body(field: &str, spec: &BodySpec) -> Result<Body, GripperError> {
    match spec {
        BodySpec::Box {
            center_m,
            half_extents_m,
        } => {
            let center = Point3::from(vec3(&format!("{field}.center_m"), *center_m)?);
            let half_extents = vec3(&format!("{field}.half_extents_m"), *half_extents_m)?;
            if half_extents.iter().any(|&h| h <= 0.0) {
                return Err(GripperError::BadBody {
                    field: field.to_owned(),
                    why: "half_extents_m must all be positive".into(),
                });
            }
            Ok(Body::Box {
                center,
                half_extents,
            })
        }
        BodySpec::Hull { points_m } => {
            let points = points_m
                .iter()
                .enumerate()
                .map(|(i, p)| vec3(&format!("{field}.points_m[{i}]"), *p).map(Point3::from))
                .collect::<Result<Vec<_>, _>>()?;
            if !spans_volume(&points) {
                return Err(GripperError::BadBody {
                    field: field.to_owned(),
                    why: "a hull needs at least four points that are not coplanar".into(),
                });
            }
            Ok(Body::Hull { points })
        }
    }
}

/// Whether some four of the points enclose a positive volume.
fn spans_volume(points: &[Point3]) -> bool {
    let Some(a) = points.first() else {
        return false;
    };
    let Some(b) = points
        .iter()
        .max_by(|p, q| (*p - a).norm_squared().total_cmp(&(*q - a).norm_squared()))
    else {
        return false;
    };
    let ab = b - a;
    let Some(c) = points.iter().max_by(|p, q| {
        ab.cross(&(*p - a))
            .norm()
            .total_cmp(&ab.cross(&(*q - a)).norm())
    }) else {
        return false;
    };
    let normal = ab.cross(&(c - a));
    let scale = ab.norm().powi(3).max(Real::MIN_POSITIVE);
    points
        .iter()
        .any(|p| (normal.dot(&(p - a))).abs() / scale > 1e-9)
}

fn finger_surface(j: usize, s: &SurfaceSpec) -> Result<(Vec<Point3>, Vec<Vector3>), GripperError> {
    let explicit = !s.points_m.is_empty() || !s.normals.is_empty();
    match (&s.mesh, explicit) {
        (Some(mesh), false) => sample_mesh(j, mesh),
        (None, true) => {
            if s.points_m.len() != s.normals.len() {
                return Err(GripperError::NormalCount {
                    finger: j,
                    points: s.points_m.len(),
                    normals: s.normals.len(),
                });
            }
            let points = s
                .points_m
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    vec3(&format!("fingers[{j}].surface.points_m[{i}]"), *p).map(Point3::from)
                })
                .collect::<Result<Vec<_>, _>>()?;
            let normals = s
                .normals
                .iter()
                .enumerate()
                .map(|(i, n)| unit(&format!("fingers[{j}].surface.normals[{i}]"), *n))
                .collect::<Result<Vec<_>, _>>()?;
            Ok((points, normals))
        }
        (None, false) => Err(GripperError::Empty {
            field: format!("fingers[{j}].surface"),
        }),
        (Some(_), true) => Err(GripperError::SurfaceSource { finger: j }),
    }
}

/// Points the barycentric grid of a triangle with longest edge `longest_m` holds at
/// `spacing_m`, in floating point (no overflow whatever the spacing).
fn triangle_cells(longest_m: Real, spacing_m: Real) -> Real {
    let steps = (longest_m / spacing_m).ceil().max(1.0);
    steps * (steps + 1.0) / 2.0
}

fn saturating_count(n: Real) -> usize {
    if n >= usize::MAX as Real {
        usize::MAX
    } else {
        n as usize
    }
}

/// The size limits, checked on the spec before anything is allocated from it: fingers,
/// bodies, hull points, mesh triangles, and the contact points the surfaces will hold (a
/// mesh's from its spacing). Malformed values pass here and are named by the checks that
/// follow.
fn check_sizes(spec: &GripperSpec) -> Result<(), GripperError> {
    let too_many =
        |field: String, count: usize, max: usize| GripperError::TooLarge { field, count, max };
    if spec.fingers.len() > MAX_FINGERS {
        return Err(too_many("fingers".into(), spec.fingers.len(), MAX_FINGERS));
    }
    let bodies = spec.palm.len()
        + spec
            .fingers
            .iter()
            .map(|f| f.collision.len())
            .sum::<usize>();
    if bodies > MAX_BODIES {
        return Err(too_many(
            "palm and fingers[].collision".into(),
            bodies,
            MAX_BODIES,
        ));
    }
    let hulls = spec
        .palm
        .iter()
        .enumerate()
        .map(|(i, b)| (format!("palm[{i}]"), b))
        .chain(spec.fingers.iter().enumerate().flat_map(|(j, f)| {
            f.collision
                .iter()
                .enumerate()
                .map(move |(i, b)| (format!("fingers[{j}].collision[{i}]"), b))
        }));
    for (field, b) in hulls {
        if let BodySpec::Hull { points_m } = b
            && points_m.len() > MAX_HULL_POINTS
        {
            return Err(too_many(
                format!("{field}.points_m"),
                points_m.len(),
                MAX_HULL_POINTS,
            ));
        }
    }
    let mut total = 0.0;
    for (j, f) in spec.fingers.iter().enumerate() {
        total += f.surface.points_m.len() as Real;
        let Some(mesh) = &f.surface.mesh else {
            continue;
        };
        if mesh.triangles.len() > MAX_MESH_TRIANGLES {
            return Err(too_many(
                format!("fingers[{j}].surface.mesh.triangles"),
                mesh.triangles.len(),
                MAX_MESH_TRIANGLES,
            ));
        }
        if !(mesh.spacing_m.is_finite() && mesh.spacing_m > 0.0) {
            continue;
        }
        for tri in &mesh.triangles {
            let corner = |k: usize| mesh.vertices_m.get(tri[k]).map(|v| Vector3::from(*v));
            let (Some(a), Some(b), Some(c)) = (corner(0), corner(1), corner(2)) else {
                continue;
            };
            let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
            if longest.is_finite() {
                total += triangle_cells(longest, mesh.spacing_m);
            }
        }
    }
    if total > MAX_SURFACE_POINTS as Real {
        return Err(GripperError::TooManyPoints {
            points: saturating_count(total),
            max: MAX_SURFACE_POINTS,
        });
    }
    Ok(())
}

/// Samples each triangle on a barycentric grid fine enough for `spacing_m`.
fn sample_mesh(j: usize, mesh: &MeshSpec) -> Result<(Vec<Point3>, Vec<Vector3>), GripperError> {
    let bad = |why: String| GripperError::BadMesh { finger: j, why };
    if !(mesh.spacing_m.is_finite() && mesh.spacing_m > 0.0) {
        return Err(bad(format!(
            "spacing_m must be a positive number of metres (got {})",
            mesh.spacing_m
        )));
    }
    if mesh.triangles.is_empty() {
        return Err(bad("triangles must not be empty".into()));
    }
    let vertices = mesh
        .vertices_m
        .iter()
        .enumerate()
        .map(|(i, v)| {
            vec3(&format!("fingers[{j}].surface.mesh.vertices_m[{i}]"), *v).map(Point3::from)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let (mut points, mut normals) = (Vec::new(), Vec::new());
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let corner = |k: usize| {
            vertices.get(tri[k]).copied().ok_or_else(|| {
                bad(format!(
                    "triangle {t} names vertex {} but there are {} vertices",
                    tri[k],
                    vertices.len()
                ))
            })
        };
        let (a, b, c) = (corner(0)?, corner(1)?, corner(2)?);
        let Some(n) = (b - a).cross(&(c - a)).try_normalize(1e-15) else {
            return Err(bad(format!("triangle {t} has zero area")));
        };
        let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
        // `check_sizes` bounded the total already; this keeps the arithmetic safe on its own.
        let cells = triangle_cells(longest, mesh.spacing_m);
        if points.len() as Real + cells > MAX_SURFACE_POINTS as Real {
            return Err(GripperError::TooManyPoints {
                points: saturating_count(points.len() as Real + cells),
                max: MAX_SURFACE_POINTS,
            });
        }
        let steps = ((longest / mesh.spacing_m).ceil() as usize).max(1);
        // Cell centres of a barycentric grid with `steps` divisions per edge.
        for u in 0..steps {
            for v in 0..steps - u {
                let (fu, fv) = (
                    (u as Real + 1.0 / 3.0) / steps as Real,
                    (v as Real + 1.0 / 3.0) / steps as Real,
                );
                points.push(a + (b - a) * fu + (c - a) * fv);
                normals.push(n);
            }
        }
    }
    Ok((points, normals))
}

/// Per finger, level `l` keeps about `n / 2^l` points (at least [`MIN_LEVEL_POINTS`]): one per
/// voxel, the voxel edge found by bisection, the point nearest each voxel's centre kept.
fn build_pyramid(surface: &[SurfacePoint], fingers: usize) -> Vec<Vec<u32>> {
    let all: Vec<u32> = (0..surface.len() as u32).collect();
    let mut levels = vec![all];
    let members: Vec<Vec<u32>> = (0..fingers)
        .map(|j| {
            (0..surface.len() as u32)
                .filter(|&i| surface[i as usize].finger == j)
                .collect()
        })
        .collect();
    let spacing: Vec<Real> = members
        .iter()
        .map(|m| mean_spacing(&m.iter().map(|&i| surface[i as usize].p).collect::<Vec<_>>()))
        .collect();
    for l in 1..MAX_PYRAMID_LEVELS {
        let mut keep = Vec::new();
        for (m, &s) in members.iter().zip(&spacing) {
            let target = (m.len() >> l).max(MIN_LEVEL_POINTS).min(m.len());
            let (mut lo, mut hi) = (s * 0.5, s * Real::from(1u32 << l) * 4.0);
            let mut best = voxel_sample(surface, m, hi);
            for _ in 0..16 {
                let mid = 0.5 * (lo + hi);
                let sample = voxel_sample(surface, m, mid);
                if sample.len() <= target {
                    hi = mid;
                    best = sample;
                } else {
                    lo = mid;
                }
            }
            keep.extend(best);
        }
        keep.sort_unstable();
        levels.push(keep);
    }
    levels
}

/// Fewest points a finger keeps on any pyramid level.
const MIN_LEVEL_POINTS: usize = 8;

fn voxel_sample(surface: &[SurfacePoint], members: &[u32], edge: Real) -> Vec<u32> {
    let mut cells: Vec<([i64; 3], Real, u32)> = members
        .iter()
        .map(|&i| {
            let p = surface[i as usize].p;
            let key = [
                (p.x / edge).floor() as i64,
                (p.y / edge).floor() as i64,
                (p.z / edge).floor() as i64,
            ];
            let centre = Vector3::new(
                key[0] as Real + 0.5,
                key[1] as Real + 0.5,
                key[2] as Real + 0.5,
            ) * edge;
            (key, (p.coords - centre).norm_squared(), i)
        })
        .collect();
    cells.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    cells.dedup_by(|a, b| a.0 == b.0);
    cells.into_iter().map(|c| c.2).collect()
}

/// See [`Gripper::approach_symmetries`]. A turn by `2π/k` about the approach axis is a
/// symmetry when every contact point lands within twice the surface's mean point spacing of
/// a contact point whose normal is within 15° of its own and whose finger moves the same way;
/// `k` runs from the number of fingers down to 2, and the first that holds gives the group.
fn approach_symmetries(
    approach: &Vector3,
    surface: &[SurfacePoint],
    fingers: usize,
) -> Vec<Rotation> {
    let identity = vec![Rotation::identity()];
    let positions: Vec<Point3> = surface.iter().map(|s| s.p).collect();
    let tolerance_m = 2.0 * mean_spacing(&positions);
    let stored: Vec<nalgebra::Point3<f32>> = positions.iter().map(|p| p.cast::<f32>()).collect();
    let index = PointIndex::build(&stored);
    let axis = nalgebra::Unit::new_normalize(*approach);
    let min_cos = 15f64.to_radians().cos();
    let maps_onto_itself = |turn: &Rotation| {
        surface.iter().all(|s| {
            let q = turn * s.p;
            index.nearest(&q.cast::<f32>()).is_some_and(|(j, _)| {
                let t = &surface[j];
                (t.p - q).norm() <= tolerance_m
                    && t.n.dot(&(turn * s.n)) >= min_cos
                    && (t.motion - turn * s.motion).norm() <= 1e-6 + 1e-3 * s.motion.norm()
            })
        })
    };
    for k in (2..=fingers.max(2)).rev() {
        let step = std::f64::consts::TAU / k as Real;
        if maps_onto_itself(&Rotation::from_axis_angle(&axis, step)) {
            return (0..k)
                .map(|m| Rotation::from_axis_angle(&axis, step * m as Real))
                .collect();
        }
    }
    identity
}

/// A finger's contact points with exact repeats of a position dropped, the first of each
/// kept, in order: a repeat adds nothing to the fit but weight, and thousands of copies of
/// one point (a mesh listing one triangle over and over) make the nearest-neighbour queries
/// over the surface quadratic.
fn without_repeats((points, normals): (Vec<Point3>, Vec<Vector3>)) -> (Vec<Point3>, Vec<Vector3>) {
    let key = |p: &Point3| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by_key(|&i| (key(&points[i]), i));
    let mut keep = vec![false; points.len()];
    for (k, &i) in order.iter().enumerate() {
        keep[i] = k == 0 || key(&points[order[k - 1]]) != key(&points[i]);
    }
    points
        .into_iter()
        .zip(normals)
        .zip(keep)
        .filter_map(|(pn, kept)| kept.then_some(pn))
        .unzip()
}

/// Mean distance from each point to its nearest other point.
fn mean_spacing(points: &[Point3]) -> Real {
    if points.len() < 2 {
        return 1e-3;
    }
    let stored: Vec<nalgebra::Point3<f32>> = points.iter().map(|p| p.cast::<f32>()).collect();
    let index = PointIndex::build(&stored);
    let total: Real = stored
        .iter()
        .map(|p| {
            let near = index.nearest_n(p, 2);
            near.get(1)
                .map_or(0.0, |&k| Real::from((stored[k] - p).norm()))
        })
        .sum();
    (total / points.len() as Real).max(1e-6)
}
