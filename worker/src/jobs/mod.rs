//! Job kinds. A job is a function of (its kind's typed parameters, `cacti_core::params`; input artifacts) ->
//! (result, output artifacts), reporting progress through its context and checking it for cancellation; the
//! runtime does all talking to the coordinator.

pub mod bc_outputs;
pub mod bench;
pub mod embed;
pub mod embed_demos;
pub mod encoder;
pub mod eval;
pub mod eval_offline;
pub mod exec;
pub mod expert;
pub mod fine_tune;
pub mod import;
pub mod probe;
pub mod render;
pub mod support;
pub mod train_bc;

use crate::artifacts::InputFile;
use crate::error::JobError;
use cacti_core::params::{BenchWork, Job, JobKind, ParamsError};
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// What a job is given.
pub struct JobInput<'a> {
    pub job_id: &'a str,
    pub attempt: u32,
    pub params: &'a serde_json::Value,
    pub inputs: &'a [InputFile],
    /// The working files an `exec` job's campaign shipped with it (empty for every other kind).
    pub files: &'a [InputFile],
    /// Where an `exec` job makes its working directory (beside the artifact cache, so inputs are hard links).
    pub scratch: &'a std::path::Path,
    /// Threads this job may use (the machine's cores shared among the worker's slots).
    pub threads: usize,
    /// The worker's slots, when the job may borrow the cores of idle ones (`None`: it keeps to `threads`).
    pub slots: Option<&'a SlotUse>,
}

/// How many of a worker's slots are running a job right now. A long training borrows the cores of the idle
/// slots, step by step ([`support::JobPool`]), so a lone encoder training does not leave half the machine idle.
#[derive(Debug)]
pub struct SlotUse {
    slots: usize,
    cores: usize,
    running: std::sync::atomic::AtomicUsize,
}

/// One running job's hold on a slot; dropping it frees the slot.
pub struct SlotHold<'a>(&'a SlotUse);

impl Drop for SlotHold<'_> {
    fn drop(&mut self) {
        self.0.running.fetch_sub(1, Ordering::AcqRel);
    }
}

impl SlotUse {
    pub fn new(slots: usize, cores: usize) -> SlotUse {
        SlotUse {
            slots: slots.max(1),
            cores: cores.max(1),
            running: Default::default(),
        }
    }
    /// Marks one more slot busy until the hold is dropped.
    pub fn hold(&self) -> SlotHold<'_> {
        self.running.fetch_add(1, Ordering::AcqRel);
        SlotHold(self)
    }
    /// One slot's share of the cores (at least one thread).
    pub fn per_slot(&self) -> usize {
        (self.cores / self.slots).max(1)
    }
    /// How many slots' worth of threads a running job may use now: its own and every idle one's (1..=slots).
    pub fn shares_now(&self) -> usize {
        let running = self.running.load(Ordering::Acquire).max(1);
        1 + self.slots.saturating_sub(running)
    }
    /// The threads of `shares` slots' worth: all the cores when it is every slot.
    pub fn threads_for(&self, shares: usize) -> usize {
        if shares >= self.slots {
            self.cores.max(self.per_slot())
        } else {
            self.per_slot() * shares.max(1)
        }
    }
    pub fn slots(&self) -> usize {
        self.slots
    }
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

/// Most metric points a job keeps waiting for the next heartbeat.
pub const MAX_PENDING_METRICS: usize = 10_000;
/// Most log lines a job keeps waiting for the next heartbeat; older ones are dropped (and counted).
pub const MAX_PENDING_LOG_LINES: usize = 500;
/// A progress message becomes a log line at most this often (the last one is always kept).
const PROGRESS_LOG_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// One line of a job's log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogLine {
    pub unix_ms: u64,
    pub level: &'static str,
    pub message: String,
}

/// A job's log lines not yet sent to the coordinator.
#[derive(Debug, Default)]
pub struct JobLog {
    pending: std::collections::VecDeque<LogLine>,
    dropped: u64,
    last_progress: Option<(std::time::Instant, String)>,
    /// A progress message held back by the rate limit, logged when the job ends.
    held_progress: Option<LogLine>,
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

impl JobLog {
    pub fn push(&mut self, level: &'static str, message: String) {
        if self.pending.len() >= MAX_PENDING_LOG_LINES {
            self.pending.pop_front();
            self.dropped += 1;
        }
        self.pending.push_back(LogLine {
            unix_ms: unix_ms(),
            level,
            message,
        });
    }

    /// A progress message: logged when it changed, at most every [`PROGRESS_LOG_EVERY`].
    fn progress(&mut self, message: &str) {
        if message.is_empty() {
            return;
        }
        let now = std::time::Instant::now();
        match &self.last_progress {
            Some((_, last)) if last == message => return,
            // held back: jobs report often, so the held line's buffer is reused rather than allocated per report
            Some((at, _)) if now.duration_since(*at) < PROGRESS_LOG_EVERY => {
                let held = self.held_progress.get_or_insert_with(|| LogLine {
                    unix_ms: 0,
                    level: "info",
                    message: String::new(),
                });
                held.unix_ms = unix_ms();
                held.message.clear();
                held.message.push_str(message);
                return;
            }
            _ => {}
        }
        self.held_progress = None;
        match &mut self.last_progress {
            Some((at, last)) => {
                *at = now;
                last.clear();
                last.push_str(message);
            }
            None => self.last_progress = Some((now, message.to_string())),
        }
        self.push("info", message.to_string());
    }

    /// Takes up to `max` pending lines; with `last`, the held-back progress line too.
    pub fn take(&mut self, max: usize, last: bool) -> Vec<LogLine> {
        if last && let Some(l) = self.held_progress.take() {
            if self.pending.len() >= MAX_PENDING_LOG_LINES {
                self.pending.pop_front();
                self.dropped += 1;
            }
            self.pending.push_back(l);
        }
        let n = self.pending.len().min(max);
        self.pending.drain(..n).collect()
    }

    /// Puts lines that could not be sent back in front (as many as fit).
    pub fn give_back(&mut self, lines: Vec<LogLine>) {
        for l in lines.into_iter().rev() {
            if self.pending.len() >= MAX_PENDING_LOG_LINES {
                self.dropped += 1;
                continue;
            }
            self.pending.push_front(l);
        }
    }

    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// Progress reporting and cancellation, shared between a running job and the heartbeat loop.
#[derive(Clone, Default)]
pub struct JobCtx {
    progress: Arc<Mutex<Progress>>,
    cancel: Arc<AtomicBool>,
    log: Arc<Mutex<JobLog>>,
    /// Uploads an output artifact while the job runs (set by the runtime; none in tests).
    emitter: Arc<Mutex<Option<Emitter>>>,
    /// The artifacts uploaded through [`JobCtx::emit`] so far.
    emitted: Arc<Mutex<Vec<cacti_proto::v1::ArtifactRef>>>,
}

/// Stores one output artifact now and returns its reference.
pub type Emitter =
    Arc<dyn Fn(&str, Vec<u8>) -> Result<cacti_proto::v1::ArtifactRef, String> + Send + Sync>;

impl JobCtx {
    /// Progress without metrics: the metrics waiting for the next heartbeat stay.
    pub fn set_progress(&self, fraction: f64, message: &str) {
        self.lock_log().progress(message);
        let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
        p.fraction = fraction.clamp(0.0, 1.0);
        p.message.clear();
        p.message.push_str(message);
    }

    /// One more metric point for the next heartbeat (non-finite values and points past the bound are dropped).
    pub fn add_metric(&self, name: &str, step: i64, value: f64) {
        let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
        if value.is_finite() && p.metrics.len() < MAX_PENDING_METRICS {
            p.metrics.push((name.to_string(), step, value));
        }
    }

    pub fn report(&self, fraction: f64, message: &str, metrics: &[(&str, i64, f64)]) {
        self.lock_log().progress(message);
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
    pub fn lock_log(&self) -> std::sync::MutexGuard<'_, JobLog> {
        self.log.lock().unwrap_or_else(|e| e.into_inner())
    }
    /// The job's log, for the tracing layer that adds the job thread's warnings to it.
    pub fn log_handle(&self) -> Arc<Mutex<JobLog>> {
        self.log.clone()
    }
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
    /// Lets the job store output artifacts as it makes them ([`JobCtx::emit`]).
    pub fn set_emitter(&self, e: Emitter) {
        *self.emitter.lock().unwrap_or_else(|e| e.into_inner()) = Some(e);
    }
    /// Hands an output artifact over as soon as it is made, so a job with many large outputs does not hold them all
    /// until it ends: stored at once where the runtime allows it, else kept in `keep` (the job's output) as before.
    pub fn emit(
        &self,
        name: &str,
        bytes: Vec<u8>,
        keep: &mut Vec<(String, Vec<u8>)>,
    ) -> Result<(), JobError> {
        let e = self
            .emitter
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        match e {
            Some(emit) => {
                let r = emit(name, bytes)
                    .map_err(|m| JobError::Retryable(format!("storing output {name}: {m}")))?;
                self.emitted
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(r);
            }
            None => keep.push((name.to_string(), bytes)),
        }
        Ok(())
    }
    /// The references of the artifacts [`JobCtx::emit`] stored.
    pub fn take_emitted(&self) -> Vec<cacti_proto::v1::ArtifactRef> {
        std::mem::take(&mut *self.emitted.lock().unwrap_or_else(|e| e.into_inner()))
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

/// Every kind this worker can run: the vocabulary's.
pub fn kinds() -> Vec<&'static str> {
    JobKind::ALL.iter().map(|k| k.name()).collect()
}

/// Whether a kind finishes at once and may run on the async runtime instead of its own thread.
pub fn is_inline(kind: &str) -> bool {
    JobKind::parse(kind) == Some(JobKind::Bench(BenchWork::Noop))
}

/// Runs a job: its parameters read as its kind's type, then that kind's function of them and the inputs.
pub fn run(kind: &str, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let job = Job::decode(kind, input.params).map_err(|e| match e {
        ParamsError::UnknownKind(other) => JobError::Fatal(format!(
            "this worker cannot run jobs of kind `{other}` (it knows {})",
            kinds().join(", ")
        )),
        bad => JobError::Fatal(bad.to_string()),
    })?;
    match &job {
        Job::Bench(work, p) => bench::run(*work, p, input, ctx),
        Job::TrainExpert(p) => expert::run(p, input, ctx),
        Job::Render(p) => render::run(p, input, ctx),
        Job::TrainEncoder(p) => encoder::run(p, input, ctx),
        Job::Embed(p) => embed::run(p, input, ctx),
        Job::TrainBc(p) if p.input == cacti_core::params::Input::FineTuned => {
            fine_tune::run(p, input, ctx)
        }
        Job::TrainBc(p) => train_bc::run(p, input, ctx),
        Job::Eval(p) => eval::run(p, input, ctx),
        Job::Probe(p) => probe::run(p, input, ctx),
        Job::Exec(p) => exec::run(p, input, ctx),
        Job::ImportDemos(p) => import::run(p, input, ctx),
        Job::EmbedDemos(p) => embed_demos::run(p, input, ctx),
        Job::EvalOffline(p) => eval_offline::run(p, input, ctx),
    }
}
