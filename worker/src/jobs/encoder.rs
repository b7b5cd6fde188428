//! `train_encoder` (stage 3, Compress): MoCo v2 on frames sampled uniformly across the campaign's accepted episode
//! shards (the in-domain encoder), or on crops of the natural photographs bundled with `cacti-models` (the
//! out-of-domain encoder of campaigns that cannot download one). Writes the encoder's checkpoint (safetensors)
//! and its loss curve; heartbeats carry epoch and loss.

use super::support::{JobPool, format_err, inputs_named, model_err, parse_params, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_models::encoder::{Arch, FrameSet, MocoConfig, MocoProgress, photo_frames, train_moco};
use cacti_proto::formats::{self, Tensors};
use serde::Deserialize;

pub const TRAIN_ENCODER: &str = "train_encoder";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum Source {
    /// The campaign's rendered shards (the job's `shard` inputs).
    Shards,
    /// The bundled natural photographs.
    Photos,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    name: String,
    arch: Arch,
    source: Source,
    /// Frames to train on (sampled without replacement across shards; photo crops for `photos`).
    frames: usize,
    /// Side of the photo crops (`photos` only; shards keep their resolution).
    resolution: usize,
    seed: u64,
    moco: MocoConfig,
}

/// A uniform sample of `want` frames over every camera of every shard (reservoir sampling, one pass).
fn sample_frames(
    files: &[&crate::artifacts::InputFile],
    want: usize,
    seed: u64,
    ctx: &JobCtx,
) -> Result<FrameSet, JobError> {
    let mut rng = cacti_models::rng::Rng::new(seed ^ 0x3f_a5e1);
    let mut set: Option<FrameSet> = None;
    let mut seen = 0usize;
    for (k, file) in files.iter().enumerate() {
        ctx.check()?;
        let file = read(file)?;
        let plain = formats::decompress(&file).map_err(format_err("shard"))?;
        let t = Tensors::parse(&plain).map_err(format_err("shard"))?;
        let (shape, images) = t.u8("images").map_err(format_err("shard"))?;
        let [steps, cams, h, w, 3] = shape[..] else {
            return Err(JobError::Fatal(format!(
                "shard tensor `images` has shape {shape:?}"
            )));
        };
        let fb = h * w * 3;
        let s = set.get_or_insert_with(|| FrameSet {
            images: Vec::with_capacity(want * fb),
            n: 0,
            h,
            w,
        });
        if (s.h, s.w) != (h, w) {
            return Err(JobError::Fatal(format!(
                "shards of different resolutions ({}x{} and {h}x{w}) cannot train one encoder",
                s.w, s.h
            )));
        }
        for f in 0..steps * cams {
            let frame = &images[f * fb..(f + 1) * fb];
            if s.n < want {
                s.images.extend_from_slice(frame);
                s.n += 1;
            } else {
                let j = rng.below(seen + 1);
                if j < want {
                    s.images[j * fb..(j + 1) * fb].copy_from_slice(frame);
                }
            }
            seen += 1;
        }
        ctx.report(
            0.05 * (k + 1) as f64 / files.len() as f64,
            "sampling frames",
            &[],
        );
    }
    set.filter(|s| s.n > 0).ok_or_else(|| {
        JobError::Fatal("train_encoder: no frames (no accepted shards reached it)".into())
    })
}

pub fn run(input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let p: Params = parse_params(input, TRAIN_ENCODER)?;
    p.moco
        .validate()
        .map_err(|(f, m)| JobError::Fatal(format!("moco `{f}`: {m}")))?;
    let pool = JobPool::new(input, "moco")?;
    let (frames, source) = match p.source {
        Source::Shards => {
            let files = inputs_named(input.inputs, "shard");
            let shards = files.len();
            (
                sample_frames(&files, p.frames, p.seed, ctx)?,
                format!("{shards} accepted shards"),
            )
        }
        Source::Photos => (
            photo_frames(p.frames, p.resolution, p.seed).map_err(model_err("photos"))?,
            cacti_models::encoder::PHOTOS_SOURCE.to_string(),
        ),
    };
    let mut progress = |m: &MocoProgress| {
        let f = 0.05 + 0.95 * (m.step as f64 / m.steps.max(1) as f64);
        let msg = format!(
            "epoch {}/{} loss {:.4} {:.0} img/s",
            m.epoch, m.epochs, m.loss, m.img_per_s
        );
        ctx.report(f, &msg, &[("moco_loss", m.step as i64, m.loss)]);
        !ctx.is_cancelled()
    };
    let r = pool
        .install(|| train_moco(p.arch, &p.moco, &frames, p.seed, &mut progress))
        .map_err(model_err("moco"))?;
    let metrics = r
        .epoch_losses
        .iter()
        .enumerate()
        .map(|(e, &l)| ("moco_epoch_loss".to_string(), e as i64, l))
        .collect();
    let curve = serde_json::to_vec(&r.epoch_losses).map_err(|e| JobError::Fatal(e.to_string()))?;
    Ok(JobOutput {
        result: serde_json::json!({
            "name": p.name, "arch": p.arch.name(), "source": source, "frames": frames.n,
            "resolution": [frames.h, frames.w], "epochs": r.epoch_losses.len(), "steps": r.steps,
            "first_loss": r.epoch_losses.first(), "final_loss": r.epoch_losses.last(),
            "img_per_s": r.img_per_s, "weights_sha256": r.encoder.weights_hash(),
            "core_seconds": pool.core_seconds(),
        }),
        artifacts: vec![("encoder".into(), r.checkpoint), ("curve".into(), curve)],
        metrics,
    })
}
