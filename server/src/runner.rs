//! The runner: the only code that does job I/O. It applies an event through
//! [`step`], writes the transition (and the artifacts it produced) in one
//! database transaction, and only then carries out the actions: announce,
//! run a step through the [`StepExecutor`], cancel it, stop the hardware,
//! advance to the next step.
//!
//! Transitions are serialised by one lock, so the state a transition starts
//! from is the state in the database. A step's result carries the attempt
//! that started it; a result from a cancelled attempt is dropped.
//!
//! An e-stop stops the hardware before it waits for anything (the lock, the
//! database): it only bumps an in-memory e-stop count first. A step that was
//! running when an e-stop came in ends `aborted` by the e-stop, whichever
//! of the two reaches the lock first: the stopped program's failure (or a
//! geometry result that arrives just after) is not the job's outcome.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::future::BoxFuture;
use tokio::sync::{broadcast, Mutex};

use crate::artifacts::{ArtifactError, ArtifactStore};
use crate::events::CellEvent;
use crate::jobs::state::{step, Action, Event, Rejected, State, Step};
use crate::store::{ArtifactRecord, JobRecord, NewTransition, Store, StoreError, TransitionRecord};

/// A step executor for tests and dry runs; never in the daemon.
#[cfg(any(test, feature = "test-support"))]
pub mod scripted;

/// Why an event could not be applied.
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    /// The state machine refused the event; nothing changed.
    #[error(transparent)]
    Rejected(#[from] Rejected),
    #[error("no job with id {0}")]
    NoSuchJob(i64),
    #[error(transparent)]
    Store(StoreError),
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    /// Another job holds the cell (its part is clamped); nothing changed.
    #[error(
        "job {holder} holds the cell ({state}); finish or abort job {holder} before starting another"
    )]
    CellHeld { holder: i64, state: String },
}

impl From<StoreError> for RunnerError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NoSuchJob(id) => RunnerError::NoSuchJob(id),
            other => RunnerError::Store(other),
        }
    }
}

/// A file a step produced, not yet stored.
#[derive(Debug, Clone)]
pub struct NewArtifact {
    pub kind: String,
    pub name: String,
    pub bytes: Vec<u8>,
}

/// What a successful step hands back.
#[derive(Debug, Clone, Default)]
pub struct StepOutput {
    pub artifacts: Vec<NewArtifact>,
}

/// Why a step failed, in words for the operator.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct StepError(pub String);

/// Everything a step gets to work with.
#[derive(Clone)]
pub struct StepContext {
    pub job_id: i64,
    pub step: Step,
    pub parameters: serde_json::Value,
    /// The job's artifacts so far (the nominal STL first), to read inputs.
    pub inputs: Vec<ArtifactRecord>,
    pub artifacts: ArtifactStore,
    events: broadcast::Sender<CellEvent>,
}

impl StepContext {
    /// Reports progress (stage name, fraction 0–1) to subscribers.
    pub fn progress(&self, stage: &str, fraction: f64) {
        // No subscriber is not an error.
        let _ = self.events.send(CellEvent::StepProgress {
            job_id: self.job_id,
            step: self.step.to_string(),
            stage: stage.to_owned(),
            fraction: fraction.clamp(0.0, 1.0),
        });
    }
}

/// Runs steps. Geometry steps should run their pure code through
/// [`spawn_blocking_in_span`]; hardware steps talk to the drivers.
pub trait StepExecutor: Send + Sync + 'static {
    /// Runs one step to completion. Dropping the future cancels it.
    fn run(&self, ctx: StepContext) -> BoxFuture<'static, Result<StepOutput, StepError>>;
    /// Brings motion and the arc to a safe stop now.
    fn stop_hardware(&self) -> BoxFuture<'static, ()>;
    /// Feed hold of the running program (a paused hardware step). An
    /// executor without hardware to hold says so, and the runner stops the
    /// hardware instead.
    fn hold_hardware(&self) -> BoxFuture<'static, Result<(), String>> {
        Box::pin(async { Err("this executor cannot hold a program".to_owned()) })
    }
    /// Continues the held program.
    fn resume_hardware(&self) -> BoxFuture<'static, Result<(), String>> {
        Box::pin(async { Err("this executor cannot resume a held program".to_owned()) })
    }
}

/// Runs blocking work on tokio's blocking pool inside the caller's tracing span.
pub fn spawn_blocking_in_span<F, R>(f: F) -> tokio::task::JoinHandle<R>
where
    F: FnOnce() -> R + Send + 'static,
    R: Send + 'static,
{
    let span = tracing::Span::current();
    tokio::task::spawn_blocking(move || span.in_scope(f))
}

struct Running {
    attempt: u64,
    task: tokio::task::AbortHandle,
    /// [`EStops::count`] when the step started: a larger count now means an
    /// e-stop came in while it ran.
    estops_at_start: u64,
}

/// E-stops so far; kept apart from the transition lock so that an e-stop
/// never waits for a transition being written before the hardware stops.
#[derive(Default)]
struct EStops {
    count: u64,
    /// Who pressed the latest one.
    last_by: String,
    /// Jobs whose step ended after an e-stop and were aborted for it before
    /// the e-stop itself got to them: (the e-stop's count, job id).
    aborted_by_finish: Vec<(u64, i64)>,
}

struct Inner {
    store: Store,
    artifacts: ArtifactStore,
    executor: Arc<dyn StepExecutor>,
    events: broadcast::Sender<CellEvent>,
    /// Held while a transition is decided, written and its actions started.
    apply: Mutex<HashMap<i64, Running>>,
    next_attempt: AtomicU64,
    estops: std::sync::Mutex<EStops>,
}

/// Applies events to jobs. Cheap to clone.
#[derive(Clone)]
pub struct Runner {
    inner: Arc<Inner>,
}

/// Who did something, as written in `transitions.who`.
pub const RUNNER: &str = "runner";

/// `transitions.why` of an abort by the e-stop.
pub const ESTOP_WHY: &str = "e-stop";

impl Runner {
    pub fn new(
        store: Store,
        artifacts: ArtifactStore,
        executor: Arc<dyn StepExecutor>,
        events: broadcast::Sender<CellEvent>,
    ) -> Runner {
        Runner {
            inner: Arc::new(Inner {
                store,
                artifacts,
                executor,
                events,
                apply: Mutex::new(HashMap::new()),
                next_attempt: AtomicU64::new(1),
                estops: std::sync::Mutex::new(EStops::default()),
            }),
        }
    }

    pub fn store(&self) -> &Store {
        &self.inner.store
    }

    pub fn artifacts(&self) -> &ArtifactStore {
        &self.inner.artifacts
    }

    /// Announces an event to subscribers (nobody listening is fine).
    pub fn announce(&self, event: CellEvent) {
        let _ = self.inner.events.send(event);
    }

    /// Applies `event` to job `job_id` on behalf of `who`, persists the
    /// transition and carries out its actions. Returns the transition (the
    /// first, when the runner advanced by itself afterwards).
    pub async fn apply(
        &self,
        job_id: i64,
        event: Event,
        who: &str,
        why: &str,
    ) -> Result<TransitionRecord, RunnerError> {
        let mut running = self.inner.apply.lock().await;
        self.apply_locked(&mut running, job_id, event, who, why)
            .await
    }

    /// At start-up: every job that was in progress becomes `interrupted`
    /// (hardware stopped) and waits for an operator. Returns how many.
    pub async fn recover(&self) -> Result<usize, RunnerError> {
        let in_progress = self
            .inner
            .store
            .jobs_in(&[
                "running",
                "paused",
                "scanned",
                "aligned",
                "extracted",
                "prepared",
                "machined",
            ])
            .await?;
        let mut running = self.inner.apply.lock().await;
        for job in &in_progress {
            self.apply_locked(
                &mut running,
                job.id,
                Event::DaemonRestarted,
                "daemon",
                "the daemon stopped while the job was in progress; retry or abort",
            )
            .await?;
        }
        Ok(in_progress.len())
    }

    /// E-stop: hardware stops first, then every running job (and every job
    /// holding a program) is aborted by
    /// `who` ("e-stop"). Nothing waits before the hardware stop but an
    /// in-memory count: not the transition lock, not the database. A step
    /// that ends meanwhile (typically the stopped program failing) is
    /// recorded as this abort too, not as its own result (see
    /// [`Runner::finish_step`]).
    pub async fn estop(&self, who: &str) -> Result<Vec<i64>, RunnerError> {
        let this_estop = self.note_estop(who);
        self.inner.executor.stop_hardware().await;
        self.announce(CellEvent::EStop { by: who.to_owned() });
        // Under the lock from the read on: a job that starts after the read
        // cannot slip past the abort.
        let mut running = self.inner.apply.lock().await;
        // A held program is still loaded: its job is aborted too.
        let jobs = self
            .inner
            .store
            .jobs_in(&["running", "paused:scan", "paused:machine", "paused:print"])
            .await?;
        let mut aborted = Vec::new();
        for job in jobs {
            match self
                .apply_locked(&mut running, job.id, Event::Abort, who, ESTOP_WHY)
                .await
            {
                Ok(_) => aborted.push(job.id),
                Err(RunnerError::Rejected(_)) => {} // finished meanwhile
                Err(e) => return Err(e),
            }
        }
        // Jobs whose step reached the lock first and recorded this abort.
        if let Ok(mut e) = self.inner.estops.lock() {
            e.aborted_by_finish.retain(|&(n, id)| {
                if n == this_estop {
                    aborted.push(id);
                }
                n > this_estop
            });
        }
        aborted.sort_unstable();
        Ok(aborted)
    }

    /// Counts an e-stop by `who`; returns its number.
    fn note_estop(&self, who: &str) -> u64 {
        match self.inner.estops.lock() {
            Ok(mut e) => {
                e.count += 1;
                who.clone_into(&mut e.last_by);
                e.count
            }
            Err(_) => 0,
        }
    }

    /// The latest e-stop (its number and who pressed it), if it came after
    /// the e-stop count was `since`.
    fn estop_since(&self, since: u64) -> Option<(u64, String)> {
        let e = self.inner.estops.lock().ok()?;
        (e.count > since).then(|| (e.count, e.last_by.clone()))
    }

    fn estop_count(&self) -> u64 {
        self.inner.estops.lock().map(|e| e.count).unwrap_or(0)
    }

    /// Graceful stop: waits for the transition being written, cancels every
    /// running step and stops the hardware. The jobs stay `running` in the
    /// database and come back `interrupted` at the next start.
    pub async fn shutdown(&self) {
        let mut running = self.inner.apply.lock().await;
        let had_steps = !running.is_empty();
        for (_, r) in running.drain() {
            r.task.abort();
        }
        if had_steps {
            self.inner.executor.stop_hardware().await;
        }
    }

    /// Job ids with a step running now.
    pub async fn running_jobs(&self) -> Vec<i64> {
        let mut ids: Vec<i64> = self.inner.apply.lock().await.keys().copied().collect();
        ids.sort_unstable();
        ids
    }

    /// The one-job-at-a-time lease, derived from the stored states: a job
    /// may take the cell only when no other job holds it. Checked under the
    /// transition lock, so of many concurrent starts exactly one wins, and
    /// read from the database, so a job that holds the cell keeps it across
    /// a daemon restart (it comes back `interrupted`, still holding).
    async fn check_cell_free(&self, job_id: i64) -> Result<(), RunnerError> {
        let mut holding: Vec<&str> = State::all()
            .into_iter()
            .filter(|s| s.holds_cell())
            .map(State::name)
            .collect();
        holding.sort_unstable();
        holding.dedup();
        let holder = self
            .inner
            .store
            .jobs_in(&holding)
            .await?
            .into_iter()
            .find(|j| j.id != job_id && j.state.holds_cell());
        match holder {
            Some(j) => Err(RunnerError::CellHeld {
                holder: j.id,
                state: j.state.to_string(),
            }),
            None => Ok(()),
        }
    }

    async fn apply_locked(
        &self,
        running: &mut HashMap<i64, Running>,
        job_id: i64,
        event: Event,
        who: &str,
        why: &str,
    ) -> Result<TransitionRecord, RunnerError> {
        let mut queue = vec![(event, who.to_owned(), why.to_owned())];
        let mut first = None;
        while let Some((event, who, why)) = queue.pop() {
            let job = self
                .inner
                .store
                .job(job_id)
                .await?
                .ok_or(RunnerError::NoSuchJob(job_id))?;
            let (to, actions) = step(job.state, &event)?;
            if to.holds_cell() && !job.state.holds_cell() {
                self.check_cell_free(job_id).await?;
            }
            let (parameters, artifacts) = event_details(&event);
            let transition = self
                .inner
                .store
                .record_transition(
                    job_id,
                    job.state,
                    to,
                    &NewTransition {
                        event: event.name(),
                        who: &who,
                        why: &why,
                        parameters,
                        artifacts,
                    },
                )
                .await?;
            tracing::info!(job_id, from = %job.state, %to, event = event.name(), %who, "transition");
            for action in actions {
                match action {
                    Action::AnnounceEvent => self.announce(CellEvent::JobTransition {
                        job_id,
                        transition: transition.clone(),
                    }),
                    Action::StopHardware => self.inner.executor.stop_hardware().await,
                    // A hold or resume the cell refuses stops it safely
                    // instead; the held step then fails with the reason.
                    Action::HoldHardware => {
                        if let Err(e) = self.inner.executor.hold_hardware().await {
                            tracing::warn!(job_id, error = %e, "feed hold refused; stopping the cell");
                            self.inner.executor.stop_hardware().await;
                        }
                    }
                    Action::ResumeHardware => {
                        if let Err(e) = self.inner.executor.resume_hardware().await {
                            tracing::warn!(job_id, error = %e, "resume refused; stopping the cell");
                            self.inner.executor.stop_hardware().await;
                        }
                    }
                    Action::CancelStep => {
                        if let Some(r) = running.remove(&job_id) {
                            r.task.abort();
                        }
                    }
                    Action::RunStep(s) => self.spawn_step(running, &job, s).await?,
                    Action::Advance => {
                        queue.push((Event::Start, RUNNER.to_owned(), format!("{to}; continuing")))
                    }
                }
            }
            first.get_or_insert(transition);
        }
        first.ok_or(RunnerError::NoSuchJob(job_id))
    }

    async fn spawn_step(
        &self,
        running: &mut HashMap<i64, Running>,
        job: &JobRecord,
        s: Step,
    ) -> Result<(), RunnerError> {
        let attempt = self.inner.next_attempt.fetch_add(1, Ordering::SeqCst);
        let ctx = StepContext {
            job_id: job.id,
            step: s,
            parameters: job.parameters.clone(),
            inputs: self.inner.store.artifacts(job.id).await?,
            artifacts: self.inner.artifacts.clone(),
            events: self.inner.events.clone(),
        };
        // Read before the step starts: an e-stop from here on is one the
        // step ran into.
        let estops_at_start = self.estop_count();
        let future = self.inner.executor.run(ctx);
        let runner = self.clone();
        let job_id = job.id;
        let span = tracing::info_span!("step", job_id, step = %s, attempt);
        let task = tokio::spawn(tracing::Instrument::instrument(
            async move {
                let result = future.await;
                runner.finish_step(job_id, s, attempt, result).await;
            },
            span,
        ));
        if let Some(old) = running.insert(
            job_id,
            Running {
                attempt,
                task: task.abort_handle(),
                estops_at_start,
            },
        ) {
            old.task.abort();
        }
        Ok(())
    }

    /// Boxed: it ends in `apply_locked`, which may spawn the next step.
    fn finish_step(
        &self,
        job_id: i64,
        s: Step,
        attempt: u64,
        result: Result<StepOutput, StepError>,
    ) -> BoxFuture<'static, ()> {
        let runner = self.clone();
        Box::pin(async move { runner.finish_step_inner(job_id, s, attempt, result).await })
    }

    async fn finish_step_inner(
        &self,
        job_id: i64,
        s: Step,
        attempt: u64,
        result: Result<StepOutput, StepError>,
    ) {
        let event = match result {
            Ok(output) => {
                let mut refs = Vec::new();
                let mut failure = None;
                for a in output.artifacts {
                    match self
                        .inner
                        .artifacts
                        .put_async(a.kind, a.name, a.bytes)
                        .await
                    {
                        Ok(r) => refs.push(r),
                        Err(e) => {
                            failure = Some(format!(
                                "step {s} succeeded but its output could not be stored: {e}"
                            ));
                            break;
                        }
                    }
                }
                match failure {
                    Some(reason) => Event::StepFailed { reason },
                    None => Event::StepSucceeded { artifacts: refs },
                }
            }
            Err(e) => Event::StepFailed { reason: e.0 },
        };
        let mut running = self.inner.apply.lock().await;
        let Some(started) = running
            .get(&job_id)
            .filter(|r| r.attempt == attempt)
            .map(|r| r.estops_at_start)
        else {
            tracing::info!(job_id, %s, attempt, "dropping the result of a cancelled step");
            return;
        };
        running.remove(&job_id);
        let estop = self.estop_since(started);
        let (event, who, why) = match (&estop, event) {
            // The e-stop's abort is the outcome, even though this result
            // reached the lock before the e-stop did.
            (Some((_, by)), outcome) => {
                tracing::info!(job_id, %s, attempt, by = %by, result = outcome.name(),
                    "the step ended after an e-stop; recording the e-stop's abort");
                (Event::Abort, by.clone(), ESTOP_WHY.to_owned())
            }
            (None, Event::StepFailed { reason }) => {
                let why = reason.clone();
                (Event::StepFailed { reason }, RUNNER.to_owned(), why)
            }
            (None, event) => (event, RUNNER.to_owned(), format!("step {s} succeeded")),
        };
        match self
            .apply_locked(&mut running, job_id, event, &who, &why)
            .await
        {
            Ok(_) => {
                if let (Some((n, _)), Ok(mut e)) = (estop, self.inner.estops.lock()) {
                    e.aborted_by_finish.push((n, job_id));
                }
            }
            Err(e) => tracing::error!(job_id, %s, "cannot record the step's result: {e}"),
        }
    }
}

fn event_details(event: &Event) -> (serde_json::Value, &[crate::jobs::state::ArtifactRef]) {
    match event {
        Event::StepSucceeded { artifacts } => (serde_json::json!({}), artifacts.as_slice()),
        Event::StepFailed { reason } => (serde_json::json!({ "reason": reason }), &[]),
        Event::Approve { by } => (serde_json::json!({ "approved_by": by }), &[]),
        _ => (serde_json::json!({}), &[]),
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::scripted::{Script, ScriptedExecutor};
    use super::*;
    use crate::jobs::state::State;

    async fn runner_with(dir: &std::path::Path, executor: Arc<ScriptedExecutor>) -> Runner {
        let store = Store::open("", dir).await.unwrap();
        let artifacts = ArtifactStore::open(dir).unwrap();
        Runner::new(store, artifacts, executor, broadcast::channel(64).0)
    }

    async fn new_job(runner: &Runner) -> i64 {
        let nominal = runner
            .artifacts()
            .put_async(
                "nominal".into(),
                "nominal.stl".into(),
                b"solid t\n".to_vec(),
            )
            .await
            .unwrap();
        let (job, _) = runner
            .store()
            .create_job("j", &serde_json::json!({}), "test", &nominal)
            .await
            .unwrap();
        job.id
    }

    async fn state_of(runner: &Runner, id: i64) -> State {
        runner.store().job(id).await.unwrap().unwrap().state
    }

    async fn wait_for(runner: &Runner, id: i64, want: State) {
        let deadline = Instant::now() + Duration::from_secs(20);
        while state_of(runner, id).await != want {
            assert!(Instant::now() < deadline, "job {id} never reached {want}");
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }

    /// The race between an e-stop and the program it stops: the program
    /// fails at once, and its failure must not reach the transition lock
    /// before the e-stop's abort (which would make it `failed:machine`). Many rounds, on a
    /// multi-threaded runtime, so that both orders come up.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_estop_mid_program_always_ends_the_job_aborted_by_the_estop() {
        let dir = tempfile::tempdir().unwrap();
        let executor = Arc::new(ScriptedExecutor::new());
        executor.script(
            Step::Machine,
            Script::FailWhenStopped("machine: running mill.nc: the e-stop stopped motion".into()),
        );
        let runner = runner_with(dir.path(), executor.clone()).await;
        let rounds = 30;
        for round in 0..rounds {
            let id = new_job(&runner).await;
            runner.apply(id, Event::Start, "op", "go").await.unwrap();
            wait_for(&runner, id, State::AwaitingApproval(Step::Machine)).await;
            runner
                .apply(id, Event::Approve { by: "op".into() }, "op", "ok")
                .await
                .unwrap();
            assert_eq!(state_of(&runner, id).await, State::Running(Step::Machine));
            // Alternate between pressing at once and letting the step settle.
            if round % 2 == 1 {
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
            let aborted = runner.estop("token:line-lead").await.unwrap();
            // Let a late step result land, if one is coming.
            tokio::time::sleep(Duration::from_millis(20)).await;
            assert_eq!(
                state_of(&runner, id).await,
                State::Aborted,
                "round {round}: {:#?}",
                runner.store().transitions(id).await.unwrap()
            );
            let transitions = runner.store().transitions(id).await.unwrap();
            let last = transitions.last().unwrap();
            assert_eq!(
                (last.event.as_str(), last.who.as_str(), last.why.as_str()),
                ("abort", "token:line-lead", ESTOP_WHY),
                "round {round}"
            );
            assert!(
                transitions.iter().all(|t| t.event != "step_failed"),
                "round {round}: the stopped program's failure is not recorded: {transitions:#?}"
            );
            assert_eq!(
                aborted,
                [id],
                "round {round}: the e-stop reports the job it aborted"
            );
            assert!(runner.running_jobs().await.is_empty());
        }
    }

    /// The hardware stop does not wait for the transition lock (a
    /// transition being written, a slow database): the test holds the lock
    /// and the hardware still stops; the abort follows once it is free.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_estop_stops_the_hardware_without_waiting_for_the_database() {
        let dir = tempfile::tempdir().unwrap();
        let executor = Arc::new(ScriptedExecutor::new());
        executor.script(Step::Scan, Script::FailWhenStopped("scan stopped".into()));
        let runner = runner_with(dir.path(), executor.clone()).await;
        let id = new_job(&runner).await;
        runner.apply(id, Event::Start, "op", "go").await.unwrap();
        let stops_before = executor.hardware_stops();

        let held = runner.inner.apply.lock().await;
        let waited = Instant::now();
        let estop = tokio::spawn({
            let runner = runner.clone();
            async move {
                let pressed = Instant::now();
                (pressed, runner.estop("viewer").await)
            }
        });
        while executor.hardware_stops() == stops_before {
            assert!(
                waited.elapsed() < Duration::from_secs(5),
                "the hardware did not stop while a transition held the lock"
            );
            tokio::task::yield_now().await;
        }
        // The first stop (the abort's own stop comes once the lock is free).
        let stopped = executor.last_stop_at().unwrap();
        assert_eq!(state_of(&runner, id).await, State::Running(Step::Scan));
        drop(held);
        let (pressed, aborted) = estop.await.unwrap();
        assert_eq!(aborted.unwrap(), [id]);
        assert_eq!(state_of(&runner, id).await, State::Aborted);
        eprintln!(
            "e-stop to hardware stop: {:.1} µs with the transition lock held",
            stopped.saturating_duration_since(pressed).as_secs_f64() * 1e6
        );
    }

    /// A failure that has nothing to do with an e-stop is still recorded as
    /// the step's failure.
    #[tokio::test]
    async fn a_step_failure_without_an_estop_is_recorded_as_a_failure() {
        let dir = tempfile::tempdir().unwrap();
        let executor = Arc::new(ScriptedExecutor::new());
        executor.script(Step::Align, Script::Fail("no convergence".into()));
        let runner = runner_with(dir.path(), executor.clone()).await;
        // An e-stop before the job starts is not one its steps ran into.
        runner.estop("earlier").await.unwrap();
        let id = new_job(&runner).await;
        runner.apply(id, Event::Start, "op", "go").await.unwrap();
        wait_for(&runner, id, State::Failed(Step::Align)).await;
        let transitions = runner.store().transitions(id).await.unwrap();
        let last = transitions.last().unwrap();
        assert_eq!(
            (last.event.as_str(), last.who.as_str(), last.why.as_str()),
            ("step_failed", RUNNER, "no convergence")
        );
    }
}
