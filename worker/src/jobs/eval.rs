//! `eval` (stage 5, Evaluate): closed-loop rollouts of one BC policy on a slice of (task, layout) pairs, on
//! training layouts or on held-out layouts no earlier stage saw. Each step the episodes of a pair run in lockstep:
//! simulate, render every camera of every episode in one submission, embed them with the variant's encoder, act
//! with the Gaussian's mean, step. Success is the reference rule (more than 5 solved steps); an episode stops as
//! soon as that is certain. With `randomize_visuals`, colour, lighting and texture are re-sampled per episode.
//! Result: per pair episodes and successes; artifact `episode`: the first episode's frames of camera 0.

use super::support::{JobPool, format_err, input, load_encoder, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::formats;
use cacti_core::params::EvalParams as Params;
use cacti_models::bcnet::{BcPolicy, Features, PROPRIO_DIM};
use cacti_models::dof_filter::DofTrack;
use cacti_models::encoder::Encoder;
use cacti_models::estimate::DofCalibration;
use cacti_models::rng::mix;
use cacti_sim::render::{self, FrameRequest, RenderConfig, Renderer, VisualParams};
use cacti_sim::{ContextGeometry, Env, EnvConfig, Layout, ResetOptions};
use rayon::prelude::*;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;

/// What one pair's rollouts gave.
struct PairOutcome {
    successes: usize,
    sim_errors: usize,
    steps: usize,
}

/// The perception half of a visual policy: renderer, encoder and their buffers (reused every step).
struct Eyes {
    renderer: Renderer,
    encoder: Encoder,
    frames: Vec<u8>,
    emb: Vec<f32>,
}

pub fn run(p: &Params, input_: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    if p.episodes == 0 || p.pairs.is_empty() {
        return Err(JobError::Fatal(
            "eval needs at least one pair and one episode".into(),
        ));
    }
    if !(1..=render::MAX_CAMERAS).contains(&p.cameras) {
        return Err(JobError::Fatal(format!(
            "eval: {} cameras (a rig has 1 to {})",
            p.cameras,
            render::MAX_CAMERAS
        )));
    }
    let policy_bytes = read(input(input_.inputs, "policy")?)?;
    let policy = BcPolicy::from_safetensors(&policy_bytes).map_err(model_err("policy"))?;
    let features = Features::from_meta(
        policy
            .meta()
            .get("features")
            .map(String::as_str)
            .unwrap_or(""),
    )
    .map_err(model_err("policy"))?;
    let pool = JobPool::new(input_, "eval")?;
    let mut eyes = match (&features, &p.encoder) {
        (Features::Recorded { .. }, _) => {
            return Err(JobError::Fatal(format!(
                "policy `{}` was trained on recorded demonstrations: it is evaluated offline (eval_offline, on the \
                 held-out episodes), not in the simulator",
                p.variant
            )));
        }
        (
            Features::State { .. }
            | Features::Proprio { .. }
            | Features::VisibleState { .. }
            | Features::VisibleGoals { .. },
            _,
        ) => None,
        (
            Features::Visual { cameras, dim, .. } | Features::EstimatedState { cameras, dim, .. },
            Some(enc),
        ) => {
            let encoder = load_encoder(enc, input_.inputs)?;
            if encoder.dim() != *dim || *cameras != p.cameras {
                return Err(JobError::Fatal(format!(
                    "policy `{}` reads {cameras} cameras x {dim} dims; the eval has {} cameras and encoder `{}` gives {}",
                    p.variant,
                    p.cameras,
                    enc.name,
                    encoder.dim()
                )));
            }
            // the first pair's rig (`rollouts` moves the island camera to each pair's layout)
            let renderer = Renderer::new(RenderConfig {
                width: p.width,
                height: p.height,
                cameras: render::cameras(&Layout::from_seed(p.pairs[0].layout_seed), p.cameras),
                batch: (p.episodes * p.cameras).clamp(1, 256),
            })
            .map_err(|e| JobError::Fatal(e.to_string()))?;
            Some(Eyes {
                renderer,
                encoder,
                frames: Vec::new(),
                emb: Vec::new(),
            })
        }
        (Features::Visual { .. } | Features::EstimatedState { .. }, None) => {
            return Err(JobError::Fatal(format!(
                "policy `{}` is visual but the eval names no encoder",
                p.variant
            )));
        }
    };
    // estimated-state: the calibration of the encoder's DoF estimate the policy was trained with
    let calibration = match features {
        Features::EstimatedState { .. } => Some(
            DofCalibration::from_meta(
                policy
                    .meta()
                    .get("dof_calibration")
                    .map(String::as_str)
                    .unwrap_or(""),
            )
            .map_err(model_err("policy"))?,
        ),
        _ => None,
    };
    let mut per_pair = Vec::with_capacity(p.pairs.len());
    let mut recorded: Option<(Vec<u8>, usize, bool)> = None;
    let (mut successes, mut sim_errors, mut steps) = (0, 0, 0);
    for (k, pair) in p.pairs.iter().enumerate() {
        ctx.check()?;
        let task = super::expert::parse_task(&pair.task)?;
        let record = if p.record && k == 0 {
            Some(&mut recorded)
        } else {
            None
        };
        let mut act = |_: &[usize], _: &[Env], x: &[f32], n: usize| {
            policy.act(x, n).map_err(model_err("policy"))
        };
        let o = pool.install(|| {
            rollouts(
                p,
                k,
                task,
                pair.layout_seed,
                &mut act,
                &features,
                eyes.as_mut(),
                calibration.as_ref(),
                record,
                ctx,
            )
        })?;
        successes += o.successes;
        sim_errors += o.sim_errors;
        steps += o.steps;
        per_pair.push(serde_json::json!({
            "task": pair.task, "layout_seed": pair.layout_seed, "episodes": p.episodes,
            "successes": o.successes, "sim_errors": o.sim_errors,
        }));
        let msg = format!("{}/{} pairs, {successes} successes", k + 1, p.pairs.len());
        ctx.report((k + 1) as f64 / p.pairs.len() as f64, &msg, &[]);
    }
    let episodes = p.episodes * p.pairs.len();
    let mut artifacts = Vec::new();
    if let Some((frames, n, success)) = recorded {
        let ferr = |e: safetensors::SafeTensorError| JobError::Fatal(format!("episode: {e}"));
        let view = TensorView::new(
            Dtype::U8,
            vec![n, p.height as usize, p.width as usize, 3],
            &frames,
        )
        .map_err(ferr)?;
        let meta = HashMap::from([
            (
                "format".to_string(),
                "cacti-episode-v1: frames u8 [steps, height, width, 3] (camera 0)".to_string(),
            ),
            ("task".to_string(), p.pairs[0].task.clone()),
            (
                "layout_seed".to_string(),
                p.pairs[0].layout_seed.to_string(),
            ),
            ("variant".to_string(), p.variant.clone()),
            ("split".to_string(), p.split.name().to_string()),
            ("success".to_string(), success.to_string()),
        ]);
        let plain = formats::safetensors_bytes(vec![("frames", view)], meta)
            .map_err(format_err("episode"))?;
        let file = formats::compress(plain, 3).map_err(format_err("episode"))?;
        artifacts.push(("episode".to_string(), file));
    }
    Ok(JobOutput {
        result: serde_json::json!({
            "variant": p.variant, "train_layouts": p.train_layouts, "split": p.split, "episodes": episodes, "successes": successes,
            "success": successes as f64 / episodes as f64, "sim_errors": sim_errors, "steps": steps,
            "pairs": per_pair, "core_seconds": pool.core_seconds(),
        }),
        artifacts,
        metrics: vec![("eval_success".into(), 0, successes as f64 / episodes as f64)],
    })
}

/// Chooses the actions of the live episodes (their indices, every env, their feature rows, how many).
type Act<'a> = dyn FnMut(&[usize], &[Env], &[f32], usize) -> Result<Vec<f32>, JobError> + 'a;

/// The episodes of one pair, in lockstep.
#[allow(clippy::too_many_arguments)]
fn rollouts(
    p: &Params,
    pair_index: usize,
    task: cacti_sim::Task,
    layout_seed: u64,
    act: &mut Act,
    features: &Features,
    mut eyes: Option<&mut Eyes>,
    calibration: Option<&DofCalibration>,
    mut record: Option<&mut Option<(Vec<u8>, usize, bool)>>,
    ctx: &JobCtx,
) -> Result<PairOutcome, JobError> {
    let cfg = EnvConfig {
        action_mode: p.action_mode,
        horizon: p.horizon,
        ..EnvConfig::default()
    };
    let base = mix(&[p.seed, 0xe7a1, pair_index as u64, layout_seed]);
    let mut envs: Vec<Env> = (0..p.episodes)
        .map(|_| Env::new(task, layout_seed, 0, cfg))
        .collect();
    if let Some(eyes) = eyes.as_deref_mut() {
        eyes.renderer
            .set_cameras(render::cameras(envs[0].layout(), p.cameras))
            .map_err(|e| JobError::Fatal(e.to_string()))?;
    }
    let mut obs: Vec<Vec<f64>> = Vec::with_capacity(p.episodes);
    let mut visuals = Vec::with_capacity(p.episodes);
    for (e, env) in envs.iter_mut().enumerate() {
        let s = mix(&[base, e as u64]);
        obs.push(
            env.reset_with(mix(&[s, 1]), &ResetOptions::default())
                .to_vec(),
        );
        visuals.push(if p.randomize_visuals {
            let look = VisualParams::random(mix(&[s, 2]));
            if p.camera_jitter {
                look
            } else {
                look.without_camera_jitter()
            }
        } else {
            VisualParams::canonical()
        });
    }
    // estimated-state: each episode's geometry from its context alone (no other layout fact reaches a policy)
    let geometries = match calibration {
        Some(_) => envs
            .iter()
            .map(|env| ContextGeometry::from_context(task, env.context()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| JobError::Fatal(e.to_string()))?,
        None => Vec::new(),
    };
    // per episode: still running, and whether it ended in a simulator error
    let mut active: Vec<bool> = vec![true; p.episodes];
    // estimated-state: each episode's smoothing of the cameras' estimate (where the policy's calibration has a filter)
    let mut tracks = vec![DofTrack::new(); p.episodes];
    let mut errored = vec![false; p.episodes];
    let mut out = PairOutcome {
        successes: 0,
        sim_errors: 0,
        steps: 0,
    };
    let mut x: Vec<f32> = Vec::new();
    let mut scenes = Vec::with_capacity(p.episodes);
    let mut rec_frames: Vec<u8> = Vec::new();
    let mut rec_n = 0;
    for _t in 0..p.horizon {
        ctx.check()?;
        let live: Vec<usize> = (0..p.episodes).filter(|&e| active[e]).collect();
        if live.is_empty() {
            break;
        }
        x.clear();
        if let Some(eyes) = eyes.as_deref_mut() {
            scenes.clear();
            scenes.extend(live.iter().map(|&e| envs[e].scene()));
            let requests: Vec<FrameRequest> = live
                .iter()
                .enumerate()
                .flat_map(|(i, &e)| {
                    let scene = &scenes[i];
                    let visual = &visuals[e];
                    (0..p.cameras).map(move |camera| FrameRequest {
                        scene,
                        visual,
                        camera,
                    })
                })
                .collect();
            eyes.frames.clear();
            eyes.renderer
                .render_into(&requests, &mut eyes.frames)
                .map_err(|err| JobError::Retryable(err.to_string()))?;
            let n = requests.len();
            let (h, w) = (p.height as usize, p.width as usize);
            if record.is_some() && live.first() == Some(&0) {
                rec_frames.extend_from_slice(&eyes.frames[..h * w * 3]);
                rec_n += 1;
            }
            let dim = eyes.encoder.dim();
            eyes.emb.resize(n * dim, 0.0);
            eyes.encoder
                .embed(&eyes.frames, n, h, w, &mut eyes.emb)
                .map_err(model_err("encoder"))?;
            for (i, &e) in live.iter().enumerate() {
                // a camera policy reads the robot's proprioception of the state, nothing else of it
                let o: Vec<f32> = obs[e][..PROPRIO_DIM].iter().map(|&v| v as f32).collect();
                let c: Vec<f32> = envs[e].context().iter().map(|&v| v as f32).collect();
                let em = &eyes.emb[i * p.cameras * dim..(i + 1) * p.cameras * dim];
                let o = match calibration {
                    // the state rebuilt from the cameras' estimate, the proprioception and the context
                    Some(cal) => cal
                        .rebuild(&geometries[e], em, &o, &c, &mut tracks[e])
                        .map_err(model_err("estimated state"))?
                        .iter()
                        .map(|&v| v as f32)
                        .collect(),
                    None => o,
                };
                features
                    .push_row(Some(em), &o, &c, &mut x)
                    .map_err(model_err("features"))?;
            }
        } else {
            for &e in &live {
                let o: Vec<f32> = obs[e].iter().map(|&v| v as f32).collect();
                let c: Vec<f32> = envs[e].context().iter().map(|&v| v as f32).collect();
                features
                    .push_row(None, &o, &c, &mut x)
                    .map_err(model_err("features"))?;
            }
        }
        let actions = act(&live, &envs, &x, live.len())?;
        let k = actions.len() / live.len();
        let mut stepping: Vec<(usize, &mut Env, &mut Vec<f64>)> = envs
            .iter_mut()
            .zip(obs.iter_mut())
            .enumerate()
            .filter(|(e, _)| active[*e])
            .map(|(e, (env, o))| (e, env, o))
            .collect();
        let results: Vec<(usize, Result<(), ()>)> = stepping
            .par_iter_mut()
            .enumerate()
            .map(|(i, (e, env, o))| {
                let a: Vec<f64> = actions[i * k..(i + 1) * k]
                    .iter()
                    .map(|&v| v as f64)
                    .collect();
                match env.step(&a) {
                    Ok(s) => {
                        o.clear();
                        o.extend_from_slice(&s.observation);
                        (*e, Ok(()))
                    }
                    Err(_) => (*e, Err(())),
                }
            })
            .collect();
        drop(stepping);
        out.steps += results.len();
        for (e, r) in results {
            if r.is_err() {
                errored[e] = true;
                active[e] = false;
            } else if envs[e].success() || envs[e].t() >= p.horizon {
                active[e] = false;
            }
        }
    }
    for e in 0..p.episodes {
        if errored[e] {
            out.sim_errors += 1;
        } else if envs[e].success() {
            out.successes += 1;
        }
    }
    if let Some(slot) = record.as_deref_mut()
        && rec_n > 0
    {
        *slot = Some((rec_frames, rec_n, !errored[0] && envs[0].success()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cacti_sim::scripted::ScriptedExpert;

    /// A known policy (the scripted expert) rolled out by the eval loop: successes counted by the reference rule
    /// agree with the same episodes run one by one to the horizon.
    #[test]
    fn eval_counts_a_scripted_experts_successes_by_the_rule() {
        let p: Params = serde_json::from_value(serde_json::json!({
            "variant": "scripted", "train_layouts": 1, "split": "train",
            "pairs": [{"task": "sdoor_open", "layout_seed": 0}], "episodes": 4, "seed": 3,
            "width": 32, "height": 32, "cameras": 1, "horizon": 50, "action_mode": "JointVelocity",
            "randomize_visuals": false, "record": false,
        }))
        .unwrap();
        let task = super::super::expert::parse_task("sdoor_open").unwrap();
        let features = Features::State {
            obs_dim: cacti_sim::OBS_DIM,
            context_dim: cacti_sim::CONTEXT_DIM,
        };
        let mut experts: Vec<Option<ScriptedExpert>> = (0..p.episodes).map(|_| None).collect();
        let mut act = |live: &[usize], envs: &[Env], _: &[f32], _: usize| {
            let mut out = Vec::new();
            for &e in live {
                let x = experts[e].get_or_insert_with(|| ScriptedExpert::new(&envs[e]));
                out.extend(x.act(&envs[e]).iter().map(|&v| v as f32));
            }
            Ok(out)
        };
        let o = rollouts(
            &p,
            0,
            task,
            0,
            &mut act,
            &features,
            None,
            None,
            None,
            &JobCtx::default(),
        )
        .unwrap();
        // the same episodes, one at a time, to the horizon
        let base = mix(&[p.seed, 0xe7a1, 0, 0]);
        let mut expected = 0;
        for e in 0..p.episodes {
            let s = mix(&[base, e as u64]);
            let mut env = Env::new(task, 0, 0, EnvConfig::default());
            env.reset_with(mix(&[s, 1]), &ResetOptions::default());
            let mut x = ScriptedExpert::new(&env);
            for _ in 0..p.horizon {
                let a = x.act(&env);
                env.step(&a).unwrap();
            }
            expected += usize::from(env.success());
        }
        assert_eq!(o.successes, expected);
        assert_eq!(o.sim_errors, 0);
        assert!(
            expected >= 3,
            "the scripted expert solves sdoor_open: {expected}/4"
        );
        assert!(
            o.steps < p.episodes * p.horizon,
            "successful episodes stop early"
        );
    }
}
