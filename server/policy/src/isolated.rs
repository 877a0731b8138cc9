//! An uploaded policy is untrusted: a tiny model can ask for gigabytes or minutes per query.
//! Wherever one runs for real (a worker's trials, the portal's offline metric) it therefore
//! runs in a child process (`portal policy-runner`) that limits its own address space and CPU
//! time before it reads the package; the parent gives every query a wall-clock deadline and
//! kills the child when it is missed. Whatever the policy does, the caller gets actions or a
//! reason, and survives.
//!
//! The pipe protocol is private to this binary: frames of a little-endian `u32` length and a
//! payload whose first byte says what it is.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::failure::{self, Failure};
use crate::manifest::ActionMode;
use crate::model::ACTION_WIDTH;
use crate::{Manifest, Policy};

/// One query's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    /// The actions to execute, in order (for a remote policy, the first `horizon` of its chunk).
    pub actions: Vec<[f32; ACTION_WIDTH]>,
    /// The policy's own inference time, measured where it ran (for a remote policy, the
    /// round trip).
    pub latency_ms: f64,
    /// CPU time spent on the query where that can be read: on a busy host the wall-clock
    /// latency grows while this does not.
    pub cpu_ms: Option<f64>,
    /// What a remote policy's server said and sent, as evidence (none for ONNX policies).
    pub remote: Option<RemoteTiming>,
}

/// One remote query's evidence: the round trip as the cell measured it, what the server says
/// it spent, and the bytes each way.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RemoteTiming {
    pub round_trip_ms: f64,
    /// openpi's `server_timing.infer_ms` and `policy_timing.infer_ms`, when sent.
    pub server_infer_ms: Option<f64>,
    pub policy_infer_ms: Option<f64>,
    pub sent_bytes: u64,
    pub received_bytes: u64,
}

/// One camera frame at a query: RGB8, `width × height × 3` bytes.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub camera: &'a str,
    pub rgb: &'a [u8],
    pub width: u32,
    pub height: u32,
}

/// What a policy sees at a query: every camera's frame, the joints and the gripper.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub frames: &'a [Frame<'a>],
    pub joints: [f32; 7],
    /// Opening in [0, 1].
    pub gripper: f32,
}

impl<'a> Observation<'a> {
    pub fn frame(&self, camera: &str) -> Result<&Frame<'a>, Failure> {
        self.frames
            .iter()
            .find(|f| f.camera == camera)
            .ok_or_else(|| Failure::Host(format!("no frame from camera {camera} at a policy query")))
    }
}

/// How a policy's actions are executed: each held for `steps_per_action` control steps,
/// absolute or relative to the joints at the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Execution {
    pub rate_hz: u32,
    pub steps_per_action: u32,
    pub mode: ActionMode,
    /// Actions executed per query (TOTO's quasi open-loop chunk, a remote policy's horizon).
    pub per_query: usize,
}

impl Execution {
    pub fn of(manifest: &Manifest) -> Execution {
        Execution {
            rate_hz: manifest.action.rate_hz,
            steps_per_action: manifest.steps_per_action(),
            mode: manifest.action.mode,
            per_query: manifest.action.chunk,
        }
    }
}

/// Anything that maps an observation to a chunk of actions: an ONNX model here or in its
/// child process, or a policy served over the network (`portal-remote`).
pub trait Act: Send {
    fn execution(&self) -> Execution;
    fn act(&mut self, obs: &Observation<'_>) -> Result<Query, Failure>;
}

impl Act for Policy {
    fn execution(&self) -> Execution {
        Execution::of(self.manifest())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Query, Failure> {
        let frame = obs.frame(&self.manifest().observation.image.camera)?;
        let image = self.image_input(frame.rgb, frame.width, frame.height);
        let (started, cpu) = (Instant::now(), failure::thread_cpu_time());
        let actions = self.infer(image, obs.joints)?;
        let cpu_ms = cpu.zip(failure::thread_cpu_time()).map(|(a, b)| b.saturating_sub(a).as_secs_f64() * 1e3);
        Ok(Query { actions, latency_ms: started.elapsed().as_secs_f64() * 1e3, cpu_ms, remote: None })
    }
}

/// What a policy's child may use.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub memory_bytes: u64,
    /// CPU time over the child's whole life (loading and every query).
    pub cpu_secs: u64,
    /// Wall-clock time for reading and optimising the model.
    pub load_timeout: Duration,
    /// Wall-clock time for one query.
    pub query_timeout: Duration,
    pub max_model_bytes: u64,
}

/// How to start policy children: this executable's `policy-runner` subcommand and its limits.
#[derive(Debug, Clone, PartialEq)]
pub struct Runner {
    pub exe: PathBuf,
    pub limits: Limits,
}

/// Largest frame either side accepts: a 4096×4096 RGB image and then some.
const MAX_REQUEST: usize = 64 << 20;
const MAX_REPLY: usize = 1 << 20;
/// Kept of the child's standard error, for the reason it died.
const STDERR_KEPT: usize = 64 << 10;

const TAG_QUERY: u8 = b'Q';
const TAG_READY: u8 = b'R';
const TAG_ACTIONS: u8 = b'A';
const TAG_ERROR: u8 = b'E';

fn write_frame(w: &mut impl Write, tag: u8, body: &[u8]) -> std::io::Result<()> {
    let len = u32::try_from(body.len() + 1).map_err(|_| std::io::Error::other("frame too large"))?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(&[tag])?;
    w.write_all(body)?;
    w.flush()
}

/// The next frame, `None` at a clean end of stream.
fn read_frame(r: &mut impl Read, max: usize) -> std::io::Result<Option<(u8, Vec<u8>)>> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(len) as usize;
    if len == 0 || len > max {
        return Err(std::io::Error::other(format!("a frame of {len} bytes (at most {max})")));
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body)?;
    let tag = body.remove(0);
    Ok(Some((tag, body)))
}

fn query_body(rgb: &[u8], width: u32, height: u32, joints: [f32; 7]) -> Vec<u8> {
    let mut b = Vec::with_capacity(8 + 28 + rgb.len());
    b.extend(width.to_le_bytes());
    b.extend(height.to_le_bytes());
    joints.iter().for_each(|j| b.extend(j.to_le_bytes()));
    b.extend_from_slice(rgb);
    b
}

fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"))
}

/// `portal policy-runner`, after it has limited itself: loads the package, says it is ready
/// (with its manifest) and answers queries until its input closes.
pub fn serve(package: &Path, max_model_bytes: u64, input: &mut impl Read, output: &mut impl Write) -> std::io::Result<()> {
    let loaded = std::fs::File::open(package)
        .map_err(|e| format!("reading the package: {e}"))
        .and_then(|f| crate::package::read(f, max_model_bytes))
        .and_then(|p| Policy::load(&p.manifest, &p.model));
    let mut policy = match loaded {
        Ok(p) => p,
        Err(why) => return write_frame(output, TAG_ERROR, why.as_bytes()),
    };
    let manifest = serde_json::to_vec(policy.manifest()).map_err(std::io::Error::other)?;
    write_frame(output, TAG_READY, &manifest)?;
    while let Some((tag, body)) = read_frame(input, MAX_REQUEST)? {
        if tag != TAG_QUERY || body.len() < 36 {
            return Err(std::io::Error::other("a malformed query"));
        }
        let (width, height) =
            (u32::from_le_bytes(body[0..4].try_into().expect("4")), u32::from_le_bytes(body[4..8].try_into().expect("4")));
        let joints: [f32; 7] = std::array::from_fn(|i| f32_at(&body, 8 + 4 * i));
        let rgb = &body[36..];
        if rgb.len() as u64 != u64::from(width) * u64::from(height) * 3 {
            return Err(std::io::Error::other("a query whose image does not match its size"));
        }
        let camera = policy.manifest().observation.image.camera.clone();
        let frames = [Frame { camera: &camera, rgb, width, height }];
        match policy.act(&Observation { frames: &frames, joints, gripper: 0.0 }) {
            Ok(q) => {
                let mut b = Vec::with_capacity(8 + q.actions.len() * ACTION_WIDTH * 4);
                b.extend(q.latency_ms.to_le_bytes());
                q.actions.iter().flatten().for_each(|x| b.extend(x.to_le_bytes()));
                write_frame(output, TAG_ACTIONS, &b)?;
            }
            Err(why) => write_frame(output, TAG_ERROR, why.to_string().as_bytes())?,
        }
    }
    Ok(())
}

/// A frame from the child, or how its output ended.
enum Reply {
    Frame(u8, Vec<u8>),
    Ended(Option<String>),
}

/// A policy running in its own limited child process.
pub struct Isolated {
    child: Child,
    stdin: Option<ChildStdin>,
    replies: Receiver<Reply>,
    stderr: Arc<Mutex<Vec<u8>>>,
    stderr_reader: Option<JoinHandle<()>>,
    manifest: Manifest,
    limits: Limits,
    /// Set once the child is gone: every later query gets the same answer.
    dead: Option<Failure>,
}

impl Runner {
    /// Starts a child for the package at `package` and waits until its model is loaded. A
    /// child that cannot be started (no such runner, no processes or descriptors left) is the
    /// host's failure, not the policy's.
    pub fn start(&self, package: &Path) -> Result<Isolated, Failure> {
        let l = &self.limits;
        let mut child = Command::new(&self.exe)
            .arg("policy-runner")
            .args(["--memory-bytes", &l.memory_bytes.to_string(), "--cpu-secs", &l.cpu_secs.max(1).to_string()])
            .args(["--max-model-bytes", &l.max_model_bytes.to_string()])
            .arg(package)
            .env_clear()
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| Failure::Host(format!("starting the policy runner {}: {e}", self.exe.display())))?;
        let (mut out, mut err) = (child.stdout.take().expect("piped"), child.stderr.take().expect("piped"));
        let (tx, replies) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("policy-replies".into())
            .spawn(move || {
                loop {
                    let next = match read_frame(&mut out, MAX_REPLY) {
                        Ok(Some((tag, body))) => Reply::Frame(tag, body),
                        Ok(None) => Reply::Ended(None),
                        Err(e) => Reply::Ended(Some(e.to_string())),
                    };
                    let end = matches!(next, Reply::Ended(_));
                    if tx.send(next).is_err() || end {
                        return;
                    }
                }
            })
            .map_err(|e| Failure::Host(format!("starting a thread for the policy runner: {e}")))?;
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let kept = stderr.clone();
        let stderr_reader = std::thread::Builder::new()
            .name("policy-stderr".into())
            .spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n @ 1..) = err.read(&mut buf) {
                    let mut kept = kept.lock().unwrap_or_else(|p| p.into_inner());
                    let room = STDERR_KEPT.saturating_sub(kept.len());
                    kept.extend_from_slice(&buf[..n.min(room)]);
                }
            })
            .map_err(|e| Failure::Host(format!("starting a thread for the policy runner: {e}")))?;
        let stdin = child.stdin.take();
        let mut me = Isolated {
            child,
            stdin,
            replies,
            stderr,
            stderr_reader: Some(stderr_reader),
            manifest: Manifest::example(portal_protocol::Task::Pouring),
            limits: l.clone(),
            dead: None,
        };
        let cpu = failure::cpu_time(me.child.id());
        match me.reply(l.load_timeout, "load the model", cpu)? {
            (TAG_READY, body) => {
                me.manifest = serde_json::from_slice(&body)
                    .map_err(|e| me.fail(Failure::Host(format!("the policy runner sent a bad manifest: {e}"))))?;
                Ok(me)
            }
            (_, body) => Err(me.fail(Failure::Policy(String::from_utf8_lossy(&body).into_owned()))),
        }
    }
}

impl Isolated {
    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The next frame; a missed deadline or a dead child ends the child for good. `cpu_before`
    /// is the child's CPU time when the wait began: a deadline missed while the child barely
    /// ran was the host's doing.
    fn reply(&mut self, deadline: Duration, doing: &str, cpu_before: Option<Duration>) -> Result<(u8, Vec<u8>), Failure> {
        if let Some(why) = &self.dead {
            return Err(why.clone());
        }
        match self.replies.recv_timeout(deadline) {
            Ok(Reply::Frame(tag @ (TAG_READY | TAG_ACTIONS), body)) => Ok((tag, body)),
            Ok(Reply::Frame(TAG_ERROR, body)) => Ok((TAG_ERROR, body)),
            Ok(Reply::Frame(tag, _)) => Err(self.fail(Failure::Host(format!("the policy runner sent an unknown frame {tag}")))),
            Err(RecvTimeoutError::Timeout) => {
                let used = cpu_before.zip(failure::cpu_time(self.child.id())).map(|(a, b)| b.saturating_sub(a));
                Err(self.fail(failure::missed_deadline(deadline, used, doing)))
            }
            Ok(Reply::Ended(Some(e))) => Err(self.fail(Failure::Host(format!("the policy runner sent a malformed frame: {e}")))),
            Ok(Reply::Ended(None)) | Err(RecvTimeoutError::Disconnected) => {
                // Its output closed: the child is exiting (a live one gets a moment, then is killed).
                let started = Instant::now();
                let status = loop {
                    match self.child.try_wait().map_err(|e| Failure::Host(e.to_string()))? {
                        Some(status) => break status,
                        None if started.elapsed() > Duration::from_secs(2) => {
                            let _ = self.child.kill();
                        }
                        None => std::thread::sleep(Duration::from_millis(10)),
                    }
                };
                if let Some(reader) = self.stderr_reader.take() {
                    let _ = reader.join();
                }
                let stderr = String::from_utf8_lossy(&self.stderr.lock().unwrap_or_else(|p| p.into_inner())).into_owned();
                Err(self.fail(Failure::Policy(why_died(&status, &stderr, self.limits.memory_bytes, self.limits.cpu_secs))))
            }
        }
    }

    /// Kills the child and remembers why.
    fn fail(&mut self, why: Failure) -> Failure {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.stdin = None;
        self.dead = Some(why.clone());
        why
    }
}

impl Isolated {
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }
}

impl Act for Isolated {
    fn execution(&self) -> Execution {
        Execution::of(&self.manifest)
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Query, Failure> {
        if let Some(why) = &self.dead {
            return Err(why.clone());
        }
        let frame = *obs.frame(&self.manifest.observation.image.camera)?;
        let cpu = failure::cpu_time(self.child.id());
        let Some(stdin) = self.stdin.as_mut() else { return Err(Failure::Host("the policy runner is closed".into())) };
        // A failed write means the child is gone; the reply says why.
        let _ = write_frame(stdin, TAG_QUERY, &query_body(frame.rgb, frame.width, frame.height, obs.joints));
        let (tag, body) = self.reply(self.limits.query_timeout, "answer a query", cpu)?;
        if tag == TAG_ERROR {
            return Err(Failure::Policy(String::from_utf8_lossy(&body).into_owned()));
        }
        if body.len() < 8 || (body.len() - 8) % (4 * ACTION_WIDTH) != 0 || body.len() == 8 {
            return Err(self.fail(Failure::Host("the policy runner sent a malformed answer".into())));
        }
        let latency_ms = f64::from_le_bytes(body[..8].try_into().expect("8 bytes"));
        let actions = body[8..].chunks_exact(4 * ACTION_WIDTH).map(|c| std::array::from_fn(|i| f32_at(c, 4 * i))).collect();
        // The child's whole time for the query (decoding the frame too): a little over its own.
        let cpu_ms = cpu.zip(failure::cpu_time(self.child.id())).map(|(a, b)| b.saturating_sub(a).as_secs_f64() * 1e3);
        Ok(Query { actions, latency_ms, cpu_ms, remote: None })
    }
}

impl Drop for Isolated {
    fn drop(&mut self) {
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Why a limited child died without an answer: the policy went over a limit, or crashed the
/// runtime. Shared by every caller that runs policies in a child.
pub fn why_died(status: &ExitStatus, stderr: &str, memory_bytes: u64, cpu_secs: u64) -> String {
    use std::os::unix::process::ExitStatusExt;
    let mib = memory_bytes >> 20;
    // Rust reports a refused allocation as "memory allocation of N bytes failed" (abort) or,
    // from tract's own buffers, a panic "failed to allocate".
    let memory = ["memory allocation", "failed to allocate", "out of memory", "capacity overflow"];
    if memory.iter().any(|m| stderr.contains(m)) {
        return format!("the model needs more than the {mib} MiB of memory it may use");
    }
    match status.signal() {
        // SIGXCPU at the soft limit, SIGKILL at the hard one.
        Some(24) | Some(9) => format!("the model used more than the {cpu_secs} s of CPU time it may use"),
        Some(6) => format!("running the model failed (it may need more than the {mib} MiB of memory it may use)"),
        Some(sig) => format!("running the model crashed (signal {sig})"),
        None => {
            // A panic's message is the line after "panicked at"; otherwise the last line.
            let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
            let at = lines.iter().position(|l| l.contains("panicked at")).map(|i| i + 1);
            let last = at.and_then(|i| lines.get(i)).or(lines.last()).copied().unwrap_or("no output");
            format!("running the model failed: {last:.300}")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_refuse_oversized_or_empty_lengths() {
        let mut buf = Vec::new();
        write_frame(&mut buf, TAG_QUERY, b"abc").unwrap();
        let (tag, body) = read_frame(&mut &buf[..], 16).unwrap().unwrap();
        assert_eq!((tag, body.as_slice()), (TAG_QUERY, &b"abc"[..]));
        assert!(read_frame(&mut &buf[..], 3).is_err());
        assert!(read_frame(&mut &0u32.to_le_bytes()[..], 16).is_err());
        assert!(read_frame(&mut &[][..], 16).unwrap().is_none());
    }

    #[test]
    fn the_child_loop_answers_queries_and_refuses_malformed_ones() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = Manifest::example(portal_protocol::Task::Pouring);
        let model = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policies/valid.onnx")).unwrap();
        let package = dir.path().join("p.tar.gz");
        std::fs::write(&package, crate::package::write(&manifest, &model)).unwrap();
        let (w, h) = (manifest.observation.image.width, manifest.observation.image.height);
        let mut input = Vec::new();
        write_frame(&mut input, TAG_QUERY, &query_body(&vec![128; (w * h * 3) as usize], w, h, [0.1; 7])).unwrap();
        let mut output = Vec::new();
        serve(&package, 1 << 30, &mut &input[..], &mut output).unwrap();
        let mut out = &output[..];
        let (tag, body) = read_frame(&mut out, MAX_REPLY).unwrap().unwrap();
        assert_eq!(tag, TAG_READY);
        assert_eq!(serde_json::from_slice::<Manifest>(&body).unwrap(), manifest);
        let (tag, body) = read_frame(&mut out, MAX_REPLY).unwrap().unwrap();
        assert_eq!(tag, TAG_ACTIONS);
        assert_eq!((body.len() - 8) / (4 * ACTION_WIDTH), manifest.action.chunk);
        assert!((f32_at(&body, 8) - 0.1).abs() < 1e-6, "the valid fixture holds the joints");

        // An image that does not match its stated size ends the child with an error.
        let mut input = Vec::new();
        write_frame(&mut input, TAG_QUERY, &query_body(&[1, 2, 3], w, h, [0.0; 7])).unwrap();
        assert!(serve(&package, 1 << 30, &mut &input[..], &mut Vec::new()).is_err());
    }
}
