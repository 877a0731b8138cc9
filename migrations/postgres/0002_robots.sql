-- Robot cells: the registry, their connection state and their history.

CREATE TABLE robots (
    id             BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name           TEXT    NOT NULL UNIQUE,
    robot_type     TEXT    NOT NULL,
    sim            BOOLEAN NOT NULL DEFAULT FALSE,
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
    busy           BOOLEAN NOT NULL DEFAULT FALSE,
    last_seen_at   BIGINT,
    agent          TEXT    NOT NULL DEFAULT '',
    created_at     BIGINT    NOT NULL
);

CREATE TABLE robot_events (
    id         BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    robot_id   BIGINT    NOT NULL REFERENCES robots (id) ON DELETE CASCADE,
    -- connected, disconnected, self_check_passed, self_check_failed, quarantined, ...
    kind       TEXT    NOT NULL,
    detail     TEXT    NOT NULL,
    created_at BIGINT    NOT NULL
);
CREATE INDEX robot_events_robot_id ON robot_events (robot_id, id);
