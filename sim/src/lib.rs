//! The CACTI simulated kitchen on rapier3d 0.36: a Franka-Panda-like arm, fixed furniture,
//! nine articulated object joints and a kettle (15 object DoFs), randomized layouts, the 18
//! tasks with their goals, solved rule, reward and 44-dim context, environments (single and a
//! rayon [`VecEnv`]), a renderer-neutral scene description, scripted expert controllers and
//! the benchmarks `worker bench sim|scripted` print. Knows nothing of gRPC or SQLite.
//!
//! # Map
//! - [`robot`]: DH kinematics, limits, reset pose, Jacobian, damped least-squares IK.
//! - [`kitchen`]: the rapier world of one layout; reads/writes robot joints and object DoFs.
//! - [`layout`]: `Layout::from_seed`, the 18 wall slots, validity, seed ranges.
//! - [`task`]: the 18 tasks, solved rule, success, dense reward, context vector.
//! - [`env`](mod@env): action spaces, the 12.5 Hz control loop, observations, reset, snapshots.
//! - [`geometry`]: what a policy may know of the layout, the handles' geometry from its context alone.
//! - [`vec_env`], [`scene`], [`scripted`], [`bench`](mod@bench).
//!
//! # Physics choices (measured; see `sim/README.md` for the numbers and commands)
//! - The arm is a rapier **multibody** (fixed base, 7 revolute + 2 prismatic joints) driven by
//!   stiff acceleration-based PD motors (stiffness 6400 1/s^2, damping 160 1/s, torque caps
//!   87/12 Nm) with velocity feed-forward; fingers use force-based servos (4000 N/m, cap 70 N)
//!   so the grip does not depend on their mass. Rapier joint limits are set on every robot joint
//!   *and* the controller clamps targets into them. The probes' NaN with multibody limits at
//!   2 ms did not reproduce in this configuration (limits + motors + fixed root): a 4 s
//!   limit-hitting sweep stays finite at dt = 2, 10, 20, 40, 80 ms. Arm links ignore gravity
//!   (the Panda's controller compensates it).
//! - Kitchen objects are dynamic bodies on **impulse joints** with limits and a zero-velocity
//!   motor capped at a small force/torque (friction that keeps them where they are pushed).
//! - Physics step: **4 substeps of 20 ms** per 80 ms control step, 4 solver iterations.
//! - Action space default: the reference **joint velocity** mode (9 numbers in [-1, 1] x
//!   2 rad/s, fingers x 0.25 m/s, integrated into position targets). `EndEffectorDelta` (TCP
//!   translation/rotation deltas through DLS IK, plus a gripper command) is offered for
//!   stage-1 experiments; it is not the default so experts stay comparable with the paper.
//!
//! # Scripted experts
//! [`scripted`] plans per task (waypoints through IK, followed with reference actions) and
//! searches over a few plan variants in simulation (snapshot/restore) keeping the first that
//! succeeds: 350/360 over 18 tasks x 20 layouts, every task >= 0.90; the single default plan
//! alone scores 340/360 (min 0.80). `cargo test --release -p cacti-sim --test benches
//! scripted_bench_full -- --ignored --nocapture` prints both.
//!
//! # Conventions
//! World frame = robot base frame: x toward the front wall, y to the robot's left, z up,
//! counter top at z = 0. Object DoF order: knob1..4, light, slide door, left door, right
//! door, microwave door, kettle x, y, z, kettle rotation vector (3). Training layout seeds
//! are [`TRAIN_SEEDS`] (0..1e6), held-out ones [`HELD_OUT_SEEDS`] (1e6..2e6).

pub mod bench;
pub mod env;
pub mod geometry;
pub mod kitchen;
pub mod layout;
pub mod render;
pub mod rng;
pub mod robot;
pub mod scene;
pub mod scripted;
pub mod task;
pub mod vec_env;

pub use env::{
    ActionMode, Env, EnvConfig, HANDLE_OFFSETS_DIM, OBJECT_STATE, OBS_DIM, ResetOptions, SimError,
    Snapshot, Step, StepInfo, VISIBLE_STATE, VISIBLE_STATE_DIM,
};
pub use geometry::ContextGeometry;
pub use kitchen::OBJECT_DOF;
pub use layout::{HELD_OUT_SEEDS, Layout, TRAIN_SEEDS};
pub use task::{CONTEXT_DIM, HORIZON, Task};
pub use vec_env::{EnvSpec, VecEnv};
