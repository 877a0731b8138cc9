-- Remote policies (docs/remote-policies.md): how many of a submission's trials may run at once
-- (a served policy's `max_sessions`; NULL for no limit), and a submission paused because its
-- policy server could not be reached when its trials started (`failed_starts` in a row), with
-- the reason its owner sees until they resume it; or one whose agent (`agent = true`) has not
-- connected and passed its check yet.
ALTER TABLE submissions ADD COLUMN max_sessions INTEGER CHECK (max_sessions IS NULL OR max_sessions > 0);
ALTER TABLE submissions ADD COLUMN paused TEXT CHECK (paused IS NULL OR paused IN ('policy_unreachable', 'awaiting_agent'));
ALTER TABLE submissions ADD COLUMN paused_detail TEXT NOT NULL DEFAULT '';
ALTER TABLE submissions ADD COLUMN failed_starts INTEGER NOT NULL DEFAULT 0;
-- Which server holds the control socket of a policy's agent (its relay URL), so a cell on another
-- server is relayed there; NULL while none does.
ALTER TABLE submissions ADD COLUMN agent_via TEXT;
