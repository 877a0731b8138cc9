//! Request extractors whose rejections are [`AppError`]s, so malformed input gets the same
//! clear JSON (or HTML) error as everything else.

use axum::extract::{FromRequest, FromRequestParts, Multipart, Request};
use axum::http::header;

use crate::error::AppError;
use crate::evaluation::submit::{Fields, RAW_TYPES, Upload};

/// A JSON body (`Content-Type: application/json`).
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(AppError))]
pub struct ApiJson<T>(pub T);

/// A urlencoded form body.
#[derive(FromRequest)]
#[from_request(via(axum::Form), rejection(AppError))]
pub struct PageForm<T>(pub T);

/// Path parameters.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(AppError))]
pub struct PathParams<T>(pub T);

/// Query string parameters.
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(AppError))]
pub struct QueryParams<T>(pub T);

fn header_text(headers: &header::HeaderMap, name: header::HeaderName) -> Result<Option<String>, AppError> {
    headers
        .get(&name)
        .map(|v| v.to_str().map(str::to_owned).map_err(|_| AppError::BadRequest(format!("the {name} header is not printable ASCII"))))
        .transpose()
}

/// A policy upload: a `multipart/form-data` form, or the package itself as the body (one of
/// [`RAW_TYPES`]) with the fields in the query string and a remote policy's API key in the
/// `X-Policy-Api-Key` header. Anything else is refused (`415`).
pub struct PackageUpload(pub Upload);

impl<S: Send + Sync> FromRequest<S> for PackageUpload {
    type Rejection = AppError;

    async fn from_request(req: Request, state: &S) -> Result<Self, AppError> {
        let content_type = header_text(req.headers(), header::CONTENT_TYPE)?.unwrap_or_default().to_ascii_lowercase();
        let essence = content_type.split(';').next().unwrap_or_default().trim().to_owned();
        if essence == "multipart/form-data" {
            let form = Multipart::from_request(req, state)
                .await
                .map_err(|e| AppError::UnsupportedMediaType(format!("send multipart/form-data: {}", e.body_text())))?;
            return Ok(PackageUpload(Upload::Form(form)));
        }
        if !RAW_TYPES.contains(&essence.as_str()) {
            return Err(AppError::UnsupportedMediaType(format!(
                "send multipart/form-data, or the package as the body ({}) with the fields in the query string",
                RAW_TYPES.join(", ")
            )));
        }
        let declared = match header_text(req.headers(), header::CONTENT_LENGTH)? {
            Some(n) => Some(n.trim().parse::<u64>().map_err(|_| AppError::BadRequest("Content-Length is not a number".into()))?),
            None => None,
        };
        let api_key = header_text(req.headers(), header::HeaderName::from_static("x-policy-api-key"))?;
        let fields = Fields::from_query(req.uri().query().unwrap_or_default(), api_key.as_deref())?;
        Ok(PackageUpload(Upload::Raw { fields: Box::new(fields), declared, body: req.into_body() }))
    }
}
