//! Built-in baselines: on the first start of a portal with simulated cells, the scripted
//! expert, a zero-action policy and a random policy are submitted for every task and go
//! through the normal scheduler, so each leaderboard has reference numbers within minutes.
//!
//! They belong to a system account that cannot sign in (disabled, unknown password) and are
//! shown as "Portal baseline". A board that already has baselines, in any state, gets none
//! again: an admin who cancelled them meant it. A unique index keeps it to one of each per
//! board when several servers start at once.
//!
//! Only the simulated boards get them by themselves: a real cell runs the zero and random
//! baselines only when an admin asks for them (opening a real board), and never the scripted
//! expert, which needs the simulator's state.

use portal_protocol::worker::Controller;
use portal_protocol::{CellClass, Role, Task};
use portal_store::{AuditActor, NewSubmission, NewUser, Store, User};

use crate::signals::Signals;

pub const SYSTEM_EMAIL: &str = "baselines@portal.invalid";

fn describe(c: Controller) -> (&'static str, &'static str, &'static str) {
    match c {
        Controller::Expert => (
            "Scripted expert",
            "privileged sim state",
            "The simulator's scripted expert, which also records the demonstrations: an upper reference.",
        ),
        Controller::Zero => {
            ("Zero action", "none", "Holds the start pose for the whole trial: whatever lands in the target without moving.")
        }
        Controller::Random => ("Random actions", "none", "A seeded random walk of the joints and gripper within the arm's limits."),
    }
}

pub(crate) async fn system_user(store: &dyn Store) -> anyhow::Result<User> {
    if let Some(c) = store.credentials_by_email(SYSTEM_EMAIL).await? {
        return Ok(c.user);
    }
    // A password nobody knows, and the account disabled on top: it only owns submissions.
    let secret = crate::auth::secrets::random_token("x");
    let hash = crate::auth::password::hash(secret).await?;
    let new = NewUser {
        email: SYSTEM_EMAIL.into(),
        display_name: crate::visibility::BASELINE_SUBMITTER.into(),
        password_hash: hash,
        role: Role::Researcher,
    };
    let user = match store.create_user(new, None).await {
        Ok(u) => u,
        // Another server created it first.
        Err(portal_store::StoreError::Conflict(_)) => {
            store.credentials_by_email(SYSTEM_EMAIL).await?.ok_or_else(|| anyhow::anyhow!("the baseline account vanished"))?.user
        }
        Err(e) => return Err(e.into()),
    };
    Ok(store.set_user_disabled(AuditActor::CLI, user.id, true).await?)
}

/// Re-evaluates each of `baselines` that is the newest of its line (not re-evaluated yet),
/// finished under physics other than `ours`; returns how many.
async fn reevaluate_stale(store: &dyn Store, baselines: &[portal_store::Submission], ours: &str) -> anyhow::Result<usize> {
    let mut queued = 0;
    for b in baselines {
        let newest = !baselines.iter().any(|other| other.reevaluation_of == Some(b.id));
        if !newest || b.state != portal_protocol::SubmissionState::Finished || b.physics.as_deref() == Some(ours) {
            continue;
        }
        match store.reevaluate(b.id, AuditActor::CLI, portal_store::now_millis()).await {
            Ok(copy) => {
                tracing::info!(baseline = b.id, copy = copy.id, was = ?b.physics, now = ours, "baseline re-evaluated on new physics");
                queued += 1;
            }
            // Another server starting at the same moment did it first.
            Err(portal_store::StoreError::Conflict(_)) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(queued)
}

/// The baselines a board of `cell_class` can run.
pub fn controllers_for(cell_class: &CellClass) -> &'static [Controller] {
    if cell_class.is_sim() { &Controller::ALL } else { &[Controller::Zero, Controller::Random] }
}

/// Submits the baselines of each task's simulated board that has none yet; returns how many
/// were submitted.
pub async fn ensure(store: &dyn Store, signals: &Signals) -> anyhow::Result<usize> {
    let mut submitted = 0;
    for task in Task::ALL {
        submitted += ensure_on(store, signals, task, &CellClass::sim_default()).await?;
    }
    Ok(submitted)
}

/// Submits the baselines `cell_class` can run on the board of `task`, unless it has some.
/// A simulated board's baselines that finished under other physics than this server's
/// simulator are re-evaluated instead (each once), so a new physics board gets its reference
/// numbers too.
pub async fn ensure_on(store: &dyn Store, signals: &Signals, task: Task, cell_class: &CellClass) -> anyhow::Result<usize> {
    let existing = store.baselines(task.as_str(), cell_class).await?;
    if !existing.is_empty() {
        if !cell_class.is_sim() {
            return Ok(0);
        }
        let n = reevaluate_stale(store, &existing, portal_sim::fingerprint::physics()).await?;
        if n > 0 {
            signals.wake_scheduler();
        }
        return Ok(n);
    }
    let user = system_user(store).await?;
    let mut submitted = 0;
    for &c in controllers_for(cell_class) {
        let (name, representation, description) = describe(c);
        let new = NewSubmission {
            user_id: user.id,
            task: task.as_str().into(),
            cell_class: cell_class.clone(),
            name: name.into(),
            method: "built-in baseline".into(),
            representation: representation.into(),
            description: description.into(),
            paper_url: String::new(),
            code_url: String::new(),
            anonymous: false,
            visibility: portal_protocol::EntryVisibility::Public,
            baseline: Some(c.as_str().into()),
            package_key: None,
            package_sha256: String::new(),
            package_bytes: 0,
            manifest: "{}".into(),
            inference_ms: None,
            rerun_of: None,
            max_sessions: None,
            secret: None,
            paused: None,
        };
        match store.create_submission(new, None, portal_store::now_millis()).await {
            Ok(sub) => {
                tracing::info!(submission = sub.id, task = %task, %cell_class, baseline = c.as_str(), "baseline submitted");
                submitted += 1;
            }
            // A unique index allows one of each per board: another server starting at the
            // same moment submitted it first.
            Err(_) if store.baselines(task.as_str(), cell_class).await?.iter().any(|b| b.baseline.as_deref() == Some(c.as_str())) => {}
            Err(e) => return Err(e.into()),
        }
    }
    if submitted > 0 {
        signals.wake_scheduler();
    }
    Ok(submitted)
}
