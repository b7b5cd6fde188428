//! The physics world of one kitchen: builds rapier bodies, colliders and joints for a layout
//! (fixed furniture, the nine articulated object joints, the kettle, the arm as a multibody),
//! steps it, and reads/writes the robot joints and the 15 object DoFs. Also lists the visual
//! parts for the scene description.
//!
//! Joint choices (see the crate docs for measurements): the arm is a rapier multibody whose
//! joints carry stiff acceleration-level PD motors and *no* rapier limits (limits on multibody
//! joints went NaN in the probes); limits are enforced by the controller, which clamps targets.
//! Arm links ignore gravity (the Panda's controller compensates it). Kitchen objects hang on
//! impulse joints with limits and a velocity-zero motor capped at a small force (friction that
//! keeps them where they are pushed).

use crate::layout::{
    ISLAND_ABS_Y, ISLAND_TOP, ISLAND_X, KETTLE_RADIUS, Layout, Mounted, Slot, slide_direction,
};
use crate::robot::{self, ARM_DOF, ROBOT_DOF};
use crate::scene::{Material, PartPose, SceneDescription, Shape, VisualPart};
use rapier3d::glamx::{DMat4, DQuat, DVec3};
use rapier3d::prelude::*;

/// Number of observable object DoFs.
pub const OBJECT_DOF: usize = 15;
/// Number of articulated (1-DoF) object joints.
pub const JOINT_OBJECTS: usize = 9;
/// Object DoF names, in observation order (the vocabulary's catalogue).
pub use cacti_core::catalog::OBJECT_DOF_NAMES;
/// Limits of the nine object joints (rad or m).
pub const JOINT_LIMITS: [(f64, f64); JOINT_OBJECTS] = [
    (-1.57, 0.0),
    (-1.57, 0.0),
    (-1.57, 0.0),
    (-1.57, 0.0),
    (-0.7, 0.0),
    (0.0, 0.44),
    (-1.57, 0.0),
    (0.0, 1.57),
    (-2.094, 0.0),
];
/// The range of every object DoF, used by the solved rule (0.15 x range) and the reward bonus.
/// The kettle's position DoFs use 0.5 m and its rotation-vector DoFs pi rad (our choice).
pub const DOF_RANGE: [f64; OBJECT_DOF] = [
    1.57,
    1.57,
    1.57,
    1.57,
    0.7,
    0.44,
    1.57,
    1.57,
    2.094,
    0.5,
    0.5,
    0.5,
    std::f64::consts::PI,
    std::f64::consts::PI,
    std::f64::consts::PI,
];

const G_FURN: Group = Group::GROUP_1;
const G_OBJ: Group = Group::GROUP_2;
const G_KETTLE: Group = Group::GROUP_3;
const G_ARM: Group = Group::GROUP_4;

fn groups(kind: Group) -> InteractionGroups {
    let filter = if kind == G_FURN || kind == G_OBJ {
        G_ARM | G_KETTLE
    } else if kind == G_KETTLE {
        G_FURN | G_OBJ | G_ARM
    } else {
        G_FURN | G_OBJ | G_KETTLE
    };
    InteractionGroups::new(kind, filter, InteractionTestMode::And)
}

fn visual_only() -> InteractionGroups {
    InteractionGroups::none()
}

/// Physics constants of the arm drive and the stepping; see `Env` for the control side.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhysicsConfig {
    /// Physics step (s).
    pub dt: f32,
    /// Solver iterations (rapier's internal substeps) per physics step.
    pub solver_iterations: usize,
    /// PD motor stiffness / damping (acceleration-based, 1/s^2 and 1/s).
    pub arm_stiffness: f32,
    pub arm_damping: f32,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        PhysicsConfig {
            dt: 0.02,
            solver_iterations: 4,
            arm_stiffness: 6400.0,
            arm_damping: 160.0,
        }
    }
}

/// Torque (or force) limits of the arm motors and fingers.
const ARM_MAX_FORCE: [f32; ROBOT_DOF] = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0, 70.0, 70.0];

/// Finger position servo (force-based: N/m and N s/m), so the grip force does not depend on
/// the fingers' small mass.
const FINGER_STIFFNESS: f32 = 4000.0;
const FINGER_DAMPING: f32 = 60.0;

/// How an object joint moves its body.
#[derive(Clone, Copy, Debug)]
enum JointKind {
    Revolute { pivot: DVec3, axis: DVec3 },
    Prismatic { dir: DVec3 },
}

#[derive(Clone, Copy, Debug)]
struct ObjectJoint {
    body: RigidBodyHandle,
    kind: JointKind,
    pos0: DVec3,
    rot0: DQuat,
    /// The handle's grasp point in the body frame.
    handle_local: DVec3,
}

/// The rapier state that a snapshot copies.
#[derive(Clone)]
pub struct PhysicsState {
    pub bodies: RigidBodySet,
    pub colliders: ColliderSet,
    pub impulse_joints: ImpulseJointSet,
    pub multibody_joints: MultibodyJointSet,
    pub islands: IslandManager,
    pub broad_phase: BroadPhaseBvh,
    pub narrow_phase: NarrowPhase,
}

/// The mount poses of the four context objects (position and quaternion x, y, z, w).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectPoses {
    pub hinge_cabinet: (DVec3, DQuat),
    pub microwave: (DVec3, DQuat),
    pub slide_cabinet: (DVec3, DQuat),
}

/// One kitchen's physics.
pub struct Kitchen {
    pub layout: Layout,
    pub state: PhysicsState,
    pub config: PhysicsConfig,
    pipeline: PhysicsPipeline,
    ccd: CCDSolver,
    params: IntegrationParameters,
    arm_links: [RigidBodyHandle; ROBOT_DOF],
    /// Multibody link ids of the 9 robot joints.
    link_ids: [usize; ROBOT_DOF],
    objects: [ObjectJoint; JOINT_OBJECTS],
    kettle: RigidBodyHandle,
    kettle_pos0: DVec3,
    visuals: Vec<(ColliderHandle, Shape, Material, bool)>,
}

fn pose(p: DVec3, r: DQuat) -> Pose {
    Pose::from_parts(p.as_vec3(), r.as_quat())
}

fn to_d(p: &Pose) -> (DVec3, DQuat) {
    (p.translation.as_dvec3(), p.rotation.as_dquat())
}

/// Rotation taking local x to `axis`.
fn x_to(axis: DVec3) -> DQuat {
    DQuat::from_rotation_arc(DVec3::X, axis.normalize())
}

/// Rotation taking local y to `axis` (for rapier's y-axis cylinders and capsules).
fn y_to(axis: DVec3) -> DQuat {
    DQuat::from_rotation_arc(DVec3::Y, axis.normalize())
}

struct Builder {
    state: PhysicsState,
    visuals: Vec<(ColliderHandle, Shape, Material, bool)>,
    ground: RigidBodyHandle,
}

impl Builder {
    fn new() -> Builder {
        let mut state = PhysicsState {
            bodies: RigidBodySet::new(),
            colliders: ColliderSet::new(),
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
        };
        let ground = state.bodies.insert(RigidBodyBuilder::fixed());
        Builder {
            state,
            visuals: Vec::new(),
            ground,
        }
    }

    /// Add a part given its world pose at build time, attached to `body` (pose `body_pose`).
    #[allow(clippy::too_many_arguments)]
    fn part(
        &mut self,
        body: RigidBodyHandle,
        body_pose: (DVec3, DQuat),
        shape: Shape,
        world_pos: DVec3,
        world_rot: DQuat,
        material: Material,
        groups: InteractionGroups,
        density: f32,
        friction: f32,
    ) -> ColliderHandle {
        let inv = body_pose.1.conjugate();
        let local_pos = inv * (world_pos - body_pose.0);
        let local_rot = inv * world_rot;
        let builder = match shape {
            Shape::Box { half_extents: h } => ColliderBuilder::cuboid(h[0], h[1], h[2]),
            Shape::Cylinder {
                radius,
                half_height,
            } => ColliderBuilder::cylinder(half_height, radius),
            Shape::Capsule {
                radius,
                half_height,
            } => ColliderBuilder::capsule_y(half_height, radius),
        };
        let collider = builder
            .position(pose(local_pos, local_rot))
            .collision_groups(groups)
            .density(density)
            .friction(friction)
            .build();
        let h = self
            .state
            .colliders
            .insert_with_parent(collider, body, &mut self.state.bodies);
        let dynamic = body != self.ground;
        self.visuals.push((h, shape, material, dynamic));
        h
    }

    fn fixed_box(
        &mut self,
        center: DVec3,
        half: DVec3,
        yaw: f64,
        material: Material,
        collide: bool,
    ) {
        let g = if collide {
            groups(G_FURN)
        } else {
            visual_only()
        };
        let shape = Shape::Box {
            half_extents: [half.x as f32, half.y as f32, half.z as f32],
        };
        let ground = self.ground;
        self.part(
            ground,
            (DVec3::ZERO, DQuat::IDENTITY),
            shape,
            center,
            DQuat::from_rotation_z(yaw),
            material,
            g,
            0.0,
            0.7,
        );
    }
}

fn boxs(hx: f64, hy: f64, hz: f64) -> Shape {
    Shape::Box {
        half_extents: [hx as f32, hy as f32, hz as f32],
    }
}

impl Kitchen {
    pub fn new(layout: Layout, config: PhysicsConfig) -> Kitchen {
        let mut b = Builder::new();

        build_furniture(&mut b, &layout);
        let mut objects = Vec::with_capacity(JOINT_OBJECTS);
        build_island_objects(&mut b, &layout, &mut objects);
        build_mounted_objects(&mut b, &layout, &mut objects);
        let (kettle, kettle_pos0) = build_kettle(&mut b, &layout);

        // The arm.
        let (arm_links, link_ids) = build_arm(&mut b);

        let objects: [ObjectJoint; JOINT_OBJECTS] = objects.try_into().expect("nine object joints");
        let mut params = IntegrationParameters::default();
        params.dt = config.dt;
        params.num_solver_iterations = config.solver_iterations;
        let mut k = Kitchen {
            layout,
            state: b.state,
            config,
            pipeline: PhysicsPipeline::new(),
            ccd: CCDSolver::new(),
            params,
            arm_links,
            link_ids,
            objects,
            kettle,
            kettle_pos0,
            visuals: b.visuals,
        };
        k.set_robot_q(&robot::RESET_POSE);
        k
    }

    /// Advance one physics step.
    pub fn step_physics(&mut self) {
        let s = &mut self.state;
        self.pipeline.step(
            Vector::new(0.0, 0.0, -9.81),
            &self.params,
            &mut s.islands,
            &mut s.broad_phase,
            &mut s.narrow_phase,
            &mut s.bodies,
            &mut s.colliders,
            &mut s.impulse_joints,
            &mut s.multibody_joints,
            &mut SoftBodySet::default(),
            &mut self.ccd,
            &(),
            &(),
        );
    }

    /// Replace `state` and make the stepping start from a canonical point: a fresh pipeline
    /// (rapier's pipeline carries step-to-step workspace, e.g. deferred broad-phase updates)
    /// and every dynamic body marked as moved so the broad phase refreshes its boxes. Reset,
    /// snapshot and restore go through here, which makes replays exact.
    pub fn canonicalize(&mut self) {
        self.pipeline = PhysicsPipeline::new();
        self.ccd = CCDSolver::new();
        for (_, rb) in self.state.bodies.iter_mut() {
            if rb.is_dynamic() {
                let p = *rb.position();
                rb.set_position(p, false);
            }
        }
    }

    fn multibody_index(&self) -> MultibodyIndex {
        self.state
            .multibody_joints
            .rigid_body_link(self.arm_links[0])
            .expect("arm is a multibody")
            .multibody
    }

    /// Set motor targets (position and velocity) for the nine robot joints.
    pub fn set_robot_targets(&mut self, q: &[f64; ROBOT_DOF], qd: &[f64; ROBOT_DOF]) {
        let idx = self.multibody_index();
        let (k, c) = (self.config.arm_stiffness, self.config.arm_damping);
        let mb = self
            .state
            .multibody_joints
            .get_multibody_mut(idx)
            .expect("arm multibody");
        for i in 0..ROBOT_DOF {
            let link = mb.link_mut(self.link_ids[i]).expect("arm link");
            if i < ARM_DOF {
                link.joint
                    .data
                    .set_motor(JointAxis::AngX, q[i] as f32, qd[i] as f32, k, c);
            } else {
                link.joint.data.set_motor(
                    JointAxis::LinX,
                    q[i] as f32,
                    qd[i] as f32,
                    FINGER_STIFFNESS,
                    FINGER_DAMPING,
                );
            }
        }
    }

    /// Current robot joint positions.
    pub fn robot_q(&self) -> [f64; ROBOT_DOF] {
        let mb = self
            .state
            .multibody_joints
            .get_multibody(self.multibody_index())
            .expect("arm multibody");
        let mut q = [0.0; ROBOT_DOF];
        for i in 0..ROBOT_DOF {
            let c = mb
                .link(self.link_ids[i])
                .expect("arm link")
                .joint()
                .coords();
            q[i] = if i < ARM_DOF {
                c[3] as f64
            } else {
                c[0] as f64
            };
        }
        q
    }

    /// Current robot joint velocities.
    pub fn robot_qd(&self) -> [f64; ROBOT_DOF] {
        let mb = self
            .state
            .multibody_joints
            .get_multibody(self.multibody_index())
            .expect("arm multibody");
        let mut qd = [0.0; ROBOT_DOF];
        for i in 0..ROBOT_DOF {
            let link = mb.link(self.link_ids[i]).expect("arm link");
            qd[i] = mb.joint_velocity(link)[0] as f64;
        }
        qd
    }

    /// Teleport the robot to `q` at rest (targets follow).
    pub fn set_robot_q(&mut self, q: &[f64; ROBOT_DOF]) {
        let cur = self.robot_q();
        let idx = self.multibody_index();
        let s = &mut self.state;
        let mb = s
            .multibody_joints
            .get_multibody_mut(idx)
            .expect("arm multibody");
        // Generalized-coordinate offsets are rapier's assembly ids (they shift when the root
        // type is settled), so look them up each time.
        let mut disp = [0.0f32; 32];
        for i in 0..ROBOT_DOF {
            let id = mb.link(self.link_ids[i]).expect("arm link").assembly_id();
            disp[id] = (q[i] - cur[i]) as f32;
        }
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&s.bodies, false);
        mb.update_rigid_bodies(&mut s.bodies, true);
        for h in self.arm_links {
            if let Some(rb) = s.bodies.get_mut(h) {
                rb.set_linvel(Vector::ZERO, true);
                rb.set_angvel(Vector::ZERO, true);
            }
        }
        self.set_robot_targets(q, &[0.0; ROBOT_DOF]);
    }

    /// World position of the tool centre point (from the physics bodies).
    pub fn tcp_position(&self) -> DVec3 {
        let fk = robot::forward(&self.robot_q());
        fk.tcp.transform_point3(DVec3::ZERO)
    }

    /// The 15 object DoFs.
    pub fn object_dofs(&self) -> [f64; OBJECT_DOF] {
        let mut out = [0.0; OBJECT_DOF];
        for (i, o) in self.objects.iter().enumerate() {
            let (p, r) = to_d(self.state.bodies[o.body].position());
            out[i] = match o.kind {
                JointKind::Revolute { axis, .. } => {
                    let rel = r * o.rot0.conjugate();
                    let s = DVec3::new(rel.x, rel.y, rel.z).dot(axis);
                    2.0 * s.atan2(rel.w)
                }
                JointKind::Prismatic { dir } => (p - o.pos0).dot(dir),
            };
        }
        let (p, r) = to_d(self.state.bodies[self.kettle].position());
        let rv = r.to_scaled_axis();
        out[9..12].copy_from_slice(&p.to_array());
        out[12..15].copy_from_slice(&rv.to_array());
        out
    }

    /// Set the object DoFs at rest (joint values are clamped into their limits).
    pub fn set_object_dofs(&mut self, dofs: &[f64; OBJECT_DOF]) {
        for i in 0..JOINT_OBJECTS {
            let o = self.objects[i];
            let q = dofs[i].clamp(JOINT_LIMITS[i].0, JOINT_LIMITS[i].1);
            let (p, r) = match o.kind {
                JointKind::Revolute { pivot, axis } => {
                    let rq = DQuat::from_axis_angle(axis, q);
                    (pivot + rq * (o.pos0 - pivot), rq * o.rot0)
                }
                JointKind::Prismatic { dir } => (o.pos0 + dir * q, o.rot0),
            };
            let rb = &mut self.state.bodies[o.body];
            rb.set_position(pose(p, r), true);
            rb.set_linvel(Vector::ZERO, true);
            rb.set_angvel(Vector::ZERO, true);
        }
        let p = DVec3::new(dofs[9], dofs[10], dofs[11]);
        let r = DQuat::from_scaled_axis(DVec3::new(dofs[12], dofs[13], dofs[14]));
        let rb = &mut self.state.bodies[self.kettle];
        rb.set_position(pose(p, r), true);
        rb.set_linvel(Vector::ZERO, true);
        rb.set_angvel(Vector::ZERO, true);
    }

    /// The object DoFs of a freshly built kitchen (all joints at 0, the kettle at its spot).
    pub fn initial_object_dofs(&self) -> [f64; OBJECT_DOF] {
        let mut d = [0.0; OBJECT_DOF];
        d[9..12].copy_from_slice(&self.kettle_pos0.to_array());
        d
    }

    /// World position of an object joint's handle (grasp/push point) at the current state.
    pub fn handle_position(&self, joint: usize) -> DVec3 {
        let o = &self.objects[joint];
        let (p, r) = to_d(self.state.bodies[o.body].position());
        p + r * o.handle_local
    }

    /// World position of an object joint's handle if the joint were at `q` (the rest unchanged).
    pub fn handle_position_at(&self, joint: usize, q: f64) -> DVec3 {
        handle_at(&self.objects[joint], q)
    }

    /// The value of object joint `joint`, within its limits, that brings its handle nearest to the point `p`, and
    /// that least distance: where the hand holds a handle, the joint value its position implies.
    pub fn joint_value_nearest(&self, joint: usize, p: DVec3) -> (f64, f64) {
        value_nearest(&self.objects[joint], joint, p)
    }

    /// The pivot and axis of a revolute object joint, or the origin and direction of a sliding one.
    pub fn joint_axis(&self, joint: usize) -> (DVec3, DVec3) {
        match self.objects[joint].kind {
            JointKind::Revolute { pivot, axis } => (pivot, axis),
            JointKind::Prismatic { dir } => (self.objects[joint].pos0, dir),
        }
    }

    /// The kettle's current pose.
    pub fn kettle_pose(&self) -> (DVec3, DQuat) {
        to_d(self.state.bodies[self.kettle].position())
    }

    /// Mount poses of the cabinets and microwave (fixed per layout).
    pub fn object_poses(&self) -> ObjectPoses {
        ObjectPoses {
            hinge_cabinet: mount_pose(self.layout.hinge_cabinet, Mounted::HingeCabinet),
            microwave: mount_pose(self.layout.microwave, Mounted::Microwave),
            slide_cabinet: mount_pose(self.layout.slide_cabinet, Mounted::SlideCabinet),
        }
    }

    /// Append every visual part, at its current pose, to `out` (cleared first).
    pub fn write_scene(&self, out: &mut SceneDescription) {
        out.parts.clear();
        for &(h, shape, material, dynamic) in &self.visuals {
            let p = self.state.colliders[h].position();
            out.parts.push(VisualPart {
                shape,
                pose: PartPose {
                    translation: p.translation.to_array(),
                    rotation: p.rotation.to_array(),
                },
                material,
                dynamic,
            });
        }
    }

    /// Touching collider pairs right now, as materials with the deepest penetration (m); for
    /// diagnostics.
    pub fn contacts(&self) -> Vec<(Material, Material, f64)> {
        let mat = |h: ColliderHandle| {
            self.visuals
                .iter()
                .find(|v| v.0 == h)
                .map(|v| v.2)
                .unwrap_or(Material::Counter)
        };
        let mut out = vec![];
        for pair in self.state.narrow_phase.contact_pairs() {
            let depth = pair
                .manifolds()
                .iter()
                .flat_map(|m| m.points.iter())
                .map(|p| -(p.dist as f64))
                .fold(f64::NEG_INFINITY, f64::max);
            if depth > -0.001 {
                out.push((mat(pair.collider1), mat(pair.collider2), depth));
            }
        }
        out
    }

    /// Whether every body pose is finite.
    pub fn is_finite(&self) -> bool {
        self.state
            .bodies
            .iter()
            .all(|(_, b)| b.position().is_finite())
    }

    /// Deepest contact penetration (m) between colliding pairs right now (after a collision pass).
    pub fn max_penetration(&self) -> f64 {
        let mut worst = 0.0f64;
        for pair in self.state.narrow_phase.contact_pairs() {
            for m in pair.manifolds() {
                for pt in &m.points {
                    worst = worst.max(-(pt.dist as f64));
                }
            }
        }
        worst
    }
}

/// A handle bar of half length `half` along `axis`, standing off 0.046 m from its door (normal `n`).
#[allow(clippy::too_many_arguments)]
fn add_bar(
    b: &mut Builder,
    body: RigidBodyHandle,
    bp: (DVec3, DQuat),
    bar: DVec3,
    n: DVec3,
    axis: DVec3,
    half: f64,
    mat: Material,
) {
    let shape = Shape::Cylinder {
        radius: 0.008,
        half_height: half as f32,
    };
    b.part(
        body,
        bp,
        shape,
        bar,
        y_to(axis),
        mat,
        groups(G_OBJ),
        2000.0,
        0.9,
    );
    for e in [-0.9 * half, 0.9 * half] {
        let c = bar - n * 0.023 + axis * e;
        let yaw = n.y.atan2(n.x);
        b.part(
            body,
            bp,
            boxs(0.022, 0.005, 0.005),
            c,
            DQuat::from_rotation_z(yaw),
            mat,
            visual_only(),
            0.0,
            0.9,
        );
    }
}

fn object_body(b: &mut Builder, p: DVec3, r: DQuat) -> RigidBodyHandle {
    b.state.bodies.insert(
        RigidBodyBuilder::dynamic()
            .pose(pose(p, r))
            .gravity_scale(0.0)
            .linear_damping(0.5)
            .angular_damping(0.5),
    )
}

fn friction_motor(j: &mut GenericJoint, axis: JointAxis, max: f32) {
    j.set_motor_velocity(axis, 0.0, 1.0e3);
    j.set_motor_max_force(axis, max);
}

fn add_revolute(
    b: &mut Builder,
    pivot: DVec3,
    axis: DVec3,
    limits: (f64, f64),
    friction: f32,
    parts: impl FnOnce(&mut Builder, RigidBodyHandle, (DVec3, DQuat)) -> DVec3,
) -> ObjectJoint {
    let rot0 = x_to(axis);
    let body = object_body(b, pivot, rot0);
    parts(b, body, (pivot, rot0));
    let mut j = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
        .local_frame1(pose(pivot, rot0))
        .local_frame2(Pose::IDENTITY)
        .limits(JointAxis::AngX, [limits.0 as f32, limits.1 as f32])
        .contacts_enabled(false)
        .build();
    friction_motor(&mut j, JointAxis::AngX, friction);
    let ground = b.ground;
    b.state.impulse_joints.insert(ground, body, j, true);
    ObjectJoint {
        body,
        kind: JointKind::Revolute { pivot, axis },
        pos0: pivot,
        rot0,
        handle_local: DVec3::ZERO,
    }
}

fn add_prismatic(
    b: &mut Builder,
    origin: DVec3,
    dir: DVec3,
    limits: (f64, f64),
    friction: f32,
    parts: impl FnOnce(&mut Builder, RigidBodyHandle, (DVec3, DQuat)) -> DVec3,
) -> ObjectJoint {
    let rot0 = x_to(dir);
    let body = object_body(b, origin, rot0);
    parts(b, body, (origin, rot0));
    let mut j = GenericJointBuilder::new(JointAxesMask::LOCKED_PRISMATIC_AXES)
        .local_frame1(pose(origin, rot0))
        .local_frame2(Pose::IDENTITY)
        .limits(JointAxis::LinX, [limits.0 as f32, limits.1 as f32])
        .contacts_enabled(false)
        .build();
    friction_motor(&mut j, JointAxis::LinX, friction);
    let ground = b.ground;
    b.state.impulse_joints.insert(ground, body, j, true);
    ObjectJoint {
        body,
        kind: JointKind::Prismatic { dir },
        pos0: origin,
        rot0,
        handle_local: DVec3::ZERO,
    }
}

/// Centre of knob k (0..4) on the island top.
pub fn knob_center(layout: &Layout, k: usize) -> DVec3 {
    let s = layout.island.sign();
    DVec3::new(-0.38 + 0.10 * k as f64, s * 0.40, ISLAND_TOP)
}

/// The pose of a wall-mounted object in a slot: the centre of its back at the mount, and its yaw (the context's
/// position and quaternion of it).
pub fn mount_pose(s: Slot, m: Mounted) -> (DVec3, DQuat) {
    let mt = s.mount();
    (
        mt.point(0.0, m.size().1 / 2.0, 0.0),
        DQuat::from_rotation_z(mt.yaw()),
    )
}

/// World position of an object joint's handle with the joint at `q`.
fn handle_at(o: &ObjectJoint, q: f64) -> DVec3 {
    let local = o.rot0 * o.handle_local;
    match o.kind {
        JointKind::Revolute { pivot, axis } => {
            pivot + DQuat::from_axis_angle(axis, q) * (o.pos0 + local - pivot)
        }
        JointKind::Prismatic { dir } => o.pos0 + dir * q + local,
    }
}

/// The value of object joint `joint` (`o`), within its limits, whose handle is nearest to `p`, and that distance.
fn value_nearest(o: &ObjectJoint, joint: usize, p: DVec3) -> (f64, f64) {
    let (lo, hi) = JOINT_LIMITS[joint];
    let rest = o.pos0 + o.rot0 * o.handle_local;
    let free = match o.kind {
        JointKind::Revolute { pivot, axis } => {
            // the handle runs on a circle about the axis: the angle from its rest radius to p's
            let r = rest - pivot;
            let r_perp = r - axis * r.dot(axis);
            let v = p - pivot;
            let v_perp = v - axis * v.dot(axis);
            axis.dot(r_perp.cross(v_perp)).atan2(r_perp.dot(v_perp))
        }
        JointKind::Prismatic { dir } => dir.dot(p - rest) / dir.length_squared().max(1e-12),
    };
    let dist = |q: f64| (handle_at(o, q) - p).length();
    let q = if (lo..=hi).contains(&free) {
        free
    } else if dist(lo) <= dist(hi) {
        lo
    } else {
        hi
    };
    (q, dist(q))
}

/// The nine object joints of a layout without its physics: where each handle is at any joint value. Built by the
/// same code as a [`Kitchen`]'s joints, from the layout facts the joints depend on (the island's side, the
/// mounted objects' slots), so a frame set built from the context alone ([`crate::geometry`]) equals the
/// kitchen's.
pub struct JointFrames {
    objects: [ObjectJoint; JOINT_OBJECTS],
}

impl JointFrames {
    pub fn of(layout: &Layout) -> JointFrames {
        let mut b = Builder::new();
        let mut objects = Vec::with_capacity(JOINT_OBJECTS);
        build_island_objects(&mut b, layout, &mut objects);
        build_mounted_objects(&mut b, layout, &mut objects);
        JointFrames {
            objects: objects.try_into().expect("nine object joints"),
        }
    }

    /// As [`Kitchen::handle_position_at`].
    pub fn handle_position_at(&self, joint: usize, q: f64) -> DVec3 {
        handle_at(&self.objects[joint], q)
    }

    /// As [`Kitchen::joint_value_nearest`].
    pub fn joint_value_nearest(&self, joint: usize, p: DVec3) -> (f64, f64) {
        value_nearest(&self.objects[joint], joint, p)
    }
}

/// Pivot of the light switch lever.
pub fn light_pivot(layout: &Layout) -> DVec3 {
    DVec3::new(0.04, layout.island.sign() * 0.40, ISLAND_TOP + 0.01)
}

/// Capsule between two points in a link frame: (centre, rotation, half height).
fn segment(a: DVec3, b: DVec3) -> (DVec3, DQuat, f64) {
    let d = b - a;
    let len = d.length();
    let rot = if len > 1e-9 { y_to(d) } else { DQuat::IDENTITY };
    ((a + b) / 2.0, rot, len / 2.0)
}

/// Build the arm multibody; returns body handles and multibody link ids.
fn build_arm(b: &mut Builder) -> ([RigidBodyHandle; ROBOT_DOF], [usize; ROBOT_DOF]) {
    let base = b.state.bodies.insert(RigidBodyBuilder::fixed());
    let bp = (DVec3::ZERO, DQuat::IDENTITY);
    b.part(
        base,
        bp,
        Shape::Cylinder {
            radius: 0.09,
            half_height: 0.14,
        },
        DVec3::new(0.0, 0.0, 0.14),
        y_to(DVec3::Z),
        Material::RobotLink,
        groups(G_ARM),
        0.0,
        0.5,
    );
    let arm_group = groups(G_ARM);
    let q0 = robot::RESET_POSE;
    let fk = robot::forward(&q0);
    let x_to_z = DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_2);
    // Link segments (in each link's frame) and radii.
    let segs: [(DVec3, DVec3, f64); ARM_DOF] = [
        (DVec3::new(0.0, 0.0, -0.19), DVec3::ZERO, 0.065),
        (DVec3::ZERO, DVec3::new(0.0, -0.316, 0.0), 0.06),
        (DVec3::ZERO, DVec3::new(0.0825, 0.0, 0.0), 0.06),
        (DVec3::ZERO, DVec3::new(-0.0825, 0.384, 0.0), 0.055),
        (DVec3::new(0.0, 0.0, -0.03), DVec3::ZERO, 0.055),
        (DVec3::ZERO, DVec3::new(0.088, 0.0, 0.0), 0.05),
        (DVec3::ZERO, DVec3::new(0.0, 0.0, 0.07), 0.045),
    ];
    let mut handles = [base; ROBOT_DOF];
    let mut parent = base;
    for i in 0..ARM_DOF {
        let f = robot::Frame::from_mat(&fk.links[i]);
        let body = b.state.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(pose(f.pos, f.rot))
                .gravity_scale(0.0)
                .can_sleep(false),
        );
        let (a, e, r) = segs[i];
        let (c, rot, hh) = segment(a, e);
        let lp = (f.pos, f.rot);
        b.part(
            body,
            lp,
            Shape::Capsule {
                radius: r as f32,
                half_height: hh as f32,
            },
            f.pos + f.rot * c,
            f.rot * rot,
            Material::RobotLink,
            arm_group,
            700.0,
            0.6,
        );
        if i == ARM_DOF - 1 {
            // The hand on link 7.
            let hand = fk.links[i] * robot::hand_in_link7();
            let hf = robot::Frame::from_mat(&hand);
            b.part(
                body,
                lp,
                boxs(0.025, 0.095, 0.03),
                hf.pos + hf.rot * DVec3::new(0.0, 0.0, 0.03),
                hf.rot,
                Material::RobotHand,
                arm_group,
                1000.0,
                0.6,
            );
        }
        let (a_, d, alpha) = robot::DH[i];
        let pre = DMat4::from_rotation_x(alpha) * DMat4::from_translation(DVec3::new(a_, 0.0, 0.0));
        let pf = robot::Frame::from_mat(&pre);
        let frame1 = pose(pf.pos, pf.rot * x_to_z);
        let frame2 = pose(DVec3::new(0.0, 0.0, -d), x_to_z);
        let j = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
            .local_frame1(frame1)
            .local_frame2(frame2)
            .contacts_enabled(false)
            .motor_max_force(JointAxis::AngX, ARM_MAX_FORCE[i])
            .limits(
                JointAxis::AngX,
                [robot::LIMITS[i].0 as f32, robot::LIMITS[i].1 as f32],
            )
            .build();
        b.state
            .multibody_joints
            .insert(parent, body, j, true)
            .expect("arm joint");
        handles[i] = body;
        parent = body;
    }
    // Fingers: prismatic along the hand's +y and -y.
    let link7 = handles[ARM_DOF - 1];
    let hand = fk.links[ARM_DOF - 1] * robot::hand_in_link7();
    let hand_local = robot::Frame::from_mat(&robot::hand_in_link7());
    for (k, sgn) in [(0usize, 1.0f64), (1, -1.0)] {
        let opening = q0[ARM_DOF + k];
        let fmat =
            hand * DMat4::from_translation(DVec3::new(0.0, sgn * opening, robot::FINGER_BASE));
        let f = robot::Frame::from_mat(&fmat);
        let body = b.state.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(pose(f.pos, f.rot))
                .gravity_scale(0.0)
                .can_sleep(false),
        );
        let center = fmat.transform_point3(DVec3::new(0.0, sgn * 0.006, 0.023));
        b.part(
            body,
            (f.pos, f.rot),
            boxs(0.009, 0.006, 0.022),
            center,
            f.rot,
            Material::Finger,
            arm_group,
            8000.0,
            1.2,
        );
        let turn = DQuat::from_rotation_z(sgn * std::f64::consts::FRAC_PI_2);
        let frame1 = pose(
            hand_local.pos + hand_local.rot * DVec3::new(0.0, 0.0, robot::FINGER_BASE),
            hand_local.rot * turn,
        );
        let frame2 = pose(DVec3::ZERO, turn);
        let j = GenericJointBuilder::new(JointAxesMask::LOCKED_PRISMATIC_AXES)
            .local_frame1(frame1)
            .local_frame2(frame2)
            .contacts_enabled(false)
            .motor_model(JointAxis::LinX, MotorModel::ForceBased)
            .limits(
                JointAxis::LinX,
                [
                    robot::LIMITS[ARM_DOF + k].0 as f32,
                    robot::LIMITS[ARM_DOF + k].1 as f32,
                ],
            )
            .motor_max_force(JointAxis::LinX, ARM_MAX_FORCE[ARM_DOF + k])
            .build();
        b.state
            .multibody_joints
            .insert(link7, body, j, true)
            .expect("finger joint");
        handles[ARM_DOF + k] = body;
    }
    // Link ids and generalized-coordinate ids; coordinates start at zero: shift them to q0.
    let mut link_ids = [0; ROBOT_DOF];
    let mut dof_ids = [0; ROBOT_DOF];
    let mbi = b
        .state
        .multibody_joints
        .rigid_body_link(handles[0])
        .expect("arm")
        .multibody;
    for i in 0..ROBOT_DOF {
        let id = b
            .state
            .multibody_joints
            .rigid_body_link(handles[i])
            .expect("arm link")
            .id;
        link_ids[i] = id;
        let mb = b.state.multibody_joints.get_multibody(mbi).expect("arm");
        dof_ids[i] = mb.link(id).expect("link").assembly_id();
    }
    let mb = b
        .state
        .multibody_joints
        .get_multibody_mut(mbi)
        .expect("arm");
    let mut disp = [0.0f32; 32];
    for i in 0..ROBOT_DOF {
        disp[dof_ids[i]] = q0[i] as f32;
    }
    mb.apply_displacements(&disp);
    mb.forward_kinematics(&b.state.bodies, false);
    mb.update_rigid_bodies(&mut b.state.bodies, true);
    (handles, link_ids)
}

/// The fixed furniture: counter, walls, the island (on the layout's side) and the sink.
fn build_furniture(b: &mut Builder, layout: &Layout) {
    b.fixed_box(
        DVec3::new(0.0, 0.0, -0.03),
        DVec3::new(0.85, 0.85, 0.03),
        0.0,
        Material::Counter,
        true,
    );
    b.fixed_box(
        DVec3::new(0.83, 0.0, 0.45),
        DVec3::new(0.03, 0.85, 0.45),
        0.0,
        Material::Wall,
        true,
    );
    b.fixed_box(
        DVec3::new(0.0, 0.83, 0.45),
        DVec3::new(0.85, 0.03, 0.45),
        0.0,
        Material::Wall,
        true,
    );
    b.fixed_box(
        DVec3::new(0.0, -0.83, 0.45),
        DVec3::new(0.85, 0.03, 0.45),
        0.0,
        Material::Wall,
        true,
    );
    let s = layout.island.sign();
    let iy = s * (ISLAND_ABS_Y.0 + ISLAND_ABS_Y.1) / 2.0;
    let ix = (ISLAND_X.0 + ISLAND_X.1) / 2.0;
    b.fixed_box(
        DVec3::new(ix, iy, ISLAND_TOP / 2.0),
        DVec3::new(
            (ISLAND_X.1 - ISLAND_X.0) / 2.0,
            (ISLAND_ABS_Y.1 - ISLAND_ABS_Y.0) / 2.0,
            ISLAND_TOP / 2.0,
        ),
        0.0,
        Material::Island,
        true,
    );
    let ks = layout.sink.sign();
    b.fixed_box(
        DVec3::new(0.35, ks * 0.69, 0.002),
        DVec3::new(0.3, 0.09, 0.003),
        0.0,
        Material::Sink,
        false,
    );
}

/// The island's articulated objects, knobs 1-4 and the light switch, in that order.
fn build_island_objects(b: &mut Builder, layout: &Layout, objects: &mut Vec<ObjectJoint>) {
    let s = layout.island.sign();
    for k in 0..4 {
        let p = knob_center(&layout, k);
        let u0 = DVec3::new(0.0, s, 0.0);
        objects.push(add_revolute(
            b,
            p,
            DVec3::Z,
            JOINT_LIMITS[k],
            0.05,
            |b, body, bp| {
                b.part(
                    body,
                    bp,
                    Shape::Cylinder {
                        radius: 0.02,
                        half_height: 0.015,
                    },
                    p + DVec3::Z * 0.015,
                    y_to(DVec3::Z),
                    Material::Knob,
                    groups(G_OBJ),
                    3000.0,
                    0.6,
                );
                b.part(
                    body,
                    bp,
                    boxs(0.03, 0.007, 0.015),
                    p + u0 * 0.035 + DVec3::Z * 0.015,
                    DQuat::from_rotation_z(u0.y.atan2(u0.x)),
                    Material::Knob,
                    groups(G_OBJ),
                    3000.0,
                    0.6,
                );
                DVec3::new(0.0, 0.0, 0.0) // filled below
            },
        ));
        let o = objects.last_mut().unwrap();
        o.handle_local = o.rot0.conjugate() * (p + u0 * 0.05 + DVec3::Z * 0.015 - o.pos0);
    }
    {
        let p = light_pivot(&layout);
        objects.push(add_revolute(
            b,
            p,
            DVec3::Y,
            JOINT_LIMITS[4],
            0.05,
            |b, body, bp| {
                b.part(
                    body,
                    bp,
                    boxs(0.008, 0.012, 0.035),
                    p + DVec3::Z * 0.04,
                    DQuat::IDENTITY,
                    Material::LightSwitch,
                    groups(G_OBJ),
                    3000.0,
                    0.6,
                );
                DVec3::ZERO
            },
        ));
        let o = objects.last_mut().unwrap();
        o.handle_local = o.rot0.conjugate() * (p + DVec3::Z * 0.065 - o.pos0);
        b.fixed_box(
            p - DVec3::Z * 0.004,
            DVec3::new(0.03, 0.03, 0.006),
            0.0,
            Material::LightSwitch,
            false,
        );
    }
}

/// The wall-mounted objects in the layout's slots: the slide door, the left and right doors, the microwave door.
fn build_mounted_objects(b: &mut Builder, layout: &Layout, objects: &mut Vec<ObjectJoint>) {
    let mounted = [
        Mounted::SlideCabinet,
        Mounted::HingeCabinet,
        Mounted::Microwave,
    ];
    for m in mounted {
        let slot = layout.slot_of(m);
        let mt = slot.mount();
        let (w, d, h) = m.size();
        let mat = match m {
            Mounted::Microwave => Material::Microwave(layout.microwave_variant),
            _ => Material::Cabinet,
        };
        b.fixed_box(
            mt.point(0.0, d / 2.0, 0.0),
            DVec3::new(w / 2.0, d / 2.0, h / 2.0),
            mt.yaw(),
            mat,
            true,
        );
    }
    {
        let slot = layout.slide_cabinet;
        let mt = slot.mount();
        let (_, d, _) = Mounted::SlideCabinet.size();
        let dir = mt.t * slide_direction(slot);
        let c = mt.point(0.0, d + 0.008, 0.0) - dir * 0.085;
        let bar = c + mt.n * 0.045;
        objects.push(add_prismatic(
            b,
            c,
            dir,
            JOINT_LIMITS[5],
            2.0,
            |b, body, bp| {
                b.part(
                    body,
                    bp,
                    boxs(0.085, 0.006, 0.09),
                    c,
                    DQuat::from_rotation_z(mt.yaw()),
                    Material::CabinetDoor,
                    groups(G_OBJ),
                    2000.0,
                    0.6,
                );
                add_bar(b, body, bp, bar, mt.n, DVec3::Z, 0.05, Material::Handle);
                DVec3::ZERO
            },
        ));
        let o = objects.last_mut().unwrap();
        o.handle_local = o.rot0.conjugate() * (bar - o.pos0);
    }
    for (side, idx) in [(-1.0, 6usize), (1.0, 7usize)] {
        let mt = layout.hinge_cabinet.mount();
        let (_, d, _) = Mounted::HingeCabinet.size();
        let pivot = mt.point(side * 0.17, d + 0.008, 0.0);
        let center = mt.point(side * 0.0875, d + 0.008, 0.0);
        let bar = mt.point(side * 0.06, d + 0.054, 0.0);
        objects.push(add_revolute(
            b,
            pivot,
            DVec3::Z,
            JOINT_LIMITS[idx],
            1.0,
            |b, body, bp| {
                b.part(
                    body,
                    bp,
                    boxs(0.0825, 0.006, 0.09),
                    center,
                    DQuat::from_rotation_z(mt.yaw()),
                    Material::CabinetDoor,
                    groups(G_OBJ),
                    2000.0,
                    0.6,
                );
                add_bar(b, body, bp, bar, mt.n, mt.t, 0.04, Material::Handle);
                DVec3::ZERO
            },
        ));
        let o = objects.last_mut().unwrap();
        o.handle_local = o.rot0.conjugate() * (bar - o.pos0);
    }
    {
        let mt = layout.microwave.mount();
        let (_, d, _) = Mounted::Microwave.size();
        let pivot = mt.point(-0.15, d + 0.008, 0.0);
        let center = mt.point(0.0, d + 0.008, 0.0);
        let bar = mt.point(0.09, d + 0.054, 0.0);
        let v = layout.microwave_variant;
        objects.push(add_revolute(
            b,
            pivot,
            DVec3::Z,
            JOINT_LIMITS[8],
            0.6,
            |b, body, bp| {
                b.part(
                    body,
                    bp,
                    boxs(0.15, 0.006, 0.095),
                    center,
                    DQuat::from_rotation_z(mt.yaw()),
                    Material::MicrowaveDoor(v),
                    groups(G_OBJ),
                    800.0,
                    0.6,
                );
                add_bar(b, body, bp, bar, mt.n, mt.t, 0.04, Material::Handle);
                DVec3::ZERO
            },
        ));
        let o = objects.last_mut().unwrap();
        o.handle_local = o.rot0.conjugate() * (bar - o.pos0);
    }
}

/// The kettle, a free body at the layout's spot: its body and its starting position.
fn build_kettle(b: &mut Builder, layout: &Layout) -> (RigidBodyHandle, DVec3) {
    let kettle_pos0 = DVec3::new(layout.kettle_xy.0, layout.kettle_xy.1, 0.0705);
    let kettle = b
        .state
        .bodies
        .insert(RigidBodyBuilder::dynamic().pose(pose(kettle_pos0, DQuat::IDENTITY)));
    let kp = (kettle_pos0, DQuat::IDENTITY);
    let kv = layout.kettle_variant;
    b.part(
        kettle,
        kp,
        Shape::Cylinder {
            radius: KETTLE_RADIUS as f32,
            half_height: 0.07,
        },
        kettle_pos0,
        y_to(DVec3::Z),
        Material::Kettle(kv),
        groups(G_KETTLE),
        550.0,
        0.8,
    );
    b.part(
        kettle,
        kp,
        boxs(0.05, 0.012, 0.012),
        kettle_pos0 + DVec3::Z * 0.12,
        DQuat::IDENTITY,
        Material::Kettle(kv),
        groups(G_KETTLE),
        100.0,
        0.8,
    );
    b.part(
        kettle,
        kp,
        boxs(0.04, 0.012, 0.012),
        kettle_pos0 + DVec3::new(0.09, 0.0, 0.02),
        DQuat::from_rotation_y(0.6),
        Material::Kettle(kv),
        visual_only(),
        0.0,
        0.8,
    );

    (kettle, kettle_pos0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitchen(seed: u64) -> Kitchen {
        Kitchen::new(Layout::from_seed(seed), PhysicsConfig::default())
    }

    #[test]
    fn physics_bodies_match_the_dh_kinematics() {
        let k = kitchen(1);
        let q = k.robot_q();
        for i in 0..ROBOT_DOF {
            assert!(
                (q[i] - robot::RESET_POSE[i]).abs() < 1e-5,
                "joint {i}: {}",
                q[i]
            );
        }
        let fk = robot::forward(&q);
        for i in 0..ARM_DOF {
            let (p, _) = to_d(k.state.bodies[k.arm_links[i]].position());
            let want = fk.links[i].transform_point3(DVec3::ZERO);
            assert!((p - want).length() < 1e-4, "link {i}: {p} vs {want}");
        }
    }

    #[test]
    fn a_hand_at_a_handle_tells_the_joint_value() {
        for seed in [1, 4] {
            let k = kitchen(seed);
            for j in 0..JOINT_OBJECTS {
                let (lo, hi) = JOINT_LIMITS[j];
                // a handle on its joint's axis (none moves if so) tells nothing: skip the check there
                let moves =
                    (k.handle_position_at(j, lo) - k.handle_position_at(j, hi)).length() > 0.02;
                for f in [0.1, 0.5, 0.9] {
                    let q = lo + f * (hi - lo);
                    let at = k.handle_position_at(j, q);
                    let (got, d) = k.joint_value_nearest(j, at);
                    assert!(d < 1e-9, "joint {j}: {d} m from the handle it should find");
                    if moves {
                        assert!((got - q).abs() < 1e-6, "joint {j} at {q}: {got}");
                    }
                    // 3 cm off the handle's path: still the nearest value, at 3 cm at most
                    let (_, d) = k.joint_value_nearest(j, at + DVec3::new(0.0, 0.0, 0.03));
                    assert!(d <= 0.03 + 1e-9, "joint {j}: {d}");
                }
                // beyond the limits: the nearest limit
                if moves {
                    let past = k.handle_position_at(j, hi + 0.5 * (hi - lo).abs().min(0.3));
                    let (got, _) = k.joint_value_nearest(j, past);
                    assert!(
                        (got - hi).abs() < 1e-9,
                        "joint {j}: {got} vs its limit {hi}"
                    );
                }
            }
        }
    }

    #[test]
    fn object_dofs_round_trip_through_set() {
        let mut k = kitchen(2);
        let mut d = k.initial_object_dofs();
        for i in 0..JOINT_OBJECTS {
            d[i] = 0.5 * (JOINT_LIMITS[i].0 + JOINT_LIMITS[i].1);
        }
        k.set_object_dofs(&d);
        let back = k.object_dofs();
        for i in 0..OBJECT_DOF {
            assert!(
                (back[i] - d[i]).abs() < 1e-4,
                "dof {i}: {} vs {}",
                back[i],
                d[i]
            );
        }
    }
}
