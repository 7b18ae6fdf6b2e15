//! An executor for tests and dry runs: each step does what its script
//! says, and it counts what the runner asked of the hardware. Compiled only
//! for tests and with the `test-support` feature, never into the daemon.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::future::BoxFuture;
use tokio::sync::Semaphore;

use super::{NewArtifact, StepContext, StepError, StepExecutor, StepOutput};
use crate::jobs::state::Step;

/// What a [`ScriptedExecutor`] does for a step.
#[derive(Debug, Clone, PartialEq)]
pub enum Script {
    /// Succeed with one small JSON artifact `<step>.json`.
    Succeed,
    /// Fail with this reason.
    Fail(String),
    /// Wait until [`ScriptedExecutor::release`] is called for the step, then succeed.
    Block,
    /// Wait until the hardware is told to stop, then fail at once with this
    /// reason: what a program does when the cell's e-stop cuts it off.
    FailWhenStopped(String),
}

/// An executor for tests and dry runs: each step does what its script says.
#[derive(Default)]
pub struct ScriptedExecutor {
    scripts: std::sync::Mutex<HashMap<Step, Script>>,
    gates: std::sync::Mutex<HashMap<Step, Arc<Semaphore>>>,
    calls: std::sync::Mutex<Vec<Step>>,
    hardware_stops: AtomicU64,
    hardware_holds: AtomicU64,
    hardware_resumes: AtomicU64,
    /// The stop count, for steps that wait for a stop.
    stopped: tokio::sync::watch::Sender<u64>,
    last_stop_at: std::sync::Mutex<Option<std::time::Instant>>,
}

impl ScriptedExecutor {
    /// Every step succeeds unless scripted otherwise.
    pub fn new() -> ScriptedExecutor {
        ScriptedExecutor::default()
    }

    /// Sets what `step` does from now on.
    pub fn script(&self, step: Step, script: Script) {
        if let Ok(mut scripts) = self.scripts.lock() {
            scripts.insert(step, script);
        }
    }

    /// Lets one blocked run of `step` finish.
    pub fn release(&self, step: Step) {
        self.gate(step).add_permits(1);
    }

    /// Steps run so far, in order.
    pub fn calls(&self) -> Vec<Step> {
        self.calls.lock().map(|c| c.clone()).unwrap_or_default()
    }

    /// How often the hardware was told to stop.
    pub fn hardware_stops(&self) -> u64 {
        self.hardware_stops.load(Ordering::SeqCst)
    }

    /// How often the hardware was told to feed-hold, and to resume.
    pub fn hardware_holds_and_resumes(&self) -> (u64, u64) {
        (
            self.hardware_holds.load(Ordering::SeqCst),
            self.hardware_resumes.load(Ordering::SeqCst),
        )
    }

    /// When the hardware was last told to stop.
    pub fn last_stop_at(&self) -> Option<std::time::Instant> {
        self.last_stop_at.lock().ok().and_then(|t| *t)
    }

    fn gate(&self, step: Step) -> Arc<Semaphore> {
        match self.gates.lock() {
            Ok(mut gates) => gates
                .entry(step)
                .or_insert_with(|| Arc::new(Semaphore::new(0)))
                .clone(),
            Err(_) => Arc::new(Semaphore::new(0)),
        }
    }
}

impl StepExecutor for ScriptedExecutor {
    fn run(&self, ctx: StepContext) -> BoxFuture<'static, Result<StepOutput, StepError>> {
        let script = self
            .scripts
            .lock()
            .ok()
            .and_then(|s| s.get(&ctx.step).cloned())
            .unwrap_or(Script::Succeed);
        let attempt = match self.calls.lock() {
            Ok(mut calls) => {
                calls.push(ctx.step);
                calls.len()
            }
            Err(_) => 0,
        };
        let gate = self.gate(ctx.step);
        // Subscribed now: a stop after this call wakes the step.
        let mut stops = self.stopped.subscribe();
        Box::pin(async move {
            ctx.progress("started", 0.0);
            match script {
                Script::Fail(reason) => return Err(StepError(reason)),
                Script::FailWhenStopped(reason) => {
                    let _ = stops.changed().await;
                    return Err(StepError(reason));
                }
                Script::Block => {
                    let permit = gate
                        .acquire()
                        .await
                        .map_err(|_| StepError("scripted gate closed".into()))?;
                    permit.forget();
                }
                Script::Succeed => {}
            }
            ctx.progress("done", 1.0);
            let body = serde_json::json!({"job": ctx.job_id, "step": ctx.step, "attempt": attempt});
            Ok(StepOutput {
                artifacts: vec![NewArtifact {
                    kind: "report".into(),
                    name: format!("{}.json", ctx.step),
                    bytes: body.to_string().into_bytes(),
                }],
            })
        })
    }

    fn stop_hardware(&self) -> BoxFuture<'static, ()> {
        if let Ok(mut t) = self.last_stop_at.lock() {
            *t = Some(std::time::Instant::now());
        }
        let n = self.hardware_stops.fetch_add(1, Ordering::SeqCst) + 1;
        self.stopped.send_replace(n);
        Box::pin(async {})
    }

    fn hold_hardware(&self) -> BoxFuture<'static, Result<(), String>> {
        self.hardware_holds.fetch_add(1, Ordering::SeqCst);
        Box::pin(async { Ok(()) })
    }

    fn resume_hardware(&self) -> BoxFuture<'static, Result<(), String>> {
        self.hardware_resumes.fetch_add(1, Ordering::SeqCst);
        Box::pin(async { Ok(()) })
    }
}
