//! `worker bench bc`: rows per second of behaviour-cloning training ([`crate::bcnet::train_bc_on`]) on synthetic
//! rows of a campaign's shape, on rayon pools of 1 and of every core (a lone `train_bc` job borrows the idle
//! slots' cores). The rows are a fixed smooth function of the features, so the loss it prints falls as a real
//! fit's does. The last line is `rows_per_s_1=<f> rows_per_s_all=<f>`.

use crate::bcnet::{BcConfig, RowSource, Rows, train_bc_on};
use crate::cores::Fixed;
use crate::error::ModelError;
use crate::rng::Rng;
use std::collections::BTreeMap;
use std::fmt;

/// Shards of rows whose actions are `tanh` of fixed random projections of the features.
struct Synthetic {
    in_dim: usize,
    act_dim: usize,
    shards: usize,
    rows_per_shard: usize,
    proj: Vec<f32>,
}

impl Synthetic {
    fn new(in_dim: usize, act_dim: usize, rows: usize) -> Synthetic {
        let mut rng = Rng::new(0xbc_bec4);
        let scale = 1.0 / (in_dim as f64).sqrt();
        Synthetic {
            in_dim,
            act_dim,
            shards: rows.div_ceil(5_000).max(1),
            rows_per_shard: 5_000.min(rows.max(1)),
            proj: (0..in_dim * act_dim)
                .map(|_| (rng.normal() * scale) as f32)
                .collect(),
        }
    }
}

impl RowSource for Synthetic {
    fn shards(&self) -> usize {
        self.shards
    }
    fn load(&self, s: usize) -> Result<Rows, ModelError> {
        let mut rng = Rng::new(1 + s as u64);
        let n = self.rows_per_shard;
        let x: Vec<f32> = (0..n * self.in_dim)
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let mut y = vec![0f32; n * self.act_dim];
        for i in 0..n {
            let xi = &x[i * self.in_dim..(i + 1) * self.in_dim];
            for a in 0..self.act_dim {
                let p = &self.proj[a * self.in_dim..(a + 1) * self.in_dim];
                let z: f32 = xi.iter().zip(p).map(|(u, w)| u * w).sum();
                y[i * self.act_dim + a] = z.tanh();
            }
        }
        Ok(Rows {
            x,
            y,
            // 50-step episodes, as the render stage writes them
            episode: (0..n).map(|i| (i / 50) as u32).collect(),
        })
    }
}

/// One measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct BcRun {
    pub threads: usize,
    pub rows_per_s: f64,
    pub first_loss: f64,
    pub last_loss: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct BcBenchReport {
    pub in_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    pub batch: usize,
    pub rows: usize,
    pub epochs: usize,
    pub runs: Vec<BcRun>,
}

/// Trains `epochs` over `rows` synthetic rows of `in_dim -> act_dim` with `hidden` and `batch`, once on one
/// thread and once on `cores` threads (skipped when `cores` is 1).
pub fn run_bc_bench(
    in_dim: usize,
    act_dim: usize,
    hidden: &[usize],
    batch: usize,
    rows: usize,
    epochs: usize,
    cores: usize,
) -> Result<BcBenchReport, ModelError> {
    if in_dim == 0 || act_dim == 0 || rows == 0 {
        return Err(ModelError::Train(
            "bc bench: in_dim, act_dim and rows must be positive".into(),
        ));
    }
    let cfg = BcConfig {
        hidden: hidden.to_vec(),
        epochs,
        batch,
        ..BcConfig::default()
    };
    let src = Synthetic::new(in_dim, act_dim, rows);
    let mut runs = Vec::new();
    let mut sizes = vec![1];
    if cores > 1 {
        sizes.push(cores);
    }
    for threads in sizes {
        let pool = Fixed::new(threads)
            .map_err(|e| ModelError::Train(format!("bc bench: thread pool: {e}")))?;
        let r = train_synthetic(&cfg, &src, &pool)?;
        runs.push(BcRun {
            threads,
            rows_per_s: r.rows_per_s,
            first_loss: r.train_curve.first().copied().unwrap_or(f64::NAN),
            last_loss: r.train_curve.last().copied().unwrap_or(f64::NAN),
        });
    }
    Ok(BcBenchReport {
        in_dim,
        act_dim,
        hidden: hidden.to_vec(),
        batch,
        rows: src.shards * src.rows_per_shard,
        epochs,
        runs,
    })
}

fn train_synthetic(
    cfg: &BcConfig,
    src: &Synthetic,
    cores: &dyn crate::cores::Cores,
) -> Result<crate::bcnet::BcResult, ModelError> {
    train_bc_on(
        cfg,
        src.in_dim,
        src.act_dim,
        src,
        7,
        BTreeMap::new(),
        cores,
        &mut |_| true,
    )
}

/// Rows per second of BC training on `cores` over `rows` synthetic rows of `in_dim -> act_dim` (another bench's
/// reference run).
pub(crate) fn run_bc_bench_on(
    in_dim: usize,
    act_dim: usize,
    hidden: &[usize],
    batch: usize,
    rows: usize,
    epochs: usize,
    cores: &dyn crate::cores::Cores,
) -> Result<f64, ModelError> {
    let cfg = BcConfig {
        hidden: hidden.to_vec(),
        epochs,
        batch,
        ..BcConfig::default()
    };
    Ok(train_synthetic(&cfg, &Synthetic::new(in_dim, act_dim, rows), cores)?.rows_per_s)
}

impl fmt::Display for BcBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let hidden: Vec<String> = self.hidden.iter().map(|h| h.to_string()).collect();
        writeln!(
            f,
            "bc training: {} -> MLP {} -> {}, batch {}, {} rows x {} epochs (AdamW, cosine schedule)",
            self.in_dim,
            hidden.join("-"),
            self.act_dim,
            self.batch,
            self.rows,
            self.epochs
        )?;
        for r in &self.runs {
            writeln!(
                f,
                "  {} thread(s): {:.0} rows/s, train mse {:.4} -> {:.4}",
                r.threads, r.rows_per_s, r.first_loss, r.last_loss
            )?;
        }
        let at = |t: usize| {
            self.runs
                .iter()
                .find(|r| r.threads == t)
                .map_or(f64::NAN, |r| r.rows_per_s)
        };
        let all = self.runs.last().map_or(f64::NAN, |r| r.rows_per_s);
        write!(f, "rows_per_s_1={:.0} rows_per_s_all={:.0}", at(1), all)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_bench_fits_and_reports_both_pools() {
        let r = run_bc_bench(12, 3, &[32, 32], 64, 2_000, 3, 2).unwrap();
        assert_eq!(r.runs.len(), 2);
        for run in &r.runs {
            assert!(run.rows_per_s > 0.0);
            assert!(run.last_loss < run.first_loss, "{run:?}");
        }
        let text = r.to_string();
        assert!(text.ends_with(&format!(
            "rows_per_s_1={:.0} rows_per_s_all={:.0}",
            r.runs[0].rows_per_s, r.runs[1].rows_per_s
        )));
        assert!(run_bc_bench(0, 3, &[8], 8, 10, 1, 1).is_err());
    }
}
