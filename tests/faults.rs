//! The fault suite: a real coordinator and real workers on a DAG with artifacts, one fault injected per case, each
//! ending with the same checks (`consistency::check`): the campaign finished, no job succeeded twice in the event
//! log, job states agree with the events, every stored artifact's bytes match its hash, and `status --json` agrees
//! with the database. Each case prints what was injected and what was lost (must be 0).

mod consistency;

use cacti_e2e::*;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const DAG: &str = "[campaign]\nname = \"faults\"\n[retry]\nmax_attempts = 6\nbackoff_initial_ms = 100\nbackoff_max_ms = 400\n\
[[bench.stages]]\nname = \"collect\"\ncount = 120\nwork = \"sleep\"\nduration_ms = 250\nartifact_bytes = 512\n\
[[bench.stages]]\nname = \"train\"\ncount = 20\nwork = \"sleep\"\nduration_ms = 50\ndepends_on = [\"collect\"]\nartifact_bytes = 256\n";

fn signal(p: &Proc, sig: &str) {
    let ok = std::process::Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(p.child.id().to_string())
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -{sig}");
}

fn leased(v: &serde_json::Value) -> u64 {
    v["campaigns"][0]["stages"][0]["leased"]
        .as_u64()
        .unwrap_or(0)
}

fn wait_done(port: u16, id: &str) -> serde_json::Value {
    let v = wait_until(port, id, Duration::from_secs(120), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{v}");
    v
}

fn no_panic_in(dir: &std::path::Path) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "log") {
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            assert!(
                !text.contains("panicked"),
                "panic in {}:\n{text}",
                p.display()
            );
        }
    }
}

/// Worker attempts leased after `since_ms` by the worker named `name`.
fn leases_after(db: &std::path::Path, name: &str, since_ms: i64) -> i64 {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        use sqlx::Row;
        let pool = consistency::read_only(db).await;
        sqlx::query(
            "SELECT COUNT(*) FROM attempts a JOIN workers w ON w.id = a.worker_id WHERE w.name = ? AND a.leased_ms > ?",
        )
        .bind(name)
        .bind(since_ms)
        .fetch_one(&pool)
        .await
        .unwrap()
        .get(0)
    })
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

#[test]
fn a_zombie_worker_frozen_past_its_ttl_is_fenced_and_carries_on() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let _coord = serve(
        &db,
        port,
        &["--lease-ttl-s", "2"],
        &[],
        &dir.path().join("coord.log"),
    );
    wait_ready(port, &[]);
    let id = submit_text(port, dir.path(), "dag.toml", DAG);
    let zombie = worker(port, 4, "zombie", dir.path());
    wait_until(port, &id, Duration::from_secs(20), |v| leased(v) >= 4);
    std::thread::sleep(Duration::from_millis(300));
    signal(&zombie, "STOP");
    let _healthy = worker(port, 4, "healthy", dir.path());
    // frozen for 2 TTLs: its leases expire and its jobs run on the healthy worker
    std::thread::sleep(Duration::from_secs(4));
    let thawed_at = now_ms();
    signal(&zombie, "CONT");
    let v = wait_done(port, &id);
    let c = consistency::check(&db, &dir.path().join("artifacts"), &id, &v);
    assert!(c.expired >= 1, "the frozen worker's leases never expired");
    let fresh = leases_after(&db, "zombie", thawed_at);
    assert!(fresh > 0, "the thawed worker got no fresh lease");
    no_panic_in(dir.path());
    println!(
        "zombie: injected SIGSTOP for 4 s (TTL 2 s) on a worker holding 4 leases; {} leases expired; thawed, it took {fresh} fresh leases; {} jobs, {} artifacts verified; lost 0",
        c.expired, c.jobs, c.artifacts
    );
}

/// A TCP proxy that forwards both ways until `blackhole` is set; then it reads and drops every byte, so the
/// connections stay open and silent, like a network partition that drops packets.
fn proxy(upstream: u16, blackhole: Arc<AtomicBool>) -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for c in l.incoming().flatten() {
            let Ok(u) = TcpStream::connect(("127.0.0.1", upstream)) else {
                continue;
            };
            for (mut from, mut to) in [(c.try_clone().unwrap(), u.try_clone().unwrap()), (u, c)] {
                let bh = blackhole.clone();
                std::thread::spawn(move || {
                    let mut buf = [0u8; 16384];
                    loop {
                        match from.read(&mut buf) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                if !bh.load(Ordering::Relaxed) && to.write_all(&buf[..n]).is_err() {
                                    break;
                                }
                            }
                        }
                    }
                    let _ = to.shutdown(std::net::Shutdown::Both);
                });
            }
        }
    });
    port
}

#[test]
fn a_partitioned_worker_loses_its_leases_and_its_late_reports_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let mport = free_port();
    let maddr = format!("127.0.0.1:{mport}");
    let _coord = serve(
        &db,
        port,
        &["--lease-ttl-s", "2", "--metrics-listen", &maddr],
        &[],
        &dir.path().join("coord.log"),
    );
    wait_ready(port, &[]);
    // enough work that some is left when the partition heals
    let id = submit_text(
        port,
        dir.path(),
        "dag.toml",
        &DAG.replace("count = 120", "count = 360"),
    );
    let cut = Arc::new(AtomicBool::new(false));
    let via = proxy(port, cut.clone());
    let _far = worker(via, 4, "far", dir.path());
    wait_until(port, &id, Duration::from_secs(20), |v| leased(v) >= 4);
    std::thread::sleep(Duration::from_millis(300));
    cut.store(true, Ordering::Relaxed);
    let t = Instant::now();
    let _near = worker(port, 4, "near", dir.path());
    // its leases expire and the jobs run on the worker that can reach the coordinator
    std::thread::sleep(Duration::from_secs(4));
    let healed_at = now_ms();
    cut.store(false, Ordering::Relaxed);
    let v = wait_done(port, &id);
    let c = consistency::check(&db, &dir.path().join("artifacts"), &id, &v);
    assert!(
        c.expired >= 1,
        "the partitioned worker's leases never expired"
    );
    let (_, body) = http_get(mport, "/metrics");
    let stale = metric(&body, "cacti_stale_reports_total").unwrap();
    let far_log = std::fs::read_to_string(dir.path().join("far.log")).unwrap_or_default();
    assert!(
        stale >= 1.0,
        "the healed worker's late reports were not refused; its log:\n{far_log}"
    );
    let fresh = leases_after(&db, "far", healed_at);
    assert!(fresh > 0, "the healed worker never leased again");
    no_panic_in(dir.path());
    println!(
        "partition: black-holed a worker's connection for {:.1} s (TTL 2 s) while it held 4 leases; {} leases expired; healed, {stale} late reports refused as stale and it took {fresh} fresh leases; {} jobs, {} artifacts verified; lost 0",
        t.elapsed().as_secs_f64().min(4.0),
        c.expired,
        c.jobs,
        c.artifacts
    );
}

fn finished(v: &serde_json::Value) -> u64 {
    v["campaigns"][0]["stages"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|s| s["succeeded"].as_u64().unwrap_or(0) + s["skipped"].as_u64().unwrap_or(0))
                .sum()
        })
        .unwrap_or(0)
}

#[test]
fn repeated_kill9_of_workers_and_the_coordinator_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let ttl = ["--lease-ttl-s", "2"];
    let mut coord = serve(&db, port, &ttl, &[], &dir.path().join("coord-0.log"));
    wait_ready(port, &[]);
    let id = submit_text(
        port,
        dir.path(),
        "dag.toml",
        &DAG.replace("count = 120", "count = 400")
            .replace("duration_ms = 250", "duration_ms = 150"),
    );
    let total = 420;
    let mut workers = vec![
        worker(port, 4, "w0-0", dir.path()),
        worker(port, 4, "w1-0", dir.path()),
    ];
    let (mut worker_kills, mut coord_kills) = (0, 0);
    for round in 1..=6u64 {
        wait_until(port, &id, Duration::from_secs(60), |v| {
            finished(v) >= round * total / 8
        });
        // kill -9 one worker mid-run and start a fresh process in its place
        let k = (round % 2) as usize;
        workers[k].kill9();
        worker_kills += 1;
        workers[k] = worker(port, 4, &format!("w{k}-{round}"), dir.path());
        if round % 3 == 0 {
            coord.kill9();
            coord_kills += 1;
            coord = serve(
                &db,
                port,
                &ttl,
                &[],
                &dir.path().join(format!("coord-{round}.log")),
            );
            wait_ready(port, &[]);
        }
    }
    let v = wait_done(port, &id);
    let c = consistency::check(&db, &dir.path().join("artifacts"), &id, &v);
    assert_eq!(c.jobs, total as i64);
    no_panic_in(dir.path());
    println!(
        "kill -9: {worker_kills} worker kills (each restarted) and {coord_kills} coordinator kills mid-run; {} leases expired; {} jobs succeeded exactly once, {} artifacts verified; lost 0",
        c.expired,
        c.by_state.get("succeeded").copied().unwrap_or(0),
        c.artifacts
    );
}

/// Every object file under a file:// store's `cas/`, oldest first.
fn objects(artifacts: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for d in std::fs::read_dir(artifacts.join("cas"))
        .into_iter()
        .flatten()
        .flatten()
    {
        for f in std::fs::read_dir(d.path()).into_iter().flatten().flatten() {
            if f.path().is_file() {
                out.push(f.path());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn a_corrupted_and_a_deleted_artifact_are_detected_and_produced_again() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let arts = dir.path().join("artifacts");
    let port = free_port();
    let _coord = serve(
        &db,
        port,
        &["--lease-ttl-s", "5"],
        &[],
        &dir.path().join("coord.log"),
    );
    wait_ready(port, &[]);
    // producers (bench.sleep) and consumers (bench.busy, one input each) run on different workers, so the
    // consumer's worker has nothing cached and reads every input from the store
    let spec = "[campaign]\nname = \"lost\"\n[retry]\nmax_attempts = 3\nbackoff_initial_ms = 100\nbackoff_max_ms = 200\n\
[[bench.stages]]\nname = \"produce\"\ncount = 12\nwork = \"sleep\"\nduration_ms = 50\nartifact_bytes = 4096\n\
[[bench.stages]]\nname = \"consume\"\ncount = 12\nwork = \"busy\"\nduration_ms = 20\ndepends_on = [\"produce\"]\nartifact_bytes = 64\n";
    let id = submit_text(port, dir.path(), "lost.toml", spec);
    let _producer = worker_with(
        port,
        "producer",
        dir.path(),
        &["--slots", "2", "--kinds", "bench.sleep"],
    );
    let v = wait_until(port, &id, Duration::from_secs(60), |v| {
        v["campaigns"][0]["stages"][0]["succeeded"].as_u64() == Some(12)
    });
    assert_eq!(
        v["campaigns"][0]["stages"][1]["succeeded"].as_u64(),
        Some(0)
    );
    // every object now is a producer's output: corrupt one in place, delete another
    let objs = objects(&arts);
    assert_eq!(objs.len(), 12, "{objs:?}");
    let mut bytes = std::fs::read(&objs[0]).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&objs[0], &bytes).unwrap();
    std::fs::remove_file(&objs[1]).unwrap();
    let _consumer = worker_with(
        port,
        "consumer",
        dir.path(),
        &["--slots", "2", "--kinds", "bench.busy"],
    );
    let v = wait_done(port, &id);
    let c = consistency::check(&db, &arts, &id, &v);
    let (lost, reproduced) = (
        consistency::event_count(&db, "inputs_lost"),
        consistency::event_count(&db, "reproduce"),
    );
    assert_eq!(
        lost, 2,
        "both damaged inputs were detected by their consumers"
    );
    assert_eq!(reproduced, 2, "both producers ran again");
    assert_eq!(consistency::event_count(&db, "failed"), 0);
    assert!(
        objs[0].is_file() && objs[1].is_file(),
        "both objects were written again"
    );
    no_panic_in(dir.path());
    println!(
        "artifact faults: corrupted 1 stored object and deleted 1 between producer and consumer; {lost} consumers failed retryably on the hash check, {reproduced} producers ran again; {} jobs, {} artifacts verified; lost 0",
        c.jobs, c.artifacts
    );
}

/// A coordinator killed (SIGKILL) in the middle of writing a large submission (several transactions) rolls it back
/// at its next start, since its client was never told it succeeded; the same file submitted again is whole.
#[test]
fn a_coordinator_killed_mid_submission_rolls_it_back_and_a_resubmission_is_whole() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let mut coord = serve(&db, port, &[], &[], &dir.path().join("coord-0.log"));
    wait_ready(port, &[]);
    let n = 300_000u64;
    let spec = dir.path().join("big.toml");
    std::fs::write(
        &spec,
        format!("[campaign]\nname = \"big\"\n[[bench.stages]]\nname = \"a\"\ncount = {n}\nwork = \"noop\"\n"),
    )
    .unwrap();
    let mut submit = Proc::spawn(
        std::process::Command::new(coordinator_bin())
            .args(["submit", spec.to_str().unwrap(), "--coordinator"])
            .arg(format!("http://127.0.0.1:{port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null()),
    );
    // wait until the first of its transactions is in (its pending_submits row is visible), then kill -9
    let rt = tokio::runtime::Runtime::new().unwrap();
    let t = Instant::now();
    let jobs_at_kill = loop {
        let (pending, jobs) = rt.block_on(async {
            let pool = consistency::read_only(&db).await;
            let c = consistency::counts(&pool, &["pending_submits", "jobs"]).await;
            pool.close().await;
            (c[0].1, c[1].1)
        });
        if pending == 1 && jobs > 0 {
            break jobs;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the submission never showed a first transaction"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    coord.kill9();
    submit.kill9();
    assert!(
        (jobs_at_kill as u64) < n,
        "killed after the whole submission was in ({jobs_at_kill} jobs): nothing to roll back"
    );
    let log = dir.path().join("coord-1.log");
    let _coord = serve(&db, port, &[], &[], &log);
    wait_ready(port, &[]);
    let after = rt.block_on(async {
        let pool = consistency::read_only(&db).await;
        consistency::counts(
            &pool,
            &[
                "pending_submits",
                "campaigns",
                "jobs",
                "job_state",
                "campaign_jobs",
                "events",
            ],
        )
        .await
    });
    assert!(after.iter().all(|(_, c)| *c == 0), "rolled back: {after:?}");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("rolled back a submission"), "{text}");
    let id = submit_text(
        port,
        dir.path(),
        "big.toml",
        &std::fs::read_to_string(&spec).unwrap(),
    );
    let v = status_json(port, &id);
    let total: u64 = v["campaigns"][0]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["total"].as_u64().unwrap_or(0))
        .sum();
    assert_eq!(total, n, "{v}");
    no_panic_in(dir.path());
    println!(
        "cut submission: kill -9 of the coordinator with {jobs_at_kill} of {n} jobs written; rolled back at restart (0 rows left); submitted again: {total} jobs; lost 0"
    );
}
