//! The sim's acceptance tests: reproducibility, physical plausibility, sensor realism and the
//! lift test in both directions. The heavy-scene check is long in a debug build: it is
//! `#[ignore]`d, and `cargo test -p grasp-sim -- --ignored` runs it.

#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

use grasp_planner::math::{Point3, Vector3, pose_from_axes};
use grasp_sim::io::{read_scene_dir, write_scene_dir};
use grasp_sim::{
    BIN_LABEL, FRICTION, LiftFailure, LiftParams, Preset, Scene, SceneConfig, SceneMesh, SimScene,
    generate_scene, lift_test,
};
use nalgebra::Isometry3;
use parry3d::shape::{ConvexPolyhedron, Cuboid};

fn scene_of(preset: Preset, seed: u64, parts: &[&str]) -> SimScene {
    let mut config = SceneConfig::new(preset, seed);
    if !parts.is_empty() {
        config.templates = parts.iter().map(|s| (*s).to_owned()).collect();
    }
    generate_scene(&config).unwrap()
}

#[test]
fn scenes_repeat_byte_for_byte_from_their_seed() {
    let a = scene_of(Preset::Light, 11, &[]);
    let b = scene_of(Preset::Light, 11, &[]);
    assert_eq!(a.cloud.ply_bytes(), b.cloud.ply_bytes());
    assert_eq!(
        serde_json::to_string(&a.scene).unwrap(),
        serde_json::to_string(&b.scene).unwrap()
    );
    let c = scene_of(Preset::Light, 12, &[]);
    assert_ne!(
        a.cloud.ply_bytes(),
        c.cloud.ply_bytes(),
        "another seed gives another scene"
    );
}

/// Deepest overlap between any two solids (part hulls and bin boxes) of a scene, metres.
fn deepest_penetration(scene: &Scene) -> (f32, String) {
    let mut solids: Vec<(String, Isometry3<f32>, Box<dyn parry3d::shape::Shape>)> = Vec::new();
    for (center, half) in scene.bin.boxes() {
        solids.push((
            "bin".into(),
            Isometry3::translation(center[0] as f32, center[1] as f32, center[2] as f32),
            Box::new(Cuboid::new(
                nalgebra::Vector3::new(half[0], half[1], half[2]).cast(),
            )),
        ));
    }
    for p in &scene.parts {
        for h in &p.part.hulls {
            let pts: Vec<_> = h.iter().map(|v| nalgebra::Point3::from(*v)).collect();
            solids.push((
                format!("part {} ({})", p.id, p.part.name),
                p.pose().cast(),
                Box::new(ConvexPolyhedron::from_convex_hull(&pts).unwrap()),
            ));
        }
    }
    let mut worst = (0.0f32, String::new());
    for i in 0..solids.len() {
        for j in i + 1..solids.len() {
            if solids[i].0 == solids[j].0 {
                continue;
            }
            if let Ok(Some(c)) = parry3d::query::contact(
                &solids[i].1,
                solids[i].2.as_ref(),
                &solids[j].1,
                solids[j].2.as_ref(),
                0.0,
            ) && -c.dist > worst.0
            {
                worst = (-c.dist, format!("{} / {}", solids[i].0, solids[j].0));
            }
        }
    }
    worst
}

fn check_plausible(sim: &SimScene) {
    // Settled parts interpenetrate nothing by more than rapier's contact tolerance.
    let (depth, pair) = deepest_penetration(&sim.scene);
    assert!(depth < 0.003, "{pair} overlap by {:.2} mm", depth * 1e3);
    // Every point lies on a surface within the sensor's (bounded) noise.
    let mesh = SceneMesh::new(&sim.scene.bin, &sim.scene.parts).unwrap();
    let bound = 3.0 * sim.scene.cameras[0].noise.sigma_max_m as f32 + 1e-4;
    let worst = sim
        .cloud
        .points()
        .iter()
        .map(|p| mesh.distance_to_surface(p))
        .fold(0.0f32, f32::max);
    assert!(
        worst <= bound,
        "a point lies {:.2} mm off every surface (bound {:.2} mm)",
        worst * 1e3,
        bound * 1e3
    );
    // Both cameras see the parts, and the clouds carry normals.
    assert!(
        sim.scans
            .iter()
            .all(|s| s.labels.iter().any(|&l| l != BIN_LABEL))
    );
    assert!(
        sim.cloud
            .normals()
            .is_some_and(|n| n.len() == sim.cloud.len())
    );
}

#[test]
fn a_light_scene_is_physically_plausible() {
    let sim = scene_of(Preset::Light, 5, &[]);
    assert!(
        sim.scene.parts.len() >= 4,
        "parts stay in the bin: {}",
        sim.scene.parts.len()
    );
    check_plausible(&sim);
}

#[test]
#[ignore = "long in a debug build (about a minute): run with --ignored"]
fn a_heavy_scene_is_physically_plausible() {
    let sim = scene_of(Preset::Heavy, 7, &[]);
    assert!(sim.scene.parts.len() >= 20);
    check_plausible(&sim);
}

#[test]
fn the_underside_of_a_plate_on_the_floor_is_not_seen() {
    let sim = scene_of(Preset::Single, 2, &["plate_60x40x8"]);
    let placed = &sim.scene.parts[0];
    let pose = placed.pose();
    // The plate rests on one of its faces: the local axis closest to vertical is its "up".
    let up = pose.rotation.inverse() * Vector3::z();
    let k = up.iamax();
    assert!(
        up[k].abs() > 0.99,
        "the plate rests on a face (world up in its frame is {:?})",
        up.as_slice()
    );
    let d = &placed.part.dimensions_m;
    let size = [d["size_x_m"], d["size_y_m"], d["size_z_m"]];
    let (a, b) = ((k + 1) % 3, (k + 2) % 3);
    let (ha, hb, hz) = (size[a] / 2.0, size[b] / 2.0, size[k] / 2.0);
    let margin = 0.003;
    let mut seen_on_top = 0;
    for p in sim.cloud.points() {
        let q = pose.inverse() * grasp_planner::math::to_real(p);
        let inside_footprint = q[a].abs() < ha - margin && q[b].abs() < hb - margin;
        // Height above the bottom face, measured along the plate's own up direction.
        let height = q[k] * up[k].signum() + hz;
        if inside_footprint {
            assert!(
                height > 0.001,
                "a point {height:.4} m above the plate's bottom face, under the plate, was seen"
            );
            if height > 2.0 * hz - 0.003 {
                seen_on_top += 1;
            }
        }
    }
    assert!(
        seen_on_top > 50,
        "the top of the plate is seen ({seen_on_top} points)"
    );
}

/// The scene's first part, a pin, lying on its side: its pose and its axis.
fn lying_pin(scene: &Scene) -> (grasp_planner::math::Pose, Vector3) {
    let pose = scene.parts[0].pose();
    let axis = pose.rotation * Vector3::z();
    assert!(axis.z.abs() < 0.1, "the pin lies on its side: {axis:?}");
    (pose, axis)
}

/// A grasp from straight above across a pin lying on the floor: TCP on its axis, jaw across it.
fn top_grasp_on_pin(scene: &Scene) -> (grasp_planner::math::Pose, f64) {
    let placed = &scene.parts[0];
    let (pose, axis) = lying_pin(scene);
    let jaw = Vector3::z().cross(&axis);
    let centre = Point3::from(pose.translation.vector);
    let tool = pose_from_axes(centre, -Vector3::z(), jaw).unwrap();
    (tool, 2.0 * placed.part.dimensions_m["radius_m"])
}

#[test]
fn a_good_grasp_lifts_and_a_missed_or_weak_one_fails() {
    let sim = scene_of(Preset::Single, 4, &["pin_d20"]);
    let gripper = grasp_planner::catalogue::builtin("default").unwrap();
    let (tool, width) = top_grasp_on_pin(&sim.scene);
    let params = LiftParams::default();

    let good = lift_test(&sim.scene, &gripper, &tool, width, &params).unwrap();
    assert!(good.success, "{:?}", good.failure);
    assert_eq!(good.part, Some(0));
    assert!(
        good.moved_m < 0.01 && good.closed_width_m < width + 0.002,
        "{good:?}"
    );

    // Fingers 5 cm beside the pin close on nothing.
    let beside = nalgebra::Translation3::from(tool.rotation * Vector3::new(0.05, 0.0, 0.0)) * tool;
    let missed = lift_test(&sim.scene, &gripper, &beside, width, &params).unwrap();
    assert!(!missed.success);
    assert!(
        matches!(missed.failure, Some(LiftFailure::NothingGrasped { .. })),
        "{missed:?}"
    );

    // Closing with next to no force lets the pin slip out.
    let weak = lift_test(
        &sim.scene,
        &gripper,
        &tool,
        width,
        &LiftParams {
            grip_force_n: 0.01,
            ..params
        },
    )
    .unwrap();
    assert!(!weak.success);
    assert!(
        matches!(
            weak.failure,
            Some(LiftFailure::Slipped { .. } | LiftFailure::NothingGrasped { .. })
        ),
        "{weak:?}"
    );

    // Coming in too low, the fingers hit the pin on the way down.
    let low = nalgebra::Translation3::new(0.0, 0.0, -0.02) * tool;
    let hit = lift_test(&sim.scene, &gripper, &low, width, &params).unwrap();
    assert!(
        matches!(hit.failure, Some(LiftFailure::ApproachCollision { .. })),
        "{hit:?}"
    );

    // A width the gripper cannot reach is an error, not a failure.
    assert!(lift_test(&sim.scene, &gripper, &tool, 0.05, &params).is_err());
}

/// Contacts are stiff: the flat pads closing with 28 N on the end faces of a pin held
/// lengthwise stop at its faces, whatever height on them they press. (With rapier's default
/// contact springs the pads sank 7.5 mm into each face, and from 3 mm higher they passed
/// through the pin and closed on their end stop.)
#[test]
fn fingers_squeezing_a_part_stop_at_its_faces() {
    let sim = scene_of(Preset::Single, 7, &["pin_d16"]);
    let gripper = grasp_planner::catalogue::builtin("flat").unwrap();
    let placed = &sim.scene.parts[0];
    let (pose, axis) = lying_pin(&sim.scene);
    let length = placed.part.dimensions_m["length_m"];
    let radius = placed.part.dimensions_m["radius_m"];
    assert!(length < gripper.d_max_m() - 0.002, "{length}");
    for above_axis_m in [0.002, 0.005] {
        let centre = Point3::from(pose.translation.vector + Vector3::z() * above_axis_m);
        let tool = pose_from_axes(centre, -Vector3::z(), axis).unwrap();
        let lift = lift_test(&sim.scene, &gripper, &tool, length, &LiftParams::default()).unwrap();
        assert!(lift.success, "{above_axis_m} m above the axis: {lift:?}");
        assert!(
            lift.closed_width_m > length - 0.0005,
            "closed to {} mm on a {} mm pin (r = {} mm), {above_axis_m} m above its axis",
            lift.closed_width_m * 1e3,
            length * 1e3,
            radius * 1e3
        );
    }
}

/// A firm grip holds a part away from its middle: the flat pads across a lying pin 10 and
/// 20 mm from its middle lift it without its turning in the grip. (With rapier's default 4
/// solver iterations it turned by 30° and more, far beyond what the contacts' friction allows.)
#[test]
fn a_firm_grip_off_the_middle_lifts_without_turning() {
    let sim = scene_of(Preset::Single, 4, &["pin_d20"]);
    let gripper = grasp_planner::catalogue::builtin("flat").unwrap();
    let (tool, width) = top_grasp_on_pin(&sim.scene);
    let (_, axis) = lying_pin(&sim.scene);
    for off_m in [0.01, 0.02] {
        let off = nalgebra::Translation3::from(axis * off_m) * tool;
        let lift = lift_test(&sim.scene, &gripper, &off, width, &LiftParams::default()).unwrap();
        assert!(lift.success, "{off_m} m off the middle: {lift:?}");
        assert!(
            lift.rotated_rad < 15f64.to_radians(),
            "{off_m} m off the middle, turned {} deg",
            lift.rotated_rad.to_degrees()
        );
    }
}

/// A grip carries its part by friction: two fingers pressing with `F` hold a part of weight
/// `W` through the lift when `2µF` is well above `W`, and let it slip when `2µF` is below `W`.
/// (With rapier's acceleration-based motor a stalled finger pushed with 2.5 N whatever the
/// bound, and this rod slid out of the flat pads at the default 28 N.)
#[test]
fn the_grip_force_bound_decides_whether_friction_carries_the_part() {
    let sim = scene_of(Preset::Single, 4, &["rod_d20"]);
    let gripper = grasp_planner::catalogue::builtin("flat").unwrap();
    let (tool, width) = top_grasp_on_pin(&sim.scene);
    let weight_n = sim.scene.parts[0].part.mass_kg * 9.81;
    let carrying_n = weight_n / (2.0 * f64::from(FRICTION));
    let params = LiftParams::default();
    assert!(params.grip_force_n > 5.0 * carrying_n, "{carrying_n} N");

    let held = lift_test(&sim.scene, &gripper, &tool, width, &params).unwrap();
    assert!(held.success, "{:?}", held.failure);
    assert!(held.moved_m < 0.005, "{held:?}");

    let weak = LiftParams {
        grip_force_n: 0.5 * carrying_n,
        ..params
    };
    let slipped = lift_test(&sim.scene, &gripper, &tool, width, &weak).unwrap();
    assert!(
        matches!(slipped.failure, Some(LiftFailure::Slipped { .. })),
        "{slipped:?}"
    );
}

#[test]
fn a_scene_dir_round_trips_and_bad_presets_are_named() {
    let sim = scene_of(Preset::Single, 9, &["tube_d24"]);
    let dir = std::env::temp_dir().join(format!("grasp-sim-scene-{}", std::process::id()));
    write_scene_dir(&dir, &sim).unwrap();
    for f in [
        "cloud.ply",
        "cloud_cam0.ply",
        "cloud_cam1.ply",
        "depth.png",
        "depth_jet.png",
        "scene.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} written");
    }
    assert!(
        read_scene_dir(&dir).unwrap() == sim.scene,
        "scene.json reads back to the same scene"
    );
    let png = std::fs::read(dir.join("depth.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(png[24], 16, "the depth image has 16-bit samples");
    let err = "crowded".parse::<Preset>().unwrap_err().to_string();
    assert!(
        err.contains("unknown preset \"crowded\"") && err.contains("single, light or heavy"),
        "{err}"
    );
}
