-- Finds the trial (and so the submission) an evaluation recording belongs to, for the
-- robot page's links.
CREATE INDEX trials_episode ON trials (episode_id);
