-- The highest take number a console session reached, so an operator's next session on the
-- robot numbers its takes on from there instead of from 1 (docs/teleop.md, Takes).
ALTER TABLE teleop_sessions ADD COLUMN takes BIGINT NOT NULL DEFAULT 0 CHECK (takes >= 0);
CREATE INDEX teleop_sessions_robot_user ON teleop_sessions (robot_id, user_id);
