//! The physics lift test: does a grasp hold its part through a 10 cm lift?
//!
//! 1. Approach: sweep the open gripper from the pre-grasp pose (backed off along the approach
//!    axis) to the grasp pose; touching anything on the way is a failure.
//! 2. Close: the fingers are dynamic bodies on prismatic joints to the palm, driven closed by
//!    a velocity motor whose force is bounded by the grip force.
//! 3. Lift the palm 10 cm and hold; the part must stay within 6 cm and 30° of where it sat
//!    relative to the fingers when they closed.

use grasp_planner::Gripper;
use grasp_planner::gripper::Body;
use grasp_planner::math::{Pose, Vector3};
use nalgebra::{Isometry3, Translation3};
use parry3d::query::intersection_test;
use parry3d::shape::{Ball, ConvexPolyhedron, Cuboid, SharedShape};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::Scene;
use crate::world::{DT_S, FRICTION, World};

/// Lift-test settings; the defaults are the paper's protocol with the default gripper's drive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LiftParams {
    /// How far back along the approach axis the approach starts, metres.
    pub pregrasp_offset_m: f64,
    /// The jaw opens this much wider than the grasp width for the approach (up to its limit),
    /// unless `open_width_m` says how wide.
    pub open_margin_m: f64,
    /// The jaw's opening for the approach, metres, as planned (a planned grasp says how wide
    /// its jaw must open to clear the part and its neighbours); `None`: the width plus
    /// `open_margin_m`.
    #[serde(default)]
    pub open_width_m: Option<f64>,
    /// Bound on each finger's closing force, newtons.
    pub grip_force_n: f64,
    /// Jaw closing speed, m/s.
    pub close_speed_m_s: f64,
    /// Lift height, metres (straight up in the base frame).
    pub lift_m: f64,
    /// Lift speed, m/s.
    pub lift_speed_m_s: f64,
    /// Hold time after the lift, seconds.
    pub hold_s: f64,
    /// Failure: the part moved more than this relative to the fingers, metres.
    pub max_slip_m: f64,
    /// Failure: the part turned more than this relative to the fingers, radians.
    pub max_twist_rad: f64,
}

impl Default for LiftParams {
    fn default() -> Self {
        Self {
            pregrasp_offset_m: 0.05,
            open_margin_m: 0.01,
            open_width_m: None,
            grip_force_n: 28.0,
            close_speed_m_s: 0.05,
            lift_m: 0.10,
            lift_speed_m_s: 0.2,
            hold_s: 0.5,
            max_slip_m: 0.06,
            max_twist_rad: 30f64.to_radians(),
        }
    }
}

/// Why a grasp failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LiftFailure {
    /// The open gripper touched something on the way in.
    ApproachCollision {
        /// What it hit (`bin` or `part N (name)`).
        with: String,
        /// Distance still to go to the grasp pose, metres.
        remaining_m: f64,
    },
    /// The jaw closed without any part between all fingers.
    NothingGrasped {
        /// Parts touching only some fingers.
        touching: Vec<usize>,
    },
    /// The part moved too far relative to the fingers.
    Slipped {
        /// How far, metres.
        moved_m: f64,
    },
    /// The part turned too far relative to the fingers.
    Twisted {
        /// How far, radians.
        rotated_rad: f64,
    },
}

impl std::fmt::Display for LiftFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LiftFailure::ApproachCollision { with, remaining_m } => write!(
                f,
                "the gripper hit {with} {:.1} mm before the grasp pose",
                remaining_m * 1e3
            ),
            LiftFailure::NothingGrasped { touching } if touching.is_empty() => {
                write!(f, "the jaw closed on nothing")
            }
            LiftFailure::NothingGrasped { touching } => write!(
                f,
                "the jaw closed without holding a part between its fingers (parts {touching:?} touched only one finger)"
            ),
            LiftFailure::Slipped { moved_m } => write!(
                f,
                "the part slipped {:.1} mm relative to the fingers",
                moved_m * 1e3
            ),
            LiftFailure::Twisted { rotated_rad } => write!(
                f,
                "the part turned {:.1} deg relative to the fingers",
                rotated_rad.to_degrees()
            ),
        }
    }
}

/// The result of a lift test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LiftOutcome {
    /// Whether the part survived the lift.
    pub success: bool,
    /// The part between the fingers after closing, if any.
    pub part: Option<usize>,
    /// Its name.
    pub part_name: Option<String>,
    /// Why it failed, on failure.
    pub failure: Option<LiftFailure>,
    /// Movement of the part relative to the fingers from closing to the end of the hold, metres.
    pub moved_m: f64,
    /// Rotation of the part relative to the fingers over the same span, radians.
    pub rotated_rad: f64,
    /// Jaw width when the fingers stopped closing, metres.
    pub closed_width_m: f64,
}

/// A grasp that cannot be tested.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LiftError {
    /// The width is outside the gripper's limits.
    #[error("width_m {width_m} is outside the gripper's range [{d_min_m}, {d_max_m}]")]
    Width {
        /// The width asked for.
        width_m: f64,
        /// Smallest width.
        d_min_m: f64,
        /// Largest width.
        d_max_m: f64,
    },
    /// A parameter is not a positive finite number.
    #[error("lift parameter {0} must be a positive finite number")]
    Param(&'static str),
}

/// Radius of the balls that stand in for the contact surface in physics, metres.
const CONTACT_BALL_M: f32 = 0.0005;
/// Mass of each finger, kg.
const FINGER_MASS_KG: f32 = 0.05;
/// The finger motor's damping, N·s/m, in rapier's force-based model: its force is this times
/// the shortfall from the commanded speed, so a finger stalled on a part pushes with the
/// force bound (28 N at 0.05 m/s takes 560). Rapier's default, acceleration-based model
/// scales the damping by the finger's 50 g: at 1e3 a stalled finger pushed with 2.5 N
/// whatever the bound, and parts slid out of the grip on the lift.
const MOTOR_DAMPING_N_S_PER_M: f32 = 1e5;

/// Runs the lift test of the grasp `base_from_tool` at `width_m`.
pub fn lift_test(
    scene: &Scene,
    gripper: &Gripper,
    base_from_tool: &Pose,
    width_m: f64,
    params: &LiftParams,
) -> Result<LiftOutcome, LiftError> {
    let (d_min, d0) = (gripper.d_min_m(), gripper.d0_m());
    let open = open_width_m(gripper, width_m, params)?;
    let hand = Hand::new(gripper, open - d0);

    // 1. Approach: sweep the open hand in 1 mm steps; contact there is a failure.
    if let Some(failure) = approach_failure(scene, &hand, base_from_tool, gripper, params) {
        return Ok(LiftOutcome::failed(failure, None, None, open));
    }
    let outcome = |failure, part: Option<usize>| {
        LiftOutcome::failed(
            failure,
            part,
            part.map(|k| scene.parts[k].part.name.clone()),
            open,
        )
    };

    // 2. Close with bounded force.
    let mut world = World::new(&scene.bin);
    for placed in &scene.parts {
        world.add_part(placed, placed.pose().cast());
    }
    let palm_pose: Isometry3<f32> = base_from_tool.cast();
    let spawned = hand.spawn(
        &mut world,
        &palm_pose,
        gripper,
        params.grip_force_n,
        d_min - d0,
    );
    spawned.drive(&mut world, gripper, -params.close_speed_m_s, None);
    let palm = spawned.palm;
    let finger_width = |world: &World| spawned.width_m(world, gripper);
    let max_close_steps =
        (((open - d_min) / params.close_speed_m_s + 0.3) / f64::from(DT_S)) as usize;
    let (mut last_width, mut still) = (open, 0usize);
    for _ in 0..max_close_steps {
        world.step();
        let w = finger_width(&world);
        still = if (w - last_width).abs() < 1e-6 {
            still + 1
        } else {
            0
        };
        last_width = w;
        if still > 24 {
            break;
        }
    }
    let closed_width_m = finger_width(&world);

    // Which part is between all the fingers?
    let (held, touched) = spawned.held_part(&world);
    let Some(part) = held else {
        return Ok(LiftOutcome {
            closed_width_m,
            ..outcome(LiftFailure::NothingGrasped { touching: touched }, None)
        });
    };
    let relative = |world: &World| {
        world.bodies[palm].position().inverse() * world.bodies[world.part_bodies[part]].position()
    };
    let before = relative(&world);

    // 3. Lift straight up, then hold.
    let lift_steps = ((params.lift_m / params.lift_speed_m_s) / f64::from(DT_S)).ceil() as usize;
    for k in 1..=lift_steps {
        let up = params.lift_m as f32 * k as f32 / lift_steps as f32;
        world.bodies[palm].set_next_kinematic_position(Translation3::new(0.0, 0.0, up) * palm_pose);
        world.step();
    }
    for _ in 0..((params.hold_s / f64::from(DT_S)).ceil() as usize) {
        world.step();
    }
    Ok(LiftOutcome::held(
        part,
        scene.parts[part].part.name.clone(),
        &before,
        &relative(&world),
        closed_width_m,
        params,
    ))
}

/// The jaw's opening for the approach to a grasp of `width_m` ([`LiftParams::open_width_m`],
/// else the width plus the margin, within the limits), once the width and the parameters are
/// checked.
pub(crate) fn open_width_m(
    gripper: &Gripper,
    width_m: f64,
    params: &LiftParams,
) -> Result<f64, LiftError> {
    let (d_min, d_max) = (gripper.d_min_m(), gripper.d_max_m());
    if !(width_m.is_finite() && (d_min - 1e-9..=d_max + 1e-9).contains(&width_m)) {
        return Err(LiftError::Width {
            width_m,
            d_min_m: d_min,
            d_max_m: d_max,
        });
    }
    for (name, v) in [
        ("grip_force_n", params.grip_force_n),
        ("close_speed_m_s", params.close_speed_m_s),
        ("lift_m", params.lift_m),
        ("lift_speed_m_s", params.lift_speed_m_s),
        ("hold_s", params.hold_s),
        ("max_slip_m", params.max_slip_m),
        ("max_twist_rad", params.max_twist_rad),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(LiftError::Param(name));
        }
    }
    Ok(params
        .open_width_m
        .unwrap_or(width_m + params.open_margin_m.max(0.0))
        .max(width_m)
        .min(d_max))
}

/// The pre-grasp pose of a grasp: backed off along its approach axis by
/// [`LiftParams::pregrasp_offset_m`].
pub(crate) fn pregrasp(gripper: &Gripper, base_from_tool: &Pose, params: &LiftParams) -> Pose {
    let approach = base_from_tool.rotation * gripper.approach_axis();
    Translation3::from(-approach * params.pregrasp_offset_m.max(0.0)) * base_from_tool
}

/// The approach sweep: the open `hand` from the pre-grasp pose to the grasp in 1 mm steps
/// against the scene's bin and part hulls; the first contact, if any, as a failure.
pub(crate) fn approach_failure(
    scene: &Scene,
    hand: &Hand,
    base_from_tool: &Pose,
    gripper: &Gripper,
    params: &LiftParams,
) -> Option<LiftFailure> {
    let obstacles = Obstacles::new(scene);
    let approach = base_from_tool.rotation * gripper.approach_axis();
    let offset = params.pregrasp_offset_m.max(0.0);
    let steps = (offset / 0.001).ceil() as usize;
    (0..=steps).find_map(|k| {
        let remaining = offset * (1.0 - k as f64 / steps.max(1) as f64);
        let pose = Translation3::from(-approach * remaining) * base_from_tool;
        hand.first_hit(&pose.cast(), &obstacles)
            .map(|with| LiftFailure::ApproachCollision {
                with: obstacles.describe(with, scene),
                remaining_m: remaining,
            })
    })
}

impl LiftOutcome {
    /// A failed lift.
    pub(crate) fn failed(
        failure: LiftFailure,
        part: Option<usize>,
        part_name: Option<String>,
        closed_width_m: f64,
    ) -> Self {
        Self {
            success: false,
            part,
            part_name,
            failure: Some(failure),
            moved_m: 0.0,
            rotated_rad: 0.0,
            closed_width_m,
        }
    }

    /// A lift that closed on `part`: it succeeds unless the part moved relative to the
    /// fingers from `before` (when they closed) to `after` (the end of the hold) by more than
    /// the slip or twist bounds.
    pub(crate) fn held(
        part: usize,
        part_name: String,
        before: &Isometry3<f32>,
        after: &Isometry3<f32>,
        closed_width_m: f64,
        params: &LiftParams,
    ) -> Self {
        let moved_m = f64::from((after.translation.vector - before.translation.vector).norm());
        let rotated_rad = f64::from(before.rotation.angle_to(&after.rotation));
        let failure = if moved_m > params.max_slip_m {
            Some(LiftFailure::Slipped { moved_m })
        } else if rotated_rad > params.max_twist_rad {
            Some(LiftFailure::Twisted { rotated_rad })
        } else {
            None
        };
        Self {
            success: failure.is_none(),
            part: Some(part),
            part_name: Some(part_name),
            failure,
            moved_m,
            rotated_rad,
            closed_width_m,
        }
    }
}

/// The scene's solids for the approach sweep: bin boxes and part hulls, base frame.
struct Obstacles {
    /// `(owner, pose, shape, world AABB)`; owner `None` is the bin.
    solids: Vec<(
        Option<usize>,
        Isometry3<f32>,
        SharedShape,
        parry3d::bounding_volume::Aabb,
    )>,
}

impl Obstacles {
    fn new(scene: &Scene) -> Self {
        let mut solids = Vec::new();
        for (center, half) in scene.bin.boxes() {
            let pose = Isometry3::translation(center[0] as f32, center[1] as f32, center[2] as f32);
            let shape = SharedShape::new(Cuboid::new(
                nalgebra::Vector3::new(half[0], half[1], half[2]).cast(),
            ));
            solids.push((None, pose, shape.clone(), shape.compute_aabb(&pose)));
        }
        for placed in &scene.parts {
            let pose: Isometry3<f32> = placed.pose().cast();
            for hull in &placed.part.hulls {
                let pts: Vec<Point<f32>> = hull.iter().map(|v| Point::from(*v)).collect();
                if let Some(poly) = ConvexPolyhedron::from_convex_hull(&pts) {
                    let shape = SharedShape::new(poly);
                    solids.push((
                        Some(placed.id),
                        pose,
                        shape.clone(),
                        shape.compute_aabb(&pose),
                    ));
                }
            }
        }
        Self { solids }
    }

    fn describe(&self, index: usize, scene: &Scene) -> String {
        match self.solids[index].0 {
            None => "the bin".to_owned(),
            Some(k) => format!("part {k} ({})", scene.parts[k].part.name),
        }
    }
}

/// Solids placed in a frame: `(frame_from_solid, shape)`.
type Solids = Vec<(Isometry3<f32>, SharedShape)>;

/// The gripper as solids in the tool frame with the jaw at a given opening.
pub(crate) struct Hand {
    /// Palm solids.
    palm: Solids,
    /// Per finger: its solids in the finger frame (= tool frame at `d0`), and the finger frame's
    /// offset from the tool frame at the opening.
    fingers: Vec<(Solids, Vector3)>,
    /// The opening it was made at, less `d0`: the widest the jaw opens in a world.
    max_from_d0_m: f64,
}

fn body_shape(body: &Body) -> Option<(Isometry3<f32>, SharedShape)> {
    match body {
        Body::Box {
            center,
            half_extents,
        } => Some((
            Isometry3::translation(center.x as f32, center.y as f32, center.z as f32),
            SharedShape::new(Cuboid::new(half_extents.cast())),
        )),
        Body::Hull { points } => {
            let pts: Vec<Point<f32>> = points.iter().map(|p| p.cast()).collect();
            ConvexPolyhedron::from_convex_hull(&pts)
                .map(|s| (Isometry3::identity(), SharedShape::new(s)))
        }
    }
}

impl Hand {
    pub(crate) fn new(gripper: &Gripper, opening_from_d0_m: f64) -> Self {
        let palm = gripper.palm().iter().filter_map(body_shape).collect();
        let fingers = gripper
            .fingers()
            .iter()
            .enumerate()
            .map(|(j, finger)| {
                let mut solids: Vec<_> = finger.bodies.iter().filter_map(body_shape).collect();
                // The contact surface as small balls just behind it.
                for sp in gripper.surface().iter().filter(|sp| sp.finger == j) {
                    let c = (sp.p - sp.n * f64::from(CONTACT_BALL_M)).cast::<f32>();
                    solids.push((
                        Isometry3::translation(c.x, c.y, c.z),
                        SharedShape::new(Ball::new(CONTACT_BALL_M)),
                    ));
                }
                (solids, finger.motion * opening_from_d0_m)
            })
            .collect();
        Self {
            palm,
            fingers,
            max_from_d0_m: opening_from_d0_m,
        }
    }

    /// The first obstacle any hand solid overlaps with the tool at `base_from_tool`.
    fn first_hit(&self, base_from_tool: &Isometry3<f32>, obstacles: &Obstacles) -> Option<usize> {
        let finger_solids = self.fingers.iter().flat_map(|(solids, offset)| {
            let frame = base_from_tool * Translation3::from(offset.cast::<f32>());
            solids
                .iter()
                .map(move |(local, shape)| (frame * local, shape))
        });
        let solids: Vec<(Isometry3<f32>, &SharedShape)> = self
            .palm
            .iter()
            .map(|(local, shape)| (base_from_tool * local, shape))
            .chain(finger_solids)
            .collect();
        let aabbs: Vec<_> = solids
            .iter()
            .map(|(pose, shape)| shape.compute_aabb(pose))
            .collect();
        obstacles
            .solids
            .iter()
            .position(|(_, opose, oshape, oaabb)| {
                use parry3d::bounding_volume::BoundingVolume;
                solids.iter().zip(&aabbs).any(|((pose, shape), aabb)| {
                    aabb.intersects(oaabb)
                        && intersection_test(pose, shape.as_ref(), opose, oshape.as_ref())
                            .unwrap_or(false)
                })
            })
    }

    /// Adds the hand to a world: a kinematic palm at `palm_pose`, and one dynamic body per
    /// finger on a prismatic joint whose motor pushes with at most `grip_force_n`; the jaw
    /// is still until [`SpawnedHand::drive`] moves it. `closed_from_d0_m` is the closed
    /// jaw's width less `d0`.
    pub(crate) fn spawn(
        &self,
        world: &mut World,
        palm_pose: &Isometry3<f32>,
        gripper: &Gripper,
        grip_force_n: f64,
        closed_from_d0_m: f64,
    ) -> SpawnedHand {
        let collider = |(local, shape): &(Isometry3<f32>, SharedShape)| {
            ColliderBuilder::new(shape.clone())
                .position(*local)
                .density(0.0)
                .friction(FRICTION)
                .build()
        };
        let (palm, _) = world.insert_body(
            RigidBodyBuilder::kinematic_position_based()
                .pose(*palm_pose)
                .build(),
            self.palm.iter().map(collider).collect(),
        );
        let mut fingers = Vec::new();
        for ((solids, offset), finger) in self.fingers.iter().zip(gripper.fingers()) {
            let pose = palm_pose * Translation3::from(offset.cast::<f32>());
            let body = RigidBodyBuilder::dynamic()
                .pose(pose)
                .gravity_scale(0.0)
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(
                    Point::origin(),
                    FINGER_MASS_KG,
                    nalgebra::Vector3::repeat(1e-5),
                ))
                .build();
            let (handle, colliders) =
                world.insert_body(body, solids.iter().map(collider).collect());
            // Joint coordinate s: the finger's displacement along its unit axis from `d0`.
            let m = finger.motion.norm();
            let axis = UnitVector::new_normalize(finger.motion.cast::<f32>());
            let s_open = (offset.norm() * offset.dot(&finger.motion).signum()) as f32;
            let s_closed = (m * closed_from_d0_m) as f32;
            let joint = PrismaticJointBuilder::new(axis)
                .limits([s_closed.min(s_open), s_open.max(s_closed)])
                .motor_model(MotorModel::ForceBased)
                .motor_velocity(0.0, MOTOR_DAMPING_N_S_PER_M)
                .motor_max_force(grip_force_n as f32)
                .contacts_enabled(false);
            let joint = world.insert_joint(palm, handle, joint);
            fingers.push(SpawnedFinger {
                body: handle,
                colliders,
                joint,
                stroke_per_width: m,
            });
        }
        SpawnedHand {
            palm,
            fingers,
            s_range: (closed_from_d0_m, self.max_from_d0_m),
        }
    }
}

/// One finger of a hand in a world.
pub(crate) struct SpawnedFinger {
    body: RigidBodyHandle,
    colliders: Vec<ColliderHandle>,
    joint: ImpulseJointHandle,
    /// Joint travel per metre of jaw width (the length of the finger's motion vector).
    stroke_per_width: f64,
}

/// A hand added to a world by [`Hand::spawn`].
pub(crate) struct SpawnedHand {
    /// The kinematic palm.
    pub(crate) palm: RigidBodyHandle,
    fingers: Vec<SpawnedFinger>,
    /// The jaw's width range less `d0`: closed, widest.
    s_range: (f64, f64),
}

impl SpawnedHand {
    /// The jaw width now, from where the fingers are relative to the palm, metres.
    pub(crate) fn width_m(&self, world: &World, gripper: &Gripper) -> f64 {
        let palm_inv = world.bodies[self.palm].position().inverse();
        let mut width = gripper.d0_m();
        for (f, finger) in self.fingers.iter().zip(gripper.fingers()) {
            let offset = (palm_inv * world.bodies[f.body].position())
                .translation
                .vector
                .cast::<f64>();
            let m = finger.motion;
            width += offset.dot(&m) / m.norm_squared() / gripper.fingers().len() as f64;
        }
        width
    }

    /// Drives the jaw at `speed_m_s` (negative: closing) toward `target_width_m`, where the
    /// fingers stop (`None`: the jaw's limit); the motor's force bound stops them on a part.
    pub(crate) fn drive(
        &self,
        world: &mut World,
        gripper: &Gripper,
        speed_m_s: f64,
        target_width_m: Option<f64>,
    ) {
        let d0 = gripper.d0_m();
        let (closed, widest) = self.s_range;
        let target = target_width_m.map_or(if speed_m_s < 0.0 { closed } else { widest }, |w| {
            (w - d0).clamp(closed, widest)
        });
        for f in &self.fingers {
            let m = f.stroke_per_width;
            let (lo, hi) = if speed_m_s < 0.0 {
                (target, widest)
            } else {
                (closed, target)
            };
            if let Some(joint) = world.joint_mut(f.joint) {
                joint
                    .set_limits(JointAxis::LinX, [(m * lo) as f32, (m * hi) as f32])
                    .set_motor_velocity(
                        JointAxis::LinX,
                        (speed_m_s * m) as f32,
                        MOTOR_DAMPING_N_S_PER_M,
                    );
            }
        }
    }

    /// The farthest any part of the hand reaches from the palm's origin, metres (with the jaw
    /// as it is now).
    pub(crate) fn reach_m(&self, world: &World) -> f64 {
        let origin = world.bodies[self.palm].translation();
        let bodies = std::iter::once(self.palm).chain(self.fingers.iter().map(|f| f.body));
        let mut reach: f32 = 0.0;
        for body in bodies {
            for c in world.bodies[body].colliders() {
                let aabb = world.colliders[*c].compute_aabb();
                for corner in aabb.vertices() {
                    reach = reach.max((corner.coords - origin).norm());
                }
            }
        }
        f64::from(reach)
    }

    /// Puts the hand at `palm_pose` at once, fingers where they are relative to the palm, at
    /// rest: a move through free space, where nothing would touch it.
    pub(crate) fn teleport(&self, world: &mut World, palm_pose: &Isometry3<f32>) {
        let palm_from_world = world.bodies[self.palm].position().inverse();
        for f in &self.fingers {
            let palm_from_finger = palm_from_world * world.bodies[f.body].position();
            let body = &mut world.bodies[f.body];
            body.set_position(palm_pose * palm_from_finger, true);
            body.set_linvel(nalgebra::Vector3::zeros(), true);
            body.set_angvel(nalgebra::Vector3::zeros(), true);
        }
        world.bodies[self.palm].set_position(*palm_pose, true);
    }

    /// Sets the bound on each finger's force, newtons.
    pub(crate) fn set_force(&self, world: &mut World, grip_force_n: f64) {
        for f in &self.fingers {
            if let Some(joint) = world.joint_mut(f.joint) {
                joint.set_motor_max_force(JointAxis::LinX, grip_force_n as f32);
            }
        }
    }

    /// The part touching every finger, if any, and every part touching some finger (sorted).
    pub(crate) fn held_part(&self, world: &World) -> (Option<usize>, Vec<usize>) {
        let touched: Vec<Vec<usize>> = self
            .fingers
            .iter()
            .map(|f| {
                let mut parts: Vec<usize> = f
                    .colliders
                    .iter()
                    .flat_map(|c| world.touching(*c))
                    .filter_map(|c| world.parent(c))
                    .filter_map(|b| world.part_bodies.iter().position(|p| *p == b))
                    .collect();
                parts.sort_unstable();
                parts.dedup();
                parts
            })
            .collect();
        let held = touched.first().and_then(|first| {
            first
                .iter()
                .copied()
                .find(|k| touched.iter().all(|t| t.contains(k)))
        });
        let mut touching: Vec<usize> = touched.into_iter().flatten().collect();
        touching.sort_unstable();
        touching.dedup();
        (held, touching)
    }
}
