//! Stage 4 (Train): the one multi-task, multi-scene behaviour-cloning policy, on candle.
//!
//! An MLP maps a feature row (the embeddings of every camera, the 44-dim context and the robot's
//! proprioception; or, for the state-based reference, the simulator state and the context) to the mean
//! of a Gaussian over actions, plus a learnable state-independent log sigma. The mean is fitted with
//! the paper's MSE on the clean expert action; log sigma by the Gaussian likelihood of the residual
//! (the mean detached there, so it does not change the MSE fit). AdamW on shuffled minibatches, a linear
//! warm-up then a cosine learning-rate decay, a validation split of whole episodes.
//!
//! Data comes as shards ([`RowSource`]); rows are kept in memory up to `buffer_mb` and streamed in
//! shuffled windows of shards beyond that, so memory stays bounded whatever the campaign's size.
//! Feature normalisation (per-dimension mean and std of the training rows) is part of the policy.
//! [`fine_tune_bc`] trains the policy through the encoder instead, on the frames (the paper's fine-tuned row).

mod features;
mod fine_tune;
mod optim;
mod policy;
mod rows;
mod train;

pub use cacti_core::learn::BcConfig;
pub use features::{Features, PROPRIO_DIM};
pub use fine_tune::{FineTune, FineTuneResult, FrameRows, fine_tune_bc};
pub use policy::BcPolicy;
pub use rows::{RowSource, Rows, is_validation};
pub use train::{BcProgress, BcResult, train_bc, train_bc_on};

use crate::error::ModelError;

pub const POLICY_FORMAT: &str = "cacti-bc-mlp-v1";

fn terr(e: impl std::fmt::Display) -> ModelError {
    ModelError::Train(e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use super::{features::*, optim::*, policy::*, rows::*, train::*};
    use crate::cores::Cores;
    use crate::rng::Rng;
    use candle_core::{Device, Var};
    use std::collections::BTreeMap;

    #[test]
    fn a_blind_row_is_the_context_then_the_proprioception_and_round_trips_its_metadata() {
        let f = Features::Proprio { context_dim: 4 };
        assert_eq!(f.in_dim(), 4 + PROPRIO_DIM);
        let obs: Vec<f32> = (0..54).map(|i| i as f32).collect();
        let mut out = Vec::new();
        f.push_row(None, &obs, &[9.0, 8.0, 7.0, 6.0], &mut out)
            .unwrap();
        assert_eq!(&out[..4], &[9.0, 8.0, 7.0, 6.0]);
        assert_eq!(&out[4..], &obs[..PROPRIO_DIM]);
        assert_eq!(Features::from_meta(&f.to_meta()).unwrap(), f);
        let err = f
            .push_row(None, &obs[..10], &[0.0; 4], &mut out)
            .unwrap_err();
        assert!(err.to_string().contains("proprioception row"), "{err}");
    }

    #[test]
    fn visible_rows_are_q_the_object_dofs_the_tcp_the_velocities_then_the_goal_errors_if_asked_then_the_context()
     {
        let obs: Vec<f32> = (0..54).map(|i| i as f32).collect();
        let visible = || (0..9).chain(18..33).chain(48..51).chain(9..18);
        let cases: [(Features, Vec<usize>); 3] = [
            (
                Features::VisibleState { context_dim: 2 },
                visible().collect(),
            ),
            (
                Features::VisibleGoals { context_dim: 2 },
                visible().chain(33..48).collect(),
            ),
            // the rebuilt observation, as the state input reads the true one
            (
                Features::EstimatedState {
                    obs_dim: 54,
                    context_dim: 2,
                    cameras: 2,
                    dim: 27,
                },
                (0..54).collect(),
            ),
        ];
        for (f, cols) in cases {
            let mut out = Vec::new();
            f.push_row(None, &obs, &[-1.0, -2.0], &mut out).unwrap();
            let want: Vec<f32> = cols.iter().map(|&i| i as f32).chain([-1.0, -2.0]).collect();
            assert_eq!(out, want, "{f:?}");
            assert_eq!(f.in_dim(), want.len(), "{f:?}");
            assert_eq!(Features::from_meta(&f.to_meta()).unwrap(), f);
        }
    }

    #[test]
    fn recorded_rows_are_the_embeddings_the_task_then_the_robot_state_and_the_blind_control_has_no_camera()
     {
        let f = Features::Recorded {
            cameras: 1,
            dim: 2,
            proprio_dim: 3,
            context_dim: 2,
        };
        let mut out = Vec::new();
        f.push_row(Some(&[9.0, 8.0]), &[1.0, 2.0, 3.0], &[0.0, 1.0], &mut out)
            .unwrap();
        assert_eq!(out, [9.0, 8.0, 0.0, 1.0, 1.0, 2.0, 3.0]);
        assert_eq!(f.in_dim(), 7);
        assert!(
            f.push_row(Some(&[9.0]), &[1.0, 2.0, 3.0], &[0.0, 1.0], &mut out)
                .is_err()
        );
        let blind = Features::Recorded {
            cameras: 0,
            dim: 0,
            proprio_dim: 3,
            context_dim: 2,
        };
        out.clear();
        blind
            .push_row(None, &[1.0, 2.0, 3.0], &[1.0, 0.0], &mut out)
            .unwrap();
        assert_eq!(out, [1.0, 0.0, 1.0, 2.0, 3.0]);
        assert_eq!(Features::from_meta(&blind.to_meta()).unwrap(), blind);
    }

    /// A synthetic mapping y = tanh(A x) split over shards of whole episodes.
    struct Synthetic {
        shards: usize,
        rows: usize,
        a: Vec<f32>,
    }
    const IN: usize = 12;
    const ACT: usize = 3;

    impl RowSource for Synthetic {
        fn shards(&self) -> usize {
            self.shards
        }
        fn load(&self, s: usize) -> Result<Rows, ModelError> {
            let mut rng = Rng::new(100 + s as u64);
            let mut r = Rows::default();
            for i in 0..self.rows {
                let x: Vec<f32> = (0..IN).map(|_| rng.range(-2.0, 2.0) as f32).collect();
                for k in 0..ACT {
                    let z: f32 = (0..IN).map(|j| self.a[k * IN + j] * x[j]).sum();
                    r.y.push(z.tanh());
                }
                r.x.extend(x);
                r.episode.push((i / 10) as u32);
            }
            Ok(r)
        }
    }

    fn synthetic() -> Synthetic {
        let mut rng = Rng::new(7);
        Synthetic {
            shards: 6,
            rows: 400,
            a: (0..IN * ACT).map(|_| rng.range(-0.5, 0.5) as f32).collect(),
        }
    }

    fn cfg() -> BcConfig {
        BcConfig {
            hidden: vec![64, 64],
            epochs: 30,
            batch: 64,
            lr: 3e-3,
            val_fraction: 0.2,
            ..BcConfig::default()
        }
    }

    /// Every minibatch goes through the `Cores` it is given, and one that runs them where they are called trains
    /// exactly what `train_bc` does.
    #[test]
    fn each_minibatch_runs_on_the_cores_it_is_given() {
        struct Counting(std::sync::atomic::AtomicUsize);
        impl Cores for Counting {
            fn run(&self, step: &mut (dyn FnMut() + Send)) {
                self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                step()
            }
        }
        let src = synthetic();
        let c = BcConfig { epochs: 3, ..cfg() };
        let counting = Counting(Default::default());
        let (m, none) = (BTreeMap::new(), &mut |_: &BcProgress| true);
        let lent = train_bc_on(&c, IN, ACT, &src, 1, m.clone(), &counting, none).unwrap();
        let plain = train_bc(&c, IN, ACT, &src, 1, m, &mut |_| true).unwrap();
        let per_epoch = lent.train_rows.div_ceil(c.batch);
        assert!(counting.0.into_inner() >= 3 * per_epoch);
        assert_eq!(lent.train_curve, plain.train_curve);
        assert_eq!(lent.val_curve, plain.val_curve);
    }

    /// A minibatch's halves run on two threads where the step has them, and the policy is the same either way.
    #[test]
    fn the_policy_does_not_depend_on_how_many_threads_its_steps_get() {
        let src = synthetic();
        let c = BcConfig { epochs: 2, ..cfg() };
        let on = |threads: usize| {
            let pool = crate::cores::Fixed::new(threads).unwrap();
            train_bc_on(&c, IN, ACT, &src, 1, BTreeMap::new(), &pool, &mut |_| true).unwrap()
        };
        let (one, two) = (on(1), on(2));
        assert_eq!(one.train_curve, two.train_curve);
        assert_eq!(
            one.policy.to_safetensors().unwrap(),
            two.policy.to_safetensors().unwrap()
        );
    }

    #[test]
    fn fits_a_synthetic_mapping_and_reloads_identically() {
        let src = synthetic();
        let meta = BTreeMap::from([("variant".to_string(), "test".to_string())]);
        let r = train_bc(&cfg(), IN, ACT, &src, 1, meta, &mut |_| true).unwrap();
        let first = r.train_curve[0];
        let last = *r.train_curve.last().unwrap();
        let val = *r.val_curve.last().unwrap();
        // the targets' variance is about 0.2; a fitted MLP gets well under 0.01
        assert!(
            last < 0.01 && val < 0.02,
            "train {first} -> {last}, val {val}"
        );
        assert!(r.val_rows > 0 && r.train_rows > 0 && !r.streamed);
        let bytes = r.policy.to_safetensors().unwrap();
        let p = BcPolicy::from_safetensors(&bytes).unwrap();
        assert_eq!(p.meta()["variant"], "test");
        let rows = src.load(0).unwrap();
        let n = 50;
        let a = r.policy.act(&rows.x[..n * IN], n).unwrap();
        let b = p.act(&rows.x[..n * IN], n).unwrap();
        assert_eq!(a, b, "a reloaded policy acts identically");
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    /// The synthetic source with its first `.1` columns marked as embeddings and its first `.2` as state.
    struct Embedded(Synthetic, usize, usize);
    impl RowSource for Embedded {
        fn shards(&self) -> usize {
            self.0.shards()
        }
        fn load(&self, s: usize) -> Result<Rows, ModelError> {
            self.0.load(s)
        }
        fn embedding_columns(&self) -> std::ops::Range<usize> {
            0..self.1
        }
        fn state_columns(&self) -> std::ops::Range<usize> {
            0..self.2
        }
    }

    #[test]
    fn input_noise_perturbs_only_its_own_columns() {
        let quick = BcConfig { epochs: 8, ..cfg() };
        let noisy = BcConfig {
            embedding_noise: 2.0,
            ..quick.clone()
        };
        let state_noisy = BcConfig {
            state_noise: 2.0,
            ..quick.clone()
        };
        let fit = |c: &BcConfig, src: &Embedded| {
            train_bc(c, IN, ACT, src, 1, BTreeMap::new(), &mut |_| true).unwrap()
        };
        let plain = fit(&quick, &Embedded(synthetic(), 0, 0));
        // with no column of its kind marked, the noise changes nothing
        let same = fit(&noisy, &Embedded(synthetic(), 0, IN));
        assert_eq!(same.val_curve, plain.val_curve);
        let same = fit(&state_noisy, &Embedded(synthetic(), IN, 0));
        assert_eq!(same.val_curve, plain.val_curve);
        // every input marked and drowned: the fit is much worse than without noise
        let p = *plain.val_curve.last().unwrap();
        for (c, src) in [
            (&noisy, Embedded(synthetic(), IN, 0)),
            (&state_noisy, Embedded(synthetic(), 0, IN)),
        ] {
            let d = *fit(c, &src).val_curve.last().unwrap();
            assert!(
                d > 3.0 * p,
                "validation MSE {d} with noise against {p} without"
            );
        }
        let bad = BcConfig {
            embedding_noise: -1.0,
            ..quick.clone()
        };
        assert!(bad.validate().unwrap_err().0 == "embedding_noise");
        let bad = BcConfig {
            state_noise: 11.0,
            ..quick
        };
        assert!(bad.validate().unwrap_err().0 == "state_noise");
    }

    /// Camera dropout touches only the embedding columns: with none marked it changes nothing; with every input
    /// marked and dropped half the time, the fit is worse than without; a probability of 1 or more is refused.
    #[test]
    fn camera_dropout_drops_only_the_embeddings() {
        let quick = BcConfig { epochs: 8, ..cfg() };
        let dropping = BcConfig {
            camera_dropout: 0.5,
            ..quick.clone()
        };
        let fit = |c: &BcConfig, src: &Embedded| {
            train_bc(c, IN, ACT, src, 1, BTreeMap::new(), &mut |_| true).unwrap()
        };
        let plain = fit(&quick, &Embedded(synthetic(), 0, 0));
        let same = fit(&dropping, &Embedded(synthetic(), 0, IN));
        assert_eq!(same.val_curve, plain.val_curve);
        let p = *plain.val_curve.last().unwrap();
        let d = *fit(&dropping, &Embedded(synthetic(), IN, 0))
            .val_curve
            .last()
            .unwrap();
        assert!(
            d > 1.2 * p,
            "validation MSE {d} with dropout against {p} without"
        );
        let bad = BcConfig {
            camera_dropout: 1.0,
            ..quick
        };
        assert!(bad.validate().unwrap_err().0 == "camera_dropout");
    }

    #[test]
    fn streaming_beyond_the_budget_matches_in_memory_quality() {
        // 1 MiB holds 16,384 rows of 16 floats: 24,000 rows do not fit and are streamed in windows
        let src = Synthetic {
            rows: 4000,
            ..synthetic()
        };
        let small = BcConfig {
            buffer_mb: 1,
            epochs: 4,
            ..cfg()
        };
        let r = train_bc(&small, IN, ACT, &src, 2, BTreeMap::new(), &mut |_| true).unwrap();
        assert!(r.streamed);
        assert!(*r.train_curve.last().unwrap() < 0.01, "{:?}", r.train_curve);
        let deterministic =
            train_bc(&small, IN, ACT, &src, 2, BTreeMap::new(), &mut |_| true).unwrap();
        assert_eq!(
            r.train_curve, deterministic.train_curve,
            "same seed, same run"
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        let mut c = cfg();
        c.hidden = vec![];
        assert_eq!(c.validate().unwrap_err().0, "hidden");
        c = cfg();
        c.lr = 0.0;
        assert_eq!(c.validate().unwrap_err().0, "lr");
        let err = BcPolicy::from_safetensors(b"nonsense")
            .unwrap_err()
            .to_string();
        assert!(err.contains("safetensors"), "{err}");
        let r = train_bc(
            &cfg(),
            IN + 1,
            ACT,
            &synthetic(),
            1,
            BTreeMap::new(),
            &mut |_| true,
        );
        assert!(r.err().unwrap().to_string().contains("shard 0"));
    }

    #[test]
    fn the_fused_adamw_steps_as_candle_nn_adamw_does() {
        use candle_nn::{AdamW, Optimizer, ParamsAdamW};
        let dev = Device::Cpu;
        let mut rng = Rng::new(3);
        let mut params: Vec<Vec<f32>> = vec![
            (0..12).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
            (0..3).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
        ];
        let vars: Vec<Var> = params
            .iter()
            .map(|p| Var::from_slice(p, p.len(), &dev).unwrap())
            .collect();
        let wd = 0.01;
        let mut theirs = AdamW::new(
            vars.clone(),
            ParamsAdamW {
                lr: 1.0,
                weight_decay: wd,
                ..ParamsAdamW::default()
            },
        )
        .unwrap();
        let mut ours = FusedAdamW::new(&params, wd);
        for (t, lr) in [(0usize, 1e-2), (1, 3e-3), (2, 1e-3)] {
            // a loss whose gradient differs per step: sum (p - t)^2 x c
            let loss = vars
                .iter()
                .map(|v| {
                    v.as_tensor()
                        .affine(1.0, -(t as f64))
                        .unwrap()
                        .sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                })
                .reduce(|a, b| (a + b).unwrap())
                .unwrap();
            let store = loss.backward().unwrap();
            let grads: Vec<Vec<f32>> = vars
                .iter()
                .map(|v| store.get(v).unwrap().to_vec1::<f32>().unwrap())
                .collect();
            theirs.set_learning_rate(lr);
            theirs.step(&store).unwrap();
            ours.step(&mut params, &grads, lr);
            for (v, p) in vars.iter().zip(&params) {
                for (a, b) in v.as_tensor().to_vec1::<f32>().unwrap().iter().zip(p) {
                    assert!((a - b).abs() < 1e-6, "step {t}: candle-nn {a}, fused {b}");
                }
            }
        }
    }

    #[test]
    fn lr_schedule_warms_up_and_decays() {
        let c = BcConfig {
            warmup: 0.1,
            ..cfg()
        };
        assert!(c.lr_at(0, 100) < c.lr_at(9, 100));
        assert!((c.lr_at(10, 100) - c.lr).abs() < 1e-9);
        assert!((c.lr_at(100, 100) - c.lr * c.final_lr_frac).abs() < 1e-9);
    }
}

#[cfg(test)]
mod speed {
    use super::rows::*;
    use super::*;

    use crate::rng::Rng;

    use std::collections::BTreeMap;

    struct Wide(usize);
    impl RowSource for Wide {
        fn shards(&self) -> usize {
            4
        }
        fn load(&self, s: usize) -> Result<Rows, ModelError> {
            let mut rng = Rng::new(s as u64);
            let n = 5000;
            Ok(Rows {
                x: (0..n * self.0)
                    .map(|_| rng.range(-1.0, 1.0) as f32)
                    .collect(),
                y: (0..n * 9).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
                episode: (0..n).map(|i| (i / 50) as u32).collect(),
            })
        }
    }

    /// Rows per second of BC training at the Sim-10 visual shape (2 x 256 + 44 + 18 inputs) per width and batch
    /// size, in as many threads as rayon is given (a lone `train_bc` job borrows the idle slots' cores):
    /// `RAYON_NUM_THREADS=1 cargo test --release -p cacti-models --lib bcnet::speed -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn rows_per_second() {
        for width in [256, 512, 1024] {
            for batch in [256, 1024] {
                let cfg = BcConfig {
                    hidden: vec![width, width],
                    epochs: 2,
                    batch,
                    ..BcConfig::default()
                };
                let r =
                    train_bc(&cfg, 573, 9, &Wide(573), 0, BTreeMap::new(), &mut |_| true).unwrap();
                println!(
                    "MLP {width}-{width}, batch {batch}: {:.0} rows/s",
                    r.rows_per_s
                );
            }
        }
    }
}
