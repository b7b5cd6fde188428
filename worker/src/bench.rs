//! `worker bench ...`: benchmarks of what jobs run on (the kitchen simulator and its scripted experts).

#[derive(clap::Subcommand, Debug, Clone)]
pub enum BenchCmd {
    /// Control steps per second of the kitchen: one environment on one core, then a VecEnv on all cores.
    Sim {
        /// Seconds measured per phase.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// NPG experts on a sample of (task, layout) pairs: success, iterations and core-seconds per task.
    Expert {
        /// Recipe: `fast` (scripted demos + BC + NPG) or `reference` (mjrl NPG with CACTI's settings).
        #[arg(long, default_value = "fast")]
        preset: String,
        /// Layouts per task: training seeds from `--first-layout` on.
        #[arg(long, default_value_t = 1)]
        layouts: u64,
        /// Offset of the first layout within the training seeds.
        #[arg(long, default_value_t = 0)]
        first_layout: u64,
        /// Only these tasks (comma-separated names); default all 18.
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        /// Recipe overrides, as in a campaign's `[collect.npg]`: `--set dagger_rounds=2` (JSON values; anything
        /// that is not JSON is a string). Repeatable.
        #[arg(long = "set", value_name = "FIELD=VALUE")]
        overrides: Vec<String>,
        /// Evaluate each returned expert on this many more fresh episodes (0 = no recheck).
        #[arg(long, default_value_t = 0)]
        recheck: usize,
    },
    /// Frames per second of the renderer at a resolution: the kitchen alone (one renderer, then one per core
    /// drawing at once, as a worker's job slots do), then with physics stepping and shard recording included
    /// (the `render` job's loop, one slot and one per core); also the shard's bytes per frame, raw and zstd.
    Render {
        #[arg(long, default_value_t = 128)]
        resolution: u32,
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// Rows per second of BC training (`train_bc`) on synthetic rows of a policy's shape, on one thread and on
    /// every core; the default is the state policy of the Sim-10 campaigns (54 + 44 inputs, MLP 512-512, batch
    /// 256). The last line is `rows_per_s_1=<f> rows_per_s_all=<f>`.
    Bc {
        /// Input features per row (the estimated-state and state policies: 98; a 2-camera visual one: 574).
        #[arg(long, default_value_t = 98)]
        in_dim: usize,
        /// Action dimensions (the robot's 9 joints).
        #[arg(long, default_value_t = 9)]
        act_dim: usize,
        /// Hidden layer widths, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "512,512")]
        hidden: Vec<usize>,
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Synthetic rows (in shards of 5,000; a tenth of the episodes go to validation).
        #[arg(long, default_value_t = 40_000)]
        rows: usize,
        #[arg(long, default_value_t = 2)]
        epochs: usize,
    },
    /// Rows per second of BC through the encoder (a `fine-tuned` variant's training) on synthetic frames, beside
    /// the frozen path's cost per row (one embedding pass and one BC epoch) in the same command. The last line is
    /// `tune_rows_per_s=<f> frozen_rows_per_s=<f>`.
    Tune {
        #[arg(long, default_value_t = 3)]
        cameras: usize,
        /// Frame side in pixels.
        #[arg(long, default_value_t = 64)]
        resolution: usize,
        #[arg(long, default_value_t = 1024)]
        rows: usize,
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Hidden layer widths, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "256,256")]
        hidden: Vec<usize>,
        /// Train the encoder's last N units only (default: all of them).
        #[arg(long)]
        last_units: Option<usize>,
    },
    /// Scripted controllers over 18 tasks x N layouts: the success table.
    Scripted {
        #[arg(long, default_value_t = 20)]
        layouts: usize,
    },
    /// Frames embedded per second by each encoder (small, resnet18) at 128x128 and 224x224 in batches of 32
    /// (as the `embed` job does), MoCo and supervised training images per second on the small encoder, and the
    /// ONNX Runtime ResNet-18 anchor beside it when `--anchor-python` (a Python with onnx, onnxruntime, numpy) is
    /// given.
    Embed {
        /// Seconds measured per encoder and resolution.
        #[arg(long, default_value_t = 4.0)]
        seconds: f64,
        /// Python interpreter for the ONNX Runtime anchor (e.g. /work/venv-ort/bin/python); none: no anchor.
        #[arg(long)]
        anchor_python: Option<std::path::PathBuf>,
        /// The anchor script.
        #[arg(long, default_value = "../shared/anchors/ort_resnet18.py")]
        anchor_script: std::path::PathBuf,
        /// Frames of the MoCo measurement (one epoch of the default small-data recipe on photo crops: 20 steps of
        /// 128, the first 5 of them warm-up, as the PyTorch reference's).
        #[arg(long, default_value_t = 2560)]
        moco_frames: usize,
        /// Python interpreter with torch and torchvision for the PyTorch MoCo reference; none: no reference.
        #[arg(long)]
        torch_python: Option<std::path::PathBuf>,
        /// The PyTorch reference script.
        #[arg(long, default_value = "deploy/tools/anchors/torch_moco.py")]
        torch_script: std::path::PathBuf,
        /// The EfficientNet-Lite0 reference (PyTorch eager and ONNX Runtime on the same weights), run with
        /// `--torch-python` (which then needs onnx, onnxruntime and efficientnet-lite-pytorch too).
        #[arg(long, default_value = "deploy/tools/anchors/lite0_reference.py")]
        lite0_script: std::path::PathBuf,
        /// The Lite0 checkpoint both sides load (default: `efficientnet-lite0.safetensors` in the weights
        /// directory, `CACTI_WEIGHTS_DIR` or `~/.cache/cacti/weights`); absent: ours on random weights (speed does
        /// not depend on them) and no reference.
        #[arg(long)]
        lite0_weights: Option<std::path::PathBuf>,
    },
}

/// Frames per second of `enc` on batches of 32 random frames at `res x res`, measured for `seconds` after a
/// warm-up batch.
fn embed_fps(
    enc: &cacti_models::encoder::Encoder,
    res: usize,
    seconds: f64,
) -> Result<f64, String> {
    use std::time::Instant;
    const BATCH: usize = 32;
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let frames: Vec<u8> = (0..BATCH * res * res * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 56) as u8
        })
        .collect();
    let mut out = vec![0.0f32; BATCH * enc.dim()];
    enc.embed(&frames, BATCH, res, res, &mut out)
        .map_err(|e| e.to_string())?;
    let t = Instant::now();
    let mut n = 0usize;
    while n < 2 * BATCH || t.elapsed().as_secs_f64() < seconds {
        enc.embed(&frames, BATCH, res, res, &mut out)
            .map_err(|e| e.to_string())?;
        n += BATCH;
    }
    Ok(n as f64 / t.elapsed().as_secs_f64())
}

/// Runs the ONNX Runtime anchor; its images/s at 224 and 128.
fn ort_anchor(
    python: &std::path::Path,
    script: &std::path::Path,
    threads: usize,
) -> Result<(f64, f64), String> {
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(threads.to_string())
        .output()
        .map_err(|e| format!("{}: {e}", python.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        return Err(format!(
            "anchor exited with {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ));
    }
    let mut r224 = None;
    let mut r128 = None;
    for line in text.lines() {
        println!("  anchor: {line}");
        let ips = line
            .split(':')
            .nth(1)
            .and_then(|rest| rest.split_whitespace().next())
            .and_then(|v| v.parse::<f64>().ok());
        if line.contains("224x224") {
            r224 = ips;
        } else if line.contains("128x128") {
            r128 = ips;
        }
    }
    match (r224, r128) {
        (Some(a), Some(b)) => Ok((a, b)),
        _ => Err(format!("could not read the anchor's output: {text}")),
    }
}

/// The PyTorch MoCo reference (`deploy/tools/anchors/torch_moco.py`), with its per-image augmentation and with the
/// network alone, on this process's threads; its lines are printed as they come.
/// Returns its images/s with augmentation and with the network alone, timed after the same warm-up steps as ours.
fn torch_reference(
    python: &std::path::Path,
    script: &std::path::Path,
) -> Result<(Option<f64>, Option<f64>), String> {
    let threads = rayon::current_num_threads();
    let mut rates = (None, None);
    for mode in ["augmented", "network"] {
        let out = std::process::Command::new(python)
            .arg(script)
            .arg(threads.to_string())
            .arg("15")
            .arg(mode)
            .arg(MOCO_WARMUP_STEPS.to_string())
            .output()
            .map_err(|e| format!("{}: {e}", python.display()))?;
        if !out.status.success() {
            return Err(format!(
                "the PyTorch reference exited with {}: {}",
                out.status,
                String::from_utf8_lossy(&out.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            ));
        }
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            println!("  pytorch: {line}");
            for (key, slot) in [
                ("torch_moco_img_per_s=", &mut rates.0),
                ("torch_moco_network_img_per_s=", &mut rates.1),
            ] {
                if let Some(v) = line.strip_prefix(key).and_then(|v| v.trim().parse().ok()) {
                    *slot = Some(v);
                }
            }
        }
    }
    Ok(rates)
}

/// The Lite0 reference's images/s at 128 and 224: (PyTorch eager, ONNX Runtime) per size, its lines printed.
fn lite0_reference(
    python: &std::path::Path,
    script: &std::path::Path,
    weights: &std::path::Path,
) -> Result<std::collections::HashMap<String, f64>, String> {
    let threads = rayon::current_num_threads();
    let mut cmd = std::process::Command::new(python);
    cmd.arg(script)
        .arg("speed")
        .args(["--threads", &threads.to_string()])
        .args(["--batch", &LITE0_BATCH.to_string(), "--sizes", "128,224"]);
    cmd.arg("--weights").arg(weights);
    let out = cmd
        .output()
        .map_err(|e| format!("{}: {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!(
            "the Lite0 reference exited with {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ));
    }
    let mut rates = std::collections::HashMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        println!("  lite0 reference: {line}");
        if let Some((k, v)) = line.split_once('=')
            && let Ok(v) = v.trim().parse::<f64>()
        {
            rates.insert(k.trim().to_string(), v);
        }
    }
    Ok(rates)
}

/// The Lite0 bench's batch (the reference's, as the issue measured it).
const LITE0_BATCH: usize = 32;

/// Our Lite0 (features of the last block, as the reference exports) at 128 and 224 on the checkpoint at
/// `weights` when it is there (its path returned), random weights otherwise.
fn lite0_fps(
    seconds: f64,
    weights: Option<std::path::PathBuf>,
) -> Result<(f64, f64, Option<std::path::PathBuf>), String> {
    use cacti_models::encoder::{Arch, Encoder, Pool};
    let arch = Arch::EfficientnetLite0;
    let file = weights.or_else(|| {
        cacti_core::params::weights_dir().map(|d| d.join("efficientnet-lite0.safetensors"))
    });
    let (enc, what, used) = match file.as_ref().and_then(|f| std::fs::read(f).ok()) {
        Some(b) => (
            Encoder::from_safetensors(arch, &b).map_err(|e| e.to_string())?,
            "ImageNet weights",
            file,
        ),
        None => (Encoder::random(arch, 0), "random weights", None),
    };
    let enc = enc
        .with_readout(arch.units() - 1, Pool::Average)
        .map_err(|e| e.to_string())?;
    let mut r = [0.0; 2];
    for (slot, res) in r.iter_mut().zip([128usize, 224]) {
        *slot = embed_fps(&enc, res, seconds)?;
        println!(
            "efficientnet_lite0 ({what}, last block, batch {LITE0_BATCH}) {res}x{res}: {slot:8.1} frames/s"
        );
    }
    Ok((r[0], r[1], used))
}

/// Steps of a MoCo measurement left out of its timing (allocation and thread-pool warm-up), ours and PyTorch's.
const MOCO_WARMUP_STEPS: usize = 5;

/// A MoCo training's images/s after its first [`MOCO_WARMUP_STEPS`] steps (progress comes every 5 steps), and
/// over the whole run.
fn moco_rate(
    cfg: &cacti_models::encoder::MocoConfig,
    frames: &cacti_models::encoder::FrameSet,
) -> Result<(f64, cacti_models::encoder::MocoResult), String> {
    let mut since: Option<(std::time::Instant, usize)> = None;
    let res = cacti_models::encoder::train_moco(
        cacti_models::encoder::Arch::Small,
        cfg,
        frames,
        1,
        &mut |p| {
            if since.is_none() && p.step >= MOCO_WARMUP_STEPS {
                since = Some((std::time::Instant::now(), p.step));
            }
            true
        },
    )
    .map_err(|e| e.to_string())?;
    let steady = match since {
        Some((t, s)) if res.steps > s => {
            (res.steps - s) as f64 * cfg.batch as f64 / t.elapsed().as_secs_f64()
        }
        _ => res.img_per_s,
    };
    Ok((steady, res))
}

/// The frozen encoders' frames/s (and the ONNX Runtime anchor beside them), then MoCo and supervised training;
/// returns MoCo's images/s, for the ratio to the PyTorch reference.
fn bench_embed(
    seconds: f64,
    anchor_python: Option<&std::path::Path>,
    anchor_script: &std::path::Path,
    moco_frames: usize,
) -> Result<f64, String> {
    use cacti_models::encoder::{Arch, Encoder, MocoConfig, photo_frames};
    let threads = rayon::current_num_threads();
    println!(
        "embed bench: batch 32, {threads} threads, random weights (speed does not depend on them)"
    );
    let mut fps = std::collections::HashMap::new();
    for arch in Arch::ALL.into_iter().filter(|a| a.trainable()) {
        let enc = Encoder::random(arch, 0);
        for res in [128usize, 224] {
            let f = embed_fps(&enc, res, seconds)?;
            println!("{:>9} {res}x{res}: {f:8.1} frames/s", arch.name());
            fps.insert((arch, res), f);
        }
    }
    let anchor = match anchor_python {
        Some(py) => match ort_anchor(py, anchor_script, threads) {
            Ok(a) => Some(a),
            Err(e) => {
                println!("ONNX Runtime anchor not run: {e}");
                None
            }
        },
        None => {
            println!("ONNX Runtime anchor not run (no --anchor-python)");
            None
        }
    };
    if let Some((o224, o128)) = anchor {
        println!(
            "resnet18 vs ONNX Runtime (same machine, same run): 128x128 {:.1} / {o128:.1} = {:.2}x, 224x224 {:.1} / {o224:.1} = {:.2}x",
            fps[&(Arch::Resnet18, 128)],
            fps[&(Arch::Resnet18, 128)] / o128,
            fps[&(Arch::Resnet18, 224)],
            fps[&(Arch::Resnet18, 224)] / o224
        );
    }
    // MoCo: one epoch of the small-data recipe (small encoder, 64 px crops, batch 128) on photo crops
    let cfg = MocoConfig {
        epochs: 1,
        ..MocoConfig::default()
    };
    let frames = photo_frames(moco_frames.max(cfg.batch), 96, 1).map_err(|e| e.to_string())?;
    let (moco, res) = moco_rate(&cfg, &frames)?;
    println!(
        "moco small (input {}, batch {}, K {}): {} steps, {moco:.1} images/s (two views each) after {MOCO_WARMUP_STEPS} \
         warm-up steps ({:.1} over the whole run) -> an epoch of 20,000 frames in {:.1} min; loss {:.3}",
        cfg.input,
        cfg.batch,
        cfg.queue,
        res.steps,
        res.img_per_s,
        20_000.0 / moco / 60.0,
        res.epoch_losses.last().copied().unwrap_or(f64::NAN)
    );
    // the supervised encoder of the island campaigns: the same backbone and crops, one view per image, a head
    // regressing state targets (random here: the speed does not depend on what they mean)
    let mut sup = frames;
    sup.target_dim = 24;
    let mut rng = cacti_models::rng::Rng::new(5);
    sup.targets = (0..sup.n * sup.target_dim)
        .map(|_| rng.range(-1.0, 1.0) as f32)
        .collect();
    let (supervised, sres) = moco_rate(&cfg, &sup)?;
    println!(
        "supervised small (input {}, batch {}, {} targets): {} steps, {supervised:.1} images/s after {MOCO_WARMUP_STEPS} \
         warm-up steps ({:.1} over the whole run) -> an epoch of 20,000 frames in {:.1} min",
        cfg.input,
        cfg.batch,
        sup.target_dim,
        sres.steps,
        sres.img_per_s,
        20_000.0 / supervised / 60.0,
    );
    println!(
        "small_fps={:.0} resnet18_128_fps={:.1} resnet18_224_fps={:.1} moco_img_per_s={:.1} supervised_img_per_s={:.1}",
        fps[&(Arch::Small, 128)],
        fps[&(Arch::Resnet18, 128)],
        fps[&(Arch::Resnet18, 224)],
        moco,
        supervised
    );
    Ok(moco)
}

/// Runs `f` on every renderer at once, a thread each; the results in renderer order.
fn on_each<T: Send>(
    renderers: &mut [cacti_sim::render::Renderer],
    f: &(dyn Fn(&mut cacti_sim::render::Renderer) -> Result<T, String> + Sync),
) -> Result<Vec<T>, String> {
    std::thread::scope(|sc| {
        let handles: Vec<_> = renderers
            .iter_mut()
            .map(|r| sc.spawn(move || f(r)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("bench thread panicked".into()))
            })
            .collect()
    })
}

fn bench_render(resolution: u32, seconds: f64) -> Result<(), String> {
    use cacti_sim::render::{FrameRequest, RenderConfig, Renderer, VisualParams, default_cameras};
    use std::time::Instant;
    let cameras = default_cameras();
    let mut r = Renderer::new(RenderConfig {
        width: resolution,
        height: resolution,
        cameras: cameras.clone(),
        // one submission per episode (50 steps x 2 cameras), as the render job does
        batch: cacti_sim::HORIZON * cameras.len(),
    })
    .map_err(|e| e.to_string())?;
    let task = cacti_sim::Task::ALL[0];
    let mut env = cacti_sim::Env::new(task, 0, 0, cacti_sim::EnvConfig::default());
    // 1. the renderer alone: 50 kitchen states of a moving arm, 2 cameras, a new random look per episode
    let zero = vec![0.0; env.action_dim()];
    let mut scenes = Vec::new();
    let mut wiggle = 0.0f64;
    for _ in 0..50 {
        wiggle += 0.3;
        let a: Vec<f64> = zero
            .iter()
            .enumerate()
            .map(|(i, _)| (wiggle + i as f64).sin() * 0.8)
            .collect();
        env.step(&a).map_err(|e| e.to_string())?;
        scenes.push(env.scene());
    }
    let looks: Vec<VisualParams> = (0..8).map(VisualParams::random).collect();
    // each renderer (its own device) draws the 50 states x 2 cameras over and over for `seconds`
    let draw = |r: &mut Renderer| -> Result<usize, String> {
        let mut frames = 0usize;
        let mut out = Vec::new();
        let t = Instant::now();
        let mut round = 0;
        while t.elapsed().as_secs_f64() < seconds {
            let look = &looks[round % looks.len()];
            let reqs: Vec<FrameRequest> = scenes
                .iter()
                .flat_map(|s| {
                    (0..cameras.len()).map(move |c| FrameRequest {
                        scene: s,
                        visual: look,
                        camera: c,
                    })
                })
                .collect();
            out.clear();
            r.render_into(&reqs, &mut out).map_err(|e| e.to_string())?;
            frames += out.len() / r.frame_bytes();
            round += 1;
        }
        Ok(frames)
    };
    let t = Instant::now();
    let frames = draw(&mut r)?;
    let fps_one = frames as f64 / t.elapsed().as_secs_f64();
    println!(
        "one renderer: {frames} frames at {resolution}x{resolution} in {:.2}s = {fps_one:.0} frames/s ({})",
        t.elapsed().as_secs_f64(),
        r.adapter()
    );
    // as a worker runs them: one renderer per job slot, one slot per core, all drawing at once
    let parallel = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut renderers = vec![r];
    for _ in 1..parallel {
        renderers.push(Renderer::new(renderers[0].config().clone()).map_err(|e| e.to_string())?);
    }
    let t = Instant::now();
    let frames: usize = on_each(&mut renderers, &draw)?.iter().sum();
    let wall = t.elapsed().as_secs_f64();
    let fps = frames as f64 / wall;
    println!(
        "{parallel} renderers at once (one per core, as {parallel} job slots run): {frames} frames in {wall:.2}s = {fps:.0} frames/s"
    );
    // 2. the render job's loop: physics, randomized resets, action noise, recording and rendering, one shard
    let p = crate::jobs::render::RenderParams {
        task: task.name(),
        layout_seed: 0,
        shard: 0,
        episodes: 10,
        horizon: cacti_sim::HORIZON,
        width: resolution,
        height: resolution,
        cameras: cameras.len(),
        visual: true,
        semantic: true,
        max_random_joints: 10,
        action_noise: 0.1,
        action_mode: cacti_sim::ActionMode::JointVelocity,
        seed: 1,
        zstd_level: 3,
        expert_view: crate::jobs::render::ExpertView::Nominal,
        look_pairs: 10, // the campaign default: the render loop measured as campaigns run it
        look_change: crate::jobs::render::LookChange::Episode,
        camera_jitter: false,
    };
    let mut t_step = 0.0f64;
    let mut actor = |obs: &[f64]| {
        let s = Instant::now();
        let a = obs
            .iter()
            .take(zero.len())
            .map(|x| (x * 3.0).sin() * 0.5)
            .collect();
        t_step += s.elapsed().as_secs_f64();
        a
    };
    let t = Instant::now();
    let shard = crate::jobs::render::render_shard(
        task,
        &p,
        &mut actor,
        &mut renderers[0],
        &crate::jobs::JobCtx::default(),
    )
    .map_err(|e| e.to_string())?;
    let wall = t.elapsed().as_secs_f64();
    // the same loop in every slot at once
    let dim = zero.len();
    let t = Instant::now();
    let job_loop = |r: &mut Renderer| {
        let mut act = |obs: &[f64]| {
            obs.iter()
                .take(dim)
                .map(|x| (x * 3.0).sin() * 0.5)
                .collect()
        };
        let ctx = crate::jobs::JobCtx::default();
        crate::jobs::render::render_shard(task, &p, &mut act, r, &ctx)
            .map(|s| s.steps * s.cameras)
            .map_err(|e| e.to_string())
    };
    let frames_all: usize = on_each(&mut renderers, &job_loop)?.iter().sum();
    let wall_all = t.elapsed().as_secs_f64();
    let fps_all_slots = frames_all as f64 / wall_all;
    let plain = shard
        .serialize(std::collections::HashMap::new())
        .map_err(|e| e.to_string())?;
    let raw = plain.len();
    let tz = Instant::now();
    let bytes = crate::jobs::render::encode_shard(plain, p.zstd_level)
        .map_err(|e| e.to_string())?
        .len();
    let zstd_s = tz.elapsed().as_secs_f64();
    let n = shard.steps * shard.cameras;
    let fps_all = n as f64 / wall;
    println!(
        "render job loop in {parallel} slots at once: {frames_all} frames in {wall_all:.2}s = {fps_all_slots:.0} frames/s"
    );
    println!(
        "render job loop (physics + randomization + recording + rendering): {n} frames ({} steps x {} cameras) in {wall:.2}s = {fps_all:.0} frames/s; shard {raw} bytes = {:.0} bytes/frame, zstd level {} in {zstd_s:.2}s: {bytes} bytes = {:.0} bytes/frame",
        shard.steps,
        shard.cameras,
        raw as f64 / n as f64,
        p.zstd_level,
        bytes as f64 / n as f64
    );
    println!(
        "frames_per_s={fps:.0} frames_per_s_one_renderer={fps_one:.0} frames_per_s_with_physics={fps_all_slots:.0} frames_per_s_with_physics_one_slot={fps_all:.0} bytes_per_frame={:.0} adapter={}",
        bytes as f64 / n as f64,
        renderers[0].adapter().replace(' ', "_")
    );
    Ok(())
}

pub fn run(cmd: BenchCmd) -> Result<(), String> {
    match cmd {
        BenchCmd::Render {
            resolution,
            seconds,
        } => {
            if !(seconds.is_finite() && seconds > 0.0) || resolution == 0 || resolution > 1024 {
                return Err("--seconds must be positive and --resolution within 1..=1024".into());
            }
            bench_render(resolution, seconds)
        }
        BenchCmd::Expert {
            preset,
            layouts,
            first_layout,
            tasks,
            overrides,
            recheck,
        } => {
            let base = match preset.as_str() {
                "fast" => cacti_models::ExpertConfig::fast(),
                "reference" => cacti_models::ExpertConfig::reference(),
                other => return Err(format!("unknown --preset `{other}`: use fast or reference")),
            };
            let mut parsed = Vec::new();
            for o in &overrides {
                let (k, v) = o
                    .split_once('=')
                    .ok_or_else(|| format!("--set `{o}`: expected FIELD=VALUE"))?;
                let v = serde_json::from_str(v).unwrap_or_else(|_| serde_json::json!(v));
                parsed.push((k.trim(), v));
            }
            let cfg = base
                .with_overrides(parsed)
                .map_err(|e| format!("--set: {e}"))?;
            if layouts == 0 {
                return Err("--layouts must be at least 1".into());
            }
            let mut chosen = Vec::new();
            for name in &tasks {
                chosen.push(crate::jobs::expert::parse_task(name).map_err(|e| e.to_string())?);
            }
            if chosen.is_empty() {
                chosen = cacti_sim::Task::ALL.to_vec();
            }
            let pairs: Vec<(cacti_sim::Task, u64)> = chosen
                .iter()
                .flat_map(|&t| {
                    (first_layout..first_layout + layouts)
                        .map(move |i| (t, cacti_sim::TRAIN_SEEDS.start + i))
                })
                .collect();
            let report = cacti_models::bench::run_expert_bench(&pairs, &cfg, recheck);
            println!("{report}");
            Ok(())
        }
        BenchCmd::Sim { seconds } => {
            if !(seconds.is_finite() && seconds > 0.0) {
                return Err("--seconds must be positive".into());
            }
            let report = cacti_sim::bench::run_sim_bench(seconds);
            println!("{report}");
            Ok(())
        }
        BenchCmd::Embed {
            seconds,
            anchor_python,
            anchor_script,
            moco_frames,
            torch_python,
            torch_script,
            lite0_script,
            lite0_weights,
        } => {
            if !(seconds.is_finite() && seconds > 0.0) {
                return Err("--seconds must be positive".into());
            }
            let moco = bench_embed(
                seconds,
                anchor_python.as_deref(),
                &anchor_script,
                moco_frames,
            )?;
            let (l128, l224, used) = lite0_fps(seconds, lite0_weights)?;
            let lite0_ref = match (torch_python.as_deref(), used) {
                (Some(py), Some(w)) => match lite0_reference(py, &lite0_script, &w) {
                    Ok(r) => r,
                    Err(e) => {
                        println!("Lite0 reference not run: {e}");
                        Default::default()
                    }
                },
                (None, _) => {
                    println!("Lite0 reference not run (no --torch-python)");
                    Default::default()
                }
                (Some(_), None) => {
                    println!(
                        "Lite0 reference not run (no checkpoint: bash deploy/tools/fetch-weights.sh \
                         efficientnet-lite0 DIR, then --lite0-weights or CACTI_WEIGHTS_DIR)"
                    );
                    Default::default()
                }
            };
            let ratio = |ours: f64, key: &str| {
                lite0_ref
                    .get(key)
                    .map_or("n/a".to_string(), |t| format!("{:.2}", ours / t))
            };
            for (res, ours) in [(128, l128), (224, l224)] {
                for (who, key) in [("ONNX Runtime", "ort"), ("PyTorch eager", "torch")] {
                    if let Some(t) = lite0_ref.get(&format!("{key}_lite0_{res}_img_per_s")) {
                        println!(
                            "lite0 {res}x{res} vs {who} (same machine, same run): {ours:.1} / {t:.1} = {:.2}x",
                            ours / t
                        );
                    }
                }
            }
            let summary = format!(
                "lite0_128_fps={l128:.1} lite0_224_fps={l224:.1} lite0_vs_ort={} lite0_vs_torch={} \
                 lite0_224_vs_ort={}",
                ratio(l128, "ort_lite0_128_img_per_s"),
                ratio(l128, "torch_lite0_128_img_per_s"),
                ratio(l224, "ort_lite0_224_img_per_s"),
            );
            if let Some(py) = torch_python {
                let (augmented, network) = torch_reference(&py, &torch_script)?;
                // the ratios, same machine, same run, both timed after the same warm-up
                for (what, theirs) in [
                    ("with its augmentation", augmented),
                    ("network only", network),
                ] {
                    if let Some(t) = theirs {
                        println!(
                            "moco vs PyTorch {what}: {moco:.1} / {t:.1} = {:.2}x",
                            moco / t
                        );
                    }
                }
            }
            println!("{summary}");
            Ok(())
        }
        BenchCmd::Tune {
            cameras,
            resolution,
            rows,
            batch,
            hidden,
            last_units,
        } => {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let report = cacti_models::tune_bench::run_tune_bench(
                cameras, resolution, rows, batch, &hidden, last_units, cores,
            )
            .map_err(|e| e.to_string())?;
            println!("{report}");
            Ok(())
        }
        BenchCmd::Bc {
            in_dim,
            act_dim,
            hidden,
            batch,
            rows,
            epochs,
        } => {
            if in_dim == 0
                || act_dim == 0
                || batch == 0
                || rows == 0
                || epochs == 0
                || hidden.contains(&0)
            {
                return Err(
                    "--in-dim, --act-dim, --batch, --rows, --epochs and every --hidden width must be positive"
                    .into(),
                );
            }
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let report = cacti_models::bc_bench::run_bc_bench(
                in_dim, act_dim, &hidden, batch, rows, epochs, cores,
            )
            .map_err(|e| e.to_string())?;
            println!("{report}");
            Ok(())
        }
        BenchCmd::Scripted { layouts } => {
            if layouts == 0 {
                return Err("--layouts must be at least 1".into());
            }
            let report = cacti_sim::bench::run_scripted_bench(layouts);
            println!("{report}");
            Ok(())
        }
    }
}
