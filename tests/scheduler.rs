//! The scheduler end to end: a coordinator and two worker processes run a 600-job DAG; one worker and then the
//! coordinator are killed with SIGKILL mid-run and the coordinator is restarted on the same database. The campaign
//! completes, every job succeeds exactly once in the event log, and `status --json` agrees with the database.

mod consistency;

use cacti_e2e::*;
use std::time::{Duration, Instant};

const CAMPAIGN: &str = r#"
[campaign]
name = "e2e-crash"

[retry]
max_attempts = 5
backoff_initial_ms = 100
backoff_max_ms = 500

[bench]
seed = 42

[[bench.stages]]
name = "collect"
count = 300
work = "sleep"
duration_ms = 30
fail_prob = 0.05
gate_min_score = 0.1

[[bench.stages]]
name = "augment"
count = 200
work = "busy"
duration_ms = 5
depends_on = ["collect"]
artifact_bytes = 2048

[[bench.stages]]
name = "train"
count = 1
work = "sleep"
duration_ms = 200
depends_on = ["augment"]
deps = "all"

[[bench.stages]]
name = "eval"
count = 99
work = "sleep"
duration_ms = 20
depends_on = ["train"]
"#;

fn finished(v: &serde_json::Value) -> u64 {
    v["campaigns"][0]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            s["succeeded"].as_u64().unwrap()
                + s["skipped"].as_u64().unwrap()
                + s["failed"].as_u64().unwrap()
        })
        .sum()
}

#[test]
fn kill9_worker_and_coordinator_then_complete_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let ttl = ["--lease-ttl-s", "2"];
    let mut coord = serve(&db, port, &ttl, &[], &dir.path().join("coord1.log"));
    wait_ready(port, &[]);
    let id = submit_text(port, dir.path(), "campaign.toml", CAMPAIGN);
    let spec = dir.path().join("campaign.toml");
    // resubmitting the same campaign is a no-op
    let again = cli(port, &["submit", spec.to_str().unwrap()], &[]);
    assert_eq!(stdout(&again).trim(), id);
    assert!(stderr(&again).contains("0 new"), "{}", stderr(&again));

    let mut a = worker(port, 4, "a", dir.path());
    let mut b = worker(port, 4, "b", dir.path());
    // let some work finish, then kill worker a while it holds leases
    wait_until(port, &id, Duration::from_secs(60), |v| finished(v) >= 100);
    a.kill9();
    wait_until(port, &id, Duration::from_secs(60), |v| finished(v) >= 250);
    coord.kill9();
    std::thread::sleep(Duration::from_millis(500));
    let _coord2 = serve(&db, port, &ttl, &[], &dir.path().join("coord2.log"));
    wait_ready(port, &[]);
    let mut c = worker(port, 4, "c", dir.path());
    let v = wait_until(port, &id, Duration::from_secs(120), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{v}");

    b.terminate();
    c.terminate();
    assert!(
        b.wait_exit(Duration::from_secs(20))
            .is_some_and(|s| s.success()),
        "worker b did not drain and exit"
    );
    assert!(
        c.wait_exit(Duration::from_secs(20))
            .is_some_and(|s| s.success()),
        "worker c did not drain and exit"
    );

    let c = consistency::check(&db, &dir.path().join("artifacts"), &id, &v);
    assert_eq!(c.jobs, 600);
    assert_eq!(*c.by_state.get("failed").unwrap_or(&0), 0);
    // the kill left traces: a lease expired or was retried, and the gate filtered some experts
    assert!(c.expired > 0, "the killed worker's leases never expired");
    let stages = v["campaigns"][0]["stages"].as_array().unwrap();
    let skipped: i64 = stages.iter().map(|s| s["skipped"].as_i64().unwrap()).sum();
    let rejected = stages[0]["rejected"].as_i64().unwrap();
    assert!(
        rejected > 0 && skipped > 0,
        "gate: rejected {rejected}, skipped {skipped}"
    );
    // artifacts of augment jobs were recorded, and their stored bytes match their hashes
    assert!(c.artifacts > 0);
}

#[test]
fn sigterm_drains_a_worker_and_gives_back_its_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let spec = dir.path().join("slow.toml");
    std::fs::write(
        &spec,
        "[campaign]\nname = \"drain\"\n[[bench.stages]]\nname = \"slow\"\ncount = 6\nwork = \"sleep\"\nduration_ms = 3000\n",
    )
    .unwrap();
    let port = free_port();
    let _coord = serve(
        &db,
        port,
        &["--lease-ttl-s", "30"],
        &[],
        &dir.path().join("coord.log"),
    );
    wait_ready(port, &[]);
    let out = cli(port, &["submit", spec.to_str().unwrap()], &[]);
    let id = stdout(&out).trim().to_string();
    let mut w = worker_with(
        port,
        "drainer",
        dir.path(),
        &[
            "--slots",
            "2",
            "--prefetch",
            "2",
            "--drain-timeout-s",
            "0.5",
        ],
    );
    // wait until it holds leases, then SIGTERM it
    wait_until(port, &id, Duration::from_secs(20), |v| {
        v["campaigns"][0]["stages"][0]["leased"].as_u64() == Some(4)
    });
    let t = Instant::now();
    w.terminate();
    let st = w
        .wait_exit(Duration::from_secs(10))
        .expect("worker did not exit after SIGTERM");
    assert!(st.success(), "worker exit status {st:?}");
    assert!(
        t.elapsed() < Duration::from_secs(3),
        "drain took {:?}",
        t.elapsed()
    );
    // everything it held is ready again at once (no lease expiry needed), and nothing was charged as an attempt
    let v = wait_until(port, &id, Duration::from_secs(5), |v| {
        v["campaigns"][0]["stages"][0]["ready"].as_u64() == Some(6)
    });
    assert_eq!(v["campaigns"][0]["stages"][0]["leased"], 0);
    let workers: serde_json::Value =
        serde_json::from_slice(&cli(port, &["workers", "--json"], &[]).stdout).unwrap();
    assert_eq!(workers["workers"][0]["state"], "gone", "{workers}");
    // another worker finishes the campaign
    let _w2 = worker(port, 6, "finisher", dir.path());
    let v = wait_until(port, &id, Duration::from_secs(30), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded");
}

#[test]
fn sigterm_while_the_coordinator_is_down_drops_expired_reports_and_exits() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let spec = dir.path().join("slow.toml");
    std::fs::write(
        &spec,
        "[campaign]\nname = \"orphan\"\n[[bench.stages]]\nname = \"slow\"\ncount = 2\nwork = \"sleep\"\nduration_ms = 1500\n",
    )
    .unwrap();
    let port = free_port();
    let coord_log = dir.path().join("coord.log");
    let mut coord = serve(&db, port, &["--lease-ttl-s", "2"], &[], &coord_log);
    wait_ready(port, &[]);
    let id = stdout(&cli(port, &["submit", spec.to_str().unwrap()], &[]))
        .trim()
        .to_string();
    let mut w = worker_with(
        port,
        "orphan",
        dir.path(),
        &["--slots", "2", "--drain-timeout-s", "60"],
    );
    wait_until(port, &id, Duration::from_secs(20), |v| {
        v["campaigns"][0]["stages"][0]["leased"].as_u64() == Some(2)
    });
    // the grant is durable before its answer is sent: give the answer time to reach the worker
    std::thread::sleep(Duration::from_millis(400));
    // the coordinator dies, then the worker is told to stop: its jobs finish, their reports cannot land, and once
    // the leases are past their deadline it gives up on them instead of waiting out the 60 s drain
    coord.kill9();
    let t = Instant::now();
    w.terminate();
    let st = w
        .wait_exit(Duration::from_secs(30))
        .expect("worker did not exit after SIGTERM with its coordinator down");
    let took = t.elapsed();
    assert!(st.success(), "worker exit status {st:?}");
    assert!(took < Duration::from_secs(15), "drain took {took:?}");
    let log = std::fs::read_to_string(dir.path().join("orphan.log")).unwrap();
    assert!(log.contains("dropped results"), "{log}");
    assert!(log.contains("dropped=2"), "{log}");
    println!(
        "drain with the coordinator down: exited after {took:?}, dropped 2 unacknowledged results"
    );
    // a new coordinator on the same database runs the two jobs again elsewhere
    let _coord = serve(&db, port, &["--lease-ttl-s", "2"], &[], &coord_log);
    wait_ready(port, &[]);
    let _w2 = worker(port, 2, "finisher", dir.path());
    let v = wait_until(port, &id, Duration::from_secs(30), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded");
}

#[test]
fn a_backup_taken_while_serving_restores_and_the_campaign_carries_on() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let log = dir.path().join("coord.log");
    let mut coord = serve(&db, port, &["--lease-ttl-s", "2"], &[], &log);
    wait_ready(port, &[]);
    let id = submit_text(
        port,
        dir.path(),
        "b.toml",
        "[campaign]\nname = \"backup\"\n[[bench.stages]]\nname = \"a\"\ncount = 60\nwork = \"sleep\"\nduration_ms = 50\n\
         [[bench.stages]]\nname = \"b\"\ncount = 20\nwork = \"sleep\"\nduration_ms = 50\ndepends_on = [\"a\"]\n",
    );
    let w = worker(port, 2, "w1", dir.path());
    wait_until(port, &id, Duration::from_secs(30), |v| {
        v["campaigns"][0]["stages"][0]["succeeded"].as_u64() >= Some(10)
    });
    // the copy is taken while jobs complete
    let copy = dir.path().join("copy.db");
    let out = cli(
        port,
        &[
            "backup",
            "--db",
            db.to_str().unwrap(),
            copy.to_str().unwrap(),
        ],
        &[],
    );
    assert!(out.status.success(), "backup: {}", stderr(&out));
    let again = cli(
        port,
        &[
            "backup",
            "--db",
            db.to_str().unwrap(),
            copy.to_str().unwrap(),
        ],
        &[],
    );
    assert!(!again.status.success());
    assert!(stderr(&again).contains("exists"), "{}", stderr(&again));
    drop(w);
    coord.kill9();
    // a coordinator on the copy (same artifacts) finishes the campaign
    std::fs::rename(&copy, dir.path().join("restored.db")).unwrap();
    let restored = dir.path().join("restored.db");
    // (leases the copy holds expire after one TTL and run again)
    let _coord = serve(
        &restored,
        port,
        &["--lease-ttl-s", "2"],
        &[],
        &dir.path().join("restored.log"),
    );
    wait_ready(port, &[]);
    let v = status_json(port, &id);
    // (status reads memory, which runs a commit ahead of the file: compare with what had surely been committed)
    assert!(
        v["campaigns"][0]["stages"][0]["succeeded"].as_u64() >= Some(10),
        "the copy keeps what had succeeded when it was taken: {v}"
    );
    let _w2 = worker(port, 4, "w2", dir.path());
    let v = wait_until(port, &id, Duration::from_secs(60), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{v}");
}

#[test]
fn the_metrics_endpoint_is_scraped_and_parsed() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let (port, mport) = (free_port(), free_port());
    let maddr = format!("127.0.0.1:{mport}");
    let _coord = serve(
        &db,
        port,
        &["--metrics-listen", &maddr],
        &[],
        &dir.path().join("coord.log"),
    );
    wait_ready(port, &[]);
    let id = submit_text(
        port,
        dir.path(),
        "m.toml",
        "[campaign]\nname = \"metrics\"\n[[bench.stages]]\nname = \"collect\"\ncount = 20\nwork = \"noop\"\nartifact_bytes = 100\n",
    );
    let _w = worker(port, 2, "w1", dir.path());
    wait_until(port, &id, Duration::from_secs(30), |v| {
        v["campaigns"][0]["state"] == "succeeded"
    });
    let (status, body) = http_get(mport, "/metrics");
    assert!(status.contains("200"), "{status}");
    // parse every sample line: name{labels} value
    let mut samples = std::collections::HashMap::new();
    for line in body
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let (name, value) = line.rsplit_once(' ').unwrap();
        let v: f64 = value
            .parse()
            .unwrap_or_else(|_| panic!("bad value in `{line}`"));
        assert!(name.starts_with("cacti_"), "one prefix: {line}");
        samples.insert(name.to_string(), v);
    }
    for line in body.lines().filter(|l| l.starts_with("# TYPE")) {
        let mut f = line.split_whitespace().skip(2);
        let (name, kind) = (f.next().unwrap(), f.next().unwrap());
        if kind == "counter" {
            assert!(
                body.contains(&format!("{name}_total ")),
                "counters end in _total: {name}"
            );
        }
    }
    assert_eq!(
        samples["cacti_jobs{kind=\"bench.noop\",state=\"succeeded\"}"],
        20.0
    );
    assert!(samples["cacti_job_completions_total"] >= 20.0);
    assert!(samples["cacti_leases_total"] >= 20.0);
    assert_eq!(samples["cacti_workers_alive"], 1.0);
    assert_eq!(samples["cacti_artifacts_stored_bytes_total"], 2000.0);
    assert!(samples["cacti_db_commit_duration_seconds_count"] >= 1.0);
    assert!(samples["cacti_lease_duration_seconds_count"] >= 1.0);
    assert!(body.ends_with("# EOF\n"));
    assert!(http_get(mport, "/other").0.contains("404"));
}

#[test]
fn coordinator_logs_prints_a_jobs_progress_and_its_failures() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let _coord = serve(&db, port, &[], &[], &dir.path().join("coord.log"));
    wait_ready(port, &[]);
    // every attempt sleeps (progress "sleeping") and then fails: two attempts, then the job fails for good
    let id = submit_text(
        port,
        dir.path(),
        "logs.toml",
        "[campaign]\nname = \"logs\"\n[retry]\nmax_attempts = 2\nbackoff_initial_ms = 100\nbackoff_max_ms = 100\n\
[[bench.stages]]\nname = \"collect\"\ncount = 1\nwork = \"sleep\"\nduration_ms = 300\nfail_prob = 1.0\n",
    );
    let _w = worker(port, 1, "w1", dir.path());
    wait_until(port, &id, Duration::from_secs(30), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    let jobs = cli(port, &["jobs", "--campaign", &id, "--json"], &[]);
    assert!(jobs.status.success(), "{}", stderr(&jobs));
    let v: serde_json::Value = serde_json::from_slice(&jobs.stdout).unwrap();
    let job = v["jobs"][0]["id"].as_str().unwrap().to_string();
    // a unique prefix names the job too
    let out = cli(port, &["logs", &job[..8]], &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let lines: Vec<&str> = text.lines().collect();
    for attempt in [1, 2] {
        assert!(
            lines
                .iter()
                .any(|l| l.contains(&format!("#{attempt} info  sleeping"))),
            "attempt {attempt}'s progress:\n{text}"
        );
        assert!(
            lines.iter().any(|l| l.contains(&format!("#{attempt} error"))
                && l.contains("injected failure")),
            "attempt {attempt}'s error:\n{text}"
        );
    }
    // --follow returns once the job is finished, saying how it ended
    let out = cli(port, &["logs", &job, "--follow"], &[]);
    assert!(
        stdout(&out).trim_end().ends_with("failed)"),
        "{}",
        stdout(&out)
    );
    // an unknown job is NotFound, a short prefix is refused
    let out = cli(port, &["logs", "0123456789abcdef"], &[]);
    assert_eq!(out.status.code(), Some(2), "NotFound is bad input");
    assert!(
        stderr(&out).contains("0123456789abcdef"),
        "{}",
        stderr(&out)
    );
    let out = cli(port, &["logs", "abc"], &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("at least 6"), "{}", stderr(&out));
}
