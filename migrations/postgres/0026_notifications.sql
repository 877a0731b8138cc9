-- Per-user notifications (docs/notifications.md): an e-mail and/or a webhook when a user's
-- work is done. `notified_at` marks an event the notifier has handled, so the servers' sweeps
-- claim each one once; what ended before this migration counts as handled.
CREATE TABLE notification_settings (
    user_id     BIGINT  PRIMARY KEY REFERENCES users (id) ON DELETE CASCADE,
    email       BOOLEAN NOT NULL DEFAULT FALSE,
    webhook_url TEXT    NOT NULL DEFAULT '',
    updated_at  BIGINT  NOT NULL
);
ALTER TABLE submissions ADD COLUMN notified_at BIGINT;
UPDATE submissions SET notified_at = 0 WHERE state IN ('finished', 'failed', 'rejected', 'cancelled');
CREATE INDEX submissions_unnotified ON submissions (id) WHERE notified_at IS NULL;
ALTER TABLE episodes ADD COLUMN notified_at BIGINT;
UPDATE episodes SET notified_at = 0;
CREATE INDEX episodes_unnotified ON episodes (id) WHERE notified_at IS NULL;
ALTER TABLE releases ADD COLUMN notified_at BIGINT;
UPDATE releases SET notified_at = 0 WHERE state IN ('published', 'failed');
CREATE INDEX releases_unnotified ON releases (id) WHERE notified_at IS NULL;
