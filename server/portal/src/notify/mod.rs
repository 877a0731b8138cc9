//! Telling people when their work is done (`docs/notifications.md`): a submission that
//! finished or failed, a teleoperated take that failed QA, a release its admin
//! asked for that was published or failed. Each user chooses e-mail and/or a webhook on their
//! account page (off by default).
//!
//! Every server sweeps the database every `notify_poll_ms` and claims what ended since
//! (`NotificationStore::claim_ended`), so of several servers exactly one tells each event,
//! whichever path ended it. Delivery is best effort: a webhook is tried four times with
//! backoff, an e-mail once; a failure is logged, never retried after a restart.

pub mod email;
pub mod webhook;

use std::sync::Arc;
use std::time::Duration;

use portal_protocol::dataset::QaStatus;
use portal_protocol::{ReleaseState, SubmissionState};
use portal_store::{Ended, Episode, Release, Store, Submission, TrialResult};
use serde_json::json;

/// At most this many of each kind per sweep.
const BATCH: i64 = 50;

/// One event for one user.
#[derive(Debug, Clone, PartialEq)]
pub struct Notice {
    pub user_id: i64,
    /// `submission.finished`, `take.qa_failed`, `release.published`, ...
    pub event: &'static str,
    pub subject: String,
    pub text: String,
    /// The portal page it is about.
    pub url: String,
    /// The event's object for webhooks, under the key `kind`.
    pub kind: &'static str,
    pub object: serde_json::Value,
}

impl Notice {
    /// What a webhook receives: Slack-style `text` plus the event's fields.
    pub fn webhook_body(&self) -> serde_json::Value {
        let mut body = json!({
            "event": self.event,
            "text": format!("{} {}", self.text, self.url),
            "subject": self.subject,
            "url": self.url,
            "at": crate::views::iso_time(portal_store::now_millis()),
        });
        body[self.kind] = self.object.clone();
        body
    }
}

#[derive(Clone)]
pub struct Notifier {
    pub store: Arc<dyn Store>,
    pub mailer: Option<email::Mailer>,
    pub portal_url: String,
    pub allow_private: bool,
    pub poll: Duration,
}

impl Notifier {
    pub async fn run(self) {
        let mut tick = tokio::time::interval(self.poll);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            if let Err(e) = self.sweep().await {
                tracing::warn!(error = %e, "looking for work that ended failed; trying again");
            }
        }
    }

    /// Claims what ended and sends what its owners asked for.
    pub async fn sweep(&self) -> portal_store::StoreResult<()> {
        for ended in self.store.claim_ended(portal_store::now_millis(), BATCH).await? {
            let Some(notice) = self.notice(&ended).await? else { continue };
            let settings = self.store.notification_settings(notice.user_id).await?;
            if !settings.email && settings.webhook_url.is_empty() {
                continue;
            }
            let Some(user) = self.store.user(notice.user_id).await?.filter(|u| !u.disabled) else { continue };
            let this = self.clone();
            tokio::spawn(async move {
                if settings.email {
                    match &this.mailer {
                        Some(m) => {
                            let body = format!(
                                "{}\n\n{}\n\n-- \nSent because you asked to be told on {}/account#notifications.\n",
                                notice.text, notice.url, this.portal_url
                            );
                            if let Err(e) = m.send(&user.email, &notice.subject, &body).await {
                                tracing::warn!(
                                    user_id = user.id,
                                    event = notice.event,
                                    error = format!("{e:#}"),
                                    "an e-mail notification failed"
                                );
                            }
                        }
                        None => tracing::warn!(user_id = user.id, "a user asked for e-mail but this portal has no smtp_url"),
                    }
                }
                if !settings.webhook_url.is_empty()
                    && let Err(e) = webhook::post(&settings.webhook_url, &notice.webhook_body(), this.allow_private).await
                {
                    tracing::warn!(user_id = user.id, event = notice.event, error = %e, "a webhook notification failed");
                }
            });
        }
        Ok(())
    }

    /// What to say of something that ended, and to whom; `None` when no one is to be told.
    async fn notice(&self, ended: &Ended) -> portal_store::StoreResult<Option<Notice>> {
        Ok(match ended {
            Ended::Submission(s) => {
                let trials: Vec<TrialResult> = self.store.trials(s.id).await?.iter().map(|t| t.result()).collect();
                submission_notice(s, &crate::results::stats::stats(&trials), &self.portal_url)
            }
            Ended::Episode(e) => take_notice(e, &self.portal_url),
            Ended::Release(r) => release_notice(r, &self.portal_url),
        })
    }

    /// A notice to the user now, to check their settings.
    pub async fn test(&self, user: &portal_store::User) -> Result<String, String> {
        let settings = self.store.notification_settings(user.id).await.map_err(|e| e.to_string())?;
        let notice = Notice {
            user_id: user.id,
            event: "test",
            subject: "A test notification from the Robot Benchmark Portal".into(),
            text: "Your notifications reach you: this is what you asked for on your account page.".into(),
            url: format!("{}/account#notifications", self.portal_url),
            kind: "user",
            object: json!({"id": user.id}),
        };
        let mut said = Vec::new();
        if settings.email {
            let Some(m) = &self.mailer else { return Err("this portal sends no e-mail (no smtp_url)".into()) };
            m.send(&user.email, &notice.subject, &format!("{}\n\n{}\n", notice.text, notice.url))
                .await
                .map_err(|e| format!("the e-mail failed: {e:#}"))?;
            said.push(format!("an e-mail to {}", user.email));
        }
        if !settings.webhook_url.is_empty() {
            webhook::post(&settings.webhook_url, &notice.webhook_body(), self.allow_private)
                .await
                .map_err(|e| format!("the webhook failed: {e}"))?;
            said.push("a POST to your webhook".into());
        }
        if said.is_empty() {
            return Err("you asked for no notifications: choose e-mail or a webhook first".into());
        }
        Ok(format!("Sent {}.", said.join(" and ")))
    }
}

/// A user's choice as the API and the account page show it.
pub async fn settings(
    store: &dyn Store,
    user_id: i64,
    email_available: bool,
) -> crate::error::AppResult<portal_protocol::api::Notifications> {
    let s = store.notification_settings(user_id).await?;
    Ok(portal_protocol::api::Notifications { email: s.email, webhook_url: s.webhook_url, email_available })
}

/// Checks and saves a user's choice: e-mail only where the portal sends it, a webhook only
/// at an `http(s)://` URL on a public address (`webhook::check`).
pub async fn save(
    notifier: &Notifier,
    user_id: i64,
    set: portal_protocol::api::SetNotifications,
) -> crate::error::AppResult<portal_protocol::api::Notifications> {
    use crate::error::AppError;
    let email_available = notifier.mailer.is_some();
    if set.email && !email_available {
        return Err(AppError::Invalid("this portal sends no e-mail (it has no SMTP server configured); use a webhook".into()));
    }
    let webhook_url = webhook::check(&set.webhook_url, notifier.allow_private).await.map_err(AppError::Invalid)?;
    let saved = portal_store::NotificationSettings { email: set.email, webhook_url };
    notifier.store.set_notification_settings(user_id, &saved, portal_store::now_millis()).await?;
    Ok(portal_protocol::api::Notifications { email: saved.email, webhook_url: saved.webhook_url, email_available })
}

fn submission_notice(s: &Submission, stats: &portal_protocol::api::Stats, portal: &str) -> Option<Notice> {
    let url = format!("{portal}/submissions/{}", s.id);
    let what = format!("Submission #{} \"{}\" ({} on {})", s.id, s.name, s.task, s.cell_class);
    let (event, subject, text) = match s.state {
        SubmissionState::Finished => {
            let score = match (stats.reward_mean, stats.reward_ci_low, stats.reward_ci_high) {
                (Some(m), Some(lo), Some(hi)) => format!("mean reward {m:.1} g (95 % interval {lo:.1}–{hi:.1} g)"),
                (Some(m), _, _) => format!("mean reward {m:.1} g"),
                _ => "no trial counted".into(),
            };
            let text = format!("{what} finished: {score} over {} trials, {} successes.", stats.trials, stats.successes);
            ("submission.finished", format!("Submission #{} \"{}\" finished", s.id, s.name), text)
        }
        SubmissionState::Failed => (
            "submission.failed",
            format!("Submission #{} \"{}\" failed", s.id, s.name),
            format!("{what} failed: every trial was a robot fault, not the policy's doing; an admin can run it again."),
        ),
        _ => return None,
    };
    let object = json!({"id": s.id, "name": s.name, "task": s.task, "cell_class": s.cell_class.as_str(), "state": s.state.as_str(),
        "trials": stats.trials, "successes": stats.successes, "reward_mean": stats.reward_mean,
        "reward_ci_low": stats.reward_ci_low, "reward_ci_high": stats.reward_ci_high, "url": url});
    Some(Notice { user_id: s.user_id, event, subject, text, url, kind: "submission", object })
}

/// Operators hear of their own teleoperated takes that failed QA.
fn take_notice(e: &Episode, portal: &str) -> Option<Notice> {
    let operator = e.recording.operator_id?;
    if !e.recording.source.is_take() || e.recording.qa_status != QaStatus::Failed {
        return None;
    }
    let url = format!("{portal}/episodes/{}", e.id);
    let r = &e.recording;
    let text = format!(
        "Your take {} ({}: {} · {} · {}) on robot #{} failed QA: {}. It is kept and flagged; /teleop/episodes lists your takes.",
        e.id, r.task, r.target, r.material, r.location, r.robot_id, r.qa_detail
    );
    let object = json!({"id": e.id, "task": r.task, "robot_id": r.robot_id, "qa_status": r.qa_status.as_str(), "qa_detail": r.qa_detail, "url": url});
    Some(Notice {
        user_id: operator,
        event: "take.qa_failed",
        subject: format!("A take on robot #{} failed QA", r.robot_id),
        text,
        url,
        kind: "episode",
        object,
    })
}

/// The admin who asked for a release hears how its build ended.
fn release_notice(r: &Release, portal: &str) -> Option<Notice> {
    let user_id = r.created_by?;
    let url = format!("{portal}/datasets/{}/{}", r.name, r.version);
    let (event, subject, text) = match r.state {
        ReleaseState::Published => (
            "release.published",
            format!("Release {} {} is published", r.name, r.version),
            format!("Release {} {} is published: {} episodes, {}.", r.name, r.version, r.episodes, crate::views::fmt_bytes(r.bytes)),
        ),
        ReleaseState::Failed => (
            "release.failed",
            format!("Release {} {} failed to build", r.name, r.version),
            format!("The build of release {} {} failed: {}", r.name, r.version, r.error),
        ),
        _ => return None,
    };
    let object =
        json!({"name": r.name, "version": r.version, "state": r.state.as_str(), "episodes": r.episodes, "bytes": r.bytes, "url": url});
    Some(Notice { user_id, event, subject, text, url, kind: "release", object })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_failed_teleoperated_takes_are_told_to_their_operator() {
        let mut e = portal_store::testing::episode("ep", "pouring");
        (e.recording.source, e.recording.qa_status, e.recording.operator_id) =
            (portal_protocol::EpisodeSource::Teleop, QaStatus::Failed, Some(7));
        e.recording.qa_detail = "idle for 4.2 s at the start".into();
        let n = take_notice(&e, "http://p").expect("a notice");
        assert_eq!((n.user_id, n.event, n.url.as_str()), (7, "take.qa_failed", "http://p/episodes/ep"));
        assert!(n.text.contains("idle for 4.2 s at the start"), "{}", n.text);
        assert_eq!(n.webhook_body()["episode"]["qa_status"], "failed");
        let mut passed = e.clone();
        passed.recording.qa_status = QaStatus::Passed;
        assert_eq!(take_notice(&passed, "http://p"), None);
        let mut expert = e.clone();
        expert.recording.source = portal_protocol::EpisodeSource::Expert;
        assert_eq!(take_notice(&expert, "http://p"), None);
        e.recording.operator_id = None;
        assert_eq!(take_notice(&e, "http://p"), None);
    }
}
