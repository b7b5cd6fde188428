//! The training loop: rows loaded (in memory up to `buffer_mb`, streamed in shuffled windows beyond), shuffled
//! minibatches through the two halves of each step, AdamW, warm-up then cosine decay, the validation loss.

use super::optim::FusedAdamW;
use super::policy::{BcPolicy, forward, forward_train};
use super::rows::{RowSource, Rows, is_validation};
use super::{BcConfig, terr};
use crate::cores::{Cores, InPlace};
use crate::error::ModelError;
use crate::rng::{Rng, mix};
use candle_core::{D, DType, Device, Tensor, Var};
use std::collections::BTreeMap;
use std::time::Instant;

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

/// Rows held for a pass: shards cached while they fit the budget, reloaded beyond it.
pub(super) struct Loader<'a> {
    src: &'a dyn RowSource,
    cache: Vec<Option<std::sync::Arc<Rows>>>,
    budget_rows: usize,
    cached_rows: usize,
}

impl Loader<'_> {
    pub(super) fn get(&mut self, s: usize) -> Result<std::sync::Arc<Rows>, ModelError> {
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

pub(super) fn check_rows(
    r: &Rows,
    s: usize,
    in_dim: usize,
    act_dim: usize,
) -> Result<(), ModelError> {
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
    // the columns a row's camera dropout zeroes (standardized: their training mean)
    let dropped = if cfg.camera_dropout > 0.0 {
        clip(src.embedding_columns())
    } else {
        0..0
    };
    let (mut params, shapes) = init_mlp(cfg, in_dim, act_dim, &mut rng);
    let mut opt = FusedAdamW::new(&params, cfg.weight_decay);
    let n_layers = cfg.hidden.len() + 1;
    let layers_t = |params: &[Vec<f32>]| layers_of(params, &shapes);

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
                    if !dropped.is_empty() && noise_rng.uniform() < cfg.camera_dropout {
                        bx[row + dropped.start..row + dropped.end].fill(0.0);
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
pub(super) const SPLIT_MIN_ROWS: usize = 32;

/// The MSE of `n` rows and the gradient, per parameter tensor `vars` (layers' weight and bias, then log sigma), of the
/// step's loss: the MSE on the clean expert action plus log sigma's likelihood of the (detached) residual, both
/// means over the rows.
pub(super) fn batch_grads(
    vars: &[Var],
    x: &[f32],
    y: &[f32],
    n: usize,
) -> candle_core::Result<(f32, Vec<Vec<f32>>)> {
    let dev = Device::Cpu;
    let xt = Tensor::from_slice(x, (n, x.len() / n), &dev)?;
    let yt = Tensor::from_slice(y, (n, y.len() / n), &dev)?;
    let (mse, loss) = step_loss(vars, &xt, &yt)?;
    let store = loss.backward()?;
    let grads = vars
        .iter()
        .map(|v| match store.get(v) {
            Some(g) => g.flatten_all()?.to_vec1::<f32>(),
            None => Ok(vec![0f32; v.elem_count()]),
        })
        .collect::<candle_core::Result<_>>()?;
    Ok((mse.to_scalar::<f32>()?, grads))
}

/// The MLP's parameters, flat per tensor, initialised as torch's Linear (uniform +-1/sqrt(fan_in); the last layer
/// scaled by 0.1): (weight [in, out], bias [out]) per layer, then log sigma; and their shapes.
pub(super) fn init_mlp(
    cfg: &BcConfig,
    in_dim: usize,
    act_dim: usize,
    rng: &mut Rng,
) -> (Vec<Vec<f32>>, Vec<Vec<usize>>) {
    let mut sizes = vec![in_dim];
    sizes.extend(&cfg.hidden);
    sizes.push(act_dim);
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
    (params, shapes)
}

/// The layers' (weight, bias) tensors of flat MLP parameters ([`init_mlp`]'s layout; log sigma, last, left out).
pub(super) fn layers_of(
    params: &[Vec<f32>],
    shapes: &[Vec<usize>],
) -> Result<Vec<(Tensor, Tensor)>, ModelError> {
    let dev = Device::Cpu;
    (0..(params.len() - 1) / 2)
        .map(|l| {
            Ok((
                Tensor::from_slice(&params[2 * l], shapes[2 * l].as_slice(), &dev).map_err(terr)?,
                Tensor::from_slice(&params[2 * l + 1], shapes[2 * l + 1].as_slice(), &dev)
                    .map_err(terr)?,
            ))
        })
        .collect()
}

/// A step's loss on normalised rows `xt` and clean actions `yt`, for the MLP `vars` ([`init_mlp`]'s layout): (the
/// MSE, the MSE plus log sigma's likelihood of the detached residual), both means over the rows.
pub(super) fn step_loss(
    vars: &[Var],
    xt: &Tensor,
    yt: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let n_layers = (vars.len() - 1) / 2;
    let lt: Vec<(Tensor, Tensor)> = vars[..2 * n_layers]
        .chunks(2)
        .map(|wb| (wb[0].as_tensor().clone(), wb[1].as_tensor().clone()))
        .collect();
    let ones = Tensor::ones((xt.dim(0)?, 1), DType::F32, xt.device())?;
    let mean = forward_train(&lt, xt, &ones)?;
    let err = (&mean - yt)?;
    let mse = err.sqr()?.mean_all()?;
    // sigma's likelihood of the (detached) residual: 0.5 r^2 e^{-2 ls} + ls
    let r2 = err.detach().sqr()?;
    let ls = vars[2 * n_layers].as_tensor();
    let inv = ls.affine(-2.0, 0.0)?.exp()?;
    let nll = (r2.broadcast_mul(&inv)?.affine(0.5, 0.0)?.broadcast_add(ls))?.mean_all()?;
    let loss = (&mse + nll)?;
    Ok((mse, loss))
}

/// The summed squared error of the MLP `layers`' mean on normalised rows `xt` against the actions `yt`.
pub(super) fn squared_error(
    layers: &[(Tensor, Tensor)],
    xt: &Tensor,
    yt: &Tensor,
) -> candle_core::Result<f32> {
    (forward(layers, xt)? - yt)?
        .sqr()?
        .sum(D::Minus1)?
        .sum_all()?
        .to_dtype(DType::F32)?
        .to_scalar()
}

pub(super) fn validation_loss(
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
            squared_error(layers, &xt, &yt)
        })()
        .map_err(terr)?;
        sum += se as f64;
        n += rows * act_dim;
    }
    Ok(if n == 0 { f64::NAN } else { sum / n as f64 })
}
