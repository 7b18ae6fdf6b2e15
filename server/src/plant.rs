//! Plant integration, wired together: one listener on the
//! `CellEvent` broadcast feeds the MTConnect agent, the metrics and the
//! webhook deliveries.

use std::sync::Arc;

use tokio::sync::broadcast::error::RecvError;
use tokio::sync::{broadcast, watch};

use crate::config::Settings;
use crate::events::CellEvent;
use crate::http::metrics::Metrics;
use crate::http::mtconnect::{now_ms, MtConnect};
use crate::store::Store;
use crate::webhooks::Webhooks;

/// What the plant-facing handlers share. Cheap to clone.
#[derive(Clone)]
pub struct Plant {
    pub mtconnect: MtConnect,
    pub metrics: Arc<Metrics>,
    pub webhooks: Webhooks,
    /// `metrics.trusted_networks`.
    pub trusted: Arc<Vec<ipnet::IpNet>>,
}

fn event_time_ms(at: &str) -> u64 {
    humantime::parse_rfc3339_weak(at)
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or_else(now_ms, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

impl Plant {
    /// Builds the agent, metrics and webhooks and starts listening to
    /// `events` until `stopping` turns true. Call inside the runtime.
    pub fn start(
        settings: &Settings,
        store: Store,
        events: &broadcast::Sender<CellEvent>,
        mut stopping: watch::Receiver<bool>,
    ) -> Plant {
        let metrics = Arc::new(Metrics::default());
        let plant = Plant {
            mtconnect: MtConnect::new(&settings.mtconnect, now_ms()),
            webhooks: Webhooks::new(
                store,
                settings.webhooks.clone(),
                metrics.clone(),
                settings.mtconnect.device_uuid.clone(),
                stopping.clone(),
            ),
            metrics,
            trusted: Arc::new(settings.metrics.trusted_networks.clone()),
        };
        plant.webhooks.resume();
        let mut rx = events.subscribe();
        let this = plant.clone();
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    event = rx.recv() => match event {
                        Ok(event) => this.observe(&event),
                        Err(RecvError::Lagged(missed)) => tracing::error!(
                            missed,
                            "the plant integration fell behind the event feed: MTConnect, metrics and webhooks missed events"
                        ),
                        Err(RecvError::Closed) => return,
                    },
                    _ = stopping.changed() => return,
                }
            }
        });
        plant
    }

    /// Takes in one event.
    pub fn observe(&self, event: &CellEvent) {
        match event {
            CellEvent::CellStatus { snapshot } if snapshot.time_ms == 0 => {
                // A snapshot without a time (a driver that does not stamp
                // its status): observed now.
                let mut stamped = snapshot.clone();
                stamped.time_ms = now_ms();
                self.mtconnect.agent.apply_snapshot(&stamped)
            }
            CellEvent::CellStatus { snapshot } => self.mtconnect.agent.apply_snapshot(snapshot),
            CellEvent::JobCreated { job } => self.mtconnect.agent.apply_job(
                job.id,
                &job.state.to_string(),
                event_time_ms(&job.created_at),
            ),
            CellEvent::JobTransition { job_id, transition } => self.mtconnect.agent.apply_job(
                *job_id,
                &transition.to_state,
                event_time_ms(&transition.at),
            ),
            _ => {}
        }
        self.metrics.observe(event);
        self.webhooks.observe(event);
    }
}
