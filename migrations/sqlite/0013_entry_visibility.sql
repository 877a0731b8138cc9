-- Who sees a submission's leaderboard entry: public (everyone, once finished) or private
-- (its owner and admins, on a board of their own). Everything submitted so far was public.
ALTER TABLE submissions ADD COLUMN visibility TEXT NOT NULL DEFAULT 'public'
    CHECK (visibility IN ('public', 'private'));
-- When its owner took a public entry off the board; the row and its trials stay for audit.
ALTER TABLE submissions ADD COLUMN withdrawn_at INTEGER;
