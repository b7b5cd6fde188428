//! The simulator agrees with the vocabulary crate's task catalogue, which the coordinator plans from without linking
//! the simulator: names in `Task::ALL` order, layout seed ranges, context size, horizon and the object DoFs' names.

use cacti_core::catalog;
use cacti_sim::{CONTEXT_DIM, HELD_OUT_SEEDS, HORIZON, TRAIN_SEEDS, Task};

#[test]
fn the_simulator_agrees_with_the_catalogue() {
    let names: Vec<String> = Task::ALL.iter().map(|t| t.name()).collect();
    assert_eq!(names, catalog::TASKS);
    for (i, t) in Task::ALL.iter().enumerate() {
        assert_eq!(catalog::task_index(&t.name()), Some(i));
        assert_eq!(t.name().parse::<Task>().ok(), Some(*t));
    }
    assert_eq!(TRAIN_SEEDS, catalog::TRAIN_SEEDS);
    assert_eq!(HELD_OUT_SEEDS, catalog::HELD_OUT_SEEDS);
    assert_eq!(CONTEXT_DIM, catalog::CONTEXT_DIM);
    assert_eq!(HORIZON, catalog::HORIZON);
    assert_eq!(
        cacti_sim::task::SUCCESS_MIN_SOLVED_STEPS,
        catalog::SUCCESS_MIN_SOLVED_STEPS
    );
    assert_eq!(
        cacti_sim::kitchen::OBJECT_DOF_NAMES,
        catalog::OBJECT_DOF_NAMES
    );
    // the action space is the vocabulary's type; its joint-velocity actions move every robot joint
    assert_eq!(
        cacti_sim::ActionMode::JointVelocity.dim(),
        cacti_sim::robot::ROBOT_DOF
    );
}
