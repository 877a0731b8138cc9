//! A user's webhook: a URL of their choosing, so it is checked like a remote policy's
//! (`portal_remote::address`): resolved once, refused on the portal's own networks unless
//! `allow_private_webhook_hosts`, and connected to at the address that passed.

use std::time::Duration;

/// The longest webhook URL kept.
pub const MAX_URL: usize = 500;

/// Checks a URL a user enters: empty (none), or an `http(s)://` endpoint on a public address.
pub async fn check(url: &str, allow_private: bool) -> Result<String, String> {
    let url = url.trim();
    if url.is_empty() {
        return Ok(String::new());
    }
    if url.len() > MAX_URL {
        return Err(format!("the webhook URL is longer than {MAX_URL} characters"));
    }
    portal_remote::address::resolve_http(url, "webhooks", allow_private).await?;
    Ok(url.to_owned())
}

/// POSTs `body` (JSON) to `url`, a few times with backoff until it answers 2xx.
pub async fn post(url: &str, body: &serde_json::Value, allow_private: bool) -> Result<(), String> {
    // Checked again at delivery: the name may point elsewhere since it was saved.
    let target = portal_remote::address::resolve_http(url, "webhooks", allow_private).await?;
    let host = target.url.host_str().unwrap_or_default().to_owned();
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .redirect(reqwest::redirect::Policy::none())
        .resolve(&host, target.addr)
        .build()
        .map_err(|e| format!("an HTTP client: {e}"))?;
    let body = body.to_string();
    let mut last = String::new();
    for attempt in 0..4u32 {
        if attempt > 0 {
            tokio::time::sleep(Duration::from_millis(500 << attempt)).await;
        }
        match client.post(target.url.clone()).header("content-type", "application/json").body(body.clone()).send().await {
            Ok(res) if res.status().is_success() => return Ok(()),
            Ok(res) => last = format!("it answered {}", res.status()),
            Err(e) => last = format!("it could not be reached: {e}"),
        }
    }
    Err(last)
}
