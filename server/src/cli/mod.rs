//! The `mendcell` command line.

pub mod demo;
pub mod inspect;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::config::Settings;

/// mendcell runs a hybrid repair cell: a worn part is scanned on a rotary
/// table, aligned to its CAD model, its damage milled to a tool-accessible
/// shape and re-deposited by plasma-transferred-arc, layer by layer.
///
/// Lengths are millimetres and angles degrees everywhere.
#[derive(Debug, Parser)]
#[command(name = "mendcell", version, propagate_version = true)]
pub struct Cli {
    /// Configuration file (default: $MENDCELL_CONFIG, else ./config.toml, else built-in defaults).
    #[arg(long, global = true, value_name = "FILE")]
    pub config: Option<PathBuf>,

    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Summarise PLY and STL files: format, element counts, properties,
    /// bounding box in mm, and for meshes whether they are watertight and
    /// their volume.
    ///
    /// Prints one line per file, in order. A file that cannot be read gets a
    /// line starting with "error:" that names the byte or line at fault.
    /// Exit status: 0 when every file loaded, 1 when any failed.
    Inspect {
        /// PLY or STL files (the format is detected from the content).
        #[arg(required = true, value_name = "FILE")]
        files: Vec<PathBuf>,
    },
    /// Run the daemon that owns the cell: REST and WebSocket API, dashboard,
    /// persisted repair jobs. (Not in this build yet: issue #6.)
    Serve {
        /// Address and port to listen on, e.g. 0.0.0.0:8080.
        #[arg(long, value_name = "ADDR:PORT")]
        bind: Option<String>,
        /// Directory for the database and artifacts.
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
    /// Show what this build can do on a bundled part, without hardware.
    ///
    /// Today: writes a generated test part as STL and PLY, reads both back
    /// through the strict readers and prints their summaries. The full demo
    /// (daemon and simulated cell running one repair end to end) arrives with
    /// the daemon and hardware simulator (issues #6, #7).
    Demo {
        /// Where to write the demo files (default: a new temporary directory).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Run the repair pipeline offline on a nominal STL and a scan PLY and
    /// write its outputs to a directory. (Not in this build yet: issue #3.)
    Repair {
        /// Nominal CAD model (STL, mm).
        #[arg(long, value_name = "PART.stl")]
        nominal: Option<PathBuf>,
        /// Merged scan in the machine frame (PLY, mm).
        #[arg(long, value_name = "SCAN.ply")]
        scan: Option<PathBuf>,
        /// Output directory.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Merge raw scanner views taken at several table angles into one cloud
    /// in the machine frame. (Not in this build yet: issue #3.)
    Merge {
        /// Scan plan (JSON: view files, table angles, calibration).
        #[arg(long, value_name = "plan.json")]
        plan: Option<PathBuf>,
        /// Merged cloud to write (PLY).
        #[arg(long, value_name = "merged.ply")]
        out: Option<PathBuf>,
    },
    /// Start the simulated cell (motion controller, PTA bridge, scanner) as
    /// one process the daemon can connect to. (Not in this build yet: issue #7.)
    Sim,
}

/// Writes a line to stdout; a closed pipe (`mendcell inspect … | head`) ends
/// output quietly instead of panicking.
pub(crate) fn out_line(out: &mut dyn Write, line: &str) -> bool {
    writeln!(out, "{line}").is_ok()
}

fn not_built(what: &str, issue: u32) -> ExitCode {
    eprintln!(
        "mendcell {what}: not available in this build yet (tracked in issue #{issue}). \
         What works now: `mendcell inspect FILE…` and `mendcell demo`."
    );
    ExitCode::from(2)
}

/// Parses the command line and runs it.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let settings = match Settings::discover(cli.config.as_deref()) {
        Ok((settings, _)) => settings,
        Err(e) => {
            eprintln!("mendcell: {e}");
            return ExitCode::from(2);
        }
    };
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match cli.command {
        Command::Inspect { files } => {
            if inspect::run(&files, &settings, &mut out) {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
        Command::Demo { out: dir } => match demo::run(dir.as_deref(), &settings, &mut out) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("mendcell demo: {e:#}");
                ExitCode::FAILURE
            }
        },
        Command::Serve { .. } => not_built("serve", 6),
        Command::Repair { .. } => not_built("repair", 3),
        Command::Merge { .. } => not_built("merge", 3),
        Command::Sim => not_built("sim", 7),
    }
}
