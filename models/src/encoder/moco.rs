//! MoCo v2 on candle: a query encoder with trainable batch norm (our own layer: batch statistics per group of
//! the batch, running statistics kept for the frozen encoder) and our own 3x3 stride-2 max pool (candle's has no
//! backward pass), a momentum key encoder fed a shuffled batch (shuffle BN, as MoCo does across GPUs), a queue
//! of negatives, InfoNCE with temperature, an MLP head d -> d -> proj_dim, the MoCo v2 augmentations and SGD
//! with momentum, weight decay and a cosine schedule.

use super::arch::{ConvDesc, Layers, Pool, Topology, Unit};
use super::augment::{AugParams, augment};
use super::{Arch, Encoder};
use crate::cores::{Cores, InPlace};
use crate::error::ModelError;
use crate::rng::{Rng, mix};
use candle_core::{DType, Device, Tensor, Var};
use rayon::prelude::*;
use std::time::Instant;

pub use cacti_core::learn::MocoConfig;

/// The augmentation parameters of a MoCo recipe.
fn aug_params(cfg: &MocoConfig) -> AugParams {
    AugParams {
        res: cfg.input,
        crop_scale: cfg.crop_scale,
        jitter: cfg.jitter,
        jitter_p: cfg.jitter_p,
        grayscale_p: cfg.grayscale_p,
        blur_p: cfg.blur_p,
        flip_p: cfg.flip_p,
    }
}

/// A set of training images, u8 RGB NHWC.
#[derive(Clone, Debug)]
pub struct FrameSet {
    pub images: Vec<u8>,
    pub n: usize,
    pub h: usize,
    pub w: usize,
    /// Empty, or for every image its twin: the same scene under another look. Then the two views of a sample
    /// (query and key) come one from each (which one is drawn per sample), so the positives differ in colours,
    /// textures and light as well as by the usual augmentations, and the features learn to ignore the looks.
    pub twins: Vec<u8>,
    /// Empty, or for every image `target_dim` floats (the simulator's state at that frame): then the encoder is
    /// trained supervised instead, a head regressing the standardized targets from its features (mean squared
    /// error, constant dimensions left out), so that features must carry the scene's state whatever its looks.
    pub targets: Vec<f32>,
    pub target_dim: usize,
}

impl FrameSet {
    pub fn new(images: Vec<u8>, n: usize, h: usize, w: usize) -> FrameSet {
        FrameSet {
            images,
            n,
            h,
            w,
            twins: Vec::new(),
            targets: Vec::new(),
            target_dim: 0,
        }
    }
}

/// A target dimension whose standard deviation over the frames is below this (in the simulator's units: a
/// millimetre, a milliradian) counts as constant: it is physics jitter that no frame shows (a kettle settling by
/// 0.1 mm), and standardized to unit variance it would be pure noise in the loss, with spikes of hundreds where
/// the robot bumps the object once.
pub const CONSTANT_BELOW: f64 = 1e-3;

/// Per-dimension standardization of a supervised frame set's targets: (standardized targets, weight per
/// dimension: 1, or 0 where the target is constant over the set, [`CONSTANT_BELOW`]).
fn standardize(t: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (t.len() / dim).max(1) as f64;
    let mut mean = vec![0f64; dim];
    for row in t.chunks_exact(dim) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += x as f64 / n;
        }
    }
    let mut var = vec![0f64; dim];
    for row in t.chunks_exact(dim) {
        for ((v, &x), m) in var.iter_mut().zip(row).zip(&mean) {
            *v += (x as f64 - m).powi(2) / n;
        }
    }
    let sd: Vec<f64> = var.iter().map(|v| v.sqrt()).collect();
    let weights: Vec<f32> = sd
        .iter()
        .map(|&s| if s > CONSTANT_BELOW { 1.0 } else { 0.0 })
        .collect();
    let out = t
        .chunks_exact(dim)
        .flat_map(|row| {
            row.iter()
                .zip(&mean)
                .zip(&sd)
                .map(|((&x, m), s)| {
                    if *s > CONSTANT_BELOW {
                        ((x as f64 - m) / s) as f32
                    } else {
                        0.0
                    }
                })
                .collect::<Vec<_>>()
        })
        .collect();
    (out, weights)
}

/// Reported every few steps.
#[derive(Clone, Debug)]
pub struct MocoProgress {
    /// 0-based epoch
    pub epoch: usize,
    pub epochs: usize,
    /// steps done so far (all epochs)
    pub step: usize,
    /// total steps
    pub steps: usize,
    /// mean loss of the steps since the last report
    pub loss: f64,
    /// images per second so far (each image is two augmented views)
    pub img_per_s: f64,
}

#[derive(Debug)]
pub struct MocoResult {
    /// the query encoder, frozen (batch norm with its running statistics)
    pub encoder: Encoder,
    /// its checkpoint ([`Encoder::to_safetensors`])
    pub checkpoint: Vec<u8>,
    /// mean InfoNCE loss of each epoch
    pub epoch_losses: Vec<f64>,
    pub img_per_s: f64,
    pub steps: usize,
}

const BN_MOMENTUM: f32 = 0.1;
const REPORT_EVERY: usize = 5;

/// Batch statistics of one batch norm: (spec index of its conv, mean, unbiased variance), per channel.
type BnStats = Vec<(usize, Tensor, Tensor)>;

fn bn_train(
    y: &Tensor,
    c: &ConvDesc,
    p: &[Tensor],
    groups: usize,
    stats: &mut BnStats,
) -> candle_core::Result<Tensor> {
    let (n, ch, h, w) = y.dims4()?;
    // As rows of one (image, channel) each: every reduction and broadcast below runs along the contiguous
    // positions (candle's fast path), or over the small (group, image, channel) table. Per-channel statistics
    // over the whole (images, positions) block as one strided reduction, and the per-channel broadcasts whose
    // backward passes are such reductions too, took about half of an encoder training step.
    let rows = y.reshape((n * ch, h * w))?;
    let per_row = |t: &Tensor| -> candle_core::Result<Tensor> {
        t.broadcast_as((groups, n / groups, ch))?
            .reshape((n * ch, 1))
    };
    // a group's mean over its images and positions: the mean over the positions, then over the images
    let stat = |t: &Tensor| -> candle_core::Result<Tensor> {
        t.mean_keepdim(1)?
            .reshape((groups, n / groups, ch))?
            .mean_keepdim(1)
    };
    let mean = stat(&rows)?;
    let d = rows.broadcast_sub(&per_row(&mean)?)?;
    let var = stat(&d.sqr()?)?;
    let inv = var
        .affine(1.0, super::arch::BN_EPS as f64)?
        .sqrt()?
        .recip()?;
    let gamma = p[c.first + 1].reshape((1, 1, ch))?;
    let beta = p[c.first + 2].reshape((1, 1, ch))?;
    let out = d
        .broadcast_mul(&per_row(&inv.broadcast_mul(&gamma)?)?)?
        .broadcast_add(&per_row(&beta)?)?
        .reshape((n, ch, h, w))?;
    let cnt = ((n / groups) * h * w) as f64;
    let unbiased = if cnt > 1.0 { cnt / (cnt - 1.0) } else { 1.0 };
    stats.push((
        c.first,
        mean.detach().mean(0)?.flatten_all()?,
        (var.detach().mean(0)?.flatten_all()? * unbiased)?,
    ));
    Ok(out)
}

fn conv_bn(
    x: &Tensor,
    c: &ConvDesc,
    p: &[Tensor],
    groups: usize,
    relu: bool,
    stats: &mut BnStats,
) -> candle_core::Result<Tensor> {
    let y = x.conv2d(&p[c.first], c.pad, c.stride, 1, 1)?;
    let y = bn_train(&y, c, p, groups, stats)?;
    if relu { y.relu() } else { Ok(y) }
}

/// 3x3 stride-2 max pool with padding 1 on non-negative input (after ReLU, so zero padding never wins),
/// separable, from narrow/reshape/maximum so that it has a backward pass.
pub(super) fn maxpool3s2(x: &Tensor) -> candle_core::Result<Tensor> {
    let pool = |x: &Tensor, dim: usize| -> candle_core::Result<Tensor> {
        let len = x.dim(dim)?;
        let out = (len - 1) / 2 + 1;
        let xp = x.pad_with_zeros(dim, 1, 2 * (out + 1) - 1 - len)?;
        let mut shape = xp.dims().to_vec();
        shape[dim] = out + 1;
        shape.insert(dim + 1, 2);
        let r = xp.reshape(shape)?;
        let even = r.narrow(dim + 1, 0, 1)?.squeeze(dim + 1)?;
        let odd = r.narrow(dim + 1, 1, 1)?.squeeze(dim + 1)?;
        let a = even.narrow(dim, 0, out)?;
        let b = odd.narrow(dim, 0, out)?;
        let c = even.narrow(dim, 1, out)?;
        a.maximum(&b)?.maximum(&c)
    };
    let x = pool(x, 2)?;
    pool(&x, 3)
}

fn backbone(
    topo: &Topology,
    p: &[Tensor],
    x: &Tensor,
    groups: usize,
    stats: &mut BnStats,
) -> candle_core::Result<Tensor> {
    let mut x = conv_bn(x, &topo.stem, p, groups, true, stats)?;
    if topo.maxpool {
        x = maxpool3s2(&x)?;
    }
    for u in &topo.units {
        x = match u {
            Unit::Plain(c) => conv_bn(&x, c, p, groups, true, stats)?,
            Unit::Linear(c) => conv_bn(&x, c, p, groups, false, stats)?,
            Unit::Residual { c1, c2, down } => {
                let y = conv_bn(&x, c1, p, groups, true, stats)?;
                let y = conv_bn(&y, c2, p, groups, false, stats)?;
                let sc = match down {
                    Some(d) => conv_bn(&x, d, p, groups, false, stats)?,
                    None => x.clone(),
                };
                (y + sc)?.relu()?
            }
            Unit::MbConv { .. } => candle_core::bail!("MBConv blocks have no training path"),
        };
    }
    pool_trainable(&x, topo.pool)
}

/// The trainable architectures' pools on `[b, c, h, w]` (the grid pools are the frozen encoders' readouts only).
pub(super) fn pool_trainable(x: &Tensor, pool: Pool) -> candle_core::Result<Tensor> {
    match pool {
        Pool::Average => x.mean((2, 3)),
        Pool::SpatialSoftmax => spatial_softmax(x),
        Pool::Grid2 | Pool::Grid4 => candle_core::bail!("{pool} has no training path"),
    }
}

/// `[b, c, h, w]` -> `[b, 2c]`: per channel the expected pixel centre (x, then y, in [-1, 1]) under the softmax
/// over positions, all x first (as the inference engine's).
pub(super) fn spatial_softmax(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let sm = candle_nn::ops::softmax(&x.reshape((b, c, h * w))?, 2)?;
    let grid = |n: usize, along_x: bool| -> Vec<f32> {
        (0..h * w)
            .map(|p| {
                let i = if along_x { p % w } else { p / w };
                (2 * i + 1) as f32 / n as f32 - 1.0
            })
            .collect()
    };
    let gx = Tensor::from_vec(grid(w, true), (1, 1, h * w), x.device())?;
    let gy = Tensor::from_vec(grid(h, false), (1, 1, h * w), x.device())?;
    let ex = sm.broadcast_mul(&gx)?.sum(2)?;
    let ey = sm.broadcast_mul(&gy)?.sum(2)?;
    Tensor::cat(&[ex, ey], 1)
}

/// Head d -> d -> proj_dim (ReLU between), then L2 normalisation.
fn head(p: &[Tensor], f: &Tensor) -> candle_core::Result<Tensor> {
    l2norm(&head_raw(p, f)?)
}

fn head_raw(p: &[Tensor], f: &Tensor) -> candle_core::Result<Tensor> {
    let h = f.matmul(&p[0].t()?)?.broadcast_add(&p[1])?.relu()?;
    h.matmul(&p[2].t()?)?.broadcast_add(&p[3])
}

fn l2norm(z: &Tensor) -> candle_core::Result<Tensor> {
    z.broadcast_div(&z.sqr()?.sum_keepdim(1)?.affine(1.0, 1e-12)?.sqrt()?)
}

/// Folds one step's batch statistics into the running BN statistics.
fn update_running(running: &mut [Vec<f32>], stats: BnStats) -> candle_core::Result<()> {
    for (first, mean, var) in stats {
        let mean = mean.to_vec1::<f32>()?;
        let var = var.to_vec1::<f32>()?;
        for (rm, m) in running[first + 3].iter_mut().zip(&mean) {
            *rm = (1.0 - BN_MOMENTUM) * *rm + BN_MOMENTUM * m;
        }
        for (rv, v) in running[first + 4].iter_mut().zip(&var) {
            *rv = (1.0 - BN_MOMENTUM) * *rv + BN_MOMENTUM * v;
        }
    }
    Ok(())
}

fn is_running(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

/// Our errors and candle's inside the training loop (a local type, so that `?` works on both).
enum TrainErr {
    Model(ModelError),
    Candle(candle_core::Error),
}

impl From<ModelError> for TrainErr {
    fn from(e: ModelError) -> Self {
        TrainErr::Model(e)
    }
}

impl From<candle_core::Error> for TrainErr {
    fn from(e: candle_core::Error) -> Self {
        TrainErr::Candle(e)
    }
}

/// Trains MoCo v2 on `frames` and returns the frozen query encoder. Deterministic for a seed given a thread
/// count (augmentations are seeded per (seed, epoch, step, image, view) and do not depend on threads).
pub fn train_moco(
    arch: Arch,
    cfg: &MocoConfig,
    frames: &FrameSet,
    seed: u64,
    progress: &mut dyn FnMut(&MocoProgress) -> bool,
) -> Result<MocoResult, ModelError> {
    train_moco_on(arch, cfg, frames, seed, &InPlace, progress)
}

/// [`train_moco`] with every step run by `cores` (which may move it between thread pools from step to step).
pub fn train_moco_on(
    arch: Arch,
    cfg: &MocoConfig,
    frames: &FrameSet,
    seed: u64,
    cores: &dyn Cores,
    progress: &mut dyn FnMut(&MocoProgress) -> bool,
) -> Result<MocoResult, ModelError> {
    model_result(train(arch, cfg, frames, (seed, None), cores, progress))
}

/// A training's outcome as the crate's error type.
fn model_result(r: Result<MocoResult, TrainErr>) -> Result<MocoResult, ModelError> {
    r.map_err(|e| match e {
        TrainErr::Model(e) => e,
        TrainErr::Candle(e) => ModelError::Train(format!("moco (candle): {e}")),
    })
}

/// [`train_moco_on`] starting from `start`'s backbone (its weights and batch-norm statistics) instead of random
/// weights: fine-tuning, e.g. an out-of-domain encoder continued on in-domain frames. The head starts fresh.
pub fn train_moco_from(
    start: &Encoder,
    cfg: &MocoConfig,
    frames: &FrameSet,
    seed: u64,
    cores: &dyn Cores,
    progress: &mut dyn FnMut(&MocoProgress) -> bool,
) -> Result<MocoResult, ModelError> {
    model_result(train(
        start.arch(),
        cfg,
        frames,
        (seed, Some(start)),
        cores,
        progress,
    ))
}

fn train(
    arch: Arch,
    cfg: &MocoConfig,
    frames: &FrameSet,
    (seed, start): (u64, Option<&Encoder>),
    cores: &dyn Cores,
    progress: &mut dyn FnMut(&MocoProgress) -> bool,
) -> Result<MocoResult, TrainErr> {
    cfg.validate()
        .map_err(|(f, m)| ModelError::MocoConfig(f, m))?;
    if cfg.input < arch.min_input() {
        return Err(TrainErr::Model(ModelError::MocoConfig(
            "input".into(),
            format!("{arch} needs at least {}", arch.min_input()),
        )));
    }
    let fb = frames.h * frames.w * 3;
    let supervised = !frames.targets.is_empty();
    if cfg.head_output && !supervised {
        return Err(TrainErr::Model(ModelError::MocoConfig(
            "head_output".into(),
            "only the supervised encoder (frames with state targets) has a head whose output means something"
                .into(),
        )));
    }
    if supervised
        && (frames.target_dim == 0 || frames.targets.len() != frames.n * frames.target_dim)
    {
        return Err(TrainErr::Model(ModelError::EncoderInput(format!(
            "frame set targets hold {} floats for {} images of {} each",
            frames.targets.len(),
            frames.n,
            frames.target_dim
        ))));
    }
    if !frames.twins.is_empty() && frames.twins.len() != frames.images.len() {
        return Err(TrainErr::Model(ModelError::EncoderInput(format!(
            "frame set twins hold {} bytes for {} of images: one twin per image or none",
            frames.twins.len(),
            frames.images.len()
        ))));
    }
    if frames.n < 2 || frames.h == 0 || frames.w == 0 || frames.images.len() != frames.n * fb {
        return Err(TrainErr::Model(ModelError::EncoderInput(format!(
            "frame set of {} bytes for n={} h={} w={}: needs n >= 2 and n*h*w*3 bytes",
            frames.images.len(),
            frames.n,
            frames.h,
            frames.w
        ))));
    }
    if !arch.trainable() {
        return Err(TrainErr::Model(ModelError::EncoderInput(format!(
            "{arch} embeds frozen here and has no training path (MoCo, supervised)"
        ))));
    }
    let dev = Device::Cpu;
    let topo = arch.topology();
    let ns = topo.spec.len();
    let d = arch.dim();
    // supervised: the head's output is the target vector
    let pd = if supervised {
        frames.target_dim
    } else {
        cfg.proj_dim
    };
    let (targets, target_w) = if supervised {
        standardize(&frames.targets, pd)
    } else {
        (Vec::new(), Vec::new())
    };
    let target_w = Tensor::from_slice(&target_w, (1, target_w.len()), &dev)?;
    let w_sum = target_w.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
    // parameters: backbone (spec order; running statistics kept outside candle), then the head
    let mut init = match start {
        Some(e) => e.backbone_params().to_vec(),
        None => topo.random_params(mix(&[seed, 0x0a11])),
    };
    let mut hrng = Rng::new(mix(&[seed, 0x4ead]));
    let mut uni = |n: usize, fan_in: usize| -> Vec<f32> {
        let b = 1.0 / (fan_in as f64).sqrt();
        (0..n).map(|_| hrng.range(-b, b) as f32).collect()
    };
    let head_init = [
        (uni(d * d, d), vec![d, d]),
        (uni(d, d), vec![d]),
        (uni(pd * d, d), vec![pd, d]),
        (uni(pd, d), vec![pd]),
    ];
    let empty = Tensor::zeros(0, DType::F32, &dev)?;
    let mut qvars: Vec<Option<Var>> = Vec::with_capacity(ns + 4);
    for (i, (name, shape)) in topo.spec.iter().enumerate() {
        if is_running(name) {
            qvars.push(None);
        } else {
            let t = Tensor::from_vec(std::mem::take(&mut init[i]), shape.as_slice(), &dev)?;
            qvars.push(Some(Var::from_tensor(&t)?));
        }
    }
    for (v, s) in head_init {
        qvars.push(Some(Var::from_tensor(&Tensor::from_vec(v, s, &dev)?)?));
    }
    let mut running: Vec<Vec<f32>> = init; // running_mean (0) / running_var (1) stay at their init values
    let mut key: Vec<Tensor> = qvars
        .iter()
        .map(|v| match v {
            Some(v) => v.as_tensor().detach().copy(),
            None => Ok(empty.clone()),
        })
        .collect::<candle_core::Result<_>>()?;
    let mut mom: Vec<Option<Tensor>> = vec![None; qvars.len()];

    let b = cfg.batch.min(frames.n);
    let groups = (1..=cfg.shuffle_bn_groups)
        .rev()
        .find(|g| b % g == 0 && b / g >= 2)
        .unwrap_or(1);
    let per_epoch = (frames.n / b).max(1);
    let total = per_epoch * cfg.epochs;
    let k = cfg.queue;
    let mut qrng = Rng::new(mix(&[seed, 0x0000_9ee0]));
    let mut queue: Vec<f32> = (0..k * pd).map(|_| qrng.normal() as f32).collect();
    for row in queue.chunks_exact_mut(pd) {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|v| *v /= n);
    }
    let mut qptr = 0usize;
    let mut aug = aug_params(cfg);
    if supervised {
        aug.flip_p = 0.0; // a mirrored frame shows another state than its target
    }
    let r = cfg.input;
    let view = 3 * r * r;
    let mut xq = vec![0.0f32; b * view];
    let mut xk = vec![0.0f32; b * view];
    let t0 = Instant::now();
    let mut epoch_losses = Vec::with_capacity(cfg.epochs);
    let mut first_full: Option<usize> = None;
    let mut step = 0usize;
    let mut since = (0.0f64, 0usize);
    for epoch in 0..cfg.epochs {
        let mut erng = Rng::new(mix(&[seed, epoch as u64, 0x0e70c4]));
        let mut order: Vec<usize> = (0..frames.n).collect();
        for i in (1..order.len()).rev() {
            let j = (erng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        let mut esum = 0.0f64;
        for s in 0..per_epoch {
            // one step on the threads `cores` picks for it: the state it mutates is borrowed, nothing is copied
            let mut one = || -> Result<f64, TrainErr> {
                let idx = &order[s * b..((s + 1) * b).min(order.len())];
                // the key batch is written shuffled: sample i's key view sits at slot pos[i]
                let mut pos: Vec<u32> = (0..b as u32).collect();
                let mut prng = Rng::new(mix(&[seed, step as u64, 0x5_4ff1e]));
                for i in (1..b).rev() {
                    let j = (prng.next_u64() % (i as u64 + 1)) as usize;
                    pos.swap(i, j);
                }
                // with twins, a coin per sample says which look is the query's (the key gets the other)
                let swap = |i: usize| mix(&[seed, step as u64, i as u64, 0x7a1]) & 1 == 1;
                let pick = |i: usize, key: bool| -> &[u8] {
                    let k = idx[i];
                    if frames.twins.is_empty() || key == swap(i) {
                        &frames.images[k * fb..(k + 1) * fb]
                    } else {
                        &frames.twins[k * fb..(k + 1) * fb]
                    }
                };
                // one augmented view of sample i: the query's (key = false) or the key's, each from its own stream
                let view_of = |i: usize, key: bool, out: &mut [f32]| {
                    let mut rng = Rng::new(mix(&[seed, step as u64, i as u64, key as u64]));
                    augment(
                        pick(i, key),
                        frames.h,
                        frames.w,
                        &aug,
                        &mut rng,
                        out,
                        &mut Vec::new(),
                    );
                };
                xq.par_chunks_mut(view)
                    .enumerate()
                    .for_each(|(i, out)| view_of(i, false, out));
                let mut inv = vec![0usize; b];
                for (i, &p) in pos.iter().enumerate() {
                    inv[p as usize] = i;
                }
                if !supervised {
                    xk.par_chunks_mut(view)
                        .enumerate()
                        .for_each(|(slot, out)| view_of(inv[slot], true, out));
                }
                let tq = Tensor::from_slice(&xq, (b, 3, r, r), &dev)?;
                let tk = Tensor::from_slice(&xk, (b, 3, r, r), &dev)?;
                let qp: Vec<Tensor> = qvars
                    .iter()
                    .map(|v| {
                        v.as_ref()
                            .map_or_else(|| empty.clone(), |v| v.as_tensor().clone())
                    })
                    .collect();
                let mut stats = Vec::new();
                let fq = backbone(&topo, &qp[..ns], &tq, groups, &mut stats)?;
                // the loss: regression on the targets (supervised), or InfoNCE against the key encoder and the queue
                let (loss, kz) = if supervised {
                    let mut tb = Vec::with_capacity(b * pd);
                    for &i in idx {
                        tb.extend_from_slice(&targets[i * pd..(i + 1) * pd]);
                    }
                    let tt = Tensor::from_slice(&tb, (b, pd), &dev)?;
                    let pred = head_raw(&qp[ns..], &fq)?;
                    let se = (pred - tt)?.sqr()?.broadcast_mul(&target_w)?;
                    ((se.sum_all()? / (b as f64 * w_sum))?, None)
                } else {
                    let q = head(&qp[ns..], &fq)?;
                    let mut kstats = Vec::new();
                    let fk = backbone(&topo, &key[..ns], &tk, groups, &mut kstats)?;
                    let kz = head(&key[ns..], &fk)?;
                    let pos_t = Tensor::from_slice(&pos, b, &dev)?;
                    let kz = kz.index_select(&pos_t, 0)?.detach();
                    let queue_t = Tensor::from_slice(&queue, (k, pd), &dev)?;
                    let lpos = (&q * &kz)?.sum_keepdim(1)?;
                    let lneg = q.matmul(&queue_t.t()?)?;
                    let logits = (Tensor::cat(&[lpos, lneg], 1)? * (1.0 / cfg.temperature))?;
                    let ls = candle_nn::ops::log_softmax(&logits, 1)?;
                    (ls.narrow(1, 0, 1)?.mean_all()?.neg()?, Some(kz))
                };
                let lv = loss.to_scalar::<f32>()? as f64;
                if !lv.is_finite() {
                    let what = if supervised {
                        "supervised encoder loss"
                    } else {
                        "moco loss"
                    };
                    return Err(ModelError::NonFinite(what).into());
                }
                let grads = loss.backward()?;
                let lr = cfg.lr
                    * 0.5
                    * (1.0 + (std::f64::consts::PI * step as f64 / total as f64).cos());
                for (i, v) in qvars.iter().enumerate() {
                    let Some(v) = v else { continue };
                    let w = v.as_tensor().detach();
                    let g = match grads.get(v.as_tensor()) {
                        Some(g) => g.detach(),
                        None => continue,
                    };
                    let dlt = (g + (&w * cfg.weight_decay)?)?;
                    let buf = match &mom[i] {
                        Some(m) => ((m * cfg.sgd_momentum)? + dlt)?,
                        None => dlt,
                    };
                    let nw = (&w - (&buf * lr)?)?;
                    v.set(&nw)?;
                    mom[i] = Some(buf);
                    if !supervised {
                        // key = m key + (1 - m) query
                        key[i] = ((&key[i] * cfg.momentum)? + (&nw * (1.0 - cfg.momentum))?)?;
                    }
                }
                update_running(&mut running, stats)?;
                if let Some(kz) = kz {
                    for row in kz.to_vec2::<f32>()? {
                        queue[qptr * pd..(qptr + 1) * pd].copy_from_slice(&row);
                        qptr = (qptr + 1) % k;
                    }
                }
                Ok(lv)
            };
            let lv = crate::cores::step(cores, &mut one)?;
            esum += lv;
            since.0 += lv;
            since.1 += 1;
            step += 1;
            if step % REPORT_EVERY == 0 || step == total || s + 1 == per_epoch {
                let p = MocoProgress {
                    epoch,
                    epochs: cfg.epochs,
                    step,
                    steps: total,
                    loss: since.0 / since.1 as f64,
                    img_per_s: (step * b) as f64 / t0.elapsed().as_secs_f64().max(1e-9),
                };
                since = (0.0, 0);
                if !progress(&p) {
                    return Err(ModelError::Cancelled(step).into());
                }
            }
        }
        epoch_losses.push(esum / per_epoch as f64);
        // the loss rises while the queue's random initial keys give way to real ones: flatness is judged only on
        // the epochs that began with a queue of real keys
        if first_full.is_none() && step * b >= k {
            first_full = Some(epoch_losses.len());
        }
        if first_full.is_some_and(|f| cfg.flattened(&epoch_losses[f..])) {
            break;
        }
    }
    let mut params = Vec::with_capacity(ns);
    for (i, (name, _)) in topo.spec.iter().enumerate() {
        if is_running(name) {
            params.push(std::mem::take(&mut running[i]));
        } else {
            let v = qvars[i].as_ref().expect("trainable tensor has a var");
            params.push(v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
        }
    }
    let img_per_s = (step * b) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
    let mut encoder = Encoder::from_params(arch, topo, params);
    if cfg.head_output {
        let t = |i: usize| -> candle_core::Result<Vec<f32>> {
            let v = qvars[ns + i].as_ref().expect("head tensor has a var");
            v.as_tensor().flatten_all()?.to_vec1::<f32>()
        };
        let (w1, b1, mut w2, mut b2) = (t(0)?, t(1)?, t(2)?, t(3)?);
        // dimensions constant over the frames were never trained: output 0 there, not noise
        let weights = target_w.flatten_all()?.to_vec1::<f32>()?;
        for (j, &wt) in weights.iter().enumerate() {
            if wt == 0.0 {
                w2[j * d..(j + 1) * d].fill(0.0);
                b2[j] = 0.0;
            }
        }
        encoder = encoder.with_head(super::Head {
            w1,
            b1,
            w2,
            b2,
            k: pd,
        })?;
    }
    let checkpoint = encoder.to_safetensors()?;
    Ok(MocoResult {
        encoder,
        checkpoint,
        epoch_losses,
        img_per_s,
        steps: step,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_norm_per_group_matches_the_textbook_formula_and_its_gradients() {
        let dev = Device::Cpu;
        let (n, ch, h, w, groups) = (4, 3, 2, 5, 2);
        let mut rng = Rng::new(11);
        let mut rand =
            |k: usize| -> Vec<f32> { (0..k).map(|_| rng.range(-2.0, 2.0) as f32).collect() };
        let y = Var::from_vec(rand(n * ch * h * w), (n, ch, h, w), &dev).unwrap();
        let gamma = Var::from_vec(rand(ch), ch, &dev).unwrap();
        let beta = Var::from_vec(rand(ch), ch, &dev).unwrap();
        let weight = Tensor::from_vec(rand(n * ch * h * w), (n, ch, h, w), &dev).unwrap();
        let c = ConvDesc {
            kind: super::super::arch::ConvKind::Dense,
            cin: ch,
            cout: ch,
            k: 1,
            stride: 1,
            pad: 0,
            pad_end: 0,
            first: 0,
        };
        let p = [
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
            gamma.as_tensor().clone(),
            beta.as_tensor().clone(),
        ];
        let mut stats = Vec::new();
        let ours = bn_train(y.as_tensor(), &c, &p, groups, &mut stats).unwrap();
        // the textbook form: statistics over (images of the group, rows, columns) in one reduction
        let y5 = y
            .as_tensor()
            .reshape((groups, n / groups, ch, h, w))
            .unwrap();
        let mean = y5.mean_keepdim((1, 3, 4)).unwrap();
        let d = y5.broadcast_sub(&mean).unwrap();
        let var = d.sqr().unwrap().mean_keepdim((1, 3, 4)).unwrap();
        let inv = var
            .affine(1.0, super::super::arch::BN_EPS as f64)
            .unwrap()
            .sqrt()
            .unwrap()
            .recip()
            .unwrap();
        let textbook = d
            .broadcast_mul(&inv)
            .unwrap()
            .broadcast_mul(&gamma.as_tensor().reshape((1, 1, ch, 1, 1)).unwrap())
            .unwrap()
            .broadcast_add(&beta.as_tensor().reshape((1, 1, ch, 1, 1)).unwrap())
            .unwrap()
            .reshape((n, ch, h, w))
            .unwrap();
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-4, "{what}: {x} vs {y}");
            }
        };
        close(&ours, &textbook, "output");
        let g_ours = (&ours * &weight)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g_text = (&textbook * &weight)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (v, what) in [(&y, "dy"), (&gamma, "dgamma"), (&beta, "dbeta")] {
            close(g_ours.get(v).unwrap(), g_text.get(v).unwrap(), what);
        }
        // the running statistics: the groups' mean and (unbiased) variance per channel
        close(
            &stats[0].1,
            &mean.mean(0).unwrap().flatten_all().unwrap(),
            "running mean",
        );
    }

    #[test]
    fn jitter_below_a_millimetre_counts_as_constant_and_the_rest_is_standardized() {
        // three dimensions: a joint moving by radians, a finger by centimetres, a kettle settling by 0.1 mm
        let rows = [
            [0.0f32, 0.00, 0.5],
            [1.0, 0.02, 0.5001],
            [2.0, 0.04, 0.4999],
        ];
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let (z, w) = standardize(&flat, 3);
        assert_eq!(w, [1.0, 1.0, 0.0]);
        assert!((0..3).all(|i| z[i * 3 + 2] == 0.0));
        let sd = (2.0f32 / 3.0).sqrt();
        assert!(
            (z[0] + 1.0 / sd).abs() < 1e-5
                && (z[3 + 1]).abs() < 1e-5
                && (z[6 + 1] - 1.0 / sd).abs() < 1e-4
        );
    }
}
