//! The planning pipeline on simulated scenes (issue #3's cell): grasps found on a single
//! part, determinism, and lift success of the top-ranked grasp. Bounded for CI; set
//! `GRASP_SIM_LONG=1` for more scenes.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

use grasp_bench::planning::request_for;
use grasp_planner::{ObjectSurface, catalogue, plan};
use grasp_sim::{LiftParams, Preset, SceneConfig, SimScene, generate_scene, lift_test};

fn pin_scene(seed: u64) -> SimScene {
    let mut config = SceneConfig::new(Preset::Single, seed);
    config.templates = vec!["pin_d20".into()];
    generate_scene(&config).unwrap()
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
        let sim = pin_scene(seed);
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
        lifted += usize::from(
            lift_test(
                &sim.scene,
                &gripper,
                &top.scene_from_tool,
                top.width_m,
                &LiftParams::default(),
            )
            .unwrap()
            .success,
        );
    }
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
    let request = grasp_planner::PlanRequest {
        max_isf_runs: 60,
        ..request_for(&sim.scene.bin, 10, 4)
    };
    let a = plan(&surface, &gripper, &request).unwrap();
    let b = plan(&surface, &gripper, &request).unwrap();
    assert_eq!(a.grasps, b.grasps);
    assert_eq!(a.stats.isf_runs, 60);
}
