-- A remote policy's API key (docs/remote-policies.md), sealed with the server's key
-- (--secrets-key-file, XChaCha20-Poly1305 bound to its submission's owner and package) and
-- deleted when the submission finishes, fails or is cancelled (both as hex). Never shown again.
CREATE TABLE submission_secrets (
    submission_id BIGINT PRIMARY KEY REFERENCES submissions (id) ON DELETE CASCADE,
    nonce TEXT NOT NULL,
    sealed TEXT NOT NULL
);
