//! Receiving a policy submission: the upload (a multipart form, or the package itself as the
//! body with the fields in the query string) streams to a temporary file (hashed,
//! size-limited, never held whole in memory), the package is checked in the stub environment
//! (manifest, model shapes, a run on stub observations, latency), and only a valid package is
//! stored and queued. A rejected upload leaves no blob and no row and costs no quota; a dry
//! run (`check` alone) answers the same errors and stores nothing either way.

use std::path::Path;
use std::sync::Arc;

use axum::extract::Multipart;
use portal_protocol::{CellClass, EntryVisibility, Role, Task};
use portal_store::{BlobStore, NewSubmission, Quota, QuotaUsage, Store, Submission, User};

use super::sandbox::Sandbox;
use super::uploads::UploadGate;
use crate::error::{AppError, AppResult};
use crate::spool::{self, ScratchDir, TempFile};

const MAX_FIELD_BYTES: usize = 16 * 1024;

/// The form fields of a submission.
#[derive(Debug, Default, Clone)]
pub struct Fields {
    pub task: String,
    /// Empty for the simulated class (every task's default board).
    pub cell_class: String,
    pub name: String,
    pub method: String,
    pub representation: String,
    pub description: String,
    pub paper_url: String,
    pub code_url: String,
    pub anonymous: bool,
    /// `public` (the default when empty) or `private`.
    pub visibility: String,
    /// A remote policy's API key (`docs/remote-policies.md`).
    pub api_key: String,
    /// Enter a package this user entered on this board already, as a new entry.
    pub allow_duplicate: bool,
}

fn clean(field: &str, value: &str, max: usize, required: bool) -> AppResult<String> {
    let v = value.trim();
    if required && v.is_empty() {
        return Err(AppError::Invalid(format!("{field} is required")));
    }
    if v.chars().count() > max {
        return Err(AppError::Invalid(format!("{field} may be at most {max} characters")));
    }
    if v.chars().any(|c| c.is_control() && c != '\n' && c != '\r' && c != '\t') {
        return Err(AppError::Invalid(format!("{field} contains control characters")));
    }
    Ok(v.to_owned())
}

fn clean_link(field: &str, value: &str) -> AppResult<String> {
    let v = clean(field, value, 500, false)?;
    if v.is_empty() {
        return Ok(v);
    }
    match url::Url::parse(&v) {
        Ok(u) if matches!(u.scheme(), "http" | "https") => Ok(u.to_string()),
        _ => Err(AppError::Invalid(format!("{field} must be an http:// or https:// link"))),
    }
}

impl Fields {
    /// `require_name` is false for a dry run, which need not name a submission.
    fn checked(self, require_name: bool) -> AppResult<(Task, CellClass, EntryVisibility, Fields)> {
        let task: Task = self.task.trim().parse().map_err(|e: String| AppError::Invalid(format!("task: {e}")))?;
        let cell_class = match self.cell_class.trim() {
            "" => CellClass::sim_default(),
            c => c.parse().map_err(|e| AppError::Invalid(format!("cell_class: {e}")))?,
        };
        let visibility = match self.visibility.trim() {
            "" => EntryVisibility::Public,
            v => v.parse().map_err(|e| AppError::Invalid(format!("visibility: {e}")))?,
        };
        Ok((
            task,
            cell_class,
            visibility,
            Fields {
                task: task.to_string(),
                cell_class: String::new(),
                name: clean("name", &self.name, 100, require_name)?,
                method: clean("method", &self.method, 100, false)?,
                representation: clean("representation", &self.representation, 100, false)?,
                description: clean("description", &self.description, 4000, false)?,
                paper_url: clean_link("paper_url", &self.paper_url)?,
                code_url: clean_link("code_url", &self.code_url)?,
                anonymous: self.anonymous,
                visibility: String::new(),
                api_key: self.api_key,
                allow_duplicate: self.allow_duplicate,
            },
        ))
    }
}

/// What receiving submissions uses: the store and blob store, this server's scratch
/// directory, package checks and upload slots, and the limits.
#[derive(Clone)]
pub struct Submissions {
    pub store: Arc<dyn Store>,
    pub blobs: BlobStore,
    pub scratch: Arc<ScratchDir>,
    pub sandbox: Arc<Sandbox>,
    pub uploads: Arc<UploadGate>,
    pub remote: super::remote::RemoteTerms,
    pub secrets: Arc<crate::secrets::Secrets>,
    pub limits: Limits,
}

/// A researcher's limits (admins have none) and the largest package.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub per_day: u32,
    pub concurrent: u32,
    pub max_package_bytes: u64,
}

impl Limits {
    pub fn quota_for(&self, user: &User) -> Option<Quota> {
        (user.role != Role::Admin).then_some(Quota { per_day: self.per_day as i64, concurrent: self.concurrent as i64 })
    }
}

/// A quota and its use as the API shows it.
fn quota_status(q: Quota, used: QuotaUsage) -> portal_protocol::api::QuotaStatus {
    let remaining = (q.per_day - used.today).max(0);
    portal_protocol::api::QuotaStatus {
        per_day: q.per_day,
        used_today: used.today,
        remaining_today: remaining,
        concurrent: q.concurrent,
        active: used.active,
        next_at: used.oldest_today.filter(|_| remaining == 0).map(|t| portal_protocol::time::format(t + portal_store::QUOTA_WINDOW_MS)),
    }
}

/// Longest API key accepted.
const MAX_API_KEY_CHARS: usize = 1024;

/// A remote policy's API key from its form field: `None` when empty; sent as one header value,
/// so printable ASCII only.
fn api_key(field: &str) -> AppResult<Option<String>> {
    let key = field.trim();
    if key.is_empty() {
        return Ok(None);
    }
    if key.len() > MAX_API_KEY_CHARS || !key.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(AppError::Invalid(format!("api_key must be 1 to {MAX_API_KEY_CHARS} printable ASCII characters without spaces")));
    }
    Ok(Some(key.to_owned()))
}

/// How an upload arrives.
pub enum Upload {
    /// `multipart/form-data`: the fields and the `package` file.
    Form(Multipart),
    /// The package as the whole body, the fields from the query string: nothing to parse
    /// between the socket and the file (the starter kit sends this).
    Raw { fields: Box<Fields>, declared: Option<u64>, body: axum::body::Body },
}

/// The content types a raw upload may carry: a tar or gzipped tar, or bytes.
pub const RAW_TYPES: [&str; 5] =
    ["application/octet-stream", "application/x-tar", "application/tar", "application/gzip", "application/x-gzip"];

impl Fields {
    /// A raw upload's fields: the query string's parameters (each at most once, the same names
    /// and limits as the form's), the API key from the `X-Policy-Api-Key` header, so it never
    /// sits in a URL or a log line.
    pub fn from_query(query: &str, api_key: Option<&str>) -> AppResult<Fields> {
        let mut fields = Fields { api_key: api_key.unwrap_or_default().to_owned(), ..Fields::default() };
        let mut seen = std::collections::BTreeSet::new();
        for (name, value) in url::form_urlencoded::parse(query.as_bytes()) {
            if value.len() > MAX_FIELD_BYTES {
                return Err(AppError::PayloadTooLarge(format!("the field {name:.40} is longer than {MAX_FIELD_BYTES} bytes")));
            }
            if name == "api_key" {
                return Err(AppError::BadRequest("send api_key in the X-Policy-Api-Key header, not in the URL".into()));
            }
            if !fields.set(&name, value.into_owned()) {
                continue;
            }
            if !seen.insert(name.clone().into_owned()) {
                return Err(AppError::BadRequest(format!("the field {name:.40} is given twice")));
            }
        }
        Ok(fields)
    }

    /// Sets the field `name`; false for a name no field has (a newer client's), ignored.
    fn set(&mut self, name: &str, value: String) -> bool {
        let yes = |v: &str| matches!(v.trim(), "true" | "on" | "1" | "yes");
        match name {
            "task" => self.task = value,
            "cell_class" => self.cell_class = value,
            "name" => self.name = value,
            "method" => self.method = value,
            "representation" => self.representation = value,
            "description" => self.description = value,
            "paper_url" => self.paper_url = value,
            "code_url" => self.code_url = value,
            "anonymous" => self.anonymous = yes(&value),
            "allow_duplicate" => self.allow_duplicate = yes(&value),
            "visibility" => self.visibility = value,
            "api_key" => self.api_key = value,
            _ => return false,
        }
        true
    }
}

/// Reads the upload: text fields, and the package streamed to `dest`.
async fn receive(upload: Upload, dest: &Path, limit: u64) -> AppResult<(Fields, Option<(String, u64)>)> {
    let too_large = || AppError::PayloadTooLarge(format!("policy packages may be at most {limit} bytes"));
    let mut form = match upload {
        Upload::Form(form) => form,
        Upload::Raw { fields, declared, body } => {
            // Refused before a byte is read when the client says how large it is.
            if declared.is_some_and(|n| n > limit) {
                return Err(too_large());
            }
            let package = spool::write_hashed(dest, body.into_data_stream(), limit, too_large).await?;
            return Ok((*fields, Some(package)));
        }
    };
    let mut fields = Fields::default();
    let mut package = None;
    let broken = |e: axum::extract::multipart::MultipartError| {
        AppError::BadRequest(format!("the upload is not valid multipart/form-data: {}", e.body_text()))
    };
    while let Some(mut field) = form.next_field().await.map_err(broken)? {
        let name = field.name().unwrap_or_default().to_owned();
        if name == "package" {
            if package.is_some() {
                return Err(AppError::BadRequest("send one package".into()));
            }
            package = Some(spool::write_hashed(dest, &mut field, limit, too_large).await?);
            continue;
        }
        let mut value = Vec::new();
        while let Some(chunk) = field.chunk().await.map_err(broken)? {
            value.extend_from_slice(&chunk);
            if value.len() > MAX_FIELD_BYTES {
                return Err(AppError::PayloadTooLarge(format!("the field {name:.40} is longer than {MAX_FIELD_BYTES} bytes")));
            }
        }
        let value = String::from_utf8(value).map_err(|_| AppError::BadRequest(format!("the field {name:.40} is not UTF-8 text")))?;
        fields.set(&name, value); // `_csrf` and fields of newer clients are ignored
    }
    Ok((fields, package))
}

/// An upload that passed every check, still in its temporary file.
pub struct Checked {
    /// Dropped after the temporary file (fields drop in order): the slot bounds disk use.
    temp: TempFile,
    _slot: super::uploads::UploadSlot,
    task: Task,
    cell_class: CellClass,
    visibility: EntryVisibility,
    fields: Fields,
    /// The ONNX package's or remote policy's manifest, as stored.
    manifest: serde_json::Value,
    /// A remote policy's `max_sessions`.
    max_sessions: Option<i64>,
    /// `None` for an agent's policy, measured when the agent connects.
    latency_ms: Option<f64>,
    sha256: String,
    bytes: u64,
}

impl Checked {
    /// What a dry run answers: the checks passed, nothing was stored.
    pub fn report(&self) -> portal_protocol::api::PackageCheck {
        portal_protocol::api::PackageCheck {
            valid: true,
            task: self.task.to_string(),
            cell_class: self.cell_class.to_string(),
            inference_ms: self.latency_ms.unwrap_or(0.0),
            package_sha256: self.sha256.clone(),
            package_bytes: self.bytes,
            manifest: self.manifest.clone(),
        }
    }
}

impl Submissions {
    /// The user's limits and their use now; `None` for admins, who have none.
    pub async fn quota_status(&self, user: &User) -> AppResult<Option<portal_protocol::api::QuotaStatus>> {
        let Some(q) = self.limits.quota_for(user) else { return Ok(None) };
        let used = self.store.submission_usage(user.id, portal_store::now_millis()).await?;
        Ok(Some(quota_status(q, used)))
    }

    /// Receives an upload and runs every check a submission gets (fields, open board, the package
    /// in the stub environment), touching neither quota nor storage; within the user's upload
    /// rate and one of the server's upload slots (`uploads.rs`). `require_name` is false for a
    /// dry run, which may omit the submission's fields.
    pub async fn check(&self, user: &User, upload: Upload, require_name: bool) -> AppResult<Checked> {
        let slot = self.uploads.admit(user.id)?;
        let temp = TempFile::new(&self.scratch, "package");
        let (fields, package) = receive(upload, temp.path(), self.limits.max_package_bytes).await?;
        let (sha256, bytes) = package.ok_or_else(|| AppError::Invalid("attach the policy package in the `package` field".into()))?;
        // A browser form sent without a chosen file carries an empty `package` part.
        if bytes == 0 {
            return Err(AppError::Invalid("choose a package file (.tar or .tar.gz) to upload".into()));
        }
        let (task, cell_class, visibility, fields) = fields.checked(require_name)?;
        // A closed board is refused before the package is checked: the answer is the same.
        if !self.store.boards().await?.iter().any(|b| b.task == task.as_str() && b.cell_class == cell_class) {
            return Err(portal_store::StoreError::BoardClosed { task: task.to_string(), cell_class: cell_class.to_string() }.into());
        }
        // The same package twice is most often a mistake that spends quota on a duplicate
        // entry; the dry run says so too, before anything is spent.
        if !fields.allow_duplicate
            && let Some(first) = self.store.same_package(user.id, &sha256, task.as_str(), &cell_class).await?
        {
            return Err(AppError::DuplicatePackage { id: first.id, name: portal_protocol::text::printable(&first.name, 120) });
        }
        let path = temp.path().to_owned();
        let remote = tokio::task::spawn_blocking(move || {
            std::fs::File::open(&path).map_err(|e| format!("reading the package: {e}")).and_then(portal_policy::package::remote_manifest)
        })
        .await
        .map_err(|e| AppError::Internal(e.into()))?
        .map_err(|why| AppError::Invalid(format!("the package was rejected: {why}")))?;
        let (manifest, latency_ms, max_sessions) = match remote {
            Some(m) => {
                if m.task != task {
                    return Err(AppError::Invalid(format!(
                        "the package was rejected: policy.toml is for {}, but the submission is for {task}",
                        m.task
                    )));
                }
                let value = serde_json::to_value(&m).expect("manifests serialise");
                let sessions = Some(i64::from(m.remote.max_sessions));
                if m.remote.agent {
                    // Checked over the network when its agent first connects; it waits till then.
                    if !fields.api_key.trim().is_empty() {
                        return Err(AppError::Invalid("api_key is for a policy server at a url; an agent needs none".into()));
                    }
                    (value, None, sessions)
                } else {
                    let checked = self.remote.check(&m, api_key(&fields.api_key)?).await?;
                    (value, Some(checked.latency_ms_median), sessions)
                }
            }
            None => {
                if !fields.api_key.trim().is_empty() {
                    return Err(AppError::Invalid("api_key is for remote policies; an ONNX package needs none".into()));
                }
                let (m, latency_ms) = self.sandbox.check(temp.path(), task).await?;
                (serde_json::to_value(&m).expect("manifests serialise"), Some(latency_ms), None)
            }
        };
        Ok(Checked { temp, _slot: slot, task, cell_class, visibility, fields, manifest, max_sessions, latency_ms, sha256, bytes })
    }

    /// The whole upload: receive, check, store, queue.
    pub async fn submit(&self, user: &User, upload: Upload) -> AppResult<Submission> {
        let quota = self.limits.quota_for(user);
        let Checked { temp, _slot, task, cell_class, visibility, fields, manifest, max_sessions, latency_ms, sha256, bytes } =
            self.check(user, upload, true).await?;
        // Sealed before it reaches the database, bound to its owner and package; never shown again.
        let secret = api_key(&fields.api_key)?.map(|key| self.secrets.seal(&key, &crate::secrets::submission_binding(user.id, &sha256)));
        let key = format!("policies/{}/{}.tar", user.id, uuid::Uuid::new_v4());
        spool::store(&self.blobs, temp, &key).await?;
        let new = NewSubmission {
            user_id: user.id,
            task: task.to_string(),
            cell_class,
            name: fields.name,
            method: fields.method,
            representation: fields.representation,
            description: fields.description,
            paper_url: fields.paper_url,
            code_url: fields.code_url,
            anonymous: fields.anonymous,
            visibility,
            baseline: None,
            package_key: Some(key.clone()),
            package_sha256: sha256,
            package_bytes: bytes as i64,
            manifest: manifest.to_string(),
            inference_ms: latency_ms,
            rerun_of: None,
            max_sessions,
            secret,
            paused: latency_ms.is_none().then_some(portal_protocol::PauseReason::AwaitingAgent),
        };
        match self.store.create_submission(new, quota, portal_store::now_millis()).await {
            Ok(s) => Ok(s),
            Err(e) => {
                let _ = self.blobs.delete(&key).await;
                Err(e.into())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_raw_uploads_query_gives_the_fields_once_each_and_the_key_only_by_header() {
        let f = Fields::from_query("task=pouring&name=My%20BC+policy&anonymous=yes&future_field=1", Some("sk-1")).unwrap();
        assert_eq!((f.task.as_str(), f.name.as_str(), f.anonymous, f.api_key.as_str()), ("pouring", "My BC policy", true, "sk-1"));
        let refused = |q: &str| Fields::from_query(q, None).unwrap_err().to_string();
        assert!(refused("task=pouring&task=scooping").contains("task is given twice"));
        assert!(refused("task=pouring&api_key=sk-1").contains("X-Policy-Api-Key header"));
        assert!(refused(&format!("name={}", "n".repeat(MAX_FIELD_BYTES + 1))).contains("longer than"));
        // Unknown names may repeat (a newer client's fields): ignored, like the form's.
        assert!(Fields::from_query("x=1&x=2&task=pouring", None).is_ok());
    }
}
