//! `embed` (stage 3, Compress): one episode shard x one frozen encoder -> an embedding shard. The images become
//! `embeddings [steps, cameras, dim]` (f16 or f32); every other tensor of the shard is carried over as it is, and
//! the metadata names the encoder, its architecture and its weights' hash, so stage 4 reads embeddings alone.

use super::support::{JobPool, format_err, input, load_encoder, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::formats::{self, EMBED_FORMAT, Tensors};
use cacti_core::params::{Dtype as EmbedDtype, EmbedParams};
use cacti_models::encoder::Encoder;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::time::Instant;

/// Tensors of the episode shard that the embedding shard carries over unchanged.
pub const CARRIED: [&str; 7] = [
    "states", "actions", "executed", "solved", "episode", "context", "seeds",
];

/// `frames` frames of `h x w` (RGB, u8, one after another) through the encoder, `batch` per call, checking for
/// cancellation between calls and reporting progress over `span` of the job. Non-finite embeddings are refused.
pub(super) fn embed_frames(
    (name, encoder): (&str, &Encoder),
    images: &[u8],
    frames: usize,
    (h, w): (usize, usize),
    batch: usize,
    ctx: &JobCtx,
    span: std::ops::Range<f64>,
) -> Result<Vec<f32>, JobError> {
    let dim = encoder.dim();
    let frame_bytes = h * w * 3;
    let mut emb = vec![0f32; frames * dim];
    let batch = batch.max(1);
    for (i, out) in emb.chunks_mut(batch * dim).enumerate() {
        ctx.check()?;
        let n = out.len() / dim;
        let f0 = i * batch;
        encoder
            .embed(
                &images[f0 * frame_bytes..(f0 + n) * frame_bytes],
                n,
                h,
                w,
                out,
            )
            .map_err(model_err("encoder"))?;
        let done = (f0 + n) as f64 / frames.max(1) as f64;
        ctx.report(
            span.start + (span.end - span.start) * done,
            "embedding",
            &[],
        );
    }
    if emb.iter().any(|v| !v.is_finite()) {
        return Err(JobError::Fatal(format!(
            "encoder `{name}` produced non-finite embeddings"
        )));
    }
    Ok(emb)
}

/// Embeddings as stored: their safetensors dtype and bytes.
pub(super) fn stored(emb: &[f32], dtype: EmbedDtype) -> (Dtype, Vec<u8>) {
    match dtype {
        EmbedDtype::F16 => (Dtype::F16, formats::f16_bytes(emb)),
        EmbedDtype::F32 => (Dtype::F32, formats::f32_bytes(emb)),
    }
}

pub fn run(p: &EmbedParams, input_: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let pool = JobPool::new(input_, "embed")?;
    let encoder = load_encoder(&p.encoder, input_.inputs)?;
    let shard_file = read(input(input_.inputs, "shard")?)?;
    let plain = formats::decompress(&shard_file).map_err(format_err("shard"))?;
    let t = Tensors::parse(&plain).map_err(format_err("shard"))?;
    let (shape, images) = t.u8("images").map_err(format_err("shard"))?;
    let [steps, cams, h, w, 3] = shape[..] else {
        return Err(JobError::Fatal(format!(
            "shard tensor `images` has shape {shape:?}, expected [steps, cameras, height, width, 3]"
        )));
    };
    let frames = steps * cams;
    let started = Instant::now();
    let emb = pool.install(|| {
        embed_frames(
            (&p.encoder.name, &encoder),
            images,
            frames,
            (h, w),
            p.batch,
            ctx,
            0.0..1.0,
        )
    })?;
    let seconds = started.elapsed().as_secs_f64();
    let dim = encoder.dim();
    let (emb_dtype, emb_bytes) = stored(&emb, p.dtype);
    let ferr = |e: safetensors::SafeTensorError| JobError::Fatal(format!("embedding shard: {e}"));
    let mut views = vec![(
        "embeddings".to_string(),
        TensorView::new(emb_dtype, vec![steps, cams, dim], &emb_bytes).map_err(ferr)?,
    )];
    let st = safetensors::SafeTensors::deserialize(&plain)
        .map_err(|e| JobError::Fatal(format!("shard: {e}")))?;
    for name in CARRIED {
        let tv = st
            .tensor(name)
            .map_err(|_| JobError::Fatal(format!("shard tensor `{name}` is missing")))?;
        let view = TensorView::new(tv.dtype(), tv.shape().to_vec(), tv.data()).map_err(ferr)?;
        views.push((name.to_string(), view));
    }
    let mut meta: HashMap<String, String> = t.metadata().clone();
    meta.insert("format".into(), EMBED_FORMAT.into());
    meta.insert("encoder".into(), p.encoder.name.clone());
    meta.insert("encoder_arch".into(), encoder.arch().name().into());
    meta.insert("encoder_weights_sha256".into(), encoder.weights_hash());
    meta.insert(
        "source_shard_sha256".into(),
        input(input_.inputs, "shard")?.sha256.clone(),
    );
    let out = formats::safetensors_bytes(views, meta).map_err(format_err("embedding shard"))?;
    let file = formats::compress(out, p.zstd_level).map_err(format_err("embedding shard"))?;
    let fps = frames as f64 / seconds.max(1e-9);
    Ok(JobOutput {
        result: serde_json::json!({
            "encoder": p.encoder.name, "arch": encoder.arch().name(), "weights_sha256": encoder.weights_hash(),
            "steps": steps, "cameras": cams, "frames": frames, "dim": dim, "frames_per_s": fps,
            "bytes": file.len(), "core_seconds": pool.core_seconds(),
            "task": p.task, "layout_seed": p.layout_seed, "shard": p.shard, "augmented": p.augmented,
        }),
        artifacts: vec![("embeddings".into(), file)],
        metrics: vec![("frames_per_s".into(), 0, fps)],
    })
}
