//! Reads what the report needs from a coordinator: the campaign's status (stage counts, times), every job of the
//! campaign (paged), the `curve` artifacts of experts, BC policies and encoders, and one recorded evaluation
//! episode per variant (held-out preferred). Artifacts are downloaded and hash-checked like a worker's inputs; one
//! that cannot be read becomes a warning in the report, not a failure.

use super::{Episode, JobRecord, ReportInput};
use crate::client::control::{CliError, Control};
use cacti_core::formats::{Tensors, decompress};
use cacti_core::params::JobKind;
use cacti_proto::artifacts::Artifacts;
use cacti_proto::v1 as pb;
use futures::StreamExt;
use serde_json::Value;
use std::collections::BTreeMap;

/// Jobs per ListJobs page (the server allows 10,000; eval and render jobs carry long parameter lists, and a
/// page must stay under the 16 MiB message limit).
const PAGE: u32 = 2_000;
/// Downloads in flight at once.
const PARALLEL: usize = 16;

/// Every job of the campaign, page by page.
pub async fn all_jobs(c: &mut Control, campaign_id: &str) -> Result<Vec<pb::JobInfo>, CliError> {
    crate::client::control::list_all_jobs(c, campaign_id, "", PAGE).await
}

fn record(j: &pb::JobInfo) -> JobRecord {
    let parse = |s: &str| {
        if s.is_empty() {
            Value::Null
        } else {
            serde_json::from_str(s).unwrap_or(Value::Null)
        }
    };
    JobRecord {
        id: j.id.clone(),
        kind: j.kind.clone(),
        stage: j.stage.clone(),
        state: j.state.clone(),
        gate: j.gate.clone(),
        params: parse(&j.params_json),
        result: if j.state == "succeeded" {
            parse(&j.result_json)
        } else {
            Value::Null
        },
        artifact_bytes: j.artifacts.iter().map(|a| a.size).sum(),
    }
}

/// Decodes a recorded episode: `frames u8 [steps, height, width, 3]` and its metadata.
pub fn parse_episode(job: &JobRecord, file: &[u8]) -> Result<Episode, String> {
    let plain = decompress(file).map_err(|e| e.to_string())?;
    let t = Tensors::parse(&plain).map_err(|e| e.to_string())?;
    let (shape, data) = t.u8("frames").map_err(|e| e.to_string())?;
    let [steps, height, width, 3] = shape[..] else {
        return Err(format!(
            "frames has shape {shape:?}, expected [steps, h, w, 3]"
        ));
    };
    let m = t.metadata();
    let meta = |k: &str| m.get(k).cloned();
    let (variant, layouts) = super::variant_of(job).unwrap_or_default();
    Ok(Episode {
        job_id: job.id.clone(),
        variant: meta("variant").unwrap_or(variant),
        train_layouts: layouts,
        split: meta("split").unwrap_or_else(|| super::split_of(job)),
        task: meta("task").unwrap_or_default(),
        layout_seed: meta("layout_seed")
            .and_then(|s| s.parse().ok())
            .unwrap_or(0),
        success: meta("success").is_some_and(|s| s == "true"),
        steps,
        height,
        width,
        frames: data.to_vec(),
    })
}

/// Reads everything the report is built from.
pub async fn fetch_input(c: &mut Control, campaign: &str) -> Result<ReportInput, CliError> {
    if campaign.is_empty() {
        return Err(CliError::bad_input(
            "name a campaign (id, id prefix or name)",
        ));
    }
    let status = c
        .status(pb::StatusRequest {
            campaign_id: campaign.to_string(),
        })
        .await?
        .into_inner();
    let st = match status.campaigns.len() {
        0 => return Err(CliError::bad_input(format!("no campaign `{campaign}`"))),
        1 => status.campaigns[0].clone(),
        _ => status
            .campaigns
            .iter()
            .find(|s| s.id == campaign || s.name == campaign)
            .cloned()
            .ok_or_else(|| {
                CliError::bad_input(format!("`{campaign}` names more than one campaign"))
            })?,
    };
    let raw = all_jobs(c, &st.id).await?;
    let jobs: Vec<JobRecord> = raw.iter().map(record).collect();
    let by_id: BTreeMap<&str, &pb::JobInfo> = raw.iter().map(|j| (j.id.as_str(), j)).collect();
    let cache = std::env::temp_dir().join("cacti-report-cache");
    let store = Artifacts::new(cache).map_err(|e| CliError::failed(e.to_string()))?;
    let mut warnings = Vec::new();

    // curves
    let wanted: Vec<(String, pb::ArtifactRef)> = raw
        .iter()
        .filter(|j| {
            j.state == "succeeded"
                && matches!(
                    JobKind::parse(&j.kind),
                    Some(JobKind::TrainExpert | JobKind::TrainBc | JobKind::TrainEncoder)
                )
        })
        .filter_map(|j| {
            j.artifacts
                .iter()
                .find(|a| a.name == "curve")
                .map(|a| (j.id.clone(), a.clone()))
        })
        .collect();
    let store_ref = &store;
    let got: Vec<(String, Result<Value, String>)> = futures::stream::iter(wanted)
        .map(|(id, a)| async move {
            let r = async {
                let f = store_ref.get(&a).await.map_err(|e| e.to_string())?;
                let bytes = tokio::fs::read(&f.path).await.map_err(|e| e.to_string())?;
                serde_json::from_slice::<Value>(&bytes).map_err(|e| format!("not JSON: {e}"))
            }
            .await;
            (id, r)
        })
        .buffer_unordered(PARALLEL)
        .collect()
        .await;
    let mut curves = std::collections::HashMap::new();
    let mut bad_curves = Vec::new();
    for (id, r) in got {
        match r {
            Ok(v) => {
                curves.insert(id, v);
            }
            Err(e) => bad_curves.push(format!("{}: {e}", &id[..id.len().min(12)])),
        }
    }
    if !bad_curves.is_empty() {
        bad_curves.sort();
        warnings.push(format!(
            "{} curve artifact(s) could not be read, e.g. {}",
            bad_curves.len(),
            bad_curves[0]
        ));
    }

    // one recorded episode per variant: held-out first, then the most training layouts
    let mut pick: BTreeMap<String, (bool, u64, &JobRecord)> = BTreeMap::new();
    for j in jobs
        .iter()
        .filter(|j| j.kind == JobKind::Eval.name() && j.state == "succeeded")
    {
        let has = by_id
            .get(j.id.as_str())
            .is_some_and(|p| p.artifacts.iter().any(|a| a.name == "episode"));
        let Some((v, l)) = super::variant_of(j) else {
            continue;
        };
        if !has {
            continue;
        }
        let key = (super::split_of(j) == "held_out", l);
        let better = pick
            .get(&v)
            .is_none_or(|(h, pl, pj)| key > (*h, *pl) || (key == (*h, *pl) && j.id < pj.id));
        if better {
            pick.insert(v, (key.0, key.1, j));
        }
    }
    let mut episodes = Vec::new();
    for (v, (_, _, j)) in pick {
        let Some(a) = by_id
            .get(j.id.as_str())
            .and_then(|p| p.artifacts.iter().find(|a| a.name == "episode"))
        else {
            continue;
        };
        let r = async {
            let f = store.get(a).await.map_err(|e| e.to_string())?;
            let bytes = tokio::fs::read(&f.path).await.map_err(|e| e.to_string())?;
            parse_episode(j, &bytes)
        }
        .await;
        match r {
            Ok(e) => episodes.push(e),
            Err(e) => warnings.push(format!("episode of variant `{v}` (job {}): {e}", j.id)),
        }
    }
    Ok(ReportInput {
        campaign: st,
        jobs,
        curves,
        episodes,
        warnings,
    })
}
