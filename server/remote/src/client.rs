//! The client of an openpi-compatible policy server, for one trial (openpi has no reset: a
//! fresh episode is a fresh connection).
//!
//! The server speaks first (its metadata), then strictly one observation in, one reply out,
//! with no request id. So a reply that comes after the client gave up would answer the old
//! observation: after any timeout, error or unexpected frame the session closes its socket
//! and refuses every later query, and a late reply can never drive the arm. A background task
//! reads the socket the whole time, so pings are answered while the cell resets or waits.
//! Every byte from the network is hostile: frames and replies are capped, and so are the
//! bytes of a whole session.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use sha2::{Digest, Sha256};
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use crate::msgpack::{self, Value};

/// How much of a policy's error text is kept (its owner sees it, escaped).
pub const ERROR_TEXT_BYTES: usize = 4096;

/// What one session may take.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// TCP, TLS and the WebSocket handshake, each.
    pub connect_timeout: Duration,
    /// From the handshake to the metadata frame.
    pub metadata_timeout: Duration,
    /// One reply (or the metadata).
    pub max_reply_bytes: usize,
    /// Everything sent and received in one session.
    pub max_session_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            connect_timeout: Duration::from_secs(10),
            metadata_timeout: Duration::from_secs(10),
            max_reply_bytes: 4 << 20,
            max_session_bytes: 2 << 30,
        }
    }
}

/// Why a session could not be had or went wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// No session could be started: the server was not there or refused the handshake.
    #[error("{0}")]
    Unreachable(String),
    /// The server broke the protocol: bad bytes, a frame nobody asked for, a budget exceeded.
    #[error("{0}")]
    Protocol(String),
    /// The policy raised: openpi sends its traceback as a text frame (first 4 KiB kept).
    #[error("the policy server reported an error: {0}")]
    Policy(String),
    #[error("{0}")]
    Timeout(String),
    /// The connection closed or broke mid-session.
    #[error("{0}")]
    Closed(String),
}

/// What a session's socket may run over: TCP (and TLS) to a policy server, or an in-process
/// pipe to a policy's agent (`portal` relays it).
pub trait Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static> Io for T {}

enum Incoming {
    Binary(Vec<u8>),
    Text(String),
    Ended(String),
}

/// One open session: the metadata, then lock-step queries.
pub struct Session<S: Io = MaybeTlsStream<TcpStream>> {
    sink: Option<futures::stream::SplitSink<WebSocketStream<S>, Message>>,
    frames: mpsc::Receiver<Incoming>,
    reader: tokio::task::JoinHandle<()>,
    limits: Limits,
    bytes: u64,
    /// Set once the session is unusable: every later query gets it.
    dead: Option<Error>,
    pub metadata: Value,
    /// SHA-256 of the metadata frame's bytes: which server (and build of it) answered.
    pub metadata_sha256: String,
    /// Where it is connected (`None` for a pipe).
    pub peer: Option<SocketAddr>,
}

/// One reply and what it cost.
#[derive(Debug, Clone)]
pub struct Reply {
    pub value: Value,
    pub round_trip: Duration,
    pub sent_bytes: u64,
    pub received_bytes: u64,
}

fn handshake_error(e: tungstenite::Error) -> Error {
    match e {
        tungstenite::Error::Http(response) => {
            let status = response.status();
            let redirect = if status.is_redirection() { " (redirects are not followed)" } else { "" };
            Error::Unreachable(format!("the server answered HTTP {status} instead of opening a WebSocket{redirect}"))
        }
        other => Error::Unreachable(format!("the WebSocket handshake failed: {other}")),
    }
}

/// The settings every session's socket gets: replies capped, a small read buffer.
pub fn socket_config(limits: &Limits) -> WebSocketConfig {
    WebSocketConfig::default()
        .max_message_size(Some(limits.max_reply_bytes))
        .max_frame_size(Some(limits.max_reply_bytes))
        .read_buffer_size(8 * 1024)
}

impl Session {
    /// Connects to `target` (already checked, see [`crate::address`]) and reads the metadata.
    /// `authorization` is the whole header value (`Api-Key …` for a policy server).
    pub async fn connect(target: &crate::address::Target, authorization: Option<&str>, limits: Limits) -> Result<Session, Error> {
        let tcp = tokio::time::timeout(limits.connect_timeout, TcpStream::connect(target.addr))
            .await
            .map_err(|_| Error::Unreachable(format!("connecting to {} timed out after {:?}", target.addr, limits.connect_timeout)))?
            .map_err(|e| Error::Unreachable(format!("connecting to {}: {e}", target.addr)))?;
        let _ = tcp.set_nodelay(true);
        let mut request = target.url.as_str().into_client_request().map_err(|e| Error::Unreachable(e.to_string()))?;
        if let Some(value) = authorization {
            let value = value.parse().map_err(|_| Error::Unreachable("the API key is not a valid header value".into()))?;
            request.headers_mut().insert(tungstenite::http::header::AUTHORIZATION, value);
        }
        let (ws, _) = tokio::time::timeout(
            limits.connect_timeout,
            tokio_tungstenite::client_async_tls_with_config(request, tcp, Some(socket_config(&limits)), None),
        )
        .await
        .map_err(|_| Error::Unreachable(format!("the WebSocket handshake with {} timed out", target.addr)))?
        .map_err(handshake_error)?;
        Session::over(ws, Some(target.addr), limits).await
    }
}

impl<S: Io> Session<S> {
    /// A session on an open WebSocket: reads the metadata.
    pub async fn over(ws: WebSocketStream<S>, peer: Option<SocketAddr>, limits: Limits) -> Result<Session<S>, Error> {
        let (sink, mut stream) = ws.split();
        let (tx, frames) = mpsc::channel(2);
        // Reading is what answers pings (tungstenite queues the pong and flushes it on the
        // next read): this task reads for as long as the session lives.
        let reader = tokio::spawn(async move {
            loop {
                let next = match stream.next().await {
                    Some(Ok(Message::Binary(b))) => Incoming::Binary(b.to_vec()),
                    Some(Ok(Message::Text(t))) => Incoming::Text(t.as_str().to_owned()),
                    Some(Ok(Message::Close(frame))) => Incoming::Ended(match frame {
                        Some(f) if !f.reason.is_empty() => format!("the server closed the connection ({} {})", f.code, f.reason.as_str()),
                        Some(f) => format!("the server closed the connection ({})", f.code),
                        None => "the server closed the connection".into(),
                    }),
                    Some(Ok(_)) => continue,
                    Some(Err(tungstenite::Error::Capacity(e))) => Incoming::Ended(format!("the server sent too much: {e}")),
                    Some(Err(e)) => Incoming::Ended(format!("the connection broke: {e}")),
                    None => Incoming::Ended("the server closed the connection".into()),
                };
                let end = !matches!(next, Incoming::Binary(_));
                if tx.send(next).await.is_err() || end {
                    return;
                }
            }
        });
        let mut session = Session {
            sink: Some(sink),
            frames,
            reader,
            limits,
            bytes: 0,
            dead: None,
            metadata: Value::Nil,
            metadata_sha256: String::new(),
            peer,
        };
        let first = tokio::time::timeout(limits.metadata_timeout, session.frames.recv()).await;
        let bytes = match first {
            Err(_) => {
                return Err(session.fail(Error::Unreachable(format!("no metadata within {:?} of connecting", limits.metadata_timeout))));
            }
            Ok(Some(Incoming::Binary(b))) => b,
            Ok(Some(Incoming::Text(t))) => return Err(session.fail(Error::Policy(excerpt(&t)))),
            Ok(Some(Incoming::Ended(why))) => {
                return Err(session.fail(Error::Unreachable(format!("{why} before sending its metadata"))));
            }
            Ok(None) => return Err(session.fail(Error::Unreachable("the server closed the connection before sending its metadata".into()))),
        };
        session.bytes += bytes.len() as u64;
        let metadata =
            msgpack::decode(&bytes).map_err(|e| session.fail(Error::Protocol(format!("the metadata is not msgpack-numpy: {e}"))))?;
        if !matches!(metadata, Value::Map(_)) {
            return Err(session.fail(Error::Protocol(format!("the metadata is {}, not a map", metadata.kind()))));
        }
        session.metadata = metadata;
        session.metadata_sha256 = hex::encode(Sha256::digest(&bytes));
        Ok(session)
    }

    /// Sends one observation and waits at most `deadline` for its reply.
    pub async fn infer(&mut self, observation: Vec<u8>, deadline: Duration) -> Result<Reply, Error> {
        if let Some(why) = &self.dead {
            return Err(why.clone());
        }
        // Lock-step: anything that arrived between queries was asked for by nobody.
        match self.frames.try_recv() {
            Ok(Incoming::Binary(b)) => {
                return Err(self.fail(Error::Protocol(format!("the server sent a {}-byte message nobody asked for", b.len()))));
            }
            Ok(Incoming::Text(t)) => return Err(self.fail(Error::Policy(excerpt(&t)))),
            Ok(Incoming::Ended(why)) => return Err(self.fail(Error::Closed(why))),
            Err(_) => {}
        }
        let sent_bytes = observation.len() as u64;
        if self.bytes + sent_bytes > self.limits.max_session_bytes {
            return Err(self.fail(Error::Protocol(format!("the session's {} byte budget is spent", self.limits.max_session_bytes))));
        }
        self.bytes += sent_bytes;
        let started = Instant::now();
        let sink = self.sink.as_mut().expect("a live session has its sink");
        match tokio::time::timeout(deadline, sink.send(Message::Binary(observation.into()))).await {
            Err(_) => return Err(self.fail(Error::Timeout(format!("sending the observation took longer than {deadline:?}")))),
            Ok(Err(e)) => return Err(self.fail(Error::Closed(format!("sending the observation failed: {e}")))),
            Ok(Ok(())) => {}
        }
        let left = deadline.saturating_sub(started.elapsed());
        let bytes = match tokio::time::timeout(left, self.frames.recv()).await {
            Err(_) => return Err(self.fail(Error::Timeout(format!("no reply within {} ms", deadline.as_millis())))),
            Ok(Some(Incoming::Binary(b))) => b,
            Ok(Some(Incoming::Text(t))) => return Err(self.fail(Error::Policy(excerpt(&t)))),
            Ok(Some(Incoming::Ended(why))) => return Err(self.fail(Error::Closed(format!("{why} before replying")))),
            Ok(None) => return Err(self.fail(Error::Closed("the connection ended before the reply".into()))),
        };
        let round_trip = started.elapsed();
        self.bytes += bytes.len() as u64;
        if self.bytes > self.limits.max_session_bytes {
            return Err(self.fail(Error::Protocol(format!("the session's {} byte budget is spent", self.limits.max_session_bytes))));
        }
        let value = msgpack::decode(&bytes).map_err(|e| self.fail(Error::Protocol(format!("the reply is not msgpack-numpy: {e}"))))?;
        Ok(Reply { value, round_trip, sent_bytes, received_bytes: bytes.len() as u64 })
    }

    /// Marks the session unusable and closes its socket at once.
    pub fn fail(&mut self, why: Error) -> Error {
        self.reader.abort();
        self.sink = None;
        self.dead = Some(why.clone());
        why
    }

    /// Closes the session politely (the episode is over).
    pub async fn close(mut self) {
        if let Some(mut sink) = self.sink.take() {
            let _ = tokio::time::timeout(Duration::from_secs(1), sink.close()).await;
        }
        self.reader.abort();
    }
}

impl<S: Io> Drop for Session<S> {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// The first [`ERROR_TEXT_BYTES`] of a policy's error, cut at a character boundary.
pub fn excerpt(text: &str) -> String {
    if text.len() <= ERROR_TEXT_BYTES {
        return text.to_owned();
    }
    let mut end = ERROR_TEXT_BYTES;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &text[..end])
}
