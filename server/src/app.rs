//! The daemon as a value: `Application::build(settings, executor)` binds the
//! listener (port 0 in tests), opens the store and recovers interrupted jobs;
//! `run_until_stopped(shutdown)` serves until the shutdown future completes,
//! then stops every step and the hardware.

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use tokio::net::TcpListener;
use tokio::sync::{broadcast, watch};

use crate::artifacts::{ArtifactError, ArtifactStore};
use crate::config::Settings;
use crate::http::{self, AppState};
use crate::runner::{Runner, RunnerError, StepExecutor};
use crate::store::{Store, StoreError};

/// Why the daemon could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot create the data directory {path}: {source}; check server.data_dir in config.toml or --data-dir")]
    DataDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("cannot recover interrupted jobs: {0}")]
    Recover(#[from] RunnerError),
    #[error("cannot listen on {addr}: {source}; is another daemon running? change server.bind or --bind")]
    Bind {
        addr: String,
        #[source]
        source: std::io::Error,
    },
    #[error("the HTTP server failed: {0}")]
    Serve(#[source] std::io::Error),
}

/// Capacity of the event channel: a WebSocket client further behind is dropped.
pub const EVENT_CAPACITY: usize = 1024;

/// A built, bound daemon.
pub struct Application {
    listener: TcpListener,
    addr: SocketAddr,
    state: AppState,
    stop: watch::Sender<bool>,
    recovered: usize,
}

impl Application {
    /// Opens the data directory and database, recovers jobs that were in
    /// progress (they become `interrupted`) and binds `server.bind`.
    pub async fn build(
        settings: Settings,
        executor: Arc<dyn StepExecutor>,
    ) -> Result<Application, ServeError> {
        let (events, _) = broadcast::channel(EVENT_CAPACITY);
        Application::build_with_cell(settings, executor, events, None).await
    }

    /// [`Application::build`] for a daemon that owns a cell: `events` is the
    /// channel the cell already announces on; the cell's status goes out on
    /// it at `cell.status_hz`, and the cell is reachable from the API (status,
    /// reset).
    pub async fn build_with_cell(
        settings: Settings,
        executor: Arc<dyn StepExecutor>,
        events: broadcast::Sender<crate::events::CellEvent>,
        cell: Option<Arc<mend_cell::runtime::CellRuntime>>,
    ) -> Result<Application, ServeError> {
        let data_dir = settings.server.data_dir.clone();
        std::fs::create_dir_all(&data_dir).map_err(|source| ServeError::DataDir {
            path: data_dir.clone(),
            source,
        })?;
        let store = Store::open(&settings.database.url, &data_dir)
            .await?
            .with_cell(&settings.fleet.cell_id);
        let artifacts = ArtifactStore::open(&data_dir)?;
        let runner = Runner::new(store, artifacts, executor, events.clone());
        let recovered = runner.recover().await?;
        if recovered > 0 {
            tracing::warn!(recovered, "jobs were in progress when the daemon stopped; they are interrupted and wait for an operator");
        }
        let bind = settings.server.bind.clone();
        let listener = TcpListener::bind(&bind)
            .await
            .map_err(|source| ServeError::Bind {
                addr: bind.clone(),
                source,
            })?;
        let addr = listener
            .local_addr()
            .map_err(|source| ServeError::Bind { addr: bind, source })?;
        let (stop, stopping) = watch::channel(false);
        let max_upload_bytes =
            usize::try_from(settings.server.max_upload_mb.saturating_mul(1 << 20))
                .unwrap_or(usize::MAX);
        let plant = crate::plant::Plant::start(
            &settings,
            runner.store().clone(),
            &events,
            stopping.clone(),
        );
        let events_for_status = events.clone();
        let state = AppState {
            runner,
            events,
            stopping,
            weld_tolerance_mm: settings.io.stl_weld_tolerance_mm,
            max_upload_bytes,
            cors_origins: Arc::new(settings.server.cors_origins.clone()),
            plant,
            cell: cell.clone(),
            settings: Arc::new(settings.clone()),
            logins: Arc::default(),
        };
        // The stand-in hash for unknown login names, before the first login.
        tokio::task::spawn_blocking(http::auth::warm_up);
        if let Some(cell) = &cell {
            tokio::spawn(mend_cell::publish::publish_status(
                cell.snapshot(),
                crate::events::cell_sink(&events_for_status),
                settings.cell.status_hz,
            ));
        }
        Ok(Application {
            listener,
            addr,
            state,
            stop,
            recovered,
        })
    }

    /// The bound port (the real one when `server.bind` asked for port 0).
    pub fn port(&self) -> u16 {
        self.addr.port()
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// How many jobs start-up turned `interrupted`.
    pub fn recovered(&self) -> usize {
        self.recovered
    }

    /// The runner (tests drive steps and inspect state through it).
    pub fn runner(&self) -> Runner {
        self.state.runner.clone()
    }

    /// Serves until `shutdown` completes; then stops accepting, closes the
    /// event feeds, waits for the transition being written, cancels the
    /// running steps and stops the hardware.
    pub async fn run_until_stopped(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let Application {
            listener,
            state,
            stop,
            ..
        } = self;
        let runner = state.runner.clone();
        let limits = state.settings.http.clone();
        let router = http::router(state);
        // The peer address (ConnectInfo) decides who reads /metrics and
        // /mtconnect without a token; the accept loop also enforces the
        // connection limits and the header read timeout of `[http]`.
        let result = http::conn::serve(listener, router, limits, async move {
            shutdown.await;
            let _ = stop.send(true);
        })
        .await;
        runner.shutdown().await;
        runner.store().close().await;
        result.map_err(ServeError::Serve)
    }
}

/// Completes on Ctrl-C or SIGTERM.
///
/// SIGTERM is registered when this is called, not when the future is first
/// polled: a SIGTERM that arrives right after start-up (systemd stopping a
/// daemon that has just printed its port) must still stop it gracefully,
/// not kill it with the hardware running. Call it inside the runtime.
pub fn shutdown_signal() -> impl Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate());
    #[cfg(not(unix))]
    let term = ();
    shutdown_signal_registered(term)
}

#[cfg(unix)]
type TermSignal = std::io::Result<tokio::signal::unix::Signal>;
#[cfg(not(unix))]
type TermSignal = ();

async fn shutdown_signal_registered(#[allow(unused_variables)] term: TermSignal) {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!("cannot listen for Ctrl-C: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match term {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("stopping: finishing the current transition, stopping the hardware");
}
