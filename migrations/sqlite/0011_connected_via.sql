-- The address of the portal server holding a robot's worker connection, so a console opened
-- on another server of the same database is relayed to it (docs/teleop.md, Several servers).
ALTER TABLE robots ADD COLUMN connected_via TEXT;
