//! The cell the daemon runs: its devices built from config.toml (simulated
//! by default), the [`Cell`] with its interlocks around them, and the
//! [`CellOps`] the job executor drives.
//!
//! With `kind = "sim"` every device is the simulator of its wire protocol:
//! the motion controller on a pty, the PTA bridge on an in-memory link, the
//! scanner shim on a loopback HTTP port. The simulated world is the part on
//! the table: the job's nominal with generated damage when a job loads it,
//! the prepared part after milling, the repaired part after deposition —
//! optionally distorted by the faults the thesis saw on its cell (an offset
//! between scanner and tool origins, a wrong steps-per-mm), so the re-scan
//! deviation reports have something real to catch.

use std::path::Path;
use std::sync::Arc;

use futures_util::future::BoxFuture;
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::synth::{self, DamageKind, DamagedPart, ScanScene};
use mend_geometry::TriMesh;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc, Mutex};

use super::cell::{CapturedView, Cell, CellConfig, ProgramKind as CellProgramKind};
use super::scanner::sim::SimPart;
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
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            damage: "cavity".into(),
            damage_size_mm: 4.0,
            tool_offset_mm: [0.0; 3],
            axis_scale: [1.0; 3],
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
        Ok(())
    }
}

/// The simulated world: the part the shim renders, and how programs
/// distort what they make.
struct SimWorld {
    part: SimPart,
    settings: SimSettings,
    /// Kept alive as long as the cell: the simulators and their tasks.
    _keep: Vec<Box<dyn std::any::Any + Send + Sync>>,
}

/// The running cell.
pub struct CellRuntime {
    cell: Arc<Cell>,
    views: Mutex<mpsc::UnboundedReceiver<CapturedView>>,
    calibration: Calibration,
    sim: Option<SimWorld>,
}

fn device_error(device: &'static str, detail: String) -> HardwareError {
    HardwareError::Device { device, detail }
}

/// A placeholder part for the simulator before any job loads one: the
/// generated die of the synth cases.
fn starting_scene() -> ScanScene {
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
        use super::scanner::ScannerKind;
        use super::torch::TorchKind;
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
        if settings.torch.kind != TorchKind::Sim || settings.scanner.kind != ScannerKind::Sim {
            return Err(device_error(
                "cell",
                "torch.kind and scanner.kind other than \"sim\" need the serial bridge and shim \
                 openers, which this build does not wire into the daemon yet; use kind = \"sim\""
                    .into(),
            ));
        }
        let scene = starting_scene();
        let calibration = Calibration {
            machine_from_scanner: scene.machine_from_scanner,
            table: scene.table,
            version: "sim-default".into(),
        };
        let devices = super::cell::start_sim_devices(settings, scene).await?;
        let follow = devices.table.follow(motion.status());
        if let Some(read) = table_reader {
            devices.table.read_live(read);
        }
        let part = devices.part.clone();
        let torch: Arc<dyn super::Torch> = Arc::new(devices.torch);
        let scanner: Arc<dyn super::Scanner> = Arc::new(devices.scanner);
        keep.push(Box::new(devices.bridge));
        keep.push(Box::new(devices.shim));
        keep.push(Box::new(AbortOnDrop(follow)));
        let (cell, views) = Cell::new(motion, torch, scanner, config, events);
        Ok(CellRuntime {
            cell: Arc::new(cell),
            views: Mutex::new(views),
            calibration,
            sim: Some(SimWorld {
                part,
                settings: settings.sim.clone(),
                _keep: keep,
            }),
        })
    }

    pub fn cell(&self) -> &Arc<Cell> {
        &self.cell
    }

    pub fn snapshot(&self) -> tokio::sync::watch::Receiver<CellSnapshot> {
        self.cell.snapshot()
    }

    /// What a program leaves on a simulated table: `mesh_in_machine`
    /// distorted by the configured faults, in the part's own frame.
    fn sim_set_result(&self, mesh_in_machine: &TriMesh) {
        let Some(sim) = &self.sim else { return };
        let scene = sim.part.scene();
        let nominal_from_machine = scene.machine_from_nominal.inverse();
        let centre = scene.table.yaw_axis_point;
        let [sx, sy, sz] = sim.settings.axis_scale;
        let offset = Vector3::from(sim.settings.tool_offset_mm);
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
        if let Err(e) = sim.part.set_mesh(mesh) {
            tracing::warn!(error = %e, "the simulator cannot show the part after the program");
        }
    }

    /// Clamps a worn copy of `nominal` on the simulated table.
    fn sim_load(&self, nominal: &TriMesh) {
        let Some(sim) = &self.sim else { return };
        let part = match worn_copy(nominal, &sim.settings) {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!(error = %e, "the simulator cannot damage this part; it shows it undamaged");
                match DamagedPart::new(nominal.clone(), Vec::new()) {
                    Ok(p) => p,
                    Err(e) => {
                        tracing::warn!(error = %e, "the simulator cannot show this part");
                        return;
                    }
                }
            }
        };
        let mut scene = ScanScene::clone(&sim.part.scene());
        scene.machine_from_nominal =
            synth::scan::part_pose_on_plate(&part, &scene.table, 20.0, 0.0, [3.0, -2.0]);
        scene.part = part;
        sim.part.set_scene(scene);
    }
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
        self.calibration.clone()
    }

    fn sim_hint(&self, hint: SimHint) {
        match hint {
            SimHint::PartLoaded { nominal } => self.sim_load(&nominal),
            SimHint::Machined {
                prepared_in_machine,
            } => self.sim_set_result(&prepared_in_machine),
            SimHint::Printed {
                repaired_in_machine,
            } => self.sim_set_result(&repaired_in_machine),
        }
    }
}

/// For tests: the simulated part's true pose (F0 from its CAD frame).
impl CellRuntime {
    pub fn sim_machine_from_nominal(&self) -> Option<Isometry3> {
        self.sim
            .as_ref()
            .map(|s| s.part.scene().machine_from_nominal)
    }
}
