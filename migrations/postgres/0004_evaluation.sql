-- Evaluation: the fixed grid of trial conditions per task, submissions and their trials.

CREATE TABLE trial_conditions (
    id        BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    task      TEXT    NOT NULL,
    -- 0-based place in the task's grid; every submission runs the same positions.
    position  BIGINT  NOT NULL,
    -- train: a location seen in the training data; test: an unseen one (TOTO §3.4).
    split     TEXT    NOT NULL CHECK (split IN ('train', 'test')),
    target    TEXT    NOT NULL,
    material  TEXT    NOT NULL,
    location  TEXT    NOT NULL,
    seed      BIGINT  NOT NULL,
    UNIQUE (task, position)
);

CREATE TABLE submissions (
    id              BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    user_id         BIGINT  NOT NULL REFERENCES users (id),
    task            TEXT    NOT NULL,
    name            TEXT    NOT NULL,
    method          TEXT    NOT NULL,
    representation  TEXT    NOT NULL,
    description     TEXT    NOT NULL,
    paper_url       TEXT    NOT NULL,
    code_url        TEXT    NOT NULL,
    anonymous       BOOLEAN NOT NULL,
    -- A built-in policy (expert, zero, random) evaluated as a baseline; NULL for uploads.
    baseline        TEXT,
    state           TEXT    NOT NULL CHECK (state IN ('validating', 'rejected', 'queued', 'running', 'finished', 'cancelled', 'failed')),
    -- Admin override: higher runs first, before fair share.
    priority        BIGINT NOT NULL DEFAULT 0,
    package_key     TEXT,
    package_sha256  TEXT    NOT NULL,
    package_bytes   BIGINT  NOT NULL,
    -- policy.toml as JSON.
    manifest        TEXT    NOT NULL,
    inference_ms    DOUBLE PRECISION,
    error           TEXT    NOT NULL DEFAULT '',
    created_at      BIGINT  NOT NULL,
    started_at      BIGINT,
    finished_at     BIGINT
);
CREATE INDEX submissions_user ON submissions (user_id, created_at);
CREATE INDEX submissions_state ON submissions (state, priority, created_at);

CREATE TABLE trials (
    id                BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    submission_id     BIGINT  NOT NULL REFERENCES submissions (id) ON DELETE CASCADE,
    condition_id      BIGINT  NOT NULL REFERENCES trial_conditions (id),
    position          BIGINT  NOT NULL,
    -- failed: the policy broke (counts against it); robot_fault: the cell did (never does).
    state             TEXT    NOT NULL CHECK (state IN ('queued', 'running', 'finished', 'failed', 'robot_fault', 'cancelled')),
    robot_id          BIGINT REFERENCES robots (id),
    lease_id          TEXT,
    lease_expires_at  BIGINT,
    attempts          BIGINT NOT NULL DEFAULT 0,
    reward_g          DOUBLE PRECISION,
    success           BOOLEAN,
    duration_ms       BIGINT,
    inference_ms      DOUBLE PRECISION,
    episode_id        TEXT,
    error             TEXT    NOT NULL DEFAULT '',
    started_at        BIGINT,
    finished_at       BIGINT,
    UNIQUE (submission_id, position)
);
CREATE INDEX trials_state ON trials (state, submission_id);
CREATE INDEX trials_robot ON trials (robot_id, state);
