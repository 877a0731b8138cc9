//! Secrets kept for a while and never shown again (a remote policy's API key,
//! `docs/remote-policies.md`): sealed with the server's key by XChaCha20-Poly1305 before they
//! reach the database, each bound to what it belongs to (the associated data), so a sealed value
//! copied to another row does not open. Every server of one database needs the same key
//! (`--secrets-key-file`); without one, a server keeps its own in its data directory.

use std::path::Path;

use chacha20poly1305::aead::{Aead, KeyInit, Payload};
use chacha20poly1305::{XChaCha20Poly1305, XNonce};
use portal_store::SealedSecret;

/// The server's sealing key.
pub struct Secrets {
    cipher: XChaCha20Poly1305,
}

impl std::fmt::Debug for Secrets {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secrets(…)")
    }
}

impl Secrets {
    /// Reads the key (64 hex digits) from `path`, creating the file (mode 0600) with a random key
    /// when `create` and it does not exist.
    pub fn load(path: &Path, create: bool) -> anyhow::Result<Secrets> {
        use anyhow::Context;
        if create && !path.exists() {
            use std::io::Write;
            use std::os::unix::fs::OpenOptionsExt;
            let key: [u8; 32] = rand::random();
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .mode(0o600)
                .open(path)
                .with_context(|| format!("creating the secrets key {}", path.display()))?;
            writeln!(f, "{}", hex::encode(key))?;
        }
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the secrets key {}", path.display()))?;
        let key = hex::decode(text.trim())
            .ok()
            .filter(|k| k.len() == 32)
            .with_context(|| format!("{} must hold 64 hex digits (32 bytes), e.g. from `openssl rand -hex 32`", path.display()))?;
        Ok(Secrets { cipher: XChaCha20Poly1305::new_from_slice(&key).expect("32 bytes") })
    }

    /// Seals `secret` for `bound_to` (e.g. the submission's owner and package).
    pub fn seal(&self, secret: &str, bound_to: &str) -> SealedSecret {
        let nonce: [u8; 24] = rand::random();
        let sealed = self
            .cipher
            .encrypt(&XNonce::from(nonce), Payload { msg: secret.as_bytes(), aad: bound_to.as_bytes() })
            .expect("sealing in memory cannot fail");
        SealedSecret { nonce: hex::encode(nonce), sealed: hex::encode(sealed) }
    }

    /// The secret, if `sealed` was sealed by this key for `bound_to`.
    pub fn open(&self, sealed: &SealedSecret, bound_to: &str) -> Option<String> {
        let nonce: [u8; 24] = hex::decode(&sealed.nonce).ok()?.try_into().ok()?;
        let data = hex::decode(&sealed.sealed).ok()?;
        let plain = self.cipher.decrypt(&XNonce::from(nonce), Payload { msg: &data, aad: bound_to.as_bytes() }).ok()?;
        String::from_utf8(plain).ok()
    }
}

/// What a submission's API key is bound to: its owner and its package.
pub fn submission_binding(user_id: i64, package_sha256: &str) -> String {
    format!("submission-api-key:{user_id}:{package_sha256}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_secret_opens_only_with_its_key_and_binding() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("secrets.key");
        let a = Secrets::load(&path, true).unwrap();
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        let sealed = a.seal("sk-live-123", "submission-api-key:1:ab");
        assert!(!sealed.sealed.contains(&hex::encode("sk-live-123")), "not in the clear");
        assert_eq!(a.open(&sealed, "submission-api-key:1:ab").as_deref(), Some("sk-live-123"));
        assert_eq!(a.open(&sealed, "submission-api-key:2:ab"), None, "bound to its owner and package");
        // The same file gives the same key; another key opens nothing.
        assert_eq!(Secrets::load(&path, false).unwrap().open(&sealed, "submission-api-key:1:ab").as_deref(), Some("sk-live-123"));
        let other = Secrets::load(&dir.path().join("other.key"), true).unwrap();
        assert_eq!(other.open(&sealed, "submission-api-key:1:ab"), None);
        std::fs::write(dir.path().join("bad.key"), "short").unwrap();
        assert!(Secrets::load(&dir.path().join("bad.key"), false).unwrap_err().to_string().contains("64 hex digits"));
    }
}
