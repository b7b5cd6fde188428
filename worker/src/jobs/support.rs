//! What the stage 3-5 job kinds share: their thread pool and its core-seconds, the encoder a job names
//! (random, trained in the campaign, or pretrained at a URL), reading input files, and error mapping.

use super::{JobInput, SlotUse};
use crate::artifacts::InputFile;
use crate::error::JobError;
use cacti_core::params::{EncoderParams, WeightsParams};
use cacti_models::ModelError;
use cacti_models::cores::Cores;
use cacti_models::encoder::Encoder;

/// A job's own thread pool; `core_seconds` is the CPU time of its threads and of the calling one. A training
/// that runs its steps through it as [`Cores`] (`lend`) gets, step by step, the cores of the worker's idle slots
/// as well: a wider pool, built the first time it is needed, while the other slots are idle, and its own one
/// again the moment another job starts (within one step).
pub struct JobPool<'a> {
    pool: rayon::ThreadPool,
    /// `wider[k - 2]`: the pool of k slots' worth of threads (k = 2..=slots).
    wider: Vec<std::sync::OnceLock<Option<rayon::ThreadPool>>>,
    slots: Option<&'a SlotUse>,
    name: &'static str,
    caller_start: f64,
}

fn build_pool(
    threads: usize,
    name: &'static str,
) -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .thread_name(move |i| format!("{name}-{i}"))
        .build()
}

impl<'a> JobPool<'a> {
    pub fn new(input: &JobInput<'a>, name: &'static str) -> Result<JobPool<'a>, JobError> {
        let pool = build_pool(input.threads, name).map_err(|e| {
            JobError::Retryable(format!("cannot start {} threads: {e}", input.threads))
        })?;
        Ok(JobPool {
            pool,
            wider: Vec::new(),
            slots: None,
            name,
            caller_start: cacti_models::expert::thread_cpu_seconds(),
        })
    }
    /// This pool, lending its job the cores of idle slots when it runs a training's steps (`Cores`).
    pub fn lend(mut self, input: &JobInput<'a>) -> JobPool<'a> {
        if let Some(s) = input.slots {
            self.wider = (2..=s.slots()).map(|_| Default::default()).collect();
            self.slots = Some(s);
        }
        self
    }
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }
    /// The pool a step runs on now: the widest the idle slots allow (one that cannot be started is skipped).
    fn now(&self) -> &rayon::ThreadPool {
        let Some(s) = self.slots else {
            return &self.pool;
        };
        let shares = s.shares_now().min(self.wider.len() + 1);
        if shares < 2 {
            return &self.pool;
        }
        let built = self.wider[shares - 2].get_or_init(|| {
            let threads = s.threads_for(shares);
            match build_pool(threads, self.name) {
                Ok(p) => {
                    tracing::debug!(threads, pool = self.name, "borrowing idle slots' cores");
                    Some(p)
                }
                Err(e) => {
                    tracing::warn!(threads, error = %e, "cannot start a wider pool; keeping the slot's");
                    None
                }
            }
        });
        built.as_ref().unwrap_or(&self.pool)
    }
    pub fn core_seconds(&self) -> f64 {
        let of = |p: &rayon::ThreadPool| -> f64 {
            p.broadcast(|_| cacti_models::expert::thread_cpu_seconds())
                .iter()
                .sum()
        };
        let wider: f64 = self
            .wider
            .iter()
            .filter_map(|w| w.get().and_then(|p| p.as_ref()))
            .map(of)
            .sum();
        of(&self.pool) + wider + cacti_models::expert::thread_cpu_seconds() - self.caller_start
    }
}

impl Cores for JobPool<'_> {
    fn run(&self, step: &mut (dyn FnMut() + Send)) {
        self.now().install(step)
    }
}

/// Builds the frozen encoder a job names from its weights.
pub fn load_encoder(enc: &EncoderParams, inputs: &[InputFile]) -> Result<Encoder, JobError> {
    load_weights(enc, inputs)?
        .with_readout(enc.layer(), enc.pool())
        .map_err(|e| JobError::Fatal(format!("encoder `{}`: {e}", enc.name)))
}

/// The bytes of a `weights:<name>` checkpoint from the worker's weights directory.
fn named_weights_bytes(uri: &str, file: &str) -> Result<Vec<u8>, JobError> {
    use cacti_core::params::WEIGHTS_DIR_ENV;
    let dir = match std::env::var_os(WEIGHTS_DIR_ENV) {
        Some(d) => std::path::PathBuf::from(d),
        None => std::env::var_os("HOME")
            .map(|h| std::path::PathBuf::from(h).join(".cache/cacti/weights"))
            .ok_or_else(|| {
                JobError::Fatal(format!("{uri}: neither {WEIGHTS_DIR_ENV} nor HOME is set"))
            })?,
    };
    let path = dir.join(file);
    std::fs::read(&path).map_err(|e| {
        JobError::Fatal(format!(
            "{uri}: {}: {e}; fetch it on this worker with `bash deploy/tools/fetch-weights.sh {} {}` \
             ({WEIGHTS_DIR_ENV} names the directory)",
            path.display(),
            uri.trim_start_matches(cacti_core::params::NAMED_WEIGHTS_SCHEME),
            dir.display()
        ))
    })
}

/// The encoder's weights, read out its architecture's own way.
fn load_weights(enc: &EncoderParams, inputs: &[InputFile]) -> Result<Encoder, JobError> {
    {
        match &enc.weights {
            WeightsParams::Random { seed } => Ok(Encoder::random(enc.arch, *seed)),
            WeightsParams::Trained => {
                let f = input(inputs, "encoder")?;
                let bytes = read(f)?;
                Encoder::from_safetensors(enc.arch, &bytes)
                    .map_err(|e| JobError::Fatal(format!("encoder `{}`: {e}", enc.name)))
            }
            WeightsParams::Pretrained { uri, sha256 } => {
                let bytes = match cacti_core::params::named_weights(uri) {
                    Some(Ok((file, _))) => named_weights_bytes(uri, file)?,
                    Some(Err(e)) => return Err(JobError::Fatal(e)),
                    None => fetch_url(uri)?,
                };
                if let Some(want) = sha256 {
                    let got = crate::artifacts::sha256_hex(&bytes);
                    if &got != want {
                        return Err(JobError::Fatal(format!(
                            "pretrained weights {uri}: sha256 {got}, the campaign expects {want}"
                        )));
                    }
                }
                Encoder::from_safetensors(enc.arch, &bytes).map_err(|e| {
                    JobError::Fatal(format!("pretrained weights {uri} for `{}`: {e}", enc.name))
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

pub fn format_err(what: &str) -> impl Fn(cacti_core::formats::FormatError) -> JobError + '_ {
    move |e| JobError::Fatal(format!("{what}: {e}"))
}

#[cfg(test)]
mod lend_tests {
    use super::*;

    fn input<'a>(slots: Option<&'a SlotUse>, params: &'a serde_json::Value) -> JobInput<'a> {
        JobInput {
            job_id: "j",
            attempt: 1,
            params,
            inputs: &[],
            files: &[],
            scratch: std::path::Path::new("/nonexistent"),
            threads: 1,
            slots,
        }
    }

    /// The threads a step sees: every core while the other slots are idle, its slot's share once they run jobs,
    /// and its slot's share always for a pool that does not lend.
    #[test]
    fn a_step_borrows_the_idle_slots_cores_and_gives_them_back() {
        let use_ = SlotUse::new(2, 4);
        let params = serde_json::Value::Null;
        let threads = |p: &JobPool| {
            let mut seen = 0;
            p.run(&mut || seen = rayon::current_num_threads());
            seen
        };
        let lent = JobPool::new(&input(Some(&use_), &params), "t")
            .unwrap()
            .lend(&input(Some(&use_), &params));
        let _mine = use_.hold();
        assert_eq!(threads(&lent), 4, "alone: all four cores");
        {
            let _other = use_.hold();
            assert_eq!(threads(&lent), 1, "both slots busy: its own share");
        }
        assert_eq!(threads(&lent), 4, "the other job ended");
        let kept = JobPool::new(&input(Some(&use_), &params), "t").unwrap();
        assert_eq!(
            threads(&kept),
            1,
            "a pool that does not lend keeps to its share"
        );
        assert!(lent.core_seconds() >= 0.0);
    }

    #[test]
    fn shares_count_the_idle_slots() {
        let s = SlotUse::new(4, 16);
        assert_eq!(s.per_slot(), 4);
        assert_eq!(
            s.shares_now(),
            4,
            "nothing running counts as the asking job alone"
        );
        let _a = s.hold();
        let _b = s.hold();
        assert_eq!(s.shares_now(), 3);
        assert_eq!(s.threads_for(3), 12);
        assert_eq!(s.threads_for(4), 16);
        assert_eq!(SlotUse::new(3, 2).threads_for(3), 2);
        assert_eq!(
            SlotUse::new(3, 2).threads_for(2),
            2,
            "at least a thread per share"
        );
    }
}
