//! Starting real servers and talking to them like a browser or a script would.

use portal::Config;
use portal::server::RunningServer;
use portal_protocol::Role;
use portal_store::{DatabaseConfig, Store, User};
use reqwest::header::{CONTENT_TYPE, HeaderMap, HeaderValue, LOCATION};
use reqwest::{Response, StatusCode, redirect};
use sqlx::Connection;

pub const PASSWORD: &str = "correct horse battery staple";

pub use portal_store::testing::TestDatabase;

/// Every file under `dir`, recursively.
pub fn files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    entries.flatten().flat_map(|e| if e.path().is_dir() { files(&e.path()) } else { vec![e.path()] }).collect()
}

/// Temporary files of uploads under a data directory (the servers' scratch directories hold
/// only their lock besides).
pub fn upload_temp_files(data_dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    files(&data_dir.join("tmp")).into_iter().filter(|p| p.file_name().is_some_and(|n| n != ".lock")).collect()
}

pub async fn test_database(dir: &std::path::Path) -> TestDatabase {
    TestDatabase::new(dir).await
}

pub struct TestServer {
    pub server: Option<RunningServer>,
    pub base: String,
    /// Holds the data directory until the test ends.
    pub _dir: tempfile::TempDir,
    pub config: Config,
    /// Dropped after the server (fields drop in order).
    pub _db: TestDatabase,
    /// Counts this server's simulated cells against [`realtime`] tests.
    _cells: Option<realtime::Cells>,
}

impl TestServer {
    pub async fn start() -> Self {
        Self::start_with(|_| {}).await
    }

    /// Starts a server after `tweak` adjusts its configuration.
    pub async fn start_with(tweak: impl FnOnce(&mut Config)) -> Self {
        portal::telemetry::init(Default::default(), "warn");
        let dir = tempfile::tempdir().expect("tempdir");
        let mut config = Config::embedded(dir.path());
        config.bind = "127.0.0.1:0".parse().unwrap();
        config.sim_cells = 0;
        // Baselines would keep the cells busy for minutes; the tests that want them say so.
        config.baselines = false;
        config.starter_demos = 0;
        config.offline_demos = 0;
        // Canary blocks would run before every test's trials; the canary tests turn them on.
        config.canary_trials = 0;
        // The server runs inside this test binary: its package checks run the real `portal`.
        config.checker_exe = Some(env!("CARGO_BIN_EXE_portal").into());
        let db = test_database(dir.path()).await;
        config.storage.database = db.config.clone();
        tweak(&mut config);
        let cells = if config.sim_cells > 0 { realtime::cells().await } else { None };
        let server = portal::start(config.clone()).await.expect("server starts");
        let base = format!("http://{}", server.addr);
        Self { server: Some(server), base, _dir: dir, config, _db: db, _cells: cells }
    }

    /// Stops the server but keeps its data, so [`Self::start_again`] can bring it back.
    pub async fn stop_server(&mut self) {
        if let Some(s) = self.server.take() {
            s.shutdown().await.expect("clean shutdown");
        }
    }

    /// Starts the server again on the same address with the same data.
    pub async fn start_again(&mut self) {
        let mut config = self.config.clone();
        config.bind = self.base.trim_start_matches("http://").parse().expect("base is an address");
        let server = portal::start(config).await.expect("server restarts");
        self.server = Some(server);
    }

    /// Registers a simulated robot cell for `tasks`; its id and token.
    pub async fn register_robot(&self, name: &str, tasks: &[&str]) -> (i64, String) {
        self.register_robot_as(name, tasks, "panda-sim", true).await
    }

    /// Registers a robot cell of any type, simulated or real; its id and token.
    pub async fn register_robot_as(&self, name: &str, tasks: &[&str], robot_type: &str, sim: bool) -> (i64, String) {
        let tasks: Vec<String> = tasks.iter().map(|s| s.to_string()).collect();
        let (robot, token) = portal::robots::register(self.store(), portal_store::AuditActor::CLI, name, robot_type, sim, &tasks)
            .await
            .unwrap_or_else(|_| panic!("registering {name}"));
        (robot.id, token)
    }

    /// Runs one SQL statement straight on the test database (bulk fixtures the API would take
    /// minutes to build).
    pub async fn execute_sql(&self, sql: &str) {
        match &self.config.storage.database {
            DatabaseConfig::Sqlite { path } => {
                let mut conn = sqlx::SqliteConnection::connect(&format!("sqlite://{}", path.display())).await.expect("the test database");
                sqlx::query(sqlx::AssertSqlSafe(sql.to_owned())).execute(&mut conn).await.expect("the statement runs");
            }
            DatabaseConfig::Postgres { url } => {
                let mut conn = sqlx::PgConnection::connect(url).await.expect("the test database");
                sqlx::query(sqlx::AssertSqlSafe(sql.to_owned())).execute(&mut conn).await.expect("the statement runs");
            }
        }
    }

    pub fn store(&self) -> &dyn Store {
        self.server.as_ref().expect("running").state.store.as_ref()
    }

    /// The robot name of this server's first simulated cell for `task`.
    pub fn cell(&self, task: &str) -> String {
        format!("sim-{task}-{}", self.server.as_ref().expect("running").instance)
    }

    /// Runs policies as this server's own cells do.
    pub fn policy_runner(&self) -> portal_policy::Runner {
        self.server.as_ref().expect("running").state.sandbox.runner(900)
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    pub async fn stop(mut self) {
        if let Some(s) = self.server.take() {
            s.shutdown().await.expect("clean shutdown");
        }
    }

    /// Creates an account directly through the account rules (as `portal admin` does).
    pub async fn create_user(&self, email: &str, role: Role) -> User {
        let input = portal::accounts::SignUp {
            email: email.into(),
            display_name: email.split('@').next().unwrap().into(),
            password: PASSWORD.into(),
        };
        match portal::accounts::sign_up(self.store(), input, role, None).await {
            Ok(u) => u,
            Err(_) => panic!("creating {email}"),
        }
    }

    /// A browser-like client (cookie jar, no automatic redirects).
    pub fn browser(&self) -> Browser {
        Browser {
            http: reqwest::Client::builder().cookie_store(true).redirect(redirect::Policy::none()).build().unwrap(),
            base: self.base.clone(),
        }
    }

    /// A client already signed in as `user`, through a session created in the store (fast:
    /// no password hashing).
    pub async fn session_for(&self, user: &User) -> Browser {
        let secret = self.session_secret(user).await;
        self.browser_with_session(&secret)
    }

    /// The cookie value of a new session for `user`.
    pub async fn session_secret(&self, user: &User) -> String {
        portal::accounts::start_session(self.store(), user, self.config.session_ttl_secs).await.expect("session")
    }

    pub fn browser_with_session(&self, secret: &str) -> Browser {
        let jar = std::sync::Arc::new(reqwest::cookie::Jar::default());
        jar.add_cookie_str(&format!("{}={secret}; Path=/", portal::context::SESSION_COOKIE), &self.base.parse().unwrap());
        Browser {
            http: reqwest::Client::builder().cookie_provider(jar).redirect(redirect::Policy::none()).build().unwrap(),
            base: self.base.clone(),
        }
    }

    /// A script's client: `Authorization: Bearer <token>`.
    pub fn api(&self, token: &str) -> reqwest::Client {
        let mut headers = HeaderMap::new();
        headers.insert(reqwest::header::AUTHORIZATION, HeaderValue::from_str(&format!("Bearer {token}")).unwrap());
        reqwest::Client::builder().default_headers(headers).redirect(redirect::Policy::none()).build().unwrap()
    }

    pub async fn token_for(&self, user: &User) -> String {
        portal::accounts::issue_api_token(self.store(), user.id, "test", None).await.expect("token").1
    }
}

#[derive(Clone)]
pub struct Browser {
    pub http: reqwest::Client,
    pub base: String,
}

impl Browser {
    pub async fn get(&self, path: &str) -> Response {
        self.http.get(format!("{}{path}", self.base)).send().await.expect("GET")
    }

    pub async fn get_text(&self, path: &str) -> (StatusCode, String) {
        let res = self.get(path).await;
        let status = res.status();
        (status, res.text().await.unwrap())
    }

    /// The CSRF token the page at `path` embeds for its forms.
    pub async fn csrf(&self, path: &str) -> String {
        let (_, html) = self.get_text(path).await;
        extract_meta_csrf(&html).expect("page has a csrf meta tag")
    }

    /// Submits a form as a browser would, with the CSRF token of the page at `from`.
    pub async fn submit(&self, from: &str, action: &str, fields: &[(&str, &str)]) -> Response {
        let csrf = self.csrf(from).await;
        let mut all: Vec<(&str, &str)> = vec![("_csrf", csrf.as_str())];
        all.extend_from_slice(fields);
        self.post_form(action, &all).await
    }

    pub async fn post_form(&self, action: &str, fields: &[(&str, &str)]) -> Response {
        self.http.post(format!("{}{action}", self.base)).form(fields).send().await.expect("POST")
    }

    pub async fn signup(&self, email: &str, name: &str, password: &str) -> Response {
        self.submit("/signup", "/signup", &[("email", email), ("display_name", name), ("password", password)]).await
    }

    pub async fn login(&self, email: &str, password: &str) -> Response {
        self.submit("/login", "/login", &[("email", email), ("password", password)]).await
    }

    pub async fn me(&self) -> Option<serde_json::Value> {
        let res = self.get("/api/v1/me").await;
        if res.status() != StatusCode::OK {
            return None;
        }
        Some(res.json().await.unwrap())
    }
}

pub fn extract_meta_csrf(html: &str) -> Option<String> {
    let start = html.find(r#"<meta name="csrf-token" content=""#)? + r#"<meta name="csrf-token" content=""#.len();
    let end = html[start..].find('"')? + start;
    Some(html[start..end].to_owned())
}

pub fn location(res: &Response) -> String {
    res.headers().get(LOCATION).and_then(|v| v.to_str().ok()).unwrap_or("").to_owned()
}

pub fn is_html(res: &Response) -> bool {
    res.headers().get(CONTENT_TYPE).and_then(|v| v.to_str().ok()).is_some_and(|v| v.starts_with("text/html"))
}

pub async fn json_error(res: Response) -> (StatusCode, String, String) {
    let status = res.status();
    let v: serde_json::Value = res.json().await.expect("JSON error body");
    (status, v["code"].as_str().unwrap_or_default().to_owned(), v["error"].as_str().unwrap_or_default().to_owned())
}

/// Whether a test that needs `what` (a PostgreSQL server, an S3 server) must be skipped: it
/// is when `available` is false, unless the variable `required_by` is `required` (CI's
/// PostgreSQL pass), which makes a missing server a failure instead of a silent pass.
pub fn skip_without(available: bool, required_by: &str, what: &str) -> bool {
    if available {
        return false;
    }
    let required = std::env::var(required_by).is_ok_and(|v| v == "required");
    assert!(!required, "{required_by}=required but this test has no {what}");
    eprintln!("skipped: this test needs {what}");
    true
}

/// A Python that can import `modules`: `PORTAL_TEST_PYTHON` or `python3`. `None` (with a note
/// on how to get them) when it cannot, unless the variable `required_by` is `required` (CI).
pub fn python_with(modules: &str, required_by: &str, install: &str) -> Option<std::path::PathBuf> {
    python_in(None, modules, required_by, install)
}

/// [`python_with`] for the interpreter `python` (else `PORTAL_TEST_PYTHON`, else `python3`).
pub fn python_in(python: Option<String>, modules: &str, required_by: &str, install: &str) -> Option<std::path::PathBuf> {
    let required = std::env::var(required_by).is_ok_and(|v| v == "required");
    let python = python.or_else(|| std::env::var("PORTAL_TEST_PYTHON").ok()).unwrap_or_else(|| "python3".into());
    let python = std::path::PathBuf::from(python);
    let ok = std::process::Command::new(&python).args(["-c", &format!("import {modules}")]).output().is_ok_and(|o| o.status.success());
    if !ok {
        assert!(!required, "{required_by}=required but {} cannot import {modules}", python.display());
        eprintln!("{} cannot import {modules}: skipping ({install})", python.display());
        return None;
    }
    Some(python)
}

/// A built-in baseline's submission (no package) of `controller` on the simulated pouring
/// board, owned by `user_id`.
pub fn baseline_submission(user_id: i64, controller: &str) -> portal_store::NewSubmission {
    portal_store::NewSubmission {
        user_id,
        task: "pouring".into(),
        cell_class: portal_protocol::CellClass::sim_default(),
        name: format!("baseline {controller}"),
        method: "built-in baseline".into(),
        representation: "none".into(),
        description: String::new(),
        paper_url: String::new(),
        code_url: String::new(),
        anonymous: false,
        visibility: portal_protocol::EntryVisibility::Public,
        baseline: Some(controller.into()),
        package_key: None,
        package_sha256: String::new(),
        package_bytes: 0,
        manifest: "{}".into(),
        inference_ms: None,
        rerun_of: None,
        max_sessions: None,
        secret: None,
        paused: None,
    }
}

/// A webhook receiver standing in for the lab's chat or pager: its URL, and the bodies it got.
pub async fn webhook() -> (String, tokio::sync::mpsc::UnboundedReceiver<String>) {
    let (tx, received) = tokio::sync::mpsc::unbounded_channel::<String>();
    let hook = axum::Router::new().route(
        "/hook",
        axum::routing::post(move |body: String| {
            let _ = tx.send(body);
            async { "ok" }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/hook", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, hook).await });
    (url, received)
}

/// Tests that judge a cell's wall-clock control rate (a teleop take must keep 84 % of it to
/// pass QA) run while no other test's simulated cells compete for the CPU, as a real cell has
/// its own computer. Other tests hold [`Cells`] while their servers run cells or a browser runs
/// (`browser::Chrome`); a real-time test
/// holds [`Alone`]. Both waits are bounded, so a test that starts a second server while a
/// real-time test waits (neither can then go on) only costs time, never hangs.
pub mod realtime {
    use std::cell::Cell;
    use std::sync::Mutex;
    use std::time::{Duration, Instant};

    #[derive(Default)]
    struct Gate {
        /// Servers running simulated cells.
        cells: usize,
        /// A real-time test waits or runs.
        alone: bool,
    }

    static GATE: Mutex<Gate> = Mutex::new(Gate { cells: 0, alone: false });
    const POLL: Duration = Duration::from_millis(50);

    thread_local! {
        /// Set on the real-time test's own thread: its own cells do not wait for it.
        static HOLDER: Cell<bool> = const { Cell::new(false) };
        /// [`Cells`] this test's thread holds: a test already competing does not wait for a
        /// real-time test (that one waits for it), so the two never wait for each other.
        static HELD: Cell<usize> = const { Cell::new(0) };
    }

    fn gate() -> std::sync::MutexGuard<'static, Gate> {
        GATE.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A server's simulated cells, counted until dropped.
    pub struct Cells(());

    impl Drop for Cells {
        fn drop(&mut self) {
            HELD.with(|h| h.set(h.get().saturating_sub(1)));
            gate().cells -= 1;
        }
    }

    /// Waits (at most two minutes) while a real-time test runs, then counts a server's cells.
    pub async fn cells() -> Option<Cells> {
        if HOLDER.with(Cell::get) {
            return None;
        }
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            {
                let mut g = gate();
                if !g.alone || HELD.with(Cell::get) > 0 || Instant::now() > deadline {
                    g.cells += 1;
                    HELD.with(|h| h.set(h.get() + 1));
                    return Some(Cells(()));
                }
            }
            tokio::time::sleep(POLL).await;
        }
    }

    /// The CPU to this test's cells, until dropped.
    pub struct Alone(());

    impl Drop for Alone {
        fn drop(&mut self) {
            HOLDER.with(|h| h.set(false));
            gate().alone = false;
        }
    }

    /// Waits for any other real-time test, then (at most three minutes) for every other
    /// test's cells to stop.
    pub async fn alone() -> Alone {
        loop {
            {
                let mut g = gate();
                if !g.alone {
                    g.alone = true;
                    break;
                }
            }
            tokio::time::sleep(POLL).await;
        }
        HOLDER.with(|h| h.set(true));
        let guard = Alone(());
        let deadline = Instant::now() + Duration::from_secs(180);
        while gate().cells > 0 && Instant::now() < deadline {
            tokio::time::sleep(POLL).await;
        }
        guard
    }
}
