-- Stage 1's filter: one row per finished expert training (task, layout, seed), with its evaluation success and
-- whether it passed the campaign's success_filter.
CREATE TABLE experts (
    job_id TEXT PRIMARY KEY REFERENCES jobs(id),
    task TEXT NOT NULL,
    layout_seed INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    success REAL NOT NULL,
    accepted INTEGER NOT NULL,
    iterations INTEGER NOT NULL,
    core_seconds REAL NOT NULL,
    policy_sha256 TEXT,
    recorded_ms INTEGER NOT NULL
) WITHOUT ROWID;
