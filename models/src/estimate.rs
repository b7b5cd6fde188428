//! The estimated-state policy's perception: a supervised encoder's per-camera estimate of the 15 object DoFs
//! (its head output, standardized over its own frames) mapped to the simulator's units by a per-DoF linear
//! calibration, then the whole state observation rebuilt from it, the robot's proprioception and the context by the
//! simulator's geometry ([`cacti_sim::Env::observation_from`]). The calibration is the least-squares fit of each
//! true DoF on the cameras' mean estimate over the policy's training rows; on episodes the encoder never saw
//! (cross-fitting) it also shrinks a noisy estimate towards the mean, by as much as the estimate is noisy.

use crate::error::ModelError;
use cacti_sim::{Env, OBJECT_DOF, OBS_DIM};
use serde::{Deserialize, Serialize};

/// Where the estimate sits in an embedding row and how it maps to the simulator's DoFs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DofCalibration {
    pub cameras: usize,
    /// Embedding values per camera.
    pub dim: usize,
    /// Offset of the 15 object DoFs in each camera's estimate.
    pub dofs_at: usize,
    pub slope: Vec<f64>,
    pub intercept: Vec<f64>,
}

/// Sums of a least-squares fit per DoF: true value on the cameras' mean estimate.
#[derive(Clone, Debug)]
pub struct CalibrationFit {
    cameras: usize,
    dim: usize,
    dofs_at: usize,
    n: f64,
    sums: Vec<[f64; 5]>, // x, y, xx, xy, yy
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
            n: 0.0,
            sums: vec![[0.0; 5]; OBJECT_DOF],
        })
    }

    /// One row: its embeddings (`cameras x dim`) and the true observation (the DoFs at 18..33).
    pub fn add(&mut self, emb: &[f32], obs: &[f32]) -> Result<(), ModelError> {
        if emb.len() != self.cameras * self.dim || obs.len() < 18 + OBJECT_DOF {
            return Err(ModelError::Train(format!(
                "calibration row: {} embedding values (expected {} x {}), observation {}",
                emb.len(),
                self.cameras,
                self.dim,
                obs.len()
            )));
        }
        let mean = camera_mean(emb, self.cameras, self.dim, self.dofs_at);
        for (j, s) in self.sums.iter_mut().enumerate() {
            let (x, y) = (mean[j], obs[18 + j] as f64);
            s[0] += x;
            s[1] += y;
            s[2] += x * x;
            s[3] += x * y;
            s[4] += y * y;
        }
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
        let n = self.n;
        let (mut slope, mut intercept, mut r2) = (Vec::new(), Vec::new(), Vec::new());
        for s in &self.sums {
            let (mx, my) = (s[0] / n, s[1] / n);
            let vx = s[2] / n - mx * mx;
            let vy = s[4] / n - my * my;
            let cxy = s[3] / n - mx * my;
            // an estimate that does not vary (a DoF constant over the encoder's frames) says nothing: the mean
            let a = if vx > 1e-12 { cxy / vx } else { 0.0 };
            slope.push(a);
            intercept.push(my - a * mx);
            r2.push(if vx > 1e-12 && vy > 1e-12 {
                cxy * cxy / (vx * vy)
            } else {
                0.0
            });
        }
        Ok((
            DofCalibration {
                cameras: self.cameras,
                dim: self.dim,
                dofs_at: self.dofs_at,
                slope,
                intercept,
            },
            r2,
        ))
    }
}

fn camera_mean(emb: &[f32], cameras: usize, dim: usize, at: usize) -> [f64; OBJECT_DOF] {
    let mut m = [0.0; OBJECT_DOF];
    for c in 0..cameras {
        for (j, v) in m.iter_mut().enumerate() {
            *v += emb[c * dim + at + j] as f64 / cameras as f64;
        }
    }
    m
}

impl DofCalibration {
    /// The estimated DoFs, in the simulator's units, from one row's embeddings.
    pub fn dofs(&self, emb: &[f32]) -> Result<[f64; OBJECT_DOF], ModelError> {
        if emb.len() != self.cameras * self.dim
            || self.slope.len() != OBJECT_DOF
            || self.intercept.len() != OBJECT_DOF
        {
            return Err(ModelError::Weights(format!(
                "DoF calibration for {} x {} embedding values ({} slopes, {} intercepts) applied to {} values",
                self.cameras,
                self.dim,
                self.slope.len(),
                self.intercept.len(),
                emb.len()
            )));
        }
        let mut d = camera_mean(emb, self.cameras, self.dim, self.dofs_at);
        for (j, v) in d.iter_mut().enumerate() {
            *v = self.slope[j] * *v + self.intercept[j];
        }
        Ok(d)
    }

    /// The state observation rebuilt in `env`'s layout and task: proprioception from `obs` (q and velocities,
    /// its first 18 values; nothing else of it is read), the DoFs from the cameras, goals from `context`.
    pub fn rebuild(
        &self,
        env: &Env,
        emb: &[f32],
        obs: &[f32],
        context: &[f32],
    ) -> Result<[f64; OBS_DIM], ModelError> {
        if obs.len() < 18 || context.len() < OBJECT_DOF {
            return Err(ModelError::Train(format!(
                "rebuilding a state: observation {} (expected at least 18), context {} (expected at least {OBJECT_DOF})",
                obs.len(),
                context.len()
            )));
        }
        let dofs = self.dofs(emb)?;
        let (mut q, mut qd, mut goal) = ([0.0; 9], [0.0; 9], [0.0; OBJECT_DOF]);
        for i in 0..9 {
            q[i] = obs[i] as f64;
            qd[i] = obs[9 + i] as f64;
        }
        for (g, &c) in goal.iter_mut().zip(context) {
            *g = c as f64;
        }
        Ok(env.observation_from(&q, &qd, &dofs, &goal))
    }

    pub fn to_meta(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    pub fn from_meta(s: &str) -> Result<DofCalibration, ModelError> {
        serde_json::from_str(s)
            .map_err(|e| ModelError::Weights(format!("policy metadata `dof_calibration`: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cacti_sim::{EnvConfig, Task};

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
        assert!(
            cal.slope.iter().all(|a| (a - 0.5).abs() < 1e-3),
            "{:?}",
            cal.slope
        );
        assert!(r2.iter().all(|&r| r > 0.999), "{r2:?}");
        let (emb, obs) = (estimate(&real), &real);
        let ctx: Vec<f32> = env.context().iter().map(|&v| v as f32).collect();
        let r = cal.rebuild(&env, &emb, obs, &ctx).unwrap();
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
        // a wrong-sized row or embedding is refused, not read past
        assert!(cal.dofs(&emb[..27]).is_err());
        assert!(CalibrationFit::new(2, 15, 9).is_err());
        assert!(fit.clone().add(&emb[..10], obs).is_err());
        assert!(CalibrationFit::new(2, 27, 9).unwrap().finish().is_err());
    }
}
