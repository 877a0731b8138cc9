//! One console connection (`portal.teleop.v1`): the operator holding the control lock, or a
//! read-only watcher. A writer task sends the robot's newest state and frame and the session's
//! events; this task reads the console, relays what the operator may send, renews the lock
//! and ends the session (its take kept as interrupted) however the connection ends.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket};
use futures::stream::SplitSink;
use futures::{SinkExt, StreamExt};
use portal_protocol::teleop::{ClientMessage, LOCK_TTL_MS, Limits, MAX_COMMAND_HZ, NoticeLevel, ServerMessage, WorkerRequest};
use portal_protocol::worker::{self, close};
use portal_store::{Robot, StoreError, User, now_millis};
use tokio::sync::mpsc;

use super::hub::Feed;
use super::{TakeStats, check_labels, check_verdict, opening_conditions};
use crate::app::AppState;
use crate::workers::Command;

/// How often an open session renews its lock (well inside [`LOCK_TTL_MS`]).
const RENEW_EVERY: Duration = Duration::from_secs(2);
/// Console-only replies waiting for the writer; beyond this they are dropped.
const DIRECT_QUEUE: usize = 32;
/// Malformed messages tolerated before the connection is closed.
const MAX_BAD_MESSAGES: u32 = 200;
/// A driving console sends commands many times a second; this long without a word, it is gone
/// (a link that died without closing) and its lock is released.
const SILENT_AFTER: Duration = Duration::from_secs(5);

pub struct Opening {
    /// Asks for control (the lock); otherwise the console only watches.
    pub control: bool,
    /// An admin taking the robot from the operator holding it.
    pub take_over: bool,
}

fn notice(level: NoticeLevel, text: impl Into<String>) -> Message {
    Message::Text(ServerMessage::Notice { level, text: text.into() }.encode().into())
}

/// The operator's name as recordings and other consoles show it.
pub fn operator_name(u: &User) -> String {
    let name: String = u.display_name.chars().filter(|c| !c.is_control()).take(60).collect();
    if name.trim().is_empty() { format!("operator #{}", u.id) } else { name.trim().to_owned() }
}

pub async fn serve(app: AppState, robot: Robot, user: User, opening: Opening, socket: WebSocket) {
    let feed = app.teleop.feed(robot.id);
    let (mut sink, mut stream) = socket.split();
    let mut first_notices = Vec::new();
    let mut session = None;
    if opening.control {
        let id = uuid::Uuid::new_v4().to_string();
        match app.store.open_teleop_session(&id, robot.id, user.id, opening.take_over, now_millis(), LOCK_TTL_MS).await {
            Ok(s) => session = Some(s),
            Err(StoreError::TeleopInUse { by, since_ms }) => first_notices
                .push(notice(NoticeLevel::Warning, format!("in use by {by} since {}; you are watching", portal_web::fmt_time(since_ms)))),
            Err(e) => first_notices.push(notice(NoticeLevel::Error, format!("{}; you are watching", crate::error::AppError::from(e)))),
        }
    }
    let mut kicked = None;
    if let Some(s) = &session {
        let opened = opening_conditions(&robot, rand::random::<u32>() as u64).map(|conditions| open_request(&s.id, &user, conditions));
        let sent = opened.is_ok_and(|m| app.workers.send(robot.id, Command::Send(m)));
        if sent {
            kicked = Some(feed.drive(&s.id, &format!("taken over by {}", user.email)));
        } else {
            let _ = app.store.close_teleop_session(&s.id, "the robot's worker is not connected to this server", now_millis()).await;
            first_notices.push(notice(
                NoticeLevel::Error,
                "the robot's worker is not connected to this server (it may be offline, or connected to another server of this portal); you are watching",
            ));
            session = None;
        }
    }
    let welcome = ServerMessage::Welcome {
        control: session.is_some(),
        robot_id: robot.id,
        robot: robot.name.clone(),
        session_id: session.as_ref().map(|s| s.id.clone()),
        operator: match (&session, app.store.active_teleop_session(robot.id, now_millis()).await) {
            (Some(_), _) => user.email.clone(),
            (None, Ok(Some(s))) => format!("{} since {}", s.operator_email, portal_web::fmt_time(s.started_at)),
            (None, _) => String::new(),
        },
        cameras: robot.camera_list(),
        control_hz: portal_sim::CONTROL_HZ,
        limits: Limits::PANDA,
        tasks: robot.task_list().iter().map(|t| t.to_string()).collect(),
    };
    if sink.send(Message::Text(welcome.encode().into())).await.is_err() {
        if let Some(s) = &session {
            end(&app, &robot, &feed, &s.id, "the console went away", &TakeStats::default()).await;
        }
        return;
    }
    for n in first_notices {
        let _ = sink.send(n).await;
    }
    let stats = Arc::new(Mutex::new(TakeStats::default()));
    let (direct, direct_rx) = mpsc::channel(DIRECT_QUEUE);
    let mut writer = tokio::spawn(write_loop(sink, feed.clone(), direct_rx, session.is_some().then(|| stats.clone())));
    let say = |level, text: String| {
        let _ = direct.try_send(notice(level, text));
    };

    // The sustained command rate with a small burst.
    let limit = governor::RateLimiter::direct(
        governor::Quota::per_second(std::num::NonZeroU32::new(MAX_COMMAND_HZ).expect("non-zero"))
            .allow_burst(std::num::NonZeroU32::new(10).expect("non-zero")),
    );
    let mut bad = 0u32;
    let mut last_refusal = Instant::now() - Duration::from_secs(10);
    let mut renew = tokio::time::interval(RENEW_EVERY);
    renew.tick().await;
    let mut heard = Instant::now();
    let reason = loop {
        tokio::select! {
            incoming = stream.next() => {
                heard = Instant::now();
                let text = match incoming {
                    None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break "the console disconnected".to_owned(),
                    Some(Ok(Message::Text(t))) => t,
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
                    Some(Ok(Message::Binary(_))) => {
                        bad += 1;
                        if last_refusal.elapsed() > Duration::from_secs(1) {
                            last_refusal = Instant::now();
                            say(NoticeLevel::Error, "the console sends JSON text messages only".into());
                        }
                        if bad > MAX_BAD_MESSAGES { break "too many malformed messages".into() }
                        continue;
                    }
                };
                let Some(s) = &session else {
                    if last_refusal.elapsed() > Duration::from_secs(1) {
                        last_refusal = Instant::now();
                        say(NoticeLevel::Warning, "this console is watching; it cannot drive".into());
                    }
                    continue;
                };
                let msg = match ClientMessage::decode(&text) {
                    Ok(m) => m,
                    Err(e) => {
                        bad += 1;
                        stats.lock().expect("stats").commands_dropped += 1;
                        if last_refusal.elapsed() > Duration::from_secs(1) {
                            last_refusal = Instant::now();
                            say(NoticeLevel::Error, format!("refused: {e}"));
                        }
                        if bad > MAX_BAD_MESSAGES { break "too many malformed messages".into() }
                        continue;
                    }
                };
                let request = match msg {
                    ClientMessage::Command(c) => {
                        if !c.is_finite() {
                            stats.lock().expect("stats").commands_dropped += 1;
                            if last_refusal.elapsed() > Duration::from_secs(1) {
                                last_refusal = Instant::now();
                                say(NoticeLevel::Error, "refused: a command with a number out of range".into());
                            }
                            continue;
                        }
                        if limit.check().is_err() {
                            stats.lock().expect("stats").commands_dropped += 1;
                            continue;
                        }
                        if let Some(rtt) = c.rtt_ms {
                            stats.lock().expect("stats").round_trip(rtt);
                        }
                        let m = worker::ServerMessage::Teleop { session_id: s.id.clone(), request: WorkerRequest::Command(c) };
                        app.workers.send_teleop_command(robot.id, m);
                        continue;
                    }
                    ClientMessage::StartEpisode { labels } => match check_labels(&robot, &labels) {
                        Ok(()) => {
                            *stats.lock().expect("stats") = TakeStats::default();
                            WorkerRequest::StartEpisode { labels, seed: rand::random::<u32>() as u64 }
                        }
                        Err(e) => {
                            say(NoticeLevel::Error, e.to_string());
                            continue;
                        }
                    },
                    ClientMessage::StopEpisode { verdict } => match check_verdict(verdict) {
                        Ok(verdict) => WorkerRequest::StopEpisode { verdict, link: stats.lock().expect("stats").link() },
                        Err(e) => {
                            say(NoticeLevel::Error, e.to_string());
                            continue;
                        }
                    },
                    ClientMessage::DiscardEpisode {} => WorkerRequest::DiscardEpisode {},
                    ClientMessage::Stop {} => WorkerRequest::Stop {},
                };
                if !app.workers.send(robot.id, Command::Send(worker::ServerMessage::Teleop { session_id: s.id.clone(), request })) {
                    say(NoticeLevel::Error, "the robot's worker is not connected; the request was not delivered".into());
                }
            }
            _ = renew.tick(), if session.is_some() => {
                let s = session.as_ref().expect("guarded");
                if heard.elapsed() > SILENT_AFTER {
                    break "the console went silent".into();
                }
                match app.store.renew_teleop_session(&s.id, now_millis(), LOCK_TTL_MS).await {
                    Ok(true) => {}
                    Ok(false) => break "the control lock was ended elsewhere".into(),
                    Err(e) => tracing::warn!(robot_id = robot.id, error = %e, "renewing a teleop lock failed"),
                }
            }
            Ok(()) = async { match kicked.as_mut() { Some(k) => k.changed().await, None => std::future::pending().await } } => {
                let why = kicked.as_ref().and_then(|k| k.borrow().clone()).unwrap_or_default();
                break why;
            }
            _ = &mut writer => break "the console disconnected".into(),
        }
    };
    if let Some(s) = &session {
        let _ = direct.try_send(notice(NoticeLevel::Warning, format!("control ended: {reason}")));
        let taken = stats.lock().expect("stats").clone();
        end(&app, &robot, &feed, &s.id, &reason, &taken).await;
    }
    // Let the writer deliver the last words, then close.
    let _ = direct.try_send(Message::Close(Some(CloseFrame { code: 1000, reason: Utf8Bytes::from_static("session ended") })));
    drop(direct);
    let _ = tokio::time::timeout(Duration::from_secs(2), writer).await;
}

fn open_request(session_id: &str, user: &User, conditions: portal_protocol::worker::EpisodeConditions) -> worker::ServerMessage {
    worker::ServerMessage::Teleop {
        session_id: session_id.to_owned(),
        request: WorkerRequest::Open { operator: operator_name(user), conditions },
    }
}

/// Ends a session: the worker stops the arm (a running take is kept as interrupted), the lock
/// is released, and this server stops relaying for it.
async fn end(app: &AppState, robot: &Robot, feed: &Feed, session_id: &str, reason: &str, stats: &TakeStats) {
    let close = worker::ServerMessage::Teleop {
        session_id: session_id.to_owned(),
        request: WorkerRequest::Close { reason: reason.to_owned(), link: stats.link() },
    };
    app.workers.send(robot.id, Command::Send(close));
    if let Err(e) = app.store.close_teleop_session(session_id, reason, now_millis()).await {
        tracing::error!(robot_id = robot.id, error = %e, "closing a teleop session failed");
    }
    feed.release(session_id);
    tracing::info!(robot_id = robot.id, session = session_id, reason, "teleop session ended");
}

/// Sends the console what it should see, newest first: its own replies, the session's events,
/// the latest state and the latest frame. A slow console makes this task wait on its socket;
/// meanwhile the watch channels keep only the newest value, so nothing piles up.
async fn write_loop(
    mut sink: SplitSink<WebSocket, Message>,
    feed: Arc<Feed>,
    mut direct: mpsc::Receiver<Message>,
    stats: Option<Arc<Mutex<TakeStats>>>,
) {
    let mut state = feed.state.subscribe();
    let mut frame = feed.frame.subscribe();
    let mut events = feed.events.subscribe();
    state.mark_changed();
    frame.mark_changed();
    let mut last_seq: Option<u32> = None;
    loop {
        let msg = tokio::select! {
            biased;
            m = direct.recv() => match m {
                Some(m) => m,
                None => return,
            },
            e = events.recv() => match e {
                Ok(text) => Message::Text(Utf8Bytes::from(text.to_string())),
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
            },
            Ok(()) = state.changed() => match state.borrow_and_update().clone() {
                Some(text) => Message::Text(Utf8Bytes::from(text.to_string())),
                None => continue,
            },
            Ok(()) = frame.changed() => match frame.borrow_and_update().clone() {
                Some(bytes) => {
                    if let (Some(stats), Some(seq)) = (&stats, bytes.get(8..12).map(|b| u32::from_be_bytes(b.try_into().expect("4 bytes")))) {
                        let mut s = stats.lock().expect("stats");
                        if let Some(last) = last_seq && seq > last {
                            s.frames_dropped += u64::from(seq - last - 1);
                        }
                        s.frames_delivered += 1;
                        last_seq = Some(seq);
                    }
                    Message::Binary(bytes)
                }
                None => continue,
            },
        };
        let closing = matches!(msg, Message::Close(_));
        if sink.send(msg).await.is_err() || closing {
            return;
        }
    }
}

/// A console refused before any session exists (e.g. the relay target is unreachable).
pub async fn refuse(mut socket: WebSocket, why: &str) {
    let _ = socket.send(notice(NoticeLevel::Error, why)).await;
    crate::workers::close_with(&mut socket, close::BAD_MESSAGE, why).await;
}
