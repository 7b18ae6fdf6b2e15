//! The PTA torch: the Arduino bridge in front of the Eutronic GAP 3000's X14
//! connector (PROTOCOLS.md "PTA bridge"), its driver ([`bridge`]), a
//! simulator speaking the same protocol ([`sim`]) and the `[torch]`
//! settings.

pub mod bridge;
pub mod protocol;
#[cfg(feature = "sim")]
pub mod sim;

use serde::{Deserialize, Serialize};

use crate::HardwareError;

/// `[torch]` in config.toml.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TorchSettings {
    /// `sim` (the Rust bridge simulator) or `bridge` (the Arduino on `device`;
    /// `serial` is accepted as another name for it).
    pub kind: TorchKind,
    /// Serial device of the bridge (a udev rule gives it a stable name, or
    /// the pty `mendcell sim` prints), or `tcp:HOST:PORT` for a serial
    /// server on the cell LAN.
    pub device: String,
    /// Serial speed; the firmware runs 115200 8N1.
    pub baud: u32,
    /// What a set-point code means at the supply: `[code, amperes]` points,
    /// interpolated linearly; codes strictly increasing from 0 to 63.
    pub current_a: Vec<[f64; 2]>,
    /// The same for the powder-gas flow: `[code, l/min]`.
    pub gas_l_per_min: Vec<[f64; 2]>,
    /// Gas on for at least this long before the arc strikes, s.
    pub pre_flow_s: f64,
    /// Gas kept on for at least this long after the arc goes off, s.
    pub post_flow_s: f64,
    /// Every command must be acknowledged within this, ms.
    pub ack_timeout_ms: u64,
    /// Watchdog of the simulated bridge (`kind = "sim"` only), ms. The
    /// firmware's is 300 ms on its own clock; a simulator that shares a
    /// loaded host's CPU with the daemon can be given slack here.
    pub sim_watchdog_ms: u64,
}

/// Which bridge the daemon talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TorchKind {
    #[default]
    Sim,
    /// The bridge on a serial port (the Arduino, or `mendcell sim`'s pty).
    #[serde(alias = "serial")]
    Bridge,
}

impl Default for TorchSettings {
    fn default() -> Self {
        TorchSettings {
            kind: TorchKind::Sim,
            device: "/dev/pta_bridge".to_owned(),
            baud: 115_200,
            // Thesis §4.4 example: P10 = 10 A, i.e. one ampere per code.
            current_a: vec![[0.0, 0.0], [63.0, 63.0]],
            gas_l_per_min: vec![[0.0, 0.0], [63.0, 6.3]],
            pre_flow_s: 2.0,
            post_flow_s: 3.0,
            ack_timeout_ms: 150,
            sim_watchdog_ms: 300,
        }
    }
}

impl TorchSettings {
    /// The code tables and timing the driver and the cell use, or what is
    /// wrong with them (`key`, the value, what is expected).
    pub fn tables(&self) -> Result<TorchTables, (&'static str, String, &'static str)> {
        let current = CodeTable::new(&self.current_a)
            .map_err(|e| ("torch.current_a", format!("{:?}", self.current_a), e))?;
        let gas = CodeTable::new(&self.gas_l_per_min).map_err(|e| {
            (
                "torch.gas_l_per_min",
                format!("{:?}", self.gas_l_per_min),
                e,
            )
        })?;
        for (key, v) in [
            ("torch.pre_flow_s", self.pre_flow_s),
            ("torch.post_flow_s", self.post_flow_s),
        ] {
            if !(v.is_finite() && (0.0..=60.0).contains(&v)) {
                return Err((key, v.to_string(), "0 to 60 s"));
            }
        }
        if !(300..=10_000).contains(&self.sim_watchdog_ms) {
            return Err((
                "torch.sim_watchdog_ms",
                self.sim_watchdog_ms.to_string(),
                "300 (the firmware's) to 10000 ms",
            ));
        }
        if !(10..=5000).contains(&self.ack_timeout_ms) {
            return Err((
                "torch.ack_timeout_ms",
                self.ack_timeout_ms.to_string(),
                "10 to 5000 ms (the bridge's watchdog is 300 ms)",
            ));
        }
        Ok(TorchTables { current, gas })
    }
}

fn config_error((key, value, expected): (&'static str, String, &'static str)) -> HardwareError {
    HardwareError::Device {
        device: "torch",
        detail: format!("config {key} = {value}: expected {expected}"),
    }
}

/// A link that failed to open: reads and writes fail with why, so the
/// driver records the reason and starts reopening (a cable plugged in later
/// is picked up, as the motion drivers do).
struct UnopenedLink(String);

impl tokio::io::AsyncRead for UnopenedLink {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
        _: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Err(std::io::Error::other(self.0.clone())))
    }
}

impl tokio::io::AsyncWrite for UnopenedLink {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
        _: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::task::Poll::Ready(Err(std::io::Error::other(self.0.clone())))
    }
    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Ok(()))
    }
    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Ok(()))
    }
}

/// The bridge driver on the serial port of `[torch]` (`kind = "bridge"`).
///
/// Like the motion drivers, the daemon starts whether or not the bridge is
/// there: the link is reopened every [`bridge::REOPEN_INTERVAL`] after it
/// fails or is lost, and [`crate::TorchStatus::fault`] says why it
/// is down (which device, which path, what to check). A reopened bridge has
/// rebooted, so the cell stays latched until an operator resets it (`HELLO`).
///
/// Returns the driver and, when the first open or the greeting failed, that
/// error for the log. `Err` only for settings no bridge can run with.
pub async fn open_bridge(
    settings: &TorchSettings,
) -> Result<(bridge::PtaBridge, Option<HardwareError>), HardwareError> {
    use crate::transport::{BoxTransport, Endpoint};
    use crate::Torch;
    let tables = settings.tables().map_err(config_error)?;
    let endpoint =
        Endpoint::parse(&settings.device, settings.baud).map_err(|e| HardwareError::Device {
            device: "torch",
            detail: format!("torch.{e}"),
        })?;
    let device = settings.device.clone();
    let endpoint = std::sync::Arc::new(endpoint);
    let reopen: bridge::Reopen<BoxTransport> = Box::new(move || {
        let endpoint = endpoint.clone();
        let device = device.clone();
        Box::pin(async move {
            endpoint.open().await.map_err(|e| {
                std::io::Error::new(
                    e.kind(),
                    format!(
                        "cannot open the PTA bridge at torch.device = {device:?} ({e}); check that \
                         the Arduino is plugged in and powered, that the path (udev rule \
                         /dev/pta_bridge, or the pty `mendcell sim` printed) is right, and that \
                         the daemon's user may open it"
                    ),
                )
            })
        })
    });
    let ack = std::time::Duration::from_millis(settings.ack_timeout_ms);
    let (first, mut problem) = match reopen().await {
        Ok(link) => (link, None),
        Err(e) => {
            let why = e.to_string();
            let link: BoxTransport = Box::new(UnopenedLink(why.clone()));
            (
                link,
                Some(HardwareError::NotConnected {
                    device: "torch",
                    detail: why,
                }),
            )
        }
    };
    let opened = problem.is_none();
    let bridge = bridge::PtaBridge::with_reopen(first, reopen, tables, ack);
    if opened {
        if let Err(e) = bridge.hello().await {
            problem = Some(match e {
                HardwareError::Timeout { timeout_ms, .. } => HardwareError::NotConnected {
                    device: "torch",
                    detail: format!(
                        "{} opened, but the bridge did not answer HELLO within {timeout_ms} ms; \
                         check that the PTA bridge firmware runs on it at torch.baud = {}",
                        settings.device, settings.baud
                    ),
                },
                other => other,
            });
        }
    }
    Ok((bridge, problem))
}

/// The simulated bridge (`kind = "sim"`) on an in-memory link and the driver
/// greeting it: what the daemon and `mendcell demo` start.
#[cfg(feature = "sim")]
pub async fn start_sim(
    settings: &TorchSettings,
) -> Result<(bridge::PtaBridge, sim::BridgeSim), HardwareError> {
    let tables = settings.tables().map_err(config_error)?;
    let (host, sim) = sim::BridgeSim::duplex_with_watchdog(std::time::Duration::from_millis(
        settings.sim_watchdog_ms,
    ));
    let ack = std::time::Duration::from_millis(settings.ack_timeout_ms);
    let bridge = bridge::PtaBridge::connect(host, tables, ack).await?;
    Ok((bridge, sim))
}

/// What the two 6-bit set-points mean in physical units.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchTables {
    pub current: CodeTable,
    pub gas: CodeTable,
}

impl Default for TorchTables {
    fn default() -> Self {
        TorchSettings::default()
            .tables()
            .expect("the default torch tables are valid")
    }
}

/// Largest set-point code (six bits, thesis §4.4).
pub const MAX_CODE: u8 = 63;

/// A piecewise-linear map from set-point code (0–63) to a physical value.
#[derive(Debug, Clone, PartialEq)]
pub struct CodeTable {
    points: Vec<(f64, f64)>,
}

impl CodeTable {
    /// `points` are `[code, value]`, codes strictly increasing, the first 0,
    /// the last 63, values finite and not decreasing (more code, more output).
    pub fn new(points: &[[f64; 2]]) -> Result<CodeTable, &'static str> {
        const EXPECTED: &str = "[code, value] points with codes strictly increasing from 0 to 63 and finite, non-decreasing values";
        if points.len() < 2 {
            return Err(EXPECTED);
        }
        let ok_pairs = points
            .windows(2)
            .all(|w| w[0][0] < w[1][0] && w[0][1] <= w[1][1]);
        let finite = points.iter().all(|p| p[0].is_finite() && p[1].is_finite());
        if !ok_pairs || !finite || points[0][0] != 0.0 || points[points.len() - 1][0] != 63.0 {
            return Err(EXPECTED);
        }
        Ok(CodeTable {
            points: points.iter().map(|p| (p[0], p[1])).collect(),
        })
    }

    /// The physical value of `code` (codes above 63 read as 63).
    pub fn value(&self, code: u8) -> f64 {
        let c = f64::from(code.min(MAX_CODE));
        for w in self.points.windows(2) {
            let ((c0, v0), (c1, v1)) = (w[0], w[1]);
            if c <= c1 {
                return v0 + (v1 - v0) * (c - c0) / (c1 - c0);
            }
        }
        self.points[self.points.len() - 1].1
    }

    /// The code whose value is closest to `value` (what a post-processor emits).
    pub fn code_for(&self, value: f64) -> u8 {
        (0..=MAX_CODE)
            .min_by(|&a, &b| {
                (self.value(a) - value)
                    .abs()
                    .total_cmp(&(self.value(b) - value).abs())
            })
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_current_table_matches_thesis_example() {
        let t = TorchTables::default();
        assert_eq!(t.current.value(10), 10.0);
        assert_eq!(t.current.code_for(10.2), 10);
        assert!((t.gas.value(63) - 6.3).abs() < 1e-12);
    }

    #[test]
    fn calibration_curve_interpolates_between_points() {
        let t = CodeTable::new(&[[0.0, 0.0], [32.0, 100.0], [63.0, 300.0]]).unwrap();
        assert_eq!(t.value(16), 50.0);
        assert!((t.value(40) - (100.0 + 200.0 * 8.0 / 31.0)).abs() < 1e-9);
        assert_eq!(t.value(200), 300.0);
    }

    #[test]
    fn bad_tables_are_refused() {
        assert!(CodeTable::new(&[[0.0, 0.0]]).is_err());
        assert!(CodeTable::new(&[[0.0, 0.0], [40.0, 1.0]]).is_err());
        assert!(CodeTable::new(&[[0.0, 5.0], [63.0, 1.0]]).is_err());
        assert!(CodeTable::new(&[[0.0, 0.0], [63.0, f64::NAN]]).is_err());
        let s = TorchSettings {
            pre_flow_s: -1.0,
            ..TorchSettings::default()
        };
        assert_eq!(s.tables().unwrap_err().0, "torch.pre_flow_s");
    }
}
