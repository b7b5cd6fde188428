//! One module per campaign stage: its validation (`validate(section, &CampaignFile)`: the first violation, as a key
//! path from the top of the file and a message) and its planning (`plan(section, &CampaignFile, &mut PlanCtx)`:
//! `ctx.begin_stage(name)`, then one `ctx.add(..)` per job with its kind's typed parameters). A stage finds the jobs
//! of earlier stages by their parameters' type (`ctx.jobs_of::<RenderParams>()`); a job's id is derived from its
//! kind, its parameters and its dependencies' ids, so nothing run-dependent may go into its parameters.
//!
//! Adding a stage: its section type in `section/` (and its field in `CampaignFile`, skipped when absent), a module
//! here with `validate` and `plan`, its job kind and parameters in `cacti_core::params`, and one line in each of
//! `spec::validate_stages` and `plan::plan_stages`, in stage order (a stage plans after the stages it depends on).
//! Stage modules import earlier stages only, never `spec` or `plan`.

pub mod augment;
pub mod bench;
pub mod collect;
pub mod compress;
pub mod eval;
pub mod exec;
pub mod recorded;
pub mod train;
