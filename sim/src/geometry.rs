//! What a policy may know of its kitchen's layout: the geometry that its context implies, and nothing else.
//!
//! A policy (and any filter or state rebuild inside it) reads the cameras, the robot's proprioception, the task and
//! the [`CONTEXT_DIM`]-value context. Where it needs where a handle is (a state estimator rebuilding the state
//! policy's input from its DoF estimate, the grasp cues from the hand's position), it gets a [`ContextGeometry`],
//! built from the task and the context alone: the mounted objects' slots from their poses, the island's side from
//! the context's last value. The sink's side and the looks are not in the context, and no handle depends on them.
//! A test checks, over many layouts, that this geometry equals the simulator's.

use crate::env::{OBS_DIM, SimError};
use crate::kitchen::{JOINT_OBJECTS, JointFrames, OBJECT_DOF, mount_pose};
use crate::layout::{Layout, Mounted, Side, Slot};
use crate::robot::{self, ROBOT_DOF};
use crate::task::{CONTEXT_DIM, Task};
use rapier3d::glamx::DVec3;

/// How far (m) a mounted object's position in the context may be from its slot's.
const SLOT_TOLERANCE: f64 = 1e-3;

/// Where the context says each mounted object's pose starts (after the 15 goals; 7 values each).
const POSE_AT: [(Mounted, usize); 3] = [
    (Mounted::HingeCabinet, OBJECT_DOF),
    (Mounted::Microwave, OBJECT_DOF + 7),
    (Mounted::SlideCabinet, OBJECT_DOF + 21),
];
/// The kettle's position at reset.
const KETTLE_AT: usize = OBJECT_DOF + 14;
/// The island's side.
const ISLAND_AT: usize = CONTEXT_DIM - 1;

/// The object joints' geometry of a (task, context): what a policy may compute about handles.
pub struct ContextGeometry {
    task: Task,
    frames: JointFrames,
}

impl ContextGeometry {
    /// From the task and a context (f64 or f32 values: the slots are decimetres apart, so f32 rounding is far
    /// inside [`SLOT_TOLERANCE`]). A context of the wrong length, or one whose poses match no slot, is an error
    /// naming the value.
    pub fn from_context(task: Task, context: &[f64]) -> Result<ContextGeometry, SimError> {
        let layout = layout_of(context)?;
        Ok(ContextGeometry {
            task,
            frames: JointFrames::of(&layout),
        })
    }

    /// As [`ContextGeometry::from_context`], from the f32 context a policy reads.
    pub fn from_context_f32(task: Task, context: &[f32]) -> Result<ContextGeometry, SimError> {
        let c: Vec<f64> = context.iter().map(|&v| v as f64).collect();
        ContextGeometry::from_context(task, &c)
    }

    pub fn task(&self) -> Task {
        self.task
    }

    /// The state observation for robot joints `q`, their velocities `qd` and object DoFs `dofs`, with the objects'
    /// goals `goal` (the context's first 15 values): goal errors from them, the TCP by forward kinematics, the
    /// task's handle from this geometry at its DoF. At the true values it is [`crate::Env::observation`].
    pub fn observation_from(
        &self,
        q: &[f64; ROBOT_DOF],
        qd: &[f64; ROBOT_DOF],
        dofs: &[f64; OBJECT_DOF],
        goal: &[f64; OBJECT_DOF],
    ) -> [f64; OBS_DIM] {
        let mut o = [0.0; OBS_DIM];
        o[..9].copy_from_slice(q);
        o[9..18].copy_from_slice(qd);
        o[18..33].copy_from_slice(dofs);
        for i in 0..OBJECT_DOF {
            o[33 + i] = goal[i] - dofs[i];
        }
        let tcp = robot::forward(q).tcp.transform_point3(DVec3::ZERO);
        o[48..51].copy_from_slice(&tcp.to_array());
        let j = self.task.joint();
        let h = self.frames.handle_position_at(j, dofs[j]) - tcp;
        o[51..54].copy_from_slice(&h.to_array());
        o
    }

    /// For each of the nine object joints, the value (within its limits) that brings its handle nearest to the
    /// TCP of robot joints `q`, and that distance in metres: where the hand holds a handle, the joint value its
    /// proprioception implies.
    pub fn grasp_cues(&self, q: &[f64; ROBOT_DOF]) -> [(f64, f64); JOINT_OBJECTS] {
        let tcp = robot::forward(q).tcp.transform_point3(DVec3::ZERO);
        std::array::from_fn(|j| self.frames.joint_value_nearest(j, tcp))
    }
}

fn context_err(what: String) -> SimError {
    SimError::Context(what)
}

/// The layout facts the joints depend on, from a context: each mounted object's slot (the slot whose mount pose
/// is at the context's position), the island's side. The rest (the sink, the looks, the kettle's spot) is
/// filled with what no joint reads.
fn layout_of(c: &[f64]) -> Result<Layout, SimError> {
    if c.len() != CONTEXT_DIM {
        return Err(context_err(format!(
            "{} values, a context has {CONTEXT_DIM}",
            c.len()
        )));
    }
    let slot_of = |m: Mounted, at: usize| -> Result<Slot, SimError> {
        let p = DVec3::new(c[at], c[at + 1], c[at + 2]);
        Slot::all()
            .into_iter()
            .find(|&s| (mount_pose(s, m).0 - p).length() < SLOT_TOLERANCE)
            .ok_or_else(|| {
                context_err(format!(
                    "values {at}..{}: {m:?} at {p:?} is at no wall slot",
                    at + 3
                ))
            })
    };
    let [hinge, microwave, slide] = POSE_AT.map(|(m, at)| slot_of(m, at));
    let island = match c[ISLAND_AT] {
        v if (v - 1.0).abs() < 1e-6 => Side::Left,
        v if (v + 1.0).abs() < 1e-6 => Side::Right,
        v => {
            return Err(context_err(format!(
                "value {ISLAND_AT} (the island's side) is {v}, not +1 (left) or -1 (right)"
            )));
        }
    };
    Ok(Layout {
        seed: 0,
        island,
        sink: island,
        slide_cabinet: slide?,
        hinge_cabinet: hinge?,
        microwave: microwave?,
        kettle_xy: (c[KETTLE_AT], c[KETTLE_AT + 1]),
        microwave_variant: 0,
        kettle_variant: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Env, EnvConfig, ResetOptions};
    use crate::layout::{HELD_OUT_SEEDS, TRAIN_SEEDS};

    /// The geometry from the context equals the simulator's on every joint, at every value, for training and
    /// held-out layouts of both island sides: a policy given the context needs no other layout fact.
    #[test]
    fn the_context_alone_gives_the_simulators_handles() {
        let mut sides = std::collections::BTreeSet::new();
        for (k, seed) in TRAIN_SEEDS
            .take(40)
            .chain(HELD_OUT_SEEDS.take(40))
            .enumerate()
        {
            let task = Task::ALL[k % Task::ALL.len()];
            let mut env = Env::new(task, seed, 0, EnvConfig::default());
            env.reset_with(k as u64, &ResetOptions::semantic_random(task, k as u64, 3));
            sides.insert(env.layout().island.sign() as i64);
            let g = ContextGeometry::from_context(task, env.context()).unwrap();
            for j in 0..JOINT_OBJECTS {
                let (lo, hi) = crate::kitchen::JOINT_LIMITS[j];
                for q in [lo, 0.5 * (lo + hi), hi] {
                    let (a, b) = (
                        g.frames.handle_position_at(j, q),
                        env.kitchen().handle_position_at(j, q),
                    );
                    assert!(
                        (a - b).length() < 1e-9,
                        "layout {seed} joint {j}: {a} vs {b}"
                    );
                }
            }
            let o = env.observation();
            let q: [f64; ROBOT_DOF] = std::array::from_fn(|i| o[i]);
            let qd: [f64; ROBOT_DOF] = std::array::from_fn(|i| o[9 + i]);
            let dofs = env.object_dofs();
            let r = g.observation_from(&q, &qd, &dofs, env.goal());
            for (i, (a, b)) in r.iter().zip(o.iter()).enumerate() {
                assert!((a - b).abs() < 1e-6, "layout {seed} value {i}: {a} vs {b}");
            }
            // through f32, as a policy reads its context
            let c32: Vec<f32> = env.context().iter().map(|&v| v as f32).collect();
            let g32 = ContextGeometry::from_context_f32(task, &c32).unwrap();
            let r32 = g32.observation_from(&q, &qd, &dofs, env.goal());
            assert!(r.iter().zip(&r32).all(|(a, b)| (a - b).abs() < 1e-5));
        }
        assert_eq!(sides.len(), 2, "both island sides were checked");
    }

    #[test]
    fn a_context_that_names_no_layout_is_refused_with_the_value() {
        let env = Env::new(Task::LightOn, 3, 0, EnvConfig::default());
        let mut c = *env.context();
        let short = ContextGeometry::from_context(Task::LightOn, &c[..43])
            .err()
            .unwrap();
        assert!(short.to_string().contains("43 values"), "{short}");
        c[ISLAND_AT] = 0.0;
        let e = ContextGeometry::from_context(Task::LightOn, &c)
            .err()
            .unwrap();
        assert!(e.to_string().contains("island"), "{e}");
        let mut c = *env.context();
        c[OBJECT_DOF] += 0.3;
        let e = ContextGeometry::from_context(Task::LightOn, &c)
            .err()
            .unwrap();
        assert!(e.to_string().contains("HingeCabinet"), "{e}");
    }
}
