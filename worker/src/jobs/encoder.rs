//! `train_encoder` (stage 3, Compress): MoCo v2 on frames sampled uniformly across the campaign's accepted episode
//! shards (the in-domain encoder), or on crops of the natural photographs bundled with `cacti-models` (the
//! out-of-domain encoder of campaigns that cannot download one). Writes the encoder's checkpoint (safetensors)
//! and its loss curve; heartbeats carry epoch and loss.

use super::support::{JobPool, format_err, inputs_named, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::formats::{self, Tensors};
use cacti_core::learn::StateTargets;
use cacti_core::params::{Source, TrainEncoderParams};
use cacti_models::encoder::{FrameSet, MocoProgress, photo_frames, train_moco_from, train_moco_on};

/// An environment of a shard's layout (its metadata's `task` and `layout_seed`), for the layout's geometry.
fn layout_env(t: &Tensors) -> Result<cacti_sim::Env, JobError> {
    let meta = t.metadata();
    let task: cacti_sim::Task = meta
        .get("task")
        .ok_or_else(|| JobError::Fatal("shard metadata has no `task`".into()))?
        .parse()
        .map_err(|e| JobError::Fatal(format!("shard metadata `task`: {e}")))?;
    let seed: u64 = meta
        .get("layout_seed")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| JobError::Fatal("shard metadata has no numeric `layout_seed`".into()))?;
    Ok(cacti_sim::Env::new(
        task,
        seed,
        0,
        cacti_sim::EnvConfig::default(),
    ))
}

/// Writes into `out` the regression targets of one step whose observation is `full`: all of it, its visible part,
/// or that and every handle's offset from the TCP in `kitchen`'s layout (`obs` is scratch).
fn step_targets(
    targets: Option<StateTargets>,
    full: &[f32],
    kitchen: Option<&cacti_sim::Env>,
    obs: &mut Vec<f64>,
    out: &mut Vec<f32>,
) -> Result<(), JobError> {
    out.clear();
    match targets {
        Some(StateTargets::Visible | StateTargets::Handles) => {
            for r in cacti_sim::VISIBLE_STATE {
                out.extend_from_slice(&full[r]);
            }
        }
        Some(StateTargets::Objects) => out.extend_from_slice(&full[cacti_sim::OBJECT_STATE]),
        _ => out.extend_from_slice(full),
    }
    if let Some(env) = kitchen {
        obs.clear();
        obs.extend(full.iter().map(|&v| v as f64));
        let h = env
            .handle_offsets(obs)
            .map_err(|e| JobError::Fatal(format!("shard states: {e}")))?;
        out.extend(h.iter().map(|&v| v as f32));
    }
    Ok(())
}

/// A uniform sample of `want` frames over every camera of every shard (reservoir sampling, one pass). When the
/// shards carry look pairs (`images_alt`: steps rendered again under a second look), the sample is of pairs: each
/// frame with its twin, for MoCo positives that differ in looks. With `targets`, each frame carries that part of
/// its step's simulator state (the supervised encoder's regression targets).
fn sample_frames(
    files: &[&crate::artifacts::InputFile],
    want: usize,
    seed: u64,
    targets: Option<StateTargets>,
    ctx: &JobCtx,
) -> Result<FrameSet, JobError> {
    let with_states = targets.is_some();
    // one frame's targets, and its state as f64 for the sim (reused)
    let (mut target, mut obs) = (Vec::new(), Vec::new());
    let mut rng = cacti_models::rng::Rng::new(seed ^ 0x3f_a5e1);
    let mut set: Option<FrameSet> = None;
    let mut paired: Option<bool> = None;
    let mut seen = 0usize;
    for (k, file) in files.iter().enumerate() {
        ctx.check()?;
        let file = read(file)?;
        let plain = formats::decompress(&file).map_err(format_err("shard"))?;
        let t = Tensors::parse(&plain).map_err(format_err("shard"))?;
        let (shape, images) = t.u8("images").map_err(format_err("shard"))?;
        let [steps, cams, h, w, 3] = shape[..] else {
            return Err(JobError::Fatal(format!(
                "shard tensor `images` has shape {shape:?}"
            )));
        };
        let fb = h * w * 3;
        let pairs = *paired.get_or_insert(!with_states && t.has("images_alt"));
        let states = if with_states {
            let (sshape, st) = t.f32("states").map_err(format_err("shard"))?;
            if sshape.len() != 2 || sshape[0] != steps {
                return Err(JobError::Fatal(format!(
                    "shard tensor `states` has shape {sshape:?} for {steps} steps"
                )));
            }
            let d = match targets {
                Some(StateTargets::Visible | StateTargets::Handles | StateTargets::Objects) => {
                    if sshape[1] != cacti_sim::OBS_DIM {
                        return Err(JobError::Fatal(format!(
                            "shard tensor `states` has {} values a step; the visible state is read from the \
                             simulator's {}",
                            sshape[1],
                            cacti_sim::OBS_DIM
                        )));
                    }
                    match targets {
                        Some(StateTargets::Handles) => {
                            cacti_sim::VISIBLE_STATE_DIM + cacti_sim::HANDLE_OFFSETS_DIM
                        }
                        Some(StateTargets::Objects) => cacti_sim::OBJECT_STATE.len(),
                        _ => cacti_sim::VISIBLE_STATE_DIM,
                    }
                }
                _ => sshape[1],
            };
            Some((d, sshape[1], st))
        } else {
            None
        };
        // the shard's kitchen, for where its handles are (`handles` targets)
        let kitchen = if targets == Some(StateTargets::Handles) {
            Some(layout_env(&t)?)
        } else {
            None
        };
        let s = set.get_or_insert_with(|| FrameSet {
            twins: if pairs {
                Vec::with_capacity(want * fb)
            } else {
                Vec::new()
            },
            target_dim: states.as_ref().map_or(0, |(d, _, _)| *d),
            ..FrameSet::new(Vec::with_capacity(want * fb), 0, h, w)
        });
        if let Some((d, _, _)) = &states
            && *d != s.target_dim
        {
            return Err(JobError::Fatal(format!(
                "shards with states of {} and {d} values cannot train one encoder",
                s.target_dim
            )));
        }
        if (s.h, s.w) != (h, w) {
            return Err(JobError::Fatal(format!(
                "shards of different resolutions ({}x{} and {h}x{w}) cannot train one encoder",
                s.w, s.h
            )));
        }
        // (frame index in `images`, frame index in `images_alt`) of every candidate
        let (alt, candidates): (&[u8], Vec<(usize, Option<usize>)>) = if pairs {
            if !t.has("images_alt") {
                continue; // a shard rendered without look pairs: nothing to pair
            }
            let (ashape, alt) = t.u8("images_alt").map_err(format_err("shard"))?;
            let (_, alt_steps) = t.u32("alt_steps").map_err(format_err("shard"))?;
            if ashape.len() != 5 || ashape[0] != alt_steps.len() || ashape[1..] != shape[1..] {
                return Err(JobError::Fatal(format!(
                    "shard tensor `images_alt` has shape {ashape:?} for {} alt_steps and images {shape:?}",
                    alt_steps.len()
                )));
            }
            let mut c = Vec::with_capacity(alt_steps.len() * cams);
            for (a, &st) in alt_steps.iter().enumerate() {
                if st as usize >= steps {
                    return Err(JobError::Fatal(format!(
                        "shard alt_steps names step {st} of {steps}"
                    )));
                }
                for cam in 0..cams {
                    c.push((st as usize * cams + cam, Some(a * cams + cam)));
                }
            }
            (alt, c)
        } else {
            (&[], (0..steps * cams).map(|f| (f, None)).collect())
        };
        for (f, twin) in candidates {
            // appended while the sample is not full, then replacing a uniform pick (reservoir sampling)
            let slot = if s.n < want {
                Some((s.n, true))
            } else {
                Some(rng.below(seen + 1))
                    .filter(|&j| j < want)
                    .map(|j| (j, false))
            };
            seen += 1;
            let Some((j, append)) = slot else { continue };
            let frame = &images[f * fb..(f + 1) * fb];
            let twin = twin.map(|a| &alt[a * fb..(a + 1) * fb]);
            if append {
                s.n += 1;
                s.images.extend_from_slice(frame);
                if let Some(tw) = twin {
                    s.twins.extend_from_slice(tw);
                }
            } else {
                s.images[j * fb..(j + 1) * fb].copy_from_slice(frame);
                if let Some(tw) = twin {
                    s.twins[j * fb..(j + 1) * fb].copy_from_slice(tw);
                }
            }
            // the targets of a kept frame: its step's state (its visible part, or all of it)
            if let Some((d, sd, st)) = &states {
                let full = &st[(f / cams) * sd..(f / cams + 1) * sd];
                step_targets(targets, full, kitchen.as_ref(), &mut obs, &mut target)?;
                if append {
                    s.targets.extend_from_slice(&target);
                } else {
                    s.targets[j * d..(j + 1) * d].copy_from_slice(&target);
                }
            }
        }
        ctx.report(
            0.05 * (k + 1) as f64 / files.len() as f64,
            "sampling frames",
            &[],
        );
    }
    set.filter(|s| s.n > 0).ok_or_else(|| {
        JobError::Fatal("train_encoder: no frames (no accepted shards reached it)".into())
    })
}

pub fn run(p: &TrainEncoderParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    p.moco
        .validate()
        .map_err(|(f, m)| JobError::Fatal(format!("moco `{f}`: {m}")))?;
    let pool = JobPool::new(input, "moco")?.lend(input);
    // fine-tuning: the start's weights (its checkpoint is this job's `encoder` input, or a pretrained URL)
    let start = match &p.init {
        Some(init) => {
            let e = super::support::load_encoder(init, input.inputs)?;
            if e.arch() != p.arch {
                return Err(JobError::Fatal(format!(
                    "encoder `{}` ({}) cannot start from `{}`, a {}",
                    p.name,
                    p.arch.name(),
                    init.name,
                    e.arch().name()
                )));
            }
            Some(e)
        }
        None => None,
    };
    let (frames, source) = match p.source {
        Source::Shards | Source::State => {
            let mut files = inputs_named(input.inputs, "shard");
            // recorded demonstrations: the training episodes and their augmented copies (never the held-out ones)
            files.extend(
                input
                    .inputs
                    .iter()
                    .filter(|f| f.name.starts_with(cacti_core::params::DEMO_PREFIX)),
            );
            let shards = files.len();
            let targets = (p.source == Source::State).then_some(p.moco.state_targets);
            let what = match targets {
                Some(StateTargets::Visible) => " (frames with their visible states: supervised)",
                Some(StateTargets::Handles) => {
                    " (frames with their visible states and handle offsets: supervised)"
                }
                Some(StateTargets::Objects) => " (frames with their object DoFs: supervised)",
                Some(StateTargets::All) => " (frames with their states: supervised)",
                None => "",
            };
            (
                sample_frames(&files, p.frames, p.seed, targets, ctx)?,
                format!("{shards} accepted shards{what}"),
            )
        }
        Source::Photos => (
            photo_frames(p.frames, p.resolution, p.seed).map_err(model_err("photos"))?,
            cacti_models::encoder::PHOTOS_SOURCE.to_string(),
        ),
    };
    let mut progress = |m: &MocoProgress| {
        let f = 0.05 + 0.95 * (m.step as f64 / m.steps.max(1) as f64);
        let msg = format!(
            "epoch {}/{} loss {:.4} {:.0} img/s",
            m.epoch, m.epochs, m.loss, m.img_per_s
        );
        ctx.report(f, &msg, &[("moco_loss", m.step as i64, m.loss)]);
        !ctx.is_cancelled()
    };
    let r = pool
        .install(|| match &start {
            Some(e) => train_moco_from(e, &p.moco, &frames, p.seed, &pool, &mut progress),
            None => train_moco_on(p.arch, &p.moco, &frames, p.seed, &pool, &mut progress),
        })
        .map_err(model_err("moco"))?;
    let metrics = r
        .epoch_losses
        .iter()
        .enumerate()
        .map(|(e, &l)| ("moco_epoch_loss".to_string(), e as i64, l))
        .collect();
    let curve = serde_json::to_vec(&r.epoch_losses).map_err(|e| JobError::Fatal(e.to_string()))?;
    Ok(JobOutput {
        result: serde_json::json!({
            "name": p.name, "arch": p.arch.name(), "source": source, "frames": frames.n,
            "look_pairs": !frames.twins.is_empty(),
            "resolution": [frames.h, frames.w], "epochs": r.epoch_losses.len(), "steps": r.steps,
            "first_loss": r.epoch_losses.first(), "final_loss": r.epoch_losses.last(),
            "img_per_s": r.img_per_s, "weights_sha256": r.encoder.weights_hash(),
            "init": p.init.as_ref().map(|i| &i.name),
            "init_weights_sha256": start.as_ref().map(|e| e.weights_hash()),
            "core_seconds": pool.core_seconds(),
        }),
        artifacts: vec![("encoder".into(), r.checkpoint), ("curve".into(), curve)],
        metrics,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::jobs::render::Shard;
    use std::collections::HashMap;

    /// A shard of `steps` 2x2 frames from one camera, frame `f` filled with `f`; with `alt`, the listed steps again
    /// under "another look" (filled with 100 + step).
    fn shard_file(dir: &std::path::Path, steps: usize, alt: &[u32]) -> crate::artifacts::InputFile {
        let fb = 2 * 2 * 3;
        let s = Shard {
            images_alt: alt.iter().flat_map(|&t| vec![100 + t as u8; fb]).collect(),
            alt_steps: alt.to_vec(),
            ..one_camera_shard(vec![0.0; steps * cacti_sim::OBS_DIM])
        };
        let path = dir.join(format!("shard-{}", alt.len()));
        std::fs::write(&path, s.serialize(Default::default()).unwrap()).unwrap();
        crate::artifacts::InputFile {
            name: "shard".into(),
            sha256: String::new(),
            path,
            producer: String::new(),
        }
    }

    /// A shard of one camera whose step t's 2x2 frame is filled with t, with the given states (54 a step).
    fn one_camera_shard(states: Vec<f32>) -> Shard {
        let steps = states.len() / cacti_sim::OBS_DIM;
        Shard {
            steps,
            cameras: 1,
            width: 2,
            height: 2,
            act_dim: 1,
            images: (0..steps as u8).flat_map(|f| vec![f; 12]).collect(),
            states,
            actions: vec![0.0; steps],
            executed: vec![0.0; steps],
            solved: vec![0; steps],
            episode: vec![0; steps],
            context: vec![0.0; cacti_sim::CONTEXT_DIM],
            seeds: vec![1, 2, 3],
            successes: 0,
            images_alt: vec![],
            alt_steps: vec![],
        }
    }

    #[test]
    fn look_pairs_are_sampled_with_their_twins_and_plain_shards_without() {
        let dir = tempfile::tempdir().unwrap();
        let ctx = JobCtx::default();
        let paired = shard_file(dir.path(), 6, &[0, 2, 4]);
        let set = sample_frames(&[&paired], 10, 1, None, &ctx).unwrap();
        assert_eq!(set.n, 3, "only the steps rendered twice are sampled");
        assert_eq!(set.twins.len(), set.images.len());
        for i in 0..set.n {
            let (a, b) = (set.images[i * 12], set.twins[i * 12]);
            assert_eq!(
                b,
                100 + a,
                "frame {i}'s twin is the same step under the other look"
            );
        }
        // a reservoir smaller than the pairs keeps images and twins together
        let set = sample_frames(&[&paired], 2, 1, None, &ctx).unwrap();
        assert_eq!(set.n, 2);
        assert!((0..2).all(|i| set.twins[i * 12] == 100 + set.images[i * 12]));
        let plain = shard_file(dir.path(), 6, &[]);
        let set = sample_frames(&[&plain], 10, 1, None, &ctx).unwrap();
        assert_eq!((set.n, set.twins.len()), (6, 0));
        // supervised: every frame with its step's state, and no pairs even where the shard has them
        let set = sample_frames(&[&paired], 10, 1, Some(StateTargets::All), &ctx).unwrap();
        assert_eq!(
            (set.n, set.twins.len(), set.target_dim),
            (6, 0, cacti_sim::OBS_DIM)
        );
        assert_eq!(set.targets.len(), 6 * cacti_sim::OBS_DIM);
    }

    #[test]
    fn visible_and_object_targets_keep_their_part_of_each_frames_step() {
        let dir = tempfile::tempdir().unwrap();
        let ctx = JobCtx::default();
        let file = shard_file(dir.path(), 4, &[]);
        // rewrite the shard with states that name their step and index: state[t][i] = 100 t + i
        let d = cacti_sim::OBS_DIM;
        let s = one_camera_shard((0..4 * d).map(|k| (100 * (k / d) + k % d) as f32).collect());
        std::fs::write(&file.path, s.serialize(Default::default()).unwrap()).unwrap();
        let cases: [(StateTargets, Vec<usize>); 2] = [
            // robot q, the object DoFs and the TCP
            (
                StateTargets::Visible,
                cacti_sim::VISIBLE_STATE.into_iter().flatten().collect(),
            ),
            // the object DoFs alone
            (StateTargets::Objects, cacti_sim::OBJECT_STATE.collect()),
        ];
        for (targets, want) in cases {
            let set = sample_frames(&[&file], 10, 1, Some(targets), &ctx).unwrap();
            assert_eq!((set.n, set.target_dim), (4, want.len()), "{targets:?}");
            if targets == StateTargets::Visible {
                assert_eq!(set.target_dim, cacti_sim::VISIBLE_STATE_DIM);
            }
            for i in 0..set.n {
                let step = set.images[i * 12] as usize; // frame f is filled with f (one camera: f = step)
                let row = &set.targets[i * set.target_dim..(i + 1) * set.target_dim];
                let expect: Vec<f32> = want.iter().map(|&k| (100 * step + k) as f32).collect();
                assert_eq!(row, &expect[..], "{targets:?}: frame {i} (step {step})");
            }
        }
    }

    #[test]
    fn handle_targets_add_every_handles_offset_from_the_tcp_in_the_shards_own_layout() {
        let dir = tempfile::tempdir().unwrap();
        let ctx = JobCtx::default();
        let mut env = cacti_sim::Env::new(
            cacti_sim::Task::SlideOpen,
            7,
            0,
            cacti_sim::EnvConfig::default(),
        );
        let mut obs = vec![env.reset(1).to_vec()];
        for _ in 0..2 {
            obs.push(env.step(&[0.4; 9]).unwrap().observation.to_vec());
        }
        let s = one_camera_shard(obs.iter().flatten().map(|&v| v as f32).collect());
        let meta = |layout: &str| {
            [("task", "sdoor_open"), ("layout_seed", layout)]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        let path = dir.path().join("shard");
        std::fs::write(&path, s.serialize(meta("7")).unwrap()).unwrap();
        let file = crate::artifacts::InputFile {
            name: "shard".into(),
            sha256: String::new(),
            path: path.clone(),
            producer: String::new(),
        };
        let set = sample_frames(&[&file], 10, 1, Some(StateTargets::Handles), &ctx).unwrap();
        let d = cacti_sim::VISIBLE_STATE_DIM + cacti_sim::HANDLE_OFFSETS_DIM;
        assert_eq!((set.n, set.target_dim), (3, d));
        for i in 0..3 {
            let step = set.images[i * 12] as usize;
            let o32: Vec<f64> = obs[step].iter().map(|&v| v as f32 as f64).collect();
            let h = env.handle_offsets(&o32).unwrap();
            let row = &set.targets[i * d + cacti_sim::VISIBLE_STATE_DIM..(i + 1) * d];
            for (a, b) in row.iter().zip(h) {
                assert!(
                    (*a as f64 - b).abs() < 1e-5,
                    "step {step}: {row:?} vs {h:?}"
                );
            }
        }
        // a shard that does not say its layout is refused, naming what is missing
        let mut m: HashMap<String, String> = meta("7");
        m.remove("layout_seed");
        std::fs::write(&path, s.serialize(m).unwrap()).unwrap();
        let err = sample_frames(&[&file], 10, 1, Some(StateTargets::Handles), &ctx).unwrap_err();
        assert!(err.to_string().contains("layout_seed"), "{err}");
    }
}
