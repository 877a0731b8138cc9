//! The `portal` command line: `serve`, and `admin` commands that work on the same data
//! directory or database without a running server.

use std::io::Read;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use portal_protocol::Role;
use portal_store::AuditActor;

use crate::accounts::{self, SignUp};
use crate::config::{Config, ServeArgs, StorageArgs, StorageConfig};

#[derive(Debug, Parser)]
#[command(name = "portal", version, about = "Robot Benchmark Portal")]
pub struct Cli {
    #[command(flatten)]
    storage: StorageArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
// Parsed once at start-up: the size of the largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
enum Command {
    /// Run the web portal.
    Serve(ServeArgs),
    /// Run a robot cell's worker, connected to a portal.
    Worker(WorkerArgs),
    /// Administrative tasks on the portal's data (no running server needed).
    #[command(subcommand)]
    Admin(AdminCommand),
    /// Run a policy under resource limits, answering queries on standard input and output
    /// (what workers and the offline metric start for every policy; `portal_policy::isolated`).
    #[command(hide = true)]
    PolicyRunner(PolicyRunnerArgs),
}

#[derive(Debug, clap::Args)]
struct PolicyRunnerArgs {
    #[arg(long)]
    memory_bytes: u64,
    #[arg(long)]
    cpu_secs: u64,
    #[arg(long)]
    max_model_bytes: u64,
    package: std::path::PathBuf,
}

#[derive(Debug, clap::Args)]
struct WorkerArgs {
    /// The portal's URL, e.g. http://127.0.0.1:8080. Repeat it (or separate with commas) for
    /// several servers of one portal: a lost connection moves on to the next.
    #[arg(long, env = "PORTAL_WORKER_SERVER", value_delimiter = ',', required = true)]
    server: Vec<String>,
    /// The robot token from `portal admin create-robot` or the admin robot page; with
    /// `--cells N`, one per cell (repeat the flag, or separate them with commas).
    #[arg(long, env = "PORTAL_WORKER_TOKEN", hide_env_values = true, value_delimiter = ',', required_unless_present = "token_file")]
    token: Vec<String>,
    /// A file with the robot tokens, one per line (one per cell).
    #[arg(long, conflicts_with = "token")]
    token_file: Option<std::path::PathBuf>,
    /// Simulated cells this process runs, one robot (and token) each, each on its own thread:
    /// a many-core machine as a rack of cells. With --sim only.
    #[arg(long, default_value_t = 1, requires = "sim")]
    cells: u32,
    /// Run the simulated cell for this task (scooping or pouring).
    #[arg(long, conflicts_with = "driver", required_unless_present = "driver")]
    sim: Option<portal_protocol::Task>,
    /// Drive a real robot through its driver process (docs/driver-protocol.md), listening at
    /// unix:PATH or tcp://HOST:PORT.
    #[arg(long)]
    driver: Option<portal_worker::bridge::DriverAddr>,
    /// Longest pause between reconnection attempts, in seconds.
    #[arg(long, default_value_t = 30)]
    max_backoff_secs: u64,
    /// Where recordings wait until the portal confirms their upload; whatever is left there
    /// is uploaded at the next start.
    #[arg(long, env = "PORTAL_WORKER_SPOOL_DIR", default_value = "worker-spool")]
    spool_dir: std::path::PathBuf,
    /// Memory (address space) a trial's policy process may use, in MiB.
    #[arg(long, default_value_t = 4096)]
    policy_memory_mib: u64,
    /// CPU time a trial's policy process may use over the whole trial, in seconds.
    #[arg(long, default_value_t = 900)]
    policy_cpu_secs: u64,
    /// Wall-clock time the policy may take to answer one query, in milliseconds; a slower
    /// answer fails the trial as the policy's fault.
    #[arg(long, default_value_t = 2000)]
    policy_query_timeout_ms: u64,
}

#[derive(Debug, Subcommand)]
enum AdminCommand {
    /// Create an account; the password is read from the first line of standard input.
    CreateUser {
        #[arg(long)]
        email: String,
        #[arg(long, default_value = "researcher")]
        role: Role,
        /// Display name [default: the part of the email before @].
        #[arg(long)]
        name: Option<String>,
    },
    /// Create an API token for an account and print it (and nothing else) on standard output.
    CreateToken {
        #[arg(long)]
        email: String,
        #[arg(long, default_value = "command line")]
        name: String,
        /// Days until the token expires [default: never].
        #[arg(long)]
        expires_days: Option<u32>,
    },
    /// Register a robot cell and print its token (and nothing else) on standard output.
    CreateRobot {
        #[arg(long)]
        name: String,
        /// A task the cell can run (scooping, pouring); repeat for several.
        #[arg(long = "task", required = true)]
        tasks: Vec<String>,
        /// The cell is simulated.
        #[arg(long)]
        sim: bool,
        /// Robot model [default: panda-sim with --sim, panda otherwise].
        #[arg(long)]
        robot_type: Option<String>,
    },
    /// Change an account's role.
    SetRole {
        #[arg(long)]
        email: String,
        #[arg(long)]
        role: Role,
    },
    /// Set a robot's mode: evaluation (the scheduler leases it trials), teleop (operators drive
    /// it) or maintenance. Refused while the robot runs a trial, unless the mode is evaluation.
    SetMode {
        /// The robot's name, e.g. sim-scooping.
        #[arg(long)]
        robot: String,
        #[arg(long)]
        mode: portal_protocol::RobotMode,
    },
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    // No runtime, no threads: the checker limits its own address space first.
    if let Command::PolicyRunner(a) = &cli.command {
        return crate::evaluation::sandbox::runner_main(&a.package, a.memory_bytes, a.cpu_secs, a.max_model_bytes);
    }
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: starting the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(dispatch(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The worker's robot tokens, exactly one per cell.
fn worker_tokens(args: &WorkerArgs) -> anyhow::Result<Vec<String>> {
    let tokens: Vec<String> = match &args.token_file {
        Some(path) => std::fs::read_to_string(path)
            .with_context(|| format!("reading the token file {}", path.display()))?
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(str::to_owned)
            .collect(),
        None => args.token.iter().map(|t| t.trim().to_owned()).filter(|t| !t.is_empty()).collect(),
    };
    let cells = args.cells.max(1) as usize;
    if tokens.len() != cells {
        bail!(
            "--cells {cells} needs {cells} robot token{} (one per cell), but {} {} given; repeat --token or use --token-file",
            if cells == 1 { "" } else { "s" },
            tokens.len(),
            if tokens.len() == 1 { "was" } else { "were" }
        );
    }
    Ok(tokens)
}

async fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::PolicyRunner(_) => unreachable!("handled before the runtime starts"),
        Command::Serve(args) => {
            let config = Config::from_args(&cli.storage, &args)?;
            crate::telemetry::init(config.log_format, "info,sqlx=warn,tower_http=warn");
            crate::server::serve(config).await
        }
        Command::Worker(args) => {
            crate::telemetry::init(Default::default(), "info");
            let tokens = worker_tokens(&args)?;
            let config = |token: String, spool_dir: std::path::PathBuf| portal_worker::WorkerConfig {
                servers: args.server.clone(),
                token,
                max_backoff: std::time::Duration::from_secs(args.max_backoff_secs.max(1)),
                spool_dir,
                policies: portal_policy::Runner {
                    exe: std::env::current_exe().unwrap_or_else(|_| "portal".into()),
                    limits: portal_policy::isolated::Limits {
                        memory_bytes: args.policy_memory_mib << 20,
                        cpu_secs: args.policy_cpu_secs.max(1),
                        load_timeout: std::time::Duration::from_secs(120),
                        query_timeout: std::time::Duration::from_millis(args.policy_query_timeout_ms.max(1)),
                        max_model_bytes: args.policy_memory_mib << 20,
                    },
                },
            };
            let (stop, stopped) = tokio::sync::watch::channel(false);
            let signals = crate::server::ShutdownSignals::install()?;
            tokio::spawn(async move {
                signals.wait().await;
                let _ = stop.send(true);
            });
            match (args.sim, args.driver.clone()) {
                (Some(task), _) => {
                    // Each cell its own robot, spool and link; one refused cell stops only itself.
                    let mut cells = tokio::task::JoinSet::new();
                    for (i, token) in tokens.into_iter().enumerate() {
                        let spool = if args.cells > 1 { args.spool_dir.join(format!("cell-{i}")) } else { args.spool_dir.clone() };
                        let (config, stopped) = (config(token, spool), stopped.clone());
                        cells.spawn(async move { (i, portal_worker::run(config, portal_worker::SimRobot::new(task), stopped).await) });
                    }
                    let mut failed = 0;
                    while let Some(done) = cells.join_next().await {
                        if let (i, Err(e)) = done? {
                            eprintln!("error: cell {i}: {e}");
                            failed += 1;
                        }
                    }
                    if failed > 0 {
                        bail!("{failed} of {} cells stopped with an error", args.cells);
                    }
                }
                (None, Some(addr)) => {
                    let robot = tokio::task::spawn_blocking(move || portal_worker::bridge::DriverRobot::connect(addr))
                        .await?
                        .context("connecting to the robot's driver")?;
                    let token = tokens.into_iter().next().expect("one token, checked");
                    portal_worker::run(config(token, args.spool_dir.clone()), robot, stopped).await?
                }
                (None, None) => bail!("pass --sim TASK or --driver ADDRESS"),
            }
            Ok(())
        }
        Command::Admin(cmd) => {
            crate::telemetry::init(Default::default(), "warn");
            let storage = StorageConfig::from_args(&cli.storage)?;
            let store =
                portal_store::open(&storage.database).await.with_context(|| format!("opening database {}", storage.database.describe()))?;
            let result = admin(store.as_ref(), cmd).await;
            store.close().await;
            result
        }
    }
}

fn read_password() -> anyhow::Result<String> {
    let mut input = String::new();
    std::io::stdin().take(4096).read_to_string(&mut input).context("reading the password from standard input")?;
    let line = input.lines().next().unwrap_or("").to_owned();
    if line.is_empty() {
        bail!("no password given: pipe it on standard input, e.g. `echo 'pass phrase' | portal admin create-user ...`");
    }
    Ok(line)
}

async fn admin(store: &dyn portal_store::Store, cmd: AdminCommand) -> anyhow::Result<()> {
    match cmd {
        AdminCommand::CreateUser { email, role, name } => {
            let password = read_password()?;
            let display_name = name.unwrap_or_else(|| email.trim().split('@').next().unwrap_or("").to_owned());
            let input = SignUp { email, display_name, password };
            let user = accounts::sign_up(store, input, role, Some(AuditActor::CLI)).await.map_err(crate::error::AppError::from)?;
            println!("created user #{} <{}> with role {}", user.id, user.email, user.role);
        }
        AdminCommand::CreateToken { email, name, expires_days } => {
            let user = user_by_email(store, &email).await?;
            let (_, secret) = accounts::issue_api_token(store, user.id, &name, expires_days).await?;
            println!("{secret}");
        }
        AdminCommand::CreateRobot { name, tasks, sim, robot_type } => {
            let robot_type = robot_type.unwrap_or_else(|| if sim { "panda-sim" } else { "panda" }.into());
            let (_, secret) = crate::robots::register(store, AuditActor::CLI, &name, &robot_type, sim, &tasks).await?;
            println!("{secret}");
        }
        AdminCommand::SetRole { email, role } => {
            let user = user_by_email(store, &email).await?;
            let user = store.set_user_role(AuditActor::CLI, user.id, role).await?;
            println!("user #{} <{}> now has role {}", user.id, user.email, user.role);
        }
        AdminCommand::SetMode { robot, mode } => {
            let found = store.robots().await?.into_iter().find(|r| r.name == robot.trim());
            let found = found.with_context(|| format!("no robot named {}", robot.trim()))?;
            let robot = store.set_robot_mode(AuditActor::CLI, found.id, mode, "from the command line").await?;
            println!("robot #{} {} is in {} mode", robot.id, robot.name, robot.mode);
        }
    }
    Ok(())
}

async fn user_by_email(store: &dyn portal_store::Store, email: &str) -> anyhow::Result<portal_store::User> {
    let email = email.trim().to_lowercase();
    let creds = store.credentials_by_email(&email).await?;
    creds.map(|c| c.user).with_context(|| format!("no account with email {email}"))
}
