//! `mendcell gcode check FILE… [--moves]`: interpret programs with the
//! cell's own G-code front end and report one line per file.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use mend_geometry::gcode::{self, GcodeConfig, Program};

use crate::config::Settings;
pub use crate::tools_settings::{ToolSetting, ToolsSettings};

/// Rapid rate used for the time estimate, mm/min (the gantry's G0 speed).
pub const RAPID_MM_PER_MIN: f64 = 5000.0;

#[derive(Debug, Subcommand)]
pub enum GcodeCommand {
    /// Interpret G-code programs (RS274/NGC, KMotionCNC dialect) without
    /// running them.
    ///
    /// Prints "FILE: OK (N moves, feed L mm, rapid R mm, est T s)" or
    /// "FILE: line N: what is wrong"; a program that runs but deserves a
    /// note (no M2/M30 at its end) gets "FILE: warning: line N: …" lines
    /// after its OK line. Tool lengths and diameters come from `[tools]`
    /// in config.toml. The time estimate takes feeds at their
    /// programmed rate and rapids at 5000 mm/min, without acceleration.
    /// Exit status: 0 when every program is OK, 1 otherwise.
    Check {
        /// Program files (.ngc, .nc, .gcode, …).
        #[arg(required = true, value_name = "FILE")]
        files: Vec<PathBuf>,
        /// After each OK line, list every canonical move as
        /// "rapid|feed|arc X Y Z A B F": machine coordinates in mm and
        /// degrees, feed in mm/min ("-" for rapids), four decimals.
        #[arg(long)]
        moves: bool,
    },
}

/// Runs a `gcode` subcommand.
pub fn run(command: &GcodeCommand, settings: &Settings, out: &mut dyn Write) -> ExitCode {
    match command {
        GcodeCommand::Check { files, moves } => {
            let tools = match settings.tools.tool_table() {
                Ok(tools) => tools,
                Err(e) => {
                    let _ = super::out_line(out, &format!("error: config: {e}"));
                    return ExitCode::from(2);
                }
            };
            let config = GcodeConfig {
                tools,
                ..GcodeConfig::default()
            };
            if check(files, *moves, &config, out) {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// Checks every file; returns whether all of them interpreted cleanly.
pub fn check(
    files: &[PathBuf],
    list_moves: bool,
    config: &GcodeConfig,
    out: &mut dyn Write,
) -> bool {
    let mut all_ok = true;
    for path in files {
        let name = path.display();
        match load(path, config) {
            Ok(program) => {
                let s = program.stats(RAPID_MM_PER_MIN);
                let line = format!(
                    "{name}: OK ({} moves, feed {:.1} mm, rapid {:.1} mm, est {:.1} s)",
                    s.moves, s.feed_length_mm, s.rapid_length_mm, s.estimated_time_s
                );
                if !super::out_line(out, &line) {
                    return all_ok;
                }
                for warning in &program.warnings {
                    if !super::out_line(out, &format!("{name}: warning: {warning}")) {
                        return all_ok;
                    }
                }
                if list_moves {
                    for m in program.moves() {
                        if !super::out_line(out, &gcode::format_move(m)) {
                            return all_ok;
                        }
                    }
                }
            }
            Err(message) => {
                all_ok = false;
                if !super::out_line(out, &format!("{name}: {message}")) {
                    return all_ok;
                }
            }
        }
    }
    all_ok
}

fn load(path: &Path, config: &GcodeConfig) -> Result<Program, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read the file: {e}"))?;
    // Latin-1 comments from Windows CAM posts are common; an invalid byte
    // outside a comment still fails in the lexer, with its line.
    let text = String::from_utf8_lossy(&bytes);
    gcode::parse_program(&text, config).map_err(|e| e.to_string())
}
