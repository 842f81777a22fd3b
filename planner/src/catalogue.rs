//! Built-in grippers. Each is generated here as data (a [`GripperSpec`]) and validated like a
//! user's file; `Gripper::to_toml` writes one out as a starting point for a custom gripper.
//!
//! - `default`: the paper's gripper — an electric parallel jaw (SMC LEHF20K2-48 class) with
//!   concave cylindrical-groove fingertips, width 10–30 mm, `d0` = 20 mm. The groove radius is
//!   10 mm, so it wraps a 20 mm-diameter pin when closed to 20 mm.
//! - `flat`: the same jaw with flat 16 × 16 mm pads, width 5–50 mm, for comparison.
//! - `wide85`: a plain parallel jaw of the common 85 mm industrial class: flat 20 × 20 mm
//!   pads on 10 mm-thick, 50 mm-long box fingers, width 0–85 mm, the contact centre 10 mm
//!   behind the fingertip, a 110 × 30 × 20 mm palm spanning the stroke and a 40 × 40 × 80 mm
//!   wrist behind it.
//! - `vgroove`: the default jaw's body with 90° V-groove fingertips, for round parts about
//!   13–35 mm across; its width is the distance between the two groove bottoms (a cylinder
//!   of diameter `D` sits in both grooves at width `√2 · D`).

use crate::gripper::{BodySpec, FingerSpec, Gripper, GripperSpec, SurfaceSpec};
use crate::math::Real;

/// Names of the built-in grippers, sorted.
pub const BUILTIN_NAMES: [&str; 4] = ["default", "flat", "vgroove", "wide85"];

/// Groove radius of the default fingertips, metres.
pub const DEFAULT_GROOVE_RADIUS_M: Real = 0.010;

/// A built-in gripper by name.
#[must_use]
pub fn builtin(name: &str) -> Option<Gripper> {
    let spec = match name {
        "default" => curved_groove_spec(),
        "flat" => flat_spec(),
        "vgroove" => v_groove_spec(),
        "wide85" => wide_flat_spec(),
        _ => return None,
    };
    // The built-ins are generated, so validation failing would be a bug caught by the tests.
    Gripper::new(spec).ok()
}

/// Fingertip breadth along the tool y axis, metres.
const PAD_BREADTH_M: Real = 0.016;
/// Finger length from the palm to the contact centre, metres.
const FINGER_LENGTH_M: Real = 0.045;

fn jaw_bodies(sign: Real, inner_x_m: Real, tip_z_m: Real) -> Vec<BodySpec> {
    // One box behind the contact surface, from the palm to just past the fingertip.
    let thickness = 0.006;
    let (z0, z1) = (-FINGER_LENGTH_M, tip_z_m);
    vec![BodySpec::Box {
        center_m: [
            sign * (inner_x_m + thickness / 2.0),
            0.0,
            f64::midpoint(z0, z1),
        ],
        half_extents_m: [thickness / 2.0, PAD_BREADTH_M / 2.0, (z1 - z0) / 2.0],
    }]
}

fn palm() -> Vec<BodySpec> {
    vec![BodySpec::Box {
        center_m: [0.0, 0.0, -FINGER_LENGTH_M - 0.015],
        half_extents_m: [0.035, 0.015, 0.015],
    }]
}

fn curved_groove_spec() -> GripperSpec {
    let r = DEFAULT_GROOVE_RADIUS_M;
    let half_angle = 50f64.to_radians();
    let (arc_steps, breadth_steps) = (20usize, 12usize);
    let finger = |sign: Real, name: &str| {
        let (mut points_m, mut normals) = (Vec::new(), Vec::new());
        for a in 0..arc_steps {
            let theta = -half_angle + 2.0 * half_angle * (a as Real + 0.5) / arc_steps as Real;
            for b in 0..breadth_steps {
                let y = -PAD_BREADTH_M / 2.0
                    + PAD_BREADTH_M * (b as Real + 0.5) / breadth_steps as Real;
                let radial = [sign * theta.cos(), 0.0, theta.sin()];
                points_m.push([r * radial[0], y, r * radial[2]]);
                normals.push([-radial[0], 0.0, -radial[2]]);
            }
        }
        FingerSpec {
            name: name.into(),
            coupling: sign * 0.5,
            axis: None,
            surface: SurfaceSpec {
                points_m,
                normals,
                mesh: None,
            },
            // Behind the groove bottom, with 0.5 mm clearance.
            collision: jaw_bodies(sign, r + 0.0005, r * half_angle.sin()),
        }
    };
    parallel_jaw(
        "default",
        "parallel jaw with concave cylindrical-groove fingertips (10 mm radius), width 10-30 mm",
        [0.010, 0.020, 0.030],
        palm(),
        finger,
    )
}

fn flat_spec() -> GripperSpec {
    let d0 = 0.030;
    let finger = |sign: Real, name: &str| FingerSpec {
        name: name.into(),
        coupling: sign * 0.5,
        axis: None,
        surface: flat_pad(sign, d0 / 2.0, PAD_BREADTH_M, 16),
        collision: jaw_bodies(sign, d0 / 2.0 + 0.0005, PAD_BREADTH_M / 2.0),
    };
    parallel_jaw(
        "flat",
        "parallel jaw with flat 16 x 16 mm pads, width 5-50 mm",
        [0.005, d0, 0.050],
        palm(),
        finger,
    )
}

/// A square grid of `steps × steps` contact points on a flat pad facing the part: the pad's
/// centre at `x_m` on the jaw axis (the finger on the side `sign`), its edge `side_m` long.
fn flat_pad(sign: Real, x_m: Real, side_m: Real, steps: usize) -> SurfaceSpec {
    let (mut points_m, mut normals) = (Vec::new(), Vec::new());
    let at = |k: usize| -side_m / 2.0 + side_m * (k as Real + 0.5) / steps as Real;
    for a in 0..steps {
        for b in 0..steps {
            points_m.push([sign * x_m, at(b), at(a)]);
            normals.push([-sign, 0.0, 0.0]);
        }
    }
    SurfaceSpec {
        points_m,
        normals,
        mesh: None,
    }
}

fn wide_flat_spec() -> GripperSpec {
    const PAD_M: Real = 0.020;
    const THICKNESS_M: Real = 0.010;
    const LENGTH_M: Real = 0.050;
    // The fingertip is 10 mm beyond the contact centre (the TCP's height on the pad).
    const TIP_Z_M: Real = 0.010;
    let d0 = 0.040;
    let finger = |sign: Real, name: &str| FingerSpec {
        name: name.into(),
        coupling: sign * 0.5,
        axis: None,
        surface: flat_pad(sign, d0 / 2.0, PAD_M, 16),
        collision: vec![BodySpec::Box {
            center_m: [
                sign * (d0 / 2.0 + 0.0005 + THICKNESS_M / 2.0),
                0.0,
                TIP_Z_M - LENGTH_M / 2.0,
            ],
            half_extents_m: [THICKNESS_M / 2.0, PAD_M / 2.0, LENGTH_M / 2.0],
        }],
    };
    let palm_z = TIP_Z_M - LENGTH_M - 0.010;
    parallel_jaw(
        "wide85",
        "parallel jaw of the 85 mm class: flat 20 x 20 mm pads on 50 mm box \
         fingers, width 0-85 mm",
        [0.0, d0, 0.085],
        vec![
            BodySpec::Box {
                center_m: [0.0, 0.0, palm_z],
                half_extents_m: [0.055, 0.015, 0.010],
            },
            BodySpec::Box {
                center_m: [0.0, 0.0, palm_z - 0.010 - 0.040],
                half_extents_m: [0.020, 0.020, 0.040],
            },
        ],
        finger,
    )
}

fn v_groove_spec() -> GripperSpec {
    // Distances from the groove bottom along each flank, metres, and the finger's thickness
    // behind the bottom.
    const FLANK_FROM_M: Real = 0.0015;
    const FLANK_TO_M: Real = 0.012;
    const THICKNESS_M: Real = 0.006;
    const CLEARANCE_M: Real = 0.0005;
    let c = std::f64::consts::FRAC_1_SQRT_2;
    let d0 = 0.028;
    let (flank_steps, breadth_steps) = (12usize, 12usize);
    let half_breadth = PAD_BREADTH_M / 2.0;
    let finger = |sign: Real, name: &str| {
        let bottom = d0 / 2.0;
        let (mut points_m, mut normals) = (Vec::new(), Vec::new());
        for up in [1.0, -1.0] {
            for a in 0..flank_steps {
                let s = FLANK_FROM_M
                    + (FLANK_TO_M - FLANK_FROM_M) * (a as Real + 0.5) / flank_steps as Real;
                for b in 0..breadth_steps {
                    let y =
                        -half_breadth + PAD_BREADTH_M * (b as Real + 0.5) / breadth_steps as Real;
                    points_m.push([sign * (bottom - c * s), y, up * c * s]);
                    normals.push([-sign * c, 0.0, -up * c]);
                }
            }
        }
        // Each lip behind its flank as a convex prism; the shank from the palm to the lower
        // lip.
        let lip = |up: Real| {
            let (ox, oz) = (sign * c * CLEARANCE_M, up * c * CLEARANCE_M);
            let outline = [
                [sign * bottom + ox, oz],
                [
                    sign * (bottom - c * FLANK_TO_M) + ox,
                    up * c * FLANK_TO_M + oz,
                ],
                [sign * (bottom + THICKNESS_M), up * c * FLANK_TO_M + oz],
                [sign * (bottom + THICKNESS_M), oz],
            ];
            BodySpec::Hull {
                points_m: outline
                    .iter()
                    .flat_map(|&[x, z]| [[x, -half_breadth, z], [x, half_breadth, z]])
                    .collect(),
            }
        };
        let mouth = bottom - c * FLANK_TO_M + CLEARANCE_M;
        let shank_top = -c * FLANK_TO_M;
        let shank_length = shank_top + FINGER_LENGTH_M;
        FingerSpec {
            name: name.into(),
            coupling: sign * 0.5,
            axis: None,
            surface: SurfaceSpec {
                points_m,
                normals,
                mesh: None,
            },
            collision: vec![
                lip(1.0),
                lip(-1.0),
                BodySpec::Box {
                    center_m: [
                        sign * f64::midpoint(mouth, bottom + THICKNESS_M),
                        0.0,
                        f64::midpoint(-FINGER_LENGTH_M, shank_top),
                    ],
                    half_extents_m: [
                        (bottom + THICKNESS_M - mouth) / 2.0,
                        half_breadth,
                        shank_length / 2.0,
                    ],
                },
            ],
        }
    };
    parallel_jaw(
        "vgroove",
        "parallel jaw with 90-degree V-groove fingertips for round parts \
         13-35 mm across, width (groove bottom to bottom) 18-50 mm",
        [0.018, d0, 0.050],
        palm(),
        finger,
    )
}

/// A two-finger parallel jaw closing along tool x, approaching along tool z: `widths_m` is
/// `[d_min, d0, d_max]`, and `finger(sign, name)` builds the finger on the side `sign`.
fn parallel_jaw(
    name: &str,
    description: &str,
    widths_m: [Real; 3],
    palm: Vec<BodySpec>,
    finger: impl Fn(Real, &str) -> FingerSpec,
) -> GripperSpec {
    let [d_min_m, d0_m, d_max_m] = widths_m;
    GripperSpec {
        name: name.into(),
        description: description.into(),
        d_min_m,
        d_max_m,
        d0_m,
        jaw_axis: [1.0, 0.0, 0.0],
        approach_axis: [0.0, 0.0, 1.0],
        palm,
        fingers: vec![finger(-1.0, "left"), finger(1.0, "right")],
    }
}
