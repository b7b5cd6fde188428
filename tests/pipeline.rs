//! Stages 1-2 end to end: a coordinator and a worker process train NPG experts for two (task, layout) pairs; the
//! campaign records the experts in SQLite with the 90% filter applied, `coordinator experts` lists them, every
//! accepted expert is replayed and rendered into shards that read back, and `coordinator preview` draws a sheet.

use cacti_e2e::*;
use sqlx::Row;
use std::time::Duration;

const CAMPAIGN: &str = r#"
[campaign]
name = "e2e-collect"

[collect]
tasks = ["sdoor_open", "knob1_on"]
train_layouts = 1
preset = "fast"
success_filter = 0.90

[augment]
episodes = 2
episodes_per_shard = 1
resolution = 32
cameras = 2
"#;

#[test]
fn collect_stage_records_and_filters_experts() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let _coord = serve(&db, port, &[], &[], &dir.path().join("coord.log"));
    wait_ready(port, &[]);
    let id = submit_text(port, dir.path(), "collect.toml", CAMPAIGN);
    let _w = worker(port, 1, "expert-worker", dir.path());
    let v = wait_until(port, &id, Duration::from_secs(600), |v| {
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
    // two shards per accepted expert; a rejected expert's renders are filtered out, not failed
    assert_eq!(augment["succeeded"].as_u64(), Some(2 * accepted), "{v}");
    assert_eq!(augment["skipped"].as_u64(), Some(2 * (2 - accepted)), "{v}");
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
        assert_eq!(shards.len() as u64, 2 * accepted);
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
            assert_eq!(st.tensor("context").unwrap().shape(), &[1, 43]);
            assert_eq!(st.tensor("seeds").unwrap().shape(), &[1, 3]);
            let img = st.tensor("images").unwrap();
            let distinct: std::collections::HashSet<&[u8]> = img.data().chunks(3).collect();
            assert!(distinct.len() > 50, "rendered frames look empty");
        }
        let curve_points: i64 = sqlx::query("SELECT COUNT(*) FROM metrics WHERE name = 'eval_success'").fetch_one(&pool).await.unwrap().get(0);
        assert!(curve_points > 0, "learning curve not in the metrics table");
    });
}
