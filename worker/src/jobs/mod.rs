//! Job kinds. A job is a function of (parameters, input artifacts) -> (result, output artifacts), reporting progress
//! through its context and checking it for cancellation; the runtime does all talking to the coordinator.

pub mod bench;
pub mod embed;
pub mod encoder;
pub mod eval;
pub mod expert;
pub mod render;
pub mod support;
pub mod train_bc;

use crate::artifacts::InputFile;
use crate::error::JobError;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// What a job is given.
pub struct JobInput<'a> {
    pub job_id: &'a str,
    pub attempt: u32,
    pub params: &'a serde_json::Value,
    pub inputs: &'a [InputFile],
    /// Threads this job may use (the machine's cores shared among the worker's slots).
    pub threads: usize,
}

/// What a successful job returns; the runtime uploads the artifacts.
#[derive(Debug, Default)]
pub struct JobOutput {
    pub result: serde_json::Value,
    pub artifacts: Vec<(String, Vec<u8>)>,
    pub metrics: Vec<(String, i64, f64)>,
}

#[derive(Debug, Default, Clone)]
pub struct Progress {
    pub fraction: f64,
    pub message: String,
    pub metrics: Vec<(String, i64, f64)>,
}

/// Progress reporting and cancellation, shared between a running job and the heartbeat loop.
#[derive(Clone, Default)]
pub struct JobCtx {
    progress: Arc<Mutex<Progress>>,
    cancel: Arc<AtomicBool>,
}

impl JobCtx {
    pub fn report(&self, fraction: f64, message: &str, metrics: &[(&str, i64, f64)]) {
        let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
        p.fraction = fraction.clamp(0.0, 1.0);
        p.message.clear();
        p.message.push_str(message);
        // the coordinator refuses non-finite metrics: a diverging run must not break its own heartbeats
        p.metrics = metrics
            .iter()
            .filter(|m| m.2.is_finite())
            .map(|(n, s, v)| (n.to_string(), *s, *v))
            .collect();
    }
    /// The latest progress; metrics are handed over once.
    pub fn take_progress(&self) -> Progress {
        let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
        Progress {
            fraction: p.fraction,
            message: p.message.clone(),
            metrics: std::mem::take(&mut p.metrics),
        }
    }
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
    pub fn check(&self) -> Result<(), JobError> {
        if self.is_cancelled() {
            Err(JobError::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// Every kind this worker can run.
pub const KINDS: &[&str] = &[
    bench::NOOP,
    bench::SLEEP,
    bench::BUSY,
    expert::TRAIN_EXPERT,
    render::RENDER,
    encoder::TRAIN_ENCODER,
    embed::EMBED,
    train_bc::TRAIN_BC,
    eval::EVAL,
];

/// Whether a kind finishes at once and may run on the async runtime instead of its own thread.
pub fn is_inline(kind: &str) -> bool {
    kind == bench::NOOP
}

pub fn run(kind: &str, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    match kind {
        bench::NOOP | bench::SLEEP | bench::BUSY => bench::run(kind, input, ctx),
        expert::TRAIN_EXPERT => expert::run(input, ctx),
        render::RENDER => render::run(input, ctx),
        encoder::TRAIN_ENCODER => encoder::run(input, ctx),
        embed::EMBED => embed::run(input, ctx),
        train_bc::TRAIN_BC => train_bc::run(input, ctx),
        eval::EVAL => eval::run(input, ctx),
        other => Err(JobError::Fatal(format!(
            "this worker cannot run jobs of kind `{other}` (it knows {})",
            KINDS.join(", ")
        ))),
    }
}
