//! The campaign compiler: a campaign file's TOML shape ([`section`]), its one validation pass ([`spec`], with
//! errors located at file:line:column by [`locate`]), and its planning into a DAG of jobs ([`plan`], over the
//! planning context and job-id hashing of [`dag`]), one module per stage in [`stage`]. Nothing here does I/O.

pub mod checks;
pub mod dag;
pub mod locate;
pub mod plan;
pub mod section;
pub mod spec;
pub mod stage;
