//! `train_bc` for `input = "fine-tuned"` (stage 4, Train): BC through the encoder, on the episode shards' frames
//! (`shard` inputs), from the variant's encoder (its `encoder` input, or seeded random weights). Every kept row's
//! frames are held in memory, within `[train.bc] buffer_mb`. Writes the policy (of the frozen visual policy's form)
//! and the fine-tuned encoder (`encoder`), which the variant's evaluation applies.

use super::bc_outputs::{bc_progress, curve_outputs};
use super::support::{JobPool, format_err, inputs_named, load_encoder, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::artifacts::InputFile;
use crate::error::JobError;
use cacti_core::formats::{self, Tensors};
use cacti_core::params::{Episodes, TrainBcParams};
use cacti_models::bcnet::{FineTune, FrameRows, PROPRIO_DIM, fine_tune_bc};
use std::collections::BTreeMap;

pub fn run(p: &TrainBcParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let enc = p.encoder.as_ref().ok_or_else(|| {
        JobError::Fatal(format!(
            "train_bc `{}`: input `fine-tuned` names no encoder to start from",
            p.variant
        ))
    })?;
    let tune = p.fine_tune.clone().unwrap_or_default();
    let files = inputs_named(input.inputs, "shard");
    if files.is_empty() {
        return Err(JobError::Fatal(format!(
            "train_bc `{}`: no `shard` inputs (every shard of the variant was filtered out)",
            p.variant
        )));
    }
    let start = load_encoder(enc, input.inputs)?;
    let rows = load_rows(&files, p.episodes, p.bc.buffer_mb)?;
    let features = cacti_models::bcnet::Features::Visual {
        cameras: rows.cameras,
        dim: start.dim(),
        context_dim: rows.rest_dim - PROPRIO_DIM,
    };
    let meta = BTreeMap::from([
        ("variant".to_string(), p.variant.clone()),
        ("features".to_string(), features.to_meta()),
        ("shards".to_string(), files.len().to_string()),
        (
            "encoder".to_string(),
            serde_json::to_value(enc)
                .map_err(|e| JobError::Fatal(e.to_string()))?
                .to_string(),
        ),
        ("fine_tuned_from".to_string(), start.weights_hash()),
    ]);
    let pool = JobPool::new(input, "bc")?.lend(input);
    let mut progress = bc_progress(ctx);
    let ft = FineTune {
        last_units: tune.last_units,
        encoder_lr: tune.encoder_lr,
        shift: tune.shift,
    };
    // the fine-tuned encoder's hash is known only after training: the policy's metadata gets it below
    let r = pool
        .install(|| {
            fine_tune_bc(
                &p.bc,
                &ft,
                &start,
                &rows,
                p.seed,
                meta,
                &pool,
                &mut progress,
            )
        })
        .map_err(model_err("train_bc (fine-tuned)"))?;
    let tuned_sha = r.encoder.weights_hash();
    let mut policy = r.policy;
    policy.set_meta("encoder_weights_sha256", &tuned_sha);
    let weights = policy.to_safetensors().map_err(model_err("policy"))?;
    let encoder = r.encoder.to_safetensors().map_err(model_err("encoder"))?;
    let (metrics, curve) = curve_outputs(&r.train_curve, &r.val_curve)?;
    Ok(JobOutput {
        result: serde_json::json!({
            "variant": p.variant, "train_layouts": p.train_layouts, "augmentation": p.augmentation,
            "features": features, "shards": files.len(),
            "train_rows": r.train_rows, "val_rows": r.val_rows, "streamed": false,
            "final_train_loss": r.train_curve.last(), "final_val_loss": r.val_curve.last().filter(|v| v.is_finite()),
            "rows_per_s": r.rows_per_s, "epochs": r.train_curve.len(),
            "encoder_weights_sha256": tuned_sha, "fine_tuned_from": start.weights_hash(),
            "last_units": tune.last_units, "encoder_lr": tune.encoder_lr, "shift": tune.shift,
            "core_seconds": pool.core_seconds(),
        }),
        artifacts: vec![
            ("policy".into(), weights),
            ("encoder".into(), encoder),
            ("curve".into(), curve),
        ],
        metrics,
    })
}

/// Every kept row of every episode shard: its frames, its episode's context then its proprioception, its clean
/// action. Refuses more than `buffer_mb` MiB of frames, naming the setting.
fn load_rows(
    files: &[&InputFile],
    episodes: Episodes,
    buffer_mb: usize,
) -> Result<FrameRows, JobError> {
    let mut rows = FrameRows::default();
    let budget = buffer_mb << 20;
    for (s, f) in files.iter().enumerate() {
        let bytes = read(f)?;
        let plain = formats::decompress(&bytes).map_err(format_err("shard"))?;
        let t = Tensors::parse(&plain).map_err(format_err("shard"))?;
        let (ishape, images) = t.u8("images").map_err(format_err("shard"))?;
        let (_, states) = t.f32("states").map_err(format_err("shard"))?;
        let (ashape, actions) = t.f32("actions").map_err(format_err("shard"))?;
        let (_, episode) = t.u32("episode").map_err(format_err("shard"))?;
        let (cshape, context) = t.f32("context").map_err(format_err("shard"))?;
        let (_, solved) = t.u8("solved").map_err(format_err("shard"))?;
        let [steps, cameras, h, w, 3] = ishape[..] else {
            return Err(JobError::Fatal(format!(
                "shard {}: `images` has shape {ishape:?}, expected [steps, cameras, h, w, 3]",
                f.path.display()
            )));
        };
        let (Some(&act_dim), Some(&ctx_dim)) = (ashape.get(1), cshape.get(1)) else {
            return Err(JobError::Fatal(format!(
                "shard {}: actions {ashape:?}, context {cshape:?}",
                f.path.display()
            )));
        };
        if s == 0 {
            (rows.cameras, rows.h, rows.w) = (cameras, h, w);
            (rows.rest_dim, rows.act_dim) = (ctx_dim + PROPRIO_DIM, act_dim);
        } else if (cameras, h, w, ctx_dim + PROPRIO_DIM, act_dim)
            != (rows.cameras, rows.h, rows.w, rows.rest_dim, rows.act_dim)
        {
            return Err(JobError::Fatal(format!(
                "shard {}: {cameras} cameras of {h}x{w}, context {ctx_dim}, actions {act_dim}; the first shard has \
                 {} cameras of {}x{}, context {}, actions {}",
                f.path.display(),
                rows.cameras,
                rows.h,
                rows.w,
                rows.rest_dim - PROPRIO_DIM,
                rows.act_dim
            )));
        }
        let obs_dim = states.len() / steps.max(1);
        if obs_dim < PROPRIO_DIM
            || episode.len() != steps
            || solved.len() != steps
            || actions.len() != steps * act_dim
        {
            return Err(JobError::Fatal(format!(
                "shard {}: {steps} steps of images, {} state values, {} episode indices, {} solved flags",
                f.path.display(),
                states.len(),
                episode.len(),
                solved.len()
            )));
        }
        let mut solved_steps = BTreeMap::<u32, usize>::new();
        for (&e, &flag) in episode.iter().zip(solved) {
            *solved_steps.entry(e).or_default() += usize::from(flag != 0);
        }
        let keep = |e: u32| {
            episodes == Episodes::All
                || solved_steps.get(&e).copied().unwrap_or(0)
                    > cacti_core::catalog::SUCCESS_MIN_SOLVED_STEPS
        };
        let fb = cameras * h * w * 3;
        for i in 0..steps {
            if !keep(episode[i]) {
                continue;
            }
            let e = episode[i] as usize;
            let c = context.get(e * ctx_dim..(e + 1) * ctx_dim).ok_or_else(|| {
                JobError::Fatal(format!(
                    "shard {}: step {i} names episode {e} beyond `context`",
                    f.path.display()
                ))
            })?;
            if rows.frames.len() + fb > budget {
                return Err(JobError::Fatal(format!(
                    "fine-tuning holds every frame in memory: the variant's frames pass [train.bc] buffer_mb = \
                     {buffer_mb} MiB at shard {} of {}; raise buffer_mb or train on fewer shards (skip_shards)",
                    s + 1,
                    files.len()
                )));
            }
            rows.frames.extend_from_slice(&images[i * fb..(i + 1) * fb]);
            rows.rest.extend_from_slice(c);
            rows.rest
                .extend_from_slice(&states[i * obs_dim..i * obs_dim + PROPRIO_DIM]);
            rows.y
                .extend_from_slice(&actions[i * act_dim..(i + 1) * act_dim]);
            rows.shard.push(s as u32);
            rows.episode.push(episode[i]);
        }
    }
    if rows.is_empty() {
        return Err(JobError::Fatal(
            "fine-tuning: no row kept (no episode of the shards was solved)".into(),
        ));
    }
    Ok(rows)
}
