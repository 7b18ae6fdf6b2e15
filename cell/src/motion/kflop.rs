//! KFLOP driver: Dynomotion's text console over USB serial or the
//! KMotionServer socket (PROTOCOLS.md "KFLOP"; command names from Dynomotion's
//! KMotion help, Cmd.htm).
//!
//! Console: each command is ASCII ending in CR, sent with the `ESC 0x01`
//! prefix that suppresses echo. A command answers with zero or one value line
//! and then `Ready`; a refused command answers a line starting `Error` and
//! then `Ready`. Lines starting with ESC are printf output of user threads
//! (logged, never taken as replies). Replies come in command order, so
//! commands are pipelined: up to [`MAX_INFLIGHT`] are outstanding at once.
//!
//! Programs: like KMotionCNC, we interpret G-code on the host and fill the
//! board's coordinated-motion buffer. Every run of moves is planned here
//! (trapezoids, corner speeds: `plan.rs`) and sent as
//! `Linear x0 y0 z0 a0 b0 c0 x1 y1 z1 a1 b1 c1 a b c d t` segments (positions
//! in counts, `p(t) = a t³ + b t² + c t + d` the fraction of the segment at
//! time t, t in seconds), one per accelerate / cruise / decelerate phase.
//! Flow control: a segment is sent only while fewer than
//! `kflop_buffer_segments - 1` sent segments are unfinished and less than
//! `kflop_lookahead_s` of motion is queued; finished segments are counted
//! from `ExecTime` (seconds of completed segments since `OpenBuf`).
//! `ExecBuf` starts the run once a quarter of the look-ahead is queued, so
//! short moves never starve it. Axis channels: X Y Z A B = 0 1 2 3 4
//! (`DefineCS = 0 1 2 3 4 -1`).

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use futures_util::future::BoxFuture;
use mend_geometry::gcode::{Event, Program, SpindleState};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot, watch};

use super::plan::{plan, Block, Profile};
use super::settings::MotionSettings;
use super::{check_start, disconnected, not_connected, prepare, Step, StreamStats};
use crate::transport::{Connector, Transport};
use crate::{
    ActionHandler, AxesPosition, DeviceAction, HardwareError, Motion, MotionState, MotionStatus,
    ProgramReport,
};

const DEVICE: &str = "KFLOP";
/// Commands outstanding on the console at once.
pub const MAX_INFLIGHT: usize = 64;

struct Cmd {
    line: String,
    reply: oneshot::Sender<Result<String, HardwareError>>,
}

struct Pending {
    reply: oneshot::Sender<Result<String, HardwareError>>,
    value: Option<String>,
    error: Option<String>,
    sent: Instant,
}

/// What the driver itself is doing (the board cannot tell homing or jog
/// from other motion).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Idle,
    Program,
    Homing,
    Jog,
}

struct Shared {
    settings: MotionSettings,
    status: watch::Sender<MotionStatus>,
    /// Bumped on every connect and every loss: a run started on one link
    /// fails when the link changes under it.
    link_gen: AtomicU64,
}

struct Inner {
    shared: Arc<Shared>,
    tx: mpsc::Sender<Cmd>,
    abort_gen: AtomicU64,
    run_lock: tokio::sync::Mutex<()>,
    mode: Mutex<Mode>,
    stats: Mutex<StreamStats>,
    /// A garbage status reply: the running program fails with it.
    fault: Mutex<Option<HardwareError>>,
}

/// A KFLOP, real or simulated. Cheap to clone.
#[derive(Clone)]
pub struct Kflop {
    inner: Arc<Inner>,
}

impl Kflop {
    /// Starts the driver: a task that connects (and reconnects after a link
    /// loss) with `connector`, and the status poller. Needs a tokio runtime.
    pub fn spawn<T: Transport>(
        settings: MotionSettings,
        connector: Connector<T>,
    ) -> Result<Kflop, HardwareError> {
        settings.check().map_err(|detail| HardwareError::Device {
            device: DEVICE,
            detail: format!("bad [motion] settings: {detail}"),
        })?;
        let (status, _) = watch::channel(MotionStatus::default());
        let shared = Arc::new(Shared {
            settings,
            status,
            link_gen: AtomicU64::new(0),
        });
        let (tx, rx) = mpsc::channel(4 * MAX_INFLIGHT);
        let inner = Arc::new(Inner {
            shared: shared.clone(),
            tx,
            abort_gen: AtomicU64::new(0),
            run_lock: tokio::sync::Mutex::new(()),
            mode: Mutex::new(Mode::Idle),
            stats: Mutex::new(StreamStats::default()),
            fault: Mutex::new(None),
        });
        tokio::spawn(supervise(shared, connector, rx));
        tokio::spawn(poll_status(Arc::downgrade(&inner)));
        Ok(Kflop { inner })
    }

    /// Streaming figures of the last run (for `mendcell bench stream`).
    pub fn stream_stats(&self) -> StreamStats {
        lock(&self.inner.stats).clone()
    }

    /// Sends one console command and waits for its reply.
    pub async fn command(&self, line: &str) -> Result<String, HardwareError> {
        self.inner.cmd(line).await
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Inner {
    async fn send(
        &self,
        line: String,
    ) -> Result<oneshot::Receiver<Result<String, HardwareError>>, HardwareError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Cmd { line, reply })
            .await
            .map_err(|_| not_connected(DEVICE, "driver stopped"))?;
        Ok(rx)
    }

    async fn cmd(&self, line: &str) -> Result<String, HardwareError> {
        let rx = self.send(line.to_owned()).await?;
        rx.await
            .map_err(|_| not_connected(DEVICE, "link lost while waiting for a reply"))?
    }

    async fn number(&self, line: &str) -> Result<f64, HardwareError> {
        let reply = self.cmd(line).await?;
        parse_number(line, &reply)
    }

    fn settings(&self) -> &MotionSettings {
        &self.shared.settings
    }

    fn connected(&self) -> bool {
        self.shared.status.borrow().connected
    }

    fn set_mode(&self, mode: Mode) {
        *lock(&self.mode) = mode;
    }

    /// Abort and link checks only (homing runs from an alarm).
    fn check_link(&self, abort_gen: u64, link_gen: u64) -> Result<(), HardwareError> {
        if self.abort_gen.load(Ordering::SeqCst) != abort_gen {
            return Err(HardwareError::Aborted);
        }
        if self.shared.link_gen.load(Ordering::SeqCst) != link_gen || !self.connected() {
            return Err(not_connected(DEVICE, "link lost"));
        }
        Ok(())
    }

    fn check_run(&self, abort_gen: u64, link_gen: u64) -> Result<(), HardwareError> {
        if self.abort_gen.load(Ordering::SeqCst) != abort_gen {
            return Err(HardwareError::Aborted);
        }
        if self.shared.link_gen.load(Ordering::SeqCst) != link_gen || !self.connected() {
            return Err(not_connected(DEVICE, "link lost during the program"));
        }
        if let Some(e) = lock(&self.fault).take() {
            return Err(e);
        }
        let st = self.shared.status.borrow();
        if st.state == MotionState::Alarm {
            return Err(HardwareError::Alarm(
                st.alarm
                    .clone()
                    .unwrap_or_else(|| "axis disabled".to_owned()),
            ));
        }
        Ok(())
    }

    /// `CheckDoneBuf`: true when the buffer has run out, an alarm when an
    /// axis was disabled under it.
    async fn buffer_done(&self) -> Result<bool, HardwareError> {
        let v = self.number("CheckDoneBuf").await?;
        if v < 0.0 {
            let alarm = "axis disabled during coordinated motion (CheckDoneBuf = -1): \
                         following error, limit or drive fault; check the drives, then home"
                .to_owned();
            self.shared.status.send_modify(|s| {
                s.state = MotionState::Alarm;
                s.alarm = Some(alarm.clone());
            });
            return Err(HardwareError::Alarm(alarm));
        }
        Ok(v >= 1.0)
    }

    fn counts(&self, p: &mend_geometry::gcode::Position) -> [f64; 5] {
        let s = self.settings();
        [
            p.x * s.counts_per_mm,
            p.y * s.counts_per_mm,
            p.z * s.counts_per_mm,
            p.a * s.counts_per_deg,
            p.b * s.counts_per_deg,
        ]
    }

    /// Streams one run of blocks through the coordinated-motion buffer and
    /// waits until it has finished.
    async fn stream_run(
        &self,
        blocks: &[Block],
        abort_gen: u64,
        link_gen: u64,
        lines_sent: &mut u64,
    ) -> Result<(), HardwareError> {
        let settings = self.settings().clone();
        let capacity = settings.kflop_buffer_segments;
        let lookahead = settings.kflop_lookahead_s;
        // Segments that must have finished before a full buffer is topped up.
        let refill = (capacity / 16).clamp(1, 64);
        let profiles = plan(blocks, settings.junction_deviation_mm);
        self.cmd("OpenBuf").await?;
        *lines_sent += 1;
        // Unfinished segments: (cumulative end time, program line, the
        // block's commanded speed in units/min: the feed the KFLOP is
        // executing once the segment reaches the front).
        let mut unfinished: VecDeque<(f64, usize, f64)> = VecDeque::new();
        let mut replies: VecDeque<oneshot::Receiver<Result<String, HardwareError>>> =
            VecDeque::new();
        let mut queued_t = 0.0;
        let mut done_t = 0.0;
        let mut executing = false;
        let mut segments = Vec::with_capacity(3);
        for (block, profile) in blocks.iter().zip(&profiles) {
            segments.clear();
            linear_segments(block, profile, |from, to, poly, t| {
                segments.push(self.linear_line(from, to, poly, t));
            });
            for (line, t) in segments.drain(..) {
                // Wait for room: segments and look-ahead time. Once full,
                // wait until a batch has finished: polling `ExecTime` for
                // every freed segment costs a console round trip per
                // segment, and the buffer holds far more than a poll period.
                let mut full = false;
                loop {
                    self.check_run(abort_gen, link_gen)?;
                    let (want_segments, want_s) = if full {
                        (refill, lookahead * (1.0 - 1.0 / 16.0))
                    } else {
                        (1, lookahead)
                    };
                    // `ExecTime` counts finished segments only: one segment
                    // longer than the look-ahead must not keep the next out
                    // of the buffer until it has finished (a stop).
                    let room = unfinished.len() + want_segments < capacity
                        && (queued_t - done_t < want_s || unfinished.len() < 2);
                    if room {
                        break;
                    }
                    if !executing {
                        self.start_exec(&mut executing).await?;
                        continue;
                    }
                    if full {
                        tokio::time::sleep(Duration::from_millis(1)).await;
                    }
                    full = true;
                    done_t = self.exec_time_restart(true).await?;
                    finish(&mut unfinished, done_t);
                    self.publish_progress(&unfinished, capacity);
                }
                replies.push_back(self.send(line).await?);
                *lines_sent += 1;
                queued_t += t;
                unfinished.push_back((queued_t, block.line, block.v_max * 60.0));
                while let Some(front) = replies.front_mut() {
                    match front.try_recv() {
                        Ok(result) => {
                            result?;
                            replies.pop_front();
                        }
                        Err(oneshot::error::TryRecvError::Empty) => break,
                        Err(oneshot::error::TryRecvError::Closed) => {
                            return Err(not_connected(DEVICE, "link lost during the program"))
                        }
                    }
                }
                if !executing && queued_t >= lookahead / 4.0 {
                    self.start_exec(&mut executing).await?;
                }
            }
        }
        {
            let mut stats = lock(&self.stats);
            stats.last_sent = Some(Instant::now());
            stats.lines_sent = *lines_sent;
        }
        if !executing {
            self.start_exec(&mut executing).await?;
        }
        for rx in replies {
            rx.await
                .map_err(|_| not_connected(DEVICE, "link lost during the program"))??;
        }
        // Drain: the run is over when the buffer has run out.
        loop {
            self.check_run(abort_gen, link_gen)?;
            if self.buffer_done().await? {
                break;
            }
            done_t = self.exec_time_restart(true).await?;
            finish(&mut unfinished, done_t);
            self.publish_progress(&unfinished, capacity);
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        self.check_run(abort_gen, link_gen)?;
        self.shared.status.send_modify(|s| s.buffer_fill = 0.0);
        Ok(())
    }

    async fn start_exec(&self, executing: &mut bool) -> Result<(), HardwareError> {
        self.cmd("ExecBuf").await?;
        *executing = true;
        lock(&self.stats).exec_started = Some(Instant::now());
        Ok(())
    }

    /// Seconds of finished segments; `ExecTime` is negative when the buffer
    /// ran dry (Cmd.htm), which only the magnitude matters for here.
    /// Seconds of finished segments. `ExecTime` is negative when the buffer
    /// ran dry and halted (Cmd.htm): the host fell behind. The motion has
    /// then stopped abruptly; it is counted, logged, and restarted with
    /// `ExecBuf` so the program is not left hanging.
    async fn exec_time_restart(&self, pending: bool) -> Result<f64, HardwareError> {
        let t = self.number("ExecTime").await?;
        if t < 0.0 && pending {
            tracing::warn!(
                "KFLOP coordinated-motion buffer starved at {:.3} s; restarting",
                -t
            );
            lock(&self.stats).starved += 1;
            self.cmd("ExecBuf").await?;
        }
        Ok(t.abs())
    }

    fn publish_progress(&self, unfinished: &VecDeque<(f64, usize, f64)>, capacity: usize) {
        let front = unfinished.front();
        let line = front.map(|(_, l, _)| *l as u64);
        let feed = front.map(|(_, _, f)| *f);
        let fill = unfinished.len() as f64 / capacity as f64;
        self.shared.status.send_modify(|s| {
            if line.is_some() {
                s.program_line = line;
            }
            s.feed_mm_per_min = feed.unwrap_or(0.0);
            s.buffer_fill = fill;
        });
    }

    fn linear_line(
        &self,
        from: mend_geometry::gcode::Position,
        to: mend_geometry::gcode::Position,
        poly: [f64; 4],
        t: f64,
    ) -> (String, f64) {
        let a = self.counts(&from);
        let b = self.counts(&to);
        let mut s = String::with_capacity(160);
        s.push_str("Linear");
        for v in a.iter().chain(&[0.0]).chain(b.iter()).chain(&[0.0]) {
            let _ = write!(s, " {v:.3}");
        }
        for v in poly {
            let _ = write!(s, " {v:e}");
        }
        let _ = write!(s, " {t:e}");
        (s, t)
    }

    /// `Move<N>` each axis to `target` and wait (homing and jog share it).
    async fn wait_axes_done(
        &self,
        axes: &[usize],
        abort_gen: u64,
        link_gen: u64,
    ) -> Result<(), HardwareError> {
        loop {
            self.check_run(abort_gen, link_gen)?;
            let mut all = true;
            for &n in axes {
                let v = self.number(&format!("CheckDone{n}")).await?;
                if v < 0.0 {
                    return Err(HardwareError::Alarm(format!(
                        "axis {n} disabled (CheckDone{n} = -1); check the drive, then home"
                    )));
                }
                all &= v >= 1.0;
            }
            if all {
                return Ok(());
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    async fn run(
        &self,
        program: &Program,
        actions: &dyn ActionHandler,
    ) -> Result<ProgramReport, HardwareError> {
        let _guard = self.run_lock.lock().await;
        let started = Instant::now();
        let prepared = prepare(program, self.settings())?;
        let abort_gen = self.abort_gen.load(Ordering::SeqCst);
        let link_gen = self.shared.link_gen.load(Ordering::SeqCst);
        self.check_run(abort_gen, link_gen)?;
        check_start(DEVICE, &prepared, &self.current_position().await?)?;
        *lock(&self.stats) = StreamStats::default();
        *lock(&self.fault) = None;
        self.set_mode(Mode::Program);
        let mut lines_sent = 0u64;
        let result = async {
            for step in &prepared.steps {
                match step {
                    Step::Run(blocks) => {
                        self.stream_run(blocks, abort_gen, link_gen, &mut lines_sent)
                            .await?
                    }
                    Step::Sync(event) => {
                        self.check_run(abort_gen, link_gen)?;
                        self.shared
                            .status
                            .send_modify(|s| s.program_line = Some(event.line() as u64));
                        self.sync_event(event, actions, &mut lines_sent, (abort_gen, link_gen))
                            .await?;
                        self.check_run(abort_gen, link_gen)?;
                    }
                }
            }
            Ok::<(), HardwareError>(())
        }
        .await;
        self.set_mode(Mode::Idle);
        self.shared.status.send_modify(|s| {
            s.program_line = None;
            s.buffer_fill = 0.0;
            s.feed_mm_per_min = 0.0;
        });
        result?;
        Ok(ProgramReport {
            lines_sent,
            moves: prepared.moves,
            elapsed_s: started.elapsed().as_secs_f64(),
        })
    }

    async fn sync_event(
        &self,
        event: &Event,
        actions: &dyn ActionHandler,
        lines_sent: &mut u64,
        (abort_gen, link_gen): (u64, u64),
    ) -> Result<(), HardwareError> {
        match event {
            Event::Action { code, p, line } => {
                actions
                    .act(DeviceAction {
                        code: *code,
                        p: *p,
                        line: *line,
                    })
                    .await
            }
            Event::Pause { optional, line } => {
                actions
                    .act(DeviceAction {
                        code: if *optional { 1 } else { 0 },
                        p: None,
                        line: *line,
                    })
                    .await
            }
            Event::ToolChange { tool, line } => {
                actions
                    .act(DeviceAction {
                        code: 6,
                        p: Some(*tool as f64),
                        line: *line,
                    })
                    .await
            }
            Event::Spindle { state, rpm, .. } => {
                let bit = self.settings().kflop_spindle_bit;
                let (cmd, rpm) = match state {
                    SpindleState::Off => (format!("ClearBit{bit}"), 0.0),
                    _ => (format!("SetBit{bit}"), *rpm),
                };
                self.cmd(&cmd).await?;
                *lines_sent += 1;
                self.shared.status.send_modify(|s| s.spindle_rpm = rpm);
                Ok(())
            }
            Event::Dwell { seconds, .. } => {
                // A segment that goes nowhere for the dwell time, as
                // KMotionCNC queues G4.
                let p = to_gpos(&self.current_position().await?);
                self.cmd("OpenBuf").await?;
                let (l, _) = self.linear_line(p, p, [0.0, 0.0, 0.0, 1.0], seconds.max(0.0));
                self.cmd(&l).await?;
                self.cmd("ExecBuf").await?;
                *lines_sent += 3;
                loop {
                    self.check_run(abort_gen, link_gen)?;
                    if self.buffer_done().await? {
                        return Ok(());
                    }
                    tokio::time::sleep(Duration::from_millis(2)).await;
                }
            }
            Event::ProgramEnd { .. } | Event::Coolant { .. } | Event::Move(_) => Ok(()),
        }
    }

    async fn current_position(&self) -> Result<AxesPosition, HardwareError> {
        let s = self.settings().clone();
        let mut v = [0.0; 5];
        for (n, slot) in v.iter_mut().enumerate() {
            let scale = if n < 3 {
                s.counts_per_mm
            } else {
                s.counts_per_deg
            };
            *slot = self.number(&format!("Pos{n}")).await? / scale;
        }
        Ok(AxesPosition {
            x: v[0],
            y: v[1],
            z: v[2],
            a: v[3],
            b: v[4],
        })
    }

    async fn feed_hold(&self) -> Result<(), HardwareError> {
        self.cmd("StopImmediate0").await.map(|_| ())
    }

    async fn resume(&self) -> Result<(), HardwareError> {
        self.cmd("StopImmediate1").await.map(|_| ())
    }

    async fn abort(&self) -> Result<(), HardwareError> {
        self.abort_gen.fetch_add(1, Ordering::SeqCst);
        self.set_mode(Mode::Idle);
        // Decelerate along the path first (positions stay true), then clear
        // the buffer; give up waiting for the stop after 2 s.
        self.cmd("StopImmediate0").await?;
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            let state = self.number("GetStopState").await?;
            if state == 0.0 || state >= 3.0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        self.cmd("StopImmediate2").await?;
        self.cmd("OpenBuf").await?;
        for n in 0..5 {
            // Independent moves (jog, homing) stop too.
            self.cmd(&format!("Jog{n}=0")).await?;
        }
        let thread = self.settings().kflop_home_thread;
        self.cmd(&format!("Kill{thread}")).await?;
        // The spindle stops with the motion: its output bit is cleared and
        // the status says 0 rpm (the KFLOP reports no spindle speed, so the
        // status holds what the driver last commanded).
        let bit = self.settings().kflop_spindle_bit;
        self.cmd(&format!("ClearBit{bit}")).await?;
        self.shared.status.send_modify(|s| {
            s.program_line = None;
            s.buffer_fill = 0.0;
            s.feed_mm_per_min = 0.0;
            s.spindle_rpm = 0.0;
        });
        Ok(())
    }

    async fn home(&self) -> Result<(), HardwareError> {
        let _guard = self.run_lock.lock().await;
        let abort_gen = self.abort_gen.load(Ordering::SeqCst);
        let link_gen = self.shared.link_gen.load(Ordering::SeqCst);
        self.check_link(abort_gen, link_gen)?;
        let thread = self.settings().kflop_home_thread;
        self.set_mode(Mode::Homing);
        let result = async {
            // Homing is how an operator recovers from a disabled axis:
            // enable the axes (Cmd.htm EnableAxisN), then run the program.
            for n in 0..5 {
                self.cmd(&format!("EnableAxis{n}")).await?;
            }
            self.cmd(&format!("Execute{thread}")).await?;
            loop {
                self.check_link(abort_gen, link_gen)?;
                if self.number(&format!("CheckThread{thread}")).await? < 1.0 {
                    return Ok(());
                }
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        }
        .await;
        self.set_mode(Mode::Idle);
        result
    }

    async fn jog(&self, axis: char, distance: f64, feed: f64) -> Result<(), HardwareError> {
        let n = match axis.to_ascii_uppercase() {
            'X' => 0,
            'Y' => 1,
            'Z' => 2,
            'A' => 3,
            'B' => 4,
            other => {
                return Err(HardwareError::Device {
                    device: DEVICE,
                    detail: format!("no axis {other:?} on this cell: jog X, Y, Z, A or B"),
                })
            }
        };
        if !(distance.is_finite() && feed.is_finite() && feed > 0.0) {
            return Err(HardwareError::Device {
                device: DEVICE,
                detail: format!(
                    "jog {axis} {distance} at F{feed}: need a finite distance and a positive feed"
                ),
            });
        }
        let _guard = self.run_lock.lock().await;
        let abort_gen = self.abort_gen.load(Ordering::SeqCst);
        let link_gen = self.shared.link_gen.load(Ordering::SeqCst);
        self.check_run(abort_gen, link_gen)?;
        let s = self.settings().clone();
        let (scale, accel) = if n < 3 {
            (s.counts_per_mm, s.accel_mm_per_s2)
        } else {
            (s.counts_per_deg, s.accel_deg_per_s2)
        };
        self.set_mode(Mode::Jog);
        let result = async {
            let here = self.number(&format!("Dest{n}")).await?;
            self.cmd(&format!("Vel{n}={}", feed / 60.0 * scale)).await?;
            self.cmd(&format!("Accel{n}={}", accel * scale)).await?;
            self.cmd(&format!("Move{n}={}", here + distance * scale))
                .await?;
            self.wait_axes_done(&[n], abort_gen, link_gen).await
        }
        .await;
        self.set_mode(Mode::Idle);
        result
    }
}

/// `Linear` segments and machine seconds of `prepared`'s motion as this
/// driver plans and sends it (one segment per profile phase); the board, and
/// the simulator, execute them in exactly that time when never starved.
pub fn planned_segments(prepared: &super::Prepared, settings: &MotionSettings) -> (u64, f64) {
    let mut segments = 0u64;
    let mut seconds = 0.0;
    for step in &prepared.steps {
        if let Step::Run(blocks) = step {
            let profiles = plan(blocks, settings.junction_deviation_mm);
            for (block, profile) in blocks.iter().zip(&profiles) {
                linear_segments(block, profile, |_, _, _, t| {
                    segments += 1;
                    seconds += t;
                });
            }
        }
    }
    (segments, seconds)
}

fn to_gpos(p: &AxesPosition) -> mend_geometry::gcode::Position {
    mend_geometry::gcode::Position::new(p.x, p.y, p.z, p.a, p.b)
}

fn finish(unfinished: &mut VecDeque<(f64, usize, f64)>, done_t: f64) {
    while let Some((end, ..)) = unfinished.front() {
        if *end <= done_t + 1e-9 {
            unfinished.pop_front();
        } else {
            break;
        }
    }
}

/// Splits a planned block into one `Linear` per profile phase:
/// `emit(from, to, [a, b, c, d], t)` with p(t) the fraction of that phase.
fn linear_segments(
    block: &Block,
    profile: &Profile,
    mut emit: impl FnMut(mend_geometry::gcode::Position, mend_geometry::gcode::Position, [f64; 4], f64),
) {
    let (d_acc, d_cruise, d_dec) = profile.phases();
    let (t_acc, t_cruise, t_dec) = profile.times();
    let l = block.length;
    let mut s0 = 0.0;
    let phases = [
        (d_acc, t_acc, profile.v_entry, profile.accel),
        (d_cruise, t_cruise, profile.v_cruise, 0.0),
        (d_dec, t_dec, profile.v_cruise, -profile.accel),
    ];
    for (d, t, v0, acc) in phases {
        if d <= 1e-9 || t <= 1e-12 {
            continue;
        }
        let from = block.at(s0 / l);
        let s1 = s0 + d;
        let to = block.at((s1 / l).min(1.0));
        // distance(t) = v0 t + acc t²/2, as a fraction of this phase.
        emit(from, to, [0.0, 0.5 * acc / d, v0 / d, 0.0], t);
        s0 = s1;
    }
}

fn parse_number(command: &str, reply: &str) -> Result<f64, HardwareError> {
    reply
        .trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| HardwareError::Protocol {
            device: DEVICE,
            detail: format!("{command} answered {reply:?}, not a number"),
        })
}

impl Motion for Kflop {
    fn status(&self) -> watch::Receiver<MotionStatus> {
        self.inner.shared.status.subscribe()
    }

    fn run_program<'a>(
        &'a self,
        program: &'a Program,
        actions: &'a dyn ActionHandler,
    ) -> BoxFuture<'a, Result<ProgramReport, HardwareError>> {
        Box::pin(self.inner.run(program, actions))
    }

    fn feed_hold(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.feed_hold())
    }

    fn resume(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.resume())
    }

    fn abort(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.abort())
    }

    fn home(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.home())
    }

    fn position(&self) -> BoxFuture<'_, Result<AxesPosition, HardwareError>> {
        Box::pin(self.inner.current_position())
    }

    fn jog(
        &self,
        axis: char,
        distance: f64,
        feed: f64,
    ) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.jog(axis, distance, feed))
    }
}

/// Polls position and state at `status_hz` and publishes them.
async fn poll_status(inner: Weak<Inner>) {
    let period = match inner.upgrade() {
        Some(i) => i.settings().status_period(),
        None => return,
    };
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let Some(inner) = inner.upgrade() else { return };
        if !inner.connected() {
            continue;
        }
        let s = inner.settings().clone();
        // Pipelined: all eight go out before the first reply is awaited.
        let mut rx = Vec::with_capacity(8);
        let mut failed = false;
        for cmd in [
            "Pos0",
            "Pos1",
            "Pos2",
            "Pos3",
            "Pos4",
            "GetStopState",
            "CheckDoneBuf",
        ] {
            match inner.send(cmd.to_owned()).await {
                Ok(r) => rx.push((cmd, r)),
                Err(_) => failed = true,
            }
        }
        if failed {
            continue;
        }
        let mut values = Vec::with_capacity(8);
        for (cmd, r) in rx {
            match r.await {
                Ok(Ok(reply)) => match parse_number(cmd, &reply) {
                    Ok(v) => values.push(v),
                    Err(e) => {
                        tracing::warn!("KFLOP status: {e}");
                        if *lock(&inner.mode) == Mode::Program {
                            *lock(&inner.fault) = Some(e);
                        }
                        break;
                    }
                },
                _ => break,
            }
        }
        if values.len() != 7 {
            continue;
        }
        let mode = *lock(&inner.mode);
        inner.shared.status.send_modify(|st| {
            if !st.connected {
                return;
            }
            st.position = AxesPosition {
                x: values[0] / s.counts_per_mm,
                y: values[1] / s.counts_per_mm,
                z: values[2] / s.counts_per_mm,
                a: values[3] / s.counts_per_deg,
                b: values[4] / s.counts_per_deg,
            };
            let stop = values[5];
            let done = values[6];
            st.state = if done < 0.0 {
                if st.alarm.is_none() {
                    st.alarm = Some("axis disabled (CheckDoneBuf = -1)".to_owned());
                }
                MotionState::Alarm
            } else if stop >= 1.0 {
                MotionState::Hold
            } else {
                match mode {
                    Mode::Homing => MotionState::Homing,
                    Mode::Jog => MotionState::Jog,
                    Mode::Program => MotionState::Running,
                    Mode::Idle if done < 1.0 => MotionState::Running,
                    Mode::Idle => MotionState::Idle,
                }
            };
            if st.state != MotionState::Alarm {
                st.alarm = None;
            }
        });
    }
}

/// Connects, serves the link until it is lost, waits, reconnects.
async fn supervise<T: Transport>(
    shared: Arc<Shared>,
    connector: Connector<T>,
    mut rx: mpsc::Receiver<Cmd>,
) {
    let timeout = Duration::from_millis(shared.settings.link_timeout_ms);
    let retry = Duration::from_millis(shared.settings.reconnect_ms);
    loop {
        let why = match tokio::time::timeout(4 * timeout, connector()).await {
            Ok(Ok(transport)) => match serve(&shared, transport, &mut rx, timeout).await {
                Served::Shutdown => return,
                Served::Lost(why) => why,
            },
            Ok(Err(e)) => e.to_string(),
            Err(_) => "connecting timed out".to_owned(),
        };
        shared.link_gen.fetch_add(1, Ordering::SeqCst);
        shared.status.send_modify(|s| *s = disconnected(s));
        tracing::warn!("KFLOP link down: {why}; retrying in {retry:?}");
        let until = tokio::time::Instant::now() + retry;
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(until) => break,
                cmd = rx.recv() => match cmd {
                    None => return,
                    Some(cmd) => { let _ = cmd.reply.send(Err(not_connected(DEVICE, why.clone()))); }
                },
            }
        }
    }
}

enum Served {
    Shutdown,
    Lost(String),
}

async fn serve<T: Transport>(
    shared: &Shared,
    transport: T,
    rx: &mut mpsc::Receiver<Cmd>,
    timeout: Duration,
) -> Served {
    let (mut rd, mut wr) = tokio::io::split(transport);
    let mut pending: VecDeque<Pending> = VecDeque::new();
    let mut partial: Vec<u8> = Vec::new();
    let mut buf = vec![0u8; 8192];
    let mut out: Vec<u8> = Vec::with_capacity(8192);
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Handshake: the board must answer `Version`, then the axes are mapped.
    let mut handshake: VecDeque<&str> = VecDeque::from(["Version", "DefineCS = 0 1 2 3 4 -1"]);
    let mut online = false;
    let lost = |pending: &mut VecDeque<Pending>, why: String| {
        for p in pending.drain(..) {
            let _ = p.reply.send(Err(not_connected(DEVICE, why.clone())));
        }
        Served::Lost(why)
    };
    // Internal handshake replies go to these.
    let mut hs_rx: Option<oneshot::Receiver<Result<String, HardwareError>>> = None;
    let hs_started = Instant::now();
    loop {
        if !online {
            if let Some(r) = hs_rx.as_mut() {
                match r.try_recv() {
                    Ok(Ok(_)) => hs_rx = None,
                    Ok(Err(e)) => return lost(&mut pending, format!("handshake failed: {e}")),
                    Err(oneshot::error::TryRecvError::Empty) => {}
                    Err(_) => return lost(&mut pending, "handshake failed".to_owned()),
                }
            }
            if hs_rx.is_none() {
                if let Some(cmd) = handshake.pop_front() {
                    let (reply, r) = oneshot::channel();
                    out.clear();
                    out.extend_from_slice(b"\x1b\x01");
                    out.extend_from_slice(cmd.as_bytes());
                    out.push(b'\r');
                    if let Err(e) = wr.write_all(&out).await {
                        return lost(&mut pending, e.to_string());
                    }
                    pending.push_back(Pending {
                        reply,
                        value: None,
                        error: None,
                        sent: Instant::now(),
                    });
                    hs_rx = Some(r);
                } else {
                    online = true;
                    shared.link_gen.fetch_add(1, Ordering::SeqCst);
                    shared.status.send_modify(|s| {
                        s.connected = true;
                        s.state = MotionState::Idle;
                        s.alarm = None;
                    });
                    tracing::info!("KFLOP connected");
                }
            }
        }
        tokio::select! {
            read = rd.read(&mut buf) => {
                let n = match read {
                    Ok(0) => return lost(&mut pending, "the device closed the link".to_owned()),
                    Ok(n) => n,
                    Err(e) => return lost(&mut pending, format!("read failed: {e}")),
                };
                for &byte in &buf[..n] {
                    if byte == b'\n' || byte == b'\r' {
                        if !partial.is_empty() {
                            on_line(&partial, &mut pending);
                            partial.clear();
                        }
                    } else {
                        partial.push(byte);
                        if partial.len() > 4096 {
                            return lost(&mut pending, "a reply line longer than 4 KiB: not a KFLOP console".to_owned());
                        }
                    }
                }
            }
            cmd = rx.recv(), if online && pending.len() < MAX_INFLIGHT => {
                let Some(cmd) = cmd else { return Served::Shutdown };
                out.clear();
                let push = |cmd: Cmd, out: &mut Vec<u8>, pending: &mut VecDeque<Pending>| {
                    out.extend_from_slice(b"\x1b\x01");
                    out.extend_from_slice(cmd.line.as_bytes());
                    out.push(b'\r');
                    pending.push_back(Pending { reply: cmd.reply, value: None, error: None, sent: Instant::now() });
                };
                push(cmd, &mut out, &mut pending);
                while pending.len() < MAX_INFLIGHT {
                    match rx.try_recv() {
                        Ok(cmd) => push(cmd, &mut out, &mut pending),
                        Err(_) => break,
                    }
                }
                if let Err(e) = wr.write_all(&out).await {
                    return lost(&mut pending, format!("write failed: {e}"));
                }
            }
            _ = tick.tick() => {
                if let Some(front) = pending.front() {
                    if front.sent.elapsed() > timeout {
                        return lost(&mut pending, format!("no reply within {} ms", timeout.as_millis()));
                    }
                }
                if !online && hs_started.elapsed() > 4 * timeout {
                    return lost(&mut pending, "no answer to Version".to_owned());
                }
            }
        }
    }
}

fn on_line(line: &[u8], pending: &mut VecDeque<Pending>) {
    if line.first() == Some(&0x1b) {
        // printf output of a user thread (PROTOCOLS.md): not a reply.
        let text = String::from_utf8_lossy(&line[1..]);
        tracing::info!("KFLOP console: {}", text.trim());
        return;
    }
    let text = String::from_utf8_lossy(line);
    let text = text.trim();
    if text.is_empty() {
        return;
    }
    let Some(front) = pending.front_mut() else {
        tracing::warn!("KFLOP sent {text:?} with no command outstanding");
        return;
    };
    if text == "Ready" {
        if let Some(p) = pending.pop_front() {
            let result = match p.error {
                Some(detail) => Err(HardwareError::Device {
                    device: DEVICE,
                    detail,
                }),
                None => Ok(p.value.unwrap_or_default()),
            };
            let _ = p.reply.send(result);
        }
    } else if text.starts_with("Error") {
        front.error = Some(text.to_owned());
    } else {
        front.value = Some(text.to_owned());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mend_geometry::gcode::{parse_program, GcodeConfig};

    #[test]
    fn planned_segments_run_the_path_at_the_feed() {
        // A gentle wave sampled every 0.1 mm in X: each segment is longer
        // than 0.1 mm, and the board runs the path itself at F3000.
        let mut text = String::from("G21 G90\nG1 F3000\n");
        for i in 1..=2000 {
            let x = i as f64 * 0.1;
            let y = 0.5 * (x / 20.0 * std::f64::consts::TAU).sin();
            text.push_str(&format!("X{x:.4} Y{y:.4}\n"));
        }
        let program = parse_program(&text, &GcodeConfig::default()).expect("parses");
        let s = MotionSettings::default();
        let prepared = crate::motion::prepare(&program, &s).expect("prepares");
        let blocks: Vec<Block> = prepared
            .steps
            .iter()
            .flat_map(|step| match step {
                Step::Run(blocks) => blocks.clone(),
                Step::Sync(_) => Vec::new(),
            })
            .collect();
        let path: f64 = blocks.iter().map(|b| b.length).sum();
        assert!(
            path > 200.0 * 1.005,
            "the wave makes the path longer: {path}"
        );
        let (segments, seconds) = planned_segments(&prepared, &s);
        // One segment per block, plus the ramp phases at both ends.
        assert!(
            segments >= blocks.len() as u64 && segments <= blocks.len() as u64 + 4,
            "{segments} segments for {} blocks",
            blocks.len()
        );
        // At 50 mm/s along the path; each ramp (v/a = 0.1 s at 500 mm/s²)
        // costs v/(2a) = 0.05 s over cruising.
        let want = path / 50.0 + 2.0 * 0.05;
        assert!((seconds - want).abs() < 0.01, "{seconds} s, want {want}");
    }
}
