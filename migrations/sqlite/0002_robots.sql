-- Robot cells: the registry, their connection state and their history.

CREATE TABLE robots (
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    name           TEXT    NOT NULL UNIQUE,
    robot_type     TEXT    NOT NULL,
    sim            INTEGER NOT NULL DEFAULT 0 CHECK (sim IN (0, 1)),
    -- Comma-separated task names the cell is registered for, e.g. 'pouring,scooping'.
    tasks          TEXT    NOT NULL,
    -- Comma-separated camera names, as announced by the worker's last hello.
    cameras        TEXT    NOT NULL DEFAULT '',
    -- Only the SHA-256 of the robot token is stored.
    token_hash     TEXT    NOT NULL UNIQUE,
    token_prefix   TEXT    NOT NULL,
    -- Set by an admin or a failed self-check; a connection never clears it.
    hold           TEXT    CHECK (hold IN ('quarantined', 'maintenance')),
    -- The live connection, if any: which one (a newer one replaces it) and when it last spoke.
    connection_id  TEXT,
    busy           INTEGER NOT NULL DEFAULT 0 CHECK (busy IN (0, 1)),
    last_seen_at   INTEGER,
    agent          TEXT    NOT NULL DEFAULT '',
    created_at     INTEGER    NOT NULL
);

CREATE TABLE robot_events (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    robot_id   INTEGER    NOT NULL REFERENCES robots (id) ON DELETE CASCADE,
    -- connected, disconnected, self_check_passed, self_check_failed, quarantined, ...
    kind       TEXT    NOT NULL,
    detail     TEXT    NOT NULL,
    created_at INTEGER    NOT NULL
);
CREATE INDEX robot_events_robot_id ON robot_events (robot_id, id);
