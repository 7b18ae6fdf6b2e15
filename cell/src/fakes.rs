//! In-memory devices for tests of the cell and of what drives it: a motion
//! controller that records every call with its time and "moves" on the
//! test clock, and a scanner whose answer the test chooses. Neither speaks
//! a wire protocol; the simulators in `motion/`, `torch/` and `scanner/` do.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::FutureExt;
use mend_geometry::gcode::{Event, Program};
use tokio::sync::watch;

use crate::{
    ActionHandler, DeviceAction, HardwareError, Motion, MotionState, MotionStatus, ProgramReport,
    RawView, ScanRequest, Scanner, ScannerStatus,
};

/// A motion controller that records every call with its time and runs a
/// program event by event (each move takes `move_time`).
pub struct FakeMotion {
    pub status: watch::Sender<MotionStatus>,
    /// Wall-clock instant (strict order), test-clock instant, what.
    pub calls: Mutex<Vec<(std::time::Instant, tokio::time::Instant, String)>>,
    pub aborted: std::sync::atomic::AtomicBool,
    pub move_time: Duration,
}

impl FakeMotion {
    pub fn new() -> Arc<FakeMotion> {
        let (status, _) = watch::channel(MotionStatus {
            connected: true,
            state: MotionState::Idle,
            ..MotionStatus::default()
        });
        Arc::new(FakeMotion {
            status,
            calls: Mutex::default(),
            aborted: Default::default(),
            move_time: Duration::from_millis(20),
        })
    }

    pub fn record(&self, what: &str) {
        self.calls.lock().unwrap_or_else(|e| e.into_inner()).push((
            std::time::Instant::now(),
            tokio::time::Instant::now(),
            what.to_owned(),
        ));
    }

    pub fn first(&self, what: &str) -> Option<std::time::Instant> {
        self.calls
            .lock()
            .unwrap()
            .iter()
            .find(|(_, _, w)| w == what)
            .map(|(t, _, _)| *t)
    }

    /// Test-clock instant of the first `what`.
    pub fn first_on_test_clock(&self, what: &str) -> Option<tokio::time::Instant> {
        self.calls
            .lock()
            .unwrap()
            .iter()
            .find(|(_, _, w)| w == what)
            .map(|(_, t, _)| *t)
    }
}

impl Motion for FakeMotion {
    fn status(&self) -> watch::Receiver<MotionStatus> {
        self.status.subscribe()
    }

    fn run_program<'a>(
        &'a self,
        program: &'a Program,
        actions: &'a dyn ActionHandler,
    ) -> BoxFuture<'a, Result<ProgramReport, HardwareError>> {
        async move {
            use std::sync::atomic::Ordering;
            self.aborted.store(false, Ordering::SeqCst);
            self.record("run");
            self.status.send_modify(|s| s.state = MotionState::Running);
            let mut report = ProgramReport::default();
            for event in &program.events {
                if self.aborted.load(Ordering::SeqCst) {
                    return Err(HardwareError::Aborted);
                }
                match event {
                    Event::Move(m) => {
                        tokio::time::sleep(self.move_time).await;
                        self.status.send_modify(|s| {
                            s.position.x = m.end.x;
                            s.position.a = m.end.a;
                            s.position.b = m.end.b;
                            s.program_line = Some(m.line as u64);
                        });
                        report.moves += 1;
                    }
                    Event::Action { code, p, line } => {
                        actions
                            .act(DeviceAction {
                                code: *code,
                                p: *p,
                                line: *line,
                            })
                            .await?;
                    }
                    // As the KFLOP and grbl drivers hand a tool change over.
                    Event::ToolChange { tool, line } => {
                        actions
                            .act(DeviceAction {
                                code: 6,
                                p: Some(f64::from(*tool)),
                                line: *line,
                            })
                            .await?;
                    }
                    _ => {}
                }
            }
            self.status.send_modify(|s| s.state = MotionState::Idle);
            Ok(report)
        }
        .boxed()
    }

    fn feed_hold(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.record("feed_hold");
        async { Ok(()) }.boxed()
    }

    fn resume(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.record("resume");
        async { Ok(()) }.boxed()
    }

    fn abort(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        self.record("abort");
        self.aborted
            .store(true, std::sync::atomic::Ordering::SeqCst);
        async { Ok(()) }.boxed()
    }

    fn home(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        async { Ok(()) }.boxed()
    }

    fn jog(&self, _: char, _: f64, _: f64) -> BoxFuture<'_, Result<(), HardwareError>> {
        async { Ok(()) }.boxed()
    }
}

/// A scanner whose answer the test chooses.
pub struct FakeScanner {
    pub status: watch::Sender<ScannerStatus>,
    /// `Err` makes every scan fail with it.
    pub answer: Mutex<Result<(), HardwareError>>,
}

impl FakeScanner {
    /// A scanner reporting `status` that answers every scan with an empty view.
    pub fn new(status: watch::Sender<ScannerStatus>) -> FakeScanner {
        FakeScanner {
            status,
            answer: Mutex::new(Ok(())),
        }
    }
}

impl Scanner for FakeScanner {
    fn status(&self) -> watch::Receiver<ScannerStatus> {
        self.status.subscribe()
    }

    fn scan(&self, _: ScanRequest) -> BoxFuture<'_, Result<RawView, HardwareError>> {
        let answer = self
            .answer
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        async move {
            answer?;
            Ok(RawView {
                ply: b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec(),
                frame_info: serde_json::json!({"frame_index": 0}),
            })
        }
        .boxed()
    }
}
