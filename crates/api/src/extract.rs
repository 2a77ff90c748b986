//! Extractors whose rejections are [`ApiError`]s, so a malformed body, path or query gets the same
//! problem+json — naming the field — as every other error.

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, PathRejection};
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use serde::de::DeserializeOwned;

use super::ApiError;
use super::words::{parse_message, serde_message};

/// A JSON body (`Content-Type: application/json` required), parsed with the failing field's
/// path in the error.
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        require_content_type(req.headers(), &["application/json"])?;
        let bytes = Bytes::from_request(req, state)
            .await
            .map_err(body_rejection)?;
        parse_json(&bytes).map(ApiJson)
    }
}

/// A query string parsed into `T` (unknown fields refused by `T`), the field named on error.
pub struct ApiQuery<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        let query = parts.uri.query().unwrap_or_default();
        let de = serde_urlencoded::Deserializer::new(form_urlencoded::parse(query.as_bytes()));
        serde_path_to_error::deserialize(de)
            .map(ApiQuery)
            .map_err(|e| {
                let path = e.path().to_string();
                let msg = e.into_inner().to_string();
                let field = field_of(&path, &msg, "query");
                let detail = match number_form(&msg) {
                    // The standard parsers' messages name neither the field nor the value.
                    Some(form) => {
                        let given = form_urlencoded::parse(query.as_bytes())
                            .find(|(k, _)| *k == field)
                            .map(|(_, v)| v.into_owned())
                            .unwrap_or_default();
                        parse_message(&field, &given, form)
                    }
                    None => serde_message(&field, &msg),
                };
                ApiError::invalid(field, detail)
            })
    }
}

/// Path parameters; a parameter that does not parse is a 422 naming it.
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(ApiPath(v)),
            Err(r) => {
                // A route's only parameter is reported without its name: look it up.
                let only = axum::extract::RawPathParams::from_request_parts(parts, state)
                    .await
                    .ok()
                    .and_then(|p| {
                        let keys: Vec<String> = p.iter().map(|(k, _)| k.to_owned()).collect();
                        (keys.len() == 1).then(|| keys[0].clone())
                    });
                Err(path_error(r, only))
            }
        }
    }
}

fn path_error(r: PathRejection, only: Option<String>) -> ApiError {
    use axum::extract::path::ErrorKind;
    match r {
        PathRejection::FailedToDeserializePathParams(e) => {
            let field = match e.kind() {
                ErrorKind::ParseErrorAtKey { key, .. }
                | ErrorKind::InvalidUtf8InPathParam { key }
                | ErrorKind::DeserializeError { key, .. } => key.clone(),
                _ => only.unwrap_or_else(|| "path".to_owned()),
            };
            let detail = match e.kind() {
                ErrorKind::ParseErrorAtKey {
                    value,
                    expected_type,
                    ..
                }
                | ErrorKind::ParseErrorAtIndex {
                    value,
                    expected_type,
                    ..
                }
                | ErrorKind::ParseError {
                    value,
                    expected_type,
                } => parse_message(&field, value, expected_type),
                ErrorKind::DeserializeError { message, .. } | ErrorKind::Message(message) => {
                    serde_message(&field, message)
                }
                _ => e.body_text(),
            };
            ApiError::invalid(field, detail)
        }
        other => ApiError::invalid("path", other.body_text()),
    }
}

/// The number type a standard parser's message (as serde_urlencoded passes it on) was about.
fn number_form(msg: &str) -> Option<&'static str> {
    match msg {
        "invalid digit found in string"
        | "cannot parse integer from empty string"
        | "number too large to fit in target type"
        | "number too small to fit in target type" => Some("i64"),
        "invalid float literal" => Some("f64"),
        _ => None,
    }
}

/// The body of a route that reads raw bytes, with a limit rejection as 413.
pub fn body_rejection(e: BytesRejection) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::TooLarge
    } else {
        ApiError::Body(e.body_text())
    }
}

/// Refuses a body whose `Content-Type` is not one of `accepted` (parameters such as `charset`
/// allowed): a browser form cannot send these types across sites without a preflight.
pub fn require_content_type(
    headers: &HeaderMap,
    accepted: &[&'static str],
) -> Result<(), ApiError> {
    let given = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| {
            v.split(';')
                .next()
                .unwrap_or_default()
                .trim()
                .to_ascii_lowercase()
        });
    match given {
        Some(g) if accepted.iter().any(|a| *a == g) => Ok(()),
        _ => Err(ApiError::UnsupportedMediaType {
            expected: accepted.join(" or "),
        }),
    }
}

/// Parses JSON; a value of the wrong shape is 422 naming its path, broken JSON is 400.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        json_error(&path, inner)
    })?;
    de.end().map_err(|e| ApiError::Body(e.to_string()))?;
    Ok(value)
}

/// Reads `T` from an already-parsed JSON value, the failing field's path in the error.
pub fn from_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, ApiError> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        json_error(&path, e.into_inner())
    })
}

fn json_error(path: &str, e: serde_json::Error) -> ApiError {
    use serde_json::error::Category;
    match e.classify() {
        Category::Data => {
            let msg = e.to_string();
            let field = field_of(path, &msg, "body");
            let detail = serde_message(&field, &msg);
            ApiError::invalid(field, detail)
        }
        Category::Io | Category::Syntax | Category::Eof => ApiError::Body(e.to_string()),
    }
}

/// The field an error is about: its path, extended by the field a "missing field `x`" or
/// "unknown field `x`" message names (serde reports those at the parent).
pub fn field_of(path: &str, msg: &str, root: &str) -> String {
    let named = ["missing field `", "unknown field `"]
        .iter()
        .find_map(|p| msg.split_once(p))
        .and_then(|(_, rest)| rest.split('`').next());
    let base = if path == "." || path.is_empty() {
        None
    } else {
        Some(path)
    };
    match (base, named) {
        (Some(b), Some(n)) if b == n || b.ends_with(&format!(".{n}")) => b.to_owned(),
        (Some(b), Some(n)) => format!("{b}.{n}"),
        (Some(b), None) => b.to_owned(),
        (None, Some(n)) => n.to_owned(),
        (None, None) => root.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_named_from_the_path_and_serde_messages() {
        assert_eq!(field_of(".", "missing field `policy`", "body"), "policy");
        assert_eq!(
            field_of("stage2.spsa", "unknown field `x`, expected one of", "body"),
            "stage2.spsa.x"
        );
        assert_eq!(
            field_of("evaluation.peds", "bad value", "body"),
            "evaluation.peds"
        );
        assert_eq!(field_of(".", "trailing", "query"), "query");
    }

    #[test]
    fn a_wrong_shape_is_422_at_its_path_and_broken_json_is_400() {
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        struct Inner {
            n: u32,
        }
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        struct Outer {
            inner: Inner,
        }
        match parse_json::<Outer>(br#"{"inner": {"n": -1}}"#) {
            Err(ApiError::Invalid { field, .. }) => assert_eq!(field, "inner.n"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            parse_json::<Outer>(b"{\"inner\": "),
            Err(ApiError::Body(_))
        ));
        assert!(matches!(
            parse_json::<Outer>(br#"{"inner": {"n": 1}} x"#),
            Err(ApiError::Body(_))
        ));
    }
}
