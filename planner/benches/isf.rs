//! Criterion benches of the ISF kernels: KD-tree build and query, one ISF run.
#![allow(missing_docs)] // criterion's macros generate undocumented functions.

use criterion::{Criterion, criterion_group, criterion_main};
use grasp_planner::kdtree::PointIndex;
use grasp_planner::math::{Point3, Vector3, perturbed, pose_from_axes};
use grasp_planner::{IsfParams, IsfStart, ObjectSurface, catalogue, isf, synthetic};

fn kernels(c: &mut Criterion) {
    let pin = synthetic::cylinder(0.010, 0.07, 0.0003, true);
    let big: Vec<nalgebra::Point3<f32>> = (0..200_000u32)
        .map(|i| {
            nalgebra::Point3::new(
                (i % 500) as f32 * 1e-3,
                (i / 500) as f32 * 1e-3,
                (i % 7) as f32 * 1e-4,
            )
        })
        .collect();
    c.bench_function("kdtree_build_200k", |b| {
        b.iter(|| PointIndex::build(std::hint::black_box(&big)));
    });
    let index = PointIndex::build(pin.points());
    let q = nalgebra::Point3::new(0.011f32, 0.002, 0.001);
    c.bench_function("kdtree_nearest_50k", |b| {
        b.iter(|| index.nearest(std::hint::black_box(&q)));
    });

    let gripper = catalogue::builtin("default").expect("built-in");
    let surface = ObjectSurface::new(pin).expect("cloud has normals");
    let truth = pose_from_axes(Point3::origin(), -Vector3::z(), Vector3::x()).expect("axes");
    let start = IsfStart {
        scene_from_tool: perturbed(
            &truth,
            Vector3::new(0.004, 0.003, -0.003),
            Vector3::new(0.1, 0.15, -0.1),
        ),
        width_m: 0.025,
    };
    let params = IsfParams::default();
    c.bench_function("isf_run_pin_50k", |b| {
        b.iter(|| isf(&surface, &gripper, std::hint::black_box(&start), &params));
    });
}

criterion_group!(benches, kernels);
criterion_main!(benches);
