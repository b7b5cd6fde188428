//! Candle vs the hand-written f64 kernels on the stage-1 network shapes (ignored: a timing, not
//! a check). Prints microseconds per call for the policy (54 -> 64 -> 64 -> 9, tanh) forward +
//! backward over a rollout batch, and the baseline (58 -> 128 -> 128 -> 1, ReLU) forward +
//! backward over one Adam minibatch of 64, single-threaded.
//!
//! RAYON_NUM_THREADS=1 cargo test --release -p cacti-models --test kernels -- --ignored --nocapture

use cacti_models::mlp::{Activation, Mlp};
use cacti_models::rng::Rng;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Module, VarBuilder, VarMap};
use std::time::Instant;

fn time<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f();
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    t.elapsed().as_secs_f64() / reps as f64 * 1e6
}

fn hand(sizes: &[usize], act: Activation, n: usize, reps: usize) -> f64 {
    let mut rng = Rng::new(1);
    let m = Mlp::new(sizes, act, 1.0, &mut rng);
    let x: Vec<f64> = (0..n * sizes[0]).map(|_| rng.range(-1.0, 1.0)).collect();
    let gout = vec![0.1; n * sizes[sizes.len() - 1]];
    let mut g = vec![0.0; m.param_count()];
    time(reps, || {
        let c = m.forward(&x, n);
        m.backward(&x, &c, &gout, &mut g);
    })
}

fn candle(sizes: &[usize], tanh: bool, n: usize, reps: usize, dtype: DType) -> f64 {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, dtype, &dev);
    let layers: Vec<candle_nn::Linear> = (0..sizes.len() - 1)
        .map(|l| candle_nn::linear(sizes[l], sizes[l + 1], vb.pp(format!("l{l}"))).unwrap())
        .collect();
    let x = Tensor::rand(-1f32, 1f32, (n, sizes[0]), &dev)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    time(reps, || {
        let mut h = x.clone();
        for (l, lin) in layers.iter().enumerate() {
            h = lin.forward(&h).unwrap();
            if l + 1 < layers.len() {
                h = if tanh {
                    h.tanh().unwrap()
                } else {
                    h.relu().unwrap()
                };
            }
        }
        let loss = h.sqr().unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        assert!(grads.get(&x).is_none() || true);
    })
}

#[test]
#[ignore]
fn candle_vs_hand_written() {
    let policy = [54, 64, 64, 9];
    let base = [58, 128, 128, 1];
    println!("shape                         batch   hand f64 us   candle f32 us   candle f64 us");
    for (name, sizes, tanh, n, reps) in [
        ("policy fwd+bwd (rollout)", &policy, true, 2000, 30),
        ("policy fwd+bwd (1 step, 40)", &policy, true, 40, 2000),
        ("baseline fwd+bwd (minibatch)", &base, false, 64, 1000),
    ] {
        let act = if tanh {
            Activation::Tanh
        } else {
            Activation::Relu
        };
        let h = hand(sizes, act, n, reps);
        let c32 = candle(sizes, tanh, n, reps, DType::F32);
        let c64 = candle(sizes, tanh, n, reps, DType::F64);
        println!("{name:<29} {n:>5} {h:>13.1} {c32:>15.1} {c64:>15.1}");
    }
}
