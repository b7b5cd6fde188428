//! A linear probe of an encoder: how well the object DoFs can be read off its embeddings by a ridge regression fitted
//! on some episodes and scored on others, the cheap measure of whether a policy on the encoder can work.
//!
//! Two scores per DoF: *across* episodes (the raw rows) and *within* episodes (each episode's mean removed from the
//! features and the targets, fitted and scored on what is left). The joints a task moves change within an episode;
//! the distractor joints are set once per episode, so only the across score sees them. The ridge penalty is chosen
//! from a small grid on a split of the fitting episodes, then the probe is refitted on all of them.

use crate::error::ModelError;
use serde::Serialize;
use std::collections::HashMap;

/// Penalties tried, as multiples of the number of fitting rows (the features are standardised, so each diagonal
/// entry of the Gram matrix is about that number).
const ALPHAS: [f64; 5] = [1e-4, 1e-3, 1e-2, 1e-1, 1.0];

/// The smallest share of a target's variance on the scored rows that must lie within episodes for it to get a
/// within-episode score.
const WITHIN_MIN_SHARE: f64 = 0.01;

/// The rows a probe reads: `x` is `rows x dim` features, `y` is `rows x targets`, `episode[r]` names row `r`'s
/// episode and `test[r]` says whether it is scored (whole episodes are on one side).
pub struct ProbeRows<'a> {
    pub x: &'a [f32],
    pub dim: usize,
    pub y: &'a [f32],
    pub targets: usize,
    pub episode: &'a [u64],
    pub test: &'a [bool],
}

/// A probe's scores: r^2 per target on the scored episodes (NaN where the target does not vary there).
#[derive(Clone, Debug, Serialize)]
pub struct ProbeScore {
    pub across: Vec<f64>,
    pub within: Vec<f64>,
    pub fit_rows: usize,
    pub test_rows: usize,
    /// Per target, the penalty chosen (a multiple of the fitting rows) for the two fits.
    pub alpha_across: Vec<f64>,
    pub alpha_within: Vec<f64>,
}

/// Fits and scores the probe both ways.
pub fn ridge_probe(r: &ProbeRows) -> Result<ProbeScore, ModelError> {
    let n = r.episode.len();
    if r.x.len() != n * r.dim || r.y.len() != n * r.targets || r.test.len() != n || r.dim == 0 {
        return Err(ModelError::Train(format!(
            "probe rows disagree: {n} episodes' rows, {} features of {}, {} targets of {}, {} test flags",
            r.x.len(),
            r.dim,
            r.y.len(),
            r.targets,
            r.test.len()
        )));
    }
    let fit_rows = r.test.iter().filter(|t| !**t).count();
    let test_rows = n - fit_rows;
    if fit_rows < 2 || test_rows < 2 {
        return Err(ModelError::Train(format!(
            "a probe needs rows on both sides: {fit_rows} to fit, {test_rows} to score"
        )));
    }
    let x: Vec<f64> = r.x.iter().map(|&v| v as f64).collect();
    let y: Vec<f64> = r.y.iter().map(|&v| v as f64).collect();
    let (across, alpha_across) = fit_and_score(&x, &y, r)?;
    let (xw, yw) = (
        demean(&x, r.dim, r.episode),
        demean(&y, r.targets, r.episode),
    );
    let (mut within, alpha_within) = fit_and_score(&xw, &yw, r)?;
    // a target that hardly moves within the scored episodes (a joint no task there turns) has no within score:
    // its r^2 would be the ratio of two noises
    for (t, w) in within.iter_mut().enumerate() {
        let var = |v: &[f64]| {
            let col: Vec<f64> = (0..n)
                .filter(|&i| r.test[i])
                .map(|i| v[i * r.targets + t])
                .collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / col.len() as f64
        };
        if var(&yw) < WITHIN_MIN_SHARE * var(&y) {
            *w = f64::NAN;
        }
    }
    Ok(ProbeScore {
        across,
        within,
        fit_rows,
        test_rows,
        alpha_across,
        alpha_within,
    })
}

/// Each row minus the mean of its episode's rows.
fn demean(v: &[f64], width: usize, episode: &[u64]) -> Vec<f64> {
    let mut sums: HashMap<u64, (Vec<f64>, usize)> = HashMap::new();
    for (row, e) in v.chunks_exact(width).zip(episode) {
        let s = sums.entry(*e).or_insert_with(|| (vec![0.0; width], 0));
        s.0.iter_mut().zip(row).for_each(|(a, b)| *a += b);
        s.1 += 1;
    }
    let mut out = v.to_vec();
    for (row, e) in out.chunks_exact_mut(width).zip(episode) {
        let (s, k) = &sums[e];
        row.iter_mut().zip(s).for_each(|(a, b)| *a -= b / *k as f64);
    }
    out
}

/// Chooses each target's penalty on a split of the fitting episodes, refits on all of them, and scores the test
/// rows.
fn fit_and_score(x: &[f64], y: &[f64], r: &ProbeRows) -> Result<(Vec<f64>, Vec<f64>), ModelError> {
    let fit: Vec<usize> = (0..r.episode.len()).filter(|&i| !r.test[i]).collect();
    let test: Vec<usize> = (0..r.episode.len()).filter(|&i| r.test[i]).collect();
    // an inner split by episode: every fourth fitting episode chooses the penalties
    let inner = |i: &usize| mix(r.episode[*i]) % 4 == 0;
    let (choose, learn): (Vec<usize>, Vec<usize>) = fit.iter().partition(|i| inner(i));
    let mut alpha = vec![ALPHAS[2]; r.targets];
    if choose.len() >= 2 && learn.len() >= 2 {
        let mut best = vec![f64::NEG_INFINITY; r.targets];
        let normal = Ridge::normal_equations(x, y, r.dim, r.targets, &learn);
        for a in ALPHAS {
            let scores = normal.solve(a)?.r2(x, y, &choose);
            for t in 0..r.targets {
                if scores[t] > best[t] {
                    (best[t], alpha[t]) = (scores[t], a);
                }
            }
        }
    }
    let mut r2 = vec![f64::NAN; r.targets];
    let normal = Ridge::normal_equations(x, y, r.dim, r.targets, &fit);
    for a in ALPHAS {
        if !alpha.contains(&a) {
            continue;
        }
        let scores = normal.solve(a)?.r2(x, y, &test);
        for t in (0..r.targets).filter(|&t| alpha[t] == a) {
            r2[t] = scores[t];
        }
    }
    Ok((r2, alpha))
}

/// Whether the episode with this key is one of the scored ones: about one in `every`, spread over shards and tasks
/// by a hash of the key.
pub fn scored(key: u64, every: u64) -> bool {
    mix(key ^ 0x5C0_4ED) % every.max(2) == 0
}

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A ridge regression on standardised features: weights `dim x targets`, the features' means and scales, the
/// targets' means.
struct Ridge {
    dim: usize,
    targets: usize,
    x_mean: Vec<f64>,
    x_scale: Vec<f64>,
    y_mean: Vec<f64>,
    w: Vec<f64>,
}

impl Ridge {
    /// The standardised problem of `rows`, once: every penalty tried on it changes only a diagonal. With fewer
    /// features than rows, the normal equations `Z^T Z` (features x features); otherwise the kernel `Z Z^T` (rows x
    /// rows, the dual form: `w = Z^T (Z Z^T + a I)^-1 y`, the same solution), so a 15,000-value embedding costs
    /// what its few thousand rows do. The products are `gemm`'s.
    fn normal_equations(
        x: &[f64],
        y: &[f64],
        dim: usize,
        targets: usize,
        rows: &[usize],
    ) -> Normal {
        Ridge::normal_equations_in(x, y, dim, targets, rows, dim > rows.len())
    }

    /// The same in the form asked for (`dual`: the kernel of the rows).
    fn normal_equations_in(
        x: &[f64],
        y: &[f64],
        dim: usize,
        targets: usize,
        rows: &[usize],
        dual: bool,
    ) -> Normal {
        let n = rows.len() as f64;
        let mut x_mean = vec![0.0; dim];
        let mut y_mean = vec![0.0; targets];
        for &i in rows {
            x_mean
                .iter_mut()
                .zip(&x[i * dim..(i + 1) * dim])
                .for_each(|(m, v)| *m += v / n);
            y_mean
                .iter_mut()
                .zip(&y[i * targets..(i + 1) * targets])
                .for_each(|(m, v)| *m += v / n);
        }
        let mut var = vec![0.0; dim];
        for &i in rows {
            for (j, v) in x[i * dim..(i + 1) * dim].iter().enumerate() {
                var[j] += (v - x_mean[j]).powi(2) / n;
            }
        }
        // a feature that never varies gets scale 1 (its standardised column is 0)
        let x_scale: Vec<f64> = var
            .iter()
            .map(|v| if *v > 1e-12 { v.sqrt() } else { 1.0 })
            .collect();
        let m = rows.len();
        let mut z = vec![0.0; m * dim];
        let mut yc = vec![0.0; m * targets];
        for (r, &i) in rows.iter().enumerate() {
            for j in 0..dim {
                z[r * dim + j] = (x[i * dim + j] - x_mean[j]) / x_scale[j];
            }
            for t in 0..targets {
                yc[r * targets + t] = y[i * targets + t] - y_mean[t];
            }
        }
        let ridge = Ridge {
            dim,
            targets,
            x_mean,
            x_scale,
            y_mean,
            w: Vec::new(),
        };
        let form = if !dual {
            // G = Z^T Z, B = Z^T y
            let mut g = vec![0.0; dim * dim];
            let mut b = vec![0.0; dim * targets];
            product(&mut g, (dim, dim, m), Mat::t(&z, dim), Mat::n(&z, dim));
            product(
                &mut b,
                (dim, targets, m),
                Mat::t(&z, dim),
                Mat::n(&yc, targets),
            );
            Form::Primal { g, b }
        } else {
            let mut k = vec![0.0; m * m];
            product(&mut k, (m, m, dim), Mat::n(&z, dim), Mat::t(&z, dim));
            Form::Dual { k, z, yc }
        };
        Normal { n, form, ridge }
    }

    /// r^2 per target over `rows` (NaN where the target does not vary there).
    fn r2(&self, x: &[f64], y: &[f64], rows: &[usize]) -> Vec<f64> {
        let (d, k) = (self.dim, self.targets);
        let n = rows.len() as f64;
        let mut mean = vec![0.0; k];
        for &i in rows {
            mean.iter_mut()
                .zip(&y[i * k..(i + 1) * k])
                .for_each(|(m, v)| *m += v / n);
        }
        let (mut sse, mut sst) = (vec![0.0; k], vec![0.0; k]);
        let mut z = vec![0.0; d];
        for &i in rows {
            for j in 0..d {
                z[j] = (x[i * d + j] - self.x_mean[j]) / self.x_scale[j];
            }
            for t in 0..k {
                let pred = self.y_mean[t] + (0..d).map(|j| z[j] * self.w[j * k + t]).sum::<f64>();
                let v = y[i * k + t];
                sse[t] += (v - pred).powi(2);
                sst[t] += (v - mean[t]).powi(2);
            }
        }
        sse.iter()
            .zip(&sst)
            .map(|(e, s)| {
                if *s > 1e-12 * n {
                    1.0 - e / s
                } else {
                    f64::NAN
                }
            })
            .collect()
    }
}

/// A row set's standardised problem, with the standardisation it was made with.
struct Normal {
    n: f64,
    form: Form,
    ridge: Ridge,
}

/// The two ways to one ridge solution.
enum Form {
    /// `G = Z^T Z` (features x features) and `B = Z^T (y - mean)`.
    Primal { g: Vec<f64>, b: Vec<f64> },
    /// `K = Z Z^T` (rows x rows), the standardised rows `Z` and centred targets.
    Dual {
        k: Vec<f64>,
        z: Vec<f64>,
        yc: Vec<f64>,
    },
}

impl Normal {
    /// The ridge regression with penalty `alpha` (a multiple of the rows).
    fn solve(&self, alpha: f64) -> Result<Ridge, ModelError> {
        let (d, t) = (self.ridge.dim, self.ridge.targets);
        let w = match &self.form {
            Form::Primal { g, b } => {
                let mut g = g.clone();
                for j in 0..d {
                    g[j * d + j] += alpha * self.n;
                }
                cholesky_solve(&mut g, d, b, t)?
            }
            Form::Dual { k, z, yc } => {
                let m = yc.len() / t.max(1);
                let mut k = k.clone();
                for j in 0..m {
                    k[j * m + j] += alpha * self.n;
                }
                let c = cholesky_solve(&mut k, m, yc, t)?;
                let mut w = vec![0.0; d * t];
                product(&mut w, (d, t, m), Mat::t(z, d), Mat::n(&c, t));
                w
            }
        };
        Ok(Ridge {
            w,
            x_mean: self.ridge.x_mean.clone(),
            x_scale: self.ridge.x_scale.clone(),
            y_mean: self.ridge.y_mean.clone(),
            ..self.ridge
        })
    }
}

/// A row-major matrix of `cols` columns read as it is (`n`) or transposed (`t`).
#[derive(Clone, Copy)]
struct Mat<'a> {
    v: &'a [f64],
    /// (column stride, row stride) of the matrix as read
    strides: (isize, isize),
}

impl<'a> Mat<'a> {
    fn n(v: &'a [f64], cols: usize) -> Mat<'a> {
        Mat {
            v,
            strides: (1, cols as isize),
        }
    }
    fn t(v: &'a [f64], cols: usize) -> Mat<'a> {
        Mat {
            v,
            strides: (cols as isize, 1),
        }
    }
}

/// `dst (rows x cols, row-major) = a (rows x inner) * b (inner x cols)`, on the current rayon pool's threads.
fn product(dst: &mut [f64], (rows, cols, inner): (usize, usize, usize), a: Mat, b: Mat) {
    assert!(dst.len() >= rows * cols);
    let span = |m: Mat, r: usize, c: usize| {
        if r == 0 || c == 0 {
            0
        } else {
            (r - 1) * m.strides.1 as usize + (c - 1) * m.strides.0 as usize + 1
        }
    };
    assert!(a.v.len() >= span(a, rows, inner) && b.v.len() >= span(b, inner, cols));
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the three buffers hold the matrices of the sizes and strides checked just above.
    unsafe {
        gemm::gemm(
            rows,
            cols,
            inner,
            dst.as_mut_ptr(),
            1,
            cols as isize,
            false,
            a.v.as_ptr(),
            a.strides.0,
            a.strides.1,
            b.v.as_ptr(),
            b.strides.0,
            b.strides.1,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Columns per block of the Cholesky factorisation (the trailing updates are `gemm` products).
const BLOCK: usize = 96;

/// Solves `G W = B` for a symmetric positive definite `G` (`n x n`, overwritten by its lower Cholesky factor,
/// blocked: each block column factored, then the trailing matrix updated by one product) and `B` (`n x m`).
fn cholesky_solve(g: &mut [f64], n: usize, b: &[f64], m: usize) -> Result<Vec<f64>, ModelError> {
    assert!(g.len() >= n * n && b.len() >= n * m);
    let mut j0 = 0;
    while j0 < n {
        let j1 = (j0 + BLOCK).min(n);
        // the diagonal block
        for j in j0..j1 {
            let mut d = g[j * n + j];
            for k in j0..j {
                d -= g[j * n + k] * g[j * n + k];
            }
            if d <= 0.0 || !d.is_finite() {
                return Err(ModelError::Train(format!(
                    "the probe's normal equations are not positive definite (pivot {j}: {d})"
                )));
            }
            let d = d.sqrt();
            g[j * n + j] = d;
            for i in j + 1..j1 {
                let mut s = g[i * n + j];
                for k in j0..j {
                    s -= g[i * n + k] * g[j * n + k];
                }
                g[i * n + j] = s / d;
            }
        }
        // the panel below it: L21 = A21 L11^-T
        for i in j1..n {
            for j in j0..j1 {
                let mut s = g[i * n + j];
                for k in j0..j {
                    s -= g[i * n + k] * g[j * n + k];
                }
                g[i * n + j] = s / g[j * n + j];
            }
        }
        // the trailing matrix: A22 -= L21 L21^T
        if j1 < n {
            let (rest, kb) = (n - j1, j1 - j0);
            let threads = rayon::current_num_threads();
            let par = if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            };
            let base = g.as_mut_ptr();
            // SAFETY: dst is the block rows j1.. x columns j1.., the operands rows j1.. x columns j0..j1 of the same
            // n x n buffer: disjoint regions, each inside it.
            unsafe {
                gemm::gemm(
                    rest,
                    rest,
                    kb,
                    base.add(j1 * n + j1),
                    1,
                    n as isize,
                    true,
                    base.add(j1 * n + j0),
                    1,
                    n as isize,
                    base.add(j1 * n + j0),
                    n as isize,
                    1,
                    1.0,
                    -1.0,
                    false,
                    false,
                    false,
                    par,
                );
            }
        }
        j0 = j1;
    }
    let mut w = b.to_vec();
    for c in 0..m {
        // L y = b, then L^T w = y
        for i in 0..n {
            let mut s = w[i * m + c];
            for k in 0..i {
                s -= g[i * n + k] * w[k * m + c];
            }
            w[i * m + c] = s / g[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = w[i * m + c];
            for k in i + 1..n {
                s -= g[k * n + i] * w[k * m + c];
            }
            w[i * m + c] = s / g[i * n + i];
        }
    }
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// 40 episodes of 25 rows: features of dimension 12, two targets.
    fn rows(
        target: impl Fn(&[f32], usize, usize) -> [f32; 2],
    ) -> (Vec<f32>, Vec<f32>, Vec<u64>, Vec<bool>) {
        let mut rng = Rng::new(5);
        let (mut x, mut y, mut ep, mut test) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for e in 0..40u64 {
            let offset: Vec<f32> = (0..12).map(|_| rng.normal() as f32).collect();
            for s in 0..25 {
                let f: Vec<f32> = offset
                    .iter()
                    .map(|o| o + 0.5 * rng.normal() as f32)
                    .collect();
                y.extend(target(&f, e as usize, s));
                x.extend(f);
                ep.push(e);
                test.push(e % 5 == 0);
            }
        }
        (x, y, ep, test)
    }

    /// The dual (kernel) form gives the primal's weights, and the blocked Cholesky (three blocks here) solves as
    /// the definition says.
    #[test]
    fn the_kernel_form_and_the_blocked_factorisation_give_the_normal_equations_solution() {
        let mut rng = Rng::new(3);
        let (rows_n, dim, t) = (230, 250, 3);
        let x: Vec<f64> = (0..rows_n * dim).map(|_| rng.normal()).collect();
        let y: Vec<f64> = (0..rows_n * t).map(|_| rng.normal()).collect();
        let rows: Vec<usize> = (0..rows_n).collect();
        let p = Ridge::normal_equations_in(&x, &y, dim, t, &rows, false);
        let d = Ridge::normal_equations_in(&x, &y, dim, t, &rows, true);
        for a in [1e-3, 1e-1] {
            let (wp, wd) = (p.solve(a).unwrap().w, d.solve(a).unwrap().w);
            let scale = wp.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let err = wp
                .iter()
                .zip(&wd)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                err <= 1e-8 * scale,
                "alpha {a}: max difference {err} (scale {scale})"
            );
            // G w = B with the penalty, checked against the unfactored matrix
            let Form::Primal { g, b } = &p.form else {
                unreachable!()
            };
            for i in 0..dim {
                for c in 0..t {
                    let lhs: f64 = (0..dim)
                        .map(|k| g[i * dim + k] * wp[k * t + c])
                        .sum::<f64>()
                        + a * rows_n as f64 * wp[i * t + c];
                    assert!(
                        (lhs - b[i * t + c]).abs() <= 1e-7 * (1.0 + b[i * t + c].abs()),
                        "row {i}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_known_linear_map_is_read_off_and_noise_is_not() {
        let mut rng = Rng::new(9);
        let noise: Vec<f32> = (0..1000 * 2).map(|_| rng.normal() as f32).collect();
        let (x, y, ep, test) = rows(|f, e, s| {
            let lin = 0.7 * f[0] - 1.3 * f[3] + 0.2 * f[11];
            [lin, noise[(e * 25 + s) * 2]]
        });
        let p = ridge_probe(&ProbeRows {
            x: &x,
            dim: 12,
            y: &y,
            targets: 2,
            episode: &ep,
            test: &test,
        })
        .unwrap();
        assert!(p.across[0] > 0.99 && p.within[0] > 0.99, "{p:?}");
        assert!(p.across[1].abs() < 0.05 && p.within[1].abs() < 0.1, "{p:?}");
        assert_eq!((p.fit_rows, p.test_rows), (800, 200));
    }

    /// A target set once per episode (a distractor joint) is readable across episodes and has nothing within them.
    #[test]
    fn a_target_constant_within_each_episode_scores_only_across_episodes() {
        let (x, y, ep, test) = rows(|f, _, _| [f[2], 0.0]);
        let (x2, y2): (Vec<f32>, Vec<f32>) = (x.clone(), {
            // the episode's first feature offset: the same for all its rows
            let mut y2 = y.clone();
            for (r, e) in ep.iter().enumerate() {
                let first = (*e as usize) * 25;
                y2[r * 2] = x[first * 12 + 2];
                y2[r * 2 + 1] = 0.0;
            }
            y2
        });
        let p = ridge_probe(&ProbeRows {
            x: &x2,
            dim: 12,
            y: &y2,
            targets: 2,
            episode: &ep,
            test: &test,
        })
        .unwrap();
        assert!(p.across[0] > 0.2, "{p:?}");
        assert!(
            p.within[0].is_nan(),
            "a target constant within episodes has no within-episode variance: {p:?}"
        );
        assert!(p.across[1].is_nan(), "a constant target has no r^2: {p:?}");
        let _ = y;
    }

    #[test]
    fn mismatched_rows_and_one_sided_splits_are_refused() {
        let r = ProbeRows {
            x: &[0.0; 6],
            dim: 3,
            y: &[0.0; 2],
            targets: 1,
            episode: &[0, 1],
            test: &[false, false],
        };
        assert!(
            ridge_probe(&r)
                .unwrap_err()
                .to_string()
                .contains("rows on both sides")
        );
        let r = ProbeRows {
            x: &[0.0; 5],
            dim: 3,
            y: &[0.0; 2],
            targets: 1,
            episode: &[0, 1],
            test: &[false, true],
        };
        assert!(
            ridge_probe(&r)
                .unwrap_err()
                .to_string()
                .contains("disagree")
        );
    }
}
