//! The browser UI: static files compiled into the binary, so nothing is fetched at run time.

use axum::http::header;
use axum::response::IntoResponse;

use crate::{ApiError, ApiPath as Path};

const JS: &str = "text/javascript; charset=utf-8";

/// Every file under `/static/`: its name, content type and content. The scripts are ES modules
/// that import one another by these names.
const ASSETS: &[(&str, &str, &str)] = &[
    ("app.js", JS, include_str!("../../../static/app.js")),
    ("ui.js", JS, include_str!("../../../static/ui.js")),
    ("charts.js", JS, include_str!("../../../static/charts.js")),
    (
        "policies.js",
        JS,
        include_str!("../../../static/policies.js"),
    ),
    ("jobs.js", JS, include_str!("../../../static/jobs.js")),
    (
        "evaluations.js",
        JS,
        include_str!("../../../static/evaluations.js"),
    ),
    ("compare.js", JS, include_str!("../../../static/compare.js")),
    (
        "frontier.js",
        JS,
        include_str!("../../../static/frontier.js"),
    ),
    (
        "style.css",
        "text/css; charset=utf-8",
        include_str!("../../../static/style.css"),
    ),
];

pub async fn index() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        include_str!("../../../static/index.html"),
    )
}

/// `GET /static/{file}`: one of the UI's files.
pub async fn asset(Path(file): Path<String>) -> Result<impl IntoResponse, ApiError> {
    let (_, content_type, body) = ASSETS
        .iter()
        .find(|(name, _, _)| *name == file)
        .ok_or_else(|| ApiError::NotFound(format!("no UI file {file:?}")))?;
    Ok(([(header::CONTENT_TYPE, *content_type)], *body))
}
