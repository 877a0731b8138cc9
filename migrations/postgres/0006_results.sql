-- Evaluation videos derived from the recordings: the blob key of the MP4 file and what the
-- page states about it (codec, camera, size, frame rate, frames, duration) as JSON.
ALTER TABLE episodes ADD COLUMN video_key TEXT;
ALTER TABLE episodes ADD COLUMN video TEXT;

-- The leaderboard reads a task's finished submissions.
CREATE INDEX submissions_task_state ON submissions (task, state, finished_at);

-- The offline sanity metric (TOTO §6.4): the policy's mean squared joint-action error against
-- held-out expert demonstrations, and how many demonstrations and queries it was measured on.
ALTER TABLE submissions ADD COLUMN offline_mse DOUBLE PRECISION;
ALTER TABLE submissions ADD COLUMN offline_episodes BIGINT;
ALTER TABLE submissions ADD COLUMN offline_queries BIGINT;

-- One of each built-in baseline per task, even when two servers start at the same moment.
CREATE UNIQUE INDEX submissions_one_baseline ON submissions (task, baseline) WHERE baseline IS NOT NULL;
