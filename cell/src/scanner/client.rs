//! Client of the scanner shim (PROTOCOLS.md "Scanner shim"): `GET /health`
//! polled in the background for the status, `POST /scan` for a frame. Every
//! answer the shim can give maps to one [`HardwareError`] that says what to
//! check; a frame is only returned when its PLY parses.

use std::sync::Arc;
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::FutureExt;
use serde::Deserialize;
use tokio::sync::watch;
use tokio::task::AbortHandle;

use crate::{HardwareError, RawView, ScanRequest, Scanner, ScannerStatus};

const DEVICE: &str = "scanner";

/// Extra time over the shim's own frame timeout for the HTTP exchange and
/// the transfer of a frame (a full PhoXi M frame is ~100 MB).
pub const TRANSFER_MARGIN: Duration = Duration::from_secs(2);

/// The `GET /health` body.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Health {
    pub phoxi_control: bool,
    pub device: String,
    pub connected: bool,
}

/// An error body of the shim: `{"error": "...", "phoxi_code": -3}`.
#[derive(Debug, Deserialize)]
struct ErrorBody {
    error: String,
    #[serde(default)]
    phoxi_code: Option<i64>,
}

struct Inner {
    http: reqwest::Client,
    base: String,
    status: watch::Sender<ScannerStatus>,
}

/// The shim client. Dropping it stops the health poll.
pub struct ShimClient {
    inner: Arc<Inner>,
    poll: AbortHandle,
}

impl Drop for ShimClient {
    fn drop(&mut self) {
        self.poll.abort();
    }
}

impl ShimClient {
    /// A client of the shim at `url` (e.g. `http://10.0.0.7:8650`), polling
    /// its health every `health_interval`. Needs a Tokio runtime.
    pub fn new(url: &str, health_interval: Duration) -> Result<ShimClient, HardwareError> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(2))
            .build()
            .map_err(|e| HardwareError::NotConnected {
                device: DEVICE,
                detail: format!("cannot build an HTTP client ({e})"),
            })?;
        let (status, _) = watch::channel(ScannerStatus::default());
        let inner = Arc::new(Inner {
            http,
            base: url.trim_end_matches('/').to_owned(),
            status,
        });
        let polled = inner.clone();
        let poll = tokio::spawn(async move {
            let mut tick = tokio::time::interval(health_interval);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let timeout = health_interval.max(Duration::from_millis(500));
                let _ = polled.health(timeout).await;
            }
        });
        Ok(ShimClient {
            inner,
            poll: poll.abort_handle(),
        })
    }

    /// `GET /health` now (the status is updated too).
    pub async fn health(&self) -> Result<Health, HardwareError> {
        self.inner.health(Duration::from_secs(2)).await
    }
}

impl Inner {
    fn set_connected(&self, connected: bool, device: Option<String>) {
        self.status.send_if_modified(|s| {
            let before = s.clone();
            s.connected = connected;
            if let Some(d) = device {
                s.device = d;
            }
            *s != before
        });
    }

    fn request_error(&self, e: reqwest::Error, timeout_ms: u64) -> HardwareError {
        self.set_connected(false, None);
        if e.is_timeout() {
            HardwareError::Timeout {
                device: DEVICE,
                timeout_ms,
            }
        } else {
            HardwareError::NotConnected {
                device: DEVICE,
                detail: format!(
                    "cannot reach the scanner shim at {} ({e}); is it running and is scanner.url right?",
                    self.base
                ),
            }
        }
    }

    async fn health(&self, timeout: Duration) -> Result<Health, HardwareError> {
        let timeout_ms = timeout.as_millis() as u64;
        let response = self
            .http
            .get(format!("{}/health", self.base))
            .timeout(timeout)
            .send()
            .await
            .map_err(|e| self.request_error(e, timeout_ms))?;
        let status = response.status();
        let body = response
            .bytes()
            .await
            .map_err(|e| self.request_error(e, timeout_ms))?;
        if !status.is_success() {
            self.set_connected(false, None);
            return Err(HardwareError::Protocol {
                device: DEVICE,
                detail: format!("GET /health answered {status}"),
            });
        }
        let health: Health = serde_json::from_slice(&body).map_err(|e| {
            self.set_connected(false, None);
            HardwareError::Protocol {
                device: DEVICE,
                detail: format!("GET /health body is not the shim's JSON ({e})"),
            }
        })?;
        self.set_connected(
            health.phoxi_control && health.connected,
            Some(health.device.clone()),
        );
        Ok(health)
    }

    async fn scan(&self, request: ScanRequest) -> Result<RawView, HardwareError> {
        let timeout = Duration::from_millis(request.timeout_ms) + TRANSFER_MARGIN;
        let timeout_ms = timeout.as_millis() as u64;
        let body = serde_json::to_vec(&request).map_err(|e| HardwareError::Protocol {
            device: DEVICE,
            detail: format!("cannot encode the scan request ({e})"),
        })?;
        let response = self
            .http
            .post(format!("{}/scan", self.base))
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .body(body)
            .timeout(timeout)
            .send()
            .await
            .map_err(|e| self.request_error(e, timeout_ms))?;
        let status = response.status().as_u16();
        let frame_info = response
            .headers()
            .get("x-frame-info")
            .map(|v| v.as_bytes().to_vec());
        let bytes = response
            .bytes()
            .await
            .map_err(|e| self.request_error(e, timeout_ms))?;
        let reason = || match serde_json::from_slice::<ErrorBody>(&bytes) {
            Ok(b) => match b.phoxi_code {
                Some(code) => format!("{} (PhoXi code {code})", b.error),
                None => b.error,
            },
            Err(_) => String::from_utf8_lossy(&bytes[..bytes.len().min(200)]).into_owned(),
        };
        match status {
            200 => {}
            503 => {
                self.set_connected(false, None);
                return Err(HardwareError::NotConnected {
                    device: DEVICE,
                    detail: format!(
                        "the shim has no PhoXi ({}); check PhoXi Control and the scanner's power and network",
                        reason()
                    ),
                });
            }
            504 => {
                return Err(HardwareError::Timeout {
                    device: DEVICE,
                    timeout_ms: request.timeout_ms,
                })
            }
            500 => {
                return Err(HardwareError::Device {
                    device: DEVICE,
                    detail: format!("the PhoXi failed to take a frame: {}", reason()),
                })
            }
            other => {
                return Err(HardwareError::Protocol {
                    device: DEVICE,
                    detail: format!("POST /scan answered {other}: {}", reason()),
                })
            }
        }
        let frame_info = frame_info
            .and_then(|raw| serde_json::from_slice::<serde_json::Value>(&raw).ok())
            .filter(serde_json::Value::is_object)
            .ok_or_else(|| HardwareError::Protocol {
                device: DEVICE,
                detail: "the frame has no X-Frame-Info JSON header; is the shim up to date?".into(),
            })?;
        // Only a frame our reader accepts goes on: a truncated transfer or a
        // shim bug is caught here, not in the merge step.
        mend_geometry::io::read_ply(&bytes[..], Some(bytes.len() as u64), "scanner frame")
            .map_err(|e| HardwareError::Protocol {
                device: DEVICE,
                detail: format!("the frame is not a valid PLY: {e}"),
            })?;
        Ok(RawView {
            ply: bytes.to_vec(),
            frame_info,
        })
    }
}

impl Scanner for ShimClient {
    fn status(&self) -> watch::Receiver<ScannerStatus> {
        self.inner.status.subscribe()
    }

    fn scan(&self, request: ScanRequest) -> BoxFuture<'_, Result<RawView, HardwareError>> {
        self.inner.scan(request).boxed()
    }
}
