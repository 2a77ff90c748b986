//! The one error type of the HTTP API, rendered as RFC 9457 `application/problem+json`.

use axum::Json;
use axum::extract::rejection::JsonRejection;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// A field of the request is invalid; `field` names it.
    #[error("{detail}")]
    Invalid { field: String, detail: String },
    #[error("{0}")]
    NotFound(String),
    #[error("the request body is not valid JSON for this endpoint: {0}")]
    Body(String),
    /// A failure on our side: logged, never sent in detail.
    #[error("internal error")]
    Internal(String),
}

impl ApiError {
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

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, title, field) = match &self {
            ApiError::Invalid { field, .. } => (
                StatusCode::UNPROCESSABLE_ENTITY,
                "Invalid request",
                Some(field.as_str()),
            ),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "Not found", None),
            ApiError::Body(_) => (StatusCode::BAD_REQUEST, "Malformed request body", None),
            ApiError::Internal(cause) => {
                eprintln!("internal error: {cause}");
                (StatusCode::INTERNAL_SERVER_ERROR, "Internal error", None)
            }
        };
        let body = Problem {
            r#type: "about:blank",
            title,
            status: status.as_u16(),
            detail: self.to_string(),
            field,
        };
        (
            status,
            [(header::CONTENT_TYPE, "application/problem+json")],
            Json(body),
        )
            .into_response()
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        ApiError::Body(r.body_text())
    }
}
