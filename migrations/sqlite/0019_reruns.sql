-- Exact re-runs (docs/leaderboard.md): a copy of a finished simulated submission, run again
-- and compared with it trial by trial. A re-run is on no board; its verdict, once compared,
-- is written once (by whichever server compares it first).
ALTER TABLE submissions ADD COLUMN rerun_of INTEGER REFERENCES submissions (id) ON DELETE CASCADE;
ALTER TABLE submissions ADD COLUMN rerun_verdict TEXT CHECK (rerun_verdict IN ('reproduced', 'mismatch', 'incomparable'));
ALTER TABLE submissions ADD COLUMN rerun_detail TEXT NOT NULL DEFAULT '';
CREATE INDEX submissions_rerun ON submissions (rerun_of, state);
