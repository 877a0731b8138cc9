//! Teleoperation on the worker (SPEC §5): one console session at a time drives the cell
//! through the [`safety::SafetyFilter`], at the cell's control rate and paced to the wall
//! clock, streaming state and camera frames with latest-value semantics (a slow link skips
//! frames, nothing queues), and recording each take to MCAP like every other episode.
//!
//! The session runs on a blocking thread; the async side hands it the latest command (a
//! slot, not a queue) and its requests (a channel), and uploads the takes it finishes.

pub mod safety;
mod stream;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use portal_protocol::teleop::{Assist, AssistState, HoldReason, Labels, LinkStats, Recording, State, TakeOutcome, Verdict, WorkerReport};
use portal_protocol::worker::EpisodeConditions;
use tokio::sync::{mpsc, watch};

use crate::episode::Driver;
use crate::robot::{Action, Robot, RobotError};
use portal_recording::messages::finite;
use portal_recording::metadata::{self as meta, EpisodeMetadata};
use portal_recording::{EpisodeRecorder, RecordingError, TeleopCommand};
use safety::{Received, SafetyFilter};
use stream::FrameStream;

/// No take runs longer than this.
pub const MAX_TAKE_S: f32 = 300.0;

/// A request of the running session, in the order the portal sent them.
#[derive(Debug)]
pub enum Request {
    Start { labels: Labels, seed: u64, assist: Option<Assist> },
    Stop { verdict: Verdict, link: LinkStats },
    Discard,
    EStop,
    Close { reason: String, link: LinkStats },
}

/// What a session reads from and writes to.
pub struct SessionIo {
    pub session_id: String,
    pub operator: String,
    pub robot_name: String,
    pub conditions: EpisodeConditions,
    /// The number of the session's first take (numbers go on from the operator's earlier takes).
    pub first_take: u32,
    /// The newest command (a slot: a newer one replaces it).
    pub latest: Arc<Mutex<Option<Received>>>,
    pub requests: Receiver<Request>,
    /// The newest state and frame (watch channels: readers see only the latest).
    pub state: watch::Sender<Option<State>>,
    pub frame: watch::Sender<Option<Vec<u8>>>,
    /// Reports in order (take started, take ended with its recording to upload).
    pub reports: mpsc::UnboundedSender<SessionReport>,
    /// Where a take's recording is written (the uploader's draft path for an id).
    pub draft_path: Box<dyn Fn(&str) -> PathBuf + Send>,
    /// Starts loading an assisted take's policy (its package fetched and checked, the policy
    /// started) beside the session, with a seed for a random baseline; the answer comes on the
    /// receiver.
    pub load_policy: Box<dyn Fn(Assist, u64) -> Loading + Send>,
}

/// Where a policy being loaded arrives, or why it could not be.
pub type Loading = Receiver<Result<Loaded, String>>;

/// An assisted take's policy, ready to drive.
pub struct Loaded {
    pub driver: Driver,
    /// The package fetched for it, removed with it.
    pub package: Option<PathBuf>,
    /// A remote policy's metadata digest, as its session began (provenance, as in a trial).
    pub remote_metadata_sha256: Option<String>,
}

impl Drop for Loaded {
    fn drop(&mut self) {
        if let Some(package) = &self.package {
            let _ = std::fs::remove_file(package);
        }
    }
}

/// An assisted take asked for, waiting for its policy to load.
struct Pending {
    labels: Labels,
    seed: u64,
    assist: Assist,
    loaded: Loading,
}

/// Whether an assisted take's policy drives when the operator does not.
enum PolicyTurn {
    Drives,
    /// After a stop or a collision, until the operator drives and releases the deadman
    /// (`drove`: they have driven since).
    Paused {
        why: String,
        drove: bool,
    },
    /// For good: it finished or failed, and is no longer asked.
    Ended(String),
}

/// The policy of a running assisted take, and who drove it.
struct Assisting {
    assist: Assist,
    loaded: Loaded,
    turn: PolicyTurn,
    /// The policy's action at the last step, before the filter.
    proposed: Option<Action>,
    intervention_steps: u64,
    policy_steps: u64,
}

impl Assisting {
    fn pause(&mut self, why: &str) {
        if !matches!(self.turn, PolicyTurn::Ended(_)) {
            self.turn = PolicyTurn::Paused { why: why.to_owned(), drove: false };
        }
    }

    /// Why the policy does not drive when the operator does not, if it does not.
    fn waits(&self) -> Option<&str> {
        match &self.turn {
            PolicyTurn::Drives => None,
            PolicyTurn::Paused { why, .. } | PolicyTurn::Ended(why) => Some(why),
        }
    }
}

#[derive(Debug)]
pub enum SessionReport {
    Started {
        take: u32,
    },
    /// A take ended; when `keep`, its recording (id) is to be uploaded before reporting.
    Ended {
        take: u32,
        outcome: TakeOutcome,
        episode_id: Option<String>,
        detail: String,
    },
}

impl SessionReport {
    pub fn into_wire(self) -> WorkerReport {
        match self {
            SessionReport::Started { take } => WorkerReport::Episode { take, outcome: None, episode_id: None, detail: String::new() },
            SessionReport::Ended { take, outcome, episode_id, detail } => {
                WorkerReport::Episode { take, outcome: Some(outcome), episode_id, detail }
            }
        }
    }
}

struct Take {
    number: u32,
    id: String,
    path: PathBuf,
    rec: EpisodeRecorder,
    labels: Labels,
    conditions: EpisodeConditions,
    started: Instant,
    steps: u64,
    frames: u64,
    /// Distinct commands the take applied, and steps held per reason.
    commands: u64,
    last_seq: Option<u64>,
    holds: BTreeMap<&'static str, u64>,
    clamped_steps: u64,
    collision: Option<String>,
    assist: Option<Assisting>,
}

/// Runs the session until the portal closes it, the request channel goes away (the link was
/// lost) or the cell fails; returns why it ended. A take running then is kept as interrupted.
pub fn run_session<R: Robot + ?Sized>(robot: &mut R, io: SessionIo) -> String {
    let hz = robot.control_hz();
    let period = Duration::from_secs_f32(1.0 / hz);
    let description = robot.describe();
    // The limits and kinematics of the cell's own robot family; without them nothing drives.
    let Some(profile) = portal_protocol::robot::profile_of(&description.robot_type) else {
        return portal_protocol::CellClass::of(&description.robot_type, description.sim)
            .map(|c| portal_protocol::robot::no_profile(&c))
            .unwrap_or_else(|e| e.to_string());
    };
    let scene = io.conditions.clone();
    if let Err(e) = robot.reset(&scene) {
        return format!("the cell could not set the scene up: {e}");
    }
    // Takes are counted from the first one's number (0 from an older portal counts as 1).
    let takes = io.first_take.max(1) - 1;
    // The operator watches the video camera (as evaluation videos show the cell), not the
    // small image policies observe.
    robot.set_video(true);
    let mut session = Session {
        cameras: description.cameras,
        frame_every: frame_every(hz),
        behind: false,
        skipped_frame: false,
        view: robot.screen_axes(),
        stream: FrameStream::start(io.frame.clone()),
        filter: SafetyFilter::new(profile.limits, hz),
        robot,
        io,
        scene,
        take: None,
        pending: None,
        takes,
        step: 0,
        detail: String::new(),
    };
    let mut next = Instant::now();
    let ended = loop {
        if let Err(why) = session.handle_requests().and_then(|()| session.tick()) {
            break why;
        }
        // Paced to the wall clock. A step that ran a little late is caught up by the next ones,
        // so the rate holds on average; one more than two periods late resets the schedule
        // instead of rushing through a backlog.
        next += period;
        let now = Instant::now();
        session.behind = next <= now;
        if next > now {
            std::thread::sleep(next - now);
        } else if now - next > 2 * period {
            next = now;
        }
    };
    session.robot.set_video(false);
    session.io.state.send_replace(None);
    drop(session.stream);
    session.io.frame.send_replace(None);
    ended
}

/// A session's state between control steps. Its methods return `Err(why)` when the session
/// ends.
struct Session<'r, R: Robot + ?Sized> {
    robot: &'r mut R,
    io: SessionIo,
    filter: SafetyFilter,
    cameras: Vec<String>,
    /// The cameras are rendered, streamed and recorded every this many steps.
    frame_every: u64,
    /// The loop runs late: a camera frame due now is skipped (the control rate comes first),
    /// never two in a row. Skipped, not deferred: the frames keep their cadence, one shown for
    /// twice as long, so the take's video stays a whole number of periods apart.
    behind: bool,
    /// The last due camera frame was skipped.
    skipped_frame: bool,
    /// Where the streamed camera looks, for consoles that drive as the screen shows.
    view: Option<portal_protocol::teleop::ScreenAxes>,
    /// The scene the cell is set up in (the next take's, once one ended).
    scene: EpisodeConditions,
    take: Option<Take>,
    /// An assisted take waiting for its policy.
    pending: Option<Pending>,
    takes: u32,
    step: u64,
    /// The console's camera stream (encoded on its own thread).
    stream: FrameStream,
    /// Why the arm holds, as the console shows it.
    detail: String,
}

impl<R: Robot + ?Sized> Session<'_, R> {
    fn end_take(&mut self, outcome: TakeOutcome, verdict: Option<&Verdict>, link: LinkStats, why: &str) {
        let take = self.take.take();
        end_take(self.robot, &self.io, take, outcome, verdict, link, why);
    }

    fn reset(&mut self) -> Result<(), String> {
        self.robot.reset(&self.scene).map_err(|e| format!("the cell could not set the scene up: {e}"))
    }

    /// Every request the portal sent since the last step, in order.
    fn handle_requests(&mut self) -> Result<(), String> {
        loop {
            match self.io.requests.try_recv() {
                Ok(r) => self.on_request(r)?,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    let reason = "the link to the portal was lost".to_owned();
                    self.end_take(TakeOutcome::Interrupted, None, LinkStats::default(), &reason);
                    return Err(reason);
                }
            }
        }
        self.poll_pending()?;
        if self.take.as_ref().is_some_and(|t| t.started.elapsed().as_secs_f32() > MAX_TAKE_S) {
            self.end_take(TakeOutcome::Saved, None, LinkStats::default(), "the take reached its longest length");
            let _ = self.robot.reset(&self.scene);
        }
        Ok(())
    }

    fn on_request(&mut self, request: Request) -> Result<(), String> {
        match request {
            Request::Start { labels, seed, assist: None } => {
                self.cancel_pending("another take was started");
                self.start_take(labels, seed, None)?
            }
            Request::Start { labels, seed, assist: Some(assist) } => {
                // The running take is dropped now (a redo); the new one starts once its policy
                // is ready, the arm held by the operator meanwhile.
                self.cancel_pending("another take was started");
                self.end_take(TakeOutcome::Discarded, None, LinkStats::default(), "redo");
                let loaded = (self.io.load_policy)(assist.clone(), seed);
                self.pending = Some(Pending { labels, seed, assist, loaded });
            }
            Request::Stop { .. } | Request::Discard if self.pending.is_some() => {
                self.cancel_pending("stopped while the policy was loading: nothing was recorded");
            }
            Request::Stop { verdict, link } => {
                if let Some(conditions) = self.take.as_ref().map(|t| t.conditions.clone()) {
                    self.end_take(TakeOutcome::Saved, Some(&verdict), link, "");
                    // The next take starts from a fresh scene, as staff would reset a cell.
                    self.scene = EpisodeConditions { seed: conditions.seed.wrapping_add(1), ..conditions };
                    self.reset()?;
                }
            }
            Request::Discard => {
                if self.take.is_some() {
                    self.end_take(TakeOutcome::Discarded, None, LinkStats::default(), "");
                    self.reset()?;
                }
            }
            Request::EStop => {
                self.filter.disarm(HoldReason::Stopped);
                self.detail = "stopped: release the deadman to re-arm".into();
                if let Some(a) = self.assisting() {
                    a.pause("stopped: drive with the deadman, then release it to hand back");
                }
            }
            Request::Close { reason, link } => {
                self.cancel_pending(&reason);
                self.end_take(TakeOutcome::Interrupted, None, link, &reason);
                return Err(reason);
            }
        }
        Ok(())
    }

    fn assisting(&mut self) -> Option<&mut Assisting> {
        self.take.as_mut().and_then(|t| t.assist.as_mut())
    }

    /// An assisted take asked for and not started yet is dropped, and the console told why.
    fn cancel_pending(&mut self, why: &str) {
        if self.pending.take().is_some() {
            let _ = self.io.reports.send(SessionReport::Ended {
                take: self.takes + 1,
                outcome: TakeOutcome::Discarded,
                episode_id: None,
                detail: why.to_owned(),
            });
        }
    }

    /// Starts the assisted take whose policy has loaded, or says why it could not.
    fn poll_pending(&mut self) -> Result<(), String> {
        let Some(p) = &self.pending else { return Ok(()) };
        let loaded = match p.loaded.try_recv() {
            Err(TryRecvError::Empty) => return Ok(()),
            Ok(loaded) => loaded,
            Err(TryRecvError::Disconnected) => Err("its loading stopped".to_owned()),
        };
        let Pending { labels, seed, assist, .. } = self.pending.take().expect("checked above");
        match loaded {
            Ok(loaded) => self.start_take(labels, seed, Some((assist, loaded))),
            Err(why) => {
                let _ = self.io.reports.send(SessionReport::Ended {
                    take: self.takes + 1,
                    outcome: TakeOutcome::Failed,
                    episode_id: None,
                    detail: format!("{} could not drive: {why}", assist.name),
                });
                Ok(())
            }
        }
    }

    /// Starts a take with `labels`; starting again while a take runs is a redo: the running
    /// take is dropped.
    fn start_take(&mut self, labels: Labels, seed: u64, assist: Option<(Assist, Loaded)>) -> Result<(), String> {
        self.end_take(TakeOutcome::Discarded, None, LinkStats::default(), "redo");
        let failed = |take: u32, detail: String| SessionReport::Ended { take, outcome: TakeOutcome::Failed, episode_id: None, detail };
        self.scene = conditions_of(&labels, seed, &self.scene);
        if let Err(e) = self.robot.reset(&self.scene) {
            let _ = self.io.reports.send(failed(self.takes + 1, e.to_string()));
            self.scene = self.io.conditions.clone();
            if self.robot.reset(&self.scene).is_err() {
                return Err(format!("the cell could not set the scene up: {e}"));
            }
            return Ok(());
        }
        self.takes += 1;
        let id = uuid::Uuid::new_v4().to_string();
        let path = (self.io.draft_path)(&id);
        match EpisodeRecorder::create_with_chunk_size(&path, Some(TAKE_CHUNK_BYTES)) {
            Ok(rec) => {
                // What a salvage after a crash needs to catalogue the take (`upload.rs`).
                let base = take_metadata(&*self.robot, &self.io, &self.scene, self.takes, assist.as_ref().map(|a| &a.0));
                if let Err(e) = crate::upload::write_take_sidecar(&path, &base) {
                    tracing::warn!(error = %e, "the take's sidecar could not be written; a crash would lose the take");
                }
                self.take = Some(Take {
                    number: self.takes,
                    id,
                    path,
                    rec,
                    labels,
                    conditions: self.scene.clone(),
                    started: Instant::now(),
                    steps: 0,
                    frames: 0,
                    commands: 0,
                    last_seq: None,
                    holds: BTreeMap::new(),
                    clamped_steps: 0,
                    collision: None,
                    assist: assist.map(|(assist, loaded)| Assisting {
                        assist,
                        loaded,
                        turn: PolicyTurn::Drives,
                        proposed: None,
                        intervention_steps: 0,
                        policy_steps: 0,
                    }),
                });
                let _ = self.io.reports.send(SessionReport::Started { take: self.takes });
            }
            Err(e) => {
                let _ = self.io.reports.send(failed(self.takes, e.to_string()));
            }
        }
        Ok(())
    }

    /// One control step: observe, let the safety filter decide on the newest command, record
    /// it into the running take, move, and publish the state and a camera frame.
    fn tick(&mut self) -> Result<(), String> {
        let due = self.step.is_multiple_of(self.frame_every);
        let cameras = due && (!self.behind || self.skipped_frame);
        if due {
            self.skipped_frame = !cameras;
        }
        // A policy about to be queried sees the cameras whatever the stream's cadence.
        let query = self
            .take
            .as_ref()
            .and_then(|t| t.assist.as_ref())
            .is_some_and(|a| !matches!(a.turn, PolicyTurn::Ended(_)) && a.loaded.driver.needs_frames());
        let obs = self.robot.observe(cameras || query).map_err(|e| format!("the cell failed: {e}"))?;
        let now = Instant::now();
        let latest = *self.io.latest.lock().unwrap_or_else(|p| p.into_inner());
        let (decision, re_armed, intervention) = self.decide(now, latest.as_ref(), &obs);
        if re_armed {
            self.robot.acknowledge_stop();
            self.detail.clear();
        }
        self.record(&obs, latest.as_ref(), &decision, intervention, now);
        match self.robot.step(&decision.action) {
            Ok(()) => {}
            Err(RobotError::Stopped(stop)) => {
                self.filter.disarm(HoldReason::Collision);
                self.detail = format!("{}; release the deadman to re-arm", stop.detail);
                if let Some(t) = self.take.as_mut() {
                    if let Some(a) = t.assist.as_mut() {
                        a.pause("the cell stopped the arm: drive with the deadman, then release it to hand back");
                    }
                    t.collision.get_or_insert(stop.detail);
                }
            }
            Err(e) => return Err(format!("the cell failed: {e}")),
        }
        self.step += 1;
        self.record_reward();
        self.publish_state(latest.as_ref(), decision, intervention);
        self.publish_frame(&obs);
        Ok(())
    }

    /// Who drives this step and what the arm does: the operator's command through the safety
    /// filter, or in an assisted take the policy's action through the same limits while the
    /// operator holds no deadman (and the policy is not paused). The policy is asked every
    /// step whoever drives, so the console shows and the recording keeps what it would do.
    /// The third value: the operator drove an assisted take's step (an intervention).
    fn decide(&mut self, now: Instant, latest: Option<&Received>, obs: &crate::robot::Observation) -> (safety::Decision, bool, bool) {
        let Some(a) = self.take.as_mut().and_then(|t| t.assist.as_mut()) else {
            let (d, re_armed) = self.filter.decide(now, latest, &obs.joints, obs.gripper);
            return (d, re_armed, false);
        };
        a.proposed = None;
        if !matches!(a.turn, PolicyTurn::Ended(_)) {
            match a.loaded.driver.next_action(&mut *self.robot, obs) {
                Ok(Some(action)) => a.proposed = Some(action),
                Ok(None) => a.turn = PolicyTurn::Ended("the policy has finished".into()),
                Err(e) => a.turn = PolicyTurn::Ended(e.to_string()),
            }
        }
        let operator = latest.is_some_and(|r| r.command.deadman);
        let armed = !self.filter.is_disarmed();
        match &mut a.turn {
            // Driving with the deadman, then releasing it, hands back to the policy.
            PolicyTurn::Paused { drove, .. } if operator => *drove |= armed,
            PolicyTurn::Paused { drove: true, .. } if armed => a.turn = PolicyTurn::Drives,
            _ => {}
        }
        let policy = a.proposed.filter(|_| !operator && armed && matches!(a.turn, PolicyTurn::Drives));
        let Some(action) = policy else {
            a.intervention_steps += u64::from(operator);
            let (d, re_armed) = self.filter.decide(now, latest, &obs.joints, obs.gripper);
            return (d, re_armed, operator);
        };
        a.policy_steps += 1;
        (self.filter.follow(now, latest, &action, &obs.joints, obs.gripper), false, false)
    }

    /// Writes the step into the running take; a take that cannot be written fails.
    fn record(
        &mut self,
        obs: &crate::robot::Observation,
        latest: Option<&Received>,
        decision: &safety::Decision,
        intervention: bool,
        now: Instant,
    ) {
        let Some(t) = self.take.as_mut() else { return };
        let t_ns = t.started.elapsed().as_nanos() as u64;
        let recorded = (|| -> Result<(), RecordingError> {
            t.rec.joint_state(t_ns, &obs.joints, obs.gripper)?;
            // The video frame goes first, so a reader meets the video channel before the camera's.
            for (name, frame) in &obs.video {
                t.rec.video(t_ns, name, &crate::episode::rgbd(frame))?;
            }
            for (name, frame) in &obs.frames {
                t.rec.camera(t_ns, name, &crate::episode::rgbd(frame))?;
            }
            t.frames += u64::from(!obs.frames.is_empty());
            if let Some((latency, actions, remote)) = t.assist.as_mut().and_then(|a| a.loaded.driver.take_query()) {
                t.rec.policy_query(t_ns, latency, actions, remote.map(crate::episode::remote_query))?;
            }
            t.rec.action(t_ns, &decision.action.joints, decision.action.gripper)?;
            let policy =
                t.assist.as_ref().and_then(|a| a.proposed).map(|p| p.joints.iter().chain([&p.gripper]).map(|v| f64::from(*v)).collect());
            let c = latest.map(|r| r.command);
            t.rec.teleop_command(
                t_ns,
                TeleopCommand {
                    seq: c.map(|c| c.seq),
                    sent_ms: c.map(|c| c.sent_ms),
                    age_ms: latest.map(|r| now.saturating_duration_since(r.at).as_secs_f64() * 1e3),
                    linear: c.map(|c| c.linear).unwrap_or_default().map(finite),
                    angular: c.map(|c| c.angular).unwrap_or_default().map(finite),
                    gripper: finite(c.map(|c| c.gripper).unwrap_or_default()),
                    deadman: c.is_some_and(|c| c.deadman),
                    holding: decision.holding.map(|h| h.as_str().to_owned()),
                    clamped: decision.clamped.clone(),
                    intervention,
                    policy,
                    ..Default::default()
                },
            )
        })();
        if let Err(e) = recorded {
            self.fail_take(&e);
            return;
        }
        t.steps += 1;
        if let Some(why) = decision.holding {
            *t.holds.entry(why.as_str()).or_default() += 1;
        } else if (intervention || t.assist.is_none())
            && let Some(c) = latest
            && t.last_seq != Some(c.command.seq)
        {
            t.last_seq = Some(c.command.seq);
            t.commands += 1;
        }
        t.clamped_steps += u64::from(!decision.clamped.is_empty());
    }

    /// The reward so far after the step, into the running take, where the cell measures it.
    fn record_reward(&mut self) {
        let Some(g) = self.robot.reward_so_far() else { return };
        let Some(t) = self.take.as_mut() else { return };
        if let Err(e) = t.rec.reward(t.started.elapsed().as_nanos() as u64, g) {
            self.fail_take(&e);
        }
    }

    /// A take that cannot be written fails: its file is removed and the console told why.
    fn fail_take(&mut self, e: &RecordingError) {
        let Some(failed) = self.take.take() else { return };
        let _ = std::fs::remove_file(&failed.path);
        let _ = self.io.reports.send(SessionReport::Ended {
            take: failed.number,
            outcome: TakeOutcome::Failed,
            episode_id: None,
            detail: e.to_string(),
        });
    }

    /// The state the consoles see: where the arm is after the step, and why it holds.
    fn publish_state(&mut self, latest: Option<&Received>, decision: safety::Decision, intervention: bool) {
        let after = self.robot.observe(false).map(|o| (o.joints, o.gripper)).unwrap_or((decision.action.joints, decision.action.gripper));
        let (_, rot, pos) = portal_sim::kinematics::flange(&after.0).to_scale_rotation_translation();
        let holding = if self.filter.is_disarmed() { decision.holding.or(Some(HoldReason::Stopped)) } else { decision.holding };
        self.io.state.send_replace(Some(State {
            step: self.step,
            ack_seq: latest.map(|r| r.command.seq),
            echo_sent_ms: latest.map(|r| r.command.sent_ms).filter(|v| v.is_finite()),
            joints: after.0,
            gripper: after.1,
            ee_position: pos.to_array(),
            ee_orientation: rot.to_array(),
            holding,
            clamped: decision.clamped,
            recording: self.take.as_ref().map(|t| Recording {
                take: t.number,
                elapsed_s: t.started.elapsed().as_secs_f32(),
                labels: t.labels.clone(),
            }),
            detail: self.detail.clone(),
            view: self.view,
            assist: self
                .take
                .as_ref()
                .and_then(|t| Some(assist_state(t.assist.as_ref()?, intervention, t.steps, &after.0, self.robot.control_hz()))),
        }));
    }

    /// The video camera's frame (the first camera's on a cell without one), to the console's
    /// stream.
    fn publish_frame(&mut self, obs: &crate::robot::Observation) {
        let Some((name, frame)) = obs.video.first().or(obs.frames.first()) else { return };
        let camera = self.cameras.iter().position(|c| c == name).unwrap_or(0) as u8;
        self.stream.offer(camera, frame.width, frame.height, &frame.rgb);
    }
}

/// What the console shows of an assisted take: who drove the last step, why the policy waits,
/// and what it commands (the flange velocity its target implies, from where the arm is).
fn assist_state(a: &Assisting, intervention: bool, steps: u64, joints: &portal_sim::kinematics::Joints, hz: f32) -> AssistState {
    let at = |q: &portal_sim::kinematics::Joints| portal_sim::kinematics::flange(q).w_axis.truncate();
    let (linear, gripper) = match &a.proposed {
        Some(p) => (((at(&p.joints) - at(joints)) * hz).to_array().map(|v| if v.is_finite() { v } else { 0.0 }), p.gripper),
        None => ([0.0; 3], 0.0),
    };
    AssistState {
        policy: a.assist.name.clone(),
        intervention,
        paused: a.waits().map(str::to_owned),
        linear,
        gripper: if gripper.is_finite() { gripper.clamp(0.0, 1.0) } else { 0.0 },
        steps,
        intervention_steps: a.intervention_steps,
    }
}

fn conditions_of(labels: &Labels, seed: u64, current: &EpisodeConditions) -> EpisodeConditions {
    EpisodeConditions {
        task: labels.task.clone(),
        target: labels.target.clone(),
        material: labels.material.clone(),
        location: labels.location.clone(),
        seed,
        lighting_intensity: current.lighting_intensity,
        lighting_azimuth_deg: current.lighting_azimuth_deg,
    }
}

/// A take is written in chunks this large, so a worker killed mid-take loses at most the
/// unfinished one (a fraction of a second of camera frames); the rest is salvaged.
pub const TAKE_CHUNK_BYTES: u64 = 64 * 1024;

/// The operator camera's rate: enough for driving by eye, at half the cost of every step.
pub const OPERATOR_CAMERA_HZ: f32 = 15.0;

/// Steps between camera frames at control rate `hz`.
fn frame_every(hz: f32) -> u64 {
    (hz / OPERATOR_CAMERA_HZ).round().max(1.0) as u64
}

/// What a take's metadata holds from its start: its conditions, what produced it, who drove,
/// the console session and the take's number, the cameras and rates.
fn take_metadata<R: Robot + ?Sized>(
    robot: &R,
    io: &SessionIo,
    conditions: &EpisodeConditions,
    take: u32,
    assist: Option<&Assist>,
) -> EpisodeMetadata {
    use portal_protocol::EpisodeSource;
    let hz = robot.control_hz();
    let mut metadata: EpisodeMetadata = crate::episode::conditions_metadata(conditions).into_iter().collect();
    metadata.extend(crate::episode::produced_by(robot));
    if let Some(a) = assist {
        metadata.extend([(meta::POLICY, a.policy.id()), (meta::ASSIST_POLICY, a.name.clone())]);
    }
    let source = if assist.is_some() { EpisodeSource::Assisted } else { EpisodeSource::Teleop };
    metadata.extend([
        (meta::SOURCE, source.as_str().to_owned()),
        (meta::ACTOR, io.operator.clone()),
        (meta::ROBOT, io.robot_name.clone()),
        (meta::CAMERAS, robot.describe().cameras.join(",")),
        (meta::CONTROL_HZ, hz.to_string()),
        (meta::VIDEO_HZ, (hz / frame_every(hz) as f32).to_string()),
        (meta::TELEOP_SESSION, io.session_id.clone()),
        (meta::TAKE, take.to_string()),
    ]);
    metadata
}

/// Ends a take: kept ones are measured, written and reported for upload; discarded ones
/// are deleted. Either way the cell's episode is over.
fn end_take<R: Robot + ?Sized>(
    robot: &mut R,
    io: &SessionIo,
    take: Option<Take>,
    outcome: TakeOutcome,
    verdict: Option<&Verdict>,
    link: LinkStats,
    why: &str,
) {
    let Some(t) = take else { return };
    let measured = robot.finish();
    if outcome == TakeOutcome::Discarded {
        drop(t.rec);
        let _ = std::fs::remove_file(&t.path);
        crate::upload::remove_take_sidecar(&t.path);
        let _ = io.reports.send(SessionReport::Ended { take: t.number, outcome, episode_id: None, detail: why.to_owned() });
        return;
    }
    let written = (|| -> Result<(), String> {
        let measured = measured.map_err(|e| e.to_string())?;
        let mut rec = t.rec;
        let end = t.started.elapsed().as_nanos() as u64;
        let entered = verdict.and_then(|v| v.reward_g).filter(|g| g.is_finite() && *g >= 0.0);
        let reward = measured.reward_g.or(entered);
        if let Some(g) = reward {
            rec.reward(end, g).map_err(|e| e.to_string())?;
        }
        let success = verdict
            .and_then(|v| v.success)
            .or_else(|| measured.reward_g.map(|g| t.collision.is_none() && g > measured.success_threshold_g));
        let duration_s = t.started.elapsed().as_secs_f32();
        let opt = |v: Option<f32>| v.map(|v| format!("{v:.3}")).unwrap_or_default();
        let mut metadata = take_metadata(robot, io, &t.conditions, t.number, t.assist.as_ref().map(|a| &a.assist));
        if let Some(a) = &t.assist {
            metadata.extend([
                (meta::INTERVENTION_STEPS, a.intervention_steps.to_string()),
                (meta::POLICY_STEPS, a.policy_steps.to_string()),
                (meta::ASSIST_ENDED, if let PolicyTurn::Ended(why) = &a.turn { why.clone() } else { String::new() }),
            ]);
            metadata.extend(a.loaded.driver.query_metadata());
            metadata.extend(a.loaded.driver.remote_metadata());
            if let Some(sha) = &a.loaded.remote_metadata_sha256 {
                metadata.set(meta::REMOTE_METADATA_SHA256, sha.clone());
            }
        }
        metadata.extend([
            (meta::STEPS, t.steps.to_string()),
            (meta::FRAMES, t.frames.to_string()),
            (meta::DURATION_S, format!("{duration_s:.3}")),
            (meta::REWARD_G, opt(reward)),
            (meta::REWARD_MEASURED, measured.reward_g.is_some().to_string()),
            (meta::SUCCESS_THRESHOLD_G, measured.success_threshold_g.to_string()),
            (meta::SUCCESS, success.map(|s| s.to_string()).unwrap_or_default()),
            (meta::OUTCOME, outcome.as_str().to_owned()),
            (meta::END_REASON, why.to_owned()),
            (meta::NOTES, verdict.map(|v| v.notes.clone()).unwrap_or_default()),
            (meta::COMMANDS_APPLIED, t.commands.to_string()),
            (meta::STEPS_CLAMPED, t.clamped_steps.to_string()),
            (meta::RTT_P50_MS, opt(link.rtt_p50_ms)),
            (meta::RTT_P95_MS, opt(link.rtt_p95_ms)),
            (meta::RTT_P99_MS, opt(link.rtt_p99_ms)),
            (meta::RTT_SAMPLES, link.rtt_samples.to_string()),
            (meta::FRAMES_DROPPED, link.frames_dropped.to_string()),
            (meta::FRAMES_DELIVERED, link.frames_delivered.to_string()),
            (meta::COMMANDS_DROPPED, link.commands_dropped.to_string()),
            (meta::DEEPEST_CONTACT, measured.deepest_contact.clone().unwrap_or_default()),
            (meta::STRONGEST_CONTACT, measured.strongest_contact.clone().unwrap_or_default()),
            (meta::STOP_CAUSE, if t.collision.is_some() { "collision".into() } else { String::new() }),
            (meta::STOP_DETAIL, t.collision.clone().unwrap_or_default()),
        ]);
        for (reason, n) in &t.holds {
            metadata.set(meta::steps_held(reason), n.to_string());
        }
        rec.finish(metadata).map_err(|e| e.to_string())
    })();
    let report = match written {
        Ok(()) => SessionReport::Ended { take: t.number, outcome, episode_id: Some(t.id), detail: why.to_owned() },
        Err(e) => {
            let _ = std::fs::remove_file(&t.path);
            crate::upload::remove_take_sidecar(&t.path);
            SessionReport::Ended { take: t.number, outcome: TakeOutcome::Failed, episode_id: None, detail: e }
        }
    };
    let _ = io.reports.send(report);
}
