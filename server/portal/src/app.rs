//! Application state: what this server's parts share, built once at start. Domain modules
//! never see it whole; each takes what it uses, and the handles below hand each of them
//! exactly its part (a handler calls `app.dispatcher()`, never reads the scheduler's fields).

use std::sync::Arc;

use portal_store::{BlobStore, Store};

use crate::auth::ratelimit::LoginLimiter;
use crate::config::Config;
use crate::metrics::Metrics;
use crate::signals::Signals;
use crate::workers::WorkerHub;

/// What every handler and background task shares; handlers get it as [`AppState`].
pub struct App {
    /// Relational data: accounts, robots, episodes, submissions, trials, boards.
    pub store: Arc<dyn Store>,
    /// Large artifacts: policy packages, recordings, videos.
    pub blobs: BlobStore,
    pub config: Config,
    /// Failed sign-ins per account and per client address.
    pub limiter: LoginLimiter,
    /// Bounds policy uploads per user and at once (`evaluation/uploads.rs`).
    pub uploads: Arc<crate::evaluation::uploads::UploadGate>,
    /// This server's own directory for temporary files (`spool::ScratchDir`).
    pub scratch: Arc<crate::spool::ScratchDir>,
    /// Checks policy packages in limited child processes (`evaluation/sandbox.rs`).
    pub sandbox: Arc<crate::evaluation::sandbox::Sandbox>,
    /// Seals remote policies' API keys at rest (`secrets.rs`).
    pub secrets: Arc<crate::secrets::Secrets>,
    /// The agents of remote policies connected here (`evaluation/agents.rs`).
    pub agents: Arc<crate::evaluation::agents::AgentHub>,
    /// Counters and histograms for `/metrics`.
    pub metrics: Metrics,
    /// The robot workers connected to this server, by robot id.
    pub workers: Arc<WorkerHub>,
    /// Outgoing alert webhooks (quarantined cells, refused robot reports).
    pub alerts: crate::alerts::Alerts,
    /// Users' e-mail notifications; `None` without `smtp_url`.
    pub mailer: Option<crate::notify::email::Mailer>,
    /// Wake-ups of the scheduler and of live submission pages.
    pub signals: Arc<Signals>,
    /// Read requests served at once (`read_gate.rs`).
    pub read_slots: Arc<tokio::sync::Semaphore>,
    /// Boards' queue positions, shared by status readers (`evaluation/queue.rs`).
    pub queues: crate::evaluation::queue::QueueCache,
    /// Each submission's trials as its status readers share them.
    pub statuses: crate::evaluation::status_cache::StatusCache,
    /// Built leaderboards, rebuilt when their board changes.
    pub leaderboards: crate::results::Leaderboards,
    /// Teleop relays of the robots connected here.
    pub teleop: Arc<crate::teleop::hub::TeleopHub>,
    /// Release builds running here.
    pub builds: Arc<crate::datasets::build::Builds>,
    /// How far the starter release's demonstrations are, while they are recorded.
    pub starter_progress: Arc<crate::datasets::starter::Progress>,
    /// The scripted expert's outcomes on this server's simulator, by conditions: what canary
    /// blocks are judged against (`evaluation/canaries.rs`).
    pub canary_references: crate::evaluation::canaries::References,
    /// The address this server listens on, once bound.
    pub listening: std::sync::OnceLock<std::net::SocketAddr>,
    /// Requests to other servers of the portal (relayed stops and mode changes).
    pub peers: reqwest::Client,
}

/// The shared [`App`], cheap to clone (one reference count).
#[derive(Clone)]
pub struct AppState(Arc<App>);

impl std::ops::Deref for AppState {
    type Target = App;
    fn deref(&self) -> &App {
        &self.0
    }
}

impl App {
    /// Teleoperation's part: modes, e-stops, the relays of robots connected here.
    pub fn teleop(&self) -> crate::teleop::Teleop {
        crate::teleop::Teleop {
            store: self.store.clone(),
            feeds: self.teleop.clone(),
            workers: self.workers.clone(),
            signals: self.signals.clone(),
            remote: self.remote_terms(),
            secrets: self.secrets.clone(),
        }
    }

    /// Taking trial results from robots.
    pub fn reports(&self) -> crate::evaluation::reports::Reports {
        crate::evaluation::reports::Reports {
            store: self.store.clone(),
            alerts: self.alerts.clone(),
            signals: self.signals.clone(),
            max_attempts: i64::from(self.config.trial_max_attempts),
        }
    }

    /// What each worker connection uses.
    pub fn worker_links(&self) -> crate::workers::WorkerLinks {
        crate::workers::WorkerLinks {
            store: self.store.clone(),
            hub: self.workers.clone(),
            teleop: self.teleop(),
            reports: self.reports(),
            signals: self.signals.clone(),
            alerts: self.alerts.clone(),
            relay_url: self.relay_url(),
            remote_failed_starts: i64::from(self.config.remote_failed_starts),
            heartbeat_ms: self.config.worker_heartbeat_ms,
            trial_lease_ms: self.config.trial_lease_ms as i64,
        }
    }

    /// Serving the agents of remote policies (`evaluation/agents.rs`).
    pub fn agents(&self) -> crate::evaluation::agents::Agents {
        crate::evaluation::agents::Agents {
            hub: self.agents.clone(),
            store: self.store.clone(),
            terms: self.remote_terms(),
            signals: self.signals.clone(),
            relay_url: self.relay_url(),
        }
    }

    /// The portal's settings for remote policies.
    pub fn remote_terms(&self) -> crate::evaluation::remote::RemoteTerms {
        crate::evaluation::remote::RemoteTerms {
            allow_private: self.config.allow_private_policy_hosts,
            max_latency_ms: self.config.max_remote_latency_ms,
        }
    }

    /// The scheduler's rounds.
    pub fn dispatcher(&self) -> crate::evaluation::scheduler::Dispatcher {
        crate::evaluation::scheduler::Dispatcher {
            store: self.store.clone(),
            workers: self.workers.clone(),
            signals: self.signals.clone(),
            max_attempts: i64::from(self.config.trial_max_attempts),
            remote: self.remote_terms(),
            secrets: self.secrets.clone(),
            lease_ms: self.config.trial_lease_ms as i64,
            stale_after_ms: self.config.robot_stale_after_ms(),
        }
    }

    /// Receiving policy uploads.
    pub fn submissions(&self) -> crate::evaluation::submit::Submissions {
        crate::evaluation::submit::Submissions {
            store: self.store.clone(),
            blobs: self.blobs.clone(),
            scratch: self.scratch.clone(),
            sandbox: self.sandbox.clone(),
            uploads: self.uploads.clone(),
            remote: self.remote_terms(),
            secrets: self.secrets.clone(),
            limits: crate::evaluation::submit::Limits {
                per_day: self.config.submissions_per_day,
                concurrent: self.config.concurrent_submissions,
                max_package_bytes: self.config.max_package_bytes,
            },
        }
    }

    /// What a submission's status is read from.
    pub fn status_sources(&self) -> crate::evaluation::status::StatusSources<'_> {
        crate::evaluation::status::StatusSources {
            store: self.store.as_ref(),
            queues: &self.queues,
            statuses: &self.statuses,
            results_version: self.signals.results_version(),
            stale_after_ms: self.config.robot_stale_after_ms(),
        }
    }

    /// Building dataset releases.
    pub fn builder(&self) -> crate::datasets::build::Builder {
        crate::datasets::build::Builder {
            store: self.store.clone(),
            blobs: self.blobs.clone(),
            scratch: self.scratch.clone(),
            builds: self.builds.clone(),
            stale_ms: self.config.release_stale_ms,
        }
    }

    /// Recording and publishing the starter release.
    pub fn starter(&self) -> crate::datasets::starter::Starter {
        crate::datasets::starter::Starter {
            builder: self.builder(),
            workers: self.workers.clone(),
            progress: self.starter_progress.clone(),
            wanted: self.config.starter_demos,
            stale_after_ms: self.config.robot_stale_after_ms(),
        }
    }

    /// Comparing finished exact re-runs with their originals.
    pub fn reruns(&self) -> crate::evaluation::reruns::Reruns {
        crate::evaluation::reruns::Reruns { store: self.store.clone(), alerts: self.alerts.clone(), signals: self.signals.clone() }
    }

    /// Telling users their work is done (`notify/`).
    pub fn notifier(&self) -> crate::notify::Notifier {
        crate::notify::Notifier {
            store: self.store.clone(),
            mailer: self.mailer.clone(),
            portal_url: self.config.public_url.trim_end_matches('/').to_owned(),
            allow_private: self.config.allow_private_webhook_hosts,
            poll: std::time::Duration::from_millis(self.config.notify_poll_ms.max(50)),
        }
    }

    /// Scheduling and judging canary blocks.
    pub fn canaries(&self) -> crate::evaluation::canaries::Canaries {
        crate::evaluation::canaries::Canaries {
            store: self.store.clone(),
            blobs: self.blobs.clone(),
            workers: self.workers.clone(),
            alerts: self.alerts.clone(),
            signals: self.signals.clone(),
            config: self.config.canaries(),
            stale_after_ms: self.config.robot_stale_after_ms(),
            scratch: self.scratch.clone(),
            references: self.canary_references.clone(),
        }
    }

    /// Recording the offline metric's private set.
    pub fn metric_set(&self) -> crate::results::metric_set::MetricSet {
        crate::results::metric_set::MetricSet {
            store: self.store.clone(),
            workers: self.workers.clone(),
            wanted: self.config.offline_demos,
            stale_after_ms: self.config.robot_stale_after_ms(),
        }
    }

    /// An admin's e-stops and mode changes, carried out by the robot's own server.
    pub fn stops(&self) -> crate::stops::Stops {
        crate::stops::Stops {
            store: self.store.clone(),
            teleop: self.teleop(),
            alerts: self.alerts.clone(),
            http: self.peers.clone(),
            relay_url: self.relay_url(),
            stale_after_ms: self.config.robot_stale_after_ms(),
        }
    }

    /// The offline metric's measurements.
    pub fn offline(&self) -> crate::results::offline::Offline {
        crate::results::offline::Offline {
            store: self.store.clone(),
            blobs: self.blobs.clone(),
            scratch: self.scratch.clone(),
            sandbox: self.sandbox.clone(),
            limits: crate::results::offline::Limits {
                max_package_bytes: self.config.max_package_bytes,
                max_episode_bytes: self.config.max_episode_bytes,
                check_cpu_secs: self.config.validation_cpu_secs,
                max_inference_ms: self.config.max_inference_ms,
            },
        }
    }

    /// Receiving recordings from robots.
    pub fn ingest(&self) -> crate::episodes::Ingest<'_> {
        crate::episodes::Ingest {
            store: self.store.as_ref(),
            blobs: &self.blobs,
            scratch: &self.scratch,
            max_bytes: self.config.max_episode_bytes,
        }
    }

    /// How other servers of this portal reach this one: `relay_url`, or the address it listens
    /// on (loopback when it listens on all addresses, which only suits one host).
    pub fn relay_url(&self) -> String {
        if let Some(u) = &self.config.relay_url {
            return u.trim_end_matches('/').to_owned();
        }
        let addr = self.listening.get().copied().unwrap_or(self.config.bind);
        let addr = if addr.ip().is_unspecified() { std::net::SocketAddr::from(([127, 0, 0, 1], addr.port())) } else { addr };
        format!("http://{addr}")
    }
}

impl AppState {
    pub fn new(config: Config, store: Arc<dyn Store>, blobs: BlobStore) -> std::io::Result<Self> {
        Ok(AppState(Arc::new(App {
            scratch: Arc::new(crate::spool::ScratchDir::create(&config.storage.data_dir)?),
            limiter: LoginLimiter::new(config.login_attempts_per_minute),
            uploads: Arc::new(crate::evaluation::uploads::UploadGate::new(config.uploads_per_hour, config.concurrent_uploads)),
            sandbox: Arc::new(crate::evaluation::sandbox::Sandbox::new(
                match &config.checker_exe {
                    Some(exe) => exe.clone(),
                    // This executable; where it cannot be found, the one on the PATH.
                    None => std::env::current_exe().unwrap_or_else(|_| "portal".into()),
                },
                crate::evaluation::sandbox::Limits {
                    memory_bytes: config.validation_memory_mib << 20,
                    cpu_secs: config.validation_cpu_secs.max(1),
                    wall: std::time::Duration::from_secs(config.validation_timeout_secs.max(1)),
                    max_model_bytes: config.max_package_bytes,
                    max_inference_ms: config.max_inference_ms,
                },
                config.concurrent_validations as usize,
            )),
            secrets: Arc::new(
                match &config.secrets_key_file {
                    Some(path) => crate::secrets::Secrets::load(path, false),
                    None => crate::secrets::Secrets::load(&config.storage.data_dir.join("secrets.key"), true),
                }
                .map_err(|e| std::io::Error::other(format!("{e:#}")))?,
            ),
            agents: Default::default(),
            metrics: Metrics::new(),
            workers: Default::default(),
            signals: Default::default(),
            leaderboards: crate::results::Leaderboards::default(),
            queues: Default::default(),
            statuses: Default::default(),
            read_slots: Arc::new(tokio::sync::Semaphore::new(crate::read_gate::READ_SLOTS)),
            teleop: Arc::new(crate::teleop::hub::TeleopHub::new(config.consoles)),
            builds: Default::default(),
            starter_progress: Default::default(),
            canary_references: Default::default(),
            listening: std::sync::OnceLock::new(),
            peers: reqwest::Client::new(),
            alerts: crate::alerts::Alerts::new(config.alert_webhook_url.as_deref(), &config.public_url),
            mailer: crate::notify::email::Mailer::new(&config).map_err(|e| std::io::Error::other(format!("{e:#}")))?,
            config,
            store,
            blobs,
        })))
    }
}
