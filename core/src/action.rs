//! The action space a policy acts in: one type for the recipe, the job parameters and the simulator
//! (`cacti_sim::ActionMode` is this type).

use serde::{Deserialize, Serialize};

/// Action space. Its serde spelling (`JointVelocity`) is what `render` and `eval` job parameters carry; the
/// expert recipe of the campaign file spells it in snake_case (`joint_velocity`, [`snake_case`]). Both are part
/// of existing job ids, so neither may change.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum ActionMode {
    /// The reference 9-dim joint-velocity actions.
    #[default]
    JointVelocity,
    /// The simulator's 7-dim end-effector delta actions (not the paper's space).
    EndEffectorDelta,
}

impl ActionMode {
    /// Size of an action vector (the robot's 9 joints, or a 6-dim twist and the gripper).
    pub fn dim(self) -> usize {
        match self {
            ActionMode::JointVelocity => 9,
            ActionMode::EndEffectorDelta => 7,
        }
    }

    fn snake(self) -> &'static str {
        match self {
            ActionMode::JointVelocity => "joint_velocity",
            ActionMode::EndEffectorDelta => "end_effector_delta",
        }
    }
}

/// `#[serde(with = "snake_case")]`: the recipe's spelling of an [`ActionMode`].
pub mod snake_case {
    use super::ActionMode;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(m: &ActionMode, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(m.snake())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<ActionMode, D::Error> {
        let name = String::deserialize(d)?;
        [ActionMode::JointVelocity, ActionMode::EndEffectorDelta]
            .into_iter()
            .find(|m| m.snake() == name)
            .ok_or_else(|| {
                serde::de::Error::custom(format!(
                    "unknown action mode `{name}`, expected `joint_velocity` or `end_effector_delta`"
                ))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize, Deserialize)]
    struct Recipe {
        #[serde(with = "snake_case")]
        m: ActionMode,
    }

    #[test]
    fn the_two_spellings_are_the_ones_existing_job_ids_hash() {
        let j = serde_json::to_string(&ActionMode::EndEffectorDelta).unwrap();
        assert_eq!(j, "\"EndEffectorDelta\"");
        let r = serde_json::to_string(&Recipe {
            m: ActionMode::JointVelocity,
        })
        .unwrap();
        assert_eq!(r, r#"{"m":"joint_velocity"}"#);
        let back: Recipe = serde_json::from_str(r#"{"m":"end_effector_delta"}"#).unwrap();
        assert_eq!(back.m, ActionMode::EndEffectorDelta);
        let err = serde_json::from_str::<Recipe>(r#"{"m":"JointVelocity"}"#)
            .err()
            .unwrap();
        assert!(err.to_string().contains("joint_velocity"), "{err}");
    }
}
