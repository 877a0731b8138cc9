-- Why a trial ended early or failed when the policy caused it (collision, protective stop,
-- policy error, physics it blew up); NULL for a trial that ran to its end. The detail is in
-- `error`.
ALTER TABLE trials ADD COLUMN cause TEXT
    CHECK (cause IN ('collision', 'protective_stop', 'policy_error', 'unstable_physics'));
-- Every policy failure recorded so far was an inference or action error.
UPDATE trials SET cause = 'policy_error' WHERE state = 'failed';
