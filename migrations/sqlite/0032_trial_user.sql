-- Fair share counts each user's trials started in the usage window at every lease round.
-- Counted through the submissions join, that read every submission (a hash of the table:
-- the round's cost grew with it); the submission's owner is kept on the trial when it is
-- leased instead, so the count reads the window's trials alone, from one index.
ALTER TABLE trials ADD COLUMN user_id INTEGER REFERENCES users (id);
UPDATE trials SET user_id = (SELECT s.user_id FROM submissions s WHERE s.id = trials.submission_id)
    WHERE started_at IS NOT NULL;
DROP INDEX trials_started;
CREATE INDEX trials_started_user ON trials (started_at, user_id);
