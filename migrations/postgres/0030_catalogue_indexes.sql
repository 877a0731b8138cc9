-- The catalogue at a million episodes (docs/benchmarks.md, "The episode catalogue at scale"):
-- a newest-first page filtered by one policy, by a rare collection method, or by task and
-- method together (a release's selection) walks one of these in order instead of sorting
-- every match or scanning the whole table for a few.
CREATE INDEX episodes_actor ON episodes (actor, created_at, id);
CREATE INDEX episodes_source ON episodes (source, created_at, id);
CREATE INDEX episodes_task_source ON episodes (task, source, created_at, id);
