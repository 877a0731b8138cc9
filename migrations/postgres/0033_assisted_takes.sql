-- Policy-assisted takes (docs/teleop.md): a collection method of their own, `assisted`, in the
-- catalogue and in releases' frozen episode lists.
ALTER TABLE episodes DROP CONSTRAINT episodes_source_check;
ALTER TABLE episodes ADD CONSTRAINT episodes_source_check
    CHECK (source IN ('expert', 'policy', 'teleop', 'replay', 'assisted'));
ALTER TABLE release_episodes DROP CONSTRAINT release_episodes_source_check;
ALTER TABLE release_episodes ADD CONSTRAINT release_episodes_source_check
    CHECK (source IN ('expert', 'policy', 'teleop', 'replay', 'assisted'));
