//! Users' notifications (`docs/notifications.md`): e-mail through a real SMTP server (the
//! `aiosmtpd` package's, writing a maildir) and webhooks, for a finished submission, a take
//! that failed QA and a release; the settings' checks; the test button.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use portal_protocol::Role;
use portal_protocol::api::Notifications;
use reqwest::StatusCode;
use serde_json::json;
use tokio::sync::mpsc::UnboundedReceiver;

use crate::harness::*;
use crate::scheduling::{FakeCell, quick};

/// A local SMTP server (aiosmtpd) that writes what it receives into a maildir; killed on drop.
struct Smtp {
    child: std::process::Child,
    python: PathBuf,
    port: u16,
    maildir: tempfile::TempDir,
}

impl Drop for Smtp {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Smtp {
    async fn start() -> Option<Smtp> {
        let python = python_with("aiosmtpd", "PORTAL_TEST_SMTP", "pip install aiosmtpd")?;
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let maildir = tempfile::tempdir().unwrap();
        let child = std::process::Command::new(&python)
            .args(["-m", "aiosmtpd", "-n", "-l", &format!("127.0.0.1:{port}"), "-c", "aiosmtpd.handlers.Mailbox"])
            .arg(maildir.path().join("mail"))
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("aiosmtpd starts");
        let deadline = Instant::now() + Duration::from_secs(20);
        while tokio::net::TcpStream::connect(("127.0.0.1", port)).await.is_err() {
            assert!(Instant::now() < deadline, "aiosmtpd did not listen on {port}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Some(Smtp { child, python, port, maildir })
    }

    /// The messages received so far, as Python's `email` package reads them: one text each
    /// of its From, To and Subject headers and its decoded body.
    fn messages(&self) -> Vec<String> {
        const READ: &str = "import email, email.policy, json, mailbox, sys\n\
            out = []\n\
            for m in mailbox.Maildir(sys.argv[1], factory=None):\n\
            \x20   m = email.message_from_bytes(m.as_bytes(), policy=email.policy.default)\n\
            \x20   out.append(f\"From: {m['From']}\\nTo: {m['To']}\\nSubject: {m['Subject']}\\n\\n{m.get_content()}\")\n\
            print(json.dumps(out))\n";
        let dir = self.maildir.path().join("mail");
        if !dir.join("new").exists() {
            return Vec::new();
        }
        let out = std::process::Command::new(&self.python).arg("-c").arg(READ).arg(&dir).output().unwrap();
        assert!(out.status.success(), "reading the maildir: {}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    }

    async fn wait_for(&self, has: &str, within: Duration) -> String {
        let deadline = Instant::now() + within;
        loop {
            if let Some(m) = self.messages().into_iter().find(|m| m.contains(has)) {
                return m;
            }
            assert!(Instant::now() < deadline, "no e-mail with {has:?}: {:?}", self.messages());
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

async fn next_event(hook: &mut UnboundedReceiver<String>, event: &str, within: Duration) -> serde_json::Value {
    let body = tokio::time::timeout(within, hook.recv()).await.unwrap_or_else(|_| panic!("no {event} webhook")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["event"], event, "the webhook got {v}");
    v
}

async fn put(t: &TestServer, token: &str, body: serde_json::Value) -> reqwest::Response {
    t.api(token).put(t.url("/api/v1/me/notifications")).json(&body).send().await.unwrap()
}

#[tokio::test]
async fn work_that_ends_is_told_by_email_and_webhook_to_whoever_asked_and_to_no_one_else() {
    let Some(smtp) = Smtp::start().await else { return };
    let (hook_url, mut hook) = webhook().await;
    let port = smtp.port;
    let t = TestServer::start_with(move |c| {
        quick(c);
        c.smtp_url = Some(format!("smtp://127.0.0.1:{port}"));
        c.smtp_from = Some("Portal Test <portal@example.org>".into());
        c.allow_private_webhook_hosts = true;
        c.notify_poll_ms = 200;
    })
    .await;
    let researcher = t.create_user("told@example.org", Role::Researcher).await;
    let quiet = t.create_user("quiet@example.org", Role::Researcher).await;
    let (rt, qt) = (t.token_for(&researcher).await, t.token_for(&quiet).await);

    // Off until chosen; hostile or broken settings are refused and change nothing.
    let got: Notifications = t.api(&rt).get(t.url("/api/v1/me/notifications")).send().await.unwrap().json().await.unwrap();
    assert_eq!(got, Notifications { email: false, webhook_url: String::new(), email_available: true });
    for (body, says) in [
        (json!({"webhook_url": "ftp://127.0.0.1/x"}), "http:// or https://"),
        (json!({"webhook_url": "javascript:alert(1)"}), "http:// or https://"),
        (json!({"webhook_url": "not a url"}), "is not a URL"),
        (json!({"webhook_url": format!("http://127.0.0.1/{}", "a".repeat(600))}), "longer than 500"),
        (json!({"webhook_url": "http://no-such-host.invalid/hook"}), "cannot be resolved"),
    ] {
        let (status, _, error) = json_error(put(&t, &rt, body.clone()).await).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}: {error}");
        assert!(error.contains(says), "{body}: {error}");
    }
    let res = put(&t, &rt, json!({"email": true, "sms": "+1"})).await;
    assert!(res.status().is_client_error(), "unknown fields are refused");
    assert_eq!(t.store().notification_settings(researcher.id).await.unwrap(), Default::default(), "refusals change nothing");

    let res = put(&t, &rt, json!({"email": true, "webhook_url": hook_url})).await;
    assert_eq!(res.status(), StatusCode::OK);
    // The account page shows the choice, escaped.
    let browser = t.session_for(&researcher).await;
    let (_, page) = browser.get_text("/account").await;
    assert!(page.contains("id=\"notify-email\" name=\"email\" type=\"checkbox\" value=\"on\" checked"), "the box is ticked");
    assert!(page.contains(&format!("value=\"{hook_url}\"")), "the webhook is shown");

    // The test button sends one of each now.
    let res = browser.submit("/account", "/account/notifications/test", &[]).await;
    assert_eq!(res.status(), StatusCode::SEE_OTHER);
    let tested = next_event(&mut hook, "test", Duration::from_secs(20)).await;
    assert!(tested["text"].as_str().unwrap().contains("/account#notifications"), "{tested}");
    let mail = smtp.wait_for("A test notification", Duration::from_secs(20)).await;
    assert!(mail.contains("To: told@example.org") && mail.contains("From: Portal Test <portal@example.org>"), "{mail}");

    // A submission that finishes is told to its owner; one cancelled, and another user's
    // (who asked for nothing), to no one.
    let cancelled = crate::scheduling::submit(&t, &rt, "cancelled one").await;
    let res = t.api(&rt).post(t.url(&format!("/api/v1/submissions/{cancelled}/cancel"))).send().await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    let id = crate::scheduling::submit(&t, &rt, "told <one>").await;
    let other = crate::scheduling::submit(&t, &qt, "quiet one").await;
    let (_, cell_token) = t.register_robot("cell", &["scooping"]).await;
    let mut cell = FakeCell::connect(&t.base, &cell_token, "scooping").await;
    let mut left = 72;
    while left > 0 {
        let leased = cell.next_trial(Duration::from_secs(10)).await.expect("a trial");
        cell.finish(&leased, 10.0 + (leased.conditions.seed % 5) as f32 * 10.0).await;
        left -= 1;
    }
    let finished = next_event(&mut hook, "submission.finished", Duration::from_secs(30)).await;
    assert_eq!(finished["submission"]["id"], id, "{finished}");
    assert_eq!((finished["submission"]["trials"].as_i64(), finished["submission"]["state"].as_str()), (Some(36), Some("finished")));
    assert!(finished["submission"]["reward_mean"].as_f64().unwrap() > 10.0, "{finished}");
    assert!(finished["url"].as_str().unwrap().ends_with(&format!("/submissions/{id}")), "{finished}");
    let mail = smtp.wait_for(&format!("Subject: Submission #{id} \"told <one>\" finished"), Duration::from_secs(20)).await;
    assert!(
        mail.contains("finished: mean reward") && mail.contains("95 % interval") && mail.contains(&format!("/submissions/{id}")),
        "{mail}"
    );
    let _ = other;

    // A teleoperated take that failed QA is told to its operator (catalogued here directly:
    // the QA of real takes is the teleop suite's).
    let operator = t.create_user("op@example.org", Role::Operator).await;
    let ot = t.token_for(&operator).await;
    let (hook2_url, mut hook2) = webhook().await;
    assert_eq!(put(&t, &ot, json!({"webhook_url": hook2_url})).await.status(), StatusCode::OK);
    let (robot_id, _) = t.register_robot("arm", &["pouring"]).await;
    let mut take = portal_store::testing::episode(&uuid::Uuid::new_v4().to_string(), "pouring").recording;
    (take.robot_id, take.source, take.qa_status, take.operator_id) =
        (robot_id, portal_protocol::EpisodeSource::Teleop, portal_protocol::QaStatus::Failed, Some(operator.id));
    take.qa_detail = "idle for 4.1 s at the start (at most 3 s)".into();
    t.store().insert_episode(take.clone()).await.unwrap();
    let failed = next_event(&mut hook2, "take.qa_failed", Duration::from_secs(20)).await;
    assert_eq!(failed["episode"]["id"], take.id.as_str(), "{failed}");
    assert!(failed["text"].as_str().unwrap().contains("idle for 4.1 s"), "{failed}");

    // An admin's release, when its build ends.
    let admin = t.create_user("admin@example.org", Role::Admin).await;
    let at = t.token_for(&admin).await;
    let (hook3_url, mut hook3) = webhook().await;
    assert_eq!(put(&t, &at, json!({"webhook_url": hook3_url})).await.status(), StatusCode::OK);
    let (_, uploader) = t.register_robot("recorder", &["pouring"]).await;
    for steps in [30, 40] {
        crate::datasets::upload(&t, &uploader, "pouring", steps, &[]).await;
    }
    let res = t
        .api(&at)
        .post(t.url("/api/v1/datasets"))
        .json(&crate::datasets::release_request("told", "1.0.0", json!({"source": "expert"})))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::ACCEPTED, "{}", res.text().await.unwrap());
    let published = next_event(&mut hook3, "release.published", Duration::from_secs(60)).await;
    assert_eq!((published["release"]["name"].as_str(), published["release"]["episodes"].as_i64()), (Some("told"), Some(2)), "{published}");

    // Nothing else reached anyone: not the cancelled submission, not the quiet user's.
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert!(hook.try_recv().is_err() && hook2.try_recv().is_err() && hook3.try_recv().is_err(), "one notice per event");
    let mails = smtp.messages();
    assert_eq!(mails.len(), 2, "the test and the finished submission: {mails:?}");
    assert!(!mails.iter().any(|m| m.contains("quiet@example.org")), "the quiet user asked for nothing");
    t.stop().await;

    // A portal without SMTP refuses e-mail, and refuses webhooks on its own networks.
    let bare = TestServer::start().await;
    let u = bare.create_user("bare@example.org", Role::Researcher).await;
    let token = bare.token_for(&u).await;
    let (status, _, error) = json_error(put(&bare, &token, json!({"email": true})).await).await;
    assert!(status == StatusCode::UNPROCESSABLE_ENTITY && error.contains("sends no e-mail"), "{error}");
    let (status, _, error) = json_error(put(&bare, &token, json!({"webhook_url": "http://127.0.0.1:9/hook"})).await).await;
    assert!(status == StatusCode::UNPROCESSABLE_ENTITY && error.contains("loopback"), "{error}");
    let (_, page) = bare.session_for(&u).await.get_text("/account").await;
    assert!(page.contains("id=\"notify-no-email\"") && !page.contains("id=\"notify-email\""), "no e-mail box without SMTP");
    bare.stop().await;
}
