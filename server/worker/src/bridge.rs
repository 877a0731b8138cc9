//! The driver bridge: a [`Robot`] that drives a real arm through a lab's own driver process
//! over a documented local protocol, `portal.driver.v1` (`docs/driver-protocol.md`): JSON
//! lines over a Unix or TCP socket, one request and one answer at a time.
//!
//! The worker does not trust the driver's answers: sizes, joint counts, finite values, frame
//! dimensions and camera names are checked, every request has a deadline, and commands are
//! clamped to the Panda's joint limits before they are sent. A broken connection is re-opened
//! at the next request; until then every call fails as a robot fault, so the self-check fails
//! and the portal quarantines the cell.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
#[cfg(unix)]
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::Duration;

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use portal_protocol::Task;
use portal_protocol::worker::{CheckOutcome, EpisodeConditions};
use portal_sim::camera::RgbdFrame;
use portal_sim::kinematics::{LOWER, UPPER};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::robot::{Action, Measured, Observation, Robot, RobotDescription, RobotError};

pub const PROTOCOL: u32 = 1;
/// Longest line the worker reads from the driver (camera frames travel inline).
pub const MAX_LINE_BYTES: usize = 32 * 1024 * 1024;
const MAX_FRAME_SIDE: u32 = 4096;
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);
/// Setting a real scene up may need a person.
const RESET_TIMEOUT: Duration = Duration::from_secs(600);

/// Where the driver listens: `unix:/run/robot.sock` or `tcp://127.0.0.1:7000`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DriverAddr {
    Unix(PathBuf),
    Tcp(String),
}

impl std::str::FromStr for DriverAddr {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(path) = s.strip_prefix("unix:") {
            Ok(DriverAddr::Unix(PathBuf::from(path.trim_start_matches("//"))))
        } else if let Some(hp) = s.strip_prefix("tcp://") {
            if hp.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok()) {
                Ok(DriverAddr::Tcp(hp.to_owned()))
            } else {
                Err(format!("expected tcp://HOST:PORT, got {s}"))
            }
        } else {
            Err(format!("expected unix:PATH or tcp://HOST:PORT, got {s}"))
        }
    }
}

impl std::fmt::Display for DriverAddr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DriverAddr::Unix(p) => write!(f, "unix:{}", p.display()),
            DriverAddr::Tcp(hp) => write!(f, "tcp://{hp}"),
        }
    }
}

trait Stream: Read + Write + Send {
    fn set_timeout(&self, t: Duration) -> std::io::Result<()>;
}

impl Stream for TcpStream {
    fn set_timeout(&self, t: Duration) -> std::io::Result<()> {
        self.set_read_timeout(Some(t))?;
        self.set_write_timeout(Some(t))
    }
}

#[cfg(unix)]
impl Stream for UnixStream {
    fn set_timeout(&self, t: Duration) -> std::io::Result<()> {
        self.set_read_timeout(Some(t))?;
        self.set_write_timeout(Some(t))
    }
}

/// The driver's `hello` answer.
#[derive(Debug, Clone, Deserialize)]
struct DriverHello {
    protocol: u32,
    robot_type: String,
    tasks: Vec<String>,
    cameras: Vec<String>,
    control_hz: f32,
    /// The driver's own name and version, recorded with every result [optional].
    #[serde(default)]
    driver: Option<DriverIdentity>,
    /// A hash of the cell's calibration (camera intrinsics and extrinsics, scale, ...), so a
    /// recalibrated cell is told apart [optional].
    #[serde(default)]
    calibration: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct DriverIdentity {
    name: String,
    version: String,
}

#[derive(Debug, Deserialize)]
struct WireFrame {
    camera: String,
    width: u32,
    height: u32,
    /// Row-major RGB8, base64.
    rgb: String,
    /// Row-major little-endian u16 millimetres, base64 (optional: cameras without depth).
    #[serde(default)]
    depth_mm: Option<String>,
}

#[derive(Debug, Deserialize)]
struct WireState {
    time_ns: u64,
    /// `null` entries (how JSON writers spell NaN) are refused below with a clear reason.
    joints: Vec<Option<f64>>,
    gripper: f64,
    #[serde(default)]
    frames: Vec<WireFrame>,
}

#[derive(Debug, Serialize, Deserialize)]
struct WireCheck {
    name: String,
    passed: bool,
    #[serde(default)]
    detail: String,
}

/// The socket to the driver: the writing half and a buffered reader of the same connection.
type Connection = (Box<dyn Stream>, BufReader<Box<dyn Read + Send>>);

/// A real cell behind a driver process.
pub struct DriverRobot {
    addr: DriverAddr,
    conn: Option<Connection>,
    hello: DriverHello,
    tasks: Vec<Task>,
    task: Option<Task>,
    last_time: Option<u64>,
    /// The joints of the last observation: where a command's limits start from.
    last_joints: Option<[f32; 7]>,
    timeout: Duration,
}

fn fault(why: impl Into<String>) -> RobotError {
    RobotError::Fault(why.into())
}

fn open(addr: &DriverAddr) -> Result<Connection, RobotError> {
    let unreachable = |e: std::io::Error| fault(format!("cannot reach the driver at {addr}: {e}"));
    Ok(match addr {
        DriverAddr::Tcp(hp) => {
            let s = TcpStream::connect(hp).map_err(unreachable)?;
            s.set_nodelay(true).ok();
            let r = s.try_clone().map_err(unreachable)?;
            (Box::new(s), BufReader::new(Box::new(r)))
        }
        #[cfg(unix)]
        DriverAddr::Unix(p) => {
            let s = UnixStream::connect(p).map_err(unreachable)?;
            let r = s.try_clone().map_err(unreachable)?;
            (Box::new(s), BufReader::new(Box::new(r)))
        }
        #[cfg(not(unix))]
        DriverAddr::Unix(_) => return Err(fault("Unix sockets need a Unix system")),
    })
}

impl DriverRobot {
    /// Connects and asks the driver what it drives.
    pub fn connect(addr: DriverAddr) -> Result<Self, RobotError> {
        let mut robot = DriverRobot {
            addr,
            conn: None,
            hello: DriverHello {
                protocol: PROTOCOL,
                robot_type: String::new(),
                tasks: Vec::new(),
                cameras: Vec::new(),
                control_hz: 30.0,
                driver: None,
                calibration: None,
            },
            tasks: Vec::new(),
            task: None,
            last_time: None,
            last_joints: None,
            timeout: REQUEST_TIMEOUT,
        };
        let hello = robot.handshake()?;
        robot.tasks = hello.tasks.iter().map(|t| t.parse()).collect::<Result<_, String>>().map_err(fault)?;
        robot.hello = hello;
        Ok(robot)
    }

    /// Deadline for ordinary requests (observe, command) [default: 5 s].
    pub fn with_request_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    fn handshake(&mut self) -> Result<DriverHello, RobotError> {
        self.conn = Some(open(&self.addr)?);
        let v = self.exchange(&json!({"op": "hello", "protocol": PROTOCOL}), "hello", REQUEST_TIMEOUT)?;
        let hello: DriverHello = serde_json::from_value(v).map_err(|e| fault(format!("the driver's hello is malformed: {e}")))?;
        if hello.protocol != PROTOCOL {
            return Err(fault(format!("the driver speaks protocol {}, this worker {PROTOCOL}", hello.protocol)));
        }
        if !(1.0..=1000.0).contains(&hello.control_hz) {
            return Err(fault("the driver's control_hz must be between 1 and 1000"));
        }
        let name_ok = |c: &String| !c.is_empty() && c.len() <= 32 && c.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_".contains(ch));
        if hello.cameras.is_empty() || hello.cameras.len() > 8 || !hello.cameras.iter().all(name_ok) {
            return Err(fault("the driver must name 1 to 8 cameras with letters, digits, - and _"));
        }
        if hello.robot_type.is_empty() || hello.robot_type.len() > 64 {
            return Err(fault("the driver's robot_type must be 1 to 64 characters"));
        }
        let declared_ok = |s: &str| !s.is_empty() && s.len() <= 128 && s.chars().all(|c| c.is_ascii_graphic());
        if let Some(d) = &hello.driver
            && !(declared_ok(&d.name) && declared_ok(&d.version))
        {
            return Err(fault("the driver's name and version must be 1 to 128 printable characters without spaces"));
        }
        if hello.calibration.as_deref().is_some_and(|c| !declared_ok(c)) {
            return Err(fault("the driver's calibration hash must be 1 to 128 printable characters without spaces"));
        }
        // Commands are kept within the family's joint limits, speed, step and workspace: a
        // family the worker has no limits or kinematics for is not driven at all.
        let class = portal_protocol::CellClass::of(&hello.robot_type, false).map_err(|e| fault(e.to_string()))?;
        if portal_protocol::robot::profile(&class).is_none() {
            return Err(fault(portal_protocol::robot::no_profile(&class)));
        }
        Ok(hello)
    }

    /// Sends one request and reads its answer, which must have op `expect` (or be an error).
    fn request(&mut self, msg: &serde_json::Value, expect: &str, timeout: Duration) -> Result<serde_json::Value, RobotError> {
        if self.conn.is_none() {
            // Re-open after a broken connection, then carry on.
            let hello = self.handshake().inspect_err(|_| self.conn = None)?;
            self.hello = hello;
        }
        let result = self.exchange(msg, expect, timeout);
        if matches!(result, Err(RobotError::Fault(_))) {
            self.conn = None;
        }
        result
    }

    fn exchange(&mut self, msg: &serde_json::Value, expect: &str, timeout: Duration) -> Result<serde_json::Value, RobotError> {
        let (stream, reader) = self.conn.as_mut().expect("connected");
        stream.set_timeout(timeout).map_err(|e| fault(format!("driver socket: {e}")))?;
        let mut line = serde_json::to_vec(msg).expect("requests serialise");
        line.push(b'\n');
        stream.write_all(&line).and_then(|_| stream.flush()).map_err(|e| fault(format!("writing to the driver: {e}")))?;
        let mut buf = Vec::new();
        let n = reader
            .take(MAX_LINE_BYTES as u64 + 1)
            .read_until(b'\n', &mut buf)
            .map_err(|e| fault(format!("no answer from the driver to {expect}: {e}")))?;
        if n == 0 {
            return Err(fault("the driver closed the connection"));
        }
        if buf.len() > MAX_LINE_BYTES {
            return Err(fault(format!("the driver sent a line over {MAX_LINE_BYTES} bytes")));
        }
        if buf.last() != Some(&b'\n') {
            return Err(fault("the driver closed the connection mid-line"));
        }
        let v: serde_json::Value = serde_json::from_slice(&buf).map_err(|e| fault(format!("the driver sent malformed JSON: {e}")))?;
        match v["op"].as_str() {
            Some(op) if op == expect => Ok(v),
            Some("error") => {
                let m: String = v["message"].as_str().unwrap_or("no message").chars().take(300).collect();
                // The driver is alive and answered: the connection stays usable.
                Err(RobotError::Unsupported(format!("the driver refused {expect}: {m}")))
            }
            other => Err(fault(format!("expected {expect} from the driver, got {:?}", other.unwrap_or("no op")))),
        }
    }

    fn frame(&self, f: WireFrame) -> Result<(String, RgbdFrame), RobotError> {
        if !self.hello.cameras.contains(&f.camera) {
            return Err(fault(format!("a frame from camera {:.32} that the driver did not announce", f.camera)));
        }
        if f.width == 0 || f.height == 0 || f.width > MAX_FRAME_SIDE || f.height > MAX_FRAME_SIDE {
            return Err(fault(format!("frame size {}×{} is out of range", f.width, f.height)));
        }
        let pixels = (f.width * f.height) as usize;
        let rgb = STANDARD.decode(&f.rgb).map_err(|_| fault("frame rgb is not base64"))?;
        if rgb.len() != pixels * 3 {
            return Err(fault(format!("frame rgb has {} bytes; {}×{} RGB needs {}", rgb.len(), f.width, f.height, pixels * 3)));
        }
        let depth_mm = match f.depth_mm {
            Some(d) => {
                let raw = STANDARD.decode(&d).map_err(|_| fault("frame depth is not base64"))?;
                if raw.len() != pixels * 2 {
                    return Err(fault(format!("frame depth has {} bytes; {}×{} needs {}", raw.len(), f.width, f.height, pixels * 2)));
                }
                raw.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect()
            }
            None => vec![0; pixels],
        };
        Ok((f.camera, RgbdFrame { width: f.width, height: f.height, rgb, depth_mm }))
    }
}

fn finite7(v: &[Option<f64>]) -> Option<[f32; 7]> {
    if v.len() != 7 {
        return None;
    }
    let mut q = [0f32; 7];
    for (o, x) in q.iter_mut().zip(v) {
        *o = x.filter(|x| x.is_finite())? as f32;
    }
    Some(q)
}

impl Robot for DriverRobot {
    fn describe(&self) -> RobotDescription {
        RobotDescription {
            robot_type: self.hello.robot_type.clone(),
            tasks: self.tasks.clone(),
            cameras: self.hello.cameras.clone(),
            sim: false,
        }
    }

    fn software(&self) -> portal_protocol::provenance::CellSoftware {
        use portal_protocol::provenance::UNDECLARED;
        let (name, version) =
            self.hello.driver.as_ref().map_or((UNDECLARED.into(), UNDECLARED.into()), |d| (d.name.clone(), d.version.clone()));
        let calibration = self.hello.calibration.clone().unwrap_or_else(|| UNDECLARED.into());
        portal_protocol::provenance::CellSoftware::Driver { name, version, calibration }
    }

    fn self_check(&mut self) -> Vec<CheckOutcome> {
        let reply = self.request(&json!({"op": "self_check"}), "self_check", RESET_TIMEOUT);
        let checks = reply.and_then(|v| {
            serde_json::from_value::<Vec<WireCheck>>(v["checks"].clone()).map_err(|e| fault(format!("malformed self_check answer: {e}")))
        });
        match checks {
            Ok(c) if !c.is_empty() => c
                .into_iter()
                .take(32)
                .map(|c| CheckOutcome {
                    name: c.name.chars().take(64).collect(),
                    passed: c.passed,
                    detail: c.detail.chars().take(300).collect(),
                })
                .collect(),
            Ok(_) => vec![CheckOutcome { name: "driver".into(), passed: false, detail: "the driver reported no checks".into() }],
            Err(e) => vec![CheckOutcome { name: "driver".into(), passed: false, detail: e.to_string() }],
        }
    }

    fn control_hz(&self) -> f32 {
        self.hello.control_hz
    }

    fn reset(&mut self, conditions: &EpisodeConditions) -> Result<(), RobotError> {
        let task: Task = conditions.task.parse().map_err(RobotError::Unsupported)?;
        if !self.tasks.contains(&task) {
            return Err(RobotError::Unsupported(format!("this cell does not run {task}")));
        }
        self.request(&json!({"op": "reset", "conditions": conditions}), "ready", RESET_TIMEOUT)?;
        self.task = Some(task);
        self.last_time = None;
        Ok(())
    }

    fn observe(&mut self, cameras: bool) -> Result<Observation, RobotError> {
        let v = self.request(&json!({"op": "observe", "cameras": cameras}), "state", self.timeout)?;
        let state: WireState = serde_json::from_value(v).map_err(|e| fault(format!("malformed state from the driver: {e}")))?;
        let joints = finite7(&state.joints).ok_or_else(|| fault("the driver's state must have 7 finite joint positions"))?;
        if !state.gripper.is_finite() {
            return Err(fault("the driver's gripper value is not finite"));
        }
        if self.last_time.is_some_and(|t| state.time_ns < t) {
            return Err(fault("the driver's clock went backwards"));
        }
        self.last_time = Some(state.time_ns);
        if state.frames.len() > self.hello.cameras.len() {
            return Err(fault("more frames than cameras"));
        }
        let frames = state.frames.into_iter().map(|f| self.frame(f)).collect::<Result<_, _>>()?;
        self.last_joints = Some(joints);
        Ok(Observation { time_ns: state.time_ns, joints, gripper: state.gripper as f32, frames, video: Vec::new() })
    }

    fn step(&mut self, action: &Action) -> Result<(), RobotError> {
        if !action.joints.iter().all(|q| q.is_finite()) || !action.gripper.is_finite() {
            return Err(RobotError::Unsupported("refusing a command that is not finite".into()));
        }
        // Safety lives on the robot side: a target is kept inside the joint limits, and from
        // the arm's last measured joints within the speed, step and workspace limits an
        // operator's commands get (the family's profile, checked at connect).
        let mut joints = action.joints;
        for (i, q) in joints.iter_mut().enumerate() {
            *q = q.clamp(LOWER[i], UPPER[i]);
        }
        if let (Some(from), Some(profile)) = (self.last_joints, portal_protocol::robot::profile_of(&self.hello.robot_type)) {
            joints = crate::teleop::safety::limit_target(&profile.limits, &from, &joints, 1.0 / self.hello.control_hz.max(1.0)).0;
        }
        let gripper = action.gripper.clamp(0.0, 1.0);
        let done = self.request(&json!({"op": "command", "joints": joints, "gripper": gripper}), "done", self.timeout)?;
        // The arm's own controller stopped it (force, speed or workspace limits).
        match &done["protective_stop"] {
            serde_json::Value::Null => Ok(()),
            serde_json::Value::String(why) => {
                let detail = portal_protocol::text::printable(why, 300);
                Err(RobotError::Stopped(portal_protocol::worker::Stop {
                    cause: portal_protocol::worker::TrialCause::ProtectiveStop,
                    detail,
                }))
            }
            _ => Err(fault("the driver's protective_stop must be a string or absent")),
        }
    }

    fn finish(&mut self) -> Result<Measured, RobotError> {
        let task = self.task.take().ok_or_else(|| RobotError::Unsupported("no episode is running".into()))?;
        let v = self.request(&json!({"op": "finish"}), "result", RESET_TIMEOUT)?;
        let reward_g = match &v["reward_g"] {
            serde_json::Value::Null => None,
            r => Some(
                r.as_f64().filter(|g| g.is_finite() && *g >= 0.0).ok_or_else(|| fault("reward_g must be a non-negative number or null"))?
                    as f32,
            ),
        };
        Ok(Measured { reward_g, success_threshold_g: task.success_threshold_g(), deepest_contact: None, strongest_contact: None })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses() {
        assert_eq!("unix:/run/robot.sock".parse::<DriverAddr>().unwrap(), DriverAddr::Unix("/run/robot.sock".into()));
        assert_eq!("tcp://127.0.0.1:7000".parse::<DriverAddr>().unwrap(), DriverAddr::Tcp("127.0.0.1:7000".into()));
        for bad in ["", "127.0.0.1:7000", "tcp://nohost", "tcp://:80", "http://x:1"] {
            assert!(bad.parse::<DriverAddr>().is_err(), "{bad}");
        }
    }
}
