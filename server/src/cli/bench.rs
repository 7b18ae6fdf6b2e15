//! `mendcell bench stream`: stream a long program of short segments into a
//! simulated controller over a pty and report the sustained line rate and
//! the lowest controller buffer fill once the first second has passed.
//!
//! The simulator runs `time_scale` times faster than real time (the
//! simulators are time-scaled for tests), chosen so that the simulated
//! machine, at the program's feed and with its own physics, consumes exactly
//! `--rate` lines per second: the streamer must keep up with that rate for
//! the buffer never to run dry. The physics sets how fast the machine runs
//! the program at real time: the KFLOP runs the host's plan (full
//! look-ahead) at the programmed feed along the path; grbl's planner holds
//! 15 blocks and must always be able to stop within them, which caps the
//! feed on 0.1 mm segments below the programmed one. That real-time rate is
//! measured by running the simulator's model with an ideal host (no I/O),
//! and printed with the scale.

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use mend_geometry::gcode::{parse_program, GcodeConfig};

use crate::config::Settings;
use mend_cell::motion::settings::{Controller, MotionSettings};
use mend_cell::motion::sim::SimStats;
use mend_cell::motion::{grbl, grbl_sim, kflop, kflop_sim, prepare, Step, StreamStats};
use mend_cell::transport::Endpoint;
use mend_cell::{ActionHandler, DeviceAction, HardwareError, Motion};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Stream N lines of 0.1 mm segments into a simulated KFLOP or grbl
    /// through a pty and print lines/s and the lowest buffer fill after the
    /// first second. Exit status 1 when the buffer ran dry, a line was
    /// refused or the rate fell short of --rate (with
    /// --timing-report-only, only a refused line or an overrun fails).
    Stream(StreamArgs),
    /// Merge six full frames with `mendcell merge` and report its wall time
    /// and peak memory against the goals (≤ 10 s, ≤ 2 GB).
    Merge(super::bench_merge::MergeArgs),
    /// Run the scan-to-damage sequence over a seeded family of cases (any
    /// part, clamping and damage kind) and print one row per case and a
    /// summary against the bars; --strict exits 1 on a missed bar.
    Family(super::bench_family::FamilyArgs),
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
    /// Print the rate and the buffer figures without holding them to the
    /// goal (for a shared CI box, where another build can stall either
    /// end of the pty); an overrun or a refused line still fails.
    #[arg(long)]
    pub timing_report_only: bool,
}

/// Runs a `bench` subcommand.
pub fn run(
    command: &BenchCommand,
    settings: &Settings,
    config: Option<&std::path::Path>,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    match command {
        BenchCommand::Merge(args) => super::bench_merge::run(args, config, out),
        BenchCommand::Family(args) => super::bench_family::run(args, settings, out),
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
    let prepared = prepare(&program, base).context("benchmark program")?;
    let blocks: Vec<_> = prepared
        .steps
        .iter()
        .filter_map(|s| match s {
            Step::Run(blocks) => Some(blocks),
            Step::Sync(_) => None,
        })
        .collect();
    let path_mm: f64 = blocks.iter().flat_map(|r| r.iter()).map(|b| b.length).sum();
    // What the machine does with this program at real time (time scale 1).
    let (machine_lines, machine_s, limit) = match args.controller {
        Controller::Kflop => {
            let (segments, seconds) = kflop::planned_segments(&prepared, base);
            (
                segments,
                seconds,
                "the host plans the whole run, the board follows the plan".to_owned(),
            )
        }
        Controller::Grbl => {
            let lines: u64 = blocks.iter().map(|r| r.len() as u64).sum();
            let seconds: f64 = blocks
                .iter()
                .map(|r| grbl_sim::machine_time(base, grbl::run_lines(r)))
                .sum();
            (
                lines,
                seconds,
                format!(
                    "its {}-block planner must be able to stop within the blocks it holds",
                    base.grbl_planner_blocks
                ),
            )
        }
    };
    if machine_lines == 0 || machine_s <= 0.0 {
        bail!("the benchmark program has no motion");
    }
    let machine_rate = machine_lines as f64 / machine_s;
    let settings = MotionSettings {
        time_scale: args.rate / machine_rate,
        // This box is shared: a scheduling stall is not a lost link here.
        link_timeout_ms: base.link_timeout_ms.max(1000),
        ..base.clone()
    };
    let probe = StallProbe::start();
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
            let (sim, _sim_thread) = {
                let (settings, link) = (settings.clone(), link.clone());
                on_own_thread(move || kflop_sim::start(&settings, &link))
                    .context("simulated KFLOP")?
            };
            let driver = kflop::Kflop::spawn(settings.clone(), connector)?;
            wait_connected(&driver).await?;
            let report = driver.run_program(&program, &recorder).await?;
            (report, sim.stats(), driver.stream_stats())
        }
        Controller::Grbl => {
            let (sim, _sim_thread) = {
                let (settings, link) = (settings.clone(), link.clone());
                on_own_thread(move || grbl_sim::start(&settings, &link))
                    .context("simulated grbl")?
            };
            let driver = grbl::Grbl::spawn(settings.clone(), connector)?;
            wait_connected(&driver).await?;
            let report = driver.run_program(&program, &recorder).await?;
            (report, sim.stats(), driver.stream_stats())
        }
    };
    let stalls = probe.finish();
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
        "bench stream: controller {:?}, {} lines of {} mm at F{}",
        args.controller, args.lines, args.segment_mm, args.feed
    )?;
    writeln!(
        out,
        "  at real time the simulated machine runs it at {machine_rate:.0} lines/s, {:.1} of the programmed {:.1} mm/s ({limit})",
        path_mm / machine_s,
        args.feed / 60.0
    )?;
    writeln!(
        out,
        "  simulator time-scaled x{:.2} so that the machine consumes {} lines/s",
        settings.time_scale, args.rate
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
    let mut summary = None;
    if let (Some(first), Some(last)) = (first, last_sent) {
        let from = first + Duration::from_secs(1);
        let t = trace_summary(&sim_stats, &stalls, from, last);
        writeln!(
            out,
            "  buffer empty in {} of {} samples after the first second: {} right after the simulator's 1 ms clock ticked > {LATE_MS} ms late (the box did not run it), {} with it on time",
            t.empty, t.samples, t.empty_after_late_tick, t.empty - t.empty_after_late_tick
        )?;
        writeln!(
            out,
            "  the whole machine: a probe thread (sleeps 1 ms, no I/O) saw {} gaps > {LATE_MS} ms, longest {:.1} ms; CPU time stolen by the hypervisor {}; {} of the empty samples came within {STALL_SHADOW_MS} ms after such a gap",
            stalls.gaps.len(),
            stalls.longest_ms(),
            stalls.steal_text(),
            t.empty_after_machine_stall
        )?;
        writeln!(
            out,
            "  simulator clock: {} ticks > {LATE_MS} ms late, longest gap {:.1} ms",
            t.late_ticks, t.longest_gap_ms
        )?;
        if let Some(rt) = round_trip_summary(&sim_stats, from, last) {
            writeln!(
                out,
                "  host round trip (simulator's write to the host's next bytes, pty and both schedulers included): p50 {:.2} ms, p99 {:.2} ms, max {:.1} ms; {} of {} over {LATE_MS} ms",
                rt.p50_ms, rt.p99_ms, rt.max_ms, rt.over, rt.count
            )?;
        }
        writeln!(out, "  load average {}", load_average())?;
        summary = Some(t);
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
    if args.timing_report_only {
        writeln!(
            out,
            "  timing reported only (--timing-report-only): the goal is {} lines/s with the buffer never empty after the first second",
            args.rate
        )?;
        return Ok(());
    }
    if min_fill == Some(0) {
        bail!(
            "the controller buffer ran dry after the first second ({} empty samples, {} of them right after the whole machine stalled)",
            summary.as_ref().map_or(0, |t| t.empty),
            summary.as_ref().map_or(0, |t| t.empty_after_machine_stall)
        );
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

/// Keeps the simulator's runtime thread alive; stops it when dropped.
struct SimThread {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for SimThread {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Starts a simulator on a runtime and an OS thread of its own, as a real
/// controller runs beside its host: a busy streamer task on the bench's
/// runtime then cannot hold back the simulated machine's clock (which the
/// simulator would catch up in one step, draining its buffer as no real
/// controller does), and the simulator cannot hold back the streamer.
fn on_own_thread<H: Send + 'static>(
    start: impl FnOnce() -> std::io::Result<H> + Send + 'static,
) -> anyhow::Result<(H, SimThread)> {
    let (handle_tx, handle_rx) = std::sync::mpsc::channel();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name("controller-sim".into())
        .spawn(move || {
            let runtime = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(r) => r,
                Err(e) => {
                    let _ = handle_tx.send(Err(e));
                    return;
                }
            };
            runtime.block_on(async move {
                let _ = handle_tx.send(start());
                let _ = stopped.await;
            });
        })
        .context("cannot start the simulator's thread")?;
    let guard = SimThread {
        stop: Some(stop),
        thread: Some(thread),
    };
    let handle = handle_rx
        .recv()
        .context("the simulator's thread ended before it started")??;
    Ok((handle, guard))
}

/// A tick this much later than the one before means the box did not run
/// the simulator (it ticks every 1 ms).
const LATE_MS: u64 = 4;

/// An empty sample this soon after the probe saw the whole machine stall
/// is that stall's doing: the refill it held back is still on its way.
const STALL_SHADOW_MS: u64 = 20;

/// A plain thread that sleeps 1 ms at a time, does no I/O and shares no
/// lock with the streamer or the simulator: when it wakes late, the whole
/// machine (the kernel, the hypervisor) did not run this process, and no
/// host could have refilled a controller in that time.
struct StallProbe {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Vec<(Instant, Duration)>>,
    steal_at_start: Option<u64>,
}

struct Stalls {
    /// (when the probe woke, how long it had been away).
    gaps: Vec<(Instant, Duration)>,
    /// CPU time the hypervisor took from this VM during the run, in ticks
    /// of 10 ms (`steal` in /proc/stat), when the kernel reports it.
    steal_ticks: Option<u64>,
}

impl StallProbe {
    fn start() -> StallProbe {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let late = Duration::from_millis(LATE_MS);
            let mut gaps = Vec::new();
            let mut last = Instant::now();
            while !flag.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(1));
                let now = Instant::now();
                if now - last > late {
                    gaps.push((now, now - last));
                }
                last = now;
            }
            gaps
        });
        StallProbe {
            stop,
            thread,
            steal_at_start: steal_ticks(),
        }
    }

    fn finish(self) -> Stalls {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let gaps = self.thread.join().unwrap_or_default();
        let steal_ticks = match (self.steal_at_start, steal_ticks()) {
            (Some(a), Some(b)) => Some(b.saturating_sub(a)),
            _ => None,
        };
        Stalls { gaps, steal_ticks }
    }
}

impl Stalls {
    fn longest_ms(&self) -> f64 {
        self.gaps
            .iter()
            .map(|(_, d)| d.as_secs_f64() * 1e3)
            .fold(0.0, f64::max)
    }

    fn steal_text(&self) -> String {
        self.steal_ticks
            .map_or_else(|| "unknown".to_owned(), |t| format!("{} ms", t * 10))
    }

    /// Whether `at` falls in a stall or within STALL_SHADOW_MS after one.
    fn shadows(&self, at: Instant) -> bool {
        let shadow = Duration::from_millis(STALL_SHADOW_MS);
        self.gaps
            .iter()
            .any(|&(woke, gap)| at + gap >= woke && at <= woke + shadow)
    }
}

/// The `steal` column of the aggregate `cpu` line of /proc/stat.
fn steal_ticks() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().find(|l| l.starts_with("cpu "))?;
    cpu.split_whitespace().nth(8)?.parse().ok()
}

struct TraceSummary {
    samples: usize,
    empty: usize,
    /// Empty samples taken right after a late tick.
    empty_after_late_tick: usize,
    /// Empty samples in or just after a stall of the whole machine.
    empty_after_machine_stall: usize,
    late_ticks: usize,
    longest_gap_ms: f64,
}

/// The fill samples between `from` and `to`: how many found the buffer
/// empty, and how many of those came right after a late tick (the
/// simulator samples every 1 ms tick: a longer gap is the box not running
/// it, and the machine time it catches up ran with no host either).
fn trace_summary(stats: &SimStats, stalls: &Stalls, from: Instant, to: Instant) -> TraceSummary {
    let inside: Vec<_> = stats
        .fill_trace
        .iter()
        .filter(|(t, _, _)| *t >= from && *t <= to)
        .collect();
    let late = Duration::from_millis(LATE_MS);
    let mut summary = TraceSummary {
        samples: inside.len(),
        empty: inside.iter().filter(|(_, fill, _)| *fill == 0).count(),
        empty_after_late_tick: 0,
        empty_after_machine_stall: inside
            .iter()
            .filter(|(t, fill, _)| *fill == 0 && stalls.shadows(*t))
            .count(),
        late_ticks: 0,
        longest_gap_ms: 0.0,
    };
    for w in inside.windows(2) {
        let gap = w[1].0.duration_since(w[0].0);
        summary.longest_gap_ms = summary.longest_gap_ms.max(gap.as_secs_f64() * 1e3);
        if gap > late {
            summary.late_ticks += 1;
            if w[1].1 == 0 {
                summary.empty_after_late_tick += 1;
            }
        }
    }
    summary
}

struct RoundTrips {
    count: usize,
    over: usize,
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
}

/// The host's round trips between `from` and `to`.
fn round_trip_summary(stats: &SimStats, from: Instant, to: Instant) -> Option<RoundTrips> {
    let mut ms: Vec<f64> = stats
        .round_trips
        .iter()
        .filter(|(t, _)| *t >= from && *t <= to)
        .map(|(_, d)| d.as_secs_f64() * 1e3)
        .collect();
    if ms.is_empty() {
        return None;
    }
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Some(RoundTrips {
        count: ms.len(),
        over: ms.iter().filter(|&&v| v > LATE_MS as f64).count(),
        p50_ms: at(0.5),
        p99_ms: at(0.99),
        max_ms: ms[ms.len() - 1],
    })
}

/// The 1, 5 and 15 minute load averages (other builds share this box).
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|| "unknown".to_owned())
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
