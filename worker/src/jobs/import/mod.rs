//! `import_demos` (stage 1 from recorded data): a LeRobot v3.0 dataset's episodes as stage-1 artifacts. The keys
//! the campaign names are checked against `meta/info.json` (a missing key, a video feature or a non-vector state
//! fails the job, permanently); then the data files are read in LeRobot's order, one episode at a time, and each
//! episode is checked (its length against `meta/episodes`, every frame's image decoded to the feature's shape,
//! state and action of the feature's length and finite). A bad episode is refused with its index, field and
//! frame, the rest are written as `demo-NNNNNN` artifacts (`cacti-demo-v1`: images, states, actions) whose
//! metadata name the source file and its sha256, the task and the dataset's task list. Every `held_out_every`-th
//! accepted episode of each task is written as `heldout-NNNNNN` instead: the offline evaluation's episodes.

mod columns;
mod source;

use crate::error::JobError;
use crate::jobs::{JobCtx, JobInput, JobOutput};
use arrow_array::RecordBatch;
use cacti_core::formats;
use cacti_core::params::{DEMO_PREFIX, HELD_OUT_PREFIX, ImportDemosParams};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use safetensors::tensor::{Dtype, TensorView};
use serde_json::{Value, json};
use source::Source;
use std::collections::BTreeMap;

pub const DEMO_FORMAT: &str = "cacti-demo-v1: images u8 [steps, cameras, height, width, 3] (cameras in the order of the \
metadata's `cameras`); states f32 [steps, state]; actions f32 [steps, action]";

/// Most refusals listed in a result (the count is always complete).
const MAX_LISTED: usize = 100;

fn fatal(m: impl Into<String>) -> JobError {
    JobError::Fatal(m.into())
}

/// What the campaign's keys are in the dataset.
struct Features {
    /// (campaign name, dataset key, [h, w, 3])
    cameras: Vec<(String, String, [usize; 3])>,
    state: (String, usize),
    action: (String, usize),
}

fn shape(info: &Value, key: &str) -> Vec<usize> {
    info["features"][key]["shape"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_u64().map(|v| v as usize))
                .collect()
        })
        .unwrap_or_default()
}

/// The keys checked against `info.json`: every one present, cameras images, state and action float vectors.
fn features(p: &ImportDemosParams, info: &Value) -> Result<Features, JobError> {
    let known: Vec<&str> = info["features"]
        .as_object()
        .map(|m| m.keys().map(String::as_str).collect())
        .unwrap_or_default();
    let dtype = |key: &str| -> Result<String, JobError> {
        info["features"][key]["dtype"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| {
                fatal(format!(
                    "key `{key}` is not a feature of the dataset (its features: {})",
                    known.join(", ")
                ))
            })
    };
    let mut cameras = Vec::new();
    for (name, key) in &p.keys.cameras {
        match dtype(key)?.as_str() {
            "image" => {}
            "video" => {
                return Err(fatal(format!(
                    "camera `{name}` = `{key}` is a video feature: only image features (frames stored in the parquet \
                     files) are read; re-encode the dataset with images"
                )));
            }
            other => {
                return Err(fatal(format!(
                    "camera `{name}` = `{key}` is of dtype {other}, not image"
                )));
            }
        }
        let s = shape(info, key);
        let [h, w, 3] = s[..] else {
            return Err(fatal(format!(
                "camera `{key}` has shape {s:?}, expected [height, width, 3]"
            )));
        };
        cameras.push((name.clone(), key.clone(), [h, w, 3]));
    }
    let vector = |what: &str, key: &str| -> Result<(String, usize), JobError> {
        let d = dtype(key)?;
        let s = shape(info, key);
        match (d.as_str(), &s[..]) {
            ("float32" | "float64", [n]) => Ok((key.to_string(), *n)),
            _ => Err(fatal(format!(
                "{what} `{key}` is {d} of shape {s:?}: a float vector (shape [n]) is read"
            ))),
        }
    };
    Ok(Features {
        cameras,
        state: vector("state", &p.keys.state)?,
        action: vector("action", &p.keys.action)?,
    })
}

/// One episode as it is read, frame by frame; `refused` holds its first problem.
struct Pending {
    index: i64,
    file: String,
    sha256: String,
    images: Vec<u8>,
    states: Vec<f32>,
    actions: Vec<f32>,
    frames: usize,
    task_index: i64,
    refused: Option<(String, String)>,
}

impl Pending {
    fn refuse(&mut self, field: &str, why: String) {
        if self.refused.is_none() {
            self.refused = Some((field.to_string(), why));
        }
    }
}

fn read_frame(f: &Features, b: &RecordBatch, row: usize, ep: &mut Pending) {
    let frame = ep.frames;
    for (_, key, [h, w, _]) in &f.cameras {
        let Some(col) = b.column_by_name(key) else {
            return ep.refuse(key, "the column is missing from the data file".into());
        };
        match columns::image_bytes(col, row).and_then(columns::decode_png) {
            Ok((ih, iw, px)) if (ih, iw) == (*h, *w) => ep.images.extend_from_slice(&px),
            Ok((ih, iw, _)) => {
                return ep.refuse(
                    key,
                    format!("frame {frame} is {iw}x{ih}, info.json says {w}x{h}"),
                );
            }
            Err(e) => return ep.refuse(key, format!("frame {frame} {e}")),
        }
    }
    for (key, n, is_state) in [
        (&f.state.0, f.state.1, true),
        (&f.action.0, f.action.1, false),
    ] {
        let what = if is_state { "state" } else { "action" };
        let Some(col) = b.column_by_name(key) else {
            return ep.refuse(key, "the column is missing from the data file".into());
        };
        match columns::floats(col, row) {
            Ok(v) if v.len() != n => {
                return ep.refuse(
                    key,
                    format!("frame {frame} has {} values, info.json says {n}", v.len()),
                );
            }
            Ok(v) => {
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return ep.refuse(key, format!("frame {frame}: {what} value {i} is {}", v[i]));
                }
                if is_state {
                    ep.states.extend_from_slice(&v);
                } else {
                    ep.actions.extend_from_slice(&v);
                }
            }
            Err(e) => return ep.refuse(key, format!("frame {frame} {e}")),
        }
    }
}

/// An accepted episode as its artifact.
fn write_demo(
    f: &Features,
    ep: &Pending,
    (task, tasks_json): (&str, &str),
    split: &str,
    fps: u64,
) -> Result<Vec<u8>, JobError> {
    let cams = f.cameras.len();
    let [h, w, _] = f.cameras[0].2;
    let ferr = |e: safetensors::SafeTensorError| fatal(format!("demo artifact: {e}"));
    let (states, actions) = (
        formats::f32_bytes(&ep.states),
        formats::f32_bytes(&ep.actions),
    );
    let same_size = f.cameras.iter().all(|c| c.2 == f.cameras[0].2);
    if !same_size {
        return Err(fatal(
            "the cameras differ in size: one size for every camera is read".to_string(),
        ));
    }
    let views = vec![
        (
            "images".to_string(),
            TensorView::new(Dtype::U8, vec![ep.frames, cams, h, w, 3], &ep.images).map_err(ferr)?,
        ),
        (
            "states".to_string(),
            TensorView::new(Dtype::F32, vec![ep.frames, f.state.1], &states).map_err(ferr)?,
        ),
        (
            "actions".to_string(),
            TensorView::new(Dtype::F32, vec![ep.frames, f.action.1], &actions).map_err(ferr)?,
        ),
    ];
    let names: Vec<&str> = f.cameras.iter().map(|c| c.0.as_str()).collect();
    let meta = [
        ("format", DEMO_FORMAT.to_string()),
        ("task", task.to_string()),
        ("task_index", ep.task_index.to_string()),
        ("tasks", tasks_json.to_string()),
        ("split", split.to_string()),
        ("source_file", ep.file.clone()),
        ("source_sha256", ep.sha256.clone()),
        ("source_episode_index", ep.index.to_string()),
        ("fps", fps.to_string()),
        ("cameras", names.join(",")),
    ];
    let plain = formats::safetensors_bytes(views, meta).map_err(|e| fatal(e.to_string()))?;
    formats::compress(plain, 3).map_err(|e| fatal(e.to_string()))
}

/// Reads a small parquet table (tasks, episodes) whole.
fn read_table(src: &Source, rel: &str) -> Result<Vec<RecordBatch>, JobError> {
    let bytes = src.read(rel)?.ok_or_else(|| {
        fatal(format!(
            "{} is missing: not a LeRobot v3.0 dataset",
            src.name(rel)
        ))
    })?;
    let r = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::from(bytes))
        .and_then(|b| b.build())
        .map_err(|e| fatal(format!("{}: {e}", src.name(rel))))?;
    r.collect::<Result<Vec<_>, _>>()
        .map_err(|e| fatal(format!("{}: {e}", src.name(rel))))
}

/// `task_index -> task` from `meta/tasks.parquet`.
fn tasks(src: &Source) -> Result<BTreeMap<i64, String>, JobError> {
    let mut out = BTreeMap::new();
    for b in read_table(src, "meta/tasks.parquet")? {
        let (Some(ix), Some(task)) = (b.column_by_name("task_index"), b.column_by_name("task"))
        else {
            return Err(fatal(
                "meta/tasks.parquet lacks its `task_index` or `task` column",
            ));
        };
        let ix =
            columns::ints(ix).map_err(|e| fatal(format!("meta/tasks.parquet task_index {e}")))?;
        let task = arrow_array::cast::AsArray::as_string_opt::<i32>(task.as_ref())
            .ok_or_else(|| fatal("meta/tasks.parquet `task` is not text"))?;
        for (i, t) in ix.iter().zip(task.iter()) {
            out.insert(*i, t.unwrap_or_default().to_string());
        }
    }
    Ok(out)
}

/// `episode_index -> length` from `meta/episodes/*/*.parquet`.
fn lengths(src: &Source) -> Result<BTreeMap<i64, i64>, JobError> {
    let mut out = BTreeMap::new();
    for rel in src.parquet_files("meta/episodes")? {
        for b in read_table(src, &rel)? {
            let (Some(e), Some(l)) = (
                b.column_by_name("episode_index"),
                b.column_by_name("length"),
            ) else {
                return Err(fatal(format!(
                    "{rel} lacks its `episode_index` or `length` column"
                )));
            };
            let e = columns::ints(e).map_err(|m| fatal(format!("{rel} episode_index {m}")))?;
            let l = columns::ints(l).map_err(|m| fatal(format!("{rel} length {m}")))?;
            out.extend(e.into_iter().zip(l));
        }
    }
    Ok(out)
}

/// What the episodes are read against: the keys' features, the dataset's episode lengths, tasks and fps, and
/// which episodes are held out.
struct Dataset {
    f: Features,
    lengths: BTreeMap<i64, i64>,
    tasks: BTreeMap<i64, String>,
    /// The task names by index, as JSON (each demo's metadata: the policies' one-hot task context).
    tasks_json: String,
    fps: u64,
    held_out_every: u32,
}

struct Outcome {
    /// The artifacts not stored while the job ran (all of them where the runtime cannot store them early).
    artifacts: Vec<(String, Vec<u8>)>,
    imported: usize,
    refused: Vec<Value>,
    frames: usize,
    files: Vec<Value>,
    /// Accepted episodes per task index so far, and how many of them were held out.
    per_task: BTreeMap<i64, u32>,
    held_out: usize,
}

/// The end of an episode: checked against its expected length, then accepted or refused.
/// An accepted episode is held out when it is the `held_out_every`-th (2x, ...) of its task.
fn close(ep: Pending, d: &Dataset, out: &mut Outcome, ctx: &JobCtx) -> Result<(), JobError> {
    let mut ep = ep;
    match d.lengths.get(&ep.index) {
        Some(&l) if l as usize != ep.frames => ep.refuse(
            "length",
            format!(
                "{} frames in the data files, meta/episodes says {l}",
                ep.frames
            ),
        ),
        None => ep.refuse("episode_index", "is not in meta/episodes".into()),
        _ => {}
    }
    if let Some((field, why)) = ep.refused.take() {
        tracing::warn!(episode = ep.index, %field, %why, "episode refused");
        out.refused
            .push(json!({"episode": ep.index, "field": field, "reason": why, "file": ep.file}));
        return Ok(());
    }
    let task = d.tasks.get(&ep.task_index).cloned().unwrap_or_default();
    let nth = out.per_task.entry(ep.task_index).or_default();
    *nth += 1;
    let held_out = d.held_out_every > 0 && *nth % d.held_out_every == 0;
    let (split, prefix) = if held_out {
        ("held_out", HELD_OUT_PREFIX)
    } else {
        ("train", DEMO_PREFIX)
    };
    let file = write_demo(&d.f, &ep, (&task, &d.tasks_json), split, d.fps)?;
    out.frames += ep.frames;
    out.imported += 1;
    out.held_out += usize::from(held_out);
    ctx.emit(
        &format!("{prefix}{:06}", ep.index),
        file,
        &mut out.artifacts,
    )
}

pub fn run(p: &ImportDemosParams, _input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let src = Source::open(&p.source)?;
    let info_bytes = src.read("meta/info.json")?.ok_or_else(|| {
        fatal(format!(
            "{} is missing: not a LeRobot dataset",
            src.name("meta/info.json")
        ))
    })?;
    let info: Value = serde_json::from_slice(&info_bytes)
        .map_err(|e| fatal(format!("{}: {e}", src.name("meta/info.json"))))?;
    let version = info["codebase_version"].as_str().unwrap_or("");
    if !version.starts_with("v3.") {
        return Err(fatal(format!(
            "codebase_version `{version}`: LeRobot v3.x datasets are read (convert older ones with lerobot's \
             conversion script)"
        )));
    }
    let tasks = tasks(&src)?;
    let names: Vec<&str> = match tasks.keys().last() {
        Some(&last) => (0..=last)
            .map(|i| tasks.get(&i).map_or("", String::as_str))
            .collect(),
        None => Vec::new(),
    };
    let d = Dataset {
        f: features(p, &info)?,
        lengths: lengths(&src)?,
        tasks_json: serde_json::to_string(&names).unwrap_or_default(),
        tasks,
        fps: info["fps"].as_u64().unwrap_or(0),
        held_out_every: p.held_out_every,
    };
    let files = src.parquet_files("data")?;
    if files.is_empty() {
        return Err(fatal(format!("{} holds no data files", src.name("data"))));
    }
    let mut out = Outcome {
        artifacts: Vec::new(),
        imported: 0,
        refused: Vec::new(),
        frames: 0,
        files: Vec::new(),
        per_task: BTreeMap::new(),
        held_out: 0,
    };
    let mut seen = std::collections::BTreeSet::new();
    for (k, rel) in files.iter().enumerate() {
        ctx.check()?;
        ctx.report(
            k as f64 / files.len() as f64,
            &format!("reading {rel}"),
            &[],
        );
        let Some(bytes) = src.read(rel)? else {
            continue;
        };
        let sha256 = cacti_proto::artifacts::sha256_hex(&bytes);
        out.files
            .push(json!({"path": rel, "sha256": sha256, "bytes": bytes.len()}));
        let reader = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::from(bytes))
            .and_then(|b| b.build());
        let reader = match reader {
            Ok(r) => r,
            Err(e) => {
                // a truncated or corrupt file: its episodes are refused below, as missing, with this reason
                out.refused.push(
                    json!({"file": rel, "field": "file", "reason": format!("unreadable: {e}")}),
                );
                continue;
            }
        };
        let mut pending: Option<Pending> = None;
        for batch in reader {
            let b = match batch {
                Ok(b) => b,
                Err(e) => {
                    if let Some(ep) = pending.as_mut() {
                        ep.refuse(
                            "file",
                            format!("{rel} is unreadable past frame {}: {e}", ep.frames),
                        );
                    }
                    break;
                }
            };
            let eps = b
                .column_by_name("episode_index")
                .ok_or_else(|| fatal(format!("{rel} has no episode_index column")))
                .and_then(|c| {
                    columns::ints(c).map_err(|e| fatal(format!("{rel} episode_index {e}")))
                })?;
            let task_ix = b
                .column_by_name("task_index")
                .map(columns::ints)
                .transpose()
                .ok()
                .flatten();
            for (row, &e) in eps.iter().enumerate() {
                if pending.as_ref().is_none_or(|p| p.index != e) {
                    if let Some(done) = pending.take() {
                        close(done, &d, &mut out, ctx)?;
                    }
                    seen.insert(e);
                    pending = Some(Pending {
                        index: e,
                        file: src.name(rel),
                        sha256: sha256.clone(),
                        images: Vec::new(),
                        states: Vec::new(),
                        actions: Vec::new(),
                        frames: 0,
                        task_index: task_ix
                            .as_ref()
                            .and_then(|t| t.get(row).copied())
                            .unwrap_or(0),
                        refused: None,
                    });
                }
                let ep = pending.as_mut().expect("an episode is open");
                if ep.refused.is_none() {
                    read_frame(&d.f, &b, row, ep);
                }
                ep.frames += 1;
            }
        }
        if let Some(done) = pending.take() {
            close(done, &d, &mut out, ctx)?;
        }
    }
    for (&e, _) in d.lengths.iter().filter(|(e, _)| !seen.contains(e)) {
        out.refused.push(json!({"episode": e, "field": "file", "reason": "its rows are in no readable data file"}));
    }
    if out.imported == 0 {
        let first = out
            .refused
            .first()
            .map(|r| r.to_string())
            .unwrap_or_default();
        return Err(fatal(format!(
            "no episode of {} could be imported ({} refused; the first: {first})",
            p.source,
            out.refused.len()
        )));
    }
    let refused_count = out.refused.len();
    out.refused.truncate(MAX_LISTED);
    Ok(JobOutput {
        result: json!({
            "source": p.source, "codebase_version": version, "fps": d.fps,
            "imported": out.imported, "held_out": out.held_out, "held_out_every": p.held_out_every, "frames": out.frames,
            "refused_count": refused_count, "refused": out.refused, "files": out.files,
            "tasks": d.tasks.len(),
            "cameras": d.f.cameras.iter().map(|c| json!({"name": c.0, "key": c.1, "shape": c.2})).collect::<Vec<_>>(),
            "state": {"key": d.f.state.0, "dim": d.f.state.1}, "action": {"key": d.f.action.0, "dim": d.f.action.1},
        }),
        artifacts: out.artifacts,
        metrics: vec![],
    })
}
