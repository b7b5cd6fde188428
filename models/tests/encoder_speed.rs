//! Throughput probe of the frozen encoders (ignored: a measurement, not a check). Run with
//! `cargo test --release -p cacti-models --test encoder_speed -- --ignored --nocapture`; `worker bench embed`
//! is the benchmark of record. Prints wall-clock frames/s and frames per CPU-second (robust on a busy machine).

use cacti_models::encoder::{Arch, Encoder};
use std::time::Instant;

fn cpu_seconds() -> f64 {
    let mut u = std::mem::MaybeUninit::<libc::rusage>::uninit();
    // SAFETY: getrusage fills the struct it is given.
    let u = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, u.as_mut_ptr());
        u.assume_init()
    };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

#[test]
#[ignore]
fn embed_throughput() {
    let only = std::env::var("ARCH").ok();
    for arch in Arch::ALL {
        if only.as_deref().is_some_and(|a| a != arch.name()) {
            continue;
        }
        let enc = Encoder::random(arch, 0);
        for res in [128usize, 224] {
            let n = 32;
            let frames: Vec<u8> = (0..n * res * res * 3)
                .map(|i| (i * 7 % 251) as u8)
                .collect();
            let mut out = vec![0.0; n * enc.dim()];
            enc.embed(&frames, n, res, res, &mut out).unwrap();
            let reps = if arch == Arch::Small { 40 } else { 3 };
            let (t, c) = (Instant::now(), cpu_seconds());
            for _ in 0..reps {
                enc.embed(&frames, n, res, res, &mut out).unwrap();
            }
            let wall = t.elapsed().as_secs_f64();
            let cpu = cpu_seconds() - c;
            let frames = (reps * n) as f64;
            println!(
                "{:>9} {res}x{res}: {:8.1} frames/s wall, {:8.1} frames per CPU-second (x2 cores = {:.1})",
                arch.name(),
                frames / wall,
                frames / cpu,
                2.0 * frames / cpu
            );
        }
    }
}

/// Supervised training throughput (the `weights = "state"` encoder) of each architecture at 64 x 64: images per
/// CPU-second, robust on a busy machine. `ARCH` picks one.
#[test]
#[ignore]
fn supervised_training_throughput() {
    use cacti_models::encoder::{FrameSet, MocoConfig, train_moco};
    let only = std::env::var("ARCH").ok();
    let (n, res, k) = (512usize, 64usize, 54usize);
    let mut frames = FrameSet::new(
        (0..n * res * res * 3)
            .map(|i| (i * 7 % 251) as u8)
            .collect(),
        n,
        res,
        res,
    );
    frames.target_dim = k;
    frames.targets = (0..n * k).map(|i| (i % 13) as f32).collect();
    let cfg = MocoConfig {
        epochs: 1,
        input: res,
        head_output: true,
        ..MocoConfig::supervised()
    };
    for arch in [Arch::Small, Arch::Keypoints] {
        if only.as_deref().is_some_and(|a| a != arch.name()) {
            continue;
        }
        let (t, c) = (Instant::now(), cpu_seconds());
        train_moco(arch, &cfg, &frames, 1, &mut |_| true).unwrap();
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        println!(
            "{:>9} supervised {res}x{res}, batch {}: {:7.1} images/s wall, {:7.1} per CPU-second",
            arch.name(),
            cfg.batch,
            n as f64 / wall,
            n as f64 / cpu
        );
    }
}
