//! The `mendcell` command line.

pub mod bench;
pub mod bench_family;
pub mod bench_merge;
pub mod demo;
pub mod gcode;
pub mod inspect;
pub mod repair;
pub mod serve;
pub mod sim;
pub mod synth;
pub mod toolpath;
pub mod user;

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
    /// Run the daemon that owns the cell: REST and WebSocket API under
    /// /api/v1, the dashboard at /, persisted repair jobs (scan, align,
    /// extract, prepare, machine, print) on the cell config.toml describes
    /// (simulated devices by default). The cell starts latched: nothing
    /// moves until an operator resets it. Stops on Ctrl-C or SIGTERM.
    Serve {
        /// Address and port to listen on, e.g. 0.0.0.0:8080.
        #[arg(long, value_name = "ADDR:PORT")]
        bind: Option<String>,
        /// Directory for the database and artifacts.
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
    /// Run one repair job end to end on a bundled part: the daemon and the
    /// simulated cell together, no hardware.
    ///
    /// Prints the dashboard URL, a login and an API token, resets the cell,
    /// starts a job on a generated die with a cavity and follows it
    /// (scan, align, extract, prepare, approval, machine, approval, print).
    /// The operator approves on the dashboard; with --once the demo approves
    /// itself, prints the job id and its report path and exits (status 1 with
    /// the reason if the job did not reach `printed`). --offline: a
    /// tour without the daemon (file formats, scan to damage).
    Demo(demo::DemoArgs),
    /// Run the repair pipeline offline on a nominal STL and a scan and write
    /// its outputs to a directory: scan_clean.ply, damage.ply (with a region
    /// id per point), prepared.stl, deposit.stl, deposit_region_N.stl,
    /// mill.nc, deposit.nc, verify.json, verify_mill.ply and report.json
    /// (alignment, damage regions, the cut and its checks, the programs,
    /// the digital twin's figures, timings).
    ///
    /// Steps: clean, sample the nominal, align with no initial guess,
    /// extract the damage, plan the cut, make the programs and prove them
    /// on the twin: the same pipeline as the daemon's job. A plan that
    /// fails its own checks (reach, shadowing, undercuts, volume balance)
    /// writes no program and exits 1 with the reason; programs the twin
    /// refuses are written for inspection and the refusal printed.
    Repair {
        /// Nominal CAD model (STL, mm).
        #[arg(long, value_name = "PART.stl")]
        nominal: Option<PathBuf>,
        /// Merged scan in the machine frame (PLY, mm).
        #[arg(long, value_name = "SCAN.ply", conflicts_with = "plan")]
        scan: Option<PathBuf>,
        /// Or raw views: a scan plan (merged first, as `mendcell merge` does).
        #[arg(long, value_name = "plan.json")]
        plan: Option<PathBuf>,
        /// Output directory.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Merge raw scanner views taken at several table angles into one cloud
    /// in the machine frame F0 (table at home) with the plan's calibration.
    ///
    /// plan.json: {"machine_from_scanner": 4x4 row-major, "t_alpha": [x,y,z],
    /// "t_beta": [x,y,z], "views": [{"file", "alpha_deg", "beta_deg"}]}, view
    /// files relative to the plan.
    Merge {
        /// Scan plan (JSON: view files, table angles, calibration).
        #[arg(long, value_name = "plan.json", required = true)]
        plan: PathBuf,
        /// Merged cloud to write (PLY).
        #[arg(long, value_name = "merged.ply", required = true)]
        out: PathBuf,
        /// Refine the views against each other (multi-view ICP) to absorb
        /// calibration drift.
        #[arg(long)]
        refine: bool,
    },
    /// API tokens for MES systems and scripts.
    Token {
        #[command(subcommand)]
        command: TokenCommand,
    },
    /// Users who log in on the dashboard.
    User {
        #[command(subcommand)]
        command: UserCommand,
    },
    /// Check G-code programs with the cell's interpreter (`gcode check FILE…`).
    Gcode {
        #[command(subcommand)]
        command: gcode::GcodeCommand,
    },
    /// Write a synthetic scan case for testing the pipeline: nominal.stl (Fn),
    /// simulated views/view_NN.ply (scanner frame), plan.json and truth.json
    /// (the part's pose, the damage and its missing volume).
    Synth(synth::SynthArgs),
    /// Benchmarks that need the whole command: `bench stream --lines N
    /// --controller kflop|grbl` (streaming into a simulated controller),
    /// `bench merge` (six full frames through `mendcell merge`, time and
    /// peak memory).
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
    /// Plan, post and verify the milling and deposition programs for
    /// prepared/deposit volumes: writes mill.nc, deposit.nc,
    /// verify.json, verify_mill.ply and toolpath_report.json (the
    /// report.json fragment). Exit status 1 when an input is bad
    /// or the digital twin refuses the programs.
    Toolpath(toolpath::ToolpathArgs),
    /// Start the simulated cell as its own process: the KFLOP (or grbl)
    /// simulator and the PTA bridge simulator on ptys, the scanner shim on a
    /// loopback HTTP port. Prints the device paths and the config.toml keys
    /// that point a daemon at them; runs until Ctrl-C or SIGTERM.
    Sim(sim::SimArgs),
}

#[derive(Debug, Subcommand)]
pub enum TokenCommand {
    /// Create a token and print it once (only its sha256 is stored).
    Create {
        /// viewer, operator or admin.
        #[arg(long, value_name = "ROLE")]
        role: String,
        /// Who or what uses it, e.g. mes-line-3.
        #[arg(long, value_name = "NAME")]
        name: String,
        /// Directory with the database (default: server.data_dir).
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum UserCommand {
    /// Add a user; reads the password (8 or more characters) from the first line of stdin.
    Add {
        /// viewer, operator or admin.
        #[arg(long, value_name = "ROLE")]
        role: String,
        #[arg(long, value_name = "NAME")]
        name: String,
        /// Directory with the database (default: server.data_dir).
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
    /// Remove a user and end their sessions.
    Remove {
        #[arg(long, value_name = "NAME")]
        name: String,
        /// Directory with the database (default: server.data_dir).
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
    /// Set a user's password (the first line of stdin, 8 to 1024
    /// characters) and end their sessions.
    Passwd {
        #[arg(long, value_name = "NAME")]
        name: String,
        /// Directory with the database (default: server.data_dir).
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
    },
}

fn report(what: &str, result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mendcell {what}: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Writes a line to stdout; a closed pipe (`mendcell inspect … | head`) ends
/// output quietly instead of panicking.
pub(crate) fn out_line(out: &mut dyn Write, line: &str) -> bool {
    writeln!(out, "{line}").is_ok()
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
        Command::Demo(args) => report("demo", demo::run(&args, &settings, &mut out)),
        Command::Serve { bind, data_dir } => {
            report("serve", serve::serve(settings, bind, data_dir, &mut out))
        }
        Command::Token { command } => {
            let TokenCommand::Create {
                role,
                name,
                data_dir,
            } = command;
            let result = serve::token_create(settings, &role, &name, data_dir, &mut out);
            report("token create", result)
        }
        Command::User { command } => match command {
            UserCommand::Add {
                role,
                name,
                data_dir,
            } => {
                let mut stdin = std::io::stdin().lock();
                report(
                    "user add",
                    serve::user_add(settings, &role, &name, data_dir, &mut stdin),
                )
            }
            UserCommand::Remove { name, data_dir } => {
                report("user remove", user::user_remove(settings, &name, data_dir))
            }
            UserCommand::Passwd { name, data_dir } => {
                let mut stdin = std::io::stdin().lock();
                report(
                    "user passwd",
                    user::user_passwd(settings, &name, data_dir, &mut stdin),
                )
            }
        },
        Command::Repair {
            nominal,
            scan,
            plan,
            out: dir,
        } => report(
            "repair",
            repair::repair_from_args(nominal, scan, plan, dir, &settings, &mut out),
        ),
        Command::Merge {
            plan,
            out: path,
            refine,
        } => report(
            "merge",
            repair::run_merge(&plan, &path, refine, &settings, &mut out),
        ),
        Command::Sim(args) => report("sim", sim::run(&settings, &args, &mut out)),
        Command::Bench { command } => report(
            "bench",
            bench::run(&command, &settings, cli.config.as_deref(), &mut out),
        ),
        Command::Synth(args) => report("synth", synth::run(&args, &mut out)),
        Command::Toolpath(args) => report("toolpath", toolpath::run(&args, &settings, &mut out)),
        Command::Gcode { command } => gcode::run(&command, &settings, &mut out),
    }
}
