-- Fair share counts each user's trials started in the last day.
CREATE INDEX trials_started ON trials (started_at);
