//! What a submission's status is built from, shared by every reader of that submission (its
//! page, its JSON, its live events) while it is fresh, as a board's queue positions are
//! (`queue::fresh`): under 250 ms old, or under [`FRESH_FOR`] with no result changed
//! on this server since, and never across a change of the submission's own state. Under load a
//! submission's trials change many times a second; reading them (and their provenance) for
//! every request was the largest share of PostgreSQL's time under the mixed load
//! (`docs/benchmarks.md`).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use portal_protocol::provenance::TrialProvenance;
use portal_store::{Store, StoreResult, Submission, Trial};

use super::queue::FRESH_FOR;

/// Past this many kept submissions, the stale ones are dropped.
const MAX_KEPT: usize = 4096;

/// A submission's trials and what follows from them alone, whoever reads it.
pub struct Core {
    pub trials: Vec<Trial>,
    pub provenance: HashMap<i64, TrialProvenance>,
    pub results: portal_protocol::api::Results,
    pub breakdown: Vec<portal_protocol::api::FactorStats>,
    /// The submission that re-evaluates this finished one, if any.
    pub reevaluated_as: Option<i64>,
}

struct Kept {
    at: Instant,
    version: u64,
    /// The submission's state and end when it was read: a change of either is read afresh.
    state: (portal_protocol::SubmissionState, Option<i64>),
    core: Arc<Core>,
}

/// Every submission's shared [`Core`], per server.
#[derive(Default)]
pub struct StatusCache {
    kept: Mutex<HashMap<i64, Kept>>,
}

impl StatusCache {
    /// `sub`'s core: the kept one while fresh, else read (and kept for the next reader).
    /// `version` is this server's results version.
    pub async fn core(&self, store: &dyn Store, sub: &Submission, version: u64) -> StoreResult<Arc<Core>> {
        let state = (sub.state, sub.finished_at);
        let fresh = |k: &Kept| k.state == state && super::queue::fresh(k.at, k.version, version);
        if let Some(k) = self.kept.lock().expect("status cache lock").get(&sub.id).filter(|k| fresh(k)) {
            return Ok(k.core.clone());
        }
        let at = Instant::now();
        let core = Arc::new(read(store, sub).await?);
        let mut kept = self.kept.lock().expect("status cache lock");
        if kept.len() >= MAX_KEPT {
            kept.retain(|_, k| k.at.elapsed() < FRESH_FOR);
        }
        kept.insert(sub.id, Kept { at, version, state, core: core.clone() });
        Ok(core)
    }
}

async fn read(store: &dyn Store, sub: &Submission) -> StoreResult<Core> {
    let trials = store.trials(sub.id).await?;
    let counted: Vec<portal_store::TrialResult> = trials.iter().map(Trial::result).collect();
    let results = crate::results::stats::results(&counted);
    let breakdown =
        crate::results::breakdown::by_condition(counted.iter().zip(&trials).map(|(r, t)| (r, crate::results::breakdown::trial_factors(t))));
    let reevaluated_as = match sub.state {
        portal_protocol::SubmissionState::Finished => store.reevaluation_of(sub.id).await?.map(|s| s.id),
        _ => None,
    };
    let provenance = store.trial_provenance(sub.id).await?;
    Ok(Core { trials, provenance, results, breakdown, reevaluated_as })
}
