-- An admin's e-stop ends a running trial as `stopped_by_admin`: not scored, then re-queued or
-- dropped as the admin chose.
ALTER TABLE trials DROP CONSTRAINT trials_state_check;
ALTER TABLE trials ADD CONSTRAINT trials_state_check
    CHECK (state IN ('queued', 'running', 'finished', 'failed', 'robot_fault', 'cancelled', 'stopped_by_admin'));
