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
    let dir = cacti_core::params::weights_dir().ok_or_else(|| {
        JobError::Fatal(format!("{uri}: neither {WEIGHTS_DIR_ENV} nor HOME is set"))
    })?;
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

/// The bytes of an `exec:<stage>/<file>` checkpoint: the input artifact named `<file>`, an output of the one job
/// of that `[[exec]]` stage (a dependency of every job that applies the encoder). None, or two of that name from
/// different jobs, is an error listing the inputs.
fn exec_weights_bytes(
    uri: &str,
    stage: &str,
    file: &str,
    inputs: &[InputFile],
) -> Result<Vec<u8>, JobError> {
    let listed = || {
        let v: Vec<String> = inputs
            .iter()
            .map(|f| match f.producer.as_str() {
                "" => f.name.clone(),
                p => format!("{} (job {p})", f.name),
            })
            .collect();
        v.join(", ")
    };
    let found: Vec<&InputFile> = inputs.iter().filter(|f| f.name == file).collect();
    match found[..] {
        [f] => read(f),
        [] => Err(JobError::Fatal(format!(
            "{uri}: the job's inputs have no `{file}`: [[exec]] stage `{stage}`'s job must write it under \
             $CACTI_OUTPUTS (its inputs: {})",
            listed()
        ))),
        [f, ..] if found.iter().all(|g| g.sha256 == f.sha256) => read(f),
        _ => Err(JobError::Fatal(format!(
            "{uri}: {} inputs are named `{file}` with different contents (its inputs: {}); the checkpoint's name \
             must be unique among the job's inputs",
            found.len(),
            listed()
        ))),
    }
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
                let bytes = match (
                    cacti_core::params::exec_weights(uri),
                    cacti_core::params::named_weights(uri),
                ) {
                    (Some(Ok((stage, file))), _) => exec_weights_bytes(uri, stage, file, inputs)?,
                    (Some(Err(e)), _) | (_, Some(Err(e))) => return Err(JobError::Fatal(e)),
                    (_, Some(Ok((file, _)))) => named_weights_bytes(uri, file)?,
                    (None, None) => fetch_url(uri)?,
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

#[cfg(test)]
mod exec_weights_tests {
    use super::*;
    use cacti_core::params::Arch;

    fn file(dir: &std::path::Path, name: &str, bytes: &[u8], producer: &str) -> InputFile {
        let path = dir.join(format!("{producer}-{}", name.replace('/', "_")));
        std::fs::write(&path, bytes).unwrap();
        InputFile {
            name: name.into(),
            sha256: crate::artifacts::sha256_hex(bytes),
            path,
            producer: producer.into(),
        }
    }

    fn exec_encoder(uri: &str, sha256: Option<String>) -> EncoderParams {
        EncoderParams::new(
            "mine".into(),
            Arch::Small,
            WeightsParams::Pretrained {
                uri: uri.into(),
                sha256,
            },
        )
    }

    /// `exec:<stage>/<file>` reads the input artifact `<file>` (the exec job's output) beside the job's other
    /// inputs, checks its hash when the campaign pins one, and loads it by the architecture's tensor names.
    #[test]
    fn an_exec_checkpoint_is_the_input_of_its_name_checked_by_hash_and_tensor_names() {
        let dir = tempfile::tempdir().unwrap();
        let want = Encoder::random(Arch::Small, 7);
        let bytes = want.to_safetensors().unwrap();
        let inputs = vec![
            file(dir.path(), "shard", b"not read here", "render-job"),
            file(dir.path(), "out/encoder.safetensors", &bytes, "exec-job"),
            file(dir.path(), "log.txt", b"training log", "exec-job"),
        ];
        let uri = "exec:moco/out/encoder.safetensors";
        let got = load_encoder(&exec_encoder(uri, None), &inputs).unwrap();
        assert_eq!(got.weights_hash(), want.weights_hash());
        let pinned = crate::artifacts::sha256_hex(&bytes);
        assert!(load_encoder(&exec_encoder(uri, Some(pinned)), &inputs).is_ok());
        let Err(JobError::Fatal(m)) =
            load_encoder(&exec_encoder(uri, Some("0".repeat(64))), &inputs)
        else {
            panic!("a mismatching sha256 is refused")
        };
        assert!(m.contains("the campaign expects"), "{m}");

        // no such output: the inputs are listed, with their producers
        let Err(JobError::Fatal(m)) =
            load_encoder(&exec_encoder("exec:moco/encoder.pt", None), &inputs)
        else {
            panic!("a missing checkpoint is refused")
        };
        assert!(
            m.contains("no `encoder.pt`")
                && m.contains("stage `moco`")
                && m.contains("out/encoder.safetensors (job exec-job)")
                && m.contains("shard (job render-job)"),
            "{m}"
        );

        // weights of another architecture: refused naming the tensor that does not fit
        let other = Encoder::random(Arch::Keypoints, 1)
            .to_safetensors()
            .unwrap();
        let wrong = vec![file(dir.path(), "encoder.safetensors", &other, "exec-job")];
        let Err(JobError::Fatal(m)) =
            load_encoder(&exec_encoder("exec:moco/encoder.safetensors", None), &wrong)
        else {
            panic!("a checkpoint of another layout is refused")
        };
        assert!(
            m.contains("exec:moco/encoder.safetensors") && m.contains("keypoints."),
            "{m}"
        );

        // two different files of that name among the inputs: ambiguous
        let other_small = Encoder::random(Arch::Small, 8).to_safetensors().unwrap();
        let two = vec![
            file(dir.path(), "encoder.safetensors", &bytes, "a"),
            file(dir.path(), "encoder.safetensors", &other_small, "b"),
        ];
        let Err(JobError::Fatal(m)) =
            load_encoder(&exec_encoder("exec:moco/encoder.safetensors", None), &two)
        else {
            panic!("an ambiguous checkpoint is refused")
        };
        assert!(m.contains("different contents"), "{m}");

        // a malformed exec: URL (the campaign's validation refuses it first)
        let Err(JobError::Fatal(m)) = load_encoder(&exec_encoder("exec:moco", None), &inputs)
        else {
            panic!("a malformed exec: URL is refused")
        };
        assert!(m.contains("exec:<stage>/<file>"), "{m}");
    }

    /// PyTorch's MoCo (`deploy/tools/anchors/torch_moco.py --train`) run as an exec stage's command would run it:
    /// on two zstd-compressed episode shards laid out as `$CACTI_INPUTS` (64 px frames, 2 cameras), its checkpoint
    /// loads through `exec:<stage>/<file>` by the small encoder's tensor names and embeds its `--check` frames as
    /// PyTorch does (eval mode). Needs a Python with torch, torchvision, numpy and zstandard:
    /// `CACTI_TORCH_PYTHON=/path/to/python cargo test --release -p cacti-worker --lib torch_moco -- --ignored`.
    #[test]
    #[ignore = "runs PyTorch (CACTI_TORCH_PYTHON: a Python with torch, torchvision, numpy and zstandard)"]
    fn a_torch_moco_checkpoint_loads_by_the_small_encoders_names_and_embeds_as_pytorch_does() {
        use crate::jobs::render::Shard;
        let python = std::env::var("CACTI_TORCH_PYTHON").unwrap_or_else(|_| "python3".into());
        let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/tools/anchors/torch_moco.py");
        let dir = tempfile::tempdir().unwrap();
        let (steps, cams, side) = (8usize, 2usize, 64usize);
        for k in 0..2u8 {
            // frames with structure (gradients that move with the step and the camera), not noise
            let images: Vec<u8> = (0..steps * cams)
                .flat_map(|f| {
                    (0..side * side * 3).map(move |i| {
                        let (y, x, c) = (i / (side * 3), (i / 3) % side, i % 3);
                        ((x * 3 + y * (c + 1) + f * 11 + k as usize * 40 + c * 60) % 256) as u8
                    })
                })
                .collect();
            let shard = Shard {
                steps,
                cameras: cams,
                width: side as u32,
                height: side as u32,
                act_dim: 1,
                images,
                states: vec![0.0; steps * cacti_sim::OBS_DIM],
                actions: vec![0.0; steps],
                executed: vec![0.0; steps],
                solved: vec![0; steps],
                episode: vec![0; steps],
                context: vec![0.0; cacti_sim::CONTEXT_DIM],
                seeds: vec![1, 2, 3],
                successes: 0,
                images_alt: vec![],
                alt_steps: vec![],
            };
            let meta = std::collections::HashMap::from([(
                "format".to_string(),
                cacti_core::formats::SHARD_FORMAT.to_string(),
            )]);
            let bytes = cacti_core::formats::compress(shard.serialize(meta).unwrap(), 3).unwrap();
            let at = dir.path().join(format!("inputs/render-{k}"));
            std::fs::create_dir_all(&at).unwrap();
            std::fs::write(at.join("shard"), bytes).unwrap();
        }
        let (save, check) = (
            dir.path().join("out/encoder.safetensors"),
            dir.path().join("check"),
        );
        let out = std::process::Command::new(&python)
            .arg(&script)
            .args([
                "--train",
                "3",
                "--batch",
                "16",
                "--threads",
                "2",
                "--device",
                "cpu",
            ])
            .arg("--frames-from")
            .arg(dir.path().join("inputs"))
            .arg("--save")
            .arg(&save)
            .arg("--check")
            .arg(&check)
            .output()
            .expect("runs the PyTorch script");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(stdout.contains("32 frames of 2 episode shards"), "{stdout}");
        let bytes = std::fs::read(&save).unwrap();
        let inputs = vec![file(dir.path(), "encoder.safetensors", &bytes, "exec-job")];
        let enc = load_encoder(
            &exec_encoder("exec:moco/encoder.safetensors", None),
            &inputs,
        )
        .unwrap();
        let check = std::fs::read(&check).unwrap();
        let t = cacti_core::formats::Tensors::parse(&check).unwrap();
        let (shape, frames) = t.u8("frames").unwrap();
        let (_, want) = t.f32("features").unwrap();
        assert_eq!(shape, [8, side, side, 3]);
        let mut got = vec![0f32; 8 * enc.dim()];
        enc.embed(frames, 8, side, side, &mut got).unwrap();
        assert_eq!(got.len(), want.len());
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let scale = want.iter().map(|v| v.abs()).fold(0f32, f32::max);
        println!(
            "torch_moco parity: max |ours - PyTorch| = {worst:.2e} over 8 x 256 features (max |feature| {scale:.3})"
        );
        assert!(scale > 1e-3, "the features are not all zero");
        assert!(worst <= 1e-4 * scale.max(1.0), "max abs difference {worst}");
    }
}
