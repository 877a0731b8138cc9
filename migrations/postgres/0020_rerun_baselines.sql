-- One of each built-in baseline per board, as before, but an exact re-run of a baseline is a
-- copy on no board and does not count.
DROP INDEX submissions_one_baseline;
CREATE UNIQUE INDEX submissions_one_baseline ON submissions (task, cell_class, baseline) WHERE baseline IS NOT NULL AND rerun_of IS NULL;
