//! `train_bc` (stage 4, Train): one multi-task, multi-scene BC policy over every shard of a variant. Visual
//! variants read embedding shards (`embeddings` inputs); the state-based reference reads the episode shards
//! (`shard` inputs) for their simulator states. Rows stream from the shards (bounded memory); the loss curves go
//! to the metrics table and the heartbeats; the policy is written as safetensors with metadata naming the
//! variant, the features, the encoder and its weights' hash.

use super::bc_outputs::{bc_progress, curve_outputs};
use super::support::{JobPool, format_err, inputs_named, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::artifacts::InputFile;
use crate::error::JobError;
use cacti_core::formats::{self, Tensors};
use cacti_core::params::{Episodes, Filter, Input, TrainBcParams};
use cacti_models::ModelError;
use cacti_models::bcnet::{Features, RowSource, Rows, train_bc_on};
use cacti_models::contact_filter::{ContactFilter, ContactPrior, FitRow};
use cacti_models::dof_filter::{DofFilter, DofTrack, EmaFilter, FilterFit, FilterGain};
use cacti_models::estimate::{CalibrationFit, DofCalibration, GraspCues, nearness};
use cacti_sim::ContextGeometry;
use std::collections::BTreeMap;

/// Shards on local disk, decoded into feature rows on demand.
struct ShardRows<'a> {
    files: Vec<&'a InputFile>,
    input: Input,
    features: Features,
    episodes: Episodes,
    /// `estimated-state`: the estimate's calibration (fitted on these shards before training).
    calibration: Option<DofCalibration>,
}

fn train_err(e: impl std::fmt::Display) -> ModelError {
    ModelError::Train(e.to_string())
}

/// Reads the shape of the first shard: the features it gives, the action size, the encoder's weights hash.
fn probe(f: &InputFile, input: Input) -> Result<(Features, usize, Option<String>), JobError> {
    let bytes = read(f)?;
    let plain = formats::decompress(&bytes).map_err(format_err("shard"))?;
    let t = Tensors::parse(&plain).map_err(format_err("shard"))?;
    let act = t.shape("actions").map_err(format_err("shard"))?;
    let obs = t.shape("states").map_err(format_err("shard"))?;
    let ctx = t.shape("context").map_err(format_err("shard"))?;
    let (Some(&act_dim), Some(&obs_dim), Some(&context_dim)) = (act.get(1), obs.get(1), ctx.get(1))
    else {
        return Err(JobError::Fatal(format!(
            "shard shapes: actions {act:?}, states {obs:?}, context {ctx:?}"
        )));
    };
    let recorded = t.metadata().contains_key("recorded");
    let feats = match input {
        _ if recorded => {
            let (cameras, dim) = match input {
                Input::Embeddings => match t
                    .shape("embeddings")
                    .map_err(format_err("embedding shard"))?[..]
                {
                    [_, c, d] => (c, d),
                    ref e => {
                        return Err(JobError::Fatal(format!(
                            "tensor `embeddings` has shape {e:?}"
                        )));
                    }
                },
                // the blind control: the shard's task and states, no camera
                Input::Proprio => (0, 0),
                other => {
                    return Err(JobError::Fatal(format!(
                        "input `{}` reads the simulator; recorded demonstrations have cameras, states and actions",
                        serde_json::to_value(other)
                            .ok()
                            .and_then(|v| v.as_str().map(String::from))
                            .unwrap_or_default()
                    )));
                }
            };
            Features::Recorded {
                cameras,
                dim,
                proprio_dim: obs_dim,
                context_dim,
            }
        }
        Input::State => Features::State {
            obs_dim,
            context_dim,
        },
        Input::Proprio => Features::Proprio { context_dim },
        Input::VisibleState => Features::VisibleState { context_dim },
        Input::VisibleGoals => Features::VisibleGoals { context_dim },
        Input::FineTuned => {
            return Err(JobError::Fatal(
                "a fine-tuned variant reads frames (train_bc's fine-tuning path), not feature rows"
                    .into(),
            ));
        }
        Input::Embeddings | Input::EstimatedState => {
            let e = t
                .shape("embeddings")
                .map_err(format_err("embedding shard"))?;
            let [_, cameras, dim] = e[..] else {
                return Err(JobError::Fatal(format!(
                    "tensor `embeddings` has shape {e:?}"
                )));
            };
            if input == Input::EstimatedState {
                Features::EstimatedState {
                    obs_dim,
                    context_dim,
                    cameras,
                    dim,
                }
            } else {
                Features::Visual {
                    cameras,
                    dim,
                    context_dim,
                }
            }
        }
    };
    Ok((
        feats,
        act_dim,
        t.metadata().get("encoder_weights_sha256").cloned(),
    ))
}

impl RowSource for ShardRows<'_> {
    fn shards(&self) -> usize {
        self.files.len()
    }
    fn embedding_columns(&self) -> std::ops::Range<usize> {
        match self.features {
            Features::Visual { cameras, dim, .. } | Features::Recorded { cameras, dim, .. } => {
                0..cameras * dim
            }
            _ => 0..0,
        }
    }
    fn state_columns(&self) -> std::ops::Range<usize> {
        match self.features {
            Features::State { obs_dim, .. } | Features::EstimatedState { obs_dim, .. } => {
                0..obs_dim
            }
            _ => 0..0,
        }
    }
    fn load(&self, s: usize) -> Result<Rows, ModelError> {
        let f = self.files[s];
        let bytes =
            std::fs::read(&f.path).map_err(|e| train_err(format!("{}: {e}", f.path.display())))?;
        let plain = formats::decompress(&bytes).map_err(train_err)?;
        let t = Tensors::parse(&plain).map_err(train_err)?;
        let (_, states) = t.f32("states").map_err(train_err)?;
        let (ashape, actions) = t.f32("actions").map_err(train_err)?;
        let (_, context) = t.f32("context").map_err(train_err)?;
        let (_, episode) = t.u32("episode").map_err(train_err)?;
        let (_, solved) = t.u8("solved").map_err(train_err)?;
        let steps = episode.len();
        if ashape.first() != Some(&steps) || solved.len() != steps {
            return Err(train_err(format!(
                "shard {s}: actions {ashape:?} and {} solved flags for {steps} steps",
                solved.len()
            )));
        }
        let obs_dim = states.len() / steps.max(1);
        let act_dim = actions.len() / steps.max(1);
        let ctx_dim = match self.features {
            Features::State { context_dim, .. }
            | Features::Visual { context_dim, .. }
            | Features::Proprio { context_dim }
            | Features::VisibleState { context_dim }
            | Features::VisibleGoals { context_dim }
            | Features::EstimatedState { context_dim, .. }
            | Features::Recorded { context_dim, .. } => context_dim,
        };
        let emb = match self.input {
            Input::Embeddings | Input::EstimatedState => {
                Some(t.f32("embeddings").map_err(train_err)?.1)
            }
            Input::State | Input::Proprio | Input::VisibleState | Input::VisibleGoals => None,
            Input::FineTuned => {
                return Err(train_err(
                    "a fine-tuned variant reads frames, not feature rows",
                ));
            }
        };
        // estimated-state: the shard's task and context, whose geometry rebuilds the state
        let rebuild = match &self.calibration {
            Some(cal) => Some((cal, shard_geometry(&t).map_err(train_err)?)),
            None => None,
        };
        let mut rebuilt: Vec<f32> = Vec::new();
        let mut track = DofTrack::new();
        let per_step = emb.as_ref().map(|e| e.len() / steps.max(1)).unwrap_or(0);
        // solved steps per episode: more than SUCCESS_MIN_SOLVED_STEPS is a success
        let n_episodes = episode.iter().map(|&e| e as usize + 1).max().unwrap_or(0);
        let mut solved_steps = vec![0usize; n_episodes];
        for (&e, &flag) in episode.iter().zip(solved) {
            solved_steps[e as usize] += usize::from(flag != 0);
        }
        let keep = |e: u32| {
            self.episodes == Episodes::All
                || solved_steps[e as usize] > cacti_core::catalog::SUCCESS_MIN_SOLVED_STEPS
        };
        let mut rows = Rows {
            x: Vec::with_capacity(steps * self.features.in_dim()),
            y: Vec::with_capacity(steps * act_dim),
            episode: Vec::with_capacity(steps),
        };
        for i in 0..steps {
            if i == 0 || episode[i] != episode[i - 1] {
                track.reset();
            }
            if !keep(episode[i]) {
                continue;
            }
            let e = episode[i] as usize;
            let c = context.get(e * ctx_dim..(e + 1) * ctx_dim).ok_or_else(|| {
                train_err(format!(
                    "shard {s}: step {i} names episode {e} beyond `context`"
                ))
            })?;
            let em = emb.as_ref().map(|v| &v[i * per_step..(i + 1) * per_step]);
            let mut o = &states[i * obs_dim..(i + 1) * obs_dim];
            if let (Some((cal, env)), Some(em)) = (&rebuild, em) {
                rebuilt.clear();
                rebuilt.extend(
                    cal.rebuild(env, em, o, c, &mut track)?
                        .iter()
                        .map(|&v| v as f32),
                );
                o = &rebuilt;
            }
            self.features.push_row(em, o, c, &mut rows.x)?;
            rows.y
                .extend_from_slice(&actions[i * act_dim..(i + 1) * act_dim]);
            rows.episode.push(episode[i]);
        }
        Ok(rows)
    }
}

pub fn run(p: &TrainBcParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    p.bc.validate()
        .map_err(|(f, m)| JobError::Fatal(format!("bc `{f}`: {m}")))?;
    let name = match p.input {
        Input::State | Input::Proprio | Input::VisibleState | Input::VisibleGoals => "shard",
        Input::Embeddings | Input::EstimatedState => "embeddings",
        Input::FineTuned => {
            return Err(JobError::Fatal(
                "a fine-tuned variant's training is fine_tune::run's".into(),
            ));
        }
    };
    let mut files = inputs_named(input.inputs, name);
    if files.is_empty() && p.input == Input::Proprio {
        // the blind control on recorded demonstrations reads the embedding shards for their task, states and
        // actions (it has no episode shards)
        files = inputs_named(input.inputs, "embeddings");
    }
    let Some(first) = files.first() else {
        return Err(JobError::Fatal(format!(
            "train_bc `{}`: no `{name}` inputs (every shard of the variant was filtered out)",
            p.variant
        )));
    };
    let (features, act_dim, weights_sha) = probe(first, p.input)?;
    let (calibration, dof_r2, filter_gain) = match features {
        Features::EstimatedState { cameras, dim, .. } => {
            let at = p.dofs_at.ok_or_else(|| {
                JobError::Fatal(
                    "train_bc: input `estimated-state` needs `dofs_at` (where the encoder's estimate holds the object DoFs)".into(),
                )
            })?;
            let (mut cal, r2) = calibrate(&files, cameras, dim, at, p.grasp, p.cameras)?;
            cal.source = p.estimate;
            let gain = match p.filter {
                Filter::None => None,
                Filter::Ema => {
                    let (filter, gain) = fit_filter(&files, &cal)?;
                    cal.filter = Some(DofFilter::Ema(filter));
                    Some(gain)
                }
                Filter::Contact => {
                    let (filter, gain) = fit_contact(&files, &cal)?;
                    cal.filter = Some(DofFilter::Contact(filter));
                    Some(gain)
                }
            };
            (Some(cal), Some(r2), gain)
        }
        _ => (None, None, None),
    };
    let mut meta = BTreeMap::from([
        ("variant".to_string(), p.variant.clone()),
        ("features".to_string(), features.to_meta()),
        ("shards".to_string(), files.len().to_string()),
    ]);
    if let Some(cal) = &calibration {
        meta.insert("dof_calibration".into(), cal.to_meta());
    }
    let src = ShardRows {
        files: files.clone(),
        input: p.input,
        features,
        episodes: p.episodes,
        calibration,
    };
    if let Some(e) = &p.encoder {
        // as the JSON object with sorted keys that policies always carried
        let e = serde_json::to_value(e).map_err(|e| JobError::Fatal(e.to_string()))?;
        meta.insert("encoder".into(), e.to_string());
    }
    if let Some(h) = &weights_sha {
        meta.insert("encoder_weights_sha256".into(), h.clone());
    }
    let pool = JobPool::new(input, "bc")?.lend(input);
    let mut progress = bc_progress(ctx);
    let r = pool
        .install(|| {
            train_bc_on(
                &p.bc,
                features.in_dim(),
                act_dim,
                &src,
                p.seed,
                meta,
                &pool,
                &mut progress,
            )
        })
        .map_err(model_err("train_bc"))?;
    let weights = r.policy.to_safetensors().map_err(model_err("policy"))?;
    let (metrics, curve) = curve_outputs(&r.train_curve, &r.val_curve)?;
    Ok(JobOutput {
        result: serde_json::json!({
            "variant": p.variant, "train_layouts": p.train_layouts, "augmentation": p.augmentation, "features": features, "shards": files.len(),
            "train_rows": r.train_rows, "val_rows": r.val_rows, "streamed": r.streamed,
            "final_train_loss": r.train_curve.last(), "final_val_loss": r.val_curve.last().filter(|v| v.is_finite()),
            "rows_per_s": r.rows_per_s, "epochs": r.train_curve.len(),
            "encoder_weights_sha256": weights_sha, "core_seconds": pool.core_seconds(),
            "dof_r2": dof_r2, "dof_filter": filter_gain,
        }),
        artifacts: vec![("policy".into(), weights), ("curve".into(), curve)],
        metrics,
    })
}

/// The geometry a shard's rebuilt states are computed in: its task (from its metadata) and its first episode's
/// context, as at evaluation (the layout facts of a shard's episodes are its layout's, the same in every context).
fn shard_geometry(t: &Tensors) -> Result<ContextGeometry, String> {
    let meta = t.metadata();
    let task = meta
        .get("task")
        .ok_or("embedding shard metadata names no `task`")?;
    let task = super::expert::parse_task(task).map_err(|e| e.to_string())?;
    let (_, context) = t.f32("context").map_err(|e| e.to_string())?;
    let first = context
        .get(..cacti_sim::CONTEXT_DIM)
        .ok_or("embedding shard holds no whole context")?;
    ContextGeometry::from_context_f32(task, first).map_err(|e| format!("embedding shard {e}"))
}

/// Every row of every embedding shard, in order: the shard's geometry (its task, its context's layout facts),
/// whether the row starts an episode, its embeddings (`cameras x dim`), its true observation and its episode's
/// goals (the context's first values).
fn each_row(
    files: &[&InputFile],
    cameras: usize,
    dim: usize,
    mut f: impl FnMut(&ContextGeometry, bool, &[f32], &[f32], &[f32]) -> Result<(), JobError>,
) -> Result<(), JobError> {
    for file in files {
        let plain = embedding_shard_bytes(file)?;
        let t = Tensors::parse(&plain).map_err(format_err("embedding shard"))?;
        let (_, states) = t.f32("states").map_err(format_err("embedding shard"))?;
        let (_, emb) = t.f32("embeddings").map_err(format_err("embedding shard"))?;
        let (_, episode) = t.u32("episode").map_err(format_err("embedding shard"))?;
        let (_, context) = t.f32("context").map_err(format_err("embedding shard"))?;
        let steps = episode.len();
        let episodes = episode.iter().map(|&e| e as usize + 1).max().unwrap_or(0);
        let (ed, od, cd) = (
            cameras * dim,
            states.len() / steps.max(1),
            context.len() / episodes.max(1),
        );
        if steps == 0
            || states.len() != steps * od
            || od < 18 + cacti_sim::OBJECT_DOF
            || emb.len() != steps * ed
            || context.len() != episodes * cd
            || cd < cacti_sim::OBJECT_DOF
        {
            return Err(JobError::Fatal(format!(
                "embedding shard {}: {} state values, {} embedding values and {} context values for {steps} steps \
                 of {cameras} x {dim} in {episodes} episodes",
                file.path.display(),
                states.len(),
                emb.len(),
                context.len()
            )));
        }
        let env = shard_geometry(&t).map_err(JobError::Fatal)?;
        for i in 0..steps {
            let starts = i == 0 || episode[i] != episode[i - 1];
            let e = episode[i] as usize;
            f(
                &env,
                starts,
                &emb[i * ed..(i + 1) * ed],
                &states[i * od..(i + 1) * od],
                &context[e * cd..e * cd + cacti_sim::OBJECT_DOF],
            )?;
        }
    }
    Ok(())
}

/// A row's grasp cues, from its robot joints (the observation's first 9 values).
fn cues(env: &ContextGeometry, obs: &[f32]) -> GraspCues {
    let q: [f64; 9] = std::array::from_fn(|i| obs[i] as f64);
    env.grasp_cues(&q)
}

/// The smoothing filter of a calibrated estimate: every episode of every shard, in order.
fn fit_filter(
    files: &[&InputFile],
    cal: &DofCalibration,
) -> Result<(EmaFilter, FilterGain), JobError> {
    let mut fit = FilterFit::new();
    each_estimate(files, cal, |row| {
        if row.first {
            fit.begin_episode();
        }
        fit.add(row.raw, row.truth, row.task.joint())
    })?;
    Ok(fit.finish())
}

/// The hand-gated Kalman filter of a calibrated estimate: the tasks' starts and the estimate's errors over every
/// episode of every shard, then its process noises over them again.
fn fit_contact(
    files: &[&InputFile],
    cal: &DofCalibration,
) -> Result<(ContactFilter, FilterGain), JobError> {
    let mut prior = ContactPrior::new();
    each_estimate(files, cal, |row| prior.add(row))?;
    let mut fit = prior.finish();
    each_estimate(files, cal, |row| fit.add(row))?;
    Ok(fit.finish())
}

/// Every row of every shard as [`each_row`] gives it, as a filter's fit reads it: its calibrated (unfiltered)
/// estimate, its true DoFs, each DoF's hand nearness and the episode's goals.
fn each_estimate(
    files: &[&InputFile],
    cal: &DofCalibration,
    mut f: impl FnMut(&FitRow) -> Result<(), ModelError>,
) -> Result<(), JobError> {
    each_row(files, cal.cameras, cal.dim, |env, first, emb, obs, goal| {
        let c = cues(env, obs);
        let raw = cal
            .dofs_cued(emb, cal.grasp.then_some(&c))
            .map_err(model_err("filter"))?;
        let goal: [f64; cacti_sim::OBJECT_DOF] = std::array::from_fn(|j| goal[j] as f64);
        let row = FitRow {
            task: env.task(),
            first,
            raw: &raw,
            truth: &obs[18..18 + cacti_sim::OBJECT_DOF],
            near: &nearness(&c),
            goal: &goal,
        };
        f(&row).map_err(model_err("filter"))
    })
}

/// An embedding shard's decompressed bytes.
fn embedding_shard_bytes(f: &InputFile) -> Result<Vec<u8>, JobError> {
    let bytes = read(f)?;
    Ok(formats::decompress(&bytes)
        .map_err(format_err("embedding shard"))?
        .into_owned())
}

/// The estimated-state calibration: every row of every shard, each true DoF on the cameras' estimates (and, with
/// `grasp`, the rows' grasp cues). Returns it and the r^2 of each DoF's calibrated estimate. With `read_cameras`
/// false (the control), the fit sees every camera reading as 0: it gives the cameras no weight, so the estimate is
/// the DoF's mean (and the grasp cues' fit), at training and at evaluation alike.
fn calibrate(
    files: &[&InputFile],
    cameras: usize,
    dim: usize,
    dofs_at: usize,
    grasp: bool,
    read_cameras: bool,
) -> Result<(DofCalibration, Vec<f64>), JobError> {
    let blank = vec![0.0f32; cameras * dim];
    let mut fit = CalibrationFit::new(cameras, dim, dofs_at).map_err(model_err("calibration"))?;
    if grasp {
        fit = fit.with_grasp();
    }
    each_row(files, cameras, dim, |env, _, emb, obs, _| {
        let c = grasp.then(|| cues(env, obs));
        let emb = if read_cameras { emb } else { &blank[..] };
        fit.add_cued(emb, obs, c.as_ref())
            .map_err(model_err("calibration"))
    })?;
    fit.finish().map_err(model_err("calibration"))
}
