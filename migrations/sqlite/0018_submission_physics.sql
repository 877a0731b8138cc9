-- The physics fingerprint a finished submission's counted trials ran under (`mixed` for
-- several): a simulated board holds only entries of one physics (docs/leaderboard.md).
-- Submissions finished before this migration have none and are on no physics board.
ALTER TABLE submissions ADD COLUMN physics TEXT;
CREATE INDEX submissions_board_physics ON submissions (task, cell_class, physics, state);
CREATE INDEX trial_provenance_recorded ON trial_provenance (recorded_at);
