-- Re-evaluation on new physics (docs/leaderboard.md, Boards and physics): an entry whose board
-- was archived by a new simulator physics runs again as a new entry of the same owner, which
-- lands on the board of the physics it runs under; the original stays on the archived board.
-- Each entry is re-evaluated at most once (its copy can be, in turn, on the next physics), and
-- a board's baselines are one of each per generation.
ALTER TABLE submissions ADD COLUMN reevaluation_of BIGINT REFERENCES submissions (id) ON DELETE SET NULL;
CREATE UNIQUE INDEX submissions_one_reevaluation ON submissions (reevaluation_of) WHERE reevaluation_of IS NOT NULL;
DROP INDEX submissions_one_baseline;
CREATE UNIQUE INDEX submissions_one_baseline ON submissions (task, cell_class, baseline, COALESCE(reevaluation_of, 0))
    WHERE baseline IS NOT NULL AND rerun_of IS NULL AND canary_robot_id IS NULL;
