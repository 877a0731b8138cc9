-- Policy-assisted takes (docs/teleop.md): a collection method of their own, `assisted`, in the
-- catalogue and in releases' frozen episode lists. SQLite cannot change a CHECK constraint, so
-- the three tables involved are rebuilt with the same columns, rows and indexes (renaming
-- `episodes` points `validation_episodes`' foreign key at the old table, so it is rebuilt too).
ALTER TABLE episodes RENAME TO episodes_0032;
CREATE TABLE episodes (
    id           TEXT    PRIMARY KEY,
    robot_id     INTEGER NOT NULL REFERENCES robots (id),
    task         TEXT    NOT NULL,
    source       TEXT    NOT NULL CHECK (source IN ('expert', 'policy', 'teleop', 'replay', 'assisted')),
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
    qa_status    TEXT    NOT NULL CHECK (qa_status IN ('passed', 'failed')),
    qa_detail    TEXT    NOT NULL,
    metadata     TEXT    NOT NULL,
    created_at   INTEGER NOT NULL,
    video_key    TEXT,
    video        TEXT,
    operator_id  INTEGER REFERENCES users (id),
    notes        TEXT    NOT NULL DEFAULT '',
    motion_ms    INTEGER NOT NULL DEFAULT 0 CHECK (motion_ms >= 0),
    gripper_cycles INTEGER NOT NULL DEFAULT 0 CHECK (gripper_cycles >= 0),
    notified_at  INTEGER,
    review       TEXT    NOT NULL DEFAULT 'accepted' CHECK (review IN ('accepted', 'rejected', 'needs_review')),
    review_detail TEXT   NOT NULL DEFAULT '',
    reviewed_by  INTEGER REFERENCES users (id),
    reviewed_at  INTEGER,
    quality      TEXT    NOT NULL DEFAULT '{}'
);
INSERT INTO episodes (id, robot_id, task, source, actor, target, material, location, seed, reward_g, success,
    duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at, video_key, video,
    operator_id, notes, motion_ms, gripper_cycles, notified_at, review, review_detail, reviewed_by, reviewed_at, quality)
SELECT id, robot_id, task, source, actor, target, material, location, seed, reward_g, success,
    duration_ms, steps, frames, bytes, sha256, blob_key, qa_status, qa_detail, metadata, created_at, video_key, video,
    operator_id, notes, motion_ms, gripper_cycles, notified_at, review, review_detail, reviewed_by, reviewed_at, quality
FROM episodes_0032;

ALTER TABLE validation_episodes RENAME TO validation_episodes_0032;
CREATE TABLE validation_episodes (
    task        TEXT   NOT NULL,
    version     INTEGER NOT NULL,
    position    INTEGER NOT NULL,
    episode_id  TEXT   NOT NULL REFERENCES episodes (id),
    sha256      TEXT   NOT NULL,
    PRIMARY KEY (task, version, position),
    FOREIGN KEY (task, version) REFERENCES validation_sets (task, version)
);
INSERT INTO validation_episodes (task, version, position, episode_id, sha256)
SELECT task, version, position, episode_id, sha256 FROM validation_episodes_0032;
DROP TABLE validation_episodes_0032;
DROP TABLE episodes_0032;

CREATE INDEX episodes_robot ON episodes (robot_id, created_at);
CREATE INDEX episodes_task ON episodes (task, created_at);
CREATE INDEX episodes_task_source_seed ON episodes (task, source, seed);
CREATE INDEX episodes_operator ON episodes (operator_id, created_at);
CREATE INDEX episodes_created ON episodes (created_at, id);
CREATE INDEX episodes_unnotified ON episodes (id) WHERE notified_at IS NULL;
CREATE INDEX episodes_review ON episodes (review, created_at);
CREATE INDEX episodes_actor ON episodes (actor, created_at, id);
CREATE INDEX episodes_source ON episodes (source, created_at, id);
CREATE INDEX episodes_task_source ON episodes (task, source, created_at, id);

ALTER TABLE release_episodes RENAME TO release_episodes_0032;
CREATE TABLE release_episodes (
    release_id  INTEGER NOT NULL REFERENCES releases (id) ON DELETE CASCADE,
    -- `episode_index` in the exports.
    position    INTEGER NOT NULL,
    episode_id  TEXT    NOT NULL,
    split       TEXT    NOT NULL CHECK (split IN ('train', 'validation')),
    task        TEXT    NOT NULL,
    source      TEXT    NOT NULL CHECK (source IN ('expert', 'policy', 'teleop', 'replay', 'assisted')),
    target      TEXT    NOT NULL,
    material    TEXT    NOT NULL,
    location    TEXT    NOT NULL,
    success     INTEGER CHECK (success IN (0, 1)),
    reward_g    REAL,
    steps       INTEGER NOT NULL,
    sha256      TEXT    NOT NULL,
    PRIMARY KEY (release_id, position),
    UNIQUE (release_id, episode_id)
);
INSERT INTO release_episodes (release_id, position, episode_id, split, task, source, target, material, location,
    success, reward_g, steps, sha256)
SELECT release_id, position, episode_id, split, task, source, target, material, location, success, reward_g, steps, sha256
FROM release_episodes_0032;
DROP TABLE release_episodes_0032;
CREATE INDEX release_episodes_episode ON release_episodes (episode_id);
