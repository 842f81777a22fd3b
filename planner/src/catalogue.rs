//! Built-in grippers. Each is generated here as data (a [`GripperSpec`]) and validated like a
//! user's file; `Gripper::to_toml` writes one out as a starting point for a custom gripper.
//!
//! - `default`: the paper's gripper — an electric parallel jaw (SMC LEHF20K2-48 class) with
//!   concave cylindrical-groove fingertips, width 10–30 mm, `d0` = 20 mm. The groove radius is
//!   10 mm, so it wraps a 20 mm-diameter pin when closed to 20 mm.
//! - `flat`: the same jaw with flat 16 × 16 mm pads, width 5–50 mm, for comparison.

use crate::gripper::{BodySpec, FingerSpec, Gripper, GripperSpec, SurfaceSpec};
use crate::math::Real;

/// Names of the built-in grippers, sorted.
pub const BUILTIN_NAMES: [&str; 2] = ["default", "flat"];

/// Groove radius of the default fingertips, metres.
pub const DEFAULT_GROOVE_RADIUS_M: Real = 0.010;

/// A built-in gripper by name.
#[must_use]
pub fn builtin(name: &str) -> Option<Gripper> {
    let spec = match name {
        "default" => curved_groove_spec(),
        "flat" => flat_spec(),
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
    GripperSpec {
        name: "default".into(),
        description:
            "parallel jaw with concave cylindrical-groove fingertips (10 mm radius), width 10-30 mm"
                .into(),
        d_min_m: 0.010,
        d_max_m: 0.030,
        d0_m: 0.020,
        jaw_axis: [1.0, 0.0, 0.0],
        approach_axis: [0.0, 0.0, 1.0],
        palm: palm(),
        fingers: vec![finger(-1.0, "left"), finger(1.0, "right")],
    }
}

fn flat_spec() -> GripperSpec {
    let d0 = 0.030;
    let steps = 16usize;
    let finger = |sign: Real, name: &str| {
        let (mut points_m, mut normals) = (Vec::new(), Vec::new());
        for a in 0..steps {
            let z = -PAD_BREADTH_M / 2.0 + PAD_BREADTH_M * (a as Real + 0.5) / steps as Real;
            for b in 0..steps {
                let y = -PAD_BREADTH_M / 2.0 + PAD_BREADTH_M * (b as Real + 0.5) / steps as Real;
                points_m.push([sign * d0 / 2.0, y, z]);
                normals.push([-sign, 0.0, 0.0]);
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
            collision: jaw_bodies(sign, d0 / 2.0 + 0.0005, PAD_BREADTH_M / 2.0),
        }
    };
    GripperSpec {
        name: "flat".into(),
        description: "parallel jaw with flat 16 x 16 mm pads, width 5-50 mm".into(),
        d_min_m: 0.005,
        d_max_m: 0.050,
        d0_m: d0,
        jaw_axis: [1.0, 0.0, 0.0],
        approach_axis: [0.0, 0.0, 1.0],
        palm: palm(),
        fingers: vec![finger(-1.0, "left"), finger(1.0, "right")],
    }
}
