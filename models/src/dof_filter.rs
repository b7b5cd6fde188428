//! Causal smoothing of the cameras' calibrated DoF estimate along an episode ([`DofFilter`]: a moving average, or
//! the hand-gated Kalman filter of [`crate::contact_filter`]), and the moving average's fit. Per DoF, an exponential
//! moving average whose gain starts at 1/t (the running mean of the first frames) and floors at a fitted gain: a
//! joint that does not move is averaged over the whole episode, one that moves is followed with little lag. The
//! floor is fitted per DoF twice, for the episodes whose task turns that joint and for the others (where it
//! seldom moves), by the least squared error of the smoothed estimate against the true DoF over the policy's
//! training episodes, from a fixed grid that includes 1 (no smoothing): on those episodes the filter can only
//! lower the estimate's error.

use crate::contact_filter::ContactFilter;
use crate::dof_track::gain_of;
pub use crate::dof_track::{DofTrack, FilterGain};
use crate::error::ModelError;
use cacti_sim::{OBJECT_DOF, Task};
use serde::{Deserialize, Serialize};

/// How a calibrated estimate is smoothed along an episode. Untagged: a policy's metadata from before the Kalman
/// filter holds a moving average's fields alone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DofFilter {
    Ema(EmaFilter),
    Contact(ContactFilter),
}

impl DofFilter {
    pub fn validate(&self) -> Result<(), ModelError> {
        match self {
            DofFilter::Ema(f) => f.validate(),
            DofFilter::Contact(f) => f.validate(),
        }
    }

    /// Whether its steps read the hand's nearness to each joint's handle.
    pub fn reads_hand(&self) -> bool {
        matches!(self, DofFilter::Contact(_))
    }

    /// One step of an episode of `task`: `dofs` (this step's calibrated estimate) becomes the smoothed estimate;
    /// `near`, each DoF's hand nearness, and `goal`, the goals in the episode's context, are read by the Kalman
    /// filter alone.
    pub fn step(
        &self,
        track: &mut DofTrack,
        task: Task,
        near: &[f64; OBJECT_DOF],
        goal: &[f64; OBJECT_DOF],
        dofs: &mut [f64; OBJECT_DOF],
    ) {
        match self {
            DofFilter::Ema(f) => f.step(track, task.joint(), dofs),
            DofFilter::Contact(f) => f.step(track, task, near, goal, dofs),
        }
    }
}

/// The gains' floors tried by [`FilterFit`], 1 (no smoothing) first.
pub const GAINS: [f64; 14] = [
    1.0, 0.7, 0.5, 0.35, 0.25, 0.18, 0.12, 0.08, 0.05, 0.035, 0.025, 0.018, 0.012, 0.008,
];

/// Per DoF, the floor of the smoothing gain: `target[j]` where DoF `j` is the task's joint, `other[j]` elsewhere.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmaFilter {
    pub target: Vec<f64>,
    pub other: Vec<f64>,
}

impl EmaFilter {
    pub fn validate(&self) -> Result<(), ModelError> {
        let ok = |g: &Vec<f64>| g.len() == OBJECT_DOF && g.iter().all(|&v| v > 0.0 && v <= 1.0);
        if ok(&self.target) && ok(&self.other) {
            Ok(())
        } else {
            Err(ModelError::Weights(format!(
                "DoF filter: {} target and {} other gains (expected {OBJECT_DOF} each, in (0, 1])",
                self.target.len(),
                self.other.len()
            )))
        }
    }

    /// One step of an episode whose task turns DoF `target`: `dofs` (this step's calibrated estimate) becomes the
    /// smoothed estimate.
    pub fn step(&self, track: &mut DofTrack, target: usize, dofs: &mut [f64; OBJECT_DOF]) {
        track.step(dofs, |j| {
            if j == target {
                self.target[j]
            } else {
                self.other[j]
            }
        });
    }
}

/// Squared errors of the smoothed estimate for every gain of [`GAINS`], per DoF, split by whether the DoF is the
/// episode's task's joint; accumulated one episode's steps at a time (bounded memory).
#[derive(Clone, Debug)]
pub struct FilterFit {
    /// One track per gain.
    tracks: Vec<DofTrack>,
    /// [target or other][DoF][gain]
    sse: [Vec<[f64; GAINS.len()]>; 2],
    rows: [[f64; OBJECT_DOF]; 2],
    /// Per DoF over every row: sum of the true value and of its square.
    y: [(f64, f64); OBJECT_DOF],
}

impl Default for FilterFit {
    fn default() -> Self {
        FilterFit::new()
    }
}

impl FilterFit {
    pub fn new() -> FilterFit {
        FilterFit {
            tracks: vec![DofTrack::new(); GAINS.len()],
            sse: [
                vec![[0.0; GAINS.len()]; OBJECT_DOF],
                vec![[0.0; GAINS.len()]; OBJECT_DOF],
            ],
            rows: [[0.0; OBJECT_DOF]; 2],
            y: [(0.0, 0.0); OBJECT_DOF],
        }
    }

    /// Call at each episode's first step.
    pub fn begin_episode(&mut self) {
        self.tracks.iter_mut().for_each(DofTrack::reset);
    }

    /// One step: the calibrated (unsmoothed) estimate, the true DoFs, the task's joint.
    pub fn add(
        &mut self,
        raw: &[f64; OBJECT_DOF],
        truth: &[f32],
        target: usize,
    ) -> Result<(), ModelError> {
        if truth.len() != OBJECT_DOF || target >= OBJECT_DOF {
            return Err(ModelError::Train(format!(
                "filter fit: {} true DoFs (expected {OBJECT_DOF}), target joint {target}",
                truth.len()
            )));
        }
        for (g, track) in self.tracks.iter_mut().enumerate() {
            let mut d = *raw;
            track.step(&mut d, |_| GAINS[g]);
            for j in 0..OBJECT_DOF {
                let e = d[j] - truth[j] as f64;
                self.sse[usize::from(j != target)][j][g] += e * e;
            }
        }
        for j in 0..OBJECT_DOF {
            self.rows[usize::from(j != target)][j] += 1.0;
            let y = truth[j] as f64;
            self.y[j].0 += y;
            self.y[j].1 += y * y;
        }
        Ok(())
    }

    /// The least-error gain per DoF and side (1, no smoothing, where a side has no rows), and the errors.
    pub fn finish(&self) -> (EmaFilter, FilterGain) {
        let mut gains = [vec![1.0; OBJECT_DOF], vec![1.0; OBJECT_DOF]];
        let mut best = [[0; OBJECT_DOF]; 2];
        for side in 0..2 {
            for j in 0..OBJECT_DOF {
                let sse = &self.sse[side][j];
                // first of the least: ties keep the larger gain (less lag)
                best[side][j] =
                    (0..GAINS.len()).fold(0, |b, g| if sse[g] < sse[b] { g } else { b });
                gains[side][j] = GAINS[best[side][j]];
            }
        }
        let gain = gain_of(&self.rows, &self.y, |side, j| {
            (self.sse[side][j][0], self.sse[side][j][best[side][j]])
        });
        let [target, other] = gains;
        (EmaFilter { target, other }, gain)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn a_still_joint_is_averaged_and_a_moving_one_followed() {
        // DoF 0 is the task's joint: a ramp from 0 to 1 over steps 20..60; every other DoF stays at 0.3.
        // The estimate is the truth plus white noise (sd 0.2).
        let mut rng = Rng::new(3);
        let mut fit = FilterFit::new();
        let truth_at = |t: usize| {
            let mut d = [0.3f32; OBJECT_DOF];
            d[0] = ((t as f32 - 20.0) / 40.0).clamp(0.0, 1.0);
            d
        };
        for _ in 0..40 {
            fit.begin_episode();
            for t in 0..100 {
                let truth = truth_at(t);
                let raw: [f64; OBJECT_DOF] =
                    std::array::from_fn(|j| truth[j] as f64 + 0.2 * rng.normal());
                fit.add(&raw, &truth, 0).unwrap();
            }
        }
        let (filter, gain) = fit.finish();
        filter.validate().unwrap();
        // the still joints: the smallest gains; the ramp: a gain between
        assert!(filter.other[1..].iter().all(|&g| g <= 0.025), "{filter:?}");
        assert!(
            filter.target[0] < 1.0 && filter.target[0] > 0.05,
            "{filter:?}"
        );
        // DoF 0 is never a non-target joint here, the others never the target
        assert!(gain.other_mse[0].0.is_nan() && filter.other[0] == 1.0);
        assert!(gain.target_mse[1].0.is_nan());
        for (raw, smooth) in gain.other_mse[1..].iter().chain(&gain.target_mse[..1]) {
            assert!(smooth < raw, "{raw} -> {smooth}");
        }
        // the ramp's r^2 (the only DoF that varies: variance ~0.173, so the raw estimate's ~0.77) rises
        assert!(gain.r2[0] > 0.85 && gain.r2[3] == 0.0, "{:?}", gain.r2);
        // the still joints' error falls several times (white noise averaged over the episode)
        assert!(
            gain.other_mse[3].1 < gain.other_mse[3].0 / 5.0,
            "{:?}",
            gain.other_mse[3]
        );
        // applied causally: the first step is the raw estimate, a reset starts over
        let mut track = DofTrack::new();
        let mut d = [0.5; OBJECT_DOF];
        filter.step(&mut track, 0, &mut d);
        assert_eq!(d, [0.5; OBJECT_DOF]);
        let mut d = [0.7; OBJECT_DOF];
        filter.step(&mut track, 0, &mut d);
        assert!(
            (d[3] - 0.6).abs() < 1e-12,
            "the running mean of two: {}",
            d[3]
        );
        track.reset();
        let mut d = [0.9; OBJECT_DOF];
        filter.step(&mut track, 0, &mut d);
        assert_eq!(d, [0.9; OBJECT_DOF]);
        // bad inputs are refused
        assert!(fit.add(&[0.0; OBJECT_DOF], &[0.0; 3], 0).is_err());
        assert!(
            fit.add(&[0.0; OBJECT_DOF], &[0.0; OBJECT_DOF], OBJECT_DOF)
                .is_err()
        );
        assert!(
            EmaFilter {
                target: vec![0.0; OBJECT_DOF],
                other: vec![1.0; OBJECT_DOF]
            }
            .validate()
            .is_err()
        );
    }
}
