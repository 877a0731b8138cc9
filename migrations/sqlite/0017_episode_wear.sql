-- What each recording cost its cell in wear, counted from its joint states on ingest
-- (`episodes/wear.rs`): the robot page and /metrics sum them per robot. Recordings catalogued
-- before this migration count 0.
ALTER TABLE episodes ADD COLUMN motion_ms INTEGER NOT NULL DEFAULT 0 CHECK (motion_ms >= 0);
ALTER TABLE episodes ADD COLUMN gripper_cycles INTEGER NOT NULL DEFAULT 0 CHECK (gripper_cycles >= 0);
