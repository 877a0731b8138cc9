-- Dataset releases (SPEC §6): immutable, versioned lists of catalogued episodes with their
-- files in the blob store.
--
-- A release is built in the background (`building`, with progress and a heartbeat so another
-- server can tell a dead build from a slow one) and published in one transaction that writes
-- its episode list and file manifest. A failed or interrupted build becomes `failed`: its
-- files are deleted, and its name and version may be used again (the partial unique index).
CREATE TABLE releases (
    id              INTEGER PRIMARY KEY,
    name            TEXT    NOT NULL,
    version         TEXT    NOT NULL,
    state           TEXT    NOT NULL CHECK (state IN ('building', 'published', 'failed')),
    license         TEXT    NOT NULL,
    -- JSON: the dataset card's seven datasheet sections.
    card            TEXT    NOT NULL,
    -- JSON: the filter, includes, excludes and validation share it was built from.
    selection       TEXT    NOT NULL,
    -- Every file of the release is stored under this prefix of the blob store.
    blob_prefix     TEXT    NOT NULL,
    created_by      INTEGER REFERENCES users (id),
    created_at      INTEGER NOT NULL,
    heartbeat_at    INTEGER NOT NULL,
    published_at    INTEGER,
    stage           TEXT    NOT NULL DEFAULT '',
    progress_done   INTEGER NOT NULL DEFAULT 0,
    progress_total  INTEGER NOT NULL DEFAULT 0,
    error           TEXT    NOT NULL DEFAULT '',
    -- JSON, written at publication: per-task statistics and the changelog.
    stats           TEXT    NOT NULL DEFAULT '[]',
    changelog       TEXT,
    episodes        INTEGER NOT NULL DEFAULT 0,
    bytes           INTEGER NOT NULL DEFAULT 0
);
CREATE UNIQUE INDEX releases_name_version ON releases (name, version) WHERE state <> 'failed';
CREATE INDEX releases_state ON releases (state, heartbeat_at);

-- A published release's episodes, frozen: the attributes are copied so that a later change
-- to the catalogue (or deleting the episode) never changes the release. No foreign key to
-- `episodes` for the same reason.
CREATE TABLE release_episodes (
    release_id  INTEGER NOT NULL REFERENCES releases (id) ON DELETE CASCADE,
    -- `episode_index` in the exports.
    position    INTEGER NOT NULL,
    episode_id  TEXT    NOT NULL,
    split       TEXT    NOT NULL CHECK (split IN ('train', 'validation')),
    task        TEXT    NOT NULL,
    source      TEXT    NOT NULL CHECK (source IN ('expert', 'policy', 'teleop', 'replay')),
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
CREATE INDEX release_episodes_episode ON release_episodes (episode_id);

-- A published release's manifest: every file with its SHA-256.
CREATE TABLE release_files (
    release_id  INTEGER NOT NULL REFERENCES releases (id) ON DELETE CASCADE,
    path        TEXT    NOT NULL,
    bytes       INTEGER NOT NULL,
    sha256      TEXT    NOT NULL,
    blob_key    TEXT    NOT NULL,
    PRIMARY KEY (release_id, path)
);

-- The catalogue's filters.
CREATE INDEX episodes_created ON episodes (created_at, id);
