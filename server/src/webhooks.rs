//! Webhook deliveries for an MES (issue #9): every job event (and e-stops
//! and faults, when a hook asks) is POSTed as JSON to each registered URL.
//!
//! - Signed: header `X-Mendcell-Signature-256: sha256=<hex>` is
//!   HMAC-SHA256 (RFC 2104) of the exact body bytes under the hook's secret,
//!   the scheme GitHub webhooks use; receivers recompute and compare in
//!   constant time.
//! - Retried: a delivery that gets no 2xx answer is tried again after
//!   `webhooks.initial_backoff_ms`, doubling up to `max_backoff_ms`, at most
//!   `max_attempts` times in all. Retries re-send the same body and
//!   `X-Mendcell-Delivery` id, so receivers can drop duplicates.
//! - Recorded: each delivery (with its body) and each attempt (status,
//!   error) is a row in the store; `GET /api/v1/webhooks/{id}/deliveries`.
//!
//! Deliveries are at least once and, after a retry, may arrive out of
//! order: order by `event.transition.id`. Deliveries stop when the daemon
//! stops; at the next start every undelivered one with attempts left is
//! resumed, its attempts numbered on from the record.

use std::sync::Arc;
use std::time::Duration;

use hmac::{Hmac, Mac};
use sha2::Sha256;

use crate::events::CellEvent;
use crate::http::metrics::Metrics;
use crate::plant_settings::WebhookSettings;
use crate::store::plant::WebhookRecord;
use crate::store::Store;

/// The event types a hook may ask for.
pub const EVENT_TYPES: [&str; 4] = ["job_created", "job_transition", "e_stop", "fault"];

/// Header carrying the signature.
pub const SIGNATURE_HEADER: &str = "x-mendcell-signature-256";

/// `sha256=<hex>`: HMAC-SHA256 of `body` under `secret`.
pub fn sign(secret: &str, body: &[u8]) -> String {
    // HMAC accepts keys of any length (RFC 2104 §2); this cannot fail.
    let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(secret.as_bytes())
        .unwrap_or_else(|_| unreachable!("HMAC takes keys of any length"));
    mac.update(body);
    format!(
        "sha256={}",
        crate::artifacts::hex(&mac.finalize().into_bytes())
    )
}

/// Whether `signature` (`sha256=<hex>`) is right for `body`, compared in
/// constant time. For receivers and tests.
pub fn verify(secret: &str, body: &[u8], signature: &str) -> bool {
    let Some(hex) = signature.strip_prefix("sha256=") else {
        return false;
    };
    let Some(expected) = decode_hex(hex) else {
        return false;
    };
    let Ok(mut mac) = <Hmac<Sha256> as Mac>::new_from_slice(secret.as_bytes()) else {
        return false;
    };
    mac.update(body);
    mac.verify_slice(&expected).is_ok()
}

fn decode_hex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

/// The type name of an event and the job it concerns, if it is deliverable.
fn deliverable(event: &CellEvent) -> Option<(&'static str, Option<i64>)> {
    match event {
        CellEvent::JobCreated { job } => Some(("job_created", Some(job.id))),
        CellEvent::JobTransition { job_id, .. } => Some(("job_transition", Some(*job_id))),
        CellEvent::EStop { .. } => Some(("e_stop", None)),
        CellEvent::Fault { .. } => Some(("fault", None)),
        CellEvent::StepProgress { .. }
        | CellEvent::CellStatus { .. }
        | CellEvent::Position { .. } => None,
    }
}

/// The delivery engine. Cheap to clone.
#[derive(Clone)]
pub struct Webhooks {
    store: Store,
    settings: WebhookSettings,
    client: reqwest::Client,
    metrics: Arc<Metrics>,
    /// The cell's MTConnect uuid, so a plant MES can tell cells apart.
    cell: String,
    /// Flips to `true` when the daemon stops: deliveries stop retrying.
    stopping: tokio::sync::watch::Receiver<bool>,
}

impl Webhooks {
    pub fn new(
        store: Store,
        settings: WebhookSettings,
        metrics: Arc<Metrics>,
        cell: String,
        stopping: tokio::sync::watch::Receiver<bool>,
    ) -> Webhooks {
        Webhooks {
            store,
            settings,
            client: reqwest::Client::new(),
            metrics,
            cell,
            stopping,
        }
    }

    /// Resumes the deliveries an earlier run left undelivered (the daemon
    /// stopped while they were retrying). Returns at once.
    pub fn resume(&self) {
        let this = self.clone();
        tokio::spawn(async move {
            let pending = match this.store.pending_deliveries().await {
                Ok(p) => p,
                Err(e) => {
                    tracing::error!("cannot read undelivered webhook deliveries: {e}");
                    return;
                }
            };
            for (delivery, attempts) in pending {
                let next = u32::try_from(attempts)
                    .unwrap_or(u32::MAX)
                    .saturating_add(1);
                if next > this.settings.max_attempts {
                    continue;
                }
                let hook = match this.store.webhook(delivery.webhook_id).await {
                    Ok(Some(h)) => h,
                    Ok(None) => continue,
                    Err(e) => {
                        tracing::error!(
                            delivery = delivery.id,
                            "cannot resume a webhook delivery: {e}"
                        );
                        continue;
                    }
                };
                tracing::info!(
                    webhook = hook.id,
                    delivery = delivery.id,
                    attempt = next,
                    "resuming a webhook delivery left undelivered when the daemon stopped"
                );
                let kind = EVENT_TYPES
                    .iter()
                    .copied()
                    .find(|k| *k == delivery.event_type)
                    .unwrap_or("job_transition");
                let this = this.clone();
                tokio::spawn(async move {
                    this.deliver(hook, delivery.id, kind, delivery.body, next)
                        .await
                });
            }
        });
    }

    /// Waits `d`; false when the daemon is stopping.
    async fn wait(&mut self, d: Duration) -> bool {
        if *self.stopping.borrow() {
            return false;
        }
        tokio::select! {
            _ = tokio::time::sleep(d) => true,
            _ = self.stopping.changed() => false,
        }
    }

    /// Starts delivering `event` to every hook that asked for its type.
    /// Returns at once; the work runs on its own task.
    pub fn observe(&self, event: &CellEvent) {
        if deliverable(event).is_none() {
            return;
        }
        let this = self.clone();
        let event = event.clone();
        tokio::spawn(async move { this.dispatch(event).await });
    }

    async fn dispatch(self, event: CellEvent) {
        let Some((kind, job_id)) = deliverable(&event) else {
            return;
        };
        let hooks = match self.store.webhooks().await {
            Ok(h) => h,
            Err(e) => {
                tracing::error!(
                    event = kind,
                    "cannot read the webhooks to deliver an event: {e}"
                );
                return;
            }
        };
        for hook in hooks
            .into_iter()
            .filter(|h| h.events.iter().any(|e| e == kind))
        {
            let body = serde_json::json!({
                "type": kind,
                "cell": self.cell,
                "sent_at": crate::store::now(),
                "event": event,
            })
            .to_string();
            match self.store.add_delivery(hook.id, kind, job_id, &body).await {
                Ok(delivery_id) => {
                    let this = self.clone();
                    tokio::spawn(
                        async move { this.deliver(hook, delivery_id, kind, body, 1).await },
                    );
                }
                Err(e) => tracing::error!(
                    webhook = hook.id,
                    "cannot record a webhook delivery, not sent: {e}"
                ),
            }
        }
    }

    async fn deliver(
        mut self,
        hook: WebhookRecord,
        delivery_id: i64,
        kind: &str,
        body: String,
        first_attempt: u32,
    ) {
        let signature = sign(&hook.secret, body.as_bytes());
        let max_backoff = Duration::from_millis(self.settings.max_backoff_ms);
        let mut backoff = Duration::from_millis(self.settings.initial_backoff_ms)
            .saturating_mul(1 << first_attempt.saturating_sub(1).min(20))
            .min(max_backoff);
        let max = self.settings.max_attempts.max(1);
        for attempt in first_attempt.max(1)..=max {
            if *self.stopping.borrow() {
                return;
            }
            let request = self
                .client
                .post(&hook.url)
                .timeout(Duration::from_millis(self.settings.timeout_ms))
                .header(reqwest::header::CONTENT_TYPE, "application/json")
                .header(
                    reqwest::header::USER_AGENT,
                    concat!("mendcell/", env!("CARGO_PKG_VERSION")),
                )
                .header("x-mendcell-event", kind)
                .header("x-mendcell-delivery", delivery_id.to_string())
                .header("x-mendcell-attempt", attempt.to_string())
                .header(SIGNATURE_HEADER, &signature)
                .body(body.clone())
                .send();
            let mut stopping = self.stopping.clone();
            let sent = tokio::select! {
                sent = request => sent,
                // Not recorded: the attempt did not finish; the next start resumes it.
                _ = stopping.changed() => return,
            };
            let (status, error, ok) = match sent {
                Ok(r) if r.status().is_success() => {
                    (Some(i64::from(r.status().as_u16())), String::new(), true)
                }
                Ok(r) => (
                    Some(i64::from(r.status().as_u16())),
                    format!("the receiver answered {}", r.status()),
                    false,
                ),
                Err(e) => (None, format!("no answer: {e}"), false),
            };
            if let Err(e) = self
                .store
                .add_attempt(delivery_id, i64::from(attempt), status, &error, ok)
                .await
            {
                tracing::error!(
                    webhook = hook.id,
                    delivery = delivery_id,
                    "cannot record a webhook attempt: {e}"
                );
            }
            if ok {
                self.metrics
                    .webhook_ok
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                return;
            }
            self.metrics
                .webhook_failed_attempts
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if attempt == max {
                self.metrics
                    .webhook_given_up
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                tracing::warn!(webhook = hook.id, delivery = delivery_id, url = %hook.url,
                    "webhook delivery given up after {max} attempts: {error}");
                return;
            }
            tracing::info!(
                webhook = hook.id,
                delivery = delivery_id,
                attempt,
                "webhook delivery failed, retrying in {} ms: {error}",
                backoff.as_millis()
            );
            if !self.wait(backoff).await {
                return;
            }
            backoff = (backoff * 2).min(max_backoff);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signatures_match_the_rfc_4231_vector_and_verify() {
        // RFC 4231 test case 2: key "Jefe", data "what do ya want for nothing?".
        assert_eq!(
            sign("Jefe", b"what do ya want for nothing?"),
            "sha256=5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
        let s = sign("secret", b"{\"a\":1}");
        assert!(verify("secret", b"{\"a\":1}", &s));
        assert!(!verify("secret", b"{\"a\":2}", &s));
        assert!(!verify("other", b"{\"a\":1}", &s));
        assert!(!verify("secret", b"{\"a\":1}", "sha256=zz"));
    }
}
