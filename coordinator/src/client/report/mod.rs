//! `coordinator report CAMPAIGN`: the campaign's results, written as `report.md`, `report.csv`, `report.json` and
//! PNG plots. Split in three: [`fetch`] reads jobs, stage counts and artifacts from a coordinator into a
//! [`ReportInput`] of plain data; [`build_report`] turns that into a [`Report`] (pure, tested without a server);
//! [`table`] and [`charts`] write it out.
//!
//! What it shows: the paper-shaped table (variant x training layouts, train and held-out success with 95% Wilson
//! intervals, Table 1's figures beside ours), success per task, the expert filter's summary, compute per stage, and
//! plots (success per task, the experts' learning curves, BC and MoCo loss curves, frames of evaluated episodes).

use cacti_core::params::JobKind;
pub mod charts;
pub mod encoders;
pub mod fetch;
pub mod method;
pub mod plot;
pub mod stages;
pub mod table;

use crate::client::control::{CliError, Control};
use cacti_proto::v1 as pb;
use serde::Serialize;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

pub use fetch::fetch_input;
pub use method::{Method, method_of};

/// The stages a full campaign has, in order.
pub const STAGES: [&str; 5] = ["collect", "augment", "compress", "train", "eval"];

/// One job as the report needs it.
#[derive(Clone, Debug, Default)]
pub struct JobRecord {
    pub id: String,
    pub kind: String,
    pub stage: String,
    pub state: String,
    /// "accepted" | "rejected" | "".
    pub gate: String,
    pub params: Value,
    /// `Value::Null` until the job succeeded.
    pub result: Value,
    /// Sum of the sizes of the job's output artifacts.
    pub artifact_bytes: u64,
}

/// One recorded evaluation episode (camera 0).
#[derive(Clone, Debug, Default)]
pub struct Episode {
    pub job_id: String,
    pub variant: String,
    pub train_layouts: u64,
    pub split: String,
    pub task: String,
    pub layout_seed: u64,
    pub success: bool,
    pub steps: usize,
    pub height: usize,
    pub width: usize,
    /// `[steps, height, width, 3]` u8.
    pub frames: Vec<u8>,
}

/// Everything the report is made of, read from a coordinator (or made up by a test).
#[derive(Clone, Debug, Default)]
pub struct ReportInput {
    pub campaign: pb::CampaignStatus,
    pub jobs: Vec<JobRecord>,
    /// Parsed `curve` artifacts by job id.
    pub curves: HashMap<String, Value>,
    pub episodes: Vec<Episode>,
    /// What could not be read (a download that failed, a malformed artifact).
    pub warnings: Vec<String>,
}

/// Successes out of episodes with the 95% Wilson interval.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Cell {
    pub successes: u64,
    pub episodes: u64,
    pub success: f64,
    pub lo: f64,
    pub hi: f64,
    pub sim_errors: u64,
    /// Eval jobs summed here, and how many the campaign has for this cell.
    pub jobs_done: u64,
    pub jobs_total: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct PaperFigure {
    pub train: f64,
    pub held_out: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub variant: String,
    pub train_layouts: u64,
    pub train: Option<Cell>,
    pub held_out: Option<Cell>,
    /// `[eval] validation_layouts`: the layouts recipes are chosen by (the held-out ones being the test set).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation: Option<Cell>,
    /// What the policy's method is (by its input and its encoder's weights, not its name).
    pub method: Method,
    /// Table 1 of the paper, in percent, where the paper has this row's method.
    pub paper: Option<PaperFigure>,
    pub final_train_loss: Option<f64>,
    pub final_val_loss: Option<f64>,
    /// `estimated-state` policies: the r^2 of each object DoF's calibrated camera estimate on the policy's
    /// training rows (the `train_bc` result's `dof_r2`, 15 values).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dof_r2: Option<Vec<f64>>,
    /// `estimated-state` policies with `filter = "ema"`: the r^2 of the estimate smoothed along each episode
    /// (the result's `dof_filter.r2`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dof_r2_smoothed: Option<Vec<f64>>,
}

/// How well an encoder's embeddings tell the object DoFs: r^2 per DoF of a ridge probe on unseen episodes,
/// across episodes and within them (each episode's mean removed), `None` where a DoF does not vary.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeRow {
    pub encoder: String,
    pub augmented: bool,
    pub across: Vec<Option<f64>>,
    pub within: Vec<Option<f64>>,
    pub mean_across: Option<f64>,
    pub mean_within: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct TaskRow {
    pub task: String,
    pub variant: String,
    pub train_layouts: u64,
    pub train: Option<Cell>,
    pub held_out: Option<Cell>,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct ExpertStats {
    pub task: String,
    pub total: u64,
    pub finished: u64,
    pub accepted: u64,
    pub median_success: Option<f64>,
    pub median_core_seconds: Option<f64>,
    pub core_seconds: f64,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct ExpertSummary {
    pub tasks: Vec<ExpertStats>,
    pub all: ExpertStats,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct StageCompute {
    pub stage: String,
    pub jobs: u64,
    pub succeeded: u64,
    pub failed: u64,
    pub skipped: u64,
    pub unfinished: u64,
    /// Sum of the results' `core_seconds` where present.
    pub core_seconds: f64,
    /// Jobs whose result has `core_seconds` (some kinds do not account for it).
    pub core_seconds_jobs: u64,
    /// Slot-seconds workers were busy with the stage's jobs (the Status RPC).
    pub busy_seconds: f64,
    pub bytes: u64,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct CampaignInfo {
    pub id: String,
    pub name: String,
    pub state: String,
    pub created_unix_ms: u64,
    pub started_unix_ms: u64,
    pub finished_unix_ms: u64,
    /// From the first lease to the end (or to now while running: see `state`).
    pub wall_seconds: Option<f64>,
}

/// Data behind the plots (not in report.json).
#[derive(Clone, Debug, Default)]
pub struct Plots {
    /// Per expert: (iteration, eval success) of its curve.
    pub expert_curves: Vec<Vec<(f64, f64)>>,
    /// (variant, train layouts, train curve, val curve).
    pub bc: Vec<(String, u64, Vec<f64>, Vec<Option<f64>>)>,
    /// (encoder name, per-epoch loss).
    pub moco: Vec<(String, Vec<f64>)>,
    pub episodes: Vec<Episode>,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct Report {
    pub campaign: CampaignInfo,
    /// Stages that have not (all) finished or are not in the campaign, said in words.
    pub missing: Vec<String>,
    pub warnings: Vec<String>,
    pub variants: Vec<String>,
    pub table: Vec<Row>,
    pub per_task: Vec<TaskRow>,
    pub experts: ExpertSummary,
    /// Every encoder the jobs applied: architecture, readout, embedding size and where its weights came from.
    pub encoders: Vec<encoders::EncoderRow>,
    /// Each encoder's linear probe of the object DoFs (the `probe` jobs).
    pub probes: Vec<ProbeRow>,
    /// The campaign's own `[[exec]]` stages.
    pub exec: Vec<stages::ExecStageRow>,
    /// Recorded demonstrations imported as stage 1.
    pub imports: Vec<stages::ImportRow>,
    /// Policies on recorded demonstrations, evaluated offline on the held-out episodes.
    pub offline: Vec<stages::OfflineRow>,
    pub compute: Vec<StageCompute>,
    pub compute_total: StageCompute,
    /// PNG file names written beside report.md.
    pub plots: Vec<String>,
    #[serde(skip)]
    pub plot_data: Plots,
}

const Z95: f64 = 1.959_963_984_540_054;

/// The 95% Wilson score interval of `k` successes in `n` trials ((0, 1) when n = 0).
pub fn wilson(k: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k.min(n) as f64, n as f64);
    let p = k / n;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    let lo = if k == 0.0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    (lo, hi)
}

fn cell(successes: u64, episodes: u64, sim_errors: u64, jobs_done: u64, jobs_total: u64) -> Cell {
    let (lo, hi) = wilson(successes, episodes);
    Cell {
        successes,
        episodes,
        success: if episodes > 0 {
            successes as f64 / episodes as f64
        } else {
            0.0
        },
        lo,
        hi,
        sim_errors,
        jobs_done,
        jobs_total,
    }
}

/// Table 1 of the paper (train %, held-out %) for a method the paper has, at its number of training layouts.
pub fn paper_figure(method: Method, train_layouts: u64) -> Option<PaperFigure> {
    let row = method.paper_row()?;
    let (train, held_out) = match train_layouts {
        10 => row[0],
        50 => row[1],
        100 => row[2],
        _ => return None,
    };
    Some(PaperFigure { train, held_out })
}

/// Paper rows first, in the paper's order, then the ablations, then anything else by name.
fn variant_key(v: &str) -> (usize, String) {
    let rank = [
        "state",
        "out-of-domain",
        "in-domain",
        "random",
        "no-augmentation",
    ]
    .iter()
    .position(|x| *x == v)
    .unwrap_or(usize::MAX);
    (rank, v.to_string())
}

fn as_u64(v: &Value) -> Option<u64> {
    v.as_u64()
        .or_else(|| v.as_f64().filter(|x| *x >= 0.0).map(|x| x as u64))
        .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    })
}

fn finished(state: &str) -> bool {
    matches!(state, "succeeded" | "failed" | "skipped" | "cancelled")
}

/// (variant, train_layouts) of a `train_bc` or `eval` job: from its result, else its parameters.
fn variant_of(j: &JobRecord) -> Option<(String, u64)> {
    let v = j.result["variant"]
        .as_str()
        .or_else(|| j.params["variant"].as_str())?;
    let l = as_u64(&j.result["train_layouts"])
        .or_else(|| as_u64(&j.params["train_layouts"]))
        .unwrap_or(0);
    Some((v.to_string(), l))
}

fn split_of(j: &JobRecord) -> String {
    j.result["split"]
        .as_str()
        .or_else(|| j.params["split"].as_str())
        .unwrap_or("")
        .replace('-', "_")
}

#[derive(Default, Clone, Copy)]
struct Acc {
    successes: u64,
    episodes: u64,
    sim_errors: u64,
    done: u64,
    total: u64,
}

impl Acc {
    fn cell(&self) -> Option<Cell> {
        (self.done > 0).then(|| {
            cell(
                self.successes,
                self.episodes,
                self.sim_errors,
                self.done,
                self.total,
            )
        })
    }
}

fn expert_stats(task: &str, jobs: &[&JobRecord]) -> ExpertStats {
    let done: Vec<&&JobRecord> = jobs.iter().filter(|j| j.state == "succeeded").collect();
    ExpertStats {
        task: task.to_string(),
        total: jobs.len() as u64,
        finished: done.len() as u64,
        accepted: jobs.iter().filter(|j| j.gate == "accepted").count() as u64,
        median_success: median(
            done.iter()
                .filter_map(|j| j.result["success"].as_f64())
                .collect(),
        ),
        median_core_seconds: median(
            done.iter()
                .filter_map(|j| j.result["core_seconds"].as_f64())
                .collect(),
        ),
        core_seconds: done
            .iter()
            .filter_map(|j| j.result["core_seconds"].as_f64())
            .fold(0.0, |a, b| a + b),
    }
}

/// An expert's curve as (iteration, eval success): points without an evaluation are left out, several at one
/// iteration (a restart's cloned candidates) keep the best.
fn expert_curve(curve: &Value) -> Vec<(f64, f64)> {
    let mut by_iter: BTreeMap<u64, f64> = BTreeMap::new();
    for p in curve.as_array().into_iter().flatten() {
        let (Some(i), Some(s)) = (as_u64(&p["iteration"]), p["eval_success"].as_f64()) else {
            continue;
        };
        let e = by_iter.entry(i).or_insert(s);
        *e = e.max(s);
    }
    by_iter.into_iter().map(|(i, s)| (i as f64, s)).collect()
}

/// The median over experts at each iteration any expert was evaluated at; an expert that stopped keeps its
/// last value (it stopped because it was good enough, or out of iterations).
pub fn median_curve(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64)> {
    let xs: BTreeSet<u64> = curves
        .iter()
        .flatten()
        .map(|p| p.0.max(0.0) as u64)
        .collect();
    xs.into_iter()
        .filter_map(|x| {
            let vals: Vec<f64> = curves
                .iter()
                .filter_map(|c| c.iter().take_while(|p| p.0 as u64 <= x).last().map(|p| p.1))
                .collect();
            median(vals).map(|m| (x as f64, m))
        })
        .collect()
}

fn missing_stages(c: &pb::CampaignStatus, jobs: &[JobRecord]) -> Vec<String> {
    let present = STAGES.map(|name| {
        c.stages.iter().any(|s| s.name == name) || jobs.iter().any(|j| j.stage == name)
    });
    let mut out = Vec::new();
    for (i, name) in STAGES.into_iter().enumerate() {
        let st = c.stages.iter().find(|s| s.name == name);
        match st {
            None if present[i] => {}
            // a stage left out while a later one runs was left out by design (a state-only campaign has no
            // `compress`): nothing is missing
            None if present[i + 1..].contains(&true) => {}
            None => out.push(format!("stage `{name}` is not in this campaign")),
            Some(s) => {
                let unfinished = s.blocked + s.ready + s.leased;
                if s.succeeded == 0 {
                    out.push(format!(
                        "stage `{name}` has no finished job yet ({} jobs: {} waiting, {} running, {} failed, {} skipped)",
                        s.total,
                        s.blocked + s.ready,
                        s.leased,
                        s.failed,
                        s.skipped
                    ));
                } else if unfinished > 0 {
                    out.push(format!(
                        "stage `{name}` is not finished: {} of {} jobs done, {unfinished} to go (figures below are partial)",
                        s.total - unfinished,
                        s.total
                    ));
                }
            }
        }
    }
    out
}

/// Builds the report from plain data.
/// The campaign's report from its jobs, curves and recorded episodes: the success table per variant and split,
/// per task, the expert filter, compute per stage and the plots' data. Pure: tested without a server.
pub fn build_report(input: ReportInput) -> Report {
    let ReportInput {
        campaign: c,
        jobs,
        curves,
        episodes,
        warnings,
    } = input;
    let bc = of_kind(&jobs, JobKind::TrainBc);
    let evals = of_kind(&jobs, JobKind::Eval);
    let experts = of_kind(&jobs, JobKind::TrainExpert);
    let Successes {
        variants,
        table,
        per_task,
    } = successes(&bc, &evals, &of_kind(&jobs, JobKind::TrainEncoder));
    let (compute, compute_total) = stage_compute(&c, &jobs);
    let plot_data = plot_data(&jobs, &experts, &bc, &curves, episodes);
    let mut missing = missing_stages(&c, &jobs);
    let offline = stages::offline_rows(&of_kind(&jobs, JobKind::EvalOffline));
    let recorded = jobs.iter().any(|j| j.kind == JobKind::ImportDemos.name());
    if recorded {
        if offline.is_empty() && jobs.iter().any(|j| j.kind == JobKind::EvalOffline.name()) {
            missing.push("no offline evaluation results yet: the offline table is empty".into());
        }
    } else if table.is_empty() {
        missing
            .push("no policy variants yet: the campaign has no `train_bc` or `eval` jobs".into());
    } else if evals.iter().all(|j| j.state != "succeeded") {
        missing.push("no evaluation results yet: the success table is empty".into());
    }
    Report {
        campaign: campaign_info(&c),
        missing,
        warnings,
        variants,
        table,
        per_task,
        experts: expert_summary(&experts),
        encoders: encoders::encoder_rows(&jobs),
        probes: probes(&of_kind(&jobs, JobKind::Probe)),
        exec: stages::exec_rows(&of_kind(&jobs, JobKind::Exec)),
        imports: stages::import_rows(&of_kind(&jobs, JobKind::ImportDemos)),
        offline,
        compute,
        compute_total,
        plots: Vec::new(),
        plot_data,
    }
}

/// The succeeded probes, by encoder name.
fn probes(jobs: &[&JobRecord]) -> Vec<ProbeRow> {
    let opts = |v: &Value| -> Vec<Option<f64>> {
        v.as_array()
            .into_iter()
            .flatten()
            .map(Value::as_f64)
            .collect()
    };
    let mut rows: Vec<ProbeRow> = jobs
        .iter()
        .filter(|j| j.state == "succeeded")
        .map(|j| ProbeRow {
            encoder: j.result["encoder"]
                .as_str()
                .or_else(|| j.params["encoder"].as_str())
                .unwrap_or(&j.id)
                .to_string(),
            augmented: j.result["augmented"].as_bool().unwrap_or(true),
            across: opts(&j.result["r2_across"]),
            within: opts(&j.result["r2_within"]),
            mean_across: j.result["mean_r2_across"].as_f64(),
            mean_within: j.result["mean_r2_within"].as_f64(),
        })
        .collect();
    rows.sort_by(|a, b| a.encoder.cmp(&b.encoder));
    rows
}

/// The jobs of one kind.
fn of_kind(jobs: &[JobRecord], kind: JobKind) -> Vec<&JobRecord> {
    jobs.iter().filter(|j| j.kind == kind.name()).collect()
}

/// The campaign's name, state and times.
fn campaign_info(c: &pb::CampaignStatus) -> CampaignInfo {
    let wall_end = if c.finished_unix_ms > 0 {
        c.finished_unix_ms
    } else {
        crate::client::tables::now_ms()
    };
    CampaignInfo {
        id: c.id.clone(),
        name: c.name.clone(),
        state: c.state.clone(),
        created_unix_ms: c.created_unix_ms,
        started_unix_ms: c.started_unix_ms,
        finished_unix_ms: c.finished_unix_ms,
        wall_seconds: (c.started_unix_ms > 0)
            .then(|| wall_end.saturating_sub(c.started_unix_ms) as f64 / 1000.0),
    }
}

/// The success tables: variants in order, one row per (variant, training layouts), one per task.
struct Successes {
    variants: Vec<String>,
    table: Vec<Row>,
    per_task: Vec<TaskRow>,
}

/// Episodes, successes and simulator errors of every evaluation, per (variant, layouts, split) and per task.
fn successes(bc: &[&JobRecord], evals: &[&JobRecord], encoders: &[&JobRecord]) -> Successes {
    let mut keys: BTreeSet<((usize, String), u64)> = BTreeSet::new();
    for j in bc.iter().chain(evals) {
        if let Some((v, l)) = variant_of(j) {
            keys.insert((variant_key(&v), l));
        }
    }
    let mut acc: HashMap<(String, u64, String), Acc> = HashMap::new();
    let mut task_acc: BTreeMap<(String, String, u64, String), Acc> = BTreeMap::new();
    for j in evals {
        let Some((v, l)) = variant_of(j) else {
            continue;
        };
        let split = split_of(j);
        let a = acc.entry((v.clone(), l, split.clone())).or_default();
        a.total += 1;
        let planned: BTreeSet<String> = j.params["pairs"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|p| p["task"].as_str().map(String::from))
            .collect();
        for t in &planned {
            task_acc
                .entry((t.clone(), v.clone(), l, split.clone()))
                .or_default()
                .total += 1;
        }
        if j.state != "succeeded" {
            continue;
        }
        let r = &j.result;
        a.done += 1;
        a.episodes += as_u64(&r["episodes"]).unwrap_or(0);
        a.successes += as_u64(&r["successes"]).unwrap_or(0);
        a.sim_errors += as_u64(&r["sim_errors"]).unwrap_or(0);
        let mut seen_tasks = BTreeSet::new();
        for p in r["pairs"].as_array().into_iter().flatten() {
            let Some(t) = p["task"].as_str() else {
                continue;
            };
            let ta = task_acc
                .entry((t.to_string(), v.clone(), l, split.clone()))
                .or_default();
            if seen_tasks.insert(t.to_string()) {
                ta.done += 1;
            }
            ta.episodes += as_u64(&p["episodes"]).unwrap_or(0);
            ta.successes += as_u64(&p["successes"]).unwrap_or(0);
            ta.sim_errors += as_u64(&p["sim_errors"]).unwrap_or(0);
        }
    }
    let last_loss = |v: &Value| {
        v.as_f64()
            .or_else(|| v.as_array().and_then(|a| a.last()).and_then(Value::as_f64))
    };
    let table: Vec<Row> = keys
        .iter()
        .map(|((_, v), l)| {
            let get = |s: &str| acc.get(&(v.clone(), *l, s.to_string())).and_then(Acc::cell);
            let policy = bc.iter().find(|j| {
                j.state == "succeeded" && variant_of(j).as_ref() == Some(&(v.clone(), *l))
            });
            let method = bc
                .iter()
                .find(|j| variant_of(j).as_ref() == Some(&(v.clone(), *l)))
                .map(|j| {
                    method_of(&j.params, |name| {
                        encoders
                            .iter()
                            .find(|e| e.params["name"].as_str() == Some(name))
                            .and_then(|e| match e.params["init"].is_object() {
                                true => Some(method::FINE_TUNED_SOURCE),
                                false => e.params["source"].as_str(),
                            })
                    })
                })
                .unwrap_or(Method::Unknown);
            Row {
                variant: v.clone(),
                train_layouts: *l,
                train: get("train"),
                held_out: get("held_out"),
                validation: get("validation"),
                method,
                paper: paper_figure(method, *l),
                final_train_loss: policy.and_then(|j| last_loss(&j.result["final_train_loss"])),
                final_val_loss: policy.and_then(|j| last_loss(&j.result["final_val_loss"])),
                dof_r2: policy.and_then(|j| f64s(&j.result["dof_r2"])),
                dof_r2_smoothed: policy.and_then(|j| f64s(&j.result["dof_filter"]["r2"])),
            }
        })
        .collect();
    let mut variants: Vec<String> = Vec::new();
    for ((_, v), _) in &keys {
        if !variants.contains(v) {
            variants.push(v.clone());
        }
    }

    let mut per_task_keys: BTreeSet<(String, (usize, String), u64)> = BTreeSet::new();
    for (t, v, l, _) in task_acc.keys() {
        per_task_keys.insert((t.clone(), variant_key(v), *l));
    }
    let per_task: Vec<TaskRow> = per_task_keys
        .into_iter()
        .map(|(t, (_, v), l)| {
            let get = |s: &str| {
                task_acc
                    .get(&(t.clone(), v.clone(), l, s.to_string()))
                    .and_then(Acc::cell)
            };
            TaskRow {
                train: get("train"),
                held_out: get("held_out"),
                task: t,
                variant: v,
                train_layouts: l,
            }
        })
        .filter(|t| t.train.is_some() || t.held_out.is_some())
        .collect();

    Successes {
        variants,
        table,
        per_task,
    }
}

/// The expert filter's figures, per task and over all.
fn expert_summary(experts: &[&JobRecord]) -> ExpertSummary {
    let mut tasks: Vec<String> = experts
        .iter()
        .filter_map(|j| {
            j.params["task"]
                .as_str()
                .or_else(|| j.result["task"].as_str())
                .map(String::from)
        })
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    tasks.sort();
    let task_of = |j: &JobRecord| {
        j.params["task"]
            .as_str()
            .or_else(|| j.result["task"].as_str())
            .unwrap_or("")
            .to_string()
    };
    ExpertSummary {
        tasks: tasks
            .iter()
            .map(|t| {
                let js: Vec<&JobRecord> = experts
                    .iter()
                    .copied()
                    .filter(|j| task_of(j) == *t)
                    .collect();
                expert_stats(t, &js)
            })
            .collect(),
        all: expert_stats("all", experts),
    }
}

/// Jobs, outcomes, core-seconds, busy slot-seconds and bytes per stage, and their total.
fn stage_compute(c: &pb::CampaignStatus, jobs: &[JobRecord]) -> (Vec<StageCompute>, StageCompute) {
    let mut stage_names: Vec<String> = c.stages.iter().map(|s| s.name.clone()).collect();
    for j in jobs {
        if !stage_names.contains(&j.stage) {
            stage_names.push(j.stage.clone());
        }
    }
    let compute: Vec<StageCompute> = stage_names
        .iter()
        .map(|name| {
            let js: Vec<&JobRecord> = jobs.iter().filter(|j| &j.stage == name).collect();
            let counts = c.stages.iter().find(|s| &s.name == name);
            StageCompute {
                stage: name.clone(),
                jobs: counts.map(|s| s.total).unwrap_or(js.len() as u64),
                succeeded: js.iter().filter(|j| j.state == "succeeded").count() as u64,
                failed: js.iter().filter(|j| j.state == "failed").count() as u64,
                skipped: js.iter().filter(|j| j.state == "skipped").count() as u64,
                unfinished: js.iter().filter(|j| !finished(&j.state)).count() as u64,
                core_seconds: js
                    .iter()
                    .filter_map(|j| j.result["core_seconds"].as_f64())
                    .filter(|x| x.is_finite())
                    .fold(0.0, |a, b| a + b),
                core_seconds_jobs: js
                    .iter()
                    .filter(|j| j.result["core_seconds"].is_number())
                    .count() as u64,
                busy_seconds: counts.map(|s| s.busy_seconds).unwrap_or(0.0),
                bytes: js.iter().map(|j| j.artifact_bytes).sum(),
            }
        })
        .collect();
    let compute_total = compute.iter().fold(
        StageCompute {
            stage: "all".into(),
            ..Default::default()
        },
        |mut t, s| {
            t.jobs += s.jobs;
            t.succeeded += s.succeeded;
            t.failed += s.failed;
            t.skipped += s.skipped;
            t.unfinished += s.unfinished;
            t.core_seconds += s.core_seconds;
            t.core_seconds_jobs += s.core_seconds_jobs;
            t.busy_seconds += s.busy_seconds;
            t.bytes += s.bytes;
            t
        },
    );
    (compute, compute_total)
}

/// The plots' data: the experts' learning curves, the policies' loss curves, the encoders' losses, the episodes.
fn plot_data(
    jobs: &[JobRecord],
    experts: &[&JobRecord],
    bc: &[&JobRecord],
    curves: &HashMap<String, Value>,
    mut episodes: Vec<Episode>,
) -> Plots {
    let mut plot_data = Plots::default();
    for j in experts {
        if let Some(cv) = curves.get(&j.id) {
            let pts = expert_curve(cv);
            if !pts.is_empty() {
                plot_data.expert_curves.push(pts);
            }
        }
    }
    let mut bc_sorted = bc.to_vec();
    bc_sorted.sort_by_key(|j| variant_of(j).map(|(v, l)| (variant_key(&v), l)));
    for j in bc_sorted {
        let (Some((v, l)), Some(cv)) = (variant_of(j), curves.get(&j.id)) else {
            continue;
        };
        let train: Vec<f64> = cv["train"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect();
        let val: Vec<Option<f64>> = cv["val"]
            .as_array()
            .into_iter()
            .flatten()
            .map(Value::as_f64)
            .collect();
        plot_data.bc.push((v, l, train, val));
    }
    for j in jobs
        .iter()
        .filter(|j| j.kind == JobKind::TrainEncoder.name())
    {
        let Some(cv) = curves.get(&j.id) else {
            continue;
        };
        let name = j.result["name"]
            .as_str()
            .or_else(|| j.params["name"].as_str())
            .unwrap_or(&j.id)
            .to_string();
        let losses: Vec<f64> = cv
            .as_array()
            .into_iter()
            .flatten()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect();
        plot_data.moco.push((name, losses));
    }
    plot_data.moco.sort_by(|a, b| a.0.cmp(&b.0));
    episodes.sort_by_key(|e| variant_key(&e.variant));
    plot_data.episodes = episodes;
    plot_data
}

/// Writes report.md, report.csv, report.json and the PNGs into `dir`; returns the path of report.md.
pub fn write_files(report: &mut Report, dir: &Path) -> Result<PathBuf, CliError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| CliError::failed(format!("{}: {e}", dir.display())))?;
    report.plots =
        charts::write_all(report, dir).map_err(|e| CliError::failed(format!("plots: {e}")))?;
    let write = |name: &str, text: String| {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(|e| CliError::failed(format!("{}: {e}", p.display())))
    };
    write("report.json", json_text(report))?;
    write("report.csv", table::csv(report))?;
    write("report.md", table::markdown(report))?;
    Ok(dir.join("report.md"))
}

pub fn json_text(report: &Report) -> String {
    serde_json::to_string_pretty(report).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// A file-system-safe folder name for a campaign.
fn folder_name(name: &str, id: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() || s.chars().all(|c| c == '.') {
        id.chars().take(12).collect()
    } else {
        s
    }
}

/// Reads the campaign from the coordinator and writes the report into `out`; returns the path of report.md.
pub async fn write_report(
    control: &mut Control,
    campaign: &str,
    out: &Path,
) -> Result<PathBuf, CliError> {
    let input = fetch_input(control, campaign).await?;
    let mut report = build_report(input);
    write_files(&mut report, out)
}

/// `coordinator report CAMPAIGN [--out DIR] [--json]`.
pub async fn report(
    control: &mut Control,
    campaign: &str,
    out: Option<PathBuf>,
    json: bool,
) -> Result<(), CliError> {
    let input = fetch_input(control, campaign).await?;
    let mut report = build_report(input);
    let dir = out.unwrap_or_else(|| {
        PathBuf::from("reports").join(folder_name(&report.campaign.name, &report.campaign.id))
    });
    let md = write_files(&mut report, &dir)?;
    if json {
        println!("{}", json_text(&report));
    } else {
        print!("{}", table::terminal(&report));
        println!("report: {}", md.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests;

/// A JSON array of numbers (NaN for any that is not).
fn f64s(v: &Value) -> Option<Vec<f64>> {
    v.as_array()
        .map(|a| a.iter().map(|v| v.as_f64().unwrap_or(f64::NAN)).collect())
}
