//! The 18 tasks as values: which object joint each one moves, its start and goal values, the
//! solved rule over all 15 object DoFs, episode success, the dense reward and the 44-dim context.

use crate::kitchen::{DOF_RANGE, OBJECT_DOF, ObjectPoses};
use crate::layout::Side;
use rapier3d::glamx::{DQuat, DVec3};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Solved-rule tolerance as a fraction of each DoF's range.
pub const SOLVED_FRACTION: f64 = 0.15;
/// Control steps per episode, the success rule's count of solved steps, and the context vector's length (goal (15)
/// + pose (3 + 4) of hinge cabinet, microwave, kettle, slide cabinet): the vocabulary's catalogue.
pub use cacti_core::catalog::{CONTEXT_DIM, HORIZON, SUCCESS_MIN_SOLVED_STEPS};

/// One of the 18 tasks. Knob indices are 0..4 for knob1..knob4.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Task {
    KnobOn(u8),
    KnobOff(u8),
    LightOn,
    LightOff,
    SlideOpen,
    SlideClose,
    LeftDoorOpen,
    LeftDoorClose,
    RightDoorOpen,
    RightDoorClose,
    MicrowaveOpen,
    MicrowaveClose,
}

/// Error for an unknown task name.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error(
    "unknown task `{0}` (expected e.g. knob1_on, light_off, sdoor_open, ldoor_close, rdoor_open, micro_close)"
)]
pub struct UnknownTask(pub String);

impl Task {
    pub const COUNT: usize = 18;
    pub const ALL: [Task; Task::COUNT] = [
        Task::KnobOn(0),
        Task::KnobOn(1),
        Task::KnobOn(2),
        Task::KnobOn(3),
        Task::KnobOff(0),
        Task::KnobOff(1),
        Task::KnobOff(2),
        Task::KnobOff(3),
        Task::LightOn,
        Task::LightOff,
        Task::SlideOpen,
        Task::SlideClose,
        Task::LeftDoorOpen,
        Task::LeftDoorClose,
        Task::RightDoorOpen,
        Task::RightDoorClose,
        Task::MicrowaveOpen,
        Task::MicrowaveClose,
    ];

    /// Position in [`Task::ALL`].
    pub fn index(&self) -> usize {
        Task::ALL
            .iter()
            .position(|t| t == self)
            .expect("every task is in ALL")
    }

    /// The object joint (0..9) the task moves.
    pub fn joint(&self) -> usize {
        match *self {
            Task::KnobOn(k) | Task::KnobOff(k) => k as usize,
            Task::LightOn | Task::LightOff => 4,
            Task::SlideOpen | Task::SlideClose => 5,
            Task::LeftDoorOpen | Task::LeftDoorClose => 6,
            Task::RightDoorOpen | Task::RightDoorClose => 7,
            Task::MicrowaveOpen | Task::MicrowaveClose => 8,
        }
    }

    /// The "on"/"open" value of the task's joint (the other end is 0).
    fn active_value(&self) -> f64 {
        match self.joint() {
            0..=3 => -1.57,
            4 => -0.7,
            5 => 0.44,
            6 => -1.25,
            7 => 1.57,
            _ => -1.25,
        }
    }

    /// Whether the task turns something on / opens it (from 0 to the active value).
    pub fn is_opening(&self) -> bool {
        matches!(
            self,
            Task::KnobOn(_)
                | Task::LightOn
                | Task::SlideOpen
                | Task::LeftDoorOpen
                | Task::RightDoorOpen
                | Task::MicrowaveOpen
        )
    }

    /// Start value of the task's joint.
    pub fn start_value(&self) -> f64 {
        if self.is_opening() {
            0.0
        } else {
            self.active_value()
        }
    }

    /// Goal value of the task's joint.
    pub fn goal_value(&self) -> f64 {
        if self.is_opening() {
            self.active_value()
        } else {
            0.0
        }
    }

    /// The reference name, e.g. `knob1_on`, `sdoor_close`, `micro_open`.
    pub fn name(&self) -> String {
        match *self {
            Task::KnobOn(k) => format!("knob{}_on", k + 1),
            Task::KnobOff(k) => format!("knob{}_off", k + 1),
            Task::LightOn => "light_on".into(),
            Task::LightOff => "light_off".into(),
            Task::SlideOpen => "sdoor_open".into(),
            Task::SlideClose => "sdoor_close".into(),
            Task::LeftDoorOpen => "ldoor_open".into(),
            Task::LeftDoorClose => "ldoor_close".into(),
            Task::RightDoorOpen => "rdoor_open".into(),
            Task::RightDoorClose => "rdoor_close".into(),
            Task::MicrowaveOpen => "micro_open".into(),
            Task::MicrowaveClose => "micro_close".into(),
        }
    }

    /// Object DoFs at the start of an episode: the task's joint at its start value, the rest of
    /// the joints at `base` (0 unless randomized), the kettle as in `base`.
    pub fn initial_dofs(&self, base: &[f64; OBJECT_DOF]) -> [f64; OBJECT_DOF] {
        let mut d = *base;
        d[self.joint()] = self.start_value();
        d
    }

    /// The goal over all 15 DoFs: the task's joint at its goal, every other DoF at its initial value.
    pub fn goal(&self, initial: &[f64; OBJECT_DOF]) -> [f64; OBJECT_DOF] {
        let mut g = *initial;
        g[self.joint()] = self.goal_value();
        g
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl FromStr for Task {
    type Err = UnknownTask;
    fn from_str(s: &str) -> Result<Task, UnknownTask> {
        Task::ALL
            .iter()
            .copied()
            .find(|t| t.name() == s)
            .ok_or_else(|| UnknownTask(s.to_string()))
    }
}

/// Whether every DoF is within 0.15 x its range of the goal.
pub fn is_solved(dofs: &[f64; OBJECT_DOF], goal: &[f64; OBJECT_DOF]) -> bool {
    all_within(dofs, goal, SOLVED_FRACTION)
}

fn all_within(dofs: &[f64; OBJECT_DOF], goal: &[f64; OBJECT_DOF], fraction: f64) -> bool {
    (0..OBJECT_DOF).all(|i| (dofs[i] - goal[i]).abs() < fraction * DOF_RANGE[i])
}

/// Sum of absolute goal errors over the 15 DoFs.
pub fn goal_error(dofs: &[f64; OBJECT_DOF], goal: &[f64; OBJECT_DOF]) -> f64 {
    (0..OBJECT_DOF).map(|i| (dofs[i] - goal[i]).abs()).sum()
}

/// The dense reward: -sum|err| + 0.5 bonus - 0.5 ||gripper - target handle||, with
/// bonus = [all errors < 0.75 range] + [all errors < 0.25 range].
pub fn dense_reward(dofs: &[f64; OBJECT_DOF], goal: &[f64; OBJECT_DOF], tcp_to_handle: f64) -> f64 {
    let bonus =
        all_within(dofs, goal, 0.75) as u8 as f64 + all_within(dofs, goal, 0.25) as u8 as f64;
    -goal_error(dofs, goal) + 0.5 * bonus - 0.5 * tcp_to_handle
}

/// The 44-dim context: goal, then position and quaternion (x, y, z, w) of the hinge cabinet,
/// the microwave, the kettle (at reset) and the slide cabinet (the paper's 43), then the island's side
/// ([`Side::sign`]: the knobs and the light switch are on it).
pub fn context_vector(
    goal: &[f64; OBJECT_DOF],
    poses: &ObjectPoses,
    kettle: (DVec3, DQuat),
    island: Side,
) -> [f64; CONTEXT_DIM] {
    let mut c = [0.0; CONTEXT_DIM];
    c[..OBJECT_DOF].copy_from_slice(goal);
    let mut k = OBJECT_DOF;
    for (p, q) in [
        poses.hinge_cabinet,
        poses.microwave,
        kettle,
        poses.slide_cabinet,
    ] {
        c[k..k + 3].copy_from_slice(&p.to_array());
        c[k + 3..k + 7].copy_from_slice(&q.to_array());
        k += 7;
    }
    c[k] = island.sign();
    debug_assert_eq!(k + 1, CONTEXT_DIM);
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eighteen_distinct_tasks_with_round_trip_names() {
        let mut names = std::collections::HashSet::new();
        for t in Task::ALL {
            assert!(names.insert(t.name()));
            assert_eq!(t.name().parse::<Task>(), Ok(t));
            assert_eq!(Task::ALL[t.index()], t);
        }
        assert!("knob9_on".parse::<Task>().is_err());
    }

    #[test]
    fn goal_check_on_hand_set_states() {
        let base = [0.0; OBJECT_DOF];
        for t in Task::ALL {
            let init = t.initial_dofs(&base);
            let goal = t.goal(&init);
            assert!(!is_solved(&init, &goal), "{t} solved at start");
            let mut done = goal;
            done[t.joint()] += 0.1 * DOF_RANGE[t.joint()] * if t.is_opening() { -1.0 } else { 1.0 };
            assert!(is_solved(&done, &goal), "{t}");
            // Disturbing another object breaks the solved rule.
            let other = (t.joint() + 1) % 9;
            let mut disturbed = done;
            disturbed[other] +=
                0.2 * DOF_RANGE[other] * if other == 5 || other == 7 { 1.0 } else { -1.0 };
            assert!(!is_solved(&disturbed, &goal), "{t}");
            // The kettle counts too.
            let mut moved = done;
            moved[9] += 0.1;
            assert!(!is_solved(&moved, &goal));
        }
    }

    #[test]
    fn reward_is_higher_when_solved() {
        let t = Task::MicrowaveOpen;
        let init = t.initial_dofs(&[0.0; OBJECT_DOF]);
        let goal = t.goal(&init);
        assert!(dense_reward(&goal, &goal, 0.0) > dense_reward(&init, &goal, 0.0));
        assert_eq!(dense_reward(&goal, &goal, 0.0), 1.0);
    }
}
