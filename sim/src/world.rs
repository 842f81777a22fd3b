//! The rapier world shared by settling and the lift test: the bin as fixed boxes, every part a
//! dynamic body made of its convex pieces.

use rapier3d::prelude::*;

use crate::scene::{Bin, PlacedPart};

/// Physics step, seconds. Small parts (a 10 mm dowel) need 240 Hz not to tunnel.
pub(crate) const DT_S: f32 = 1.0 / 240.0;
/// Friction coefficient between parts, bin and fingers.
pub const FRICTION: f32 = 0.6;
/// The typical size of a part, for rapier's length-dependent tolerances, metres.
const LENGTH_UNIT_M: f32 = 0.05;
/// The natural frequency of rapier's contact springs, Hz. Rapier's contacts are soft: a
/// sustained push sinks one body into another until the spring carries it. At rapier's
/// default of 30 Hz the fingers' 28 N squeeze sank the flat pads 7.5 mm into each end face of
/// a 48.5 mm pin held lengthwise, and closing from 3 mm higher on it they passed through the
/// pin altogether. At 300 Hz they stop within 0.1 mm of its faces, and a pin resting on the
/// floor no longer sinks 0.3 mm into it.
const CONTACT_NATURAL_FREQUENCY_HZ: f32 = 300.0;
/// Rapier's solver iterations per step. A grip is many small contacts (the pads' balls)
/// between two fingers on joints and a part; at rapier's default of 4 the solve is far from
/// converged. A 143 g pin held 10 mm from its middle by the flat pads then turned 7–43° in
/// the grip on the lift (past the 30° a lift allows at two of four heights), though friction
/// along the pads' contact lines (µF·L/4 a pad) should carry five times its 0.014 N·m. At 12
/// it turns by about 1–10°, and scenes take about 13 % longer to settle.
const SOLVER_ITERATIONS: usize = 12;
/// Restitution: industrial parts barely bounce.
pub(crate) const RESTITUTION: f32 = 0.05;

/// A rapier world and the handles the sim needs.
pub(crate) struct World {
    pub(crate) bodies: RigidBodySet,
    pub(crate) colliders: ColliderSet,
    joints: ImpulseJointSet,
    multibody: MultibodyJointSet,
    islands: IslandManager,
    broad_phase: DefaultBroadPhase,
    narrow_phase: NarrowPhase,
    ccd: CCDSolver,
    pipeline: PhysicsPipeline,
    params: IntegrationParameters,
    /// One body per part, in the scene's order.
    pub(crate) part_bodies: Vec<RigidBodyHandle>,
}

impl World {
    /// A world with the bin and no parts.
    pub(crate) fn new(bin: &Bin) -> Self {
        let mut colliders = ColliderSet::new();
        for (center, half) in bin.boxes() {
            let c = ColliderBuilder::cuboid(half[0] as f32, half[1] as f32, half[2] as f32)
                .translation(vector![
                    center[0] as f32,
                    center[1] as f32,
                    center[2] as f32
                ])
                .friction(FRICTION)
                .restitution(RESTITUTION)
                .build();
            colliders.insert(c);
        }
        // Parts are a few centimetres: rapier's tolerances scale with `length_unit` (its
        // default of 1 m lets contacts sink about a millimetre, enough to bury a pin's
        // underside in the floor and to let fingertips slip into a part).
        let params = IntegrationParameters {
            dt: DT_S,
            length_unit: LENGTH_UNIT_M,
            contact_natural_frequency: CONTACT_NATURAL_FREQUENCY_HZ,
            num_solver_iterations: SOLVER_ITERATIONS,
            ..IntegrationParameters::default()
        };
        Self {
            bodies: RigidBodySet::new(),
            colliders,
            joints: ImpulseJointSet::new(),
            multibody: MultibodyJointSet::new(),
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::new(),
            narrow_phase: NarrowPhase::new(),
            ccd: CCDSolver::new(),
            pipeline: PhysicsPipeline::new(),
            params,
            part_bodies: Vec::new(),
        }
    }

    /// Adds a part as a dynamic body at `pose`; returns its handle.
    pub(crate) fn add_part(&mut self, placed: &PlacedPart, pose: Isometry<f32>) -> RigidBodyHandle {
        let body = RigidBodyBuilder::dynamic()
            .pose(pose)
            .ccd_enabled(true)
            .build();
        let handle = self.bodies.insert(body);
        let shapes: Vec<(Isometry<f32>, SharedShape)> = placed
            .part
            .hulls
            .iter()
            .filter_map(|h| {
                let pts: Vec<Point<f32>> = h.iter().map(|v| Point::from(*v)).collect();
                SharedShape::convex_hull(&pts).map(|s| (Isometry::identity(), s))
            })
            .collect();
        // Spread the part's mass over its pieces by a uniform density.
        let volume: f32 = shapes
            .iter()
            .map(|(_, s)| s.mass_properties(1.0).mass())
            .sum();
        let density = (placed.part.mass_kg as f32 / volume.max(1e-12)).max(1.0);
        let collider = ColliderBuilder::compound(shapes)
            .density(density)
            .friction(FRICTION)
            .restitution(RESTITUTION)
            .build();
        self.colliders
            .insert_with_parent(collider, handle, &mut self.bodies);
        self.part_bodies.push(handle);
        handle
    }

    /// Adds a body with its colliders, attached to nothing.
    pub(crate) fn insert_body(
        &mut self,
        body: RigidBody,
        colliders: Vec<Collider>,
    ) -> (RigidBodyHandle, Vec<ColliderHandle>) {
        let handle = self.bodies.insert(body);
        let cs = colliders
            .into_iter()
            .map(|c| {
                self.colliders
                    .insert_with_parent(c, handle, &mut self.bodies)
            })
            .collect();
        (handle, cs)
    }

    /// Joins two bodies.
    pub(crate) fn insert_joint(
        &mut self,
        a: RigidBodyHandle,
        b: RigidBodyHandle,
        joint: impl Into<GenericJoint>,
    ) -> ImpulseJointHandle {
        self.joints.insert(a, b, joint, true)
    }

    /// A joint's description, to change its limits or motor (wakes the bodies it joins).
    pub(crate) fn joint_mut(&mut self, handle: ImpulseJointHandle) -> Option<&mut GenericJoint> {
        self.joints.get_mut(handle, true).map(|j| &mut j.data)
    }

    /// One physics step under gravity.
    pub(crate) fn step(&mut self) {
        self.pipeline.step(
            &vector![0.0, 0.0, -9.81],
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.joints,
            &mut self.multibody,
            &mut self.ccd,
            &(),
            &(),
        );
    }

    /// Whether every part is asleep.
    pub(crate) fn parts_asleep(&self) -> usize {
        self.part_bodies
            .iter()
            .filter(|h| self.bodies.get(**h).is_some_and(RigidBody::is_sleeping))
            .count()
    }

    /// Whether collider `c` touches anything with an active contact; returns the other
    /// colliders it touches.
    pub(crate) fn touching(&self, c: ColliderHandle) -> Vec<ColliderHandle> {
        self.narrow_phase
            .contact_pairs_with(c)
            .filter(|p| p.has_any_active_contact)
            .map(|p| {
                if p.collider1 == c {
                    p.collider2
                } else {
                    p.collider1
                }
            })
            .collect()
    }

    /// The body a collider belongs to.
    pub(crate) fn parent(&self, c: ColliderHandle) -> Option<RigidBodyHandle> {
        self.colliders.get(c).and_then(Collider::parent)
    }
}
