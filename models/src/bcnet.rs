//! Stage 4 (Train): the one multi-task, multi-scene behaviour-cloning policy, on candle.
//!
//! An MLP maps a feature row (the embeddings of every camera, the 43-dim context and the robot's
//! proprioception; or, for the state-based reference, the simulator state and the context) to the mean
//! of a Gaussian over actions, plus a learnable state-independent log sigma. The mean is fitted with
//! the paper's MSE on the clean expert action; log sigma by the Gaussian likelihood of the residual
//! (the mean detached there, so it does not change the MSE fit). AdamW on shuffled minibatches, a linear
//! warm-up then a cosine learning-rate decay, a validation split of whole episodes.
//!
//! Data comes as shards ([`RowSource`]); rows are kept in memory up to `buffer_mb` and streamed in
//! shuffled windows of shards beyond that, so memory stays bounded whatever the campaign's size.
//! Feature normalisation (per-dimension mean and std of the training rows) is part of the policy.

use crate::cores::{Cores, InPlace};
use crate::error::ModelError;
use crate::rng::{Rng, mix};
use candle_core::{D, DType, Device, Tensor, Var};
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::collections::HashMap;
use std::time::Instant;

pub const POLICY_FORMAT: &str = "cacti-bc-mlp-v1";

fn terr(e: impl std::fmt::Display) -> ModelError {
    ModelError::Train(e.to_string())
}

pub use cacti_core::learn::BcConfig;

/// Robot proprioception at the head of the simulator's observation: joint positions and velocities (9 + 9).
pub const PROPRIO_DIM: usize = 18;

/// What a policy reads: the simulator state (the state-based reference), every camera's embedding, or nothing
/// of the scene at all (the blind ablation: how far the context and proprioception alone go). All add the 43-dim
/// context; the visual and blind rows add the robot's proprioception.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Features {
    State {
        obs_dim: usize,
        context_dim: usize,
    },
    Visual {
        cameras: usize,
        dim: usize,
        context_dim: usize,
    },
    Proprio {
        context_dim: usize,
    },
    /// The part of the simulator state a frame shows (the sim's `VISIBLE_STATE`: robot q, the object DoFs, the
    /// TCP) plus the joint velocities: what a policy on a perfect visible-state encoder would read, the ceiling
    /// of that encoder's visual policy.
    #[serde(rename = "visible-state")]
    VisibleState {
        context_dim: usize,
    },
    /// `VisibleState` and each object's goal error (the observation's goal - DoF block): what a policy would read
    /// from a perfect visible-state encoder if it were handed the subtraction of its estimate from the context's
    /// goals; the state input without the target handle's offset from the TCP.
    #[serde(rename = "visible-goals")]
    VisibleGoals {
        context_dim: usize,
    },
    /// The state input rebuilt from the cameras: a supervised encoder's estimate of the object DoFs (its
    /// embeddings, `cameras x dim`), calibrated ([`crate::estimate::DofCalibration`], in the policy's metadata)
    /// and turned into the simulator's observation with the proprioception and the context. Rows take the
    /// rebuilt observation as `obs`, as [`Features::State`] takes the true one.
    #[serde(rename = "estimated-state")]
    EstimatedState {
        obs_dim: usize,
        context_dim: usize,
        cameras: usize,
        dim: usize,
    },
}

/// Where the objects' goal errors (goal - DoF, 15 values) are in the simulator's observation.
const GOAL_ERRORS: std::ops::Range<usize> = 33..48;

impl Features {
    pub fn in_dim(&self) -> usize {
        match *self {
            Features::State {
                obs_dim,
                context_dim,
            }
            | Features::EstimatedState {
                obs_dim,
                context_dim,
                ..
            } => obs_dim + context_dim,
            Features::Visual {
                cameras,
                dim,
                context_dim,
            } => cameras * dim + context_dim + PROPRIO_DIM,
            Features::Proprio { context_dim } => context_dim + PROPRIO_DIM,
            Features::VisibleState { context_dim } => {
                cacti_sim::VISIBLE_STATE_DIM + (PROPRIO_DIM - 9) + context_dim
            }
            Features::VisibleGoals { context_dim } => {
                cacti_sim::VISIBLE_STATE_DIM + (PROPRIO_DIM - 9) + GOAL_ERRORS.len() + context_dim
            }
        }
    }

    /// Appends one row: `emb` holds the step's embeddings of every camera (visual only), `obs` the
    /// simulator observation, `context` the episode's context.
    pub fn push_row(
        &self,
        emb: Option<&[f32]>,
        obs: &[f32],
        context: &[f32],
        out: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        match *self {
            Features::State {
                obs_dim,
                context_dim,
            }
            | Features::EstimatedState {
                obs_dim,
                context_dim,
                ..
            } => {
                if obs.len() < obs_dim || context.len() != context_dim {
                    return Err(ModelError::Train(format!(
                        "state row: obs {} (expected {obs_dim}), context {} (expected {context_dim})",
                        obs.len(),
                        context.len()
                    )));
                }
                out.extend_from_slice(&obs[..obs_dim]);
                out.extend_from_slice(context);
            }
            Features::Visual {
                cameras,
                dim,
                context_dim,
            } => {
                let e = emb.unwrap_or(&[]);
                if e.len() != cameras * dim
                    || context.len() != context_dim
                    || obs.len() < PROPRIO_DIM
                {
                    return Err(ModelError::Train(format!(
                        "visual row: {} embedding values (expected {cameras} x {dim}), context {} (expected \
                         {context_dim}), obs {}",
                        e.len(),
                        context.len(),
                        obs.len()
                    )));
                }
                out.extend_from_slice(e);
                out.extend_from_slice(context);
                out.extend_from_slice(&obs[..PROPRIO_DIM]);
            }
            Features::Proprio { context_dim } => {
                if context.len() != context_dim || obs.len() < PROPRIO_DIM {
                    return Err(ModelError::Train(format!(
                        "proprioception row: context {} (expected {context_dim}), obs {} (expected at least \
                         {PROPRIO_DIM})",
                        context.len(),
                        obs.len()
                    )));
                }
                out.extend_from_slice(context);
                out.extend_from_slice(&obs[..PROPRIO_DIM]);
            }
            Features::VisibleState { context_dim } | Features::VisibleGoals { context_dim } => {
                if context.len() != context_dim || obs.len() < cacti_sim::OBS_DIM {
                    return Err(ModelError::Train(format!(
                        "visible-state row: context {} (expected {context_dim}), obs {} (expected {})",
                        context.len(),
                        obs.len(),
                        cacti_sim::OBS_DIM
                    )));
                }
                for r in cacti_sim::VISIBLE_STATE {
                    out.extend_from_slice(&obs[r]);
                }
                out.extend_from_slice(&obs[9..PROPRIO_DIM]);
                if matches!(self, Features::VisibleGoals { .. }) {
                    out.extend_from_slice(&obs[GOAL_ERRORS]);
                }
                out.extend_from_slice(context);
            }
        }
        Ok(())
    }

    /// Metadata entries describing the features, written into the policy's checkpoint.
    pub fn to_meta(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    pub fn from_meta(s: &str) -> Result<Features, ModelError> {
        serde_json::from_str(s)
            .map_err(|e| ModelError::Weights(format!("policy metadata `features`: {e}")))
    }
}

/// Rows of one shard: features `x [n, in_dim]`, clean expert actions `y [n, act_dim]`, episode index per row.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub episode: Vec<u32>,
}

impl Rows {
    pub fn len(&self) -> usize {
        self.episode.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
}

/// The training set as shards that load on demand.
pub trait RowSource {
    fn shards(&self) -> usize;
    fn load(&self, shard: usize) -> Result<Rows, ModelError>;
    /// The feature columns that are embeddings (`BcConfig::embedding_noise` perturbs these); none by default.
    fn embedding_columns(&self) -> std::ops::Range<usize> {
        0..0
    }
    /// The feature columns that are simulator state (`BcConfig::state_noise` perturbs these); none by default.
    fn state_columns(&self) -> std::ops::Range<usize> {
        0..0
    }
}

/// Whether an episode of a shard belongs to the validation split (a hash of both, so whole episodes move).
pub fn is_validation(shard: usize, episode: u32, seed: u64, fraction: f64) -> bool {
    let h = mix(&[seed, 0x7a1d, shard as u64, episode as u64]);
    ((h >> 11) as f64 / (1u64 << 53) as f64) < fraction
}

#[derive(Clone, Debug)]
pub struct BcProgress {
    pub epoch: usize,
    pub epochs: usize,
    pub train_loss: f64,
    pub val_loss: f64,
    pub rows_per_s: f64,
}

pub struct BcResult {
    pub policy: BcPolicy,
    /// Mean training MSE per epoch.
    pub train_curve: Vec<f64>,
    /// Validation MSE after each epoch (NaN when there is no validation split).
    pub val_curve: Vec<f64>,
    pub train_rows: usize,
    pub val_rows: usize,
    pub rows_per_s: f64,
    /// Whether the rows were streamed (did not fit `buffer_mb`).
    pub streamed: bool,
}

/// The trained policy: the MLP, the feature normalisation and log sigma, plus metadata (variant, encoder, ...).
#[derive(Clone, Debug)]
pub struct BcPolicy {
    /// (weight [in, out], bias [out]) per layer.
    layers: Vec<(Tensor, Tensor)>,
    x_mean: Vec<f32>,
    x_std: Vec<f32>,
    log_sigma: Vec<f32>,
    meta: BTreeMap<String, String>,
}

fn forward(layers: &[(Tensor, Tensor)], x: &Tensor) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    for (i, (w, b)) in layers.iter().enumerate() {
        h = h.matmul(w)?.broadcast_add(b)?;
        if i + 1 < layers.len() {
            h = h.relu()?;
        }
    }
    Ok(h)
}

/// [`forward`] for training: each bias enters as the product of a column of ones and the bias as one row, the
/// same sum, so its gradient is one matrix product (ones^T G) where candle's broadcast would reduce the batch
/// dimension with a strided sum (a tenth of a step's time at the Sim-10 sizes).
fn forward_train(
    layers: &[(Tensor, Tensor)],
    x: &Tensor,
    ones: &Tensor,
) -> candle_core::Result<Tensor> {
    let mut h = x.clone();
    for (i, (w, b)) in layers.iter().enumerate() {
        let row = b.reshape((1, b.elem_count()))?;
        h = (h.matmul(w)? + ones.matmul(&row)?)?;
        if i + 1 < layers.len() {
            h = h.relu()?;
        }
    }
    Ok(h)
}

impl BcPolicy {
    pub fn in_dim(&self) -> usize {
        self.x_mean.len()
    }
    pub fn act_dim(&self) -> usize {
        self.log_sigma.len()
    }
    pub fn log_sigma(&self) -> &[f32] {
        &self.log_sigma
    }
    pub fn meta(&self) -> &BTreeMap<String, String> {
        &self.meta
    }

    /// The Gaussian's mean for `n` feature rows, clamped to the action range [-1, 1].
    pub fn act(&self, x: &[f32], n: usize) -> Result<Vec<f32>, ModelError> {
        let d = self.in_dim();
        if x.len() != n * d {
            return Err(ModelError::Train(format!(
                "policy input: {} values for {n} rows of {d}",
                x.len()
            )));
        }
        let mut xs = x.to_vec();
        for r in xs.chunks_exact_mut(d) {
            for ((v, m), s) in r.iter_mut().zip(&self.x_mean).zip(&self.x_std) {
                *v = (*v - m) / s;
            }
        }
        let t = Tensor::from_vec(xs, (n, d), &Device::Cpu).map_err(terr)?;
        let out = forward(&self.layers, &t)
            .and_then(|o| o.clamp(-1f32, 1f32))
            .and_then(|o| o.flatten_all())
            .and_then(|o| o.to_vec1::<f32>())
            .map_err(terr)?;
        Ok(out)
    }

    pub fn to_safetensors(&self) -> Result<Vec<u8>, ModelError> {
        let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        for (i, (w, b)) in self.layers.iter().enumerate() {
            let wv = w
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(terr)?;
            let bv = b.to_vec1::<f32>().map_err(terr)?;
            owned.push((format!("layers.{i}.weight"), w.dims().to_vec(), bytes(&wv)));
            owned.push((format!("layers.{i}.bias"), vec![bv.len()], bytes(&bv)));
        }
        owned.push((
            "x_mean".into(),
            vec![self.x_mean.len()],
            bytes(&self.x_mean),
        ));
        owned.push(("x_std".into(), vec![self.x_std.len()], bytes(&self.x_std)));
        owned.push((
            "log_sigma".into(),
            vec![self.log_sigma.len()],
            bytes(&self.log_sigma),
        ));
        let views: Vec<(String, TensorView)> = owned
            .iter()
            .map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.clone(), v)))
            .collect::<Result<_, _>>()
            .map_err(terr)?;
        let mut meta: HashMap<String, String> = self.meta.clone().into_iter().collect();
        meta.insert("format".into(), POLICY_FORMAT.into());
        meta.insert("layers".into(), self.layers.len().to_string());
        cacti_core::formats::safetensors_bytes(views, meta).map_err(terr)
    }

    pub fn from_safetensors(bytes: &[u8]) -> Result<BcPolicy, ModelError> {
        let werr = |m: String| ModelError::Weights(m);
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| werr(format!("not a safetensors file: {e}")))?;
        let meta: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        if meta.get("format").map(String::as_str) != Some(POLICY_FORMAT) {
            return Err(werr(format!(
                "not a BC policy (metadata `format` is {:?}, expected {POLICY_FORMAT})",
                meta.get("format")
            )));
        }
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| werr(format!("not a safetensors file: {e}")))?;
        let read = |name: &str| -> Result<(Vec<usize>, Vec<f32>), ModelError> {
            let t = st
                .tensor(name)
                .map_err(|_| werr(format!("tensor `{name}` is missing")))?;
            if t.dtype() != Dtype::F32 {
                return Err(werr(format!(
                    "tensor `{name}`: dtype {:?}, expected F32",
                    t.dtype()
                )));
            }
            let v = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            Ok((t.shape().to_vec(), v))
        };
        let n: usize = meta
            .get("layers")
            .and_then(|s| s.parse().ok())
            .filter(|&n| n > 0 && n < 64)
            .ok_or_else(|| werr("metadata `layers` is missing or not a small number".into()))?;
        let mut layers = Vec::with_capacity(n);
        let mut prev: Option<usize> = None;
        for i in 0..n {
            let (ws, wv) = read(&format!("layers.{i}.weight"))?;
            let (bs, bv) = read(&format!("layers.{i}.bias"))?;
            if ws.len() != 2 || bs != [ws[1]] || prev.is_some_and(|p| p != ws[0]) {
                return Err(werr(format!(
                    "tensor `layers.{i}.weight` has shape {ws:?} (bias {bs:?}): layers do not chain"
                )));
            }
            prev = Some(ws[1]);
            let w = Tensor::from_vec(wv, (ws[0], ws[1]), &Device::Cpu).map_err(terr)?;
            let b = Tensor::from_vec(bv, ws[1], &Device::Cpu).map_err(terr)?;
            layers.push((w, b));
        }
        let (_, x_mean) = read("x_mean")?;
        let (_, x_std) = read("x_std")?;
        let (_, log_sigma) = read("log_sigma")?;
        let in_dim = layers[0].0.dims()[0];
        if x_mean.len() != in_dim || x_std.len() != in_dim || Some(log_sigma.len()) != prev {
            return Err(werr(format!(
                "`x_mean`/`x_std`/`log_sigma` sizes {}/{}/{} do not fit layers of {in_dim} -> {:?}",
                x_mean.len(),
                x_std.len(),
                log_sigma.len(),
                prev
            )));
        }
        let mut meta = meta;
        meta.remove("format");
        meta.remove("layers");
        Ok(BcPolicy {
            layers,
            x_mean,
            x_std,
            log_sigma,
            meta,
        })
    }
}

/// Rows held for a pass: shards cached while they fit the budget, reloaded beyond it.
struct Loader<'a> {
    src: &'a dyn RowSource,
    cache: Vec<Option<std::sync::Arc<Rows>>>,
    budget_rows: usize,
    cached_rows: usize,
}

impl Loader<'_> {
    fn get(&mut self, s: usize) -> Result<std::sync::Arc<Rows>, ModelError> {
        if let Some(r) = &self.cache[s] {
            return Ok(r.clone());
        }
        let r = std::sync::Arc::new(self.src.load(s)?);
        if self.cached_rows + r.len() <= self.budget_rows {
            self.cached_rows += r.len();
            self.cache[s] = Some(r.clone());
        }
        Ok(r)
    }
}

fn check_rows(r: &Rows, s: usize, in_dim: usize, act_dim: usize) -> Result<(), ModelError> {
    let n = r.len();
    if r.x.len() != n * in_dim || r.y.len() != n * act_dim {
        return Err(ModelError::Train(format!(
            "shard {s}: {n} rows but {} feature values (expected {}) and {} actions (expected {})",
            r.x.len(),
            n * in_dim,
            r.y.len(),
            n * act_dim
        )));
    }
    if r.x.iter().chain(&r.y).any(|v| !v.is_finite()) {
        return Err(ModelError::NonFinite("BC training rows"));
    }
    Ok(())
}

/// Trains the policy on every row of `src`. `meta` is written into the checkpoint (variant, encoder, ...).
/// `progress` is called after every epoch; returning false cancels.
pub fn train_bc(
    cfg: &BcConfig,
    in_dim: usize,
    act_dim: usize,
    src: &dyn RowSource,
    seed: u64,
    meta: BTreeMap<String, String>,
    progress: &mut dyn FnMut(&BcProgress) -> bool,
) -> Result<BcResult, ModelError> {
    train_bc_on(cfg, in_dim, act_dim, src, seed, meta, &InPlace, progress)
}

/// [`train_bc`] with every minibatch's forward, backward and update run by `cores` (which may move it between
/// thread pools from step to step); the rows are gathered on the calling thread.
#[allow(clippy::too_many_arguments)]
pub fn train_bc_on(
    cfg: &BcConfig,
    in_dim: usize,
    act_dim: usize,
    src: &dyn RowSource,
    seed: u64,
    meta: BTreeMap<String, String>,
    cores: &dyn Cores,
    progress: &mut dyn FnMut(&BcProgress) -> bool,
) -> Result<BcResult, ModelError> {
    cfg.validate()
        .map_err(|(f, m)| ModelError::Train(format!("bc config `{f}`: {m}")))?;
    let dev = Device::Cpu;
    let row_bytes = (in_dim + act_dim + 1) * 4;
    let mut loader = Loader {
        src,
        cache: vec![None; src.shards()],
        budget_rows: (cfg.buffer_mb << 20) / row_bytes.max(1),
        cached_rows: 0,
    };
    // pass 1: sizes, the split and the normalisation of the training rows
    let mut sum = vec![0f64; in_dim];
    let mut sq = vec![0f64; in_dim];
    let (mut train_rows, mut val_rows) = (0usize, 0usize);
    let mut shard_rows = vec![0usize; src.shards()];
    for s in 0..src.shards() {
        let r = loader.get(s)?;
        check_rows(&r, s, in_dim, act_dim)?;
        shard_rows[s] = r.len();
        for i in 0..r.len() {
            if is_validation(s, r.episode[i], seed, cfg.val_fraction) {
                val_rows += 1;
                continue;
            }
            train_rows += 1;
            for (j, &v) in r.x[i * in_dim..(i + 1) * in_dim].iter().enumerate() {
                sum[j] += v as f64;
                sq[j] += (v as f64) * (v as f64);
            }
        }
    }
    if train_rows == 0 {
        return Err(ModelError::Train(
            "no training rows (every shard empty, or all held out for validation)".into(),
        ));
    }
    let x_mean: Vec<f32> = sum.iter().map(|s| (s / train_rows as f64) as f32).collect();
    let x_std: Vec<f32> = sq
        .iter()
        .zip(&x_mean)
        .map(|(q, &m)| {
            let var = q / train_rows as f64 - (m as f64) * (m as f64);
            (var.max(0.0).sqrt() as f32).max(1e-3)
        })
        .collect();
    let streamed = loader.cached_rows < train_rows + val_rows;

    // the network, initialised as torch's Linear (uniform +-1/sqrt(fan_in)), from the seed
    let mut rng = Rng::new(mix(&[seed, 0xbc]));
    let mut noise_rng = Rng::new(mix(&[seed, 0x0015e]));
    let clip = |r: std::ops::Range<usize>| r.start.min(in_dim)..r.end.min(in_dim);
    // (columns, standard deviation) of the noise each training minibatch gets
    let noise: Vec<(std::ops::Range<usize>, f64)> = [
        (clip(src.embedding_columns()), cfg.embedding_noise),
        (clip(src.state_columns()), cfg.state_noise),
    ]
    .into_iter()
    .filter(|(r, sd)| *sd > 0.0 && !r.is_empty())
    .collect();
    let mut sizes = vec![in_dim];
    sizes.extend(&cfg.hidden);
    sizes.push(act_dim);
    // the parameters, flat per tensor: (weight [in, out], bias [out]) per layer, then log sigma
    let mut params: Vec<Vec<f32>> = Vec::new();
    let mut shapes: Vec<Vec<usize>> = Vec::new();
    for l in 0..sizes.len() - 1 {
        let (i, o) = (sizes[l], sizes[l + 1]);
        let k = 1.0 / (i as f64).sqrt();
        let scale = if l + 2 == sizes.len() { 0.1 } else { 1.0 };
        params.push(
            (0..i * o)
                .map(|_| (rng.range(-k, k) * scale) as f32)
                .collect(),
        );
        shapes.push(vec![i, o]);
        params.push((0..o).map(|_| (rng.range(-k, k) * scale) as f32).collect());
        shapes.push(vec![o]);
    }
    params.push(vec![cfg.log_sigma_init as f32; act_dim]);
    shapes.push(vec![act_dim]);
    let mut opt = FusedAdamW::new(&params, cfg.weight_decay);
    let n_layers = sizes.len() - 1;
    let layers_t = |params: &[Vec<f32>]| -> Result<Vec<(Tensor, Tensor)>, ModelError> {
        (0..n_layers)
            .map(|l| {
                Ok((
                    Tensor::from_slice(&params[2 * l], shapes[2 * l].as_slice(), &dev)
                        .map_err(terr)?,
                    Tensor::from_slice(&params[2 * l + 1], shapes[2 * l + 1].as_slice(), &dev)
                        .map_err(terr)?,
                ))
            })
            .collect()
    };

    let steps_per_epoch = train_rows.div_ceil(cfg.batch);
    let total_steps = steps_per_epoch * cfg.epochs;
    let mut step = 0usize;
    let mut train_curve = Vec::with_capacity(cfg.epochs);
    let mut val_curve = Vec::with_capacity(cfg.epochs);
    let mut bx: Vec<f32> = Vec::with_capacity(cfg.batch * in_dim);
    let mut by: Vec<f32> = Vec::with_capacity(cfg.batch * act_dim);
    let started = Instant::now();
    let mut rows_seen = 0usize;
    let mut order: Vec<usize> = (0..src.shards()).collect();
    for epoch in 0..cfg.epochs {
        rng.shuffle(&mut order);
        let (mut loss_sum, mut loss_n) = (0f64, 0usize);
        // windows of shards that fit the budget
        let mut w0 = 0;
        while w0 < order.len() {
            let mut w1 = w0;
            let mut rows = 0;
            while w1 < order.len()
                && (w1 == w0 || rows + shard_rows[order[w1]] <= loader.budget_rows)
            {
                rows += shard_rows[order[w1]];
                w1 += 1;
            }
            let window: Vec<(usize, std::sync::Arc<Rows>)> = order[w0..w1]
                .iter()
                .map(|&s| loader.get(s).map(|r| (s, r)))
                .collect::<Result<_, _>>()?;
            w0 = w1;
            let mut idx: Vec<(u32, u32)> = Vec::new();
            for (k, (s, r)) in window.iter().enumerate() {
                for i in 0..r.len() {
                    if !is_validation(*s, r.episode[i], seed, cfg.val_fraction) {
                        idx.push((k as u32, i as u32));
                    }
                }
            }
            rng.shuffle(&mut idx);
            for chunk in idx.chunks(cfg.batch) {
                bx.clear();
                by.clear();
                for &(k, i) in chunk {
                    let r = &window[k as usize].1;
                    let i = i as usize;
                    let xr = &r.x[i * in_dim..(i + 1) * in_dim];
                    bx.extend(
                        xr.iter()
                            .zip(&x_mean)
                            .zip(&x_std)
                            .map(|((v, m), s)| (v - m) / s),
                    );
                    by.extend_from_slice(&r.y[i * act_dim..(i + 1) * act_dim]);
                    let row = bx.len() - in_dim;
                    for (cols, sd) in &noise {
                        for v in &mut bx[row + cols.start..row + cols.end] {
                            *v += (sd * noise_rng.normal()) as f32;
                        }
                    }
                }
                let n = chunk.len();
                let lr = cfg.lr_at(step, total_steps);
                // the step on the threads `cores` picks for it
                let mut one = || -> Result<f32, ModelError> {
                    // two halves of the minibatch, on two threads where the step has them: the gradient of a
                    // mean is the rows-weighted mean of the halves' gradients. Always split, so the result does
                    // not depend on how many cores the worker lends the step.
                    let h = if n >= 2 * SPLIT_MIN_ROWS { n / 2 } else { n };
                    let vars: Vec<Var> = params
                        .iter()
                        .zip(&shapes)
                        .map(|(p, sh)| Var::from_slice(p, sh.as_slice(), &dev))
                        .collect::<candle_core::Result<_>>()
                        .map_err(terr)?;
                    let (a, b) = rayon::join(
                        || batch_grads(&vars, &bx[..h * in_dim], &by[..h * act_dim], h),
                        || {
                            (h < n).then(|| {
                                batch_grads(&vars, &bx[h * in_dim..], &by[h * act_dim..], n - h)
                            })
                        },
                    );
                    let (mut mse, mut grads) = a.map_err(terr)?;
                    if let Some(b) = b {
                        let (mb, gb) = b.map_err(terr)?;
                        let (wa, wb) = (h as f32 / n as f32, (n - h) as f32 / n as f32);
                        mse = mse * wa + mb * wb;
                        for (ga, gb) in grads.iter_mut().zip(&gb) {
                            for (u, v) in ga.iter_mut().zip(gb) {
                                *u = *u * wa + v * wb;
                            }
                        }
                    }
                    if !mse.is_finite() {
                        return Err(ModelError::NonFinite("BC training loss"));
                    }
                    opt.step(&mut params, &grads, lr);
                    Ok(mse)
                };
                let mse = crate::cores::step(cores, &mut one)?;
                loss_sum += mse as f64 * n as f64;
                loss_n += n;
                step += 1;
                rows_seen += n;
            }
        }
        let train_loss = loss_sum / loss_n.max(1) as f64;
        let val_loss = validation_loss(
            &mut loader,
            &layers_t(&params)?,
            (&x_mean, &x_std),
            (in_dim, act_dim),
            seed,
            cfg,
        )?;
        train_curve.push(train_loss);
        val_curve.push(val_loss);
        let rows_per_s = rows_seen as f64 / started.elapsed().as_secs_f64().max(1e-9);
        let p = BcProgress {
            epoch: epoch + 1,
            epochs: cfg.epochs,
            train_loss,
            val_loss,
            rows_per_s,
        };
        if !progress(&p) {
            return Err(ModelError::Cancelled(epoch));
        }
    }
    let rows_per_s = rows_seen as f64 / started.elapsed().as_secs_f64().max(1e-9);
    let policy = BcPolicy {
        layers: layers_t(&params)?,
        x_mean,
        x_std,
        log_sigma: params[2 * n_layers].clone(),
        meta,
    };
    Ok(BcResult {
        policy,
        train_curve,
        val_curve,
        train_rows,
        val_rows,
        rows_per_s,
        streamed,
    })
}

/// A minibatch is split in two halves (see [`batch_grads`]) from this many rows per half.
const SPLIT_MIN_ROWS: usize = 32;

/// The MSE of `n` rows and the gradient, per parameter tensor `vars` (layers' weight and bias, then log sigma), of the
/// step's loss: the MSE on the clean expert action plus log sigma's likelihood of the (detached) residual, both
/// means over the rows.
fn batch_grads(
    vars: &[Var],
    x: &[f32],
    y: &[f32],
    n: usize,
) -> candle_core::Result<(f32, Vec<Vec<f32>>)> {
    let dev = Device::Cpu;
    let n_layers = (vars.len() - 1) / 2;
    let xt = Tensor::from_slice(x, (n, x.len() / n), &dev)?;
    let yt = Tensor::from_slice(y, (n, y.len() / n), &dev)?;
    let lt: Vec<(Tensor, Tensor)> = vars[..2 * n_layers]
        .chunks(2)
        .map(|wb| (wb[0].as_tensor().clone(), wb[1].as_tensor().clone()))
        .collect();
    let ones = Tensor::ones((n, 1), DType::F32, &dev)?;
    let mean = forward_train(&lt, &xt, &ones)?;
    let err = (&mean - &yt)?;
    let mse = err.sqr()?.mean_all()?;
    // sigma's likelihood of the (detached) residual: 0.5 r^2 e^{-2 ls} + ls
    let r2 = err.detach().sqr()?;
    let ls = vars[2 * n_layers].as_tensor();
    let inv = ls.affine(-2.0, 0.0)?.exp()?;
    let nll = (r2.broadcast_mul(&inv)?.affine(0.5, 0.0)?.broadcast_add(ls))?.mean_all()?;
    let store = (&mse + nll)?.backward()?;
    let grads = vars
        .iter()
        .map(|v| match store.get(v) {
            Some(g) => g.flatten_all()?.to_vec1::<f32>(),
            None => Ok(vec![0f32; v.elem_count()]),
        })
        .collect::<candle_core::Result<_>>()?;
    Ok((mse.to_scalar::<f32>()?, grads))
}

/// PyTorch's AdamW with candle-nn's defaults (betas 0.9 / 0.999, eps 1e-8, decoupled weight decay on every
/// tensor), over the flat parameter tensors in place: one pass per tensor and step, where candle-nn's `AdamW`
/// makes fourteen tensor operations, each a new buffer, per tensor (most of a step's time at these sizes).
struct FusedAdamW {
    weight_decay: f64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    t: i32,
}

impl FusedAdamW {
    fn new(params: &[Vec<f32>], weight_decay: f64) -> FusedAdamW {
        FusedAdamW {
            weight_decay,
            m: params.iter().map(|p| vec![0.0; p.len()]).collect(),
            v: params.iter().map(|p| vec![0.0; p.len()]).collect(),
            t: 0,
        }
    }

    fn step(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], lr: f64) {
        const B1: f64 = 0.9;
        const B2: f64 = 0.999;
        const EPS: f32 = 1e-8;
        self.t += 1;
        let scale_m = (1.0 / (1.0 - B1.powi(self.t))) as f32;
        let scale_v = (1.0 / (1.0 - B2.powi(self.t))) as f32;
        let decay = (1.0 - lr * self.weight_decay) as f32;
        let (b1, b2, lr) = (B1 as f32, B2 as f32, lr as f32);
        for ((p, g), (m, v)) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = *m * b1 + g * (1.0 - b1);
                *v = *v * b2 + g * g * (1.0 - b2);
                let step = (*m * scale_m) / ((*v * scale_v).sqrt() + EPS);
                *p = *p * decay - step * lr;
            }
        }
    }
}

fn validation_loss(
    loader: &mut Loader,
    layers: &[(Tensor, Tensor)],
    (x_mean, x_std): (&[f32], &[f32]),
    (in_dim, act_dim): (usize, usize),
    seed: u64,
    cfg: &BcConfig,
) -> Result<f64, ModelError> {
    if cfg.val_fraction == 0.0 {
        return Ok(f64::NAN);
    }
    let (mut sum, mut n) = (0f64, 0usize);
    let mut bx = Vec::new();
    let mut by = Vec::new();
    for s in 0..loader.cache.len() {
        let r = loader.get(s)?;
        bx.clear();
        by.clear();
        let mut rows = 0;
        for i in 0..r.len() {
            if is_validation(s, r.episode[i], seed, cfg.val_fraction) {
                let xr = &r.x[i * in_dim..(i + 1) * in_dim];
                bx.extend(
                    xr.iter()
                        .zip(x_mean)
                        .zip(x_std)
                        .map(|((v, m), s)| (v - m) / s),
                );
                by.extend_from_slice(&r.y[i * act_dim..(i + 1) * act_dim]);
                rows += 1;
            }
        }
        if rows == 0 {
            continue;
        }
        let se = (|| -> candle_core::Result<f32> {
            let xt = Tensor::from_slice(&bx, (rows, in_dim), &Device::Cpu)?;
            let yt = Tensor::from_slice(&by, (rows, act_dim), &Device::Cpu)?;
            let m = forward(layers, &xt)?;
            (m - yt)?
                .sqr()?
                .sum(D::Minus1)?
                .sum_all()?
                .to_dtype(DType::F32)?
                .to_scalar()
        })()
        .map_err(terr)?;
        sum += se as f64;
        n += rows * act_dim;
    }
    Ok(if n == 0 { f64::NAN } else { sum / n as f64 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_blind_row_is_the_context_then_the_proprioception_and_round_trips_its_metadata() {
        let f = Features::Proprio { context_dim: 4 };
        assert_eq!(f.in_dim(), 4 + PROPRIO_DIM);
        let obs: Vec<f32> = (0..54).map(|i| i as f32).collect();
        let mut out = Vec::new();
        f.push_row(None, &obs, &[9.0, 8.0, 7.0, 6.0], &mut out)
            .unwrap();
        assert_eq!(&out[..4], &[9.0, 8.0, 7.0, 6.0]);
        assert_eq!(&out[4..], &obs[..PROPRIO_DIM]);
        assert_eq!(Features::from_meta(&f.to_meta()).unwrap(), f);
        let err = f
            .push_row(None, &obs[..10], &[0.0; 4], &mut out)
            .unwrap_err();
        assert!(err.to_string().contains("proprioception row"), "{err}");
    }

    #[test]
    fn visible_rows_are_q_the_object_dofs_the_tcp_the_velocities_then_the_goal_errors_if_asked_then_the_context()
     {
        let obs: Vec<f32> = (0..54).map(|i| i as f32).collect();
        let visible = || (0..9).chain(18..33).chain(48..51).chain(9..18);
        let cases: [(Features, Vec<usize>); 3] = [
            (
                Features::VisibleState { context_dim: 2 },
                visible().collect(),
            ),
            (
                Features::VisibleGoals { context_dim: 2 },
                visible().chain(33..48).collect(),
            ),
            // the rebuilt observation, as the state input reads the true one
            (
                Features::EstimatedState {
                    obs_dim: 54,
                    context_dim: 2,
                    cameras: 2,
                    dim: 27,
                },
                (0..54).collect(),
            ),
        ];
        for (f, cols) in cases {
            let mut out = Vec::new();
            f.push_row(None, &obs, &[-1.0, -2.0], &mut out).unwrap();
            let want: Vec<f32> = cols.iter().map(|&i| i as f32).chain([-1.0, -2.0]).collect();
            assert_eq!(out, want, "{f:?}");
            assert_eq!(f.in_dim(), want.len(), "{f:?}");
            assert_eq!(Features::from_meta(&f.to_meta()).unwrap(), f);
        }
    }

    /// A synthetic mapping y = tanh(A x) split over shards of whole episodes.
    struct Synthetic {
        shards: usize,
        rows: usize,
        a: Vec<f32>,
    }
    const IN: usize = 12;
    const ACT: usize = 3;

    impl RowSource for Synthetic {
        fn shards(&self) -> usize {
            self.shards
        }
        fn load(&self, s: usize) -> Result<Rows, ModelError> {
            let mut rng = Rng::new(100 + s as u64);
            let mut r = Rows::default();
            for i in 0..self.rows {
                let x: Vec<f32> = (0..IN).map(|_| rng.range(-2.0, 2.0) as f32).collect();
                for k in 0..ACT {
                    let z: f32 = (0..IN).map(|j| self.a[k * IN + j] * x[j]).sum();
                    r.y.push(z.tanh());
                }
                r.x.extend(x);
                r.episode.push((i / 10) as u32);
            }
            Ok(r)
        }
    }

    fn synthetic() -> Synthetic {
        let mut rng = Rng::new(7);
        Synthetic {
            shards: 6,
            rows: 400,
            a: (0..IN * ACT).map(|_| rng.range(-0.5, 0.5) as f32).collect(),
        }
    }

    fn cfg() -> BcConfig {
        BcConfig {
            hidden: vec![64, 64],
            epochs: 30,
            batch: 64,
            lr: 3e-3,
            val_fraction: 0.2,
            ..BcConfig::default()
        }
    }

    /// Every minibatch goes through the `Cores` it is given, and one that runs them where they are called trains
    /// exactly what `train_bc` does.
    #[test]
    fn each_minibatch_runs_on_the_cores_it_is_given() {
        struct Counting(std::sync::atomic::AtomicUsize);
        impl Cores for Counting {
            fn run(&self, step: &mut (dyn FnMut() + Send)) {
                self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                step()
            }
        }
        let src = synthetic();
        let c = BcConfig { epochs: 3, ..cfg() };
        let counting = Counting(Default::default());
        let (m, none) = (BTreeMap::new(), &mut |_: &BcProgress| true);
        let lent = train_bc_on(&c, IN, ACT, &src, 1, m.clone(), &counting, none).unwrap();
        let plain = train_bc(&c, IN, ACT, &src, 1, m, &mut |_| true).unwrap();
        let per_epoch = lent.train_rows.div_ceil(c.batch);
        assert!(counting.0.into_inner() >= 3 * per_epoch);
        assert_eq!(lent.train_curve, plain.train_curve);
        assert_eq!(lent.val_curve, plain.val_curve);
    }

    /// A minibatch's halves run on two threads where the step has them, and the policy is the same either way.
    #[test]
    fn the_policy_does_not_depend_on_how_many_threads_its_steps_get() {
        let src = synthetic();
        let c = BcConfig { epochs: 2, ..cfg() };
        let on = |threads: usize| {
            let pool = crate::cores::Fixed::new(threads).unwrap();
            train_bc_on(&c, IN, ACT, &src, 1, BTreeMap::new(), &pool, &mut |_| true).unwrap()
        };
        let (one, two) = (on(1), on(2));
        assert_eq!(one.train_curve, two.train_curve);
        assert_eq!(
            one.policy.to_safetensors().unwrap(),
            two.policy.to_safetensors().unwrap()
        );
    }

    #[test]
    fn fits_a_synthetic_mapping_and_reloads_identically() {
        let src = synthetic();
        let meta = BTreeMap::from([("variant".to_string(), "test".to_string())]);
        let r = train_bc(&cfg(), IN, ACT, &src, 1, meta, &mut |_| true).unwrap();
        let first = r.train_curve[0];
        let last = *r.train_curve.last().unwrap();
        let val = *r.val_curve.last().unwrap();
        // the targets' variance is about 0.2; a fitted MLP gets well under 0.01
        assert!(
            last < 0.01 && val < 0.02,
            "train {first} -> {last}, val {val}"
        );
        assert!(r.val_rows > 0 && r.train_rows > 0 && !r.streamed);
        let bytes = r.policy.to_safetensors().unwrap();
        let p = BcPolicy::from_safetensors(&bytes).unwrap();
        assert_eq!(p.meta()["variant"], "test");
        let rows = src.load(0).unwrap();
        let n = 50;
        let a = r.policy.act(&rows.x[..n * IN], n).unwrap();
        let b = p.act(&rows.x[..n * IN], n).unwrap();
        assert_eq!(a, b, "a reloaded policy acts identically");
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    /// The synthetic source with its first `.1` columns marked as embeddings and its first `.2` as state.
    struct Embedded(Synthetic, usize, usize);
    impl RowSource for Embedded {
        fn shards(&self) -> usize {
            self.0.shards()
        }
        fn load(&self, s: usize) -> Result<Rows, ModelError> {
            self.0.load(s)
        }
        fn embedding_columns(&self) -> std::ops::Range<usize> {
            0..self.1
        }
        fn state_columns(&self) -> std::ops::Range<usize> {
            0..self.2
        }
    }

    #[test]
    fn input_noise_perturbs_only_its_own_columns() {
        let quick = BcConfig { epochs: 8, ..cfg() };
        let noisy = BcConfig {
            embedding_noise: 2.0,
            ..quick.clone()
        };
        let state_noisy = BcConfig {
            state_noise: 2.0,
            ..quick.clone()
        };
        let fit = |c: &BcConfig, src: &Embedded| {
            train_bc(c, IN, ACT, src, 1, BTreeMap::new(), &mut |_| true).unwrap()
        };
        let plain = fit(&quick, &Embedded(synthetic(), 0, 0));
        // with no column of its kind marked, the noise changes nothing
        let same = fit(&noisy, &Embedded(synthetic(), 0, IN));
        assert_eq!(same.val_curve, plain.val_curve);
        let same = fit(&state_noisy, &Embedded(synthetic(), IN, 0));
        assert_eq!(same.val_curve, plain.val_curve);
        // every input marked and drowned: the fit is much worse than without noise
        let p = *plain.val_curve.last().unwrap();
        for (c, src) in [
            (&noisy, Embedded(synthetic(), IN, 0)),
            (&state_noisy, Embedded(synthetic(), 0, IN)),
        ] {
            let d = *fit(c, &src).val_curve.last().unwrap();
            assert!(
                d > 3.0 * p,
                "validation MSE {d} with noise against {p} without"
            );
        }
        let bad = BcConfig {
            embedding_noise: -1.0,
            ..quick.clone()
        };
        assert!(bad.validate().unwrap_err().0 == "embedding_noise");
        let bad = BcConfig {
            state_noise: 11.0,
            ..quick
        };
        assert!(bad.validate().unwrap_err().0 == "state_noise");
    }

    #[test]
    fn streaming_beyond_the_budget_matches_in_memory_quality() {
        // 1 MiB holds 16,384 rows of 16 floats: 24,000 rows do not fit and are streamed in windows
        let src = Synthetic {
            rows: 4000,
            ..synthetic()
        };
        let small = BcConfig {
            buffer_mb: 1,
            epochs: 4,
            ..cfg()
        };
        let r = train_bc(&small, IN, ACT, &src, 2, BTreeMap::new(), &mut |_| true).unwrap();
        assert!(r.streamed);
        assert!(*r.train_curve.last().unwrap() < 0.01, "{:?}", r.train_curve);
        let deterministic =
            train_bc(&small, IN, ACT, &src, 2, BTreeMap::new(), &mut |_| true).unwrap();
        assert_eq!(
            r.train_curve, deterministic.train_curve,
            "same seed, same run"
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        let mut c = cfg();
        c.hidden = vec![];
        assert_eq!(c.validate().unwrap_err().0, "hidden");
        c = cfg();
        c.lr = 0.0;
        assert_eq!(c.validate().unwrap_err().0, "lr");
        let err = BcPolicy::from_safetensors(b"nonsense")
            .unwrap_err()
            .to_string();
        assert!(err.contains("safetensors"), "{err}");
        let r = train_bc(
            &cfg(),
            IN + 1,
            ACT,
            &synthetic(),
            1,
            BTreeMap::new(),
            &mut |_| true,
        );
        assert!(r.err().unwrap().to_string().contains("shard 0"));
    }

    #[test]
    fn the_fused_adamw_steps_as_candle_nn_adamw_does() {
        use candle_nn::{AdamW, Optimizer, ParamsAdamW};
        let dev = Device::Cpu;
        let mut rng = Rng::new(3);
        let mut params: Vec<Vec<f32>> = vec![
            (0..12).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
            (0..3).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
        ];
        let vars: Vec<Var> = params
            .iter()
            .map(|p| Var::from_slice(p, p.len(), &dev).unwrap())
            .collect();
        let wd = 0.01;
        let mut theirs = AdamW::new(
            vars.clone(),
            ParamsAdamW {
                lr: 1.0,
                weight_decay: wd,
                ..ParamsAdamW::default()
            },
        )
        .unwrap();
        let mut ours = FusedAdamW::new(&params, wd);
        for (t, lr) in [(0usize, 1e-2), (1, 3e-3), (2, 1e-3)] {
            // a loss whose gradient differs per step: sum (p - t)^2 x c
            let loss = vars
                .iter()
                .map(|v| {
                    v.as_tensor()
                        .affine(1.0, -(t as f64))
                        .unwrap()
                        .sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                })
                .reduce(|a, b| (a + b).unwrap())
                .unwrap();
            let store = loss.backward().unwrap();
            let grads: Vec<Vec<f32>> = vars
                .iter()
                .map(|v| store.get(v).unwrap().to_vec1::<f32>().unwrap())
                .collect();
            theirs.set_learning_rate(lr);
            theirs.step(&store).unwrap();
            ours.step(&mut params, &grads, lr);
            for (v, p) in vars.iter().zip(&params) {
                for (a, b) in v.as_tensor().to_vec1::<f32>().unwrap().iter().zip(p) {
                    assert!((a - b).abs() < 1e-6, "step {t}: candle-nn {a}, fused {b}");
                }
            }
        }
    }

    #[test]
    fn lr_schedule_warms_up_and_decays() {
        let c = BcConfig {
            warmup: 0.1,
            ..cfg()
        };
        assert!(c.lr_at(0, 100) < c.lr_at(9, 100));
        assert!((c.lr_at(10, 100) - c.lr).abs() < 1e-9);
        assert!((c.lr_at(100, 100) - c.lr * c.final_lr_frac).abs() < 1e-9);
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    struct Wide(usize);
    impl RowSource for Wide {
        fn shards(&self) -> usize {
            4
        }
        fn load(&self, s: usize) -> Result<Rows, ModelError> {
            let mut rng = Rng::new(s as u64);
            let n = 5000;
            Ok(Rows {
                x: (0..n * self.0)
                    .map(|_| rng.range(-1.0, 1.0) as f32)
                    .collect(),
                y: (0..n * 9).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
                episode: (0..n).map(|i| (i / 50) as u32).collect(),
            })
        }
    }

    /// Rows per second of BC training at the Sim-10 visual shape (2 x 256 + 43 + 18 inputs) per width and batch
    /// size, in as many threads as rayon is given (a lone `train_bc` job borrows the idle slots' cores):
    /// `RAYON_NUM_THREADS=1 cargo test --release -p cacti-models --lib bcnet::speed -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn rows_per_second() {
        for width in [256, 512, 1024] {
            for batch in [256, 1024] {
                let cfg = BcConfig {
                    hidden: vec![width, width],
                    epochs: 2,
                    batch,
                    ..BcConfig::default()
                };
                let r =
                    train_bc(&cfg, 573, 9, &Wide(573), 0, BTreeMap::new(), &mut |_| true).unwrap();
                println!(
                    "MLP {width}-{width}, batch {batch}: {:.0} rows/s",
                    r.rows_per_s
                );
            }
        }
    }
}
