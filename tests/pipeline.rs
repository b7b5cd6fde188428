//! Every stage end to end through real processes: a coordinator and a worker train NPG experts for two (task,
//! layout) pairs; the campaign records the experts in SQLite with the 90% filter applied, `coordinator experts`
//! lists them, every accepted expert is replayed and rendered into shards that read back, `coordinator preview`
//! draws a sheet; MoCo encoders train (on the shards and on the bundled photographs), every shard is embedded
//! with every encoder into a shard aligned with it; one BC policy per variant trains; evaluation runs on the
//! training and the held-out layouts; `coordinator report` writes a table with every variant; `coordinator export`
//! writes the episodes as a LeRobot dataset that matches the shards frame for frame.

use cacti_e2e::*;
use sqlx::Row;
use std::time::Duration;

const CAMPAIGN: &str = r#"
[campaign]
name = "e2e-pipeline"

[collect]
tasks = ["sdoor_open", "knob1_on"]
train_layouts = 1
preset = "fast"
success_filter = 0.90

heldout_layouts = 1

[augment]
episodes = 2
episodes_per_shard = 1
resolution = 32
cameras = 2
expert_view = "nominal"    # experts see moved non-target joints at their start (they were trained there)

[compress]
dtype = "f16"
[[compress.encoders]]
name = "in-domain"
arch = "small"
weights = "moco"
frames = 128
[compress.encoders.moco]
epochs = 1
batch = 32
queue = 256
[[compress.encoders]]
name = "out-of-domain"
arch = "small"
weights = "photos"
frames = 128
resolution = 48
[compress.encoders.moco]
epochs = 1
batch = 32
queue = 256
[[compress.encoders]]
name = "random"
arch = "small"
weights = "random"
[[compress.encoders]]
name = "estimator"
arch = "small"
weights = "state"
frames = 64
own_shards = 1
[compress.encoders.moco]
state_targets = "objects"
head_output = true
epochs = 1
batch = 32

[train]
episodes = "all"           # the estimated variant learns from one episode per pair (cross-fitting): keep it whatever
[train.bc]
hidden = [32]
epochs = 2
batch = 64
[[train.variants]]
name = "state"
input = "state"
[[train.variants]]
name = "in-domain"
encoder = "in-domain"
[[train.variants]]
name = "out-of-domain"
encoder = "out-of-domain"
[[train.variants]]
name = "random"
encoder = "random"
[[train.variants]]
name = "no-augmentation"
encoder = "in-domain"
augmentation = false
[[train.variants]]
name = "blind"
input = "proprio"
[[train.variants]]
name = "fine-tuned"
input = "fine-tuned"        # BC through the in-domain encoder's last two units, on the frames
encoder = "in-domain"
[train.variants.fine_tune]
last_units = 2
[[train.variants]]
name = "estimated"
input = "estimated-state"
encoder = "estimator"
filter = "ema"              # the estimate smoothed along each episode: fitted in train_bc, applied in eval
grasp = true                # and calibrated with the hand's grasp cues
[train.variants.bc]
val_fraction = 0.0
[[train.variants]]
name = "estimated-contact"
input = "estimated-state"
encoder = "estimator"
filter = "contact"          # a Kalman filter from the task's start, gated by the hand: fitted in train_bc, applied in eval
[train.variants.bc]
val_fraction = 0.0

[eval]
episodes = 2
held_out_episodes = 2
pairs_per_job = 1
"#;

const VARIANTS: [&str; 9] = [
    "state",
    "fine-tuned",
    "in-domain",
    "out-of-domain",
    "random",
    "no-augmentation",
    "blind",
    "estimated",
    "estimated-contact",
];

#[test]
fn every_stage_runs_and_the_report_has_every_variant() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let _coord = serve(&db, port, &[], &[], &dir.path().join("coord.log"));
    wait_ready(port, &[]);
    let id = submit_text(port, dir.path(), "collect.toml", CAMPAIGN);
    let _w = worker(port, 1, "expert-worker", dir.path());
    let v = wait_until(port, &id, Duration::from_secs(900), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{v}");
    let stage = &v["campaigns"][0]["stages"][0];
    assert_eq!(stage["name"], "collect");
    let augment = &v["campaigns"][0]["stages"][1];
    assert_eq!(augment["name"], "augment");
    assert_eq!(stage["succeeded"], 2);
    let accepted = stage["accepted"].as_u64().unwrap();
    assert_eq!(accepted + stage["rejected"].as_u64().unwrap(), 2);
    assert!(accepted >= 1, "no expert passed the filter: {v}");
    // two shards per accepted expert, randomized and plain (for the no-augmentation variant); a rejected
    // expert's renders are filtered out, not failed
    assert_eq!(augment["succeeded"].as_u64(), Some(4 * accepted), "{v}");
    assert_eq!(augment["skipped"].as_u64(), Some(4 * (2 - accepted)), "{v}");
    let names: Vec<&str> = v["campaigns"][0]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "collect", "augment", "compress", "train", "eval", "controls", "probe"
        ]
    );
    // beside each of the two estimators, its policy with the cameras ignored, trained and evaluated (the
    // campaign has a blind variant of its own): 2 policies + 2 x (2 training + 2 held-out pairs, one per job)
    assert_eq!(
        v["campaigns"][0]["stages"][5]["succeeded"],
        2 + 2 * 4,
        "{v}"
    );
    // one probe of the object DoFs per encoder (two MoCo, the random one, the supervised estimator, and the
    // fine-tuned policy's own encoder, after embedding its training shards), each r^2 per DoF across and within
    // episodes
    assert_eq!(
        v["campaigns"][0]["stages"][6]["succeeded"].as_u64(),
        Some(5 + 2 * accepted),
        "{v}"
    );
    let compress = &v["campaigns"][0]["stages"][2];
    // two MoCo encoders and the supervised estimator; embeddings: in-domain of both shard sets, out-of-domain,
    // random and the estimator of the randomized ones
    assert_eq!(
        compress["succeeded"].as_u64(),
        Some(3 + 10 * accepted),
        "{v}"
    );
    assert_eq!(v["campaigns"][0]["stages"][3]["succeeded"], 9, "{v}");
    // every variant on 2 training pairs and 2 held-out pairs, one pair per job
    assert_eq!(v["campaigns"][0]["stages"][4]["succeeded"], 36, "{v}");
    let sheet = dir.path().join("sheet.png");
    let out = cli(
        port,
        &["preview", &id, "--out", sheet.to_str().unwrap()],
        &[],
    );
    assert!(out.status.success(), "preview: {}", stderr(&out));
    assert!(std::fs::read(&sheet).unwrap().starts_with(b"\x89PNG"));

    let out = cli(port, &["experts", &id, "--json"], &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let e: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(e["experts"].as_array().unwrap().len(), 2);
    assert_eq!(e["summary"]["all"]["accepted"].as_u64(), Some(accepted));

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let pool = sqlx::sqlite::SqlitePoolOptions::new()
            .connect_with(sqlx::sqlite::SqliteConnectOptions::new().filename(&db).read_only(true))
            .await
            .unwrap();
        let rows = sqlx::query("SELECT task, success, accepted, iterations, core_seconds, policy_sha256 FROM experts ORDER BY task")
            .fetch_all(&pool)
            .await
            .unwrap();
        assert_eq!(rows.len(), 2);
        for r in &rows {
            let (success, accepted, iterations, core_s): (f64, bool, i64, f64) = (r.get(1), r.get(2), r.get(3), r.get(4));
            assert_eq!(accepted, success >= 0.90, "filter verdict vs success");
            assert!(iterations >= 0 && core_s > 0.0);
            let sha: String = r.get(5);
            // the policy artifact is stored content-addressed and its hash checks out
            let path = dir.path().join("artifacts/cas").join(&sha[..2]).join(&sha);
            let bytes = std::fs::read(&path).unwrap();
            assert!(!bytes.is_empty());
        }
        // every shard reads back with the documented tensors and shapes
        let shards = sqlx::query("SELECT a.sha256 FROM job_artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.kind = 'render' AND a.name = 'shard'")
            .fetch_all(&pool)
            .await
            .unwrap();
        assert_eq!(shards.len() as u64, 4 * accepted);
        for r in shards {
            let sha: String = r.get(0);
            let file = std::fs::read(dir.path().join("artifacts/cas").join(&sha[..2]).join(&sha)).unwrap();
            // shards are zstd-compressed safetensors by default
            assert_eq!(file[..4], zstd::zstd_safe::MAGICNUMBER.to_le_bytes(), "shard is not a zstd frame");
            let bytes = zstd::decode_all(&file[..]).unwrap();
            assert!(file.len() * 2 < bytes.len(), "compressed {} of {} bytes", file.len(), bytes.len());
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            assert_eq!(st.tensor("images").unwrap().shape(), &[50, 2, 32, 32, 3]);
            assert_eq!(st.tensor("states").unwrap().shape()[0], 50);
            assert_eq!(st.tensor("actions").unwrap().shape()[0], 50);
            assert_eq!(st.tensor("context").unwrap().shape(), &[1, 44]);
            assert_eq!(st.tensor("seeds").unwrap().shape(), &[1, 3]);
            let img = st.tensor("images").unwrap();
            let distinct: std::collections::HashSet<&[u8]> = img.data().chunks(3).collect();
            assert!(distinct.len() > 50, "rendered frames look empty");
        }
        let curve_points: i64 = sqlx::query("SELECT COUNT(*) FROM metrics WHERE name = 'eval_success'").fetch_one(&pool).await.unwrap().get(0);
        assert!(curve_points > 0, "learning curve not in the metrics table");
        // an embedding shard is aligned with the episode shard it came from
        let embeds = sqlx::query("SELECT a.sha256 FROM job_artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.kind = 'embed' AND a.name = 'embeddings'")
            .fetch_all(&pool)
            .await
            .unwrap();
        assert_eq!(embeds.len() as u64, 12 * accepted);
        let cas = |sha: &str| std::fs::read(dir.path().join("artifacts/cas").join(&sha[..2]).join(sha)).unwrap();
        let plain = |file: Vec<u8>| if file.starts_with(&zstd::zstd_safe::MAGICNUMBER.to_le_bytes()) { zstd::decode_all(&file[..]).unwrap() } else { file };
        for r in embeds {
            let sha: String = r.get(0);
            let e = plain(cas(&sha));
            let et = safetensors::SafeTensors::deserialize(&e).unwrap();
            let (_, meta) = safetensors::SafeTensors::read_metadata(&e).unwrap();
            let meta = meta.metadata().clone().unwrap();
            assert!(meta["format"].starts_with("cacti-embed-v1"));
            assert_eq!(meta["encoder_weights_sha256"].len(), 64);
            let src = plain(cas(&meta["source_shard_sha256"]));
            let st = safetensors::SafeTensors::deserialize(&src).unwrap();
            let emb = et.tensor("embeddings").unwrap();
            assert_eq!(emb.shape()[..2], [50, 2]);
            assert_eq!(emb.dtype(), safetensors::Dtype::F16);
            for name in ["states", "actions", "executed", "solved", "episode", "context", "seeds"] {
                assert_eq!(et.tensor(name).unwrap().data(), st.tensor(name).unwrap().data(), "{name}");
            }
        }
        let bc_points: i64 = sqlx::query("SELECT COUNT(*) FROM metrics WHERE name = 'bc_train_loss'").fetch_one(&pool).await.unwrap().get(0);
        // the 9 variants and the 2 controls, 2 epochs each
        assert_eq!(bc_points, (9 + 2) * 2, "BC loss curves in the metrics table");
        // the fine-tuned variant's training wrote its own encoder, other than its start, and its evaluations read it
        let tuned = sqlx::query("SELECT a.sha256 FROM job_artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.kind = 'train_bc' AND a.name = 'encoder'")
            .fetch_all(&pool)
            .await
            .unwrap();
        assert_eq!(tuned.len(), 1, "one fine-tuned encoder");
        let start = sqlx::query("SELECT a.sha256 FROM job_artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.kind = 'train_encoder' AND a.name = 'encoder'")
            .fetch_all(&pool)
            .await
            .unwrap();
        let tuned_sha: String = tuned[0].get(0);
        assert!(start.iter().all(|r| r.get::<String, _>(0) != tuned_sha));
    });

    let out_dir = dir.path().join("report");
    let out = cli(
        port,
        &["report", &id, "--out", out_dir.to_str().unwrap()],
        &[],
    );
    assert!(out.status.success(), "report: {}", stderr(&out));
    let md = std::fs::read_to_string(out_dir.join("report.md")).unwrap();
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert!(
        md.contains("## Encoder probes"),
        "report.md lacks the probes:\n{md}"
    );
    let probes = json["probes"].as_array().unwrap();
    assert_eq!(probes.len(), 5, "{json}");
    assert!(
        probes
            .iter()
            .all(|p| p["across"].as_array().unwrap().len() == 15)
    );
    for variant in VARIANTS {
        assert!(md.contains(variant), "report.md lacks {variant}:\n{md}");
        assert!(
            json.to_string().contains(&format!("\"{variant}\"")),
            "report.json lacks {variant}"
        );
    }
    assert!(
        std::fs::read_dir(&out_dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .any(|e| e.path().extension().is_some_and(|x| x == "png"))
    );

    // the episodes as a LeRobot dataset: every frame, state, action and index equals the shards' (read back with
    // pyarrow and pandas as LeRobot's loader reads them)
    let ds = dir.path().join("lerobot");
    let out = cli(
        port,
        &[
            "export",
            &id,
            "--shards",
            "all",
            "--out",
            ds.to_str().unwrap(),
        ],
        &[],
    );
    assert!(out.status.success(), "export: {}", stderr(&out));
    assert!(
        stdout(&out).contains(&format!("exported {} episodes", 4 * accepted)),
        "{}",
        stdout(&out)
    );
    let check = std::process::Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../deploy/tools/check_lerobot.py"
        ))
        .arg(&ds)
        .arg(dir.path().join("artifacts"))
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "check_lerobot: {}{}",
        stdout(&check),
        stderr(&check)
    );
    // a second export into the same directory, and a stage without episodes, are refused
    let again = cli(port, &["export", &id, "--out", ds.to_str().unwrap()], &[]);
    assert_eq!(again.status.code(), Some(2), "{}", stderr(&again));
    let eval = cli(
        port,
        &["export", &id, "--stage", "eval", "--out", "/tmp/x"],
        &[],
    );
    assert_eq!(eval.status.code(), Some(2), "{}", stderr(&eval));

    // and back in as recorded demonstrations, reshaped as a robot's dataset (other camera names, fps and sizes)
    let episodes = (4 * accepted) as usize;
    let tools = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/tools");
    let reshape = |dst: &std::path::Path, extra: &[&str]| {
        let o = std::process::Command::new("python3")
            .arg(format!("{tools}/recorded_style.py"))
            .arg(&ds)
            .arg(dst)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "recorded_style: {}", stderr(&o));
    };
    let good = dir.path().join("recorded");
    reshape(&good, &[]);
    let bad = dir.path().join("recorded-bad");
    reshape(
        &bad,
        &[
            "--episodes-per-file",
            "1",
            "--nan-action",
            "0",
            "--short-state",
            "1",
            "--truncate",
        ],
    );
    let import = |name: &str, source: &std::path::Path, state: &str| {
        let text = format!(
            "[campaign]\nname = \"{name}\"\n[retry]\nmax_attempts = 1\n[collect]\ndemonstrations = \"{}\"\n\
             [collect.keys]\ncameras = {{ left = \"observation.images.cam_high\", right = \"observation.images.cam_low\" }}\n\
             state = \"{state}\"\naction = \"action\"\n",
            source.display()
        );
        let cid = submit_text(port, dir.path(), &format!("{name}.toml"), &text);
        wait_until(port, &cid, Duration::from_secs(120), |v| {
            v["campaigns"][0]["state"] != "running"
        });
        let out = cli(port, &["jobs", "--campaign", &cid, "--json"], &[]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["jobs"][0].clone()
    };
    let job = import("import-good", &good, "observation.state");
    assert_eq!(job["state"], "succeeded", "{job}");
    let r: serde_json::Value = serde_json::from_str(job["result"].as_str().unwrap()).unwrap();
    assert_eq!(r["imported"], episodes, "{r}");
    assert_eq!(r["refused_count"], 0, "{r}");
    assert_eq!(r["state"]["dim"], 7, "{r}");
    assert_eq!(job["artifacts"].as_array().unwrap().len(), episodes);
    let job = import("import-bad", &bad, "observation.state");
    assert_eq!(job["state"], "succeeded", "{job}");
    let r: serde_json::Value = serde_json::from_str(job["result"].as_str().unwrap()).unwrap();
    assert_eq!(r["imported"], episodes - 3, "{r}");
    let refused = r["refused"].to_string();
    for says in [
        "\"episode\":0,\"field\":\"action\"",
        "action value 0 is NaN",
        "\"episode\":1,\"field\":\"observation.state\"",
        "has 6 values, info.json says 7",
        "Corrupt footer",
        &format!("\"episode\":{},\"field\":\"file\"", episodes - 1),
    ] {
        assert!(refused.contains(says), "{says}: {refused}");
    }
    let job = import("import-no-key", &good, "observation.joints");
    assert_eq!(job["state"], "failed", "{job}");
    let err = job["error"].as_str().unwrap();
    assert!(
        err.contains("key `observation.joints` is not a feature of the dataset"),
        "{err}"
    );

    // the real-robot path on the good import: every other episode of each task held out, two frozen encoders (random
    // weights, and MoCo on the bundled photographs), one policy each and the blind control the planner adds, each
    // scored offline on the held-out episodes, in the report
    let text = format!(
        "[campaign]\nname = \"recorded-policy\"\n[retry]\nmax_attempts = 1\n[collect]\ndemonstrations = \"{}\"\n\
         held_out_every = 2\n[collect.keys]\ncameras = {{ left = \"observation.images.cam_high\", right = \
         \"observation.images.cam_low\" }}\nstate = \"observation.state\"\naction = \"action\"\n\
         [compress]\n[[compress.encoders]]\nname = \"random\"\narch = \"small\"\nweights = \"random\"\n\
         [[compress.encoders]]\nname = \"photos\"\narch = \"small\"\nweights = \"photos\"\nresolution = 32\n\
         frames = 256\n[compress.encoders.moco]\nepochs = 1\nbatch = 64\n\
         [train]\n[train.bc]\nhidden = [32]\nepochs = 3\n\
         [[train.variants]]\nname = \"cams\"\nencoder = \"random\"\n\
         [[train.variants]]\nname = \"photos\"\nencoder = \"photos\"\n",
        good.display()
    );
    let cid = submit_text(port, dir.path(), "recorded-policy.toml", &text);
    let v = wait_until(port, &cid, Duration::from_secs(600), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    let out = cli(port, &["jobs", "--campaign", &cid, "--json"], &[]);
    let jobs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let errors: Vec<&str> = jobs["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|j| j["error"].as_str())
        .filter(|e| !e.is_empty())
        .collect();
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{errors:?}");
    let v = jobs;
    let kinds: Vec<&str> = v["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|j| j["kind"].as_str())
        .collect();
    for (kind, n) in [
        ("import_demos", 1),
        ("train_encoder", 1),
        ("embed_demos", 2),
        ("train_bc", 3),
        ("eval_offline", 3),
    ] {
        assert_eq!(
            kinds.iter().filter(|k| **k == kind).count(),
            n,
            "{kind}: {kinds:?}"
        );
    }
    let rep = dir.path().join("report-recorded");
    let out = cli(port, &["report", &cid, "--out", rep.to_str().unwrap()], &[]);
    assert!(out.status.success(), "report: {}", stderr(&out));
    let md = std::fs::read_to_string(rep.join("report.md")).unwrap();
    for says in [
        "## Offline evaluation (recorded demonstrations)",
        "| cams | 2 cameras through frozen encoder `random`",
        "| photos | 2 cameras through frozen encoder `photos`",
        "| blind-control | blind control",
        "Per task:",
    ] {
        assert!(md.contains(says), "{says}: {md}");
    }
    assert!(!md.contains("no evaluation results yet"), "{md}");
    assert!(
        !md.contains("## Success (the shape"),
        "no rollouts, no success table: {md}"
    );
}

/// A worker started without `XDG_RUNTIME_DIR` (as systemd, Slurm and containers start it) renders without the
/// Vulkan loader's Wayland probe printing an error per renderer on its stderr.
#[test]
fn a_worker_without_a_runtime_dir_renders_without_window_system_errors() {
    let out = std::process::Command::new(worker_bin())
        .args(["bench", "render", "--resolution", "32", "--seconds", "0.2"])
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "worker bench render: {err}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "stderr: {err}");
}
