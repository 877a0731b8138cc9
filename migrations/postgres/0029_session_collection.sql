-- Resume without mixing (docs/teleop.md, "One session, one collection"): what a console
-- session collects (task, cell class, cameras, control rate), fixed by its first catalogued
-- take; a later take of the session that differs is refused on upload.
ALTER TABLE teleop_sessions ADD COLUMN collection TEXT;
