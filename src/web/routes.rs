//! What the web server answers: the page and its assets (built into the
//! binary: nothing is fetched from elsewhere), `/metrics`, the live image
//! (MJPEG), the live state (server-sent events), and the actions.

use super::actions::{Action, Refusal, TOKEN_HEADER};
use super::metrics;
use super::server::WebState;
use axum::body::{Body, Bytes};
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::stream::{self, Stream};
use serde::Deserialize;
use std::convert::Infallible;
use std::sync::Arc;

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// The MJPEG parts' boundary.
const BOUNDARY: &str = "tiltcam-frame";

pub(super) fn router(state: Arc<WebState>) -> Router {
    Router::new()
        .route("/", get(|| async { ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], INDEX_HTML) }))
        .route("/app.js", get(|| async { ([(header::CONTENT_TYPE, "text/javascript; charset=utf-8")], APP_JS) }))
        .route("/style.css", get(|| async { ([(header::CONTENT_TYPE, "text/css; charset=utf-8")], STYLE_CSS) }))
        .route("/metrics", get(metrics_text))
        .route("/stream.mjpg", get(mjpeg))
        .route("/frame.jpg", get(one_frame))
        .route("/events", get(events))
        .route("/api/status", get(status))
        .route("/api/coverage", get(coverage))
        .route("/api/point_reasons", get(|| async { Json(super::render::reason_colours()) }))
        .route("/api/edit", post(enter_edit))
        .route("/api/run", post(leave_edit))
        .route("/api/action/{name}", post(action))
        .with_state(state)
}

async fn metrics_text(State(s): State<Arc<WebState>>, headers: HeaderMap) -> Response {
    let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()).unwrap_or("");
    let format = metrics::Format::from_accept(accept);
    match metrics::exposition(&s.registry, format) {
        Ok(text) => ([(header::CONTENT_TYPE, format.content_type())], text).into_response(),
        Err(_) => (StatusCode::INTERNAL_SERVER_ERROR, "encoding the metrics failed").into_response(),
    }
}

/// `multipart/x-mixed-replace`: every new frame the renderer makes, as a
/// JPEG part, until the client leaves or the server stops.
async fn mjpeg(State(s): State<Arc<WebState>>) -> Response {
    let rx = s.jpeg.subscribe();
    let stopping = s.stopping.clone();
    let parts = stream::unfold((rx, stopping, 0u64), |(mut rx, mut stopping, last)| async move {
        loop {
            let next = rx.borrow_and_update().clone();
            if let Some(j) = next.filter(|j| j.seq != last) {
                let head =
                    format!("--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n", j.bytes.len());
                let mut part = Vec::with_capacity(head.len() + j.bytes.len() + 2);
                part.extend_from_slice(head.as_bytes());
                part.extend_from_slice(&j.bytes);
                part.extend_from_slice(b"\r\n");
                return Some((Ok::<_, Infallible>(Bytes::from(part)), (rx, stopping, j.seq)));
            }
            tokio::select! {
                changed = rx.changed() => if changed.is_err() { return None },
                _ = stopping.wait_for(|s| *s) => return None,
            }
        }
    });
    (
        [
            (header::CONTENT_TYPE, format!("multipart/x-mixed-replace; boundary={BOUNDARY}")),
            (header::CACHE_CONTROL, "no-store".into()),
        ],
        Body::from_stream(parts),
    )
        .into_response()
}

/// The newest rendered frame (404 before the live image was first watched).
async fn one_frame(State(s): State<Arc<WebState>>) -> Response {
    match s.jpeg.borrow().clone() {
        Some(j) => ([(header::CONTENT_TYPE, "image/jpeg")], j.bytes.clone()).into_response(),
        None => (StatusCode::NOT_FOUND, "no frame yet: open /stream.mjpg (the page) first").into_response(),
    }
}

/// Server-sent events: every status sample as one `data:` line of JSON.
async fn events(State(s): State<Arc<WebState>>) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let rx = s.status.subscribe();
    let stopping = s.stopping.clone();
    let samples = stream::unfold((rx, stopping), |(mut rx, mut stopping)| async move {
        tokio::select! {
            changed = rx.changed() => changed.ok()?,
            _ = stopping.wait_for(|s| *s) => return None,
        }
        let json = rx.borrow_and_update().clone();
        Some((Ok(Event::default().data(json.as_str())), (rx, stopping)))
    });
    Sse::new(samples).keep_alive(KeepAlive::default())
}

async fn status(State(s): State<Arc<WebState>>) -> Response {
    let json = s.status.borrow().clone();
    ([(header::CONTENT_TYPE, "application/json")], json.as_str().to_string()).into_response()
}

/// The calibration's coverage map and the platform's box on it.
async fn coverage(State(s): State<Arc<WebState>>) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], s.coverage.clone()).into_response()
}

fn token(headers: &HeaderMap) -> Option<&str> {
    headers.get(TOKEN_HEADER).and_then(|v| v.to_str().ok()).filter(|t| !t.is_empty())
}

/// An action's answer: `{"done": …, "detail": …}`.
fn answer(status: StatusCode, done: bool, detail: &str) -> Response {
    (status, Json(serde_json::json!({ "done": done, "detail": detail }))).into_response()
}

fn refused(r: Refusal) -> Response {
    let status = match r {
        Refusal::NoToken | Refusal::BadToken | Refusal::RunMode => StatusCode::FORBIDDEN,
        Refusal::NotConfirmed => StatusCode::BAD_REQUEST,
    };
    answer(status, false, r.reason())
}

async fn enter_edit(State(s): State<Arc<WebState>>, headers: HeaderMap) -> Response {
    let r = s.lock.lock().unwrap_or_else(|e| e.into_inner()).enter_edit(token(&headers));
    match r {
        Ok(()) => answer(StatusCode::OK, true, "Edit mode"),
        Err(e) => refused(e),
    }
}

async fn leave_edit(State(s): State<Arc<WebState>>) -> Response {
    s.lock.lock().unwrap_or_else(|e| e.into_inner()).leave_edit();
    answer(StatusCode::OK, true, "Run mode")
}

#[derive(Debug, Default, Deserialize)]
#[serde(default)]
struct ActionBody {
    confirm: bool,
}

async fn action(
    State(s): State<Arc<WebState>>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Option<Json<ActionBody>>,
) -> Response {
    let action = match name.as_str() {
        "re-reference" => Action::ReReference,
        "force-keyframe" => Action::ForceKeyframe,
        _ => return answer(StatusCode::NOT_FOUND, false, "no such action (re-reference, force-keyframe)"),
    };
    let confirmed = body.is_some_and(|b| b.confirm);
    if let Err(r) = s.lock.lock().unwrap_or_else(|e| e.into_inner()).allow(action, token(&headers), confirmed) {
        return refused(r);
    }
    let Some(run) = s.view.actions.clone() else {
        let why = "this appliance takes no actions from the page (it has no control socket)";
        s.lock.lock().unwrap_or_else(|e| e.into_inner()).note(action.name(), false, why);
        return answer(StatusCode::SERVICE_UNAVAILABLE, false, why);
    };
    // The appliance's answer can take seconds (a re-reference waits for a keyframe): off the runtime's thread.
    let result = tokio::task::spawn_blocking(move || run(action))
        .await
        .unwrap_or_else(|e| Err(format!("the action's thread failed: {e}")));
    let mut lock = s.lock.lock().unwrap_or_else(|e| e.into_inner());
    match result {
        Ok(detail) => {
            lock.note(action.name(), true, &detail);
            answer(StatusCode::OK, true, &detail)
        }
        Err(why) => {
            lock.note(action.name(), false, &why);
            answer(StatusCode::CONFLICT, false, &why)
        }
    }
}
