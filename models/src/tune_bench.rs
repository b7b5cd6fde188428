//! `worker bench tune`: rows per second of BC through the encoder ([`crate::bcnet::fine_tune_bc`], a
//! `fine-tuned` variant's training) on synthetic frames of a campaign's shape, beside the frozen path's cost per
//! row in the same command: embedding the same frames with the frozen encoder once ([`Encoder::embed`], the
//! `embed` jobs) and a BC epoch over feature rows of the same width ([`crate::bcnet::train_bc_on`]). The last line
//! is `tune_rows_per_s=<f> frozen_rows_per_s=<f>`: one epoch of fine-tuning against one embedding pass and one BC
//! epoch.

use crate::bcnet::{BcConfig, FineTune, FrameRows, fine_tune_bc};
use crate::cores::Fixed;
use crate::encoder::{Arch, Encoder};
use crate::error::ModelError;
use crate::rng::Rng;
use std::collections::BTreeMap;
use std::fmt;
use std::time::Instant;

/// What the bench measured.
#[derive(Clone, Debug, PartialEq)]
pub struct TuneBenchReport {
    pub cameras: usize,
    pub resolution: usize,
    pub rows: usize,
    pub batch: usize,
    pub last_units: Option<usize>,
    pub threads: usize,
    /// Fine-tuning: rows per second over one epoch.
    pub tune_rows_per_s: f64,
    /// The frozen path: frames embedded per second, and BC rows per second on the embeddings' width.
    pub embed_frames_per_s: f64,
    pub bc_rows_per_s: f64,
}

impl TuneBenchReport {
    /// Rows per second of the frozen path: the time of embedding a row's frames plus that of its BC step.
    pub fn frozen_rows_per_s(&self) -> f64 {
        1.0 / (self.cameras as f64 / self.embed_frames_per_s + 1.0 / self.bc_rows_per_s)
    }
}

/// Synthetic rows: frames of random blocks whose action is the mean brightness of one block.
fn rows(cameras: usize, res: usize, n: usize) -> FrameRows {
    let mut rng = Rng::new(0x70e);
    let mut r = FrameRows {
        cameras,
        h: res,
        w: res,
        rest_dim: cacti_core::catalog::CONTEXT_DIM + crate::bcnet::PROPRIO_DIM,
        act_dim: 9,
        ..FrameRows::default()
    };
    for i in 0..n {
        let levels: Vec<f64> = (0..16).map(|_| rng.range(0.0, 255.0)).collect();
        for _ in 0..cameras {
            for y in 0..res {
                for x in 0..res {
                    let v = levels[(y * 4 / res) * 4 + x * 4 / res] as u8;
                    r.frames.extend([v, v / 2, 255 - v]);
                }
            }
        }
        r.rest
            .extend((0..r.rest_dim).map(|_| rng.range(-1.0, 1.0) as f32));
        r.y.extend((0..9).map(|a| (levels[a] / 127.5 - 1.0) as f32));
        r.shard.push(0);
        r.episode.push((i / 50) as u32);
    }
    r
}

/// One epoch of fine-tuning the small encoder over `n` rows of `cameras` frames of `res` x `res`, then the frozen
/// path over the same rows, on `threads` threads.
#[allow(clippy::too_many_arguments)]
pub fn run_tune_bench(
    cameras: usize,
    res: usize,
    n: usize,
    batch: usize,
    hidden: &[usize],
    last_units: Option<usize>,
    threads: usize,
) -> Result<TuneBenchReport, ModelError> {
    if cameras == 0 || n < 2 || batch == 0 || res < Arch::Small.min_input() {
        return Err(ModelError::Train(format!(
            "tune bench: cameras, rows (at least 2) and batch must be positive, the resolution at least {}",
            Arch::Small.min_input()
        )));
    }
    let data = rows(cameras, res, n);
    let start = Encoder::random(Arch::Small, 11);
    let pool = Fixed::new(threads)
        .map_err(|e| ModelError::Train(format!("tune bench: thread pool: {e}")))?;
    let cfg = BcConfig {
        hidden: hidden.to_vec(),
        epochs: 1,
        batch,
        val_fraction: 0.0,
        ..BcConfig::default()
    };
    let ft = FineTune {
        last_units,
        encoder_lr: 1e-4,
        shift: 0,
    };
    let tuned = pool_install(&pool, || {
        fine_tune_bc(
            &cfg,
            &ft,
            &start,
            &data,
            3,
            BTreeMap::new(),
            &pool,
            &mut |_| true,
        )
    })?;
    // the frozen path: one embedding pass, in the embed job's batches of 32 frames
    let dim = start.dim();
    let frames = n * cameras;
    let fb = res * res * 3;
    let mut emb = vec![0f32; frames * dim];
    let t0 = Instant::now();
    pool_install(&pool, || -> Result<(), ModelError> {
        for (k, chunk) in data.frames.chunks(32 * fb).enumerate() {
            let m = chunk.len() / fb;
            start.embed(
                chunk,
                m,
                res,
                res,
                &mut emb[k * 32 * dim..(k * 32 + m) * dim],
            )?;
        }
        Ok(())
    })?;
    let embed_frames_per_s = frames as f64 / t0.elapsed().as_secs_f64().max(1e-9);
    let bc = crate::bc_bench::run_bc_bench_on(
        cameras * dim + data.rest_dim,
        9,
        hidden,
        batch,
        n,
        1,
        &pool,
    )?;
    Ok(TuneBenchReport {
        cameras,
        resolution: res,
        rows: n,
        batch,
        last_units,
        threads,
        tune_rows_per_s: tuned.rows_per_s,
        embed_frames_per_s,
        bc_rows_per_s: bc,
    })
}

fn pool_install<R: Send>(pool: &Fixed, f: impl FnOnce() -> R + Send) -> R {
    let mut f = Some(f);
    crate::cores::step(pool, || (f.take().expect("run once"))())
}

impl fmt::Display for TuneBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let units = self
            .last_units
            .map_or("every unit".to_string(), |n| format!("its last {n} units"));
        writeln!(
            f,
            "BC through the small encoder ({units}): {} rows of {} cameras at {}x{}, batch {}, {} thread(s)",
            self.rows, self.cameras, self.resolution, self.resolution, self.batch, self.threads
        )?;
        writeln!(
            f,
            "  fine-tuning: {:.1} rows/s ({:.0} frames/s through the encoder, forward and backward)",
            self.tune_rows_per_s,
            self.tune_rows_per_s * self.cameras as f64
        )?;
        writeln!(
            f,
            "  frozen: embedding {:.0} frames/s once, BC {:.0} rows/s per epoch: {:.1} rows/s for one embedding pass \
             and one epoch; fine-tuning costs {:.1}x per epoch",
            self.embed_frames_per_s,
            self.bc_rows_per_s,
            self.frozen_rows_per_s(),
            self.frozen_rows_per_s() / self.tune_rows_per_s
        )?;
        write!(
            f,
            "tune_rows_per_s={:.1} frozen_rows_per_s={:.1}",
            self.tune_rows_per_s,
            self.frozen_rows_per_s()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_bench_reports_both_paths() {
        let r = run_tune_bench(2, 32, 64, 16, &[16], Some(1), 1).unwrap();
        assert!(r.tune_rows_per_s > 0.0 && r.embed_frames_per_s > 0.0 && r.bc_rows_per_s > 0.0);
        assert!(r.to_string().contains("tune_rows_per_s="));
        assert!(run_tune_bench(0, 32, 64, 16, &[16], None, 1).is_err());
        assert!(run_tune_bench(1, 16, 64, 16, &[16], None, 1).is_err());
    }
}
