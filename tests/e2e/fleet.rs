//! A hundred cells on the real worker link (`portal_worker::run`, with its reconnect and
//! backoff), each driving a light stand-in robot, through a server restart in the middle of
//! their trials.

use std::time::{Duration, Instant};

use portal_protocol::Task;
use portal_protocol::api::{RobotInfo, RobotStatus};
use portal_protocol::worker::{CheckOutcome, EpisodeConditions};
use portal_sim::camera::RgbdFrame;
use portal_store::NewSubmission;
use portal_worker::{Action, Measured, Observation, Robot, RobotDescription, RobotError};

use crate::harness::*;

const CELLS: usize = 100;

/// Holds its pose, sees a grey frame, and takes `step` of wall time per control step, so a
/// trial lasts long enough to be running when the server restarts.
struct StandIn {
    step: Duration,
    time_ns: u64,
    joints: [f32; 7],
}

impl Robot for StandIn {
    fn describe(&self) -> RobotDescription {
        RobotDescription { robot_type: "panda-sim".into(), tasks: vec![Task::Pouring], cameras: vec!["front".into()], sim: true }
    }
    fn software(&self) -> portal_protocol::provenance::CellSoftware {
        portal_protocol::provenance::CellSoftware::Simulator { name: "stand-in".into(), version: "0".into(), fingerprint: "none".into() }
    }
    fn self_check(&mut self) -> Vec<CheckOutcome> {
        vec![CheckOutcome { name: "stand-in".into(), passed: true, detail: String::new() }]
    }
    fn control_hz(&self) -> f32 {
        10.0
    }
    fn reset(&mut self, _: &EpisodeConditions) -> Result<(), RobotError> {
        (self.time_ns, self.joints) = (0, [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]);
        Ok(())
    }
    fn observe(&mut self, cameras: bool) -> Result<Observation, RobotError> {
        let frames = if cameras {
            vec![("front".into(), RgbdFrame { width: 64, height: 48, rgb: vec![128; 64 * 48 * 3], depth_mm: vec![900; 64 * 48] })]
        } else {
            Vec::new()
        };
        Ok(Observation { time_ns: self.time_ns, joints: self.joints, gripper: 0.0, frames, video: Vec::new() })
    }
    fn step(&mut self, action: &Action) -> Result<(), RobotError> {
        std::thread::sleep(self.step);
        (self.time_ns, self.joints) = (self.time_ns + 100_000_000, action.joints);
        Ok(())
    }
    fn finish(&mut self) -> Result<Measured, RobotError> {
        Ok(Measured { reward_g: Some(1.0), success_threshold_g: 10.0, deepest_contact: None, strongest_contact: None })
    }
}

async fn robots(t: &TestServer) -> Vec<RobotInfo> {
    match reqwest::get(t.url("/api/v1/robots")).await {
        Ok(res) => res.json().await.unwrap_or_default(),
        Err(_) => Vec::new(),
    }
}

async fn online(t: &TestServer) -> usize {
    robots(t).await.iter().filter(|r| matches!(r.status, RobotStatus::Idle | RobotStatus::Busy)).count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hundred_workers_reconnect_after_a_restart_and_no_trial_is_leased_twice() {
    let mut t = TestServer::start().await;
    let mut stops = Vec::new();
    for i in 0..CELLS {
        let (_, token) = t.register_robot(&format!("rack-{i:03}"), &["pouring"]).await;
        let (stop, stopped) = tokio::sync::watch::channel(false);
        let config = portal_worker::WorkerConfig {
            servers: vec![t.base.clone()],
            token,
            max_backoff: Duration::from_secs(2),
            spool_dir: t.config.storage.data_dir.join(format!("rack-{i:03}")),
            policies: t.policy_runner(),
        };
        // 120 control steps of 25 ms: each trial runs about 3 s.
        let robot = StandIn { step: Duration::from_millis(25), time_ns: 0, joints: [0.0; 7] };
        tokio::spawn(portal_worker::run(config, robot, stopped));
        stops.push(stop);
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    while online(&t).await < CELLS {
        assert!(Instant::now() < deadline, "only {} of {CELLS} cells came up", online(&t).await);
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // Two built-in baselines (the zero and random policies run on any cell): 72 trials.
    let system = t.create_user("fleet-owner@example.org", portal_protocol::Role::Researcher).await;
    let mut subs = Vec::new();
    for controller in ["zero", "random"] {
        let new = NewSubmission { name: format!("fleet {controller}"), ..baseline_submission(system.id, controller) };
        subs.push(t.store().create_submission(new, None, portal_store::now_millis()).await.unwrap().id);
    }
    t.server.as_ref().unwrap().state.signals.wake_scheduler();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let busy = robots(&t).await.iter().filter(|r| r.status == RobotStatus::Busy).count();
        if busy >= 50 {
            break;
        }
        assert!(Instant::now() < deadline, "only {busy} cells busy");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // Restart in the middle of the trials: every cell loses its link at once.
    t.stop_server().await;
    t.start_again().await;
    let restarted = Instant::now();
    let deadline = restarted + Duration::from_secs(60);
    while online(&t).await < CELLS {
        assert!(Instant::now() < deadline, "only {} of {CELLS} cells back after {:?}", online(&t).await, restarted.elapsed());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let back = restarted.elapsed();

    let deadline = Instant::now() + Duration::from_secs(120);
    for &id in &subs {
        loop {
            let trials = t.store().trials(id).await.unwrap();
            if trials.iter().all(|tr| tr.state.as_str() == "finished") {
                // Leased once each: results reported across the restart were kept under their lease.
                let twice: Vec<_> = trials.iter().filter(|tr| tr.attempts != 1).map(|tr| (tr.id, tr.attempts)).collect();
                assert!(twice.is_empty(), "trials leased more than once: {twice:?}");
                break;
            }
            let states: Vec<_> = trials.iter().map(|tr| tr.state.as_str()).collect();
            assert!(Instant::now() < deadline, "submission {id} did not finish: {states:?}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    eprintln!("{CELLS} workers back {back:?} after the restart");
    for stop in stops {
        let _ = stop.send(true);
    }
    t.stop().await;
}
