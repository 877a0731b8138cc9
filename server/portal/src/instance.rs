//! This server's name among the servers sharing a database or a data directory
//! (`--instance-name`): its simulated cells carry it in their robot names, and a server
//! refuses to start when another live one has it (`cells.rs`).

use std::net::SocketAddr;

/// At most this long: the name goes into robot names (64 characters at most).
const MAX_INSTANCE_NAME: usize = 40;

/// An instance name is lower-case letters, digits and `-`.
pub fn check_instance_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= MAX_INSTANCE_NAME
        && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
        && !name.starts_with('-');
    if ok { Ok(()) } else { Err(format!("an instance name is 1 to {MAX_INSTANCE_NAME} lower-case letters, digits and -, e.g. web-2")) }
}

/// This server's instance name: the configured one, or the host name and the port it listens
/// on (`gpu-node-3-8080`), which no other live server can share.
pub fn instance_name(configured: Option<&str>, addr: SocketAddr) -> String {
    if let Some(name) = configured {
        return name.to_owned();
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").ok().or_else(|| std::env::var("HOSTNAME").ok()).unwrap_or_default();
    let mut host: String = host.trim().to_ascii_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
    host = host.trim_matches('-').chars().take(MAX_INSTANCE_NAME - 6).collect();
    if host.is_empty() {
        host = "portal".into();
    }
    format!("{host}-{}", addr.port())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_names_are_checked_and_default_to_host_and_port() {
        assert!(check_instance_name("web-2").is_ok());
        for bad in ["", "Web", "a b", "-x", "ü", &"x".repeat(41)] {
            assert!(check_instance_name(bad).is_err(), "{bad:?}");
        }
        let addr: SocketAddr = "127.0.0.1:8123".parse().unwrap();
        assert_eq!(instance_name(Some("web-2"), addr), "web-2");
        let default = instance_name(None, addr);
        assert!(default.ends_with("-8123") && check_instance_name(&default).is_ok(), "{default}");
    }
}
