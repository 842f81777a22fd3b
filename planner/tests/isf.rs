//! ISF against synthetic objects with known grasps.
//!
//! Tolerances: the object clouds are exact surfaces sampled every 0.5 mm, so a correct fit
//! recovers the grasp far better than the sampling; 1 mm of TCP error, 0.5 mm of width error
//! and 3° of axis error leave room for sampling, the damping of the solve and the convergence
//! band (ε0 = 0.008) while still failing any fit that lands on the wrong side or width.
//! Symmetries are respected: a pin may be gripped anywhere along its axis and at any angle
//! about it, so those coordinates are not compared.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

mod common;

use common::top_down;
use grasp_planner::math::perturbed;
use grasp_planner::math::{Pose, Real, Vector3};
use grasp_planner::{
    CloudError, Gripper, IsfParams, IsfResult, IsfStart, ObjectSurface, PointCloud, StopReason,
    catalogue, isf, synthetic,
};
use nalgebra::Point3;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

const PIN_RADIUS_M: Real = catalogue::DEFAULT_GROOVE_RADIUS_M;

fn default_gripper() -> Gripper {
    catalogue::builtin("default").unwrap()
}

fn pin() -> ObjectSurface {
    ObjectSurface::new(synthetic::cylinder(PIN_RADIUS_M, 0.06, 0.0005, true)).unwrap()
}

fn run(surface: &ObjectSurface, gripper: &Gripper, start: Pose, width_m: Real) -> IsfResult {
    isf(
        surface,
        gripper,
        &IsfStart {
            scene_from_tool: start,
            width_m,
        },
        &IsfParams::default(),
    )
    .unwrap()
}

fn assert_finite(r: &IsfResult) {
    assert!(
        r.width_m.is_finite() && r.fitting_error.is_finite() && r.rms_distance_m.is_finite(),
        "{r:?}"
    );
    assert!(
        r.scene_from_tool
            .translation
            .vector
            .iter()
            .all(|c| c.is_finite()),
        "{r:?}"
    );
    assert!(r.coverage.iter().all(|c| c.is_finite()), "{r:?}");
}

/// The pin (axis along y through the origin) is gripped: TCP on its axis, jaw across it,
/// width equal to its diameter.
fn check_pin_grasp(r: &IsfResult) -> Result<(), String> {
    let tcp = r.scene_from_tool.translation.vector;
    let off_axis = (tcp.x * tcp.x + tcp.z * tcp.z).sqrt();
    let tool_y = r.scene_from_tool.rotation * Vector3::y();
    let axis_err = tool_y.dot(&Vector3::y()).abs().min(1.0).acos().to_degrees();
    let width_err = (r.width_m - 2.0 * PIN_RADIUS_M)
        .abs()
        .max((r.contact_width_m - 2.0 * PIN_RADIUS_M).abs());
    if !r.stop.is_usable() {
        return Err(format!("stopped with {:?}", r.stop));
    }
    if off_axis > 1e-3 || axis_err > 3.0 || width_err > 5e-4 || tcp.y.abs() > 0.022 {
        return Err(format!(
            "off axis {:.2} mm, axis error {axis_err:.2} deg, width error {:.2} mm, along axis {:.1} mm",
            off_axis * 1e3,
            width_err * 1e3,
            tcp.y * 1e3
        ));
    }
    Ok(())
}

/// An offset of at most `max_m` and a rotation of at most `max_rad`, from unit-cube samples.
fn bounded(o: [Real; 3], a: [Real; 3], max_m: Real, max_rad: Real) -> (Vector3, Vector3) {
    let clip = |v: Vector3, max: Real| {
        if v.norm() > max {
            v * (max / v.norm())
        } else {
            v
        }
    };
    (
        clip(Vector3::from(o) * max_m, max_m),
        clip(Vector3::from(a) * max_rad, max_rad),
    )
}

fn unit3() -> impl Strategy<Value = [Real; 3]> {
    [-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn recovers_pin_grasp_from_perturbed_starts(o in unit3(), a in unit3(), w in 0.0..1.0f64) {
        let g = default_gripper();
        let (offset, rot) = bounded(o, a, 0.010, 15f64.to_radians());
        let start = perturbed(&top_down([0.0, 0.0, 0.0], 0.0), offset, rot);
        let width = g.d_min_m() + w * (g.d_max_m() - g.d_min_m());
        let r = run(&pin(), &g, start, width);
        assert_finite(&r);
        prop_assert!(check_pin_grasp(&r).is_ok(), "{:?} from offset {:?} rot {:?}: {:?}", check_pin_grasp(&r), offset, rot, r);
    }

    #[test]
    fn recovers_sphere_centre(o in unit3(), a in unit3()) {
        let g = default_gripper();
        let ball = ObjectSurface::new(synthetic::sphere(PIN_RADIUS_M, 0.0005)).unwrap();
        let (offset, rot) = bounded(o, a, 0.006, 15f64.to_radians());
        let r = run(&ball, &g, perturbed(&top_down([0.0; 3], 0.0), offset, rot), g.d_max_m());
        assert_finite(&r);
        prop_assert!(r.stop.is_usable(), "{:?}", r);
        let tcp = r.scene_from_tool.translation.vector;
        prop_assert!(tcp.norm() < 1.5e-3, "TCP {:.2} mm from the centre: {:?}", tcp.norm() * 1e3, r);
        // A ball sits in a cylindrical groove on one line: the least-squares width sinks in,
        // the contact width must be the ball's diameter.
        prop_assert!((r.contact_width_m - 2.0 * PIN_RADIUS_M).abs() < 5e-4, "contact width {:?}", r.contact_width_m);
        prop_assert!(r.width_m <= r.contact_width_m + 1e-9);
    }

    #[test]
    fn width_always_within_limits(o in unit3(), a in unit3(), w in 0.0..1.0f64, which in 0usize..4) {
        let g = default_gripper();
        let cloud = match which {
            0 => synthetic::cylinder(0.004, 0.05, 0.0005, true),
            1 => synthetic::cylinder(0.025, 0.05, 0.001, true),
            2 => synthetic::cuboid([0.004, 0.02, 0.02], 0.0005),
            _ => synthetic::sphere(0.02, 0.001),
        };
        let surface = ObjectSurface::new(cloud).unwrap();
        let (offset, rot) = bounded(o, a, 0.02, 30f64.to_radians());
        let width = g.d_min_m() + w * (g.d_max_m() - g.d_min_m());
        let r = run(&surface, &g, perturbed(&top_down([0.0; 3], 0.0), offset, rot), width);
        assert_finite(&r);
        prop_assert!(r.width_m >= g.d_min_m() && r.width_m <= g.d_max_m(), "width {} outside limits", r.width_m);
    }
}

#[test]
fn exact_start_stays_put() {
    let r = run(&pin(), &default_gripper(), top_down([0.0; 3], 0.0), 0.02);
    assert_eq!(r.stop, StopReason::Converged);
    check_pin_grasp(&r).unwrap();
    assert!(r.coverage.iter().all(|&c| c > 0.95), "{:?}", r.coverage);
    assert_eq!(r.iterations_per_level.len(), 4);
    assert!(r.rms_distance_m < 1e-4);
}

#[test]
fn recovers_pin_lying_on_the_floor() {
    // A pin resting on a bin floor: the floor is 0.5 mm under the lowest finger points, and
    // its normals (+z) must not be taken for the pin's.
    let g = default_gripper();
    let mut cloud = synthetic::cylinder(PIN_RADIUS_M, 0.06, 0.0005, false);
    cloud.extend(&synthetic::plane(0.05, -PIN_RADIUS_M, 0.0005));
    let surface = ObjectSurface::new(cloud).unwrap();
    for (k, offset) in [
        [0.006, 0.0, 0.004],
        [-0.006, 0.004, 0.003],
        [0.0, 0.0, 0.008],
        [0.007, -0.003, -0.002],
    ]
    .iter()
    .enumerate()
    {
        let start = perturbed(
            &top_down([0.0; 3], 0.0),
            Vector3::from(*offset),
            Vector3::new(0.1, 0.1, 0.0),
        );
        let r = run(&surface, &g, start, g.d_max_m());
        check_pin_grasp(&r).unwrap_or_else(|e| panic!("start {k}: {e}: {r:?}"));
    }
}

#[test]
fn flat_gripper_recovers_box_width() {
    let g = catalogue::builtin("flat").unwrap();
    let block = ObjectSurface::new(synthetic::cuboid([0.0125, 0.02, 0.02], 0.0005)).unwrap();
    for offset in [[0.004, 0.003, 0.002], [-0.005, -0.002, 0.004]] {
        let start = perturbed(
            &top_down([0.0; 3], 0.0),
            Vector3::from(offset),
            Vector3::new(0.0, 0.0, 0.15),
        );
        let r = run(&block, &g, start, g.d_max_m());
        assert!(r.stop.is_usable(), "{r:?}");
        assert!((r.width_m - 0.025).abs() < 5e-4, "width {}", r.width_m);
        assert!(r.scene_from_tool.translation.vector.x.abs() < 5e-4);
        let jaw = r.scene_from_tool.rotation * Vector3::x();
        assert!(jaw.x.abs() > 3f64.to_radians().cos(), "jaw {jaw:?}");
    }
}

#[test]
fn curved_fingers_fit_a_matching_pin_better_than_a_box() {
    let g = default_gripper();
    let block = ObjectSurface::new(synthetic::cuboid([0.010, 0.03, 0.015], 0.0005)).unwrap();
    let on_box = run(&block, &g, top_down([0.0; 3], 0.0), g.d_max_m());
    let on_pin = run(&pin(), &g, top_down([0.0; 3], 0.0), g.d_max_m());
    assert!(on_box.width_m >= g.d_min_m() && on_box.width_m <= g.d_max_m());
    assert!(
        on_pin.fitting_error * 10.0 < on_box.fitting_error,
        "pin {} box {}",
        on_pin.fitting_error,
        on_box.fitting_error
    );
}

#[test]
fn too_wide_pin_clips_to_the_widest_jaw() {
    let g = default_gripper();
    let wide = ObjectSurface::new(synthetic::cylinder(0.025, 0.06, 0.0005, true)).unwrap();
    let r = run(&wide, &g, top_down([0.0; 3], 0.0), 0.02);
    assert_finite(&r);
    assert!(
        (r.width_m - g.d_max_m()).abs() < 1e-9,
        "width {}",
        r.width_m
    );
    assert!(r.width_at_limit);
}

#[test]
fn far_start_fails_with_a_status() {
    let r = run(
        &pin(),
        &default_gripper(),
        top_down([0.3, 0.0, 0.0], 0.0),
        0.02,
    );
    assert!(
        matches!(r.stop, StopReason::TooFewCorrespondences { .. }),
        "{r:?}"
    );
    assert_finite(&r);
}

#[test]
fn same_input_same_result() {
    let g = default_gripper();
    let start = perturbed(
        &top_down([0.0; 3], 0.0),
        Vector3::new(0.004, -0.002, 0.003),
        Vector3::new(0.1, -0.05, 0.2),
    );
    let a = run(&pin(), &g, start, 0.025);
    let b = run(&pin(), &g, start, 0.025);
    assert_eq!(a, b);
}

#[test]
fn bad_clouds_are_errors() {
    assert_eq!(
        ObjectSurface::new(PointCloud::default()).unwrap_err(),
        CloudError::Empty
    );
    let bare = PointCloud::new(vec![Point3::origin(), Point3::new(0.01, 0.0, 0.0)]).unwrap();
    assert_eq!(
        ObjectSurface::new(bare).unwrap_err(),
        CloudError::MissingNormals
    );
    assert!(matches!(
        PointCloud::new(vec![Point3::origin(), Point3::new(f32::NAN, 0.0, 0.0)]),
        Err(CloudError::NonFinitePoint { index: 1, .. })
    ));
}

#[test]
fn normals_estimated_on_the_index_match_a_separate_estimate() {
    let given = synthetic::cylinder(PIN_RADIUS_M, 0.06, 0.001, false);
    let bare = PointCloud::new(given.points().to_vec()).unwrap();
    let viewpoint = Point3::new(0.0, 0.0, 1.0);
    let mut separate = bare.clone();
    separate.estimate_normals(10, viewpoint).unwrap();
    let surface =
        ObjectSurface::with_normals_estimated(bare, 10, viewpoint, &grasp_planner::Cancel::new())
            .unwrap();
    assert_eq!(surface.cloud(), &separate);
    // Normals already present are kept; an empty cloud is still an error.
    let kept = ObjectSurface::with_normals_estimated(
        given.clone(),
        10,
        viewpoint,
        &grasp_planner::Cancel::new(),
    )
    .unwrap();
    assert_eq!(kept.cloud(), &given);
    assert_eq!(
        ObjectSurface::with_normals_estimated(
            PointCloud::default(),
            10,
            viewpoint,
            &grasp_planner::Cancel::new()
        )
        .unwrap_err(),
        CloudError::Empty
    );
}

/// Normals estimated as a structured-light scan gives them: 32 neighbours, the sensor above.
fn scanned_pin_on_floor(sigma_m: Real, seed: u64) -> ObjectSurface {
    ObjectSurface::with_normals_estimated(
        synthetic::pin_on_floor_scan(PIN_RADIUS_M, 0.0005, sigma_m, seed),
        32,
        Point3::new(0.0, 0.0, 0.5),
        &grasp_planner::Cancel::new(),
    )
    .unwrap()
}

#[test]
fn silhouette_normals_take_the_side_of_the_surface_they_continue() {
    // The pin's flanks at and below its equator face across or away from the sensor above:
    // oriented toward it they would point into the pin (and a groove could not pair with
    // them). They must point out of the pin, as the top does.
    let surface = scanned_pin_on_floor(0.0, 3);
    let (points, normals) = (surface.cloud().points(), surface.cloud().normals().unwrap());
    let flank: Vec<usize> = (0..points.len())
        .filter(|&i| points[i].x.abs() > 0.009 && points[i].z < 0.0105 && points[i].z > 0.008)
        .collect();
    assert!(flank.len() > 100, "{} flank points", flank.len());
    let outward = flank
        .iter()
        .filter(|&&i| normals[i].x * points[i].x.signum() > 0.5)
        .count();
    assert!(
        outward * 100 >= flank.len() * 99,
        "{outward} of {} flank normals point out of the pin",
        flank.len()
    );
}

#[test]
fn a_noisy_scan_of_a_pin_on_a_floor_is_fitted_within_1_mm_and_2_degrees() {
    // A 20 mm pin lying on a floor, scanned with σ = 0.3 mm of noise, normals estimated from
    // the cloud; starts up to 10 mm and 15° off the grasp across it from above. The floor
    // beside the pin must not capture the fingers, the fit must not slide off along the pin,
    // and the noisy normals must not tilt it (before: 44 % of starts within tolerance).
    let g = default_gripper();
    let surface = scanned_pin_on_floor(0.0003, 1);
    let truth = top_down([0.0, 0.0, PIN_RADIUS_M], 0.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let runs = 40;
    let mut good = 0;
    for _ in 0..runs {
        let start = perturbed(
            &truth,
            grasp_planner::math::random_in_ball(&mut rng) * 0.010,
            grasp_planner::math::random_in_ball(&mut rng) * 15f64.to_radians(),
        );
        let width = rng.random_range(g.d_min_m()..=g.d_max_m());
        let r = run(&surface, &g, start, width);
        let tcp = r.scene_from_tool.translation.vector;
        let axis = r.scene_from_tool.rotation * Vector3::y();
        let angle = axis.dot(&Vector3::y()).abs().min(1.0).acos();
        if r.stop.is_usable()
            && tcp.x.hypot(tcp.z - PIN_RADIUS_M) <= 0.001
            && angle <= 2f64.to_radians()
        {
            good += 1;
        }
    }
    assert!(
        good * 100 >= runs * 90,
        "{good} of {runs} fits within 1 mm and 2 degrees"
    );
}

#[test]
fn bad_parameters_and_starts_are_errors() {
    let g = default_gripper();
    let surface = pin();
    let start = IsfStart {
        scene_from_tool: top_down([0.0; 3], 0.0),
        width_m: 0.02,
    };
    let cases: Vec<IsfParams> = vec![
        IsfParams {
            levels: 0,
            ..IsfParams::default()
        },
        IsfParams {
            levels: 9,
            ..IsfParams::default()
        },
        IsfParams {
            max_iterations: 0,
            ..IsfParams::default()
        },
        IsfParams {
            epsilon: Real::NAN,
            ..IsfParams::default()
        },
        IsfParams {
            distance_gate_m: -1.0,
            ..IsfParams::default()
        },
        IsfParams {
            min_normal_angle_rad: 4.0,
            ..IsfParams::default()
        },
    ];
    for params in cases {
        assert!(
            isf(&surface, &g, &start, &params).is_err(),
            "{params:?} accepted"
        );
    }
    let nan_start = IsfStart {
        width_m: Real::NAN,
        ..start
    };
    assert!(isf(&surface, &g, &nan_start, &IsfParams::default()).is_err());
}
