//! Publishes the cell's status on the event feed at a fixed rate (default
//! 10 Hz): the whole snapshot on topic `cell`, the machine position alone on
//! topic `position` (small, for live tool-position displays). Sending on a
//! broadcast channel never waits, so no subscriber can hold back the cell.

use std::time::Duration;

use tokio::sync::watch;

use super::CellSnapshot;
use crate::events::{DeviceEvent, EventSink};

/// Runs until `snapshots`' sender is dropped. `hz` is clamped to 1–50.
pub async fn publish_status(
    mut snapshots: watch::Receiver<CellSnapshot>,
    events: EventSink,
    hz: f64,
) {
    let hz = if hz.is_finite() {
        hz.clamp(1.0, 50.0)
    } else {
        10.0
    };
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tick.tick().await;
        if snapshots.has_changed().is_err() {
            return;
        }
        let snapshot = snapshots.borrow_and_update().clone();
        events.send(DeviceEvent::Position {
            position: snapshot.motion.position,
            state: snapshot.motion.state,
            program_line: snapshot.motion.program_line,
            time_ms: snapshot.time_ms,
        });
        events.send(DeviceEvent::Status {
            snapshot: Box::new(snapshot),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::sync::broadcast;

    #[tokio::test(start_paused = true)]
    async fn ten_hz_means_ten_snapshots_and_positions_a_second() {
        let (tx, rx) = watch::channel(CellSnapshot::default());
        let (events, mut sub) = broadcast::channel(256);
        let task = tokio::spawn(publish_status(rx, events.into(), 10.0));
        let mut snapshot = CellSnapshot::default();
        snapshot.motion.position.x = 12.5;
        tx.send(snapshot).unwrap();
        tokio::time::sleep(Duration::from_millis(995)).await;
        drop(tx);
        task.await.unwrap();
        let (mut statuses, mut positions) = (0, 0);
        while let Ok(e) = sub.try_recv() {
            match e {
                DeviceEvent::Status { .. } => statuses += 1,
                DeviceEvent::Position { position, .. } => {
                    assert_eq!(position.x, 12.5);
                    positions += 1;
                }
                other => panic!("unexpected {other:?}"),
            }
        }
        assert_eq!((statuses, positions), (10, 10));
    }
}
