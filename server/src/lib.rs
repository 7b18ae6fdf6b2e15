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
pub mod hardware;
pub mod http;
pub mod jobs;
pub mod scan_plan;
pub mod scan_settings;
pub mod store;

pub use config::Settings;
