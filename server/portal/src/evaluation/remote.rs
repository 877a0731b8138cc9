//! Remote policies on the portal's side (`docs/remote-policies.md`): the check a served policy
//! gets at submission (the stub environment over the network), the terms its trials run under,
//! and reading a submission's contract back.

use portal_policy::RemoteManifest;
use portal_protocol::worker::{Controller, TrialPolicy};
use portal_store::Submission;

use crate::error::{AppError, AppResult};

/// The portal's settings for remote policies.
#[derive(Debug, Clone, Copy)]
pub struct RemoteTerms {
    /// `--allow-private-policy-hosts`.
    pub allow_private: bool,
    /// `--max-remote-latency-ms`; `None`: each policy's open-loop horizon.
    pub max_latency_ms: Option<u64>,
}

/// A query's deadline is this many times the latency bound, and at least [`MIN_QUERY_MS`].
const QUERY_SLACK: f64 = 4.0;
const MIN_QUERY_MS: u64 = 2000;

impl RemoteTerms {
    /// The slowest median round trip a policy may have at its check.
    pub fn latency_bound_ms(&self, m: &RemoteManifest) -> f64 {
        self.max_latency_ms.map_or_else(|| m.horizon_ms(), |ms| ms as f64)
    }

    /// One query's deadline in a trial: a reply after it is never executed.
    pub fn query_timeout_ms(&self, m: &RemoteManifest) -> u64 {
        ((self.latency_bound_ms(m) * QUERY_SLACK) as u64).max(MIN_QUERY_MS)
    }

    pub fn options(&self, m: &RemoteManifest, api_key: Option<String>) -> portal_remote::remote::Options {
        portal_remote::remote::Options {
            api_key,
            allow_private: self.allow_private,
            limits: portal_remote::Limits::default(),
            query_timeout: std::time::Duration::from_millis(self.query_timeout_ms(m)),
        }
    }

    /// The stub environment over the network, for a policy at a `url`; a failure is a 422
    /// naming the exact problem. (An agent's policy is checked through its agent,
    /// `agents.rs`.)
    pub async fn check(&self, m: &RemoteManifest, api_key: Option<String>) -> AppResult<portal_remote::remote::Checked> {
        let Some(url) = &m.remote.url else {
            return Err(AppError::Invalid(
                "the package was rejected: a policy served by an agent is checked when its agent connects".into(),
            ));
        };
        portal_remote::remote::check(m, url, &self.options(m, api_key), self.latency_bound_ms(m))
            .await
            .map_err(|why| AppError::Invalid(format!("the package was rejected: {why}")))
    }
}

/// A remote policy's API key, opened for the cell that runs it (the worker link is the robot's
/// authenticated socket); `None` for every other policy, and when it cannot be read or opened
/// (then the policy runs without it, and says so by refusing).
pub async fn api_key(store: &dyn portal_store::Store, secrets: &crate::secrets::Secrets, sub: &Submission) -> Option<String> {
    manifest_of(sub)?;
    let sealed = match store.submission_secret(sub.id).await {
        Ok(sealed) => sealed?,
        Err(e) => {
            tracing::warn!(submission = sub.id, error = %e, "reading a remote policy's API key failed; it runs without it");
            return None;
        }
    };
    let key = secrets.open(&sealed, &crate::secrets::submission_binding(sub.user_id, &sub.package_sha256));
    if key.is_none() {
        tracing::error!(
            submission = sub.id,
            "a remote policy's API key does not open with this server's key: give every server the same --secrets-key-file"
        );
    }
    key
}

/// What a cell runs for `sub`: its built-in controller (a baseline), or its package from
/// `url` (same server, robot token), ONNX or the contract of a policy served elsewhere, with
/// `relay` the path a policy served by its owner's agent is reached through.
pub fn trial_policy(sub: &Submission, url: String, relay: Option<String>, terms: &RemoteTerms, api_key: Option<String>) -> TrialPolicy {
    let sha256 = sub.package_sha256.clone();
    match (sub.baseline.as_deref().and_then(Controller::parse), manifest_of(sub)) {
        (Some(controller), _) => TrialPolicy::Builtin { controller },
        (None, Some(m)) => TrialPolicy::Remote {
            url,
            sha256,
            api_key,
            query_timeout_ms: terms.query_timeout_ms(&m),
            allow_private: terms.allow_private,
            relay: relay.filter(|_| m.remote.agent),
        },
        (None, None) => TrialPolicy::Package { url, sha256 },
    }
}

/// The contract of a remote policy's submission; `None` for ONNX packages and baselines.
pub fn manifest_of(sub: &Submission) -> Option<RemoteManifest> {
    if sub.baseline.is_some() {
        return None;
    }
    serde_json::from_str::<RemoteManifest>(&sub.manifest).ok()
}
