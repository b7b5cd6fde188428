-- A campaign whose submission is being written. A large submission is committed in several transactions (so that
-- the WAL stays bounded); its row here is written by the first and deleted by the last. A coordinator that finds a
-- row here at start-up rolls that submission back (the client was never told it succeeded) before it loads.
CREATE TABLE pending_submits (
    campaign_id TEXT PRIMARY KEY,
    started_ms INTEGER NOT NULL
) WITHOUT ROWID;
