//! Disk full, for real: the artifact store and the database each on a small tmpfs (needs root for `mount`; each
//! case says so and returns when it cannot mount). What must hold: a clear error in the log, nothing that was
//! acknowledged is lost (the same end checks as the fault suite), no attempt is charged for the lack of space, and
//! the work resumes by itself when space returns.

mod consistency;

use cacti_e2e::*;
use std::path::Path;
use std::time::{Duration, Instant};

/// Mounts a tmpfs of `size` (e.g. "256k") at `dir`; false (with the reason printed) when this machine cannot.
fn mount_tmpfs(dir: &Path, size: &str) -> bool {
    std::fs::create_dir_all(dir).unwrap();
    let out = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(dir)
        .output();
    match out {
        Ok(o) if o.status.success() => true,
        Ok(o) => {
            println!(
                "skipped: cannot mount a tmpfs here ({})",
                String::from_utf8_lossy(&o.stderr).trim()
            );
            false
        }
        Err(e) => {
            println!("skipped: no `mount` here ({e})");
            false
        }
    }
}

fn remount(dir: &Path, size: &str) {
    let ok = std::process::Command::new("mount")
        .args(["-o", &format!("remount,size={size}")])
        .arg(dir)
        .status()
        .unwrap()
        .success();
    assert!(ok, "remount {}", dir.display());
}

/// Unmounts when the case ends, however it ends.
struct Mounted(std::path::PathBuf);
impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

fn wait_for_text(path: &Path, needle: &str, timeout: Duration) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if std::fs::read_to_string(path)
            .unwrap_or_default()
            .contains(needle)
        {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

const SPEC: &str = "[campaign]\nname = \"full\"\n[retry]\nmax_attempts = 2\nbackoff_initial_ms = 100\nbackoff_max_ms = 200\n\
[[bench.stages]]\nname = \"collect\"\ncount = 60\nwork = \"sleep\"\nduration_ms = 40\nartifact_bytes = 16384\n\
[[bench.stages]]\nname = \"train\"\ncount = 6\nwork = \"noop\"\ndepends_on = [\"collect\"]\nartifact_bytes = 1024\n";

#[test]
fn a_full_artifact_store_holds_the_outputs_until_space_returns() {
    let dir = tempfile::tempdir().unwrap();
    let arts = dir.path().join("artifacts");
    // 256 KiB: room for about 15 of the 60 16 KiB outputs
    if !mount_tmpfs(&arts, "256k") {
        return;
    }
    let _m = Mounted(arts.clone());
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let _coord = serve(
        &db,
        port,
        &["--lease-ttl-s", "5"],
        &[],
        &dir.path().join("coord.log"),
    );
    wait_ready(port, &[]);
    let id = submit_text(port, dir.path(), "full.toml", SPEC);
    let _w = worker(port, 2, "w1", dir.path());
    let log = dir.path().join("w1.log");
    assert!(
        wait_for_text(&log, "artifact store is full", Duration::from_secs(60)),
        "the worker never said the store is full:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    // a few heartbeats with the outputs held, then space returns
    std::thread::sleep(Duration::from_secs(3));
    let v = status_json(port, &id);
    assert_eq!(v["campaigns"][0]["state"], "running");
    remount(&arts, "16m");
    let v = wait_until(port, &id, Duration::from_secs(120), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{v}");
    let c = consistency::check(&db, &arts, &id, &v);
    let failed =
        consistency::event_count(&db, "attempt_failed") + consistency::event_count(&db, "failed");
    assert_eq!(failed, 0, "no attempt is charged for a full store");
    println!(
        "store full: artifact store on a 256 KiB tmpfs filled mid-run; the worker held its outputs (lease kept by heartbeats) and said so; grown to 16 MiB, the campaign finished: {} jobs, {} artifacts verified, 0 attempts failed; lost 0",
        c.jobs, c.artifacts
    );
}

/// Fills the file system under `dir` with a file until writes fail; returns its path.
fn fill(dir: &Path) -> std::path::PathBuf {
    use std::io::Write;
    let p = dir.join("filler");
    let mut f = std::fs::File::create(&p).unwrap();
    let chunk = vec![0u8; 64 * 1024];
    while f.write_all(&chunk).is_ok() {}
    let _ = f.sync_all();
    p
}

#[test]
fn a_full_database_disk_holds_commits_and_loses_nothing_when_space_returns() {
    let dir = tempfile::tempdir().unwrap();
    let dbdir = dir.path().join("db");
    if !mount_tmpfs(&dbdir, "64m") {
        return;
    }
    let _m = Mounted(dbdir.clone());
    let db = dbdir.join("cacti.db");
    let arts = dir.path().join("artifacts");
    let port = free_port();
    let log = dir.path().join("coord.log");
    let mut coord = serve_at(&db, &arts, port, &["--lease-ttl-s", "5"], &[], &log);
    wait_ready(port, &[]);
    let id = submit_text(
        port,
        dir.path(),
        "full.toml",
        &SPEC.replace("count = 60", "count = 300"),
    );
    let _w = worker(port, 2, "w1", dir.path());
    wait_until(port, &id, Duration::from_secs(60), |v| {
        v["campaigns"][0]["stages"][0]["succeeded"]
            .as_u64()
            .unwrap_or(0)
            >= 30
    });
    let filler = fill(&dbdir);
    assert!(
        wait_for_text(&log, "database disk is full", Duration::from_secs(30)),
        "the coordinator never said the database disk is full:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        coord.child.try_wait().unwrap().is_none(),
        "the coordinator exited on a full disk"
    );
    std::fs::remove_file(&filler).unwrap();
    let v = wait_until(port, &id, Duration::from_secs(120), |v| {
        v["campaigns"][0]["state"] != "running"
    });
    assert_eq!(v["campaigns"][0]["state"], "succeeded", "{v}");
    assert!(
        wait_for_text(
            &log,
            "database disk has space again",
            Duration::from_secs(5)
        ),
        "{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    // everything acknowledged is in the database: the end checks, then a restart from the file agrees
    let c = consistency::check(&db, &arts, &id, &v);
    coord.kill9();
    let _coord2 = serve_at(&db, &arts, port, &[], &[], &dir.path().join("coord-2.log"));
    wait_ready(port, &[]);
    let v2 = status_json(port, &id);
    assert_eq!(v2["campaigns"][0]["state"], "succeeded", "{v2}");
    println!(
        "database full: filled the database's 64 MiB tmpfs mid-run; the writer held its commit (and every acknowledgement) and said so, the coordinator stayed up; space freed, the campaign finished: {} jobs, {} artifacts verified; restarted from the file, it agrees; lost 0",
        c.jobs, c.artifacts
    );
}
