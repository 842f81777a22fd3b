//! The FANUC edge of the crate: XYZWPR positions (millimetres, degrees) and controller joint
//! angles (degrees) to and from the planner's `Pose` (metres) and `Joints` (radians).
//!
//! This is the only module that knows FANUC's units and angle convention; the driver, the
//! simulator and everything above them work in SI units. W, P and R are fixed-axis angles
//! about x, y and z: `Rot = Rz(R)·Ry(P)·Rx(W)`.
//!
//! Joint angles: the planner's joint 3 is the controller's J3 plus J2 (FANUC's J2/J3
//! interaction, see `grasp_planner::reach`), so the controller's J3 is the planner's joint 3
//! minus joint 2.

use grasp_planner::math::{Pose, Rotation};
use grasp_planner::reach::Joints;
use serde::{Deserialize, Serialize};

/// A Cartesian position as RMI sends it: `X`, `Y`, `Z` in millimetres, `W`, `P`, `R` in
/// degrees, and the extended axes (unused by a six-axis arm, kept at zero).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "PascalCase")]
pub struct Position {
    /// X, mm.
    #[serde(rename = "X")]
    pub x_mm: f64,
    /// Y, mm.
    #[serde(rename = "Y")]
    pub y_mm: f64,
    /// Z, mm.
    #[serde(rename = "Z")]
    pub z_mm: f64,
    /// W: rotation about the fixed x axis, degrees.
    #[serde(rename = "W")]
    pub w_deg: f64,
    /// P: rotation about the fixed y axis, degrees.
    #[serde(rename = "P")]
    pub p_deg: f64,
    /// R: rotation about the fixed z axis, degrees.
    #[serde(rename = "R")]
    pub r_deg: f64,
    /// First extended axis.
    #[serde(default)]
    pub ext1: f64,
    /// Second extended axis.
    #[serde(default)]
    pub ext2: f64,
    /// Third extended axis.
    #[serde(default)]
    pub ext3: f64,
}

impl Position {
    /// The XYZWPR of `pose` (translation in metres). W and R come out in (−180°, 180°],
    /// P in [−90°, 90°].
    #[must_use]
    pub fn from_pose(pose: &Pose) -> Self {
        let t = pose.translation.vector * 1000.0;
        // nalgebra's (roll, pitch, yaw) are exactly Rz(yaw)·Ry(pitch)·Rx(roll).
        let (w, p, r) = pose.rotation.euler_angles();
        Self {
            x_mm: t.x,
            y_mm: t.y,
            z_mm: t.z,
            w_deg: w.to_degrees(),
            p_deg: p.to_degrees(),
            r_deg: r.to_degrees(),
            ext1: 0.0,
            ext2: 0.0,
            ext3: 0.0,
        }
    }

    /// The pose of this position, translation in metres.
    #[must_use]
    pub fn to_pose(&self) -> Pose {
        let rotation = Rotation::from_euler_angles(
            self.w_deg.to_radians(),
            self.p_deg.to_radians(),
            self.r_deg.to_radians(),
        );
        Pose::from_parts(
            nalgebra::Translation3::new(self.x_mm / 1000.0, self.y_mm / 1000.0, self.z_mm / 1000.0),
            rotation,
        )
    }

    /// The first of X, Y, Z, W, P, R that is not finite, with its value.
    #[must_use]
    pub fn non_finite(&self) -> Option<(&'static str, f64)> {
        first_non_finite([
            ("X", self.x_mm),
            ("Y", self.y_mm),
            ("Z", self.z_mm),
            ("W", self.w_deg),
            ("P", self.p_deg),
            ("R", self.r_deg),
        ])
    }
}

/// Joint angles as RMI sends them (`JointAngle {J1…J9}`), degrees in the controller's
/// convention. J7–J9 are extended axes, zero on a six-axis arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct JointAngle {
    /// J1, degrees.
    #[serde(rename = "J1")]
    pub j1_deg: f64,
    /// J2, degrees.
    #[serde(rename = "J2")]
    pub j2_deg: f64,
    /// J3, degrees (FANUC's convention: measured from the horizontal, not from J2).
    #[serde(rename = "J3")]
    pub j3_deg: f64,
    /// J4, degrees.
    #[serde(rename = "J4")]
    pub j4_deg: f64,
    /// J5, degrees.
    #[serde(rename = "J5")]
    pub j5_deg: f64,
    /// J6, degrees.
    #[serde(rename = "J6")]
    pub j6_deg: f64,
    /// J7 (extended axis), degrees.
    #[serde(rename = "J7", default)]
    pub j7_deg: f64,
    /// J8 (extended axis), degrees.
    #[serde(rename = "J8", default)]
    pub j8_deg: f64,
    /// J9 (extended axis), degrees.
    #[serde(rename = "J9", default)]
    pub j9_deg: f64,
}

impl JointAngle {
    /// The controller's joint angles for the planner's `joints` (radians).
    #[must_use]
    pub fn from_joints(joints: &Joints) -> Self {
        let d = joints.map(f64::to_degrees);
        Self {
            j1_deg: d[0],
            j2_deg: d[1],
            j3_deg: d[2] - d[1],
            j4_deg: d[3],
            j5_deg: d[4],
            j6_deg: d[5],
            ..Self::default()
        }
    }

    /// The planner's joints (radians) for these controller joint angles.
    #[must_use]
    pub fn to_joints(&self) -> Joints {
        [
            self.j1_deg,
            self.j2_deg,
            self.j3_deg + self.j2_deg,
            self.j4_deg,
            self.j5_deg,
            self.j6_deg,
        ]
        .map(f64::to_radians)
    }

    /// The first of J1–J6 that is not finite, with its value.
    #[must_use]
    pub fn non_finite(&self) -> Option<(&'static str, f64)> {
        let j = self;
        first_non_finite([
            ("J1", j.j1_deg),
            ("J2", j.j2_deg),
            ("J3", j.j3_deg),
            ("J4", j.j4_deg),
            ("J5", j.j5_deg),
            ("J6", j.j6_deg),
        ])
    }
}

fn first_non_finite(named: [(&'static str, f64); 6]) -> Option<(&'static str, f64)> {
    named.into_iter().find(|(_, v)| !v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Unit, UnitQuaternion, Vector3};
    use proptest::prelude::*;

    fn axis(v: Vector3<f64>, angle_deg: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(v), angle_deg.to_radians())
    }

    fn position(x: f64, y: f64, z: f64, w: f64, p: f64, r: f64) -> Position {
        Position {
            x_mm: x,
            y_mm: y,
            z_mm: z,
            w_deg: w,
            p_deg: p,
            r_deg: r,
            ext1: 0.0,
            ext2: 0.0,
            ext3: 0.0,
        }
    }

    #[test]
    fn rotation_is_rz_ry_rx_about_fixed_axes() {
        let pose = position(500.0, -20.0, 300.0, 30.0, -45.0, 120.0).to_pose();
        let expected =
            axis(Vector3::z(), 120.0) * axis(Vector3::y(), -45.0) * axis(Vector3::x(), 30.0);
        assert!(pose.rotation.angle_to(&expected) < 1e-12);
        assert!((pose.translation.vector - Vector3::new(0.5, -0.02, 0.3)).norm() < 1e-12);
    }

    #[test]
    fn tool_pointing_down_is_w_180() {
        // The usual picking orientation: tool z along the base's −z.
        let pose = position(500.0, 0.0, 300.0, 180.0, 0.0, 0.0).to_pose();
        let z = pose.rotation * Vector3::z();
        assert!((z - -Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn joints_move_j2_into_j3() {
        let joints = [0.1, 0.2, 0.5, -0.3, 0.4, 1.0];
        let angle = JointAngle::from_joints(&joints);
        assert!((angle.j3_deg - (0.5f64 - 0.2).to_degrees()).abs() < 1e-12);
        let back = angle.to_joints();
        for (a, b) in back.iter().zip(joints) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn wire_names_are_fanucs() {
        let json = serde_json::to_value(position(1.0, 2.0, 3.0, 4.0, 5.0, 6.0)).unwrap();
        for key in ["X", "Y", "Z", "W", "P", "R", "Ext1", "Ext2", "Ext3"] {
            assert!(json.get(key).is_some(), "{key} missing from {json}");
        }
    }

    proptest! {
        #[test]
        fn pose_round_trips_through_xyzwpr(
            x in -2000.0..2000.0f64, y in -2000.0..2000.0f64, z in -2000.0..2000.0f64,
            w in -179.9..180.0f64, p in -89.9..89.9f64, r in -179.9..180.0f64,
        ) {
            let original = position(x, y, z, w, p, r);
            let back = Position::from_pose(&original.to_pose());
            for (a, b) in [(x, back.x_mm), (y, back.y_mm), (z, back.z_mm),
                           (w, back.w_deg), (p, back.p_deg), (r, back.r_deg)] {
                prop_assert!((a - b).abs() < 1e-6, "{original:?} came back as {back:?}");
            }
        }

        #[test]
        fn xyzwpr_round_trips_through_pose(
            ax in -1.0..1.0f64, ay in -1.0..1.0f64, az in -1.0..1.0f64,
            angle in 0.0..3.1f64, t in proptest::array::uniform3(-1.0..1.0f64),
        ) {
            let rotation = UnitQuaternion::from_scaled_axis(
                Vector3::new(ax, ay, az).normalize() * angle,
            );
            let pose = Pose::from_parts(nalgebra::Translation3::new(t[0], t[1], t[2]), rotation);
            let back = Position::from_pose(&pose).to_pose();
            prop_assert!(back.rotation.angle_to(&pose.rotation) < 1e-9);
            prop_assert!((back.translation.vector - pose.translation.vector).norm() < 1e-12);
        }
    }
}
