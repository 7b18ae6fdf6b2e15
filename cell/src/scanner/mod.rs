//! The scanner: a client of the shim next to the PhoXi (PROTOCOLS.md
//! "Scanner shim"), a simulated shim serving the same routes, and the
//! `[scanner]` settings.

pub mod client;
#[cfg(feature = "sim")]
pub mod sim;

use serde::{Deserialize, Serialize};

use crate::ScanRequest;
use mend_geometry::synth::scan::ScannerModel;

/// `[scanner]` in config.toml.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScannerSettings {
    /// `sim` (the daemon serves a simulated shim on a loopback port) or
    /// `http` (the shim at `url`).
    pub kind: ScannerKind,
    /// Base URL of the shim.
    pub url: String,
    /// PhoXi exposure per frame, ms.
    pub exposure_ms: f64,
    /// PhoXi laser power (the API's 0–4095 scale).
    pub laser_power: u32,
    /// How long the shim may take for one frame, ms; the HTTP request gets
    /// 2 s more for transfer.
    pub timeout_ms: u64,
    /// How often the client polls `GET /health`, ms.
    pub health_interval_ms: u64,
    /// Simulated shim: depth noise along each ray, mm (1 σ).
    pub sim_depth_sigma_mm: f64,
    /// Simulated shim: share of points that are reflection outliers.
    pub sim_outlier_fraction: f64,
    /// Simulated shim: frame size (a PhoXi M at half resolution by default).
    pub sim_columns: usize,
    pub sim_rows: usize,
    /// Simulated shim: random seed of the first frame.
    pub sim_seed: u64,
    /// `kind = "http"` only: the shim at `url` is `mendcell sim`'s simulated
    /// shim, so the daemon tells it which part a job clamps and what each
    /// program made of it (`PUT /sim/part`, `PUT /sim/result`), and merges
    /// with the simulator's calibration. Never set it for a real PhoXi shim.
    pub sim_world: bool,
}

/// Which shim the daemon talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScannerKind {
    #[default]
    Sim,
    Http,
}

impl Default for ScannerSettings {
    fn default() -> Self {
        let model = ScannerModel::default();
        ScannerSettings {
            kind: ScannerKind::Sim,
            url: "http://127.0.0.1:8650".to_owned(),
            exposure_ms: 20.48,
            laser_power: 2000,
            timeout_ms: 10_000,
            health_interval_ms: 1000,
            sim_depth_sigma_mm: model.depth_sigma_mm,
            sim_outlier_fraction: model.outlier_fraction,
            sim_columns: model.columns,
            sim_rows: model.rows,
            sim_seed: 1,
            sim_world: false,
        }
    }
}

/// The client of the shim at `[scanner] url` (`kind = "http"`).
///
/// The daemon starts whether or not the shim answers, as it does for the
/// motion controller: the client polls `GET /health` every
/// `health_interval_ms` and the status turns connected when the shim
/// answers. Returns the client and, when the first health check failed,
/// that error (which URL, what to check) for the log.
pub async fn open_http(
    settings: &ScannerSettings,
) -> Result<(client::ShimClient, Option<crate::HardwareError>), crate::HardwareError> {
    let client = client::ShimClient::new(
        &settings.url,
        std::time::Duration::from_millis(settings.health_interval_ms),
    )?;
    let problem = match client.health().await {
        Ok(h) if h.phoxi_control && h.connected => None,
        Ok(h) => Some(crate::HardwareError::NotConnected {
            device: "scanner",
            detail: format!(
                "the shim at scanner.url = {} answers but has no scanner (phoxi_control {}, \
                 connected {}, device {:?}); check PhoXi Control and the scanner's power and network",
                settings.url, h.phoxi_control, h.connected, h.device
            ),
        }),
        Err(e) => Some(e),
    };
    Ok((client, problem))
}

impl ScannerSettings {
    /// What `POST /scan` sends.
    pub fn request(&self) -> ScanRequest {
        ScanRequest {
            exposure_ms: self.exposure_ms,
            laser_power: self.laser_power,
            timeout_ms: self.timeout_ms,
        }
    }

    /// The simulated shim's optics and noise.
    pub fn sim_model(&self) -> ScannerModel {
        ScannerModel {
            depth_sigma_mm: self.sim_depth_sigma_mm,
            outlier_fraction: self.sim_outlier_fraction,
            columns: self.sim_columns,
            rows: self.sim_rows,
            ..ScannerModel::default()
        }
    }

    /// What is out of range: key, value, what is expected.
    pub fn check(&self) -> Result<(), (&'static str, String, &'static str)> {
        if !(self.exposure_ms.is_finite() && self.exposure_ms > 0.0 && self.exposure_ms <= 10_000.0)
        {
            return Err((
                "scanner.exposure_ms",
                self.exposure_ms.to_string(),
                "0 to 10000 ms",
            ));
        }
        if self.laser_power > 4095 {
            return Err((
                "scanner.laser_power",
                self.laser_power.to_string(),
                "0 to 4095",
            ));
        }
        if !(100..=600_000).contains(&self.timeout_ms) {
            return Err((
                "scanner.timeout_ms",
                self.timeout_ms.to_string(),
                "100 to 600000 ms",
            ));
        }
        if !(50..=60_000).contains(&self.health_interval_ms) {
            return Err((
                "scanner.health_interval_ms",
                self.health_interval_ms.to_string(),
                "50 to 60000 ms",
            ));
        }
        if !self.url.starts_with("http://") {
            return Err((
                "scanner.url",
                self.url.clone(),
                "an http:// URL (the shim speaks plain HTTP on the cell LAN)",
            ));
        }
        let s = self.sim_depth_sigma_mm;
        if !(s.is_finite() && (0.0..=10.0).contains(&s)) {
            return Err(("scanner.sim_depth_sigma_mm", s.to_string(), "0 to 10 mm"));
        }
        let f = self.sim_outlier_fraction;
        if !(0.0..=1.0).contains(&f) {
            return Err(("scanner.sim_outlier_fraction", f.to_string(), "0 to 1"));
        }
        if !((1..=4096).contains(&self.sim_columns) && (1..=4096).contains(&self.sim_rows)) {
            return Err((
                "scanner.sim_columns × sim_rows",
                format!("{} × {}", self.sim_columns, self.sim_rows),
                "1 to 4096 each",
            ));
        }
        Ok(())
    }
}
