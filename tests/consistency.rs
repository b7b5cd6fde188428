//! The checks every fault case ends with, read straight from the database file: no job succeeded twice in one run
//! (a job runs again only after a `reproduce` event: its outputs were lost) in the event log, job states agree with
//! the events, every stored artifact's bytes match its hash, and the campaign's `status --json` agrees with the
//! database.

// each test target that includes this module uses part of it
#![allow(dead_code)]

use sqlx::Row;
use std::collections::HashMap;
use std::path::Path;

/// A read-only connection to a database file, also while a coordinator serves from it.
pub async fn read_only(db: &Path) -> sqlx::SqlitePool {
    sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(db)
                .read_only(true),
        )
        .await
        .unwrap()
}

/// Row counts of `tables`, in order.
pub async fn counts(pool: &sqlx::SqlitePool, tables: &[&str]) -> Vec<(String, i64)> {
    let mut out = Vec::with_capacity(tables.len());
    for t in tables {
        let n: i64 = sqlx::query(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {t}")))
            .fetch_one(pool)
            .await
            .unwrap()
            .get(0);
        out.push((t.to_string(), n));
    }
    out
}

/// What the database says about one campaign.
#[derive(Debug, Default)]
pub struct Checked {
    pub jobs: i64,
    pub by_state: HashMap<String, i64>,
    pub expired: i64,
    pub artifacts: i64,
}

/// Runs the checks (panicking with what is wrong) and returns the counts.
pub fn check(
    db: &Path,
    artifacts_dir: &Path,
    campaign: &str,
    status: &serde_json::Value,
) -> Checked {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let pool = read_only(db).await;
        let mut out = Checked::default();
        out.jobs = sqlx::query("SELECT COUNT(*) FROM campaign_jobs WHERE campaign_id = ?")
            .bind(campaign)
            .fetch_one(&pool)
            .await
            .unwrap()
            .get(0);
        let doubles: i64 = sqlx::query(
            // a job runs again only when its outputs were lost (a `reproduce` event): one success per run
            "SELECT COUNT(*) FROM (SELECT job_id FROM events WHERE kind IN ('succeeded', 'reproduce') GROUP BY job_id \
             HAVING SUM(kind = 'succeeded') > 1 + SUM(kind = 'reproduce'))",
        )
        .fetch_one(&pool)
        .await
        .unwrap()
        .get(0);
        assert_eq!(doubles, 0, "a job succeeded twice");
        let rows = sqlx::query(
            "SELECT s.state, COUNT(*), SUM((SELECT COALESCE(SUM(CASE e.kind WHEN 'succeeded' THEN 1 ELSE -1 END), 0) FROM events e \
             WHERE e.job_id = s.job_id AND e.kind IN ('succeeded', 'reproduce'))) \
             FROM job_state s JOIN campaign_jobs cj ON cj.job_id = s.job_id WHERE cj.campaign_id = ? GROUP BY s.state",
        )
        .bind(campaign)
        .fetch_all(&pool)
        .await
        .unwrap();
        for r in rows {
            let (state, n, successes): (String, i64, i64) = (r.get(0), r.get(1), r.get(2));
            if state == "succeeded" {
                assert_eq!(n, successes, "succeeded jobs vs success events");
            } else {
                assert_eq!(successes, 0, "{state} jobs with success events");
            }
            out.by_state.insert(state, n);
        }
        let stages = status["campaigns"][0]["stages"].as_array().unwrap();
        let sum = |k: &str| stages.iter().map(|s| s[k].as_i64().unwrap()).sum::<i64>();
        assert_eq!(sum("total"), out.jobs, "status total vs database");
        for k in ["succeeded", "skipped", "failed"] {
            assert_eq!(
                sum(k),
                *out.by_state.get(k).unwrap_or(&0),
                "status {k} vs database"
            );
        }
        out.expired = sqlx::query("SELECT COUNT(*) FROM events WHERE kind = 'expired'")
            .fetch_one(&pool)
            .await
            .unwrap()
            .get(0);
        // every artifact's stored bytes hash to its name
        let arts = sqlx::query("SELECT sha256, size FROM artifacts")
            .fetch_all(&pool)
            .await
            .unwrap();
        for a in arts {
            let (sha, size): (String, i64) = (a.get(0), a.get(1));
            let path = find_object(artifacts_dir, &sha)
                .unwrap_or_else(|| panic!("artifact {sha} is not in {}", artifacts_dir.display()));
            let bytes = std::fs::read(&path).unwrap();
            assert_eq!(bytes.len() as i64, size, "artifact {sha} size");
            assert_eq!(sha256_hex(&bytes), sha, "artifact {sha} bytes do not match its hash");
            out.artifacts += 1;
        }
        out
    })
}

/// Where a file:// artifact store keeps the object `sha` (`cas/<first two hex digits>/<sha>`).
fn find_object(root: &Path, sha: &str) -> Option<std::path::PathBuf> {
    let p = root.join("cas").join(sha.get(..2)?).join(sha);
    p.is_file().then_some(p)
}

fn sha256_hex(b: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(b))
}

/// Events of one kind in the event log.
pub fn event_count(db: &Path, kind: &str) -> i64 {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let pool = read_only(db).await;
        sqlx::query("SELECT COUNT(*) FROM events WHERE kind = ?")
            .bind(kind)
            .fetch_one(&pool)
            .await
            .unwrap()
            .get(0)
    })
}
