//! `GET /ui`: one static page (no build step, embedded in the binary) to try the model by
//! hand: pick frames, plan / reconstruct / predict, and see the answers drawn; `GET /ui/drive`:
//! pick a seed and watch the server drive the sim car (`/v1/drive`), with the scores as they
//! come.

use axum::response::Html;

/// The page (`ui/index.html`).
const PAGE: &str = include_str!("../../ui/index.html");

pub async fn page() -> Html<&'static str> {
    Html(PAGE)
}

/// The Drive page (`ui/drive.html`).
const DRIVE_PAGE: &str = include_str!("../../ui/drive.html");

pub async fn drive_page() -> Html<&'static str> {
    Html(DRIVE_PAGE)
}
