-- Review before release (docs/datasets.md, "Review"): each catalogued episode's review state,
-- set on ingest from QA and its quality metrics and changed by admins on the review page, and
-- the metrics themselves as JSON. Episodes already catalogued keep what their QA said:
-- passed ones stay releasable, failed ones are rejected.
ALTER TABLE episodes ADD COLUMN review TEXT NOT NULL DEFAULT 'accepted'
    CHECK (review IN ('accepted', 'rejected', 'needs_review'));
ALTER TABLE episodes ADD COLUMN review_detail TEXT NOT NULL DEFAULT '';
ALTER TABLE episodes ADD COLUMN reviewed_by INTEGER REFERENCES users (id);
ALTER TABLE episodes ADD COLUMN reviewed_at INTEGER;
ALTER TABLE episodes ADD COLUMN quality TEXT NOT NULL DEFAULT '{}';
UPDATE episodes SET review = 'rejected', review_detail = 'failed QA' WHERE qa_status = 'failed';
CREATE INDEX episodes_review ON episodes (review, created_at);
