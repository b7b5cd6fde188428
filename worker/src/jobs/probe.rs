//! `probe` (after stage 3): how well the object DoFs can be read off one encoder's embeddings by a ridge
//! regression (`cacti_models::probe`), fitted on some episodes and scored on the others, across and within episodes.
//! Reads the encoder's embedding shards (every camera's embedding per step, and the simulator state the step had);
//! the result carries r^2 per DoF, which the report prints beside each encoder.

use super::support::{format_err, inputs_named, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::catalog::OBJECT_DOF_NAMES;
use cacti_core::formats::{self, Tensors};
use cacti_core::params::ProbeParams;
use cacti_models::probe::{ProbeRows, ridge_probe, scored};
use cacti_sim::OBJECT_STATE;

/// One shard's embeddings and object DoFs, every camera's embedding concatenated per step.
struct ShardRows {
    dim: usize,
    x: Vec<f32>,
    y: Vec<f32>,
    episode: Vec<u32>,
}

fn shard_rows(file: &[u8]) -> Result<ShardRows, JobError> {
    let plain = formats::decompress(file).map_err(format_err("embedding shard"))?;
    let t = Tensors::parse(&plain).map_err(format_err("embedding shard"))?;
    let (eshape, x) = t.f32("embeddings").map_err(format_err("embedding shard"))?;
    let (sshape, states) = t.f32("states").map_err(format_err("embedding shard"))?;
    let (_, episode) = t.u32("episode").map_err(format_err("embedding shard"))?;
    let [steps, cams, dim] = eshape[..] else {
        return Err(JobError::Fatal(format!(
            "embedding shard tensor `embeddings` has shape {eshape:?}, expected [steps, cameras, dim]"
        )));
    };
    if sshape.len() != 2
        || sshape[0] != steps
        || sshape[1] < OBJECT_STATE.end
        || episode.len() != steps
    {
        return Err(JobError::Fatal(format!(
            "embedding shard: `states` {sshape:?} and `episode` [{}] do not match {steps} steps",
            episode.len()
        )));
    }
    let obs = sshape[1];
    let y = (0..steps)
        .flat_map(|s| states[s * obs + OBJECT_STATE.start..s * obs + OBJECT_STATE.end].to_vec())
        .collect();
    Ok(ShardRows {
        dim: cams * dim,
        x,
        y,
        episode,
    })
}

pub fn run(p: &ProbeParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let files = inputs_named(input.inputs, "embeddings");
    if files.is_empty() {
        return Err(JobError::Fatal(format!(
            "probe of `{}` needs the encoder's `embeddings` shards as inputs",
            p.encoder
        )));
    }
    let mut shards = Vec::with_capacity(files.len());
    for (k, f) in files.iter().enumerate() {
        ctx.check()?;
        shards.push(shard_rows(&read(f)?)?);
        ctx.report(
            0.5 * (k + 1) as f64 / files.len() as f64,
            "reading embeddings",
            &[],
        );
    }
    let dim = shards[0].dim;
    if let Some(s) = shards.iter().find(|s| s.dim != dim) {
        return Err(JobError::Fatal(format!(
            "embedding shards of `{}` disagree: {dim} and {} features per step",
            p.encoder, s.dim
        )));
    }
    // every k-th step, the smallest k that keeps at most max_rows
    let total: usize = shards.iter().map(|s| s.episode.len()).sum();
    let stride = total.div_ceil(p.max_rows.max(1)).max(1);
    let dofs = OBJECT_DOF_NAMES.len();
    let (mut x, mut y, mut episode, mut test) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (k, s) in shards.iter().enumerate() {
        for r in (0..s.episode.len()).step_by(stride) {
            let key = ((k as u64) << 32) | s.episode[r] as u64;
            x.extend_from_slice(&s.x[r * dim..(r + 1) * dim]);
            y.extend_from_slice(&s.y[r * dofs..(r + 1) * dofs]);
            episode.push(key);
            test.push(scored(key, p.test_every));
        }
    }
    ctx.check()?;
    ctx.report(0.6, "fitting the probe", &[]);
    let score = ridge_probe(&ProbeRows {
        x: &x,
        dim,
        y: &y,
        targets: dofs,
        episode: &episode,
        test: &test,
    })
    .map_err(model_err("probe"))?;
    let finite = |v: &[f64]| {
        let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        (!f.is_empty()).then(|| f.iter().sum::<f64>() / f.len() as f64)
    };
    Ok(JobOutput {
        result: serde_json::json!({
            "encoder": p.encoder, "augmented": p.augmented, "dofs": OBJECT_DOF_NAMES,
            "r2_across": score.across, "r2_within": score.within,
            "mean_r2_across": finite(&score.across), "mean_r2_within": finite(&score.within),
            "fit_rows": score.fit_rows, "test_rows": score.test_rows, "shards": files.len(), "stride": stride,
            "alpha_across": score.alpha_across, "alpha_within": score.alpha_within,
        }),
        ..Default::default()
    })
}
