//! Fuzzing what the server decodes from the wire, in the order it does: the protobuf
//! `PlanGraspsRequest`, the gripper spec it carries (`convert::gripper_spec`, then
//! `convert::gripper`), `plan::plan_request` with `PlanRequest::validate`, and
//! `convert::decode_cloud`. Inputs are arbitrary bytes, and valid messages built from the
//! `v1` structs with extreme values (NaN, infinities, 1e-300, counts that disagree with the
//! bytes, thousands of fingers, mesh spacings that imply astronomically many points), encoded
//! and sometimes damaged. Every case returns in time, allocates in proportion to the message,
//! never panics, and what it accepts keeps the promises the planner relies on.
//!
//! `GRASP_FUZZ_CASES=N` runs N cases per property instead of the default.
#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

#[path = "../../planner/tests/fuzz_support/mod.rs"]
mod fuzz_support;

use fuzz_support::{bounded, byte_edit, config, damage};
use grasp_planner::cloud::MAX_NORMAL_NEIGHBOURS;
use grasp_planner::gripper::{MAX_FINGERS, MAX_SURFACE_POINTS};
use grasp_planner::{Gripper, PlanError, PlanRequest, catalogue};
use grasp_proto::convert::{self, BYTES_PER_POINT, ConversionError, DecodedCloud};
use grasp_proto::{plan, v1};
use proptest::prelude::*;

/// Cases per property when `GRASP_FUZZ_CASES` is unset (a message decodes in milliseconds).
const CASES: u32 = 512;
use prost::Message;

/// The server's default `--max-points`.
const MAX_POINTS: usize = 2_000_000;

/// What the server makes of one request body.
struct Decoded {
    gripper: Option<Result<Gripper, ConversionError>>,
    plan: Result<(PlanRequest, Result<(), PlanError>), ConversionError>,
    cloud: Result<DecodedCloud, ConversionError>,
}

fn decode(bytes: &[u8]) -> Option<Decoded> {
    let request = v1::PlanGraspsRequest::decode(bytes).ok()?;
    let gripper = match request.gripper.as_ref().and_then(|g| g.source.as_ref()) {
        Some(v1::gripper_ref::Source::Spec(spec)) => {
            let structure = convert::gripper_spec("gripper.spec", spec);
            let validated = convert::gripper("gripper.spec", spec);
            assert!(
                structure.is_ok() || validated.is_err(),
                "a spec refused by gripper_spec was accepted by gripper"
            );
            Some(validated)
        }
        _ => None,
    };
    let plan = plan::plan_request(&request).map(|p| {
        let valid = p.validate();
        (p, valid)
    });
    let cloud = convert::decode_cloud(request.cloud.as_ref(), MAX_POINTS);
    Some(Decoded {
        gripper,
        plan,
        cloud,
    })
}

/// Decodes `bytes` within the bounds and checks what is accepted.
fn check(bytes: &[u8]) {
    let Some(decoded) = bounded("PlanGraspsRequest decoding", bytes, || decode(bytes)) else {
        return;
    };
    if let Some(Ok(g)) = &decoded.gripper {
        assert!(0.0 <= g.d_min_m() && g.d_min_m() <= g.d0_m() && g.d0_m() <= g.d_max_m());
        assert!((2..=MAX_FINGERS).contains(&g.fingers().len()));
        assert!((1..=MAX_SURFACE_POINTS).contains(&g.surface().len()));
    }
    if let Ok((p, Ok(()))) = &decoded.plan {
        assert!(p.max_grasps >= 1 && p.max_isf_runs >= 1 && p.batch_size >= 1);
        assert!(p.time_budget_s.is_none_or(|b| b.is_finite() && b > 0.0));
        for (v, max) in [
            (p.clearance_m, grasp_planner::plan::MAX_CLEARANCE_M),
            (
                p.execution_error.position_m,
                grasp_planner::plan::MAX_EXECUTION_POSITION_ERROR_M,
            ),
            (
                p.execution_error.angle_rad,
                grasp_planner::plan::MAX_EXECUTION_ANGLE_ERROR_RAD,
            ),
        ] {
            assert!((0.0..=max).contains(&v), "accepted {v} against {max}");
        }
    }
    if let Ok(c) = &decoded.cloud {
        let n = c.cloud.len();
        assert!((1..=MAX_POINTS).contains(&n), "accepted {n} points");
        assert!(
            c.cloud
                .points()
                .iter()
                .all(|p| p.iter().all(|v| v.is_finite())),
            "accepted a non-finite point"
        );
        assert!(
            c.viewpoint_m.iter().all(|v| v.is_finite()),
            "accepted a viewpoint that is not finite in float32: {:?}",
            c.viewpoint_m
        );
        assert!((3..=MAX_NORMAL_NEIGHBOURS).contains(&c.normal_neighbours));
        if let Some(normals) = c.cloud.normals() {
            assert_eq!(normals.len(), n);
        }
    }
}

const SPECIAL_F64: &[f64] = &[
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.02,
    1e-300,
    -1e-300,
    5e-324,
    f64::MIN_POSITIVE,
    1e300,
    -1e300,
    3.5e38,
    f64::MAX,
    f64::MIN,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
];

fn extreme_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -0.1..0.1f64,
        3 => prop::sample::select(SPECIAL_F64),
        1 => any::<f64>(),
    ]
}

fn extreme_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -1.0..1.0f32,
        1 => prop::sample::select(
            &[
                0.0,
                -0.0,
                1e-38,
                1e-45,
                1e38,
                f32::MAX,
                f32::MIN,
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
            ][..]
        ),
        1 => any::<f32>(),
    ]
}

fn extreme_u32() -> impl Strategy<Value = u32> {
    prop_oneof![
        4 => 0..70u32,
        1 => prop::sample::select(
            &[
                255,
                256,
                257,
                u32::MAX,
                u32::MAX / 12,
                u32::MAX / 12 + 1,
                2_000_000,
                2_000_001
            ][..]
        ),
        1 => any::<u32>(),
    ]
}

fn vec3() -> impl Strategy<Value = v1::Vec3> {
    prop_oneof![
        1 => prop::sample::select(&[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]][..]),
        3 => [extreme_f64(), extreme_f64(), extreme_f64()],
    ]
    .prop_map(|[x, y, z]| v1::Vec3 { x, y, z })
}

/// An optional field, set half the time.
fn opt<T: std::fmt::Debug>(s: impl Strategy<Value = T>) -> impl Strategy<Value = Option<T>> {
    prop::option::weighted(0.5, s)
}

/// An optional block of the request, set less often: each can refuse the request on its own.
fn seldom<T: std::fmt::Debug>(s: impl Strategy<Value = T>) -> impl Strategy<Value = Option<T>> {
    prop::option::weighted(0.3, s)
}

/// A required field, seldom left unset (so that cases get past the presence checks).
fn mostly<T: std::fmt::Debug>(s: impl Strategy<Value = T>) -> impl Strategy<Value = Option<T>> {
    prop::option::weighted(0.95, s)
}

fn box3() -> impl Strategy<Value = v1::Box3> {
    (mostly(vec3()), mostly(vec3())).prop_map(|(min_m, max_m)| v1::Box3 { min_m, max_m })
}

fn pose() -> impl Strategy<Value = v1::Pose> {
    (
        opt(vec3()),
        opt(prop_oneof![
            Just([0.0, 0.0, 0.0, 1.0]),
            [extreme_f64(), extreme_f64(), extreme_f64(), extreme_f64()]
        ]),
    )
        .prop_map(|(position_m, q)| v1::Pose {
            position_m,
            orientation: q.map(|[x, y, z, w]| v1::Quaternion { x, y, z, w }),
        })
}

/// Packed little-endian floats, from `floats`, then `ragged` bytes more (a length that is
/// not a whole number of points).
fn packed(floats: &[f32], ragged: &[u8]) -> prost::bytes::Bytes {
    let mut out: Vec<u8> = floats.iter().flat_map(|f| f.to_le_bytes()).collect();
    out.extend_from_slice(ragged);
    out.into()
}

fn cloud() -> impl Strategy<Value = v1::PointCloud> {
    // Sane coordinates half the time, so that the later checks see clouds too.
    let floats = prop_oneof![
        prop::collection::vec(-1.0..1.0f32, 0..300),
        prop::collection::vec(extreme_f32(), 0..300),
    ];
    let ragged = prop_oneof![
        9 => Just(Vec::new()),
        1 => prop::collection::vec(any::<u8>(), 1..12),
    ];
    // Normals: none, unit, arbitrary, or a length of their own.
    let normals = (
        prop_oneof![3 => Just(0u8), 3 => Just(1), 1 => Just(2), 1 => Just(3)],
        prop::collection::vec(extreme_f32(), 0..300),
    );
    let count = prop_oneof![6 => Just(None), 1 => extreme_u32().prop_map(Some)];
    (
        (floats, ragged, normals, count),
        (
            prop_oneof![8 => 0..3i32, 1 => any::<i32>()],
            opt(vec3()),
            extreme_u32(),
            ".{0,8}",
        ),
    )
        .prop_map(
            |((floats, ragged, (kind, other), count), (unit, viewpoint, neighbours, frame))| {
                let n = floats.len() / 3;
                let xyz = packed(&floats[..3 * n], &ragged);
                let normals = match kind {
                    0 => prost::bytes::Bytes::new(),
                    1 => packed(&[0.0, 0.0, 1.0].repeat(n), &[]),
                    2 => packed(&other[..(3 * n).min(other.len() / 3 * 3)], &[]),
                    _ => packed(&other, &[]),
                };
                v1::PointCloud {
                    count: count.unwrap_or((xyz.len() / BYTES_PER_POINT) as u32),
                    xyz,
                    normals,
                    frame_id: frame,
                    unit,
                    viewpoint,
                    normal_neighbours: neighbours,
                }
            },
        )
}

/// One edit of a wire gripper spec; indices are taken modulo what the spec holds.
#[derive(Debug, Clone)]
enum SpecEdit {
    /// `d_min_m`, `d_max_m`, `d0_m`, a finger's coupling, or a mesh's spacing.
    Scalar(usize, usize, f64),
    /// The jaw axis, the approach axis, or a finger's axis.
    Axis(usize, usize, Option<v1::Vec3>),
    /// A finger's contact point or normal.
    Point(usize, usize, bool, v1::Vec3),
    /// The fingers, cycled to this many (past [`MAX_FINGERS`] each keeps one point).
    Fingers(usize),
    /// A finger's points (and its normals, or not) repeated n times.
    RepeatPoints(usize, usize, bool),
    /// A finger's surface replaced by a mesh: vertices, indices repeated n times, spacing.
    Mesh(usize, Vec<v1::Vec3>, Vec<u32>, usize, f64),
    /// A palm hull of n points on a helix, one of them replaced.
    Hull(usize, Option<v1::Vec3>),
    /// A palm box, or the palm repeated n times.
    Box(Option<v1::Vec3>, Option<v1::Vec3>),
    RepeatPalm(usize),
    /// A body or a finger surface left empty.
    NoShape(usize),
    NoSurface(usize),
}

fn spec_edit() -> impl Strategy<Value = SpecEdit> {
    let k = any::<usize>;
    let mesh_vertices = prop_oneof![
        Just(vec![
            v1::Vec3 {
                x: 0.0,
                y: 0.0,
                z: 0.0
            },
            v1::Vec3 {
                x: 0.0,
                y: 0.01,
                z: 0.0
            },
            v1::Vec3 {
                x: 0.0,
                y: 0.0,
                z: 0.01
            },
        ]),
        prop::collection::vec(vec3(), 0..6),
    ];
    let mesh_indices = prop_oneof![
        3 => Just(vec![0, 1, 2]),
        1 => prop::collection::vec(prop_oneof![0..4u32, Just(u32::MAX)], 0..10),
    ];
    let spacing = prop_oneof![
        2 => prop::sample::select(&[1e-3, 2e-3, 1e-4, 5e-5, 1e-300, 0.0, -1e-3][..]),
        1 => extreme_f64(),
    ];
    prop_oneof![
        3 => (0..5usize, k(), extreme_f64()).prop_map(|(w, i, v)| SpecEdit::Scalar(w, i, v)),
        2 => (0..3usize, k(), opt(vec3())).prop_map(|(w, i, v)| SpecEdit::Axis(w, i, v)),
        3 => (k(), k(), any::<bool>(), vec3()).prop_map(|(f, i, n, v)| SpecEdit::Point(f, i, n, v)),
        1 => prop::sample::select(&[0, 1, 3, 16, 17, 2000][..]).prop_map(SpecEdit::Fingers),
        1 => (k(), prop::sample::select(&[2, 50, 100][..]), any::<bool>())
            .prop_map(|(f, n, both)| SpecEdit::RepeatPoints(f, n, both)),
        2 => (
            k(),
            mesh_vertices,
            mesh_indices,
            prop::sample::select(&[1, 2, 7000, 20_001][..]),
            spacing
        )
            .prop_map(|(f, v, i, n, s)| SpecEdit::Mesh(f, v, i, n, s)),
        1 => (prop::sample::select(&[0, 3, 4, 8, 1024, 1025][..]), opt(vec3()))
            .prop_map(|(n, v)| SpecEdit::Hull(n, v)),
        1 => (opt(vec3()), opt(vec3())).prop_map(|(c, h)| SpecEdit::Box(c, h)),
        1 => prop::sample::select(&[2, 65][..]).prop_map(SpecEdit::RepeatPalm),
        1 => k().prop_map(SpecEdit::NoShape),
        1 => k().prop_map(SpecEdit::NoSurface),
    ]
}

fn surface_of(s: &mut v1::GripperSpec, f: usize) -> Option<&mut v1::Surface> {
    let n = s.fingers.len();
    if n == 0 {
        return None;
    }
    s.fingers[f % n].surface.as_mut()
}

#[expect(
    clippy::too_many_lines,
    reason = "one arm per edit, each a few lines, read best side by side"
)]
fn apply(s: &mut v1::GripperSpec, edit: &SpecEdit) {
    let fingers = s.fingers.len();
    match edit.clone() {
        SpecEdit::Scalar(which, i, v) => match which {
            0 => s.d_min_m = v,
            1 => s.d_max_m = v,
            2 => s.d0_m = v,
            3 if fingers > 0 => s.fingers[i % fingers].coupling = v,
            _ => {
                if let Some(m) = surface_of(s, i).and_then(|f| f.mesh.as_mut()) {
                    m.spacing_m = v;
                }
            }
        },
        SpecEdit::Axis(which, i, v) => match which {
            0 => s.jaw_axis = v,
            1 => s.approach_axis = v,
            _ if fingers > 0 => s.fingers[i % fingers].axis = v,
            _ => {}
        },
        SpecEdit::Point(f, i, normal, v) => {
            if let Some(surface) = surface_of(s, f) {
                let list = if normal {
                    &mut surface.normals
                } else {
                    &mut surface.points_m
                };
                if !list.is_empty() {
                    let n = list.len();
                    list[i % n] = v;
                }
            }
        }
        SpecEdit::Fingers(n) => {
            if fingers > 0 {
                let mut out: Vec<v1::Finger> = s.fingers.iter().cycle().take(n).cloned().collect();
                if n > MAX_FINGERS {
                    for f in &mut out {
                        if let Some(surface) = f.surface.as_mut() {
                            surface.points_m.truncate(1);
                            surface.normals.truncate(1);
                        }
                    }
                }
                s.fingers = out;
            }
        }
        SpecEdit::RepeatPoints(f, n, both) => {
            if let Some(surface) = surface_of(s, f) {
                surface.points_m = surface.points_m.repeat(n);
                if both {
                    surface.normals = surface.normals.repeat(n);
                }
            }
        }
        SpecEdit::Mesh(f, vertices, indices, n, spacing) => {
            if let Some(surface) = surface_of(s, f) {
                let sign = surface.normals.first().map_or(1.0, |v| v.x.signum());
                // The fixture triangle faces the part when its winding follows the finger.
                let mut indices = indices.repeat(n);
                if sign < 0.0 && indices.len() >= 2 {
                    indices.swap(0, 1);
                }
                *surface = v1::Surface {
                    points_m: Vec::new(),
                    normals: Vec::new(),
                    mesh: Some(v1::Mesh {
                        vertices_m: vertices,
                        triangle_indices: indices,
                        spacing_m: spacing,
                    }),
                };
            }
        }
        SpecEdit::Hull(n, replace) => {
            let mut points_m: Vec<v1::Vec3> = (0..n)
                .map(|i| {
                    let t = i as f64 * 0.7;
                    v1::Vec3 {
                        x: 0.01 * t.cos(),
                        y: 0.01 * t.sin(),
                        z: -0.06 + 0.001 * t,
                    }
                })
                .collect();
            if let (Some(v), Some(p)) = (replace, points_m.first_mut()) {
                *p = v;
            }
            s.palm.push(v1::Body {
                shape: Some(v1::body::Shape::Hull(v1::HullBody { points_m })),
            });
        }
        SpecEdit::Box(center_m, half_extents_m) => s.palm.push(v1::Body {
            shape: Some(v1::body::Shape::Box(v1::BoxBody {
                center_m,
                half_extents_m,
            })),
        }),
        SpecEdit::RepeatPalm(n) => {
            s.palm = s
                .palm
                .iter()
                .cycle()
                .take(n * s.palm.len())
                .cloned()
                .collect();
        }
        SpecEdit::NoShape(i) => {
            if !s.palm.is_empty() {
                let n = s.palm.len();
                s.palm[i % n].shape = None;
            }
        }
        SpecEdit::NoSurface(f) => {
            if fingers > 0 {
                s.fingers[f % fingers].surface = None;
            }
        }
    }
}

fn gripper_spec() -> impl Strategy<Value = v1::GripperSpec> {
    (
        prop::sample::select(&catalogue::BUILTIN_NAMES[..]),
        prop::collection::vec(spec_edit(), 0..4),
    )
        .prop_map(|(name, edits)| {
            let mut spec = convert::to_gripper_spec(catalogue::builtin(name).unwrap().spec());
            for e in &edits {
                apply(&mut spec, e);
            }
            spec
        })
}

fn gripper_ref() -> impl Strategy<Value = Option<v1::GripperRef>> {
    prop_oneof![
        1 => Just(None),
        1 => prop_oneof![Just(String::new()), Just("default".to_owned()), ".{0,12}"]
            .prop_map(|n| Some(v1::GripperRef { source: Some(v1::gripper_ref::Source::Name(n)) })),
        4 => gripper_spec()
            .prop_map(|s| Some(v1::GripperRef { source: Some(v1::gripper_ref::Source::Spec(s)) })),
    ]
}

fn request() -> impl Strategy<Value = v1::PlanGraspsRequest> {
    let approach = (opt(vec3()), opt(extreme_f64())).prop_map(|(direction, max_tilt_rad)| {
        v1::ApproachConstraint {
            direction,
            max_tilt_rad,
        }
    });
    let bin =
        (mostly(vec3()), mostly(vec3()), extreme_f64()).prop_map(|(lo, hi, wall)| v1::BinSpec {
            inner_min_m: lo,
            inner_max_m: hi,
            wall_thickness_m: wall,
        });
    let robot = (
        prop_oneof![8 => 0..2i32, 1 => any::<i32>()],
        opt(pose()),
        opt(pose()),
    )
        .prop_map(|(kind, scene_from_base, flange_from_tool)| v1::RobotModel {
            kind,
            scene_from_base,
            flange_from_tool,
        });
    // Each field is sane most of the time, so that the cases that reach validation with one
    // extreme value are common rather than drowned by a dozen at once.
    let count = || prop_oneof![6 => 0..20u32, 1 => extreme_u32()];
    (
        (
            mostly(cloud()),
            gripper_ref(),
            seldom(box3()),
            seldom(box3()),
        ),
        (
            count(),
            prop_oneof![4 => Just(0.0), 2 => 0.001..5.0f64, 1 => extreme_f64()],
            count(),
            any::<u64>(),
        ),
        (seldom(approach), seldom(bin), seldom(robot)),
        (
            prop_oneof![8 => 0..3i32, 1 => any::<i32>()],
            count(),
            opt(prop_oneof![3 => 0.0..0.2f64, 1 => extreme_f64()]),
            count(),
        ),
        (
            opt(prop_oneof![3 => 0.0..0.01f64, 1 => extreme_f64()]),
            seldom(
                (
                    prop_oneof![3 => 0.0..0.01f64, 1 => extreme_f64()],
                    prop_oneof![3 => 0.0..0.1f64, 1 => extreme_f64()],
                )
                    .prop_map(|(position_m, angle_rad)| v1::ExecutionError {
                        position_m,
                        angle_rad,
                    }),
            ),
        ),
    )
        .prop_map(
            |(
                (cloud, gripper, region, workspace),
                (max_grasps, time_budget_s, max_isf_runs, seed),
                (approach, bin, robot),
                (mode, clusters, pregrasp_offset_m, batch_size),
                (clearance_m, execution_error),
            )| v1::PlanGraspsRequest {
                cloud,
                gripper,
                region,
                max_grasps,
                time_budget_s,
                max_isf_runs,
                seed,
                approach,
                bin,
                workspace,
                robot,
                mode,
                clusters,
                pregrasp_offset_m,
                batch_size,
                clearance_m,
                execution_error,
            },
        )
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn arbitrary_bytes_are_refused_or_valid(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        check(&bytes);
    }

    #[test]
    fn extreme_requests_are_refused_or_valid(request in request()) {
        check(&request.encode_to_vec());
    }

    #[test]
    fn damaged_requests_are_refused_or_valid(
        request in request(),
        edits in prop::collection::vec(byte_edit(), 1..4),
    ) {
        let bytes = damage(request.encode_to_vec(), &edits);
        check(&bytes);
    }
}

#[test]
fn the_generators_reach_accepted_requests() {
    // Without this a broken fixture would make every case a refusal.
    let spec = convert::to_gripper_spec(catalogue::builtin("default").unwrap().spec());
    let request = v1::PlanGraspsRequest {
        cloud: Some(v1::PointCloud {
            count: 1,
            xyz: packed(&[0.0, 0.0, 0.5], &[]),
            ..v1::PointCloud::default()
        }),
        gripper: Some(v1::GripperRef {
            source: Some(v1::gripper_ref::Source::Spec(spec)),
        }),
        ..v1::PlanGraspsRequest::default()
    };
    let decoded = decode(&request.encode_to_vec()).unwrap();
    assert!(matches!(decoded.gripper, Some(Ok(_))));
    assert!(matches!(decoded.plan, Ok((_, Ok(())))));
    assert!(decoded.cloud.is_ok());
}

/// Found by `extreme_requests_are_refused_or_valid`: a viewpoint finite as a double but
/// beyond float32's range (here 1e300 m) was accepted and became infinite in the decoded
/// cloud, where normal estimation orients every normal toward it.
#[test]
fn regression_viewpoint_beyond_float32_range_is_refused() {
    let cloud = |viewpoint: [f64; 3], unit: v1::LengthUnit| v1::PointCloud {
        count: 1,
        xyz: packed(&[0.0, 0.0, 0.5], &[]),
        unit: unit.into(),
        viewpoint: Some(v1::Vec3 {
            x: viewpoint[0],
            y: viewpoint[1],
            z: viewpoint[2],
        }),
        ..v1::PointCloud::default()
    };
    let err = convert::decode_cloud(Some(&cloud([0.0, 1e300, 0.0], v1::LengthUnit::Metres)), 10)
        .unwrap_err();
    assert!(err.to_string().starts_with("cloud.viewpoint"), "{err}");
    // The unit applies first: 1e40 mm is 1e37 m, within range.
    let mm = convert::decode_cloud(
        Some(&cloud([0.0, 0.0, 1e40], v1::LengthUnit::Millimetres)),
        10,
    )
    .unwrap();
    assert!((mm.viewpoint_m.z - 1e37).abs() < 1e31);
}
