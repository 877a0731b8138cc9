//! A console opened on a server that does not hold the robot's worker connection is relayed,
//! as one WebSocket, to the server that does (its `connected_via` address). The caller's own
//! credentials go along, so the other server checks access and takes the lock exactly as for
//! a console of its own; this server already checked the browser's origin.
//!
//! Backpressure carries through: a slow console stalls this pump, the upstream socket fills,
//! and the holding server's writer waits on it while its watch channels keep only the newest
//! state and frame. Nothing queues here.

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest};

/// Marks a relayed request; it is never relayed again (two servers with stale views of a
/// robot cannot bounce a console between them).
pub const RELAYED_HEADER: &str = "x-portal-relayed";

/// What deciding where a console goes needs to know of this server.
#[derive(Clone, Copy)]
pub struct Here<'a> {
    pub workers: &'a crate::workers::WorkerHub,
    /// How other servers reach this one.
    pub relay_url: &'a str,
    pub stale_after_ms: i64,
}

/// Where a console request for `robot` goes when this server does not hold its worker: the
/// upstream request to the server that does, or `None` to serve it here (the worker is here,
/// the robot is offline, or the request was relayed already).
pub fn target(
    here: Here<'_>,
    robot: &portal_store::Robot,
    headers: &axum::http::HeaderMap,
    raw_query: Option<&str>,
) -> crate::error::AppResult<Option<tungstenite::handshake::client::Request>> {
    use crate::error::AppError;
    use axum::http::header;
    if here.workers.is_connected_here(robot.id) || headers.contains_key(RELAYED_HEADER) {
        return Ok(None);
    }
    let live = robot.is_connected(portal_store::now_millis(), here.stale_after_ms);
    let Some(via) = robot.connected_via.as_deref().filter(|v| live && *v != here.relay_url) else { return Ok(None) };
    let header_of = |name: header::HeaderName, as_: &'static str| headers.get(name).and_then(|v| v.to_str().ok()).map(|v| (as_, v));
    let auth = header_of(header::AUTHORIZATION, "authorization")
        .or_else(|| header_of(header::COOKIE, "cookie"))
        .ok_or_else(|| AppError::Unauthorized("sign in (or send an API token) to use this".into()))?;
    let query = raw_query.map(|q| format!("?{q}")).unwrap_or_default();
    let request = upstream_request(via, robot.id, &query, auth).map_err(|e| AppError::Internal(anyhow::anyhow!(e)))?;
    tracing::info!(robot_id = robot.id, %via, "relaying a console to the robot's server");
    Ok(Some(request))
}

/// The WebSocket URL of `path` on the server `via` (another server's relay URL), and `via` parsed.
pub fn socket_url(via: &str, path: &str) -> Result<(String, url::Url), String> {
    let base = url::Url::parse(via).map_err(|e| format!("the server address {via:?} is not a URL: {e}"))?;
    let scheme = if base.scheme() == "https" { "wss" } else { "ws" };
    let host = base.host_str().ok_or("the server address has no host")?;
    let port = base.port_or_known_default().unwrap_or(80);
    Ok((format!("{scheme}://{host}:{port}{path}"), base))
}

/// The upstream request for a console of robot `robot_id` with `query`, carrying `auth`
/// (an `Authorization` or `Cookie` header value and which one it is).
fn upstream_request(
    via: &str,
    robot_id: i64,
    query: &str,
    auth: (&'static str, &str),
) -> Result<tungstenite::handshake::client::Request, String> {
    let (url, base) = socket_url(via, &format!("/api/v1/robots/{robot_id}/teleop{query}"))?;
    let (host, port) = (base.host_str().unwrap_or_default().to_owned(), base.port_or_known_default().unwrap_or(80));
    let mut req = url.into_client_request().map_err(|e| e.to_string())?;
    let h = req.headers_mut();
    h.insert("sec-websocket-protocol", portal_protocol::teleop::SUBPROTOCOL.parse().expect("a token"));
    h.insert(RELAYED_HEADER, "1".parse().expect("a token"));
    // The holding server sees its own origin: this server vouches for the browser's.
    h.insert("origin", format!("{}://{host}:{port}", base.scheme()).parse().map_err(|_| "a bad origin")?);
    h.insert(auth.0, auth.1.parse().map_err(|_| "credentials that are no header value")?);
    Ok(req)
}

/// Pumps messages both ways until either side ends.
pub async fn pump(client: WebSocket, request: tungstenite::handshake::client::Request) {
    let upstream = match tokio_tungstenite::connect_async_with_config(
        request,
        Some(
            tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default()
                .read_buffer_size(portal_protocol::worker::READ_BUFFER_BYTES),
        ),
        true,
    )
    .await
    {
        Ok((ws, _)) => ws,
        Err(e) => {
            super::console::refuse(client, &format!("the server this robot is connected to could not be reached: {e}")).await;
            return;
        }
    };
    let (mut to_client, mut from_client) = client.split();
    let (mut to_upstream, mut from_upstream) = upstream.split();
    let up = async {
        while let Some(Ok(m)) = from_client.next().await {
            let m = match m {
                Message::Text(t) => tungstenite::Message::text(t.as_str()),
                Message::Binary(b) => tungstenite::Message::binary(b),
                Message::Close(_) => break,
                Message::Ping(_) | Message::Pong(_) => continue,
            };
            if to_upstream.send(m).await.is_err() {
                break;
            }
        }
        let _ = to_upstream.close().await;
    };
    let down = async {
        while let Some(Ok(m)) = from_upstream.next().await {
            let m = match m {
                tungstenite::Message::Text(t) => Message::Text(t.as_str().into()),
                tungstenite::Message::Binary(b) => Message::Binary(b),
                tungstenite::Message::Close(f) => {
                    let frame = f.map(|f| CloseFrame { code: f.code.into(), reason: f.reason.as_str().into() });
                    let _ = to_client.send(Message::Close(frame)).await;
                    break;
                }
                _ => continue,
            };
            if to_client.send(m).await.is_err() {
                break;
            }
        }
        let _ = to_client.close().await;
    };
    tokio::select! {
        _ = up => {}
        _ = down => {}
    }
}
