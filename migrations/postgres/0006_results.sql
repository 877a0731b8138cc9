-- Evaluation videos derived from the recordings: the blob key of the MP4 file and what the
-- page states about it (codec, camera, size, frame rate, frames, duration) as JSON.
ALTER TABLE episodes ADD COLUMN video_key TEXT;
ALTER TABLE episodes ADD COLUMN video TEXT;

-- The leaderboard reads a task's finished submissions.
CREATE INDEX submissions_task_state ON submissions (task, state, finished_at);
