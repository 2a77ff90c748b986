//! The one error type of the HTTP API, rendered as RFC 9457 `application/problem+json`.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// A field of the request is invalid; `field` names it.
    #[error("{detail}")]
    Invalid { field: String, detail: String },
    #[error("{0}")]
    NotFound(String),
    /// The change conflicts with the current state (a policy still in use).
    #[error("{0}")]
    Conflict(String),
    #[error("this endpoint changes state: send `Authorization: Bearer <CPTRL_TOKEN>`")]
    Unauthorized,
    /// The body is over the route's limit; `field` is `body`.
    #[error(
        "the request body is over this route's limit: {} bytes for uploads, what a full batch of the model's observations takes for act and infer, {} elsewhere",
        super::MAX_BODY_BYTES,
        super::SMALL_BODY_BYTES
    )]
    TooLarge,
    #[error("the service is not ready yet")]
    Unavailable,
    /// Too much CPU work is already waiting; try again shortly.
    #[error("the service is busy: try again in a second")]
    Busy,
    /// A cross-site request, or a `Host` this service does not answer to.
    #[error("{0}")]
    Forbidden(String),
    #[error("the body's Content-Type must be {expected}")]
    UnsupportedMediaType { expected: String },
    #[error("this route does not take that method (see /openapi.json)")]
    MethodNotAllowed,
    #[error("the request body is not valid JSON for this endpoint: {0}")]
    Body(String),
    /// A failure on our side: logged with its whole chain of causes, never sent in detail.
    #[error("internal error")]
    Internal(#[source] Internal),
}

/// What failed on our side, and why; shown (in the log only) with its whole chain of causes.
#[derive(Debug, thiserror::Error)]
pub struct Internal {
    what: String,
    #[source]
    source: Option<Box<dyn std::error::Error + Send + Sync>>,
}

impl std::fmt::Display for Internal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.what)?;
        let mut cause = self.source.as_deref().map(|e| e as &dyn std::error::Error);
        while let Some(e) = cause {
            write!(f, ": {e}")?;
            cause = e.source();
        }
        Ok(())
    }
}

impl ApiError {
    /// A failure on our side while doing `what`, caused by `source`.
    pub fn internal(
        what: impl Into<String>,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        ApiError::Internal(Internal {
            what: what.into(),
            source: Some(source.into()),
        })
    }

    /// A failure on our side with no error value behind it (a panic's message).
    pub fn internal_message(what: impl Into<String>) -> Self {
        ApiError::Internal(Internal {
            what: what.into(),
            source: None,
        })
    }

    pub fn invalid(field: impl Into<String>, detail: impl Into<String>) -> Self {
        ApiError::Invalid {
            field: field.into(),
            detail: detail.into(),
        }
    }
}

#[derive(Serialize)]
struct Problem<'a> {
    r#type: &'a str,
    title: &'a str,
    status: u16,
    detail: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    field: Option<&'a str>,
}

impl ApiError {
    /// The status this error answers with (the same on `/v1` and, but for `Invalid`, `/v2`).
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Unavailable | ApiError::Busy => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Body(_) => StatusCode::BAD_REQUEST,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// Logs a failure on our side (whose cause is never sent).
    pub fn log_internal(&self) {
        if let ApiError::Internal(cause) = self {
            tracing::error!(%cause, "internal error");
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        self.log_internal();
        let status = self.status();
        let (title, field) = match &self {
            ApiError::Invalid { field, .. } => ("Invalid request", Some(field.as_str())),
            ApiError::NotFound(_) => ("Not found", None),
            ApiError::Conflict(_) => ("Conflict", None),
            ApiError::Unauthorized => ("Unauthorized", None),
            ApiError::TooLarge => ("Request body too large", Some("body")),
            ApiError::Unavailable => ("Not ready", None),
            ApiError::Busy => ("Busy", None),
            ApiError::Forbidden(_) => ("Forbidden", None),
            ApiError::UnsupportedMediaType { .. } => {
                ("Unsupported media type", Some("Content-Type"))
            }
            ApiError::MethodNotAllowed => ("Method not allowed", None),
            ApiError::Body(_) => ("Malformed request body", None),
            ApiError::Internal(_) => ("Internal error", None),
        };
        let body = Problem {
            r#type: "about:blank",
            title,
            status: status.as_u16(),
            detail: self.to_string(),
            field,
        };
        let mut response = (
            status,
            [(header::CONTENT_TYPE, "application/problem+json")],
            Json(body),
        )
            .into_response();
        let headers = response.headers_mut();
        match self {
            ApiError::Unauthorized => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            ApiError::Busy => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            }
            _ => {}
        }
        response
    }
}

impl From<cptrl_store::StoreError> for ApiError {
    fn from(e: cptrl_store::StoreError) -> Self {
        use cptrl_store::StoreError;
        match e {
            StoreError::NotFound(m) => ApiError::NotFound(m),
            StoreError::Conflict(m) => ApiError::Conflict(m),
            e if e.is_constraint_violation() => {
                // The driver's text names tables and columns: log it, answer in our words.
                tracing::warn!(cause = %e, "constraint violation");
                ApiError::Conflict("the change conflicts with what is stored".into())
            }
            StoreError::KeyReused { key } => ApiError::invalid(
                "Idempotency-Key",
                format!(
                    "the key {key:?} was used for a different request: send a new key for new work"
                ),
            ),
            other => ApiError::internal("the store", other),
        }
    }
}

impl From<cptrl_jobs::LibraryError> for ApiError {
    fn from(e: cptrl_jobs::LibraryError) -> Self {
        use cptrl_jobs::LibraryError;
        match e {
            LibraryError::Store(s) => s.into(),
            LibraryError::NotFound(m) => ApiError::NotFound(m),
            e @ LibraryError::Ambiguous { .. } => ApiError::Conflict(e.to_string()),
            LibraryError::Policy(p) => ApiError::invalid("onnx", p.to_string()),
            other => ApiError::internal("the policy library", other),
        }
    }
}

impl From<cptrl_jobs::JobError> for ApiError {
    fn from(e: cptrl_jobs::JobError) -> Self {
        use cptrl_jobs::JobError;
        match e {
            JobError::Invalid { field, detail } => ApiError::Invalid { field, detail },
            JobError::Library(l) => l.into(),
            JobError::Store(s) => s.into(),
            other => ApiError::internal("the job queue", other),
        }
    }
}
