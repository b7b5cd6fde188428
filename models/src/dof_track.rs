//! What both filters of the estimated state share: one episode's filtering state per DoF ([`DofTrack`]) and the
//! measure of how much a fitted filter lowers the estimate's error ([`FilterGain`], [`gain_of`]). The moving
//! average (`dof_filter`) and the Kalman filter (`contact_filter`) import it; it imports neither.

use cacti_sim::OBJECT_DOF;
use serde::Serialize;

/// One episode's smoothing state: steps seen, the smoothed DoFs and (the Kalman filter's) their variances.
/// [`DofTrack::reset`] at each episode's start.
#[derive(Clone, Debug, Default)]
pub struct DofTrack {
    pub(crate) steps: usize,
    pub(crate) value: [f64; OBJECT_DOF],
    pub(crate) var: [f64; OBJECT_DOF],
}

impl DofTrack {
    pub fn new() -> DofTrack {
        DofTrack::default()
    }

    pub fn reset(&mut self) {
        self.steps = 0;
    }

    /// Smooths `dofs` in place with `floor(j)` as DoF `j`'s gain floor.
    pub(crate) fn step(&mut self, dofs: &mut [f64; OBJECT_DOF], floor: impl Fn(usize) -> f64) {
        self.steps += 1;
        let first = 1.0 / self.steps as f64;
        for (j, (v, d)) in self.value.iter_mut().zip(dofs.iter_mut()).enumerate() {
            let g = floor(j).max(first);
            *v += g * (*d - *v);
            *d = *v;
        }
    }
}

/// How much the fitted filter lowers the estimate's error on the rows it was fitted on.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FilterGain {
    /// Per DoF, mean squared error unsmoothed and smoothed, where it is the task's joint (NaN where it never is).
    pub target_mse: Vec<(f64, f64)>,
    /// The same where it is not.
    pub other_mse: Vec<(f64, f64)>,
    /// Per DoF over every row, the r^2 of the smoothed estimate (0 for a DoF that never varies).
    pub r2: Vec<f64>,
}

/// A fitted filter's errors: per side and DoF the rows, per DoF the true values' sum and sum of squares, and
/// `sse(side, j)`, the squared error of the unfiltered and of the filtered estimate there.
pub(crate) fn gain_of(
    rows: &[[f64; OBJECT_DOF]; 2],
    y: &[(f64, f64); OBJECT_DOF],
    sse: impl Fn(usize, usize) -> (f64, f64),
) -> FilterGain {
    let mut mse = [Vec::new(), Vec::new()];
    let mut sse_best = [0.0; OBJECT_DOF];
    for side in 0..2 {
        for j in 0..OBJECT_DOF {
            let n = rows[side][j];
            if n == 0.0 {
                mse[side].push((f64::NAN, f64::NAN));
                continue;
            }
            let (raw, best) = sse(side, j);
            sse_best[j] += best;
            mse[side].push((raw / n, best / n));
        }
    }
    let r2 = (0..OBJECT_DOF)
        .map(|j| {
            let n = rows[0][j] + rows[1][j];
            let (sy, syy) = y[j];
            let var = if n > 0.0 {
                syy / n - (sy / n).powi(2)
            } else {
                0.0
            };
            if var > 1e-12 {
                (1.0 - sse_best[j] / n / var).clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
        .collect();
    let [target_mse, other_mse] = mse;
    FilterGain {
        target_mse,
        other_mse,
        r2,
    }
}
