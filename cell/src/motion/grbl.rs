//! grbl driver (PROTOCOLS.md "grbl"; gnea/grbl doc/markdown/interface.md).
//!
//! Character-counting streaming: a line goes out only while the bytes of
//! unacknowledged lines (newline included) stay within the controller's
//! receive buffer (`grbl_rx_buffer`, 128 on grbl 1.1); every line answers
//! `ok` or `error:N`. Realtime bytes bypass the buffer: `?` status (polled at
//! `status_hz`), `!` feed hold, `~` cycle start, 0x18 soft reset. Pushes:
//! `<State|MPos:…|Bf:…|Ln:…|FS:…>` status, `ALARM:N`, `[MSG:…]`, the
//! `Grbl …` banner after a reset.
//!
//! Moves go out in machine coordinates (`G53` with each G0/G1, mm), each
//! line numbered with its program line so `Ln:` tells which line runs. A
//! run ends with `G4 P0`, which grbl answers only once the planner has
//! emptied: that is the "motion queue drained" point before a device action.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::future::BoxFuture;
use mend_geometry::gcode::{Event, Program, SpindleState};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot, watch};

use super::plan::Block;
use super::settings::MotionSettings;
use super::{check_start, disconnected, not_connected, prepare, Step, StreamStats};
use crate::transport::{Connector, Transport};
use crate::{
    ActionHandler, AxesPosition, DeviceAction, HardwareError, Motion, MotionState, MotionStatus,
    ProgramReport,
};

const DEVICE: &str = "grbl";

type Ack = oneshot::Sender<Result<(), HardwareError>>;

enum Req {
    Line {
        text: String,
        ack: Ack,
    },
    /// A run of lines with one answer (a program's moves and its closing
    /// `G4 P0`): the serving task refills the RX buffer from it on every
    /// `ok` by itself, with no round trip through the task that planned
    /// them.
    Batch {
        lines: Vec<String>,
        batch: Arc<BatchAck>,
    },
    Realtime(u8),
}

/// The one answer of a [`Req::Batch`]: `Ok` once grbl acknowledged its last
/// line, or the first `error:N` / link loss / reset, after which its unsent
/// lines are dropped.
struct BatchAck {
    ack: Mutex<Option<Ack>>,
    /// When the last line went to the transport.
    written_all: Mutex<Option<Instant>>,
}

impl BatchAck {
    fn new(ack: Ack) -> BatchAck {
        BatchAck {
            ack: Mutex::new(Some(ack)),
            written_all: Mutex::new(None),
        }
    }
}

/// Who waits for a line's `ok` / `error:N`.
enum Waiter {
    Line(Ack),
    Batch { batch: Arc<BatchAck>, last: bool },
}

impl Waiter {
    fn answer(self, result: Result<(), HardwareError>) {
        match self {
            Waiter::Line(ack) => {
                let _ = ack.send(result);
            }
            Waiter::Batch { batch, last } => {
                if last || result.is_err() {
                    if let Some(ack) = lock(&batch.ack).take() {
                        let _ = ack.send(result);
                    }
                }
            }
        }
    }

    /// A line of a batch that has answered already (an earlier line failed)
    /// or whose caller gave up (abort, alarm, link loss): not sent.
    fn dropped(&self) -> bool {
        match self {
            Waiter::Line(_) => false,
            Waiter::Batch { batch, .. } => lock(&batch.ack).as_ref().is_none_or(|a| a.is_closed()),
        }
    }

    fn written(&self, at: Instant) {
        if let Waiter::Batch { batch, last: true } = self {
            *lock(&batch.written_all) = Some(at);
        }
    }
}

struct Shared {
    settings: MotionSettings,
    status: watch::Sender<MotionStatus>,
    link_gen: AtomicU64,
}

struct Inner {
    shared: Arc<Shared>,
    tx: mpsc::Sender<Req>,
    abort_gen: AtomicU64,
    run_lock: tokio::sync::Mutex<()>,
    stats: Mutex<StreamStats>,
}

/// A grbl-class controller, real or simulated. Cheap to clone.
#[derive(Clone)]
pub struct Grbl {
    inner: Arc<Inner>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// grbl 1.1 error codes (doc/markdown/interface.md, "Grbl Response Messages").
fn error_text(code: u32) -> &'static str {
    match code {
        1 => "G-code words consist of a letter and a value; letter was not found",
        2 => "numeric value format is not valid or missing an expected value",
        3 => "grbl '$' system command was not recognized or supported",
        8 => "grbl '$' command cannot be used unless grbl is IDLE",
        9 => "G-code locked out during alarm or jog state",
        15 => "jog target exceeds machine travel",
        20 => "unsupported or invalid g-code command found in block",
        22 => "feed rate has not yet been set or is undefined",
        24 => "two G-code commands that both require the use of the XYZ axis words were detected in the block",
        _ => "see the grbl error table",
    }
}

/// grbl 1.1 alarm codes.
fn alarm_text(code: u32) -> String {
    let what = match code {
        1 => "hard limit triggered; position is likely lost, re-home",
        2 => "soft limit: motion target exceeds machine travel",
        3 => "reset while in motion; position is likely lost, re-home",
        4 => "probe fail: probe not in the expected initial state",
        5 => "probe fail: probe did not contact the workpiece",
        6 => "homing fail: reset during the homing cycle",
        7 => "homing fail: safety door opened during homing",
        8 => "homing fail: pull-off failed to clear the limit switch",
        9 => "homing fail: could not find the limit switch",
        _ => "see the grbl alarm table",
    };
    format!("ALARM:{code} ({what})")
}

impl Grbl {
    /// Starts the driver task (connect, serve, reconnect). Needs a tokio runtime.
    pub fn spawn<T: Transport>(
        settings: MotionSettings,
        connector: Connector<T>,
    ) -> Result<Grbl, HardwareError> {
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
        let (tx, rx) = mpsc::channel(256);
        tokio::spawn(supervise(shared.clone(), connector, rx));
        Ok(Grbl {
            inner: Arc::new(Inner {
                shared,
                tx,
                abort_gen: AtomicU64::new(0),
                run_lock: tokio::sync::Mutex::new(()),
                stats: Mutex::new(StreamStats::default()),
            }),
        })
    }

    pub fn stream_stats(&self) -> StreamStats {
        lock(&self.inner.stats).clone()
    }
}

impl Inner {
    async fn send_line(
        &self,
        text: String,
    ) -> Result<oneshot::Receiver<Result<(), HardwareError>>, HardwareError> {
        let (ack, rx) = oneshot::channel();
        self.tx
            .send(Req::Line { text, ack })
            .await
            .map_err(|_| not_connected(DEVICE, "driver stopped"))?;
        Ok(rx)
    }

    async fn line(&self, text: &str) -> Result<(), HardwareError> {
        let rx = self.send_line(text.to_owned()).await?;
        rx.await
            .map_err(|_| not_connected(DEVICE, "link lost while waiting for ok"))?
    }

    async fn realtime(&self, byte: u8) -> Result<(), HardwareError> {
        if !self.connected() {
            return Err(not_connected(DEVICE, "no link"));
        }
        self.tx
            .send(Req::Realtime(byte))
            .await
            .map_err(|_| not_connected(DEVICE, "driver stopped"))
    }

    fn connected(&self) -> bool {
        self.shared.status.borrow().connected
    }

    fn settings(&self) -> &MotionSettings {
        &self.shared.settings
    }

    fn check_run(&self, abort_gen: u64, link_gen: u64) -> Result<(), HardwareError> {
        if self.abort_gen.load(Ordering::SeqCst) != abort_gen {
            return Err(HardwareError::Aborted);
        }
        if self.shared.link_gen.load(Ordering::SeqCst) != link_gen || !self.connected() {
            return Err(not_connected(DEVICE, "link lost during the program"));
        }
        let st = self.shared.status.borrow();
        if st.state == MotionState::Alarm {
            return Err(HardwareError::Alarm(
                st.alarm.clone().unwrap_or_else(|| "ALARM".to_owned()),
            ));
        }
        Ok(())
    }

    /// Waits for an ack, failing early on abort, alarm or link loss.
    async fn wait_ack(
        &self,
        rx: oneshot::Receiver<Result<(), HardwareError>>,
        abort_gen: u64,
        link_gen: u64,
    ) -> Result<(), HardwareError> {
        let mut rx = rx;
        loop {
            tokio::select! {
                r = &mut rx => {
                    return r.map_err(|_| not_connected(DEVICE, "link lost while waiting for ok"))?;
                }
                _ = tokio::time::sleep(Duration::from_millis(5)) => self.check_run(abort_gen, link_gen)?,
            }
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
        let here = self.shared.status.borrow().position;
        check_start(DEVICE, &prepared, &here)?;
        *lock(&self.stats) = StreamStats::default();
        let mut lines_sent = 0u64;
        let gens = (abort_gen, link_gen);
        let result = async {
            self.line("G21G90G94").await?;
            lines_sent += 1;
            for step in &prepared.steps {
                match step {
                    Step::Run(blocks) => self.stream_run(blocks, gens, &mut lines_sent).await?,
                    Step::Sync(event) => {
                        self.check_run(abort_gen, link_gen)?;
                        self.sync_event(event, actions, gens, &mut lines_sent)
                            .await?;
                        self.check_run(abort_gen, link_gen)?;
                    }
                }
            }
            Ok::<(), HardwareError>(())
        }
        .await;
        self.shared.status.send_modify(|s| s.program_line = None);
        result?;
        Ok(ProgramReport {
            lines_sent,
            moves: prepared.moves,
            elapsed_s: started.elapsed().as_secs_f64(),
        })
    }

    async fn stream_run(
        &self,
        blocks: &[Block],
        (abort_gen, link_gen): (u64, u64),
        lines_sent: &mut u64,
    ) -> Result<(), HardwareError> {
        self.check_run(abort_gen, link_gen)?;
        let mut lines: Vec<String> = run_lines(blocks).collect();
        // G4 P0 is answered once the planner is empty: the run has finished.
        lines.push("G4P0".to_owned());
        let count = lines.len() as u64;
        let (ack, rx) = oneshot::channel();
        let batch = Arc::new(BatchAck::new(ack));
        self.tx
            .send(Req::Batch {
                lines,
                batch: batch.clone(),
            })
            .await
            .map_err(|_| not_connected(DEVICE, "driver stopped"))?;
        let result = self.wait_ack(rx, abort_gen, link_gen).await;
        *lines_sent += count;
        {
            let mut stats = lock(&self.stats);
            stats.last_sent = *lock(&batch.written_all);
            stats.lines_sent = *lines_sent;
        }
        result
    }

    async fn sync_event(
        &self,
        event: &Event,
        actions: &dyn ActionHandler,
        (abort_gen, link_gen): (u64, u64),
        lines_sent: &mut u64,
    ) -> Result<(), HardwareError> {
        self.shared
            .status
            .send_modify(|s| s.program_line = Some(event.line() as u64));
        let device_action = |code: u32, p: Option<f64>, line: usize| DeviceAction { code, p, line };
        match event {
            Event::Action { code, p, line } => actions.act(device_action(*code, *p, *line)).await,
            Event::Pause { optional, line } => {
                actions
                    .act(device_action(u32::from(*optional), None, *line))
                    .await
            }
            Event::ToolChange { tool, line } => {
                actions
                    .act(device_action(6, Some(f64::from(*tool)), *line))
                    .await
            }
            Event::Spindle { state, rpm, line } => {
                let text = match state {
                    SpindleState::Off => format!("N{line}M5"),
                    SpindleState::Clockwise => format!("N{line}M3S{rpm:.0}"),
                    SpindleState::CounterClockwise => format!("N{line}M4S{rpm:.0}"),
                };
                let rx = self.send_line(text).await?;
                *lines_sent += 1;
                self.wait_ack(rx, abort_gen, link_gen).await
            }
            Event::Dwell { seconds, line } => {
                let rx = self
                    .send_line(format!("N{line}G4P{:.3}", seconds.max(0.0)))
                    .await?;
                *lines_sent += 1;
                self.wait_ack(rx, abort_gen, link_gen).await
            }
            Event::ProgramEnd { .. } | Event::Coolant { .. } | Event::Move(_) => Ok(()),
        }
    }

    async fn wait_state(
        &self,
        done: impl Fn(&MotionStatus) -> bool,
        limit: Duration,
    ) -> Result<(), HardwareError> {
        let mut rx = self.shared.status.subscribe();
        let deadline = tokio::time::Instant::now() + limit;
        loop {
            {
                let st = rx.borrow_and_update();
                if !st.connected {
                    return Err(not_connected(DEVICE, "link lost"));
                }
                if done(&st) {
                    return Ok(());
                }
            }
            match tokio::time::timeout_at(deadline, rx.changed()).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => return Err(not_connected(DEVICE, "driver stopped")),
                Err(_) => {
                    return Err(HardwareError::Timeout {
                        device: DEVICE,
                        timeout_ms: limit.as_millis() as u64,
                    })
                }
            }
        }
    }

    async fn abort(&self) -> Result<(), HardwareError> {
        self.abort_gen.fetch_add(1, Ordering::SeqCst);
        // Hold first so the stop keeps position (a reset in motion loses
        // it: ALARM:3), then reset to flush the buffers.
        self.realtime(b'!').await?;
        let stopped = self
            .wait_state(
                |s| {
                    matches!(s.state, MotionState::Idle | MotionState::Alarm)
                        || (s.state == MotionState::Hold && s.feed_mm_per_min == 0.0)
                },
                Duration::from_secs(2),
            )
            .await;
        if let Err(e) = stopped {
            tracing::warn!("grbl abort: no stop seen before reset: {e}");
        }
        self.realtime(0x18).await?;
        self.wait_state(
            |s| matches!(s.state, MotionState::Idle | MotionState::Alarm),
            Duration::from_secs(2),
        )
        .await
    }

    async fn home(&self) -> Result<(), HardwareError> {
        let _guard = self.run_lock.lock().await;
        let gens = (
            self.abort_gen.load(Ordering::SeqCst),
            self.shared.link_gen.load(Ordering::SeqCst),
        );
        if !self.connected() {
            return Err(not_connected(DEVICE, "no link"));
        }
        let rx = self.send_line("$H".to_owned()).await?;
        // Homing may start from an alarm; only abort and link loss end it early.
        let mut rx = rx;
        loop {
            tokio::select! {
                r = &mut rx => return r.map_err(|_| not_connected(DEVICE, "link lost while homing"))?,
                _ = tokio::time::sleep(Duration::from_millis(5)) => {
                    if self.abort_gen.load(Ordering::SeqCst) != gens.0 { return Err(HardwareError::Aborted); }
                    if self.shared.link_gen.load(Ordering::SeqCst) != gens.1 { return Err(not_connected(DEVICE, "link lost while homing")); }
                }
            }
        }
    }

    async fn jog(&self, axis: char, distance: f64, feed: f64) -> Result<(), HardwareError> {
        let axis = axis.to_ascii_uppercase();
        if !"XYZAB".contains(axis) {
            return Err(HardwareError::Device {
                device: DEVICE,
                detail: format!("no axis {axis:?} on this cell: jog X, Y, Z, A or B"),
            });
        }
        if !(distance.is_finite() && feed.is_finite() && feed > 0.0) {
            return Err(HardwareError::Device {
                device: DEVICE,
                detail: format!(
                    "jog {axis} {distance} at F{feed}: need a finite distance and a positive feed"
                ),
            });
        }
        let _guard = self.run_lock.lock().await;
        self.line(&format!("$J=G91G21{axis}{distance:.3}F{feed:.1}"))
            .await?;
        // The ack comes when the jog is planned. Reports arrive in the order
        // grbl answered, so the first one after the ack shows the jog; wait
        // for it, then for Idle.
        let mut rx = self.shared.status.subscribe();
        rx.borrow_and_update();
        let fresh = tokio::time::timeout(Duration::from_secs(2), rx.changed()).await;
        if !matches!(fresh, Ok(Ok(()))) {
            return Err(HardwareError::Timeout {
                device: DEVICE,
                timeout_ms: 2000,
            });
        }
        self.wait_state(|s| s.state == MotionState::Idle, Duration::from_secs(3600))
            .await
    }
}

impl Motion for Grbl {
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
        Box::pin(self.inner.realtime(b'!'))
    }

    fn resume(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.realtime(b'~'))
    }

    fn abort(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.abort())
    }

    fn home(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.inner.home())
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

async fn supervise<T: Transport>(
    shared: Arc<Shared>,
    connector: Connector<T>,
    mut rx: mpsc::Receiver<Req>,
) {
    let timeout = Duration::from_millis(shared.settings.link_timeout_ms);
    let retry = Duration::from_millis(shared.settings.reconnect_ms);
    loop {
        let why = match tokio::time::timeout(4 * timeout, connector()).await {
            Ok(Ok(transport)) => match serve(&shared, transport, &mut rx, timeout).await {
                None => return,
                Some(why) => why,
            },
            Ok(Err(e)) => e.to_string(),
            Err(_) => "connecting timed out".to_owned(),
        };
        shared.link_gen.fetch_add(1, Ordering::SeqCst);
        shared.status.send_modify(|s| *s = disconnected(s));
        tracing::warn!("grbl link down: {why}; retrying in {retry:?}");
        let until = tokio::time::Instant::now() + retry;
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(until) => break,
                req = rx.recv() => match req {
                    None => return,
                    Some(Req::Line { ack, .. }) => { let _ = ack.send(Err(not_connected(DEVICE, why.clone()))); }
                    Some(Req::Batch { batch, .. }) => {
                        Waiter::Batch { batch, last: true }.answer(Err(not_connected(DEVICE, why.clone())));
                    }
                    Some(Req::Realtime(_)) => {}
                },
            }
        }
    }
}

/// Serves one link; `None` when the driver was dropped, else why the link died.
async fn serve<T: Transport>(
    shared: &Shared,
    transport: T,
    rx: &mut mpsc::Receiver<Req>,
    timeout: Duration,
) -> Option<String> {
    let rx_size = shared.settings.grbl_rx_buffer;
    let (mut rd, mut wr) = tokio::io::split(transport);
    let mut queue: VecDeque<(String, Waiter)> = VecDeque::new();
    let mut inflight: VecDeque<(usize, Waiter)> = VecDeque::new();
    let mut inflight_bytes = 0usize;
    let mut partial: Vec<u8> = Vec::new();
    let mut buf = vec![0u8; 8192];
    let mut out: Vec<u8> = Vec::with_capacity(1024);
    let mut poll = tokio::time::interval(shared.settings.status_period());
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut status_asked: Option<Instant> = None;
    let mut online = false;
    // After a reset (ours, or the one we send on an alarm) stale `ok` /
    // `error:N` for bytes already on the wire may still come: nothing is
    // sent and no ack is matched until grbl's banner says the RX buffer is
    // empty again.
    let mut resync = false;
    let started = Instant::now();
    let fail_all = |queue: &mut VecDeque<(String, Waiter)>,
                    inflight: &mut VecDeque<(usize, Waiter)>,
                    err: HardwareError| {
        for (_, waiter) in queue.drain(..) {
            waiter.answer(Err(err.clone()));
        }
        for (_, waiter) in inflight.drain(..) {
            waiter.answer(Err(err.clone()));
        }
    };
    // First contact: ask for a status report; the link is up when one comes.
    if wr.write_all(b"?").await.is_err() {
        return Some("write failed".to_owned());
    }
    status_asked = status_asked.or(Some(Instant::now()));
    loop {
        // Character counting: send what fits in the RX buffer.
        if online && !resync {
            out.clear();
            let mut written = 0;
            while let Some((text, waiter)) = queue.front() {
                if waiter.dropped() {
                    queue.pop_front();
                    continue;
                }
                let len = text.len() + 1;
                if inflight_bytes + len > rx_size && !inflight.is_empty() {
                    break;
                }
                let Some((text, waiter)) = queue.pop_front() else {
                    break;
                };
                out.extend_from_slice(text.as_bytes());
                out.push(b'\n');
                inflight_bytes += len;
                inflight.push_back((len, waiter));
                written += 1;
            }
            if !out.is_empty() {
                // Everything that fits goes out in one write: one wake-up
                // of the controller side per refill, not one per line.
                let result = wr.write_all(&out).await;
                let now = Instant::now();
                for (_, waiter) in inflight.iter().rev().take(written) {
                    waiter.written(now);
                }
                if let Err(e) = result {
                    let why = format!("write failed: {e}");
                    fail_all(
                        &mut queue,
                        &mut inflight,
                        not_connected(DEVICE, why.clone()),
                    );
                    return Some(why);
                }
            }
        }
        tokio::select! {
            read = rd.read(&mut buf) => {
                let n = match read {
                    Ok(0) => {
                        let why = "the device closed the link".to_owned();
                        fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                        return Some(why);
                    }
                    Ok(n) => n,
                    Err(e) => {
                        let why = format!("read failed: {e}");
                        fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                        return Some(why);
                    }
                };
                for &byte in &buf[..n] {
                    if byte != b'\n' && byte != b'\r' {
                        partial.push(byte);
                        if partial.len() > 1024 {
                            let why = "a line longer than 1 KiB: not a grbl controller".to_owned();
                            fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                            return Some(why);
                        }
                        continue;
                    }
                    if partial.is_empty() {
                        continue;
                    }
                    let line = String::from_utf8_lossy(&partial).trim().to_owned();
                    partial.clear();
                    if line == "ok" || line.starts_with("error:") {
                        if resync {
                            continue;
                        }
                        let Some((len, waiter)) = inflight.pop_front() else {
                            tracing::warn!("grbl sent {line:?} with no line outstanding");
                            continue;
                        };
                        inflight_bytes -= len;
                        let result = if line == "ok" {
                            Ok(())
                        } else {
                            let code = line[6..].trim().parse::<u32>().unwrap_or(0);
                            Err(HardwareError::Device {
                                device: DEVICE,
                                detail: format!("{line}: {}", error_text(code)),
                            })
                        };
                        waiter.answer(result);
                    } else if line.starts_with('<') {
                        match parse_status(&line) {
                            Some(report) => {
                                status_asked = None;
                                if !online {
                                    online = true;
                                    shared.link_gen.fetch_add(1, Ordering::SeqCst);
                                    tracing::info!("grbl connected");
                                }
                                let capacity = shared.settings.grbl_planner_blocks as f64;
                                shared.status.send_modify(|s| {
                                    s.connected = true;
                                    s.state = report.state;
                                    s.position = report.position;
                                    s.feed_mm_per_min = report.feed;
                                    s.spindle_rpm = report.rpm;
                                    if let Some(free) = report.planner_free {
                                        s.buffer_fill = (1.0 - free as f64 / capacity).clamp(0.0, 1.0);
                                    }
                                    if report.line.is_some_and(|l| l > 0) && s.state == MotionState::Running {
                                        s.program_line = report.line;
                                    }
                                    if report.state != MotionState::Alarm {
                                        s.alarm = None;
                                    } else if s.alarm.is_none() {
                                        s.alarm = Some("grbl is in alarm".to_owned());
                                    }
                                });
                            }
                            None => {
                                let why = format!("garbage status report {line:?}");
                                fail_all(&mut queue, &mut inflight, HardwareError::Protocol { device: DEVICE, detail: why.clone() });
                                tracing::warn!("grbl: {why}");
                            }
                        }
                    } else if let Some(code) = line.strip_prefix("ALARM:") {
                        let text = alarm_text(code.trim().parse().unwrap_or(0));
                        shared.status.send_modify(|s| {
                            s.state = MotionState::Alarm;
                            s.alarm = Some(text.clone());
                        });
                        // Everything buffered fails; a soft reset flushes what
                        // grbl still holds (it stays in alarm until homed).
                        inflight_bytes = 0;
                        fail_all(&mut queue, &mut inflight, HardwareError::Alarm(text));
                        resync = true;
                        if let Err(e) = wr.write_all(&[0x18]).await {
                            let why = format!("write failed: {e}");
                            fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                            return Some(why);
                        }
                    } else if line.starts_with("Grbl ") {
                        // Banner after a reset: the RX buffer was flushed.
                        // Lines queued meanwhile were never sent: they go now.
                        inflight_bytes = 0;
                        resync = false;
                        fail_all(&mut VecDeque::new(), &mut inflight, HardwareError::Aborted);
                    } else if line.starts_with('[') {
                        tracing::info!("grbl: {line}");
                    } else {
                        let why = format!("unexpected line {line:?}");
                        tracing::warn!("grbl: {why}");
                        fail_all(&mut queue, &mut inflight, HardwareError::Protocol { device: DEVICE, detail: why });
                        inflight_bytes = 0;
                    }
                }
            }
            // No gate on the queue's length: realtime bytes (hold, reset)
            // must always get through, and batches are one request each.
            req = rx.recv() => match req {
                None => return None,
                Some(Req::Line { text, ack }) => {
                    if online {
                        queue.push_back((text, Waiter::Line(ack)));
                    } else {
                        let _ = ack.send(Err(not_connected(DEVICE, "not connected yet")));
                    }
                }
                Some(Req::Batch { lines, batch }) => {
                    if online {
                        let last = lines.len().saturating_sub(1);
                        queue.extend(lines.into_iter().enumerate().map(|(i, text)| {
                            (text, Waiter::Batch { batch: batch.clone(), last: i == last })
                        }));
                    } else {
                        Waiter::Batch { batch, last: true }
                            .answer(Err(not_connected(DEVICE, "not connected yet")));
                    }
                }
                Some(Req::Realtime(byte)) => {
                    if byte == 0x18 {
                        // A reset flushes grbl's buffers: nothing sent will be acked.
                        inflight_bytes = 0;
                        resync = true;
                        fail_all(&mut queue, &mut inflight, HardwareError::Aborted);
                    }
                    if let Err(e) = wr.write_all(&[byte]).await {
                        let why = format!("write failed: {e}");
                        fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                        return Some(why);
                    }
                }
            },
            _ = poll.tick() => {
                if let Some(asked) = status_asked {
                    if asked.elapsed() > timeout {
                        let why = format!("no status report within {} ms", timeout.as_millis());
                        fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                        return Some(why);
                    }
                } else {
                    if let Err(e) = wr.write_all(b"?").await {
                        let why = format!("write failed: {e}");
                        fail_all(&mut queue, &mut inflight, not_connected(DEVICE, why.clone()));
                        return Some(why);
                    }
                    status_asked = Some(Instant::now());
                }
                if !online && started.elapsed() > 4 * timeout {
                    return Some("no answer to '?': not a grbl controller, or wrong baud rate".to_owned());
                }
            }
        }
    }
}

/// Turns a run of planned blocks into grbl lines, each as short as it can be
/// and still say the same: every byte is room the 128-byte RX buffer does
/// not have for the next line.
#[derive(Debug, Default)]
pub struct LineWriter {
    last: Option<[f64; 5]>,
    last_feed: Option<f64>,
    last_rapid: Option<bool>,
    /// Machine seconds of the blocks since the last line number.
    since_number_s: Option<f64>,
}

/// A line number (for `Ln:`, the line in execution) on every line would
/// cost ~7 of the RX buffer's 128 bytes per line; one every 50 ms of motion
/// still tells the dashboard (10 Hz) which line runs (the last number seen
/// is kept).
const NUMBER_EVERY_S: f64 = 0.05;

impl LineWriter {
    /// Appends the line for `block` (the next of the run) to `text`, no newline.
    pub fn line(&mut self, block: &Block, text: &mut String) {
        let end = [
            block.end.x,
            block.end.y,
            block.end.z,
            block.end.a,
            block.end.b,
        ];
        let block_s = block.length / block.v_max;
        if self
            .since_number_s
            .is_none_or(|s| s >= NUMBER_EVERY_S || block_s >= NUMBER_EVERY_S)
        {
            let _ = write!(text, "N{}", block.line.min(9_999_999));
            self.since_number_s = Some(0.0);
        }
        if let Some(s) = self.since_number_s.as_mut() {
            *s += block_s;
        }
        // Machine coordinates: the daemon resolved the work offsets itself.
        text.push_str("G53");
        // Motion mode is modal: name it only when it changes.
        let rapid = block.feed_per_min.is_none();
        if self.last_rapid != Some(rapid) {
            text.push_str(if rapid { "G0" } else { "G1" });
            self.last_rapid = Some(rapid);
        }
        let first = self.last.is_none();
        for (i, letter) in ['X', 'Y', 'Z', 'A', 'B'].iter().enumerate() {
            let changed = self.last.is_none_or(|l| (l[i] - end[i]).abs() > 5e-4);
            // X Y Z always on the first line; A and B only when they move.
            if changed && (i < 3 || !first || end[i] != 0.0) || (first && i < 3) {
                text.push(*letter);
                push_number(text, end[i]);
            }
        }
        if let Some(f) = block.feed_per_min {
            if self.last_feed != Some(f) {
                text.push('F');
                push_number(text, f);
                self.last_feed = Some(f);
            }
        }
        self.last = Some(end);
    }
}

/// The lines the driver sends for one run of blocks (without the `G4 P0`
/// that closes it).
pub fn run_lines(blocks: &[Block]) -> impl Iterator<Item = String> + '_ {
    let mut writer = LineWriter::default();
    blocks.iter().map(move |block| {
        let mut text = String::with_capacity(48);
        writer.line(block, &mut text);
        text
    })
}

/// Writes `v` with three decimals and no trailing zeros (`1.5`, `-0.25`, `3`).
fn push_number(text: &mut String, v: f64) {
    let start = text.len();
    let _ = write!(text, "{v:.3}");
    if text[start..].contains('.') {
        while text.ends_with('0') {
            text.pop();
        }
        if text.ends_with('.') {
            text.pop();
        }
    }
    if &text[start..] == "-0" {
        text.truncate(start);
        text.push('0');
    }
}

struct Report {
    state: MotionState,
    position: AxesPosition,
    feed: f64,
    rpm: f64,
    planner_free: Option<u32>,
    line: Option<u64>,
}

/// Parses `<Run|MPos:1.000,2.000,3.000|Bf:15,128|Ln:12|FS:500,0>`.
fn parse_status(line: &str) -> Option<Report> {
    let body = line.strip_prefix('<')?.strip_suffix('>')?;
    let mut fields = body.split('|');
    let state_word = fields.next()?;
    let state = match state_word.split(':').next()? {
        "Idle" | "Check" | "Sleep" => MotionState::Idle,
        "Run" => MotionState::Running,
        "Hold" | "Door" => MotionState::Hold,
        "Jog" => MotionState::Jog,
        "Home" => MotionState::Homing,
        "Alarm" => MotionState::Alarm,
        _ => return None,
    };
    let mut report = Report {
        state,
        position: AxesPosition::default(),
        feed: 0.0,
        rpm: 0.0,
        planner_free: None,
        line: None,
    };
    let mut have_pos = false;
    for field in fields {
        let (key, value) = field.split_once(':')?;
        let numbers: Option<Vec<f64>> = value.split(',').map(|v| v.parse::<f64>().ok()).collect();
        let numbers = numbers?;
        match key {
            "MPos" => {
                if numbers.len() < 3 {
                    return None;
                }
                let get = |i: usize| numbers.get(i).copied().unwrap_or(0.0);
                report.position = AxesPosition {
                    x: get(0),
                    y: get(1),
                    z: get(2),
                    a: get(3),
                    b: get(4),
                };
                have_pos = true;
            }
            "FS" => {
                report.feed = *numbers.first()?;
                report.rpm = numbers.get(1).copied().unwrap_or(0.0);
            }
            "F" => report.feed = *numbers.first()?,
            "Bf" => report.planner_free = numbers.first().map(|v| *v as u32),
            "Ln" => report.line = numbers.first().map(|v| *v as u64),
            _ => {}
        }
    }
    // `Hold:0` = stopped; report it with no feed so a waiter can tell.
    if state == MotionState::Hold && state_word == "Hold:0" {
        report.feed = 0.0;
    }
    have_pos.then_some(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_short() {
        for (v, want) in [
            (1.5, "1.5"),
            (-0.25, "-0.25"),
            (3.0, "3"),
            (-0.0001, "0"),
            (12.3456, "12.346"),
            (100.0, "100"),
        ] {
            let mut s = String::new();
            push_number(&mut s, v);
            assert_eq!(s, want);
        }
    }

    #[test]
    fn lines_say_what_changed_and_carry_a_number_every_50_ms() {
        let s = MotionSettings::default();
        let at = |i: usize| mend_geometry::gcode::Position::new(i as f64 * 0.1, 0.0, 0.0, 0.0, 0.0);
        // 0.1 mm at F3000: 2 ms a block.
        let mut blocks: Vec<Block> = (0..200)
            .map(|i| Block::new(at(i), at(i + 1), Some(3000.0), i + 1, &s).expect("moves"))
            .collect();
        // A long block (0.2 s) is numbered whatever came before it.
        let long_end = mend_geometry::gcode::Position::new(30.0, 0.0, 0.0, 0.0, 0.0);
        blocks.push(Block::new(at(200), long_end, Some(3000.0), 999, &s).expect("moves"));
        let lines: Vec<String> = run_lines(&blocks).collect();
        assert_eq!(lines[0], "N1G53G1X0.1Y0Z0F3000");
        assert_eq!(lines[1], "G53X0.2");
        assert_eq!(lines[200], "N999G53X30");
        let numbered: Vec<usize> = (0..200).filter(|&i| lines[i].starts_with('N')).collect();
        for pair in numbered.windows(2) {
            let gap_s = (pair[1] - pair[0]) as f64 * 0.002;
            assert!(
                (0.05 - 1e-9..=0.052 + 1e-9).contains(&gap_s),
                "numbered lines {pair:?}: {gap_s} s apart"
            );
        }
        assert!(numbered.len() >= 7, "{numbered:?}");
    }

    #[test]
    fn status_reports_parse_and_garbage_does_not() {
        let r =
            parse_status("<Run|MPos:1.000,-2.500,3.000,90.000,0.000|Bf:12,100|Ln:42|FS:600,1000>")
                .expect("parses");
        assert_eq!(r.state, MotionState::Running);
        assert_eq!(r.position.y, -2.5);
        assert_eq!(r.position.a, 90.0);
        assert_eq!(r.planner_free, Some(12));
        assert_eq!(r.line, Some(42));
        assert_eq!(r.rpm, 1000.0);
        assert_eq!(
            parse_status("<Hold:0|MPos:0,0,0|FS:50,0>").map(|r| r.feed),
            Some(0.0)
        );
        assert!(parse_status("<Run|MPos:1.0,zz,3>").is_none());
        assert!(parse_status("<Dance|MPos:0,0,0>").is_none());
        assert!(parse_status("Run|MPos:0,0,0").is_none());
    }
}
