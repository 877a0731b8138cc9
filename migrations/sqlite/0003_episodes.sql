-- The episode catalogue (RoboNet's attribute database): one row per MCAP recording in the
-- blob store, with the attributes episodes are filtered by.

CREATE TABLE episodes (
    -- Chosen by the worker before uploading, so a retried upload is recognised.
    id           TEXT    PRIMARY KEY,
    robot_id     INTEGER NOT NULL REFERENCES robots (id),
    task         TEXT    NOT NULL,
    -- Collection method.
    source       TEXT    NOT NULL CHECK (source IN ('expert', 'policy', 'teleop', 'replay')),
    -- The policy or operator that acted, as recorded in the file.
    actor        TEXT    NOT NULL,
    target       TEXT    NOT NULL,
    material     TEXT    NOT NULL,
    location     TEXT    NOT NULL,
    seed         INTEGER,
    reward_g     REAL,
    success      INTEGER CHECK (success IN (0, 1)),
    duration_ms  INTEGER NOT NULL,
    steps        INTEGER NOT NULL,
    frames       INTEGER NOT NULL,
    bytes        INTEGER NOT NULL,
    sha256       TEXT    NOT NULL,
    blob_key     TEXT    NOT NULL,
    -- Checks run on ingest (monotonic timestamps, expected channels, ...).
    qa_status    TEXT    NOT NULL CHECK (qa_status IN ('passed', 'failed')),
    qa_detail    TEXT    NOT NULL,
    -- The file's `episode` metadata record, as JSON.
    metadata     TEXT    NOT NULL,
    created_at   INTEGER NOT NULL
);
CREATE INDEX episodes_robot ON episodes (robot_id, created_at);
CREATE INDEX episodes_task ON episodes (task, created_at);
