//! The connection to the portal: hello, heartbeats, commands, and reconnecting with backoff.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::{FutureExt, SinkExt, StreamExt};
use portal_protocol::worker::{self, Controller, EpisodeConditions, ServerMessage, TrialCause, TrialPolicy, WorkerMessage, close};
use rand::Rng;
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};

use crate::Robot;
use crate::episode::{self, Provenance};
use crate::unacked::Unacked;
use crate::upload::Uploader;

/// What every connection of one worker shares: the robot, its running jobs and the messages
/// they produce, which wait for a live connection.
struct Shared<R> {
    robot: Arc<Mutex<R>>,
    uploader: Uploader,
    jobs: Arc<AtomicUsize>,
    /// Jobs (episodes, trials) run one at a time, in the order they arrived: the cell is one
    /// robot. A job that arrives while another runs waits instead of being refused.
    job_lock: Arc<tokio::sync::Mutex<()>>,
    /// The stop flags of the jobs that arrived and have not ended (waiting or running).
    stops: Arc<Mutex<Vec<Arc<JobStop>>>>,
    outbox: mpsc::UnboundedSender<WorkerMessage>,
    /// Trial results no server has acknowledged yet.
    unacked: Arc<Unacked>,
    shutdown: watch::Receiver<bool>,
    teleop: Arc<TeleopSlot>,
    /// Starts each trial's policy in its own limited process.
    policies: Arc<portal_policy::Runner>,
}

/// How a job is told to stop: its trial's cancellation, or an admin's e-stop (which also skips
/// the self-check after it, since that moves the arm).
struct JobStop {
    trial_id: Option<i64>,
    cancelled: std::sync::atomic::AtomicBool,
    estopped: std::sync::atomic::AtomicBool,
}

impl JobStop {
    fn estopped(&self) -> bool {
        self.estopped.load(Ordering::SeqCst)
    }
}

/// Registers a job's stop flag from its arrival to its end.
struct JobGuard<'a> {
    stops: &'a Mutex<Vec<Arc<JobStop>>>,
    stop: Arc<JobStop>,
}

impl<'a> JobGuard<'a> {
    fn new(stops: &'a Mutex<Vec<Arc<JobStop>>>, trial_id: Option<i64>) -> Self {
        let stop = Arc::new(JobStop { trial_id, cancelled: Default::default(), estopped: Default::default() });
        stops.lock().unwrap_or_else(|p| p.into_inner()).push(stop.clone());
        JobGuard { stops, stop }
    }
}

impl Drop for JobGuard<'_> {
    fn drop(&mut self) {
        self.stops.lock().unwrap_or_else(|p| p.into_inner()).retain(|s| !Arc::ptr_eq(s, &self.stop));
    }
}

/// The teleop session of this cell, if one runs, and its latest state and frame.
struct TeleopSlot {
    state: watch::Sender<Option<portal_protocol::teleop::State>>,
    frame: watch::Sender<Option<Vec<u8>>>,
    active: Mutex<Option<ActiveSession>>,
    /// Sessions opened that wait for the cell (a job, or the session they replace, holds
    /// it). What their console sends meanwhile (a take started at once) is queued for them,
    /// never refused as a request to no session. Locked after `active`, never before.
    waiting: Mutex<Vec<ActiveSession>>,
}

struct ActiveSession {
    id: String,
    latest: Arc<Mutex<Option<crate::teleop::safety::Received>>>,
    requests: std::sync::mpsc::Sender<crate::teleop::Request>,
}

impl TeleopSlot {
    fn new() -> Self {
        TeleopSlot { state: watch::channel(None).0, frame: watch::channel(None).0, active: Mutex::new(None), waiting: Mutex::default() }
    }

    /// Session `id`, running or waiting for the cell.
    fn with_session<T>(&self, id: &str, f: impl FnOnce(&ActiveSession) -> T) -> Option<T> {
        let active = self.active.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(a) = active.as_ref().filter(|a| a.id == id) {
            return Some(f(a));
        }
        let waiting = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
        waiting.iter().find(|a| a.id == id).map(f)
    }

    /// A session opened: its requests queue until it runs. Returns where they queue.
    fn open(&self, id: &str) -> (std::sync::mpsc::Receiver<crate::teleop::Request>, Arc<Mutex<Option<crate::teleop::safety::Received>>>) {
        let (requests, requests_rx) = std::sync::mpsc::channel();
        let latest = Arc::new(Mutex::new(None));
        let session = ActiveSession { id: id.to_owned(), latest: latest.clone(), requests };
        self.waiting.lock().unwrap_or_else(|p| p.into_inner()).push(session);
        (requests_rx, latest)
    }

    /// Session `id` has the cell now (`run`), or gave up waiting for it.
    fn leave_waiting(&self, id: &str, run: bool) {
        let mut active = self.active.lock().unwrap_or_else(|p| p.into_inner());
        let mut waiting = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
        let Some(i) = waiting.iter().position(|a| a.id == id) else { return };
        let session = waiting.remove(i);
        if run {
            *active = Some(session);
        }
    }

    fn active_id(&self) -> Option<String> {
        self.active.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|a| a.id.clone())
    }

    /// Passes a request to the session `id`; `false` when no such session runs.
    fn request(&self, id: &str, r: crate::teleop::Request) -> bool {
        self.with_session(id, |a| a.requests.send(r).is_ok()).unwrap_or(false)
    }

    /// Keeps the newest command of session `id` (`safety::Received::keep_newer`).
    fn command(&self, id: &str, c: portal_protocol::teleop::OperatorCommand) {
        self.with_session(id, |a| {
            let mut latest = a.latest.lock().unwrap_or_else(|p| p.into_inner());
            crate::teleop::safety::Received::keep_newer(&mut latest, c, std::time::Instant::now());
        });
    }

    /// Holds every session, running or waiting (an admin's e-stop), as its stop button does.
    fn estop_all(&self) {
        self.each_session(|a| {
            let _ = a.requests.send(crate::teleop::Request::EStop);
        });
    }

    /// Every session, running or waiting for the cell.
    fn each_session(&self, mut f: impl FnMut(&ActiveSession)) {
        let active = self.active.lock().unwrap_or_else(|p| p.into_inner());
        active.iter().for_each(&mut f);
        self.waiting.lock().unwrap_or_else(|p| p.into_inner()).iter().for_each(f);
    }

    /// Ends every session, running or waiting (the portal link was lost).
    fn close_all(&self, reason: &str) {
        self.each_session(|a| {
            let _ = a.requests.send(crate::teleop::Request::Close { reason: reason.into(), link: Default::default() });
        });
    }

    /// Ends the session that runs (a newer session replaces it): its take is kept as
    /// interrupted. `true` when a session was running.
    fn close_active(&self, reason: &str) -> bool {
        match self.active.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            Some(a) => {
                let _ = a.requests.send(crate::teleop::Request::Close { reason: reason.into(), link: Default::default() });
                true
            }
            None => false,
        }
    }
}

impl<R> Clone for Shared<R> {
    fn clone(&self) -> Self {
        Shared {
            robot: self.robot.clone(),
            uploader: self.uploader.clone(),
            jobs: self.jobs.clone(),
            job_lock: self.job_lock.clone(),
            stops: self.stops.clone(),
            outbox: self.outbox.clone(),
            unacked: self.unacked.clone(),
            shutdown: self.shutdown.clone(),
            teleop: self.teleop.clone(),
            policies: self.policies.clone(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// The portal's base URLs, e.g. `http://127.0.0.1:8080`: the first is tried first, and a
    /// lost or failed connection moves on to the next (servers of one portal behind no load
    /// balancer, or a second route to it).
    pub servers: Vec<String>,
    pub token: String,
    /// Longest wait between reconnection (and upload) attempts.
    pub max_backoff: Duration,
    /// Where recordings wait until the portal has confirmed their upload.
    pub spool_dir: PathBuf,
    /// How trial policies run: in a child process of this executable, under these limits.
    pub policies: portal_policy::Runner,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("bad server URL: {0}")]
    BadUrl(String),
    #[error("the spool directory: {0}")]
    Spool(std::io::Error),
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
    let urls = config.servers.iter().map(|s| worker_url(s)).collect::<Result<Vec<_>, _>>()?;
    let first = config.servers.first().ok_or_else(|| RunError::BadUrl("no server given".into()))?;
    let uploader = Uploader::new(first, &config.token, config.spool_dir.clone(), config.max_backoff).map_err(RunError::Spool)?;
    let mut current = 0;
    let (outbox, mut outgoing) = mpsc::unbounded_channel();
    let shared = Shared {
        robot: Arc::new(Mutex::new(robot)),
        uploader,
        jobs: Arc::default(),
        job_lock: Arc::default(),
        stops: Arc::default(),
        outbox,
        unacked: Arc::default(),
        shutdown: shutdown.clone(),
        teleop: Arc::new(TeleopSlot::new()),
        policies: Arc::new(config.policies.clone()),
    };
    tokio::spawn(upload_leftovers(shared.clone()));
    let mut backoff = Duration::from_millis(250);
    let mut checked_once = false;
    let mut unsent = None;
    loop {
        if *shutdown.borrow() {
            return Ok(());
        }
        let mut welcomed = false;
        let mut link = RunState { checked_once: &mut checked_once, welcomed: &mut welcomed, outgoing: &mut outgoing, unsent: &mut unsent };
        let ended = session(&urls[current], &config.servers[current], &config.token, &shared, &mut shutdown, &mut link).await;
        // Safety: no console can reach the cell without the portal link.
        shared.teleop.close_all("the link to the portal was lost");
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
                // The next server (the same one when there is only one).
                current = (current + 1) % urls.len();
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

/// Recordings still in the spool from an earlier run (no one is waiting for their answer).
async fn upload_leftovers<R: Robot>(shared: Shared<R>) {
    let mut shutdown = shared.shutdown.clone();
    for id in shared.uploader.pending() {
        if let Err(e) = shared.uploader.upload(&id, &mut shutdown).await {
            tracing::warn!(episode = %id, error = %e, "a spooled recording was not uploaded");
            if matches!(e, crate::upload::UploadError::Shutdown | crate::upload::UploadError::Unauthorized(_)) {
                return;
            }
        }
    }
}

/// Runs an episode, uploads it and checks the cell afterwards (TriFinger: a self-check between
/// jobs); the answers go out through the outbox.
async fn episode_job<R: Robot>(
    shared: Shared<R>,
    request_id: u64,
    controller: Controller,
    conditions: EpisodeConditions,
    robot_name: String,
) {
    let guard = JobGuard::new(&shared.stops, None);
    let stop = guard.stop.clone();
    let _turn = shared.job_lock.clone().lock_owned().await;
    if stop.estopped() {
        let _ = shared.outbox.send(WorkerMessage::EpisodeFailed { request_id, error: "the cell was e-stopped".into() });
        job_done(&shared);
        return;
    }
    let robot = shared.robot.clone();
    let named = (robot.clone(), conditions.clone());
    let id = match tokio::task::spawn_blocking(move || {
        let robot = named.0.lock().unwrap_or_else(|p| p.into_inner());
        episode::recording_id(&*robot, controller, &named.1)
    })
    .await
    {
        Ok(id) => id,
        Err(e) => {
            let _ = shared.outbox.send(WorkerMessage::EpisodeFailed { request_id, error: format!("the cell could not be asked: {e}") });
            job_done(&shared);
            return;
        }
    };
    let draft = shared.uploader.draft_path(&id);
    let provenance = Provenance {
        robot: robot_name,
        actor: actor_name(controller).into(),
        extra: vec![(portal_recording::metadata::POLICY.into(), format!("builtin:{}", controller.as_str()))],
    };
    let halt = stop.clone();
    let ran = tokio::task::spawn_blocking(move || {
        let mut robot = robot.lock().unwrap_or_else(|p| p.into_inner());
        let mut driver = episode::Driver::builtin(controller, conditions.seed);
        episode::run_with(&mut *robot, &mut driver, &conditions, &provenance, &draft, Some(&halt.cancelled))
    })
    .await;
    let answer = match ran {
        Ok(Ok(outcome)) => match shared.uploader.publish(&id, &mut shared.shutdown.clone()).await {
            Ok(_) => WorkerMessage::EpisodeRecorded { request_id, episode_id: id, reward_g: outcome.reward_g, success: outcome.success },
            Err(error) => WorkerMessage::EpisodeFailed { request_id, error },
        },
        Ok(Err(e)) => {
            shared.uploader.discard(&id);
            WorkerMessage::EpisodeFailed { request_id, error: e.to_string() }
        }
        Err(e) => {
            shared.uploader.discard(&id);
            WorkerMessage::EpisodeFailed { request_id, error: format!("the episode crashed: {e}") }
        }
    };
    let _ = shared.outbox.send(answer);
    if stop.estopped() {
        // Nothing moves the arm after an e-stop, the self-check neither.
        job_done(&shared);
    } else {
        end_job(&shared).await;
    }
    drop(guard);
}

/// The driver of `policy`, whose package (if it has one) is fetched to `pkg` already: a
/// built-in controller (`seed` makes the random one repeatable), an ONNX policy in its
/// limited child process, or a session with a remote policy (with its metadata's SHA-256).
/// Blocks: run it on a blocking thread.
fn start_driver(
    policies: &portal_policy::Runner,
    handle: tokio::runtime::Handle,
    uploader: &Uploader,
    policy: TrialPolicy,
    pkg: &std::path::Path,
    seed: u64,
) -> Result<(episode::Driver, Option<String>), episode::EpisodeError> {
    Ok(match policy {
        TrialPolicy::Builtin { controller } => (episode::Driver::builtin(controller, seed), None),
        // The policy is untrusted: it runs in a limited child, and whatever it does there (over
        // memory, over time, a crash) is its failure, not the cell's.
        TrialPolicy::Package { .. } => match policies.start(pkg) {
            Ok(p) => (episode::Driver::Policy(Box::new(episode::PolicyDriver::new(Box::new(p)))), None),
            Err(portal_policy::Failure::Policy(e)) => return Err(episode::EpisodeError::PolicyLoad(e)),
            Err(portal_policy::Failure::Host(e)) => return Err(episode::EpisodeError::Robot(crate::robot::RobotError::Fault(e))),
        },
        // Nothing untrusted runs here, but every byte from the network is hostile
        // (`portal_remote`).
        TrialPolicy::Remote { api_key, query_timeout_ms, allow_private, relay, .. } => {
            let relay = relay.map(|path| uploader.socket_url(&path));
            let remote = remote_policy(handle, pkg, api_key, query_timeout_ms, allow_private, relay)?;
            let sha = remote.session().metadata_sha256.clone();
            (episode::Driver::Policy(Box::new(episode::PolicyDriver::new(Box::new(remote)))), Some(sha))
        }
    })
}

/// Loads an assisted take's policy beside the session: fetches its package (checked against
/// its SHA-256), then starts it on a blocking thread. Every failure is said as a sentence.
async fn load_assist(
    uploader: Uploader,
    policies: Arc<portal_policy::Runner>,
    assist: portal_protocol::teleop::Assist,
    seed: u64,
) -> Result<crate::teleop::Loaded, String> {
    let pkg = match &assist.policy {
        TrialPolicy::Package { url, sha256 } | TrialPolicy::Remote { url, sha256, .. } => {
            let pkg = uploader.draft_path(&format!("assist-{}-package", uuid::Uuid::new_v4()));
            uploader.download(url, &pkg, sha256).await.map_err(|e| format!("its package could not be fetched: {e}"))?;
            Some(pkg)
        }
        TrialPolicy::Builtin { .. } => None,
    };
    let handle = tokio::runtime::Handle::current();
    let at = pkg.clone().unwrap_or_default();
    let started = tokio::task::spawn_blocking(move || start_driver(&policies, handle, &uploader, assist.policy, &at, seed)).await;
    let why = match started {
        Ok(Ok((driver, remote_metadata_sha256))) => return Ok(crate::teleop::Loaded { driver, package: pkg, remote_metadata_sha256 }),
        Ok(Err(e)) => e.to_string(),
        Err(e) => format!("starting it crashed: {e}"),
    };
    let _ = pkg.map(std::fs::remove_file);
    Err(why)
}

/// Connects to the remote policy the package at `pkg` names, for one trial.
fn remote_policy(
    handle: tokio::runtime::Handle,
    pkg: &std::path::Path,
    api_key: Option<String>,
    query_timeout_ms: u64,
    allow_private: bool,
    relay: Option<(String, String)>,
) -> Result<portal_remote::Remote, episode::EpisodeError> {
    use episode::EpisodeError;
    let host = |e: String| EpisodeError::Robot(crate::robot::RobotError::Fault(e));
    let file = std::fs::File::open(pkg).map_err(|e| host(format!("reading the policy package: {e}")))?;
    let manifest = match portal_policy::package::read_any(file, 1 << 20).map_err(host)? {
        portal_policy::Contents::Remote(m) => m,
        portal_policy::Contents::Onnx(_) => return Err(host("the portal sent an ONNX package as a remote policy".into())),
    };
    let options = portal_remote::remote::Options {
        api_key,
        allow_private,
        limits: portal_remote::Limits::default(),
        query_timeout: std::time::Duration::from_millis(query_timeout_ms.max(1)),
    };
    let connected = match relay {
        // The owner's agent, through this cell's portal.
        Some((url, token)) => portal_remote::Remote::relayed(handle, manifest, &url, &token, &options),
        None => {
            let url = manifest.remote.url.clone().ok_or_else(|| host("the remote policy has no url".into()))?;
            portal_remote::Remote::connect(handle, manifest, &url, &options)
        }
    };
    connected.map_err(|e| match e {
        portal_remote::Error::Unreachable(why) => EpisodeError::Unreachable(why),
        // It answered, but not as a policy: the policy's failure, before any step.
        other => EpisodeError::PolicyLoad(other.to_string()),
    })
}

/// Every job ends with a self-check (TriFinger: between jobs) and frees the cell.
async fn end_job<R: Robot>(shared: &Shared<R>) {
    let report = self_check(&shared.robot, None).await;
    let _ = shared.outbox.send(report);
    job_done(shared);
}

/// Ends a job and tells the portal at once that the cell is free again, so the next job need
/// not wait for the next heartbeat; with a result still unacknowledged the cell stays busy (the
/// acknowledgement frees it), so the portal keeps the trial's lease alive meanwhile.
fn job_done<R>(shared: &Shared<R>) {
    if shared.jobs.fetch_sub(1, Ordering::SeqCst) == 1 && shared.unacked.is_empty() {
        let _ = shared.outbox.send(WorkerMessage::Heartbeat { seq: 0, busy: false });
    }
}

/// Busy while a job runs or a trial's result waits for its acknowledgement.
fn busy<R>(shared: &Shared<R>) -> bool {
    shared.jobs.load(Ordering::SeqCst) > 0 || !shared.unacked.is_empty()
}

/// A trial as `run_trial` hands it over.
struct TrialJob {
    trial_id: i64,
    lease_id: String,
    submission_id: i64,
    policy: TrialPolicy,
    conditions: EpisodeConditions,
    grid_version: u32,
}

/// Runs one leased trial: fetch the package, run the policy, upload the recording, report.
async fn trial_job<R: Robot>(shared: Shared<R>, job: TrialJob, robot_name: String) {
    use portal_protocol::worker::TrialReport;
    let TrialJob { trial_id, lease_id, submission_id, policy, conditions, grid_version } = job;
    let guard = JobGuard::new(&shared.stops, Some(trial_id));
    let stop = guard.stop.clone();
    let _turn = shared.job_lock.clone().lock_owned().await;
    if stop.cancelled.load(Ordering::SeqCst) {
        job_done(&shared);
        return;
    }
    let id = uuid::Uuid::new_v4().to_string();
    let package = shared.uploader.draft_path(&format!("trial-{trial_id}-package"));
    let fetched = match &policy {
        TrialPolicy::Package { url, sha256 } | TrialPolicy::Remote { url, sha256, .. } => {
            shared.uploader.download(url, &package, sha256).await.map(|_| ())
        }
        TrialPolicy::Builtin { .. } => Ok(()),
    };
    let report = match fetched {
        Err(e) => TrialReport::RobotFault { error: e },
        Ok(()) => {
            let (robot, draft, pkg) = (shared.robot.clone(), shared.uploader.draft_path(&id), package.clone());
            let provenance = Provenance {
                robot: robot_name,
                actor: format!("submission #{submission_id}"),
                extra: vec![
                    (portal_recording::metadata::TRIAL_ID.into(), trial_id.to_string()),
                    (portal_recording::metadata::SUBMISSION_ID.into(), submission_id.to_string()),
                    (portal_recording::metadata::POLICY.into(), policy.id()),
                    (portal_recording::metadata::GRID_VERSION.into(), grid_version.to_string()),
                ],
            };
            let (halt, policies) = (stop.clone(), shared.policies.clone());
            let (handle, mut provenance, uploader) = (tokio::runtime::Handle::current(), provenance, shared.uploader.clone());
            let ran = tokio::task::spawn_blocking(move || {
                let (mut driver, remote_metadata) = start_driver(&policies, handle, &uploader, policy, &pkg, conditions.seed)?;
                if let Some(sha) = remote_metadata {
                    provenance.extra.push((portal_recording::metadata::REMOTE_METADATA_SHA256.into(), sha));
                }
                let mut robot = robot.lock().unwrap_or_else(|p| p.into_inner());
                robot.set_video(true);
                let outcome = episode::run_with(&mut *robot, &mut driver, &conditions, &provenance, &draft, Some(&halt.cancelled));
                robot.set_video(false);
                Ok((outcome?, driver.mean_latency_ms()))
            })
            .await;
            let _ = std::fs::remove_file(&package);
            match ran {
                Ok(Ok((outcome, latency))) => match shared.uploader.publish(&id, &mut shared.shutdown.clone()).await {
                    Err(error) => TrialReport::RobotFault { error },
                    Ok(_) => trial_report(id, outcome, latency),
                },
                Ok(Err(e)) => {
                    shared.uploader.discard(&id);
                    match e {
                        episode::EpisodeError::PolicyLoad(error) => {
                            TrialReport::PolicyFailed { error, episode_id: None, cause: Some(TrialCause::PolicyError), loading: true }
                        }
                        episode::EpisodeError::Unreachable(error) => TrialReport::PolicyUnreachable { error },
                        other => TrialReport::RobotFault { error: other.to_string() },
                    }
                }
                Err(e) => {
                    shared.uploader.discard(&id);
                    TrialReport::RobotFault { error: format!("the trial crashed: {e}") }
                }
            }
        }
    };
    // An e-stopped trial ends there: no result (the portal ended it), and no self-check, which
    // would move the arm.
    if stop.estopped() {
        job_done(&shared);
        return;
    }
    // A cell that fails its self-check right after a trial may have been broken during it: the
    // trial is void (re-queued on a healthy cell), whatever the policy seemed to do. The check
    // goes first, so the portal quarantines the cell before it hears of the trial.
    let check = self_check(&shared.robot, None).await;
    let broken = matches!(&check, WorkerMessage::SelfCheck { passed: false, .. });
    let _ = shared.outbox.send(check);
    let report = match report {
        TrialReport::RobotFault { .. } | TrialReport::PolicyUnreachable { .. } => report,
        other if broken => TrialReport::RobotFault { error: format!("{}; the self-check after the trial failed", describe(&other)) },
        other => other,
    };
    if !stop.cancelled.load(Ordering::SeqCst) {
        let _ = shared.outbox.send(shared.unacked.keep(trial_id, lease_id, report, std::time::Instant::now()));
    }
    job_done(&shared);
}

/// The report of an episode that ran and whose recording is uploaded as `id`: finished, or
/// the policy's failure (its error, or physics it drove into a blow-up), the recording its
/// evidence either way.
fn trial_report(id: String, outcome: episode::EpisodeOutcome, latency: Option<f64>) -> portal_protocol::worker::TrialReport {
    use portal_protocol::worker::TrialReport;
    if let Some(error) = outcome.policy_error {
        return TrialReport::PolicyFailed { error, episode_id: Some(id), cause: Some(TrialCause::PolicyError), loading: false };
    }
    match outcome.stop {
        Some(stop) if stop.cause == TrialCause::UnstablePhysics => {
            TrialReport::PolicyFailed { error: stop.detail, episode_id: Some(id), cause: Some(TrialCause::UnstablePhysics), loading: false }
        }
        stop => TrialReport::Finished {
            episode_id: id,
            reward_g: outcome.reward_g,
            success: outcome.success,
            duration_ms: (outcome.duration_s * 1000.0) as u64,
            inference_ms: latency.map(|ms| ms as f32),
            stop,
        },
    }
}

/// What a report said, for the robot fault that voids it.
fn describe(report: &portal_protocol::worker::TrialReport) -> String {
    use portal_protocol::worker::TrialReport;
    match report {
        TrialReport::Finished { stop: Some(s), .. } => format!("the trial stopped: {}", s.detail),
        TrialReport::Finished { .. } => "the trial ran".into(),
        TrialReport::PolicyFailed { error, .. } => error.clone(),
        TrialReport::RobotFault { error } | TrialReport::PolicyUnreachable { error } => error.clone(),
    }
}

fn actor_name(controller: Controller) -> &'static str {
    match controller {
        Controller::Expert => "scripted-expert",
        Controller::Zero => "zero-action",
        Controller::Random => "random-action",
    }
}

async fn self_check<R: Robot>(robot: &Arc<Mutex<R>>, request_id: Option<u64>) -> WorkerMessage {
    let robot = robot.clone();
    let checks = tokio::task::spawn_blocking(move || robot.lock().unwrap_or_else(|p| p.into_inner()).self_check())
        .await
        .unwrap_or_else(|e| vec![worker::CheckOutcome { name: "self-check".into(), passed: false, detail: format!("crashed: {e}") }]);
    let passed = checks.iter().all(|c| c.passed);
    WorkerMessage::SelfCheck { request_id, passed, checks }
}

/// Per-run state a connection reads and updates.
struct RunState<'a> {
    checked_once: &'a mut bool,
    welcomed: &'a mut bool,
    outgoing: &'a mut mpsc::UnboundedReceiver<WorkerMessage>,
    /// A job's answer whose send failed; it goes first on the next connection.
    unsent: &'a mut Option<WorkerMessage>,
}

async fn session<R: Robot>(
    url: &str,
    server: &str,
    token: &str,
    shared: &Shared<R>,
    shutdown: &mut watch::Receiver<bool>,
    link: &mut RunState<'_>,
) -> Ended {
    let robot = &shared.robot;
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
    // Nagle's algorithm would hold small state messages back until the last one is acknowledged
    // (40 ms with delayed ACKs): teleop round trips need every message sent at once.
    let mut ws = match tokio_tungstenite::connect_async_with_config(req, Some(ws_config()), true).await {
        Ok((ws, _)) => ws,
        Err(tungstenite::Error::Http(res)) if res.status() == 401 => {
            return Ended::Fatal("the robot token was refused (unknown or revoked)".into());
        }
        Err(e) => return Ended::Retry(format!("connecting: {e}")),
    };
    let d = robot.lock().unwrap_or_else(|p| p.into_inner()).describe();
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
    let (interval, robot_name) = match ws.next().await {
        Some(Ok(Message::Text(t))) => match ServerMessage::decode(&t) {
            Ok(ServerMessage::Welcome { heartbeat_interval_ms, robot_id, name }) => {
                tracing::info!(robot_id, %name, %server, "connected to the portal");
                *link.welcomed = true;
                shared.uploader.use_server(server);
                (Duration::from_millis(heartbeat_interval_ms.max(50)), name)
            }
            other => return Ended::Retry(format!("expected welcome, got {other:?}")),
        },
        Some(Ok(Message::Close(frame))) => return closed(frame),
        other => return Ended::Retry(format!("expected welcome, got {other:?}")),
    };
    // A fresh cell checks itself once before taking work.
    if !*link.checked_once {
        *link.checked_once = true;
        spawn_self_check(shared, None);
    }
    // Results no server acknowledged go first (the last server may have died with them), then
    // whatever failed to send; a trial result among those is one of the kept ones.
    let unsent = link.unsent.take().filter(|m| !matches!(m, WorkerMessage::TrialResult { .. }));
    for m in shared.unacked.all(std::time::Instant::now()).into_iter().chain(unsent) {
        if ws.send(Message::text(m.encode())).await.is_err() {
            if !matches!(m, WorkerMessage::TrialResult { .. }) {
                *link.unsent = Some(m);
            }
            return Ended::Retry("connection lost".into());
        }
    }
    let mut seq = 0u64;
    let mut tick = tokio::time::interval(interval);
    let mut states = shared.teleop.state.subscribe();
    let mut frames = shared.teleop.frame.subscribe();
    loop {
        tokio::select! {
            Ok(()) = states.changed() => {
                let state = states.borrow_and_update().clone();
                if let (Some(state), Some(session_id)) = (state, shared.teleop.active_id()) {
                    let m = WorkerMessage::Teleop { session_id, report: portal_protocol::teleop::WorkerReport::State(Box::new(state)) };
                    if ws.send(Message::text(m.encode())).await.is_err() {
                        return Ended::Retry("connection lost".into());
                    }
                }
            }
            Ok(()) = frames.changed() => {
                let frame = frames.borrow_and_update().clone();
                if let Some(frame) = frame
                    && ws.send(Message::binary(frame)).await.is_err()
                {
                    return Ended::Retry("connection lost".into());
                }
            }
            _ = tick.tick() => {
                seq += 1;
                let hb = WorkerMessage::Heartbeat { seq, busy: busy(shared) };
                for m in std::iter::once(hb).chain(shared.unacked.due(std::time::Instant::now())) {
                    if ws.send(Message::text(m.encode())).await.is_err() {
                        return Ended::Retry("connection lost".into());
                    }
                }
            }
            msg = ws.next() => match msg {
                Some(Ok(Message::Text(t))) => match ServerMessage::decode(&t) {
                    Ok(ServerMessage::RunSelfCheck { request_id }) => spawn_self_check(shared, Some(request_id)),
                    Ok(ServerMessage::RunTrial { trial_id, lease_id, submission_id, policy, conditions, grid_version }) => {
                        shared.jobs.fetch_add(1, Ordering::SeqCst);
                        let job = TrialJob { trial_id, lease_id, submission_id, policy, conditions, grid_version };
                        tokio::spawn(trial_job(shared.clone(), job, robot_name.clone()));
                    }
                    Ok(ServerMessage::ResultAck { trial_id, lease_id }) => {
                        // The last thing keeping the cell busy: say it is free at once.
                        if shared.unacked.acknowledged(trial_id, &lease_id) && !busy(shared) {
                            seq += 1;
                            if ws.send(Message::text(WorkerMessage::Heartbeat { seq, busy: false }.encode())).await.is_err() {
                                return Ended::Retry("connection lost".into());
                            }
                        }
                    }
                    Ok(ServerMessage::CancelTrial { trial_id }) => {
                        for stop in shared.stops.lock().unwrap_or_else(|p| p.into_inner()).iter().filter(|s| s.trial_id == Some(trial_id)) {
                            stop.cancelled.store(true, Ordering::SeqCst);
                        }
                    }
                    Ok(ServerMessage::EStop { reason }) => estop(shared, &reason),
                    Ok(ServerMessage::RecordEpisode { request_id, controller, conditions }) => {
                        shared.jobs.fetch_add(1, Ordering::SeqCst);
                        tokio::spawn(episode_job(shared.clone(), request_id, controller, conditions, robot_name.clone()));
                    }
                    Ok(ServerMessage::Teleop { session_id, request }) => teleop_request(shared, session_id, request, &robot_name),
                    Ok(other) => tracing::warn!(?other, "unexpected message from the portal"),
                    Err(e) => tracing::warn!(error = %e, "undecodable message from the portal"),
                },
                Some(Ok(Message::Close(frame))) => return closed(frame),
                Some(Ok(_)) => {}
                Some(Err(e)) => return Ended::Retry(format!("connection error: {e}")),
                None => return Ended::Retry("connection closed".into()),
            },
            Some(m) = link.outgoing.recv() => {
                // A result acknowledged before its queued copy went out need not go again.
                if let WorkerMessage::TrialResult { trial_id, lease_id, .. } = &m
                    && !shared.unacked.contains(*trial_id, lease_id)
                {
                    continue;
                }
                if ws.send(Message::text(m.encode())).await.is_err() {
                    *link.unsent = Some(m);
                    return Ended::Retry("connection lost".into());
                }
            }
            _ = shutdown.changed() => {
                let _ = ws.close(None).await;
                return Ended::Shutdown;
            }
        }
    }
}

/// An admin's e-stop: every job that arrived stops where it is (a running episode ends at its
/// next control step), with no self-check after, and a console session holds.
fn estop<R>(shared: &Shared<R>, reason: &str) {
    tracing::warn!(%reason, "e-stop");
    for stop in shared.stops.lock().unwrap_or_else(|p| p.into_inner()).iter() {
        stop.estopped.store(true, Ordering::SeqCst);
        stop.cancelled.store(true, Ordering::SeqCst);
    }
    shared.teleop.estop_all();
}

/// Routes a teleop request: `open` starts a session job, the rest go to the running session.
fn teleop_request<R: Robot>(shared: &Shared<R>, session_id: String, request: portal_protocol::teleop::WorkerRequest, robot_name: &str) {
    use crate::teleop::Request;
    use portal_protocol::teleop::{WorkerReport, WorkerRequest as W};
    let r = match request {
        W::Open { operator, conditions, first_take } => {
            shared.jobs.fetch_add(1, Ordering::SeqCst);
            let (requests, latest) = shared.teleop.open(&session_id);
            let opening = TeleopOpening { operator, conditions, first_take, robot_name: robot_name.to_owned(), requests, latest };
            tokio::spawn(teleop_job(shared.clone(), session_id, opening));
            return;
        }
        W::Command(c) => return shared.teleop.command(&session_id, c),
        W::StartEpisode { labels, seed, assist } => Request::Start { labels, seed, assist },
        W::StopEpisode { verdict, link } => Request::Stop { verdict, link },
        W::DiscardEpisode {} => Request::Discard,
        W::Stop {} => Request::EStop,
        W::Close { reason, link } => Request::Close { reason, link },
    };
    if !shared.teleop.request(&session_id, r) {
        let report = WorkerReport::Closed { reason: "no such teleop session runs on this cell".into() };
        let _ = shared.outbox.send(WorkerMessage::Teleop { session_id, report });
    }
}

/// How long a console session waits for a cell busy with another job before it gives up...
const BUSY_CELL_WAIT: Duration = Duration::from_secs(5);
/// ...and for the console session it replaces to keep its take and self-check the arm.
const REPLACED_SESSION_WAIT: Duration = Duration::from_secs(60);

/// What a console session opens with.
struct TeleopOpening {
    operator: String,
    conditions: EpisodeConditions,
    first_take: u32,
    robot_name: String,
    /// Where the session's requests and commands queue from the moment it opened.
    requests: std::sync::mpsc::Receiver<crate::teleop::Request>,
    latest: Arc<Mutex<Option<crate::teleop::safety::Received>>>,
}

/// One console session: takes the cell (after any session it replaces), runs the session
/// loop on a blocking thread, uploads the takes it keeps and reports them in order.
async fn teleop_job<R: Robot>(shared: Shared<R>, session_id: String, opening: TeleopOpening) {
    let TeleopOpening { operator, conditions, first_take, robot_name, requests: requests_rx, latest } = opening;
    use crate::teleop::{SessionIo, SessionReport};
    use portal_protocol::teleop::{TakeOutcome, WorkerReport};
    let report = |report: WorkerReport| {
        let _ = shared.outbox.send(WorkerMessage::Teleop { session_id: session_id.clone(), report });
    };
    // A newer session replaces an older one; a trial in progress keeps the cell. The session
    // replaced first keeps its take (encoded and uploaded) and self-checks the arm, which takes
    // longer than a console should wait for a trial it cannot interrupt.
    let replacing = shared.teleop.close_active("another console session took the cell");
    let wait = if replacing { REPLACED_SESSION_WAIT } else { BUSY_CELL_WAIT };
    let turn = match tokio::time::timeout(wait, shared.job_lock.clone().lock_owned()).await {
        Ok(turn) => turn,
        Err(_) => {
            shared.teleop.leave_waiting(&session_id, false);
            report(WorkerReport::Closed { reason: "the cell is busy with another job".into() });
            job_done(&shared);
            return;
        }
    };
    shared.teleop.leave_waiting(&session_id, true);
    let (reports, mut reports_rx) = mpsc::unbounded_channel();
    let uploader = shared.uploader.clone();
    let io = SessionIo {
        session_id: session_id.clone(),
        operator,
        robot_name,
        conditions,
        first_take,
        latest,
        requests: requests_rx,
        state: shared.teleop.state.clone(),
        frame: shared.teleop.frame.clone(),
        reports,
        draft_path: Box::new(move |id| uploader.draft_path(id)),
        // Only what loading needs: a session thread holding the worker's shared state would
        // keep its own request channel open, so a dropped link could never end it.
        load_policy: {
            let (uploader, policies, handle) = (shared.uploader.clone(), shared.policies.clone(), tokio::runtime::Handle::current());
            Box::new(move |assist, seed| {
                let (tx, rx) = std::sync::mpsc::channel();
                handle.spawn(load_assist(uploader.clone(), policies.clone(), assist, seed).map(move |loaded| {
                    let _ = tx.send(loaded);
                }));
                rx
            })
        },
    };
    let robot = shared.robot.clone();
    let mut session = tokio::task::spawn_blocking(move || {
        let mut robot = robot.lock().unwrap_or_else(|p| p.into_inner());
        crate::teleop::run_session(&mut *robot, io)
    });
    let forward = |r: SessionReport| {
        let shared = shared.clone();
        async move {
            let r = match r {
                SessionReport::Ended { take, outcome, episode_id: Some(id), detail } => {
                    match shared.uploader.publish(&id, &mut shared.shutdown.clone()).await {
                        Ok(_) => SessionReport::Ended { take, outcome, episode_id: Some(id), detail },
                        Err(e) => SessionReport::Ended { take, outcome: TakeOutcome::Failed, episode_id: None, detail: e },
                    }
                }
                other => other,
            };
            r.into_wire()
        }
    };
    let reason = loop {
        tokio::select! {
            Some(r) = reports_rx.recv() => report(forward(r).await),
            ended = &mut session => break ended.unwrap_or_else(|e| format!("the teleop session crashed: {e}")),
        }
    };
    while let Ok(r) = reports_rx.try_recv() {
        report(forward(r).await);
    }
    {
        let mut active = shared.teleop.active.lock().unwrap_or_else(|p| p.into_inner());
        if active.as_ref().is_some_and(|a| a.id == session_id) {
            *active = None;
        }
    }
    report(WorkerReport::Closed { reason });
    end_job(&shared).await;
    drop(turn);
}

/// Self-checks run beside the connection so heartbeats continue meanwhile (and wait for a
/// running episode to end: they share the robot).
fn spawn_self_check<R: Robot>(shared: &Shared<R>, request_id: Option<u64>) {
    let (robot, outbox) = (shared.robot.clone(), shared.outbox.clone());
    tokio::spawn(async move {
        let report = self_check(&robot, request_id).await;
        let _ = outbox.send(report);
    });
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

/// The link's WebSocket settings: a small read buffer (`worker::READ_BUFFER_BYTES`).
fn ws_config() -> tokio_tungstenite::tungstenite::protocol::WebSocketConfig {
    tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default().read_buffer_size(portal_protocol::worker::READ_BUFFER_BYTES)
}

#[cfg(test)]
mod tests {
    #[test]
    fn worker_urls() {
        assert_eq!(super::worker_url("http://127.0.0.1:8080").unwrap(), "ws://127.0.0.1:8080/api/v1/worker");
        assert_eq!(super::worker_url("https://portal.example.org/x").unwrap(), "wss://portal.example.org/api/v1/worker");
        assert!(super::worker_url("ftp://x").is_err());
    }

    #[test]
    fn what_a_console_sends_before_its_session_has_the_cell_waits_for_it() {
        use crate::teleop::Request;
        let slot = super::TeleopSlot::new();
        assert!(!slot.request("s1", Request::EStop), "no such session");
        let (requests, latest) = slot.open("s1");
        // A take started at once, while the cell is still busy: queued, not refused.
        assert!(slot.request("s1", Request::Discard));
        assert_eq!(slot.active_id(), None);
        slot.leave_waiting("s1", true);
        assert_eq!(slot.active_id().as_deref(), Some("s1"));
        assert!(matches!(requests.try_recv(), Ok(Request::Discard)));
        drop(latest);
        // One that gave up waiting is gone; the link's loss reaches the waiting ones too.
        let (other, _) = slot.open("s2");
        slot.close_all("link lost");
        assert!(matches!(other.try_recv(), Ok(Request::Close { .. })));
        assert!(matches!(requests.try_recv(), Ok(Request::Close { .. })));
        slot.leave_waiting("s2", false);
        assert!(!slot.request("s2", Request::EStop));
    }
}
