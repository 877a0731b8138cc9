//! Where a remote policy may be reached. A policy's URL is the researcher's to choose, so it
//! could name the portal's own network: the host is resolved once, every address checked, and
//! the connection made to the address that passed (no second lookup an attacker's DNS could
//! answer differently). Loopback, private, link-local (cloud metadata at 169.254.169.254),
//! multicast, unique-local and other special addresses are refused unless the portal runs
//! with `--allow-private-policy-hosts` (labs on one network, tests).

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};

/// A checked URL and the address to connect to.
#[derive(Debug, Clone)]
pub struct Target {
    pub url: url::Url,
    pub addr: SocketAddr,
}

/// Parses and resolves a policy server's `url`; the error says what is wrong with it.
pub async fn resolve(url: &str, allow_private: bool) -> Result<Target, String> {
    let parsed = url::Url::parse(url).map_err(|e| format!("{url:?} is not a URL: {e}"))?;
    if !matches!(parsed.scheme(), "ws" | "wss") {
        return Err(format!("policy servers are reached over ws:// or wss://, not {}://", parsed.scheme()));
    }
    resolve_checked(parsed, "policy servers", allow_private).await
}

/// The same for an HTTP endpoint a user names (a notification webhook): `http(s)://` only,
/// `what` names such endpoints in the refusal.
pub async fn resolve_http(url: &str, what: &str, allow_private: bool) -> Result<Target, String> {
    let parsed = url::Url::parse(url).map_err(|e| format!("{url:?} is not a URL: {e}"))?;
    if !matches!(parsed.scheme(), "http" | "https") {
        return Err(format!("{what} are reached over http:// or https://, not {}://", parsed.scheme()));
    }
    resolve_checked(parsed, what, allow_private).await
}

async fn resolve_checked(url: url::Url, what: &str, allow_private: bool) -> Result<Target, String> {
    let host = url.host().ok_or("the URL has no host")?.to_owned();
    let port = url.port_or_known_default().ok_or("the URL has no port")?;
    let addrs: Vec<SocketAddr> = match &host {
        url::Host::Ipv4(ip) => vec![SocketAddr::new(IpAddr::V4(*ip), port)],
        url::Host::Ipv6(ip) => vec![SocketAddr::new(IpAddr::V6(*ip), port)],
        url::Host::Domain(name) => {
            tokio::net::lookup_host((name.as_str(), port)).await.map_err(|e| format!("the host {name} cannot be resolved: {e}"))?.collect()
        }
    };
    let first = *addrs.first().ok_or_else(|| format!("the host {host} has no addresses"))?;
    if allow_private {
        return Ok(Target { url, addr: first });
    }
    match addrs.iter().find(|a| is_public(a.ip())) {
        Some(addr) => Ok(Target { url, addr: *addr }),
        None => Err(format!("{host} is at {}, a {} address; this portal reaches only public {what}", first.ip(), kind(first.ip()))),
    }
}

/// Whether an address is on the public internet.
pub fn is_public(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => is_public_v4(v4),
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => is_public_v4(v4),
            None => is_public_v6(v6),
        },
    }
}

fn is_public_v4(ip: Ipv4Addr) -> bool {
    let [a, b, c, _] = ip.octets();
    !(ip.is_unspecified()
        || ip.is_loopback()
        || ip.is_private()
        || ip.is_link_local()
        || ip.is_multicast()
        || ip.is_broadcast()
        || ip.is_documentation()
        || a == 0
        // Carrier-grade NAT (and Alibaba's metadata service at 100.100.100.200).
        || (a == 100 && (64..128).contains(&b))
        // IETF protocol assignments, benchmarking, reserved.
        || (a == 192 && b == 0 && c == 0)
        || (a == 198 && (b == 18 || b == 19))
        || a >= 240)
}

fn is_public_v6(ip: Ipv6Addr) -> bool {
    let first = ip.segments()[0];
    !(ip.is_unspecified()
        || ip.is_loopback()
        || ip.is_multicast()
        // Unique local fc00::/7 (AWS's metadata at fd00:ec2::254) and link-local fe80::/10.
        || (first & 0xfe00) == 0xfc00
        || (first & 0xffc0) == 0xfe80
        // Documentation 2001:db8::/32, NAT64 64:ff9b::/96 (it reaches v4 addresses), 6to4 and
        // discard-only.
        || (first == 0x2001 && ip.segments()[1] == 0x0db8)
        || (first == 0x0064 && ip.segments()[1] == 0xff9b)
        || first == 0x2002
        || first == 0x0100)
}

fn kind(ip: IpAddr) -> &'static str {
    let v4 = match ip {
        IpAddr::V4(v4) => Some(v4),
        IpAddr::V6(v6) => v6.to_ipv4_mapped(),
    };
    match (ip, v4) {
        (_, Some(v4)) if v4.is_loopback() => "loopback",
        (_, Some(v4)) if v4.is_private() => "private",
        (_, Some(v4)) if v4.is_link_local() => "link-local (cloud metadata)",
        (_, Some(v4)) if v4.is_multicast() => "multicast",
        (IpAddr::V6(v6), None) if v6.is_loopback() => "loopback",
        (IpAddr::V6(v6), None) if (v6.segments()[0] & 0xfe00) == 0xfc00 => "unique-local",
        (IpAddr::V6(v6), None) if (v6.segments()[0] & 0xffc0) == 0xfe80 => "link-local",
        (IpAddr::V6(v6), None) if v6.is_multicast() => "multicast",
        _ => "reserved",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn special_addresses_are_not_public() {
        for ip in [
            "127.0.0.1",
            "10.1.2.3",
            "172.16.0.1",
            "192.168.1.1",
            "169.254.169.254",
            "100.100.100.200",
            "224.0.0.1",
            "0.0.0.0",
            "255.255.255.255",
            "::1",
            "::",
            "fd00:ec2::254",
            "fe80::1",
            "ff02::1",
            "::ffff:127.0.0.1",
            "::ffff:169.254.169.254",
            "64:ff9b::a9fe:a9fe",
        ] {
            assert!(!is_public(ip.parse().unwrap()), "{ip}");
        }
        for ip in ["8.8.8.8", "1.1.1.1", "2606:4700:4700::1111", "::ffff:8.8.8.8"] {
            assert!(is_public(ip.parse().unwrap()), "{ip}");
        }
    }

    #[tokio::test]
    async fn urls_are_checked_and_resolved_once() {
        let e = resolve("ws://127.0.0.1:8000", false).await.unwrap_err();
        assert!(e.contains("127.0.0.1, a loopback address"), "{e}");
        let e = resolve("ws://[fd00:ec2::254]/", false).await.unwrap_err();
        assert!(e.contains("unique-local"), "{e}");
        let e = resolve("ws://169.254.169.254/latest", false).await.unwrap_err();
        assert!(e.contains("metadata"), "{e}");
        let e = resolve("ws://localhost:8000", false).await.unwrap_err();
        assert!(e.contains("loopback"), "{e}");
        assert!(resolve("http://example.org", false).await.unwrap_err().contains("ws://"));
        let t = resolve("ws://127.0.0.1:8000/x", true).await.unwrap();
        assert_eq!(t.addr, "127.0.0.1:8000".parse().unwrap());
        assert_eq!(resolve("wss://8.8.8.8/", false).await.unwrap().addr.port(), 443);
    }
}
