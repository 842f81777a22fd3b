//! Criterion bench of the learned explorer's steps on a heavy sim bin of 20 mm pins (seed 1,
//! the default gripper, the shipped model): rendering the height map, making the network's
//! input channels, running the network through ort, and the whole explorer set-up (render,
//! network, peaks) as planning pays for it before its first start; then whole plans of
//! N = 10 grasps on the same bin by the learned explorer and by the bandit.
#![allow(missing_docs)] // criterion's macros generate undocumented functions.

use criterion::{Criterion, criterion_group, criterion_main};
use grasp_learned::input::{input_channels, render_scene};
use grasp_learned::{LearnedExplorer, Model, plan_learned};
use grasp_planner::{
    Cancel, ObjectSurface, PlanRequest, catalogue, plan_streaming, plan_with_explorer,
};
use grasp_sim::{Preset, SceneConfig, generate_scene};

fn inference(c: &mut Criterion) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/default.onnx");
    let model = Model::load(&path).expect("the shipped model loads");
    let mut config = SceneConfig::new(Preset::Heavy, 1);
    config.templates = vec!["pin_d20".to_owned()];
    let sim = generate_scene(&config).expect("scene");
    let request = PlanRequest {
        bin: Some(sim.scene.bin.spec()),
        max_isf_runs: 1,
        ..PlanRequest::default()
    };
    let surface = ObjectSurface::new(sim.cloud).expect("surface");
    let gripper = catalogue::builtin("default").expect("built-in");
    let pixel_m = model.info().pixel_m;
    let mut group = c.benchmark_group("learned");
    group.sample_size(20);
    let _ = plan_with_explorer(
        &surface,
        &gripper,
        &request,
        |scene| {
            let map = render_scene(scene, pixel_m).expect("renders");
            eprintln!(
                "height map {} x {} px, {} points",
                map.width_px,
                map.height_px,
                scene.surface.cloud().len()
            );
            group.bench_function("render_height_map", |b| {
                b.iter(|| render_scene(scene, pixel_m));
            });
            group.bench_function("input_channels", |b| {
                b.iter(|| input_channels(&map, model.info().height_scale_m));
            });
            group.bench_function("network", |b| b.iter(|| model.predict(&map)));
            group.bench_function("explorer_set_up", |b| {
                b.iter(|| LearnedExplorer::new(scene, &model));
            });
            LearnedExplorer::new(scene, &model)
        },
        &Cancel::new(),
        &mut |_| true,
    );
    // Whole plans to N = 10 (the default request with the bin), as `grasp-bench plan` times
    // them: the surface is built once, outside the timing.
    let plan = PlanRequest {
        bin: Some(sim.scene.bin.spec()),
        ..PlanRequest::default()
    };
    let grasps = |found: usize| assert_eq!(found, plan.max_grasps, "N grasps on the bin");
    group.bench_function("plan_n10_learned", |b| {
        b.iter(|| {
            let learned = plan_learned(
                &surface,
                &gripper,
                &plan,
                &model,
                &Cancel::new(),
                &mut |_| true,
            )
            .expect("plans");
            grasps(learned.result.grasps.len());
        });
    });
    group.bench_function("plan_n10_baseline", |b| {
        b.iter(|| {
            let result = plan_streaming(&surface, &gripper, &plan, &Cancel::new(), &mut |_| true)
                .expect("plans");
            grasps(result.grasps.len());
        });
    });
    group.finish();
}

criterion_group!(benches, inference);
criterion_main!(benches);
