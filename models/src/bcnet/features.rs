//! What a policy reads: the feature row of each input kind, its size, and how it is built from a shard's row.

use crate::error::ModelError;
use serde::{Deserialize, Serialize};

/// Robot proprioception at the head of the simulator's observation: joint positions and velocities (9 + 9).
pub const PROPRIO_DIM: usize = 18;

/// What a policy reads: the simulator state (the state-based reference), every camera's embedding, or nothing
/// of the scene at all (the blind ablation: how far the context and proprioception alone go). All add the 44-dim
/// context; the visual and blind rows add the robot's proprioception.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Features {
    State {
        obs_dim: usize,
        context_dim: usize,
    },
    Visual {
        cameras: usize,
        dim: usize,
        context_dim: usize,
    },
    Proprio {
        context_dim: usize,
    },
    /// The part of the simulator state a frame shows (the sim's `VISIBLE_STATE`: robot q, the object DoFs, the
    /// TCP) plus the joint velocities: what a policy on a perfect visible-state encoder would read, the ceiling
    /// of that encoder's visual policy.
    #[serde(rename = "visible-state")]
    VisibleState {
        context_dim: usize,
    },
    /// `VisibleState` and each object's goal error (the observation's goal - DoF block): what a policy would read
    /// from a perfect visible-state encoder if it were handed the subtraction of its estimate from the context's
    /// goals; the state input without the target handle's offset from the TCP.
    #[serde(rename = "visible-goals")]
    VisibleGoals {
        context_dim: usize,
    },
    /// The state input rebuilt from the cameras: a supervised encoder's estimate of the object DoFs (its
    /// embeddings, `cameras x dim`), calibrated ([`crate::estimate::DofCalibration`], in the policy's metadata)
    /// and turned into the simulator's observation with the proprioception and the context. Rows take the
    /// rebuilt observation as `obs`, as [`Features::State`] takes the true one.
    #[serde(rename = "estimated-state")]
    EstimatedState {
        obs_dim: usize,
        context_dim: usize,
        cameras: usize,
        dim: usize,
    },
    /// Recorded demonstrations: every camera's embedding (none for the blind control), the episode's task as a
    /// one-hot context and the robot's own state vector as the dataset records it (`proprio_dim` values).
    Recorded {
        cameras: usize,
        dim: usize,
        proprio_dim: usize,
        context_dim: usize,
    },
}

/// Where the objects' goal errors (goal - DoF, 15 values) are in the simulator's observation.
pub(super) const GOAL_ERRORS: std::ops::Range<usize> = 33..48;

impl Features {
    pub fn in_dim(&self) -> usize {
        match *self {
            Features::State {
                obs_dim,
                context_dim,
            }
            | Features::EstimatedState {
                obs_dim,
                context_dim,
                ..
            } => obs_dim + context_dim,
            Features::Visual {
                cameras,
                dim,
                context_dim,
            } => cameras * dim + context_dim + PROPRIO_DIM,
            Features::Proprio { context_dim } => context_dim + PROPRIO_DIM,
            Features::Recorded {
                cameras,
                dim,
                proprio_dim,
                context_dim,
            } => cameras * dim + context_dim + proprio_dim,
            Features::VisibleState { context_dim } => {
                cacti_sim::VISIBLE_STATE_DIM + (PROPRIO_DIM - 9) + context_dim
            }
            Features::VisibleGoals { context_dim } => {
                cacti_sim::VISIBLE_STATE_DIM + (PROPRIO_DIM - 9) + GOAL_ERRORS.len() + context_dim
            }
        }
    }

    /// Appends one row: `emb` holds the step's embeddings of every camera (visual only), `obs` the
    /// simulator observation, `context` the episode's context.
    pub fn push_row(
        &self,
        emb: Option<&[f32]>,
        obs: &[f32],
        context: &[f32],
        out: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        match *self {
            Features::State {
                obs_dim,
                context_dim,
            }
            | Features::EstimatedState {
                obs_dim,
                context_dim,
                ..
            } => {
                if obs.len() < obs_dim || context.len() != context_dim {
                    return Err(ModelError::Train(format!(
                        "state row: obs {} (expected {obs_dim}), context {} (expected {context_dim})",
                        obs.len(),
                        context.len()
                    )));
                }
                out.extend_from_slice(&obs[..obs_dim]);
                out.extend_from_slice(context);
            }
            Features::Visual {
                cameras,
                dim,
                context_dim,
            } => {
                let e = emb.unwrap_or(&[]);
                if e.len() != cameras * dim
                    || context.len() != context_dim
                    || obs.len() < PROPRIO_DIM
                {
                    return Err(ModelError::Train(format!(
                        "visual row: {} embedding values (expected {cameras} x {dim}), context {} (expected \
                         {context_dim}), obs {}",
                        e.len(),
                        context.len(),
                        obs.len()
                    )));
                }
                out.extend_from_slice(e);
                out.extend_from_slice(context);
                out.extend_from_slice(&obs[..PROPRIO_DIM]);
            }
            Features::Recorded {
                cameras,
                dim,
                proprio_dim,
                context_dim,
            } => {
                let e = if cameras * dim == 0 {
                    &[][..]
                } else {
                    emb.unwrap_or(&[])
                };
                if e.len() != cameras * dim
                    || context.len() != context_dim
                    || obs.len() != proprio_dim
                {
                    return Err(ModelError::Train(format!(
                        "recorded row: {} embedding values (expected {cameras} x {dim}), context {} (expected \
                         {context_dim}), state {} (expected {proprio_dim})",
                        e.len(),
                        context.len(),
                        obs.len()
                    )));
                }
                out.extend_from_slice(e);
                out.extend_from_slice(context);
                out.extend_from_slice(obs);
            }
            Features::Proprio { context_dim } => {
                if context.len() != context_dim || obs.len() < PROPRIO_DIM {
                    return Err(ModelError::Train(format!(
                        "proprioception row: context {} (expected {context_dim}), obs {} (expected at least \
                         {PROPRIO_DIM})",
                        context.len(),
                        obs.len()
                    )));
                }
                out.extend_from_slice(context);
                out.extend_from_slice(&obs[..PROPRIO_DIM]);
            }
            Features::VisibleState { context_dim } | Features::VisibleGoals { context_dim } => {
                if context.len() != context_dim || obs.len() < cacti_sim::OBS_DIM {
                    return Err(ModelError::Train(format!(
                        "visible-state row: context {} (expected {context_dim}), obs {} (expected {})",
                        context.len(),
                        obs.len(),
                        cacti_sim::OBS_DIM
                    )));
                }
                for r in cacti_sim::VISIBLE_STATE {
                    out.extend_from_slice(&obs[r]);
                }
                out.extend_from_slice(&obs[9..PROPRIO_DIM]);
                if matches!(self, Features::VisibleGoals { .. }) {
                    out.extend_from_slice(&obs[GOAL_ERRORS]);
                }
                out.extend_from_slice(context);
            }
        }
        Ok(())
    }

    /// Metadata entries describing the features, written into the policy's checkpoint.
    pub fn to_meta(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    pub fn from_meta(s: &str) -> Result<Features, ModelError> {
        serde_json::from_str(s)
            .map_err(|e| ModelError::Weights(format!("policy metadata `features`: {e}")))
    }
}
