//! NPG against a problem with a known answer: linear-quadratic regulation, D independent
//! copies of the scalar system
//! x' = A x + b a (stable open loop, so rollouts stay bounded), reward -(q x^2 + r a^2), x0 ~ U(-1, 1), with the recipe's networks and
//! constants. The optimal stationary controller is a = -K x, K from the discounted Riccati
//! equation (computed below); the learned mean action must match it.

use cacti_models::baseline::Baseline;
use cacti_models::npg::{NpgSettings, npg_iteration};
use cacti_models::policy::Policy;
use cacti_models::rng::{Rng, mix};
use cacti_models::rollout::{BatchEnv, StepOut, collect};

const A: f64 = 0.9;
const B: f64 = 0.5;
const Q: f64 = 1.0;
const R: f64 = 0.5;
const GAMMA: f64 = 0.995;
const D: usize = 3;

struct Lq {
    x: Vec<f64>,
    horizon: usize,
}

impl BatchEnv for Lq {
    fn len(&self) -> usize {
        self.x.len() / D
    }
    fn obs_dim(&self) -> usize {
        D
    }
    fn act_dim(&self) -> usize {
        D
    }
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn reset(&mut self, seeds: &[u64], obs: &mut [f64]) {
        for (i, &s) in seeds.iter().enumerate() {
            let mut r = Rng::new(s);
            for j in 0..D {
                self.x[i * D + j] = r.range(-1.0, 1.0);
                obs[i * D + j] = self.x[i * D + j];
            }
        }
    }
    fn step(&mut self, a: &[f64], live: &[bool], obs: &mut [f64], out: &mut [StepOut]) {
        for i in 0..self.len() {
            if live[i] {
                let mut reward = 0.0;
                for k in i * D..(i + 1) * D {
                    let x = self.x[k];
                    reward -= Q * x * x + R * a[k] * a[k];
                    self.x[k] = A * x + B * a[k];
                    obs[k] = self.x[k];
                }
                out[i] = StepOut {
                    reward,
                    success: false,
                    failed: false,
                };
            }
        }
    }
}

/// Optimal gain of the discounted infinite-horizon problem.
fn riccati_gain() -> f64 {
    let mut p = Q;
    for _ in 0..10_000 {
        p = Q + GAMMA * A * A * p - (GAMMA * A * B * p).powi(2) / (R + GAMMA * B * B * p);
    }
    GAMMA * A * B * p / (R + GAMMA * B * B * p)
}

#[test]
fn npg_finds_the_lq_optimal_gain() {
    let k_opt = riccati_gain();
    let mut rng = Rng::new(1);
    let mut policy = Policy::new(D, D, &[64, 64], -0.1, -1.0, 0.01, &mut rng);
    let mut baseline = Baseline::new(D, &[128, 128], 1e-3, 64, 2, &mut rng);
    let s = NpgSettings {
        gamma: GAMMA,
        gae_lambda: 0.97,
        cg_iters: 10,
        cg_damping: 1e-4,
        delta: 0.05,
    };
    let (traj, horizon) = (150, 40);
    let mut env = Lq {
        x: vec![0.0; traj * D],
        horizon,
    };
    // Gain of dimension j at x_j = x with the other dimensions at 0.
    let gain_of = |p: &Policy, x: f64, j: usize| {
        let mut o = [0.0; D];
        o[j] = x;
        let a0 = p.act(&[0.0; D])[j];
        -(p.act(&o)[j] - a0) / x
    };
    let gain = |p: &Policy, x: f64| gain_of(p, x, 0);
    let g0 = gain(&policy, 0.8);
    for it in 0..35u64 {
        let seeds: Vec<u64> = (0..traj as u64).map(|j| mix(&[it, j])).collect();
        let mut noise: Vec<Rng> = seeds.iter().map(|&s| Rng::new(s ^ 0xff)).collect();
        let paths = collect(&policy, &mut env, &seeds, Some(&mut noise));
        let st = npg_iteration(&mut policy, &mut baseline, &paths, None, &s, &mut rng).unwrap();
        if it % 5 == 0 {
            println!(
                "it {it}: return {:.3} kl {:.4} gain(0.8) {:.3} log_std {:.3}",
                paths.mean_return(),
                st.kl,
                gain(&policy, 0.8),
                policy.log_std[0]
            );
        }
    }
    println!("optimal gain {k_opt:.3}; initial gain {g0:.3}");
    // Deterministic returns on 200 fixed starts: the learned mean vs the optimal controller.
    let eval_seeds: Vec<u64> = (0..200).map(|i| mix(&[77, i])).collect();
    let mut eval = Lq {
        x: vec![0.0; 200 * D],
        horizon,
    };
    let learned = collect(&policy, &mut eval, &eval_seeds, None).mean_return();
    let zero = collect(
        &Policy::new(D, D, &[4], -0.1, -1.0, 0.0, &mut rng),
        &mut eval,
        &eval_seeds,
        None,
    )
    .mean_return();
    let mut obs = vec![0.0; 200 * D];
    eval.reset(&eval_seeds, &mut obs);
    let mut optimal = 0.0;
    let mut out = vec![StepOut::default(); 200];
    for _ in 0..horizon {
        let a: Vec<f64> = obs.iter().map(|x| -k_opt * x).collect();
        eval.step(&a, &[true; 200], &mut obs, &mut out);
        optimal += out.iter().map(|o| o.reward).sum::<f64>() / 200.0;
    }
    println!("deterministic return: a = 0 {zero:.3}, learned {learned:.3}, optimal {optimal:.3}");
    assert!(
        learned >= optimal * 1.15,
        "learned cost {learned} not within 15% of optimal {optimal}"
    );
    assert!(
        (learned - zero) >= 0.9 * (optimal - zero),
        "recovered too little of the gap"
    );
    for (j, x) in [(0, -0.9), (1, -0.6), (2, 0.6), (0, 0.9)] {
        let g = gain_of(&policy, x, j);
        println!("x[{j}] {x:+.1}: learned gain {g:.3}");
        assert!(
            (g - k_opt).abs() < 0.3 * k_opt,
            "gain at {x}: {g} vs {k_opt}"
        );
    }
}
