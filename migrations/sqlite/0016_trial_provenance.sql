-- What produced each trial's result (docs/leaderboard.md, Provenance): read from the recording
-- the result was checked against and written in the result's own transaction. A trial whose
-- policy failed to load recorded nothing and has none. The robot's name is kept as it was, so
-- renaming or removing a robot changes no record.
CREATE TABLE trial_provenance (
    trial_id            INTEGER PRIMARY KEY REFERENCES trials (id) ON DELETE CASCADE,
    episode_id          TEXT    NOT NULL,
    robot_id            INTEGER NOT NULL,
    robot_name          TEXT    NOT NULL,
    cell_class          TEXT    NOT NULL,
    -- A simulator names its physics fingerprint, a real cell's driver its calibration.
    software_kind       TEXT    NOT NULL CHECK (software_kind IN ('simulator', 'driver')),
    software_name       TEXT    NOT NULL,
    software_version    TEXT    NOT NULL,
    physics_fingerprint TEXT,
    calibration         TEXT,
    worker_version      TEXT    NOT NULL,
    worker_commit       TEXT    NOT NULL,
    server_version      TEXT    NOT NULL,
    server_commit       TEXT    NOT NULL,
    grid_version        INTEGER NOT NULL CHECK (grid_version >= 0),
    seed                INTEGER NOT NULL,
    policy              TEXT    NOT NULL,
    recorded_at         INTEGER NOT NULL,
    CHECK ((software_kind = 'simulator') = (physics_fingerprint IS NOT NULL)),
    CHECK ((software_kind = 'driver') = (calibration IS NOT NULL))
);
CREATE INDEX trial_provenance_fingerprint ON trial_provenance (physics_fingerprint);
