//! Everything the cell announces, as one typed enum on a broadcast channel.
//! WebSocket clients subscribe to topics: `jobs` (every job event),
//! `job:<id>` (one job), `cell` (status, faults, e-stop) and `position`
//! (machine position only).

use mend_cell::events::{DeviceEvent, EventSink};
use serde::Serialize;
use tokio::sync::broadcast;

use crate::store::{JobRecord, TransitionRecord};

/// One announcement. Serialized as `{"type": "...", ...}`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum CellEvent {
    /// A job was created.
    JobCreated { job: JobRecord },
    /// A job moved; the transition is already persisted.
    JobTransition {
        job_id: i64,
        transition: TransitionRecord,
    },
    /// A running step reports progress.
    StepProgress {
        job_id: i64,
        step: String,
        stage: String,
        /// 0 to 1.
        fraction: f64,
    },
    /// The e-stop was triggered.
    EStop { by: String },
    /// The cell's latest device status (topic `cell`), sent at `cell.status_hz`.
    CellStatus { snapshot: mend_cell::CellSnapshot },
    /// The machine position alone (topic `position`), at `cell.status_hz`.
    Position {
        position: mend_cell::AxesPosition,
        state: mend_cell::MotionState,
        program_line: Option<u64>,
        time_ms: u64,
    },
    /// A device fault or a safety action the cell took (topic `cell`).
    Fault {
        /// `motion`, `torch`, `scanner` or `cell`.
        device: String,
        message: String,
    },
}

impl CellEvent {
    /// Whether a subscriber to `topic` receives this event.
    pub fn matches(&self, topic: &str) -> bool {
        let job = match self {
            CellEvent::JobCreated { job } => Some(job.id),
            CellEvent::JobTransition { job_id, .. } | CellEvent::StepProgress { job_id, .. } => {
                Some(*job_id)
            }
            CellEvent::EStop { .. }
            | CellEvent::CellStatus { .. }
            | CellEvent::Position { .. }
            | CellEvent::Fault { .. } => None,
        };
        if let CellEvent::Position { .. } = self {
            return topic == "position";
        }
        match job {
            Some(id) => topic == "jobs" || topic.strip_prefix("job:") == Some(&id.to_string()),
            None => topic == "cell",
        }
    }
}

impl From<DeviceEvent> for CellEvent {
    fn from(e: DeviceEvent) -> CellEvent {
        match e {
            DeviceEvent::EStop { by } => CellEvent::EStop { by },
            DeviceEvent::Status { snapshot } => CellEvent::CellStatus {
                snapshot: *snapshot,
            },
            DeviceEvent::Position {
                position,
                state,
                program_line,
                time_ms,
            } => CellEvent::Position {
                position,
                state,
                program_line,
                time_ms,
            },
            DeviceEvent::Fault { device, message } => CellEvent::Fault { device, message },
        }
    }
}

/// The sink the cell sends its events to: each goes onto the daemon's feed
/// as a [`CellEvent`] at once (nobody listening is not an error).
pub fn cell_sink(events: &broadcast::Sender<CellEvent>) -> EventSink {
    let events = events.clone();
    EventSink::new(move |e| {
        let _ = events.send(CellEvent::from(e));
    })
}

/// Whether `topic` is one clients may subscribe to.
pub fn valid_topic(topic: &str) -> bool {
    topic == "jobs"
        || topic == "cell"
        || topic == "position"
        || topic
            .strip_prefix("job:")
            .is_some_and(|id| id.parse::<i64>().is_ok())
}
