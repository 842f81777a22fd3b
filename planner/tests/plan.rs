//! The planning pipeline on synthetic scenes: grasps found, collisions and reach enforced,
//! bad requests refused, determinism.
#![allow(clippy::unwrap_used)] // Test fixtures: a failed unwrap is a failed test.

mod common;

use common::{bin, seen_from_above, top_down};
use grasp_planner::collision::{ExecutionError, GripperGeometry, Hit, Obstacles, Pick};
use grasp_planner::math::{Pose, Real, Vector3};
use grasp_planner::reach::RobotModel;
use grasp_planner::{
    Aabb, ApproachConstraint, BinSpec, Cancel, Grasp, IsfParams, IsfStart, Mode, ObjectSurface,
    PlanError, PlanRequest, PlanStop, PointCloud, StopReason, catalogue, plan, synthetic,
};

/// A 20 mm pin lying along `y` at `(x, y)` on the floor.
fn pin_at(x: Real, y: Real, length_m: Real) -> PointCloud {
    let pin = synthetic::cylinder(0.010, length_m, 0.001, true);
    synthetic::transformed(&seen_from_above(&pin), &Pose::translation(x, y, 0.010))
}

fn floor() -> PointCloud {
    floor_sampled(0.002, 0.0)
}

/// The bin's floor sampled every `spacing_m`, `raised_m` above the bin's floor.
fn floor_sampled(spacing_m: Real, raised_m: Real) -> PointCloud {
    let f = synthetic::plane(0.15, raised_m, spacing_m);
    let keep: Vec<usize> = (0..f.len())
        .filter(|&i| f.points()[i].y.abs() <= 0.10)
        .collect();
    f.select(&keep)
}

fn scene(parts: &[PointCloud]) -> ObjectSurface {
    scene_on(floor(), parts)
}

fn scene_on(mut cloud: PointCloud, parts: &[PointCloud]) -> ObjectSurface {
    for p in parts {
        cloud.extend(p);
    }
    ObjectSurface::new(cloud).unwrap()
}

/// Two pins apart on the floor: many more grasps than one plan needs.
fn two_pins() -> ObjectSurface {
    scene(&[pin_at(0.0, 0.0, 0.08), pin_at(0.06, 0.02, 0.06)])
}

/// Many runs and grasps wanted on [`two_pins`], so that the run budget binds.
fn many_runs(max_isf_runs: usize) -> PlanRequest {
    PlanRequest {
        max_isf_runs,
        max_grasps: 100,
        ..request()
    }
}

fn request() -> PlanRequest {
    PlanRequest {
        bin: Some(bin()),
        seed: 7,
        ..PlanRequest::default()
    }
}

#[test]
fn single_pin_yields_ten_distinct_grasps() {
    let surface = scene(&[pin_at(0.0, 0.0, 0.08)]);
    let g = catalogue::builtin("default").unwrap();
    let result = plan(&surface, &g, &request()).unwrap();
    assert!(
        result.grasps.len() >= 10,
        "{} grasps, stats {:?}",
        result.grasps.len(),
        result.stats
    );
    assert_eq!(result.stats.stop, PlanStop::GraspsFound);
    for (i, grasp) in result.grasps.iter().enumerate() {
        let tcp = grasp.scene_from_tool.translation.vector;
        // On the pin: TCP near its axis (x = 0, z = 10 mm), within its length.
        assert!(
            tcp.x.abs() < 0.003 && (tcp.z - 0.010).abs() < 0.003 && tcp.y.abs() < 0.04,
            "grasp {i} at {tcp:?}"
        );
        assert!(
            (grasp.width_m - 0.020).abs() < 0.0015,
            "grasp {i} width {}",
            grasp.width_m
        );
        let approach = grasp.scene_from_tool.rotation * Vector3::z();
        assert!(approach.dot(&-Vector3::z()) >= 45f64.to_radians().cos() - 1e-9);
        if i > 0 {
            assert!(grasp.score <= result.grasps[i - 1].score, "not ranked");
        }
    }
}

/// Whether two grasps are more than 5 mm or 20° apart (a parallel jaw's 180° roll being the
/// same grasp), the planner's documented suppression rule.
fn distinct(a: &Grasp, b: &Grasp) -> bool {
    let flip = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
    let (ra, rb) = (a.scene_from_tool.rotation, b.scene_from_tool.rotation);
    let apart =
        (a.scene_from_tool.translation.vector - b.scene_from_tool.translation.vector).norm();
    apart > 0.005 || ra.angle_to(&rb).min(ra.angle_to(&(rb * flip))) > 20f64.to_radians()
}

#[test]
fn returned_grasps_are_pairwise_distinct() {
    // Many more runs than distinct grasps on two pins: most runs converge onto grasps already
    // found, and a better duplicate must not drift the set into near-identical pairs.
    let surface = two_pins();
    let g = catalogue::builtin("default").unwrap();
    let r = many_runs(300);
    let result = plan(&surface, &g, &r).unwrap();
    assert!(result.grasps.len() >= 10, "{:?}", result.stats);
    assert!(result.stats.duplicates > 0, "no duplicates to suppress");
    for (i, a) in result.grasps.iter().enumerate() {
        for b in &result.grasps[..i] {
            assert!(distinct(a, b), "near-identical grasps {a:?} and {b:?}");
        }
    }
}

#[test]
fn same_seed_same_grasps() {
    let surface = two_pins();
    let g = catalogue::builtin("default").unwrap();
    let r = many_runs(40);
    let a = plan(&surface, &g, &r).unwrap();
    let b = plan(&surface, &g, &r).unwrap();
    assert_eq!(a.grasps, b.grasps);
    assert_eq!(a.stats.isf_runs, 40);
    let c = plan(&surface, &g, &PlanRequest { seed: 8, ..r }).unwrap();
    assert_ne!(a.grasps, c.grasps, "the seed has no effect");
}

fn pick(scene_from_tool: Pose, open_width_m: Real, contact_width_m: Real) -> Pick {
    Pick {
        scene_from_tool,
        open_width_m,
        contact_width_m,
        pregrasp_offset_m: 0.05,
    }
}

fn obstacles(s: &ObjectSurface) -> Obstacles<'_> {
    Obstacles {
        cloud: s.cloud().points(),
        index: s.index(),
        bin: None,
        bin_margin_m: 0.0,
        max_points: 3,
        approach_clearance_m: 0.0,
        execution_error: ExecutionError::default(),
    }
}

fn obstacles_in_bin<'a>(s: &'a ObjectSurface, bin: &'a BinSpec) -> Obstacles<'a> {
    Obstacles {
        bin: Some(bin),
        ..obstacles(s)
    }
}

#[test]
fn fingers_through_a_neighbour_are_rejected() {
    let g = catalogue::builtin("default").unwrap();
    let geometry = GripperGeometry::new(&g);
    let grasp = top_down([0.0, 0.0, 0.010], 0.0);
    // A second pin 8 mm from the first's surface: the 6 mm finger opening to 28 mm lands on it.
    let crowded = scene(&[pin_at(0.0, 0.0, 0.08), pin_at(0.028, 0.0, 0.08)]);
    let alone = scene(&[pin_at(0.0, 0.0, 0.08), pin_at(0.060, 0.0, 0.08)]);
    let check = |s: &ObjectSurface| geometry.check_pick(&pick(grasp, 0.028, 0.020), &obstacles(s));
    assert!(
        matches!(check(&crowded), Err(Hit::Cloud { .. })),
        "{:?}",
        check(&crowded)
    );
    assert_eq!(check(&alone), Ok(()));
}

#[test]
fn groove_tips_cannot_pass_a_part_wider_than_the_groove() {
    let g = catalogue::builtin("default").unwrap();
    let geometry = GripperGeometry::new(&g);
    // The tips reach 3.6 mm inward of the groove bottom: a 25 mm pin does not pass a 30 mm
    // opening, a 20 mm pin does.
    let wide = synthetic::transformed(
        &seen_from_above(&synthetic::cylinder(0.0125, 0.08, 0.001, true)),
        &Pose::translation(0.0, 0.0, 0.0125),
    );
    let wide = ObjectSurface::new(wide).unwrap();
    let grasp = top_down([0.0, 0.0, 0.0125], 0.0);
    let hit = geometry.check_pick(&pick(grasp, 0.030, 0.025), &obstacles(&wide));
    assert!(matches!(hit, Err(Hit::Cloud { .. })), "{hit:?}");
    let fits = ObjectSurface::new(pin_at(0.0, 0.0, 0.08)).unwrap();
    let grasp = top_down([0.0, 0.0, 0.010], 0.0);
    assert_eq!(
        geometry.check_pick(&pick(grasp, 0.028, 0.020), &obstacles(&fits)),
        Ok(())
    );
}

#[test]
fn fingers_through_a_bin_wall_are_rejected() {
    let g = catalogue::builtin("default").unwrap();
    let geometry = GripperGeometry::new(&g);
    let surface = scene(&[]);
    let the_bin = bin();
    let check = |x: Real| {
        let grasp = top_down([x, 0.0, 0.010], 0.0);
        geometry.check_pick(
            &pick(grasp, 0.028, 0.020),
            &obstacles_in_bin(&surface, &the_bin),
        )
    };
    // Wall inside face at x = 0.15; the finger's outer face is 14 + 6 mm from the TCP.
    assert_eq!(check(0.140), Err(Hit::Bin));
    assert_eq!(check(0.100), Ok(()));
    // And the planner keeps none of the grasps across a pin pressed against the wall, while
    // it still grasps a free pin in the middle of the bin (so the check below is not passed
    // by an empty plan).
    let against_wall = scene(&[pin_at(0.138, 0.0, 0.08), pin_at(0.0, 0.0, 0.08)]);
    let r = PlanRequest {
        max_isf_runs: 120,
        max_grasps: 40,
        ..request()
    };
    let on_wall_pin = |gr: &&Grasp| gr.scene_from_tool.translation.vector.x > 0.1;
    let result = plan(&against_wall, &g, &r).unwrap();
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    assert!(result.stats.bin_collisions > 0, "{:?}", result.stats);
    // A jaw across the wall pin would put a finger in the wall.
    let through_wall: Vec<&Grasp> = result
        .grasps
        .iter()
        .filter(on_wall_pin)
        .filter(|gr| gr.jaw_axis.x.abs() > 0.5)
        .collect();
    assert!(
        through_wall.is_empty(),
        "grasps through the wall: {through_wall:?}"
    );
    // Control: with no bin declared, the wall pin is grasped across, so the check above is
    // what removed those grasps.
    let open = plan(&against_wall, &g, &PlanRequest { bin: None, ..r }).unwrap();
    assert!(
        open.grasps
            .iter()
            .filter(on_wall_pin)
            .any(|gr| gr.jaw_axis.x.abs() > 0.9),
        "no grasp across the wall pin without the wall: {:?}",
        open.stats
    );
}

#[test]
fn approach_from_below_is_unreachable() {
    let surface = scene(&[pin_at(0.0, 0.0, 0.08)]);
    let g = catalogue::builtin("default").unwrap();
    let up = PlanRequest {
        approach: ApproachConstraint {
            direction: Vector3::z(),
            max_tilt_rad: 0.5,
        },
        ..request()
    };
    assert!(matches!(
        plan(&surface, &g, &up),
        Err(PlanError::InvalidParameter {
            field: "approach",
            ..
        })
    ));
    // Without a bin, upward approaches are legal but the planner's cone still binds.
    let down = PlanRequest {
        approach: ApproachConstraint {
            direction: -Vector3::z(),
            max_tilt_rad: 0.2,
        },
        ..request()
    };
    let result = plan(&surface, &g, &down).unwrap();
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    for grasp in &result.grasps {
        let approach = grasp.scene_from_tool.rotation * Vector3::z();
        assert!(approach.dot(&-Vector3::z()) >= 0.2f64.cos() - 1e-9);
    }
}

fn field_is(e: &PlanError, name: &str) -> bool {
    matches!(e, PlanError::InvalidParameter { field, .. } if *field == name)
}

#[test]
#[expect(
    clippy::too_many_lines,
    reason = "a table of cases, one per value rule"
)]
fn bad_requests_are_refused() {
    let surface = scene(&[pin_at(0.0, 0.0, 0.08)]);
    let g = catalogue::builtin("default").unwrap();
    let check = |r: PlanRequest, want: &dyn Fn(&PlanError) -> bool| {
        let err = plan(&surface, &g, &r).expect_err("accepted");
        assert!(want(&err), "{err}");
    };
    check(
        PlanRequest {
            max_grasps: 0,
            ..request()
        },
        &|e| field_is(e, "max_grasps"),
    );
    check(
        PlanRequest {
            region: Some(Aabb {
                min: [1.0, 1.0, 1.0],
                max: [1.1, 1.1, 1.1],
            }),
            ..request()
        },
        &|e| matches!(e, PlanError::EmptyRegion) && e.to_string().starts_with("region"),
    );
    check(
        PlanRequest {
            region: Some(Aabb {
                min: [0.1, 0.0, 0.0],
                max: [0.0, 0.1, 0.1],
            }),
            ..request()
        },
        &|e| field_is(e, "region"),
    );
    check(
        PlanRequest {
            region: Some(Aabb {
                min: [-0.1, -0.1, 0.0],
                max: [0.0, 0.1, 0.1],
            }),
            workspace: Some(Aabb {
                min: [0.2, -0.1, 0.0],
                max: [0.3, 0.1, 0.2],
            }),
            ..request()
        },
        &|e| field_is(e, "workspace"),
    );
    check(
        PlanRequest {
            mode: Mode::Learned,
            ..request()
        },
        &|e| matches!(e, PlanError::LearnedUnavailable),
    );
    check(
        PlanRequest {
            time_budget_s: Some(-1.0),
            ..request()
        },
        &|e| field_is(e, "time_budget_s"),
    );
    check(
        PlanRequest {
            time_budget_s: Some(0.0),
            ..request()
        },
        &|e| field_is(e, "time_budget_s"),
    );
    check(
        PlanRequest {
            batch_size: 0,
            ..request()
        },
        &|e| field_is(e, "batch_size"),
    );
    check(
        PlanRequest {
            approach: ApproachConstraint {
                direction: Vector3::new(0.0, 0.0, -2.0),
                max_tilt_rad: 0.3,
            },
            ..request()
        },
        &|e| field_is(e, "approach.direction"),
    );
    check(
        PlanRequest {
            approach: ApproachConstraint {
                direction: -Vector3::z(),
                max_tilt_rad: 0.0,
            },
            ..request()
        },
        &|e| field_is(e, "approach.max_tilt_rad"),
    );
    check(
        PlanRequest {
            bin: Some(BinSpec {
                wall_thickness_m: 0.0,
                ..bin()
            }),
            ..request()
        },
        &|e| field_is(e, "bin") && e.to_string().contains("wall_thickness_m"),
    );
}

#[test]
fn workspace_and_robot_bound_the_grasps() {
    let surface = scene(&[pin_at(0.0, 0.0, 0.08)]);
    let g = catalogue::builtin("default").unwrap();
    // Only the half of the pin with y > 0 is in the workspace.
    let ws = Aabb {
        min: [-0.2, 0.0, -0.1],
        max: [0.2, 0.2, 0.3],
    };
    let result = plan(
        &surface,
        &g,
        &PlanRequest {
            workspace: Some(ws),
            max_isf_runs: 80,
            ..request()
        },
    )
    .unwrap();
    assert!(!result.grasps.is_empty());
    assert!(
        result
            .grasps
            .iter()
            .all(|gr| gr.scene_from_tool.translation.vector.y >= 0.0)
    );
    // A robot 2 m away cannot reach the bin: everything is a reach rejection.
    let far = RobotModel::lr_mate_200id_7l(Pose::translation(2.0, 0.0, 0.0), 0.16);
    let result = plan(
        &surface,
        &g,
        &PlanRequest {
            robot: Some(far),
            max_isf_runs: 24,
            ..request()
        },
    )
    .unwrap();
    assert!(result.grasps.is_empty());
    assert!(result.stats.reach_rejections > 0);
    // Next to the bin, it can.
    let near = RobotModel::lr_mate_200id_7l(Pose::translation(0.0, -0.45, 0.0), 0.16);
    let result = plan(
        &surface,
        &g,
        &PlanRequest {
            robot: Some(near),
            max_isf_runs: 80,
            ..request()
        },
    )
    .unwrap();
    assert!(!result.grasps.is_empty(), "{:?}", result.stats);
    for gr in &result.grasps {
        assert!(!near.inverse(&gr.scene_from_tool).is_empty());
    }
}

#[test]
fn lr_mate_forward_kinematics_matches_published_dimensions() {
    let robot = RobotModel::lr_mate_200id_7l(Pose::identity(), 0.0);
    // All joints at zero: the flange points forward at x = a1 + c3 + c4, z = c1 + c2 − a2.
    let zero = robot.forward_flange(&[0.0; 6]).translation.vector;
    assert!(
        (zero - Vector3::new(0.55, 0.0, 0.805)).norm() < 1e-9,
        "{zero:?}"
    );
    // J1 at +90°: the same point swung onto +y.
    let j1 = robot
        .forward_flange(&[90f64.to_radians(), 0.0, 0.0, 0.0, 0.0, 0.0])
        .translation
        .vector;
    assert!(
        (j1 - Vector3::new(0.0, 0.55, 0.805)).norm() < 1e-9,
        "{j1:?}"
    );
    // IK of a top-down pose over the bin returns solutions whose FK lands on it.
    let target = top_down([0.45, 0.0, 0.10], 0.3);
    let solutions = robot.inverse(&target);
    assert!(!solutions.is_empty());
    for s in &solutions {
        let back = robot.forward_flange(s);
        assert!((back.translation.vector - target.translation.vector).norm() < 1e-6);
        assert!(back.rotation.angle_to(&target.rotation) < 1e-6);
    }
    // Out of reach: 1.5 m away.
    assert!(robot.inverse(&top_down([1.5, 0.0, 0.1], 0.0)).is_empty());
}

/// The declared bin's floor is checked exactly, never fitted to: the same pins on a floor
/// sampled four times as densely and a millimetre higher (still on the bin's surface) plan
/// the same grasps.
#[test]
fn the_declared_bins_surfaces_play_no_part_in_planning() {
    let pins = [pin_at(0.0, 0.0, 0.08), pin_at(0.06, 0.02, 0.06)];
    let g = catalogue::builtin("default").unwrap();
    let r = many_runs(40);
    let sparse = plan(&scene(&pins), &g, &r).unwrap();
    let dense = plan(&scene_on(floor_sampled(0.001, 0.001), &pins), &g, &r).unwrap();
    assert!(!sparse.grasps.is_empty(), "{:?}", sparse.stats);
    assert_eq!(sparse.grasps, dense.grasps);
    // Without a declared bin the floor is part of the scene, and the plan sees it.
    let open = PlanRequest { bin: None, ..r };
    assert_ne!(
        plan(&scene(&pins), &g, &open).unwrap().grasps,
        plan(&scene_on(floor_sampled(0.001, 0.001), &pins), &g, &open)
            .unwrap()
            .grasps,
    );
}

#[test]
fn same_request_same_grasps_in_pools_of_one_and_two_threads() {
    let surface = two_pins();
    let g = catalogue::builtin("default").unwrap();
    let r = many_runs(40);
    let in_pool = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| plan(&surface, &g, &r).unwrap())
    };
    let one = in_pool(1);
    let two = in_pool(2);
    assert!(!one.grasps.is_empty(), "{:?}", one.stats);
    assert_eq!(one.grasps, two.grasps);
    assert_eq!(one.stats.isf_runs, two.stats.isf_runs);
}

#[test]
fn streaming_stops_at_max_grasps() {
    // Two pins hold many more grasps than three, and a batch holds more than one run: the
    // planner must stop consuming the batch at the third new grasp.
    let surface = two_pins();
    let g = catalogue::builtin("default").unwrap();
    for batch_size in [1, 4, 16] {
        let r = PlanRequest {
            max_grasps: 3,
            batch_size,
            ..request()
        };
        let mut streamed = 0;
        let result = grasp_planner::plan_streaming(
            &surface,
            &g,
            &r,
            &grasp_planner::Cancel::new(),
            &mut |_| {
                streamed += 1;
                true
            },
        )
        .unwrap();
        assert_eq!(streamed, 3, "batch {batch_size}: {:?}", result.stats);
        assert_eq!(result.grasps.len(), 3);
        assert_eq!(result.stats.stop, PlanStop::GraspsFound);
    }
}

/// `spec` with every tool-frame quantity turned by `q` (a permutation of the axes, so that
/// axis-aligned boxes stay axis-aligned).
fn turned(
    spec: &grasp_planner::GripperSpec,
    q: &nalgebra::Matrix3<Real>,
) -> grasp_planner::GripperSpec {
    let v = |a: [Real; 3]| -> [Real; 3] { (q * Vector3::from(a)).into() };
    let abs = |a: [Real; 3]| -> [Real; 3] { v(a).map(Real::abs) };
    let body = |b: &grasp_planner::gripper::BodySpec| match b {
        grasp_planner::gripper::BodySpec::Box {
            center_m,
            half_extents_m,
        } => grasp_planner::gripper::BodySpec::Box {
            center_m: v(*center_m),
            half_extents_m: abs(*half_extents_m),
        },
        grasp_planner::gripper::BodySpec::Hull { points_m } => {
            grasp_planner::gripper::BodySpec::Hull {
                points_m: points_m.iter().map(|p| v(*p)).collect(),
            }
        }
    };
    let mut out = spec.clone();
    out.jaw_axis = v(spec.jaw_axis);
    out.approach_axis = v(spec.approach_axis);
    out.palm = spec.palm.iter().map(body).collect();
    for f in &mut out.fingers {
        f.axis = f.axis.map(v);
        f.surface.points_m = f.surface.points_m.iter().map(|p| v(*p)).collect();
        f.surface.normals = f.surface.normals.iter().map(|p| v(*p)).collect();
        if let Some(mesh) = &mut f.surface.mesh {
            mesh.vertices_m = mesh.vertices_m.iter().map(|p| v(*p)).collect();
        }
        f.collision = f.collision.iter().map(body).collect();
    }
    out
}

#[test]
fn a_gripper_with_turned_tool_axes_gives_the_same_plan_turned() {
    // The cyclic permutation x → y → z → x: the approach axis becomes tool x, the jaw tool y.
    let q = nalgebra::Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let q_rot = nalgebra::UnitQuaternion::from_matrix(&q);
    let surface = two_pins();
    let r = many_runs(40);
    let mut compared = 0;
    for name in catalogue::BUILTIN_NAMES {
        let g = catalogue::builtin(name).unwrap();
        let g_turned = grasp_planner::Gripper::new(turned(g.spec(), &q)).unwrap();
        assert_eq!(g_turned.approach_axis(), Vector3::x());
        assert_eq!(
            g.approach_symmetries().len(),
            g_turned.approach_symmetries().len(),
            "{name}: symmetry lost in the turn"
        );
        let a = plan(&surface, &g, &r).unwrap();
        let b = plan(&surface, &g_turned, &r).unwrap();
        assert_eq!(a.grasps.len(), b.grasps.len(), "{name}");
        assert_eq!(a.stats.isf_iterations, b.stats.isf_iterations, "{name}");
        assert_eq!(a.stats.fit_failures, b.stats.fit_failures, "{name}");
        compared += a.grasps.len();
        for (x, y) in a.grasps.iter().zip(&b.grasps) {
            let moved = (x.scene_from_tool.translation.vector
                - y.scene_from_tool.translation.vector)
                .norm();
            // The turned tool frame: scene_from_tool' = scene_from_tool · q⁻¹.
            let turn = (x.scene_from_tool.rotation * q_rot.inverse())
                .angle_to(&y.scene_from_tool.rotation);
            assert!(moved < 1e-6 && turn < 1e-6, "{name}: {moved} m, {turn} rad");
            assert!((x.approach - y.approach).norm() < 1e-6, "{name}");
            assert!((x.jaw_axis - y.jaw_axis).norm() < 1e-6, "{name}");
            assert!((x.width_m - y.width_m).abs() < 1e-9, "{name}");
        }
    }
    // Not every built-in finds grasps on 20 mm pins, but some must, or nothing was compared.
    assert!(compared >= 5, "{compared} grasps compared");
}

/// Regression: a batch under way ignored the deadline (a plan overran a 50 ms deadline by a
/// whole batch, 15–30 ms on a heavy cloud). A deadline already passed stops planning before
/// any run counts, and a deadline in the middle of planning stops it there.
#[test]
fn planning_stops_at_the_deadline_even_inside_a_batch() {
    let surface = two_pins();
    let gripper = catalogue::builtin("default").unwrap();
    let passed = Cancel::with_deadline(Some(std::time::Instant::now()));
    let r =
        grasp_planner::plan_streaming(&surface, &gripper, &many_runs(1000), &passed, &mut |_| true)
            .unwrap();
    assert_eq!(r.stats.stop, PlanStop::TimeBudget);
    assert_eq!(r.stats.isf_runs, 0, "a run was counted after the deadline");
    assert!(r.grasps.is_empty());

    // One batch of 64 runs, timed whole; then the same batch with a quarter of that as its
    // budget must end near the budget (within one run or check), not with the batch.
    let batch = PlanRequest {
        batch_size: 64,
        ..many_runs(64)
    };
    let whole = plan(&surface, &gripper, &batch).unwrap();
    assert_eq!(whole.stats.isf_runs, 64);
    let budget_s = whole.stats.elapsed_s / 4.0;
    let cut = grasp_planner::plan(
        &surface,
        &gripper,
        &PlanRequest {
            time_budget_s: Some(budget_s),
            ..batch
        },
    )
    .unwrap();
    assert_eq!(cut.stats.stop, PlanStop::TimeBudget);
    assert!(cut.stats.isf_runs < 64, "{:?}", cut.stats);
    assert!(
        cut.stats.elapsed_s < 0.6 * whole.stats.elapsed_s,
        "a {budget_s} s budget took {} s, the whole batch {} s",
        cut.stats.elapsed_s,
        whole.stats.elapsed_s
    );
}

#[test]
fn an_isf_run_past_its_stop_time_is_out_of_time_and_unusable() {
    let surface = two_pins();
    let gripper = catalogue::builtin("default").unwrap();
    let params = IsfParams {
        stop_at: Some(std::time::Instant::now()),
        ..IsfParams::default()
    };
    let start = IsfStart {
        scene_from_tool: top_down([0.0, 0.0, 0.01], 0.0),
        width_m: 0.02,
    };
    let r = grasp_planner::isf(&surface, &gripper, &start, &params).unwrap();
    assert_eq!(r.stop, StopReason::OutOfTime);
    assert!(!r.stop.is_usable());
    assert_eq!(r.iterations_per_level.iter().sum::<usize>(), 0);
}
