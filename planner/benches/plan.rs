//! Criterion bench of the planning pipeline: N = 10 grasps on three synthetic 20 mm pins
//! lying on the floor of a declared bin (only their upper halves in view), a fixed seed.
#![allow(missing_docs)] // criterion's macros generate undocumented functions.

use criterion::{Criterion, criterion_group, criterion_main};
use grasp_planner::math::Pose;
use grasp_planner::{BinSpec, ObjectSurface, PlanRequest, catalogue, plan, synthetic};

fn pins_in_a_bin() -> ObjectSurface {
    let mut cloud = synthetic::plane(0.15, 0.0, 0.002);
    for (x, y) in [(-0.06, 0.0), (0.0, 0.02), (0.06, -0.03)] {
        let pin = synthetic::cylinder(0.010, 0.07, 0.001, true);
        let normals = pin.normals().expect("synthetic normals");
        let top: Vec<usize> = (0..pin.len()).filter(|&i| normals[i].z > -0.2).collect();
        cloud.extend(&synthetic::transformed(
            &pin.select(&top),
            &Pose::translation(x, y, 0.010),
        ));
    }
    ObjectSurface::new(cloud).expect("cloud has normals")
}

fn planning(c: &mut Criterion) {
    let surface = pins_in_a_bin();
    let gripper = catalogue::builtin("default").expect("built-in");
    let request = PlanRequest {
        bin: Some(BinSpec {
            inner_min_m: [-0.15, -0.15, 0.0],
            inner_max_m: [0.15, 0.15, 0.10],
            wall_thickness_m: 0.01,
        }),
        seed: 7,
        ..PlanRequest::default()
    };
    let mut group = c.benchmark_group("plan");
    group.sample_size(20);
    group.measurement_time(std::time::Duration::from_secs(10));
    group.bench_function("plan_10_grasps_three_pins", |b| {
        b.iter(|| plan(&surface, &gripper, std::hint::black_box(&request)));
    });
    group.finish();
}

criterion_group!(benches, planning);
criterion_main!(benches);
