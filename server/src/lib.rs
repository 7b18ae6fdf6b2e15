//! mendcell: the daemon and command line that run one repair cell.
//!
//! The binary (`src/main.rs`) is a thin wrapper around [`cli::main`]; tests
//! drive the same code in-process.

pub mod cli;
pub mod config;

pub use config::Settings;
