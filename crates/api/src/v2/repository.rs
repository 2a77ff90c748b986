//! The model repository extension: `POST /v2/repository/index` lists what `/v2` serves.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use serde::Deserialize;
use serde_json::json;

use super::V2Error;
use crate::extract::{body_rejection, parse_json};
use crate::{ApiError, AppState};

/// Policies read per store query when listing the repository.
const INDEX_PAGE: i64 = 500;

#[derive(Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexRequest {
    /// Only models that are ready (every stored policy is: each was validated and run once
    /// when it was stored).
    #[serde(default)]
    ready: bool,
}

/// `POST /v2/repository/index`: every stored policy by id, and every alias with the policy it
/// names as its version.
pub async fn repository_index(
    State(s): State<Arc<AppState>>,
    body: Result<axum::body::Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Json<Vec<serde_json::Value>>, V2Error> {
    let body = body.map_err(body_rejection)?;
    Ok(index(&s, &body).await?)
}

async fn index(s: &AppState, body: &[u8]) -> Result<Json<Vec<serde_json::Value>>, ApiError> {
    let req: IndexRequest = if body.iter().all(u8::is_ascii_whitespace) {
        IndexRequest::default()
    } else {
        // serde would also take a struct from an array (`[]`): only an object is a request.
        let v: serde_json::Value = parse_json(body)?;
        if !v.is_object() {
            return Err(ApiError::invalid("body", "the request is a JSON object"));
        }
        parse_json(body)?
    };
    // Every stored policy is ready, so `ready: true` lists the same models.
    let _ = req.ready;
    let store = s.library.store();
    let mut out = vec![];
    let mut after = 0;
    loop {
        let page = store
            .list_policies(&cptrl_store::PolicyQuery {
                after,
                limit: INDEX_PAGE,
                ..Default::default()
            })
            .await?;
        out.extend(
            page.iter()
                .map(|p| json!({ "name": p.id, "version": p.id, "state": "READY" })),
        );
        match page.last() {
            Some(last) if page.len() == INDEX_PAGE as usize => after = last.seq,
            _ => break,
        }
    }
    for a in store.aliases().await? {
        out.push(json!({ "name": a.name, "version": a.policy_id, "state": "READY" }));
    }
    Ok(Json(out))
}
