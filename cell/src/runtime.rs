//! The cell the daemon runs: its devices built from config.toml (simulated
//! by default), the [`Cell`] with its interlocks around them, and the
//! [`CellOps`] the job executor drives.
//!
//! With `kind = "sim"` every device is the simulator of its wire protocol:
//! the motion controller on a pty, the PTA bridge on an in-memory link, the
//! scanner shim on a loopback HTTP port. The real-device kinds open the same
//! drivers on real links: `[motion] kind = "kflop" | "grbl"` on `device`,
//! `[torch] kind = "bridge"` on its serial `device`, `[scanner] kind =
//! "http"` at `url` — which is also how the daemon is pointed at `mendcell
//! sim`, the simulated cell as its own process (`[scanner] sim_world = true`
//! then keeps that process's part in step with the job through the shim's
//! `/sim/…` extension). The simulated world (`world.rs`) is the part on
//! the table.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::future::BoxFuture;
use mend_geometry::TriMesh;
use tokio::sync::{mpsc, watch, Mutex};

use crate::cell::{CapturedView, Cell};
use crate::config::CellSections;
use crate::events::EventSink;
use crate::port::{Calibration, CellOps, ProgramKind, SimHint};
#[cfg(feature = "sim")]
use crate::world::LocalWorld;
use crate::{CellSnapshot, HardwareError, ProgramReport, RawView};
use mend_geometry::synth::{self, DamagedPart, ScanScene};

/// The world of a simulator in another process (`mendcell sim`), kept in
/// step through `PUT /sim/part` and `PUT /sim/result`, in the order the job
/// reports them; a scan waits until every update before it was taken.
struct RemoteWorld {
    url: String,
    updates: mpsc::UnboundedSender<(u64, RemoteUpdate)>,
    sent: AtomicU64,
    /// Sequence number of the last update the simulator answered.
    done: watch::Receiver<u64>,
    /// The first update the simulator refused since the last scan.
    failed: Arc<std::sync::Mutex<Option<String>>>,
    _worker: AbortOnDrop,
}

enum RemoteUpdate {
    Part(TriMesh),
    Result(TriMesh),
}

enum World {
    #[cfg(feature = "sim")]
    Local(Arc<LocalWorld>),
    Remote(RemoteWorld),
}

/// The running cell.
pub struct CellRuntime {
    cell: Arc<Cell>,
    views: Mutex<mpsc::UnboundedReceiver<CapturedView>>,
    /// What views are merged with: the simulator's own, or the newest
    /// stored one (`use_calibration`), or `uncalibrated`.
    calibration: std::sync::RwLock<Calibration>,
    world: Option<World>,
    /// Kept alive as long as the cell: the simulators and their tasks.
    _keep: Vec<Box<dyn std::any::Any + Send + Sync>>,
}

/// A placeholder part for the simulator before any job loads one: the
/// generated die of the synth cases.
pub fn starting_scene() -> ScanScene {
    synth::default_scene(
        DamagedPart::new(synth::PartKind::Die.nominal(), Vec::new())
            .expect("the generated die is a closed mesh"),
    )
}

fn device_error(device: &'static str, detail: String) -> HardwareError {
    HardwareError::Device { device, detail }
}

impl CellRuntime {
    /// Starts the devices of `settings` and the cell around them. The cell
    /// starts with its e-stop latched: nothing moves after a restart until
    /// an operator resets it (`POST /api/v1/cell/reset`; `mendcell demo`
    /// resets it itself).
    pub async fn start(
        settings: &CellSections,
        events: EventSink,
        run_dir: &Path,
    ) -> Result<CellRuntime, HardwareError> {
        use super::scanner::ScannerKind;
        use super::torch::TorchKind;
        settings.sim.check().map_err(|e| device_error("cell", e))?;
        let config = settings.cell_config().map_err(|(key, value, expected)| {
            device_error(
                "cell",
                format!("config {key} = {value}: expected {expected}"),
            )
        })?;
        std::fs::create_dir_all(run_dir).map_err(|e| {
            device_error(
                "cell",
                format!("cannot create the run directory {}: {e}", run_dir.display()),
            )
        })?;
        let motion_setup = super::motion::from_settings(&settings.motion, run_dir)?;
        let motion = motion_setup.motion.clone();
        #[allow(unused_mut)]
        let mut keep: Vec<Box<dyn std::any::Any + Send + Sync>> = Vec::new();
        #[cfg(feature = "sim")]
        let table_reader = motion_setup.sim.as_ref().map(|sim| sim.table_reader());
        #[cfg(feature = "sim")]
        if let Some(sim) = motion_setup.sim {
            keep.push(Box::new(sim));
        }
        let scene = starting_scene();
        let torch: Arc<dyn super::Torch> = match settings.torch.kind {
            #[cfg(not(feature = "sim"))]
            TorchKind::Sim => return Err(crate::no_simulators("torch")),
            #[cfg(feature = "sim")]
            TorchKind::Sim => {
                let (driver, bridge) = super::torch::start_sim(&settings.torch).await?;
                keep.push(Box::new(bridge));
                Arc::new(driver)
            }
            TorchKind::Bridge => {
                let (driver, problem) = super::torch::open_bridge(&settings.torch).await?;
                if let Some(e) = problem {
                    tracing::warn!(
                        "torch: {e}; the daemon keeps reopening {} and the cell stays latched until it answers",
                        settings.torch.device
                    );
                }
                Arc::new(driver)
            }
        };
        let (scanner, world): (Arc<dyn super::Scanner>, Option<World>) = match settings.scanner.kind
        {
            #[cfg(not(feature = "sim"))]
            ScannerKind::Sim => return Err(crate::no_simulators("scanner")),
            #[cfg(feature = "sim")]
            ScannerKind::Sim => {
                use super::scanner::client::ShimClient;
                use super::scanner::sim::{SimShim, SimShimState};
                use std::time::Duration;
                let state = SimShimState::from_settings(&settings.scanner, scene.clone());
                let shim =
                    SimShim::spawn(state)
                        .await
                        .map_err(|e| HardwareError::NotConnected {
                            device: "scanner",
                            detail: format!(
                                "cannot start the simulated shim on a loopback port ({e})"
                            ),
                        })?;
                let client = ShimClient::new(
                    &shim.url(),
                    Duration::from_millis(settings.scanner.health_interval_ms),
                )?;
                keep.push(Box::new(AbortOnDrop(
                    shim.state.table.follow(motion.status()),
                )));
                if let Some(read) = table_reader.clone() {
                    // The simulator's own axes: the polled status lags them.
                    shim.state.table.read_live(read);
                }
                let world = LocalWorld::new(shim.state.part.clone(), settings.sim.clone());
                keep.push(Box::new(shim));
                (Arc::new(client), Some(World::Local(Arc::new(world))))
            }
            ScannerKind::Http => {
                let (client, problem) = super::scanner::open_http(&settings.scanner).await?;
                if let Some(e) = problem {
                    tracing::warn!("scanner: {e}; the daemon keeps polling its health");
                }
                let world = settings
                    .scanner
                    .sim_world
                    .then(|| World::Remote(RemoteWorld::start(&settings.scanner.url)));
                (Arc::new(client), world)
            }
        };
        let calibration = if world.is_some() {
            // The simulator (here or in `mendcell sim`, the same code) looks
            // at the default scene: merge with the calibration it was built with.
            Calibration {
                machine_from_scanner: scene.machine_from_scanner,
                table: scene.table,
                version: "sim-default".into(),
            }
        } else {
            // Until the daemon hands over the newest stored calibration
            // (`use_calibration`, at start and after POST
            // /api/v1/cell/calibration): the table from [table], the scanner
            // where the default cell has it. Recorded as such with every scan.
            Calibration {
                machine_from_scanner: scene.machine_from_scanner,
                table: settings.table,
                version: "uncalibrated".into(),
            }
        };
        let (cell, views) = Cell::new(motion, torch, scanner, config, events);
        Ok(CellRuntime {
            cell: Arc::new(cell),
            views: Mutex::new(views),
            calibration: std::sync::RwLock::new(calibration),
            world,
            _keep: keep,
        })
    }

    pub fn cell(&self) -> &Arc<Cell> {
        &self.cell
    }

    pub fn snapshot(&self) -> tokio::sync::watch::Receiver<CellSnapshot> {
        self.cell.snapshot()
    }

    /// Merges every later scan with `calibration` (a stored one). Refused
    /// for a simulated world: the simulator renders with its own
    /// calibration, and merging with another would only blur its views.
    pub fn use_calibration(&self, calibration: Calibration) -> Result<(), String> {
        if self.world.is_some() {
            return Err(format!(
                "this cell's scanner is a simulator, whose views merge with its own calibration \
                 (sim-default); calibration {} is stored but not used here",
                calibration.version
            ));
        }
        tracing::info!("scanner: merging with calibration {}", calibration.version);
        *self.calibration.write().unwrap_or_else(|e| e.into_inner()) = calibration;
        Ok(())
    }

    /// Whether the views merge with the simulator's own calibration.
    pub fn simulated_calibration(&self) -> bool {
        self.world.is_some()
    }

    /// Waits until a simulator in another process has taken every part
    /// update reported before now; the error of one it refused.
    async fn world_synced(&self) -> Result<(), HardwareError> {
        let Some(World::Remote(remote)) = &self.world else {
            return Ok(());
        };
        remote.synced().await
    }
}

/// How long the daemon waits for `mendcell sim` to take a part update.
const REMOTE_UPDATE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(120);

impl RemoteWorld {
    fn start(url: &str) -> RemoteWorld {
        let url = url.trim_end_matches('/').to_owned();
        let (updates, mut rx) = mpsc::unbounded_channel::<(u64, RemoteUpdate)>();
        let (done_tx, done) = watch::channel(0u64);
        let failed: Arc<std::sync::Mutex<Option<String>>> = Arc::default();
        let worker = {
            let url = url.clone();
            let failed = failed.clone();
            tokio::spawn(async move {
                let http = reqwest::Client::new();
                while let Some((seq, update)) = rx.recv().await {
                    if let Err(e) = put_update(&http, &url, update).await {
                        tracing::warn!("simulated cell at {url}: {e}");
                        failed
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .get_or_insert(e);
                    }
                    done_tx.send_replace(seq);
                }
            })
        };
        RemoteWorld {
            url,
            updates,
            sent: AtomicU64::new(0),
            done,
            failed,
            _worker: AbortOnDrop(worker),
        }
    }

    fn send(&self, update: RemoteUpdate) {
        let seq = self.sent.fetch_add(1, Ordering::SeqCst) + 1;
        if self.updates.send((seq, update)).is_err() {
            self.failed
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert_with(|| "the update worker stopped".into());
        }
    }

    async fn synced(&self) -> Result<(), HardwareError> {
        let target = self.sent.load(Ordering::SeqCst);
        let mut done = self.done.clone();
        let waited = tokio::time::timeout(REMOTE_UPDATE_TIMEOUT, done.wait_for(|d| *d >= target));
        let problem = match waited.await {
            Ok(Ok(_)) => self.failed.lock().unwrap_or_else(|p| p.into_inner()).take(),
            Ok(Err(_)) => Some("the update worker stopped".into()),
            Err(_) => Some(format!(
                "no answer within {} s",
                REMOTE_UPDATE_TIMEOUT.as_secs()
            )),
        };
        match problem {
            None => Ok(()),
            Some(e) => Err(HardwareError::Device {
                device: "scanner",
                detail: format!(
                    "the simulated cell at scanner.url = {} did not take the job's part ({e}); is it \
                     `mendcell sim`, still running? (scanner.sim_world = true is only for its shim)",
                    self.url
                ),
            }),
        }
    }
}

/// One `PUT /sim/part` or `PUT /sim/result` with the mesh as binary STL.
async fn put_update(http: &reqwest::Client, url: &str, update: RemoteUpdate) -> Result<(), String> {
    let (route, mesh) = match update {
        RemoteUpdate::Part(m) => ("/sim/part", m),
        RemoteUpdate::Result(m) => ("/sim/result", m),
    };
    let body = tokio::task::spawn_blocking(move || {
        let mut bytes = Vec::new();
        mend_geometry::io::write_stl(
            &mut bytes,
            &mesh,
            mend_geometry::io::StlFormat::Binary,
            "sim part",
        )
        .map(|()| bytes)
        .map_err(|e| e.to_string())
    })
    .await
    .map_err(|e| e.to_string())??;
    let response = http
        .put(format!("{url}{route}"))
        .header(reqwest::header::CONTENT_TYPE, "model/stl")
        .body(body)
        .timeout(REMOTE_UPDATE_TIMEOUT)
        .send()
        .await
        .map_err(|e| format!("PUT {route}: {e}"))?;
    let status = response.status();
    if status.is_success() {
        return Ok(());
    }
    let text = response.text().await.unwrap_or_default();
    Err(format!(
        "PUT {route} answered {status}: {}",
        text.chars().take(300).collect::<String>()
    ))
}

struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

fn fmt_angle(v: f64) -> String {
    format!("{v:.4}")
}

impl CellOps for CellRuntime {
    fn scan_at(&self, a_deg: f64, b_deg: f64) -> BoxFuture<'_, Result<RawView, HardwareError>> {
        Box::pin(async move {
            // One view is a program: move the table, trigger (M119), end.
            // The cell hands the frame over with the table angles it was
            // taken at.
            let text = format!(
                "(mendcell scan view)\nG21 G90\nG0 A{} B{}\nM119\nM30\n",
                fmt_angle(a_deg),
                fmt_angle(b_deg)
            );
            self.world_synced().await?;
            let mut views = self.views.lock().await;
            while views.try_recv().is_ok() {}
            self.cell
                .run_program("scan-view", None, &text, ProgramKind::Mill)
                .await
                .map_err(|e| match e {
                    super::cell::CellError::Hardware(h) => h,
                    other => device_error("cell", other.to_string()),
                })?;
            let captured = views.try_recv().map_err(|_| {
                device_error("scanner", "the scan program ended without a frame".into())
            })?;
            Ok(captured.view)
        })
    }

    fn run_program(
        &self,
        job_id: i64,
        name: String,
        program_text: String,
        kind: ProgramKind,
    ) -> BoxFuture<'_, Result<ProgramReport, HardwareError>> {
        Box::pin(async move {
            self.cell
                .run_program(&name, Some(job_id), &program_text, kind)
                .await
                .map_err(|e| match e {
                    super::cell::CellError::Hardware(h) => h,
                    other => device_error("cell", other.to_string()),
                })
        })
    }

    fn stop(&self) -> BoxFuture<'_, ()> {
        Box::pin(async move { self.cell.estop("job stop").await })
    }

    fn feed_hold(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.cell.feed_hold())
    }

    fn resume(&self) -> BoxFuture<'_, Result<(), HardwareError>> {
        Box::pin(self.cell.resume())
    }

    fn calibration(&self) -> Calibration {
        self.calibration
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    fn sim_hint(&self, hint: SimHint) {
        let Some(world) = &self.world else { return };
        match world {
            #[cfg(feature = "sim")]
            World::Local(local) => {
                let result = match hint {
                    SimHint::PartLoaded { nominal } => local.load(&nominal),
                    SimHint::Machined {
                        prepared_in_machine: mesh,
                    }
                    | SimHint::Printed {
                        repaired_in_machine: mesh,
                    } => local.set_result(&mesh),
                };
                if let Err(e) = result {
                    tracing::warn!("{e}");
                }
            }
            World::Remote(remote) => remote.send(match hint {
                SimHint::PartLoaded { nominal } => RemoteUpdate::Part(nominal),
                SimHint::Machined {
                    prepared_in_machine: mesh,
                }
                | SimHint::Printed {
                    repaired_in_machine: mesh,
                } => RemoteUpdate::Result(mesh),
            }),
        }
    }
}

/// For tests: the simulated part's true pose (F0 from its CAD frame), when
/// the simulator runs in this process.
#[cfg(feature = "sim")]
impl CellRuntime {
    pub fn sim_machine_from_nominal(&self) -> Option<mend_geometry::math::Isometry3> {
        match &self.world {
            Some(World::Local(local)) => Some(local.machine_from_nominal()),
            _ => None,
        }
    }
}

/// The simulated torch bridge and scanner shim of `kind = "sim"`, started
/// from the settings, with the driver and client the cell uses on them.
#[cfg(feature = "sim")]
pub struct SimDevices {
    /// The bridge driver, greeted (`HELLO`), over an in-memory link.
    pub torch: crate::torch::bridge::PtaBridge,
    /// The simulated bridge behind it (state, fault injection).
    pub bridge: crate::torch::sim::BridgeSim,
    /// The shim client, polling the simulated shim's health.
    pub scanner: crate::scanner::client::ShimClient,
    /// The simulated shim on a loopback port.
    pub shim: crate::scanner::sim::SimShim,
    /// The table angles the shim renders at: `table.follow(motion.status())`.
    pub table: crate::scanner::sim::SimTable,
    /// The part the shim renders: swap it after milling and deposition.
    pub part: crate::scanner::sim::SimPart,
}

/// Starts [`SimDevices`] for `settings`, the shim looking at `scene`.
#[cfg(feature = "sim")]
pub async fn start_sim_devices(
    settings: &CellSections,
    scene: mend_geometry::synth::ScanScene,
) -> Result<SimDevices, HardwareError> {
    let (torch, bridge) = crate::torch::start_sim(&settings.torch).await?;
    let state = crate::scanner::sim::SimShimState::from_settings(&settings.scanner, scene);
    let shim = crate::scanner::sim::SimShim::spawn(state)
        .await
        .map_err(|e| HardwareError::NotConnected {
            device: "scanner",
            detail: format!("cannot start the simulated shim on a loopback port ({e})"),
        })?;
    let scanner = crate::scanner::client::ShimClient::new(
        &shim.url(),
        std::time::Duration::from_millis(settings.scanner.health_interval_ms),
    )?;
    Ok(SimDevices {
        torch,
        bridge,
        scanner,
        table: shim.state.table.clone(),
        part: shim.state.part.clone(),
        shim,
    })
}
