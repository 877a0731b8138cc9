-- Cell classes (SPEC §4): a robot type and sim/real, e.g. 'panda-sim'. A submission runs all
-- its trials on one class and is ranked only on that class's board.
ALTER TABLE robots ADD COLUMN cell_class TEXT NOT NULL DEFAULT 'panda-sim'
    CHECK (cell_class LIKE '%_-sim' OR cell_class LIKE '%_-real');
UPDATE robots SET cell_class = lower(
    CASE WHEN robot_type LIKE '%-sim' THEN substr(robot_type, 1, length(robot_type) - 4)
         WHEN robot_type LIKE '%-real' THEN substr(robot_type, 1, length(robot_type) - 5)
         ELSE robot_type END
    || CASE WHEN sim THEN '-sim' ELSE '-real' END);

-- Every existing submission ran on the simulated cells.
ALTER TABLE submissions ADD COLUMN cell_class TEXT NOT NULL DEFAULT 'panda-sim'
    CHECK (cell_class LIKE '%_-sim' OR cell_class LIKE '%_-real');
DROP INDEX submissions_task_state;
CREATE INDEX submissions_board ON submissions (task, cell_class, state, finished_at);

-- The boards submissions may be evaluated on. Each task's simulated board is opened at start;
-- a real cell class only takes submissions once an admin opens its board.
CREATE TABLE boards (
    task        TEXT   NOT NULL,
    cell_class  TEXT   NOT NULL CHECK (cell_class LIKE '%_-sim' OR cell_class LIKE '%_-real'),
    -- NULL when the portal opened it (the simulated boards).
    opened_by   BIGINT REFERENCES users (id),
    opened_at   BIGINT NOT NULL,
    PRIMARY KEY (task, cell_class)
);

-- One of each built-in baseline per board.
DROP INDEX submissions_one_baseline;
CREATE UNIQUE INDEX submissions_one_baseline ON submissions (task, cell_class, baseline) WHERE baseline IS NOT NULL;
