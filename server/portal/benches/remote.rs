//! Remote policies: what the portal's client and the agent relay add to a query
//! (`docs/benchmarks.md`, `docs/remote-policies.md`).
//!
//! `cargo bench -p portal --bench remote [-- queries]` (default 500).
//!
//! One query is a 320×240 camera frame padded to a 224×224×3 image with the joints and the
//! gripper, answered by an 8×8 chunk, against a Rust policy server on loopback that answers
//! every observation at once with the same pre-encoded reply. In one run:
//!
//! - **Baseline**: a plain WebSocket client sending the observation's bytes (encoded once) and
//!   waiting for the reply's bytes: the cost of the bytes themselves.
//! - **Client**: the cell's path, `portal_remote` end to end: resizing, encoding, the session's
//!   lock-step query with its deadline, decoding and checking the reply.
//! - **Agent relay**: the same client through a running portal to an agent (a Rust stand-in for
//!   `portal-client serve-policy` answering as the server does): cell → portal → agent → portal →
//!   cell, against the client straight to the server.

mod common;

use std::time::Instant;

use futures::{SinkExt, StreamExt};
use portal_policy::remote::{Image, RemoteManifest, Resize};
use portal_policy::{Frame, Observation};
use portal_protocol::{RobotMode, Role};
use portal_remote::msgpack::{NdArray, Value};
use portal_store::AuditActor;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn summary(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (percentile(&v, 0.5), percentile(&v, 0.99))
}

fn contract() -> RemoteManifest {
    let mut m = RemoteManifest::example(portal_protocol::Task::Pouring, "ws://127.0.0.1:1");
    m.observation.images.insert("front".into(), Image { key: "observation/image".into(), width: 224, height: 224, resize: Resize::Pad });
    m
}

fn reply() -> Vec<u8> {
    portal_remote::msgpack::encode(&Value::Map(vec![
        (Value::str("actions"), Value::NdArray(NdArray::f32(vec![8, 8], &[0.1; 64]))),
        (Value::str("server_timing"), Value::Map(vec![(Value::str("infer_ms"), Value::F64(0.0))])),
    ]))
}

/// `queries` round trips of the plain client; milliseconds each.
async fn baseline(addr: std::net::SocketAddr, observation: &[u8], queries: usize) -> Vec<f64> {
    let (mut ws, _) = tokio_tungstenite::connect_async_with_config(format!("ws://{addr}"), None, true).await.unwrap();
    ws.next().await.unwrap().unwrap(); // the metadata
    let mut out = Vec::with_capacity(queries);
    for _ in 0..queries {
        let t = Instant::now();
        ws.send(Message::binary(observation.to_vec())).await.unwrap();
        let _reply = ws.next().await.unwrap().unwrap();
        out.push(t.elapsed().as_secs_f64() * 1e3);
    }
    out
}

/// `queries` round trips of the cell's client on `session`; milliseconds each.
async fn client(m: &RemoteManifest, mut session: portal_remote::Session, frame: &[u8], queries: usize) -> Vec<f64> {
    let frames = [Frame { camera: "front", rgb: frame, width: 320, height: 240 }];
    let obs = Observation { frames: &frames, joints: [0.1; 7], gripper: 1.0 };
    let mut out = Vec::with_capacity(queries);
    for _ in 0..queries {
        let t = Instant::now();
        let body = portal_remote::observation::encode(m, &obs).unwrap();
        let r = session.infer(body, std::time::Duration::from_secs(5)).await.unwrap();
        let decoded = portal_remote::observation::decode(m, &r.value).unwrap();
        assert_eq!(decoded.actions.len(), 8);
        out.push(t.elapsed().as_secs_f64() * 1e3);
    }
    out
}

/// A stand-in for `portal-client serve-policy`: holds the control socket and serves every
/// session it is asked for.
async fn agent(base: String, token: String, submission: i64) {
    let ws_base = base.replace("http://", "ws://");
    let mut req = format!("{ws_base}/api/v1/submissions/{submission}/agent").into_client_request().unwrap();
    req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    req.headers_mut().insert("sec-websocket-protocol", "portal.agent.v1".parse().unwrap());
    let (mut control, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
    while let Some(Ok(Message::Text(t))) = control.next().await {
        let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
        if v["type"] == "open" {
            let mut req = format!("{ws_base}/api/v1/submissions/{submission}/agent/sessions/{}", v["session"].as_str().unwrap())
                .into_client_request()
                .unwrap();
            req.headers_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
            let (ws, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.unwrap();
            tokio::spawn(common::serve_session(ws, |_| reply()));
        }
    }
}

#[tokio::main]
async fn main() {
    let queries: usize = common::arg(1, 500);
    let m = contract();
    let frame: Vec<u8> = (0..320 * 240 * 3).map(|i| (i % 251) as u8).collect();
    let frames = [Frame { camera: "front", rgb: &frame, width: 320, height: 240 }];
    let observation = portal_remote::observation::encode(&m, &Observation { frames: &frames, joints: [0.1; 7], gripper: 1.0 }).unwrap();
    let addr = common::policy_server(|_| reply()).await;
    let url = format!("ws://{addr}");
    let options = portal_remote::remote::Options {
        api_key: None,
        allow_private: true,
        limits: portal_remote::Limits::default(),
        query_timeout: std::time::Duration::from_secs(5),
    };

    // The portal with one robot holding a trial of a submission served by an agent.
    let dir = tempfile::tempdir().unwrap();
    let config = common::quiet_config(dir.path());
    let server = portal::start(config).await.unwrap();
    let store = server.state.store.clone();
    let base = format!("http://{}", server.addr);
    let (owner, token) = common::user_with_token(store.as_ref(), "owner", Role::Admin).await;
    let (robot, robot_token) =
        portal::robots::register(store.as_ref(), AuditActor::CLI, "cell", "panda-sim", true, &["pouring".into()]).await.ok().unwrap();
    store.set_robot_mode(AuditActor::CLI, robot.id, RobotMode::Evaluation, "bench").await.unwrap();
    let mut served = m.clone();
    served.remote.url = None;
    served.remote.agent = true;
    let new = portal_store::NewSubmission {
        manifest: serde_json::to_string(&served).unwrap(),
        ..common::queued_submission(owner.id, "pouring", 0)
    };
    let sub = store.create_submission(new, None, portal_store::now_millis()).await.unwrap();
    let terms = portal_store::LeaseTerms { now: portal_store::now_millis(), lease_ms: 600_000, usage_window_ms: 3_600_000 };
    let trial = store
        .lease_trial(robot.id, &portal_protocol::CellClass::sim_default(), &[portal_protocol::Task::Pouring], "bench", terms)
        .await
        .unwrap()
        .expect("the agent's trial is leased");
    tokio::spawn(agent(base.clone(), token, sub.id));
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let relay = format!("{}/api/v1/worker/trials/{}/policy", base.replace("http://", "ws://"), trial.id);

    // Warm-up, then the three measured in turn, three rounds, medians of the rounds.
    let mut rows: Vec<(&str, Vec<(f64, f64)>)> = vec![("baseline", vec![]), ("client", vec![]), ("relay", vec![])];
    for round in 0..4 {
        let b = summary(baseline(addr, &observation, queries).await);
        let c = summary(client(&m, portal_remote::remote::open(&url, &options).await.unwrap(), &frame, queries).await);
        let r = summary(
            client(&m, portal_remote::remote::open_relayed(&relay, &robot_token, options.limits).await.unwrap(), &frame, queries).await,
        );
        if round > 0 {
            rows[0].1.push(b);
            rows[1].1.push(c);
            rows[2].1.push(r);
        }
    }
    let median = |v: &[(f64, f64)], p99: bool| {
        let mut x: Vec<f64> = v.iter().map(|(a, b)| if p99 { *b } else { *a }).collect();
        x.sort_by(f64::total_cmp);
        x[x.len() / 2]
    };
    println!(
        "remote policy query: {} B observation (224×224×3 padded from 320×240), {} B reply (8×8), {queries} queries × 3 rounds",
        observation.len(),
        reply().len()
    );
    println!("{:<10} {:>9} {:>9}", "path", "p50 ms", "p99 ms");
    for (name, v) in &rows {
        println!("{:<10} {:>9.3} {:>9.3}", name, median(v, false), median(v, true));
    }
    let (b50, b99) = (median(&rows[0].1, false), median(&rows[0].1, true));
    let (c50, c99) = (median(&rows[1].1, false), median(&rows[1].1, true));
    let (r50, r99) = (median(&rows[2].1, false), median(&rows[2].1, true));
    println!(
        "client adds {:.3} ms at p50, {:.3} ms at p99 over the plain WebSocket (×{:.2} at p99); goal ≤ 1 ms at p99",
        c50 - b50,
        c99 - b99,
        c99 / b99
    );
    println!(
        "the relay adds {:.3} ms at p50, {:.3} ms at p99 over the client alone (×{:.2} at p99); goal ≤ 2 ms at p99",
        r50 - c50,
        r99 - c99,
        r99 / c99
    );
    let _ = server.shutdown().await;
}
