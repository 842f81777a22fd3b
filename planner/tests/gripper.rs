//! Gripper files: validation names the bad field; built-ins round-trip through TOML.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

use grasp_planner::gripper::{BodySpec, GripperSpec, MeshSpec, SurfaceSpec};
use grasp_planner::{Gripper, GripperError, catalogue};

fn default_spec() -> GripperSpec {
    catalogue::builtin("default").unwrap().spec().clone()
}

/// One case: break the spec with `edit`, expect an error whose message contains `needle`.
fn check(name: &str, edit: impl FnOnce(&mut GripperSpec), needle: &str) {
    let mut spec = default_spec();
    edit(&mut spec);
    let err = Gripper::new(spec).expect_err(name);
    assert!(
        err.to_string().contains(needle),
        "{name}: {err} lacks {needle:?}"
    );
}

#[test]
fn builtins_validate_and_round_trip() {
    for name in catalogue::BUILTIN_NAMES {
        let g = catalogue::builtin(name).unwrap_or_else(|| panic!("{name} invalid"));
        let text = g.to_toml().unwrap();
        let back = Gripper::from_toml(&text).unwrap();
        assert_eq!(back, g, "{name} does not round-trip");
        for level in 1..4 {
            let (n, m) = (g.pyramid_level(level).len(), g.surface().len() >> level);
            assert!(
                n <= m && n * 4 > m,
                "{name}: level {level} keeps {n} of {}",
                g.surface().len()
            );
        }
    }
    assert!(catalogue::builtin("no-such").is_none());
}

#[test]
fn default_matches_the_paper() {
    let g = catalogue::builtin("default").unwrap();
    assert_eq!((g.d_min_m(), g.d0_m(), g.d_max_m()), (0.010, 0.020, 0.030));
    assert_eq!(g.fingers().len(), 2);
    assert!((400..=600).contains(&g.surface().len()));
}

#[test]
fn contradictions_name_the_field() {
    check(
        "d_min > d_max",
        |s| (s.d_min_m, s.d_max_m) = (0.03, 0.01),
        "d_min_m",
    );
    check("d0 outside", |s| s.d0_m = 0.05, "d0_m");
    check("NaN width", |s| s.d_max_m = f64::NAN, "d_max_m");
    check("non-unit jaw", |s| s.jaw_axis = [2.0, 0.0, 0.0], "jaw_axis");
    check(
        "non-unit approach",
        |s| s.approach_axis = [0.0, 0.0, 0.5],
        "approach_axis",
    );
    check(
        "parallel axes",
        |s| s.approach_axis = [1.0, 0.0, 0.0],
        "perpendicular",
    );
    check(
        "empty surface",
        |s| s.fingers[1].surface = SurfaceSpec::default(),
        "fingers[1].surface",
    );
    check("one finger", |s| s.fingers.truncate(1), "fingers");
    check(
        "zero coupling",
        |s| s.fingers[0].coupling = 0.0,
        "fingers[0].coupling",
    );
    check(
        "same side",
        |s| s.fingers[1] = s.fingers[0].clone(),
        "negative and one with positive",
    );
    check(
        "normals count",
        |s| s.fingers[0].surface.normals.pop().map_or((), |_| ()),
        "fingers[0].surface has",
    );
    check(
        "normal into finger",
        |s| s.fingers[1].surface.normals[3] = [1.0, 0.0, 0.0],
        "fingers[1].surface normal 3 points into the finger",
    );
    check(
        "non-unit normal",
        |s| s.fingers[0].surface.normals[0] = [0.5, 0.0, 0.0],
        "fingers[0].surface.normals[0]",
    );
    check(
        "NaN point",
        |s| s.fingers[0].surface.points_m[2][1] = f64::NAN,
        "fingers[0].surface.points_m[2]",
    );
    check(
        "flat box",
        |s| {
            s.palm[0] = BodySpec::Box {
                center_m: [0.0; 3],
                half_extents_m: [0.01, 0.0, 0.01],
            }
        },
        "palm[0]",
    );
    check(
        "coplanar hull",
        |s| {
            s.palm.push(BodySpec::Hull {
                points_m: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
            });
        },
        "palm[1]",
    );
    check(
        "mesh and points",
        |s| {
            s.fingers[0].surface.mesh = Some(MeshSpec {
                vertices_m: vec![],
                triangles: vec![],
                spacing_m: 0.001,
            });
        },
        "not both",
    );
    check("empty name", |s| s.name = " ".into(), "name");
}

#[test]
fn mesh_surfaces_are_sampled_with_outward_normals() {
    let mut spec = default_spec();
    // A 16 x 16 mm square pad at x = +10 mm facing -x, as two triangles.
    let pad = pad(0.001);
    spec.fingers[1].surface = SurfaceSpec {
        mesh: Some(pad.clone()),
        ..SurfaceSpec::default()
    };
    let g = Gripper::new(spec.clone()).unwrap();
    let right: Vec<_> = g.surface().iter().filter(|s| s.finger == 1).collect();
    assert!(right.len() >= 256, "{} samples", right.len());
    assert!(
        right
            .iter()
            .all(|s| (s.n.x + 1.0).abs() < 1e-9 && s.p.y.abs() <= 0.008 && s.p.z.abs() <= 0.008)
    );

    let mut flipped = pad.clone();
    flipped.triangles = vec![[0, 1, 2], [0, 2, 3]];
    spec.fingers[1].surface.mesh = Some(flipped);
    assert!(matches!(
        Gripper::new(spec.clone()),
        Err(GripperError::NormalIntoFinger { finger: 1, .. })
    ));

    let mut broken = pad;
    broken.triangles = vec![[0, 1, 9]];
    spec.fingers[1].surface.mesh = Some(broken);
    let err = Gripper::new(spec).unwrap_err();
    assert!(err.to_string().contains("vertex 9"), "{err}");
}

#[test]
fn unknown_fields_and_bad_toml_are_errors() {
    let text = catalogue::builtin("flat").unwrap().to_toml().unwrap();
    let err = Gripper::from_toml(&text.replacen("d0_m", "d0_mm", 1)).unwrap_err();
    assert!(matches!(err, GripperError::Parse(_)), "{err}");
    assert!(matches!(
        Gripper::from_toml("name = "),
        Err(GripperError::Parse(_))
    ));
}

/// A mesh pad on finger 1 of the default gripper, facing −x at x = +10 mm.
fn pad(spacing_m: f64) -> MeshSpec {
    MeshSpec {
        vertices_m: vec![
            [0.01, -0.008, -0.008],
            [0.01, 0.008, -0.008],
            [0.01, 0.008, 0.008],
            [0.01, -0.008, 0.008],
        ],
        triangles: vec![[0, 2, 1], [0, 3, 2]],
        spacing_m,
    }
}

/// Regression: a mesh spacing of 1e-300 made the per-triangle step count wrap, the point
/// limit passed, and sampling ran the process out of memory. The count is now computed
/// from the spec, in floating point, before anything is sampled.
#[test]
fn a_vanishing_mesh_spacing_is_refused_before_sampling() {
    for spacing_m in [1e-300, 1e-9, 1e-5] {
        let mut spec = default_spec();
        spec.fingers[1].surface = SurfaceSpec {
            mesh: Some(pad(spacing_m)),
            ..SurfaceSpec::default()
        };
        let started = std::time::Instant::now();
        let err = Gripper::new(spec).expect_err("accepted");
        assert!(
            matches!(err, GripperError::TooManyPoints { .. }),
            "{spacing_m}: {err}"
        );
        // Sampling even 1e-5 m would take seconds and gigabytes; the refusal takes neither.
        assert!(
            started.elapsed().as_secs_f64() < 1.0,
            "{:?}",
            started.elapsed()
        );
    }
}

/// Regression (found by the proto fuzz test): a mesh listing one triangle 7000 times, at a
/// spacing so coarse that each triangle gives one point, put 7000 copies of one contact point
/// on the finger, and the nearest-neighbour queries over them made building the gripper take
/// over a second. Repeated points are dropped.
#[test]
fn repeated_contact_points_are_kept_once() {
    let mut spec = default_spec();
    let mut mesh = pad(1e300);
    mesh.triangles = mesh.triangles.repeat(3500);
    spec.fingers[1].surface = SurfaceSpec {
        mesh: Some(mesh),
        ..SurfaceSpec::default()
    };
    let g = Gripper::new(spec).unwrap();
    let on_finger = |j: usize| g.surface().iter().filter(|s| s.finger == j).count();
    // One point per distinct triangle.
    assert_eq!(on_finger(1), 2);
    // The other finger's explicit points are all distinct, and all kept.
    assert_eq!(
        on_finger(0),
        default_spec().fingers[0].surface.points_m.len()
    );
}

/// Regression: 2000 fingers of modest meshes reached 1.5 GB before the total was checked.
#[test]
fn list_sizes_are_bounded_before_anything_is_allocated() {
    let mut many_fingers = default_spec();
    let finger = many_fingers.fingers[1].clone();
    many_fingers.fingers = vec![finger; 2000];
    let err = Gripper::new(many_fingers).expect_err("2000 fingers accepted");
    assert!(err.to_string().starts_with("fingers has 2000"), "{err}");

    let mut big_hull = default_spec();
    big_hull.palm = vec![BodySpec::Hull {
        points_m: (0..100_000)
            .map(|i| {
                let t = f64::from(i) * 0.001;
                [
                    t.cos() * 0.02,
                    t.sin() * 0.02,
                    -0.03 - (t * 7.0).sin() * 0.01,
                ]
            })
            .collect(),
    }];
    let err = Gripper::new(big_hull).expect_err("a 100k-point hull accepted");
    assert!(err.to_string().contains("palm[0].points_m"), "{err}");

    // Many fingers each under the limit, together over it: refused from the spec's counts.
    let mut spread = default_spec();
    let mut finger = spread.fingers[1].clone();
    finger.surface = SurfaceSpec {
        mesh: Some(pad(0.0002)),
        ..SurfaceSpec::default()
    };
    spread.fingers = vec![finger; 8];
    spread.fingers[0].coupling = -0.5;
    let err = Gripper::new(spread).expect_err("8 fingers of 6k points accepted");
    assert!(matches!(err, GripperError::TooManyPoints { .. }), "{err}");
}
