//! Settings, resolved in this order (later wins): built-in defaults, `--config portal.toml`,
//! `PORTAL_*` environment variables, command-line flags. Clap reads the environment and the
//! flags together; the file fills in what neither set.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use portal_store::{BlobConfig, DatabaseConfig};
use serde::Deserialize;

/// Flags (and their `PORTAL_*` variables) for where data lives; shared by `serve` and `admin`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct StorageArgs {
    /// A TOML file with any of the settings below (flags and PORTAL_* variables override it).
    #[arg(long, env = "PORTAL_CONFIG", global = true)]
    pub config: Option<PathBuf>,
    /// Directory for the SQLite database and the local blob store [default: ./data].
    #[arg(long, env = "PORTAL_DATA_DIR", global = true)]
    pub data_dir: Option<PathBuf>,
    /// A postgres:// URL switches from the embedded SQLite file to PostgreSQL.
    #[arg(long, env = "PORTAL_DATABASE_URL", global = true, hide_env_values = true)]
    pub database_url: Option<String>,
    /// Store blobs in this S3-compatible bucket instead of <data-dir>/blobs.
    #[arg(long, env = "PORTAL_S3_BUCKET", global = true)]
    pub s3_bucket: Option<String>,
    /// S3 endpoint for non-AWS services, e.g. http://127.0.0.1:9000.
    #[arg(long, env = "PORTAL_S3_ENDPOINT", global = true)]
    pub s3_endpoint: Option<String>,
    #[arg(long, env = "PORTAL_S3_REGION", global = true)]
    pub s3_region: Option<String>,
    /// Allow a plain-http S3 endpoint.
    #[arg(long, env = "PORTAL_S3_ALLOW_HTTP", global = true)]
    pub s3_allow_http: Option<bool>,
    #[arg(long, env = "PORTAL_S3_ACCESS_KEY_ID", global = true, hide_env_values = true)]
    pub s3_access_key_id: Option<String>,
    #[arg(long, env = "PORTAL_S3_SECRET_ACCESS_KEY", global = true, hide_env_values = true)]
    pub s3_secret_access_key: Option<String>,
}

/// Flags (and `PORTAL_*` variables) of `portal serve`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on [default: 127.0.0.1:8080].
    #[arg(long, env = "PORTAL_BIND")]
    pub bind: Option<SocketAddr>,
    /// Simulated robot cells started in-process [default: 2].
    #[arg(long, env = "PORTAL_SIM_CELLS")]
    pub sim_cells: Option<u32>,
    /// This server's name among servers sharing a database or data directory; its simulated
    /// cells carry it (`sim-pouring-NAME`) [default: host name and port].
    #[arg(long, env = "PORTAL_INSTANCE_NAME")]
    pub instance_name: Option<String>,
    /// The URL users reach the portal at; https:// makes cookies Secure.
    #[arg(long, env = "PORTAL_PUBLIC_URL")]
    pub public_url: Option<String>,
    /// The URL other servers of this portal reach this one at, to relay teleop consoles to
    /// the robots connected here [default: http://<the address it listens on>].
    #[arg(long, env = "PORTAL_RELAY_URL")]
    pub relay_url: Option<String>,
    /// Lifetime of a browser session in seconds [default: 604800 = 7 days].
    #[arg(long, env = "PORTAL_SESSION_TTL_SECS")]
    pub session_ttl_secs: Option<u64>,
    /// Failed-or-not login attempts allowed per client address (and per account from one
    /// address) each minute; an account takes ten times that from all addresses together
    /// [default: 10].
    #[arg(long, env = "PORTAL_LOGIN_ATTEMPTS_PER_MINUTE")]
    pub login_attempts_per_minute: Option<u32>,
    /// Reverse proxies (comma-separated addresses or CIDR blocks, e.g. `10.0.0.0/8,::1`) whose
    /// `X-Forwarded-For` names the client, for the sign-in limits [default: none].
    #[arg(long, env = "PORTAL_TRUSTED_PROXIES")]
    pub trusted_proxies: Option<String>,
    /// Allow new accounts to sign up from the web [default: true].
    #[arg(long, env = "PORTAL_OPEN_SIGNUP")]
    pub open_signup: Option<bool>,
    /// `text` or `json` log lines [default: text].
    #[arg(long, env = "PORTAL_LOG_FORMAT")]
    pub log_format: Option<LogFormat>,
    /// How often robot workers send heartbeats, in milliseconds; three missed ones mark a
    /// robot offline [default: 5000].
    #[arg(long, env = "PORTAL_WORKER_HEARTBEAT_MS")]
    pub worker_heartbeat_ms: Option<u64>,
    /// Largest episode recording a worker may upload, in bytes [default: 1073741824 = 1 GiB].
    #[arg(long, env = "PORTAL_MAX_EPISODE_BYTES")]
    pub max_episode_bytes: Option<u64>,
    /// Largest policy package accepted, in bytes [default: 536870912 = 512 MiB].
    #[arg(long, env = "PORTAL_MAX_PACKAGE_BYTES")]
    pub max_package_bytes: Option<u64>,
    /// Submissions a researcher may make in 24 hours [default: 10]; admins are exempt.
    #[arg(long, env = "PORTAL_SUBMISSIONS_PER_DAY")]
    pub submissions_per_day: Option<u32>,
    /// Submissions a researcher may have queued or running at once [default: 3].
    #[arg(long, env = "PORTAL_CONCURRENT_SUBMISSIONS")]
    pub concurrent_submissions: Option<u32>,
    /// Address space a package check may use, MiB [default: 4096].
    #[arg(long, env = "PORTAL_VALIDATION_MEMORY_MIB")]
    pub validation_memory_mib: Option<u64>,
    /// CPU time a package check may use, seconds [default: 60].
    #[arg(long, env = "PORTAL_VALIDATION_CPU_SECS")]
    pub validation_cpu_secs: Option<u64>,
    /// Wall-clock time a package check may take to load the model, seconds [default: 120].
    #[arg(long, env = "PORTAL_VALIDATION_TIMEOUT_SECS")]
    pub validation_timeout_secs: Option<u64>,
    /// Package checks one server runs at once; beyond, uploads get 429 [default: 2].
    #[arg(long, env = "PORTAL_CONCURRENT_VALIDATIONS")]
    pub concurrent_validations: Option<u32>,
    /// Package uploads (accepted, rejected or dry runs) a user may send per hour [default: 30].
    #[arg(long, env = "PORTAL_UPLOADS_PER_HOUR")]
    pub uploads_per_hour: Option<u32>,
    /// Package uploads this server receives at once; with `max_package_bytes` it bounds their
    /// temporary disk use [default: 4].
    #[arg(long, env = "PORTAL_CONCURRENT_UPLOADS")]
    pub concurrent_uploads: Option<u32>,
    /// Teleop consoles (driving or watching) one robot serves from this server; beyond, a
    /// console gets 429 [default: 200].
    #[arg(long, env = "PORTAL_MAX_CONSOLES_PER_ROBOT")]
    pub max_consoles_per_robot: Option<u32>,
    /// Teleop consoles one user may have open on one robot [default: 8].
    #[arg(long, env = "PORTAL_MAX_CONSOLES_PER_USER")]
    pub max_consoles_per_user: Option<u32>,
    /// Slowest median inference at validation, in milliseconds [default: 500].
    #[arg(long, env = "PORTAL_MAX_INFERENCE_MS")]
    pub max_inference_ms: Option<u64>,
    /// Slowest median round trip of a remote policy at its check, in milliseconds [default: the
    /// policy's own open-loop horizon, its chunk's execution time]. A trial's query may take
    /// four times the bound (at least 2 s) before it fails (`docs/remote-policies.md`).
    #[arg(long, env = "PORTAL_MAX_REMOTE_LATENCY_MS")]
    pub max_remote_latency_ms: Option<u64>,
    /// Let remote policies be served from loopback, private and link-local addresses (labs on
    /// one network, tests) [default: false].
    #[arg(long, env = "PORTAL_ALLOW_PRIVATE_POLICY_HOSTS", num_args = 0..=1, default_missing_value = "true")]
    pub allow_private_policy_hosts: Option<bool>,
    /// The SMTP server users' e-mail notifications go through: `smtps://user:password@host:465`
    /// (TLS), `smtp://user:password@host:587?tls=required` (STARTTLS), or plain
    /// `smtp://127.0.0.1:25` for a local relay only [default: none: no e-mail].
    #[arg(long, env = "PORTAL_SMTP_URL", hide_env_values = true)]
    pub smtp_url: Option<String>,
    /// The sender of those e-mails, e.g. `Robot Benchmark Portal <portal@lab.example.org>`
    /// [default: `Robot Benchmark Portal <portal@<public_url's host>>`].
    #[arg(long, env = "PORTAL_SMTP_FROM")]
    pub smtp_from: Option<String>,
    /// Let users' notification webhooks be on loopback, private and link-local addresses
    /// (labs on one network, tests) [default: false].
    #[arg(long, env = "PORTAL_ALLOW_PRIVATE_WEBHOOK_HOSTS", num_args = 0..=1, default_missing_value = "true")]
    pub allow_private_webhook_hosts: Option<bool>,
    /// The key (64 hex digits) remote policies' API keys are sealed with at rest; every server
    /// of one database needs the same [default: `<data_dir>/secrets.key`, created on first start].
    #[arg(long, env = "PORTAL_SECRETS_KEY_FILE")]
    pub secrets_key_file: Option<PathBuf>,
    /// Trial starts in a row that find a remote policy's server unreachable before its
    /// submission is paused `policy_unreachable` [default: 3].
    #[arg(long, env = "PORTAL_REMOTE_FAILED_STARTS")]
    pub remote_failed_starts: Option<u32>,
    /// How long a trial lease lasts without a heartbeat from its robot, in milliseconds
    /// [default: 30000].
    #[arg(long, env = "PORTAL_TRIAL_LEASE_MS")]
    pub trial_lease_ms: Option<u64>,
    /// Attempts a trial gets on robots before it is recorded as a robot fault [default: 3].
    #[arg(long, env = "PORTAL_TRIAL_MAX_ATTEMPTS")]
    pub trial_max_attempts: Option<u32>,
    /// On the first start with simulated cells, submit the built-in baselines (scripted
    /// expert, zero-action, random) for every task [default: true].
    #[arg(long, env = "PORTAL_BASELINES")]
    pub baselines: Option<bool>,
    /// With simulated cells and no starter release yet, record this many scripted-expert
    /// demonstrations per task and publish them as the `toto-sim` 1.0.0 release; 0 turns it
    /// off [default: 50].
    #[arg(long, env = "PORTAL_STARTER_DEMOS")]
    pub starter_demos: Option<u32>,
    /// With simulated cells, record this many scripted-expert demonstrations per task as the
    /// offline metric's private set (never released); 0 records none, and the metric waits
    /// for a set [default: 10].
    #[arg(long, env = "PORTAL_OFFLINE_DEMOS")]
    pub offline_demos: Option<u32>,
    /// Trials in each cell's canary block (a frozen reference policy on fixed training
    /// conditions, `docs/scheduling.md`); 0 turns canaries off [default: 3].
    #[arg(long, env = "PORTAL_CANARY_TRIALS")]
    pub canary_trials: Option<u32>,
    /// A canary block after this many trials of other submissions on a cell; 0 never
    /// [default: 50].
    #[arg(long, env = "PORTAL_CANARY_EVERY_TRIALS")]
    pub canary_every_trials: Option<u32>,
    /// A canary block after this many hours since a cell's last; 0 never [default: 24].
    #[arg(long, env = "PORTAL_CANARY_EVERY_HOURS")]
    pub canary_every_hours: Option<u32>,
    /// URL that robot alerts (a quarantined robot) are POSTed to as JSON [default: none].
    #[arg(long, env = "PORTAL_ALERT_WEBHOOK_URL")]
    pub alert_webhook_url: Option<String>,
    /// A secret that `/metrics` then requires as `Authorization: Bearer <token>` (for the
    /// scraper); unset, `/metrics` is open [default: none].
    #[arg(long, env = "PORTAL_METRICS_TOKEN", hide_env_values = true)]
    pub metrics_token: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

/// Addresses (a single host) and CIDR blocks.
fn parse_proxies(list: &[String]) -> anyhow::Result<Vec<ipnet::IpNet>> {
    list.iter()
        .map(|s| s.trim())
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<ipnet::IpNet>()
                .or_else(|_| s.parse::<std::net::IpAddr>().map(ipnet::IpNet::from))
                .map_err(|_| anyhow::anyhow!("trusted_proxies: {s:?} is not an address or a CIDR block like 10.0.0.0/8"))
        })
        .collect()
}

/// `portal.toml`: every field optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    bind: Option<SocketAddr>,
    data_dir: Option<PathBuf>,
    database_url: Option<String>,
    sim_cells: Option<u32>,
    instance_name: Option<String>,
    public_url: Option<String>,
    relay_url: Option<String>,
    session_ttl_secs: Option<u64>,
    login_attempts_per_minute: Option<u32>,
    trusted_proxies: Option<Vec<String>>,
    open_signup: Option<bool>,
    log_format: Option<LogFormat>,
    worker_heartbeat_ms: Option<u64>,
    max_episode_bytes: Option<u64>,
    alert_webhook_url: Option<String>,
    metrics_token: Option<String>,
    max_package_bytes: Option<u64>,
    submissions_per_day: Option<u32>,
    concurrent_submissions: Option<u32>,
    uploads_per_hour: Option<u32>,
    concurrent_uploads: Option<u32>,
    max_consoles_per_robot: Option<u32>,
    max_consoles_per_user: Option<u32>,
    validation_memory_mib: Option<u64>,
    validation_cpu_secs: Option<u64>,
    validation_timeout_secs: Option<u64>,
    concurrent_validations: Option<u32>,
    max_inference_ms: Option<u64>,
    max_remote_latency_ms: Option<u64>,
    allow_private_policy_hosts: Option<bool>,
    smtp_url: Option<String>,
    smtp_from: Option<String>,
    allow_private_webhook_hosts: Option<bool>,
    secrets_key_file: Option<PathBuf>,
    remote_failed_starts: Option<u32>,
    trial_lease_ms: Option<u64>,
    trial_max_attempts: Option<u32>,
    baselines: Option<bool>,
    starter_demos: Option<u32>,
    offline_demos: Option<u32>,
    canary_trials: Option<u32>,
    canary_every_trials: Option<u32>,
    canary_every_hours: Option<u32>,
    blob: Option<BlobConfig>,
}

impl FileConfig {
    fn load(path: Option<&Path>) -> anyhow::Result<Self> {
        let Some(path) = path else { return Ok(Self::default()) };
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config file {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing config file {}", path.display()))
    }
}

/// Where the data lives, resolved.
#[derive(Debug, Clone)]
pub struct StorageConfig {
    pub data_dir: PathBuf,
    pub database: DatabaseConfig,
    pub blob: BlobConfig,
}

/// Every setting of a running server, resolved.
#[derive(Debug, Clone)]
pub struct Config {
    pub bind: SocketAddr,
    pub storage: StorageConfig,
    pub sim_cells: u32,
    /// `None`: host name and port, once bound (`instance::instance_name`).
    pub instance_name: Option<String>,
    pub public_url: String,
    /// How other servers reach this one (`None`: the address it listens on).
    pub relay_url: Option<String>,
    pub session_ttl_secs: u64,
    pub login_attempts_per_minute: u32,
    /// Proxies whose `X-Forwarded-For` is believed (`auth::client_ip`).
    pub trusted_proxies: Vec<ipnet::IpNet>,
    pub open_signup: bool,
    pub log_format: LogFormat,
    pub worker_heartbeat_ms: u64,
    pub max_episode_bytes: u64,
    pub alert_webhook_url: Option<String>,
    /// When set, `/metrics` answers only with this bearer token.
    pub metrics_token: Option<String>,
    pub max_package_bytes: u64,
    pub submissions_per_day: u32,
    pub concurrent_submissions: u32,
    /// Package uploads per user per hour, accepted or not.
    pub uploads_per_hour: u32,
    /// Package uploads received at once by this server.
    pub concurrent_uploads: usize,
    /// Teleop consoles per robot on this server, and per user on one robot (`teleop::hub`).
    pub consoles: crate::teleop::hub::ConsoleLimits,
    /// Limits of a package check's child process (`evaluation/sandbox.rs`).
    pub validation_memory_mib: u64,
    pub validation_cpu_secs: u64,
    pub validation_timeout_secs: u64,
    pub concurrent_validations: u32,
    /// The executable whose `policy-runner` runs the checks and the offline metric; `None`: this one. Tests, which
    /// run the server inside a test binary, point it at `portal`. Not a command-line setting.
    pub checker_exe: Option<std::path::PathBuf>,
    pub max_inference_ms: u64,
    /// `None`: each remote policy's open-loop horizon.
    pub max_remote_latency_ms: Option<u64>,
    pub allow_private_policy_hosts: bool,
    /// Users' e-mail notifications (`notify/`); `None`: none are sent.
    pub smtp_url: Option<String>,
    /// `None`: the portal's name at its public host.
    pub smtp_from: Option<String>,
    pub allow_private_webhook_hosts: bool,
    /// How often the notifier looks for work that ended (ms). Not a command-line setting.
    pub notify_poll_ms: u64,
    /// `None`: `<data_dir>/secrets.key`, created when missing.
    pub secrets_key_file: Option<PathBuf>,
    pub remote_failed_starts: u32,
    pub trial_lease_ms: u64,
    pub trial_max_attempts: u32,
    pub baselines: bool,
    pub starter_demos: u32,
    pub offline_demos: u32,
    pub canary_trials: u32,
    pub canary_every_trials: u32,
    pub canary_every_hours: u32,
    /// A release build whose heartbeat is older than this is taken for dead (its server
    /// stopped) and cleaned up; not a command-line setting.
    pub release_stale_ms: u64,
}

impl StorageConfig {
    /// The embedded default: SQLite and blobs under `data_dir`.
    pub fn embedded(data_dir: impl Into<PathBuf>) -> Self {
        let data_dir = data_dir.into();
        Self {
            database: DatabaseConfig::Sqlite { path: data_dir.join("portal.db") },
            blob: BlobConfig::Local { root: data_dir.join("blobs") },
            data_dir,
        }
    }

    fn resolve(args: &StorageArgs, file: &FileConfig) -> anyhow::Result<Self> {
        let data_dir = args.data_dir.clone().or_else(|| file.data_dir.clone()).unwrap_or_else(|| PathBuf::from("data"));
        let mut cfg = Self::embedded(data_dir);
        if let Some(url) = args.database_url.clone().or_else(|| file.database_url.clone()) {
            cfg.database = database_from_url(&url)?;
        }
        if let Some(blob) = file.blob.clone() {
            cfg.blob = blob;
        }
        if let Some(bucket) = args.s3_bucket.clone() {
            cfg.blob =
                BlobConfig::S3 { bucket, region: None, endpoint: None, access_key_id: None, secret_access_key: None, allow_http: false };
        }
        if let BlobConfig::S3 { region, endpoint, access_key_id, secret_access_key, allow_http, .. } = &mut cfg.blob {
            let or = |flag: &Option<String>, cur: &mut Option<String>| {
                if flag.is_some() {
                    *cur = flag.clone();
                }
            };
            or(&args.s3_region, region);
            or(&args.s3_endpoint, endpoint);
            or(&args.s3_access_key_id, access_key_id);
            or(&args.s3_secret_access_key, secret_access_key);
            if let Some(h) = args.s3_allow_http {
                *allow_http = h;
            }
        }
        Ok(cfg)
    }

    pub fn from_args(args: &StorageArgs) -> anyhow::Result<Self> {
        Self::resolve(args, &FileConfig::load(args.config.as_deref())?)
    }
}

fn database_from_url(url: &str) -> anyhow::Result<DatabaseConfig> {
    if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        Ok(DatabaseConfig::Postgres { url: url.to_owned() })
    } else if let Some(path) = url.strip_prefix("sqlite://").or_else(|| url.strip_prefix("sqlite:")) {
        Ok(DatabaseConfig::Sqlite { path: PathBuf::from(path) })
    } else {
        bail!("unsupported database URL (expected postgres://… or sqlite:…)")
    }
}

impl Config {
    /// Defaults around the embedded storage in `data_dir`; what tests and `serve` start from.
    pub fn embedded(data_dir: impl Into<PathBuf>) -> Self {
        let bind: SocketAddr = ([127, 0, 0, 1], 8080).into();
        Self {
            bind,
            storage: StorageConfig::embedded(data_dir),
            sim_cells: 2,
            instance_name: None,
            public_url: format!("http://{bind}"),
            relay_url: None,
            session_ttl_secs: 7 * 24 * 3600,
            login_attempts_per_minute: 10,
            open_signup: true,
            log_format: LogFormat::Text,
            worker_heartbeat_ms: 5000,
            max_episode_bytes: 1 << 30,
            alert_webhook_url: None,
            metrics_token: None,
            trusted_proxies: Vec::new(),
            max_package_bytes: 512 << 20,
            submissions_per_day: 10,
            concurrent_submissions: 3,
            uploads_per_hour: 30,
            concurrent_uploads: 4,
            consoles: Default::default(),
            validation_memory_mib: 4096,
            validation_cpu_secs: 60,
            validation_timeout_secs: 120,
            concurrent_validations: 2,
            checker_exe: None,
            max_inference_ms: 500,
            max_remote_latency_ms: None,
            allow_private_policy_hosts: false,
            smtp_url: None,
            smtp_from: None,
            allow_private_webhook_hosts: false,
            notify_poll_ms: 2000,
            secrets_key_file: None,
            remote_failed_starts: 3,
            trial_lease_ms: 30_000,
            trial_max_attempts: 3,
            baselines: true,
            starter_demos: 50,
            offline_demos: 10,
            canary_trials: 3,
            canary_every_trials: 50,
            canary_every_hours: 24,
            release_stale_ms: 30_000,
        }
    }

    pub fn from_args(storage: &StorageArgs, serve: &ServeArgs) -> anyhow::Result<Self> {
        let file = FileConfig::load(storage.config.as_deref())?;
        let mut cfg = Self::embedded(PathBuf::new());
        cfg.storage = StorageConfig::resolve(storage, &file)?;
        macro_rules! pick {
            ($field:ident) => {
                if let Some(v) = serve.$field.clone().or(file.$field.clone()) {
                    cfg.$field = v;
                }
            };
        }
        pick!(bind);
        pick!(sim_cells);
        pick!(session_ttl_secs);
        pick!(login_attempts_per_minute);
        pick!(open_signup);
        pick!(log_format);
        pick!(worker_heartbeat_ms);
        pick!(max_episode_bytes);
        pick!(max_package_bytes);
        pick!(submissions_per_day);
        pick!(concurrent_submissions);
        pick!(uploads_per_hour);
        pick!(validation_memory_mib);
        pick!(validation_cpu_secs);
        pick!(validation_timeout_secs);
        pick!(concurrent_validations);
        if let Some(n) = serve.concurrent_uploads.or(file.concurrent_uploads) {
            cfg.concurrent_uploads = n.max(1) as usize;
        }
        if let Some(n) = serve.max_consoles_per_robot.or(file.max_consoles_per_robot) {
            cfg.consoles.per_robot = n.max(1) as usize;
        }
        if let Some(n) = serve.max_consoles_per_user.or(file.max_consoles_per_user) {
            cfg.consoles.per_user = n.max(1) as usize;
        }
        pick!(max_inference_ms);
        if let Some(ms) = serve.max_remote_latency_ms.or(file.max_remote_latency_ms) {
            cfg.max_remote_latency_ms = Some(ms);
        }
        pick!(allow_private_policy_hosts);
        pick!(allow_private_webhook_hosts);
        cfg.smtp_url = serve.smtp_url.clone().or(file.smtp_url.clone()).filter(|u| !u.is_empty());
        cfg.smtp_from = serve.smtp_from.clone().or(file.smtp_from.clone()).filter(|f| !f.is_empty());
        if let Some(path) = serve.secrets_key_file.clone().or(file.secrets_key_file.clone()) {
            cfg.secrets_key_file = Some(path);
        }
        pick!(remote_failed_starts);
        pick!(trial_lease_ms);
        pick!(trial_max_attempts);
        pick!(baselines);
        pick!(starter_demos);
        pick!(offline_demos);
        pick!(canary_trials);
        pick!(canary_every_trials);
        pick!(canary_every_hours);
        if let Some(url) = serve.alert_webhook_url.clone().or(file.alert_webhook_url) {
            cfg.alert_webhook_url = Some(url).filter(|u| !u.is_empty());
        }
        let proxies = match (&serve.trusted_proxies, &file.trusted_proxies) {
            (Some(list), _) => list.split(',').map(str::to_owned).collect(),
            (None, Some(list)) => list.clone(),
            (None, None) => Vec::new(),
        };
        cfg.trusted_proxies = parse_proxies(&proxies)?;
        if let Some(token) = serve.metrics_token.clone().or(file.metrics_token) {
            cfg.metrics_token = Some(token).filter(|t| !t.is_empty());
        }
        cfg.public_url = serve.public_url.clone().or(file.public_url).unwrap_or_else(|| format!("http://{}", cfg.bind));
        cfg.relay_url = serve.relay_url.clone().or(file.relay_url).filter(|u| !u.is_empty());
        cfg.instance_name = serve.instance_name.clone().or(file.instance_name).filter(|n| !n.is_empty());
        if let Some(name) = &cfg.instance_name {
            crate::instance::check_instance_name(name).map_err(|e| anyhow::anyhow!("--instance-name: {e}"))?;
        }
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> anyhow::Result<()> {
        let url = url::Url::parse(&self.public_url).context("public_url is not a URL")?;
        if !matches!(url.scheme(), "http" | "https") {
            bail!("public_url must be http:// or https://");
        }
        if self.session_ttl_secs < 60 {
            bail!("session_ttl_secs must be at least 60");
        }
        if !(100..=60_000).contains(&self.worker_heartbeat_ms) {
            bail!("worker_heartbeat_ms must be between 100 and 60000");
        }
        if self.trial_lease_ms < 1000 || self.trial_lease_ms < self.worker_heartbeat_ms * 2 {
            bail!("trial_lease_ms must be at least 1000 and at least two heartbeat intervals");
        }
        if self.remote_failed_starts == 0 {
            bail!("remote_failed_starts must be at least 1");
        }
        if self.trial_max_attempts == 0 || self.max_package_bytes < 1024 {
            bail!("trial_max_attempts must be at least 1 and max_package_bytes at least 1024");
        }
        if self.max_episode_bytes < 1024 {
            bail!("max_episode_bytes must be at least 1024");
        }
        if let Some(hook) = &self.alert_webhook_url {
            let url = url::Url::parse(hook).context("alert_webhook_url is not a URL")?;
            if !matches!(url.scheme(), "http" | "https") {
                bail!("alert_webhook_url must be http:// or https://");
            }
        }
        if self.login_attempts_per_minute == 0 {
            bail!("login_attempts_per_minute must be at least 1");
        }
        // A broken SMTP setting is said at start, not at the first notification.
        if self.smtp_url.is_some() {
            crate::notify::email::Mailer::new(self).context("smtp_url / smtp_from")?;
        }
        Ok(())
    }

    /// Cookies get `Secure` when users reach the portal over https.
    pub fn secure_cookies(&self) -> bool {
        self.public_url.starts_with("https://")
    }

    /// A robot counts as offline once three heartbeats are missed.
    pub fn robot_stale_after_ms(&self) -> i64 {
        (self.worker_heartbeat_ms * 3) as i64
    }

    pub fn canaries(&self) -> crate::evaluation::canaries::CanaryConfig {
        crate::evaluation::canaries::CanaryConfig {
            block: self.canary_trials,
            every_trials: self.canary_every_trials,
            every_hours: self.canary_every_hours,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precedence_file_then_flags() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("portal.toml");
        std::fs::write(&file, "bind = '127.0.0.1:9000'\nsim_cells = 0\ndata_dir = '/tmp/x'\n[blob]\nkind = 's3'\nbucket = 'b'\n").unwrap();
        let storage = StorageArgs { config: Some(file), s3_endpoint: Some("http://127.0.0.1:9001".into()), ..Default::default() };
        let serve = ServeArgs { sim_cells: Some(3), ..Default::default() };
        let cfg = Config::from_args(&storage, &serve).unwrap();
        assert_eq!(cfg.bind.port(), 9000);
        assert_eq!(cfg.sim_cells, 3);
        assert_eq!(cfg.public_url, "http://127.0.0.1:9000");
        assert_eq!(cfg.storage.data_dir, PathBuf::from("/tmp/x"));
        match &cfg.storage.blob {
            BlobConfig::S3 { bucket, endpoint, .. } => {
                assert_eq!(bucket, "b");
                assert_eq!(endpoint.as_deref(), Some("http://127.0.0.1:9001"));
            }
            other => panic!("expected s3, got {other:?}"),
        }
        assert!(!cfg.secure_cookies());
    }

    #[test]
    fn database_urls() {
        assert!(matches!(database_from_url("postgres://u@localhost/db").unwrap(), DatabaseConfig::Postgres { .. }));
        assert_eq!(database_from_url("sqlite:/tmp/a.db").unwrap(), DatabaseConfig::Sqlite { path: "/tmp/a.db".into() });
        assert!(database_from_url("mysql://x").is_err());
    }

    #[test]
    fn unknown_file_keys_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("portal.toml");
        std::fs::write(&file, "bnid = '127.0.0.1:1'\n").unwrap();
        let storage = StorageArgs { config: Some(file), ..Default::default() };
        let err = Config::from_args(&storage, &ServeArgs::default()).unwrap_err();
        assert!(format!("{err:#}").contains("bnid"), "{err:#}");
    }
}
