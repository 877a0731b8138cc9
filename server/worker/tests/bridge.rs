//! The driver bridge against a fake driver: a separate process (this test binary re-run in
//! driver mode) that speaks `portal.driver.v1` on a Unix socket, well or badly on request.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixListener;
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use portal_protocol::worker::{Controller, EpisodeConditions};
use portal_recording::reader::Contents;
use portal_worker::bridge::{DriverAddr, DriverRobot};
use portal_worker::{Action, Provenance, Robot, RobotError, episode};
use serde_json::{Value, json};

const MODE: &str = "FAKE_DRIVER_MODE";
const SOCKET: &str = "FAKE_DRIVER_SOCKET";

/// The fake driver's entry point: does nothing in a normal test run.
#[test]
fn fake_driver_process() {
    let (Ok(mode), Ok(socket)) = (std::env::var(MODE), std::env::var(SOCKET)) else { return };
    let _ = std::fs::remove_file(&socket);
    let listener = UnixListener::bind(&socket).unwrap();
    for conn in listener.incoming() {
        let conn = conn.unwrap();
        serve(&mode, conn);
    }
}

fn serve(mode: &str, conn: std::os::unix::net::UnixStream) {
    let mut out = conn.try_clone().unwrap();
    let reader = BufReader::new(conn);
    let mut joints = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];
    let (mut t, mut observed) = (0u64, 0u32);
    for line in reader.lines() {
        let Ok(line) = line else { return };
        let req: Value = serde_json::from_str(&line).unwrap();
        let reply = match req["op"].as_str().unwrap() {
            "hello" => {
                let mut hello = json!({"op": "hello", "protocol": 1, "robot_type": "panda", "tasks": ["pouring"], "cameras": ["front"], "control_hz": 30.0});
                match mode {
                    "good" => {
                        hello["driver"] = json!({"name": "lab-driver", "version": "2.3.1"});
                        hello["calibration"] = json!("sha256:c0ffee");
                    }
                    "bad_identity" => hello["driver"] = json!({"name": "lab driver; rm -rf /", "version": "1"}),
                    _ => {}
                }
                hello.to_string()
            }
            "self_check" => json!({"op": "self_check", "checks": [{"name": "arm", "passed": true, "detail": "homed"}]}).to_string(),
            "reset" => {
                assert_eq!(req["conditions"]["task"], "pouring");
                t = 0;
                json!({"op": "ready"}).to_string()
            }
            "observe" => {
                observed += 1;
                match (mode, observed) {
                    ("dies", 10) => std::process::exit(3),
                    ("silent", 3) => {
                        std::thread::sleep(Duration::from_secs(30));
                        return;
                    }
                    ("garbage", 3) => "this is not json".to_owned(),
                    ("nan", 3) => r#"{"op":"state","time_ns":1,"joints":[0,0,0,null,0,0,0],"gripper":0}"#.to_owned(),
                    ("six_joints", 3) => r#"{"op":"state","time_ns":1,"joints":[0,0,0,0,0,0],"gripper":0}"#.to_owned(),
                    ("clock_back", 3) => json!({"op": "state", "time_ns": 0, "joints": joints, "gripper": 0.0}).to_string(),
                    ("huge", 3) => format!(r#"{{"op":"state","pad":"{}"}}"#, "x".repeat(33 * 1024 * 1024)),
                    ("bad_frame", 1) => {
                        json!({"op": "state", "time_ns": t, "joints": joints, "gripper": 0.0, "frames": [{"camera": "front", "width": 32, "height": 24, "rgb": STANDARD.encode([0u8; 10])}]}).to_string()
                    }
                    ("stranger_camera", 1) => {
                        json!({"op": "state", "time_ns": t, "joints": joints, "gripper": 0.0, "frames": [{"camera": "rear", "width": 1, "height": 1, "rgb": STANDARD.encode([0u8; 3])}]}).to_string()
                    }
                    _ => {
                        let frames = if req["cameras"] == true {
                            let rgb: Vec<u8> = (0..32 * 24 * 3).map(|i| (i % 256) as u8).collect();
                            let depth: Vec<u8> = (0..32 * 24u16).flat_map(|d| (600 + d).to_le_bytes()).collect();
                            json!([{"camera": "front", "width": 32, "height": 24, "rgb": STANDARD.encode(rgb), "depth_mm": STANDARD.encode(depth)}])
                        } else {
                            json!([])
                        };
                        json!({"op": "state", "time_ns": t, "joints": joints, "gripper": 0.0, "frames": frames}).to_string()
                    }
                }
            }
            "command" => {
                for (q, v) in joints.iter_mut().zip(req["joints"].as_array().unwrap()) {
                    *q = v.as_f64().unwrap();
                }
                t += 33_333_333;
                if joints[0] > 100.0 {
                    json!({"op": "error", "message": "unsafe"}).to_string()
                } else if mode == "protective_stop" && t >= 90 * 33_333_333 {
                    json!({"op": "done", "protective_stop": "external force on joint 4 above 30 N·m"}).to_string()
                } else if mode == "bad_stop" && t >= 3 * 33_333_333 {
                    json!({"op": "done", "protective_stop": 7}).to_string()
                } else {
                    json!({"op": "done"}).to_string()
                }
            }
            "finish" => json!({"op": "result", "reward_g": 12.5}).to_string(),
            other => json!({"op": "error", "message": format!("unknown op {other}")}).to_string(),
        };
        if out.write_all(format!("{reply}\n").as_bytes()).is_err() {
            return;
        }
    }
}

struct FakeDriver(Child);

impl Drop for FakeDriver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start_driver(mode: &str, socket: &Path) -> FakeDriver {
    let _ = std::fs::remove_file(socket);
    let child = Command::new(std::env::current_exe().unwrap())
        .args(["fake_driver_process", "--exact", "--nocapture", "--test-threads=1"])
        .env(MODE, mode)
        .env(SOCKET, socket)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::os::unix::net::UnixStream::connect(socket).is_err() {
        assert!(Instant::now() < deadline, "the fake driver did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    FakeDriver(child)
}

fn conditions() -> EpisodeConditions {
    EpisodeConditions {
        task: "pouring".into(),
        target: "blue-round-bowl".into(),
        material: "rice".into(),
        location: "front-left".into(),
        seed: 1,
        lighting_intensity: 1.0,
        lighting_azimuth_deg: 30.0,
    }
}

/// The `episode` metadata record of a recording.
fn episode_metadata(bytes: &[u8]) -> std::collections::BTreeMap<String, String> {
    Contents::read(bytes).unwrap().metadata.unwrap().into_entries()
}

fn provenance() -> Provenance {
    Provenance { robot: "lab-arm".into(), actor: "zero-action".into(), extra: Vec::new() }
}

#[test]
fn an_episode_runs_on_a_real_cell_through_the_driver() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("driver.sock");
    let _driver = start_driver("good", &socket);
    let mut robot = DriverRobot::connect(DriverAddr::Unix(socket.clone())).unwrap();
    let d = robot.describe();
    assert_eq!((d.robot_type.as_str(), d.sim, d.cameras.as_slice()), ("panda", false, &["front".to_owned()][..]));
    assert_eq!(d.tasks, vec![portal_protocol::Task::Pouring]);
    assert!(robot.self_check().iter().all(|c| c.passed));

    let path = dir.path().join("episode.mcap");
    let outcome = episode::run(&mut robot, Controller::Zero, &conditions(), &provenance(), &path).unwrap();
    assert_eq!(outcome.steps, 360, "12 s at 30 Hz");
    assert_eq!(outcome.frames, 120, "10 Hz video");
    assert_eq!((outcome.reward_g, outcome.success), (Some(12.5), Some(false)));

    let bytes = std::fs::read(&path).unwrap();
    let contents = Contents::read(&bytes[..]).unwrap();
    assert!(contents.messages.windows(2).all(|w| w[0].1 <= w[1].1));
    let counts = contents.counts();
    assert_eq!(counts["/robot/command"], 360);
    assert_eq!(counts["/camera/front/rgb"], 120);
    assert_eq!(counts["/camera/front/depth"], 120);
    let meta = episode_metadata(&bytes);
    assert_eq!((meta["source"].as_str(), meta["robot"].as_str(), meta["reward_g"].as_str()), ("policy", "lab-arm", "12.500"));
    // What produced it: the real cell's class, the driver it declared, this worker's build.
    let build = portal_protocol::build::Build::this();
    for (k, v) in [
        ("cell_class", "panda-real"),
        ("driver", "lab-driver"),
        ("driver_version", "2.3.1"),
        ("calibration", "sha256:c0ffee"),
        ("worker_version", build.version.as_str()),
        ("worker_commit", build.commit.as_str()),
    ] {
        assert_eq!(meta.get(k).map(String::as_str), Some(v), "{k}: {meta:?}");
    }
}

#[test]
fn a_driver_that_declares_nothing_is_recorded_as_undeclared_and_a_hostile_identity_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("quiet.sock");
    let _driver = start_driver("quiet", &socket);
    let robot = DriverRobot::connect(DriverAddr::Unix(socket)).unwrap();
    let undeclared = portal_protocol::provenance::UNDECLARED.to_owned();
    assert_eq!(
        robot.software(),
        portal_protocol::provenance::CellSoftware::Driver {
            name: undeclared.clone(),
            version: undeclared.clone(),
            calibration: undeclared
        }
    );
    let socket = dir.path().join("hostile.sock");
    let _driver = start_driver("bad_identity", &socket);
    let err = DriverRobot::connect(DriverAddr::Unix(socket)).map(|_| ()).unwrap_err();
    assert!(err.to_string().contains("name and version"), "{err}");
}

#[test]
fn a_protective_stop_ends_the_episode_as_the_policys_doing() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("driver.sock");
    let _driver = start_driver("protective_stop", &socket);
    let mut robot = DriverRobot::connect(DriverAddr::Unix(socket)).unwrap();
    let path = dir.path().join("stopped.mcap");
    let outcome = episode::run(&mut robot, Controller::Zero, &conditions(), &provenance(), &path).unwrap();
    let stop = outcome.stop.expect("stopped");
    assert_eq!(stop.cause, portal_protocol::worker::TrialCause::ProtectiveStop);
    assert!(stop.detail.contains("external force"), "{}", stop.detail);
    assert_eq!(outcome.steps, 90, "ends at the stop, not the horizon");
    assert_eq!((outcome.reward_g, outcome.success), (Some(12.5), Some(false)), "measured then; never a success");
    assert_eq!(episode_metadata(&std::fs::read(&path).unwrap())["stop_cause"], "protective_stop");

    // A driver that says something else than a reason is a fault, not a stop.
    let socket = dir.path().join("bad.sock");
    let _bad = start_driver("bad_stop", &socket);
    let mut robot = DriverRobot::connect(DriverAddr::Unix(socket)).unwrap();
    let err = episode::run(&mut robot, Controller::Zero, &conditions(), &provenance(), &dir.path().join("bad.mcap")).unwrap_err();
    assert!(matches!(err, episode::EpisodeError::Robot(RobotError::Fault(_))), "{err}");
}

#[test]
fn commands_are_clamped_to_the_joint_limits() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("driver.sock");
    let _driver = start_driver("good", &socket);
    let mut robot = DriverRobot::connect(DriverAddr::Unix(socket.clone())).unwrap();
    // Once the arm's joints are known, a policy's leap gets the limits an operator's command
    // gets: half the joint's speed limit per step, and 1 cm of flange travel per step.
    robot.reset(&conditions()).unwrap();
    let from = robot.observe(false).unwrap().joints;
    let mut leap = from;
    leap[0] += 1.0;
    robot.step(&Action { joints: leap, gripper: 0.0 }).unwrap();
    let q = robot.observe(false).unwrap().joints;
    let most = 0.5 * portal_sim::kinematics::MAX_VELOCITY[0] / 30.0;
    assert!(q[0] > from[0] && q[0] - from[0] <= most + 1e-4, "{} rad in one step (at most {most})", q[0] - from[0]);
    let travel = (portal_sim::kinematics::flange(&q).w_axis - portal_sim::kinematics::flange(&from).w_axis).truncate().length();
    assert!(travel <= portal_protocol::teleop::Limits::PANDA.max_step_m + 1e-4, "{travel} m");
    // Before it knows them (a fresh connection), the joint limits still hold.
    drop(robot);
    let mut robot = DriverRobot::connect(DriverAddr::Unix(socket)).unwrap();
    robot.reset(&conditions()).unwrap();
    robot.step(&Action { joints: [10.0, -10.0, 0.0, 1.0, 0.0, 9.0, -9.0], gripper: 3.0 }).unwrap();
    let q = robot.observe(false).unwrap().joints;
    let want = [2.8973, -1.7628, 0.0, -0.0698, 0.0, 3.7525, -2.8973];
    assert!(q.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-4), "{q:?}");
    let nan = robot.step(&Action { joints: [f32::NAN; 7], gripper: 0.0 });
    assert!(matches!(nan, Err(RobotError::Unsupported(_))), "{nan:?}");
}

#[test]
fn a_misbehaving_driver_is_a_robot_fault_with_a_clear_reason() {
    let dir = tempfile::tempdir().unwrap();
    for (mode, says) in [
        ("garbage", "malformed JSON"),
        ("nan", "7 finite joint positions"),
        ("six_joints", "7 finite joint positions"),
        ("clock_back", "clock went backwards"),
        ("huge", "over"),
        ("bad_frame", "frame rgb has 10 bytes"),
        ("stranger_camera", "did not announce"),
        ("silent", "no answer"),
    ] {
        let socket = dir.path().join(format!("{mode}.sock"));
        let _driver = start_driver(mode, &socket);
        let mut robot = DriverRobot::connect(DriverAddr::Unix(socket)).unwrap().with_request_timeout(Duration::from_millis(500));
        let path = dir.path().join(format!("{mode}.mcap"));
        let err = episode::run(&mut robot, Controller::Zero, &conditions(), &provenance(), &path).unwrap_err();
        assert!(matches!(err, episode::EpisodeError::Robot(RobotError::Fault(_))), "{mode}: {err}");
        assert!(err.to_string().contains(says), "{mode}: {err}");
    }
}

#[test]
fn a_driver_that_dies_fails_checks_until_it_is_back() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("driver.sock");
    let driver = start_driver("dies", &socket);
    let mut robot = DriverRobot::connect(DriverAddr::Unix(socket.clone())).unwrap();
    let err = episode::run(&mut robot, Controller::Zero, &conditions(), &provenance(), &dir.path().join("a.mcap")).unwrap_err();
    assert!(err.to_string().contains("closed the connection"), "{err}");
    drop(driver);
    let checks = robot.self_check();
    assert!(!checks[0].passed && checks[0].detail.contains("cannot reach the driver"), "{checks:?}");
    // Back again: the bridge reconnects by itself.
    let _driver = start_driver("good", &socket);
    assert!(robot.self_check().iter().all(|c| c.passed));
    let outcome = episode::run(&mut robot, Controller::Zero, &conditions(), &provenance(), &dir.path().join("b.mcap")).unwrap();
    assert_eq!(outcome.steps, 360);
}
