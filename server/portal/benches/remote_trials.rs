//! A whole grid of a remote policy against the same policy as an ONNX package, wall time
//! (`docs/benchmarks.md`, `docs/remote-policies.md`).
//!
//! `cargo bench -p portal --bench remote_trials [-- rounds]` (default 2).
//!
//! One portal with its in-process simulated pouring cell. Each round submits the example ONNX
//! package (`valid.onnx`, run in its limited child process) and its remote twin (the same
//! computation served by a Rust openpi-compatible server on loopback, reached through
//! `portal_remote` exactly as a cell reaches any policy server), one after the other, in
//! alternating order, and times each submission's 36 trials from creation to its last result.
//! Both run the same trials and score the same; the ratio is what being remote costs a grid.

mod common;

use std::time::{Duration, Instant};

use portal_policy::remote::{Image, RemoteManifest, Resize};
use portal_protocol::Role;
use portal_remote::msgpack::{NdArray, Value};

/// valid.onnx's computation: hold the joints, nudge the last by 0.01 × the image's mean.
fn hold(obs: &Value) -> Vec<u8> {
    let Some(Value::NdArray(joints)) = obs.get("observation/joint_position") else { panic!("no joints") };
    let Some(Value::NdArray(image)) = obs.get("observation/image") else { panic!("no image") };
    let joints = joints.to_f32();
    let mean = image.data.iter().map(|v| f32::from(*v) / 255.0).sum::<f32>() / image.data.len() as f32;
    let mut step = [0f32; 8];
    step[..7].copy_from_slice(&joints);
    step[6] = joints[6] + 0.01 * mean;
    let chunk: Vec<f32> = (0..8).flat_map(|_| step).collect();
    portal_remote::msgpack::encode(&Value::Map(vec![(Value::str("actions"), Value::NdArray(NdArray::f32(vec![8, 8], &chunk)))]))
}

async fn grid(client: &reqwest::Client, base: &str, token: &str, store: &dyn portal_store::Store, name: &str, package: Vec<u8>) -> f64 {
    let started = Instant::now();
    let form = reqwest::multipart::Form::new()
        .text("task", "pouring")
        .text("name", name.to_owned())
        .part("package", reqwest::multipart::Part::bytes(package).file_name("p.tar"));
    let res = client.post(format!("{base}/api/v1/submissions")).bearer_auth(token).multipart(form).send().await.unwrap();
    assert_eq!(res.status(), 201, "{}", res.text().await.unwrap());
    let id = res.json::<portal_protocol::api::SubmissionCreated>().await.unwrap().id;
    loop {
        if store.submission(id).await.unwrap().unwrap().state == portal_protocol::SubmissionState::Finished {
            let took = started.elapsed().as_secs_f64();
            // Every trial ran to its end: a policy failing fast would only look quick.
            let trials = store.trials(id).await.unwrap();
            assert!(
                trials.iter().all(|t| t.state == portal_protocol::TrialState::Finished && t.reward_g.is_some()),
                "{name}: not every trial ran"
            );
            return took;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::main]
async fn main() {
    let rounds: usize = common::arg(1, 2);
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::quiet_config(dir.path());
    config.sim_cells = 2; // scooping, pouring: the pouring cell runs every trial
    config.allow_private_policy_hosts = true;
    config.checker_exe = Some(env!("CARGO_BIN_EXE_portal").into());
    (config.submissions_per_day, config.concurrent_submissions) = (1000, 1000);
    let server = portal::start(config).await.unwrap();
    let store = server.state.store.clone();
    let base = format!("http://{}", server.addr);
    let (_, token) = common::user_with_token(store.as_ref(), "bench", Role::Researcher).await;
    let client = reqwest::Client::new();
    let onnx = client.get(format!("{base}/api/v1/tasks/pouring/example-policy")).send().await.unwrap().bytes().await.unwrap().to_vec();
    let addr = common::policy_server(|frame| hold(&portal_remote::msgpack::decode(frame).unwrap())).await;
    let mut m = RemoteManifest::example(portal_protocol::Task::Pouring, &format!("ws://{addr}"));
    m.observation.images.insert("front".into(), Image { key: "observation/image".into(), width: 64, height: 64, resize: Resize::Stretch });
    let remote = portal_policy::package::write_remote(&m);
    // Let the cells connect and settle.
    tokio::time::sleep(Duration::from_secs(3)).await;

    let (mut onnx_s, mut remote_s) = (Vec::new(), Vec::new());
    for round in 0..rounds {
        let first_onnx = round % 2 == 0;
        for onnx_turn in [first_onnx, !first_onnx] {
            if onnx_turn {
                onnx_s.push(grid(&client, &base, &token, store.as_ref(), &format!("onnx {round}"), onnx.clone()).await);
            } else {
                remote_s.push(grid(&client, &base, &token, store.as_ref(), &format!("remote {round}"), remote.clone()).await);
            }
        }
        println!("round {round}: ONNX {:.1} s, remote {:.1} s for 36 trials", onnx_s[round], remote_s[round]);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (o, r) = (median(&mut onnx_s), median(&mut remote_s));
    println!("36 pouring trials, median of {rounds} rounds: ONNX {o:.1} s, remote {r:.1} s (×{:.2})", r / o);
    let _ = server.shutdown().await;
}
