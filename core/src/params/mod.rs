//! Job kinds and their parameters: one struct per kind, the enums inside them, and [`Job`], the kind with its
//! parameters. The planner writes a job's parameters as [`Job::params_json`] (keys sorted, as `serde_json::Value`
//! writes them) and hashes that into the job's id, so a field's name, its spelling and whether it is written when
//! at its default are all part of existing ids: a field added later must be skipped at its default. The worker
//! reads them back with [`Job::decode`].

mod bc;
mod bench;
mod embed;
mod encoder;
mod eval;
mod exec;
mod expert;
mod import;
mod probe;
mod recorded;
mod render;

pub use bc::{Episodes, Estimate, Filter, FineTuneParams, Input, TrainBcParams};
pub use bench::{BenchParams, BenchWork};
pub use embed::{Dtype, EmbedParams};
pub use encoder::{
    Arch, EXEC_WEIGHTS_SCHEME, EncoderParams, NAMED_WEIGHTS, NAMED_WEIGHTS_SCHEME, Pool, Source,
    TrainEncoderParams, WEIGHTS_DIR_ENV, WeightsParams, exec_weights, named_weights, weights_dir,
};
pub use eval::{EvalParams, Pair, Split};
pub use exec::{EXIT_PERMANENT, ExecCommand, ExecParams, FileRef};
pub use expert::TrainExpertParams;
pub use import::{DemoKeys, ImportDemosParams};
pub use probe::ProbeParams;
pub use recorded::{DEMO_PREFIX, EmbedDemosParams, EvalOfflineParams, HELD_OUT_PREFIX};
pub use render::{ExpertView, LookChange, RenderParams};

use serde::Serialize;
use serde::de::DeserializeOwned;
use std::fmt;

/// What a job does: its kind's name is what the wire, the store and the CLI carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum JobKind {
    /// Stage 1: an NPG expert for one (task, layout, seed).
    TrainExpert,
    /// Stage 2: one shard of an expert's episodes replayed in randomized scenes and rendered.
    Render,
    /// Stage 3: an encoder trained on the campaign's shards or on the bundled photographs.
    TrainEncoder,
    /// Stage 3: one shard's frames through one frozen encoder.
    Embed,
    /// Stage 4: one behaviour-cloning policy over a variant's shards.
    TrainBc,
    /// Stage 5: rollouts of one policy on a slice of (task, layout) pairs.
    Eval,
    /// After stage 3: a linear probe of the object DoFs from one encoder's embeddings.
    Probe,
    /// A researcher's own command (`[[exec]]` stages): run only by workers started with `--allow-exec`.
    Exec,
    /// Stage 1 from recorded data: a LeRobot dataset's episodes, checked, as stage-1 artifacts.
    ImportDemos,
    /// Stage 3 on recorded data: one job's demo files through one frozen encoder.
    EmbedDemos,
    /// Stage 5 on recorded data: a policy's action error on the held-out recorded episodes.
    EvalOffline,
    /// A synthetic job for exercising and measuring the scheduler.
    Bench(BenchWork),
}

impl JobKind {
    /// Every kind a worker runs.
    pub const ALL: [JobKind; 14] = [
        JobKind::TrainExpert,
        JobKind::Render,
        JobKind::TrainEncoder,
        JobKind::Embed,
        JobKind::TrainBc,
        JobKind::Eval,
        JobKind::Probe,
        JobKind::Exec,
        JobKind::ImportDemos,
        JobKind::EmbedDemos,
        JobKind::EvalOffline,
        JobKind::Bench(BenchWork::Noop),
        JobKind::Bench(BenchWork::Sleep),
        JobKind::Bench(BenchWork::Busy),
    ];

    pub fn name(self) -> &'static str {
        match self {
            JobKind::TrainExpert => "train_expert",
            JobKind::Render => "render",
            JobKind::TrainEncoder => "train_encoder",
            JobKind::Embed => "embed",
            JobKind::TrainBc => "train_bc",
            JobKind::Eval => "eval",
            JobKind::Probe => "probe",
            JobKind::Exec => "exec",
            JobKind::ImportDemos => "import_demos",
            JobKind::EmbedDemos => "embed_demos",
            JobKind::EvalOffline => "eval_offline",
            JobKind::Bench(BenchWork::Noop) => "bench.noop",
            JobKind::Bench(BenchWork::Sleep) => "bench.sleep",
            JobKind::Bench(BenchWork::Busy) => "bench.busy",
        }
    }

    pub fn parse(name: &str) -> Option<JobKind> {
        JobKind::ALL.into_iter().find(|k| k.name() == name)
    }
}

impl fmt::Display for JobKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Parameters that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    #[error("unknown job kind `{0}`")]
    UnknownKind(String),
    #[error("bad {kind} parameters: {source}")]
    Bad {
        kind: JobKind,
        source: serde_json::Error,
    },
}

/// A job of some kind with its parameters.
#[derive(Clone, Debug, PartialEq)]
pub enum Job {
    TrainExpert(TrainExpertParams),
    Render(RenderParams),
    TrainEncoder(TrainEncoderParams),
    Embed(EmbedParams),
    TrainBc(TrainBcParams),
    Eval(EvalParams),
    Probe(ProbeParams),
    Exec(ExecParams),
    ImportDemos(ImportDemosParams),
    EmbedDemos(EmbedDemosParams),
    EvalOffline(EvalOfflineParams),
    Bench(BenchWork, BenchParams),
}

impl Job {
    pub fn kind(&self) -> JobKind {
        match self {
            Job::TrainExpert(_) => JobKind::TrainExpert,
            Job::Render(_) => JobKind::Render,
            Job::TrainEncoder(_) => JobKind::TrainEncoder,
            Job::Embed(_) => JobKind::Embed,
            Job::TrainBc(_) => JobKind::TrainBc,
            Job::Eval(_) => JobKind::Eval,
            Job::Probe(_) => JobKind::Probe,
            Job::Exec(_) => JobKind::Exec,
            Job::ImportDemos(_) => JobKind::ImportDemos,
            Job::EmbedDemos(_) => JobKind::EmbedDemos,
            Job::EvalOffline(_) => JobKind::EvalOffline,
            Job::Bench(w, _) => JobKind::Bench(*w),
        }
    }

    /// The parameters as the planner stores them and hashes them into the job's id: the JSON object with its
    /// keys sorted.
    pub fn params_json(&self) -> String {
        match self {
            Job::TrainExpert(p) => canonical(p),
            Job::Render(p) => canonical(p),
            Job::TrainEncoder(p) => canonical(p),
            Job::Embed(p) => canonical(p),
            Job::TrainBc(p) => canonical(p),
            Job::Eval(p) => canonical(p),
            Job::Probe(p) => canonical(p),
            Job::Exec(p) => canonical(p),
            Job::ImportDemos(p) => canonical(p),
            Job::EmbedDemos(p) => canonical(p),
            Job::EvalOffline(p) => canonical(p),
            Job::Bench(_, p) => canonical(p),
        }
    }

    /// A job as a worker is handed it: its kind's name and its parameters.
    pub fn decode(kind: &str, params: &serde_json::Value) -> Result<Job, ParamsError> {
        let kind = JobKind::parse(kind).ok_or_else(|| ParamsError::UnknownKind(kind.into()))?;
        fn read<P: DeserializeOwned>(
            kind: JobKind,
            v: &serde_json::Value,
        ) -> Result<P, ParamsError> {
            P::deserialize(v).map_err(|source| ParamsError::Bad { kind, source })
        }
        Ok(match kind {
            JobKind::TrainExpert => Job::TrainExpert(read(kind, params)?),
            JobKind::Render => Job::Render(read(kind, params)?),
            JobKind::TrainEncoder => Job::TrainEncoder(read(kind, params)?),
            JobKind::Embed => Job::Embed(read(kind, params)?),
            JobKind::TrainBc => Job::TrainBc(read(kind, params)?),
            JobKind::Eval => Job::Eval(read(kind, params)?),
            JobKind::Probe => Job::Probe(read(kind, params)?),
            JobKind::Exec => Job::Exec(read(kind, params)?),
            JobKind::ImportDemos => Job::ImportDemos(read(kind, params)?),
            JobKind::EmbedDemos => Job::EmbedDemos(read(kind, params)?),
            JobKind::EvalOffline => Job::EvalOffline(read(kind, params)?),
            JobKind::Bench(w) => Job::Bench(w, read(kind, params)?),
        })
    }
}

/// A kind's parameter struct, found inside a [`Job`]: the planner's typed reads of the jobs it planned earlier.
pub trait JobParams: Serialize + DeserializeOwned {
    /// These parameters, if the job is of this kind.
    fn of(job: &Job) -> Option<&Self>;
}

macro_rules! job_params {
    ($($ty:ty => $variant:ident),* $(,)?) => {$(
        impl JobParams for $ty {
            fn of(job: &Job) -> Option<&Self> {
                match job {
                    Job::$variant(p) => Some(p),
                    _ => None,
                }
            }
        }
    )*};
}

job_params!(
    TrainExpertParams => TrainExpert,
    RenderParams => Render,
    TrainEncoderParams => TrainEncoder,
    EmbedParams => Embed,
    TrainBcParams => TrainBc,
    EvalParams => Eval,
    ProbeParams => Probe,
    ExecParams => Exec,
    ImportDemosParams => ImportDemos,
    EmbedDemosParams => EmbedDemos,
    EvalOfflineParams => EvalOffline,
);

impl JobParams for BenchParams {
    fn of(job: &Job) -> Option<&Self> {
        match job {
            Job::Bench(_, p) => Some(p),
            _ => None,
        }
    }
}

/// JSON with the keys of every object sorted (`serde_json::Value`'s maps are ordered by key).
fn canonical<P: Serialize>(p: &P) -> String {
    // the params are plain data (strings, numbers, maps with string keys): serializing them cannot fail
    serde_json::to_value(p)
        .expect("job parameters serialize")
        .to_string()
}

/// `skip_serializing_if` helpers: a field added to a kind after jobs were planned is written only when it is not
/// at its default, so the ids of jobs planned before it stay as they were.
pub(crate) fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

/// `skip_serializing_if` for a field added later whose old behaviour is `true`.
pub(crate) fn is_true(v: &bool) -> bool {
    *v
}

pub(crate) fn yes() -> bool {
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_parses_back_from_its_name() {
        for k in JobKind::ALL {
            assert_eq!(JobKind::parse(k.name()), Some(k));
        }
        assert_eq!(JobKind::parse("train-bc"), None);
    }

    #[test]
    fn bad_parameters_name_the_kind_and_the_field() {
        let err = Job::decode("embed", &serde_json::json!({"dtype": "f16"})).unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("bad embed parameters: "), "{msg}");
        assert!(msg.contains("encoder"), "{msg}");
        let err = Job::decode("paint", &serde_json::json!({})).unwrap_err();
        assert_eq!(err.to_string(), "unknown job kind `paint`");
    }

    #[test]
    fn params_json_sorts_keys_whatever_the_field_order() {
        let p = BenchParams {
            seed: 1,
            stage: "a".into(),
            index: 2,
            duration_ms: 3,
            fail_prob: 0.5,
            artifact_bytes: 0,
        };
        let j = Job::Bench(BenchWork::Noop, p.clone()).params_json();
        assert_eq!(
            j,
            r#"{"artifact_bytes":0,"duration_ms":3,"fail_prob":0.5,"index":2,"seed":1,"stage":"a"}"#
        );
        let back = Job::decode("bench.noop", &serde_json::from_str(&j).unwrap()).unwrap();
        assert_eq!(back, Job::Bench(BenchWork::Noop, p));
    }
}
