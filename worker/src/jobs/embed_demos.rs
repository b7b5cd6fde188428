//! `embed_demos` (stage 3 on recorded data): every demo file of one import or augmentation job through one frozen
//! encoder. The training episodes (`demo-*`) become the `embeddings` shard the policies learn from, the held-out
//! ones (`heldout-*`) the `held_out` shard the offline evaluation reads; each holds the episodes' embeddings,
//! states, actions and a one-hot task context, in the tensors `train_bc` reads of a simulated embedding shard.

use super::embed::{embed_frames, stored};
use super::support::{JobPool, format_err, load_encoder, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::artifacts::InputFile;
use crate::error::JobError;
use cacti_core::formats::{self, Tensors};
use cacti_core::params::{DEMO_PREFIX, EmbedDemosParams, HELD_OUT_PREFIX};
use safetensors::tensor::{Dtype, TensorView};

pub const RECORDED_FORMAT: &str = "cacti-recorded-embed-v1: embeddings [steps, cameras, dim] (f16 or f32); states \
f32 [steps, state]; actions f32 [steps, action]; episode u32 [steps]; context f32 [episodes, tasks] (the task, \
one-hot); task u32 [episodes]; solved u8 [steps] (every step of a demonstration counts)";

fn fatal(m: impl Into<String>) -> JobError {
    JobError::Fatal(m.into())
}

/// The episodes of one split, as they are embedded.
#[derive(Default)]
struct Split {
    emb: Vec<f32>,
    states: Vec<f32>,
    actions: Vec<f32>,
    episode: Vec<u32>,
    task: Vec<u32>,
    sources: Vec<String>,
    /// (cameras, state, action) of the first episode: every other must match.
    dims: Option<(usize, usize, usize)>,
}

impl Split {
    fn steps(&self) -> usize {
        self.episode.len()
    }
}

/// One demo file: its frames embedded, its rows appended to `split`. Returns its task list (JSON).
fn add_demo(
    p: &EmbedDemosParams,
    (name, encoder): (&str, &cacti_models::encoder::Encoder),
    f: &InputFile,
    split: &mut Split,
    (ctx, span): (&JobCtx, std::ops::Range<f64>),
) -> Result<String, JobError> {
    let bytes = read(f)?;
    let plain = formats::decompress(&bytes).map_err(format_err("demo"))?;
    let t = Tensors::parse(&plain).map_err(format_err("demo"))?;
    let (shape, images) = t.u8("images").map_err(format_err("demo"))?;
    let [steps, cams, h, w, 3] = shape[..] else {
        return Err(fatal(format!(
            "demo `{}`: images have shape {shape:?}, expected [steps, cameras, height, width, 3]",
            f.name
        )));
    };
    if let Some(r) = p.resolution
        && (h, w) != (r, r)
    {
        return Err(fatal(format!(
            "demo `{}` has {w}x{h} frames; encoder `{name}` was trained on {r} px crops and is applied to frames as \
             it was trained: set its `resolution` to the dataset's frame side (or resize the frames)",
            f.name
        )));
    }
    let (sshape, states) = t.f32("states").map_err(format_err("demo"))?;
    let (ashape, actions) = t.f32("actions").map_err(format_err("demo"))?;
    let (&[s0, sd], &[a0, ad]) = (&sshape[..], &ashape[..]) else {
        return Err(fatal(format!(
            "demo `{}`: states {sshape:?} and actions {ashape:?} are not [steps, n]",
            f.name
        )));
    };
    if s0 != steps || a0 != steps || steps == 0 {
        return Err(fatal(format!(
            "demo `{}`: {steps} frames, {s0} states and {a0} actions",
            f.name
        )));
    }
    match split.dims {
        Some(d) if d != (cams, sd, ad) => {
            return Err(fatal(format!(
                "demo `{}` has {cams} cameras, {sd} state and {ad} action values; the first demo has {} cameras, {} \
                 and {}",
                f.name, d.0, d.1, d.2
            )));
        }
        _ => split.dims = Some((cams, sd, ad)),
    }
    let meta = t.metadata();
    let task: u32 = meta
        .get("task_index")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let tasks = meta
        .get("tasks")
        .cloned()
        .unwrap_or_else(|| "[\"\"]".into());
    let emb = embed_frames(
        (name, encoder),
        images,
        steps * cams,
        (h, w),
        p.batch,
        ctx,
        span,
    )?;
    let e = split.task.len() as u32;
    split.emb.extend_from_slice(&emb);
    split.states.extend_from_slice(&states);
    split.actions.extend_from_slice(&actions);
    split.episode.extend(std::iter::repeat_n(e, steps));
    split.task.push(task);
    split.sources.push(f.name.clone());
    Ok(tasks)
}

/// The split as an embedding shard (compressed safetensors).
fn write_split(
    p: &EmbedDemosParams,
    s: &Split,
    (dim, tasks): (usize, &[String]),
    meta: &[(&str, String)],
) -> Result<Vec<u8>, JobError> {
    let (cams, sd, ad) = s.dims.unwrap_or_default();
    let steps = s.steps();
    let episodes = s.task.len();
    let mut context = vec![0f32; episodes * tasks.len()];
    for (e, &t) in s.task.iter().enumerate() {
        context[e * tasks.len() + t as usize] = 1.0;
    }
    let (emb_dtype, emb) = stored(&s.emb, p.dtype);
    let (states, actions, context, episode, task) = (
        formats::f32_bytes(&s.states),
        formats::f32_bytes(&s.actions),
        formats::f32_bytes(&context),
        s.episode
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
        s.task
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    let solved = vec![1u8; steps];
    let ferr = |e: safetensors::SafeTensorError| fatal(format!("recorded embedding shard: {e}"));
    let view = |name: &str, dtype, shape: Vec<usize>, data| {
        TensorView::new(dtype, shape, data)
            .map(|v| (name.to_string(), v))
            .map_err(ferr)
    };
    let views = vec![
        view("embeddings", emb_dtype, vec![steps, cams, dim], &emb)?,
        view("states", Dtype::F32, vec![steps, sd], &states)?,
        view("actions", Dtype::F32, vec![steps, ad], &actions)?,
        view("episode", Dtype::U32, vec![steps], &episode)?,
        view("context", Dtype::F32, vec![episodes, tasks.len()], &context)?,
        view("task", Dtype::U32, vec![episodes], &task)?,
        view("solved", Dtype::U8, vec![steps], &solved)?,
    ];
    let mut m: Vec<(&str, String)> = meta.to_vec();
    m.push((
        "sources",
        serde_json::to_string(&s.sources).unwrap_or_default(),
    ));
    let plain =
        formats::safetensors_bytes(views, m).map_err(format_err("recorded embedding shard"))?;
    formats::compress(plain, p.zstd_level).map_err(format_err("recorded embedding shard"))
}

pub fn run(p: &EmbedDemosParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let pool = JobPool::new(input, "embed")?;
    let encoder = load_encoder(&p.encoder, input.inputs)?;
    let mut demos: Vec<&InputFile> = input
        .inputs
        .iter()
        .filter(|f| f.name.starts_with(DEMO_PREFIX) || f.name.starts_with(HELD_OUT_PREFIX))
        .collect();
    demos.sort_by(|a, b| a.name.cmp(&b.name));
    if demos.is_empty() {
        return Err(fatal(format!(
            "embed_demos: job {} of stage `{}` made no demo files (`{DEMO_PREFIX}*` or `{HELD_OUT_PREFIX}*`)",
            p.index, p.from
        )));
    }
    let started = std::time::Instant::now();
    let (mut train, mut held_out) = (Split::default(), Split::default());
    let mut tasks: Option<String> = None;
    let n = demos.len() as f64;
    for (k, f) in demos.iter().enumerate() {
        ctx.check()?;
        let split = if f.name.starts_with(HELD_OUT_PREFIX) {
            &mut held_out
        } else {
            &mut train
        };
        let span = k as f64 / n..(k + 1) as f64 / n;
        let t = pool.install(|| add_demo(p, (&p.encoder.name, &encoder), f, split, (ctx, span)))?;
        match &tasks {
            Some(first) if *first != t => {
                return Err(fatal(format!(
                    "demo `{}` lists the tasks {t}, the first demo {first}: one dataset's episodes are embedded together",
                    f.name
                )));
            }
            _ => tasks = Some(t),
        }
    }
    let tasks: Vec<String> = serde_json::from_str(tasks.as_deref().unwrap_or("[]"))
        .map_err(|e| fatal(format!("demo metadata `tasks`: {e}")))?;
    let n_tasks = tasks.len().max(1);
    if let Some(&t) = train
        .task
        .iter()
        .chain(&held_out.task)
        .find(|&&t| t as usize >= n_tasks)
    {
        return Err(fatal(format!(
            "a demo names task {t} of a dataset of {n_tasks} tasks"
        )));
    }
    let tasks: Vec<String> = (0..n_tasks)
        .map(|i| tasks.get(i).cloned().unwrap_or_default())
        .collect();
    let dim = encoder.dim();
    let meta = [
        ("format", RECORDED_FORMAT.to_string()),
        ("recorded", "true".to_string()),
        ("tasks", serde_json::to_string(&tasks).unwrap_or_default()),
        ("encoder", p.encoder.name.clone()),
        ("encoder_arch", encoder.arch().name().to_string()),
        ("encoder_weights_sha256", encoder.weights_hash()),
        ("from", format!("{}#{}", p.from, p.index)),
    ];
    let mut artifacts = Vec::new();
    for (name, s) in [("embeddings", &train), ("held_out", &held_out)] {
        if s.steps() > 0 {
            artifacts.push((name.to_string(), write_split(p, s, (dim, &tasks), &meta)?));
        }
    }
    let frames = (train.emb.len() + held_out.emb.len()) / dim.max(1);
    let fps = frames as f64 / started.elapsed().as_secs_f64().max(1e-9);
    Ok(JobOutput {
        result: serde_json::json!({
            "encoder": p.encoder.name, "arch": encoder.arch().name(), "weights_sha256": encoder.weights_hash(),
            "from": p.from, "index": p.index, "dim": dim, "frames": frames, "frames_per_s": fps,
            "episodes": train.task.len(), "held_out_episodes": held_out.task.len(),
            "steps": train.steps(), "held_out_steps": held_out.steps(), "tasks": tasks,
            "core_seconds": pool.core_seconds(),
        }),
        artifacts,
        metrics: vec![("frames_per_s".into(), 0, fps)],
    })
}
