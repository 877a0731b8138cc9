-- An operator's reviewers (docs/datasets.md, "Review"): people an admin lets decide the review
-- state of that operator's takes on the review page, beside admins.
CREATE TABLE take_reviewers (
    operator_id  INTEGER NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    reviewer_id  INTEGER NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    created_at   INTEGER NOT NULL,
    PRIMARY KEY (operator_id, reviewer_id),
    CHECK (operator_id <> reviewer_id)
);
CREATE INDEX take_reviewers_reviewer ON take_reviewers (reviewer_id, operator_id);
