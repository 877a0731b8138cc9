-- The lease round keeps each board's queue heads between rounds (docs/scheduling.md, "The
-- lease round"). This counter moves whenever a trial may have joined the queue or moved up in
-- it: trials queued (a new submission, a re-run, a retry, an expired lease), a submission's
-- priority or session limit changed, one unpaused or made active again. A round that finds
-- the counter where it left it leases from what it kept; one that finds it moved reads the
-- heads again. Leaving the queue needs no count: a claim checks the trial and its submission.
CREATE TABLE queue_generation (
    id         INTEGER PRIMARY KEY CHECK (id = 1),
    generation INTEGER NOT NULL
);
INSERT INTO queue_generation (id, generation) VALUES (1, 0);

CREATE TRIGGER trials_queued_insert AFTER INSERT ON trials WHEN NEW.state = 'queued'
BEGIN
    UPDATE queue_generation SET generation = generation + 1 WHERE id = 1;
END;

CREATE TRIGGER trials_requeued AFTER UPDATE OF state ON trials
WHEN NEW.state = 'queued' AND OLD.state <> 'queued'
BEGIN
    UPDATE queue_generation SET generation = generation + 1 WHERE id = 1;
END;

CREATE TRIGGER submissions_queue_changed AFTER UPDATE ON submissions
WHEN NEW.priority <> OLD.priority
  OR NEW.max_sessions IS NOT OLD.max_sessions
  OR NEW.canary_robot_id IS NOT OLD.canary_robot_id
  OR (OLD.paused IS NOT NULL AND NEW.paused IS NULL)
  OR (NEW.state IN ('queued', 'running') AND OLD.state NOT IN ('queued', 'running'))
BEGIN
    UPDATE queue_generation SET generation = generation + 1 WHERE id = 1;
END;
