//! A remote policy as a cell's episode loop runs it: one [`Session`] per trial behind the same
//! [`Act`] interface as an ONNX policy, and the stub-environment check a submission gets.

use std::time::Duration;

use portal_policy::remote::RemoteManifest;
use portal_policy::{Act, Execution, Failure, Frame, Observation, Query};

use crate::client::{Error, Limits, Session};
use crate::observation;

/// Where and how a remote policy is reached.
#[derive(Debug, Clone)]
pub struct Options {
    /// The policy server's API key, sent as `Authorization: Api-Key …`.
    pub api_key: Option<String>,
    /// `--allow-private-policy-hosts`.
    pub allow_private: bool,
    pub limits: Limits,
    /// One query's deadline; a reply after it is never executed.
    pub query_timeout: Duration,
}

/// Opens a session with the policy `manifest` names at `url`.
pub async fn open(url: &str, options: &Options) -> Result<Session, Error> {
    let target = crate::address::resolve(url, options.allow_private).await.map_err(Error::Unreachable)?;
    let authorization = options.api_key.as_ref().map(|k| format!("Api-Key {k}"));
    Session::connect(&target, authorization.as_deref(), options.limits).await
}

/// Opens a session through this cell's portal, which relays it to the policy's agent
/// (`agent = true`): `url` is the portal's relay for the trial, `bearer` the robot's token.
pub async fn open_relayed(url: &str, bearer: &str, limits: Limits) -> Result<Session, Error> {
    // The cell's own portal: trusted, wherever it is.
    let target = crate::address::resolve(url, true).await.map_err(Error::Unreachable)?;
    Session::connect(&target, Some(&format!("Bearer {bearer}")), limits).await
}

/// A remote policy, driven synchronously from a cell's episode thread.
pub struct Remote {
    manifest: RemoteManifest,
    session: Session,
    handle: tokio::runtime::Handle,
    query_timeout: Duration,
}

impl Remote {
    /// Connects from a blocking thread (`spawn_blocking`) of the runtime `handle` belongs to;
    /// the session's reader runs on that runtime.
    pub fn connect(handle: tokio::runtime::Handle, manifest: RemoteManifest, url: &str, options: &Options) -> Result<Remote, Error> {
        let session = handle.block_on(open(url, options))?;
        Ok(Remote { manifest, session, handle, query_timeout: options.query_timeout })
    }

    /// [`Remote::connect`] through the cell's portal to the policy's agent.
    pub fn relayed(
        handle: tokio::runtime::Handle,
        manifest: RemoteManifest,
        url: &str,
        bearer: &str,
        options: &Options,
    ) -> Result<Remote, Error> {
        let session = handle.block_on(open_relayed(url, bearer, options.limits))?;
        Ok(Remote { manifest, session, handle, query_timeout: options.query_timeout })
    }

    pub fn session(&self) -> &Session {
        &self.session
    }
}

/// One query through `session`, its reply checked against the contract.
async fn query<S: crate::client::Io>(
    manifest: &RemoteManifest,
    session: &mut Session<S>,
    obs: &Observation<'_>,
    deadline: Duration,
) -> Result<Query, Failure> {
    let body = observation::encode(manifest, obs).map_err(Failure::Host)?;
    let reply = session.infer(body, deadline).await.map_err(|e| Failure::Policy(e.to_string()))?;
    let decoded =
        observation::decode(manifest, &reply.value).map_err(|why| Failure::Policy(session.fail(Error::Protocol(why)).to_string()))?;
    let timing = observation::timing(&reply, decoded.server_infer_ms, decoded.policy_infer_ms);
    Ok(Query { actions: decoded.actions, latency_ms: timing.round_trip_ms, cpu_ms: None, remote: Some(timing) })
}

impl Act for Remote {
    fn execution(&self) -> Execution {
        self.manifest.execution()
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Query, Failure> {
        let (manifest, session, deadline) = (&self.manifest, &mut self.session, self.query_timeout);
        self.handle.block_on(query(manifest, session, obs, deadline))
    }
}

/// What the submission-time check measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Checked {
    pub metadata_sha256: String,
    pub latency_ms_median: f64,
    pub latency_ms_max: f64,
}

/// The cells' policy camera size (the `front` camera), for the stub observations.
pub const STUB_WIDTH: u32 = 128;
pub const STUB_HEIGHT: u32 = 96;
const STUB_JOINTS: [f32; 7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];

/// The stub environment over the network: connect, read the metadata, send seven stub
/// observations (a grey and a patterned frame, alternately, at the ready pose), check every
/// reply, and compare the median round trip with `max_latency_ms`. The error says exactly what
/// went wrong.
pub async fn check(manifest: &RemoteManifest, url: &str, options: &Options, max_latency_ms: f64) -> Result<Checked, String> {
    let session = open(url, options).await.map_err(|e| e.to_string())?;
    check_session(manifest, session, options.query_timeout, max_latency_ms).await
}

/// [`check`] on a session already open (a policy's agent, relayed by the portal).
pub async fn check_session<S: crate::client::Io>(
    manifest: &RemoteManifest,
    mut session: Session<S>,
    query_timeout: Duration,
    max_latency_ms: f64,
) -> Result<Checked, String> {
    let n = (STUB_WIDTH * STUB_HEIGHT * 3) as usize;
    let grey = vec![128u8; n];
    let pattern: Vec<u8> = (0..n).map(|i| ((i as u32).wrapping_mul(2654435761) >> 13) as u8).collect();
    let mut times = Vec::new();
    for round in 0..7 {
        let rgb = if round % 2 == 0 { &grey } else { &pattern };
        let frames: Vec<Frame<'_>> =
            manifest.observation.images.keys().map(|camera| Frame { camera, rgb, width: STUB_WIDTH, height: STUB_HEIGHT }).collect();
        let obs = Observation { frames: &frames, joints: STUB_JOINTS, gripper: 1.0 };
        let q = query(manifest, &mut session, &obs, query_timeout).await.map_err(|f| match f {
            Failure::Policy(why) | Failure::Host(why) => format!("stub observation {}: {why}", round + 1),
        })?;
        times.push(q.latency_ms);
    }
    let metadata_sha256 = session.metadata_sha256.clone();
    session.close().await;
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    if median > max_latency_ms {
        return Err(format!("the median round trip is {median:.0} ms over seven stub observations; the limit is {max_latency_ms:.0} ms"));
    }
    Ok(Checked { metadata_sha256, latency_ms_median: median, latency_ms_max: times[times.len() - 1] })
}
