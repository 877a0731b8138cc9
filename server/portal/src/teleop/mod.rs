//! Teleoperation (SPEC §5, `docs/teleop.md`): the rules a console session follows on the
//! portal — who may drive, which labels a take may carry, what a verdict may say — and the
//! link statistics a take is recorded with. The relay is in [`hub`], the console socket in
//! [`console`]; safety itself lives on the worker, which checks every command again.

pub mod assist;
pub mod console;
pub mod hub;
pub mod relay;

use std::sync::Arc;

use portal_protocol::Task;
use portal_protocol::teleop::{Labels, LinkStats, MAX_NOTES_CHARS, Verdict};
use portal_protocol::text::{printable, printable_lines};
use portal_protocol::worker::EpisodeConditions;
use portal_store::{Robot, Store};

use crate::error::{AppError, AppResult};
use crate::signals::Signals;
use crate::workers::{WorkerCommand, WorkerHub};

/// What teleoperation uses of this server: the store (modes, sessions), the relays of the
/// robots connected here, the worker links, the scheduler's wake-up, and for assisted takes
/// the terms remote policies run under and the key that opens their API keys.
#[derive(Clone)]
pub struct Teleop {
    pub store: Arc<dyn Store>,
    pub feeds: Arc<hub::TeleopHub>,
    pub workers: Arc<WorkerHub>,
    pub signals: Arc<Signals>,
    pub remote: crate::evaluation::remote::RemoteTerms,
    pub secrets: Arc<crate::secrets::Secrets>,
}

/// How long an e-stop waits to see a driving console's arm hold before it ends the session.
const HOLD_CONFIRM: std::time::Duration = std::time::Duration::from_millis(500);

/// What an e-stop did to the robot's console session.
#[derive(Debug, Clone, Copy, Default)]
pub struct ConsoleStop {
    pub stopped: bool,
    /// The arm was seen holding before the session ended.
    pub hold_confirmed: bool,
}

impl Teleop {
    /// Sets a robot's mode (audited as `by`); leaving teleop ends the console session at once:
    /// the one driving here, or, driving from nowhere (its server gone), closed in the database.
    /// A robot running a trial cannot leave evaluation (a conflict). Returns the robot and
    /// whether a console session ended.
    pub async fn set_mode(&self, by: &portal_store::User, robot_id: i64, mode: portal_protocol::RobotMode) -> AppResult<(Robot, bool)> {
        let actor = portal_store::AuditActor::user(by.id);
        let robot = self.store.set_robot_mode(actor, robot_id, mode, &format!("by {}", by.email)).await?;
        let mut ended = false;
        if mode != portal_protocol::RobotMode::Teleop {
            let why = format!("the robot was switched to {mode} mode by {}", by.email);
            ended = self.feeds.existing(robot_id).is_some_and(|f| f.kick(None, &why));
            if !ended && let Some(s) = self.store.active_teleop_session(robot_id, portal_store::now_millis()).await? {
                self.store.close_teleop_session(&s.id, &why, portal_store::now_millis()).await?;
                ended = true;
            }
        }
        self.signals.wake_scheduler();
        Ok((robot, ended))
    }

    /// An admin's e-stop where the robot's worker is connected: the worker stops whatever
    /// moves the arm (`e_stop`), and a console session driving here is seen holding (or
    /// [`HOLD_CONFIRM`] passes), then ends with its take kept as interrupted; one driving from
    /// nowhere (its server gone) is closed in the database. `None`: the worker is not connected
    /// here, nothing was sent or changed.
    pub async fn estop_here(&self, robot: &Robot, reason: &str) -> AppResult<Option<ConsoleStop>> {
        use portal_protocol::teleop::HoldReason;
        let session = self.store.active_teleop_session(robot.id, portal_store::now_millis()).await?;
        let feed =
            self.feeds.existing(robot.id).filter(|f| session.as_ref().is_some_and(|s| f.driving().as_deref() == Some(s.id.as_str())));
        let mut holding = feed.as_ref().map(|f| f.holding.subscribe());
        let from_step = holding.as_ref().and_then(|h| h.borrow().as_ref().map(|(step, _)| *step));
        let stop = portal_protocol::worker::ServerMessage::EStop { reason: reason.to_owned() };
        if !self.workers.send(robot.id, WorkerCommand::Send(stop)) {
            return Ok(None);
        }
        let Some(session) = session else { return Ok(Some(ConsoleStop::default())) };
        let mut hold_confirmed = false;
        if let Some(h) = holding.as_mut() {
            let held = |v: &Option<(u64, Option<HoldReason>)>| matches!(v, Some((step, Some(HoldReason::Stopped))) if from_step.is_none_or(|from| *step > from));
            hold_confirmed = matches!(tokio::time::timeout(HOLD_CONFIRM, h.wait_for(held)).await, Ok(Ok(_)));
        }
        // The console ending its session tells the worker and releases the lock; without a
        // console here, the lock is released directly.
        if !feed.is_some_and(|f| f.kick(Some(&session.id), reason)) {
            self.store.close_teleop_session(&session.id, reason, portal_store::now_millis()).await?;
        }
        self.store.record_robot_event(robot.id, "teleop_estop", reason).await?;
        Ok(Some(ConsoleStop { stopped: true, hold_confirmed }))
    }

    /// A camera frame from a robot's worker: checked, and relayed when a console session
    /// drives the robot here (a frame still in flight after a session ended is dropped).
    /// `Err` is a protocol violation.
    pub fn relay_frame(&self, robot_id: i64, frame: bytes::Bytes) -> Result<(), String> {
        portal_protocol::teleop::FrameHeader::decode(&frame)?;
        if let Some(feed) = self.feeds.existing(robot_id)
            && feed.driving().is_some()
        {
            feed.frame.send_replace(Some(frame));
        }
        Ok(())
    }

    /// A teleop report from a robot's worker, relayed to the consoles of its session.
    pub async fn relay_report(&self, robot_id: i64, session_id: &str, report: portal_protocol::teleop::WorkerReport) {
        use portal_protocol::teleop::{NoticeLevel, ToConsole, WorkerReport};
        let Some(feed) = self.feeds.existing(robot_id) else { return };
        match report {
            WorkerReport::State(state) => {
                if feed.driving().as_deref() == Some(session_id) {
                    if let Some(seq) = state.ack_seq {
                        feed.acks.send_replace(Some((seq, std::time::Instant::now())));
                    }
                    feed.holding.send_replace(Some((state.step, state.holding)));
                    feed.state.send_replace(Some(ToConsole::State(*state).encode().into()));
                }
            }
            WorkerReport::Episode { take, outcome, episode_id, detail } => {
                // The next session numbers its takes on from the highest one started.
                if outcome.is_none()
                    && let Err(e) = self.store.note_teleop_take(session_id, take).await
                {
                    tracing::warn!(robot_id, error = %e, "noting a take number failed");
                }
                // A kept take is uploaded (and checked) before the worker reports it.
                let checked = match &episode_id {
                    Some(id) => self.store.episode(id).await.ok().flatten(),
                    None => None,
                };
                feed.announce(&ToConsole::Episode {
                    take,
                    outcome,
                    episode_id,
                    qa_status: checked.as_ref().map(|e| e.qa_status.to_string()),
                    qa_detail: checked.map(|e| e.recording.qa_detail).unwrap_or_default(),
                    detail: printable(&detail, 500),
                });
            }
            WorkerReport::Closed { reason } => {
                let reason = printable(&reason, 500);
                if feed.kick(Some(session_id), &format!("the cell ended the session: {reason}")) {
                    feed.announce(&ToConsole::Notice {
                        level: NoticeLevel::Warning,
                        text: format!("the cell ended the session: {reason}"),
                    });
                }
            }
        }
    }

    /// The robot's worker left this server: a console driving it here ends.
    pub fn worker_disconnected(&self, robot_id: i64) {
        if let Some(feed) = self.feeds.existing(robot_id) {
            feed.kick(None, "the robot's worker disconnected");
        }
    }
}

/// The scene a session opens on: a training condition of the robot's first task, chosen by
/// `seed` (a console drives in it until the operator starts a labelled take).
pub fn opening_conditions(robot: &Robot, seed: u64) -> AppResult<EpisodeConditions> {
    let task = *robot.task_list().first().ok_or_else(|| AppError::Invalid("the robot is registered for no task".into()))?;
    let (target, material, location, _) = portal_sim::split::of(task).training_sample(seed);
    Ok(EpisodeConditions {
        task: task.to_string(),
        target: target.id.to_owned(),
        material: material.id.to_owned(),
        location: location.as_str().to_owned(),
        seed,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    })
}

/// The labels of a take: a task the robot runs and a training condition of it. Held-out
/// conditions (TOTO §3.4) never enter demonstrations, so they are refused here already (and
/// again when the recording is ingested).
pub fn check_labels(robot: &Robot, labels: &Labels) -> AppResult<()> {
    let task: Task = labels.task.parse().map_err(|_| AppError::Invalid(format!("unknown task {:.40}", labels.task)))?;
    if !robot.runs(task) {
        return Err(AppError::Invalid(format!("{} is not registered for {task}", robot.name)));
    }
    if let Some(why) = portal_sim::split::of(task).held_out_reason(&labels.target, &labels.material, &labels.location) {
        return Err(AppError::Invalid(format!("{why}; demonstrations use training conditions only")));
    }
    Ok(())
}

/// The operator's verdict, cleaned: notes printable and bounded, an entered reward finite
/// and plausible.
pub fn check_verdict(mut v: Verdict) -> AppResult<Verdict> {
    if v.notes.chars().count() > MAX_NOTES_CHARS {
        return Err(AppError::Invalid(format!("notes may be at most {MAX_NOTES_CHARS} characters")));
    }
    v.notes = clean_notes(&v.notes);
    if let Some(g) = v.reward_g
        && !(g.is_finite() && (0.0..=10_000.0).contains(&g))
    {
        return Err(AppError::Invalid("the reward must be between 0 and 10000 grams".into()));
    }
    Ok(v)
}

/// Operator notes as stored and shown: printable characters and line breaks, at most
/// [`MAX_NOTES_CHARS`], trimmed.
pub fn clean_notes(raw: &str) -> String {
    printable_lines(raw, MAX_NOTES_CHARS).trim().to_owned()
}

/// What a take's link statistics are built from.
#[derive(Debug, Default, Clone)]
pub struct TakeStats {
    rtt_ms: Vec<f32>,
    pub frames_delivered: u64,
    pub frames_dropped: u64,
    pub commands_dropped: u64,
}

/// A take of an hour at 100 Hz; beyond it samples are thinned, never grown.
const MAX_RTT_SAMPLES: usize = 360_000;

impl TakeStats {
    pub fn round_trip(&mut self, ms: f32) {
        if ms.is_finite() && (0.0..60_000.0).contains(&ms) && self.rtt_ms.len() < MAX_RTT_SAMPLES {
            self.rtt_ms.push(ms);
        }
    }

    pub fn link(&self) -> LinkStats {
        let mut sorted = self.rtt_ms.clone();
        sorted.sort_by(f32::total_cmp);
        let q = |p: f64| (!sorted.is_empty()).then(|| sorted[((sorted.len() - 1) as f64 * p).round() as usize]);
        LinkStats {
            rtt_p50_ms: q(0.50),
            rtt_p95_ms: q(0.95),
            rtt_p99_ms: q(0.99),
            rtt_samples: sorted.len() as u32,
            frames_dropped: self.frames_dropped,
            frames_delivered: self.frames_delivered,
            commands_dropped: self.commands_dropped,
        }
    }
}

/// A browser's WebSocket carries the session cookie to any site that opens it, so a
/// cookie-authenticated console must come from the portal's own origin (API tokens are not
/// sent by browsers on their own and need no such check).
pub fn same_origin(origin: Option<&str>, public_url: &str, host: Option<&str>) -> bool {
    let Some(origin) = origin.and_then(|o| url::Url::parse(o).ok()) else { return false };
    let ours = url::Url::parse(public_url).ok().map(|u| u.origin());
    if ours.as_ref() == Some(&origin.origin()) {
        return true;
    }
    // Served on another address than the public URL names (e.g. 127.0.0.1 vs localhost):
    // the origin must name exactly the host the request was sent to.
    host.is_some_and(|h| {
        origin.host_str().zip(origin.port_or_known_default()).is_some_and(|(oh, op)| {
            let with_port = format!("{oh}:{op}");
            h.eq_ignore_ascii_case(&with_port) || (origin.port().is_none() && h.eq_ignore_ascii_case(oh))
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origins() {
        let public = "http://127.0.0.1:8080";
        assert!(same_origin(Some("http://127.0.0.1:8080"), public, None));
        assert!(same_origin(Some("http://localhost:8080"), public, Some("localhost:8080")));
        assert!(!same_origin(Some("http://evil.example"), public, Some("127.0.0.1:8080")));
        assert!(!same_origin(Some("http://evil.example:8080"), public, Some("127.0.0.1:8080")));
        assert!(!same_origin(None, public, Some("127.0.0.1:8080")));
        assert!(!same_origin(Some("null"), public, Some("127.0.0.1:8080")));
    }

    #[test]
    fn verdicts_and_stats() {
        let v = check_verdict(Verdict { success: Some(true), reward_g: Some(12.5), notes: " ok\u{7}\nfine ".into() }).unwrap();
        assert_eq!(v.notes, "ok\nfine");
        assert!(check_verdict(Verdict { success: None, reward_g: Some(f32::NAN), notes: String::new() }).is_err());
        assert!(check_verdict(Verdict { success: None, reward_g: Some(-1.0), notes: String::new() }).is_err());
        assert!(check_verdict(Verdict { success: None, reward_g: None, notes: "x".repeat(MAX_NOTES_CHARS + 1) }).is_err());
        let mut s = TakeStats::default();
        for ms in 1..=100 {
            s.round_trip(ms as f32);
        }
        s.round_trip(f32::NAN);
        let l = s.link();
        assert_eq!((l.rtt_p50_ms, l.rtt_p99_ms, l.rtt_samples), (Some(51.0), Some(99.0), 100));
    }
}
