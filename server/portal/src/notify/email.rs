//! E-mail through the configured SMTP server (`smtp_url`), with lettre.

use std::time::Duration;

use anyhow::Context;
use lettre::message::{Mailbox, header::ContentType};
use lettre::{AsyncSmtpTransport, AsyncTransport, Message, Tokio1Executor};

use crate::config::Config;

#[derive(Clone)]
pub struct Mailer {
    transport: AsyncSmtpTransport<Tokio1Executor>,
    from: Mailbox,
}

impl Mailer {
    /// `None` without `smtp_url`; an error for a URL or sender lettre cannot use.
    pub fn new(config: &Config) -> anyhow::Result<Option<Mailer>> {
        let Some(url) = &config.smtp_url else { return Ok(None) };
        let transport = AsyncSmtpTransport::<Tokio1Executor>::from_url(url)
            .context(
                "smtp_url must be smtp://host:port (plain, for a local relay), smtp://…?tls=required (STARTTLS) or smtps://host:port (TLS)",
            )?
            .timeout(Some(Duration::from_secs(15)))
            .build();
        let from = match &config.smtp_from {
            Some(f) => f.parse::<Mailbox>().with_context(|| format!("smtp_from {f:?} is not an address like Name <user@host>"))?,
            None => {
                let host = url::Url::parse(&config.public_url)
                    .ok()
                    .and_then(|u| u.host_str().map(str::to_owned))
                    .unwrap_or_else(|| "localhost".into());
                format!("Robot Benchmark Portal <portal@{host}>").parse::<Mailbox>().context("the default sender from public_url's host")?
            }
        };
        Ok(Some(Mailer { transport, from }))
    }

    /// Sends a plain-text message to `to`.
    pub async fn send(&self, to: &str, subject: &str, text: &str) -> anyhow::Result<()> {
        let to = to.parse::<Mailbox>().with_context(|| format!("{to:?} is not an e-mail address"))?;
        let message = Message::builder()
            .from(self.from.clone())
            .to(to)
            .subject(subject)
            .header(ContentType::TEXT_PLAIN)
            .body(text.to_owned())
            .context("composing the e-mail")?;
        self.transport.send(message).await.context("the SMTP server refused or could not be reached")?;
        Ok(())
    }
}
