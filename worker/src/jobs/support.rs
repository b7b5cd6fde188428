//! What the stage 3-5 job kinds share: their thread pool and its core-seconds, the encoder a job names
//! (random, trained in the campaign, or pretrained at a URL), reading input files, and error mapping.

use super::JobInput;
use crate::artifacts::InputFile;
use crate::error::JobError;
use cacti_models::ModelError;
use cacti_models::encoder::{Arch, Encoder};
use serde::{Deserialize, Serialize};

/// A job's own thread pool; `core_seconds` is the CPU time of its threads and of the calling one.
pub struct JobPool {
    pool: rayon::ThreadPool,
    caller_start: f64,
}

impl JobPool {
    pub fn new(input: &JobInput, name: &'static str) -> Result<JobPool, JobError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(input.threads.max(1))
            .thread_name(move |i| format!("{name}-{i}"))
            .build()
            .map_err(|e| {
                JobError::Retryable(format!("cannot start {} threads: {e}", input.threads))
            })?;
        Ok(JobPool {
            pool,
            caller_start: cacti_models::expert::thread_cpu_seconds(),
        })
    }
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }
    pub fn core_seconds(&self) -> f64 {
        let threads: f64 = self
            .pool
            .broadcast(|_| cacti_models::expert::thread_cpu_seconds())
            .iter()
            .sum();
        threads + cacti_models::expert::thread_cpu_seconds() - self.caller_start
    }
}

/// Where an encoder's weights come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "lowercase")]
pub enum WeightsParams {
    /// Frozen seeded random weights.
    Random { seed: u64 },
    /// Trained in the campaign: the job's `encoder` input artifact.
    Trained,
    /// A safetensors checkpoint at an object-store URL (checked against `sha256` when given).
    Pretrained {
        uri: String,
        #[serde(default)]
        sha256: Option<String>,
    },
}

/// The encoder a job uses, as the planner writes it into the job's parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderParams {
    /// The campaign's name for this encoder (its variant).
    pub name: String,
    pub arch: Arch,
    pub weights: WeightsParams,
}

impl EncoderParams {
    /// Builds the frozen encoder from its weights.
    pub fn load(&self, inputs: &[InputFile]) -> Result<Encoder, JobError> {
        match &self.weights {
            WeightsParams::Random { seed } => Ok(Encoder::random(self.arch, *seed)),
            WeightsParams::Trained => {
                let f = input(inputs, "encoder")?;
                let bytes = read(f)?;
                Encoder::from_safetensors(self.arch, &bytes)
                    .map_err(|e| JobError::Fatal(format!("encoder `{}`: {e}", self.name)))
            }
            WeightsParams::Pretrained { uri, sha256 } => {
                let bytes = fetch_url(uri)?;
                if let Some(want) = sha256 {
                    let got = crate::artifacts::sha256_hex(&bytes);
                    if &got != want {
                        return Err(JobError::Fatal(format!(
                            "pretrained weights {uri}: sha256 {got}, the campaign expects {want}"
                        )));
                    }
                }
                Encoder::from_safetensors(self.arch, &bytes).map_err(|e| {
                    JobError::Fatal(format!("pretrained weights {uri} for `{}`: {e}", self.name))
                })
            }
        }
    }
}

/// Reads an object-store URL (`file://`, `s3://`, ...) from a job thread.
pub fn fetch_url(uri: &str) -> Result<Vec<u8>, JobError> {
    use object_store::ObjectStoreExt;
    let url = url::Url::parse(uri).map_err(|e| JobError::Fatal(format!("url `{uri}`: {e}")))?;
    let (store, key) = object_store::parse_url_opts(&url, std::env::vars())
        .map_err(|e| JobError::Fatal(format!("url `{uri}`: {e}")))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| JobError::Retryable(format!("runtime for {uri}: {e}")))?;
    rt.block_on(async move {
        let got = store.get(&key).await.map_err(|e| match e {
            object_store::Error::NotFound { .. } => {
                JobError::Fatal(format!("{uri}: no such object"))
            }
            other => JobError::Retryable(format!("{uri}: {other}")),
        })?;
        got.bytes()
            .await
            .map(|b| b.to_vec())
            .map_err(|e| JobError::Retryable(format!("{uri}: {e}")))
    })
}

/// The one input of a name.
pub fn input<'a>(inputs: &'a [InputFile], name: &str) -> Result<&'a InputFile, JobError> {
    inputs.iter().find(|f| f.name == name).ok_or_else(|| {
        let have: Vec<&str> = inputs.iter().map(|f| f.name.as_str()).collect();
        JobError::Fatal(format!(
            "missing input artifact `{name}` (inputs: {have:?})"
        ))
    })
}

/// Every input of a name, in a fixed order (by content hash), so a job reads them the same way every time.
pub fn inputs_named<'a>(inputs: &'a [InputFile], name: &str) -> Vec<&'a InputFile> {
    let mut v: Vec<&InputFile> = inputs.iter().filter(|f| f.name == name).collect();
    v.sort_by(|a, b| a.sha256.cmp(&b.sha256));
    v
}

pub fn read(f: &InputFile) -> Result<Vec<u8>, JobError> {
    std::fs::read(&f.path).map_err(|e| {
        JobError::Retryable(format!("input `{}` at {}: {e}", f.name, f.path.display()))
    })
}

/// Model errors as job outcomes: cancellation stays cancellation; bad data and configs will not get better.
pub fn model_err(what: &str) -> impl Fn(ModelError) -> JobError + '_ {
    move |e| match e {
        ModelError::Cancelled(_) => JobError::Cancelled,
        // a simulator fault or a diverged run may go another way on another attempt
        ModelError::Sim(_) | ModelError::NoSamples | ModelError::NonFinite(_) => {
            JobError::Retryable(format!("{what}: {e}"))
        }
        // bad configs, checkpoints, inputs and data fail the same way on every attempt
        other => JobError::Fatal(format!("{what}: {other}")),
    }
}

pub fn format_err(what: &str) -> impl Fn(cacti_proto::formats::FormatError) -> JobError + '_ {
    move |e| JobError::Fatal(format!("{what}: {e}"))
}

pub fn parse_params<T: serde::de::DeserializeOwned>(
    input: &JobInput,
    kind: &str,
) -> Result<T, JobError> {
    serde_json::from_value(input.params.clone())
        .map_err(|e| JobError::Fatal(format!("bad {kind} parameters: {e}")))
}
