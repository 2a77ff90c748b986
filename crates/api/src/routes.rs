//! The route table: every path the service answers and its methods, built as a list so the
//! OpenAPI test compares the router itself with the document.

use std::sync::Arc;

use axum::Router;
use axum::routing::{MethodRouter, get, post};

use super::{
    AppState, MAX_BODY_BYTES, compare, evaluations, frontier, jobs, livez, metrics, openapi,
    policies, readyz, risk, scene, ui, v2,
};

/// A router that records each route it serves: the router is built from this list, so the
/// test comparing it with the OpenAPI document compares the router itself.
pub(super) struct Routes {
    pub(super) router: Router<Arc<AppState>>,
    table: Vec<(&'static str, &'static [&'static str])>,
}

impl Routes {
    fn add(
        mut self,
        path: &'static str,
        methods: &'static [&'static str],
        route: MethodRouter<Arc<AppState>>,
    ) -> Self {
        self.router = self.router.route(path, route);
        self.table.push((path, methods));
        self
    }
}

/// The service's routes: the API's own, the Open Inference Protocol's, and the UI.
pub(super) fn routes() -> Routes {
    let upload = axum::extract::DefaultBodyLimit::max(MAX_BODY_BYTES);
    let api = Routes {
        router: Router::new(),
        table: vec![],
    }
    .add("/livez", &["get"], get(livez))
    .add("/readyz", &["get"], get(readyz))
    .add("/metrics", &["get"], get(metrics::render))
    .add("/openapi.json", &["get"], get(openapi))
    .add(
        "/v1/policies",
        &["get", "post"],
        get(policies::list).post(policies::upload).layer(upload),
    )
    .add(
        "/v1/policies/{id}",
        &["get", "delete"],
        get(policies::get_one).delete(policies::delete),
    )
    .add("/v1/policies/{id}/onnx", &["get"], get(policies::download))
    // The act body's limit follows the model's shape (`observations::body_limit`).
    .add(
        "/v1/policies/{id}/act",
        &["post"],
        post(policies::act).layer(axum::extract::DefaultBodyLimit::disable()),
    )
    .add(
        "/v1/policies/{id}/act-scene",
        &["post"],
        post(scene::act_scene),
    )
    .add("/v1/aliases", &["get"], get(policies::list_aliases))
    .add(
        "/v1/aliases/{name}",
        &["get", "put", "delete"],
        get(policies::get_alias)
            .put(policies::put_alias)
            .delete(policies::delete_alias),
    )
    .add(
        "/v1/jobs",
        &["get", "post"],
        get(jobs::list).post(jobs::submit),
    )
    .add("/v1/jobs/estimate", &["post"], post(jobs::estimate))
    .add("/v1/jobs/defaults", &["get"], get(jobs::defaults))
    .add("/v1/jobs/{id}", &["get"], get(jobs::get_one))
    .add("/v1/jobs/{id}/cancel", &["post"], post(jobs::cancel))
    .add("/v1/jobs/{id}/retry", &["post"], post(jobs::retry))
    .add("/v1/jobs/{id}/events", &["get"], get(jobs::events))
    .add("/v1/events", &["get"], get(jobs::all_events))
    .add("/v1/evaluations", &["get"], get(evaluations::list))
    .add("/v1/evaluations/{id}", &["get"], get(evaluations::get_one))
    .add(
        "/v1/evaluations/{id}/histogram",
        &["get"],
        get(evaluations::histogram),
    )
    .add(
        "/v1/evaluations/{id}/episodes",
        &["get"],
        get(evaluations::episodes),
    )
    .add(
        "/v1/evaluations/{id}/episodes/{idx}/trajectory",
        &["get"],
        get(evaluations::trajectory),
    )
    .add("/v1/compare", &["get"], get(compare::compare))
    .add("/v1/frontier", &["get"], get(frontier::of_evaluations))
    .add("/v1/jobs/{id}/frontier", &["get"], get(frontier::of_sweep))
    .add("/v1/risk", &["post"], post(risk));
    ui_routes(v2_routes(api))
}

/// The Open Inference Protocol's routes (`/v2`).
fn v2_routes(r: Routes) -> Routes {
    r.add("/v2", &["get"], get(v2::server_metadata))
        .add("/v2/health/live", &["get"], get(v2::live))
        .add("/v2/health/ready", &["get"], get(v2::ready))
        .add("/v2/models/stats", &["get"], get(v2::all_stats))
        .add("/v2/models/{name}", &["get"], get(v2::model_metadata))
        .add("/v2/models/{name}/ready", &["get"], get(v2::model_ready))
        .add("/v2/models/{name}/config", &["get"], get(v2::model_config))
        .add("/v2/models/{name}/stats", &["get"], get(v2::model_stats))
        // Like act, the infer body's limit follows the model's shape.
        .add(
            "/v2/models/{name}/infer",
            &["post"],
            post(v2::infer).layer(axum::extract::DefaultBodyLimit::disable()),
        )
        .add(
            "/v2/models/{name}/versions/{version}",
            &["get"],
            get(v2::model_metadata),
        )
        .add(
            "/v2/models/{name}/versions/{version}/ready",
            &["get"],
            get(v2::model_ready),
        )
        .add(
            "/v2/models/{name}/versions/{version}/config",
            &["get"],
            get(v2::model_config),
        )
        .add(
            "/v2/models/{name}/versions/{version}/stats",
            &["get"],
            get(v2::model_stats),
        )
        .add(
            "/v2/models/{name}/versions/{version}/infer",
            &["post"],
            post(v2::infer).layer(axum::extract::DefaultBodyLimit::disable()),
        )
        .add(
            "/v2/repository/index",
            &["post"],
            post(v2::repository_index),
        )
}

/// The browser UI and its assets.
fn ui_routes(r: Routes) -> Routes {
    r.add("/", &["get"], get(ui::index))
        .add("/static/{file}", &["get"], get(ui::asset))
}

/// Every route the router serves and its methods (lower case), for tests and docs.
pub fn route_table() -> Vec<(&'static str, &'static [&'static str])> {
    routes().table
}
