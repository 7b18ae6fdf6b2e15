//! `GET /api/v1/events`: the live feed over WebSocket.
//!
//! Subscribe with `?topics=jobs,cell` and/or by sending
//! `{"subscribe": ["job:3"]}` / `{"unsubscribe": [...]}`. Every change of the
//! subscription is acknowledged with `{"type": "subscribed", "topics": [...]}`;
//! events published after the acknowledgement are delivered. A client that
//! falls more than the channel's capacity behind is closed (code 4000,
//! "lagged"), so it can never hold back the cell or other clients.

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
        (status = 401, body = ErrorBody), (status = 422, description = "unknown topic", body = ErrorBody)))]
pub async fn events(
    State(state): State<AppState>,
    caller: Caller,
    query: Result<Query<EventsQuery>, QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    caller.require(Role::Viewer)?;
    let Query(q) = query.map_err(|e| ApiError::invalid(e.body_text()))?;
    let topics = parse_topics(
        q.topics
            .unwrap_or_default()
            .split(',')
            .filter(|t| !t.is_empty()),
    )
    .map_err(ApiError::invalid)?;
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
    Ok(ws.on_upgrade(move |socket| async move {
        let _counted = counted;
        feed(socket, topics, rx, stopping).await
    }))
}

fn parse_topics<'a>(topics: impl Iterator<Item = &'a str>) -> Result<BTreeSet<String>, String> {
    topics
        .map(|t| {
            if valid_topic(t) {
                Ok(t.to_owned())
            } else {
                Err(format!(
                    "unknown topic `{t}`; use jobs, job:<id>, cell or position"
                ))
            }
        })
        .collect()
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
                        Ok(m) => match (parse_topics(m.subscribe.iter().map(String::as_str)),
                                        parse_topics(m.unsubscribe.iter().map(String::as_str))) {
                            (Ok(add), Ok(remove)) => {
                                topics.extend(add);
                                topics.retain(|t| !remove.contains(t));
                                ack(&topics)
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
