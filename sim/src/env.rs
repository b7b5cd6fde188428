//! One environment: a kitchen plus a task, the action space, the control loop at 12.5 Hz
//! (80 ms per control step, `substeps` physics steps each), observations, reward, success,
//! reset with optional semantic randomization, and snapshots.
//!
//! Action spaces ([`ActionMode`]):
//! - `JointVelocity` (default, the reference): 9 numbers in [-1, 1] scaled to joint velocities
//!   (2 rad/s arm, 0.25 m/s fingers), integrated into position targets every control step.
//! - `EndEffectorDelta`: 7 numbers in [-1, 1]: TCP translation (x 0.05 m), rotation vector
//!   (x 0.2 rad) per control step, turned into joint targets by damped least-squares IK, and a
//!   gripper opening (-1 closed .. 1 open). Offered for stage-1 experiments; the default stays
//!   the reference space so experts remain comparable with the paper.

use crate::kitchen::{
    JOINT_LIMITS, JOINT_OBJECTS, Kitchen, OBJECT_DOF, PhysicsConfig, PhysicsState,
};
use crate::layout::Layout;
use crate::rng::SplitMix64;
use crate::robot::{self, ARM_DOF, Frame, IkParams, ROBOT_DOF};
use crate::scene::SceneDescription;
use crate::task::{self, CONTEXT_DIM, HORIZON, Task};
use rapier3d::glamx::{DQuat, DVec3};

/// Seconds per control step.
pub const CONTROL_DT: f64 = 0.08;
/// Joint velocity at action 1 (rad/s for the arm, m/s for each finger).
pub const VELOCITY_SCALE: [f64; ROBOT_DOF] = [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 0.25, 0.25];
/// Observation length: robot q (9), robot qd (9), object DoFs (15), goal - DoFs (15),
/// TCP position (3), target handle - TCP (3).
pub const OBS_DIM: usize = 54;
/// The parts of the observation one camera frame shows, whatever the task: robot q (9), the 15 object DoFs and the
/// TCP position (3), 27 values. The rest is not in a still frame: joint velocities need motion, and the goal errors
/// and the target handle's offset depend on which task the episode is (with semantic randomization a half-open door
/// may be the target or a disturbed distractor).
pub const VISIBLE_STATE: [std::ops::Range<usize>; 3] = [0..9, 18..33, 48..51];
/// Values in [`VISIBLE_STATE`].
pub const VISIBLE_STATE_DIM: usize = 27;
/// Where the 15 object DoFs are in the observation: the part of a frame that neither the robot's proprioception
/// nor the task's context (which carries every object's goal, hence every non-target joint's start) gives a policy.
pub const OBJECT_STATE: std::ops::Range<usize> = 18..33;
/// Values of [`Env::handle_offsets`]: every object joint's handle minus the TCP (x, y, z each).
pub const HANDLE_OFFSETS_DIM: usize = 3 * JOINT_OBJECTS;
/// Largest lead of a joint target over the measured joint (rad or m): limits wind-up when blocked.
const MAX_TARGET_LEAD: f64 = 0.3;

/// The action space: the vocabulary crate's type, so the recipe, the job parameters and the simulator share it.
pub use cacti_core::ActionMode;

/// Environment settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnvConfig {
    pub action_mode: ActionMode,
    /// Physics steps per control step; the physics dt is CONTROL_DT / substeps.
    pub substeps: usize,
    pub solver_iterations: usize,
    pub horizon: usize,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            action_mode: ActionMode::JointVelocity,
            substeps: 4,
            solver_iterations: 4,
            horizon: HORIZON,
        }
    }
}

/// Errors of the environment.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    #[error("action has {got} numbers, the action space has {expected}")]
    ActionDim { expected: usize, got: usize },
    #[error("action[{index}] is not finite ({value})")]
    NonFiniteAction { index: usize, value: f64 },
    #[error("episode is over after {0} steps; call reset")]
    EpisodeOver(usize),
    #[error("physics diverged (non-finite body pose)")]
    Diverged,
    #[error("batch of {got} doesn't match {expected} environments")]
    BatchSize { expected: usize, got: usize },
    #[error("observation has {got} numbers, the observation space has {expected}")]
    ObservationDim { expected: usize, got: usize },
    #[error("context: {0}")]
    Context(String),
}

/// Per-step extra information.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct StepInfo {
    /// Control steps taken in this episode (after this step).
    pub t: usize,
    pub solved_steps: usize,
    /// More than 5 solved steps so far.
    pub success: bool,
    /// The horizon is reached.
    pub done: bool,
    pub goal_error: f64,
    pub tcp_to_handle: f64,
}

/// What a step returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub observation: [f64; OBS_DIM],
    pub reward: f64,
    pub solved: bool,
    pub info: StepInfo,
}

/// Optional semantic randomization at reset: non-target joints set to given values (their
/// goals follow, since non-target goals are their initial values) and a kettle position.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct ResetOptions {
    pub joints: [Option<f64>; JOINT_OBJECTS],
    pub kettle_xy: Option<(f64, f64)>,
}

impl ResetOptions {
    /// Up to `max_joints` non-target joints set uniformly in their ranges, drawn from `seed`.
    pub fn semantic_random(task: Task, seed: u64, max_joints: usize) -> ResetOptions {
        let mut rng = SplitMix64::new(seed ^ 0x5e3a_0f1c);
        let mut o = ResetOptions::default();
        let n = rng.below(max_joints.min(JOINT_OBJECTS - 1) as u64 + 1) as usize;
        let mut chosen = 0;
        while chosen < n {
            let j = rng.below(JOINT_OBJECTS as u64) as usize;
            if j == task.joint() || o.joints[j].is_some() {
                continue;
            }
            o.joints[j] = Some(rng.uniform(JOINT_LIMITS[j].0, JOINT_LIMITS[j].1));
            chosen += 1;
        }
        o
    }
}

/// A full copy of an environment's dynamic state.
#[derive(Clone)]
pub struct Snapshot {
    physics: PhysicsState,
    ctl: Control,
}

#[derive(Clone, Copy, Debug)]
struct Control {
    q_target: [f64; ROBOT_DOF],
    t: usize,
    solved_steps: usize,
    initial: [f64; OBJECT_DOF],
    goal: [f64; OBJECT_DOF],
    context: [f64; CONTEXT_DIM],
    episode_seed: u64,
}

/// One kitchen environment.
pub struct Env {
    kitchen: Kitchen,
    task: Task,
    config: EnvConfig,
    pristine: PhysicsState,
    ctl: Control,
}

impl Env {
    /// Create and reset an environment.
    pub fn new(task: Task, layout_seed: u64, episode_seed: u64, config: EnvConfig) -> Env {
        let physics = PhysicsConfig {
            dt: (CONTROL_DT / config.substeps as f64) as f32,
            solver_iterations: config.solver_iterations,
            ..PhysicsConfig::default()
        };
        let kitchen = Kitchen::new(Layout::from_seed(layout_seed), physics);
        let pristine = kitchen.state.clone();
        let ctl = Control {
            q_target: robot::RESET_POSE,
            t: 0,
            solved_steps: 0,
            initial: [0.0; OBJECT_DOF],
            goal: [0.0; OBJECT_DOF],
            context: [0.0; CONTEXT_DIM],
            episode_seed,
        };
        let mut env = Env {
            kitchen,
            task,
            config,
            pristine,
            ctl,
        };
        env.reset(episode_seed);
        env
    }

    pub fn task(&self) -> Task {
        self.task
    }
    pub fn layout(&self) -> &Layout {
        &self.kitchen.layout
    }
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }
    pub fn action_dim(&self) -> usize {
        self.config.action_mode.dim()
    }
    pub fn kitchen(&self) -> &Kitchen {
        &self.kitchen
    }
    pub fn goal(&self) -> &[f64; OBJECT_DOF] {
        &self.ctl.goal
    }
    pub fn context(&self) -> &[f64; CONTEXT_DIM] {
        &self.ctl.context
    }
    /// Object DoFs at the start of this episode.
    pub fn initial_dofs(&self) -> &[f64; OBJECT_DOF] {
        &self.ctl.initial
    }
    pub fn episode_seed(&self) -> u64 {
        self.ctl.episode_seed
    }
    pub fn t(&self) -> usize {
        self.ctl.t
    }
    pub fn solved_steps(&self) -> usize {
        self.ctl.solved_steps
    }
    /// The robot joint targets the controller holds.
    pub fn q_target(&self) -> &[f64; ROBOT_DOF] {
        &self.ctl.q_target
    }

    /// Reset with the reference initial state and seeded reset-pose noise.
    pub fn reset(&mut self, episode_seed: u64) -> [f64; OBS_DIM] {
        self.reset_with(episode_seed, &ResetOptions::default())
    }

    /// Reset with semantic randomization.
    pub fn reset_with(&mut self, episode_seed: u64, opts: &ResetOptions) -> [f64; OBS_DIM] {
        self.kitchen.state.clone_from(&self.pristine);
        let mut rng = SplitMix64::new(episode_seed ^ 0x7265_7365_74);
        let mut q = robot::RESET_POSE;
        for (i, qi) in q.iter_mut().enumerate() {
            *qi += robot::RESET_NOISE_FRACTION * robot::joint_range(i) * rng.uniform(-1.0, 1.0);
        }
        robot::clamp_to_limits(&mut q, 0.0);
        self.kitchen.set_robot_q(&q);
        let mut base = self.kitchen.initial_object_dofs();
        for (j, v) in opts.joints.iter().enumerate() {
            if let Some(v) = v {
                base[j] = v.clamp(JOINT_LIMITS[j].0, JOINT_LIMITS[j].1);
            }
        }
        if let Some((x, y)) = opts.kettle_xy {
            base[9] = x;
            base[10] = y;
        }
        let initial = self.task.initial_dofs(&base);
        self.kitchen.set_object_dofs(&initial);
        let goal = self.task.goal(&initial);
        let kettle = self.kitchen.kettle_pose();
        let context = task::context_vector(
            &goal,
            &self.kitchen.object_poses(),
            kettle,
            self.kitchen.layout.island,
        );
        self.ctl = Control {
            q_target: q,
            t: 0,
            solved_steps: 0,
            initial,
            goal,
            context,
            episode_seed,
        };
        self.kitchen.canonicalize();
        self.observation()
    }

    /// Take one control step.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, SimError> {
        let dim = self.action_dim();
        if action.len() != dim {
            return Err(SimError::ActionDim {
                expected: dim,
                got: action.len(),
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value });
        }
        if self.ctl.t >= self.config.horizon {
            return Err(SimError::EpisodeOver(self.ctl.t));
        }
        let q_meas = self.kitchen.robot_q();
        let prev = self.ctl.q_target;
        let mut next = prev;
        match self.config.action_mode {
            ActionMode::JointVelocity => {
                for i in 0..ROBOT_DOF {
                    next[i] += action[i].clamp(-1.0, 1.0) * VELOCITY_SCALE[i] * CONTROL_DT;
                }
            }
            ActionMode::EndEffectorDelta => {
                let a: [f64; 7] = std::array::from_fn(|i| action[i].clamp(-1.0, 1.0));
                let fk = robot::forward(&prev);
                let cur = Frame::from_mat(&fk.tcp);
                let dp = DVec3::new(a[0], a[1], a[2]) * 0.05;
                let dr = DVec3::new(a[3], a[4], a[5]) * 0.2;
                let target = Frame {
                    pos: cur.pos + dp,
                    rot: (DQuat::from_scaled_axis(dr) * cur.rot).normalize(),
                };
                let sol = robot::solve_ik(
                    &target,
                    &prev,
                    &IkParams {
                        iterations: 8,
                        posture_gain: 0.0,
                        ..Default::default()
                    },
                );
                next[..ARM_DOF].copy_from_slice(&sol.q);
                let open = (a[6] + 1.0) / 2.0 * robot::LIMITS[7].1;
                next[7] = open;
                next[8] = open;
            }
        }
        for i in 0..ROBOT_DOF {
            // Joint-space speed limit, lead limit, then the joint limits themselves.
            let max_dq = VELOCITY_SCALE[i] * CONTROL_DT;
            next[i] = next[i].clamp(prev[i] - max_dq, prev[i] + max_dq);
            next[i] = next[i].clamp(q_meas[i] - MAX_TARGET_LEAD, q_meas[i] + MAX_TARGET_LEAD);
            next[i] = next[i].clamp(robot::LIMITS[i].0, robot::LIMITS[i].1);
        }
        let n = self.config.substeps;
        let mut qd = [0.0; ROBOT_DOF];
        for i in 0..ROBOT_DOF {
            qd[i] = (next[i] - prev[i]) / CONTROL_DT;
        }
        for k in 1..=n {
            let f = k as f64 / n as f64;
            let mut q = [0.0; ROBOT_DOF];
            for i in 0..ROBOT_DOF {
                q[i] = prev[i] + (next[i] - prev[i]) * f;
            }
            self.kitchen.set_robot_targets(&q, &qd);
            self.kitchen.step_physics();
        }
        if !self.kitchen.is_finite() {
            return Err(SimError::Diverged);
        }
        self.ctl.q_target = next;
        self.ctl.t += 1;
        let dofs = self.kitchen.object_dofs();
        let solved = task::is_solved(&dofs, &self.ctl.goal);
        if solved {
            self.ctl.solved_steps += 1;
        }
        let tcp_to_handle = (self.kitchen.handle_position(self.task.joint())
            - self.kitchen.tcp_position())
        .length();
        let reward = task::dense_reward(&dofs, &self.ctl.goal, tcp_to_handle);
        let info = StepInfo {
            t: self.ctl.t,
            solved_steps: self.ctl.solved_steps,
            success: self.ctl.solved_steps > task::SUCCESS_MIN_SOLVED_STEPS,
            done: self.ctl.t >= self.config.horizon,
            goal_error: task::goal_error(&dofs, &self.ctl.goal),
            tcp_to_handle,
        };
        Ok(Step {
            observation: self.observation(),
            reward,
            solved,
            info,
        })
    }

    /// Whether the episode so far is a success (more than 5 solved steps).
    pub fn success(&self) -> bool {
        self.ctl.solved_steps > task::SUCCESS_MIN_SOLVED_STEPS
    }

    /// The current observation vector (layout in [`OBS_DIM`]).
    pub fn observation(&self) -> [f64; OBS_DIM] {
        let mut o = [0.0; OBS_DIM];
        let q = self.kitchen.robot_q();
        let qd = self.kitchen.robot_qd();
        let dofs = self.kitchen.object_dofs();
        o[..9].copy_from_slice(&q);
        o[9..18].copy_from_slice(&qd);
        o[18..33].copy_from_slice(&dofs);
        for i in 0..OBJECT_DOF {
            o[33 + i] = self.ctl.goal[i] - dofs[i];
        }
        let tcp = robot::forward(&q).tcp.transform_point3(DVec3::ZERO);
        o[48..51].copy_from_slice(&tcp.to_array());
        let h = self.kitchen.handle_position(self.task.joint()) - tcp;
        o[51..54].copy_from_slice(&h.to_array());
        o
    }

    /// The 15 object DoFs now.
    pub fn object_dofs(&self) -> [f64; OBJECT_DOF] {
        self.kitchen.object_dofs()
    }

    /// Where every object joint's handle is from the TCP in an observation of this environment's layout: the
    /// handle of joint j at the observation's DoF j minus the observation's TCP, joint by joint. A frame shows
    /// all of them whatever the task; the target's is the observation's last three values.
    pub fn handle_offsets(&self, obs: &[f64]) -> Result<[f64; HANDLE_OFFSETS_DIM], SimError> {
        if obs.len() != OBS_DIM {
            return Err(SimError::ObservationDim {
                expected: OBS_DIM,
                got: obs.len(),
            });
        }
        let tcp = DVec3::new(obs[48], obs[49], obs[50]);
        let mut out = [0.0; HANDLE_OFFSETS_DIM];
        for j in 0..JOINT_OBJECTS {
            let h = self.kitchen.handle_position_at(j, obs[18 + j]) - tcp;
            out[3 * j..3 * j + 3].copy_from_slice(&h.to_array());
        }
        Ok(out)
    }

    /// The scene for a renderer, at the current state.
    pub fn scene(&self) -> SceneDescription {
        let mut s = SceneDescription::default();
        self.kitchen.write_scene(&mut s);
        s
    }

    /// Write the scene into `out`, reusing its allocation.
    pub fn write_scene(&self, out: &mut SceneDescription) {
        self.kitchen.write_scene(out);
    }

    /// Copy the full dynamic state. Takes `&mut self` because it also canonicalizes the
    /// stepping workspace, so that continuing from here and restoring here later give the
    /// same trajectory bit for bit.
    pub fn snapshot(&mut self) -> Snapshot {
        self.kitchen.canonicalize();
        Snapshot {
            physics: self.kitchen.state.clone(),
            ctl: self.ctl,
        }
    }

    pub fn restore(&mut self, s: &Snapshot) {
        self.kitchen.state.clone_from(&s.physics);
        self.kitchen.canonicalize();
        self.ctl = s.ctl;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_handle_offsets_hold_the_targets_offset_and_follow_each_joint() {
        let mut env = Env::new(Task::SlideOpen, 11, 5, EnvConfig::default());
        let mut o = env.reset(3);
        for _ in 0..10 {
            o = env.step(&[0.3; 9]).unwrap().observation;
        }
        let h = env.handle_offsets(&o).unwrap();
        let j = Task::SlideOpen.joint();
        for k in 0..3 {
            assert!(
                (h[3 * j + k] - o[51 + k]).abs() < 1e-6,
                "{:?} vs {:?}",
                &h[3 * j..3 * j + 3],
                &o[51..54]
            );
        }
        // another DoF moves its handle and no other
        let mut moved = o;
        moved[18] += 0.5;
        let h2 = env.handle_offsets(&moved).unwrap();
        assert!((0..3).any(|k| (h2[k] - h[k]).abs() > 1e-3));
        assert_eq!(&h2[3..], &h[3..]);
        assert!(matches!(
            env.handle_offsets(&o[..10]),
            Err(SimError::ObservationDim {
                expected: 54,
                got: 10
            })
        ));
    }

    #[test]
    fn an_observation_rebuilt_from_true_values_is_the_observation() {
        // semantic randomization moves non-target joints and their goals: the rebuild reads the goals it is given
        let mut env = Env::new(Task::MicrowaveOpen, 4, 5, EnvConfig::default());
        let opts = ResetOptions::semantic_random(Task::MicrowaveOpen, 9, 8);
        let mut o = env.reset_with(3, &opts);
        for t in 0..30 {
            let a: Vec<f64> = (0..9)
                .map(|i| ((t * 9 + i) as f64 * 0.7).sin() * 0.6)
                .collect();
            o = env.step(&a).unwrap().observation;
        }
        let part = |r: std::ops::Range<usize>| -> [f64; 9] { o[r].try_into().unwrap() };
        let dofs: [f64; OBJECT_DOF] = o[18..33].try_into().unwrap();
        let goal: [f64; OBJECT_DOF] = env.context()[..OBJECT_DOF].try_into().unwrap();
        let g = crate::ContextGeometry::from_context(env.task(), env.context()).unwrap();
        let r = g.observation_from(&part(0..9), &part(9..18), &dofs, &goal);
        for (i, (a, b)) in r.iter().zip(o.iter()).enumerate() {
            assert!((a - b).abs() < 1e-6, "value {i}: rebuilt {a}, observed {b}");
        }
        // the target's DoF moves the handle's offset and the goal error; the robot's part stays
        let mut moved = dofs;
        moved[Task::MicrowaveOpen.joint()] += 0.3;
        let r2 = g.observation_from(&part(0..9), &part(9..18), &moved, &goal);
        assert!((r2[51..54].iter().zip(&r[51..54])).any(|(a, b)| (a - b).abs() > 1e-2));
        assert_eq!(r2[..18], r[..18]);
        assert!((r2[33 + 8] - (r[33 + 8] - 0.3)).abs() < 1e-12);
    }

    #[test]
    fn the_visible_state_is_q_the_object_dofs_and_the_tcp() {
        let n: usize = VISIBLE_STATE.iter().map(|r| r.len()).sum();
        assert_eq!(n, VISIBLE_STATE_DIM);
        let mut env = Env::new(Task::SlideOpen, 11, 5, EnvConfig::default());
        let o = env.reset(3);
        let v: Vec<f64> = VISIBLE_STATE
            .iter()
            .flat_map(|r| o[r.clone()].to_vec())
            .collect();
        assert_eq!(&v[..9], &env.kitchen.robot_q()[..]);
        assert_eq!(&v[9..24], &env.object_dofs()[..]);
        let tcp = robot::forward(&env.kitchen.robot_q())
            .tcp
            .transform_point3(DVec3::ZERO);
        assert_eq!(&v[24..], &tcp.to_array()[..]);
    }

    #[test]
    fn non_finite_and_wrong_size_actions_are_refused() {
        let mut env = Env::new(Task::LightOn, 3, 0, EnvConfig::default());
        let mut a = [0.0; 9];
        a[2] = f64::NAN;
        assert!(matches!(
            env.step(&a),
            Err(SimError::NonFiniteAction { index: 2, .. })
        ));
        assert_eq!(
            env.step(&[0.0; 3]),
            Err(SimError::ActionDim {
                expected: 9,
                got: 3
            })
        );
        assert!(
            env.step(&[5.0; 9]).is_ok(),
            "out-of-range actions are clipped"
        );
    }

    #[test]
    fn same_seeds_and_actions_give_the_same_trajectory() {
        let run = || {
            let mut env = Env::new(Task::SlideOpen, 11, 5, EnvConfig::default());
            let mut out = vec![];
            for t in 0..20 {
                let a: Vec<f64> = (0..9).map(|i| ((t * 7 + i) as f64 * 0.37).sin()).collect();
                out.push(env.step(&a).unwrap().observation);
            }
            out
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn a_reset_env_replays_like_a_fresh_one() {
        let actions: Vec<Vec<f64>> = (0..30)
            .map(|t| (0..9).map(|i| ((t * 5 + i) as f64 * 0.61).sin()).collect())
            .collect();
        let episode = |env: &mut Env| -> Vec<[f64; OBS_DIM]> {
            env.reset(42);
            actions
                .iter()
                .map(|a| env.step(a).unwrap().observation)
                .collect()
        };
        let mut used = Env::new(Task::KnobOff(1), 3, 0, EnvConfig::default());
        for t in 0..50 {
            used.step(&[((t as f64) * 0.3).cos(); 9]).unwrap();
        }
        let mut fresh = Env::new(Task::KnobOff(1), 3, 0, EnvConfig::default());
        assert_eq!(episode(&mut used), episode(&mut fresh));
    }

    #[test]
    fn snapshot_restore_replays_exactly() {
        let mut env = Env::new(Task::KnobOn(1), 4, 2, EnvConfig::default());
        for _ in 0..5 {
            env.step(&[0.3; 9]).unwrap();
        }
        let snap = env.snapshot();
        let a: Vec<_> = (0..10).map(|_| env.step(&[-0.5; 9]).unwrap()).collect();
        env.restore(&snap);
        let b: Vec<_> = (0..10).map(|_| env.step(&[-0.5; 9]).unwrap()).collect();
        assert_eq!(a, b);
    }

    #[test]
    fn reset_pose_has_bounded_seeded_noise() {
        let e1 = Env::new(Task::LightOff, 1, 10, EnvConfig::default());
        let e2 = Env::new(Task::LightOff, 1, 10, EnvConfig::default());
        let e3 = Env::new(Task::LightOff, 1, 11, EnvConfig::default());
        let q1 = e1.kitchen().robot_q();
        assert_eq!(q1, e2.kitchen().robot_q());
        assert_ne!(q1, e3.kitchen().robot_q());
        for i in 0..ROBOT_DOF {
            let bound = robot::RESET_NOISE_FRACTION * robot::joint_range(i) + 1e-5;
            assert!((q1[i] - robot::RESET_POSE[i]).abs() <= bound, "joint {i}");
        }
        assert!(
            (e1.object_dofs()[4] + 0.7).abs() < 1e-5,
            "light_off starts on"
        );
    }

    #[test]
    fn joint_limits_hold_under_saturated_actions() {
        let mut env = Env::new(
            Task::LightOn,
            2,
            0,
            EnvConfig {
                horizon: 1000,
                ..Default::default()
            },
        );
        for sign in [1.0, -1.0] {
            for _ in 0..60 {
                env.step(&[sign; 9]).unwrap();
                let q = env.kitchen().robot_q();
                for i in 0..ROBOT_DOF {
                    // The arm links and fingers press on furniture here; the fingers' limits are
                    // allowed 5 mm of give under such contact.
                    let tol = if i < ARM_DOF {
                        0.02 * robot::joint_range(i)
                    } else {
                        0.005
                    };
                    assert!(
                        q[i] >= robot::LIMITS[i].0 - tol && q[i] <= robot::LIMITS[i].1 + tol,
                        "joint {i} = {}",
                        q[i]
                    );
                }
            }
        }
    }

    #[test]
    fn hundred_layouts_start_without_interpenetration() {
        for seed in 0..100 {
            let task = Task::ALL[seed as usize % Task::COUNT];
            let mut env = Env::new(task, seed, seed, EnvConfig::default());
            env.step(&[0.0; 9]).unwrap();
            let pen = env.kitchen().max_penetration();
            assert!(
                pen < 0.003,
                "layout {seed}: {pen} m of penetration at reset"
            );
            // Nothing moved on its own: every object still at its initial value.
            let d = env.object_dofs();
            for i in 0..OBJECT_DOF {
                assert!(
                    (d[i] - env.initial_dofs()[i]).abs() < 0.01,
                    "layout {seed} dof {i}"
                );
            }
        }
    }

    #[test]
    fn scene_description_tracks_moving_parts_only() {
        let mut env = Env::new(Task::RightDoorOpen, 8, 0, EnvConfig::default());
        let before = env.scene();
        assert!(before.parts.len() > 40);
        assert!(
            before
                .parts
                .iter()
                .any(|p| p.material == crate::scene::Material::Knob)
        );
        for _ in 0..5 {
            env.step(&[0.8; 9]).unwrap();
        }
        let after = env.scene();
        assert_eq!(before.parts.len(), after.parts.len());
        let mut moved = 0;
        for (a, b) in before.parts.iter().zip(&after.parts) {
            if !a.dynamic {
                assert_eq!(a.pose, b.pose, "a static part moved");
            } else if a.pose != b.pose {
                moved += 1;
            }
        }
        assert!(moved >= 9, "the arm's parts moved ({moved})");
    }

    #[test]
    fn end_effector_mode_moves_the_tcp_as_commanded() {
        let config = EnvConfig {
            action_mode: ActionMode::EndEffectorDelta,
            ..Default::default()
        };
        let mut env = Env::new(Task::SlideOpen, 3, 0, config);
        assert_eq!(env.action_dim(), 7);
        let start = env.kitchen().tcp_position();
        for _ in 0..5 {
            env.step(&[1.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0]).unwrap();
        }
        let moved = env.kitchen().tcp_position() - start;
        assert!(moved.x > 0.15 && moved.z < -0.07, "{moved}");
        assert!(moved.y.abs() < 0.05, "{moved}");
    }

    #[test]
    fn semantic_randomization_moves_goals_with_joints() {
        let t = Task::MicrowaveOpen;
        let opts = ResetOptions::semantic_random(t, 3, 8);
        let mut env = Env::new(t, 5, 0, EnvConfig::default());
        env.reset_with(1, &opts);
        let d = env.object_dofs();
        for j in 0..JOINT_OBJECTS {
            if j != t.joint() {
                assert!((env.goal()[j] - d[j]).abs() < 1e-3, "joint {j}");
            }
        }
        assert_eq!(env.goal()[t.joint()], -1.25);
    }
}
