//! mendcell: the daemon and command line that run one repair cell.
//!
//! The binary (`src/main.rs`) is a thin wrapper around [`cli::main`]; tests
//! drive the same code in-process.

pub mod app;
pub mod artifacts;
pub mod auth;
pub mod cli;
pub mod config;
pub mod events;
pub mod executor;
pub mod http;
pub mod http_settings;
pub mod jobs;
pub mod plant;
pub mod plant_settings;
pub mod repair_report;
pub mod runner;
pub mod scan_plan;
pub mod scan_settings;
pub mod store;
pub mod strategy_settings;
pub mod toolpath_settings;
pub mod tools_settings;
pub mod webhooks;

pub use config::Settings;
