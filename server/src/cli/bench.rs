//! `mendcell bench stream`: stream a long program of short segments into a
//! simulated controller over a pty and report the sustained line rate and
//! the lowest controller buffer fill once the first second has passed.
//!
//! The simulator runs `time_scale` times faster than real time, chosen so
//! that the programmed feed consumes exactly `--rate` lines per second: the
//! streamer must keep up with that rate for the buffer never to run dry.

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use mend_geometry::gcode::{parse_program, GcodeConfig};

use crate::config::Settings;
use crate::hardware::motion::settings::{Controller, MotionSettings};
use crate::hardware::motion::{grbl, grbl_sim, kflop, kflop_sim, StreamStats};
use crate::hardware::transport::Endpoint;
use crate::hardware::{ActionHandler, DeviceAction, HardwareError, Motion};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Stream N lines of 0.1 mm segments into a simulated KFLOP or grbl
    /// through a pty and print lines/s and the lowest buffer fill after the
    /// first second. Exit status 1 when the buffer ran dry, a line was
    /// refused or the rate fell short of --rate.
    Stream(StreamArgs),
}

#[derive(Debug, Args)]
pub struct StreamArgs {
    /// Program lines (segments).
    #[arg(long, default_value_t = 20_000)]
    pub lines: usize,
    /// kflop or grbl.
    #[arg(long, default_value = "kflop")]
    pub controller: Controller,
    /// Segment length, mm.
    #[arg(long, default_value_t = 0.1)]
    pub segment_mm: f64,
    /// Programmed feed, mm/min.
    #[arg(long, default_value_t = 3000.0)]
    pub feed: f64,
    /// Lines per second the simulated machine consumes (sets the time scale).
    #[arg(long, default_value_t = 5000.0)]
    pub rate: f64,
}

/// Runs a `bench` subcommand.
pub fn run(command: &BenchCommand, settings: &Settings, out: &mut dyn Write) -> anyhow::Result<()> {
    match command {
        BenchCommand::Stream(args) => {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("cannot start the async runtime")?;
            runtime.block_on(stream(args, &settings.motion, out))
        }
    }
}

struct NoActions;

impl ActionHandler for NoActions {
    fn act(
        &self,
        action: DeviceAction,
    ) -> futures_util::future::BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(async move {
            Err(HardwareError::Interlock(format!(
                "the benchmark program has no device actions, got M{}",
                action.code
            )))
        })
    }
}

/// A straight run along X with a gentle 0.5 mm wave in Y, as a finishing
/// pass posts it: every line a 0.1 mm segment.
fn program_text(lines: usize, segment_mm: f64, feed: f64) -> String {
    let mut text = String::with_capacity(lines * 24 + 32);
    text.push_str(&format!("G21 G90\nG1 F{feed}\n"));
    for i in 1..=lines {
        let x = i as f64 * segment_mm;
        let y = 0.5 * (x / 20.0 * std::f64::consts::TAU).sin();
        text.push_str(&format!("X{x:.4} Y{y:.4}\n"));
    }
    text
}

async fn stream(
    args: &StreamArgs,
    base: &MotionSettings,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    if args.lines == 0 || !(args.segment_mm > 0.0 && args.feed > 0.0 && args.rate > 0.0) {
        bail!("--lines, --segment-mm, --feed and --rate must be positive");
    }
    let text = program_text(args.lines, args.segment_mm, args.feed);
    let program = parse_program(&text, &GcodeConfig::default()).context("benchmark program")?;
    let segments_per_s = args.feed / 60.0 / args.segment_mm;
    let settings = MotionSettings {
        time_scale: args.rate / segments_per_s,
        // This box is shared: a scheduling stall is not a lost link here.
        link_timeout_ms: base.link_timeout_ms.max(1000),
        ..base.clone()
    };
    let dir = tempfile::tempdir().context("temporary directory for the pty link")?;
    let link = dir.path().join("controller");
    let connector = Endpoint::Serial {
        path: link.clone(),
        baud: settings.baud,
    }
    .connector();
    let recorder = NoActions;
    let (report, sim_stats, stream_stats) = match args.controller {
        Controller::Kflop => {
            let sim = kflop_sim::start(&settings, &link).context("simulated KFLOP")?;
            let driver = kflop::Kflop::spawn(settings.clone(), connector)?;
            wait_connected(&driver).await?;
            let report = driver.run_program(&program, &recorder).await?;
            (report, sim.stats(), driver.stream_stats())
        }
        Controller::Grbl => {
            let sim = grbl_sim::start(&settings, &link).context("simulated grbl")?;
            let driver = grbl::Grbl::spawn(settings.clone(), connector)?;
            wait_connected(&driver).await?;
            let report = driver.run_program(&program, &recorder).await?;
            (report, sim.stats(), driver.stream_stats())
        }
    };
    let StreamStats { last_sent, .. } = stream_stats;
    let first = sim_stats.fill_trace.first().map(|(t, _, _)| *t);
    let (min_fill, sustained) = match (first, last_sent) {
        (Some(first), Some(last)) => (
            sim_stats.min_fill_between(first + Duration::from_secs(1), last),
            sim_stats.rate_between(first + Duration::from_secs(1), last),
        ),
        _ => (None, None),
    };
    let rate = report.lines_sent as f64 / report.elapsed_s;
    writeln!(
        out,
        "bench stream: controller {:?}, {} lines of {} mm at F{} (time scale {:.2}: the machine consumes {} lines/s)",
        args.controller, args.lines, args.segment_mm, args.feed, settings.time_scale, args.rate
    )?;
    writeln!(
        out,
        "  {} controller lines in {:.2} s = {:.0} lines/s; {} segments executed",
        report.lines_sent, report.elapsed_s, rate, sim_stats.executed
    )?;
    if let Some(r) = sustained {
        writeln!(
            out,
            "  sustained after the first second: {r:.0} segments/s executed"
        )?;
    }
    match min_fill {
        Some(f) => writeln!(
            out,
            "  min buffer fill after the first second: {f} of {} ({:.0} %); max {}",
            sim_stats.capacity,
            100.0 * f as f64 / sim_stats.capacity as f64,
            sim_stats.max_fill
        )?,
        None => writeln!(
            out,
            "  min buffer fill: run shorter than one second, not measured"
        )?,
    }
    writeln!(
        out,
        "  overrun: {}, refused commands: {}",
        sim_stats.overrun,
        sim_stats.bad_commands.len()
    )?;
    if sim_stats.overrun || !sim_stats.bad_commands.is_empty() {
        bail!("the controller buffer was overrun or refused commands");
    }
    if min_fill == Some(0) {
        bail!("the controller buffer ran dry after the first second");
    }
    if let Some(r) = sustained {
        if r < args.rate * 0.95 {
            bail!(
                "sustained {r:.0} lines/s, below the {} lines/s goal",
                args.rate
            );
        }
    }
    Ok(())
}

async fn wait_connected(driver: &dyn Motion) -> anyhow::Result<()> {
    let mut rx = driver.status();
    let deadline = Instant::now() + Duration::from_secs(5);
    while !rx.borrow_and_update().connected {
        if Instant::now() > deadline {
            bail!("the simulated controller did not answer within 5 s");
        }
        let _ = tokio::time::timeout(Duration::from_millis(50), rx.changed()).await;
    }
    Ok(())
}
