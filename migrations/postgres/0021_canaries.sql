-- Canary runs (docs/scheduling.md, Canary runs): each cell regularly runs a frozen reference
-- policy on a fixed block of conditions. A block is a submission whose trials only its robot
-- is leased, on no board and under no quota; one block per robot is running at a time, which
-- also keeps two servers from scheduling it twice.
ALTER TABLE submissions ADD COLUMN canary_robot_id BIGINT REFERENCES robots (id) ON DELETE CASCADE;
CREATE TABLE canaries (
    id BIGSERIAL PRIMARY KEY,
    robot_id BIGINT NOT NULL REFERENCES robots (id) ON DELETE CASCADE,
    submission_id BIGINT NOT NULL UNIQUE REFERENCES submissions (id) ON DELETE CASCADE,
    reason TEXT NOT NULL CHECK (reason IN ('first', 'trials', 'hours', 'returned', 'admin')),
    policy TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'running' CHECK (state IN ('running', 'passed', 'failed', 'cancelled')),
    method TEXT CHECK (method IN ('exact', 'history')),
    trials BIGINT,
    successes BIGINT,
    mean_reward_g DOUBLE PRECISION,
    detail TEXT NOT NULL DEFAULT '',
    marked BIGINT NOT NULL DEFAULT 0,
    created_at BIGINT NOT NULL,
    judged_at BIGINT
);
CREATE UNIQUE INDEX canaries_one_running ON canaries (robot_id) WHERE state = 'running';
CREATE INDEX canaries_robot ON canaries (robot_id, id);
-- A trial its robot ran since the robot's last good canary, when the next one failed: it needs
-- re-verification until an admin re-queues it (the mark goes with the old result) or clears it.
ALTER TABLE trials ADD COLUMN reverify TEXT CHECK (reverify IN ('needed', 'cleared'));
ALTER TABLE trials ADD COLUMN reverify_canary_id BIGINT REFERENCES canaries (id) ON DELETE SET NULL;
CREATE INDEX trials_reverify ON trials (reverify_canary_id) WHERE reverify IS NOT NULL;
CREATE INDEX trials_robot_finished ON trials (robot_id, finished_at);
-- A canary block of the scripted expert is no baseline of its board.
DROP INDEX submissions_one_baseline;
CREATE UNIQUE INDEX submissions_one_baseline ON submissions (task, cell_class, baseline)
    WHERE baseline IS NOT NULL AND rerun_of IS NULL AND canary_robot_id IS NULL;
