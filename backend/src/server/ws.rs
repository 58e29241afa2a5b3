//! One websocket connection: a send task forwards messages (hello, queue positions,
//! frames, summaries, errors) to the socket; the receive loop parses requests and
//! queues rollouts. Each connection runs at most one rollout; a new request replaces
//! it, and closing the socket cancels it.

use super::generator::CancelToken;
use super::jobs::{Job, Outgoing};
use super::protocol::{parse_client_message, validate_rollout, ClientMessage, ErrorCode, ProtocolError, ServerMessage, PROTOCOL_VERSION};
use super::AppState;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// Decrements the connection count when the connection (or a failed upgrade) ends.
struct ConnectionSlot(Arc<AppState>);

impl Drop for ConnectionSlot {
    fn drop(&mut self) {
        self.0.connections.fetch_sub(1, Ordering::Relaxed);
    }
}

/// `GET /ws`
pub async fn upgrade(ws: WebSocketUpgrade, State(state): State<Arc<AppState>>) -> Response {
    if state.connections.fetch_add(1, Ordering::Relaxed) >= state.limits.max_connections {
        state.connections.fetch_sub(1, Ordering::Relaxed);
        return (StatusCode::SERVICE_UNAVAILABLE, "too many open connections; try again later").into_response();
    }
    let slot = ConnectionSlot(state.clone());
    let hard = state.limits.hard_message_bytes;
    ws.max_message_size(hard).max_frame_size(hard).on_upgrade(move |socket| connection(socket, state, slot))
}

/// The rollout this connection is running.
struct Current {
    id: String,
    key: String,
    cancel: CancelToken,
}

async fn connection(socket: WebSocket, state: Arc<AppState>, _slot: ConnectionSlot) {
    let (mut sink, mut stream) = socket.split();
    let (tx, mut rx) = mpsc::channel::<Outgoing>(16);
    let hello = ServerMessage::Hello {
        protocol: PROTOCOL_VERSION,
        server: format!("drivingworld {}", env!("CARGO_PKG_VERSION")),
        generators: state.engine().infos.clone(),
        limits: state.limits.clone(),
    };
    let _ = tx.send(Outgoing::Text(hello)).await;

    let mut send_task = tokio::spawn(async move {
        while let Some(m) = rx.recv().await {
            let msg = match m {
                Outgoing::Text(m) => Message::Text(serde_json::to_string(&m).expect("server messages serialise").into()),
                Outgoing::Frame { cancel, bytes } => {
                    if cancel.is_cancelled() {
                        continue; // stop within one frame, even if the client reads slowly
                    }
                    Message::Binary(bytes)
                }
                Outgoing::Close(code, reason) => {
                    let _ = sink.send(Message::Close(Some(CloseFrame { code, reason: reason.into() }))).await;
                    break;
                }
            };
            if sink.send(msg).await.is_err() {
                break;
            }
        }
    });

    let mut current: Option<Current> = None;
    let mut shutdown = state.shutdown.clone();
    let receive = async {
        loop {
            tokio::select! {
                m = stream.next() => match m {
                    None | Some(Ok(Message::Close(_))) => break,
                    Some(Ok(Message::Text(t))) => handle_text(&state, &tx, &mut current, t.as_str()).await,
                    Some(Ok(Message::Binary(_))) => {
                        let e = ProtocolError::new(ErrorCode::BadRequest, "binary messages are not part of the protocol: send JSON text");
                        let _ = tx.send(Outgoing::Text(ServerMessage::Error { id: None, error: e })).await;
                    }
                    Some(Ok(_)) => {} // ping/pong: answered by the websocket layer
                    Some(Err(e)) => {
                        let (code, reason) = close_reason(&e, state.limits.hard_message_bytes);
                        tracing::debug!(error = %e, "websocket read failed");
                        let _ = tx.send(Outgoing::Close(code, reason)).await;
                        break;
                    }
                },
                _ = shutdown.changed() => {
                    let _ = tx.send(Outgoing::Close(1001, "the server is shutting down".into())).await;
                    break;
                }
            }
        }
    };
    tokio::select! {
        _ = receive => {}
        _ = &mut send_task => {} // the client stopped reading: nothing more to do
    }
    if let Some(c) = current.take() {
        c.cancel.cancel();
        state.pool.cancel(&c.key);
    }
    drop(tx);
    // Let a close frame go out; a running job lets go of its sender within one frame.
    if tokio::time::timeout(Duration::from_secs(2), &mut send_task).await.is_err() {
        send_task.abort();
    }
}

/// The close code and reason for a failed read (1009 for an oversize message).
fn close_reason(e: &axum::Error, hard: usize) -> (u16, String) {
    use tokio_tungstenite::tungstenite::Error as WsError;
    let inner = std::error::Error::source(e).and_then(|s| s.downcast_ref::<WsError>());
    match inner {
        Some(WsError::Capacity(c)) => (1009, format!("message too big ({c}); the limit is {hard} bytes")),
        _ if e.to_string().contains("too long") || e.to_string().contains("Space limit") => (1009, format!("message too big; the limit is {hard} bytes")),
        _ => (1002, "websocket protocol error".into()),
    }
}

async fn send_error(tx: &mpsc::Sender<Outgoing>, id: Option<String>, error: ProtocolError) {
    let _ = tx.send(Outgoing::Text(ServerMessage::Error { id, error })).await;
}

async fn handle_text(state: &Arc<AppState>, tx: &mpsc::Sender<Outgoing>, current: &mut Option<Current>, text: &str) {
    let msg = match parse_client_message(text, &state.limits) {
        Ok(m) => m,
        Err(e) => return send_error(tx, None, e).await,
    };
    match msg {
        ClientMessage::Ping => {
            let _ = tx.send(Outgoing::Text(ServerMessage::Pong)).await;
        }
        ClientMessage::Cancel(c) => match (current.as_ref(), c.id) {
            (Some(cur), id) if id.as_deref().is_none_or(|i| i == cur.id) => {
                cur.cancel.cancel();
                state.pool.cancel(&cur.key);
                *current = None;
            }
            (_, id) => {
                let e = ProtocolError::at(ErrorCode::NotFound, "id", "no such rollout is running on this connection");
                send_error(tx, id, e).await;
            }
        },
        ClientMessage::Rollout(p) => {
            let id = p.id.clone();
            let v = match validate_rollout(*p, &state.limits, &state.engine().infos) {
                Ok(v) => v,
                Err(e) => return send_error(tx, Some(id), e).await,
            };
            if let Some(c) = current.take() {
                c.cancel.cancel();
                state.pool.cancel(&c.key);
            }
            let key = state.new_key();
            let cancel = CancelToken::new();
            match state.pool.submit(Job::new(key.clone(), v, cancel.clone(), tx.clone())) {
                Ok(_) => *current = Some(Current { id, key, cancel }),
                Err(e) => send_error(tx, Some(id), e).await,
            }
        }
    }
}
