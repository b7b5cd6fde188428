//! The report's encoder lineage: every encoder the campaign's jobs applied, its architecture and readout, the
//! size of its embeddings and where its weights came from (random with a seed, trained by a `train_encoder` job,
//! a checkpoint at a URL or a named one, or the output of an `[[exec]]` stage's job: stage, file and job id), with
//! the hash of the weights the embedding jobs loaded.

use super::JobRecord;
use cacti_core::params::JobKind;
use serde::Serialize;
use serde_json::Value;

#[derive(Clone, Debug, Serialize)]
pub struct EncoderRow {
    pub name: String,
    pub arch: String,
    /// "last unit, average" or the encoder's `layer` and `pool`.
    pub readout: String,
    /// Values per camera of its embeddings (the `embed` jobs' results), when one has finished.
    pub dim: Option<u64>,
    /// Where the weights came from, in words.
    pub weights: String,
    /// For weights an `[[exec]]` stage wrote: (stage, file, the job's id, the job's state).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub exec: Option<ExecWeights>,
    /// The sha256 of the weights the embedding jobs loaded (one per distinct value; two mean the jobs disagree).
    pub weights_sha256: Vec<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ExecWeights {
    pub stage: String,
    pub file: String,
    /// The id of the stage's one job (empty when the campaign has none, e.g. a report of a partial job list).
    pub job: String,
    pub state: String,
}

/// One row per encoder name the jobs apply (`embed`, `embed_demos`, `train_bc` and `eval` parameters), by name.
pub fn encoder_rows(jobs: &[JobRecord]) -> Vec<EncoderRow> {
    let applies = [
        JobKind::Embed,
        JobKind::EmbedDemos,
        JobKind::TrainBc,
        JobKind::Eval,
    ]
    .map(|k| k.name());
    let mut rows: Vec<EncoderRow> = Vec::new();
    for j in jobs.iter().filter(|j| applies.contains(&j.kind.as_str())) {
        let enc = &j.params["encoder"];
        let Some(name) = enc["name"].as_str() else {
            continue;
        };
        let i = match rows.iter().position(|r| r.name == name) {
            Some(i) => i,
            None => {
                rows.push(row(name, enc, jobs));
                rows.len() - 1
            }
        };
        let embedded = j.kind == JobKind::Embed.name() || j.kind == JobKind::EmbedDemos.name();
        if embedded && j.state == "succeeded" {
            let r = &mut rows[i];
            if r.dim.is_none() {
                r.dim = j.result["dim"].as_u64();
            }
            if let Some(h) = j.result["weights_sha256"].as_str()
                && !r.weights_sha256.iter().any(|x| x == h)
            {
                r.weights_sha256.push(h.to_string());
            }
        }
    }
    rows.sort_by(|a, b| a.name.cmp(&b.name));
    rows
}

fn row(name: &str, enc: &Value, jobs: &[JobRecord]) -> EncoderRow {
    let w = &enc["weights"];
    let mut exec = None;
    let weights = match w["kind"].as_str() {
        Some("random") => format!("random, seed {}", w["seed"].as_u64().unwrap_or(0)),
        Some("trained") => trained(name, jobs),
        Some("pretrained") => {
            let uri = w["uri"].as_str().unwrap_or("");
            let pinned = match w["sha256"].as_str() {
                Some(h) => format!(" (sha256 pinned: {h})"),
                None => String::new(),
            };
            match (
                cacti_core::params::exec_weights(uri),
                cacti_core::params::named_weights(uri),
            ) {
                (Some(Ok((stage, file))), _) => {
                    let job = jobs
                        .iter()
                        .find(|j| j.kind == JobKind::Exec.name() && j.stage == stage);
                    let e = ExecWeights {
                        stage: stage.to_string(),
                        file: file.to_string(),
                        job: job.map(|j| j.id.clone()).unwrap_or_default(),
                        state: job.map(|j| j.state.clone()).unwrap_or_default(),
                    };
                    let text = format!(
                        "trained by the campaign's own code: exec stage `{stage}`, file `{file}`, job {}{pinned}",
                        if e.job.is_empty() { "—" } else { &e.job }
                    );
                    exec = Some(e);
                    text
                }
                (_, Some(Ok(_))) => {
                    format!("named checkpoint `{uri}` from the workers' weights directory{pinned}")
                }
                _ => format!("checkpoint {uri}{pinned}"),
            }
        }
        _ => "unknown".to_string(),
    };
    let readout = match (enc["layer"].as_u64(), enc["pool"].as_str()) {
        (None, None) => "last unit, its architecture's pool".to_string(),
        (l, p) => format!(
            "{}, {}",
            l.map_or("last unit".to_string(), |l| format!("unit {l}")),
            p.unwrap_or("its architecture's pool")
        ),
    };
    EncoderRow {
        name: name.to_string(),
        arch: enc["arch"].as_str().unwrap_or("").to_string(),
        readout,
        dim: None,
        weights,
        exec,
        weights_sha256: Vec::new(),
    }
}

/// Weights trained in the campaign: by its `train_encoder` job (on what, from which start), or through a policy's
/// BC loss (the `train_bc` job whose output it is).
fn trained(name: &str, jobs: &[JobRecord]) -> String {
    if let Some(j) = jobs
        .iter()
        .find(|j| j.kind == JobKind::TrainEncoder.name() && j.params["name"].as_str() == Some(name))
    {
        let what = match j.params["source"].as_str() {
            Some("shards") => "MoCo on the campaign's shards",
            Some("photos") => "MoCo on the bundled photographs",
            Some("state") => "supervised on the simulator state",
            _ => "trained",
        };
        let from = match j.params["init"]["name"].as_str() {
            Some(s) => format!(", starting from `{s}`"),
            None => String::new(),
        };
        return format!("{what}{from}: train_encoder job {}", j.id);
    }
    "trained in the campaign (a job's `encoder` output)".to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn job(id: &str, kind: &str, stage: &str, params: Value, result: Value) -> JobRecord {
        JobRecord {
            id: id.into(),
            kind: kind.into(),
            stage: stage.into(),
            state: "succeeded".into(),
            gate: String::new(),
            params,
            result,
            artifact_bytes: 0,
        }
    }

    #[test]
    fn each_encoder_says_where_its_weights_came_from_an_exec_stage_by_stage_file_and_job() {
        let exec_enc = json!({"name": "mine", "arch": "small",
            "weights": {"kind": "pretrained", "uri": "exec:moco/encoder.safetensors"}});
        let jobs = vec![
            job("x1", "exec", "moco", json!({"stage": "moco"}), json!({})),
            job(
                "e1",
                "embed",
                "compress",
                json!({"encoder": exec_enc}),
                json!({"dim": 256, "weights_sha256": "ab"}),
            ),
            job(
                "e2",
                "embed",
                "compress",
                json!({"encoder": exec_enc}),
                json!({"dim": 256, "weights_sha256": "ab"}),
            ),
            job(
                "t1",
                "train_encoder",
                "compress",
                json!({"name": "moco", "source": "shards"}),
                json!({}),
            ),
            job(
                "b1",
                "train_bc",
                "train",
                json!({"encoder": {"name": "moco", "arch": "small", "weights": {"kind": "trained"}}}),
                json!({}),
            ),
            job(
                "b2",
                "train_bc",
                "train",
                json!({"encoder": {"name": "r", "arch": "resnet18", "weights": {"kind": "random", "seed": 7},
                    "layer": 5, "pool": "grid2"}}),
                json!({}),
            ),
            job(
                "b3",
                "train_bc",
                "train",
                json!({"input": "state"}),
                json!({}),
            ),
        ];
        let rows = encoder_rows(&jobs);
        let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["mine", "moco", "r"]);
        let mine = &rows[0];
        assert_eq!(
            mine.weights,
            "trained by the campaign's own code: exec stage `moco`, file `encoder.safetensors`, job x1"
        );
        let e = mine.exec.as_ref().unwrap();
        assert_eq!(
            (e.stage.as_str(), e.file.as_str(), e.job.as_str()),
            ("moco", "encoder.safetensors", "x1")
        );
        assert_eq!(mine.dim, Some(256));
        assert_eq!(mine.weights_sha256, ["ab"]);
        assert_eq!(
            rows[1].weights,
            "MoCo on the campaign's shards: train_encoder job t1"
        );
        assert_eq!(rows[2].weights, "random, seed 7");
        assert_eq!(rows[2].readout, "unit 5, grid2");
        assert!(rows[2].exec.is_none());
    }
}
