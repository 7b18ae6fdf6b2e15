//! The simulated world behind `kind = "sim"` devices: the part on the
//! table (the job's nominal with generated damage when a job loads it, the
//! prepared part after milling, the repaired part after deposition),
//! optionally distorted by the faults the thesis saw on its cell (an offset
//! between scanner and tool origins, a wrong steps-per-mm, a leaning yaw
//! axis), so the re-scan deviation reports have something real to catch.
//! The in-process simulator and `mendcell sim` share it.

use crate::scanner::sim::{SimPart, WorldControl};
pub use crate::sim_settings::SimSettings;
use mend_geometry::math::{Isometry3, Point3, Vector3};
use mend_geometry::synth::{self, DamagedPart, ScanScene};
use mend_geometry::TriMesh;

/// The simulated world: the part the shim renders, and how programs
/// distort what they make. The in-process simulator calls it directly;
/// `mendcell sim` serves it to the daemon as the shim's `/sim/…` extension.
pub struct LocalWorld {
    part: SimPart,
    settings: SimSettings,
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
