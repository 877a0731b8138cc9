//! The connection to the portal: hello, heartbeats, commands, and reconnecting with backoff.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use portal_protocol::worker::{self, ServerMessage, WorkerMessage, close};
use rand::Rng;
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

use crate::Robot;

#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// The portal's base URL, e.g. `http://127.0.0.1:8080`.
    pub server: String,
    pub token: String,
    /// Longest wait between reconnection attempts.
    pub max_backoff: Duration,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("bad server URL: {0}")]
    BadUrl(String),
    /// The server refused this worker for good (revoked token, replaced, wrong protocol).
    #[error("the server refused this worker: {0}")]
    Refused(String),
}

enum Ended {
    /// Try again after a pause.
    Retry(String),
    /// Do not try again.
    Fatal(String),
    Shutdown,
}

fn worker_url(server: &str) -> Result<String, RunError> {
    let mut url = url::Url::parse(server).map_err(|e| RunError::BadUrl(e.to_string()))?;
    let scheme = match url.scheme() {
        "http" | "ws" => "ws",
        "https" | "wss" => "wss",
        other => return Err(RunError::BadUrl(format!("unsupported scheme {other}"))),
    };
    url.set_scheme(scheme).map_err(|_| RunError::BadUrl(server.into()))?;
    url.set_path("/api/v1/worker");
    Ok(url.to_string())
}

/// Keeps `robot` connected until `shutdown` turns true or the server refuses the worker.
pub async fn run<R: Robot>(config: WorkerConfig, robot: R, mut shutdown: watch::Receiver<bool>) -> Result<(), RunError> {
    let url = worker_url(&config.server)?;
    let robot = Arc::new(Mutex::new(robot));
    let mut backoff = Duration::from_millis(250);
    let mut checked_once = false;
    loop {
        if *shutdown.borrow() {
            return Ok(());
        }
        let mut welcomed = false;
        let ended = session(&url, &config.token, &robot, &mut shutdown, &mut checked_once, &mut welcomed).await;
        if welcomed {
            // The last connection worked: start over with short waits.
            backoff = Duration::from_millis(250);
        }
        match ended {
            Ended::Shutdown => return Ok(()),
            Ended::Fatal(why) => {
                tracing::error!(%why, "the server refused this worker; stopping");
                return Err(RunError::Refused(why));
            }
            Ended::Retry(why) => {
                let jitter = rand::rng().random_range(0.8..1.2);
                let wait = backoff.mul_f64(jitter);
                tracing::warn!(%why, retry_in_ms = wait.as_millis() as u64, "disconnected from the portal");
                tokio::select! {
                    _ = tokio::time::sleep(wait) => {}
                    _ = shutdown.changed() => return Ok(()),
                }
                backoff = (backoff * 2).min(config.max_backoff);
            }
        }
    }
}

async fn self_check<R: Robot>(robot: &Arc<Mutex<R>>, request_id: Option<u64>) -> WorkerMessage {
    let robot = robot.clone();
    let checks = tokio::task::spawn_blocking(move || robot.lock().expect("robot lock").self_check())
        .await
        .unwrap_or_else(|e| {
            vec![worker::CheckOutcome { name: "self-check".into(), passed: false, detail: format!("crashed: {e}") }]
        });
    let passed = checks.iter().all(|c| c.passed);
    WorkerMessage::SelfCheck { request_id, passed, checks }
}

async fn session<R: Robot>(
    url: &str,
    token: &str,
    robot: &Arc<Mutex<R>>,
    shutdown: &mut watch::Receiver<bool>,
    checked_once: &mut bool,
    welcomed: &mut bool,
) -> Ended {
    let mut req = match url.into_client_request() {
        Ok(r) => r,
        Err(e) => return Ended::Fatal(format!("bad URL: {e}")),
    };
    let headers = req.headers_mut();
    let (Ok(auth), Ok(proto)) = (format!("Bearer {token}").parse(), worker::SUBPROTOCOL.parse()) else {
        return Ended::Fatal("the token contains characters not allowed in a header".into());
    };
    headers.insert("authorization", auth);
    headers.insert("sec-websocket-protocol", proto);
    let mut ws = match tokio_tungstenite::connect_async(req).await {
        Ok((ws, _)) => ws,
        Err(tungstenite::Error::Http(res)) if res.status() == 401 => {
            return Ended::Fatal("the robot token was refused (unknown or revoked)".into());
        }
        Err(e) => return Ended::Retry(format!("connecting: {e}")),
    };
    let d = robot.lock().expect("robot lock").describe();
    let hello = WorkerMessage::Hello {
        protocol: worker::VERSION,
        robot_type: d.robot_type,
        tasks: d.tasks.iter().map(|t| t.to_string()).collect(),
        cameras: d.cameras,
        sim: d.sim,
        agent: format!("portal-worker {}", env!("CARGO_PKG_VERSION")),
    };
    if ws.send(Message::text(hello.encode())).await.is_err() {
        return Ended::Retry("connection lost during hello".into());
    }
    let interval = match ws.next().await {
        Some(Ok(Message::Text(t))) => match ServerMessage::decode(&t) {
            Ok(ServerMessage::Welcome { heartbeat_interval_ms, robot_id, name }) => {
                tracing::info!(robot_id, %name, "connected to the portal");
                *welcomed = true;
                Duration::from_millis(heartbeat_interval_ms.max(50))
            }
            other => return Ended::Retry(format!("expected welcome, got {other:?}")),
        },
        Some(Ok(Message::Close(frame))) => return closed(frame),
        other => return Ended::Retry(format!("expected welcome, got {other:?}")),
    };
    // A fresh cell checks itself once before taking work.
    if !*checked_once {
        *checked_once = true;
        let report = self_check(robot, None).await;
        if ws.send(Message::text(report.encode())).await.is_err() {
            return Ended::Retry("connection lost".into());
        }
    }
    let mut seq = 0u64;
    let mut tick = tokio::time::interval(interval);
    loop {
        tokio::select! {
            _ = tick.tick() => {
                seq += 1;
                let hb = WorkerMessage::Heartbeat { seq, busy: false };
                if ws.send(Message::text(hb.encode())).await.is_err() {
                    return Ended::Retry("connection lost".into());
                }
            }
            msg = ws.next() => match msg {
                Some(Ok(Message::Text(t))) => match ServerMessage::decode(&t) {
                    Ok(ServerMessage::RunSelfCheck { request_id }) => {
                        let report = self_check(robot, Some(request_id)).await;
                        if ws.send(Message::text(report.encode())).await.is_err() {
                            return Ended::Retry("connection lost".into());
                        }
                    }
                    Ok(other) => tracing::warn!(?other, "unexpected message from the portal"),
                    Err(e) => tracing::warn!(error = %e, "undecodable message from the portal"),
                },
                Some(Ok(Message::Close(frame))) => return closed(frame),
                Some(Ok(_)) => {}
                Some(Err(e)) => return Ended::Retry(format!("connection error: {e}")),
                None => return Ended::Retry("connection closed".into()),
            },
            _ = shutdown.changed() => {
                let _ = ws.close(None).await;
                return Ended::Shutdown;
            }
        }
    }
}

fn closed(frame: Option<tungstenite::protocol::CloseFrame>) -> Ended {
    let Some(frame) = frame else { return Ended::Retry("closed without a reason".into()) };
    let code = u16::from(frame.code);
    let why = format!("{code}: {}", frame.reason);
    match code {
        close::UNSUPPORTED_VERSION | close::REPLACED | close::REVOKED | close::BAD_MESSAGE => Ended::Fatal(why),
        // Heartbeat timeouts, server shutdowns and anything else: come back later.
        _ => Ended::Retry(why),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn worker_urls() {
        assert_eq!(super::worker_url("http://127.0.0.1:8080").unwrap(), "ws://127.0.0.1:8080/api/v1/worker");
        assert_eq!(super::worker_url("https://portal.example.org/x").unwrap(), "wss://portal.example.org/api/v1/worker");
        assert!(super::worker_url("ftp://x").is_err());
    }
}
