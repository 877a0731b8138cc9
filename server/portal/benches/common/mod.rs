//! What several benchmarks share.

/// A memory figure of this process from `/proc/self/status` (`VmRSS`, `VmHWM`, ...) in MiB;
/// NaN where `/proc` has none.
pub fn status_mib(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.strip_prefix(field).is_some_and(|rest| rest.starts_with(':')))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// The `n`th (from 1) positional argument, or `default`: `cargo bench` adds `--bench`, which
/// is skipped wherever it stands (the binary may also be run by hand).
#[allow(dead_code)] // not every benchmark takes positional arguments
pub fn arg<T: std::str::FromStr>(n: usize, default: T) -> T {
    std::env::args().skip(1).filter(|a| a != "--bench").nth(n - 1).and_then(|a| a.parse().ok()).unwrap_or(default)
}

/// The process's peak resident memory.
#[allow(dead_code)] // not every benchmark reports the peak
pub fn vm_hwm_mib() -> f64 {
    status_mib("VmHWM")
}

/// A fresh database for a benchmark: PostgreSQL with `PORTAL_TEST_DATABASE_URL`, else a SQLite
/// file in `dir`.
#[allow(dead_code)] // not every benchmark has a database of its own
pub async fn database(dir: &std::path::Path, label: &str) -> portal_store::DatabaseConfig {
    match std::env::var("PORTAL_TEST_DATABASE_URL") {
        Ok(url) if !url.is_empty() => {
            use sqlx::Connection;
            let name = format!("portal_bench_{label}_{}", std::process::id());
            let mut conn = sqlx::PgConnection::connect(&url).await.unwrap();
            sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE \"{name}\""))).execute(&mut conn).await.unwrap();
            let mut u = url::Url::parse(&url).unwrap();
            u.set_path(&format!("/{name}"));
            portal_store::DatabaseConfig::Postgres { url: u.to_string() }
        }
        _ => portal_store::DatabaseConfig::Sqlite { path: dir.join("portal.db") },
    }
}

/// A queued submission with no package (the benchmark's cells answer without running it).
#[allow(dead_code)]
pub fn queued_submission(user_id: i64, task: &str, n: usize) -> portal_store::NewSubmission {
    portal_store::NewSubmission {
        user_id,
        task: task.into(),
        cell_class: portal_protocol::CellClass::sim_default(),
        name: format!("bench {n}"),
        method: String::new(),
        representation: String::new(),
        description: String::new(),
        paper_url: String::new(),
        code_url: String::new(),
        anonymous: false,
        visibility: portal_protocol::EntryVisibility::Public,
        baseline: None,
        package_key: None,
        package_sha256: "0".repeat(64),
        package_bytes: 0,
        manifest: "{}".into(),
        inference_ms: None,
        rerun_of: None,
        max_sessions: None,
        secret: None,
        paused: None,
    }
}

/// Registers simulated robots `{prefix}-0`… for `task`; their tokens.
#[allow(dead_code)]
pub async fn register_robots(store: &dyn portal_store::Store, prefix: &str, n: usize, task: &str) -> Vec<String> {
    register_cells(store, prefix, n, "panda-sim", task).await.into_iter().map(|(_, token)| token).collect()
}

/// Registers simulated robots `{prefix}-000`… of `robot_type` for `task`; each with its token.
#[allow(dead_code)]
pub async fn register_cells(
    store: &dyn portal_store::Store,
    prefix: &str,
    n: usize,
    robot_type: &str,
    task: &str,
) -> Vec<(portal_store::Robot, String)> {
    let mut cells = Vec::new();
    for i in 0..n {
        let name = format!("{prefix}-{i:03}");
        cells.push(
            portal::robots::register(store, portal_store::AuditActor::CLI, &name, robot_type, true, &[task.into()]).await.ok().unwrap(),
        );
    }
    cells
}

/// A simulated cell's worker connection that has said hello (`robot_type`, one `task`).
#[allow(dead_code)]
pub async fn connect_worker(
    base: &str,
    token: &str,
    robot_type: &str,
    task: &str,
) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>> {
    use futures::SinkExt;
    use portal_protocol::worker::{self, WorkerMessage};
    use tokio_tungstenite::tungstenite::{Message, client::IntoClientRequest};
    let mut req = format!("{}/api/v1/worker", base.replace("http://", "ws://")).into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", worker::SUBPROTOCOL.parse().unwrap());
    // Nagle off, as the real worker's link has it: a result and the heartbeat right behind it
    // would otherwise wait for the server's delayed ACK (40 ms) on every trial.
    let (mut ws, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
    let hello = WorkerMessage::Hello {
        protocol: worker::VERSION,
        robot_type: robot_type.into(),
        tasks: vec![task.into()],
        cameras: vec!["front".into()],
        sim: true,
        agent: "bench".into(),
    };
    ws.send(Message::text(hello.encode())).await.unwrap();
    ws
}

/// The embedded configuration of a bench's portal on loopback (any port) that does nothing by
/// itself: no simulated cells, baselines, canary blocks, starter or offline demonstrations.
#[allow(dead_code)]
pub fn quiet_config(dir: &std::path::Path) -> portal::Config {
    let mut config = portal::Config::embedded(dir);
    config.bind = "127.0.0.1:0".parse().unwrap();
    config.sim_cells = 0;
    config.baselines = false;
    config.canary_trials = 0;
    config.starter_demos = 0;
    config.offline_demos = 0;
    config
}

/// A user of `role` signed up as `name@example.org`, and an API token of theirs.
#[allow(dead_code)]
pub async fn user_with_token(store: &dyn portal_store::Store, name: &str, role: portal_protocol::Role) -> (portal_store::User, String) {
    let input = portal::accounts::SignUp {
        email: format!("{name}@example.org"),
        display_name: name.into(),
        password: "a long bench password".into(),
    };
    let user = portal::accounts::sign_up(store, input, role, None).await.ok().unwrap();
    let token = portal::accounts::issue_api_token(store, user.id, "bench", None).await.ok().unwrap().1;
    (user, token)
}

/// Serves one openpi session on `ws`: empty metadata first, then `answer(frame)` to every
/// binary frame, as an openpi policy server does.
#[allow(dead_code)]
pub async fn serve_session<S>(mut ws: tokio_tungstenite::WebSocketStream<S>, answer: fn(&[u8]) -> Vec<u8>)
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
{
    use futures::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let metadata = portal_remote::msgpack::encode(&portal_remote::msgpack::Value::Map(vec![]));
    if ws.send(Message::binary(metadata)).await.is_err() {
        return;
    }
    while let Some(Ok(m)) = ws.next().await {
        if let Message::Binary(frame) = m
            && ws.send(Message::binary(answer(&frame))).await.is_err()
        {
            return;
        }
    }
}

/// An openpi-compatible policy server on loopback answering every observation with `answer`;
/// its address.
#[allow(dead_code)]
pub async fn policy_server(answer: fn(&[u8]) -> Vec<u8>) -> std::net::SocketAddr {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        while let Ok((tcp, _)) = listener.accept().await {
            let _ = tcp.set_nodelay(true);
            tokio::spawn(async move {
                if let Ok(ws) = tokio_tungstenite::accept_async(tcp).await {
                    serve_session(ws, answer).await;
                }
            });
        }
    });
    addr
}
