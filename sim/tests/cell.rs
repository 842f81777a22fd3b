//! The stateful cell: a pick moved step by step lifts the part in physics, dropping it outside
//! the bin takes it out of the cell, and the next scan no longer sees it; closing beside the
//! part holds nothing.

#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

use grasp_planner::math::{Point3, Pose, Vector3, pose_from_axes};
use grasp_sim::{BIN_LABEL, Preset, SceneConfig, SimCell, generate_scene};
use nalgebra::Translation3;

/// A single pin on the floor and a top grasp across it: `(cell, grasp pose, width)`.
fn cell_with_a_pin() -> (SimCell, Pose, f64) {
    let mut config = SceneConfig::new(Preset::Single, 4);
    config.templates = vec!["pin_d20".into()];
    // Quarter-resolution cameras: the scans only need to see the part or not.
    for camera in &mut config.cameras {
        let i = &mut camera.intrinsics;
        (i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, i.cy_px) =
            (160, 128, 225.0, 225.0, 80.0, 64.0);
    }
    let sim = generate_scene(&config).unwrap();
    let placed = &sim.scene.parts[0];
    let pose = placed.pose();
    let axis = pose.rotation * Vector3::z();
    let jaw = Vector3::z().cross(&axis);
    let tool = pose_from_axes(Point3::from(pose.translation.vector), -Vector3::z(), jaw).unwrap();
    let width = 2.0 * placed.part.dimensions_m["radius_m"];
    let gripper = grasp_planner::catalogue::builtin("default").unwrap();
    let home = Translation3::new(0.0, 0.0, 0.3) * tool;
    (SimCell::new(&sim.scene, gripper, &home), tool, width)
}

fn above(pose: &Pose, dz: f64) -> Pose {
    Translation3::new(0.0, 0.0, dz) * pose
}

#[test]
fn a_pick_lifts_the_part_and_the_next_scan_sees_the_bin_without_it() {
    let (mut cell, tool, width) = cell_with_a_pin();
    let (_, before) = cell.scan().unwrap();
    assert!(!before.is_empty());

    cell.move_tool(&[above(&tool, 0.05), tool]);
    let closed = cell.set_jaw(0.0, 0.05, 28.0);
    assert_eq!(closed.held_part, Some(0), "{closed:?}");
    assert!(
        (closed.width_m - width).abs() < 0.003,
        "closed at {} on a {} mm pin",
        closed.width_m * 1e3,
        width * 1e3
    );

    // Lift and carry it out of the bin: it stays between the fingers.
    let lifted = above(&tool, 0.25);
    let drop = Translation3::new(0.0, -0.45, 0.0) * lifted;
    cell.move_tool(&[lifted, drop]);
    assert_eq!(cell.jaw().held_part, Some(0), "the pin slipped on the way");
    assert_eq!(cell.parts_left(), 1);

    // Released outside the bin, it leaves the cell.
    let open = cell.set_jaw(cell.gripper().d_max_m(), 0.1, 28.0);
    assert_eq!(open.held_part, None);
    assert_eq!(cell.removed_parts(), &[0]);
    assert_eq!(cell.parts_left(), 0);
    assert!(cell.scene().parts.is_empty());

    // The next scan sees only the bin.
    let (scans, after) = cell.scan().unwrap();
    assert!(!scans.is_empty() && !after.is_empty());
    for scan in &scans {
        assert!(!scan.labels.is_empty());
        assert!(scan.labels.iter().all(|l| *l == BIN_LABEL));
    }
}

#[test]
fn closing_beside_the_part_holds_nothing_and_leaves_it_in_the_bin() {
    let (mut cell, tool, _) = cell_with_a_pin();
    let beside = Translation3::from(tool.rotation * Vector3::new(0.05, 0.0, 0.0)) * tool;
    cell.move_tool(&[above(&beside, 0.05), beside]);
    let closed = cell.set_jaw(0.0, 0.05, 28.0);
    assert_eq!(closed.held_part, None);
    assert!(
        closed.width_m < cell.gripper().d_min_m() + 0.001,
        "{closed:?}"
    );
    cell.move_tool(&[above(&beside, 0.2)]);
    assert_eq!(cell.parts_left(), 1);
    assert_eq!(cell.scene().parts.len(), 1);
}

#[test]
fn the_protocols_pick_lifts_the_part_out_and_parks_the_hand() {
    let (mut cell, tool, width) = cell_with_a_pin();
    let home = cell.tool_pose();
    let outcome = cell
        .pick(&tool, width, &grasp_sim::LiftParams::default())
        .unwrap();
    assert!(outcome.success, "{:?}", outcome.failure);
    assert_eq!(outcome.part, Some(0));
    assert_eq!(cell.removed_parts(), &[0]);
    assert_eq!(cell.parts_left(), 0);
    assert_eq!(cell.tool_pose(), home);
    let (_, after) = cell.scan().unwrap();
    assert!(
        after.is_empty() || cell.scene().parts.is_empty(),
        "the lifted pin is gone"
    );
}

#[test]
fn a_pick_that_would_touch_the_part_on_the_way_fails_and_moves_nothing() {
    let (mut cell, tool, width) = cell_with_a_pin();
    let before = cell.scene();
    // 12 mm lower: the fingertips would come down onto the pin's top.
    let low = above(&tool, -0.012);
    let outcome = cell
        .pick(&low, width, &grasp_sim::LiftParams::default())
        .unwrap();
    assert!(
        matches!(
            outcome.failure,
            Some(grasp_sim::LiftFailure::ApproachCollision { .. })
        ),
        "{outcome:?}"
    );
    assert_eq!(cell.parts_left(), 1);
    assert_eq!(cell.scene().parts, before.parts, "nothing moved");
    // An impossible width is refused before anything moves.
    assert!(
        cell.pick(&tool, 1.0, &grasp_sim::LiftParams::default())
            .is_err()
    );
}

#[test]
fn a_pick_that_closes_on_nothing_leaves_the_part_in_the_bin() {
    let (mut cell, tool, width) = cell_with_a_pin();
    // 6 cm beside the pin, above the floor: nothing between the fingers.
    let beside = Translation3::new(0.06, 0.06, 0.0) * tool;
    let outcome = cell
        .pick(&beside, width, &grasp_sim::LiftParams::default())
        .unwrap();
    assert!(
        matches!(
            outcome.failure,
            Some(grasp_sim::LiftFailure::NothingGrasped { .. })
        ),
        "{outcome:?}"
    );
    assert_eq!(cell.parts_left(), 1);
    assert!(cell.removed_parts().is_empty());
}
