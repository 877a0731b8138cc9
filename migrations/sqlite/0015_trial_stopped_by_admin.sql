-- An admin's e-stop ends a running trial as `stopped_by_admin`: not scored, then re-queued or
-- dropped as the admin chose. SQLite cannot change a CHECK constraint in place, so the table
-- is rebuilt with the same columns, rows and indexes (no table references trials).
CREATE TABLE trials_new (
    id                INTEGER PRIMARY KEY AUTOINCREMENT,
    submission_id     INTEGER NOT NULL REFERENCES submissions (id) ON DELETE CASCADE,
    condition_id      INTEGER NOT NULL REFERENCES trial_conditions (id),
    position          INTEGER NOT NULL,
    -- failed: the policy broke (counts against it); robot_fault: the cell did (never does);
    -- stopped_by_admin: an admin's e-stop ended it (never does).
    state             TEXT    NOT NULL CHECK (state IN ('queued', 'running', 'finished', 'failed', 'robot_fault', 'cancelled', 'stopped_by_admin')),
    robot_id          INTEGER REFERENCES robots (id),
    lease_id          TEXT,
    lease_expires_at  INTEGER,
    attempts          INTEGER NOT NULL DEFAULT 0,
    reward_g          REAL,
    success           INTEGER CHECK (success IN (0, 1)),
    duration_ms       INTEGER,
    inference_ms      REAL,
    episode_id        TEXT,
    error             TEXT    NOT NULL DEFAULT '',
    started_at        INTEGER,
    finished_at       INTEGER,
    cause             TEXT    CHECK (cause IN ('collision', 'protective_stop', 'policy_error', 'unstable_physics')),
    UNIQUE (submission_id, position)
);
INSERT INTO trials_new (id, submission_id, condition_id, position, state, robot_id, lease_id, lease_expires_at, attempts,
                        reward_g, success, duration_ms, inference_ms, episode_id, error, started_at, finished_at, cause)
    SELECT id, submission_id, condition_id, position, state, robot_id, lease_id, lease_expires_at, attempts,
           reward_g, success, duration_ms, inference_ms, episode_id, error, started_at, finished_at, cause
    FROM trials;
-- The id sequence carries over, so the id of a deleted trial is never used again.
INSERT INTO sqlite_sequence (name, seq)
    SELECT 'trials_new', seq FROM sqlite_sequence WHERE name = 'trials'
    AND NOT EXISTS (SELECT 1 FROM sqlite_sequence WHERE name = 'trials_new');
UPDATE sqlite_sequence SET seq = (SELECT seq FROM sqlite_sequence WHERE name = 'trials') WHERE name = 'trials_new';
DROP TABLE trials;
ALTER TABLE trials_new RENAME TO trials;
CREATE INDEX trials_state ON trials (state, submission_id);
CREATE INDEX trials_robot ON trials (robot_id, state);
CREATE INDEX trials_started ON trials (started_at);
CREATE INDEX trials_episode ON trials (episode_id);
