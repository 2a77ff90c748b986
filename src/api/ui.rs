//! The browser UI: static files compiled into the binary, so nothing is fetched at run time.

use std::sync::Arc;

use axum::Router;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;

use super::AppState;

fn file(content_type: &'static str, body: &'static str) -> impl IntoResponse + Clone {
    ([(header::CONTENT_TYPE, content_type)], body)
}

pub fn routes() -> Router<Arc<AppState>> {
    let index = file(
        "text/html; charset=utf-8",
        include_str!("../../static/index.html"),
    );
    let app = file(
        "text/javascript; charset=utf-8",
        include_str!("../../static/app.js"),
    );
    let css = file(
        "text/css; charset=utf-8",
        include_str!("../../static/style.css"),
    );
    Router::new()
        .route("/", get(move || async move { index }))
        .route("/static/app.js", get(move || async move { app }))
        .route("/static/style.css", get(move || async move { css }))
}
