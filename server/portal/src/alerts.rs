//! Admin alerts beyond the admin pages: when a robot is quarantined by a failed self-check or
//! reports a result for a trial it does not hold, a robot failed its canary block, or an exact re-run did not reproduce its
//! original, a JSON notice is POSTed to the configured
//! `alert_webhook_url` (Slack-style incoming webhooks, a pager bridge, ...). Delivery is best effort with a few retries and never blocks the
//! worker connection that caused it.

use std::time::Duration;

use portal_store::Robot;
use serde_json::json;

#[derive(Clone)]
pub struct Alerts {
    hook: Option<(reqwest::Client, String)>,
    portal: String,
}

impl Alerts {
    pub fn new(url: Option<&str>, public_url: &str) -> Self {
        let hook = url.map(|u| {
            let client = reqwest::Client::builder().timeout(Duration::from_secs(10)).build().expect("an HTTP client builds");
            (client, u.to_owned())
        });
        Alerts { hook, portal: public_url.trim_end_matches('/').to_owned() }
    }

    pub fn robot_quarantined(&self, robot: &Robot, reason: &str) {
        self.send("robot.quarantined", robot, &format!("Robot {} was quarantined: {reason}", robot.name), reason);
    }

    /// A robot reported a result for a trial it does not hold.
    pub fn robot_report_refused(&self, robot: &Robot, reason: &str) {
        self.send("robot.report_refused", robot, &format!("Robot {} {reason}", robot.name), reason);
    }

    /// A robot failed its canary block (`evaluation/canaries.rs`): it was quarantined and the
    /// trials it ran since its last good block were marked for re-verification.
    pub fn canary_failed(&self, robot: &Robot, canary: i64, marked: i64, detail: &str) {
        let text = format!(
            "Robot {} failed canary block #{canary} and was quarantined; {marked} trials it ran since its last good block need re-verification: {detail}",
            robot.name
        );
        self.send("canary.failed", robot, &text, detail);
    }

    /// An exact re-run did not reproduce its original (`evaluation/reruns.rs`).
    pub fn reproducibility(&self, rerun: i64, original: i64, text: &str, detail: &str) {
        let body = json!({
            "event": "rerun.mismatch",
            "text": text,
            "rerun": {"id": rerun, "url": format!("{}/submissions/{rerun}", self.portal)},
            "original": {"id": original, "url": format!("{}/submissions/{original}", self.portal)},
            "reason": detail,
            "at": portal_store::now_millis(),
        });
        self.post(body, 0);
    }

    fn send(&self, event: &str, robot: &Robot, text: &str, reason: &str) {
        let body = json!({
            "event": event,
            "text": text,
            "robot": {"id": robot.id, "name": robot.name, "url": format!("{}/admin/robots/{}", self.portal, robot.id)},
            "reason": reason,
            "at": portal_store::now_millis(),
        });
        self.post(body, robot.id);
    }

    /// Delivers `body` in the background; `robot_id` (0 for none) names it in the logs.
    fn post(&self, body: serde_json::Value, robot_id: i64) {
        let Some((client, url)) = self.hook.clone() else { return };
        let body = body.to_string();
        tokio::spawn(async move {
            for attempt in 1..=4u32 {
                let sent = client.post(&url).header("content-type", "application/json").body(body.clone()).send().await;
                match sent {
                    Ok(res) if res.status().is_success() => return,
                    Ok(res) => tracing::warn!(robot_id, status = res.status().as_u16(), attempt, "alert webhook refused the alert"),
                    Err(e) => tracing::warn!(robot_id, error = %e, attempt, "alert webhook unreachable"),
                }
                tokio::time::sleep(Duration::from_millis(500 * 2u64.pow(attempt))).await;
            }
            tracing::error!(robot_id, "gave up delivering an alert to the webhook");
        });
    }
}
