-- A job's log: its warnings and errors and its progress messages, sent by the worker with its heartbeats,
-- completion or failure (bounded per job by the coordinator). `seq` orders every line of every job, so a
-- follower asks for the lines after the last one it saw.
CREATE TABLE job_logs (
    seq INTEGER PRIMARY KEY,
    job_id TEXT NOT NULL REFERENCES jobs(id),
    attempt INTEGER NOT NULL,
    ts_ms INTEGER NOT NULL,
    level TEXT NOT NULL,
    message TEXT NOT NULL
);
CREATE INDEX job_logs_by_job ON job_logs (job_id, seq);
