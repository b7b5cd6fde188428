//! The task catalogue both planes agree on: the 18 task names in their canonical order, the layout seed ranges, the
//! context size, the episode horizon and the names of the object DoFs. `cacti-sim` owns the tasks themselves (and
//! tests that it agrees with this); the coordinator plans from here without linking the simulator.

use std::ops::Range;

/// The 18 tasks, in the order of `cacti_sim::Task::ALL`.
pub const TASKS: [&str; 18] = [
    "knob1_on",
    "knob2_on",
    "knob3_on",
    "knob4_on",
    "knob1_off",
    "knob2_off",
    "knob3_off",
    "knob4_off",
    "light_on",
    "light_off",
    "sdoor_open",
    "sdoor_close",
    "ldoor_open",
    "ldoor_close",
    "rdoor_open",
    "rdoor_close",
    "micro_open",
    "micro_close",
];

/// Layout seeds trained on.
pub const TRAIN_SEEDS: Range<u64> = 0..1_000_000;
/// Layout seeds held out for evaluation.
pub const HELD_OUT_SEEDS: Range<u64> = 1_000_000..2_000_000;
/// Validation layouts: for choosing a recipe without looking at the held-out (test) layouts. Disjoint from both.
pub const VALIDATION_SEEDS: Range<u64> = 2_000_000..3_000_000;
/// Length of a task's context vector: the paper's 43 (the goal, the poses of the hinge cabinet, the microwave, the
/// kettle and the slide cabinet) and the side of the island (+1 left, -1 right), where the knobs and the light
/// switch are: every policy's one source of layout facts.
pub const CONTEXT_DIM: usize = 44;
/// Control steps per episode.
pub const HORIZON: usize = 50;
/// An episode is a success when more than this many of its steps are solved.
pub const SUCCESS_MIN_SOLVED_STEPS: usize = 5;

/// The kitchen's object DoFs in observation order: its nine 1-DoF joints, then the kettle's pose.
pub const OBJECT_DOF_NAMES: [&str; 15] = [
    "knob1",
    "knob2",
    "knob3",
    "knob4",
    "light",
    "slide_door",
    "left_door",
    "right_door",
    "microwave_door",
    "kettle_x",
    "kettle_y",
    "kettle_z",
    "kettle_rx",
    "kettle_ry",
    "kettle_rz",
];

/// The renderer's cameras, in the order a shard's `images` holds them (`cameras = 2` is the first two).
pub const CAMERA_NAMES: [&str; 3] = ["left", "right", "island"];

/// A task as an instruction in words (the language instruction of an exported episode); the name itself for a
/// name not in [`TASKS`].
pub fn task_instruction(task: &str) -> String {
    let (object, verb) = match task.rsplit_once('_') {
        Some(parts) => parts,
        None => return task.to_string(),
    };
    let thing = match object {
        "knob1" | "knob2" | "knob3" | "knob4" => format!("burner knob {}", &object[4..]),
        "light" => "light switch".into(),
        "sdoor" => "slide cabinet door".into(),
        "ldoor" => "left hinge cabinet door".into(),
        "rdoor" => "right hinge cabinet door".into(),
        "micro" => "microwave door".into(),
        _ => return task.to_string(),
    };
    let action = match verb {
        "on" => "turn on",
        "off" => "turn off",
        "open" => "open",
        "close" => "close",
        _ => return task.to_string(),
    };
    format!("{action} the {thing}")
}

/// Position of a task name in [`TASKS`].
pub fn task_index(name: &str) -> Option<usize> {
    TASKS.iter().position(|t| *t == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_has_an_instruction_in_words() {
        assert_eq!(task_instruction("knob3_on"), "turn on the burner knob 3");
        assert_eq!(
            task_instruction("sdoor_close"),
            "close the slide cabinet door"
        );
        assert_eq!(task_instruction("light_off"), "turn off the light switch");
        for t in TASKS {
            assert_ne!(task_instruction(t), t, "{t}");
        }
        assert_eq!(task_instruction("paint"), "paint");
    }
}
