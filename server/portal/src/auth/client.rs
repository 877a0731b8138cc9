//! Who the client is, for the sign-in limits: the peer address, or behind a trusted reverse
//! proxy the address it forwarded. `X-Forwarded-For` is read from the right (the nearest
//! proxy appends last), skipping trusted proxies; the first address that is not one is the
//! client. Anything left of it came from the client and is never believed.

use std::net::{IpAddr, SocketAddr};

use axum::http::HeaderMap;
use ipnet::IpNet;

pub fn client_ip(peer: IpAddr, headers: &HeaderMap, trusted: &[IpNet]) -> IpAddr {
    let is_trusted = |ip: &IpAddr| trusted.iter().any(|n| n.contains(ip));
    if !is_trusted(&peer) {
        return peer;
    }
    let hops: Vec<&str> =
        headers.get_all("x-forwarded-for").iter().filter_map(|v| v.to_str().ok()).flat_map(|v| v.split(',')).map(str::trim).collect();
    for hop in hops.iter().rev() {
        let Some(ip) = hop.parse::<IpAddr>().ok().or_else(|| hop.parse::<SocketAddr>().ok().map(|s| s.ip())) else {
            // A trusted proxy never writes this: it is the client's own text. Stop at the proxy.
            return peer;
        };
        if !is_trusted(&ip) {
            return ip;
        }
    }
    peer
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(values: &[&str]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for v in values {
            h.append("x-forwarded-for", v.parse().unwrap());
        }
        h
    }

    #[test]
    fn forwarded_addresses_count_only_behind_a_trusted_proxy() {
        let proxy: IpAddr = "10.0.0.5".parse().unwrap();
        let trusted: Vec<IpNet> = vec!["10.0.0.0/8".parse().unwrap()];
        let ip = |s: &str| s.parse::<IpAddr>().unwrap();
        // Not from a trusted proxy: the header is the client's own claim.
        assert_eq!(client_ip(ip("198.51.100.1"), &headers(&["203.0.113.9"]), &trusted), ip("198.51.100.1"));
        // From one: the rightmost untrusted hop; a forged prefix is ignored.
        assert_eq!(client_ip(proxy, &headers(&["1.2.3.4, 203.0.113.9"]), &trusted), ip("203.0.113.9"));
        assert_eq!(client_ip(proxy, &headers(&["1.2.3.4", "203.0.113.9, 10.0.0.7"]), &trusted), ip("203.0.113.9"));
        assert_eq!(client_ip(proxy, &headers(&["[2001:db8::1]:4711"]), &trusted), ip("2001:db8::1"));
        // No header, only proxies, or garbage: the proxy itself.
        assert_eq!(client_ip(proxy, &HeaderMap::new(), &trusted), proxy);
        assert_eq!(client_ip(proxy, &headers(&["10.1.1.1"]), &trusted), proxy);
        assert_eq!(client_ip(proxy, &headers(&["1.2.3.4, not-an-address"]), &trusted), proxy);
        // Nothing trusted: never believed.
        assert_eq!(client_ip(proxy, &headers(&["203.0.113.9"]), &[]), proxy);
    }
}
