//! The learned explorer's bounds, with the shipped default model: a deadline already past
//! when the scene is ready leaves rendering and inference undone (the bandit gets whatever
//! time there is), and a region too large for the network's input is planned by the bandit
//! alone, the plan saying why (an `Ok` plan, not an error). At the peaks the model is sure of,
//! its starts are the model's own jaw, opening and TCP; at the others they read the part.
//! Rounding the map's size changes no output over the region.

use std::time::Instant;

use grasp_learned::model::ModelInfo;
use grasp_learned::net::Fcn;
use grasp_learned::{LearnedExplorer, Model, ModelError, plan_learned};
use grasp_planner::math::Pose;
use grasp_planner::plan::{start_below, start_near};
use grasp_planner::{
    Cancel, Explorer, ObjectSurface, PlanRequest, PointCloud, catalogue, synthetic,
};

fn shipped_path() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx")
}

fn shipped_model() -> Model {
    Model::load(&shipped_path()).expect("the shipped model loads")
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

/// The shipped model with every start-quality logit lowered by `by`: the same places and jaws,
/// less sure of them.
fn less_sure(by: f32) -> Model {
    let bytes = std::fs::read(shipped_path()).expect("the shipped model");
    let info = ModelInfo::from_onnx(&bytes).expect("its metadata");
    let mut net = Fcn::from_onnx(&bytes).expect("an explorer network");
    let last = net.layers.last_mut().expect("layers");
    // Output channel 0 is the quality's logit.
    last.bias[0] -= by;
    Model::from_bytes(&net.to_onnx(&info)).expect("loads")
}

/// A light sim bin of 20 mm pins (held-out seed 1), the kind of scene the shipped model was
/// trained on, and a request with its bin declared.
fn light_pin_bin() -> (ObjectSurface, PlanRequest) {
    let mut config = grasp_sim::SceneConfig::new(grasp_sim::Preset::Light, 1);
    config.templates = vec!["pin_d20".to_owned()];
    let sim = grasp_sim::generate_scene(&config).expect("scene");
    let request = PlanRequest {
        bin: Some(sim.scene.bin.spec()),
        max_isf_runs: 4,
        ..PlanRequest::default()
    };
    (ObjectSurface::new(sim.cloud).expect("surface"), request)
}

/// The first learned starts on `surface` by `model`, each checked to be the start its peak's
/// quality calls for, with the model's jaw direction; how many peaks were trusted and how
/// many read.
fn check_learned_starts(
    surface: &ObjectSurface,
    request: &PlanRequest,
    model: &Model,
) -> (usize, usize) {
    let gripper = catalogue::builtin("default").expect("built-in");
    let (mut trusted, mut read) = (0, 0);
    grasp_planner::plan_with_explorer(
        surface,
        &gripper,
        request,
        |scene| {
            let mut explorer = LearnedExplorer::new(scene, model);
            let mut starts = Vec::new();
            explorer.propose(scene, &[], 4, &mut starts);
            assert!(!starts.is_empty(), "the model proposes starts on the pins");
            let points = scene.surface.cloud().points();
            let approach = scene.request.approach.direction;
            for start in &starts {
                assert_eq!(start.source, grasp_learned::explorer::SOURCE);
                let peak = explorer.peaks()[start.arm];
                let expected = if peak.quality >= LearnedExplorer::TRUSTED_QUALITY {
                    trusted += 1;
                    // The model's jaw and opening, the TCP straight below the peak.
                    let top = points[peak.point].cast::<f64>();
                    start_below(&gripper, top, approach, peak.jaw, peak.width_m)
                } else {
                    read += 1;
                    start_near(scene, peak.point, approach, &mut Vec::new(), |_| peak.jaw)
                        .expect("the part is read")
                };
                assert_eq!(start.start, expected, "quality {}", peak.quality);
                let jaw = start.start.scene_from_tool.rotation * gripper.jaw_axis();
                assert!(
                    jaw.cross(&peak.jaw).norm() < 1e-9,
                    "the model's jaw direction"
                );
            }
            explorer
        },
        &Cancel::new(),
        &mut |_| true,
    )
    .expect("plans");
    (trusted, read)
}

#[test]
fn sure_peaks_start_with_the_models_jaw_and_unsure_ones_read_the_part() {
    let (surface, request) = light_pin_bin();
    // The shipped model is sure of the pins: its own jaw, opening and TCP.
    let (trusted, read) = check_learned_starts(&surface, &request, &shipped_model());
    assert!(trusted > 0 && read == 0, "{trusted} trusted, {read} read");
    // Made unsure of the same places (logits 5 lower: 0.99 becomes 0.40), it reads the parts.
    let (trusted, read) = check_learned_starts(&surface, &request, &less_sure(5.0));
    assert!(trusted == 0 && read > 0, "{trusted} trusted, {read} read");
}

/// The same request gets the same grasps from the learned explorer in pools of one and two
/// threads: the network's strips run in parallel change how the work is spread, not what it
/// gives.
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

/// Rounding the height map's size up to [`SIZE_STEP_PX`] adds only empty pixels beyond the
/// border: the network's maps over every seen pixel are those of the map as framed.
#[test]
fn rounding_the_map_size_changes_no_output_over_the_region() {
    use grasp_learned::input::{BORDER_PX, MAX_PIXELS, SIZE_STEP_PX};
    let surface = pin_on_floor(0.037);
    let model = shipped_model();
    let all: Vec<usize> = (0..surface.cloud().len()).collect();
    let down = -nalgebra::Vector3::z();
    let render = |step: u32| {
        grasp_planner::render::render_height_map(
            surface.cloud(),
            &all,
            &down,
            &grasp_planner::render::Framing {
                pixel_m: model.info().pixel_m,
                border_px: BORDER_PX,
                size_step_px: step,
                max_pixels: MAX_PIXELS,
            },
        )
        .expect("renders")
    };
    let (framed, rounded) = (render(1), render(SIZE_STEP_PX));
    assert!(
        framed.width_px % SIZE_STEP_PX != 0 && framed.height_px % SIZE_STEP_PX != 0,
        "the scene must need rounding both ways: {} × {}",
        framed.width_px,
        framed.height_px
    );
    assert_eq!(
        rounded.width_px,
        framed.width_px.next_multiple_of(SIZE_STEP_PX)
    );
    assert_eq!(
        rounded.height_px,
        framed.height_px.next_multiple_of(SIZE_STEP_PX)
    );
    let (a, b) = (
        model.predict(&framed).expect("runs"),
        model.predict(&rounded).expect("runs"),
    );
    let mut compared = 0;
    for v in 0..framed.height_px {
        for u in 0..framed.width_px {
            let i = (v * framed.width_px + u) as usize;
            let j = (v * rounded.width_px + u) as usize;
            assert_eq!(framed.point[i], rounded.point[j], "pixel ({u}, {v})");
            if framed.point[i] == u32::MAX {
                continue;
            }
            compared += 1;
            // Angles as jaw directions (modulo half a turn), so a wrap at ±90° is no difference.
            for (name, difference) in [
                ("quality", a.quality[i] - b.quality[j]),
                ("angle", (a.angle_rad(i) - b.angle_rad(j)).sin()),
                ("width", a.width_fraction(i) - b.width_fraction(j)),
            ] {
                assert!(
                    difference.abs() < 1e-4,
                    "{name} at ({u}, {v}): {difference}"
                );
            }
        }
    }
    assert!(compared > 100, "{compared} seen pixels compared");
}
