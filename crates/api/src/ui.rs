//! The browser UI: static files compiled into the binary, so nothing is fetched at run time.

use axum::http::header;
use axum::response::IntoResponse;

fn file(content_type: &'static str, body: &'static str) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, content_type)], body)
}

pub async fn index() -> impl IntoResponse {
    file(
        "text/html; charset=utf-8",
        include_str!("../../../static/index.html"),
    )
}

pub async fn app_js() -> impl IntoResponse {
    file(
        "text/javascript; charset=utf-8",
        include_str!("../../../static/app.js"),
    )
}

pub async fn style_css() -> impl IntoResponse {
    file(
        "text/css; charset=utf-8",
        include_str!("../../../static/style.css"),
    )
}
