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
//! - Confined: a target is registered only when every address its host
//!   resolves to lies in `webhooks.allowed_networks` (empty by default), and
//!   each attempt resolves it again, checks again and connects to that
//!   checked address only (pinned: a DNS answer cannot change between check
//!   and connect); redirects are not followed and no proxy is used. So an
//!   operator token cannot make the daemon reach the cloud metadata service,
//!   loopback services or anything else off the MES network (OWASP SSRF
//!   prevention cheat sheet: allow-list, resolve-and-check, no redirects).
//!   URLs with credentials are refused; the signature authenticates.
//!
//! Deliveries are at least once and, after a retry, may arrive out of
//! order: order by `event.transition.id`. Deliveries stop when the daemon
//! stops; at the next start every undelivered one with attempts left is
//! resumed, its attempts numbered on from the record.

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use hmac::{Hmac, Mac};
use ipnet::IpNet;
use reqwest::Url;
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

/// Longest webhook URL accepted, characters.
pub const MAX_URL_CHARS: usize = 2048;

/// Host names of cloud metadata services: refused whatever they resolve to.
const METADATA_NAMES: [&str; 6] = [
    "metadata",
    "metadata.google.internal",
    "metadata.goog",
    "instance-data",
    "instance-data.ec2.internal",
    "metadata.azure.internal",
];

/// Why a webhook target is refused (nothing is sent to it).
#[derive(Debug, thiserror::Error)]
pub enum TargetError {
    #[error("the webhook URL has {0} characters; at most 2048 are accepted")]
    TooLong(usize),
    #[error("`{url}` is not a URL: {reason}")]
    NotUrl { url: String, reason: String },
    #[error("the webhook URL must be http:// or https:// with a host")]
    Scheme,
    #[error("the webhook URL carries credentials (`user:password@`); they would be stored and logged in clear: drop them and check the X-Mendcell-Signature-256 header in the receiver instead")]
    Credentials,
    #[error("`{0}` is a cloud metadata service name; webhooks are never sent there")]
    MetadataName(String),
    #[error("{host} is {addr}, which is no destination (unspecified, multicast or broadcast)")]
    NotDestination { host: String, addr: IpAddr },
    #[error("{host} is {addr}, outside [webhooks] allowed_networks ({allowed}); an admin adds the MES network there (config.toml) and restarts the daemon")]
    NotAllowed {
        host: String,
        addr: IpAddr,
        allowed: String,
    },
    #[error("no webhook target is allowed, so {host} is refused: [webhooks] allowed_networks is empty; an admin lists the MES network there (config.toml) and restarts the daemon")]
    NothingAllowed { host: String },
    #[error("cannot resolve {host}: {reason}; use the MES host's IP address or fix DNS")]
    Resolve { host: String, reason: String },
}

/// The URL's syntax checked: length, scheme, host, no credentials, no
/// metadata host name. Resolves nothing.
pub fn parse_target(raw: &str) -> Result<Url, TargetError> {
    let raw = raw.trim();
    let chars = raw.chars().count();
    if chars > MAX_URL_CHARS {
        return Err(TargetError::TooLong(chars));
    }
    let url = Url::parse(raw).map_err(|e| TargetError::NotUrl {
        url: raw.to_owned(),
        reason: e.to_string(),
    })?;
    if !matches!(url.scheme(), "http" | "https") || url.host().is_none() {
        return Err(TargetError::Scheme);
    }
    if !url.username().is_empty() || url.password().is_some() {
        return Err(TargetError::Credentials);
    }
    if let Some(url::Host::Domain(name)) = url.host() {
        let name = name.trim_end_matches('.').to_ascii_lowercase();
        if METADATA_NAMES.contains(&name.as_str()) {
            return Err(TargetError::MetadataName(name));
        }
    }
    Ok(url)
}

/// Whether `addr` may be contacted: in `allowed` and a real destination.
/// IPv4-mapped IPv6 addresses are checked as the IPv4 address they are.
pub fn check_addr(host: &str, addr: IpAddr, allowed: &[IpNet]) -> Result<(), TargetError> {
    let addr = addr.to_canonical();
    let no_destination = addr.is_unspecified()
        || addr.is_multicast()
        || matches!(addr, IpAddr::V4(v4) if v4.is_broadcast());
    if no_destination {
        return Err(TargetError::NotDestination {
            host: host.to_owned(),
            addr,
        });
    }
    if allowed.iter().any(|net| net.contains(&addr)) {
        return Ok(());
    }
    let allowed = if allowed.is_empty() {
        "empty".to_owned()
    } else {
        allowed
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    };
    Err(TargetError::NotAllowed {
        host: host.to_owned(),
        addr,
        allowed,
    })
}

/// The addresses the target's host resolves to, each checked against
/// `allowed`; refused when any is outside (a name with one address inside
/// and one outside could be steered to the outside one).
pub async fn resolve_target(url: &Url, allowed: &[IpNet]) -> Result<Vec<SocketAddr>, TargetError> {
    let port = url.port_or_known_default().unwrap_or(80);
    let host = url.host_str().unwrap_or_default().to_owned();
    let addrs: Vec<SocketAddr> = match url.host() {
        Some(url::Host::Ipv4(ip)) => vec![SocketAddr::new(IpAddr::V4(ip), port)],
        Some(url::Host::Ipv6(ip)) => vec![SocketAddr::new(IpAddr::V6(ip), port)],
        // Nothing is allowed: refused without asking DNS about the name.
        Some(url::Host::Domain(_)) if allowed.is_empty() => {
            return Err(TargetError::NothingAllowed { host })
        }
        Some(url::Host::Domain(name)) => tokio::net::lookup_host((name, port))
            .await
            .map_err(|e| TargetError::Resolve {
                host: host.clone(),
                reason: e.to_string(),
            })?
            .collect(),
        None => return Err(TargetError::Scheme),
    };
    if addrs.is_empty() {
        return Err(TargetError::Resolve {
            host,
            reason: "no address".to_owned(),
        });
    }
    for a in &addrs {
        check_addr(&host, a.ip(), allowed)?;
    }
    Ok(addrs)
}

/// Checks a URL for registration: syntax, then every address it resolves to.
pub async fn check_target(raw: &str, allowed: &[IpNet]) -> Result<Url, TargetError> {
    let url = parse_target(raw)?;
    resolve_target(&url, allowed).await?;
    Ok(url)
}

/// `url` with a password (from rows stored before credentials were
/// refused) replaced by `<redacted>`, for lists and logs.
pub fn redact_credentials(url: &str) -> String {
    match Url::parse(url) {
        Ok(mut u) if u.password().is_some() => {
            let _ = u.set_password(Some("redacted"));
            u.to_string()
        }
        _ => url.to_owned(),
    }
}

/// A client for one attempt: no redirects, no proxy, the host pinned to
/// the checked address.
fn pinned_client(
    url: &Url,
    addr: SocketAddr,
    timeout: Duration,
) -> reqwest::Result<reqwest::Client> {
    let mut builder = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .no_proxy()
        .timeout(timeout);
    if let Some(url::Host::Domain(name)) = url.host() {
        builder = builder.resolve(name, addr);
    }
    builder.build()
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
            let target = match parse_target(&hook.url) {
                Ok(url) => resolve_target(&url, &self.settings.allowed_networks)
                    .await
                    .map(|addrs| (url, addrs[0])),
                Err(e) => Err(e),
            };
            let (url, addr) = match target {
                Ok(t) => t,
                Err(e) => {
                    // Refused before anything is sent: no retry, the
                    // configuration has to change first.
                    let error = format!("not sent: {e}");
                    tracing::warn!(
                        webhook = hook.id,
                        delivery = delivery_id,
                        "webhook delivery refused: {e}"
                    );
                    if let Err(e) = self
                        .store
                        .add_attempt(delivery_id, i64::from(attempt), None, &error, false)
                        .await
                    {
                        tracing::error!(
                            webhook = hook.id,
                            delivery = delivery_id,
                            "cannot record a webhook attempt: {e}"
                        );
                    }
                    self.metrics
                        .webhook_given_up
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    return;
                }
            };
            let timeout = Duration::from_millis(self.settings.timeout_ms);
            let client = match pinned_client(&url, addr, timeout) {
                Ok(c) => c,
                Err(e) => {
                    tracing::error!(webhook = hook.id, "cannot build the webhook client: {e}");
                    return;
                }
            };
            let request = client
                .post(url)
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
                Err(e) => (None, format!("no answer: {}", e.without_url()), false),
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
                tracing::warn!(webhook = hook.id, delivery = delivery_id, url = %redact_credentials(&hook.url),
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
    fn targets_are_checked_by_syntax_and_by_address() {
        assert!(matches!(
            parse_target("http://u:p@10.0.0.1/"),
            Err(TargetError::Credentials)
        ));
        assert!(matches!(
            parse_target("http://u@10.0.0.1/"),
            Err(TargetError::Credentials)
        ));
        assert!(matches!(
            parse_target("http://METADATA.google.internal./x"),
            Err(TargetError::MetadataName(_))
        ));
        assert!(matches!(
            parse_target("ftp://10.0.0.1/"),
            Err(TargetError::Scheme)
        ));
        assert!(matches!(
            parse_target(&format!("http://10.0.0.1/{}", "a".repeat(2100))),
            Err(TargetError::TooLong(_))
        ));
        // The URL parser normalises decimal, hex and octal IPv4 forms.
        let url = parse_target("http://2852039166/").unwrap();
        assert_eq!(url.host_str(), Some("169.254.169.254"));
        let lan: Vec<IpNet> = vec!["10.20.0.0/16".parse().unwrap()];
        assert!(check_addr("h", "10.20.1.2".parse().unwrap(), &lan).is_ok());
        for refused in [
            "169.254.169.254",
            "127.0.0.1",
            "10.21.0.1",
            "fe80::1",
            "::ffff:169.254.169.254",
        ] {
            assert!(
                check_addr("h", refused.parse().unwrap(), &lan).is_err(),
                "{refused}"
            );
        }
        assert!(
            check_addr("h", "::ffff:10.20.1.2".parse().unwrap(), &lan).is_ok(),
            "a mapped address is the IPv4 address it maps"
        );
        let all: Vec<IpNet> = vec!["0.0.0.0/0".parse().unwrap(), "::/0".parse().unwrap()];
        for never in ["0.0.0.0", "::", "255.255.255.255", "224.0.0.1"] {
            assert!(
                matches!(
                    check_addr("h", never.parse().unwrap(), &all),
                    Err(TargetError::NotDestination { .. })
                ),
                "{never}"
            );
        }
        assert_eq!(
            redact_credentials("http://mes:hunter2@10.0.0.1/hook"),
            "http://mes:redacted@10.0.0.1/hook"
        );
    }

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
