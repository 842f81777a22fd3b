//! Grippers other than the one the planner was first tuned on: the wide flat-pad jaw on parts
//! lying flat and on their side, a part wider than the stroke, the clearance kept by the palm,
//! and grasps that stay clear under the robot's execution error.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

mod common;

use common::{bin, seen_from_above};
use grasp_planner::collision::{ExecutionError, GripperGeometry, Hit, Obstacles, Pick};
use grasp_planner::math::{Pose, Real, Rotation, Vector3, pose_from_axes};
use grasp_planner::{
    Grasp, ObjectSurface, PlanRequest, PlanStop, PointCloud, catalogue, plan, synthetic,
};
use rand::{Rng, SeedableRng};

fn scene(part: &PointCloud, at: &Pose) -> ObjectSurface {
    let mut cloud = synthetic::plane(0.15, 0.0, 0.002);
    let keep: Vec<usize> = (0..cloud.len())
        .filter(|&i| cloud.points()[i].y.abs() <= 0.10)
        .collect();
    cloud = cloud.select(&keep);
    cloud.extend(&synthetic::transformed(&seen_from_above(part), at));
    ObjectSurface::new(cloud).unwrap()
}

/// A box of `size_m` resting on the floor, turned `yaw_rad` about z.
fn box_on_floor(size_m: [Real; 3], yaw_rad: Real, spacing_m: Real) -> ObjectSurface {
    let half = size_m.map(|s| s / 2.0);
    let at = Pose::from_parts(
        nalgebra::Translation3::new(0.01, -0.005, half[2]),
        Rotation::from_axis_angle(&Vector3::z_axis(), yaw_rad),
    );
    scene(&synthetic::cuboid(half, spacing_m), &at)
}

fn request() -> PlanRequest {
    PlanRequest {
        bin: Some(bin()),
        seed: 3,
        max_grasps: 5,
        ..PlanRequest::default()
    }
}

fn widths(grasps: &[Grasp]) -> Vec<Real> {
    grasps.iter().map(|g| g.width_m).collect()
}

#[test]
fn the_wide_jaw_grasps_a_box_lying_flat() {
    // 60 × 40 mm, 20 mm high: the jaw closes across 40 or 60 mm with its pads on the sides.
    let surface = box_on_floor([0.060, 0.040, 0.020], 0.4, 0.0015);
    let g = catalogue::builtin("wide85").unwrap();
    let result = plan(&surface, &g, &request()).unwrap();
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    for w in widths(&result.grasps) {
        assert!(
            (w - 0.040).abs() < 0.004 || (w - 0.060).abs() < 0.004,
            "width {w} m is neither side of the box: {:?}",
            widths(&result.grasps)
        );
    }
    // The pads (20 mm tall, centred on the TCP) on the box's sides: their lower edge at least
    // 5 mm below its top, the fingertips (at the pads' lower edge) above the floor.
    for grasp in &result.grasps {
        let pad_bottom = grasp.scene_from_tool.translation.z - 0.010;
        assert!(
            (0.0..=0.015).contains(&pad_bottom),
            "pads' lower edge at z = {pad_bottom} m"
        );
    }
}

#[test]
fn the_wide_jaw_grasps_a_cylinder_on_its_side() {
    let cylinder = synthetic::cylinder(0.015, 0.090, 0.0015, true);
    // Lying along y on the floor.
    let at = Pose::from_parts(
        nalgebra::Translation3::new(0.0, 0.0, 0.015),
        Rotation::from_axis_angle(&Vector3::x_axis(), 0.0),
    );
    let surface = scene(&cylinder, &at);
    let g = catalogue::builtin("wide85").unwrap();
    let result = plan(&surface, &g, &request()).unwrap();
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    for w in widths(&result.grasps) {
        assert!((w - 0.030).abs() < 0.004, "{:?}", widths(&result.grasps));
    }
}

#[test]
fn a_part_wider_than_the_stroke_every_way_is_given_up_without_fitting() {
    // 120 × 100 mm against the flat jaw's 50 mm: no grasp, and most anchors are refused
    // before ISF runs (only its 10 mm rims can be read as narrow).
    let surface = box_on_floor([0.120, 0.100, 0.010], 0.0, 0.002);
    let g = catalogue::builtin("flat").unwrap();
    let result = plan(&surface, &g, &request()).unwrap();
    assert!(result.grasps.is_empty(), "{:?}", widths(&result.grasps));
    assert!(
        result.stats.isf_runs < PlanRequest::default().max_isf_runs / 2,
        "{:?}",
        result.stats
    );
    assert_eq!(result.stats.stop, PlanStop::Exhausted, "{:?}", result.stats);
}

#[test]
fn a_fin_thinner_than_the_jaw_closes_is_not_grasped_on_the_jaws_end_stop() {
    // 3 mm thick, 40 mm long, 25 mm tall, standing on the floor, against the flat jaw's 5 mm
    // minimum: the fingers would meet its faces only with the jaw on its stop, squeezing
    // nothing.
    let surface = box_on_floor([0.003, 0.040, 0.025], 0.3, 0.001);
    let g = catalogue::builtin("flat").unwrap();
    let result = plan(&surface, &g, &request()).unwrap();
    // Grasps remain: across its 40 mm length, between its end faces.
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    for w in widths(&result.grasps) {
        assert!(w > g.d_min_m() + 1e-4, "{:?}", widths(&result.grasps));
    }
}

/// The wide jaw's grasp across the 40 mm side of a 60 mm-tall box standing on the floor,
/// its TCP `palm_gap_m` plus 40 mm (the palm's underside) below the box's top.
fn palm_over_a_tall_box(palm_gap_m: Real) -> (ObjectSurface, Pick) {
    let surface = box_on_floor([0.060, 0.040, 0.060], 0.0, 0.0015);
    let tcp_z = 0.060 + palm_gap_m - 0.040;
    let pose = pose_from_axes(
        nalgebra::Point3::new(0.01, -0.005, tcp_z),
        -Vector3::z(),
        Vector3::y(),
    )
    .unwrap();
    let pick = Pick {
        scene_from_tool: pose,
        open_width_m: 0.050,
        contact_width_m: 0.040,
        pregrasp_offset_m: 0.05,
    };
    (surface, pick)
}

fn obstacles(surface: &ObjectSurface, clearance_m: Real, error: ExecutionError) -> Obstacles<'_> {
    Obstacles {
        cloud: surface.cloud().points(),
        index: surface.index(),
        bin: None,
        bin_margin_m: clearance_m,
        max_points: 3,
        approach_clearance_m: clearance_m,
        execution_error: error,
    }
}

#[test]
fn a_palm_that_would_touch_the_parts_top_is_rejected() {
    let geometry = GripperGeometry::new(&catalogue::builtin("wide85").unwrap());
    // 1 mm above the top: clear without a clearance, too close with the default 2 mm.
    let (surface, pick) = palm_over_a_tall_box(0.001);
    let none = ExecutionError::default();
    assert_eq!(
        geometry.check_pick(&pick, &obstacles(&surface, 0.0, none)),
        Ok(())
    );
    let default = PlanRequest::default().clearance_m;
    assert!(matches!(
        geometry.check_pick(&pick, &obstacles(&surface, default, none)),
        Err(Hit::Cloud { .. })
    ));
    // 3 mm above: clear with it.
    let (surface, pick) = palm_over_a_tall_box(0.003);
    assert_eq!(
        geometry.check_pick(&pick, &obstacles(&surface, default, none)),
        Ok(())
    );
}

/// `pose` moved by a random error within `error`: a translation of at most `position_m` and
/// a turn of at most `angle_rad` about an axis through the TCP.
fn perturbed(pose: &Pose, error: &ExecutionError, rng: &mut impl Rng) -> Pose {
    let unit = |rng: &mut dyn rand::RngCore| {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        v.try_normalize(1e-9).unwrap_or_else(Vector3::x)
    };
    let shift = unit(rng) * error.position_m * rng.random_range(0.0..=1.0);
    let turn = Rotation::from_axis_angle(
        &nalgebra::Unit::new_normalize(unit(rng)),
        error.angle_rad * rng.random_range(0.0..=1.0),
    );
    let mut moved = *pose;
    moved.rotation = turn * pose.rotation;
    moved.translation.vector += shift;
    moved
}

#[test]
fn a_grasp_planned_with_an_execution_error_stays_clear_under_it() {
    let surface = box_on_floor([0.060, 0.040, 0.020], 0.4, 0.0015);
    let g = catalogue::builtin("wide85").unwrap();
    let error = ExecutionError {
        position_m: 0.003,
        angle_rad: 3f64.to_radians(),
    };
    let request = PlanRequest {
        execution_error: error,
        ..request()
    };
    let result = plan(&surface, &g, &request).unwrap();
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    let geometry = GripperGeometry::new(&g);
    // Only the box: the floor is the declared bin's, checked as a box.
    let points = surface.cloud().points();
    let off_floor: Vec<usize> = (0..points.len())
        .filter(|&i| points[i].z >= 0.001)
        .collect();
    let box_only = surface.select(&off_floor);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut checked = 0;
    for grasp in &result.grasps {
        for _ in 0..40 {
            // The approach as executed: the open jaw down to the perturbed grasp pose (the
            // closing then centres the part, whatever the error).
            let pick = Pick {
                scene_from_tool: perturbed(&grasp.scene_from_tool, &error, &mut rng),
                open_width_m: grasp.open_width_m,
                contact_width_m: grasp.open_width_m,
                pregrasp_offset_m: request.pregrasp_offset_m,
            };
            let obstacles = Obstacles {
                bin: request.bin.as_ref(),
                ..obstacles(&box_only, 0.0, ExecutionError::default())
            };
            assert_eq!(geometry.check_pick(&pick, &obstacles), Ok(()), "{grasp:?}");
            checked += 1;
        }
    }
    assert!(checked > 0);
}
