//! Policies served by their owner's agent (`agent = true`, `docs/remote-policies.md`): the
//! owner runs `portal-client serve-policy`, which dials *out* to the portal, so neither the
//! researcher nor the cell accepts an inbound connection.
//!
//! The agent holds one control socket per submission (`/api/v1/submissions/{id}/agent`). For
//! each session the portal needs (a trial, or the submission's check) it asks the agent to open
//! a session socket (`…/agent/sessions/{session}`), on which the agent speaks exactly what an
//! openpi policy server speaks. The portal then pipes the cell's socket
//! (`/api/v1/worker/trials/{id}/policy`) to it frame for frame, so the cell's client is the
//! same as for a policy at a URL. The submission's check runs the same way, with the portal's
//! own client on an in-process pipe.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket};
use futures::{SinkExt, StreamExt};
use portal_policy::RemoteManifest;
use portal_protocol::PauseReason;
use portal_store::{Store, Submission};
use tokio::sync::{mpsc, oneshot};
use tokio_tungstenite::tungstenite;

/// The control socket's subprotocol.
pub const SUBPROTOCOL: &str = "portal.agent.v1";
/// How long an agent has to open a session it was asked for.
pub const OPEN_TIMEOUT: Duration = Duration::from_secs(10);

/// What the portal tells an agent on its control socket (JSON text frames).
#[derive(Debug, Clone, serde::Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ToAgent {
    /// Open the session socket `…/agent/sessions/{session}` and serve one episode on it.
    Open { session: String },
    /// The submission's check passed: its trials start.
    Checked { round_trip_ms: f64 },
    /// The check failed: the submission stays paused until an agent passes it.
    CheckFailed { reason: String },
}

struct Link {
    id: u64,
    control: mpsc::UnboundedSender<ToAgent>,
    waiting: HashMap<String, oneshot::Sender<WebSocket>>,
}

/// The agents connected to this server, by submission.
#[derive(Default)]
pub struct AgentHub {
    links: Mutex<HashMap<i64, Link>>,
    next: std::sync::atomic::AtomicU64,
}

impl AgentHub {
    /// Registers a control socket for `submission`; a newer one replaces an older (whose
    /// receiver then ends). Returns its id and what to send it.
    pub fn register(&self, submission: i64) -> (u64, mpsc::UnboundedReceiver<ToAgent>) {
        let id = self.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let (control, rx) = mpsc::unbounded_channel();
        self.links.lock().unwrap_or_else(|p| p.into_inner()).insert(submission, Link { id, control, waiting: HashMap::new() });
        (id, rx)
    }

    /// Forgets the control socket `id` of `submission`, unless a newer one replaced it.
    pub fn unregister(&self, submission: i64, id: u64) {
        let mut links = self.links.lock().unwrap_or_else(|p| p.into_inner());
        if links.get(&submission).is_some_and(|l| l.id == id) {
            links.remove(&submission);
        }
    }

    pub fn is_connected(&self, submission: i64) -> bool {
        self.links.lock().unwrap_or_else(|p| p.into_inner()).contains_key(&submission)
    }

    pub fn tell(&self, submission: i64, message: ToAgent) {
        if let Some(l) = self.links.lock().unwrap_or_else(|p| p.into_inner()).get(&submission) {
            let _ = l.control.send(message);
        }
    }

    /// Asks the agent of `submission` for a session and waits for its socket.
    pub async fn open_session(&self, submission: i64) -> Result<WebSocket, String> {
        let session = uuid::Uuid::new_v4().to_string();
        let (tx, rx) = oneshot::channel();
        {
            let mut links = self.links.lock().unwrap_or_else(|p| p.into_inner());
            let link = links.get_mut(&submission).ok_or("the policy's agent (portal-client serve-policy) is not connected")?;
            link.control.send(ToAgent::Open { session: session.clone() }).map_err(|_| "the policy's agent just disconnected")?;
            link.waiting.insert(session.clone(), tx);
        }
        let opened = tokio::time::timeout(OPEN_TIMEOUT, rx).await;
        if let Some(l) = self.links.lock().unwrap_or_else(|p| p.into_inner()).get_mut(&submission) {
            l.waiting.remove(&session);
        }
        match opened {
            Ok(Ok(socket)) => Ok(socket),
            Ok(Err(_)) => Err("the policy's agent disconnected before opening the session".into()),
            Err(_) => Err(format!("the policy's agent did not open a session within {} s", OPEN_TIMEOUT.as_secs())),
        }
    }

    /// Whether the agent of `submission` asked for `session` (the session socket may connect).
    pub fn expects(&self, submission: i64, session: &str) -> bool {
        self.links.lock().unwrap_or_else(|p| p.into_inner()).get(&submission).is_some_and(|l| l.waiting.contains_key(session))
    }

    /// Hands the agent's session socket to whoever asked for it.
    pub fn deliver(&self, submission: i64, session: &str, socket: WebSocket) {
        let waiting = self.links.lock().unwrap_or_else(|p| p.into_inner()).get_mut(&submission).and_then(|l| l.waiting.remove(session));
        if let Some(tx) = waiting {
            let _ = tx.send(socket);
        }
    }
}

/// An agent's submission: its contract, if it is one.
pub fn agent_manifest(sub: &Submission) -> Option<RemoteManifest> {
    super::remote::manifest_of(sub).filter(|m| m.remote.agent)
}

/// What serving agents uses: the hub, the store, the terms of remote policies, the scheduler's
/// wake-up and how other servers reach this one.
#[derive(Clone)]
pub struct Agents {
    pub hub: Arc<AgentHub>,
    pub store: Arc<dyn Store>,
    pub terms: super::remote::RemoteTerms,
    pub signals: Arc<crate::signals::Signals>,
    pub relay_url: String,
}

/// Serves an agent's control socket until it closes; the first one to connect to a submission
/// waiting for its agent runs the submission's check through it.
pub async fn serve_control(agents: Agents, sub: Submission, manifest: RemoteManifest, socket: WebSocket) {
    let Agents { hub, store, terms, signals, relay_url } = agents;
    let (id, mut outbox) = hub.register(sub.id);
    tracing::info!(submission = sub.id, "a policy's agent connected");
    // Cells on other servers are relayed here.
    if let Err(e) = store.agent_connected(sub.id, &relay_url).await {
        tracing::warn!(submission = sub.id, error = %e, "recording where a policy's agent is failed: cells on other servers will not find it");
    }
    // Paused because no agent answered: its agent coming back is what resuming waited for.
    if sub.paused() == Some(PauseReason::PolicyUnreachable)
        && store.clear_pause(sub.id, PauseReason::PolicyUnreachable).await.unwrap_or(false)
    {
        signals.wake_scheduler();
    }
    if sub.paused() == Some(PauseReason::AwaitingAgent) {
        let (hub, store) = (hub.clone(), store.clone());
        tokio::spawn(async move {
            let verdict = check_through_agent(&hub, sub.id, &manifest, &terms).await;
            match verdict {
                Ok(checked) => {
                    let _ = store.set_inference_ms(sub.id, checked.latency_ms_median).await;
                    if store.clear_pause(sub.id, PauseReason::AwaitingAgent).await.unwrap_or(false) {
                        signals.wake_scheduler();
                    }
                    hub.tell(sub.id, ToAgent::Checked { round_trip_ms: checked.latency_ms_median });
                }
                Err(reason) => {
                    let _ = store.note_pause(sub.id, PauseReason::AwaitingAgent, &format!("the agent's check failed: {reason}")).await;
                    hub.tell(sub.id, ToAgent::CheckFailed { reason });
                }
            }
        });
    }
    let (mut tx, mut rx) = socket.split();
    loop {
        tokio::select! {
            next = outbox.recv() => match next {
                Some(message) => {
                    let text = serde_json::to_string(&message).expect("messages serialise");
                    if tx.send(Message::Text(text.into())).await.is_err() {
                        break;
                    }
                }
                // Replaced by a newer connection of the same agent.
                None => break,
            },
            incoming = rx.next() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
    hub.unregister(sub.id, id);
    if !hub.is_connected(sub.id) {
        let _ = store.agent_disconnected(sub.id, &relay_url).await;
    }
    tracing::info!(submission = sub.id, "a policy's agent disconnected");
}

/// The relay route for `trial_id` on the server `via` (a relay URL) that holds the policy's
/// agent, opened with the cell's credentials before the cell's own socket is accepted: a server
/// that cannot be reached is an error the cell hears as a 503 (an unreachable start).
pub async fn connect_to_agent_server(
    via: &str,
    trial_id: i64,
    auth: axum::http::HeaderValue,
) -> Result<tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>, String> {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let (url, _) = crate::teleop::relay::socket_url(via, &format!("/api/v1/worker/trials/{trial_id}/policy"))?;
    let mut req = url.into_client_request().map_err(|e| e.to_string())?;
    req.headers_mut().insert(crate::teleop::relay::RELAYED_HEADER, "1".parse().expect("a token"));
    req.headers_mut().insert(axum::http::header::AUTHORIZATION, auth);
    let config = portal_remote::client::socket_config(&portal_remote::Limits::default());
    let (other, _) = tokio_tungstenite::connect_async_with_config(req, Some(config), true)
        .await
        .map_err(|e| format!("the server holding the policy's agent could not be reached: {e}"))?;
    tracing::info!(trial = trial_id, %via, "relaying a cell's policy session to the agent's server");
    Ok(other)
}

/// The submission's check (the stub environment), on a session the agent opens, with the
/// portal's own client at the other end of an in-process pipe.
async fn check_through_agent(
    hub: &AgentHub,
    submission: i64,
    manifest: &RemoteManifest,
    terms: &super::remote::RemoteTerms,
) -> Result<portal_remote::remote::Checked, String> {
    let agent = hub.open_session(submission).await?;
    let limits = portal_remote::Limits::default();
    let (ours, theirs) = tokio::io::duplex(1 << 20);
    let client = tokio_tungstenite::WebSocketStream::from_raw_socket(
        ours,
        tungstenite::protocol::Role::Client,
        Some(portal_remote::client::socket_config(&limits)),
    )
    .await;
    let server = tokio_tungstenite::WebSocketStream::from_raw_socket(theirs, tungstenite::protocol::Role::Server, None).await;
    let pump = tokio::spawn(pipe(server, agent));
    let session = portal_remote::Session::over(client, None, limits).await.map_err(|e| e.to_string())?;
    let query_timeout = Duration::from_millis(terms.query_timeout_ms(manifest));
    let checked = portal_remote::remote::check_session(manifest, session, query_timeout, terms.latency_bound_ms(manifest)).await;
    pump.abort();
    checked
}

/// Pipes a tungstenite stream (the check's pipe to the agent's session; or, relaying a cell to
/// another server, that server's side) and an axum socket (the agent's session; or the cell)
/// to each other, frame for frame, until either ends.
pub async fn pipe<S>(cell: tokio_tungstenite::WebSocketStream<S>, agent: WebSocket)
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let (mut to_cell, mut from_cell) = cell.split();
    let (mut to_agent, mut from_agent) = agent.split();
    let up = async {
        while let Some(Ok(m)) = from_cell.next().await {
            let m = match m {
                tungstenite::Message::Binary(b) => Message::Binary(b),
                tungstenite::Message::Text(t) => Message::Text(t.as_str().into()),
                tungstenite::Message::Close(_) => break,
                _ => continue,
            };
            if to_agent.send(m).await.is_err() {
                break;
            }
        }
        let _ = to_agent.close().await;
    };
    let down = async {
        while let Some(Ok(m)) = from_agent.next().await {
            let m = match m {
                Message::Binary(b) => tungstenite::Message::Binary(b),
                Message::Text(t) => tungstenite::Message::text(t.as_str()),
                Message::Close(frame) => {
                    let frame = frame.map(|f| tungstenite::protocol::CloseFrame { code: f.code.into(), reason: f.reason.as_str().into() });
                    let _ = to_cell.send(tungstenite::Message::Close(frame)).await;
                    break;
                }
                _ => continue,
            };
            if to_cell.send(m).await.is_err() {
                break;
            }
        }
        let _ = to_cell.close().await;
    };
    tokio::select! {
        () = up => {},
        () = down => {},
    }
}

/// Pipes a cell's axum socket (the relay route) and the agent's session socket.
pub async fn pipe_sockets(cell: WebSocket, agent: WebSocket) {
    let (mut to_cell, mut from_cell) = cell.split();
    let (mut to_agent, mut from_agent) = agent.split();
    let up = async {
        while let Some(Ok(m)) = from_cell.next().await {
            match m {
                Message::Ping(_) | Message::Pong(_) => continue,
                Message::Close(_) => break,
                m => {
                    if to_agent.send(m).await.is_err() {
                        break;
                    }
                }
            }
        }
        let _ = to_agent.close().await;
    };
    let down = async {
        while let Some(Ok(m)) = from_agent.next().await {
            match m {
                Message::Ping(_) | Message::Pong(_) => continue,
                m @ Message::Close(_) => {
                    let _ = to_cell.send(m).await;
                    break;
                }
                m => {
                    if to_cell.send(m).await.is_err() {
                        break;
                    }
                }
            }
        }
        let _ = to_cell.close().await;
    };
    tokio::select! {
        () = up => {},
        () = down => {},
    }
}
