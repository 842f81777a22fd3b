//! The learned explorer's bounds, with the shipped default model: a deadline already past
//! when the scene is ready leaves rendering and inference undone (the bandit gets whatever
//! time there is), and a region too large for the network's input is planned by the bandit
//! alone, the plan saying why (an `Ok` plan, not an error).

use std::time::Instant;

use grasp_learned::{LearnedExplorer, Model, ModelError, plan_learned};
use grasp_planner::math::Pose;
use grasp_planner::{Cancel, ObjectSurface, PlanRequest, PointCloud, catalogue, synthetic};

fn shipped_model() -> Model {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
    Model::load(&path).expect("the shipped model loads")
}

/// A 20 mm pin lying on a square floor of half-size `half_m`.
fn pin_on_floor(half_m: f64) -> ObjectSurface {
    let mut cloud: PointCloud = synthetic::plane(half_m, 0.0, 0.004);
    let lying = Pose::from_parts(
        nalgebra::Translation3::new(0.0, 0.0, 0.010),
        nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::y_axis(),
            std::f64::consts::FRAC_PI_2,
        ),
    );
    let pin = synthetic::cylinder(0.010, 0.08, 0.0015, false);
    cloud.extend(&synthetic::transformed(&pin, &lying));
    ObjectSurface::new(cloud).expect("surface")
}

/// Plans `request` on `surface` with the default gripper and `model`.
fn plan_default(
    surface: &ObjectSurface,
    request: &PlanRequest,
    model: &Model,
) -> grasp_learned::LearnedPlan {
    let gripper = catalogue::builtin("default").expect("built-in");
    plan_learned(
        surface,
        &gripper,
        request,
        model,
        &Cancel::new(),
        &mut |_| true,
    )
    .expect("plans (the bandit alone if the model cannot)")
}

/// Plans with the learned explorer, returning how many peaks it found.
fn peaks_found(surface: &ObjectSurface, cancel: &Cancel) -> Option<usize> {
    let gripper = catalogue::builtin("default").expect("built-in");
    let model = shipped_model();
    let mut peaks = None;
    let request = PlanRequest {
        max_isf_runs: 8,
        ..PlanRequest::default()
    };
    let _ = grasp_planner::plan_with_explorer(
        surface,
        &gripper,
        &request,
        |scene| {
            let explorer = LearnedExplorer::new(scene, &model);
            assert!(
                explorer.model_error().is_none(),
                "{:?}",
                explorer.model_error()
            );
            peaks = Some(explorer.peaks().len());
            explorer
        },
        cancel,
        &mut |_| true,
    );
    peaks
}

#[test]
fn a_deadline_past_before_inference_leaves_it_undone() {
    let surface = pin_on_floor(0.1);
    // With time: the model finds peaks on the pin.
    let with_time = peaks_found(&surface, &Cancel::new());
    assert!(with_time.is_some_and(|n| n > 0), "{with_time:?}");
    // Past the deadline once the scene is ready: neither rendered nor run.
    let past = peaks_found(&surface, &Cancel::with_deadline(Some(Instant::now())));
    assert_eq!(past, Some(0));
}

#[test]
fn a_region_too_large_for_the_network_is_left_to_the_bandit() {
    // 1.2 m across at the model's 2.7 mm pixel: some 450 × 450 pixels, over the limit.
    let surface = pin_on_floor(0.6);
    let request = PlanRequest {
        max_isf_runs: 8,
        ..PlanRequest::default()
    };
    let plan = plan_default(&surface, &request, &shipped_model());
    match &plan.model_error {
        Some(ModelError::Scene(why)) => {
            assert!(why.contains("more than the limit of 102400"), "{why}");
        }
        other => panic!("expected the region refused, got {other:?}"),
    }
}

/// The same request gets the same grasps from the learned explorer in pools of one and two
/// threads: the network's strips and the starts read in parallel change how the work is
/// spread, not what it gives.
#[test]
fn same_request_same_learned_grasps_in_pools_of_one_and_two_threads() {
    let mut cloud: PointCloud = synthetic::plane(0.12, 0.0, 0.003);
    for (x, y, turn) in [(-0.05, 0.0, 0.0), (0.0, 0.04, 0.6), (0.05, -0.03, 1.2)] {
        let lying = Pose::from_parts(
            nalgebra::Translation3::new(x, y, 0.010),
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), turn)
                * nalgebra::UnitQuaternion::from_axis_angle(
                    &nalgebra::Vector3::y_axis(),
                    std::f64::consts::FRAC_PI_2,
                ),
        );
        let pin = synthetic::cylinder(0.010, 0.07, 0.0015, false);
        cloud.extend(&synthetic::transformed(&pin, &lying));
    }
    let surface = ObjectSurface::new(cloud).expect("surface");
    let model = shipped_model();
    let request = PlanRequest {
        max_grasps: 6,
        max_isf_runs: 40,
        seed: 3,
        ..PlanRequest::default()
    };
    let plan_in = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| plan_default(&surface, &request, &model))
    };
    let (one, two) = (plan_in(1), plan_in(2));
    assert!(one.model_error.is_none(), "{:?}", one.model_error);
    assert!(!one.result.grasps.is_empty(), "no grasp on three pins");
    assert_eq!(one.result.grasps, two.result.grasps);
    assert_eq!(one.result.stats.isf_runs, two.result.stats.isf_runs);
}
