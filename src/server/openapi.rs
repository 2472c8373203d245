//! `/openapi.json`, generated from the handlers' `#[utoipa::path]` attributes and the JSON body
//! types of [`super::wire`], so the document cannot drift from the routes or the answers.

use axum::Json;
use utoipa::OpenApi;

use super::{drive_route, health, oip_rest, session_routes, tasks, wire};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "unidwm",
        description = "UniDWM driving world model: plans, 4D reconstruction and predicted frames"
    ),
    paths(
        tasks::plan,
        tasks::reconstruct,
        tasks::predict,
        drive_route::drive,
        session_routes::create,
        session_routes::describe,
        session_routes::delete,
        session_routes::push_frame,
        oip_rest::server_metadata,
        oip_rest::model_metadata,
        oip_rest::model_ready,
        oip_rest::infer_handler,
        health::live,
        health::ready,
        health::metrics_text,
    ),
    components(schemas(wire::ErrorBody))
)]
struct ApiDoc;

pub fn build() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

pub async fn document() -> Json<utoipa::openapi::OpenApi> {
    Json(build())
}
