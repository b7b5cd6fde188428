-- The coordinator's durable state. Job definitions are immutable; job_state is replaced on every transition;
-- events is append-only. Keyed tables are WITHOUT ROWID: one B-tree per table, cheaper upserts.
CREATE TABLE campaigns (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    stages_json TEXT NOT NULL,
    artifact_store TEXT,
    backoff_initial_ms INTEGER NOT NULL,
    backoff_max_ms INTEGER NOT NULL,
    state TEXT NOT NULL,
    created_ms INTEGER NOT NULL,
    started_ms INTEGER,
    finished_ms INTEGER
) WITHOUT ROWID;

CREATE TABLE jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    params TEXT NOT NULL,
    stage_index INTEGER NOT NULL,
    max_attempts INTEGER NOT NULL,
    gate_json TEXT,
    created_ms INTEGER NOT NULL
);

CREATE TABLE job_state (
    job_id TEXT PRIMARY KEY REFERENCES jobs(id),
    state TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    tries INTEGER NOT NULL,
    worker_id TEXT,
    deadline_ms INTEGER,
    not_before_ms INTEGER,
    result TEXT,
    accepted INTEGER,
    error TEXT,
    busy_s REAL NOT NULL,
    updated_ms INTEGER NOT NULL
) WITHOUT ROWID;

CREATE TABLE campaign_jobs (
    campaign_id TEXT NOT NULL REFERENCES campaigns(id),
    job_id TEXT NOT NULL REFERENCES jobs(id),
    stage TEXT NOT NULL,
    seq INTEGER NOT NULL,
    PRIMARY KEY (campaign_id, job_id)
) WITHOUT ROWID;

CREATE TABLE deps (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    dep_id TEXT NOT NULL REFERENCES jobs(id),
    PRIMARY KEY (job_id, dep_id)
) WITHOUT ROWID;

CREATE TABLE attempts (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    attempt INTEGER NOT NULL,
    worker_id TEXT NOT NULL,
    leased_ms INTEGER NOT NULL,
    ended_ms INTEGER,
    outcome TEXT NOT NULL,
    error TEXT,
    busy_s REAL NOT NULL,
    PRIMARY KEY (job_id, attempt)
) WITHOUT ROWID;

CREATE TABLE workers (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    cores INTEGER NOT NULL,
    memory_mb INTEGER NOT NULL,
    gpus INTEGER NOT NULL,
    slots INTEGER NOT NULL,
    kinds_json TEXT NOT NULL,
    registered_ms INTEGER NOT NULL,
    last_seen_ms INTEGER NOT NULL,
    state TEXT NOT NULL
) WITHOUT ROWID;

CREATE TABLE artifacts (
    sha256 TEXT PRIMARY KEY,
    size INTEGER NOT NULL,
    uri TEXT NOT NULL,
    producer_job TEXT NOT NULL,
    name TEXT NOT NULL,
    created_ms INTEGER NOT NULL
) WITHOUT ROWID;

CREATE TABLE job_artifacts (
    job_id TEXT NOT NULL REFERENCES jobs(id),
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL REFERENCES artifacts(sha256),
    PRIMARY KEY (job_id, name)
) WITHOUT ROWID;

CREATE TABLE metrics (
    job_id TEXT NOT NULL,
    name TEXT NOT NULL,
    step INTEGER NOT NULL,
    value REAL NOT NULL,
    PRIMARY KEY (job_id, name, step)
) WITHOUT ROWID;

CREATE TABLE events (
    seq INTEGER PRIMARY KEY,
    ts_ms INTEGER NOT NULL,
    job_id TEXT,
    campaign_id TEXT,
    kind TEXT NOT NULL,
    attempt INTEGER,
    worker_id TEXT,
    detail TEXT
);
-- no index on job_id: every event would pay a random-key B-tree insert; the log is read by seq range.
