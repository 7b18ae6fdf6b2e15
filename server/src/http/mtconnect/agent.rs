//! The agent's state: observations with sequence numbers in a ring buffer
//! (MTConnect Part 1 §8.3 "Buffer"), the latest value of every data item,
//! and the mapping from the cell's snapshots and job events to data items.
//!
//! Pure apart from the `watch` channel that wakes streaming clients; the
//! event listener feeds it, handlers read it.

use std::collections::VecDeque;
use std::sync::Mutex;

use tokio::sync::watch;

use super::model::{di, DATA_ITEMS};
use mend_cell::{CellSnapshot, MotionState};

/// A condition's level (Part 3 §5.4 "Condition").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Normal,
    Warning,
    Fault,
}

impl Level {
    pub fn element(self) -> &'static str {
        match self {
            Level::Normal => "Normal",
            Level::Warning => "Warning",
            Level::Fault => "Fault",
        }
    }
}

/// A data item's value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Unavailable,
    Text(String),
    Condition(Level, String),
}

/// One observation: a data item took a value at a time.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub sequence: u64,
    /// Index into [`DATA_ITEMS`].
    pub item: usize,
    /// Milliseconds since the Unix epoch.
    pub time_ms: u64,
    pub value: Value,
}

/// Why a request cannot be answered from the buffer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BufferError {
    #[error("`{what}` = {value} is outside the buffer: it holds sequences {first} to {last}; start again from /current")]
    OutOfRange {
        what: &'static str,
        value: u64,
        first: u64,
        last: u64,
    },
}

/// Sequence numbers of the buffer, for document headers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sequences {
    pub first: u64,
    pub last: u64,
    pub next: u64,
}

struct State {
    buffer: VecDeque<Observation>,
    capacity: usize,
    next: u64,
    /// Latest observation of every data item.
    latest: Vec<Observation>,
    /// Every item's value just before the oldest buffered observation, so
    /// `/current?at=` can be answered for any sequence in the buffer.
    checkpoint: Vec<Observation>,
    /// The job the cell is working on, from job events: (id, state).
    job: Option<(i64, String)>,
}

impl State {
    fn sequences(&self) -> Sequences {
        let first = self.buffer.front().map_or(self.next, |o| o.sequence);
        Sequences {
            first,
            last: self.next.saturating_sub(1),
            next: self.next,
        }
    }

    fn record(&mut self, item: usize, time_ms: u64, value: Value) {
        // Part 1 §8.3: only changes are recorded (no duplicate observations).
        if self.latest[item].value == value {
            return;
        }
        let o = Observation {
            sequence: self.next,
            item,
            time_ms,
            value,
        };
        self.next += 1;
        if self.buffer.len() >= self.capacity {
            if let Some(old) = self.buffer.pop_front() {
                let slot = old.item;
                self.checkpoint[slot] = old;
            }
        }
        self.latest[item] = o.clone();
        self.buffer.push_back(o);
    }
}

/// The agent. Share it behind an `Arc`.
pub struct Agent {
    state: Mutex<State>,
    /// The last sequence recorded: streaming clients wait on it.
    changed: watch::Sender<u64>,
    pub instance_id: u64,
    pub started_ms: u64,
}

fn num(v: f64, decimals: usize) -> Value {
    if v.is_finite() {
        let s = format!("{v:.decimals$}");
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        };
        // "-0" reads oddly on a dashboard.
        Value::Text(if s == "-0" { "0".to_owned() } else { s })
    } else {
        Value::Unavailable
    }
}

fn text(s: &str) -> Value {
    Value::Text(s.to_owned())
}

/// PROCESS_STATE for a job state (Part 2 "ProcessState": INITIALIZING,
/// READY, ACTIVE, COMPLETE, INTERRUPTED, ABORTED).
pub fn process_state(job_state: &str) -> &'static str {
    let name = job_state.split(':').next().unwrap_or_default();
    match name {
        "running" => "ACTIVE",
        "printed" => "COMPLETE",
        "paused" | "interrupted" => "INTERRUPTED",
        "failed" | "aborted" => "ABORTED",
        "created" => "INITIALIZING",
        // Between steps and at the approval gates the job waits to go on.
        _ => "READY",
    }
}

/// EXECUTION for a motion state (Part 2 "Execution"): idle is READY, a
/// program or move is ACTIVE, feed hold FEED_HOLD; an alarm or the e-stop
/// STOPPED.
pub fn execution(snapshot: &CellSnapshot) -> Value {
    if !snapshot.motion.connected || snapshot.motion.state == MotionState::Disconnected {
        return Value::Unavailable;
    }
    if snapshot.estop {
        return text("STOPPED");
    }
    text(match snapshot.motion.state {
        MotionState::Idle => "READY",
        MotionState::Running | MotionState::Homing | MotionState::Jog => "ACTIVE",
        MotionState::Hold => "FEED_HOLD",
        MotionState::Alarm | MotionState::Disconnected => "STOPPED",
    })
}

impl Agent {
    /// A fresh agent: every data item UNAVAILABLE (Part 1 §8.3), the device
    /// itself AVAILABLE (the agent runs in the daemon that owns the cell).
    pub fn new(capacity: u32, now_ms: u64) -> Agent {
        let capacity = capacity.max(16) as usize;
        let initial: Vec<Observation> = (0..DATA_ITEMS.len())
            .map(|item| Observation {
                sequence: 0,
                item,
                time_ms: now_ms,
                value: Value::Text(String::new()),
            })
            .collect();
        let mut state = State {
            buffer: VecDeque::with_capacity(capacity.min(65_536)),
            capacity,
            next: 1,
            latest: initial.clone(),
            checkpoint: initial,
            job: None,
        };
        for (item, d) in DATA_ITEMS.iter().enumerate() {
            let value = match (item, d.category) {
                (di::AVAIL, _) => text("AVAILABLE"),
                (di::SPINDLE_MODE, _) => text("SPINDLE"),
                _ => Value::Unavailable,
            };
            state.record(item, now_ms, value);
        }
        let last = state.next - 1;
        Agent {
            state: Mutex::new(state),
            changed: watch::channel(last).0,
            // Part 1 §8.1: instanceId changes whenever the agent restarts, so
            // clients know sequence numbers started again.
            instance_id: now_ms / 1000,
            started_ms: now_ms,
        }
    }

    fn with<R>(&self, f: impl FnOnce(&mut State) -> R) -> R {
        // A panic while holding the lock cannot leave the buffer half
        // written (record is one push), so a poisoned lock is still usable.
        let mut guard = self.state.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut guard)
    }

    fn notify(&self, last: u64) {
        self.changed.send_replace(last);
    }

    /// Receives the last recorded sequence whenever it changes.
    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.changed.subscribe()
    }

    /// Records what a `cell_status` snapshot says.
    pub fn apply_snapshot(&self, s: &CellSnapshot) {
        let t = s.time_ms;
        let m = &s.motion;
        let motion_up = m.connected && m.state != MotionState::Disconnected;
        let axis = |v: f64| {
            if motion_up {
                num(v, 4)
            } else {
                Value::Unavailable
            }
        };
        let last = self.with(|st| {
            st.record(di::X, t, axis(m.position.x));
            st.record(di::Y, t, axis(m.position.y));
            st.record(di::Z, t, axis(m.position.z));
            st.record(di::A, t, axis(m.position.a));
            st.record(di::B, t, axis(m.position.b));
            st.record(di::SPINDLE_SPEED, t, axis(m.spindle_rpm));
            // PATH_FEEDRATE is in mm/s (Part 2 units), the snapshot in mm/min.
            st.record(di::FEED, t, axis(m.feed_mm_per_min / 60.0));
            st.record(
                di::ESTOP,
                t,
                text(if s.estop { "TRIGGERED" } else { "ARMED" }),
            );
            st.record(di::EXECUTION, t, execution(s));
            let mode = if !motion_up {
                Value::Unavailable
            } else if matches!(m.state, MotionState::Jog | MotionState::Homing) {
                text("MANUAL")
            } else {
                // Programs are streamed by the daemon: the controller runs in
                // automatic mode whenever it is not jogged or homed.
                text("AUTOMATIC")
            };
            st.record(di::MODE, t, mode);
            let program = s
                .program
                .clone()
                .or_else(|| s.job_id.map(|id| format!("job-{id}")))
                .or_else(|| {
                    st.job
                        .as_ref()
                        .filter(|(_, state)| state.starts_with("running:"))
                        .map(|(id, _)| format!("job-{id}"))
                });
            st.record(
                di::PROGRAM,
                t,
                program.map_or(Value::Unavailable, Value::Text),
            );
            st.record(
                di::LINE,
                t,
                m.program_line
                    .map_or(Value::Unavailable, |l| Value::Text(l.to_string())),
            );
            st.record(
                di::COMMS,
                t,
                if m.connected {
                    Value::Condition(Level::Normal, String::new())
                } else {
                    Value::Condition(Level::Fault, "no link to the motion controller".into())
                },
            );
            st.record(
                di::SYSTEM,
                t,
                match (&m.alarm, m.state) {
                    (Some(alarm), _) => Value::Condition(Level::Fault, alarm.clone()),
                    (None, MotionState::Alarm) => {
                        Value::Condition(Level::Fault, "controller alarm".into())
                    }
                    _ if !motion_up => Value::Unavailable,
                    _ => Value::Condition(Level::Normal, String::new()),
                },
            );
            let tq = &s.torch;
            let torch = |v: Value| if tq.connected { v } else { Value::Unavailable };
            st.record(
                di::TORCH_AVAIL,
                t,
                text(if tq.connected {
                    "AVAILABLE"
                } else {
                    "UNAVAILABLE"
                }),
            );
            st.record(di::ARC_CURRENT, t, torch(num(tq.current_a, 2)));
            // FLOW is in L/s (Part 2 units), the bridge's set-point in L/min.
            st.record(di::GAS_FLOW, t, torch(num(tq.gas_l_per_min / 60.0, 5)));
            let on = |b: bool| text(if b { "ON" } else { "OFF" });
            st.record(di::ARC, t, torch(on(tq.arc)));
            st.record(di::PILOT, t, torch(on(tq.pilot)));
            st.record(
                di::POWDER,
                t,
                torch(text(if tq.powder { "OPEN" } else { "CLOSED" })),
            );
            st.record(
                di::TORCH_SYSTEM,
                t,
                torch(if tq.watchdog_tripped {
                    Value::Condition(
                        Level::Fault,
                        "the bridge watchdog dropped the relays; re-arm with HELLO".into(),
                    )
                } else {
                    Value::Condition(Level::Normal, String::new())
                }),
            );
            st.record(
                di::SCANNER_AVAIL,
                t,
                text(if s.scanner.connected {
                    "AVAILABLE"
                } else {
                    "UNAVAILABLE"
                }),
            );
            st.next - 1
        });
        self.notify(last);
    }

    /// Records a job's new state (from `job_created` / `job_transition`).
    pub fn apply_job(&self, job_id: i64, state: &str, time_ms: u64) {
        let last = self.with(|st| {
            st.job = Some((job_id, state.to_owned()));
            st.record(di::JOB_ID, time_ms, Value::Text(job_id.to_string()));
            st.record(di::JOB_STATE, time_ms, text(process_state(state)));
            st.next - 1
        });
        self.notify(last);
    }

    /// The buffer's sequence numbers.
    pub fn sequences(&self) -> Sequences {
        self.with(|st| st.sequences())
    }

    /// Every data item's latest observation, or its value at sequence `at`.
    pub fn current(&self, at: Option<u64>) -> Result<(Vec<Observation>, Sequences), BufferError> {
        self.with(|st| {
            let seq = st.sequences();
            let Some(at) = at else {
                return Ok((st.latest.clone(), seq));
            };
            if at < seq.first || at >= seq.next {
                return Err(BufferError::OutOfRange {
                    what: "at",
                    value: at,
                    first: seq.first,
                    last: seq.last,
                });
            }
            let mut values = st.checkpoint.clone();
            for o in st.buffer.iter().take_while(|o| o.sequence <= at) {
                values[o.item] = o.clone();
            }
            // Items first recorded after `at` had no value yet.
            values.retain(|o| o.sequence > 0);
            Ok((
                values,
                Sequences {
                    next: at + 1,
                    ..seq
                },
            ))
        })
    }

    /// Up to `count` observations from sequence `from` on; the returned
    /// `next` is where the client goes on.
    pub fn sample(
        &self,
        from: Option<u64>,
        count: usize,
    ) -> Result<(Vec<Observation>, Sequences), BufferError> {
        self.with(|st| {
            let seq = st.sequences();
            let from = from.unwrap_or(seq.first);
            if from < seq.first || from > seq.next {
                return Err(BufferError::OutOfRange {
                    what: "from",
                    value: from,
                    first: seq.first,
                    last: seq.last,
                });
            }
            let skip = usize::try_from(from - seq.first).unwrap_or(usize::MAX);
            let out: Vec<Observation> = st.buffer.iter().skip(skip).take(count).cloned().collect();
            let next = out.last().map_or(from, |o| o.sequence + 1);
            Ok((out, Sequences { next, ..seq }))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mend_cell::{AxesPosition, MotionStatus};

    fn moving(x: f64, state: MotionState) -> CellSnapshot {
        CellSnapshot {
            motion: MotionStatus {
                connected: true,
                state,
                position: AxesPosition {
                    x,
                    ..Default::default()
                },
                ..Default::default()
            },
            time_ms: 1_000,
            ..Default::default()
        }
    }

    #[test]
    fn only_changes_are_recorded_with_increasing_sequences() {
        let agent = Agent::new(1000, 0);
        let start = agent.sequences();
        assert_eq!(start.first, 1);
        assert_eq!(start.next as usize, DATA_ITEMS.len() + 1);
        agent.apply_snapshot(&moving(1.0, MotionState::Running));
        let after_first = agent.sequences().next;
        assert!(after_first > start.next);
        agent.apply_snapshot(&moving(1.0, MotionState::Running));
        assert_eq!(agent.sequences().next, after_first, "nothing changed");
        agent.apply_snapshot(&moving(2.0, MotionState::Running));
        assert_eq!(agent.sequences().next, after_first + 1, "only X moved");
        let (obs, seq) = agent.sample(Some(after_first), 10).unwrap();
        assert_eq!(obs.len(), 1);
        assert_eq!(obs[0].item, di::X);
        assert_eq!(obs[0].value, Value::Text("2".into()));
        assert_eq!(seq.next, after_first + 1);
    }

    #[test]
    fn the_ring_buffer_forgets_the_oldest_but_current_at_still_answers() {
        let agent = Agent::new(16, 0);
        for i in 0..100 {
            agent.apply_snapshot(&moving(f64::from(i), MotionState::Running));
        }
        let seq = agent.sequences();
        assert_eq!(seq.next - seq.first, 16, "the buffer holds its capacity");
        let err = agent.sample(Some(1), 10).unwrap_err();
        assert!(
            err.to_string().contains("start again from /current"),
            "{err}"
        );
        // The value of X at the oldest buffered sequence is the one recorded
        // just before or at it: replayed from the checkpoint.
        let (values, _) = agent.current(Some(seq.first)).unwrap();
        let (latest, _) = agent.current(None).unwrap();
        assert_eq!(latest[di::X].value, Value::Text("99".into()));
        assert_eq!(values[di::X].value, Value::Text("84".into()));
        assert!(agent.current(Some(seq.next)).is_err());
    }

    #[test]
    fn execution_follows_the_motion_state() {
        assert_eq!(
            execution(&moving(0.0, MotionState::Hold)),
            Value::Text("FEED_HOLD".into())
        );
        let mut s = moving(0.0, MotionState::Running);
        assert_eq!(execution(&s), Value::Text("ACTIVE".into()));
        s.estop = true;
        assert_eq!(execution(&s), Value::Text("STOPPED".into()));
        s.motion.connected = false;
        assert_eq!(execution(&s), Value::Unavailable);
        assert_eq!(process_state("running:scan"), "ACTIVE");
        assert_eq!(process_state("printed"), "COMPLETE");
        assert_eq!(process_state("awaiting_approval:machine"), "READY");
    }
}
