//! `mendcell gcode check FILE… [--moves]`: interpret programs with the
//! cell's own G-code front end and report one line per file.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Subcommand;
use mend_geometry::gcode::{self, GcodeConfig, Program, Tool, ToolTable};
use serde::{Deserialize, Serialize};

use crate::config::Settings;

/// `[tools]` in config.toml: the cell's tool table. `G43 H<n>` applies tool
/// n's length, `G41/G42 D<n>` its radius; a program's `G10 L1/L10/L11`
/// changes its own copy only.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToolsSettings {
    /// One entry per tool; an empty table accepts any T word.
    pub table: Vec<ToolSetting>,
}

/// One tool of `[tools] table`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ToolSetting {
    /// Tool number (T, H and D words).
    pub number: u32,
    /// Length offset, mm (the spindle sits this much higher under G43).
    #[serde(default)]
    pub length_mm: f64,
    /// Cutter diameter, mm.
    #[serde(default)]
    pub diameter_mm: f64,
    /// X offset, mm (lathe-style tools).
    #[serde(default)]
    pub x_offset_mm: f64,
}

impl ToolsSettings {
    /// The interpreter's table, or what is wrong with `[tools]`.
    pub fn tool_table(&self) -> Result<ToolTable, String> {
        let mut table = ToolTable::default();
        for t in &self.table {
            let valid = t.length_mm.is_finite()
                && t.x_offset_mm.is_finite()
                && t.diameter_mm.is_finite()
                && t.diameter_mm >= 0.0;
            if !valid {
                return Err(format!(
                    "[tools] tool {}: length_mm and x_offset_mm must be numbers and diameter_mm ≥ 0",
                    t.number
                ));
            }
            if table.get(t.number).is_some() {
                return Err(format!(
                    "[tools] lists tool {} twice; keep one entry per number",
                    t.number
                ));
            }
            table.insert(
                t.number,
                Tool {
                    length_mm: t.length_mm,
                    x_offset_mm: t.x_offset_mm,
                    diameter_mm: t.diameter_mm,
                },
            );
        }
        Ok(table)
    }
}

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
