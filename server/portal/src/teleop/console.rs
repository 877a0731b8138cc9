//! One console connection (`portal.teleop.v1`): the operator holding the control lock, or a
//! read-only watcher. A writer task sends the robot's newest state and frame and the session's
//! events; this task reads the console, relays what the operator may send, renews the lock
//! and ends the session (its take kept as interrupted) however the connection ends.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket};
use futures::stream::SplitSink;
use futures::{SinkExt, StreamExt};
use portal_protocol::teleop::{FromConsole, LOCK_TTL_MS, MAX_COMMAND_HZ, NoticeLevel, ToConsole, WorkerRequest};
use portal_protocol::worker::{self, close};
use portal_store::{Robot, StoreError, TeleopSession, User, now_millis};
use tokio::sync::{mpsc, watch};

use super::hub::Feed;
use super::{TakeStats, Teleop, check_labels, check_verdict, opening_conditions};
use crate::workers::{WorkerCommand, close_with};

/// How often an open session renews its lock (well inside [`LOCK_TTL_MS`]).
const RENEW_EVERY: Duration = Duration::from_secs(2);
/// Console-only replies waiting for the writer; beyond this they are dropped.
const DIRECT_QUEUE: usize = 32;
/// Malformed messages tolerated before the connection is closed.
const MAX_BAD_MESSAGES: u32 = 200;
/// A driving console sends commands many times a second; this long without a word, it is gone
/// (a link that died without closing) and its lock is released.
const SILENT_AFTER: Duration = Duration::from_secs(5);
/// How often the portal pings a console to time the link to it.
const PING_EVERY: Duration = Duration::from_secs(1);
/// Commands remembered until the cell acknowledges them (a few seconds at the highest rate).
const MAX_UNACKED: usize = 512;

pub struct Opening {
    /// Asks for control (the lock); otherwise the console only watches.
    pub control: bool,
    /// An admin taking the robot from the operator holding it.
    pub take_over: bool,
}

fn notice(level: NoticeLevel, text: impl Into<String>) -> Message {
    Message::Text(ToConsole::Notice { level, text: text.into() }.encode().into())
}

/// The operator's name as recordings and other consoles show it.
pub fn operator_name(u: &User) -> String {
    let name = portal_protocol::text::printable(&u.display_name, 60);
    if name.trim().is_empty() { format!("operator #{}", u.id) } else { name.trim().to_owned() }
}

/// Refusals said to a console at most once a second, however fast it sends what is refused.
struct Refusals {
    last: Instant,
}

impl Refusals {
    fn new() -> Self {
        Refusals { last: Instant::now() - Duration::from_secs(10) }
    }

    /// `true` when this refusal may be said now.
    fn may_say(&mut self) -> bool {
        let due = self.last.elapsed() > Duration::from_secs(1);
        if due {
            self.last = Instant::now();
        }
        due
    }
}

/// Serves one console until it goes, and ends its session however that happens. A robot of a
/// family the portal has no limits for is not teleoperated at all.
/// `_slot` is the console's place among the robot's consoles, held until it goes.
pub async fn serve(teleop: Teleop, robot: Robot, user: User, opening: Opening, _slot: super::hub::ConsoleSlot, socket: WebSocket) {
    let Some(profile) = portal_protocol::robot::profile(&robot.cell_class) else {
        refuse(socket, &portal_protocol::robot::no_profile(&robot.cell_class)).await;
        return;
    };
    let feed = teleop.feeds.feed(robot.id);
    let (mut sink, stream) = socket.split();
    let (session, kicked, first_notices) = open_session(&teleop, &robot, &user, &opening, &feed).await;
    let welcome = welcome(&teleop, &robot, &user, session.as_ref(), profile).await;
    if sink.send(Message::Text(welcome.encode().into())).await.is_err() {
        if let Some(s) = &session {
            end(&teleop, &robot, &feed, &s.id, "the console went away", &TakeStats::default()).await;
        }
        return;
    }
    for n in first_notices {
        let _ = sink.send(n).await;
    }
    let stats = Arc::new(Mutex::new(TakeStats::default()));
    let (direct, direct_rx) = mpsc::channel(DIRECT_QUEUE);
    let writer = tokio::spawn(write_loop(sink, feed.clone(), direct_rx, session.is_some().then(|| stats.clone())));
    let console = Console {
        teleop,
        robot,
        user,
        feed: feed.clone(),
        session,
        stats,
        direct,
        // The sustained command rate with a small burst.
        limit: governor::RateLimiter::direct(
            governor::Quota::per_second(std::num::NonZeroU32::new(MAX_COMMAND_HZ).expect("non-zero"))
                .allow_burst(std::num::NonZeroU32::new(10).expect("non-zero")),
        ),
        bad: 0,
        refusals: Refusals::new(),
        heard: Instant::now(),
        round_trips: RoundTrips::default(),
        collecting: None,
    };
    console.run(stream, kicked, writer, feed).await;
}

/// Takes the control lock when the console asks for it and tells the worker to open the
/// session; otherwise (or when that fails) the console watches, with notices saying why.
async fn open_session(
    teleop: &Teleop,
    robot: &Robot,
    user: &User,
    opening: &Opening,
    feed: &Feed,
) -> (Option<TeleopSession>, Option<watch::Receiver<Option<String>>>, Vec<Message>) {
    let mut notices = Vec::new();
    if !opening.control {
        return (None, None, notices);
    }
    let id = uuid::Uuid::new_v4().to_string();
    let session = match teleop.store.open_teleop_session(&id, robot.id, user.id, opening.take_over, now_millis(), LOCK_TTL_MS).await {
        Ok(s) => s,
        Err(StoreError::TeleopInUse { by, since_ms }) => {
            notices
                .push(notice(NoticeLevel::Warning, format!("in use by {by} since {}; you are watching", portal_web::fmt_time(since_ms))));
            return (None, None, notices);
        }
        Err(e) => {
            notices.push(notice(NoticeLevel::Error, format!("{}; you are watching", crate::error::AppError::from(e))));
            return (None, None, notices);
        }
    };
    // Takes are numbered on from the operator's earlier sessions on this robot.
    let first_take = match teleop.store.last_teleop_take(robot.id, user.id).await {
        Ok(last) => last.saturating_add(1),
        Err(e) => {
            tracing::warn!(robot_id = robot.id, error = %e, "reading the last take number failed");
            1
        }
    };
    let opened =
        opening_conditions(robot, rand::random::<u32>() as u64).map(|conditions| open_request(&session.id, user, conditions, first_take));
    if opened.is_ok_and(|m| teleop.workers.send(robot.id, WorkerCommand::Send(m))) {
        let replaced = feed.driving().is_some();
        let kicked = feed.drive(&session.id, &format!("taken over by {}", user.email));
        let detail = if replaced { format!("taken over by {}", user.email) } else { format!("{} took control", user.email) };
        feed.announce(&ToConsole::Control { session_id: Some(session.id.clone()), operator: user.email.clone(), detail });
        return (Some(session), Some(kicked), notices);
    }
    let _ = teleop.store.close_teleop_session(&session.id, "the robot's worker is not connected to this server", now_millis()).await;
    notices.push(notice(
        NoticeLevel::Error,
        "the robot's worker is not connected to this server (it may be offline, or connected to another server of this portal); you are watching",
    ));
    (None, None, notices)
}

async fn welcome(
    teleop: &Teleop,
    robot: &Robot,
    user: &User,
    session: Option<&TeleopSession>,
    profile: &portal_protocol::robot::RobotProfile,
) -> ToConsole {
    // Only a driving console starts takes.
    let policies = match session {
        Some(_) => super::assist::options(teleop, user, robot).await.unwrap_or_else(|e| {
            tracing::warn!(robot_id = robot.id, error = %e, "listing the policies for assisted takes failed");
            Vec::new()
        }),
        None => Vec::new(),
    };
    ToConsole::Welcome {
        control: session.is_some(),
        robot_id: robot.id,
        robot: robot.name.clone(),
        session_id: session.map(|s| s.id.clone()),
        operator: match (session, teleop.store.active_teleop_session(robot.id, now_millis()).await) {
            (Some(_), _) => user.email.clone(),
            (None, Ok(Some(s))) => format!("{} since {}", s.operator_email, portal_web::fmt_time(s.started_at)),
            (None, _) => String::new(),
        },
        cameras: robot.camera_list(),
        control_hz: profile.control_hz,
        limits: profile.limits,
        tasks: robot.task_list().iter().map(|t| t.to_string()).collect(),
        policies,
    }
}

/// Why a take of `task` may not start in a session that collects `collecting` (its first
/// take's task): one session is one collection, never mixed.
fn mixed_collection(collecting: Option<&str>, task: &str) -> Option<String> {
    let current = collecting.filter(|c| *c != task)?;
    Some(format!(
        "this console session collects {current} takes; a {task} take would mix two collections: reload the console to start a new session for it"
    ))
}

/// An open console: its session (when it drives), what it has been refused, and when it was
/// last heard from.
struct Console {
    teleop: Teleop,
    robot: Robot,
    /// Who this console is (the lock and the audit trail name people by their e-mail).
    user: User,
    feed: Arc<Feed>,
    session: Option<TeleopSession>,
    stats: Arc<Mutex<TakeStats>>,
    /// The console's own replies, ahead of the feed.
    direct: mpsc::Sender<Message>,
    limit: governor::DefaultDirectRateLimiter,
    bad: u32,
    refusals: Refusals,
    heard: Instant,
    round_trips: RoundTrips,
    /// The task this console's session collects, from its first take (the upload check
    /// covers the rest of the collection: cell class, cameras, rate).
    collecting: Option<String>,
}

/// A console's round trips as the portal measures them, never as the browser reports them:
/// the link to the console by WebSocket ping and pong, plus the cell's leg, from relaying a
/// command to the state that acknowledges it. Together they are what the operator waits for
/// between pressing a key and seeing the arm answer.
#[derive(Default)]
struct RoundTrips {
    /// Commands relayed to the cell and when, oldest first.
    relayed: std::collections::VecDeque<(u64, Instant)>,
    /// The ping on its way: its number and when it left.
    ping: Option<(u64, Instant)>,
    pings: u64,
    /// The newest console link round trip.
    console: Option<Duration>,
}

impl RoundTrips {
    fn relayed(&mut self, seq: u64) {
        if self.relayed.len() >= MAX_UNACKED {
            self.relayed.pop_front();
        }
        self.relayed.push_back((seq, Instant::now()));
    }

    /// The next ping's payload.
    fn ping(&mut self) -> Message {
        self.pings += 1;
        self.ping = Some((self.pings, Instant::now()));
        Message::Ping(self.pings.to_be_bytes().to_vec().into())
    }

    fn pong(&mut self, payload: &[u8]) {
        if let Some((id, sent)) = self.ping
            && payload == id.to_be_bytes()
        {
            self.console = Some(sent.elapsed());
            self.ping = None;
        }
    }

    /// The cell acknowledged `seq` in a state that reached this server `at`: the round trip
    /// of that command, once the console's link has been timed.
    fn acked(&mut self, seq: u64, at: Instant) -> Option<Duration> {
        while self.relayed.front().is_some_and(|(s, _)| *s < seq) {
            self.relayed.pop_front();
        }
        let (s, sent) = *self.relayed.front()?;
        if s != seq {
            return None;
        }
        self.relayed.pop_front();
        Some(at.saturating_duration_since(sent) + self.console?)
    }
}

/// What an event leaves the console to do.
enum Next {
    Continue,
    /// The session ends, for this reason.
    End(String),
}

impl Console {
    async fn run(
        mut self,
        mut stream: futures::stream::SplitStream<WebSocket>,
        mut kicked: Option<watch::Receiver<Option<String>>>,
        mut writer: tokio::task::JoinHandle<()>,
        feed: Arc<Feed>,
    ) {
        let mut renew = tokio::time::interval(RENEW_EVERY);
        renew.tick().await;
        let mut ping = tokio::time::interval(PING_EVERY);
        let mut acks = feed.acks.subscribe();
        acks.borrow_and_update();
        // The lock's renewal is a database write: it runs beside the loop, never in it, so
        // no command waits for it (the relay's tail at 20 sessions was these writes).
        let mut renewal: Option<tokio::task::JoinHandle<portal_store::StoreResult<bool>>> = None;
        let reason = loop {
            let next = tokio::select! {
                incoming = stream.next() => {
                    // A browser answers pings even from a frozen tab: only what the console
                    // sends counts as hearing from it.
                    if matches!(incoming, Some(Ok(Message::Text(_) | Message::Binary(_)))) {
                        self.heard = Instant::now();
                    }
                    match incoming {
                        None | Some(Err(_)) | Some(Ok(Message::Close(_))) => Next::End("the console disconnected".into()),
                        Some(Ok(Message::Text(t))) => self.on_text(&t).await,
                        Some(Ok(Message::Pong(payload))) => {
                            self.round_trips.pong(&payload);
                            Next::Continue
                        }
                        Some(Ok(Message::Ping(_))) => Next::Continue,
                        Some(Ok(Message::Binary(_))) => self.on_malformed("the console sends JSON text messages only".into()),
                    }
                }
                _ = ping.tick(), if self.session.is_some() => {
                    let _ = self.direct.try_send(self.round_trips.ping());
                    Next::Continue
                }
                Ok(()) = acks.changed(), if self.session.is_some() => {
                    let ack = *acks.borrow_and_update();
                    if let Some(rtt) = ack.and_then(|(seq, at)| self.round_trips.acked(seq, at)) {
                        self.stats.lock().expect("stats").round_trip(rtt.as_secs_f32() * 1e3);
                    }
                    Next::Continue
                }
                _ = renew.tick(), if self.session.is_some() && renewal.is_none() => match self.renew() {
                    Ok(handle) => {
                        renewal = Some(handle);
                        Next::Continue
                    }
                    Err(end) => end,
                },
                done = async { renewal.as_mut().expect("guarded by is_some").await }, if renewal.is_some() => {
                    renewal = None;
                    self.renewed(done)
                }
                Ok(()) = async { match kicked.as_mut() { Some(k) => k.changed().await, None => std::future::pending().await } } => {
                    Next::End(kicked.as_ref().and_then(|k| k.borrow().clone()).unwrap_or_default())
                }
                _ = &mut writer => Next::End("the console disconnected".into()),
            };
            if let Next::End(why) = next {
                break why;
            }
        };
        if let Some(s) = &self.session {
            self.say(NoticeLevel::Warning, format!("control ended: {reason}"));
            // Said to this console directly: the broadcast may not reach a console closing now.
            let now = feed.driving().filter(|d| *d != s.id);
            let operator = match &now {
                Some(_) => {
                    self.teleop.store.active_teleop_session(self.robot.id, now_millis()).await.ok().flatten().map(|a| a.operator_email)
                }
                None => None,
            };
            let control = ToConsole::Control { session_id: now, operator: operator.unwrap_or_default(), detail: reason.clone() };
            let _ = self.direct.try_send(Message::Text(control.encode().into()));
            let taken = self.stats.lock().expect("stats").clone();
            end(&self.teleop, &self.robot, &feed, &s.id, &reason, &taken).await;
        }
        // Let the writer deliver the last words, then close.
        let _ = self.direct.try_send(Message::Close(Some(CloseFrame { code: 1000, reason: Utf8Bytes::from_static("session ended") })));
        drop(self.direct);
        let _ = tokio::time::timeout(Duration::from_secs(2), writer).await;
    }

    fn say(&self, level: NoticeLevel, text: String) {
        let _ = self.direct.try_send(notice(level, text));
    }

    /// Says `why` when a refusal is due.
    fn refuse(&mut self, level: NoticeLevel, why: impl FnOnce() -> String) {
        if self.refusals.may_say() {
            self.say(level, why());
        }
    }

    /// Something the console should not have sent; too many of them end it.
    fn on_malformed(&mut self, why: String) -> Next {
        self.bad += 1;
        self.refuse(NoticeLevel::Error, || why);
        if self.bad > MAX_BAD_MESSAGES { Next::End("too many malformed messages".into()) } else { Next::Continue }
    }

    async fn on_text(&mut self, text: &str) -> Next {
        let Some(session_id) = self.session.as_ref().map(|s| s.id.clone()) else {
            // Whoever may watch a robot may stop it, as anyone in a lab may hit its stop.
            if matches!(FromConsole::decode(text), Ok(FromConsole::Stop {})) {
                self.watcher_stop();
            } else {
                self.refuse(NoticeLevel::Warning, || {
                    "this console is watching; it cannot drive (its Stop button still stops the arm)".into()
                });
            }
            return Next::Continue;
        };
        let msg = match FromConsole::decode(text) {
            Ok(m) => m,
            Err(e) => {
                self.stats.lock().expect("stats").commands_dropped += 1;
                return self.on_malformed(format!("refused: {e}"));
            }
        };
        let request = match msg {
            FromConsole::Command(c) => {
                self.on_command(&session_id, c);
                return Next::Continue;
            }
            FromConsole::StartEpisode { labels, policy } => match self.start_request(&session_id, labels, policy).await {
                Ok(request) => request,
                Err(why) => {
                    self.say(NoticeLevel::Error, why);
                    return Next::Continue;
                }
            },
            FromConsole::StopEpisode { verdict } => match check_verdict(verdict) {
                Ok(verdict) => WorkerRequest::StopEpisode { verdict, link: self.stats.lock().expect("stats").link() },
                Err(e) => {
                    self.say(NoticeLevel::Error, e.to_string());
                    return Next::Continue;
                }
            },
            FromConsole::DiscardEpisode {} => WorkerRequest::DiscardEpisode {},
            FromConsole::Stop {} => WorkerRequest::Stop {},
        };
        let delivered = self.teleop.workers.send(self.robot.id, WorkerCommand::Send(worker::ServerMessage::Teleop { session_id, request }));
        if !delivered {
            self.say(NoticeLevel::Error, "the robot's worker is not connected; the request was not delivered".into());
        }
        Next::Continue
    }

    /// The cell's request for a take of `labels`, driven by the operator or, with `policy`, by
    /// that policy until the operator takes over; or why the take may not start.
    async fn start_request(
        &mut self,
        session_id: &str,
        labels: portal_protocol::teleop::Labels,
        policy: Option<portal_protocol::teleop::AssistChoice>,
    ) -> Result<WorkerRequest, String> {
        check_labels(&self.robot, &labels).map_err(|e| e.to_string())?;
        if let Some(why) = mixed_collection(self.collecting.as_deref(), &labels.task) {
            return Err(why);
        }
        let assist = match &policy {
            None => {
                self.feed.assist_with(session_id, None);
                None
            }
            Some(choice) => {
                let (assist, fetched) = super::assist::resolve(&self.teleop, &self.user, &self.robot, session_id, &labels, choice)
                    .await
                    .map_err(|e| format!("the take was not started: {e}"))?;
                self.feed.assist_with(session_id, fetched);
                Some(assist)
            }
        };
        self.collecting = Some(labels.task.clone());
        *self.stats.lock().expect("stats") = TakeStats::default();
        Ok(WorkerRequest::StartEpisode { labels, seed: rand::random::<u32>() as u64, assist })
    }

    /// A watcher's Stop: the arm of the session driving here holds, as at the driver's own
    /// Stop (motion re-arms once the driver releases every key), and every console of the
    /// robot is told who stopped it. Rate-limited like commands; a refused one is said.
    fn watcher_stop(&mut self) {
        if self.limit.check().is_err() {
            return self.refuse(NoticeLevel::Warning, || "too many stops at once; the first one holds the arm".into());
        }
        let Some(driving) = self.feed.driving() else {
            return self.say(NoticeLevel::Info, "no one is driving this robot from a console: there is nothing to stop".into());
        };
        let stop = worker::ServerMessage::Teleop { session_id: driving, request: WorkerRequest::Stop {} };
        if !self.teleop.workers.send(self.robot.id, WorkerCommand::Send(stop)) {
            return self.say(NoticeLevel::Error, "the robot's worker is not connected; the stop was not delivered".into());
        }
        let text = format!("{} (watching) stopped the arm; it holds until the driver releases every key and button", self.user.email);
        self.feed.announce(&ToConsole::Notice { level: NoticeLevel::Warning, text: text.clone() });
        let (store, robot_id) = (self.teleop.store.clone(), self.robot.id);
        tokio::spawn(async move {
            if let Err(e) = store.record_robot_event(robot_id, "teleop_watcher_stop", &text).await {
                tracing::warn!(robot_id, error = %e, "recording a watcher's stop failed");
            }
        });
    }

    /// A motion command: relayed into the worker's newest-command slot unless it is out of
    /// range or over the rate.
    fn on_command(&mut self, session_id: &str, c: portal_protocol::teleop::OperatorCommand) {
        if !c.is_finite() {
            self.stats.lock().expect("stats").commands_dropped += 1;
            self.refuse(NoticeLevel::Error, || "refused: a command with a number out of range".into());
            return;
        }
        if self.limit.check().is_err() {
            self.stats.lock().expect("stats").commands_dropped += 1;
            return;
        }
        self.round_trips.relayed(c.seq);
        let m = worker::ServerMessage::Teleop { session_id: session_id.to_owned(), request: WorkerRequest::Command(c) };
        self.teleop.workers.send_teleop_command(self.robot.id, m);
    }

    /// Keeps the control lock while the console is heard from: starts the renewal, or ends
    /// the session of a console gone silent.
    fn renew(&mut self) -> Result<tokio::task::JoinHandle<portal_store::StoreResult<bool>>, Next> {
        let s = self.session.as_ref().expect("only with a session");
        if self.heard.elapsed() > SILENT_AFTER {
            return Err(Next::End("the console went silent".into()));
        }
        let (store, id) = (self.teleop.store.clone(), s.id.clone());
        Ok(tokio::spawn(async move { store.renew_teleop_session(&id, now_millis(), LOCK_TTL_MS).await }))
    }

    fn renewed(&mut self, done: Result<portal_store::StoreResult<bool>, tokio::task::JoinError>) -> Next {
        match done {
            Ok(Ok(true)) => Next::Continue,
            Ok(Ok(false)) => Next::End("the control lock was ended elsewhere".into()),
            Ok(Err(e)) => {
                tracing::warn!(robot_id = self.robot.id, error = %e, "renewing a teleop lock failed");
                Next::Continue
            }
            Err(e) => {
                tracing::warn!(robot_id = self.robot.id, error = %e, "the lock renewal task failed");
                Next::Continue
            }
        }
    }
}

fn open_request(
    session_id: &str,
    user: &User,
    conditions: portal_protocol::worker::EpisodeConditions,
    first_take: u32,
) -> worker::ServerMessage {
    worker::ServerMessage::Teleop {
        session_id: session_id.to_owned(),
        request: WorkerRequest::Open { operator: operator_name(user), conditions, first_take },
    }
}

/// Ends a session: the worker stops the arm (a running take is kept as interrupted), the lock
/// is released, and this server stops relaying for it.
async fn end(teleop: &Teleop, robot: &Robot, feed: &Feed, session_id: &str, reason: &str, stats: &TakeStats) {
    let close = worker::ServerMessage::Teleop {
        session_id: session_id.to_owned(),
        request: WorkerRequest::Close { reason: reason.to_owned(), link: stats.link() },
    };
    teleop.workers.send(robot.id, WorkerCommand::Send(close));
    if let Err(e) = teleop.store.close_teleop_session(session_id, reason, now_millis()).await {
        tracing::error!(robot_id = robot.id, error = %e, "closing a teleop session failed");
    }
    feed.release(session_id);
    // A session that replaced this one has announced itself already.
    if feed.driving().is_none() {
        feed.announce(&ToConsole::Control { session_id: None, operator: String::new(), detail: format!("control ended: {reason}") });
    }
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
            // A console that closed first has the answer to its close queued by the WebSocket
            // already, and what we send after is refused: closing the sink sends that answer
            // (at once, rather than the console waiting out its close timeout).
            let _ = sink.close().await;
            return;
        }
    }
}

/// A console refused before any session exists (e.g. the relay target is unreachable).
pub async fn refuse(mut socket: WebSocket, why: &str) {
    let _ = socket.send(notice(NoticeLevel::Error, why)).await;
    close_with(&mut socket, close::BAD_MESSAGE, why).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_collects_the_task_of_its_first_take_only() {
        assert_eq!(mixed_collection(None, "pouring"), None, "the first take sets it");
        assert_eq!(mixed_collection(Some("pouring"), "pouring"), None);
        let why = mixed_collection(Some("scooping"), "pouring").unwrap();
        assert!(why.contains("collects scooping takes") && why.contains("a pouring take"), "{why}");
    }
}
