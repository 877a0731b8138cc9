//! Account rules: what a valid email, name and password are, signing up, signing in, and
//! issuing API tokens. Handlers (web pages, JSON API, command line) all come through here.

use portal_protocol::Role;
use portal_store::{ApiToken, AuditActor, NewApiToken, NewSession, NewUser, Store, StoreError, User, now_millis};
use portal_web::pages::FormErrors;

use crate::auth::{password, secrets};
use crate::error::AppError;

pub const MAX_EMAIL: usize = 254;
pub const MAX_NAME: usize = 100;
pub const MIN_PASSWORD: usize = 10;
/// argon2 cost does not grow with length, but nobody needs more and it bounds request sizes.
pub const MAX_PASSWORD: usize = 1024;
pub const MAX_TOKEN_DAYS: u32 = 3650;

/// Trimmed and lower-cased, or why it is not an address we accept.
pub fn normalize_email(raw: &str) -> Result<String, String> {
    let email = raw.trim().to_lowercase();
    if email.is_empty() {
        return Err("enter your email address".into());
    }
    if email.chars().count() > MAX_EMAIL {
        return Err(format!("an email address has at most {MAX_EMAIL} characters"));
    }
    let (local, domain) = email.split_once('@').ok_or("this is not a valid email address (it has no @)")?;
    let bad_char = |c: char| c.is_whitespace() || c.is_control() || "<>()[],;:\\\"@".contains(c);
    if local.is_empty()
        || local.len() > 64
        || domain.len() < 3
        || !domain.contains('.')
        || domain.starts_with('.')
        || domain.ends_with('.')
        || domain.contains("..")
        || local.chars().any(bad_char)
        || domain.chars().any(|c| bad_char(c) || !(c.is_alphanumeric() || c == '.' || c == '-'))
    {
        return Err("this is not a valid email address".into());
    }
    Ok(email)
}

/// A trimmed one-line label of at most [`MAX_NAME`] characters; `what` names it in messages.
fn clean_label(raw: &str, what: &str, when_empty: &str) -> Result<String, String> {
    let label = raw.trim();
    if label.is_empty() {
        return Err(when_empty.into());
    }
    if label.chars().count() > MAX_NAME {
        return Err(format!("{what} has at most {MAX_NAME} characters"));
    }
    if label.chars().any(char::is_control) {
        return Err(format!("{what} cannot contain control characters"));
    }
    Ok(label.to_owned())
}

pub fn clean_display_name(raw: &str) -> Result<String, String> {
    clean_label(raw, "a display name", "enter a display name")
}

pub fn check_password(pw: &str) -> Result<(), String> {
    let n = pw.chars().count();
    if n < MIN_PASSWORD {
        return Err(format!("a password has at least {MIN_PASSWORD} characters"));
    }
    if pw.len() > MAX_PASSWORD {
        return Err(format!("a password has at most {MAX_PASSWORD} bytes"));
    }
    Ok(())
}

pub fn clean_token_name(raw: &str) -> Result<String, String> {
    clean_label(raw, "a token name", "give the token a name, e.g. where it will be used")
}

pub fn check_token_days(days: Option<u32>) -> Result<Option<u32>, String> {
    match days {
        Some(0) => Err("expiry is at least 1 day (leave empty for no expiry)".into()),
        Some(d) if d > MAX_TOKEN_DAYS => Err(format!("expiry is at most {MAX_TOKEN_DAYS} days")),
        d => Ok(d),
    }
}

pub struct SignUp {
    pub email: String,
    pub display_name: String,
    pub password: String,
}

/// Validates every field (reporting all problems at once), hashes the password and creates the
/// account. Nothing is written unless everything is valid.
pub async fn sign_up(store: &dyn Store, input: SignUp, role: Role, audit: Option<AuditActor>) -> Result<User, SignUpError> {
    let mut errors = FormErrors::default();
    let email = normalize_email(&input.email).map_err(|e| errors.add("email", e)).ok();
    let name = clean_display_name(&input.display_name).map_err(|e| errors.add("display_name", e)).ok();
    let _ = check_password(&input.password).map_err(|e| errors.add("password", e));
    let (Some(email), Some(display_name)) = (email, name) else {
        return Err(SignUpError::Invalid(errors));
    };
    if !errors.is_empty() {
        return Err(SignUpError::Invalid(errors));
    }
    let password_hash = password::hash(input.password).await.map_err(AppError::from)?;
    match store.create_user(NewUser { email, display_name, password_hash, role }, audit).await {
        Ok(user) => Ok(user),
        Err(StoreError::Conflict(msg)) => {
            let mut errors = FormErrors::default();
            errors.add("email", msg);
            Err(SignUpError::Invalid(errors))
        }
        Err(e) => Err(SignUpError::Other(e.into())),
    }
}

pub enum SignUpError {
    Invalid(FormErrors),
    Other(AppError),
}

impl From<AppError> for SignUpError {
    fn from(e: AppError) -> Self {
        SignUpError::Other(e)
    }
}

impl From<SignUpError> for AppError {
    fn from(e: SignUpError) -> Self {
        match e {
            SignUpError::Invalid(errors) => {
                let text: Vec<String> = errors.0.iter().map(|(f, m)| format!("{f}: {m}")).collect();
                AppError::Invalid(text.join("; "))
            }
            SignUpError::Other(e) => e,
        }
    }
}

#[derive(Debug, PartialEq, Eq)]
pub enum LoginFailure {
    BadCredentials,
    Disabled,
}

impl LoginFailure {
    pub fn message(&self) -> &'static str {
        match self {
            LoginFailure::BadCredentials => "wrong email or password",
            LoginFailure::Disabled => "this account has been disabled; contact an admin",
        }
    }
}

/// Checks a password. The disabled state is only revealed to someone who knows the password.
pub async fn authenticate(store: &dyn Store, email: &str, password_input: &str) -> Result<Result<User, LoginFailure>, AppError> {
    if password_input.len() > MAX_PASSWORD {
        return Ok(Err(LoginFailure::BadCredentials));
    }
    let email = email.trim().to_lowercase();
    let Some(creds) = store.credentials_by_email(&email).await? else {
        password::verify_dummy(password_input.to_owned()).await;
        return Ok(Err(LoginFailure::BadCredentials));
    };
    if !password::verify(password_input.to_owned(), creds.password_hash).await? {
        return Ok(Err(LoginFailure::BadCredentials));
    }
    if creds.user.disabled {
        return Ok(Err(LoginFailure::Disabled));
    }
    Ok(Ok(creds.user))
}

/// A new browser session: the cookie secret to hand to the browser (only its fingerprint is
/// stored) and its fresh CSRF token.
pub async fn start_session(store: &dyn Store, user: &User, ttl_secs: u64) -> Result<String, AppError> {
    let secret = secrets::random_token("");
    let now = now_millis();
    store
        .create_session(NewSession {
            token_hash: secrets::fingerprint(&secret),
            user_id: user.id,
            csrf_token: secrets::random_token(""),
            created_at: now,
            expires_at: now + (ttl_secs as i64) * 1000,
        })
        .await?;
    Ok(secret)
}

/// Creates an API token; the returned secret is shown once and never stored.
pub async fn issue_api_token(
    store: &dyn Store,
    user_id: i64,
    name: &str,
    expires_days: Option<u32>,
) -> Result<(ApiToken, String), AppError> {
    let name = clean_token_name(name).map_err(AppError::Invalid)?;
    let days = check_token_days(expires_days).map_err(AppError::Invalid)?;
    let secret = secrets::random_token(secrets::API_TOKEN_PREFIX);
    let now = now_millis();
    let token = store
        .create_api_token(NewApiToken {
            user_id,
            name,
            token_hash: secrets::fingerprint(&secret),
            prefix: secret.chars().take(secrets::API_TOKEN_PREFIX.len() + 6).collect(),
            created_at: now,
            expires_at: days.map(|d| now + i64::from(d) * 86_400_000),
        })
        .await?;
    Ok((token, secret))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn emails() {
        assert_eq!(normalize_email("  Ada@Example.ORG ").unwrap(), "ada@example.org");
        for bad in [
            "",
            "ada",
            "ada@",
            "@example.org",
            "a b@example.org",
            "ada@example",
            "a@@b.org",
            "ada@exa mple.org",
            "<script>@x.org",
            "ada@.org",
            "ada@x..org",
            "ada@x.org\n",
        ] {
            assert!(normalize_email(bad).is_err() || bad.trim() != bad, "{bad:?} accepted");
        }
        assert!(normalize_email(&format!("{}@example.org", "a".repeat(250))).is_err());
    }

    #[test]
    fn names_passwords_tokens() {
        assert_eq!(clean_display_name("  Ada L. ").unwrap(), "Ada L.");
        assert!(clean_display_name("   ").is_err());
        assert!(clean_display_name(&"x".repeat(101)).is_err());
        assert!(clean_display_name("a\u{0}b").is_err());
        assert!(check_password("short").is_err());
        assert!(check_password(&"p".repeat(1025)).is_err());
        assert!(check_password("long enough password").is_ok());
        assert!(check_token_days(Some(0)).is_err());
        assert!(check_token_days(Some(4000)).is_err());
        assert_eq!(check_token_days(None).unwrap(), None);
    }
}
