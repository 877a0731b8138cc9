//! Stop means stop, on any server: two servers of one portal on one database, the robot's worker
//! connected to A, the admin and the console on B. An e-stop, a mode change and a take-over
//! clicked on B reach A at once (not at the next lock renewal); an e-stop also ends an
//! evaluation trial, and one that cannot be delivered quarantines the robot.

use std::time::{Duration, Instant};

use futures::SinkExt;
use portal_protocol::api::{AfterStop, Delivery, EStopReport, ModeReport};
use portal_protocol::teleop::{HoldReason, ToConsole};
use portal_protocol::{Hold, Role, TrialState};
use reqwest::StatusCode;
use serde_json::json;
use tokio_tungstenite::tungstenite::Message;

use crate::harness::*;
use crate::teleop::{Seen, Ws, command, connect, read_for, teleop_server, welcome};

/// Sends motion commands (deadman held) until the console is closed or `d` passes.
async fn keep_driving(ws: &mut Ws, seen: &mut Seen, mut seq: u64, d: Duration) -> u64 {
    let end = Instant::now() + d;
    let mut tick = tokio::time::interval(Duration::from_millis(33));
    while Instant::now() < end && seen.closed.is_none() {
        tick.tick().await;
        if ws.send(Message::text(command(seq, [0.1, 0.0, 0.0], true))).await.is_err() {
            break;
        }
        seq += 1;
        read_for(ws, seen, Duration::from_millis(1), |_| false).await;
    }
    seq
}

async fn post(t: &TestServer, token: &str, path: &str, body: serde_json::Value) -> reqwest::Response {
    t.api(token).post(t.url(path)).json(&body).send().await.unwrap()
}

#[tokio::test]
async fn an_estop_a_mode_change_and_a_take_over_on_another_server_reach_the_robot_at_once() {
    let (a, robot_id) = teleop_server().await;
    let db = a.config.storage.database.clone();
    let b = TestServer::start_with(|c| c.storage.database = db).await;
    let operator = a.create_user("op@example.org", Role::Operator).await;
    let admin = a.create_user("admin@example.org", Role::Admin).await;
    let (ot, at) = (a.token_for(&operator).await, a.token_for(&admin).await);

    // The console on B is relayed to A and drives the arm.
    let mut ws = connect(&b, &ot, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut ws).await else { panic!("not in control through B") };
    let mut seen = Seen::default();
    read_for(&mut ws, &mut seen, Duration::from_secs(20), |s| !s.states.is_empty()).await;
    let seq = keep_driving(&mut ws, &mut seen, 1, Duration::from_millis(700)).await;

    // The admin's e-stop on B, while the console keeps commanding motion.
    let click = Instant::now();
    let path = format!("/api/v1/robots/{robot_id}/estop");
    let estop = post(&b, &at, &path, json!({}));
    let (res, _) = tokio::join!(estop, keep_driving(&mut ws, &mut seen, seq, Duration::from_secs(3)));
    assert_eq!(res.status(), StatusCode::OK);
    let report: EStopReport = res.json().await.unwrap();
    assert_eq!((report.delivery, report.console_stopped, report.hold_confirmed), (Delivery::Relayed, true, true), "{report:?}");
    assert!(seen.closed.is_some(), "the session ended");
    let ee = |i: usize| seen.states[i].1.ee_position;
    let moved = |i: usize, j: usize| crate::teleop::travel(&seen.states[i].1, &seen.states[j].1);
    // It was moving right up to the click ...
    let before: Vec<usize> = (0..seen.states.len()).filter(|i| seen.states[*i].0 < click).collect();
    let recent = *before.iter().find(|i| click - seen.states[**i].0 < Duration::from_millis(300)).expect("states before the click");
    assert!(moved(recent, *before.last().unwrap()) > 0.005, "the arm was not moving before the e-stop");
    // ... held within 200 ms of it, and never moved again while the console kept commanding.
    let held = (0..seen.states.len())
        .find(|i| seen.states[*i].0 >= click && seen.states[*i].1.holding == Some(HoldReason::Stopped))
        .expect("the console saw the arm hold");
    let took = seen.states[held].0 - click;
    assert!(took < Duration::from_millis(200), "the arm held {took:?} after the click");
    for i in held..seen.states.len() {
        assert!(moved(held, i) < 1e-4, "the arm moved after the e-stop: {:?} → {:?}", ee(held), ee(i));
    }
    println!("e-stop on B, worker on A: the arm held {took:?} after the click");
    // Audited once, by the server that carried it out, with what it did.
    let estops = |log: Vec<portal_store::AuditEntry>| log.into_iter().filter(|e| e.action == "robot.estop").collect::<Vec<_>>();
    let audited = estops(a.store().audit_log(50).await.unwrap());
    assert_eq!(audited.len(), 1, "{audited:?}");
    assert_eq!(audited[0].actor_id, Some(admin.id));
    assert!(
        audited[0].target.starts_with(&format!("robot #{robot_id} ")) && audited[0].detail.contains("console session ended"),
        "{audited:?}"
    );

    // A mode change on B ends a console driving through B at once, not at a lock renewal.
    let mut ws = connect(&b, &ot, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut ws).await else { panic!("not in control again") };
    let mut seen = Seen::default();
    read_for(&mut ws, &mut seen, Duration::from_secs(10), |s| !s.states.is_empty()).await;
    let click = Instant::now();
    let res = post(&b, &at, &format!("/api/v1/robots/{robot_id}/mode"), json!({"mode": "maintenance"})).await;
    let report: ModeReport = res.json().await.unwrap();
    assert_eq!((report.delivery, report.console_stopped), (Delivery::Relayed, true), "{report:?}");
    read_for(&mut ws, &mut seen, Duration::from_secs(5), |s| s.closed.is_some()).await;
    assert!(click.elapsed() < Duration::from_secs(1), "the console ended {:?} after the mode change", click.elapsed());
    assert!(seen.closed.as_deref().unwrap_or_default().contains("maintenance") || seen.notices.iter().any(|n| n.contains("maintenance")));
    let res = post(&b, &at, &format!("/api/v1/robots/{robot_id}/mode"), json!({"mode": "teleop"})).await;
    assert_eq!(res.status(), StatusCode::OK);

    // An admin's take-over on B: the operator's console (through B too) loses control at once.
    let mut ws = connect(&b, &ot, robot_id, "").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut ws).await else { panic!("not in control a third time") };
    let click = Instant::now();
    let mut taken = connect(&b, &at, robot_id, "?take_over=1").await.unwrap();
    let ToConsole::Welcome { control: true, .. } = welcome(&mut taken).await else { panic!("the admin did not take over") };
    let mut seen = Seen::default();
    read_for(&mut ws, &mut seen, Duration::from_secs(5), |s| s.closed.is_some()).await;
    assert!(click.elapsed() < Duration::from_secs(1), "the take-over took {:?}", click.elapsed());
    assert!(seen.notices.iter().any(|n| n.contains("taken over by admin@example.org")), "{:?}", seen.notices);
    drop(taken);

    // Bad input is refused with its reason and changes nothing.
    let res = post(&b, &at, &format!("/api/v1/robots/{robot_id}/estop"), json!({"trial": "later"})).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let res = post(&b, &at, &format!("/api/v1/robots/{robot_id}/mode"), json!({"mode": "flying"})).await;
    assert_eq!(res.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let res = post(&b, &ot, &format!("/api/v1/robots/{robot_id}/estop"), json!({})).await;
    assert_eq!(res.status(), StatusCode::FORBIDDEN, "operators cannot e-stop through the API");
    let res = post(&b, &at, "/api/v1/robots/999999/estop", json!({})).await;
    assert_eq!(res.status(), StatusCode::NOT_FOUND);

    // When the robot's server cannot be reached, the admin is told and the robot quarantined.
    a.execute_sql(&format!("UPDATE robots SET connected_via = 'http://127.0.0.1:9' WHERE id = {robot_id}")).await;
    let res = post(&b, &at, &format!("/api/v1/robots/{robot_id}/estop"), json!({})).await;
    let report: EStopReport = res.json().await.unwrap();
    assert_eq!(report.delivery, Delivery::Undeliverable, "{report:?}");
    assert!(report.message.contains("could not be delivered") && report.message.contains("quarantined"), "{}", report.message);
    let robot = a.store().robot(robot_id).await.unwrap().unwrap();
    assert_eq!(robot.hold(), Some(Hold::Quarantined));
    let events = a.store().robot_events(robot_id, 30).await.unwrap();
    assert!(events.iter().any(|e| e.kind == "estop_undelivered"), "{events:?}");
    let audited = estops(a.store().audit_log(50).await.unwrap());
    assert!(audited.len() == 2 && audited[0].detail.contains("could not be delivered"), "{audited:?}");
    b.stop().await;
    a.stop().await;
}

#[tokio::test]
async fn an_estop_on_another_server_ends_an_evaluation_trial_unscored_and_the_admin_chooses_what_follows() {
    use crate::scheduling::submit;
    let a = TestServer::start_with(|c| {
        c.sim_cells = 1;
        c.worker_heartbeat_ms = 200;
    })
    .await;
    let db = a.config.storage.database.clone();
    let b = TestServer::start_with(|c| c.storage.database = db).await;
    let researcher = a.create_user("r@example.org", Role::Researcher).await;
    let admin = a.create_user("admin@example.org", Role::Admin).await;
    let (rt, at) = (a.token_for(&researcher).await, a.token_for(&admin).await);
    let sub = submit(&a, &rt, "stopped mid-trial").await;

    for then in [AfterStop::Drop, AfterStop::Requeue] {
        // Wait for a trial to run on A's cell.
        let deadline = Instant::now() + Duration::from_secs(120);
        let running = loop {
            if let Some(t) = a.store().trials(sub).await.unwrap().into_iter().find(|t| t.state == TrialState::Running) {
                break t;
            }
            assert!(Instant::now() < deadline, "no trial ran");
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let robot_id = running.robot_id.unwrap();
        let click = Instant::now();
        let res = post(&b, &at, &format!("/api/v1/robots/{robot_id}/estop"), json!({ "trial": then })).await;
        assert_eq!(res.status(), StatusCode::OK);
        let report: EStopReport = res.json().await.unwrap();
        assert_eq!((report.delivery, report.trial_id, report.trial), (Delivery::Relayed, Some(running.id), Some(then)), "{report:?}");
        // The cell stops at once: its job ends (the worker says it is idle) without a result.
        let deadline = Instant::now() + Duration::from_secs(5);
        while a.store().robot(robot_id).await.unwrap().unwrap().busy {
            assert!(Instant::now() < deadline, "the cell kept running the stopped trial");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        println!("evaluation e-stop ({then}): the cell was idle {:?} after the click", click.elapsed());
        // The report came once the trial was ended in the database.
        let trial = a.store().trial(running.id).await.unwrap().unwrap();
        match then {
            AfterStop::Drop => {
                assert_eq!((trial.state, trial.reward_g), (TrialState::StoppedByAdmin, None), "not scored: {trial:?}");
                assert!(trial.error.contains("e-stopped by admin@example.org"), "{}", trial.error);
            }
            AfterStop::Requeue => assert_eq!(trial.state, TrialState::Queued, "back in the queue"),
        }
        // The cell is held until an admin clears it.
        let robot = a.store().robot(robot_id).await.unwrap().unwrap();
        assert_eq!(robot.hold(), Some(Hold::Quarantined));
        a.store().set_robot_hold(None, robot_id, None, "checked").await.unwrap();
    }
    // The dropped trial is never counted; the re-queued one runs again.
    let status: portal_protocol::api::SubmissionStatus =
        a.api(&rt).get(a.url(&format!("/api/v1/submissions/{sub}"))).send().await.unwrap().json().await.unwrap();
    assert!(status.trials.iter().any(|t| t.state == "stopped_by_admin"));
    let _ = a.api(&rt).post(a.url(&format!("/api/v1/submissions/{sub}/cancel"))).send().await;
    // An idle cell in evaluation mode is held too: the scheduler would otherwise move it again.
    let robot_id = a.store().robots().await.unwrap()[0].id;
    a.store().set_robot_hold(None, robot_id, None, "checked").await.unwrap();
    let report: EStopReport = post(&a, &at, &format!("/api/v1/robots/{robot_id}/estop"), json!({})).await.json().await.unwrap();
    assert_eq!((report.delivery, report.trial_id), (Delivery::Here, None), "{report:?}");
    assert!(report.message.contains("quarantined"), "{}", report.message);
    assert_eq!(a.store().robot(robot_id).await.unwrap().unwrap().hold(), Some(Hold::Quarantined));
    b.stop().await;
    a.stop().await;
}
