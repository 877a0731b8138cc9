-- The offline metric's validation sets (TOTO §6.4): per task, frozen lists of catalogued
-- expert demonstrations with their SHA-256, versioned. A new version means re-measuring, so
-- numbers measured on different sets are never mixed.
CREATE TABLE validation_sets (
    task        TEXT   NOT NULL,
    version     BIGINT NOT NULL CHECK (version >= 1),
    created_at  BIGINT NOT NULL,
    PRIMARY KEY (task, version)
);

CREATE TABLE validation_episodes (
    task        TEXT   NOT NULL,
    version     BIGINT NOT NULL,
    position    BIGINT NOT NULL,
    episode_id  TEXT   NOT NULL REFERENCES episodes (id),
    sha256      TEXT   NOT NULL,
    PRIMARY KEY (task, version, position),
    FOREIGN KEY (task, version) REFERENCES validation_sets (task, version)
);

-- Which set a submission's offline metric was measured on, e.g. 'scooping-v1'.
ALTER TABLE submissions ADD COLUMN offline_set TEXT;
-- Looking up the demonstrations recorded for a set.
CREATE INDEX episodes_task_source_seed ON episodes (task, source, seed);
