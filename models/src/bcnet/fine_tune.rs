//! BC through the encoder (the paper's fine-tuned representation): each minibatch's frames go through a trainable
//! copy of the variant's encoder ([`TunableEncoder`]), their features into the policy's MLP with the context and
//! the proprioception, and the BC loss trains both, the encoder at its own learning rate. The result is a policy
//! of the frozen visual policy's form ([`super::Features::Visual`]) and the fine-tuned encoder it reads, so the
//! evaluation applies them as it applies a frozen encoder and its policy.
//!
//! The feature normalisation is fixed before the first step from the starting encoder's embeddings of the
//! training rows, and is part of the policy, as for a frozen encoder. No embedding noise is added (the frozen
//! path's `embedding_noise`): the frames change through the encoder's own training instead.

use super::optim::FusedAdamW;
use super::policy::BcPolicy;
use super::rows::is_validation;
use super::train::{BcProgress, init_mlp, layers_of, squared_error, step_loss};
use super::{BcConfig, terr};
use crate::cores::Cores;
use crate::encoder::{Encoder, TunableEncoder, frames_tensor};
use crate::error::ModelError;
use crate::rng::{Rng, mix};
use candle_core::{Device, Tensor, Var};
use std::collections::BTreeMap;
use std::time::Instant;

/// Rows with their frames: per row `cameras` u8 frames of `h x w`, the rest of the policy's input (the context,
/// then the proprioception), the clean action, and the (shard, episode) it comes from (the validation split).
#[derive(Clone, Debug, Default)]
pub struct FrameRows {
    pub cameras: usize,
    pub h: usize,
    pub w: usize,
    /// `[rows, cameras, h, w, 3]`
    pub frames: Vec<u8>,
    /// `[rows, rest_dim]`
    pub rest: Vec<f32>,
    pub rest_dim: usize,
    /// `[rows, act_dim]`
    pub y: Vec<f32>,
    pub act_dim: usize,
    pub shard: Vec<u32>,
    pub episode: Vec<u32>,
}

impl FrameRows {
    pub fn len(&self) -> usize {
        self.episode.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
    fn frame_bytes(&self) -> usize {
        self.cameras * self.h * self.w * 3
    }
    fn check(&self) -> Result<(), ModelError> {
        let n = self.len();
        if self.cameras == 0
            || self.frames.len() != n * self.frame_bytes()
            || self.rest.len() != n * self.rest_dim
            || self.y.len() != n * self.act_dim
            || self.shard.len() != n
        {
            return Err(ModelError::Train(format!(
                "fine-tuning rows: {n} rows, {} frame bytes ({} cameras of {}x{}), {} other inputs of {} each, {} \
                 action values of {} each, {} shard indices",
                self.frames.len(),
                self.cameras,
                self.h,
                self.w,
                self.rest.len(),
                self.rest_dim,
                self.y.len(),
                self.act_dim,
                self.shard.len()
            )));
        }
        if self.rest.iter().chain(&self.y).any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite("fine-tuning rows"));
        }
        Ok(())
    }
}

/// How the encoder trains.
#[derive(Clone, Debug, PartialEq)]
pub struct FineTune {
    /// The encoder's last units that train ([`TunableEncoder::new`]); `None`: all of them.
    pub last_units: Option<usize>,
    /// The encoder's peak learning rate (the policy's is `BcConfig::lr`; both follow its schedule).
    pub encoder_lr: f64,
    /// Each training frame shifted by up to this many pixels in x and y (edges repeated; DrQ's and robomimic's
    /// random-shift augmentation), drawn per frame and step; 0: the frames as rendered.
    pub shift: usize,
}

pub struct FineTuneResult {
    pub policy: BcPolicy,
    /// The fine-tuned encoder the policy reads.
    pub encoder: Encoder,
    pub train_curve: Vec<f64>,
    pub val_curve: Vec<f64>,
    pub train_rows: usize,
    pub val_rows: usize,
    pub rows_per_s: f64,
}

/// Rows embedded at a time for the normalisation and the validation loss.
const CHUNK: usize = 256;

/// Trains the policy and the encoder together on `rows`, from `start`'s weights. `progress` is called after
/// every epoch; returning false cancels.
#[allow(clippy::too_many_arguments)]
pub fn fine_tune_bc(
    cfg: &BcConfig,
    ft: &FineTune,
    start: &Encoder,
    rows: &FrameRows,
    seed: u64,
    meta: BTreeMap<String, String>,
    cores: &dyn Cores,
    progress: &mut dyn FnMut(&BcProgress) -> bool,
) -> Result<FineTuneResult, ModelError> {
    cfg.validate()
        .map_err(|(f, m)| ModelError::Train(format!("bc config `{f}`: {m}")))?;
    if !(ft.encoder_lr.is_finite() && ft.encoder_lr >= 0.0) {
        return Err(ModelError::Train(format!(
            "encoder_lr = {}: must be a finite number >= 0",
            ft.encoder_lr
        )));
    }
    rows.check()?;
    if 2 * ft.shift >= rows.h.min(rows.w) {
        return Err(ModelError::Train(format!(
            "shift = {}: frames of {}x{} allow less than half their side",
            ft.shift, rows.h, rows.w
        )));
    }
    let mut enc = TunableEncoder::new(start, ft.last_units)?;
    let (cams, dim) = (rows.cameras, enc.dim());
    let in_dim = cams * dim + rows.rest_dim;
    let act_dim = rows.act_dim;
    let val = |i: usize| {
        is_validation(
            rows.shard[i] as usize,
            rows.episode[i],
            seed,
            cfg.val_fraction,
        )
    };
    let (train_idx, val_idx): (Vec<usize>, Vec<usize>) = (0..rows.len()).partition(|&i| !val(i));
    if train_idx.is_empty() {
        return Err(ModelError::Train(
            "no training rows (none given, or all held out for validation)".into(),
        ));
    }
    let (x_mean, x_std) = normalisation(start, rows, &train_idx, in_dim)?;
    let dev = Device::Cpu;
    let mut rng = Rng::new(mix(&[seed, 0xbc]));
    let (mut params, shapes) = init_mlp(cfg, in_dim, act_dim, &mut rng);
    let mut opt = FusedAdamW::new(&params, cfg.weight_decay);
    let mut enc_params = enc.trained_values();
    let enc_shapes = enc.trained_shapes();
    let mut enc_opt = FusedAdamW::new(&enc_params, cfg.weight_decay);
    let n_layers = cfg.hidden.len() + 1;
    let mean_t = Tensor::from_slice(&x_mean, (1, in_dim), &dev).map_err(terr)?;
    let inv_std: Vec<f32> = x_std.iter().map(|s| 1.0 / s).collect();
    let inv_t = Tensor::from_slice(&inv_std, (1, in_dim), &dev).map_err(terr)?;

    let steps_per_epoch = train_idx.len().div_ceil(cfg.batch);
    let total_steps = steps_per_epoch * cfg.epochs;
    let (mut step, mut rows_seen) = (0usize, 0usize);
    let (mut train_curve, mut val_curve) = (Vec::new(), Vec::new());
    let started = Instant::now();
    let mut order = train_idx.clone();
    for epoch in 0..cfg.epochs {
        rng.shuffle(&mut order);
        let (mut loss_sum, mut loss_n) = (0f64, 0usize);
        for chunk in order.chunks(cfg.batch) {
            let n = chunk.len();
            let lr = cfg.lr_at(step, total_steps);
            let enc_lr = if cfg.lr > 0.0 {
                lr * ft.encoder_lr / cfg.lr
            } else {
                0.0
            };
            let shifts = Shifts {
                max: ft.shift,
                seed: mix(&[seed, 0x5f1f7, step as u64]),
            };
            let mut one = || -> Result<f32, ModelError> {
                let vars = to_vars(&params, &shapes)?;
                let evars = to_vars(&enc_params, &enc_shapes)?;
                let (x, y) = batch(rows, chunk, &enc, &evars, (&mean_t, &inv_t), shifts)?;
                let (mse, loss) = step_loss(&vars, &x, &y).map_err(terr)?;
                let store = loss.backward().map_err(terr)?;
                let grads_of = |vs: &[Var]| -> Result<Vec<Vec<f32>>, ModelError> {
                    vs.iter()
                        .map(|v| match store.get(v) {
                            Some(g) => g.flatten_all()?.to_vec1::<f32>(),
                            None => Ok(vec![0f32; v.elem_count()]),
                        })
                        .collect::<candle_core::Result<_>>()
                        .map_err(terr)
                };
                let mse = mse.to_scalar::<f32>().map_err(terr)?;
                if !mse.is_finite() {
                    return Err(ModelError::NonFinite("fine-tuning BC loss"));
                }
                opt.step(&mut params, &grads_of(&vars)?, lr);
                enc_opt.step(&mut enc_params, &grads_of(&evars)?, enc_lr);
                Ok(mse)
            };
            let mse = crate::cores::step(cores, &mut one)?;
            loss_sum += mse as f64 * n as f64;
            loss_n += n;
            step += 1;
            rows_seen += n;
        }
        enc.set_trained(&enc_params)?;
        let layers = layers_of(&params, &shapes)?;
        let val_loss = if val_idx.is_empty() {
            f64::NAN
        } else {
            validation_loss(rows, &val_idx, &enc, &layers, (&mean_t, &inv_t))?
        };
        let train_loss = loss_sum / loss_n.max(1) as f64;
        train_curve.push(train_loss);
        val_curve.push(val_loss);
        let p = BcProgress {
            epoch: epoch + 1,
            epochs: cfg.epochs,
            train_loss,
            val_loss,
            rows_per_s: rows_seen as f64 / started.elapsed().as_secs_f64().max(1e-9),
        };
        if !progress(&p) {
            return Err(ModelError::Cancelled(epoch));
        }
    }
    enc.set_trained(&enc_params)?;
    let policy = BcPolicy {
        layers: layers_of(&params, &shapes)?,
        x_mean,
        x_std,
        log_sigma: params[2 * n_layers].clone(),
        meta,
    };
    Ok(FineTuneResult {
        policy,
        encoder: enc.encoder(),
        train_curve,
        val_curve,
        train_rows: train_idx.len(),
        val_rows: val_idx.len(),
        rows_per_s: rows_seen as f64 / started.elapsed().as_secs_f64().max(1e-9),
    })
}

fn to_vars(params: &[Vec<f32>], shapes: &[Vec<usize>]) -> Result<Vec<Var>, ModelError> {
    params
        .iter()
        .zip(shapes)
        .map(|(p, s)| Var::from_slice(p, s.as_slice(), &Device::Cpu))
        .collect::<candle_core::Result<_>>()
        .map_err(terr)
}

/// A step's random shifts of its frames: up to `max` pixels each way, drawn from `seed` per frame.
#[derive(Clone, Copy, Debug)]
struct Shifts {
    max: usize,
    seed: u64,
}

impl Shifts {
    const NONE: Shifts = Shifts { max: 0, seed: 0 };

    /// Shifts each of the `n` frames `[n, h, w, 3]` in place, repeating the edge pixels.
    fn apply(self, frames: &mut [u8], n: usize, h: usize, w: usize) {
        if self.max == 0 {
            return;
        }
        let fb = h * w * 3;
        let span = 2 * self.max as u64 + 1;
        let mut src = vec![0u8; fb];
        for (k, img) in frames.chunks_exact_mut(fb).take(n).enumerate() {
            let r = mix(&[self.seed, k as u64]);
            let dx = (r % span) as isize - self.max as isize;
            let dy = ((r >> 20) % span) as isize - self.max as isize;
            src.copy_from_slice(img);
            for y in 0..h {
                let sy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                for x in 0..w {
                    let sx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                    let (o, i) = ((y * w + x) * 3, (sy * w + sx) * 3);
                    img[o..o + 3].copy_from_slice(&src[i..i + 3]);
                }
            }
        }
    }
}

/// The normalised input `[n, in_dim]` (every camera's features, then the rest) and the actions of rows `idx`,
/// through the encoder with `evars` as its trained tensors (empty: constants), its frames shifted by `shifts`.
fn batch(
    rows: &FrameRows,
    idx: &[usize],
    enc: &TunableEncoder,
    evars: &[Var],
    (mean, inv_std): (&Tensor, &Tensor),
    shifts: Shifts,
) -> Result<(Tensor, Tensor), ModelError> {
    let n = idx.len();
    let fb = rows.frame_bytes();
    let mut frames = Vec::with_capacity(n * fb);
    let mut rest = Vec::with_capacity(n * rows.rest_dim);
    let mut y = Vec::with_capacity(n * rows.act_dim);
    for &i in idx {
        frames.extend_from_slice(&rows.frames[i * fb..(i + 1) * fb]);
        rest.extend_from_slice(&rows.rest[i * rows.rest_dim..(i + 1) * rows.rest_dim]);
        y.extend_from_slice(&rows.y[i * rows.act_dim..(i + 1) * rows.act_dim]);
    }
    shifts.apply(&mut frames, n * rows.cameras, rows.h, rows.w);
    let dev = Device::Cpu;
    let images = frames_tensor(&frames, n * rows.cameras, rows.h, rows.w)?;
    let x = (|| -> candle_core::Result<(Tensor, Tensor)> {
        let f = enc
            .forward(evars, &images)?
            .reshape((n, rows.cameras * enc.dim()))?;
        let r = Tensor::from_vec(rest, (n, rows.rest_dim), &dev)?;
        let x = Tensor::cat(&[f, r], 1)?
            .broadcast_sub(mean)?
            .broadcast_mul(inv_std)?;
        Ok((x, Tensor::from_vec(y, (n, rows.act_dim), &dev)?))
    })()
    .map_err(terr)?;
    Ok(x)
}

/// Per input column, the mean and the standard deviation (at least 1e-3) over the training rows, the cameras'
/// features from the starting encoder.
fn normalisation(
    start: &Encoder,
    rows: &FrameRows,
    train: &[usize],
    in_dim: usize,
) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
    let (fb, dim, cams) = (rows.frame_bytes(), start.dim(), rows.cameras);
    let mut sum = vec![0f64; in_dim];
    let mut sq = vec![0f64; in_dim];
    let mut emb = Vec::new();
    let mut frames = Vec::new();
    for chunk in train.chunks(CHUNK) {
        frames.clear();
        for &i in chunk {
            frames.extend_from_slice(&rows.frames[i * fb..(i + 1) * fb]);
        }
        emb.resize(chunk.len() * cams * dim, 0.0);
        start.embed(&frames, chunk.len() * cams, rows.h, rows.w, &mut emb)?;
        for (k, &i) in chunk.iter().enumerate() {
            let e = &emb[k * cams * dim..(k + 1) * cams * dim];
            let r = &rows.rest[i * rows.rest_dim..(i + 1) * rows.rest_dim];
            for (j, &v) in e.iter().chain(r).enumerate() {
                sum[j] += v as f64;
                sq[j] += (v as f64) * (v as f64);
            }
        }
    }
    let n = train.len() as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(q, &m)| ((q / n - (m as f64).powi(2)).max(0.0).sqrt() as f32).max(1e-3))
        .collect();
    Ok((mean, std))
}

/// The MSE per action value over the validation rows, with the encoder's current weights.
fn validation_loss(
    rows: &FrameRows,
    val: &[usize],
    enc: &TunableEncoder,
    layers: &[(Tensor, Tensor)],
    norm: (&Tensor, &Tensor),
) -> Result<f64, ModelError> {
    let mut sum = 0f64;
    for chunk in val.chunks(CHUNK) {
        let (x, y) = batch(rows, chunk, enc, &[], norm, Shifts::NONE)?;
        let se = squared_error(layers, &x, &y).map_err(terr)?;
        sum += se as f64;
    }
    Ok(sum / (val.len() * rows.act_dim) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cores::InPlace;
    use crate::encoder::Arch;

    /// Frames whose action is how bright their top-left quarter is: a policy must read the frames.
    fn rows(n: usize, seed: u64) -> FrameRows {
        let (h, w) = (32, 32);
        let mut rng = Rng::new(seed);
        let mut r = FrameRows {
            cameras: 1,
            h,
            w,
            rest_dim: 2,
            act_dim: 1,
            ..FrameRows::default()
        };
        for i in 0..n {
            let b = rng.range(0.0, 1.0);
            for y in 0..h {
                for x in 0..w {
                    let v = if y < h / 2 && x < w / 2 {
                        b * 255.0
                    } else {
                        60.0
                    };
                    r.frames.extend([v as u8, (v * 0.5) as u8, 30]);
                }
            }
            r.rest.extend([0.5, -0.5]);
            r.y.push((2.0 * b - 1.0) as f32);
            r.shard.push(0);
            r.episode.push(i as u32 / 4);
        }
        r
    }

    #[test]
    fn fine_tuning_trains_the_encoder_and_the_evaluation_reads_what_it_trained() {
        let data = rows(96, 3);
        let start = Encoder::random(Arch::Small, 5);
        let cfg = BcConfig {
            hidden: vec![32],
            epochs: 6,
            batch: 32,
            val_fraction: 0.2,
            ..BcConfig::default()
        };
        let ft = FineTune {
            last_units: Some(2),
            encoder_lr: 1e-3,
            shift: 2,
        };
        let mut epochs = 0;
        let out = fine_tune_bc(
            &cfg,
            &ft,
            &start,
            &data,
            1,
            BTreeMap::new(),
            &InPlace,
            &mut |_| {
                epochs += 1;
                true
            },
        )
        .unwrap();
        assert_eq!(epochs, 6);
        assert!(out.val_rows > 0 && out.train_rows + out.val_rows == 96);
        let c = &out.train_curve;
        assert!(c[c.len() - 1] < c[0], "training loss {c:?}");
        assert_ne!(out.encoder.weights_hash(), start.weights_hash());
        // the evaluation's path (the frozen fine-tuned encoder, then the policy) gives the training forward's
        // prediction: the features the policy learnt on are the ones it will read
        let enc = TunableEncoder::new(&out.encoder, None).unwrap();
        let dim = out.encoder.dim();
        let mean = Tensor::from_slice(&out.policy.x_mean, (1, dim + 2), &Device::Cpu).unwrap();
        let inv: Vec<f32> = out.policy.x_std.iter().map(|s| 1.0 / s).collect();
        let inv = Tensor::from_slice(&inv, (1, dim + 2), &Device::Cpu).unwrap();
        let idx: Vec<usize> = (0..8).collect();
        let (x, _) = batch(&data, &idx, &enc, &[], (&mean, &inv), Shifts::NONE).unwrap();
        let want: Vec<f32> = super::super::policy::forward(&out.policy.layers, &x)
            .unwrap()
            .clamp(-1f32, 1f32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut emb = vec![0f32; 8 * dim];
        out.encoder
            .embed(&data.frames[..8 * 32 * 32 * 3], 8, 32, 32, &mut emb)
            .unwrap();
        let mut row = Vec::new();
        for i in 0..8 {
            row.extend_from_slice(&emb[i * dim..(i + 1) * dim]);
            row.extend_from_slice(&data.rest[i * 2..i * 2 + 2]);
        }
        let got = out.policy.act(&row, 8).unwrap();
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-3, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn a_shift_moves_the_frame_and_repeats_its_edge() {
        let (h, w) = (4, 5);
        let img: Vec<u8> = (0..h * w * 3).map(|i| (i / 3) as u8).collect();
        let mut moved = img.clone();
        // find a seed whose first frame moves
        let s = (0..64)
            .map(|seed| Shifts { max: 1, seed })
            .find(|s| {
                let mut m = img.clone();
                s.apply(&mut m, 1, h, w);
                m != img
            })
            .unwrap();
        s.apply(&mut moved, 1, h, w);
        // every pixel of the moved frame is a pixel of the frame one step away at most, clamped at the edges
        for y in 0..h {
            for x in 0..w {
                let v = moved[(y * w + x) * 3] as usize;
                let (sy, sx) = (v / w, v % w);
                assert!(
                    sy.abs_diff(y) <= 1 && sx.abs_diff(x) <= 1,
                    "({y},{x}) <- ({sy},{sx})"
                );
            }
        }
        let mut same = img.clone();
        Shifts::NONE.apply(&mut same, 1, h, w);
        assert_eq!(same, img);
    }

    #[test]
    fn bad_rows_and_settings_are_refused_by_name() {
        let start = Encoder::random(Arch::Small, 5);
        let cfg = BcConfig {
            hidden: vec![8],
            epochs: 1,
            ..BcConfig::default()
        };
        let ft = FineTune {
            last_units: None,
            encoder_lr: f64::NAN,
            shift: 0,
        };
        let run = |ft: &FineTune, data: &FrameRows| {
            fine_tune_bc(
                &cfg,
                ft,
                &start,
                data,
                1,
                BTreeMap::new(),
                &InPlace,
                &mut |_| true,
            )
            .err()
            .unwrap()
            .to_string()
        };
        assert!(run(&ft, &rows(8, 1)).contains("encoder_lr"));
        let ft = FineTune {
            encoder_lr: 1e-4,
            ..ft
        };
        let mut short = rows(8, 1);
        short.frames.truncate(100);
        assert!(run(&ft, &short).contains("frame bytes"));
    }
}
