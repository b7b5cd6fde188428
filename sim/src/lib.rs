//! The CACTI simulated kitchen on rapier3d: a Franka-Panda-like arm, fixed furniture, nine
//! articulated object joints and a kettle (15 object DoFs), randomized layouts, the 18 tasks with
//! their goals, solved rule, reward and context, environments (single and batched), a
//! renderer-neutral scene description, scripted expert controllers and benchmarks.

pub mod env;
pub mod kitchen;
pub mod layout;
pub mod rng;
pub mod robot;
pub mod scene;
pub mod task;

pub use env::{
    ActionMode, Env, EnvConfig, OBS_DIM, ResetOptions, SimError, Snapshot, Step, StepInfo,
};
pub use layout::{HELD_OUT_SEEDS, Layout, TRAIN_SEEDS};
pub use task::{CONTEXT_DIM, HORIZON, Task};
pub mod bench;
pub mod scripted;
pub mod vec_env;

pub use vec_env::{EnvSpec, VecEnv};
