//! Synthetic surfaces for tests, benchmarks and demos: seed-free ones (points with outward
//! unit normals: a cylinder, a sphere, a box and a plane, each centred at the origin), and a
//! seeded sensor-like scan of a pin on a floor ([`pin_on_floor_scan`]).

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};

use crate::cloud::PointCloud;
use crate::math::{Pose, Real};

fn build(points: Vec<Point3<f32>>, normals: Vec<Vector3<f32>>) -> PointCloud {
    // Generated normals are unit by construction.
    PointCloud::with_normals(points, normals).unwrap_or_default()
}

/// A cylinder of `radius_m` and `length_m` with its axis along `y`, sampled every
/// `spacing_m`, with flat end caps when `caps`.
#[must_use]
pub fn cylinder(radius_m: Real, length_m: Real, spacing_m: Real, caps: bool) -> PointCloud {
    let (mut pts, mut nrm) = (Vec::new(), Vec::new());
    let around = ((std::f64::consts::TAU * radius_m / spacing_m).ceil() as usize).max(3);
    let along = ((length_m / spacing_m).ceil() as usize).max(1);
    for a in 0..around {
        let th = std::f64::consts::TAU * a as Real / around as Real;
        let (s, c) = th.sin_cos();
        for b in 0..=along {
            let y = -length_m / 2.0 + length_m * b as Real / along as Real;
            pts.push(Point3::new(radius_m * c, y, radius_m * s).cast::<f32>());
            nrm.push(Vector3::new(c, 0.0, s).cast::<f32>());
        }
    }
    if caps {
        let rings = (radius_m / spacing_m).floor() as usize;
        for side in [-1.0, 1.0] {
            pts.push(Point3::new(0.0, side * length_m / 2.0, 0.0).cast::<f32>());
            nrm.push(Vector3::new(0.0, side, 0.0).cast::<f32>());
            for r in 1..=rings {
                let rr = radius_m * r as Real / (rings as Real + 0.5);
                let n = ((std::f64::consts::TAU * rr / spacing_m).ceil() as usize).max(3);
                for k in 0..n {
                    let (s, c) = (std::f64::consts::TAU * k as Real / n as Real).sin_cos();
                    pts.push(Point3::new(rr * c, side * length_m / 2.0, rr * s).cast::<f32>());
                    nrm.push(Vector3::new(0.0, side, 0.0).cast::<f32>());
                }
            }
        }
    }
    build(pts, nrm)
}

/// A sphere of `radius_m`, sampled on a Fibonacci lattice about every `spacing_m`.
#[must_use]
pub fn sphere(radius_m: Real, spacing_m: Real) -> PointCloud {
    let area = 4.0 * std::f64::consts::PI * radius_m * radius_m;
    let n = ((area / (spacing_m * spacing_m)).ceil() as usize).max(8);
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let (mut pts, mut nrm) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let y = 1.0 - 2.0 * (i as Real + 0.5) / n as Real;
        let r = (1.0 - y * y).sqrt();
        let (s, c) = (golden * i as Real).sin_cos();
        let dir = Vector3::new(r * c, y, r * s);
        pts.push(Point3::from(dir * radius_m).cast::<f32>());
        nrm.push(dir.cast::<f32>());
    }
    build(pts, nrm)
}

/// The surface of an axis-aligned box with `half_extents_m`, sampled every `spacing_m`.
#[must_use]
pub fn cuboid(half_extents_m: [Real; 3], spacing_m: Real) -> PointCloud {
    let (mut pts, mut nrm) = (Vec::new(), Vec::new());
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        let nu = ((2.0 * half_extents_m[u] / spacing_m).ceil() as usize).max(1);
        let nv = ((2.0 * half_extents_m[v] / spacing_m).ceil() as usize).max(1);
        for side in [-1.0, 1.0] {
            for i in 0..=nu {
                for j in 0..=nv {
                    let mut p = [0.0; 3];
                    p[axis] = side * half_extents_m[axis];
                    p[u] = -half_extents_m[u] + 2.0 * half_extents_m[u] * i as Real / nu as Real;
                    p[v] = -half_extents_m[v] + 2.0 * half_extents_m[v] * j as Real / nv as Real;
                    let mut n = [0.0; 3];
                    n[axis] = side;
                    pts.push(Point3::from(p).cast::<f32>());
                    nrm.push(Vector3::from(n).cast::<f32>());
                }
            }
        }
    }
    build(pts, nrm)
}

/// A horizontal square of half-size `half_m` at height `z_m`, normal `+z`.
#[must_use]
pub fn plane(half_m: Real, z_m: Real, spacing_m: Real) -> PointCloud {
    let n = ((2.0 * half_m / spacing_m).ceil() as usize).max(1);
    let (mut pts, mut nrm) = (Vec::new(), Vec::new());
    for i in 0..=n {
        for j in 0..=n {
            let x = -half_m + 2.0 * half_m * i as Real / n as Real;
            let y = -half_m + 2.0 * half_m * j as Real / n as Real;
            pts.push(Point3::new(x, y, z_m).cast::<f32>());
            nrm.push(Vector3::z());
        }
    }
    build(pts, nrm)
}

/// The cloud moved by `pose` (points and normals).
#[must_use]
pub fn transformed(cloud: &PointCloud, pose: &Pose) -> PointCloud {
    let pose32: nalgebra::Isometry3<f32> = nalgebra::convert(*pose);
    let points = cloud.points().iter().map(|p| pose32 * p).collect();
    match cloud.normals() {
        Some(normals) => build(
            points,
            normals
                .iter()
                .map(|n| (pose32.rotation * n).normalize())
                .collect(),
        ),
        None => PointCloud::new(points).unwrap_or_default(),
    }
}

/// Gripper specs that once crashed or bloated a server, for the regression tests and the load
/// benchmark, each with what it is: a finger mesh sampled every 1e-300 m (the sample count
/// wrapped and sampling ran until memory ran out) and 2000 fingers (the contact-point cap was
/// checked only after everything was sampled). Both must be refused before anything is
/// sampled. Built on the `flat` jaw; their fingers are one triangle each and carry no
/// collision bodies, so the requests stay small (tens of kilobytes), as the ones that did the
/// damage were.
#[must_use]
pub fn hostile_gripper_specs() -> Vec<(&'static str, crate::GripperSpec)> {
    use crate::gripper::{MeshSpec, SurfaceSpec};
    let Some(base) = crate::catalogue::builtin("flat").map(|g| g.spec().clone()) else {
        return Vec::new();
    };
    let triangle = |spacing_m| SurfaceSpec {
        mesh: Some(MeshSpec {
            vertices_m: vec![
                [0.01, -0.008, -0.008],
                [0.01, 0.008, -0.008],
                [0.01, 0.008, 0.008],
            ],
            triangles: vec![[0, 2, 1]],
            spacing_m,
        }),
        ..SurfaceSpec::default()
    };
    let mut tiny_spacing = base.clone();
    tiny_spacing.fingers[1].surface = triangle(1e-300);
    let mut bare = base.fingers[1].clone();
    bare.surface = triangle(0.001);
    bare.collision.clear();
    let mut many_fingers = base;
    many_fingers.fingers = vec![bare; 2000];
    vec![
        ("mesh spacing 1e-300 m", tiny_spacing),
        ("2000 fingers", many_fingers),
    ]
}

/// A pin of `radius_m`, 70 mm long, lying along `y` on a floor at `z = 0`, as a
/// structured-light sensor 0.5 m above sees them: the pin's upper side from 10° below the
/// equator on one side over the top to the other, and the floor within 40 × 50 mm except
/// where the pin hides it, each sampled at random (not on a grid) about every `spacing_m`,
/// with Gaussian noise of `sigma_m` on every coordinate, and no normals. Deterministic for a
/// seed.
#[must_use]
pub fn pin_on_floor_scan(radius_m: Real, spacing_m: Real, sigma_m: Real, seed: u64) -> PointCloud {
    const LENGTH_M: Real = 0.07;
    const FLOOR_HALF_M: [Real; 2] = [0.040, 0.050];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let r = radius_m;
    let per_area = 1.0 / (spacing_m * spacing_m);
    let mut points = Vec::new();
    let mut noisy = |p: [Real; 3], rng: &mut rand_chacha::ChaCha8Rng| {
        let n = p.map(|v| v + sigma_m * gaussian(rng));
        points.push(Point3::new(n[0], n[1], n[2]).cast::<f32>());
    };
    let half_arc = 100f64.to_radians();
    let pin_points = (2.0 * half_arc * r * LENGTH_M * per_area) as usize;
    for _ in 0..pin_points {
        let theta = rng.random_range(-half_arc..=half_arc);
        let y = rng.random_range(-LENGTH_M / 2.0..=LENGTH_M / 2.0);
        noisy([r * theta.sin(), y, r + r * theta.cos()], &mut rng);
    }
    let floor_points = (4.0 * FLOOR_HALF_M[0] * FLOOR_HALF_M[1] * per_area) as usize;
    for _ in 0..floor_points {
        let (x, y) = (
            rng.random_range(-FLOOR_HALF_M[0]..=FLOOR_HALF_M[0]),
            rng.random_range(-FLOOR_HALF_M[1]..=FLOOR_HALF_M[1]),
        );
        if x.abs() < r && y.abs() < LENGTH_M / 2.0 {
            continue;
        }
        noisy([x, y, 0.0], &mut rng);
    }
    PointCloud::new(points).unwrap_or_default()
}

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut impl Rng) -> Real {
    let u: Real = rng.random_range(Real::EPSILON..1.0);
    let v: Real = rng.random_range(0.0..1.0);
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}
