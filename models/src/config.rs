//! The expert-training configuration: `cacti_proto::recipe` (the coordinator validates and hashes it without linking
//! this crate), re-exported so `cacti_models::ExpertConfig` keeps its name, plus the conversion of its action space to
//! the simulator's.

pub use cacti_proto::recipe::*;

/// The simulator's action space of a recipe's.
pub trait ToSim {
    fn to_sim(self) -> cacti_sim::ActionMode;
}

impl ToSim for ExpertActionMode {
    fn to_sim(self) -> cacti_sim::ActionMode {
        match self {
            ExpertActionMode::JointVelocity => cacti_sim::ActionMode::JointVelocity,
            ExpertActionMode::EndEffectorDelta => cacti_sim::ActionMode::EndEffectorDelta,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The coordinator writes `sim_name` into render jobs' params; the worker parses it as the simulator's type.
    #[test]
    fn sim_names_are_the_simulators_serde_names() {
        for m in [
            ExpertActionMode::JointVelocity,
            ExpertActionMode::EndEffectorDelta,
        ] {
            assert_eq!(
                serde_json::to_value(m.to_sim()).unwrap(),
                serde_json::json!(m.sim_name())
            );
        }
    }
}
