//! The repair job as a pure state machine: [`step`] maps a state and an event
//! to the next state and the actions the runner must carry out. No I/O, no
//! clock: the runner ([`super::runner`]) persists the transition, then runs the
//! actions.
//!
//! ```text
//! created ─start─► running:scan ─ok─► scanned ─start─► running:align ─ok─► aligned
//!   ─start─► running:extract ─ok─► extracted ─start─► running:prepare ─ok─► prepared
//!   ─start─► awaiting_approval:machine ─approve─► running:machine ─ok─► machined
//!   ─start─► awaiting_approval:print ─approve─► running:print ─ok─► printed
//! ```
//!
//! After a step succeeds the runner continues by itself ([`Action::Advance`]
//! applies `Start` as "runner") up to the next operator gate. Pause, abort,
//! failure and a daemon restart leave the main line; a restart never resumes
//! a step by itself.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// One unit of work of the pipeline. Scan, machine and print move hardware;
/// align, extract and prepare are pure geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Step {
    Scan,
    Align,
    Extract,
    Prepare,
    Machine,
    Print,
}

impl Step {
    /// Every step in pipeline order.
    pub const ALL: [Step; 6] = [
        Step::Scan,
        Step::Align,
        Step::Extract,
        Step::Prepare,
        Step::Machine,
        Step::Print,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Step::Scan => "scan",
            Step::Align => "align",
            Step::Extract => "extract",
            Step::Prepare => "prepare",
            Step::Machine => "machine",
            Step::Print => "print",
        }
    }

    /// Whether the step moves the table, the gantry or the torch.
    pub fn moves_hardware(self) -> bool {
        matches!(self, Step::Scan | Step::Machine | Step::Print)
    }

    /// Whether an operator must approve before the step runs.
    pub fn needs_approval(self) -> bool {
        matches!(self, Step::Machine | Step::Print)
    }

    /// The milestone reached when the step succeeds.
    fn milestone(self) -> State {
        match self {
            Step::Scan => State::Scanned,
            Step::Align => State::Aligned,
            Step::Extract => State::Extracted,
            Step::Prepare => State::Prepared,
            Step::Machine => State::Machined,
            Step::Print => State::Printed,
        }
    }
}

impl FromStr for Step {
    type Err = ParseStateError;
    fn from_str(s: &str) -> Result<Step, ParseStateError> {
        Step::ALL
            .into_iter()
            .find(|step| step.as_str() == s)
            .ok_or_else(|| ParseStateError(s.to_owned()))
    }
}

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where a job stands. Written as `name` or `name:step` (see [`State::name`]
/// and `Display`), which is how the database and the API spell it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum State {
    /// Uploaded, not started.
    Created,
    /// The step is running (hardware moving or geometry computing).
    Running(Step),
    Scanned,
    Aligned,
    Extracted,
    Prepared,
    Machined,
    /// Done: the part is repaired.
    Printed,
    /// Waits for an operator to approve the step (machine or print).
    AwaitingApproval(Step),
    /// An operator paused the job while the step ran; resume re-runs it.
    Paused(Step),
    /// The step failed; retry re-runs it.
    Failed(Step),
    /// An operator aborted the job. Final.
    Aborted,
    /// The daemon stopped while the job was in progress (the step was
    /// running or about to). Waits for an operator: retry or abort.
    Interrupted(Step),
}

impl State {
    /// The state's name without its step: `running`, `paused`, `scanned` …
    pub fn name(self) -> &'static str {
        match self {
            State::Created => "created",
            State::Running(_) => "running",
            State::Scanned => "scanned",
            State::Aligned => "aligned",
            State::Extracted => "extracted",
            State::Prepared => "prepared",
            State::Machined => "machined",
            State::Printed => "printed",
            State::AwaitingApproval(_) => "awaiting_approval",
            State::Paused(_) => "paused",
            State::Failed(_) => "failed",
            State::Aborted => "aborted",
            State::Interrupted(_) => "interrupted",
        }
    }

    /// The step the state refers to, if any.
    pub fn step(self) -> Option<Step> {
        match self {
            State::Running(s)
            | State::AwaitingApproval(s)
            | State::Paused(s)
            | State::Failed(s)
            | State::Interrupted(s) => Some(s),
            _ => None,
        }
    }

    /// Whether nothing can happen to the job any more.
    pub fn is_final(self) -> bool {
        matches!(self, State::Printed | State::Aborted)
    }

    /// Whether a job in this state holds the cell. The cell is one physical
    /// resource and the part stays clamped from the first scan to the job's
    /// end: gates, pauses, failures (a retry re-runs the step on the same
    /// part) and interruptions by a daemon restart all hold it, until the
    /// job is printed or aborted.
    pub fn holds_cell(self) -> bool {
        !matches!(self, State::Created) && !self.is_final()
    }

    /// Every state, for exhaustive tests and documentation.
    pub fn all() -> Vec<State> {
        let mut all = vec![
            State::Created,
            State::Scanned,
            State::Aligned,
            State::Extracted,
            State::Prepared,
            State::Machined,
            State::Printed,
            State::Aborted,
        ];
        for s in Step::ALL {
            all.extend([
                State::Running(s),
                State::Paused(s),
                State::Failed(s),
                State::Interrupted(s),
            ]);
        }
        all.extend([
            State::AwaitingApproval(Step::Machine),
            State::AwaitingApproval(Step::Print),
        ]);
        all
    }
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.step() {
            Some(step) => write!(f, "{}:{step}", self.name()),
            None => f.write_str(self.name()),
        }
    }
}

/// A state name that is not one of [`State::all`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a job state; expected e.g. created, running:scan, awaiting_approval:machine, printed")]
pub struct ParseStateError(pub String);

impl FromStr for State {
    type Err = ParseStateError;
    fn from_str(s: &str) -> Result<State, ParseStateError> {
        State::all()
            .into_iter()
            .find(|state| state.to_string() == s)
            .ok_or_else(|| ParseStateError(s.to_owned()))
    }
}

/// A reference to an artifact a step produced (the blob is already on disk).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArtifactRef {
    /// What it is: `scan`, `merged_scan`, `damage`, `volume`, `gcode`, `report` …
    pub kind: String,
    /// File name shown to users (validated: no path separators).
    pub name: String,
    /// sha256 of the content, lowercase hex.
    pub sha256: String,
    pub size: u64,
    pub content_type: String,
}

/// Something that happened to a job.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Start,
    StepSucceeded { artifacts: Vec<ArtifactRef> },
    StepFailed { reason: String },
    Approve { by: String },
    Pause,
    Resume,
    Abort,
    Retry,
    DaemonRestarted,
}

impl Event {
    /// The event's name as stored in `transitions.event`.
    pub fn name(&self) -> &'static str {
        match self {
            Event::Start => "start",
            Event::StepSucceeded { .. } => "step_succeeded",
            Event::StepFailed { .. } => "step_failed",
            Event::Approve { .. } => "approve",
            Event::Pause => "pause",
            Event::Resume => "resume",
            Event::Abort => "abort",
            Event::Retry => "retry",
            Event::DaemonRestarted => "daemon_restarted",
        }
    }
}

/// What the runner must do after it has persisted a transition, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Run the step (hand it to the executor).
    RunStep(Step),
    /// Stop the running step's task; its late result is ignored.
    CancelStep,
    /// Bring motion and the arc to a safe stop (through the hardware stop path).
    StopHardware,
    /// Feed hold: motion decelerates to a stop and the arc goes out; the
    /// step's program stays loaded, its task keeps waiting.
    HoldHardware,
    /// Continue the held program where it stopped.
    ResumeHardware,
    /// Continue the pipeline: apply `Start` as the runner.
    Advance,
    /// Announce the transition to subscribers (after it is persisted).
    AnnounceEvent,
}

/// The event is not allowed in this state. Nothing changes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot {event} a job that is {state}: {hint}")]
pub struct Rejected {
    pub state: State,
    pub event: &'static str,
    pub hint: &'static str,
}

/// The transition function. Pure: same inputs, same outputs.
pub fn step(state: State, event: &Event) -> Result<(State, Vec<Action>), Rejected> {
    use Action::*;
    let reject = |hint: &'static str| Rejected {
        state,
        event: event.name(),
        hint,
    };
    // Stopping a running step: hardware first, then the task.
    let stop = |s: Step| -> Vec<Action> {
        let mut actions = Vec::new();
        if s.moves_hardware() {
            actions.push(StopHardware);
        }
        actions.extend([CancelStep, AnnounceEvent]);
        actions
    };
    let run = |s: Step| (State::Running(s), vec![RunStep(s), AnnounceEvent]);
    // Re-running a hardware step that has an operator gate goes back through it.
    let rerun = |s: Step| {
        if s.needs_approval() {
            (State::AwaitingApproval(s), vec![AnnounceEvent])
        } else {
            run(s)
        }
    };
    let next_of = |s: State| match s {
        State::Created => Some(Step::Scan),
        State::Scanned => Some(Step::Align),
        State::Aligned => Some(Step::Extract),
        State::Extracted => Some(Step::Prepare),
        State::Prepared => Some(Step::Machine),
        State::Machined => Some(Step::Print),
        _ => None,
    };

    match (state, event) {
        (_, Event::Abort) if state.is_final() => Err(reject("the job is finished")),
        (State::Running(s), Event::Abort) => Ok((State::Aborted, stop(s))),
        // A held program is still loaded: abort stops it for good.
        (State::Paused(s), Event::Abort) if s.moves_hardware() => Ok((
            State::Aborted,
            vec![StopHardware, CancelStep, AnnounceEvent],
        )),
        (_, Event::Abort) => Ok((State::Aborted, vec![AnnounceEvent])),

        (State::Running(s), Event::StepSucceeded { .. }) => {
            let milestone = s.milestone();
            let mut actions = vec![AnnounceEvent];
            if !milestone.is_final() {
                actions.push(Advance);
            }
            Ok((milestone, actions))
        }
        (State::Running(s), Event::StepFailed { .. }) => {
            let mut actions = Vec::new();
            if s.moves_hardware() {
                actions.push(StopHardware);
            }
            actions.push(AnnounceEvent);
            Ok((State::Failed(s), actions))
        }
        // A held step can still end: its program had finished when the
        // hold came, or a fault stopped it. The pause holds the job at the
        // milestone (no advance).
        (State::Paused(s), Event::StepSucceeded { .. }) if s.moves_hardware() => {
            Ok((s.milestone(), vec![AnnounceEvent]))
        }
        (State::Paused(s), Event::StepFailed { .. }) if s.moves_hardware() => {
            Ok((State::Failed(s), vec![StopHardware, AnnounceEvent]))
        }
        (_, Event::StepSucceeded { .. } | Event::StepFailed { .. }) => Err(reject(
            "no step is running (a late result of a stopped step is ignored)",
        )),

        // Pausing a step that moves the cell is a feed hold, and resuming
        // continues the program: re-running a deposition from its start
        // would deposit its layers twice. Geometry steps are cancelled and
        // run again.
        (State::Running(s), Event::Pause) if s.moves_hardware() => {
            Ok((State::Paused(s), vec![HoldHardware, AnnounceEvent]))
        }
        (State::Running(s), Event::Pause) => Ok((State::Paused(s), stop(s))),
        (_, Event::Pause) => Err(reject("only a running job can be paused")),
        (State::Paused(s), Event::Resume) if s.moves_hardware() => {
            Ok((State::Running(s), vec![ResumeHardware, AnnounceEvent]))
        }
        (State::Paused(s), Event::Resume) => Ok(run(s)),
        (_, Event::Resume) => Err(reject("only a paused job can be resumed")),

        (State::AwaitingApproval(s), Event::Approve { .. }) => Ok(run(s)),
        (_, Event::Approve { .. }) => Err(reject("nothing is waiting for approval")),

        (State::Failed(s) | State::Interrupted(s), Event::Retry) => Ok(rerun(s)),
        (_, Event::Retry) => Err(reject("only a failed or interrupted job can be retried")),

        (State::Running(s), Event::DaemonRestarted) => {
            let mut actions = Vec::new();
            if s.moves_hardware() {
                actions.push(StopHardware);
            }
            actions.push(AnnounceEvent);
            Ok((State::Interrupted(s), actions))
        }
        // After a restart nothing resumes by itself: a held program is gone
        // with the daemon, a paused geometry step waits for a retry.
        (State::Paused(s), Event::DaemonRestarted) => {
            let mut actions = Vec::new();
            if s.moves_hardware() {
                actions.push(StopHardware);
            }
            actions.push(AnnounceEvent);
            Ok((State::Interrupted(s), actions))
        }
        (State::Created, Event::DaemonRestarted) => Err(reject("the job has not started")),
        (_, Event::DaemonRestarted) => match next_of(state) {
            Some(s) => Ok((State::Interrupted(s), vec![AnnounceEvent])),
            None => Err(reject("the job was not in progress")),
        },

        (State::Created, Event::Start) => Ok(run(Step::Scan)),
        (_, Event::Start) => match next_of(state) {
            Some(s) => Ok(rerun(s)),
            None => Err(reject(
                "start applies to a created job (use resume, approve or retry)",
            )),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_holds_the_cell_from_its_first_scan_to_printed_or_aborted() {
        for state in State::all() {
            let free = matches!(state, State::Created | State::Printed | State::Aborted);
            assert_eq!(state.holds_cell(), !free, "{state}");
        }
        // A start is the only way onto the cell: every event from a state
        // that does not hold it either leaves it free or is a start.
        let (to, _) = step(State::Created, &Event::Start).unwrap();
        assert!(to.holds_cell());
    }

    fn event_by_name(name: &str) -> Event {
        match name {
            "start" => Event::Start,
            "ok" => Event::StepSucceeded { artifacts: vec![] },
            "fail" => Event::StepFailed { reason: "x".into() },
            "approve" => Event::Approve { by: "op".into() },
            "pause" => Event::Pause,
            "resume" => Event::Resume,
            "abort" => Event::Abort,
            "retry" => Event::Retry,
            "restart" => Event::DaemonRestarted,
            other => panic!("unknown event {other} in the table"),
        }
    }

    const EVENTS: [&str; 9] = [
        "start", "ok", "fail", "approve", "pause", "resume", "abort", "retry", "restart",
    ];

    /// Every accepted (state, event) pair: resulting state and actions
    /// (run:S = RunStep, cancel, stop = StopHardware, hold = HoldHardware,
    /// continue = ResumeHardware, advance, announce).
    /// Every pair not listed here must be rejected.
    const ACCEPTED: &str = "
        created                   start   running:scan              run:scan announce
        created                   abort   aborted                   announce
        scanned                   start   running:align             run:align announce
        scanned                   abort   aborted                   announce
        scanned                   restart interrupted:align         announce
        aligned                   start   running:extract           run:extract announce
        aligned                   abort   aborted                   announce
        aligned                   restart interrupted:extract       announce
        extracted                 start   running:prepare           run:prepare announce
        extracted                 abort   aborted                   announce
        extracted                 restart interrupted:prepare       announce
        prepared                  start   awaiting_approval:machine announce
        prepared                  abort   aborted                   announce
        prepared                  restart interrupted:machine       announce
        machined                  start   awaiting_approval:print   announce
        machined                  abort   aborted                   announce
        machined                  restart interrupted:print         announce

        running:scan              ok      scanned                   announce advance
        running:scan              fail    failed:scan               stop announce
        running:scan              pause   paused:scan               hold announce
        running:scan              abort   aborted                   stop cancel announce
        running:scan              restart interrupted:scan          stop announce
        running:align             ok      aligned                   announce advance
        running:align             fail    failed:align              announce
        running:align             pause   paused:align              cancel announce
        running:align             abort   aborted                   cancel announce
        running:align             restart interrupted:align         announce
        running:extract           ok      extracted                 announce advance
        running:extract           fail    failed:extract            announce
        running:extract           pause   paused:extract            cancel announce
        running:extract           abort   aborted                   cancel announce
        running:extract           restart interrupted:extract       announce
        running:prepare           ok      prepared                  announce advance
        running:prepare           fail    failed:prepare            announce
        running:prepare           pause   paused:prepare            cancel announce
        running:prepare           abort   aborted                   cancel announce
        running:prepare           restart interrupted:prepare       announce
        running:machine           ok      machined                  announce advance
        running:machine           fail    failed:machine            stop announce
        running:machine           pause   paused:machine            hold announce
        running:machine           abort   aborted                   stop cancel announce
        running:machine           restart interrupted:machine       stop announce
        running:print             ok      printed                   announce
        running:print             fail    failed:print              stop announce
        running:print             pause   paused:print              hold announce
        running:print             abort   aborted                   stop cancel announce
        running:print             restart interrupted:print         stop announce

        awaiting_approval:machine approve running:machine           run:machine announce
        awaiting_approval:machine abort   aborted                   announce
        awaiting_approval:print   approve running:print             run:print announce
        awaiting_approval:print   abort   aborted                   announce

        paused:scan               resume  running:scan              continue announce
        paused:scan               abort   aborted                   stop cancel announce
        paused:scan               ok      scanned                   announce
        paused:scan               fail    failed:scan               stop announce
        paused:scan               restart interrupted:scan          stop announce
        paused:align              resume  running:align             run:align announce
        paused:align              abort   aborted                   announce
        paused:align              restart interrupted:align         announce
        paused:extract            resume  running:extract           run:extract announce
        paused:extract            abort   aborted                   announce
        paused:extract            restart interrupted:extract       announce
        paused:prepare            resume  running:prepare           run:prepare announce
        paused:prepare            abort   aborted                   announce
        paused:prepare            restart interrupted:prepare       announce
        paused:machine            resume  running:machine           continue announce
        paused:machine            abort   aborted                   stop cancel announce
        paused:machine            ok      machined                  announce
        paused:machine            fail    failed:machine            stop announce
        paused:machine            restart interrupted:machine       stop announce
        paused:print              resume  running:print             continue announce
        paused:print              abort   aborted                   stop cancel announce
        paused:print              ok      printed                   announce
        paused:print              fail    failed:print              stop announce
        paused:print              restart interrupted:print         stop announce

        failed:scan               retry   running:scan              run:scan announce
        failed:scan               abort   aborted                   announce
        failed:align              retry   running:align             run:align announce
        failed:align              abort   aborted                   announce
        failed:extract            retry   running:extract           run:extract announce
        failed:extract            abort   aborted                   announce
        failed:prepare            retry   running:prepare           run:prepare announce
        failed:prepare            abort   aborted                   announce
        failed:machine            retry   awaiting_approval:machine announce
        failed:machine            abort   aborted                   announce
        failed:print              retry   awaiting_approval:print   announce
        failed:print              abort   aborted                   announce

        interrupted:scan          retry   running:scan              run:scan announce
        interrupted:scan          abort   aborted                   announce
        interrupted:align         retry   running:align             run:align announce
        interrupted:align         abort   aborted                   announce
        interrupted:extract       retry   running:extract           run:extract announce
        interrupted:extract       abort   aborted                   announce
        interrupted:prepare       retry   running:prepare           run:prepare announce
        interrupted:prepare       abort   aborted                   announce
        interrupted:machine       retry   awaiting_approval:machine announce
        interrupted:machine       abort   aborted                   announce
        interrupted:print         retry   awaiting_approval:print   announce
        interrupted:print         abort   aborted                   announce
    ";

    fn action_name(action: Action) -> String {
        match action {
            Action::RunStep(s) => format!("run:{s}"),
            Action::CancelStep => "cancel".into(),
            Action::StopHardware => "stop".into(),
            Action::HoldHardware => "hold".into(),
            Action::ResumeHardware => "continue".into(),
            Action::Advance => "advance".into(),
            Action::AnnounceEvent => "announce".into(),
        }
    }

    #[test]
    fn every_state_and_event_pair_matches_the_table() {
        let mut expected = std::collections::HashMap::new();
        for line in ACCEPTED.lines().map(str::trim).filter(|l| !l.is_empty()) {
            let cols: Vec<&str> = line.split_whitespace().collect();
            let from: State = cols[0].parse().unwrap();
            assert!(EVENTS.contains(&cols[1]), "{line}");
            let to: State = cols[2].parse().unwrap();
            let actions = cols[3..].join(" ");
            assert!(
                expected.insert((from, cols[1]), (to, actions)).is_none(),
                "duplicate row {line}"
            );
        }
        let states = State::all();
        assert_eq!(states.len(), 34);
        let mut checked = 0;
        for &state in &states {
            for name in EVENTS {
                let got = step(state, &event_by_name(name));
                match (expected.get(&(state, name)), got) {
                    (Some((to, actions)), Ok((got_to, got_actions))) => {
                        assert_eq!(
                            (*to, actions.clone()),
                            (
                                got_to,
                                got_actions
                                    .iter()
                                    .map(|a| action_name(*a))
                                    .collect::<Vec<_>>()
                                    .join(" ")
                            ),
                            "{state} + {name}"
                        );
                    }
                    (None, Err(rejected)) => {
                        assert_eq!(rejected.state, state);
                        assert!(!rejected.to_string().is_empty());
                    }
                    (Some(want), Err(e)) => {
                        panic!("{state} + {name}: want {want:?}, rejected: {e}")
                    }
                    (None, Ok(got)) => panic!("{state} + {name}: want rejection, got {got:?}"),
                }
                checked += 1;
            }
        }
        assert_eq!(checked, 34 * 9);
        assert_eq!(expected.len(), 99);
    }

    #[test]
    fn state_names_round_trip() {
        for state in State::all() {
            assert_eq!(state.to_string().parse::<State>(), Ok(state));
        }
        assert!("running".parse::<State>().is_err());
        assert!("bogus:scan".parse::<State>().is_err());
    }

    #[test]
    fn the_happy_path_reaches_printed_through_both_gates() {
        let mut state = State::Created;
        let mut approvals = 0;
        let mut event = Event::Start;
        loop {
            let (next, actions) = step(state, &event).unwrap();
            state = next;
            event = if actions.contains(&Action::Advance) {
                Event::Start
            } else if let State::AwaitingApproval(_) = state {
                approvals += 1;
                Event::Approve { by: "op".into() }
            } else if let State::Running(_) = state {
                Event::StepSucceeded { artifacts: vec![] }
            } else {
                break;
            };
        }
        assert_eq!((state, approvals), (State::Printed, 2));
    }
}
