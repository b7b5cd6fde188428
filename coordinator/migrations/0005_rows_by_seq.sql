-- job_state and attempts keyed by the job's jobs.seq (its creation order) instead of its id, a hash: every
-- transition rewrote one random page of each table (about 28 KB written per completion with a million jobs);
-- jobs leased and finished around the same time were created together, so their rows now share pages. The id stays
-- as a column (no index: nothing looks a state up by id but tests and ad-hoc queries).
CREATE TABLE job_state_by_row (
    row INTEGER PRIMARY KEY,
    job_id TEXT NOT NULL,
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
);
INSERT INTO job_state_by_row
    SELECT j.seq, s.job_id, s.state, s.attempt, s.tries, s.worker_id, s.deadline_ms, s.not_before_ms, s.result,
           s.accepted, s.error, s.busy_s, s.updated_ms
    FROM job_state s JOIN jobs j ON j.id = s.job_id;
DROP TABLE job_state;
ALTER TABLE job_state_by_row RENAME TO job_state;

CREATE TABLE attempts_by_row (
    job_row INTEGER NOT NULL,
    attempt INTEGER NOT NULL,
    job_id TEXT NOT NULL,
    worker_id TEXT NOT NULL,
    leased_ms INTEGER NOT NULL,
    ended_ms INTEGER,
    outcome TEXT NOT NULL,
    error TEXT,
    busy_s REAL NOT NULL,
    PRIMARY KEY (job_row, attempt)
) WITHOUT ROWID;
INSERT INTO attempts_by_row
    SELECT j.seq, a.attempt, a.job_id, a.worker_id, a.leased_ms, a.ended_ms, a.outcome, a.error, a.busy_s
    FROM attempts a JOIN jobs j ON j.id = a.job_id;
DROP TABLE attempts;
ALTER TABLE attempts_by_row RENAME TO attempts;
