//! `GET /ui`: one static page (no build step, embedded in the binary) to try the model by
//! hand: pick frames, plan / reconstruct / predict, and see the answers drawn.

use axum::response::Html;

/// The page (`ui/index.html`).
const PAGE: &str = include_str!("../../ui/index.html");

pub async fn page() -> Html<&'static str> {
    Html(PAGE)
}
