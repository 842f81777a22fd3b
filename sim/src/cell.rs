//! The simulated cell as a stateful world: a settled bin of parts and a gripper in one rapier
//! world that the device simulators drive, so that a pick really lifts a part in physics and
//! the next scan sees the bin without it.
//!
//! - [`SimCell::move_tool`] carries the hand along a path of tool poses, stepping physics
//!   every [`MAX_STEP_M`] / [`MAX_TURN_RAD`] of travel (a held part rides on the fingers'
//!   friction, a part in the way is pushed). Empty-handed and farther than
//!   [`FREE_SPACE_M`] from the bin, the hand moves without stepping: nothing is there to
//!   touch.
//! - [`SimCell::set_jaw`] drives the fingers toward a width with a bounded force, as the
//!   lift test closes them, and reports the part between all fingers, if any.
//! - [`SimCell::scan`] ray-casts the parts still in the bin with the cell's cameras. The hand
//!   is not in the cameras' view (a cell scans with the robot parked out of it).
//! - [`SimCell::pick`] runs one round of the clutter-removal protocol: the lift test's
//!   phases in this world, so that what a pick disturbs stays disturbed and a lifted part
//!   leaves the bin.
//!
//! A part that touches no finger and lies outside the bin (dropped at the drop pose, or
//! knocked out) leaves the cell: it is taken out of the world and counted in
//! [`SimCell::removed_parts`].

use grasp_planner::math::Pose;
use grasp_planner::{CloudError, Gripper, PointCloud};
use nalgebra::Isometry3;

use crate::camera::{Scan, StereoCamera};
use crate::lift::{
    Hand, LiftError, LiftFailure, LiftOutcome, LiftParams, SpawnedHand, approach_failure,
    open_width_m, pregrasp,
};
use crate::scene::{Bin, PlacedPart, parts_from_pose};
use crate::world::{DT_S, World};
use crate::{Scene, scan_scene};

/// Most tool travel per physics step, metres (0.24 m/s at the sim's 240 Hz): slow enough for
/// friction to carry a held part, and for the fingers to arrive at a grasp without knocking
/// the part.
pub const MAX_STEP_M: f64 = 0.001;
/// Most tool rotation per physics step, radians.
pub const MAX_TURN_RAD: f64 = 0.01;
/// Clearance between the hand's reach and the bin (its walls, and a pile of parts up to 5 cm
/// above its rim) beyond which an empty hand moves through free space, metres.
pub const FREE_SPACE_M: f64 = 0.03;
/// How far parts may pile above the rim, metres.
const PILE_ABOVE_RIM_M: f64 = 0.05;
/// A part whose centre is this far above the rim, or more, is out of the bin, metres.
const ABOVE_RIM_M: f64 = 0.3;
/// The speed [`SimCell::pick`] opens the jaw at, m/s.
const JAW_SPEED_M_S: f64 = 0.1;
/// Physics steps with an unchanged width that end a jaw motion.
const STILL_STEPS: usize = 24;

/// The jaw after a motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JawReport {
    /// The opening, metres.
    pub width_m: f64,
    /// The part (its index in the cell's starting scene) touching every finger, if any.
    pub held_part: Option<usize>,
    /// Whether any part touches any finger (a held part may touch one finger for a step as
    /// it settles in the grip).
    pub touches_part: bool,
}

/// A bin of parts and a gripper in one physics world, moved by whoever drives the cell.
pub struct SimCell {
    bin: Bin,
    cameras: Vec<StereoCamera>,
    seed: u64,
    scans: u64,
    gripper: Gripper,
    world: World,
    /// The starting scene's parts, in the world's order.
    parts: Vec<PlacedPart>,
    /// Indices of the parts that left the cell, in the order they left.
    removed: Vec<usize>,
    hand: SpawnedHand,
    /// How far the hand reaches from the tool origin, jaw at its widest, metres.
    hand_reach_m: f64,
    base_from_tool: Pose,
    /// Where the tool started: where [`Self::pick`] parks it.
    home: Pose,
}

impl SimCell {
    /// The parts of `scene` at rest, the gripper's hand at `base_from_tool` with the jaw at its
    /// widest.
    #[must_use]
    pub fn new(scene: &Scene, gripper: Gripper, base_from_tool: &Pose) -> Self {
        let mut world = World::new(&scene.bin);
        for placed in &scene.parts {
            world.add_part(placed, placed.pose().cast());
        }
        let d0 = gripper.d0_m();
        let hand = Hand::new(&gripper, gripper.d_max_m() - d0);
        // A modest force until a jaw command sets one.
        let hand = hand.spawn(
            &mut world,
            &base_from_tool.cast(),
            &gripper,
            20.0,
            gripper.d_min_m() - d0,
        );
        let hand_reach_m = hand.reach_m(&world);
        Self {
            hand_reach_m,
            bin: scene.bin,
            cameras: scene.cameras.clone(),
            seed: scene.seed,
            scans: 0,
            gripper,
            world,
            parts: scene.parts.clone(),
            removed: Vec::new(),
            hand,
            base_from_tool: *base_from_tool,
            home: *base_from_tool,
        }
    }

    /// The gripper the hand is made of.
    #[must_use]
    pub fn gripper(&self) -> &Gripper {
        &self.gripper
    }

    /// The bin.
    #[must_use]
    pub fn bin(&self) -> &Bin {
        &self.bin
    }

    /// The cameras.
    #[must_use]
    pub fn cameras(&self) -> &[StereoCamera] {
        &self.cameras
    }

    /// Where the tool is, base frame.
    #[must_use]
    pub fn tool_pose(&self) -> Pose {
        self.base_from_tool
    }

    /// Moves the tool through `path` (base frame), in order, in straight steps between the
    /// poses, stepping physics as it goes.
    pub fn move_tool(&mut self, path: &[Pose]) {
        for target in path {
            let from = self.base_from_tool;
            let distance = (target.translation.vector - from.translation.vector).norm();
            let turn = from.rotation.angle_to(&target.rotation);
            let empty_handed = self.hand.held_part(&self.world).1.is_empty();
            let steps = ((distance / MAX_STEP_M).max(turn / MAX_TURN_RAD).ceil() as usize).max(1);
            for k in 1..=steps {
                let pose = from.lerp_slerp(target, k as f64 / steps as f64);
                let before = from.lerp_slerp(target, (k - 1) as f64 / steps as f64);
                let free = empty_handed && self.in_free_space(&before) && self.in_free_space(&pose);
                let pose: Isometry3<f32> = pose.cast();
                if free {
                    self.hand.teleport(&mut self.world, &pose);
                } else {
                    self.world.bodies[self.hand.palm].set_next_kinematic_position(pose);
                    self.world.step();
                }
            }
            self.base_from_tool = *target;
        }
        self.remove_parts_out_of_the_bin();
    }

    /// Drives the jaw toward `width_m` at `speed_m_s` with each finger's force bounded by
    /// `force_n`, until the fingers stop (at the width, at a limit, or on a part).
    pub fn set_jaw(&mut self, width_m: f64, speed_m_s: f64, force_n: f64) -> JawReport {
        let now = self.hand.width_m(&self.world, &self.gripper);
        let speed = speed_m_s.abs().max(1e-3);
        let target = width_m.clamp(self.gripper.d_min_m(), self.gripper.d_max_m());
        let velocity = if target < now { -speed } else { speed };
        self.hand
            .drive(&mut self.world, &self.gripper, velocity, Some(target));
        self.hand.set_force(&mut self.world, force_n.max(0.0));
        let max_steps = (((target - now).abs() / speed + 0.3) / f64::from(DT_S)) as usize;
        let (mut last, mut still) = (now, 0usize);
        for _ in 0..max_steps {
            self.world.step();
            let w = self.hand.width_m(&self.world, &self.gripper);
            still = if (w - last).abs() < 1e-6 {
                still + 1
            } else {
                0
            };
            last = w;
            if still > STILL_STEPS {
                break;
            }
        }
        self.remove_parts_out_of_the_bin();
        self.jaw()
    }

    /// The jaw now.
    #[must_use]
    pub fn jaw(&self) -> JawReport {
        let (held_part, touching) = self.hand.held_part(&self.world);
        JawReport {
            width_m: self.hand.width_m(&self.world, &self.gripper),
            held_part,
            touches_part: !touching.is_empty(),
        }
    }

    /// Lets `seconds` of simulated time pass with the tool still.
    pub fn step(&mut self, seconds: f64) {
        let steps = (seconds.max(0.0) / f64::from(DT_S)).ceil() as usize;
        for _ in 0..steps {
            self.world.step();
        }
        self.remove_parts_out_of_the_bin();
    }

    /// One pick of the clutter-removal protocol, with the lift test's phases and parameters
    /// (see [`crate::lift_test`]) in this cell's world:
    ///
    /// 1. the open hand's sweep from the pre-grasp pose to the grasp must touch nothing (the
    ///    scene as it is now); on contact the pick fails and nothing moves, as a cell's
    ///    collision detection stops the arm;
    /// 2. the hand goes to the pre-grasp pose through free space, opens as planned, moves to
    ///    the grasp in physics, and closes with the bounded force;
    /// 3. it lifts `lift_m` straight up at the tool's speed ([`MAX_STEP_M`] per step) and holds;
    ///    the part between the fingers must stay within the slip and twist bounds.
    ///
    /// A lifted part leaves the cell ([`Self::removed_parts`]); on a failure the jaw opens
    /// where it is and whatever it held falls back. Either way the hand then backs off along
    /// the approach and parks where the cell started it, and the parts settle for
    /// `hold_s`. The outcome's `part` is the starting scene's index.
    pub fn pick(
        &mut self,
        base_from_tool: &Pose,
        width_m: f64,
        params: &LiftParams,
    ) -> Result<LiftOutcome, LiftError> {
        let open = open_width_m(&self.gripper, width_m, params)?;
        let hand = Hand::new(&self.gripper, open - self.gripper.d0_m());
        if let Some(failure) =
            approach_failure(&self.scene(), &hand, base_from_tool, &self.gripper, params)
        {
            return Ok(LiftOutcome::failed(failure, None, None, open));
        }
        let above = pregrasp(&self.gripper, base_from_tool, params);
        self.hand.teleport(&mut self.world, &above.cast());
        self.base_from_tool = above;
        self.set_jaw(open, JAW_SPEED_M_S, params.grip_force_n);
        self.move_tool(&[*base_from_tool]);
        let closed = self.set_jaw(
            self.gripper.d_min_m(),
            params.close_speed_m_s,
            params.grip_force_n,
        );
        let outcome = match closed.held_part {
            None => {
                let (_, touching) = self.hand.held_part(&self.world);
                LiftOutcome::failed(
                    LiftFailure::NothingGrasped { touching },
                    None,
                    None,
                    closed.width_m,
                )
            }
            Some(part) => {
                let before = self.part_in_hand(part);
                let lifted = nalgebra::Translation3::new(0.0, 0.0, params.lift_m) * base_from_tool;
                self.move_tool(&[lifted]);
                self.step(params.hold_s);
                let outcome = LiftOutcome::held(
                    part,
                    self.parts[part].part.name.clone(),
                    &before,
                    &self.part_in_hand(part),
                    closed.width_m,
                    params,
                );
                // Lifted and held within the bounds: the part is out of the bin, whichever
                // fingers it touches at this instant.
                if outcome.success && !self.removed.contains(&part) {
                    self.world.bodies[self.world.part_bodies[part]].set_enabled(false);
                    self.removed.push(part);
                }
                outcome
            }
        };
        self.set_jaw(open, JAW_SPEED_M_S, params.grip_force_n);
        let back = pregrasp(&self.gripper, &self.base_from_tool, params);
        self.move_tool(&[back]);
        let home = self.home;
        self.hand.teleport(&mut self.world, &home.cast());
        self.base_from_tool = home;
        self.step(params.hold_s);
        Ok(outcome)
    }

    /// Part `k`'s pose relative to the palm.
    fn part_in_hand(&self, k: usize) -> Isometry3<f32> {
        self.world.bodies[self.hand.palm].position().inverse()
            * self.world.bodies[self.world.part_bodies[k]].position()
    }

    /// The starting scene's indices of the parts that left the cell, in the order they left.
    #[must_use]
    pub fn removed_parts(&self) -> &[usize] {
        &self.removed
    }

    /// Parts still in the cell (in the bin or held).
    #[must_use]
    pub fn parts_left(&self) -> usize {
        self.parts.len() - self.removed.len()
    }

    /// The ground truth now: the parts in the cell at their poses (numbered afresh from 0,
    /// in the starting scene's order).
    #[must_use]
    pub fn scene(&self) -> Scene {
        let parts = self
            .parts
            .iter()
            .zip(&self.world.part_bodies)
            .enumerate()
            .filter(|(k, _)| !self.removed.contains(k))
            .enumerate()
            .map(|(id, (_, (placed, body)))| {
                let (position_m, rotation_xyzw) =
                    parts_from_pose(&self.world.bodies[*body].position().cast());
                PlacedPart {
                    id,
                    part: placed.part.clone(),
                    position_m,
                    rotation_xyzw,
                }
            })
            .collect();
        Scene {
            preset: crate::Preset::Single,
            seed: self.seed.wrapping_add(self.scans.wrapping_mul(0x9E37_79B9)),
            bin: self.bin,
            parts,
            cameras: self.cameras.clone(),
        }
    }

    /// Scans the cell with its cameras: one scan per camera and the merged cloud, base frame.
    /// Each scan draws fresh sensor noise.
    pub fn scan(&mut self) -> Result<(Vec<Scan>, PointCloud), CloudError> {
        let scene = self.scene();
        self.scans += 1;
        scan_scene(&scene, &mut |_| {})
    }

    /// Whether the hand at `base_from_tool` is [`FREE_SPACE_M`] clear of the bin and of a
    /// pile of parts above its rim.
    fn in_free_space(&self, base_from_tool: &Pose) -> bool {
        let (lo, hi) = (self.bin.inner_min_m, self.bin.inner_max_m);
        let wall = self.bin.wall_thickness_m;
        let top = [hi[0] + wall, hi[1] + wall, hi[2] + PILE_ABOVE_RIM_M];
        let bottom = [lo[0] - wall, lo[1] - wall, lo[2] - wall];
        let p = base_from_tool.translation.vector;
        let outside: f64 = (0..3)
            .map(|i| (bottom[i] - p[i]).max(p[i] - top[i]).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt();
        outside > self.hand_reach_m + FREE_SPACE_M
    }

    fn remove_parts_out_of_the_bin(&mut self) {
        let touching = self.hand.held_part(&self.world).1;
        for (k, body) in self.world.part_bodies.clone().into_iter().enumerate() {
            if self.removed.contains(&k) || touching.contains(&k) {
                continue;
            }
            let centre: [f64; 3] = self.world.bodies[body].translation().cast::<f64>().into();
            if !self.bin.contains(&centre, ABOVE_RIM_M) {
                self.world.bodies[body].set_enabled(false);
                self.removed.push(k);
            }
        }
    }
}
