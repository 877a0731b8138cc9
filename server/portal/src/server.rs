//! Starting and stopping the web server.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use portal_store::BlobStore;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use crate::app::AppState;
use crate::config::Config;
use crate::routes::router;

/// A server listening on [`RunningServer::addr`] until [`RunningServer::shutdown`].
pub struct RunningServer {
    pub addr: SocketAddr,
    /// The name this server's simulated cells carry (`instance::instance_name`).
    pub instance: String,
    pub state: AppState,
    shutdown: oneshot::Sender<()>,
    serve: JoinHandle<std::io::Result<()>>,
    maintenance: JoinHandle<()>,
    scheduler: JoinHandle<()>,
    stop_scheduler: tokio::sync::watch::Sender<bool>,
    /// Measures submissions on the offline metric's current validation sets.
    validation: JoinHandle<()>,
    /// Compares finished exact re-runs with their originals.
    reruns: JoinHandle<()>,
    notifier: JoinHandle<()>,
    canaries: JoinHandle<()>,
    /// Cleans up release builds whose server died.
    reaper: JoinHandle<()>,
    /// Records the offline metric's private set and the starter release (with simulated
    /// cells only).
    starter: Option<JoinHandle<()>>,
    cells: Option<crate::cells::Cells>,
}

/// Opens the store (running migrations), binds, and serves in the background.
pub async fn start(config: Config) -> anyhow::Result<RunningServer> {
    let store = portal_store::open(&config.storage.database)
        .await
        .with_context(|| format!("opening database {}", config.storage.database.describe()))?;
    let blobs = BlobStore::open(&config.storage.blob).context("opening blob store")?;
    // What servers that are gone left behind, before this one adds its own.
    let data_dir = config.storage.data_dir.clone();
    let swept = tokio::task::spawn_blocking(move || crate::spool::sweep(&data_dir, crate::spool::STALE_TEMP_AFTER)).await?;
    if swept > 0 {
        tracing::info!(entries = swept, "removed temporary files left by servers that are gone");
    }
    let listener = TcpListener::bind(config.bind).await.with_context(|| format!("binding {}", config.bind))?;
    let addr = listener.local_addr()?;
    tracing::info!(
        %addr,
        database = %config.storage.database.describe(),
        blobs = blobs.describe(),
        "portal listening"
    );
    let sim_cells = config.sim_cells;
    for task in portal_protocol::Task::ALL {
        store.ensure_trial_grid(task.as_str(), &crate::evaluation::grid::conditions(task)).await.context("storing the trial grid")?;
        // Every task's simulated board is always open; real ones wait for an admin.
        store.ensure_board(task.as_str(), &portal_protocol::CellClass::sim_default()).await.context("opening the simulated boards")?;
    }
    // Workers could not heartbeat while no server was up: their trials' leases get a full term
    // from now, so a restart re-queues only trials whose worker does not come back.
    let extended =
        store.extend_leases_to(portal_store::now_millis(), config.trial_lease_ms as i64).await.context("extending trial leases")?;
    if extended > 0 {
        tracing::info!(trials = extended, "running trials' leases extended for their workers to reconnect");
    }
    let state = AppState::new(config, store, blobs).context("creating this server's scratch directory")?;
    let _ = state.listening.set(addr);
    // Cells are provisioned before the server serves, so a name taken by another live server
    // stops this one before it answers anything; they connect once it listens.
    let instance = crate::instance::instance_name(state.config.instance_name.as_deref(), addr);
    let mut starter = None;
    let cells = if sim_cells > 0 {
        let cells = crate::cells::start(state.store.as_ref(), &state.config, &state.sandbox, &instance, addr, sim_cells)
            .await
            .context("starting simulated cells")?;
        tracing::info!(count = sim_cells, %instance, "simulated robot cells started");
        if state.config.baselines {
            crate::evaluation::baselines::ensure(state.store.as_ref(), &state.signals).await.context("submitting the baselines")?;
        }
        if state.config.starter_demos > 0 || state.config.offline_demos > 0 {
            starter = Some(tokio::spawn(commission(state.metric_set(), state.starter())));
        }
        Some(cells)
    } else {
        None
    };
    let maintenance = tokio::spawn(maintenance(state.clone()));
    let (stop_scheduler, stop) = tokio::sync::watch::channel(false);
    let scheduler = tokio::spawn(state.dispatcher().run(stop));
    let (tx, rx) = oneshot::channel::<()>();
    let app = router(state.clone()).into_make_service_with_connect_info::<SocketAddr>();
    // Responses leave in several writes (streamed bodies); without TCP_NODELAY, Nagle's
    // algorithm and delayed ACKs hold the tail back by 40 ms.
    let listener = axum::serve::ListenerExt::tap_io(listener, |tcp: &mut tokio::net::TcpStream| {
        let _ = tcp.set_nodelay(true);
    });
    let serve = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async {
                let _ = rx.await;
            })
            .await
    });
    let validation = tokio::spawn(crate::results::validation::run(state.offline()));
    let reaper = tokio::spawn(crate::datasets::build::reap(state.builder()));
    let reruns = tokio::spawn(state.reruns().run());
    let notifier = tokio::spawn(state.notifier().run());
    let canaries = tokio::spawn(state.canaries().run());
    Ok(RunningServer {
        addr,
        instance,
        state,
        shutdown: tx,
        serve,
        maintenance,
        scheduler,
        stop_scheduler,
        validation,
        reruns,
        notifier,
        canaries,
        reaper,
        starter,
        cells,
    })
}

/// Periodic housekeeping (the first round at start-up): expired sessions, idle rate-limit
/// keys, temporary files a killed server left behind.
/// Records the demonstrations the portal needs itself (`episodes::commissioned`), round after
/// round until both are done: first the offline metric's private set, then the starter
/// release, sharing the cells.
async fn commission(metric: crate::results::metric_set::MetricSet, starter: crate::datasets::starter::Starter) {
    let mut requests = crate::episodes::commissioned::Requests::default();
    let (mut metric_done, mut starter_done) = (false, false);
    while !(metric_done && starter_done) {
        if !metric_done {
            match metric.step(&mut requests).await {
                Ok(done) => metric_done = done,
                Err(e) => tracing::warn!(error = %e, "recording the offline metric's set failed; trying again"),
            }
        }
        if !starter_done {
            match starter.step(&mut requests).await {
                Ok(done) => starter_done = done,
                Err(e) => tracing::warn!(error = %e, "making the starter release failed; trying again"),
            }
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}

async fn maintenance(state: AppState) {
    let mut tick = tokio::time::interval(Duration::from_secs(60));
    loop {
        tick.tick().await;
        match state.store.purge_expired_sessions(portal_store::now_millis()).await {
            Ok(0) => {}
            Ok(n) => tracing::debug!(sessions = n, "purged expired sessions"),
            Err(e) => tracing::warn!(error = %e, "purging sessions failed"),
        }
        state.limiter.prune();
        state.uploads.prune();
        let (data_dir, blobs) = (state.config.storage.data_dir.clone(), state.blobs.clone());
        let swept = tokio::task::spawn_blocking(move || {
            (crate::spool::sweep(&data_dir, crate::spool::STALE_TEMP_AFTER), blobs.sweep_staging(crate::spool::STALE_TEMP_AFTER))
        })
        .await;
        match swept {
            Ok((0, 0)) => {}
            Ok((temp, staging)) => tracing::info!(temp, staging, "removed files left by servers that are gone"),
            Err(e) => tracing::warn!(error = %e, "sweeping temporary files failed"),
        }
    }
}

impl RunningServer {
    /// Stops accepting connections, lets in-flight requests finish, closes the database.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        // No new trials go out while the cells stop. The round under way finishes (it may
        // have leased a trial it has yet to send); aborting it could strand that lease.
        let _ = self.stop_scheduler.send(true);
        if tokio::time::timeout(Duration::from_secs(10), &mut self.scheduler).await.is_err() {
            tracing::warn!("the scheduler's last round did not finish in 10 s; stopped");
            self.scheduler.abort();
        }
        self.validation.abort();
        self.reruns.abort();
        self.notifier.abort();
        self.canaries.abort();
        if let Some(s) = &self.starter {
            s.abort();
        }
        // Builds stop where they stand; the next start's reaper removes what they left.
        self.state.builds.abort_all();
        self.reaper.abort();
        if let Some(cells) = self.cells.take() {
            cells.stop().await;
        }
        // Upgraded WebSockets are not tracked by the HTTP server's graceful shutdown: ask the
        // workers to go away and give them a moment to hand in results already on their way
        // (`workers::DRAIN_AFTER_CLOSE`) and to record their disconnects.
        self.state.workers.close_all("server shutting down");
        let deadline = tokio::time::Instant::now() + crate::workers::DRAIN_AFTER_CLOSE + Duration::from_secs(3);
        while self.state.workers.connected_here() > 0 && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let _ = self.shutdown.send(());
        self.serve.await.context("server task")?.context("serving")?;
        self.maintenance.abort();
        self.state.store.close().await;
        tracing::info!("portal stopped");
        Ok(())
    }
}

/// SIGINT (Ctrl-C) and SIGTERM handlers, installed before the server starts so that a signal
/// arriving during start-up is not fatal.
pub struct ShutdownSignals {
    #[cfg(unix)]
    int: tokio::signal::unix::Signal,
    #[cfg(unix)]
    term: tokio::signal::unix::Signal,
}

impl ShutdownSignals {
    pub fn install() -> anyhow::Result<Self> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(Self {
                int: signal(SignalKind::interrupt()).context("installing the SIGINT handler")?,
                term: signal(SignalKind::terminate()).context("installing the SIGTERM handler")?,
            })
        }
        #[cfg(not(unix))]
        Ok(Self {})
    }

    pub async fn wait(mut self) {
        #[cfg(unix)]
        tokio::select! {
            _ = self.int.recv() => {},
            _ = self.term.recv() => {},
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("shutdown signal received; finishing in-flight requests");
    }
}

/// `portal serve`: run until a signal arrives.
pub async fn serve(config: Config) -> anyhow::Result<()> {
    let signals = ShutdownSignals::install()?;
    let server = start(config).await?;
    signals.wait().await;
    server.shutdown().await
}
