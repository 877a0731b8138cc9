-- Teleoperation (SPEC §5).
--
-- Robot modes: the scheduler leases trials only to robots in `evaluation` mode, operators
-- drive robots in `teleop` mode, `maintenance` takes a robot out of service. Admins set the
-- mode. Quarantine after a failed self-check stays in `hold`, independent of the mode, so
-- `hold` keeps only 'quarantined' from now on.
ALTER TABLE robots ADD COLUMN mode TEXT NOT NULL DEFAULT 'evaluation'
    CHECK (mode IN ('evaluation', 'teleop', 'maintenance'));
UPDATE robots SET mode = 'maintenance', hold = NULL WHERE hold = 'maintenance';

-- Console sessions and the exclusive control lock: at most one open session per robot (the
-- partial unique index), renewed by heartbeats until `expires_at`; an expired open session
-- is closed by the next one to ask for the lock.
CREATE TABLE teleop_sessions (
    id          TEXT    PRIMARY KEY,
    robot_id    INTEGER NOT NULL REFERENCES robots (id) ON DELETE CASCADE,
    user_id     INTEGER NOT NULL REFERENCES users (id),
    state       TEXT    NOT NULL CHECK (state IN ('open', 'closed')),
    started_at  INTEGER NOT NULL,
    expires_at  INTEGER NOT NULL,
    ended_at    INTEGER,
    end_reason  TEXT    NOT NULL DEFAULT ''
);
CREATE UNIQUE INDEX teleop_sessions_one_open ON teleop_sessions (robot_id) WHERE state = 'open';
CREATE INDEX teleop_sessions_user ON teleop_sessions (user_id, started_at);

-- Who drove a teleoperated episode (from its session, never from the file), and the
-- operator's notes.
ALTER TABLE episodes ADD COLUMN operator_id INTEGER REFERENCES users (id);
ALTER TABLE episodes ADD COLUMN notes TEXT NOT NULL DEFAULT '';
CREATE INDEX episodes_operator ON episodes (operator_id, created_at);
