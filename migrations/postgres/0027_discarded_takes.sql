-- Takes their operators deleted soon after recording them (docs/teleop.md, "Delete my last
-- take"): out of the catalogue, the row kept here as JSON and the recording left in the blob
-- store, so a mistaken delete can be looked into. The delete itself is in the audit log.
CREATE TABLE discarded_takes (
    id           TEXT    PRIMARY KEY,
    robot_id     BIGINT  NOT NULL,
    operator_id  BIGINT  NOT NULL,
    blob_key     TEXT    NOT NULL,
    episode      TEXT    NOT NULL,
    discarded_at BIGINT  NOT NULL
);
CREATE INDEX discarded_takes_operator ON discarded_takes (operator_id, discarded_at);
