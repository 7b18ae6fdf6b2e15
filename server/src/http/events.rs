//! `GET /api/v1/events`: the live feed over WebSocket.
//!
//! Subscribe with `?topics=jobs,cell` and/or by sending
//! `{"subscribe": ["job:3"]}` / `{"unsubscribe": [...]}`. Every change of the
//! subscription is acknowledged with `{"type": "subscribed", "topics": [...]}`;
//! events published after the acknowledgement are delivered. A client that
//! falls more than the channel's capacity behind is closed (code 4000,
//! "lagged"), so it can never hold back the cell or other clients.
//!
//! Bounded: a socket follows at most `http.max_topics_per_socket` topics (a
//! subscription beyond is refused with an error message and changes
//! nothing) and a client message larger than `http.max_ws_message_bytes`
//! closes the socket (1009), so no client can make the daemon hold more
//! than a few kilobytes for it.

use std::collections::BTreeSet;

use axum::extract::rejection::QueryRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::response::Response;
use serde::Deserialize;
use tokio::sync::broadcast::error::RecvError;

use super::{ApiError, AppState, Caller, ErrorBody};
use crate::auth::Role;
use crate::events::valid_topic;

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct EventsQuery {
    /// Comma-separated topics: `jobs`, `job:<id>`, `cell`, `position`.
    pub topics: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ClientMessage {
    #[serde(default)]
    subscribe: Vec<String>,
    #[serde(default)]
    unsubscribe: Vec<String>,
}

/// Opens the live event feed (WebSocket upgrade).
#[utoipa::path(get, path = "/api/v1/events", tag = "cell", params(EventsQuery),
    responses((status = 101, description = "WebSocket: typed JSON events (CellEvent)"),
        (status = 400, description = "not a WebSocket upgrade", body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 403, description = "a session cookie from a page of another site (Origin)", body = ErrorBody),
        (status = 422, description = "unknown topic, or more than http.max_topics_per_socket", body = ErrorBody)))]
pub async fn events(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<EventsQuery>, QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    caller.require(Role::Viewer)?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    let max_topics = state.settings.http.max_topics_per_socket;
    let raw = q.topics.unwrap_or_default();
    let topics = parse_topics(raw.split(',').filter(|t| !t.is_empty()), max_topics)
        .map_err(ApiError::invalid)?;
    let max_message = state.settings.http.max_ws_message_bytes;
    let ws = ws.map_err(|e| {
        ApiError::bad_request(format!(
            "{}; connect with a WebSocket client",
            e.body_text()
        ))
    })?;
    // Subscribe before the upgrade so nothing after the acknowledgement is missed.
    let rx = state.events.subscribe();
    let stopping = state.stopping.clone();
    let counted = state.plant.metrics.ws_client();
    Ok(ws
        .max_message_size(max_message)
        .max_frame_size(max_message)
        // tungstenite's defaults (128 KiB each way per socket) make a few
        // hundred idle sockets tens of MB that the allocator keeps after
        // they close; events are small, so small buffers cost nothing.
        .read_buffer_size(8 * 1024)
        .write_buffer_size(0)
        .on_upgrade(move |socket| async move {
            let _counted = counted;
            feed(socket, topics, rx, stopping, max_topics).await
        }))
}

fn parse_topics<'a>(
    topics: impl Iterator<Item = &'a str>,
    max: usize,
) -> Result<BTreeSet<String>, String> {
    let too_many = || format!("at most {max} topics per socket (http.max_topics_per_socket)");
    let mut topics = topics.peekable();
    let parsed = topics
        .by_ref()
        .take(max)
        .map(|t| {
            if valid_topic(t) {
                Ok(t.to_owned())
            } else {
                Err(format!(
                    "unknown topic `{}`; use jobs, job:<id>, cell or position",
                    t.chars().take(40).collect::<String>()
                ))
            }
        })
        .collect::<Result<BTreeSet<String>, String>>()?;
    if topics.peek().is_some() {
        return Err(too_many());
    }
    Ok(parsed)
}

async fn send_json(socket: &mut WebSocket, value: &impl serde::Serialize) -> bool {
    match serde_json::to_string(value) {
        Ok(text) => socket.send(Message::Text(text.into())).await.is_ok(),
        Err(_) => false,
    }
}

async fn feed(
    mut socket: WebSocket,
    mut topics: BTreeSet<String>,
    mut rx: tokio::sync::broadcast::Receiver<crate::events::CellEvent>,
    mut stopping: tokio::sync::watch::Receiver<bool>,
    max_topics: usize,
) {
    let ack =
        |topics: &BTreeSet<String>| serde_json::json!({"type": "subscribed", "topics": topics});
    if !send_json(&mut socket, &ack(&topics)).await {
        return;
    }
    loop {
        tokio::select! {
            msg = socket.recv() => match msg {
                Some(Ok(Message::Text(text))) => {
                    let reply = match serde_json::from_str::<ClientMessage>(&text) {
                        Ok(m) => match (parse_topics(m.subscribe.iter().map(String::as_str), max_topics),
                                        parse_topics(m.unsubscribe.iter().map(String::as_str), max_topics)) {
                            (Ok(add), Ok(remove)) => {
                                let mut next = topics.clone();
                                next.extend(add);
                                next.retain(|t| !remove.contains(t));
                                if next.len() > max_topics {
                                    error_json(&format!(
                                        "at most {max_topics} topics per socket (http.max_topics_per_socket); unsubscribe some first"
                                    ))
                                } else {
                                    topics = next;
                                    ack(&topics)
                                }
                            }
                            (Err(e), _) | (_, Err(e)) => error_json(&e),
                        },
                        Err(e) => error_json(&format!(
                            "expected {{\"subscribe\": [...]}} or {{\"unsubscribe\": [...]}}: {e}"
                        )),
                    };
                    if !send_json(&mut socket, &reply).await {
                        return;
                    }
                }
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
            event = rx.recv() => match event {
                Ok(event) => {
                    if topics.iter().any(|t| event.matches(t)) && !send_json(&mut socket, &event).await {
                        return;
                    }
                }
                Err(RecvError::Lagged(missed)) => {
                    let _ = socket.send(Message::Close(Some(CloseFrame {
                        code: 4000,
                        reason: format!("lagged: {missed} events missed; reconnect and reload").into(),
                    }))).await;
                    return;
                }
                Err(RecvError::Closed) => return,
            },
            _ = stopping.changed() => {
                let _ = socket.send(Message::Close(Some(CloseFrame {
                    code: 1001,
                    reason: "the daemon is stopping".into(),
                }))).await;
                return;
            }
        }
    }
}

fn error_json(message: &str) -> serde_json::Value {
    serde_json::json!({"type": "error", "error": {"code": "invalid_input", "message": message}})
}
