//! `render` (stage 2, Augment): replays one accepted expert closed-loop in randomized scenes, for a shard of
//! episodes, and records per step the images of every camera, the robot and object state, the expert's clean
//! action, the executed (noisy) action and the solved flag, plus each episode's context and seeds.
//!
//! The shard is one safetensors file (a well-kept, zero-copy format; see `SHARD_FORMAT` for its tensors),
//! compressed as one zstd frame unless the campaign says `zstd_level = 0`. Readers tell the two apart by the
//! zstd magic number; `zstd -d shard` gives the plain safetensors file back.

// seed derivation and action noise: `cacti_sim::rng`'s (the streams the shards were always drawn from)
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::formats::SHARD_FORMAT;
use cacti_sim::render::{FrameRequest, RenderConfig, Renderer, VisualParams};
use cacti_sim::rng::{MixGauss as Gauss, mix_pair as mix};
use cacti_sim::{Env, EnvConfig, Layout, OBS_DIM, ResetOptions, Task};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;

pub use cacti_core::params::{ExpertView, LookChange, RenderParams};

/// Offset of the object DoFs in the observation (after 9 joint positions and 9 velocities).
const OBS_OBJECT_DOFS: usize = 18;

/// A shard file as written: compressed at `level` (0: as is).
pub fn encode_shard(plain: Vec<u8>, level: i32) -> Result<Vec<u8>, JobError> {
    if level == 0 {
        return Ok(plain);
    }
    zstd::bulk::compress(&plain, level).map_err(|e| JobError::Fatal(format!("shard zstd: {e}")))
}

fn bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn run(p: &RenderParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    if !(1..=cacti_sim::render::MAX_CAMERAS).contains(&p.cameras) {
        return Err(JobError::Fatal(format!(
            "render: {} cameras (a rig has 1 to {})",
            p.cameras,
            cacti_sim::render::MAX_CAMERAS
        )));
    }
    let task = super::expert::parse_task(&p.task)?;
    let policy_file = input
        .inputs
        .iter()
        .find(|f| f.name == "policy")
        .ok_or_else(|| {
            JobError::Fatal("render needs the expert's `policy` artifact as input".into())
        })?;
    let bytes = std::fs::read(&policy_file.path)
        .map_err(|e| JobError::Retryable(format!("policy: {e}")))?;
    let policy =
        cacti_models::load_policy(&bytes).map_err(|e| JobError::Fatal(format!("policy: {e}")))?;
    let cameras = cacti_sim::render::cameras(&Layout::from_seed(p.layout_seed), p.cameras);
    let mut renderer = Renderer::new(RenderConfig {
        width: p.width,
        height: p.height,
        cameras: cameras.clone(),
        // one submission per episode
        batch: (p.horizon * cameras.len()).min(256),
    })
    .map_err(|e| JobError::Fatal(e.to_string()))?;
    let mut expert = |obs: &[f64]| policy.act(obs);
    let shard = render_shard(task, p, &mut expert, &mut renderer, ctx)?;
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), SHARD_FORMAT.to_string());
    meta.insert("task".to_string(), p.task.clone());
    meta.insert("layout_seed".to_string(), p.layout_seed.to_string());
    meta.insert("shard".to_string(), p.shard.to_string());
    meta.insert("adapter".to_string(), renderer.adapter().to_string());
    let plain = shard.serialize(meta)?;
    let raw_bytes = plain.len();
    let file = encode_shard(plain, p.zstd_level)?;
    let frames = shard.steps * cameras.len();
    Ok(JobOutput {
        result: serde_json::json!({
            "task": p.task, "layout_seed": p.layout_seed, "shard": p.shard, "episodes": p.episodes, "steps": shard.steps,
            "frames": frames, "bytes": file.len(), "bytes_per_frame": file.len() as f64 / frames.max(1) as f64,
            "raw_bytes": raw_bytes, "zstd_level": p.zstd_level,
            "expert_success": shard.successes as f64 / p.episodes.max(1) as f64, "adapter": renderer.adapter(),
        }),
        artifacts: vec![("shard".into(), file)],
        metrics: vec![(
            "expert_success".into(),
            0,
            shard.successes as f64 / p.episodes.max(1) as f64,
        )],
    })
}

/// The recorded episodes of one shard, as flat arrays.
pub struct Shard {
    pub steps: usize,
    pub cameras: usize,
    pub width: u32,
    pub height: u32,
    pub act_dim: usize,
    pub images: Vec<u8>,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    pub executed: Vec<f32>,
    pub solved: Vec<u8>,
    pub episode: Vec<u32>,
    pub context: Vec<f32>,
    pub seeds: Vec<u64>,
    pub successes: usize,
    /// Frames of the steps `alt_steps` under a second look, [pairs, cameras, h, w, 3].
    pub images_alt: Vec<u8>,
    pub alt_steps: Vec<u32>,
}

impl Shard {
    pub fn serialize(&self, meta: HashMap<String, String>) -> Result<Vec<u8>, JobError> {
        let e = |x: safetensors::SafeTensorError| JobError::Fatal(format!("shard: {x}"));
        let n = self.steps;
        let episodes = self.context.len() / cacti_sim::CONTEXT_DIM;
        let (states, actions, executed, context) = (
            bytes_f32(&self.states),
            bytes_f32(&self.actions),
            bytes_f32(&self.executed),
            bytes_f32(&self.context),
        );
        let episode: Vec<u8> = self.episode.iter().flat_map(|x| x.to_le_bytes()).collect();
        let seeds: Vec<u8> = self.seeds.iter().flat_map(|x| x.to_le_bytes()).collect();
        let views = vec![
            (
                "images",
                TensorView::new(
                    Dtype::U8,
                    vec![
                        n,
                        self.cameras,
                        self.height as usize,
                        self.width as usize,
                        3,
                    ],
                    &self.images,
                )
                .map_err(e)?,
            ),
            (
                "states",
                TensorView::new(Dtype::F32, vec![n, OBS_DIM], &states).map_err(e)?,
            ),
            (
                "actions",
                TensorView::new(Dtype::F32, vec![n, self.act_dim], &actions).map_err(e)?,
            ),
            (
                "executed",
                TensorView::new(Dtype::F32, vec![n, self.act_dim], &executed).map_err(e)?,
            ),
            (
                "solved",
                TensorView::new(Dtype::U8, vec![n], &self.solved).map_err(e)?,
            ),
            (
                "episode",
                TensorView::new(Dtype::U32, vec![n], &episode).map_err(e)?,
            ),
            (
                "context",
                TensorView::new(Dtype::F32, vec![episodes, cacti_sim::CONTEXT_DIM], &context)
                    .map_err(e)?,
            ),
            (
                "seeds",
                TensorView::new(Dtype::U64, vec![episodes, 3], &seeds).map_err(e)?,
            ),
        ];
        let alt_steps: Vec<u8> = self
            .alt_steps
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let mut views = views;
        if !self.alt_steps.is_empty() {
            let pairs = self.alt_steps.len();
            views.push((
                "images_alt",
                TensorView::new(
                    Dtype::U8,
                    vec![
                        pairs,
                        self.cameras,
                        self.height as usize,
                        self.width as usize,
                        3,
                    ],
                    &self.images_alt,
                )
                .map_err(e)?,
            ));
            views.push((
                "alt_steps",
                TensorView::new(Dtype::U32, vec![pairs], &alt_steps).map_err(e)?,
            ));
        }
        cacti_core::formats::safetensors_bytes(views, meta)
            .map_err(super::support::format_err("shard"))
    }
}

/// Rolls the expert out with action noise in randomized scenes and renders every step from every camera.
pub fn render_shard(
    task: Task,
    p: &RenderParams,
    expert: &mut dyn FnMut(&[f64]) -> Vec<f64>,
    renderer: &mut Renderer,
    ctx: &JobCtx,
) -> Result<Shard, JobError> {
    let cams = renderer.config().cameras.len();
    // a random look moves the cameras only where the campaign asks for it
    let jitter = |v: VisualParams| {
        if p.camera_jitter {
            v
        } else {
            v.without_camera_jitter()
        }
    };
    let env_cfg = EnvConfig {
        action_mode: p.action_mode,
        horizon: p.horizon,
        ..EnvConfig::default()
    };
    let mut env = Env::new(task, p.layout_seed, 0, env_cfg);
    let act_dim = env.action_dim();
    let mut s = Shard {
        steps: 0,
        cameras: cams,
        width: p.width,
        height: p.height,
        act_dim,
        images: Vec::new(),
        states: Vec::new(),
        actions: Vec::new(),
        executed: Vec::new(),
        solved: Vec::new(),
        episode: Vec::new(),
        context: Vec::new(),
        seeds: Vec::new(),
        successes: 0,
        images_alt: Vec::new(),
        alt_steps: Vec::new(),
    };
    let mut scenes = Vec::with_capacity(p.horizon);
    let mut step_looks: Vec<VisualParams> = Vec::new();
    for e in 0..p.episodes {
        ctx.check()?;
        let base = mix(p.seed, mix(p.shard, e as u64));
        let (episode_seed, visual_seed, semantic_seed) = (mix(base, 1), mix(base, 2), mix(base, 3));
        let visual = if p.visual {
            jitter(VisualParams::random(visual_seed))
        } else {
            VisualParams::canonical()
        };
        let opts = if p.semantic {
            ResetOptions::semantic_random(task, semantic_seed, p.max_random_joints)
        } else {
            ResetOptions::default()
        };
        // the start of every joint in the nominal arrangement, for the expert's view
        let nominal: Option<Vec<f64>> = (p.expert_view == ExpertView::Nominal
            && opts.joints.iter().any(Option::is_some))
        .then(|| {
            env.reset_with(episode_seed, &ResetOptions::default())[OBS_OBJECT_DOFS..].to_vec()
        });
        let mut obs = env.reset_with(episode_seed, &opts);
        s.context.extend(env.context().iter().map(|&x| x as f32));
        s.seeds.extend([episode_seed, visual_seed, semantic_seed]);
        let mut noise = Gauss(mix(base, 4));
        scenes.clear();
        for _ in 0..p.horizon {
            scenes.push(env.scene());
            let clean = match &nominal {
                Some(n) => {
                    let mut view = obs;
                    for (j, moved) in opts.joints.iter().enumerate() {
                        if moved.is_some() {
                            view[OBS_OBJECT_DOFS + j] = n[j];
                        }
                    }
                    expert(&view)
                }
                None => expert(&obs),
            };
            let noisy: Vec<f64> = clean
                .iter()
                .map(|a| (a + p.action_noise * noise.next()).clamp(-1.0, 1.0))
                .collect();
            s.states.extend(obs.iter().map(|&x| x as f32));
            s.actions.extend(clean.iter().map(|&x| x as f32));
            s.executed.extend(noisy.iter().map(|&x| x as f32));
            s.episode.push(e as u32);
            let step = env
                .step(&noisy)
                .map_err(|err| JobError::Retryable(format!("simulator: {err}")))?;
            s.solved.push(u8::from(step.solved));
            obs = step.observation;
            s.steps += 1;
        }
        if env.success() {
            s.successes += 1;
        }
        step_looks.clear();
        if p.visual && p.look_change == LookChange::Step {
            step_looks.extend(
                (0..scenes.len()).map(|t| jitter(VisualParams::random(mix(visual_seed, t as u64)))),
            );
        }
        let look_at = |t: usize| step_looks.get(t).unwrap_or(&visual);
        let requests: Vec<FrameRequest> = scenes
            .iter()
            .enumerate()
            .flat_map(|(t, sc)| (0..cams).map(move |c| (t, sc, c)))
            .map(|(t, scene, camera)| FrameRequest {
                scene,
                visual: look_at(t),
                camera,
            })
            .collect();
        renderer
            .render_into(&requests, &mut s.images)
            .map_err(|err| JobError::Retryable(err.to_string()))?;
        let pairs = if p.visual {
            p.look_pairs.min(scenes.len())
        } else {
            0
        };
        if pairs > 0 {
            let second = jitter(VisualParams::random(mix(base, 5)));
            let first_step = s.steps - scenes.len();
            let picked: Vec<usize> = (0..pairs).map(|i| i * scenes.len() / pairs).collect();
            let requests: Vec<FrameRequest> = picked
                .iter()
                .flat_map(|&t| (0..cams).map(move |c| (t, c)))
                .map(|(t, camera)| FrameRequest {
                    scene: &scenes[t],
                    visual: &second,
                    camera,
                })
                .collect();
            renderer
                .render_into(&requests, &mut s.images_alt)
                .map_err(|err| JobError::Retryable(err.to_string()))?;
            s.alt_steps
                .extend(picked.iter().map(|&t| (first_step + t) as u32));
        }
        ctx.report((e + 1) as f64 / p.episodes as f64, "rendering", &[]);
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shard(look_change: LookChange) -> Shard {
        let p = RenderParams {
            task: "knob1_on".into(),
            layout_seed: 3,
            shard: 0,
            episodes: 1,
            horizon: 4,
            width: 32,
            height: 32,
            cameras: 1,
            visual: true,
            semantic: false,
            max_random_joints: 0,
            action_noise: 0.0,
            action_mode: cacti_core::ActionMode::JointVelocity,
            seed: 7,
            zstd_level: 0,
            expert_view: ExpertView::Full,
            look_pairs: 0,
            look_change,
            camera_jitter: true,
        };
        let mut renderer = Renderer::new(RenderConfig {
            width: 32,
            height: 32,
            cameras: cacti_sim::render::default_cameras()
                .into_iter()
                .take(1)
                .collect(),
            batch: 4,
        })
        .unwrap();
        let task = crate::jobs::expert::parse_task(&p.task).unwrap();
        let mut still = |_: &[f64]| vec![0.0; p.action_mode.dim()];
        render_shard(task, &p, &mut still, &mut renderer, &JobCtx::default()).unwrap()
    }

    /// Mean absolute difference of the pixels of each step against the next one.
    fn step_changes(s: &Shard) -> Vec<f64> {
        let f = (s.width * s.height * 3) as usize * s.cameras;
        s.images
            .chunks_exact(f)
            .collect::<Vec<_>>()
            .windows(2)
            .map(|w| {
                let d: u64 = w[0]
                    .iter()
                    .zip(w[1])
                    .map(|(a, b)| a.abs_diff(*b) as u64)
                    .sum();
                d as f64 / f as f64
            })
            .collect()
    }

    #[test]
    fn step_looks_change_every_frame_and_keep_the_physics() {
        let episode = shard(LookChange::Episode);
        let step = shard(LookChange::Step);
        // the robot holds still (after the first step's settling): under one look consecutive frames barely
        // differ, under a look per step they do
        let (calm, busy) = (step_changes(&episode), step_changes(&step));
        assert!(calm[1..].iter().all(|&d| d < 1.0), "{calm:?}");
        assert!(busy.iter().all(|&d| d > 8.0), "{busy:?} against {calm:?}");
        // the looks are all the render changes: the same states, actions and seeds, and it is reproducible
        assert_eq!(episode.states, step.states);
        assert_eq!(episode.seeds, step.seeds);
        assert_eq!(step.images, shard(LookChange::Step).images);
    }
}
