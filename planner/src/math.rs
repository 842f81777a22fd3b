//! Scalar and geometric type aliases, chosen in one place.
//!
//! Clouds are stored in `f32` (sensor precision, half the memory bandwidth); every solve
//! runs in [`Real`] = `f64`.

/// The scalar type of every solve.
pub type Real = f64;
/// A point in metres.
pub type Point3 = nalgebra::Point3<Real>;
/// A vector (direction or displacement, metres where it is a displacement).
pub type Vector3 = nalgebra::Vector3<Real>;
/// A unit vector.
pub type UnitVector3 = nalgebra::Unit<Vector3>;
/// A rotation.
pub type Rotation = nalgebra::UnitQuaternion<Real>;
/// A rigid transform; names say which frames it maps, e.g. `scene_from_tool`.
pub type Pose = nalgebra::Isometry3<Real>;

/// Converts a stored `f32` point to the solver's precision.
#[must_use]
pub fn to_real(p: &nalgebra::Point3<f32>) -> Point3 {
    Point3::new(Real::from(p.x), Real::from(p.y), Real::from(p.z))
}

/// Converts a stored `f32` vector to the solver's precision.
#[must_use]
pub fn to_real_vec(v: &nalgebra::Vector3<f32>) -> Vector3 {
    Vector3::new(Real::from(v.x), Real::from(v.y), Real::from(v.z))
}

/// Rotation angle between two rotations, radians.
#[must_use]
pub fn angle_between(a: &Rotation, b: &Rotation) -> Real {
    a.angle_to(b)
}

/// The tool pose with its TCP at `tcp`, its approach axis (tool `z`) along `approach` and its
/// jaw axis (tool `x`) along the part of `jaw` perpendicular to it. `None` if the two are
/// parallel or either is zero.
#[must_use]
pub fn pose_from_axes(tcp: Point3, approach: Vector3, jaw: Vector3) -> Option<Pose> {
    let z = approach.try_normalize(1e-12)?;
    let x = (jaw - z * z.dot(&jaw)).try_normalize(1e-9)?;
    let y = z.cross(&x);
    let rot = Rotation::from_matrix(&nalgebra::Matrix3::from_columns(&[x, y, z]));
    Some(Pose::from_parts(
        nalgebra::Translation3::from(tcp.coords),
        rot,
    ))
}

/// `pose` moved by `offset` and turned by the rotation vector `axis_angle` about its own origin.
#[must_use]
pub fn perturbed(pose: &Pose, offset: Vector3, axis_angle: Vector3) -> Pose {
    let rot = Rotation::from_scaled_axis(axis_angle);
    Pose::from_parts(
        nalgebra::Translation3::from(pose.translation.vector + offset),
        rot * pose.rotation,
    )
}

/// A uniform sample of the unit ball (by rejection).
pub fn random_in_ball(rng: &mut impl rand::Rng) -> Vector3 {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if v.norm_squared() <= 1.0 {
            return v;
        }
    }
}

/// Tolerance on the length of every vector or quaternion that must be of unit length (a
/// spec's axes and normals, a request's approach direction, a wire pose's orientation): one
/// part in a thousand, so that hand-typed values such as `0.707` pass.
pub const UNIT_LENGTH_TOLERANCE: Real = 1e-3;

/// `v` normalised, if its length is within [`UNIT_LENGTH_TOLERANCE`] of 1 and every
/// component is finite; otherwise `Err` with the length found (NaN for a non-finite vector).
pub fn unit_vector(v: &Vector3) -> Result<UnitVector3, Real> {
    let length = v.norm();
    if length.is_finite() && (length - 1.0).abs() <= UNIT_LENGTH_TOLERANCE {
        Ok(UnitVector3::new_unchecked(v / length))
    } else {
        Err(if length.is_finite() {
            length
        } else {
            Real::NAN
        })
    }
}

/// The rotation of the quaternion `[x, y, z, w]`, if its length is within
/// [`UNIT_LENGTH_TOLERANCE`] of 1 and every component is finite; otherwise `Err` with the
/// length found (NaN for a non-finite quaternion).
pub fn unit_rotation(xyzw: [Real; 4]) -> Result<Rotation, Real> {
    let q = nalgebra::Quaternion::new(xyzw[3], xyzw[0], xyzw[1], xyzw[2]);
    let length = q.norm();
    if length.is_finite() && (length - 1.0).abs() <= UNIT_LENGTH_TOLERANCE {
        Ok(Rotation::from_quaternion(q))
    } else {
        Err(if length.is_finite() {
            length
        } else {
            Real::NAN
        })
    }
}
