//! The report's rows for the stages that are not the paper's: each `[[exec]]` stage (its jobs, their outcomes and
//! the numbers their commands wrote to `CACTI_RESULT`) and an `import_demos` stage (the episodes imported and
//! refused, with the first refusals).

use super::JobRecord;
use serde::Serialize;
use serde_json::Value;

/// Most jobs whose result numbers a stage's row lists.
const LISTED_JOBS: usize = 12;

#[derive(Clone, Debug, Serialize)]
pub struct ExecStageRow {
    pub stage: String,
    pub jobs: usize,
    pub succeeded: usize,
    pub failed: usize,
    pub outputs: u64,
    pub output_bytes: u64,
    /// (job index in the stage, the result's top-level numbers) of the first succeeded jobs.
    pub results: Vec<(u64, Vec<(String, f64)>)>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ImportRow {
    pub source: String,
    pub imported: u64,
    pub frames: u64,
    pub refused: u64,
    /// Accepted episodes held out of training, for the offline evaluation.
    pub held_out: u64,
    /// The first refusals as the job listed them (episode, field, reason).
    pub first_refusals: Vec<String>,
}

/// One policy trained on recorded demonstrations, scored offline on the held-out episodes (`eval_offline`).
#[derive(Clone, Debug, Serialize)]
pub struct OfflineRow {
    pub variant: String,
    /// What the policy reads, in words.
    pub method: String,
    pub episodes: u64,
    pub steps: u64,
    /// Mean squared error per action value.
    pub mse: f64,
    /// 1 - SSE / SST, SST about each task's own mean action on the held-out steps.
    pub r2: Option<f64>,
    /// (task, held-out episodes, mse, r2)
    pub per_task: Vec<(String, u64, f64, Option<f64>)>,
}

/// One row per finished offline evaluation, in variant order.
pub fn offline_rows(jobs: &[&JobRecord]) -> Vec<OfflineRow> {
    let mut rows: Vec<OfflineRow> = jobs
        .iter()
        .filter(|j| j.state == "succeeded")
        .map(|j| {
            let r = &j.result;
            let encoder = r["encoder"].as_str().unwrap_or("");
            let cameras = r["features"]["cameras"].as_u64().unwrap_or(0);
            let method = if cameras == 0 {
                "blind control: the task and the robot's state, no camera".to_string()
            } else {
                format!("{cameras} cameras through frozen encoder `{encoder}`, the task and the robot's state -> BC")
            };
            OfflineRow {
                variant: r["variant"].as_str().unwrap_or("").to_string(),
                method,
                episodes: r["episodes"].as_u64().unwrap_or(0),
                steps: r["steps"].as_u64().unwrap_or(0),
                mse: r["mse"].as_f64().unwrap_or(f64::NAN),
                r2: r["r2"].as_f64(),
                per_task: r["per_task"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|t| {
                        (
                            t["task"].as_str().unwrap_or("").to_string(),
                            t["episodes"].as_u64().unwrap_or(0),
                            t["mse"].as_f64().unwrap_or(f64::NAN),
                            t["r2"].as_f64(),
                        )
                    })
                    .collect(),
            }
        })
        .collect();
    rows.sort_by(|a, b| a.variant.cmp(&b.variant));
    rows
}

fn numbers(result: &Value) -> Vec<(String, f64)> {
    result
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(k, _)| k.as_str() != "exec")
        .filter_map(|(k, v)| v.as_f64().map(|x| (k.clone(), x)))
        .collect()
}

/// One row per exec stage, in the order their jobs appear.
pub fn exec_rows(jobs: &[&JobRecord]) -> Vec<ExecStageRow> {
    let mut rows: Vec<ExecStageRow> = Vec::new();
    for j in jobs {
        let i = match rows.iter().position(|r| r.stage == j.stage) {
            Some(i) => i,
            None => {
                rows.push(ExecStageRow {
                    stage: j.stage.clone(),
                    jobs: 0,
                    succeeded: 0,
                    failed: 0,
                    outputs: 0,
                    output_bytes: 0,
                    results: Vec::new(),
                });
                rows.len() - 1
            }
        };
        let r = &mut rows[i];
        r.jobs += 1;
        match j.state.as_str() {
            "succeeded" => {
                r.succeeded += 1;
                r.outputs += j.result["exec"]["outputs"].as_u64().unwrap_or(0);
                r.output_bytes += j.result["exec"]["output_bytes"].as_u64().unwrap_or(0);
                let n = numbers(&j.result);
                if !n.is_empty() && r.results.len() < LISTED_JOBS {
                    r.results.push((j.params["index"].as_u64().unwrap_or(0), n));
                }
            }
            "failed" => r.failed += 1,
            _ => {}
        }
    }
    for r in &mut rows {
        r.results.sort_by_key(|x| x.0);
    }
    rows
}

/// One row per finished import.
pub fn import_rows(jobs: &[&JobRecord]) -> Vec<ImportRow> {
    jobs.iter()
        .filter(|j| j.state == "succeeded")
        .map(|j| {
            let r = &j.result;
            ImportRow {
                source: r["source"].as_str().unwrap_or("").to_string(),
                imported: r["imported"].as_u64().unwrap_or(0),
                frames: r["frames"].as_u64().unwrap_or(0),
                refused: r["refused_count"].as_u64().unwrap_or(0),
                held_out: r["held_out"].as_u64().unwrap_or(0),
                first_refusals: r["refused"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .take(5)
                    .map(|x| {
                        let ep = x["episode"]
                            .as_i64()
                            .map(|e| format!("episode {e}, "))
                            .unwrap_or_default();
                        format!(
                            "{ep}{}: {}",
                            x["field"].as_str().unwrap_or(""),
                            x["reason"].as_str().unwrap_or("")
                        )
                    })
                    .collect(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn job(stage: &str, state: &str, index: u64, result: Value) -> JobRecord {
        JobRecord {
            id: format!("{stage}{index}"),
            kind: "exec".into(),
            stage: stage.into(),
            state: state.into(),
            gate: String::new(),
            params: json!({"index": index}),
            result,
            artifact_bytes: 0,
        }
    }

    #[test]
    fn an_exec_stage_row_counts_its_jobs_and_lists_their_numbers() {
        let jobs = [
            job(
                "probe",
                "succeeded",
                1,
                json!({"r2": 0.5, "name": "x", "exec": {"outputs": 2, "output_bytes": 10}}),
            ),
            job("probe", "failed", 0, Value::Null),
            job(
                "probe",
                "succeeded",
                0,
                json!({"r2": 0.25, "exec": {"outputs": 1, "output_bytes": 5}}),
            ),
        ];
        let refs: Vec<&JobRecord> = jobs.iter().collect();
        let rows = exec_rows(&refs);
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!(
            (r.jobs, r.succeeded, r.failed, r.outputs, r.output_bytes),
            (3, 2, 1, 3, 15)
        );
        assert_eq!(
            r.results,
            vec![
                (0, vec![("r2".to_string(), 0.25)]),
                (1, vec![("r2".to_string(), 0.5)])
            ]
        );
    }
}
