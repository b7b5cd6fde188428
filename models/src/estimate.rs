//! The estimated-state policy's perception: a supervised encoder's per-camera estimate of the 15 object DoFs
//! (its head output, standardized over its own frames) mapped to the simulator's units by a per-DoF linear
//! calibration, then the whole state observation rebuilt from it, the robot's proprioception and the context by the
//! geometry that the context implies ([`cacti_sim::ContextGeometry`]: no layout fact beyond the context). The calibration is the least-squares fit of each
//! true DoF on the cameras' mean estimate over the policy's training rows; on episodes the encoder never saw
//! (cross-fitting) it also shrinks a noisy estimate towards the mean, by as much as the estimate is noisy. A
//! calibration may carry a causal filter that smooths the estimate along each episode ([`crate::dof_filter`]).

use crate::dof_filter::{DofFilter, DofTrack};
use crate::error::ModelError;
use cacti_sim::kitchen::JOINT_OBJECTS;
use cacti_sim::{ContextGeometry, OBJECT_DOF, OBS_DIM};
use serde::{Deserialize, Serialize};

/// Where the estimate sits in an embedding row and how it maps to the simulator's DoFs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DofCalibration {
    pub cameras: usize,
    /// Embedding values per camera.
    pub dim: usize,
    /// Offset of the 15 object DoFs in each camera's estimate.
    pub dofs_at: usize,
    /// Per DoF, the weight of each camera's estimate (DoF-major: `cameras` values per DoF), so a camera that sees
    /// a joint well outweighs one that hardly sees it. Policies trained before 2026-12-20 hold one slope per DoF,
    /// applied to the cameras' mean: [`DofCalibration::from_meta`] reads them as equal weights.
    pub slope: Vec<f64>,
    pub intercept: Vec<f64>,
    /// Which DoFs the rebuilt state takes from the cameras.
    #[serde(default, skip_serializing_if = "is_all")]
    pub source: Estimate,
    /// Smoothing of the estimate along an episode ([`crate::dof_filter`]); none: each frame on its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter: Option<DofFilter>,
    /// Whether each joint's fit also reads the grasp cue ([`GRASP_REGRESSORS`]): the joint value that puts the
    /// joint's handle nearest to the hand, weighted by how near the hand is to it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub grasp: bool,
}

/// The grasp cue of every object joint: the joint value nearest the hand and the hand's distance from the handle
/// there ([`cacti_sim::ContextGeometry::grasp_cues`]).
pub type GraspCues = [(f64, f64); JOINT_OBJECTS];

/// How near (metres) the hand must be to a handle for its grasp cue to count: the cue's weight is
/// `exp(-(distance / GRASP_NEAR)^2)`.
pub const GRASP_NEAR: f64 = 0.05;

/// With grasp cues, a joint's regressors are, after its `cameras` estimates: the cue's weight w, w times the cue's
/// joint value, and w times each camera's estimate (so the fit can trust the cameras differently while the hand,
/// which may hide the joint from them, is at its handle).
pub const GRASP_REGRESSORS: usize = 2;

/// DoF `j`'s grasp cue as regressors: its weight `exp(-(distance / GRASP_NEAR)^2)` and its joint value (weight 0
/// for the kettle's DoFs, which have no handle).
fn cue(cues: &GraspCues, j: usize) -> (f64, f64) {
    let (q, d) = cues.get(j).copied().unwrap_or((0.0, f64::INFINITY));
    ((-(d / GRASP_NEAR).powi(2)).exp(), q)
}

/// Each DoF's hand nearness, the grasp cue's weight (0 for the kettle's DoFs).
pub fn nearness(cues: &GraspCues) -> [f64; OBJECT_DOF] {
    std::array::from_fn(|j| cue(cues, j).0)
}

/// One DoF's regressors for one row, into `out` (cleared first).
fn regressors(
    cameras: usize,
    dim: usize,
    dofs_at: usize,
    emb: &[f32],
    j: usize,
    cues: Option<&GraspCues>,
    out: &mut Vec<f64>,
) {
    out.clear();
    out.extend((0..cameras).map(|c| emb[c * dim + dofs_at + j] as f64));
    if let Some(cues) = cues {
        let (w, q) = cue(cues, j);
        out.push(w);
        out.push(w * q);
        for c in 0..cameras {
            out.push(w * out[c]);
        }
    }
}

/// Which object DoFs an estimated state takes from the cameras, as the `train_bc`
/// job's parameters name it.
pub use cacti_core::params::Estimate;

fn is_all(s: &Estimate) -> bool {
    *s == Estimate::All
}

/// Sums of a least-squares fit per DoF: true value on the cameras' estimates (one regressor per camera), and with
/// grasp cues on [`GRASP_REGRESSORS`] + `cameras` more.
#[derive(Clone, Debug)]
pub struct CalibrationFit {
    cameras: usize,
    dim: usize,
    dofs_at: usize,
    grasp: bool,
    n: f64,
    /// Per DoF: sum x (k regressors), sum y, sum x x^T (k^2), sum x y (k), sum y^2.
    sums: Vec<DofSums>,
    row: Vec<f64>,
}

#[derive(Clone, Debug)]
struct DofSums {
    x: Vec<f64>,
    y: f64,
    xx: Vec<f64>,
    xy: Vec<f64>,
    yy: f64,
}

/// Regressors per DoF.
fn regressor_count(cameras: usize, grasp: bool) -> usize {
    if grasp {
        2 * cameras + GRASP_REGRESSORS
    } else {
        cameras
    }
}

impl CalibrationFit {
    pub fn new(cameras: usize, dim: usize, dofs_at: usize) -> Result<CalibrationFit, ModelError> {
        if cameras == 0 || dofs_at + OBJECT_DOF > dim {
            return Err(ModelError::Train(format!(
                "an estimate of the {OBJECT_DOF} object DoFs at offset {dofs_at} does not fit embeddings of \
                 {cameras} camera(s) x {dim} values: the estimated-state input needs a supervised encoder's \
                 state estimate (`head_output = true`)"
            )));
        }
        Ok(CalibrationFit {
            cameras,
            dim,
            dofs_at,
            grasp: false,
            n: 0.0,
            sums: Vec::new(),
            row: Vec::new(),
        }
        .sized())
    }

    /// The same fit reading grasp cues too ([`CalibrationFit::add_cued`] then gives every row's cues).
    pub fn with_grasp(mut self) -> CalibrationFit {
        self.grasp = true;
        self.sized()
    }

    fn sized(mut self) -> CalibrationFit {
        let k = regressor_count(self.cameras, self.grasp);
        let zero = DofSums {
            x: vec![0.0; k],
            y: 0.0,
            xx: vec![0.0; k * k],
            xy: vec![0.0; k],
            yy: 0.0,
        };
        self.sums = vec![zero; OBJECT_DOF];
        self.n = 0.0;
        self
    }

    /// One row: its embeddings (`cameras x dim`) and the true observation (the DoFs at 18..33).
    pub fn add(&mut self, emb: &[f32], obs: &[f32]) -> Result<(), ModelError> {
        self.add_cued(emb, obs, None)
    }

    /// One row with its grasp cues (needed, and only read, by a fit [`CalibrationFit::with_grasp`]).
    pub fn add_cued(
        &mut self,
        emb: &[f32],
        obs: &[f32],
        cues: Option<&GraspCues>,
    ) -> Result<(), ModelError> {
        if emb.len() != self.cameras * self.dim || obs.len() < 18 + OBJECT_DOF {
            return Err(ModelError::Train(format!(
                "calibration row: {} embedding values (expected {} x {}), observation {}",
                emb.len(),
                self.cameras,
                self.dim,
                obs.len()
            )));
        }
        if self.grasp && cues.is_none() {
            return Err(ModelError::Train(
                "calibration row: a fit with grasp cues was given a row without them".into(),
            ));
        }
        let cues = if self.grasp { cues } else { None };
        let mut row = std::mem::take(&mut self.row);
        for (j, s) in self.sums.iter_mut().enumerate() {
            regressors(self.cameras, self.dim, self.dofs_at, emb, j, cues, &mut row);
            let k = row.len();
            let y = obs[18 + j] as f64;
            for a in 0..k {
                let xa = row[a];
                s.x[a] += xa;
                s.xy[a] += xa * y;
                for b in 0..k {
                    s.xx[a * k + b] += xa * row[b];
                }
            }
            s.y += y;
            s.yy += y * y;
        }
        self.row = row;
        self.n += 1.0;
        Ok(())
    }

    /// The fit, and per DoF the r^2 of the calibrated estimate on the rows it was fitted on.
    pub fn finish(&self) -> Result<(DofCalibration, Vec<f64>), ModelError> {
        if self.n < 2.0 {
            return Err(ModelError::Train(
                "calibrating the DoF estimate needs at least two rows".into(),
            ));
        }
        let (n, c) = (self.n, regressor_count(self.cameras, self.grasp));
        let (mut slope, mut intercept, mut r2) = (Vec::new(), Vec::new(), Vec::new());
        for s in &self.sums {
            let mx: Vec<f64> = s.x.iter().map(|v| v / n).collect();
            let my = s.y / n;
            let vy = s.yy / n - my * my;
            // centred normal equations: cov(x) w = cov(x, y)
            let mut a: Vec<f64> = (0..c * c)
                .map(|k| s.xx[k] / n - mx[k / c] * mx[k % c])
                .collect();
            let cxy: Vec<f64> = (0..c).map(|k| s.xy[k] / n - mx[k] * my).collect();
            // an estimate that does not vary (a DoF constant over the encoder's frames, or out of a camera's
            // view) says nothing: a little ridge gives it no weight, and a DoF no camera reads gets the mean
            let scale = (0..c).map(|k| a[k * c + k]).fold(0.0, f64::max);
            let w = if scale > 1e-12 {
                for k in 0..c {
                    a[k * c + k] += 1e-6 * scale;
                }
                // symmetric positive definite: conjugate gradient, exact in `c` (regressors) steps up to rounding
                let apply = |v: &[f64]| -> Vec<f64> {
                    (0..c)
                        .map(|r| (0..c).map(|k| a[r * c + k] * v[k]).sum())
                        .collect()
                };
                crate::cg::cg_solve(apply, &cxy, &vec![0.0; c], 4 * c, 1e-30)
            } else {
                vec![0.0; c]
            };
            let explained: f64 = w.iter().zip(&cxy).map(|(w, v)| w * v).sum();
            r2.push(if vy > 1e-12 {
                (explained / vy).clamp(0.0, 1.0)
            } else {
                0.0
            });
            intercept.push(my - w.iter().zip(&mx).map(|(w, m)| w * m).sum::<f64>());
            slope.extend(w);
        }
        Ok((
            DofCalibration {
                cameras: self.cameras,
                dim: self.dim,
                dofs_at: self.dofs_at,
                slope,
                intercept,
                source: Estimate::All,
                filter: None,
                grasp: self.grasp,
            },
            r2,
        ))
    }
}

impl DofCalibration {
    /// The estimated DoFs, in the simulator's units, from one row's embeddings (a calibration without grasp cues).
    pub fn dofs(&self, emb: &[f32]) -> Result<[f64; OBJECT_DOF], ModelError> {
        self.dofs_cued(emb, None)
    }

    /// The same, with the row's grasp cues (required by a calibration with `grasp`, ignored by one without).
    pub fn dofs_cued(
        &self,
        emb: &[f32],
        cues: Option<&GraspCues>,
    ) -> Result<[f64; OBJECT_DOF], ModelError> {
        let c = self.cameras;
        let k = regressor_count(c, self.grasp);
        if emb.len() != c * self.dim
            || self.dofs_at + OBJECT_DOF > self.dim
            || self.slope.len() != OBJECT_DOF * k
            || self.intercept.len() != OBJECT_DOF
        {
            return Err(ModelError::Weights(format!(
                "DoF calibration for {c} x {} embedding values{} ({} slopes, {} intercepts) applied to {} values",
                self.dim,
                if self.grasp { " and grasp cues" } else { "" },
                self.slope.len(),
                self.intercept.len(),
                emb.len()
            )));
        }
        let cues = match (self.grasp, cues) {
            (true, None) => {
                return Err(ModelError::Weights(
                    "a DoF calibration with grasp cues applied to a row without them".into(),
                ));
            }
            (true, Some(c)) => Some(c),
            (false, _) => None,
        };
        let mut d = [0.0; OBJECT_DOF];
        for (j, v) in d.iter_mut().enumerate() {
            let w = &self.slope[j * k..(j + 1) * k];
            let x = |cam: usize| emb[cam * self.dim + self.dofs_at + j] as f64;
            let mut sum = self.intercept[j] + (0..c).map(|cam| w[cam] * x(cam)).sum::<f64>();
            if let Some(cues) = cues {
                // the same regressors as the fit's (`regressors`), without building them
                let (near, q) = cue(cues, j);
                sum += w[c] * near + w[c + 1] * near * q;
                sum += (0..c)
                    .map(|cam| w[c + 2 + cam] * near * x(cam))
                    .sum::<f64>();
            }
            *v = sum;
        }
        Ok(d)
    }

    /// The state observation rebuilt in `geometry` (the task and its context alone): proprioception from `obs` (q and velocities,
    /// its first 18 values; nothing else of it is read), the DoFs from the cameras (smoothed along the episode by
    /// `track` where the calibration holds a filter: one track per episode, reset at its first step), goals from
    /// `context`.
    pub fn rebuild(
        &self,
        geometry: &ContextGeometry,
        emb: &[f32],
        obs: &[f32],
        context: &[f32],
        track: &mut DofTrack,
    ) -> Result<[f64; OBS_DIM], ModelError> {
        if obs.len() < 18 || context.len() < OBJECT_DOF {
            return Err(ModelError::Train(format!(
                "rebuilding a state: observation {} (expected at least 18), context {} (expected at least {OBJECT_DOF})",
                obs.len(),
                context.len()
            )));
        }
        let (mut q, mut qd, mut goal) = ([0.0; 9], [0.0; 9], [0.0; OBJECT_DOF]);
        for i in 0..9 {
            q[i] = obs[i] as f64;
            qd[i] = obs[9 + i] as f64;
        }
        let hand = self.grasp || self.filter.as_ref().is_some_and(DofFilter::reads_hand);
        let cues = hand.then(|| geometry.grasp_cues(&q));
        let mut dofs = self.dofs_cued(emb, cues.as_ref().filter(|_| self.grasp))?;
        for (g, &c) in goal.iter_mut().zip(context) {
            *g = c as f64;
        }
        if let Some(f) = &self.filter {
            let near = cues.as_ref().map(nearness).unwrap_or([0.0; OBJECT_DOF]);
            f.step(track, geometry.task(), &near, &goal, &mut dofs);
        }
        if self.source == Estimate::Target {
            let target = geometry.task().joint();
            for (j, d) in dofs.iter_mut().enumerate() {
                if j != target {
                    *d = goal[j];
                }
            }
        }
        Ok(geometry.observation_from(&q, &qd, &dofs, &goal))
    }

    pub fn to_meta(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    pub fn from_meta(s: &str) -> Result<DofCalibration, ModelError> {
        let mut cal: DofCalibration = serde_json::from_str(s)
            .map_err(|e| ModelError::Weights(format!("policy metadata `dof_calibration`: {e}")))?;
        if let Some(f) = &cal.filter {
            f.validate()?;
        }
        // before per-camera weights: one slope per DoF on the cameras' mean, i.e. equal weights
        if cal.cameras > 1 && cal.slope.len() == OBJECT_DOF {
            let c = cal.cameras;
            cal.slope = cal
                .slope
                .iter()
                .flat_map(|&a| std::iter::repeat_n(a / c as f64, c))
                .collect();
        }
        Ok(cal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cacti_sim::{Env, EnvConfig, Task};

    #[test]
    fn the_calibration_undoes_a_standardization_and_the_rebuild_matches_the_observation() {
        let mut env = Env::new(Task::SlideOpen, 2, 1, EnvConfig::default());
        let mut fit = CalibrationFit::new(2, 27, 9).unwrap();
        let mut o = env.reset(4);
        for t in 0..40 {
            let a: Vec<f64> = (0..9)
                .map(|i| ((t * 5 + i) as f64 * 0.9).sin() * 0.8)
                .collect();
            o = env.step(&a).unwrap().observation;
        }
        // an encoder's standardized estimate, (dof - 0.1) / 0.5 for every DoF in both cameras, on rows whose DoFs
        // all vary
        let estimate = |obs: &[f32]| -> Vec<f32> {
            let mut emb = vec![0.0f32; 54];
            for c in 0..2 {
                for j in 0..OBJECT_DOF {
                    emb[c * 27 + 9 + j] = ((obs[18 + j] as f64 - 0.1) / 0.5) as f32;
                }
            }
            emb
        };
        let real: Vec<f32> = o.iter().map(|&v| v as f32).collect();
        for t in 0..40 {
            let mut obs = real.clone();
            for j in 0..OBJECT_DOF {
                obs[18 + j] += (0.05 * ((t + 3 * j) as f64).sin()) as f32;
            }
            fit.add(&estimate(&obs), &obs).unwrap();
        }
        let (cal, r2) = fit.finish().unwrap();
        // both cameras read the same: the weight splits between them
        assert!(
            cal.slope.iter().all(|a| (a - 0.25).abs() < 1e-3),
            "{:?}",
            cal.slope
        );
        assert!(r2.iter().all(|&r| r > 0.999), "{r2:?}");
        let (emb, obs) = (estimate(&real), &real);
        let ctx: Vec<f32> = env.context().iter().map(|&v| v as f32).collect();
        let g = ContextGeometry::from_context_f32(env.task(), &ctx).unwrap();
        let r = cal
            .rebuild(&g, &emb, obs, &ctx, &mut DofTrack::new())
            .unwrap();
        for (i, (a, b)) in r.iter().zip(o.iter()).enumerate() {
            assert!((a - b).abs() < 1e-4, "value {i}: rebuilt {a}, observed {b}");
        }
        // through the policy's metadata (JSON: equal to the last bits or so)
        let back = DofCalibration::from_meta(&cal.to_meta()).unwrap();
        assert_eq!((back.cameras, back.dim, back.dofs_at), (2, 27, 9));
        for (a, b) in back
            .slope
            .iter()
            .chain(&back.intercept)
            .zip(cal.slope.iter().chain(&cal.intercept))
        {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // a policy's metadata from before per-camera weights: one slope per DoF on the cameras' mean
        let mut legacy: serde_json::Value = serde_json::from_str(&cal.to_meta()).unwrap();
        legacy["slope"] = serde_json::json!(vec![0.5; OBJECT_DOF]);
        let old = DofCalibration::from_meta(&legacy.to_string()).unwrap();
        assert_eq!(old.slope.len(), 2 * OBJECT_DOF);
        let (a, b) = (old.dofs(&emb).unwrap(), cal.dofs(&emb).unwrap());
        assert!(
            a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-3),
            "{a:?} vs {b:?}"
        );
        // the task's joint alone from the cameras: every other DoF at its goal, the target's as estimated
        let target = DofCalibration {
            source: Estimate::Target,
            ..cal.clone()
        };
        let back = DofCalibration::from_meta(&target.to_meta()).unwrap();
        assert_eq!(back.source, Estimate::Target);
        let mut off = emb.clone();
        for c in 0..2 {
            for j in 0..OBJECT_DOF {
                off[c * 27 + 9 + j] += 0.4; // every estimate 0.2 off
            }
        }
        let (t, a) = (
            target
                .rebuild(&g, &off, obs, &ctx, &mut DofTrack::new())
                .unwrap(),
            cal.rebuild(&g, &off, obs, &ctx, &mut DofTrack::new())
                .unwrap(),
        );
        let j = env.task().joint();
        for i in 0..OBJECT_DOF {
            let want = if i == j {
                o[18 + i] + 0.2
            } else {
                ctx[i] as f64
            };
            assert!(
                (t[18 + i] - want).abs() < 1e-3,
                "DoF {i}: {} vs {want}",
                t[18 + i]
            );
            assert!((a[18 + i] - o[18 + i] - 0.2).abs() < 1e-3, "DoF {i}");
        }
        // a wrong-sized row or embedding is refused, not read past
        assert!(cal.dofs(&emb[..27]).is_err());
        assert!(CalibrationFit::new(2, 15, 9).is_err());
        assert!(fit.clone().add(&emb[..10], obs).is_err());
        assert!(CalibrationFit::new(2, 27, 9).unwrap().finish().is_err());
    }

    #[test]
    fn a_grasp_cue_stands_in_for_cameras_the_hand_hides_the_joint_from() {
        // DoF 5: when the hand is at its handle (every other row) the camera sees noise and the hand's position
        // implies the value; elsewhere the camera reads it and the cue is far off
        let mut rng = crate::rng::Rng::new(9);
        let (mut plain, mut cued) = (
            CalibrationFit::new(1, OBJECT_DOF, 0).unwrap(),
            CalibrationFit::new(1, OBJECT_DOF, 0).unwrap().with_grasp(),
        );
        let mut rows = Vec::new();
        for i in 0..4000 {
            let mut obs = vec![0.0f32; 33];
            obs[18 + 5] = rng.uniform() as f32;
            let y = obs[23] as f64;
            let near = i % 2 == 0;
            let mut emb = vec![0.0f32; OBJECT_DOF];
            emb[5] = if near {
                rng.normal() as f32
            } else {
                (y + 0.05 * rng.normal()) as f32
            };
            let mut cues = [(0.0, 1.0); JOINT_OBJECTS];
            cues[5] = if near {
                (y + 0.01 * rng.normal(), 0.01)
            } else {
                (rng.uniform(), 0.5)
            };
            plain.add(&emb, &obs).unwrap();
            cued.add_cued(&emb, &obs, Some(&cues)).unwrap();
            rows.push((emb, obs, cues));
        }
        let ((_, r2_plain), (cal, r2)) = (plain.finish().unwrap(), cued.finish().unwrap());
        assert!(
            cal.grasp && cal.slope.len() == OBJECT_DOF * 4,
            "{}",
            cal.slope.len()
        );
        assert!(
            r2_plain[5] < 0.6 && r2[5] > 0.95,
            "{} -> {}",
            r2_plain[5],
            r2[5]
        );
        let err: f64 = rows
            .iter()
            .map(|(e, o, c)| (cal.dofs_cued(e, Some(c)).unwrap()[5] - o[23] as f64).powi(2))
            .sum::<f64>()
            / rows.len() as f64;
        assert!(err < 0.005, "mean squared error {err}");
        // through the metadata; a cued calibration wants cues, and a cued fit cued rows
        let back = DofCalibration::from_meta(&cal.to_meta()).unwrap();
        assert!(back.grasp);
        assert!(back.dofs(&rows[0].0).is_err());
        assert!(cued.add(&rows[0].0, &rows[0].1).is_err());
    }

    #[test]
    fn a_camera_that_reads_a_joint_outweighs_one_that_does_not() {
        // camera 0 reads every DoF (2 x value); camera 1 reads DoF 4 only as noise, the rest as camera 0 does
        let mut fit = CalibrationFit::new(2, OBJECT_DOF, 0).unwrap();
        let mut rng = crate::rng::Rng::new(5);
        let mut rows = Vec::new();
        for _ in 0..2000 {
            let obs: Vec<f32> = (0..33).map(|_| rng.normal() as f32).collect();
            let mut emb = vec![0.0f32; 2 * OBJECT_DOF];
            for j in 0..OBJECT_DOF {
                emb[j] = 2.0 * obs[18 + j] + 0.3 * rng.normal() as f32;
                emb[OBJECT_DOF + j] = if j == 4 {
                    rng.normal() as f32
                } else {
                    2.0 * obs[18 + j] + 0.3 * rng.normal() as f32
                };
            }
            fit.add(&emb, &obs).unwrap();
            rows.push((emb, obs));
        }
        let (cal, r2) = fit.finish().unwrap();
        let (w0, w1) = (cal.slope[4 * 2], cal.slope[4 * 2 + 1]);
        assert!(
            (w0 - 0.5).abs() < 0.03 && w1.abs() < 0.03,
            "DoF 4: {w0}, {w1}"
        );
        // where both read it, averaging them beats either alone
        assert!(r2[4] > 0.95 && r2[0] > r2[4], "{r2:?}");
        // the mean of the two cameras would halve DoF 4's precision: the fit's error is the good camera's
        let err: f64 = rows
            .iter()
            .map(|(e, o)| (cal.dofs(e).unwrap()[4] - o[22] as f64).powi(2))
            .sum::<f64>()
            / rows.len() as f64;
        assert!(err < 0.03, "mean squared error {err}");
    }
}
