//! A Kalman filter per object DoF along an episode that knows where each episode starts and when a joint can
//! move, and its fit. The state starts at the episode's start as the task and the context predict it (per task and
//! DoF, the least-squares line of the true DoF at the first step of the policy's training episodes on that DoF's
//! goal in the context, and the residual variance: the task's joint starts alike in every episode of a task, and
//! a joint the task does not name starts at its goal, which the augment stage randomizes per episode); its
//! process noise is small while the hand is away from the joint's handle, where nothing moves the joint, and large
//! while the hand is at it (the grasp cue's weight, [`crate::estimate::GRASP_NEAR`]); each step's measurement is the
//! calibrated camera estimate, its error variance that estimate's mean squared error on the training rows. Per DoF
//! and side (the task's joint or another), the two process noises, in units of that variance, are fitted by the
//! least squared error of the filtered estimate against the true DoF over the policy's training episodes, from a
//! fixed grid whose largest value follows the cameras (in effect no filter). Unlike a moving average
//! ([`crate::dof_filter::EmaFilter`]) it follows a joint the hand moves at once and holds one the hand leaves.

use crate::dof_track::{DofTrack, FilterGain, gain_of};
use crate::error::ModelError;
use cacti_sim::{OBJECT_DOF, Task};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The process noises tried by [`ContactFit`] (per step, in units of the measurement's error variance): 0 holds
/// the joint where it is, the last follows the cameras.
pub const RATIOS: [f64; 11] = [0.0, 1e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 10.0, 1e4];

/// One side's parameters (where DoF `j` is the task's joint, or where it is not), per DoF.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactSide {
    /// The calibrated estimate's error variance (simulator units squared).
    pub noise: Vec<f64>,
    /// Process noise per step while the hand is away from the joint's handle, in units of `noise`.
    pub far: Vec<f64>,
    /// The same while the hand is at it (the cue's weight 1; between, linearly in the weight).
    pub near: Vec<f64>,
}

/// The true DoFs at an episode's first step over the training episodes of one task, per DoF: their mean, and the
/// line on the DoF's goal in the context, `mean + slope (goal - goal_mean)`, with its residual variance `var`.
/// Filters fitted before the line (2026-12-20) hold `mean` and `var` alone: a slope of 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskStart {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub slope: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub goal_mean: Vec<f64>,
}

impl TaskStart {
    /// DoF `j`'s predicted start for an episode whose context holds `goal`.
    fn at(&self, j: usize, goal: &[f64; OBJECT_DOF]) -> f64 {
        match (self.slope.get(j), self.goal_mean.get(j)) {
            (Some(b), Some(m)) => self.mean[j] + b * (goal[j] - m),
            _ => self.mean[j],
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactFilter {
    pub on_target: ContactSide,
    pub off_target: ContactSide,
    /// By task name; a task without one starts from its first measurement.
    pub starts: BTreeMap<String, TaskStart>,
}

/// One DoF's filter state: the estimate and its variance in units of the measurement's.
fn kalman_step(x: &mut f64, p: &mut f64, first: Option<(f64, f64)>, process: f64, z: f64) {
    match first {
        // the start's prior, then this step's measurement
        Some((mean, var)) => {
            *x = mean;
            *p = var;
        }
        None => *p += process,
    }
    let k = if p.is_finite() { *p / (*p + 1.0) } else { 1.0 };
    *x += k * (z - *x);
    *p = if p.is_finite() { (1.0 - k) * *p } else { 1.0 };
}

/// DoF `j`'s start in units of `noise` (an unknown start: infinite variance, so the first measurement).
fn start_of(
    start: Option<&TaskStart>,
    goal: &[f64; OBJECT_DOF],
    noise: f64,
    j: usize,
) -> (f64, f64) {
    match start {
        Some(s) => (s.at(j, goal), s.var[j] / noise.max(1e-12)),
        None => (0.0, f64::INFINITY),
    }
}

impl ContactFilter {
    pub fn validate(&self) -> Result<(), ModelError> {
        let all =
            |v: &Vec<f64>, ok: fn(f64) -> bool| v.len() == OBJECT_DOF && v.iter().all(|&x| ok(x));
        let positive = |x: f64| x.is_finite() && x > 0.0;
        let non_negative = |x: f64| x.is_finite() && x >= 0.0;
        let side = |s: &ContactSide| {
            all(&s.noise, positive) && all(&s.far, non_negative) && all(&s.near, non_negative)
        };
        let line = |s: &TaskStart| {
            let none = s.slope.is_empty() && s.goal_mean.is_empty();
            none || all(&s.slope, f64::is_finite) && all(&s.goal_mean, f64::is_finite)
        };
        let starts = self.starts.iter().all(|(t, s)| {
            t.parse::<Task>().is_ok()
                && all(&s.mean, f64::is_finite)
                && all(&s.var, non_negative)
                && line(s)
        });
        if side(&self.on_target) && side(&self.off_target) && starts {
            Ok(())
        } else {
            Err(ModelError::Weights(format!(
                "contact filter: expected {OBJECT_DOF} positive noises and {OBJECT_DOF} non-negative process noises per \
                 side, and {OBJECT_DOF} means, non-negative variances (and slopes and goal means, or none) per start of a \
                 known task"
            )))
        }
    }

    /// One step of an episode of `task`: `near` is each DoF's hand nearness (the grasp cue's weight, 0 for a DoF
    /// without a handle), `goal` the goals in the episode's context, `dofs` this step's calibrated estimate, which
    /// becomes the filtered one.
    pub fn step(
        &self,
        track: &mut DofTrack,
        task: Task,
        near: &[f64; OBJECT_DOF],
        goal: &[f64; OBJECT_DOF],
        dofs: &mut [f64; OBJECT_DOF],
    ) {
        let first = track.steps == 0;
        track.steps += 1;
        let start = if first {
            self.starts.get(&task.name())
        } else {
            None
        };
        let target = task.joint();
        for j in 0..OBJECT_DOF {
            let s = if j == target {
                &self.on_target
            } else {
                &self.off_target
            };
            let init = first.then(|| start_of(start, goal, s.noise[j], j));
            let process = s.far[j] + (s.near[j] - s.far[j]) * near[j];
            kalman_step(
                &mut track.value[j],
                &mut track.var[j],
                init,
                process,
                dofs[j],
            );
            dofs[j] = track.value[j];
        }
    }
}

/// One step of a training episode, as the fit reads it.
pub struct FitRow<'a> {
    pub task: Task,
    /// Whether it is the episode's first step.
    pub first: bool,
    /// The calibrated (unfiltered) estimate.
    pub raw: &'a [f64; OBJECT_DOF],
    pub truth: &'a [f32],
    /// Each DoF's hand nearness.
    pub near: &'a [f64; OBJECT_DOF],
    /// The goals in the episode's context.
    pub goal: &'a [f64; OBJECT_DOF],
}

/// Sums of one task's starts per DoF: of the goal g, the true start y, g^2, y^2 and g y.
#[derive(Clone, Debug, Default)]
struct StartSums {
    n: f64,
    g: [f64; OBJECT_DOF],
    y: [f64; OBJECT_DOF],
    gg: [f64; OBJECT_DOF],
    yy: [f64; OBJECT_DOF],
    gy: [f64; OBJECT_DOF],
}

impl StartSums {
    fn finish(&self) -> TaskStart {
        let n = self.n;
        let (mut mean, mut var, mut slope, mut goal_mean) = (vec![], vec![], vec![], vec![]);
        for j in 0..OBJECT_DOF {
            let (mg, my) = (self.g[j] / n, self.y[j] / n);
            let vg = self.gg[j] / n - mg * mg;
            let vy = (self.yy[j] / n - my * my).max(0.0);
            let c = self.gy[j] / n - mg * my;
            // a goal that does not vary over the task's episodes (its own joint's) says nothing: the mean alone
            let b = if vg > 1e-9 { c / vg } else { 0.0 };
            mean.push(my);
            goal_mean.push(mg);
            slope.push(b);
            var.push((vy - b * c).max(0.0));
        }
        TaskStart {
            mean,
            var,
            slope,
            goal_mean,
        }
    }
}

/// The first pass of the fit: the tasks' starts and the estimate's error variance per DoF and side.
#[derive(Clone, Debug, Default)]
pub struct ContactPrior {
    /// By task name.
    starts: BTreeMap<String, StartSums>,
    /// [target or other][DoF]: rows, squared error.
    sse: [[(f64, f64); OBJECT_DOF]; 2],
}

fn check(truth: &[f32], what: &str) -> Result<(), ModelError> {
    if truth.len() != OBJECT_DOF {
        return Err(ModelError::Train(format!(
            "{what}: {} true DoFs (expected {OBJECT_DOF})",
            truth.len()
        )));
    }
    Ok(())
}

impl ContactPrior {
    pub fn new() -> ContactPrior {
        ContactPrior::default()
    }

    /// One step of a training episode.
    pub fn add(&mut self, row: &FitRow) -> Result<(), ModelError> {
        let (task, raw, truth) = (row.task, row.raw, row.truth);
        check(truth, "contact filter's start")?;
        if row.first {
            let e = self.starts.entry(task.name()).or_default();
            e.n += 1.0;
            for j in 0..OBJECT_DOF {
                let (g, y) = (row.goal[j], truth[j] as f64);
                e.g[j] += g;
                e.y[j] += y;
                e.gg[j] += g * g;
                e.yy[j] += y * y;
                e.gy[j] += g * y;
            }
        }
        let target = task.joint();
        for j in 0..OBJECT_DOF {
            let e = raw[j] - truth[j] as f64;
            let s = &mut self.sse[usize::from(j != target)][j];
            s.0 += 1.0;
            s.1 += e * e;
        }
        Ok(())
    }

    /// The second pass, over the same rows in the same order.
    pub fn finish(&self) -> ContactFit {
        let starts = self
            .starts
            .iter()
            .map(|(t, sums)| (t.clone(), sums.finish()))
            .collect();
        // a DoF never seen on a side, or estimated exactly: a unit variance (its filter is then never used, or
        // follows the cameras)
        let noise = |side: usize| -> Vec<f64> {
            self.sse[side]
                .iter()
                .map(|&(n, e)| if n > 0.0 && e / n > 1e-12 { e / n } else { 1.0 })
                .collect()
        };
        ContactFit::new(noise(0), noise(1), starts)
    }
}

const GRID: usize = RATIOS.len() * RATIOS.len();

/// The second pass: squared errors of the filtered estimate for every (far, near) pair of [`RATIOS`], per DoF and
/// side, accumulated one episode's steps at a time (bounded memory).
#[derive(Clone, Debug)]
pub struct ContactFit {
    noise: [Vec<f64>; 2],
    starts: BTreeMap<String, TaskStart>,
    /// One filter state per grid pair.
    tracks: Vec<DofTrack>,
    /// [target or other][DoF][grid pair]; [..][..][GRID] is the unfiltered estimate's.
    sse: [Vec<[f64; GRID + 1]>; 2],
    rows: [[f64; OBJECT_DOF]; 2],
    y: [(f64, f64); OBJECT_DOF],
}

impl ContactFit {
    fn new(on: Vec<f64>, off: Vec<f64>, starts: BTreeMap<String, TaskStart>) -> ContactFit {
        ContactFit {
            noise: [on, off],
            starts,
            tracks: vec![DofTrack::new(); GRID],
            sse: [
                vec![[0.0; GRID + 1]; OBJECT_DOF],
                vec![[0.0; GRID + 1]; OBJECT_DOF],
            ],
            rows: [[0.0; OBJECT_DOF]; 2],
            y: [(0.0, 0.0); OBJECT_DOF],
        }
    }

    /// One step, as [`ContactPrior::add`] read it.
    pub fn add(&mut self, row: &FitRow) -> Result<(), ModelError> {
        let (task, first, raw, truth, near) = (row.task, row.first, row.raw, row.truth, row.near);
        check(truth, "contact filter fit")?;
        if first {
            self.tracks.iter_mut().for_each(DofTrack::reset);
        }
        let start = if first {
            self.starts.get(&task.name())
        } else {
            None
        };
        let target = task.joint();
        for (g, track) in self.tracks.iter_mut().enumerate() {
            let (far, nr) = (RATIOS[g / RATIOS.len()], RATIOS[g % RATIOS.len()]);
            for j in 0..OBJECT_DOF {
                let side = usize::from(j != target);
                let init = first.then(|| start_of(start, row.goal, self.noise[side][j], j));
                let (x, p) = (&mut track.value[j], &mut track.var[j]);
                kalman_step(x, p, init, far + (nr - far) * near[j], raw[j]);
                let e = *x - truth[j] as f64;
                self.sse[side][j][g] += e * e;
            }
            track.steps += 1;
        }
        for j in 0..OBJECT_DOF {
            let side = usize::from(j != target);
            let e = raw[j] - truth[j] as f64;
            self.sse[side][j][GRID] += e * e;
            self.rows[side][j] += 1.0;
            let y = truth[j] as f64;
            self.y[j].0 += y;
            self.y[j].1 += y * y;
        }
        Ok(())
    }

    /// The least-error (far, near) pair per DoF and side (the cameras' own, the grid's last, where a side has no
    /// rows), and the errors.
    pub fn finish(self) -> (ContactFilter, FilterGain) {
        let follow = RATIOS[RATIOS.len() - 1];
        let mut sides = [
            (vec![follow; OBJECT_DOF], vec![follow; OBJECT_DOF]),
            (vec![follow; OBJECT_DOF], vec![follow; OBJECT_DOF]),
        ];
        let mut best = [[GRID; OBJECT_DOF]; 2];
        for side in 0..2 {
            for j in 0..OBJECT_DOF {
                if self.rows[side][j] == 0.0 {
                    continue;
                }
                let sse = &self.sse[side][j];
                let b = (0..GRID).fold(GRID - 1, |b, g| if sse[g] < sse[b] { g } else { b });
                best[side][j] = b;
                sides[side].0[j] = RATIOS[b / RATIOS.len()];
                sides[side].1[j] = RATIOS[b % RATIOS.len()];
            }
        }
        let gain = gain_of(&self.rows, &self.y, |side, j| {
            (
                self.sse[side][j][GRID],
                self.sse[side][j][best[side][j].min(GRID)],
            )
        });
        let [on, off] = self.noise;
        let [(on_far, on_near), (off_far, off_near)] = sides;
        (
            ContactFilter {
                on_target: ContactSide {
                    noise: on,
                    far: on_far,
                    near: on_near,
                },
                off_target: ContactSide {
                    noise: off,
                    far: off_far,
                    near: off_near,
                },
                starts: self.starts,
            },
            gain,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn a_joint_is_held_at_its_start_until_the_hand_reaches_it_and_then_followed() {
        // sdoor_open: its joint (DoF 5) starts at 0, the hand reaches the handle at step 18 and the door opens to
        // 0.44 over steps 20..40; every other DoF stays all episode where it started, at its goal, drawn per episode
        // from [0, 0.6], with the hand away. The estimate: the truth plus white noise (sd 0.1).
        let task = Task::SlideOpen;
        let j = task.joint();
        let truth_at = |t: usize, goal: &[f64; OBJECT_DOF]| -> [f32; OBJECT_DOF] {
            std::array::from_fn(|k| {
                if k == j {
                    0.44 * ((t as f32 - 20.0) / 20.0).clamp(0.0, 1.0)
                } else {
                    goal[k] as f32
                }
            })
        };
        let near_at = |t: usize| {
            let mut n = [0.0; OBJECT_DOF];
            n[j] = if (18..42).contains(&t) { 1.0 } else { 0.0 };
            n
        };
        struct Step {
            t: usize,
            raw: [f64; OBJECT_DOF],
            truth: [f32; OBJECT_DOF],
            goal: [f64; OBJECT_DOF],
        }
        let mut rng = Rng::new(5);
        let mut rows: Vec<Step> = Vec::new();
        for _ in 0..30 {
            let mut goal: [f64; OBJECT_DOF] = std::array::from_fn(|_| 0.6 * rng.uniform());
            goal[j] = 0.44;
            for t in 0..50 {
                let truth = truth_at(t, &goal);
                let raw = std::array::from_fn(|k| truth[k] as f64 + 0.1 * rng.normal());
                rows.push(Step {
                    t,
                    raw,
                    truth,
                    goal,
                });
            }
        }
        let near0 = [0.0; OBJECT_DOF];
        // every step as the fit reads it, handed to `add`
        let each = |add: &mut dyn FnMut(&FitRow) -> Result<(), ModelError>| {
            for r in &rows {
                let near = near_at(r.t);
                let row = FitRow {
                    task,
                    first: r.t == 0,
                    raw: &r.raw,
                    truth: &r.truth,
                    near: &near,
                    goal: &r.goal,
                };
                add(&row).unwrap();
            }
        };
        let mut prior = ContactPrior::new();
        each(&mut |row| prior.add(row));
        let mut fit = prior.finish();
        each(&mut |row| fit.add(row));
        let (filter, gain) = fit.finish();
        filter.validate().unwrap();
        // the task's joint starts alike in every episode: its mean, without variance; the others at their goals
        let start = &filter.starts["sdoor_open"];
        assert!(
            start.mean[j].abs() < 1e-6 && start.var[j] < 1e-9 && start.slope[j] == 0.0,
            "{start:?}"
        );
        assert!(
            (start.slope[0] - 1.0).abs() < 1e-6 && start.var[0] < 1e-9,
            "{start:?}"
        );
        // the measurement noise is the estimate's (0.01), the still joints held, the door followed at the hand
        assert!(
            (filter.off_target.noise[0] - 0.01).abs() < 0.002,
            "{:?}",
            filter.off_target.noise
        );
        assert_eq!(filter.off_target.far[0], 0.0, "{filter:?}");
        assert!(
            filter.on_target.far[j] <= 1e-3 && filter.on_target.near[j] >= 0.03,
            "{filter:?}"
        );
        // the errors fall several times, the door's too
        let (raw, smooth) = gain.target_mse[j];
        assert!(smooth < raw / 3.0, "{raw} -> {smooth}");
        let (raw, smooth) = gain.other_mse[0];
        assert!(smooth < raw / 10.0, "{raw} -> {smooth}");
        assert!(gain.other_mse[j].0.is_nan() && gain.target_mse[0].0.is_nan());
        // applied causally from the start: step 0 reads the start, not the (wrong) measurement; a joint the hand
        // is away from stays; one it is at moves towards the cameras at once
        let mut track = DofTrack::new();
        let mut d = [0.9; OBJECT_DOF];
        let mut goal = [0.3; OBJECT_DOF];
        goal[j] = 0.44;
        filter.step(&mut track, task, &near0, &goal, &mut d);
        assert!(d[j].abs() < 1e-6 && (d[0] - 0.3).abs() < 1e-6, "{d:?}");
        let mut d = [0.9; OBJECT_DOF];
        filter.step(&mut track, task, &near_at(30), &goal, &mut d);
        assert!(d[j] > 0.2 && (d[0] - 0.3).abs() < 1e-6, "{d:?}");
        track.reset();
        let mut d = [0.9; OBJECT_DOF];
        filter.step(&mut track, task, &near0, &goal, &mut d);
        assert!(d[j].abs() < 1e-6, "a reset starts over: {d:?}");
        // a task the fit never saw starts from its first measurement
        let mut track = DofTrack::new();
        let mut d = [0.9; OBJECT_DOF];
        filter.step(&mut track, Task::LightOn, &near0, &goal, &mut d);
        assert_eq!(d, [0.9; OBJECT_DOF]);
        // a policy's metadata keeps the kind apart from a moving average's, which reads as before
        let any = crate::dof_filter::DofFilter::Contact(filter.clone());
        let back: crate::dof_filter::DofFilter =
            serde_json::from_str(&serde_json::to_string(&any).unwrap()).unwrap();
        // (serde_json's floats round-trip to within the last bit)
        let crate::dof_filter::DofFilter::Contact(back) = back else {
            panic!("{back:?}")
        };
        assert_eq!(
            (&back.on_target.near, &back.off_target.far),
            (&filter.on_target.near, &filter.off_target.far)
        );
        assert!(back.starts.keys().eq(filter.starts.keys()));
        // a start fitted before the line on the goal: its mean
        let flat: TaskStart = serde_json::from_str(&format!(
            "{{\"mean\":{:?},\"var\":{:?}}}",
            vec![0.25; OBJECT_DOF],
            vec![0.0; OBJECT_DOF]
        ))
        .unwrap();
        assert_eq!(flat.at(0, &goal), 0.25);
        let old = format!(
            "{{\"target\":{:?},\"other\":{:?}}}",
            vec![0.5; OBJECT_DOF],
            vec![0.1; OBJECT_DOF]
        );
        let old: crate::dof_filter::DofFilter = serde_json::from_str(&old).unwrap();
        assert!(matches!(old, crate::dof_filter::DofFilter::Ema(_)));
        // bad inputs are refused
        assert!(
            ContactPrior::new()
                .add(&FitRow {
                    task,
                    first: true,
                    raw: &[0.0; OBJECT_DOF],
                    truth: &[0.0; 3],
                    near: &near0,
                    goal: &goal
                })
                .is_err()
        );
        let mut bad = filter.clone();
        bad.on_target.noise[0] = 0.0;
        assert!(bad.validate().is_err());
        let mut bad = filter;
        bad.starts
            .insert("nope".into(), bad.starts["sdoor_open"].clone());
        assert!(bad.validate().is_err());
    }
}
