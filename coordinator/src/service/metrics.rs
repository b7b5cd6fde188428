//! Prometheus metrics of the coordinator (`serve --metrics-listen ADDR`, path `/metrics`). One prefix
//! (`cacti_`), base units (seconds, bytes), `_total` counters, and no job or worker ids as labels. Counters and
//! histograms are updated where things happen (the writer, the RPC handlers); the gauges (jobs by kind and state,
//! queue depth per stage, workers alive, the WAL) are set from a snapshot of the owner task at each scrape.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::{Registry, Unit};

type Labels = Vec<(String, String)>;

/// The WAL's cost as the checkpointer saw it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WalStats {
    /// Frames appended to the WAL since the store was opened (summed over WAL resets).
    pub frames_written: u64,
    /// Bytes those frames took (page size + 24-byte frame header each).
    pub bytes_written: u64,
    /// Largest WAL the checkpointer observed, in frames and in bytes.
    pub peak_frames: u64,
    pub peak_bytes: u64,
    /// Checkpoints that truncated the WAL.
    pub truncations: u64,
}

/// What the owner task knows at a scrape.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Snapshot {
    /// (kind, state) -> jobs.
    pub jobs: Vec<((String, String), u64)>,
    /// stage name -> ready jobs, over running campaigns.
    pub ready_by_stage: Vec<(String, u64)>,
    pub workers_alive: u64,
    pub campaigns_running: u64,
}

pub struct Metrics {
    registry: Registry,
    pub lease_seconds: Histogram,
    pub commit_seconds: Histogram,
    pub commit_rows: Histogram,
    pub leases: Counter,
    pub retries: Counter,
    pub expirations: Counter,
    pub failures: Counter,
    pub completions: Counter,
    pub stale_reports: Counter,
    pub artifact_bytes: Counter,
    pub artifacts: Counter,
    pub disk_full_waits: Counter,
    jobs: Family<Labels, Gauge>,
    queue: Family<Labels, Gauge>,
    workers_alive: Gauge,
    campaigns_running: Gauge,
    wal_bytes_written: Gauge,
    wal_peak_bytes: Gauge,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut r = Registry::with_prefix("cacti");
        let lease_seconds = Histogram::new(exponential_buckets(0.0001, 2.0, 18));
        let commit_seconds = Histogram::new(exponential_buckets(0.0001, 2.0, 18));
        let commit_rows = Histogram::new(exponential_buckets(1.0, 4.0, 10));
        let m = Metrics {
            registry: Registry::default(),
            lease_seconds,
            commit_seconds,
            commit_rows,
            leases: Counter::default(),
            retries: Counter::default(),
            expirations: Counter::default(),
            failures: Counter::default(),
            completions: Counter::default(),
            stale_reports: Counter::default(),
            artifact_bytes: Counter::default(),
            artifacts: Counter::default(),
            disk_full_waits: Counter::default(),
            jobs: Family::default(),
            queue: Family::default(),
            workers_alive: Gauge::default(),
            campaigns_running: Gauge::default(),
            wal_bytes_written: Gauge::default(),
            wal_peak_bytes: Gauge::default(),
        };
        r.register_with_unit(
            "lease_duration",
            "Lease calls that granted work: time from request to durable answer",
            Unit::Seconds,
            m.lease_seconds.clone(),
        );
        r.register_with_unit(
            "db_commit_duration",
            "Time of one group commit of the database writer",
            Unit::Seconds,
            m.commit_seconds.clone(),
        );
        r.register(
            "db_commit_rows",
            "Rows written per group commit",
            m.commit_rows.clone(),
        );
        r.register("leases", "Job leases granted", m.leases.clone());
        r.register(
            "retries",
            "Job attempts scheduled again after a failure or expiry",
            m.retries.clone(),
        );
        r.register(
            "lease_expirations",
            "Leases that expired without a heartbeat",
            m.expirations.clone(),
        );
        r.register(
            "job_failures",
            "Job attempts that failed",
            m.failures.clone(),
        );
        r.register(
            "job_completions",
            "Job attempts that succeeded",
            m.completions.clone(),
        );
        r.register(
            "stale_reports",
            "Worker reports refused because their lease was no longer current",
            m.stale_reports.clone(),
        );
        r.register_with_unit(
            "artifacts_stored",
            "Bytes of artifacts recorded",
            Unit::Bytes,
            m.artifact_bytes.clone(),
        );
        r.register("artifacts", "Artifacts recorded", m.artifacts.clone());
        r.register(
            "db_disk_full_waits",
            "Seconds the database writer waited with a commit held because the disk was full",
            m.disk_full_waits.clone(),
        );
        r.register(
            "jobs",
            "Jobs by kind and state (a job shared by campaigns counts once)",
            m.jobs.clone(),
        );
        r.register(
            "queue_depth",
            "Ready jobs per stage of the running campaigns",
            m.queue.clone(),
        );
        r.register(
            "workers_alive",
            "Registered workers not yet gone",
            m.workers_alive.clone(),
        );
        r.register(
            "campaigns_running",
            "Campaigns not finished",
            m.campaigns_running.clone(),
        );
        r.register_with_unit(
            "wal_written",
            "Bytes appended to the SQLite WAL since start",
            Unit::Bytes,
            m.wal_bytes_written.clone(),
        );
        r.register_with_unit(
            "wal_peak",
            "Largest WAL seen since start",
            Unit::Bytes,
            m.wal_peak_bytes.clone(),
        );
        Metrics { registry: r, ..m }
    }

    /// Counts the rows of one commit: events (leases, retries, expirations, outcomes) and artifacts.
    pub fn observe_commit(&self, writes: &[crate::service::records::Write], seconds: f64) {
        use crate::service::records::Write;
        self.commit_seconds.observe(seconds);
        self.commit_rows.observe(writes.len() as f64);
        for w in writes {
            match w {
                Write::Event(e) => match e.kind {
                    "leased" => self.leases.inc(),
                    "retry_scheduled" => self.retries.inc(),
                    "expired" => self.expirations.inc(),
                    "failed" => self.failures.inc(),
                    "succeeded" => self.completions.inc(),
                    _ => 0,
                },
                Write::Artifact(a) => {
                    self.artifacts.inc();
                    self.artifact_bytes.inc_by(a.size.max(0) as u64)
                }
                _ => 0,
            };
        }
    }

    /// The exposition text for a scrape, with the gauges set from `snap` and the store's WAL figures.
    pub fn render(&self, snap: &Snapshot, wal: WalStats) -> String {
        self.jobs.clear();
        for ((kind, state), n) in &snap.jobs {
            self.jobs
                .get_or_create(&vec![
                    ("kind".to_string(), kind.clone()),
                    ("state".to_string(), state.clone()),
                ])
                .set(*n as i64);
        }
        self.queue.clear();
        for (stage, n) in &snap.ready_by_stage {
            self.queue
                .get_or_create(&vec![("stage".to_string(), stage.clone())])
                .set(*n as i64);
        }
        self.workers_alive.set(snap.workers_alive as i64);
        self.campaigns_running.set(snap.campaigns_running as i64);
        self.wal_bytes_written.set(wal.bytes_written as i64);
        self.wal_peak_bytes.set(wal.peak_bytes as i64);
        let mut out = String::new();
        // encoding into a String cannot fail
        let _ = encode(&mut out, &self.registry);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_prometheus_rules_and_gauges_come_from_the_snapshot() {
        let m = Metrics::new();
        m.lease_seconds.observe(0.002);
        m.stale_reports.inc();
        let snap = Snapshot {
            jobs: vec![(("bench.noop".into(), "succeeded".into()), 7)],
            ready_by_stage: vec![("collect".into(), 3)],
            workers_alive: 2,
            campaigns_running: 1,
        };
        let text = m.render(&snap, Default::default());
        assert!(
            text.contains("cacti_jobs{kind=\"bench.noop\",state=\"succeeded\"} 7"),
            "{text}"
        );
        assert!(
            text.contains("cacti_queue_depth{stage=\"collect\"} 3"),
            "{text}"
        );
        assert!(text.contains("cacti_workers_alive 2"), "{text}");
        assert!(text.contains("cacti_stale_reports_total 1"), "{text}");
        assert!(
            text.contains("cacti_lease_duration_seconds_count 1"),
            "{text}"
        );
        assert!(
            text.contains("# TYPE cacti_wal_written_bytes gauge"),
            "{text}"
        );
        assert!(text.ends_with("# EOF\n"));
        // a job that left a state disappears from the gauge at the next scrape
        let text = m.render(&Snapshot::default(), Default::default());
        assert!(!text.contains("state=\"succeeded\""), "{text}");
    }
}
