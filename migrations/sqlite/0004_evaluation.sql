-- Evaluation: the fixed grid of trial conditions per task, submissions and their trials.

CREATE TABLE trial_conditions (
    id        INTEGER PRIMARY KEY AUTOINCREMENT,
    task      TEXT    NOT NULL,
    -- 0-based place in the task's grid; every submission runs the same positions.
    position  INTEGER NOT NULL,
    -- train: a location seen in the training data; test: an unseen one (TOTO §3.4).
    split     TEXT    NOT NULL CHECK (split IN ('train', 'test')),
    target    TEXT    NOT NULL,
    material  TEXT    NOT NULL,
    location  TEXT    NOT NULL,
    seed      INTEGER NOT NULL,
    UNIQUE (task, position)
);

CREATE TABLE submissions (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    user_id         INTEGER NOT NULL REFERENCES users (id),
    task            TEXT    NOT NULL,
    name            TEXT    NOT NULL,
    method          TEXT    NOT NULL,
    representation  TEXT    NOT NULL,
    description     TEXT    NOT NULL,
    paper_url       TEXT    NOT NULL,
    code_url        TEXT    NOT NULL,
    anonymous       INTEGER NOT NULL CHECK (anonymous IN (0, 1)),
    -- A built-in policy (expert, zero, random) evaluated as a baseline; NULL for uploads.
    baseline        TEXT,
    state           TEXT    NOT NULL CHECK (state IN ('validating', 'rejected', 'queued', 'running', 'finished', 'cancelled', 'failed')),
    -- Admin override: higher runs first, before fair share.
    priority        INTEGER NOT NULL DEFAULT 0,
    package_key     TEXT,
    package_sha256  TEXT    NOT NULL,
    package_bytes   INTEGER NOT NULL,
    -- policy.toml as JSON.
    manifest        TEXT    NOT NULL,
    inference_ms    REAL,
    error           TEXT    NOT NULL DEFAULT '',
    created_at      INTEGER NOT NULL,
    started_at      INTEGER,
    finished_at     INTEGER
);
CREATE INDEX submissions_user ON submissions (user_id, created_at);
CREATE INDEX submissions_state ON submissions (state, priority, created_at);

CREATE TABLE trials (
    id                INTEGER PRIMARY KEY AUTOINCREMENT,
    submission_id     INTEGER NOT NULL REFERENCES submissions (id) ON DELETE CASCADE,
    condition_id      INTEGER NOT NULL REFERENCES trial_conditions (id),
    position          INTEGER NOT NULL,
    -- failed: the policy broke (counts against it); robot_fault: the cell did (never does).
    state             TEXT    NOT NULL CHECK (state IN ('queued', 'running', 'finished', 'failed', 'robot_fault', 'cancelled')),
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
    UNIQUE (submission_id, position)
);
CREATE INDEX trials_state ON trials (state, submission_id);
CREATE INDEX trials_robot ON trials (robot_id, state);
