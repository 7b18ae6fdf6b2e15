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
//! `/sim/…` extension). The simulated world is the part on
//! the table: the job's nominal with generated damage when a job loads it,
//! the prepared part after milling, the repaired part after deposition —
//! optionally distorted by the faults the thesis saw on its cell (an offset
//! between scanner and tool origins, a wrong steps-per-mm), so the re-scan
//! deviation reports have something real to catch.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures_util::future::BoxFuture;
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::synth::{self, DamageKind, DamagedPart, ScanScene};
use mend_geometry::TriMesh;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc, watch, Mutex};

use super::cell::{CapturedView, Cell, CellConfig, ProgramKind as CellProgramKind};
use super::scanner::sim::{SimPart, WorldControl};
use super::{CellSnapshot, HardwareError, ProgramReport, RawView};
use crate::events::CellEvent;
use crate::executor::{Calibration, CellOps, ProgramKind, SimHint};
use crate::Settings;

/// `[sim]`: the simulated world behind `kind = "sim"` devices.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSettings {
    /// Damage the simulator gives a loaded part: cavity, abrasion,
    /// attrition or fracture, at the top of the part.
    pub damage: String,
    /// Its size (cavity radius, …), mm.
    pub damage_size_mm: f64,
    /// Fault: where the tool really cuts relative to where the scanner
    /// thinks it does (thesis §5.2), mm in F0. Default [0, 0, 0].
    pub tool_offset_mm: [f64; 3],
    /// Fault: actual / commanded travel per axis (a wrong steps-per-mm),
    /// about the table centre. Default [1, 1, 1].
    pub axis_scale: [f64; 3],
    /// Fault: the table's real yaw (A) axis leans this many degrees about
    /// the pitch axis away from the calibrated one (thesis §3.2.2: the
    /// yaw axis is measured, not assumed vertical), so views taken at
    /// different yaws no longer merge onto one another. Default 0.
    pub yaw_axis_tilt_deg: f64,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            damage: "cavity".into(),
            damage_size_mm: 4.0,
            tool_offset_mm: [0.0; 3],
            axis_scale: [1.0; 3],
            yaw_axis_tilt_deg: 0.0,
        }
    }
}

impl SimSettings {
    pub fn damage_kind(&self) -> Result<DamageKind, String> {
        match self.damage.as_str() {
            "cavity" => Ok(DamageKind::Cavity),
            "abrasion" => Ok(DamageKind::Abrasion),
            "attrition" => Ok(DamageKind::Attrition),
            "fracture" => Ok(DamageKind::Fracture),
            other => Err(format!(
                "sim.damage = {other:?}; use cavity, abrasion, attrition or fracture"
            )),
        }
    }

    pub fn check(&self) -> Result<(), String> {
        self.damage_kind()?;
        if !(self.damage_size_mm > 0.0 && self.damage_size_mm <= 50.0) {
            return Err(format!(
                "sim.damage_size_mm = {} must be within 0..50 mm",
                self.damage_size_mm
            ));
        }
        if self
            .axis_scale
            .iter()
            .any(|s| !(s.is_finite() && (0.9..=1.1).contains(s)))
        {
            return Err("sim.axis_scale entries must be within 0.9..1.1".into());
        }
        if self
            .tool_offset_mm
            .iter()
            .any(|v| !(v.is_finite() && v.abs() <= 10.0))
        {
            return Err("sim.tool_offset_mm entries must be within -10..10 mm".into());
        }
        if !(self.yaw_axis_tilt_deg.is_finite() && self.yaw_axis_tilt_deg.abs() <= 5.0) {
            return Err("sim.yaw_axis_tilt_deg must be within -5..5 degrees".into());
        }
        Ok(())
    }

    /// The table the simulator really has: `calibrated` with the yaw axis
    /// leaning by `yaw_axis_tilt_deg` about the pitch axis.
    pub fn real_table(
        &self,
        calibrated: &mend_geometry::kinematics::TableKinematics,
    ) -> mend_geometry::kinematics::TableKinematics {
        let lean = nalgebra::Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(calibrated.pitch_axis_direction),
            self.yaw_axis_tilt_deg.to_radians(),
        );
        mend_geometry::kinematics::TableKinematics {
            yaw_axis_direction: lean * calibrated.yaw_axis_direction,
            ..*calibrated
        }
    }
}

/// The simulated world: the part the shim renders, and how programs
/// distort what they make. The in-process simulator calls it directly;
/// `mendcell sim` serves it to the daemon as the shim's `/sim/…` extension.
pub struct LocalWorld {
    part: SimPart,
    settings: SimSettings,
}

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

fn device_error(device: &'static str, detail: String) -> HardwareError {
    HardwareError::Device { device, detail }
}

/// A placeholder part for the simulator before any job loads one: the
/// generated die of the synth cases.
pub fn starting_scene() -> ScanScene {
    synth::default_scene(
        DamagedPart::new(synth::PartKind::Die.nominal(), Vec::new())
            .expect("the generated die is a closed mesh"),
    )
}

impl CellRuntime {
    /// Starts the devices of `settings` and the cell around them. The cell
    /// starts with its e-stop latched: nothing moves after a restart until
    /// an operator resets it (`POST /api/v1/cell/reset`; `mendcell demo`
    /// resets it itself).
    pub async fn start(
        settings: &Settings,
        events: broadcast::Sender<CellEvent>,
        run_dir: &Path,
    ) -> Result<CellRuntime, HardwareError> {
        use super::scanner::client::ShimClient;
        use super::scanner::sim::{SimShim, SimShimState};
        use super::scanner::ScannerKind;
        use super::torch::TorchKind;
        use std::time::Duration;
        settings.sim.check().map_err(|e| device_error("cell", e))?;
        let config = CellConfig::from_settings(settings).map_err(|(key, value, expected)| {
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
        let mut keep: Vec<Box<dyn std::any::Any + Send + Sync>> = Vec::new();
        let table_reader = motion_setup.sim.as_ref().map(|sim| sim.table_reader());
        if let Some(sim) = motion_setup.sim {
            keep.push(Box::new(sim));
        }
        let scene = starting_scene();
        let torch: Arc<dyn super::Torch> = match settings.torch.kind {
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
            ScannerKind::Sim => {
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
                table: settings.table.kinematics(),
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
                "this cell's scanner is a simulator, whose views merge with its own calibration                  (sim-default); calibration {} is stored but not used here",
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

impl LocalWorld {
    /// The world the simulated shim renders through `part`; its table gets
    /// the configured axis fault (the daemon keeps merging with the
    /// calibrated one).
    pub fn new(part: SimPart, settings: SimSettings) -> LocalWorld {
        let mut scene = ScanScene::clone(&part.scene());
        scene.table = settings.real_table(&scene.table);
        part.set_scene(scene);
        LocalWorld { part, settings }
    }

    /// What a program leaves on a simulated table: `mesh_in_machine`
    /// distorted by the configured faults, in the part's own frame.
    pub fn set_result(&self, mesh_in_machine: &TriMesh) -> Result<(), String> {
        let scene = self.part.scene();
        let nominal_from_machine = scene.machine_from_nominal.inverse();
        let centre = scene.table.yaw_axis_point;
        let [sx, sy, sz] = self.settings.axis_scale;
        let offset = Vector3::from(self.settings.tool_offset_mm);
        let mut mesh = mesh_in_machine.clone();
        for v in &mut mesh.vertices {
            let d = *v - centre;
            let moved = Point3::new(
                centre.x + d.x * sx,
                centre.y + d.y * sy,
                centre.z + d.z * sz,
            ) + offset;
            *v = nominal_from_machine * moved;
        }
        self.part
            .set_mesh(mesh)
            .map_err(|e| format!("the simulator cannot show the part after the program: {e}"))
    }

    /// Clamps a worn copy of `nominal` on the simulated table (undamaged
    /// when the damage cannot be placed on it). `Err` when even the
    /// undamaged part cannot be shown (not a closed mesh).
    pub fn load(&self, nominal: &TriMesh) -> Result<(), String> {
        let part = match worn_copy(nominal, &self.settings) {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!(error = %e, "the simulator cannot damage this part; it shows it undamaged");
                DamagedPart::new(nominal.clone(), Vec::new())
                    .map_err(|e| format!("the simulator cannot show this part: {e}"))?
            }
        };
        let mut scene = ScanScene::clone(&self.part.scene());
        scene.machine_from_nominal =
            synth::scan::part_pose_on_plate(&part, &scene.table, 20.0, 0.0, [3.0, -2.0]);
        scene.part = part;
        self.part.set_scene(scene);
        Ok(())
    }

    /// The simulated part's true pose (F0 from its CAD frame).
    pub fn machine_from_nominal(&self) -> Isometry3 {
        self.part.scene().machine_from_nominal
    }
}

impl WorldControl for LocalWorld {
    fn load_nominal(&self, nominal: TriMesh) -> Result<(), String> {
        self.load(&nominal)
    }

    fn show_result(&self, mesh_in_machine: TriMesh) -> Result<(), String> {
        self.set_result(&mesh_in_machine)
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

/// `nominal` with the configured damage at the middle of its top.
fn worn_copy(nominal: &TriMesh, settings: &SimSettings) -> Result<DamagedPart, String> {
    let kind = settings.damage_kind()?;
    let whole = DamagedPart::new(nominal.clone(), Vec::new()).map_err(|e| e.to_string())?;
    let bbox = mend_geometry::math::Aabb::from_points(&nominal.vertices)
        .ok_or("the part has no vertices")?;
    let centre = mend_geometry::math::Point3::from((bbox.min.coords + bbox.max.coords) * 0.5);
    let from = Point3::new(centre.x, centre.y, bbox.max.z + 10.0);
    let hit = whole
        .cast_ray(&from, &-Vector3::z(), bbox.max.z - bbox.min.z + 20.0)
        .ok_or("no top surface straight above the part's centre")?;
    let extent = bbox.max - bbox.min;
    let size = settings
        .damage_size_mm
        .min(0.15 * extent.x.min(extent.y).min(extent.z));
    let damage = synth::damage::place_damage(nominal, kind, hit.point, hit.normal, size)
        .map_err(|e| e.to_string())?;
    DamagedPart::new(nominal.clone(), vec![damage]).map_err(|e| e.to_string())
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
                .run_program("scan-view", None, &text, CellProgramKind::Mill)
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
            let kind = match kind {
                ProgramKind::Mill => CellProgramKind::Mill,
                ProgramKind::Deposit => CellProgramKind::Deposit,
            };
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
impl CellRuntime {
    pub fn sim_machine_from_nominal(&self) -> Option<Isometry3> {
        match &self.world {
            Some(World::Local(local)) => Some(local.machine_from_nominal()),
            _ => None,
        }
    }
}
