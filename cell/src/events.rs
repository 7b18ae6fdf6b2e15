//! What the cell announces. The cell knows nothing of jobs or of the
//! daemon's event feed: it hands each [`DeviceEvent`] to an [`EventSink`],
//! and the daemon's sink maps it into its own event type, synchronously, so
//! a fault is on the feed before the call that raised it returns.

use std::sync::Arc;

use tokio::sync::broadcast;

use crate::{AxesPosition, CellSnapshot, MotionState};

/// One announcement of the cell.
#[derive(Debug, Clone)]
pub enum DeviceEvent {
    /// The e-stop was triggered.
    EStop { by: String },
    /// The cell's latest device status, sent at `cell.status_hz` (boxed:
    /// it is by far the largest event).
    Status { snapshot: Box<CellSnapshot> },
    /// The machine position alone, at `cell.status_hz`.
    Position {
        position: AxesPosition,
        state: MotionState,
        program_line: Option<u64>,
        time_ms: u64,
    },
    /// A device fault or a safety action the cell took.
    Fault {
        /// `motion`, `torch`, `scanner` or `cell`.
        device: String,
        message: String,
    },
}

/// Where the cell sends its events. Sending never waits and never fails:
/// nobody listening is not an error.
#[derive(Clone)]
pub struct EventSink(Arc<dyn Fn(DeviceEvent) + Send + Sync>);

impl EventSink {
    pub fn new(send: impl Fn(DeviceEvent) + Send + Sync + 'static) -> EventSink {
        EventSink(Arc::new(send))
    }

    /// A sink that drops every event.
    pub fn none() -> EventSink {
        EventSink::new(|_| {})
    }

    pub fn send(&self, event: DeviceEvent) {
        (self.0)(event)
    }
}

impl From<broadcast::Sender<DeviceEvent>> for EventSink {
    fn from(tx: broadcast::Sender<DeviceEvent>) -> EventSink {
        EventSink::new(move |e| {
            let _ = tx.send(e);
        })
    }
}

impl std::fmt::Debug for EventSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EventSink")
    }
}
