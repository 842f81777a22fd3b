//! The planning pipeline on simulated scenes (issue #3's cell): grasps found on a single
//! part, determinism, and lift success of the top-ranked grasp. Bounded for CI; set
//! `GRASP_SIM_LONG=1` for more scenes.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

use grasp_bench::planning::{request_for, scene_config};
use grasp_planner::{ObjectSurface, catalogue, plan};
use grasp_sim::{LiftParams, Preset, SceneConfig, SimScene, generate_scene, lift_test};

fn single_part_scene(part: &str, seed: u64) -> SimScene {
    generate_scene(&scene_config(Preset::Single, seed, &[part.into()])).unwrap()
}

/// Distance from the first part's centre to the nearest bin wall, horizontally.
fn part_to_wall_m(sim: &SimScene) -> f64 {
    let (p, bin) = (&sim.scene.parts[0].position_m, &sim.scene.bin);
    (0..2)
        .map(|i| (p[i] - bin.inner_min_m[i]).min(bin.inner_max_m[i] - p[i]))
        .fold(f64::INFINITY, f64::min)
}

/// Parts lying closer than this to a wall leave the open gripper little room: the 70 mm palm
/// meets the wall and the wall shadows one camera. The single-part tests skip them; the
/// bin-wall tests cover that case.
const AWAY_FROM_WALL_M: f64 = 0.060;

/// Whether `grasp` lifts its part in the sim's physics.
fn lifts(sim: &SimScene, gripper: &grasp_planner::Gripper, grasp: &grasp_planner::Grasp) -> bool {
    lift_test(
        &sim.scene,
        gripper,
        &grasp.scene_from_tool,
        grasp.width_m,
        &LiftParams::default(),
    )
    .unwrap()
    .success
}

fn seeds() -> std::ops::RangeInclusive<u64> {
    if std::env::var_os("GRASP_SIM_LONG").is_some() {
        1..=10
    } else {
        1..=2
    }
}

#[test]
fn a_single_pin_in_the_bin_yields_distinct_lifting_grasps() {
    let gripper = catalogue::builtin("default").unwrap();
    let (mut lifted, mut tried) = (0, 0);
    for seed in seeds() {
        let sim = single_part_scene("pin_d20", seed);
        if part_to_wall_m(&sim) < AWAY_FROM_WALL_M {
            continue;
        }
        let part = &sim.scene.parts[0];
        let surface = ObjectSurface::new(sim.cloud.clone()).unwrap();
        let result = plan(&surface, &gripper, &request_for(&sim.scene.bin, 10, seed)).unwrap();
        assert!(
            result.grasps.len() >= 3,
            "seed {seed}: {} grasps, {:?}",
            result.grasps.len(),
            result.stats
        );
        for g in &result.grasps {
            // Every grasp sits on the pin: the TCP within 6 mm of its axis (the cameras see the
            // upper half only, with millimetre noise, so a fit may settle a few mm aside; a
            // grasp beside the pin or on the floor would be 10 mm or more away).
            let local = part.pose().inverse() * g.scene_from_tool;
            let t = local.translation.vector;
            assert!(
                t.x.hypot(t.y) < 0.006,
                "seed {seed}: grasp {:.1} mm off the pin axis",
                t.x.hypot(t.y) * 1e3
            );
        }
        let top = &result.grasps[0];
        tried += 1;
        lifted += usize::from(lifts(&sim, &gripper, top));
    }
    assert!(tried >= 1, "no scene with the pin away from the walls");
    assert!(
        lifted * 2 >= tried,
        "the top grasp lifted the pin in {lifted} of {tried} scenes"
    );
}

#[test]
fn same_seed_same_grasps_on_a_sim_scene() {
    let gripper = catalogue::builtin("default").unwrap();
    let sim = generate_scene(&SceneConfig::new(Preset::Light, 4)).unwrap();
    let surface = ObjectSurface::new(sim.cloud.clone()).unwrap();
    // More grasps wanted than 60 runs find, so the run budget is what ends the search.
    let request = grasp_planner::PlanRequest {
        max_isf_runs: 60,
        ..request_for(&sim.scene.bin, 100, 4)
    };
    let a = plan(&surface, &gripper, &request).unwrap();
    let b = plan(&surface, &gripper, &request).unwrap();
    assert!(!a.grasps.is_empty(), "{:?}", a.stats);
    assert_eq!(a.grasps, b.grasps);
    assert_eq!(a.stats.isf_runs, 60);
}

#[test]
fn a_single_rod_in_the_bin_yields_ten_distinct_reachable_grasps() {
    // A 60 mm pin lying on the floor holds 2–13 grasps 5 mm / 20° apart for this gripper (a
    // 16 mm pad, fingertips that reach 7.7 mm below the groove centre, only the upper half of
    // the part in view); a 100 mm rod away from the walls holds more than ten.
    let gripper = catalogue::builtin("default").unwrap();
    let robot = grasp_bench::planning::cell_robot();
    let last_seed = if std::env::var_os("GRASP_SIM_LONG").is_some() {
        12
    } else {
        3
    };
    let mut tested = 0;
    for seed in 1..=last_seed {
        let sim = single_part_scene("rod_d20", seed);
        if part_to_wall_m(&sim) < AWAY_FROM_WALL_M {
            continue;
        }
        tested += 1;
        let part = &sim.scene.parts[0];
        let half_length = part.part.dimensions_m["length_m"] / 2.0;
        let surface = ObjectSurface::new(sim.cloud.clone()).unwrap();
        // Twice the default run budget: on a lone part most runs converge onto grasps already
        // found, and ten distinct ones take 300–600 runs.
        let request = grasp_planner::PlanRequest {
            max_isf_runs: 600,
            ..request_for(&sim.scene.bin, 10, seed)
        };
        let result = plan(&surface, &gripper, &request).unwrap();
        assert_eq!(
            result.grasps.len(),
            10,
            "seed {seed}: {} grasps, {:?}",
            result.grasps.len(),
            result.stats
        );
        for (i, g) in result.grasps.iter().enumerate() {
            let local = part.pose().inverse() * g.scene_from_tool;
            let t = local.translation.vector;
            assert!(
                // On the rod: near its axis, the TCP at most 5 mm past an end (the pad half on).
                t.x.hypot(t.y) < 0.006 && t.z.abs() < half_length + 0.005,
                "seed {seed}: grasp {i} off the rod at {:?} mm",
                t * 1e3
            );
            assert!(!robot.inverse(&g.scene_from_tool).is_empty());
            for (j, h) in result.grasps.iter().enumerate().take(i) {
                let apart = (g.scene_from_tool.translation.vector
                    - h.scene_from_tool.translation.vector)
                    .norm();
                let flip = nalgebra::UnitQuaternion::from_axis_angle(
                    &nalgebra::Vector3::z_axis(),
                    std::f64::consts::PI,
                );
                let turned = g
                    .scene_from_tool
                    .rotation
                    .angle_to(&h.scene_from_tool.rotation)
                    .min(
                        g.scene_from_tool
                            .rotation
                            .angle_to(&(h.scene_from_tool.rotation * flip)),
                    );
                assert!(
                    apart > 0.005 || turned > 20f64.to_radians(),
                    "seed {seed}: grasps {j} and {i} are {:.1} mm and {:.1}° apart",
                    apart * 1e3,
                    turned.to_degrees()
                );
            }
        }
        // Collision-free in the sim's own geometry, too: the top grasp goes in without touching.
        let top = &result.grasps[0];
        let outcome = lift_test(
            &sim.scene,
            &gripper,
            &top.scene_from_tool,
            top.width_m,
            &LiftParams::default(),
        )
        .unwrap();
        assert!(
            !matches!(
                outcome.failure,
                Some(grasp_sim::LiftFailure::ApproachCollision { .. })
            ),
            "seed {seed}: {outcome:?}"
        );
    }
    assert!(
        tested >= 2,
        "only {tested} scenes with the rod away from the walls"
    );
}

#[test]
fn the_wide_jaw_lifts_cartons_and_grips_one_lying_flat_by_its_sides() {
    // A 66 × 45 × 25 mm carton alone in the bin, the 85 mm-class jaw straight down. A carton
    // lying flat can only be gripped across its 45 or 66 mm sides; one on its side may be
    // gripped across its 25 mm too. Walls do not matter here: the carton leaves room.
    let gripper = catalogue::builtin("wide85").unwrap();
    let (mut found, mut lifted, mut flat) = (0, 0, 0);
    let seeds = 1..=4;
    for seed in seeds.clone() {
        let sim = single_part_scene("carton_66x45x25", seed);
        let up = sim.scene.parts[0].pose().rotation * nalgebra::Vector3::z();
        let surface = ObjectSurface::new(sim.cloud.clone()).unwrap();
        let result = plan(&surface, &gripper, &request_for(&sim.scene.bin, 10, seed)).unwrap();
        let Some(top) = result.grasps.first() else {
            continue;
        };
        found += 1;
        if up.z.abs() > 30f64.to_radians().cos() {
            flat += 1;
            assert!(
                top.width_m > 0.035,
                "seed {seed}: the carton lies flat and the top grasp closes at {:.1} mm",
                top.width_m * 1e3
            );
        }
        lifted += usize::from(lifts(&sim, &gripper, top));
    }
    // A carton on its side, 25 mm across and 49 mm from a wall (seed 2), gets no grasp yet.
    let scenes = seeds.count();
    assert!(
        found * 4 >= scenes * 3,
        "grasps in {found} of {scenes} scenes"
    );
    assert!(flat >= 1, "no scene with the carton lying flat");
    assert!(
        lifted * 4 >= found * 3,
        "the top grasp lifted the carton in {lifted} of {found} scenes"
    );
}
