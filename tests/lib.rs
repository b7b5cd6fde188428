//! Helpers shared by the end-to-end tests: paths of the built binaries, free ports, and child processes that are
//! killed when a test ends, however it ends.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Directory holding the workspace's binaries (the profile the tests were built with).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>
    exe.parent()
        .and_then(Path::parent)
        .expect("target dir")
        .to_path_buf()
}

pub fn coordinator_bin() -> PathBuf {
    let p = bin_dir().join("coordinator");
    assert!(
        p.is_file(),
        "{} is missing: run `cargo build --release --workspace` first",
        p.display()
    );
    p
}

pub fn worker_bin() -> PathBuf {
    let p = bin_dir().join("worker");
    assert!(
        p.is_file(),
        "{} is missing: run `cargo build --release --workspace` first",
        p.display()
    );
    p
}

/// A loopback port nothing listens on right now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process killed (SIGKILL) when dropped.
pub struct Proc {
    pub child: Child,
}

impl Proc {
    pub fn spawn(cmd: &mut Command) -> Proc {
        Proc {
            child: cmd.stdin(Stdio::null()).spawn().expect("spawn"),
        }
    }
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
    pub fn terminate(&mut self) {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
    }
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// `coordinator serve` on a database file and port, logging to `log`; artifacts beside the database.
pub fn serve(db: &Path, port: u16, extra: &[&str], env: &[(&str, &str)], log: &Path) -> Proc {
    serve_at(
        db,
        &db.parent().unwrap().join("artifacts"),
        port,
        extra,
        env,
        log,
    )
}

/// As [`serve`], with the artifact store (file://) in `artifacts`.
pub fn serve_at(
    db: &Path,
    artifacts: &Path,
    port: u16,
    extra: &[&str],
    env: &[(&str, &str)],
    log: &Path,
) -> Proc {
    let mut cmd = Command::new(coordinator_bin());
    cmd.arg("serve")
        .arg("--db")
        .arg(db)
        .arg("--listen")
        .arg(format!("127.0.0.1:{port}"));
    cmd.arg("--artifacts")
        .arg(format!("file://{}", artifacts.display()));
    cmd.args(extra).env_remove("CACTI_TOKEN");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap());
    Proc::spawn(&mut cmd)
}

pub fn worker(port: u16, slots: u32, name: &str, dir: &Path) -> Proc {
    worker_with(port, name, dir, &["--slots", &slots.to_string()])
}

/// A worker process with extra arguments (`--slots`, `--drain-timeout-s`, ...): cache in `dir/cache-NAME`, log in
/// `dir/NAME.log`.
pub fn worker_with(port: u16, name: &str, dir: &Path, args: &[&str]) -> Proc {
    let mut cmd = Command::new(worker_bin());
    cmd.arg("--coordinator")
        .arg(format!("http://127.0.0.1:{port}"))
        .args(args);
    cmd.arg("--name")
        .arg(name)
        .arg("--cache-dir")
        .arg(dir.join(format!("cache-{name}")));
    cmd.env_remove("CACTI_TOKEN")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join(format!("{name}.log"))).unwrap());
    Proc::spawn(&mut cmd)
}

/// Runs a client command of the coordinator binary against a port.
pub fn cli(port: u16, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(coordinator_bin());
    cmd.arg("--coordinator")
        .arg(format!("http://127.0.0.1:{port}"))
        .args(args)
        .env_remove("CACTI_TOKEN");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.stdin(Stdio::null()).output().expect("run coordinator")
}

/// Waits until `status --json` answers (the server is up).
pub fn wait_ready(port: u16, env: &[(&str, &str)]) {
    let end = Instant::now() + Duration::from_secs(30);
    while Instant::now() < end {
        if cli(port, &["status", "--json"], env).status.success() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("coordinator on port {port} did not come up");
}

/// Polls `status --json` of a campaign until `pred` holds; panics with the last status after `timeout`.
pub fn wait_until(
    port: u16,
    id: &str,
    timeout: Duration,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let end = Instant::now() + timeout;
    loop {
        let out = cli(port, &["status", id, "--json"], &[]);
        if out.status.success() {
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            if pred(&v) {
                return v;
            }
        }
        assert!(
            Instant::now() < end,
            "timed out; last status: {}",
            stdout(&out)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Writes a campaign file into `dir`, submits it with the CLI, and returns the campaign id.
pub fn submit_text(port: u16, dir: &Path, name: &str, text: &str) -> String {
    let spec = dir.join(name);
    std::fs::write(&spec, text).unwrap();
    let out = cli(port, &["submit", spec.to_str().unwrap()], &[]);
    assert!(out.status.success(), "submit {name}: {}", stderr(&out));
    stdout(&out).trim().to_string()
}

/// `status --json` of one campaign.
pub fn status_json(port: u16, campaign: &str) -> serde_json::Value {
    let out = cli(port, &["status", campaign, "--json"], &[]);
    assert!(
        out.status.success(),
        "status failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("status json")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// GET `path` over plain HTTP/1.1; returns (status line, body).
pub fn http_get(port: u16, path: &str) -> (String, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    (head.lines().next().unwrap().to_string(), body.to_string())
}

/// One sample of a Prometheus text scrape (`name{labels}` exactly as written), if present.
pub fn metric(body: &str, name: &str) -> Option<f64> {
    body.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        l.rsplit_once(' ')
            .filter(|(n, _)| *n == name)
            .map(|(_, v)| v.parse().unwrap())
    })
}
