//! Typed settings from `config.toml`. Every key has a default that matches the
//! shipped `config.toml` (a test keeps the two equal), so a missing file or a
//! missing key means "the documented default".

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The whole configuration of one cell.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Settings {
    /// File readers and writers.
    pub io: IoSettings,
    /// The daemon's listener, data directory and upload limit.
    pub server: ServerSettings,
    /// Where jobs, transitions, users and tokens are stored.
    pub database: DatabaseSettings,
    /// Limits for clients on the shop LAN: connections, timeouts, WebSocket
    /// topics, login backoff, session expiry (see `http/limits.rs`).
    pub http: crate::http_settings::HttpLimits,
    /// Scan-to-damage steps (see `scan_settings.rs`).
    pub table: crate::scan_settings::TableSettings,
    pub merge: crate::scan_settings::MergeSettings,
    pub clean: crate::scan_settings::CleanSettings,
    pub sampling: crate::scan_settings::SamplingSettings,
    pub align: crate::scan_settings::AlignSettings,
    pub damage: crate::scan_settings::DamageSettings,
    /// How the daemon runs a job on the cell: scan views, re-scan tolerances.
    pub job: crate::executor::settings::JobSettings,
    /// The PTA torch bridge, the scanner shim and the cell's interlocks (crate mend-cell).
    pub torch: mend_cell::torch::TorchSettings,
    pub scanner: mend_cell::scanner::ScannerSettings,
    pub cell: mend_cell::cell::CellSettings,
    /// The simulated world behind `kind = "sim"` devices.
    pub sim: mend_cell::sim_settings::SimSettings,
    /// Motion controller and machine limits (see `cell/src/motion/settings.rs`).
    pub motion: mend_cell::motion::settings::MotionSettings,
    pub mtconnect: crate::plant_settings::MtconnectSettings,
    pub webhooks: crate::plant_settings::WebhookSettings,
    pub metrics: crate::plant_settings::MetricsSettings,
    pub fleet: crate::plant_settings::FleetSettings,
    pub strategy: crate::strategy_settings::StrategySettings,
    /// Toolpaths and the digital twin (see `toolpath_settings.rs`).
    pub toolpath: crate::toolpath_settings::ToolpathSettings,
    pub post: crate::toolpath_settings::PostSettings,
    /// The tool table G43 / G41 / G42 read (see `cli/gcode.rs`).
    pub tools: crate::tools_settings::ToolsSettings,
}

impl Settings {
    /// What the cell is configured with: its own sections, the table from
    /// `[table]` and the cutter in the spindle from `[toolpath.mill]`.
    pub fn cell_sections(&self) -> mend_cell::config::CellSections {
        mend_cell::config::CellSections {
            motion: self.motion.clone(),
            torch: self.torch.clone(),
            scanner: self.scanner.clone(),
            cell: self.cell.clone(),
            sim: self.sim.clone(),
            table: self.table.kinematics(),
            spindle_tool: self.toolpath.mill.tool,
        }
    }

    /// The full configuration the toolpath planner takes: `[toolpath]`, the
    /// `[post]` table, the `[table]` calibration and the job's name for the
    /// comments.
    pub fn toolpath_config(&self, job: &str) -> mend_geometry::toolpath::ToolpathConfig {
        let mut cfg = self.toolpath.clone();
        cfg.post = self.post.clone();
        cfg.table = self.table.kinematics();
        cfg.job = job.to_owned();
        // One source for the gas times: the programs dwell what the cell's
        // interlock enforces ([torch]), so the cell never refuses its own arc.
        cfg.deposit.preflow_s = self.torch.pre_flow_s;
        cfg.deposit.postflow_s = self.torch.post_flow_s;
        cfg
    }

    /// The geometry configuration of the scan-to-damage sequence.
    pub fn repair_config(&self) -> mend_geometry::pipeline::RepairConfig {
        crate::scan_settings::repair_config(
            &self.table,
            &self.clean,
            &self.sampling,
            &self.align,
            &self.damage,
        )
    }
}

/// `[server]`: the daemon (`mendcell serve`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerSettings {
    /// Address and port to listen on (`--bind` overrides it).
    pub bind: String,
    /// Directory for the SQLite database and the artifacts (`--data-dir` overrides it).
    pub data_dir: PathBuf,
    /// Largest accepted upload (nominal STL plus parameters), in MiB.
    pub max_upload_mb: u64,
    /// Origins allowed to call the API from a browser on another origin.
    /// Empty: CORS off (the dashboard is served from the daemon itself).
    pub cors_origins: Vec<String>,
}

impl Default for ServerSettings {
    fn default() -> Self {
        ServerSettings {
            bind: "127.0.0.1:8080".to_owned(),
            data_dir: PathBuf::from("data"),
            max_upload_mb: 64,
            cors_origins: Vec::new(),
        }
    }
}

/// `[database]`: storage.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct DatabaseSettings {
    /// Empty: SQLite in `<data_dir>/mendcell.db`. Otherwise a PostgreSQL URL,
    /// e.g. `postgres://mendcell@127.0.0.1:5432/mendcell`.
    pub url: String,
}

/// `[io]`: how files are read.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct IoSettings {
    /// STL corners closer than this (mm) become one vertex when a triangle
    /// soup is welded into a mesh.
    pub stl_weld_tolerance_mm: f64,
}

impl Default for IoSettings {
    fn default() -> Self {
        IoSettings {
            stl_weld_tolerance_mm: mend_geometry::io::DEFAULT_WELD_TOLERANCE_MM,
        }
    }
}

/// Why the configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file named on the command line or in MENDCELL_CONFIG is missing or unreadable.
    #[error("cannot read config file {path}: {source}; pass --config FILE or fix MENDCELL_CONFIG")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// TOML syntax, an unknown key, or a value of the wrong type.
    #[error("config file {path} is not valid: {message}")]
    Parse { path: PathBuf, message: String },
    /// A value outside its allowed range.
    #[error("config file {path}: {key} = {value} is out of range: {expected}")]
    OutOfRange {
        path: PathBuf,
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    /// A section whose values do not fit together.
    #[error("config file {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

impl Settings {
    /// Parses settings from TOML text; `path` names the source in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Settings, ConfigError> {
        let settings: Settings = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        settings.validate(path)?;
        Ok(settings)
    }

    /// Loads settings from a file.
    pub fn load(path: &Path) -> Result<Settings, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Settings::from_toml(&text, path)
    }

    /// The configuration to use: `explicit` (--config), else the file in
    /// `MENDCELL_CONFIG`, else `./config.toml` when present, else defaults.
    pub fn discover(explicit: Option<&Path>) -> Result<(Settings, Option<PathBuf>), ConfigError> {
        let chosen = explicit
            .map(Path::to_path_buf)
            .or_else(|| std::env::var_os("MENDCELL_CONFIG").map(PathBuf::from))
            .or_else(|| {
                let local = PathBuf::from("config.toml");
                local.is_file().then_some(local)
            });
        match chosen {
            Some(path) => Ok((Settings::load(&path)?, Some(path))),
            None => Ok((Settings::default(), None)),
        }
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        if !(1..=4096).contains(&self.server.max_upload_mb) {
            return Err(ConfigError::OutOfRange {
                path: path.to_owned(),
                key: "server.max_upload_mb",
                value: self.server.max_upload_mb.to_string(),
                expected: "1 to 4096 MiB",
            });
        }
        let url = &self.database.url;
        if !(url.is_empty() || url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            return Err(ConfigError::OutOfRange {
                path: path.to_owned(),
                key: "database.url",
                value: url.clone(),
                expected: "empty (SQLite in the data directory) or a postgres:// URL",
            });
        }
        if let Err(reason) = self.job.validate() {
            return Err(ConfigError::Invalid {
                path: path.to_owned(),
                reason,
            });
        }
        let tol = self.io.stl_weld_tolerance_mm;
        if !(tol.is_finite() && (0.0..=0.1).contains(&tol)) {
            return Err(ConfigError::OutOfRange {
                path: path.to_owned(),
                key: "io.stl_weld_tolerance_mm",
                value: tol.to_string(),
                expected: "0 to 0.1 mm (larger merges real features of a part)",
            });
        }
        if let Err((key, value, expected)) = self.cell_sections().check() {
            return Err(ConfigError::OutOfRange {
                path: path.to_owned(),
                key,
                value,
                expected,
            });
        }
        if let Err((key, value, expected)) =
            crate::plant_settings::validate(&self.mtconnect, &self.webhooks, &self.fleet)
        {
            return Err(ConfigError::OutOfRange {
                path: path.to_owned(),
                key,
                value,
                expected,
            });
        }
        crate::http_settings::validate(&self.http, &self.server.bind, path).map_err(
            |e| match e {
                crate::http_settings::InvalidLimits::OutOfRange {
                    path,
                    key,
                    value,
                    expected,
                } => ConfigError::OutOfRange {
                    path,
                    key,
                    value,
                    expected,
                },
                crate::http_settings::InvalidLimits::Invalid { path, reason } => {
                    ConfigError::Invalid { path, reason }
                }
            },
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_toml_parses_and_documents_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.toml");
        let settings = Settings::load(&path).unwrap();
        assert_eq!(settings, Settings::default());
    }

    #[test]
    fn empty_file_means_defaults() {
        assert_eq!(
            Settings::from_toml("", Path::new("c.toml")).unwrap(),
            Settings::default()
        );
    }

    #[test]
    fn unknown_keys_wrong_types_and_bad_values_are_named() {
        let err = Settings::from_toml("[io]\nweld = 1\n", Path::new("c.toml")).unwrap_err();
        assert!(err.to_string().contains("unknown field `weld`"), "{err}");
        let err = Settings::from_toml("[io]\nstl_weld_tolerance_mm = \"x\"\n", Path::new("c.toml"))
            .unwrap_err();
        assert!(err.to_string().contains("c.toml is not valid"), "{err}");
        let err = Settings::from_toml("[io]\nstl_weld_tolerance_mm = 5.0\n", Path::new("c.toml"))
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("io.stl_weld_tolerance_mm = 5 is out of range"),
            "{err}"
        );
        let err = Settings::load(Path::new("/nonexistent/mendcell.toml")).unwrap_err();
        assert!(matches!(err, ConfigError::Read { .. }), "{err}");
    }

    fn rejected_key(toml: &str) -> &'static str {
        match Settings::from_toml(toml, Path::new("c.toml")) {
            Err(ConfigError::OutOfRange { key, .. }) => key,
            other => panic!("{toml:?} was not refused as out of range: {other:?}"),
        }
    }

    #[test]
    fn out_of_range_torch_scanner_and_cell_settings_are_refused() {
        assert_eq!(
            rejected_key("[torch]\npre_flow_s = -1.0"),
            "torch.pre_flow_s"
        );
        assert_eq!(
            rejected_key("[torch]\ncurrent_a = [[0.0, 0.0], [40.0, 10.0]]"),
            "torch.current_a"
        );
        assert_eq!(
            rejected_key("[torch]\nack_timeout_ms = 0"),
            "torch.ack_timeout_ms"
        );
        assert_eq!(rejected_key("[scanner]\nurl = \"ftp://x\""), "scanner.url");
        assert_eq!(
            rejected_key("[scanner]\nlaser_power = 5000"),
            "scanner.laser_power"
        );
        assert_eq!(rejected_key("[cell]\nstatus_hz = 0.5"), "cell.status_hz");
        assert_eq!(
            rejected_key("[cell]\nclearance_up_code = 100"),
            "cell.clearance_up_code"
        );
        assert_eq!(
            rejected_key("[cell]\nclearance_up_code = 110\nclearance_down_code = 110"),
            "cell.clearance_down_code"
        );
    }

    #[test]
    fn unknown_torch_kind_is_a_parse_error() {
        assert!(matches!(
            Settings::from_toml("[torch]\nkind = \"usb\"", Path::new("c.toml")),
            Err(ConfigError::Parse { .. })
        ));
    }
}
