//! Policy-assisted takes on the portal (`docs/teleop.md`, "Policy-assisted takes"): which
//! policies an operator may have drive a take ([`options`]), and what the cell is told to run
//! for the one chosen ([`resolve`]). Driving, taking over and handing back happen on the
//! worker, through the same safety filter as the operator's commands.

use portal_protocol::Task;
use portal_protocol::teleop::{Assist, AssistChoice, AssistOption, Labels};
use portal_protocol::worker::{Controller, TrialPolicy};
use portal_store::{Robot, Submission, User};

use super::Teleop;
use crate::error::{AppError, AppResult};

/// Submissions offered in the console's list (the operator's newest finished ones); any other
/// the operator may run can be named by its number.
const LISTED: i64 = 50;

/// The built-in controllers a cell offers: the scripted expert where the cell simulates (a real
/// cell has none), and the random baseline.
fn baselines(robot: &Robot) -> Vec<Controller> {
    let mut out = Vec::new();
    if robot.sim {
        out.push(Controller::Expert);
    }
    out.push(Controller::Random);
    out
}

/// What the console offers to drive an assisted take on `robot`: its built-in controllers and
/// `user`'s finished submissions for the robot's tasks.
pub async fn options(teleop: &Teleop, user: &User, robot: &Robot) -> AppResult<Vec<AssistOption>> {
    let mut out: Vec<AssistOption> = baselines(robot)
        .into_iter()
        .map(|controller| AssistOption {
            choice: AssistChoice::Baseline { controller },
            label: format!("built-in {}", controller.as_str()),
        })
        .collect();
    let tasks = robot.task_list();
    for sub in teleop.store.submissions(Some(user.id), LISTED).await? {
        let runs_here = sub.task.parse::<Task>().is_ok_and(|t| tasks.contains(&t));
        if runs_here && refusal(&sub).is_none() {
            out.push(AssistOption {
                choice: AssistChoice::Submission { id: sub.id },
                label: format!("#{} {} ({})", sub.id, portal_protocol::text::printable(&sub.name, 60), sub.task),
            });
        }
    }
    Ok(out)
}

/// Why a submission the operator may see cannot drive a take, if it cannot: one not finished
/// (every trial run, so the policy is known to load and act), a canary block (a cell's health
/// check, not a policy anyone chose), one served through its owner's agent, or one without a
/// stored package.
fn refusal(sub: &Submission) -> Option<String> {
    if sub.state != portal_protocol::SubmissionState::Finished {
        return Some(format!("submission #{} is {}; only a finished submission can drive a take", sub.id, sub.state));
    }
    if sub.canary_robot_id.is_some() {
        return Some(format!("submission #{} is a cell's canary block, not a policy to drive a take", sub.id));
    }
    if crate::evaluation::agents::agent_manifest(sub).is_some() {
        return Some(format!(
            "submission #{} is served through its owner's agent, which serves evaluation trials only; a policy served at its own address can drive a take",
            sub.id
        ));
    }
    if sub.baseline.is_none() && sub.package_key.is_none() {
        return Some(format!("submission #{} has no package stored", sub.id));
    }
    None
}

/// The policy the cell runs for `choice` in a take of `labels` in session `session_id`, and
/// the submission whose package it fetches (none for a built-in controller). Refused, with the
/// reason: a controller the cell lacks, a submission the operator may not run (not found, as
/// elsewhere), one not finished, of another task or without a package the cell can fetch.
pub async fn resolve(
    teleop: &Teleop,
    user: &User,
    robot: &Robot,
    session_id: &str,
    labels: &Labels,
    choice: &AssistChoice,
) -> AppResult<(Assist, Option<i64>)> {
    let id = match choice {
        AssistChoice::Baseline { controller } => {
            if !baselines(robot).contains(controller) {
                return Err(AppError::Invalid(format!("{} has no built-in {} to drive a take", robot.name, controller.as_str())));
            }
            let policy = TrialPolicy::Builtin { controller: *controller };
            return Ok((Assist { name: policy.id(), policy }, None));
        }
        AssistChoice::Submission { id } => *id,
    };
    // Whoever may see a submission may run it (their own, a public board's entry, any for
    // admins); what they may not see is not there.
    let sub = match teleop.store.submission(id).await? {
        Some(s) if crate::visibility::may_view_submission(Some(user), &s) => s,
        _ => return Err(AppError::not_found("submission")),
    };
    if let Some(why) = refusal(&sub) {
        return Err(AppError::Invalid(why));
    }
    if sub.task != labels.task {
        return Err(AppError::Invalid(format!("submission #{id} was submitted for {}, not {}", sub.task, labels.task)));
    }
    let url = format!("/api/v1/worker/teleop/{session_id}/package");
    let api_key = crate::evaluation::remote::api_key(&*teleop.store, &teleop.secrets, &sub).await;
    let policy = crate::evaluation::remote::trial_policy(&sub, url, None, &teleop.remote, api_key);
    let fetched = (!matches!(policy, TrialPolicy::Builtin { .. })).then_some(sub.id);
    Ok((Assist { name: format!("submission #{id}"), policy }, fetched))
}
